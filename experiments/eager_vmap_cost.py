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
