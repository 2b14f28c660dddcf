"""Benchmark `jaxsbw.simulate_surfaces` against scipy and compare diffrax solvers.

One run, on whatever CPU it is started on, measures:

1. wall time of the first (compiling) and of repeated `jaxsbw.simulate_surfaces` calls (the
   three surfaces, vmapped) and of `jaxsbw.simulate(paper_params("dry"))`;
2. the same three scenarios with `scipy.integrate.solve_ivp` (RK45, same tolerances, same
   1 kHz `t_eval` grid) on a NumPy right-hand side written here by hand from MODEL.md, so that
   the agreement check compares two independent implementations of one model;
3. the scipy / jaxsbw time ratio and solver step counts;
4. diffrax solvers (Tsit5, Dopri5, Dopri8, Kvaerno5) by time, compile time, steps and error
   against a tight-tolerance reference, itself cross-checked with a second solver.

It prints Markdown tables and writes them (`bench_simulate.md`) plus the raw figures
(`bench_simulate.json`) to `--out`. `--smoke` runs a 0.5-s version in a few seconds.

    .venv/bin/python experiments/bench_simulate.py [--smoke] [--out DIR]
"""

import argparse
import json
import os
import platform
import statistics
import subprocess
import tempfile
import time
from pathlib import Path

import diffrax
import jax
import jax.numpy as jnp
import numpy as np
import scipy
from scipy.integrate import RK45, solve_ivp

import jaxsbw
from jaxsbw import SURFACES, paper_params

DEFAULT_OUT = Path("results/bench_simulate")
RTOL, ATOL = 1e-6, 1e-9
# The reference must be far tighter than the tolerances compared. Dopri8 reaches these in
# fewer steps than Tsit5 needs for 1e-6; the same tolerances with Tsit5 (another explicit
# method) and Kvaerno5 (an implicit one, whose Newton iterations add their own error) bound
# the reference's own error.
REF_RTOL, REF_ATOL = 1e-10, 1e-13
SIGNALS = ("delta_fw", "tau_e", "x2")
CLIPPED_V_MAX = 70.0  # V; the default peaks at 94 V: the clip acts on part of the run (50 V: all)

SOLVERS = {
    "tsit5": diffrax.Tsit5,
    "dopri5": diffrax.Dopri5,
    "dopri8": diffrax.Dopri8,
    "kvaerno5": diffrax.Kvaerno5,
}
DEFAULT_SOLVER = "tsit5"  # what jaxsbw uses when solver=None


# --------------------------------------------------------------------------------------------
# Independent NumPy model (MODEL.md sections 1-3, the controller of jaxsbw/_controller.py and
# the sine inputs of jaxsbw/_inputs.py). Only parameter *values* come from jaxsbw.
# --------------------------------------------------------------------------------------------


class NumpyLoop:
    """The 14-state closed loop as `dy/dt = A y + b_v clip(k.y + v_ref(t)) + exogenous(t)`.

    State order as jaxsbw.STATE_NAMES: actuator (0-6), bicycle (7-8), quarter car (9-12),
    controller error integral (13). Everything is linear except the voltage clip.
    """

    def __init__(self, params):
        if params.steer_input != "sine" or params.road_input != "sine":
            raise ValueError("the NumPy model implements only the default sine steering and road")
        p = {name: float(getattr(params, name)) for name in jaxsbw.Params.describe()}
        self.p = p
        A = np.zeros((14, 14))
        # Actuator, Eqs. (3)-(9): bond-graph flows written out state by state.
        Rwa, Lwa, Kwm, Jwm, Bwm, Cwm = (p[k] for k in ("Rwa", "Lwa", "Kwm", "Jwm", "Bwm", "Cwm"))
        Gmr, Mr, Br, Gr, Ctr, Jt, Bt = (p[k] for k in ("Gmr", "Mr", "Br", "Gr", "Ctr", "Jt", "Bt"))
        A[0, 0], A[0, 1] = -Rwa / Lwa, -Kwm / Jwm
        A[1, 0], A[1, 1], A[1, 2] = Kwm / Lwa, -Bwm / Jwm, -1 / Cwm
        A[2, 1], A[2, 3] = 1 / Jwm, -1 / (Gmr * Mr)
        A[3, 2], A[3, 3], A[3, 4] = 1 / (Gmr * Cwm), -Br / Mr, -Gr / Ctr
        A[4, 3], A[4, 5] = Gr / Mr, -1 / Jt
        A[5, 4], A[5, 5] = 1 / Ctr, -Bt / Jt
        A[6, 5] = 1 / Jt
        # Bicycle, Eqs. (17)-(23), built from the slip-angle rows rather than a closed form,
        # so a slip in either would not be copied from jaxsbw/_bicycle.py.
        V, lf, lr = p["V"], p["lf"], p["lr"]
        alpha_f = np.zeros(14)
        alpha_f[[6, 7, 8]] = 1.0, -1.0, -lf / V
        alpha_r = np.zeros(14)
        alpha_r[[7, 8]] = -1.0, lr / V
        Fyf, Fyr = p["Caf"] * alpha_f, p["Car"] * alpha_r
        A[7] = (Fyf + Fyr) / (p["m"] * V)
        A[7, 8] -= 1.0
        A[8] = (lf * Fyf - lr * Fyr) / p["Iz"]
        # Aligning moment, Eq. (31), loads the wheel (Eq. 8 with the road torque of Eq. 13).
        self.tau_row = p["Cf"] * (p["tp"] + p["tm"]) * alpha_f
        A[5] -= self.tau_row
        # Quarter car, Eqs. (32)-(33).
        m1, m2, k1, k2, b1, b2 = (p[k] for k in ("m1", "m2", "k1", "k2", "b1", "b2"))
        A[9, 10] = 1.0
        A[10, [9, 10, 11, 12]] = -k1 / m1, -b1 / m1, k1 / m1, b1 / m1
        A[11, 12] = 1.0
        A[12, [9, 10, 11, 12]] = k1 / m2, b1 / m2, -(k1 + k2) / m2, -(b1 + b2) / m2
        self.b_w, self.b_dw = k2 / m2, b2 / m2  # road height and rate, into row 12
        # Controller: back-EMF feed-forward of the reference rate plus PID on delta_fw.
        A[13, 6] = -1.0  # d(error integral)/dt = delta_ref - delta_fw
        self.k_row = np.zeros(14)
        self.k_row[[5, 6, 13]] = -p["ctrl_kd"] / Jt, -p["ctrl_kp"], p["ctrl_ki"]
        self.rate_gain = p["ctrl_ff"] * Kwm / (Gr * Gmr) + p["ctrl_kd"]
        self.A = A

    def inputs(self, t):
        p = self.p
        ws = 2 * np.pi * p["steer_freq"]
        ref = p["steer_amp"] / p["steering_ratio"]
        wr = 2 * np.pi * p["road_freq"]
        return (
            ref * np.sin(ws * t),
            ref * ws * np.cos(ws * t),
            p["w_amp"] * np.sin(wr * t),
            p["w_amp"] * wr * np.cos(wr * t),
        )

    def rhs(self, t, y):
        d_ref, d_ref_rate, w, dw = self.inputs(t)
        p = self.p
        v = self.k_row @ y + p["ctrl_kp"] * d_ref + self.rate_gain * d_ref_rate
        v = min(max(v, -p["v_max"]), p["v_max"])
        dy = self.A @ y
        dy[0] += v
        dy[12] += self.b_w * w + self.b_dw * dw
        dy[13] += d_ref
        return dy

    def unsaturated_matrix(self):
        """Closed-loop state matrix while the voltage is inside its limit."""
        M = self.A.copy()
        M[0] += self.k_row
        return M

    def signals(self, y):
        """`delta_fw`, `tau_e` and `x2` from states `y` of shape `(14, n)`."""
        return dict(delta_fw=y[6], tau_e=self.tau_row @ y, x2=y[11])


class CountingRK45(RK45):
    """scipy's RK45 with a count of accepted steps (solve_ivp reports only nfev).

    One integer increment per step next to six RHS evaluations: no measurable cost.
    """

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.accepted_steps = 0

    def _step_impl(self):
        success, message = super()._step_impl()
        self.accepted_steps += bool(success)
        return success, message


def run_scipy(t1, dt, rtol, atol, **overrides):
    ts = np.arange(int(round(t1 / dt)) + 1) * dt
    out = {}
    for surface in SURFACES:
        model = NumpyLoop(paper_params(surface, **overrides))
        solvers = []

        # solve_ivp instantiates the class itself; keep the instance to read its counter.
        class Method(CountingRK45):
            def __init__(self, *args, **kwargs):
                super().__init__(*args, **kwargs)
                solvers.append(self)

        start = time.perf_counter()
        sol = solve_ivp(
            model.rhs, (0.0, ts[-1]), np.zeros(14), method=Method, t_eval=ts, rtol=rtol, atol=atol
        )
        elapsed = time.perf_counter() - start
        if not sol.success:
            raise RuntimeError(f"solve_ivp failed for {surface}: {sol.message}")
        out[surface] = dict(
            time_s=elapsed,
            nfev=int(sol.nfev),
            steps=solvers[0].accepted_steps,
            signals=model.signals(sol.y),
        )
    return out


# --------------------------------------------------------------------------------------------
# Measurement helpers
# --------------------------------------------------------------------------------------------


def _timed(fn):
    start = time.perf_counter()
    result = jax.block_until_ready(fn())
    return time.perf_counter() - start, result


def time_calls(fn, repeats):
    """First call (compiles) and `repeats` further calls; compile = first - median(repeats)."""
    first, result = _timed(fn)
    times = [_timed(fn)[0] for _ in range(repeats)]
    median = statistics.median(times)
    return (
        dict(
            first_s=first,
            repeat_s=times,
            median_s=median,
            min_s=min(times),
            compile_s=max(first - median, 0.0),
        ),
        result,
    )


def signals_of(traj):
    return {k: np.asarray(getattr(traj, k)) for k in SIGNALS}


def max_rel_diff(a: dict, b: dict) -> dict:
    """Per signal: max |a - b| over every sample and surface, over max |b|.

    Normalised by the signal's peak rather than pointwise: the signals cross zero, where a
    pointwise relative difference means nothing.
    """
    return {k: float(np.max(np.abs(a[k] - b[k])) / np.max(np.abs(b[k]))) for k in SIGNALS}


def stack_surfaces(per_surface: dict) -> dict:
    return {k: np.stack([per_surface[s]["signals"][k] for s in SURFACES]) for k in SIGNALS}


def _git_state() -> str:
    root = Path(__file__).resolve().parent.parent
    try:
        head = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], cwd=root, capture_output=True, text=True
        )
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--", "jaxsbw"], cwd=root, capture_output=True, text=True
        )
    except OSError:
        return "unknown"
    return head.stdout.strip() + (" + uncommitted changes in jaxsbw/" if dirty.stdout.strip() else "")


def _write_atomic(path: Path, text: str):
    # Write beside the target and rename: a reader never sees a half-written file.
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        # mkstemp makes the file private (0600); give it the permissions open() would.
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)
        with os.fdopen(fd, "w") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        os.unlink(tmp)
        raise


def _fmt(x, digits=3):
    return "-" if x is None else f"{x:.{digits}g}"


def markdown(r) -> str:
    c = r["config"]
    j, s = r["jaxsbw"], r["scipy"]
    lines = [
        f"# simulate benchmark: t1 = {c['t1']} s, 3 surfaces, rtol {c['rtol']:g}, atol {c['atol']:g}",
        "",
        f"{c['machine']}; jax {c['versions']['jax']}, diffrax {c['versions']['diffrax']}, "
        f"scipy {c['versions']['scipy']}; repeats: jaxsbw {c['repeats']}, scipy {c['scipy_repeats']}; "
        f"load average {c['loadavg_start'][0]:.2f} at start, {c['loadavg_end'][0]:.2f} at end; "
        f"git {c['git']}; controller " + ", ".join(f"{k} {v:g}" for k, v in c["controller"].items()) + ".",
        "",
        "| what | first call (s) | repeated, median (s) | repeated, min (s) | compile (s) | accepted steps per surface |",
        "|---|---|---|---|---|---|",
        f"| `simulate_surfaces` (Tsit5, vmapped over 3) | {_fmt(j['surfaces']['first_s'])} "
        f"| {_fmt(j['surfaces']['median_s'])} | {_fmt(j['surfaces']['min_s'])} | {_fmt(j['surfaces']['compile_s'])} "
        f"| {', '.join(map(str, j['surfaces']['steps']))} |",
        f"| `simulate(paper_params('dry'))` (Tsit5) | {_fmt(j['single']['first_s'])} "
        f"| {_fmt(j['single']['median_s'])} | {_fmt(j['single']['min_s'])} | {_fmt(j['single']['compile_s'])} "
        f"| {j['single']['steps']} |",
        f"| scipy `solve_ivp` RK45, NumPy RHS, loop over 3 | - | {_fmt(s['median_s'])} | {_fmt(min(s['repeat_s']))} | - "
        f"| {', '.join(str(s['per_surface'][x]['steps']) for x in SURFACES)} "
        f"(nfev {', '.join(str(s['per_surface'][x]['nfev']) for x in SURFACES)}) |",
        "",
        f"- scipy / jaxsbw, repeated calls: **{r['ratio_scipy_over_jaxsbw']['paired_median']:.1f}x** "
        f"(median of {len(s['paired_ratio'])} back-to-back pairs; ratio of the medians above "
        f"{r['ratio_scipy_over_jaxsbw']['medians']:.1f}x); "
        f"scipy / jaxsbw first call (compile included): {s['median_s'] / j['surfaces']['first_s']:.2f}x.",
        f"- 3 x `simulate` / `simulate_surfaces`, repeated: "
        f"{3 * j['single']['median_s'] / j['surfaces']['median_s']:.2f}x.",
        "- scipy vs jaxsbw, max |diff| / max |jaxsbw| over 3 surfaces: "
        + ", ".join(f"{k} {v:.2e}" for k, v in r["agreement"]["scipy_vs_jaxsbw"].items()),
    ]
    cl = r["agreement"]["clipped"]
    lines.append(
        f"- same with v_max = {cl['v_max']:g} V (default peak {r['model']['peak_motor_voltage']:.1f} V; "
        f"{100 * cl['fraction_of_samples_at_limit']:.1f}% of samples at the limit): "
        + ", ".join(f"{k} {v:.2e}" for k, v in cl["scipy_vs_jaxsbw"].items())
    )
    if "scipy_vs_reference" in r["agreement"]:
        lines.append(
            "- scipy vs reference: "
            + ", ".join(f"{k} {v:.2e}" for k, v in r["agreement"]["scipy_vs_reference"].items())
        )
    ref = r["reference"]
    lines += [
        f"- closed loop (voltage unsaturated): max |lambda| = {r['model']['max_abs_eig']:.0f} rad/s, "
        f"slowest |lambda| = {r['model']['min_abs_eig']:.3g} rad/s.",
        "",
        f"Solvers (rtol {c['rtol']:g}, atol {c['atol']:g}), error against {ref['solver']} at rtol "
        f"{ref['rtol']:g}, atol {ref['atol']:g} (max |diff| / max |ref|, worst surface)."
        + "".join(
            f" {name} at the reference tolerances differs from it by "
            + ", ".join(f"{k} {v:.1e}" for k, v in cc["diff"].items())
            + f" ({max(cc['steps'])} steps)."
            for name, cc in ref["cross_check"].items()
        ),
        "",
        "| solver | repeated, median (s) | repeated, min (s) | first call (s) | compile (s) | steps "
        "| delta_fw err | tau_e err | x2 err |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for name, row in r["solvers"].items():
        e = row["error"]
        lines.append(
            f"| {name} | {_fmt(row['median_s'])} | {_fmt(row['min_s'])} | {_fmt(row['first_s'])} "
            f"| {_fmt(row['compile_s'])} "
            f"| {max(row['steps'])} | {e['delta_fw']:.1e} | {e['tau_e']:.1e} | {e['x2']:.1e} |"
        )
    return "\n".join(lines) + "\n"


# --------------------------------------------------------------------------------------------


def main(
    *,
    smoke: bool = False,
    out=DEFAULT_OUT,
    t1: float | None = None,
    repeats: int | None = None,
    scipy_repeats: int | None = None,
    solvers=None,
    cross_check=("tsit5", "kvaerno5"),
    reference: str = "dopri8",
) -> dict:
    """Run the benchmark; return the raw figures (also written to `out`).

    `smoke` sets t1 = 0.5 s, one repeat, only the default solver and no reference
    cross-check, unless those options are given explicitly.
    """
    t1 = (0.5 if smoke else 10.0) if t1 is None else float(t1)
    repeats = (1 if smoke else 5) if repeats is None else repeats
    scipy_repeats = (1 if smoke else 3) if scipy_repeats is None else scipy_repeats
    solvers = ((DEFAULT_SOLVER,) if smoke else tuple(SOLVERS)) if solvers is None else tuple(solvers)
    cross_check = () if smoke else tuple(cross_check or ())
    dt = 0.001
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)

    loadavg_start = list(os.getloadavg())
    # Start the JAX backend before timing anything, so "compile" is compilation only.
    jax.block_until_ready(jnp.zeros(1) + 1)

    def surfaces(solver=None, rtol=RTOL, atol=ATOL):
        return lambda: jaxsbw.simulate_surfaces(t1=t1, dt=dt, solver=solver, rtol=rtol, atol=atol)

    # 1. jaxsbw defaults.
    surf, traj = time_calls(surfaces(), repeats)
    surf["steps"] = np.asarray(traj.num_steps).tolist()
    jax_signals = signals_of(traj)
    dry = paper_params("dry")
    single, traj1 = time_calls(lambda: jaxsbw.simulate(dry, t1=t1, dt=dt, rtol=RTOL, atol=ATOL), repeats)
    single["steps"] = int(traj1.num_steps)

    # 2. scipy on the independent NumPy model.
    # Each scipy repeat is paired with a jaxsbw call just before it: the ratio of each pair
    # saw the same background load, which drifts between part 1 and here.
    scipy_runs, paired = [], []
    for _ in range(scipy_repeats):
        jax_s = _timed(surfaces())[0]
        scipy_runs.append(run_scipy(t1, dt, RTOL, ATOL))
        paired.append(sum(scipy_runs[-1][s]["time_s"] for s in SURFACES) / jax_s)
    totals = [sum(run[s]["time_s"] for s in SURFACES) for run in scipy_runs]
    scipy_signals = stack_surfaces(scipy_runs[0])
    scipy_result = dict(
        repeat_s=totals,
        median_s=statistics.median(totals),
        paired_ratio=paired,
        per_surface={
            s: dict(
                time_s=[run[s]["time_s"] for run in scipy_runs],
                steps=scipy_runs[0][s]["steps"],
                nfev=scipy_runs[0][s]["nfev"],
            )
            for s in SURFACES
        },
    )
    agreement = dict(scipy_vs_jaxsbw=max_rel_diff(scipy_signals, jax_signals))
    # The default scenario peaks at 94 V, inside the 100-V limit, so the check above never
    # exercises the clip; repeat it (untimed) with a limit the controller does hit.
    clipped = jaxsbw.simulate_surfaces(t1=t1, dt=dt, rtol=RTOL, atol=ATOL, v_max=CLIPPED_V_MAX)
    clip_v = np.abs(np.asarray(clipped.motor_voltage))
    agreement["clipped"] = dict(
        v_max=CLIPPED_V_MAX,
        fraction_of_samples_at_limit=float(np.mean(clip_v >= CLIPPED_V_MAX * (1 - 1e-12))),
        scipy_vs_jaxsbw=max_rel_diff(
            stack_surfaces(run_scipy(t1, dt, RTOL, ATOL, v_max=CLIPPED_V_MAX)), signals_of(clipped)
        ),
    )
    default_peak_v = float(np.max(np.abs(np.asarray(traj.motor_voltage))))
    eig = np.linalg.eigvals(NumpyLoop(dry).unsaturated_matrix())

    # 4. Solvers against a tight reference.
    ref_traj = jaxsbw.simulate_surfaces(
        t1=t1, dt=dt, solver=SOLVERS[reference](), rtol=REF_RTOL, atol=REF_ATOL
    )
    ref_signals = signals_of(ref_traj)
    ref_info = dict(
        solver=reference, rtol=REF_RTOL, atol=REF_ATOL, steps=np.asarray(ref_traj.num_steps).tolist()
    )
    ref_info["cross_check"] = {}
    for name in cross_check:
        cc = jaxsbw.simulate_surfaces(t1=t1, dt=dt, solver=SOLVERS[name](), rtol=REF_RTOL, atol=REF_ATOL)
        ref_info["cross_check"][name] = dict(
            steps=np.asarray(cc.num_steps).tolist(), diff=max_rel_diff(signals_of(cc), ref_signals)
        )
    agreement["scipy_vs_reference"] = max_rel_diff(scipy_signals, ref_signals)
    agreement["jaxsbw_vs_reference"] = max_rel_diff(jax_signals, ref_signals)

    solver_rows, calls = {}, {}
    for name in solvers:
        calls[name] = surfaces(SOLVERS[name]())
        if name == DEFAULT_SOLVER:
            # Compiled in part 1 (a fresh compile after jax.clear_caches() measured the same
            # to within 5%): reuse that first call rather than pay it twice.
            first, tr = surf["first_s"], traj
        else:
            first, tr = _timed(calls[name])
        solver_rows[name] = dict(
            first_s=first,
            steps=np.asarray(tr.num_steps).tolist(),
            error=max_rel_diff(signals_of(tr), ref_signals),
            repeat_s=[],
        )
    # Round robin: the two cores are shared with other work whose load drifts over seconds;
    # interleaving gives every solver the same conditions, where back-to-back blocks do not.
    for _ in range(repeats):
        for name in solvers:
            solver_rows[name]["repeat_s"].append(_timed(calls[name])[0])
    for row in solver_rows.values():
        row["median_s"] = statistics.median(row["repeat_s"])
        row["min_s"] = min(row["repeat_s"])
        row["compile_s"] = max(row["first_s"] - row["median_s"], 0.0)

    results = dict(
        config=dict(
            t1=t1,
            dt=dt,
            rtol=RTOL,
            atol=ATOL,
            repeats=repeats,
            scipy_repeats=scipy_repeats,
            smoke=smoke,
            # Other processes share the two cores; the load average says how much they did.
            loadavg_start=loadavg_start,
            loadavg_end=list(os.getloadavg()),
            machine=f"{platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, "
            f"JAX on {jax.devices()[0].platform}",
            # The controller is still being tuned: record the gains these figures belong to.
            controller={
                k: float(getattr(dry, k)) for k in ("ctrl_kp", "ctrl_ki", "ctrl_kd", "ctrl_ff", "v_max")
            },
            git=_git_state(),
            versions=dict(
                jax=jax.__version__,
                diffrax=diffrax.__version__,
                scipy=scipy.__version__,
                numpy=np.__version__,
            ),
        ),
        jaxsbw=dict(surfaces=surf, single=single),
        scipy=scipy_result,
        ratio_scipy_over_jaxsbw=dict(
            medians=scipy_result["median_s"] / surf["median_s"], paired_median=statistics.median(paired)
        ),
        agreement=agreement,
        model=dict(
            max_abs_eig=float(np.max(np.abs(eig))),
            min_abs_eig=float(np.min(np.abs(eig))),
            peak_motor_voltage=default_peak_v,
        ),
        reference=ref_info,
        solvers=solver_rows,
    )
    table = markdown(results)
    print(table)
    _write_atomic(out / "bench_simulate.md", table)
    _write_atomic(out / "bench_simulate.json", json.dumps(results, indent=2) + "\n")
    return results


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--smoke", action="store_true", help="0.5-s run, one repeat, default solver only")
    parser.add_argument("--out", default=str(DEFAULT_OUT), help="output folder (default %(default)s)")
    parser.add_argument("--t1", type=float, default=None, help="simulated time (s); default 10 (0.5 smoke)")
    parser.add_argument("--repeats", type=int, default=None, help="timed repeats per jaxsbw call (default 5)")
    parser.add_argument("--scipy-repeats", type=int, default=None, help="timed scipy repeats (default 3)")
    parser.add_argument(
        "--solvers", default=None, help=f"comma-separated subset of {','.join(SOLVERS)} (default all)"
    )
    args = parser.parse_args()
    main(
        smoke=args.smoke,
        out=args.out,
        t1=args.t1,
        repeats=args.repeats,
        scipy_repeats=args.scipy_repeats,
        solvers=None if args.solvers is None else args.solvers.split(","),
    )
