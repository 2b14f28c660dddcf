"""What one step of the sweep's compiled loop costs in kernels: the optimised HLO of one chunk
(linear tire, sine, default metrics), each `while` loop's trip count and the kernels its body
runs per iteration (fusions, copies, concatenations, conditionals), with their output shapes.

    .venv/bin/python experiments/engine_kernels.py [--chunk 128] [--time] [--brush]
    PYTHONPATH=TREE .venv/bin/python experiments/engine_kernels.py --sweep [--like-old] | --compile

`--time` also times the chunk (10 s, best of `--repeats` 3) and prints ns per scenario-step and
the process's CPU time a step (under load it moves less than the wall clock). `--brush`
takes the brush tire's chunk instead (64 step steers of 5 s, the ETDRK4 step).

`--compile` prints the compile times and program sizes of `simulate` under `jax.jit` and of
one sweep chunk (linear and brush tire); it too runs against older checkouts of this layout.

`--sweep` times `jaxsbw.sweep` (defaults, best of 3) on `experiments/bench_peers.py`'s 256
saturating sine scenarios of 10 s and prints ms per scenario. It uses only the public API, so
it also runs against an older checkout (`git worktree add /tmp/old COMMIT`, `PYTHONPATH=/tmp/old`):
`--like-old` takes the controller and metrics the engine had before anti-windup and the newer
metrics (`ctrl_antiwindup="none"` where the field exists; the seven metrics of then, the
motor's peak current with the start), so that every tree computes the same numbers.
"""

import argparse
import re
import time

import jax
import numpy as np

import jaxsbw

# The default metrics before the metrics of the handwheel side, the saturation and the start
# transient: what `--like-old` asks of every tree (the peak current then included the start).
OLD_METRICS = ("peak_feedback_torque", "rms_feedback_torque", "peak_tau_e", "peak_x2", "tracking_rms_error",
               "peak_motor_voltage")


def _computations(text):
    blocks, current = {}, None
    for line in text.splitlines():
        m = re.match(r"^(ENTRY )?(%[\w.\-]+) .*\{\s*$", line)
        if m:
            current = m.group(2)
            blocks[current] = []
        elif line.startswith("}"):
            current = None
        elif current:
            blocks[current].append(line)
    return blocks


def main(chunk=128, timed=False, n=10001, brush=False, repeats=3):
    """Print the kernels of one chunk of `chunk` scenarios over `n` samples (10 s by default;
    with `brush`, step steers of the brush tire); return the number of `while` loops found."""
    from jaxsbw._engine.metrics import metric_specs
    from jaxsbw._engine.sampling import Traces, fades_in
    from jaxsbw._simulation import sweep as _sweep
    from jaxsbw._simulation.scenarios import batched_params

    base = (jaxsbw.paper_params("dry", tire="brush", steer_input="step", steer_t0=0.5) if brush
            else jaxsbw.paper_params("dry"))
    params = jax.tree.map(np.asarray, batched_params(base, {"V": jax.numpy.linspace(6.0, 34.0, chunk)}, chunk))
    options = _sweep.SweepOptions(n=n, decimation=1, specs=metric_specs(None), keep=False,
                                  integrator=jaxsbw.Exponential(), fade_in=fades_in(params))  # as sweep builds it
    mesh = _sweep.mesh_of(None)
    compiled = _sweep._run_chunk.lower((params, Traces()), jaxsbw.Eq48RoadFeel(), options, mesh).compile()
    text = compiled.compiled.as_text()
    blocks = _computations(text)
    loops = 0
    for line in (x for x in text.splitlines() if " while(" in x):
        body = re.search(r"body=(%[\w.\-]+)", line).group(1)
        trips = re.search(r'known_trip_count":\{"n":"(\d+)"', line)
        trips = trips.group(1) if trips else None
        kernels = []
        for line in blocks.get(body, []):
            k = re.search(r"(%[\w.\-]+) = (\S+) (fusion|copy|concatenate|conditional|custom-call|dot|while|call)\(",
                          line)
            if k:
                kernels.append(f"{k.group(3)} -> {k.group(2).split('{')[0]}")
        print(f"while body {body}: trip count {trips or '?'}, {len(kernels)} kernels an iteration")
        loops += 1
        for x in kernels:
            print("   ", x)
    if timed:
        def call():
            jax.block_until_ready(compiled((params, Traces()), None, options, mesh))

        call()
        best = best_cpu = float("inf")
        for _ in range(repeats):
            start, cpu = time.perf_counter(), time.process_time()
            call()
            best = min(best, time.perf_counter() - start)
            # The process's CPU time as well: under load it moves less than the wall clock.
            best_cpu = min(best_cpu, time.process_time() - cpu)
        steps = n - 1
        print(f"chunk of {chunk}, one core: {best * 1e3:.1f} ms, {best / chunk / steps * 1e9:.1f} ns per "
              f"scenario-step, {best / steps * 1e6:.2f} us per step (CPU {best_cpu / steps * 1e6:.2f} us per step)")
    return loops


def compile_times():
    """Seconds to lower and to compile, and lines of StableHLO and optimised HLO, of three
    programs: `simulate` under `jax.jit` (t1 = 1 s, so every parameter is traced and checked in
    the graph), one sweep chunk of the linear tire (128 scenarios, 10 s, default metrics) and
    one of the brush tire (64 step steers, 5 s)."""
    import inspect

    from jaxsbw._engine.metrics import metric_specs
    from jaxsbw._engine.sampling import Traces
    from jaxsbw._simulation import sweep as _sweep
    from jaxsbw._simulation.scenarios import batched_params

    def measure(fn, *args):
        start = time.perf_counter()
        lowered = fn.lower(*args)
        middle, cpu = time.perf_counter(), time.process_time()
        compiled = lowered.compile()
        end, cpu = time.perf_counter(), time.process_time() - cpu
        text = getattr(compiled, "compiled", compiled).as_text()
        # CPU seconds as well: on a loaded machine they move less than the wall clock.
        return dict(lower_s=round(middle - start, 2), compile_s=round(end - middle, 2), compile_cpu_s=round(cpu, 2),
                    stablehlo_lines=getattr(lowered, "lowered", lowered).as_text().count("\n"),
                    hlo_lines=text.count("\n"))

    out = dict(simulate=measure(jax.jit(lambda p: jaxsbw.simulate(p, t1=1.0).feedback_torque),
                                jaxsbw.paper_params("dry")))
    for tire, chunk, t1 in (("linear", 128, 10.0), ("brush", 64, 5.0)):
        base = jaxsbw.paper_params("dry") if tire == "linear" else jaxsbw.paper_params(
            "dry", tire="brush", steer_input="step", steer_t0=0.5)
        params = jax.tree.map(np.asarray, batched_params(base, {"V": np.linspace(8.0, 30.0, chunk)}, chunk))
        kw = dict(n=int(round(t1 / base.ctrl_period)) + 1, decimation=1, specs=metric_specs(None), keep=False,
                  integrator=jaxsbw.Exponential())
        if "fade_in" in inspect.signature(_sweep.SweepOptions).parameters:
            kw["fade_in"] = False  # as sweep builds it for these scenarios
        out[f"sweep chunk, {tire}"] = measure(_sweep._run_chunk, (params, Traces()), jaxsbw.Eq48RoadFeel(),
                                              _sweep.SweepOptions(**kw), _sweep.mesh_of(None))
    for name, figures in out.items():
        print(f"{name}: " + ", ".join(f"{k} {v}" for k, v in figures.items()))
    return out


def sweep_time(like_old=False, repeats=3, n=256, t1=10.0):
    """ms per scenario of `jaxsbw.sweep` on `n` saturating sine scenarios of `t1` s (V 6-34 m/s,
    k2 and Caf at random, seed 0: `experiments/bench_peers.py`'s), the best of `repeats`."""
    rng = np.random.default_rng(0)
    base = jaxsbw.paper_params("dry")
    samples = dict(V=np.linspace(6.0, 34.0, n), k2=rng.uniform(5e3, 2e4, n), Caf=base.Caf * rng.uniform(0.7, 1.3, n))
    kw = dict(samples=samples, t1=t1, progress=False)
    if like_old:
        if hasattr(base, "ctrl_antiwindup"):
            base = base.replace(ctrl_antiwindup="none")
        # The public table, in every tree: the peak current with the start has its own name now.
        current = ("peak_motor_current_incl_start" if "peak_motor_current_incl_start" in jaxsbw.METRICS
                   else "peak_motor_current")
        kw["metrics"] = list(OLD_METRICS) + [current]
    jaxsbw.sweep(base, **kw)
    best = np.inf
    for _ in range(repeats):
        start = time.perf_counter()
        result = jaxsbw.sweep(base, **kw)
        best = min(best, time.perf_counter() - start)
    print(f"jaxsbw.sweep, {n} scenarios of {t1:g} s{' (like-old)' if like_old else ''}: {best / n * 1e3:.3f} ms a "
          f"scenario, {len(result.metrics)} metrics")
    return best / n


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--chunk", type=int, default=128)
    parser.add_argument("--time", action="store_true")
    parser.add_argument("--repeats", type=int, default=3, help="with --time: the best of this many calls")
    parser.add_argument("--brush", action="store_true", help="the brush tire's chunk (64 step steers of 5 s)")
    parser.add_argument("--sweep", action="store_true", help="time jaxsbw.sweep on the 256 sine scenarios")
    parser.add_argument("--like-old", action="store_true", help="with --sweep: the controller and metrics of old trees")
    parser.add_argument("--compile", action="store_true", help="compile times of simulate and two sweep chunks")
    a = parser.parse_args()
    if a.compile:
        compile_times()
    elif a.sweep:
        sweep_time(a.like_old)
    else:
        main(a.chunk if not a.brush or a.chunk != 128 else 64, a.time, 5001 if a.brush else 10001, a.brush, a.repeats)
