"""What one step of the sweep's compiled loop costs in kernels: the optimised HLO of one chunk
(linear tire, sine, default metrics), each `while` loop's trip count and the kernels its body
runs per iteration (fusions, copies, concatenations, conditionals), with their output shapes.

    .venv/bin/python experiments/engine_kernels.py [--chunk 128] [--time] [--brush]
    PYTHONPATH=TREE .venv/bin/python experiments/engine_kernels.py --sweep [--like-old] | --compile

`--time` also times the chunk (10 s, best of `--repeats` 3) and prints ns per scenario-step and
the process's CPU time a step (under load it moves less than the wall clock). `--brush`
takes the brush tire's chunk instead (64 step steers of 5 s, the ETDRK4 step).

`--bandwidth` times a loop of nothing but the steering block's `(9, 10, B)` product for B = 8 to
256 (the bytes of matrix it reads a nanosecond: L1 against L2), and a loop of 7 against 9 kernels
(XLA's CPU runtime runs a body of at most 8 kernels in sequence, a larger one through its
thread pool). Every run also prints the bytes the time loop's kernels read and write a
scenario-step (each kernel's operands counted whole: an upper bound).

`--unroll 1 2 ...` compiles the linear chunk with that many samples an iteration of the time
loop (a copy of `checkpointed_scan` whose segments unroll), all in one process, and times them
in turn (CPU time).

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
import jax.numpy as jnp
import numpy as np

import jaxsbw

# The default metrics before the metrics of the handwheel side, the saturation and the start
# transient: what `--like-old` asks of every tree (the peak current then included the start).
OLD_METRICS = ("peak_feedback_torque", "rms_feedback_torque", "peak_tau_e", "peak_x2", "tracking_rms_error",
               "peak_motor_voltage")


STEPS = 10_000


def _best(fns, args, repeats):
    """Best wall time of each function, the calls taken in turn."""
    for f in fns.values():
        jax.block_until_ready(f(*args))
    best = {k: np.inf for k in fns}
    for _ in range(repeats):
        for k, f in fns.items():
            start = time.perf_counter()
            jax.block_until_ready(f(*args))
            best[k] = min(best[k], time.perf_counter() - start)
    return best


def bare_product(lanes=(8, 16, 32, 64, 128, 256), repeats=5):
    rng = np.random.default_rng(0)
    out = {}
    for B in lanes:
        A = jnp.asarray(rng.normal(size=(9, 10, B)) * 0.1)

        def loop(y, u, A=A):
            def body(_, c):
                y, u = c
                new = A[:, 9] * u
                for j in range(9):
                    new = new + A[:, j] * y[j]
                return new, u

            return jax.lax.fori_loop(0, STEPS, body, (y, u))

        y0, u0 = jnp.asarray(rng.normal(size=(9, B))), jnp.asarray(rng.normal(size=B))
        t = _best({B: jax.jit(loop)}, (y0, u0), repeats)[B] / STEPS
        out[B] = dict(us_a_step=t * 1e6, ns_a_scenario_step=t / B * 1e9, matrix_bytes_a_ns=720 * B / (t * 1e9))
        print(f"bare 9 x 10 product, {B:3d} scenarios: {t * 1e6:.2f} us a step, {t / B * 1e9:.1f} ns a "
              f"scenario-step, {720 * B / (t * 1e9):.0f} bytes of matrix a ns")
    return out


def dispatch(repeats=5, B=128):
    rng = np.random.default_rng(1)
    xs = tuple(jnp.asarray(rng.normal(size=(9, B))) for _ in range(4))

    def make(k):
        def loop(*xs):
            def body(_, c):
                return tuple(jax.lax.optimization_barrier(x * 0.999 + c[(j + 1) % k] * 0.001) for j, x in enumerate(c))

            return jax.lax.fori_loop(0, STEPS, body, xs)

        return jax.jit(loop)

    out = {}
    for k in (3, 4):
        t = _best({k: make(k)}, xs[:k], repeats)[k] / STEPS
        out[2 * k + 1] = t * 1e6
        print(f"{k} arrays of (9, {B}) updated ({2 * k + 1} kernels an iteration): {t * 1e6:.2f} us an iteration")
    return out


def _size(shape: str) -> int:
    m = re.match(r"(f64|s64|s32|pred)\[([\d,]*)\]", shape)
    if not m:
        return 0
    n = int(np.prod([int(d) for d in m.group(2).split(",") if d], dtype=np.int64))
    return n * {"f64": 8, "s64": 8, "s32": 4, "pred": 1}[m.group(1)]


def step_bytes(text: str, lanes: int):
    """`(kernels, bytes read, bytes written)` per scenario of the `while` body that updates the
    engine's state `(18, lanes)`."""
    blocks = _computations(text)
    for name, lines in blocks.items():
        if name.startswith("%main") or "ENTRY" in name:
            continue
        if not any(f"= f64[18,{lanes}]" in x and " fusion(" in x for x in lines):
            continue
        if not any("get-tuple-element" in x for x in lines):
            continue
        shapes = {m.group(1): m.group(2) for m in (re.match(r"\s*(?:ROOT )?(%[\w.\-]+) = (\S+)", x) for x in lines) if m}
        kernels, read, written = 0, 0, 0
        for x in lines:
            m = re.match(r"\s*(%[\w.\-]+) = (\S+) (fusion|copy)\((.*?)\)(, kind|, metadata|$)", x)
            if m:
                kernels += 1
                read += sum(_size(shapes.get(o.strip(), "")) for o in m.group(4).split(","))
                written += _size(m.group(2))
        return kernels, read / lanes, written / lanes
    raise RuntimeError("no time loop found")



def unroll_times(chunk=128, unrolls=(1, 2), repeats=5):
    """The linear chunk compiled with `unroll` samples an iteration of the time loop (the
    package's `checkpointed_scan`, replaced here by a copy whose segments' `lax.scan` unrolls),
    each setting in one process, timed in turn: CPU us a step, kernels an iteration, compile CPU
    s, and the metrics against the first setting's."""
    import math

    from jaxsbw._engine import autodiff
    from jaxsbw._engine.metrics import metric_specs
    from jaxsbw._engine.sampling import Traces, fades_in
    from jaxsbw._simulation import sweep as _sweep
    from jaxsbw._simulation.scenarios import batched_params

    def unrolled_scan(unroll):
        def scan(body, carry, length, every=None, progress=False):
            root = max(1, math.isqrt(length))
            every = max(d for d in range(1, root + 1) if length % d == 0) if every is None else every
            n_seg, tail = divmod(length, every)

            @jax.checkpoint
            def segment(carry, s):
                return jax.lax.scan(lambda c, j: body(c, s * every + j), carry, jnp.arange(every), unroll=unroll)

            carry, ys = jax.lax.scan(segment, carry, jnp.arange(n_seg))
            if tail:
                carry, _ = jax.lax.scan(lambda c, j: body(c, n_seg * every + j), carry, jnp.arange(tail))
            return carry, None  # the sweep's metrics loop stacks no outputs
        return scan

    rng = np.random.default_rng(0)
    base = jaxsbw.paper_params("dry")
    swept = dict(V=np.linspace(6.0, 34.0, chunk), k2=rng.uniform(5e3, 2e4, chunk),
                 Caf=base.Caf * rng.uniform(0.7, 1.3, chunk))
    params = jax.tree.map(np.asarray, batched_params(base, swept, chunk))
    options = _sweep.SweepOptions(n=10001, decimation=1, specs=metric_specs(None), keep=False,
                                  integrator=jaxsbw.Exponential(), fade_in=fades_in(params))
    rows = (params, Traces())
    original = autodiff.checkpointed_scan
    calls, info = {}, {}
    try:
        for u in unrolls:
            autodiff.checkpointed_scan = unrolled_scan(u)
            fn = jax.jit(lambda r: _sweep._chunk(r, jaxsbw.Eq48RoadFeel(), options))  # nothing traced reused
            cpu = time.process_time()
            calls[u] = fn.lower(rows).compile()
            text = calls[u].as_text()
            info[u] = dict(compile_cpu_s=round(time.process_time() - cpu, 2),
                           kernels=step_bytes(text, chunk)[0] if u == 1 else None)
    finally:
        autodiff.checkpointed_scan = original
    metrics = {u: jax.tree.map(np.asarray, calls[u](rows)[0]) for u in unrolls}
    best = {u: np.inf for u in unrolls}
    for _ in range(repeats):
        for u in unrolls:
            cpu = time.process_time()
            jax.block_until_ready(calls[u](rows))
            best[u] = min(best[u], time.process_time() - cpu)
    first = unrolls[0]
    for u in unrolls:
        diff = max(float(np.max(np.abs(metrics[u][k] - metrics[first][k]) / np.maximum(np.abs(metrics[first][k]), 1e-300)))
                   for k in metrics[u])
        print(f"unroll {u}: CPU {best[u] / 10000 * 1e6:.2f} us a sample, compile {info[u]['compile_cpu_s']} CPU s, "
              f"metrics vs unroll {first}: {diff:.1e}")
    return best


def _computations(text):
    """The optimised HLO's computations, by name: `{name: [its lines]}`."""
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
    try:
        kernels, read, written = step_bytes(text, chunk)
        print(f"time loop: {kernels} kernels a step, reads at most {read:.0f} bytes a scenario-step (operands "
              f"whole), writes {written:.0f}")
    except RuntimeError:
        pass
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
    parser.add_argument("--bandwidth", action="store_true",
                        help="the bare 9 x 10 product's time by the scenarios a step, and XLA's dispatch threshold")
    parser.add_argument("--unroll", type=int, nargs="+", default=None,
                        help="time the linear chunk with these samples an iteration of the time loop")
    a = parser.parse_args()
    if a.bandwidth:
        bare_product(repeats=a.repeats)
        dispatch(repeats=a.repeats)
    elif a.unroll:
        unroll_times(a.chunk, tuple(a.unroll), a.repeats)
    elif a.compile:
        compile_times()
    elif a.sweep:
        sweep_time(a.like_old)
    else:
        main(a.chunk if not a.brush or a.chunk != 128 else 64, a.time, 5001 if a.brush else 10001, a.brush, a.repeats)
