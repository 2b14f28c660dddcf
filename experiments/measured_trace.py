"""A handwheel trace in the form a measurement takes, through `jaxsbw simulate --steer FILE.csv`.

    .venv/bin/python experiments/measured_trace.py [--out results/measured_trace] [--docs] [--smoke]

The trace is synthetic, written as a data logger would record a double lane change at
20 m/s: 100 Hz samples, the angle quantised to the 0.1 degree of a steering-angle sensor,
with sensor noise. It is saved as `experiments/data/double_lane_change_100hz.csv` (columns
`t [s]`, `delta_sw [rad]`) and driven through the command line on every surface over an
ISO 8608 class C road; the experiment checks that the command's CSV equals the API's
simulation, and plots the handwheel angle, the front-wheel angle and the feedback torque.
`--docs` writes the figure to docs/inputs_measured_trace.png and this experiment's section,
"## A measured handwheel trace", into docs/inputs.md.
"""

import argparse
import contextlib
import io
import subprocess
import sys
import tempfile
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from _load import sibling

import jaxsbw  # noqa: E402
from jaxsbw._cli import main as cli_main  # noqa: E402

HERE = Path(__file__).resolve().parent
TRACE = HERE / "data" / "double_lane_change_100hz.csv"
DOCS = HERE.parent / "docs"
V = 20.0  # m/s
RATE = 100.0  # Hz, the logger
RESOLUTION = np.deg2rad(0.1)  # rad, the angle sensor
NOISE = np.deg2rad(0.05)  # rad, rms


def lane_change(t):
    """Handwheel angle (rad) of a double lane change: left, back, right, back, in 4 s from 1 s."""
    amp = np.deg2rad(40.0)
    s = np.clip((t - 1.0) / 4.0, 0.0, 1.0)
    return amp * np.sin(2 * np.pi * s) * np.sin(np.pi * s) ** 2


def write_trace(path, t1):
    t = np.arange(0.0, t1 + 1e-9, 1.0 / RATE)
    rng = np.random.default_rng(2026)
    angle = np.round((lane_change(t) + NOISE * rng.normal(size=t.size)) / RESOLUTION) * RESOLUTION
    path.parent.mkdir(parents=True, exist_ok=True)
    lines = ["# A synthetic double lane change at 20 m/s, recorded as a 100 Hz logger with a 0.1 degree",
             "# steering-angle sensor would record it (experiments/measured_trace.py).", "t [s],delta_sw [rad]"]
    lines += [f"{a:.2f},{b:.8f}" for a, b in zip(t, angle)]
    path.write_text("\n".join(lines) + "\n")
    return t, angle


def read_csv(path):
    rows = [ln for ln in Path(path).read_text().splitlines() if not ln.startswith("#")]
    header = [h.split("[")[0].strip() for h in rows[0].split(",")]
    data = np.array([[float(v) for v in ln.split(",")] for ln in rows[1:]])
    return {h: data[:, i] for i, h in enumerate(header)}


def main(out, smoke=False, docs=False, t1=None, in_process=False):
    """Run the experiment (`smoke`: 2 s, the trace written into `out`; `t1` overrides the time);
    return the command's worst difference from the API and the peak torques. `in_process`: run
    the command through `jaxsbw`'s entry point in this process (the same code as the installed
    command, without a fresh process's start; a test's size)."""
    t1 = (2.0 if smoke else 8.0) if t1 is None else float(t1)
    trace_path = TRACE if not smoke else Path(out) / "trace.csv"
    write_trace(trace_path, t1)
    logged = jaxsbw.read_trace(trace_path, column="delta_sw")  # the file's own digits, as the command reads them
    t_log, angle = logged.t, logged.x
    params = jaxsbw.paper_params("dry", V=V)
    grid = np.arange(int(round(t1 / params.ctrl_period)) + 1) * params.ctrl_period
    steering = jaxsbw.resample(t_log, angle, t1, params.ctrl_period)  # what the command does with the trace
    roads = np.stack([jaxsbw.iso8608_road("C", V=V, t1=t1, seed=1) for _ in jaxsbw.SURFACES])
    traj = jaxsbw.simulate_surfaces(t1=t1, steering=steering, road=roads, V=V, preset="tuned")

    with tempfile.TemporaryDirectory() as tmp:
        # Run from the repository's root with the trace's path relative to it, as a user would.
        root = HERE.parent
        shown = trace_path.relative_to(root) if trace_path.is_relative_to(root) else trace_path
        cmd = [sys.executable, "-m", "jaxsbw", "simulate", "--surface", "all", "--t1", str(t1), "--set", f"V={V}",
               "--preset", "tuned", "--steer", str(shown), "--road", "iso8608:C:1", "--out", str(Path(tmp) / "run")]
        if in_process:
            printed_to = io.StringIO()
            with contextlib.redirect_stdout(printed_to), contextlib.chdir(root):
                code = cli_main(cmd[3:])
            if code != 0:
                raise RuntimeError(f"jaxsbw {' '.join(cmd[3:])} exited {code}")
            printed = printed_to.getvalue()
        else:
            printed = subprocess.run(cmd, check=True, capture_output=True, text=True, cwd=root).stdout
        note = next(ln for ln in printed.splitlines() if "interpolated" in ln)
        worst = 0.0
        for i, s in enumerate(jaxsbw.SURFACES):
            written = read_csv(Path(tmp) / "run" / f"trajectory_{s}.csv")
            scale = np.max(np.abs(traj.feedback_torque[i]))
            worst = max(worst, float(np.max(np.abs(written["feedback_torque"] - traj.feedback_torque[i])) / scale))
    print(note.strip())
    print(f"command's CSV against the API's simulation: max |difference| / peak of the feedback torque {worst:.1e} "
          "(the CSV keeps ten significant digits)")
    peaks = {s: float(np.max(np.abs(traj.feedback_torque[i]))) for i, s in enumerate(jaxsbw.SURFACES)}
    rms_x2 = {s: float(np.sqrt(np.mean(np.asarray(traj.x2[i]) ** 2))) for i, s in enumerate(jaxsbw.SURFACES)}
    for s in jaxsbw.SURFACES:
        print(f"{s}: peak feedback torque {peaks[s]:.1f} N m, rms X2 {100 * rms_x2[s]:.2f} cm")

    fig, axes = plt.subplots(3, 1, figsize=(8, 7), sharex=True)
    axes[0].step(t_log, np.rad2deg(angle), where="post", lw=0.8, label="logged, 100 Hz")
    axes[0].plot(grid, np.rad2deg(lane_change(grid)), lw=0.8, ls="--", label="the manoeuvre")
    axes[0].set_ylabel("handwheel [deg]")
    axes[0].legend(loc="upper right", fontsize=8)
    for i, s in enumerate(jaxsbw.SURFACES):
        axes[1].plot(traj.t[i], np.rad2deg(traj.delta_fw[i]), lw=0.8, label=s)
        axes[2].plot(traj.t[i], traj.feedback_torque[i], lw=0.8, label=s)
    axes[1].set_ylabel("front wheel [deg]")
    axes[2].set_ylabel("feedback torque [N m]")
    axes[2].set_xlabel("t [s]")
    axes[2].legend(loc="upper right", fontsize=8)
    fig.suptitle(f"Double lane change at {V:g} m/s over an ISO 8608 class C road")
    fig.tight_layout()
    Path(out).mkdir(parents=True, exist_ok=True)
    fig.savefig(Path(out) / "measured_trace.png", dpi=100)
    if docs:
        fig.savefig(DOCS / "inputs_measured_trace.png", dpi=100)
        _write_section(note, worst, peaks, rms_x2, t1)
    plt.close(fig)
    return dict(worst=worst, peaks=peaks)


def _write_section(note, worst, peaks, rms_x2, t1):
    rows = "\n".join(f"| {s} | {peaks[s]:.1f} | {100 * rms_x2[s]:.2f} |" for s in jaxsbw.SURFACES)
    body = f"""## A measured handwheel trace

A trace recorded in a car is a CSV file with a time column `t` and the handwheel angle
`delta_sw`, each with its unit in the header (`t [s],delta_sw [rad]`, or `[ms]`, `[deg]`, ...:
converted to SI, see "Trace files" below); lines starting with `#` are comments. `experiments/data/double_lane_change_100hz.csv` is such a file: a
double lane change at {V:g} m/s, synthetic, but written as a 100 Hz data logger with a
0.1 degree steering-angle sensor would record it (quantised, with sensor noise). Driven over
an ISO 8608 class C road on every surface, with the scale factors tuned to a handwheel torque
(`--preset tuned`, docs/tuning.md):

    jaxsbw simulate --surface all --t1 {t1:g} --set V={V:g} --preset tuned --steer experiments/data/double_lane_change_100hz.csv --road iso8608:C:1 --out results/lane_change

The command says how it resampled the trace:

    {note.strip()}

The controller reads the interpolated angle at its 1 kHz samples and differentiates it as an
ECU would, by the backward difference over one period (the analytic inputs use their exact
derivative); the quantisation steps of the sensor therefore reach the feed-forward as short
rate pulses, which the feedback torque shows as fine ripple. In the API the same run is
`jaxsbw.simulate_surfaces(t1={t1:g}, V={V:g}, preset="tuned", steering=angles, road=heights)` with `angles`
and `heights` on the controller's grid `t_k = k ctrl_period` (one trace for every surface, or
one per surface); the command's CSV equals it to {worst:.0e} of the torque's peak (its ten
significant digits).

![Double lane change](inputs_measured_trace.png)

| surface | peak feedback torque (N m) | rms X2 (cm) |
|---|---|---|
{rows}

Produced by `.venv/bin/python experiments/measured_trace.py --docs`.
"""
    step_steer = sibling("step_steer")
    step_steer.write_section(DOCS / "inputs.md", body)


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="results/measured_trace")
    parser.add_argument("--docs", action="store_true")
    parser.add_argument("--smoke", action="store_true")
    args = parser.parse_args()
    main(args.out, smoke=args.smoke, docs=args.docs)
