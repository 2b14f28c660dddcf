"""Benchmark `jaxsbw.sweep` against scipy, side by side in one run.

Measures, on whatever CPU it is started on:

1. a jaxsbw sweep of `n` scenarios (default 1024 = 32 speeds x 32 tire stiffnesses, 10 s each):
   first call (compiles) and repeated calls, scenarios per second;
2. the layouts behind it on a subset: exact discretisation, one batched Tsit5 solve, one
   vmap over per-scenario Tsit5 and Kvaerno5 solves;
3. `scipy.integrate.solve_ivp` (RK45, same rtol/atol, same 1 kHz grid) on the independent
   NumPy model of `experiments/bench_simulate.py`, on a sample of the scenarios, scaled;
4. the accuracy of each metric, for jaxsbw and scipy, against a tight-tolerance reference
   (Dopri8 at rtol 1e-10, atol 1e-13, through `jaxsbw.simulate`);
5. the roofline: flops per scenario of the exact path over the measured float64 GEMM peak;
6. a second process start with the persistent compilation cache.

    .venv/bin/python experiments/bench_sweep.py [--smoke] [--out DIR] [--n 1024]
"""

import argparse
import importlib.util
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import diffrax
import jax
import jax.numpy as jnp
import numpy as np
from scipy.integrate import solve_ivp

import jaxsbw
from jaxsbw import _sweep
from jaxsbw._io import write_text

DEFAULT_OUT = Path("results/bench_sweep")
RTOL, ATOL = 1e-6, 1e-9
REF_RTOL, REF_ATOL = 1e-10, 1e-13
HERE = Path(__file__).resolve().parent


def _bench_simulate():
    spec = importlib.util.spec_from_file_location("bench_simulate", HERE / "bench_simulate.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _timed(fn):
    start = time.perf_counter()
    out = fn()
    jax.block_until_ready(jax.tree.leaves(out.metrics) if hasattr(out, "metrics") else out)
    return time.perf_counter() - start, out


def metrics_from_signals(p, delta_fw, tau_e, x2, delta_ref):
    """The default metrics from sampled signals (SI), Eqs. (48)-(49)."""
    fb = float(p.Kwm) * (float(p.a) * 100.0 * x2 + float(p.b) * delta_fw + float(p.c) * tau_e)
    e = delta_ref - delta_fw
    return dict(
        peak_feedback_torque=np.max(np.abs(fb)),
        rms_feedback_torque=np.sqrt(np.mean(fb**2)),
        peak_tau_e=np.max(np.abs(tau_e)),
        peak_x2=np.max(np.abs(x2)),
        tracking_rms_error=np.sqrt(np.mean(e**2)),
    )


COMPARED = ("peak_feedback_torque", "rms_feedback_torque", "peak_tau_e", "peak_x2", "tracking_rms_error")


def rel_errors(values: dict, ref: dict) -> dict:
    return {k: float(abs(values[k] - ref[k]) / abs(ref[k])) for k in COMPARED}


def gemm_peak(size=1024, repeats=5):
    """Measured float64 matrix-product rate (GFLOP/s), NumPy and JAX."""
    a = np.random.default_rng(0).random((size, size))
    a @ a
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        a @ a
        ts.append(time.perf_counter() - t0)
    f = jax.jit(lambda x: x @ x)
    aj = jnp.asarray(a)
    f(aj).block_until_ready()
    tj = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        f(aj).block_until_ready()
        tj.append(time.perf_counter() - t0)
    flops = 2 * size**3
    return dict(numpy=flops / min(ts) / 1e9, jax=flops / min(tj) / 1e9)


def exact_flops(n_samples, groups=(3, 3, 1, 2), squarings=5):
    """Flops per scenario that the exact path executes (jaxsbw/_sweep.py, docs/sweeps.md), for
    the default metrics: 9 (signal, reduction) rows in fused product-reductions of
    `groups` signals each (7 peak, 2 rms: the feedback torque is computed for both).

    Per block of L samples: the rows' L samples from the block start (2 x 18 per row and
    sample) and the next start (an 18 x 18 product). Once per scenario: expm (a degree-16
    Taylor polynomial, 6 products, then `squarings` squarings; 5 at dt = 1 ms), the squarings
    up to Phi^L, and per group the table C_k Phi^(l+1) in two levels of 8 x 8."""
    L, n = _sweep.EXACT_BLOCK, 18
    q, tail = divmod(n_samples - 1, L)
    rows = sum(groups)
    per_block = 2 * n * rows * L + 2 * n * n
    expm = (6 + squarings) * 2 * n**3
    powers = 6 * 2 * n**3  # Phi^2 ... Phi^64
    low = 7 * 2 * n**3  # Phi^c, c < 8 (shared by the groups)
    tables = sum(2 * g * n * n + 7 * 2 * g * n * n + 2 * g * L * n * n for g in groups)
    return per_block * q + 2 * n * rows * tail + expm + powers + low + tables


def stepped_flops(n_samples, signals=8):
    """The issue's roofline: flops per step of the discretised model times the steps. One step
    is z_{k+1} = Phi z_k (an 18 x 18 product) and the default metrics' 8 signals s_k = C z_k
    (an 8 x 18 product). The exact path does ~2.3x fewer flops than stepping (it advances the
    state only every L samples), so this is the rate it achieves in the model's terms."""
    n = 18
    return (2 * n * n + 2 * signals * n) * (n_samples - 1)


CACHE_SCRIPT = """
import sys, time
t0 = time.perf_counter()
import numpy as np, jax
import jaxsbw
from jaxsbw._sweep import enable_compilation_cache
enable_compilation_cache(sys.argv[1])
t1 = time.perf_counter()
r = jaxsbw.sweep(jaxsbw.paper_params("dry"), samples={"V": np.linspace(5, 20, int(sys.argv[3]))},
                 t1=float(sys.argv[2]), chunk_size=int(sys.argv[3]), progress=False, method="exact")
print("TIMES", t1 - t0, time.perf_counter() - t1)
"""


DEVICES_SCRIPT = """
import json, sys, time
import numpy as np, jax
import jaxsbw
from jaxsbw._sweep import keep_host_memory
keep_host_memory()
n_side, t1, chunk, repeats = int(sys.argv[1]), float(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4])
grid = {"V": np.linspace(5.0, 20.0, n_side), "k2": np.linspace(3000.0, 15000.0, n_side)}
run = lambda: jaxsbw.sweep(jaxsbw.paper_params("dry"), grid=grid, t1=t1, chunk_size=chunk, progress=False)
t0 = time.perf_counter(); r = run(); first = time.perf_counter() - t0
times = []
for _ in range(repeats):
    t0 = time.perf_counter(); r = run(); times.append(time.perf_counter() - t0)
print("RESULT", json.dumps(dict(devices=len(jax.local_devices()), first_s=first, repeat_s=times,
                               ok=int(r.ok.sum()), metrics={k: np.asarray(v).tolist() for k, v in r.metrics.items()})))
"""


def every_core_run(side, t1, chunk, repeats):
    """The sweep in a fresh process with one XLA CPU device per core (`sweep` shards each
    chunk over them) and freed buffers kept: does splitting the cores into devices pay?"""
    flags = f"{os.environ.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count={os.cpu_count()}"
    env = {**os.environ, "XLA_FLAGS": flags.strip()}
    proc = subprocess.run([sys.executable, "-c", DEVICES_SCRIPT, str(side), str(t1), str(chunk), str(repeats)],
                          capture_output=True, text=True, timeout=1800, env=env)
    if proc.returncode:
        raise RuntimeError(proc.stderr[-2000:])
    return json.loads(proc.stdout.split("RESULT", 1)[1])


def cache_starts(t1, chunk):
    """Two fresh processes sharing one empty cache directory: the second skips compilation."""
    with tempfile.TemporaryDirectory() as cache:
        out = []
        for _ in range(2):
            proc = subprocess.run(
                [sys.executable, "-c", CACHE_SCRIPT, cache, str(t1), str(chunk)],
                capture_output=True, text=True, timeout=900,
            )
            if proc.returncode:
                raise RuntimeError(proc.stderr[-2000:])
            imp, first = map(float, proc.stdout.split("TIMES")[1].split())
            out.append(dict(import_s=imp, first_sweep_s=first))
    return out


def main(
    *,
    smoke: bool = False,
    out=DEFAULT_OUT,
    n: int | None = None,
    t1: float | None = None,
    chunk_size: int | None = None,
    repeats: int | None = None,
    scipy_samples: int | None = None,
    accuracy_samples: int | None = None,
    layout_n: int | None = None,
    cache: bool | None = None,
) -> dict:
    """Run the benchmark; return the raw figures (also written to `out`)."""
    n = (8 if smoke else 1024) if n is None else n
    t1 = (0.5 if smoke else 10.0) if t1 is None else float(t1)
    chunk_size = (8 if smoke else 256) if chunk_size is None else chunk_size
    repeats = (1 if smoke else 3) if repeats is None else repeats
    scipy_samples = (1 if smoke else 3) if scipy_samples is None else scipy_samples
    accuracy_samples = (2 if smoke else 4) if accuracy_samples is None else accuracy_samples
    layout_n = (0 if smoke else 32) if layout_n is None else layout_n
    cache = (not smoke) if cache is None else cache
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    dt = 0.001
    n_t = int(round(t1 / dt)) + 1
    load = [list(os.getloadavg())]
    jax.block_until_ready(jnp.zeros(1) + 1)
    # The peak is measured before and after the sweeps and the larger kept: this machine's
    # speed drifts by ~20% within minutes, and a low peak would flatter the fractions.
    peak_before = gemm_peak(512 if smoke else 2048)

    base = jaxsbw.paper_params("dry")
    side = max(int(round(np.sqrt(n))), 1)
    V = np.linspace(5.0, 20.0, side)
    k2 = np.linspace(3000.0, 15000.0, -(-n // side))
    grid = {"V": V, "k2": k2}
    n = V.size * k2.size

    def run(method="auto", rows=None, **kw):
        spec = dict(grid=grid) if rows is None else dict(samples=rows)
        return lambda: jaxsbw.sweep(base, t1=t1, chunk_size=chunk_size, method=method, progress=False,
                                    rtol=RTOL, atol=ATOL, **spec, **kw)

    # 1. The sweep: glibc's default allocator first, then with freed buffers kept for reuse
    # (`keep_host_memory`, which `jaxsbw sweep` applies; it cannot be undone in a process).
    first, result = _timed(run())
    times = [_timed(run())[0] for _ in range(repeats)]
    kept = _sweep.keep_host_memory()
    kept_times = [_timed(run())[0] for _ in range(repeats)] if kept else times

    def row(ts):
        return dict(repeat_s=ts, median_s=statistics.median(ts), min_s=min(ts),
                    per_scenario_s=statistics.median(ts) / n, scenarios_per_s=n / statistics.median(ts))

    # ... and in a fresh process with one XLA CPU device per core.
    cores = every_core_run(side, t1, chunk_size, repeats) if V.size * k2.size == n and side == k2.size else None
    if cores is not None:
        same = max(float(np.nanmax(np.abs(np.asarray(cores["metrics"][k]) / np.asarray(result.metrics[k]) - 1)))
                   for k in COMPARED)
        cores = dict(devices=cores["devices"], first_s=cores["first_s"], ok=cores["ok"], max_rel_diff_to_one_device=same,
                     **row(cores["repeat_s"]))
    sweep_row = dict(
        n=n, first_s=first, compile_s=max(first - statistics.median(times), 0.0), **row(kept_times),
        default_allocator=row(times), kept_host_memory=kept, every_core=cores,
        paths={name: int(np.sum(result.path == i)) for i, name in enumerate(_sweep.PATH_NAMES)},
        ok=int(result.ok.sum()),
    )
    load.append(list(os.getloadavg()))

    # 2. Layouts on a subset (same scenarios for each).
    layouts = {}
    if layout_n:
        rows = {k: np.asarray(v)[:: max(n // layout_n, 1)][:layout_n] for k, v in result.params.items()}
        m = len(rows["V"])
        for name, method, kw in (
            ("exact", "exact", {}),
            ("batched Tsit5", "ode", {}),
            # Not "batched Kvaerno5": one implicit solve over a (chunk, 14) state factorises a
            # dense (14 chunk)^2 Jacobian every step (tried: minutes for 64 scenarios).
            ("vmap Kvaerno5", "ode_vmap", dict(solver=diffrax.Kvaerno5())),
            ("vmap Tsit5", "ode_vmap", {}),
        ):
            fn = lambda method=method, kw=kw: jaxsbw.sweep(  # noqa: E731
                base, samples=rows, t1=t1, chunk_size=m, method=method, progress=False, rtol=RTOL, atol=ATOL, **kw
            )
            f_s, r = _timed(fn)
            rep = _timed(fn)[0]
            layouts[name] = dict(n=m, first_s=f_s, repeat_s=rep, per_scenario_s=rep / m,
                                 compile_s=max(f_s - rep, 0.0), ok=int(r.ok.sum()),
                                 metrics={k: np.asarray(r.metrics[k]).tolist() for k in COMPARED})
        load.append(list(os.getloadavg()))

    # 3. scipy on the independent NumPy model, a sample of scenarios.
    bs = _bench_simulate()
    rng = np.random.default_rng(0)
    pick = sorted(rng.choice(n, size=min(max(scipy_samples, accuracy_samples), n), replace=False).tolist())
    ts = np.arange(n_t) * dt
    scipy_rows = []
    for i in pick:
        p = base.replace(V=float(result.params["V"][i]), k2=float(result.params["k2"][i]))
        model = bs.NumpyLoop(p)
        timed = len(scipy_rows) < scipy_samples
        t0 = time.perf_counter()
        sol = solve_ivp(model.rhs, (0.0, ts[-1]), np.zeros(14), method="RK45", t_eval=ts, rtol=RTOL, atol=ATOL)
        elapsed = time.perf_counter() - t0
        sig = model.signals(sol.y)
        d_ref = model.inputs(ts)[0]
        scipy_rows.append(dict(index=i, time_s=elapsed if timed else None, nfev=int(sol.nfev),
                               metrics=metrics_from_signals(p, sig["delta_fw"], sig["tau_e"], sig["x2"], d_ref)))
    scipy_times = [r["time_s"] for r in scipy_rows if r["time_s"] is not None]
    scipy_per = statistics.median(scipy_times)
    load.append(list(os.getloadavg()))

    # 4. Accuracy against a tight reference.
    acc = dict(jaxsbw={}, scipy={}, layouts={})
    for r in scipy_rows[:accuracy_samples]:
        i = r["index"]
        p = base.replace(V=float(result.params["V"][i]), k2=float(result.params["k2"][i]))
        ref_traj = jaxsbw.simulate(p, t1=t1, dt=dt, solver=diffrax.Dopri8(), rtol=REF_RTOL, atol=REF_ATOL)
        ref = metrics_from_signals(p, *(np.asarray(getattr(ref_traj, k)) for k in ("delta_fw", "tau_e", "x2",
                                                                                    "delta_ref")))
        mine = {k: float(result.metrics[k][i]) for k in COMPARED}
        for name, errs in (("jaxsbw", rel_errors(mine, ref)), ("scipy", rel_errors(r["metrics"], ref))):
            for k, e in errs.items():
                acc[name][k] = max(acc[name].get(k, 0.0), e)
    worst = {name: max(v.values()) for name, v in acc.items() if v}
    if layouts:
        # Layouts agree with the exact path (itself checked against the reference above).
        ex = layouts["exact"]["metrics"]
        for name, row in layouts.items():
            acc["layouts"][name] = max(
                float(np.nanmax(np.abs(np.asarray(row["metrics"][k]) / np.asarray(ex[k]) - 1))) for k in COMPARED
            )

    # 5. Roofline.
    peak_after = gemm_peak(512 if smoke else 2048)
    peak = {k: max(peak_before[k], peak_after[k]) for k in peak_after}
    flops = exact_flops(n_t)
    achieved = flops * sweep_row["scenarios_per_s"] / 1e9
    model_flops = stepped_flops(n_t)
    model_rate = model_flops * sweep_row["scenarios_per_s"] / 1e9
    achieved_default = flops * sweep_row["default_allocator"]["scenarios_per_s"] / 1e9
    achieved_cores = flops * cores["scenarios_per_s"] / 1e9 if cores else None
    roofline = dict(
        flops_per_scenario=flops, gemm_gflops=peak, gemm_gflops_before=peak_before, gemm_gflops_after=peak_after,
        achieved_gflops=achieved,
        roofline_scenarios_per_s=peak["jax"] * 1e9 / flops,
        fraction_of_jax_peak=achieved / peak["jax"], fraction_of_numpy_peak=achieved / peak["numpy"],
        achieved_gflops_default_allocator=achieved_default,
        fraction_of_jax_peak_default_allocator=achieved_default / peak["jax"],
        stepped_model_flops_per_scenario=model_flops, stepped_model_gflops=model_rate,
        stepped_model_fraction_of_jax_peak=model_rate / peak["jax"],
        stepped_model_roofline_scenarios_per_s=peak["jax"] * 1e9 / model_flops,
        achieved_gflops_every_core=achieved_cores,
        fraction_of_jax_peak_every_core=None if cores is None else achieved_cores / peak["jax"],
    )

    # 6. Compilation cache across processes.
    try:
        starts = cache_starts(t1, chunk_size) if cache else None
    except RuntimeError as e:  # a broken fresh process must not cost the figures above
        starts = dict(error=str(e).strip().splitlines()[-1])
    load.append(list(os.getloadavg()))

    results = dict(
        config=dict(smoke=smoke, n=n, t1=t1, dt=dt, chunk_size=chunk_size, rtol=RTOL, atol=ATOL, repeats=repeats,
                    machine=f"{platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, "
                            f"JAX on {jax.devices()[0].platform} x {len(jax.devices())}",
                    loadavg=load, versions=dict(jax=jax.__version__, diffrax=diffrax.__version__)),
        sweep=sweep_row,
        layouts=layouts,
        scipy=dict(per_scenario_s=scipy_per, times_s=scipy_times, nfev=[r["nfev"] for r in scipy_rows]),
        ratio_scipy_over_jaxsbw=scipy_per / sweep_row["per_scenario_s"],
        accuracy=dict(max_rel_error=acc, worst=worst, reference=f"Dopri8 rtol {REF_RTOL:g} atol {REF_ATOL:g}",
                      samples=[r["index"] for r in scipy_rows[:accuracy_samples]]),
        roofline=roofline,
        compilation_cache=starts,
    )
    write_text(out / "bench_sweep.json", json.dumps(results, indent=2, default=float) + "\n")
    table = markdown(results)
    print(table)
    write_text(out / "bench_sweep.md", table)
    return results


def _g(x, d=3):
    return "-" if x is None else f"{x:.{d}g}"


def markdown(r) -> str:
    c, s, rf = r["config"], r["sweep"], r["roofline"]
    acc = r["accuracy"]
    la = c["loadavg"]
    lines = [
        f"# sweep benchmark: {c['n']} scenarios x {c['t1']} s, chunk {c['chunk_size']}, rtol {c['rtol']:g}, "
        f"atol {c['atol']:g}",
        "",
        f"{c['machine']}; jax {c['versions']['jax']}, diffrax {c['versions']['diffrax']}; load average "
        + " -> ".join(f"{x[0]:.2f}" for x in la) + " (other work shares the cores).",
        "",
        "| what | per scenario | scenarios/s | ratio to scipy | max rel. error of metrics vs reference "
        "| compile (s) |",
        "|---|---|---|---|---|---|",
        f"| jaxsbw.sweep (auto: {s['paths']['exact']} exact, {s['paths']['ode']} batched ODE), freed buffers kept "
        f"| {s['per_scenario_s'] * 1e3:.3g} ms | {s['scenarios_per_s']:.4g} | **{r['ratio_scipy_over_jaxsbw']:.0f}x** "
        f"| {_g(acc['worst'].get('jaxsbw'), 2)} | {s['compile_s']:.2f} |",
        *([f"| jaxsbw.sweep on {s['every_core']['devices']} XLA CPU devices, freed buffers kept "
           f"| {s['every_core']['per_scenario_s'] * 1e3:.3g} ms | {s['every_core']['scenarios_per_s']:.4g} "
           f"| {r['scipy']['per_scenario_s'] / s['every_core']['per_scenario_s']:.0f}x "
           f"| {_g(acc['worst'].get('jaxsbw'), 2)} (equal to 1 device to {s['every_core']['max_rel_diff_to_one_device']:.0e}) "
           f"| {s['every_core']['first_s'] - s['every_core']['median_s']:.2f} |"] if s.get("every_core") else []),
        f"| jaxsbw.sweep, glibc's default allocator "
        f"| {s['default_allocator']['per_scenario_s'] * 1e3:.3g} ms | {s['default_allocator']['scenarios_per_s']:.4g} "
        f"| {r['scipy']['per_scenario_s'] / s['default_allocator']['per_scenario_s']:.0f}x "
        f"| {_g(acc['worst'].get('jaxsbw'), 2)} | - |",
        f"| scipy solve_ivp RK45, NumPy RHS, loop ({len(r['scipy']['times_s'])} timed) "
        f"| {r['scipy']['per_scenario_s'] * 1e3:.4g} ms | {1 / r['scipy']['per_scenario_s']:.3g} | 1x "
        f"| {_g(acc['worst'].get('scipy'), 2)} | - |",
    ]
    for name, row in r["layouts"].items():
        lines.append(
            f"| layout: {name} ({row['n']} scenarios) | {row['per_scenario_s'] * 1e3:.3g} ms "
            f"| {1 / row['per_scenario_s']:.4g} | {r['scipy']['per_scenario_s'] / row['per_scenario_s']:.0f}x "
            f"| vs exact {acc['max_rel_error']['layouts'][name]:.1e} | {row['compile_s']:.2f} |"
        )
    lines += [
        "",
        f"- sweep: first call {s['first_s']:.2f} s, repeated median {s['median_s']:.3f} s "
        f"(min {s['min_s']:.3f} s) for {s['n']} scenarios with freed buffers kept "
        f"(`keep_host_memory`: {s['kept_host_memory']}), {s['default_allocator']['median_s']:.3f} s "
        f"(min {s['default_allocator']['min_s']:.3f} s) with glibc's default allocator; {s['ok']} ok.",
        "- accuracy per metric (max rel. error over the sampled scenarios), jaxsbw: "
        + ", ".join(f"{k} {v:.1e}" for k, v in acc["max_rel_error"]["jaxsbw"].items())
        + "; scipy: " + ", ".join(f"{k} {v:.1e}" for k, v in acc["max_rel_error"]["scipy"].items()) + ".",
        f"- roofline as the issue defines it (flops per step of the discretised model, "
        f"{rf['stepped_model_flops_per_scenario'] / 1e6:.2f} Mflop per scenario, over the measured peak): "
        f"{rf['stepped_model_roofline_scenarios_per_s']:.3g} scenarios/s; the sweep reaches "
        f"**{100 * rf['stepped_model_fraction_of_jax_peak']:.0f}%** of it "
        f"({rf['stepped_model_gflops']:.1f} model GFLOP/s).",
        f"- hardware use: {rf['flops_per_scenario'] / 1e6:.2f} Mflop per scenario executed (exact path); float64 GEMM "
        f"{rf['gemm_gflops']['jax']:.0f} GFLOP/s (JAX), {rf['gemm_gflops']['numpy']:.0f} (NumPy); achieved "
        f"{rf['achieved_gflops']:.1f} GFLOP/s = **{100 * rf['fraction_of_jax_peak']:.0f}%** of the JAX peak "
        f"(roofline {rf['roofline_scenarios_per_s']:.3g} scenarios/s); with glibc's default allocator "
        f"{rf['achieved_gflops_default_allocator']:.1f} GFLOP/s = "
        f"{100 * rf['fraction_of_jax_peak_default_allocator']:.0f}%"
        + (f"; on one XLA CPU device per core {rf['achieved_gflops_every_core']:.1f} GFLOP/s = "
           f"{100 * rf['fraction_of_jax_peak_every_core']:.0f}%." if rf.get("achieved_gflops_every_core") else "."),
    ]
    if isinstance(r["compilation_cache"], dict):
        lines.append(f"- persistent compilation cache: not measured ({r['compilation_cache']['error']}).")
    elif r["compilation_cache"]:
        a, b = r["compilation_cache"]
        lines.append(
            f"- persistent compilation cache: first sweep call of a fresh process {a['first_sweep_s']:.2f} s "
            f"with an empty cache, {b['first_sweep_s']:.2f} s with a warm one (import {b['import_s']:.2f} s)."
        )
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--smoke", action="store_true", help="8 scenarios of 0.5 s, no layouts, no cache runs")
    parser.add_argument("--out", default=str(DEFAULT_OUT))
    parser.add_argument("--n", type=int, default=None, help="scenarios (default 1024)")
    parser.add_argument("--t1", type=float, default=None, help="simulated time (s), default 10")
    parser.add_argument("--chunk-size", type=int, default=None)
    parser.add_argument("--repeats", type=int, default=None)
    parser.add_argument("--scipy-samples", type=int, default=None)
    parser.add_argument("--layout-n", type=int, default=None, help="scenarios for the layout comparison (0: skip)")
    parser.add_argument("--no-cache", action="store_true", help="skip the two-process compilation-cache run")
    a = parser.parse_args()
    main(smoke=a.smoke, out=a.out, n=a.n, t1=a.t1, chunk_size=a.chunk_size, repeats=a.repeats,
         scipy_samples=a.scipy_samples, layout_n=a.layout_n, cache=False if a.no_cache else None)
