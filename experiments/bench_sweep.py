"""Benchmark `jaxsbw.sweep` against its peers, side by side in one run.

On whatever CPU it is started on:

1. **Sine sweep**: `n` scenarios (default 256) of `t1` (10 s) with speeds spread evenly over
   6-34 m/s, about half of them reaching the 100 V limit; the default metrics.
   - `jaxsbw.sweep`: first call (compilation included) and the best of `repeats` calls;
   - a NumPy user's batched loop of the same sampled-data discretisation (`peers.NumpySampledSweep`,
     one `einsum` a step over all scenarios), on the same scenarios: its metrics must equal
     jaxsbw's to rounding;
   - `scipy.integrate.solve_ivp` (RK45, rtol 1e-6, atol 1e-9) on the continuous loop
     (`peers.ContinuousLoop`) for a few of the scenarios, per scenario.
2. **Brush-tire step steer**: 64 scenarios (6-34 m/s), jaxsbw and scipy as above.
3. **Accuracy**: jaxsbw's metrics against `integrator="adaptive"` (Dopri8, rtol 1e-10) for a
   few scenarios of each sweep (over `t1_reference`, 2 s).
4. **Roofline**: the float64 GEMM rate measured in the same run, and the flops of the
   discretised model per step (a dense 18 x 18 update and 8 signals, the definition the
   earlier benchmarks used) over it; also the flops the engine executes.

    .venv/bin/python experiments/bench_sweep.py [--smoke] [--out DIR] [--n 256]
"""

import argparse
import json
import os
import platform
import time
from pathlib import Path

import diffrax
import jax
import jax.numpy as jnp
import numpy as np
from _load import sibling
from scipy.integrate import solve_ivp

import jaxsbw

HERE = Path(__file__).resolve().parent
DEFAULT_OUT = Path("results/bench_sweep")
RTOL, ATOL = 1e-6, 1e-9  # scipy's tolerances
REF = dict(integrator=jaxsbw.Adaptive(solver=diffrax.Dopri8(), rtol=1e-10, atol=1e-12))
COMPARED = ("peak_feedback_torque", "rms_feedback_torque", "peak_tau_e", "peak_x2", "tracking_rms_error",
            "peak_motor_voltage", "peak_motor_current_incl_start")
# Flops per controller step of the discretised model, as the earlier benchmarks defined the
# roofline: a dense update of the 18 states the linear loop needs (the 14 loop states and the
# two oscillators of each sine), and 8 signals read off them.
MODEL_FLOPS_PER_STEP = 2 * 18 * 18 + 8 * 2 * 18
# What the engine executes per step for the linear tire (docs/engine.md): the 9 x 10 steering
# step, the 4 x 6 quarter car, the two rotations, the controller and the metrics' signals.
ENGINE_FLOPS_PER_STEP = 2 * 9 * 10 + 2 * 4 * 6 + 2 * 6 + 20 + 40


def gemm_peak(size=1536, repeats=5):
    """Measured float64 matrix-product rate (GFLOP/s), NumPy and JAX (both cores)."""
    a = np.random.default_rng(0).random((size, size))
    f = jax.jit(lambda x: x @ x)
    aj = jnp.asarray(a)
    out = {}
    for name, fn in (("numpy", lambda: a @ a), ("jax", lambda: f(aj).block_until_ready())):
        fn()
        best = min(_seconds(fn) for _ in range(repeats))
        out[name] = 2 * size**3 / best / 1e9
    return out


def _seconds(fn):
    start = time.perf_counter()
    fn()
    return time.perf_counter() - start


def time_sweep(base, samples, t1, repeats, **kw):
    """First call and best of `repeats` of one sweep; the result of the last."""
    def call():
        return jaxsbw.sweep(base, samples=samples, t1=t1, progress=False, **kw)

    start = time.perf_counter()
    result = call()
    first = time.perf_counter() - start
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        result = call()
        times.append(time.perf_counter() - start)
    return dict(first_s=first, best_s=min(times), times_s=times), result


def time_scipy(peers, params, t1):
    """`solve_ivp` RK45 on the continuous loop: seconds and the signals' peaks."""
    model = peers.ContinuousLoop(params)
    ts = np.arange(int(round(t1 / params.ctrl_period)) + 1) * params.ctrl_period
    start = time.perf_counter()
    sol = solve_ivp(model.rhs, (0.0, ts[-1]), np.zeros(14), method="RK45", t_eval=ts, rtol=RTOL, atol=ATOL)
    elapsed = time.perf_counter() - start
    if not sol.success:
        raise RuntimeError(f"solve_ivp failed: {sol.message}")
    return elapsed, int(sol.nfev)


def relative_errors(values, reference):
    """Per metric both have, the largest |value - reference| / |reference| over the scenarios (0
    where both are 0). The peers compute the paper's metrics, not the sweep's newer ones (the
    handwheel side's, the tracking error)."""
    out = {}
    for k in (k for k in reference if k in values):
        v, ref = np.asarray(values[k]), np.asarray(reference[k])
        out[k] = float(np.max(np.abs(v - ref) / np.where(ref != 0, np.abs(ref), 1.0)))
    return out


def main(*, smoke=False, out=DEFAULT_OUT, n=None, t1=None, chunk_size=128, repeats=None, scipy_n=None,
         brush_n=None, t1_reference=2.0):
    """Run the benchmark; return the raw figures (also written to `out`)."""
    n = (8 if smoke else 256) if n is None else n
    brush_n = (4 if smoke else 64) if brush_n is None else brush_n
    t1 = (0.5 if smoke else 10.0) if t1 is None else float(t1)
    repeats = (1 if smoke else 3) if repeats is None else repeats
    scipy_n = (1 if smoke else 4) if scipy_n is None else scipy_n
    t1_reference = min(t1_reference, t1)
    out = Path(out)
    peers = sibling("peers")
    load = [list(os.getloadavg())]
    jax.block_until_ready(jnp.zeros(1) + 1)  # start the backend before timing anything
    peak_before = gemm_peak(384 if smoke else 1536)

    # 1. The sine sweep.
    base = jaxsbw.paper_params("dry")
    speeds = np.linspace(6.0, 34.0, n)
    timing, result = time_sweep(base, {"V": speeds}, t1, repeats, chunk_size=chunk_size)
    at_limit = np.asarray(result.metrics["peak_motor_voltage"]) >= base.v_max * (1 - 1e-9)
    sweep = dict(n=n, ok=int(result.ok.sum()), at_limit=int(at_limit.sum()), per_scenario_s=timing["best_s"] / n,
                 compile_s=timing["first_s"] - timing["best_s"], **timing)
    one_worker, _ = time_sweep(base, {"V": speeds}, t1, repeats, chunk_size=chunk_size, workers=1)
    sweep["one_worker_per_scenario_s"] = one_worker["best_s"] / n
    load.append(list(os.getloadavg()))

    numpy_model = peers.NumpySampledSweep([base.replace(V=float(V)) for V in speeds])
    n_samples = int(round(t1 / base.ctrl_period)) + 1
    start = time.perf_counter()
    numpy_metrics = numpy_model.run(n_samples)
    numpy_s = time.perf_counter() - start
    numpy_row = dict(per_scenario_s=numpy_s / n, total_s=numpy_s,
                     max_rel_diff_to_jaxsbw=max(relative_errors(numpy_metrics, result.metrics).values()))
    load.append(list(os.getloadavg()))

    pick = np.unique(np.linspace(0, n - 1, scipy_n).round().astype(int))
    scipy_runs = [time_scipy(peers, base.replace(V=float(speeds[i])), t1) for i in pick]
    scipy_row = dict(per_scenario_s=float(np.mean([s for s, _ in scipy_runs])), n=len(pick),
                     speeds=speeds[pick].tolist(), nfev=[f for _, f in scipy_runs])
    load.append(list(os.getloadavg()))

    # 2. Brush-tire step steer.
    brush = jaxsbw.paper_params("dry", tire="brush", steer_input="step", steer_amp=0.3, steer_t0=0.5)
    brush_speeds = np.linspace(6.0, 34.0, brush_n)
    brush_timing, brush_result = time_sweep(brush, {"V": brush_speeds}, t1, repeats,
                                            chunk_size=max(1, min(chunk_size, -(-brush_n // 2))))
    brush_pick = np.unique(np.linspace(0, brush_n - 1, scipy_n).round().astype(int))
    brush_scipy = [time_scipy(peers, brush.replace(V=float(brush_speeds[i])), t1) for i in brush_pick]
    brush_row = dict(n=brush_n, ok=int(brush_result.ok.sum()), per_scenario_s=brush_timing["best_s"] / brush_n,
                     compile_s=brush_timing["first_s"] - brush_timing["best_s"], **brush_timing,
                     scipy_per_scenario_s=float(np.mean([s for s, _ in brush_scipy])),
                     scipy_speeds=brush_speeds[brush_pick].tolist())
    load.append(list(os.getloadavg()))

    # 3. Accuracy against the adaptive reference (the same sampled-data loop).
    accuracy = {}
    for name, (p, vs) in dict(sine=(base, speeds[pick]), brush=(brush, brush_speeds[brush_pick])).items():
        kw = dict(samples={"V": vs}, t1=t1_reference, progress=False, metrics=list(COMPARED))
        engine = jaxsbw.sweep(p, **kw)
        ref = jaxsbw.sweep(p, **kw, **REF)
        accuracy[name] = relative_errors(engine.metrics, ref.metrics)
    load.append(list(os.getloadavg()))

    # 4. Roofline.
    peak_after = gemm_peak(384 if smoke else 1536)
    peak = max(peak_before["jax"], peak_after["jax"])
    steps = n_samples - 1
    model_gflops = MODEL_FLOPS_PER_STEP * steps / sweep["per_scenario_s"] / 1e9
    engine_gflops = ENGINE_FLOPS_PER_STEP * steps / sweep["per_scenario_s"] / 1e9
    roofline = dict(gemm_gflops_before=peak_before, gemm_gflops_after=peak_after, peak_gflops=peak,
                    model_flops_per_step=MODEL_FLOPS_PER_STEP, engine_flops_per_step=ENGINE_FLOPS_PER_STEP,
                    model_gflops=model_gflops, model_fraction=model_gflops / peak,
                    engine_gflops=engine_gflops, engine_fraction=engine_gflops / peak)

    results = dict(
        config=dict(smoke=smoke, n=n, brush_n=brush_n, t1=t1, t1_reference=t1_reference, chunk_size=chunk_size,
                    repeats=repeats, cores=len(os.sched_getaffinity(0)), machine=_machine(),
                    versions=dict(jax=jax.__version__, diffrax=diffrax.__version__, numpy=np.__version__),
                    loadavg=load),
        sweep=sweep, numpy=numpy_row, scipy=scipy_row, brush=brush_row, accuracy=accuracy, roofline=roofline,
        ratios=dict(scipy_over_jaxsbw=scipy_row["per_scenario_s"] / sweep["per_scenario_s"],
                    numpy_over_jaxsbw=numpy_row["per_scenario_s"] / sweep["per_scenario_s"],
                    brush_scipy_over_jaxsbw=brush_row["scipy_per_scenario_s"] / brush_row["per_scenario_s"]),
    )
    out.mkdir(parents=True, exist_ok=True)
    (out / "bench_sweep.json").write_text(json.dumps(results, indent=2, default=float) + "\n")
    table = markdown(results)
    print(table)
    (out / "bench_sweep.md").write_text(table)
    return results


def _machine():
    name = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                name = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return f"{name}, {len(os.sched_getaffinity(0))} cores, JAX on {jax.devices()[0].platform}"


def markdown(r) -> str:
    c, s, npy, sp, b, rf, ra = r["config"], r["sweep"], r["numpy"], r["scipy"], r["brush"], r["roofline"], r["ratios"]
    ms = lambda x: f"{x * 1e3:.3g} ms"  # noqa: E731
    lines = [
        f"# sweep benchmark: {c['n']} sine scenarios and {c['brush_n']} brush-tire step steers of {c['t1']} s",
        "",
        f"{c['machine']}; jax {c['versions']['jax']}, diffrax {c['versions']['diffrax']}; load average "
        + " -> ".join(f"{x[0]:.2f}" for x in c["loadavg"]) + f"; chunk {c['chunk_size']}, best of {c['repeats']}.",
        "",
        "| what | per scenario | ratio to scipy | ratio to NumPy | compile (s) |",
        "|---|---|---|---|---|",
        f"| `jaxsbw.sweep`, sine, V 6-34 m/s ({s['at_limit']}/{s['n']} at the voltage limit), {c['cores']} workers "
        f"| {ms(s['per_scenario_s'])} | **{ra['scipy_over_jaxsbw']:.0f}x** | **{ra['numpy_over_jaxsbw']:.1f}x** "
        f"| {s['compile_s']:.2f} |",
        f"| same, one worker | {ms(s['one_worker_per_scenario_s'])} "
        f"| {sp['per_scenario_s'] / s['one_worker_per_scenario_s']:.0f}x "
        f"| {npy['per_scenario_s'] / s['one_worker_per_scenario_s']:.1f}x | - |",
        f"| NumPy, the same discretisation, one einsum a step over all {s['n']} | {ms(npy['per_scenario_s'])} "
        f"| {sp['per_scenario_s'] / npy['per_scenario_s']:.0f}x | 1x | - |",
        f"| scipy `solve_ivp` RK45 on the continuous loop ({sp['n']} scenarios) | {ms(sp['per_scenario_s'])} | 1x "
        f"| - | - |",
        f"| `jaxsbw.sweep`, brush tire, step steer ({b['ok']}/{b['n']} ok) | {ms(b['per_scenario_s'])} "
        f"| **{ra['brush_scipy_over_jaxsbw']:.0f}x** | - | {b['compile_s']:.2f} |",
        f"| scipy `solve_ivp` RK45, brush tire ({len(b['scipy_speeds'])} scenarios) | {ms(b['scipy_per_scenario_s'])} "
        f"| 1x | - | - |",
        "",
        f"- NumPy's metrics equal jaxsbw's to {npy['max_rel_diff_to_jaxsbw']:.1e} (largest relative difference).",
        "- jaxsbw against the adaptive reference (Dopri8, rtol 1e-10, "
        f"{c['t1_reference']} s), largest relative error of a metric: sine "
        f"{max(r['accuracy']['sine'].values()):.1e}, brush {max(r['accuracy']['brush'].values()):.1e}.",
        f"- roofline: float64 GEMM {rf['peak_gflops']:.0f} GFLOP/s (JAX, best of before and after). The "
        f"discretised model ({rf['model_flops_per_step']} flops a step: a dense 18 x 18 update and 8 signals) "
        f"runs at {rf['model_gflops']:.1f} GFLOP/s = **{100 * rf['model_fraction']:.0f}%** of it; by the flops the "
        f"engine executes ({rf['engine_flops_per_step']} a step) {rf['engine_gflops']:.1f} GFLOP/s = "
        f"{100 * rf['engine_fraction']:.0f}%.",
    ]
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--smoke", action="store_true", help="8 and 4 scenarios of 0.5 s, one repeat")
    parser.add_argument("--out", default=str(DEFAULT_OUT))
    parser.add_argument("--n", type=int, default=None, help="sine scenarios (default 256)")
    parser.add_argument("--brush-n", type=int, default=None, help="brush-tire scenarios (default 64)")
    parser.add_argument("--t1", type=float, default=None, help="simulated time (s), default 10")
    parser.add_argument("--chunk-size", type=int, default=128)
    parser.add_argument("--repeats", type=int, default=None)
    parser.add_argument("--scipy-n", type=int, default=None, help="scenarios timed with scipy (default 4)")
    a = parser.parse_args()
    main(smoke=a.smoke, out=a.out, n=a.n, t1=a.t1, chunk_size=a.chunk_size, repeats=a.repeats, scipy_n=a.scipy_n,
         brush_n=a.brush_n)
