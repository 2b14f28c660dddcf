"""Friction-aware tires and on-centre feel (docs/tires.md): plots, metrics per surface, tuning.

    .venv/bin/python experiments/tires_and_feel.py [--out results/tires_and_feel] [--smoke] [--docs]

Writes to `--out`:

- `aligning_moment.png`: the brush model's aligning moment (and the Magic Formula's) against
  slip on the front axle per surface, with the lateral force; the moment peaks at theta = 1/4,
  while the force is still 0.58 of its limit.
- `feel_loop.png`: handwheel torque against lateral acceleration in the weave (0.2 Hz,
  100 km/h, +/-0.2 g in the linear model; the same input on every surface), brush tire
  against the paper's linear tire, tuned scale factors.
- `results.json`, `results.md`: the feel metrics per surface and tire, the icy weave within
  grip (0.05 g), and the tuning of (b, c) to target metrics (skipped by `--smoke`).

`--docs` also copies the two PNGs, at a small size, to docs/ (referenced by docs/tires.md).
"""

import argparse
import json
import math
import time
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import jax.numpy as jnp  # noqa: E402
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

import jaxsbw  # noqa: E402

COLORS = dict(dry="tab:brown", wet="tab:blue", icy="tab:cyan")
G = float(jaxsbw.paper_params("dry").g)  # m/s^2 per g
DOCS = Path(__file__).resolve().parent.parent / "docs"

# Project targets for the tuning (docs/tires.md): a heavier wheel on dry than on wet, and on
# ice (weaved within its grip, at 0.05 g) a light but clearly rising one.
TUNE_TARGETS = dict(
    dry=(0.2 * G, dict(torque_at_0p1g=2.0, torque_gradient_0g=2.1)),
    wet=(0.2 * G, dict(torque_at_0p1g=1.5, torque_gradient_0g=1.6)),
    icy=(0.05 * G, dict(torque_gradient_0g=1.0, torque_peak=0.5)),
)


def _as_floats(metrics: dict) -> dict:
    return {k: float(v) for k, v in metrics.items()}


def aligning_moment_plot(path, dpi):
    p0 = jaxsbw.paper_params("dry")
    fzf, _ = (float(x) for x in jaxsbw.axle_loads(p0))
    C, tp = float(p0.Cf), float(p0.tp)
    alpha = jnp.linspace(0.0, math.radians(9.0), 2001)
    fig, (ax, axf) = plt.subplots(2, 1, figsize=(7, 7), sharex=True)
    peaks = {}
    for s in jaxsbw.SURFACES:
        mu = float(jaxsbw.paper_params(s).mu)
        mz = jaxsbw.brush_aligning_moment(alpha, mu=mu, Fz=fzf, C_alpha=C, a=3 * tp)
        fy = jaxsbw.brush_lateral_force(alpha, mu=mu, Fz=fzf, C_alpha=C)
        mzm = jaxsbw.magic_aligning_moment(alpha, mu=mu, Fz=fzf, C_alpha=C, trail=tp)
        deg = np.degrees(np.asarray(alpha))
        ax.plot(deg, mz, color=COLORS[s], label=f"{s} (mu = {mu:g}), brush")
        ax.plot(deg, mzm, color=COLORS[s], ls=":", lw=1, label=f"{s}, Magic Formula")
        axf.plot(deg, np.asarray(fy) / fzf, color=COLORS[s], label=s)
        a_peak = math.atan(3 * mu * fzf / (4 * C))
        a_slide = math.atan(3 * mu * fzf / C)
        m_peak = 27 / 256 * mu * fzf * 3 * tp
        ax.plot(math.degrees(a_peak), m_peak, "o", color=COLORS[s])
        axf.plot(math.degrees(a_peak), 37 / 64 * mu, "o", color=COLORS[s])
        axf.axvline(math.degrees(a_slide), color=COLORS[s], lw=0.6, ls="--")
        peaks[s] = dict(mu=mu, peak_slip_deg=math.degrees(a_peak), peak_moment_N_m=m_peak,
                        force_at_peak_over_limit=37 / 64, full_sliding_slip_deg=math.degrees(a_slide))
    lin = C * tp * np.asarray(alpha)
    ax.plot(np.degrees(np.asarray(alpha)), lin, color="k", lw=0.8, ls="--", label="linear (paper), Cf tp alpha")
    ax.set_ylim(-0.2 * peaks["dry"]["peak_moment_N_m"], 1.4 * peaks["dry"]["peak_moment_N_m"])
    ax.set_ylabel("pneumatic-trail aligning moment Mz (N m)")
    ax.set_title(f"Front axle, Fz = {fzf:.0f} N: Mz peaks at theta = 1/4 (dots), before grip runs out")
    ax.legend(fontsize=7, ncol=2)
    axf.set_ylabel("lateral force Fy / Fz (brush)")
    axf.set_xlabel("front slip angle alpha (deg); dashed: full sliding (theta = 1)")
    axf.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
    return peaks


def weave_runs(t1, t_start, tires=("linear", "brush")):
    runs, metrics = {}, {}
    for tire in tires:
        for s in jaxsbw.SURFACES:
            traj = jaxsbw.simulate(jaxsbw.weave_params(s, tire=tire), t1=t1)
            runs[(tire, s)] = traj
            metrics[f"{s}/{tire}"] = _as_floats(jaxsbw.feel_metrics(traj, t_start=t_start))
    # Ice weaved within its grip: half its 0.1 g limit.
    traj = jaxsbw.simulate(jaxsbw.weave_params("icy", ay_peak=0.05 * G), t1=t1)
    runs[("brush_0p05g", "icy")] = traj
    metrics["icy/brush at 0.05 g"] = _as_floats(jaxsbw.feel_metrics(traj, t_start=t_start))
    return runs, metrics


def feel_loop_plot(path, runs, t_start, dpi):
    fig, axes = plt.subplots(1, 3, figsize=(13, 4.2))
    for ax, s in zip(axes, jaxsbw.SURFACES):
        for tire, ls in (("linear", "--"), ("brush", "-")):
            tr = runs[(tire, s)]
            keep = np.asarray(tr.t) >= t_start
            ax.plot(np.asarray(tr.lateral_acceleration)[keep] / G, np.asarray(tr.feedback_torque)[keep],
                    ls=ls, color=COLORS[s] if tire == "brush" else "0.4", lw=1.2, label=f"{tire} tire")
        if s == "icy":
            tr = runs[("brush_0p05g", "icy")]
            keep = np.asarray(tr.t) >= t_start
            ax.plot(np.asarray(tr.lateral_acceleration)[keep] / G, np.asarray(tr.feedback_torque)[keep],
                    color="tab:purple", lw=1.2, label="brush, weave at 0.05 g")
        ax.axvline(0.1, color="k", lw=0.4, ls=":")
        ax.axvline(-0.1, color="k", lw=0.4, ls=":")
        ax.set_title(f"{s} (mu = {float(jaxsbw.paper_params(s).mu):g})")
        ax.set_xlabel("lateral acceleration (g)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    axes[0].set_ylabel("handwheel torque Kwm I_E (N m)")
    fig.suptitle("Weave, 0.2 Hz at 100 km/h, same handwheel input on every surface (tuned Eq. 48)")
    fig.tight_layout()
    fig.savefig(path, dpi=dpi)
    plt.close(fig)


def _md(metrics, tuning, peaks, wall):
    names = list(jaxsbw.FEEL_METRIC_UNITS)
    lines = ["# Tires and feel", "", "## Brush aligning-moment peak per surface (front axle)", "",
             "| surface | mu | peak slip (deg) | peak Mz (N m) | Fy/limit at peak | full sliding (deg) |",
             "|---|---|---|---|---|---|"]
    for s, v in peaks.items():
        lines.append(f"| {s} | {v['mu']:g} | {v['peak_slip_deg']:.3f} | {v['peak_moment_N_m']:.1f} | "
                     f"{v['force_at_peak_over_limit']:.3f} | {v['full_sliding_slip_deg']:.3f} |")
    lines += ["", "## Weave feel metrics", "",
              "| run | " + " | ".join(f"{n} [{jaxsbw.FEEL_METRIC_UNITS[n]}]" for n in names) + " |",
              "|---|" + "---|" * len(names)]
    for run, m in metrics.items():
        lines.append(f"| {run} | " + " | ".join(f"{m[n]:.4g}" for n in names) + " |")
    if tuning:
        lines += ["", "## Tuning (b, c) to target metrics (brush tire)", "",
                  "| surface | targets | metrics after | b (A/rad) | c (A/(N m)) | from (b, c) | loss history | stop |",
                  "|---|---|---|---|---|---|---|---|"]
        for s, r in tuning.items():
            tg = ", ".join(f"{k} = {v:g}" for k, v in r["targets"].items())
            af = ", ".join(f"{k} = {r['metrics_after'][k]:.4g}" for k in r["targets"])
            hist = " -> ".join(f"{h:.2e}" for h in r["history"])
            lines.append(f"| {s} | {tg} | {af} | {r['b']:.5g} | {r['c']:.5g} | "
                         f"({r['initial']['b']:.4g}, {r['initial']['c']:.4g}) | {hist} | {r['stop_reason']} |")
    lines += ["", f"Wall time {wall:.0f} s."]
    return "\n".join(lines) + "\n"


def main(out="results/tires_and_feel", smoke: bool = False, docs: bool = False, tune: bool | None = None,
         t1=None, t_start=None):
    """Run the experiment; returns the results dict (also written to `out`). `smoke`: 6-s
    weaves from 1 s on, no tuning; `t1`, `t_start` (s) override the weave's length and start."""
    start = time.perf_counter()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    tune = (not smoke) if tune is None else tune
    t1_default, t_start_default = (6.0, 1.0) if smoke else (jaxsbw.WEAVE_T1, 5.0)
    t1 = t1_default if t1 is None else float(t1)
    t_start = t_start_default if t_start is None else float(t_start)
    dpi = 60 if smoke else 120
    peaks = aligning_moment_plot(out / "aligning_moment.png", dpi)
    runs, metrics = weave_runs(t1, t_start)
    feel_loop_plot(out / "feel_loop.png", runs, t_start, dpi)
    tuning = {}
    if tune:
        for s, (ay, targets) in TUNE_TARGETS.items():
            tuning[s] = jaxsbw.tune_feel(targets, s, ay_peak=ay, t1=t1, t_start=t_start).as_dict()
    if docs:
        aligning_moment_plot(DOCS / "tires_aligning_moment.png", 70)
        feel_loop_plot(DOCS / "tires_feel_loop.png", runs, t_start, 60)
    wall = time.perf_counter() - start
    result = dict(config=dict(smoke=smoke, t1=t1, t_start=t_start), aligning_moment_peaks=peaks,
                  feel_metrics=metrics, tuning=tuning, wall_time_s=wall)
    text = json.dumps(result, indent=2, default=lambda x: None if x != x else x)
    (out / "results.json").write_text(text.replace("NaN", "null"))
    (out / "results.md").write_text(_md(metrics, tuning, peaks, wall))
    return result


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="results/tires_and_feel")
    parser.add_argument("--smoke", action="store_true", help="short simulations, no tuning (seconds)")
    parser.add_argument("--docs", action="store_true", help="also write small PNG copies to docs/")
    args = parser.parse_args()
    res = main(out=args.out, smoke=args.smoke, docs=args.docs)
    print(Path(args.out, "results.md").read_text())
