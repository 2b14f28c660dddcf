"""Cost of eager `jax.vmap(simulate)` against `jax.jit(jax.vmap(simulate))`: 16 scenarios.

    PYTHONPATH=. python experiments/eager_vmap_cost.py

Prints, for t1 = 0.01 s, 1 s and 10 s, the first call of each (compilation included) and the
minimum and median of repeated calls, in milliseconds, with the ratio of the minima to
`jit(vmap)`'s. The calls of the ways are interleaved round by round, so that what else runs on
the machine weighs on each alike. Besides the two ways, `jax.vmap(jax.jit(f))` (the user's whole
function jitted and then vmapped eagerly: one batched jitted call and nothing else) and
`jax.vmap(identity)` (a vmap around nothing) show what eager vmap costs in JAX itself, and
`jit(vmap) all` is `jit(vmap)` of `simulate` returning the whole `Trajectory` (but its
parameters): what an eager call computes and hands back (every signal recorded, 27 arrays),
where the user's jitted `f`, returning one signal, lets XLA leave the others out.

Then (`grad_cost`) the same for a derivative: eager `jax.grad` of one scenario's loss in `V`
against `jax.jit(jax.grad(...))` and `jax.grad(jax.jit(...))`, at t1 = 1 s.

Then (`fixed_cost`) what the entry points cost beside their simulation: `jaxsbw.sweep` of 256
sine scenarios (V 6-34 m/s, k2 and Caf at random, as experiments/bench_peers.py) and an eager
`jaxsbw.simulate`, both at t1 = 0.01 s (10 controller periods: little but the fixed cost), wall
and CPU time, the sweep's Python alone (its chunk calls answered from a cache), its compiled
chunk alone and that chunk's discretisation; and (`custom_vmap_cost`) what `jax.custom_batching.custom_vmap` would add
to an eager `vmap` (a batching rule that hands the batch to a cached `jit(vmap)` program).
"""

import statistics
import time

import equinox as eqx
import jax
import jax.numpy as jnp

import jaxsbw


def main(cases=((0.01, 300), (1.0, 60), (10.0, 8)), n=16):
    """Time each `(t1, repeats)` of `cases` over `n` scenarios; print and return
    `{(t1, label): (first_ms, min_ms, median_ms)}`."""
    p = jaxsbw.paper_params("dry")
    V = jnp.linspace(8.0, 30.0, n)
    results = {}
    for t1, reps in cases:
        f = lambda v, t1=t1: jaxsbw.simulate(p.replace(V=v), t1=t1).feedback_torque  # noqa: E731
        # Every field but the parameters (which an eager call hands back as the caller's own).
        whole = lambda v, t1=t1: eqx.tree_at(lambda x: x.limits.params,  # noqa: E731
                                             jaxsbw.simulate(p.replace(V=v), t1=t1), None)
        ways = {"eager vmap": jax.vmap(f), "jit(vmap)": jax.jit(jax.vmap(f)), "vmap(jit)": jax.vmap(jax.jit(f)),
                "jit(vmap) all": jax.jit(jax.vmap(whole)), "vmap(identity)": jax.vmap(lambda v: v)}
        for label, row in _interleaved(ways, V, reps, base="jit(vmap)", t1=t1).items():
            results[(t1, label)] = row
    return results


def grad_cost(t1=1.0, reps=40):
    """Eager `jax.grad` of `mean(feedback_torque**2)` in `V` against its `jit`, one scenario:
    print and return `{label: (first_ms, min_ms, median_ms)}`, the calls interleaved."""
    p = jaxsbw.paper_params("dry")
    loss = lambda v: jnp.mean(jaxsbw.simulate(p.replace(V=v), t1=t1).feedback_torque ** 2)  # noqa: E731
    # `grad(jit)`: the user's loss jitted, then differentiated eagerly (no Python of jaxsbw runs
    # in the repeated calls): what JAX itself charges for an eager derivative of the program.
    ways = {"eager grad": jax.grad(loss), "jit(grad)": jax.jit(jax.grad(loss)), "grad(jit)": jax.grad(jax.jit(loss))}
    return _interleaved(ways, jnp.asarray(12.0), reps, base="jit(grad)", t1=t1)


def fixed_cost(n=256, reps=30, t1=0.01, rounds=2):
    """Time a `sweep` of `n` sine scenarios (default workers, and one), its Python alone (the
    chunk calls answered from a cache), its first chunk alone and that chunk's discretisation
    (`jax.jit` of `discretise`), and an eager `simulate`, all at
    `t1`, each called `reps` times in a row (as in a loop), the ways in turn for `rounds`
    rounds: print and return `{label: (min_ms, median_ms, median_cpu_ms)}`."""
    import numpy as np

    from jaxsbw._engine.discretisation import discretise
    from jaxsbw._engine.metrics import metric_specs
    from jaxsbw._engine.sampling import Traces, fades_in
    from jaxsbw._simulation import sweep as _sweep
    from jaxsbw._simulation.scenarios import batched_params, take
    from jaxsbw._simulation.validation import check_road_feel, output_grid

    rng = np.random.default_rng(0)
    base = jaxsbw.paper_params("dry")
    samples = dict(V=np.linspace(6.0, 34.0, n), k2=rng.uniform(5e3, 2e4, n), Caf=base.Caf * rng.uniform(0.7, 1.3, n))
    chunk = _sweep.default_chunk(n, base, _sweep._default_workers(None))
    steps, _, decimation = output_grid(t1, None, base.ctrl_period)
    params = batched_params(base, samples, n)
    options = _sweep.SweepOptions(n=steps, decimation=decimation, specs=metric_specs(None), keep=False,
                                  integrator=jaxsbw.Exponential(), fade_in=fades_in(params))
    rows, law, mesh = take((params, Traces()), 0, chunk, n), check_road_feel(None), _sweep.mesh_of(None)
    run_chunk, answers = _sweep._run_chunk, {}
    discretised = jax.jit(discretise)  # the matrices of one period, what each chunk computes first

    def cached_chunk(rows, road_feel, options, mesh):  # one answer per output grid: no compiled work
        if options.n not in answers:
            answers[options.n] = jax.tree.map(np.asarray, run_chunk(rows, road_feel, options, mesh))
        return answers[options.n]

    def python_only():
        _sweep._run_chunk = cached_chunk
        try:
            return jaxsbw.sweep(base, samples=samples, t1=t1, progress=False, workers=1).metrics
        finally:
            _sweep._run_chunk = run_chunk

    ways = {
        f"sweep, {n} scenarios": lambda: jaxsbw.sweep(base, samples=samples, t1=t1, progress=False).metrics,
        f"sweep, {n}, 1 worker": lambda: jaxsbw.sweep(base, samples=samples, t1=t1, progress=False, workers=1).metrics,
        "sweep's Python alone": python_only,
        f"its chunk of {chunk}": lambda: run_chunk(rows, law, options, mesh),
        "the chunk's discretisation": lambda: discretised(rows[0]),
        "simulate, eager": lambda: jaxsbw.simulate(base, t1=t1).feedback_torque,
    }
    for g in ways.values():
        jax.block_until_ready(g())
    wall, cpu = {label: [] for label in ways}, {label: [] for label in ways}
    for _ in range(rounds):
        for label, g in ways.items():
            for _ in range(reps):
                t0, c0 = time.perf_counter(), time.process_time()
                jax.block_until_ready(g())
                wall[label].append(time.perf_counter() - t0)
                cpu[label].append(time.process_time() - c0)
    results = {}
    for label in ways:
        row = (1e3 * min(wall[label]), 1e3 * statistics.median(wall[label]), 1e3 * statistics.median(cpu[label]))
        results[label] = row
        print(f"t1={t1:5} s  {label:22}  min {row[0]:8.3f} ms   median {row[1]:8.3f} ms   median CPU {row[2]:8.3f} ms")
    return results


def custom_vmap_cost(n=16, reps=500):
    """What `jax.custom_batching.custom_vmap` adds to an eager `vmap`: a function of 16 values
    whose batching rule hands them to one cached `jit(vmap)` program (what
    `jaxsbw/_simulation/eager_vmap.py` does for `simulate`), against `vmap` of the identity and
    the program alone: print and return `{label: (first_ms, min_ms, median_ms)}`."""
    program = jax.jit(jax.vmap(lambda v: 2.0 * v))

    @jax.custom_batching.custom_vmap
    def double(v):
        return 2.0 * v

    @double.def_vmap
    def _rule(axis_size, in_batched, v):
        return program(v), True

    ways = {"vmap(custom_vmap)": jax.vmap(double), "vmap(identity)": jax.vmap(lambda v: v), "jit(vmap)": program}
    return _interleaved(ways, jnp.linspace(8.0, 30.0, n), reps, base="jit(vmap)", t1=0.0)


def _interleaved(ways, arg, reps, *, base, t1):
    """Time every function of `ways` on `arg`: its first call, then `reps` rounds of one call
    of each in turn; print and return `{label: (first_ms, min_ms, median_ms)}`, each line with
    the ratio of its minimum to `base`'s."""
    first, times = {}, {label: [] for label in ways}
    for label, g in ways.items():
        t0 = time.perf_counter()
        jax.block_until_ready(g(arg))
        first[label] = time.perf_counter() - t0
    for _ in range(reps):
        for label, g in ways.items():
            t0 = time.perf_counter()
            jax.block_until_ready(g(arg))
            times[label].append(time.perf_counter() - t0)
    reference = min(times[base])
    results = {}
    for label in ways:
        row = (1e3 * first[label], 1e3 * min(times[label]), 1e3 * statistics.median(times[label]))
        results[label] = row
        print(f"t1={t1:5} s  {label:14}  first {row[0]:8.1f} ms   min {row[1]:8.3f} ms   median {row[2]:8.3f} ms"
              f"   min / {base}'s {min(times[label]) / reference:5.2f}")
    return results


if __name__ == "__main__":
    main()
    grad_cost()
    fixed_cost()
    custom_vmap_cost()
