"""`jaxsbw` against its strongest peers (`experiments/fast_peers.py`), side by side in one run.

1. **Saturating sine sweep**: `n` (256) scenarios of `t1` (10 s), V 6-34 m/s, k2 and Caf drawn
   at random (seed 0), many at the 100 V limit. `jaxsbw.sweep` with its defaults; the Numba
   loop of the same exact discretisation (loop alone and with its scipy discretisation); the
   NumPy loop at its best and `peers.NumpySampledSweep`; scipy `solve_ivp` (RK45 and LSODA, rtol
   1e-6, atol 1e-9) with the lean right-hand side and the one of `peers.ContinuousLoop`, on a
   few scenarios, extrapolated per scenario. The peers' metrics against jaxsbw's.
2. **Brush tire**: `brush_n` (64) step steers of 5 s, V 8-30 m/s, handwheel 0.3-1.5 rad (seed 1):
   `jaxsbw.sweep` against the Numba ETDRK4 loop; both against the adaptive reference (Dopri8,
   rtol 1e-10) on two scenarios over 1 s.
3. **Gradient in every float leaf of `Params`**: `eqx.filter_grad` of a 10-s loss (the mean
   square feedback torque at 18 m/s, `simulate`) as a multiple of the forward run, against
   central differences on the Numba loop (all 2 x 48 + 1 runs as one batch).
4. **Fraction of the float64 rate**: the flops each loop executes per step (counted in
   `fast_peers.py`; the engine's as in `bench_sweep.py`) over its time, over a NumPy float64
   matrix product's rate measured in the same run (before and after).

    .venv/bin/python experiments/bench_peers.py [--smoke] [--out DIR] [--repeats 3] [--docs]

`--docs` rewrites the speed tables of README.md and docs/engine.md (the blocks between
`DOCS_BEGIN` and `DOCS_END`) from the run: the one command that regenerates them, about
5.4 minutes at load average 14 on the 2-core machine (compilation included).
"""

import argparse
import json
import os
import platform
import time
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from _load import sibling
from scipy.integrate import solve_ivp

import jaxsbw
from jaxsbw._model.params import numeric_names

HERE = Path(__file__).resolve().parent
DEFAULT_OUT = Path("results/bench_peers")
ENGINE_FLOPS_PER_STEP = 2 * 9 * 10 + 2 * 4 * 6 + 2 * 6 + 20 + 40  # as experiments/bench_sweep.py counts it


fp = sibling("fast_peers")
peers = fp.peers


def _time(fn, repeats):
    """(first call s, best of `repeats` later calls s, last result)."""
    start = time.perf_counter()
    out = fn()
    first = time.perf_counter() - start
    best = first if repeats == 0 else np.inf
    for _ in range(repeats):
        start = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - start)
    return first, best, out


def _interleaved(fns, repeats):
    """`{name: (first call s, best of `repeats` later calls s, last result)}`, the later calls
    taken in turn (one of each per round), so that the machine's drift and the other work on
    it hit every side alike."""
    first, best, out = {}, {k: np.inf for k in fns}, {}
    for k, fn in fns.items():
        start = time.perf_counter()
        out[k] = fn()
        first[k] = time.perf_counter() - start
    for _ in range(repeats):
        for k, fn in fns.items():
            start = time.perf_counter()
            out[k] = fn()
            best[k] = min(best[k], time.perf_counter() - start)
    return {k: (first[k], first[k] if repeats == 0 else best[k], out[k]) for k in fns}


def gemm_gflops(size, repeats=5):
    a = np.random.default_rng(0).random((size, size))
    a @ a
    best = min(_time(lambda: a @ a, 0)[0] for _ in range(repeats))
    return 2 * size**3 / best / 1e9


def _rel(values, reference):
    """The largest relative difference over the metrics both sides compute."""
    out = {}
    for k in (k for k in values if k in reference):
        v, r = np.asarray(values[k]), np.asarray(reference[k])
        out[k] = float(np.max(np.abs(v - r) / np.where(r != 0, np.abs(r), 1.0)))
    return max(out.values())


def sine_set(n, seed=0):
    rng = np.random.default_rng(seed)
    base = jaxsbw.paper_params("dry")
    samples = dict(V=np.linspace(6.0, 34.0, n), k2=rng.uniform(5e3, 2e4, n), Caf=base.Caf * rng.uniform(0.7, 1.3, n))
    return base, samples


def brush_set(n, seed=1, t0=0.5):
    rng = np.random.default_rng(seed)
    base = jaxsbw.paper_params("dry", tire="brush", steer_input="step", steer_t0=t0)
    return base, dict(V=np.linspace(8.0, 30.0, n), steer_amp=rng.uniform(0.3, 1.5, n))


def rows(base, samples):
    n = len(next(iter(samples.values())))
    return [base.replace(**{k: float(v[i]) for k, v in samples.items()}) for i in range(n)]


def scipy_runs(params_list, t1, rhs_of, method):
    """Seconds per scenario and right-hand-side calls of `solve_ivp` on each scenario."""
    out = []
    for p in params_list:
        ts = np.arange(fp.n_samples(t1, p.ctrl_period)) * p.ctrl_period
        start = time.perf_counter()
        sol = solve_ivp(rhs_of(p), (0.0, ts[-1]), np.zeros(14), method=method, t_eval=ts, rtol=1e-6, atol=1e-9)
        out.append((time.perf_counter() - start, int(sol.nfev)))
        if not sol.success:
            raise RuntimeError(sol.message)
    return float(np.mean([s for s, _ in out])), int(np.mean([f for _, f in out]))


def rhs_cost(params, calls):
    """Microseconds a call of each right-hand side; their largest relative difference."""
    lean, plain = fp.lean_rhs(params), peers.ContinuousLoop(params).rhs
    y = np.random.default_rng(2).normal(size=14) * 1e-3
    out = {}
    for name, f in (("lean", lean), ("peers", plain)):
        start = time.perf_counter()
        for _ in range(calls):
            f(0.37, y)
        out[name] = (time.perf_counter() - start) / calls * 1e6
    out["max_rel_diff"] = float(np.max(np.abs(lean(0.37, y) - plain(0.37, y))) / np.max(np.abs(plain(0.37, y))))
    return out


def gradient(t1, repeats):
    """`eqx.filter_grad` over every float leaf of `Params` against central differences of the
    Numba loop, and their costs over one forward run."""
    p0 = jaxsbw.paper_params("dry", V=18.0)

    def loss(p):
        return jnp.mean(jaxsbw.simulate(p, t1=t1).feedback_torque ** 2)

    fwd = eqx.filter_jit(loss)
    grad = eqx.filter_jit(eqx.filter_grad(loss))
    timed = _interleaved(dict(fwd=lambda: fwd(p0).block_until_ready(), grad=lambda: jax.block_until_ready(grad(p0))),
                         repeats)
    (fwd_first, fwd_s, value), (grad_first, grad_s, g) = timed["fwd"], timed["grad"]
    # Every float leaf of Params but those at zero (switched-off features such as the fade-in
    # and the relaxation lengths, whose loss is not defined on both sides).
    names = [n for n in numeric_names() if float(getattr(p0, n)) != 0.0]
    # Central differences: all 2 x len(names) + 1 runs of the Numba loop as one batch.
    h = {n: 1e-5 * abs(float(getattr(p0, n))) for n in names}
    batch = [p0]
    for n in names:
        x = float(getattr(p0, n))
        batch += [p0.replace(**{n: x + h[n]}), p0.replace(**{n: x - h[n]})]

    def numba_fd():
        d = fp.discretise(batch)
        m = fp.numba_linear(d, t1)["rms_feedback_torque"] ** 2
        return d, m

    fp.numba_linear(fp.discretise(batch[:2]), 0.01)  # compile
    start = time.perf_counter()
    d, ms = numba_fd()
    fd_total = time.perf_counter() - start
    start = time.perf_counter()
    for _ in range(max(1, repeats)):
        fp.numba_linear(d, t1)
    fd_loop = (time.perf_counter() - start) / max(1, repeats)
    start = time.perf_counter()
    fp.numba_linear(fp.discretise(batch[:1]), t1)
    one_numba = time.perf_counter() - start
    fd = {n: (ms[1 + 2 * i] - ms[2 + 2 * i]) / (2 * h[n]) for i, n in enumerate(names)}
    ad = {n: float(getattr(g, n)) for n in names}
    scale = max(abs(v) * abs(float(getattr(p0, n))) for n, v in ad.items())  # d loss / d ln x
    worst = max(abs(ad[n] - fd[n]) * abs(float(getattr(p0, n))) / scale for n in names)
    return dict(t1=t1, leaves=len(names), loss=float(value), forward_s=fwd_s, forward_first_s=fwd_first, grad_s=grad_s,
                grad_first_s=grad_first, grad_over_forward=grad_s / fwd_s, numba_fd_runs=len(batch),
                numba_fd_total_s=fd_total, numba_fd_loop_s=fd_loop, numba_one_run_s=one_numba,
                numba_fd_over_jax_forward=fd_total / fwd_s, jax_grad_gain_over_fd=fd_total / grad_s,
                jax_grad_gain_over_fd_loop=fd_loop / grad_s,
                max_diff_over_largest_log_derivative=worst, numba_loss=float(ms[0]),
                loss_rel_diff=abs(float(ms[0]) - float(value)) / float(value))


def main(*, smoke=False, out=DEFAULT_OUT, n=None, brush_n=None, repeats=None, scipy_n=None, docs=False, t1=None,
         brush_t1=None):
    n = (8 if smoke else 256) if n is None else n
    brush_n = (4 if smoke else 64) if brush_n is None else brush_n
    t1 = (0.5 if smoke else 10.0) if t1 is None else float(t1)
    brush_t1 = (0.5 if smoke else 5.0) if brush_t1 is None else float(brush_t1)
    repeats = (1 if smoke else 3) if repeats is None else repeats
    scipy_n = (1 if smoke else 2) if scipy_n is None else scipy_n
    scipy_t1 = 0.2 if smoke else t1
    out = Path(out)
    load = [os.getloadavg()[0]]
    jax.block_until_ready(jnp.zeros(1) + 1)
    gemm = [gemm_gflops(384 if smoke else 2048)]

    # 1. The saturating sine sweep.
    base, samples = sine_set(n)
    params = rows(base, samples)
    disc_first, disc_s, d = _time(lambda: fp.discretise(params), 0 if smoke else 1)
    timed = _interleaved(dict(jaxsbw=lambda: jaxsbw.sweep(base, samples=samples, t1=t1, progress=False),
                              numba=lambda: fp.numba_linear(d, t1)), repeats)
    (first, best, res), (nb_first, nb_s, nb) = timed["jaxsbw"], timed["numba"]
    at_limit = int(np.sum(res.metrics["peak_motor_voltage"] >= base.v_max * (1 - 1e-12)))
    steps = fp.n_samples(t1, base.ctrl_period) - 1
    jax_row = dict(per_scenario_s=best / n, compile_s=first - best, at_limit=at_limit, ok=int(res.ok.sum()))
    numba_row = dict(per_scenario_s=nb_s / n, with_discretisation_per_scenario_s=(nb_s + disc_s) / n,
                     discretisation_per_scenario_s=disc_s / n, compile_s=nb_first - nb_s,
                     max_rel_diff_to_jaxsbw=_rel(nb, res.metrics),
                     flops_per_step=fp.LINEAR_FLOPS_PER_STEP)
    load.append(os.getloadavg()[0])
    loop = fp.NumpyLoop(d)
    _, np_s, npm = _time(lambda: loop.run(t1), 0)
    numpy_row = dict(per_scenario_s=np_s / n, max_rel_diff_to_jaxsbw=_rel(npm, res.metrics))
    old = peers.NumpySampledSweep(params)
    _, old_s, oldm = _time(lambda: old.run(steps + 1), 0)
    numpy_old_row = dict(per_scenario_s=old_s / n, max_rel_diff_to_jaxsbw=_rel(oldm, res.metrics))
    load.append(os.getloadavg()[0])
    pick = [params[i] for i in np.unique(np.linspace(0, n - 1, scipy_n).round().astype(int))]
    scipy_rows = {}
    for label, rhs_of in (("lean", fp.lean_rhs), ("peers", lambda p: peers.ContinuousLoop(p).rhs)):
        for method in ("RK45", "LSODA"):
            if label == "peers" and method == "LSODA" and not smoke:
                continue  # the peers' RK45 alone gives the ratio of the two right-hand sides
            s, nfev = scipy_runs(pick[:1] if label == "peers" else pick, scipy_t1, rhs_of, method)
            scipy_rows[f"{label} {method}"] = dict(per_scenario_s=s * t1 / scipy_t1, nfev=nfev)
    rhs = rhs_cost(params[n // 2], 300 if smoke else 3000)
    load.append(os.getloadavg()[0])

    # 2. The brush tire.
    bbase, bsamples = brush_set(brush_n, t0=0.1 if smoke else 0.5)
    bparams = rows(bbase, bsamples)
    _, bdisc_s, bd = _time(lambda: fp.brush_discretise(bparams), 0)
    timed = _interleaved(dict(jaxsbw=lambda: jaxsbw.sweep(bbase, samples=bsamples, t1=brush_t1, progress=False),
                              numba=lambda: fp.numba_brush(bd, brush_t1)), repeats)
    (bfirst, bbest, bres), (bnb_first, bnb_s, bnb) = timed["jaxsbw"], timed["numba"]
    ref_idx = [0, brush_n - 1]
    ref_t1 = min(1.0, brush_t1)  # the step at 0.5 s (0.1 s in the smoke run) and its transient
    import diffrax

    ref_samples = {k: v[ref_idx] for k, v in bsamples.items()}
    ref = jaxsbw.sweep(bbase, samples=ref_samples, t1=ref_t1, progress=False, integrator=jaxsbw.Adaptive(
                       solver=diffrax.Dopri8(), rtol=1e-10, atol=1e-12))
    eng_short = jaxsbw.sweep(bbase, samples=ref_samples, t1=ref_t1, progress=False)
    nb_short = fp.numba_brush(fp.brush_discretise(rows(bbase, ref_samples)), ref_t1)
    brush_row = dict(n=brush_n, ok=int(bres.ok.sum()), jaxsbw_per_scenario_s=bbest / brush_n,
                     jaxsbw_compile_s=bfirst - bbest, numba_per_scenario_s=bnb_s / brush_n,
                     numba_with_discretisation_per_scenario_s=(bnb_s + bdisc_s) / brush_n,
                     numba_compile_s=bnb_first - bnb_s, numba_rel_diff_to_jaxsbw=_rel(bnb, bres.metrics),
                     numba_rel_to_adaptive=_rel(nb_short, ref.metrics),
                     jaxsbw_rel_to_adaptive=_rel(eng_short.metrics, ref.metrics),
                     flops_per_step=fp.BRUSH_FLOPS_PER_STEP)
    load.append(os.getloadavg()[0])

    # 3. The gradient.
    grad = gradient(0.2 if smoke else t1, repeats)
    load.append(os.getloadavg()[0])
    gemm.append(gemm_gflops(384 if smoke else 2048))
    peak = max(gemm)
    flops = dict(
        peak_gflops=peak, gemm_gflops=gemm,
        jaxsbw_gflops=ENGINE_FLOPS_PER_STEP * steps / jax_row["per_scenario_s"] / 1e9,
        numba_gflops=fp.LINEAR_FLOPS_PER_STEP * steps / numba_row["per_scenario_s"] / 1e9,
        numba_brush_gflops=fp.BRUSH_FLOPS_PER_STEP * (fp.n_samples(brush_t1, bbase.ctrl_period) - 1)
        / brush_row["numba_per_scenario_s"] / 1e9,
    )
    results = dict(
        config=dict(date=time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()), smoke=smoke, n=n, brush_n=brush_n, t1=t1, brush_t1=brush_t1, repeats=repeats,
                    scipy_scenarios=len(pick), scipy_t1=scipy_t1, machine=_machine(), loadavg=load,
                    numba_threads=fp.numba.get_num_threads(),
                    versions=dict(jax=jax.__version__, numba=fp.numba.__version__, numpy=np.__version__)),
        sine=dict(jaxsbw=jax_row, numba=numba_row, numpy=numpy_row, numpy_peers=numpy_old_row, scipy=scipy_rows,
                  rhs_us=rhs),
        brush=brush_row, gradient=grad, flops=flops,
    )
    out.mkdir(parents=True, exist_ok=True)
    (out / "bench_peers.json").write_text(json.dumps(results, indent=2, default=float) + "\n")
    table = markdown(results)
    (out / "bench_peers.md").write_text(table)
    print(table)
    if docs:
        update_docs(results)
    return results


DOCS_BEGIN = "<!-- written by `experiments/bench_peers.py --docs`; edit that script, not this block -->"
DOCS_END = "<!-- end of the block bench_peers.py writes -->"


def _measured_line(r) -> str:
    c = r["config"]
    return (f"Measured {c['date']} on {c['machine']} (jax {c['versions']['jax']}, numba {c['versions']['numba']}), "
            f"load average " + " -> ".join(f"{x:.1f}" for x in c["loadavg"]) + f" (other work on the machine "
            f"raises every time; the ratios are taken within the run, each side the best of {c['repeats']} calls "
            f"taken in turn).")


def readme_block(r) -> str:
    """The README's speed table against the strongest peers, from `main`'s results."""
    c, s, b, g = r["config"], r["sine"], r["brush"], r["gradient"]
    ms = lambda x: f"{x * 1e3:.3g} ms"  # noqa: E731
    j = s["jaxsbw"]["per_scenario_s"]
    lean = s["scipy"]["lean RK45"]
    return "\n".join([
        _measured_line(r),
        "",
        "| what | per scenario | peer's time over jaxsbw's |",
        "|---|---|---|",
        f"| `jaxsbw.sweep`, {c['n']} sine scenarios of {c['t1']:g} s, V 6-34 m/s, k2 and Caf at random "
        f"({s['jaxsbw']['at_limit']} at the voltage limit) | {ms(j)} | |",
        f"| Numba loop of the same discretisation (the loop; metrics equal to "
        f"{s['numba']['max_rel_diff_to_jaxsbw']:.0e}) | {ms(s['numba']['per_scenario_s'])} "
        f"| **{s['numba']['per_scenario_s'] / j:.2f}x** |",
        f"| NumPy loop at its best (one `einsum` a block a step) | {ms(s['numpy']['per_scenario_s'])} "
        f"| {s['numpy']['per_scenario_s'] / j:.1f}x |",
        f"| scipy `solve_ivp` RK45, lean right-hand side ({c['scipy_scenarios']} scenarios) "
        f"| {lean['per_scenario_s']:.3g} s | {lean['per_scenario_s'] / j:.0f}x |",
        f"| `jaxsbw.sweep`, {c['brush_n']} brush-tire step steers of {c['brush_t1']:g} s "
        f"| {ms(b['jaxsbw_per_scenario_s'])} | |",
        f"| Numba ETDRK4 loop, brush tire (metrics equal to {b['numba_rel_diff_to_jaxsbw']:.0e}) "
        f"| {ms(b['numba_per_scenario_s'])} | **{b['numba_per_scenario_s'] / b['jaxsbw_per_scenario_s']:.2f}x** |",
        f"| gradient in all {g['leaves']} nonzero float parameters of a {g['t1']:g}-s loss, `eqx.filter_grad` "
        f"| {g['grad_over_forward']:.1f} forward runs | |",
        f"| same by central differences on the Numba loop ({g['numba_fd_runs']} runs, one batch) "
        f"| {g['numba_fd_over_jax_forward']:.1f} forward runs | **{g['jax_grad_gain_over_fd']:.2f}x** |",
    ])


def engine_block(r) -> str:
    """docs/engine.md's table of every peer and its gradient table, from `main`'s results."""
    g = r["gradient"]
    ms = lambda x: f"{x * 1e3:.3g} ms"  # noqa: E731
    table = markdown(r).split("\n", 4)[4]  # without the title and the machine line (in `_measured_line`)
    return "\n".join([
        _measured_line(r),
        "",
        table.rstrip("\n"),
        "",
        f"| gradient in every nonzero float leaf ({g['leaves']}), {g['t1']:g}-s loss | time | over one jaxsbw forward run |",
        "|---|---|---|",
        f"| jaxsbw forward run (`simulate`, jitted) | {ms(g['forward_s'])} | 1 |",
        f"| `eqx.filter_grad` (the discrete adjoint) | {ms(g['grad_s'])} | {g['grad_over_forward']:.1f} |",
        f"| central differences, Numba loop, {g['numba_fd_runs']} runs in one batch (discretisation included) "
        f"| {ms(g['numba_fd_total_s'])} | {g['numba_fd_over_jax_forward']:.1f} |",
        f"| same, the Numba loop alone | {ms(g['numba_fd_loop_s'])} | {g['numba_fd_loop_s'] / g['forward_s']:.1f} |",
    ])


def update_docs(r, root=HERE.parent):
    """Replace the blocks between `DOCS_BEGIN` and `DOCS_END` in README.md and docs/engine.md."""
    for path, block in ((root / "README.md", readme_block(r)), (root / "docs" / "engine.md", engine_block(r))):
        text = path.read_text()
        if text.count(DOCS_BEGIN) != 1 or text.count(DOCS_END) != 1:
            raise RuntimeError(f"{path}: expected one block between {DOCS_BEGIN!r} and {DOCS_END!r}")
        head, rest = text.split(DOCS_BEGIN)
        _, tail = rest.split(DOCS_END)
        path.write_text(f"{head}{DOCS_BEGIN}\n{block}\n{DOCS_END}{tail}")
        print(f"wrote {path}")


def _machine():
    name = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                name = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return f"{name}, {len(os.sched_getaffinity(0))} cores"


def markdown(r) -> str:
    c, s, b, g, f = r["config"], r["sine"], r["brush"], r["gradient"], r["flops"]
    ms = lambda x: f"{x * 1e3:.3g} ms"  # noqa: E731
    j = s["jaxsbw"]["per_scenario_s"]
    pct = lambda gf: f"{100 * gf / f['peak_gflops']:.1f}%"  # noqa: E731
    lines = [
        f"# jaxsbw against its strongest peers: {c['n']} saturating sine scenarios of {c['t1']} s, "
        f"{c['brush_n']} brush-tire step steers of {c['brush_t1']} s",
        "",
        f"{c['machine']}; jax {c['versions']['jax']}, numba {c['versions']['numba']} ({c['numba_threads']} threads); "
        f"load average " + " -> ".join(f"{x:.2f}" for x in c["loadavg"]) + f"; best of {c['repeats']}.",
        "",
        "| what | per scenario | jaxsbw's advantage | metrics vs jaxsbw | float64 rate |",
        "|---|---|---|---|---|",
        f"| `jaxsbw.sweep`, defaults ({s['jaxsbw']['at_limit']}/{c['n']} at the voltage limit) | {ms(j)} | 1x | - "
        f"| {pct(f['jaxsbw_gflops'])} |",
        f"| Numba loop, same discretisation, `prange` over scenarios | {ms(s['numba']['per_scenario_s'])} "
        f"| {s['numba']['per_scenario_s'] / j:.2f}x | {s['numba']['max_rel_diff_to_jaxsbw']:.1e} "
        f"| {pct(f['numba_gflops'])} |",
        f"| same, with its scipy discretisation | {ms(s['numba']['with_discretisation_per_scenario_s'])} "
        f"| {s['numba']['with_discretisation_per_scenario_s'] / j:.2f}x | | |",
        f"| NumPy loop at its best (scenarios last, one `einsum` a block, gain rows) | {ms(s['numpy']['per_scenario_s'])} "
        f"| {s['numpy']['per_scenario_s'] / j:.1f}x | {s['numpy']['max_rel_diff_to_jaxsbw']:.1e} | |",
        f"| NumPy, `peers.NumpySampledSweep` (one einsum a step) | {ms(s['numpy_peers']['per_scenario_s'])} "
        f"| {s['numpy_peers']['per_scenario_s'] / j:.1f}x | {s['numpy_peers']['max_rel_diff_to_jaxsbw']:.1e} | |",
    ]
    for name, row in s["scipy"].items():
        lines.append(f"| scipy `solve_ivp` {name.split()[1]}, {name.split()[0]} right-hand side (continuous loop, "
                     f"{1 if name.startswith('peers') else c['scipy_scenarios']} scenario(s), {row['nfev']} calls) "
                     f"| {ms(row['per_scenario_s'])} | {row['per_scenario_s'] / j:.0f}x | other model | |")
    lines += [
        f"| `jaxsbw.sweep`, brush tire, defaults ({b['ok']}/{b['n']} ok) | {ms(b['jaxsbw_per_scenario_s'])} | 1x "
        f"| - | |",
        f"| Numba ETDRK4 loop, brush tire | {ms(b['numba_per_scenario_s'])} "
        f"| {b['numba_per_scenario_s'] / b['jaxsbw_per_scenario_s']:.2f}x | {b['numba_rel_diff_to_jaxsbw']:.1e} "
        f"| {pct(f['numba_brush_gflops'])} |",
        "",
        f"- Right-hand side per call: lean {s['rhs_us']['lean']:.1f} us, `peers.ContinuousLoop` "
        f"{s['rhs_us']['peers']:.1f} us (same values to {s['rhs_us']['max_rel_diff']:.0e}).",
        f"- Brush tire against the adaptive reference (Dopri8, rtol 1e-10, 2 scenarios, 1 s), largest relative "
        f"error of a metric: Numba {b['numba_rel_to_adaptive']:.1e}, jaxsbw {b['jaxsbw_rel_to_adaptive']:.1e}.",
        f"- Compilation: jaxsbw sine {s['jaxsbw']['compile_s']:.1f} s, brush {b['jaxsbw_compile_s']:.1f} s; Numba "
        f"sine {s['numba']['compile_s']:.1f} s, brush {b['numba_compile_s']:.1f} s. Numba's discretisation "
        f"(scipy `expm` per scenario): {ms(s['numba']['discretisation_per_scenario_s'])} a scenario.",
        f"- Gradient in all {g['leaves']} float leaves of `Params` (`eqx.filter_grad`, mean square feedback torque, "
        f"18 m/s, {c['t1'] if not c['smoke'] else 0.2} s): {g['grad_over_forward']:.1f}x the forward run "
        f"({ms(g['forward_s'])}). Central differences on the Numba loop ({g['numba_fd_runs']} runs in one batch, "
        f"discretisation included): {ms(g['numba_fd_total_s'])} = {g['numba_fd_over_jax_forward']:.1f} jaxsbw "
        f"forward runs, the Numba loop alone {ms(g['numba_fd_loop_s'])}; jaxsbw's gradient is "
        f"{g['jax_grad_gain_over_fd']:.2f}x faster than the first, {g['jax_grad_gain_over_fd_loop']:.2f}x than the "
        f"second. Largest difference of a "
        f"log-derivative, over the largest: {g['max_diff_over_largest_log_derivative']:.1e}.",
        f"- float64 rate: NumPy matrix product {f['peak_gflops']:.0f} GFLOP/s (best of before and after: "
        + ", ".join(f"{x:.0f}" for x in f["gemm_gflops"]) + f"); flops executed a step: jaxsbw "
        f"{ENGINE_FLOPS_PER_STEP}, Numba {s['numba']['flops_per_step']}, Numba brush {b['flops_per_step']}.",
    ]
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--smoke", action="store_true", help="8 and 4 scenarios of 0.5 s, one repeat")
    parser.add_argument("--out", default=str(DEFAULT_OUT))
    parser.add_argument("--n", type=int, default=None)
    parser.add_argument("--brush-n", type=int, default=None)
    parser.add_argument("--repeats", type=int, default=None)
    parser.add_argument("--scipy-n", type=int, default=None)
    parser.add_argument("--t1", type=float, default=None, help="the sine sweep's simulated time (s), default 10")
    parser.add_argument("--brush-t1", type=float, default=None, help="the brush sweep's simulated time (s), default 5")
    parser.add_argument("--docs", action="store_true",
                        help="also rewrite the speed tables of README.md and docs/engine.md from this run")
    a = parser.parse_args()
    if a.docs and a.smoke:
        parser.error("--docs writes the full run's figures; leave out --smoke")
    main(smoke=a.smoke, out=a.out, n=a.n, brush_n=a.brush_n, repeats=a.repeats, scipy_n=a.scipy_n, docs=a.docs, t1=a.t1,
         brush_t1=a.brush_t1)
