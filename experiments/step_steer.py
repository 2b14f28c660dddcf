"""Step steer (ISO 7401 style) on every surface and tire: response times, overshoot, steady state.

    .venv/bin/python experiments/step_steer.py [--out results/step_steer] [--smoke] [--docs]

The manoeuvre: straight running at V = 20 m/s on a flat road, then a handwheel ramp of
`jaxsbw.STEP_STEER_RAMP_TIME` (0.15 s) from t0 = 0.5 s to an angle that gives 0.4 g of steady
lateral acceleration in the linear bicycle model (the same angle on every surface and tire:
the driver makes the same input), held to t1 = 5 s (`--smoke`: 2.5 s); the tuned scale
factors of Eq. (48) (`preset="tuned"`), so that the feedback torque is a handwheel torque.
For each of the three tires (linear, brush, magic) the three surfaces run as one batch, and
`jaxsbw.step_response_metrics` reads steady state, response time, peak response time and
overshoot off the yaw rate, the lateral acceleration and the feedback torque.

On ice (mu = 0.1) the brush and Magic Formula tires cannot give 0.4 g: the axles saturate,
and the table shows what is left (about mu g of lateral acceleration).

Writes `results.json` and `results.md` to `--out`; `--docs` also writes the table into
docs/inputs.md under "## Step steer (ISO 7401 style)" (creating the file if needed and
leaving its other sections as they are).
"""

import argparse
import json
import math
import os
import time
from pathlib import Path

import numpy as np

import jaxsbw

DOCS = Path(__file__).resolve().parent.parent / "docs"
SECTION = "## Step steer (ISO 7401 style)"
V = 20.0  # m/s
T0 = 0.5  # s: the ramp starts here
AY_TARGET = 0.4 * 9.81  # m/s^2: steady lateral acceleration of the linear model on dry
SIGNALS = ("yaw_rate", "lateral_acceleration", "feedback_torque")
UNITS = dict(yaw_rate="rad/s", lateral_acceleration="m/s^2", feedback_torque="N m")
TIRES = ("linear", "brush", "magic")


def handwheel_amplitude(ay=AY_TARGET):
    """The handwheel angle (rad) whose steady lateral acceleration in the linear bicycle model
    is `ay` (m/s^2): a_y = V r, with r from the model's DC gain per front-wheel radian."""
    p = jaxsbw.paper_params("dry", V=V)
    A, B, _, _ = (np.asarray(x) for x in jaxsbw.bicycle_state_space(p))
    yaw_gain = -np.linalg.solve(A, B)[1, 0]  # (rad/s) per rad of front wheel
    return float(ay / (V * yaw_gain) * float(p.steering_ratio))


def windup_comparison(t1, amplitude):
    """Overshoot (%) of the yaw rate and the feedback torque, linear tire on dry, for the voltage
    limit with the default anti-windup, with none (the loop before it existed) and without the
    limit: how much of the step's overshoot is the controller's."""
    out = {}
    for label, overrides in (("clamp", {}), ("none", dict(ctrl_antiwindup="none")), ("no limit", dict(v_max=1e5))):
        p = jaxsbw.paper_params("dry", preset="tuned", V=V, road_input="flat", steer_input="ramp_hold", steer_t0=T0,
                                steer_ramp_time=jaxsbw.STEP_STEER_RAMP_TIME, steer_amp=amplitude, **overrides)
        traj = jaxsbw.simulate(p, t1=t1)
        out[label] = {sig: jaxsbw.step_response_metrics(traj, sig)["overshoot"] for sig in ("yaw_rate", "feedback_torque")}
        out[label]["saturated_percent"] = 100 * float(np.mean(np.abs(np.asarray(traj.motor_voltage)) >= p.v_max))
    return out


def run(t1, amplitude, tires=TIRES):
    rows = {}
    for tire in tires:
        traj = jaxsbw.simulate_surfaces(
            t1=t1, throw=False, preset="tuned", tire=tire, V=V, road_input="flat", steer_input="ramp_hold",
            steer_t0=T0, steer_ramp_time=jaxsbw.STEP_STEER_RAMP_TIME, steer_amp=amplitude,
        )
        for i, surface in enumerate(jaxsbw.SURFACES):
            one = type(traj)(**{f: getattr(traj, f)[i] for f in traj.__dataclass_fields__})
            row = dict(status=one.message)
            for signal in SIGNALS:
                try:
                    row[signal] = jaxsbw.step_response_metrics(one, signal)
                except ValueError as e:
                    row[signal] = dict(error=str(e))
            # The front axle's peak slip, to say whether the tire saturated; the side slip's drift
            # and the yaw rate's spread over the last second, to say whether the car settled.
            row["peak_front_slip_deg"] = float(np.degrees(np.max(np.abs(np.asarray(one.alpha_f)))))
            t, beta, r = (np.asarray(x) for x in (one.t, one.beta, one.yaw_rate))
            last = t >= t[-1] - 1.0
            row["beta_drift_rad_s"] = float(np.polyfit(t[last], beta[last], 1)[0])
            row["yaw_rate_spread"] = float(np.ptp(r[last]) / abs(np.mean(r[last])))
            rows[(tire, surface)] = row
    return rows


def _cell(value, digits=3):
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "-"
    return f"{value:.{digits}g}"


def table(rows):
    head = ["tire", "surface"]
    for s in SIGNALS:
        short = dict(yaw_rate="r", lateral_acceleration="a_y", feedback_torque="T_fb")[s]
        head += [f"{short} steady ({UNITS[s]})", f"{short} T_R (s)", f"{short} T_peak (s)", f"{short} overshoot (%)"]
    head += ["beta drift (rad/s)", "r spread (%)"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for (tire, surface), row in rows.items():
        cells = [tire, surface]
        for s in SIGNALS:
            m = row[s]
            if "error" in m:
                cells += ["n/a"] * 4
                continue
            cells += [_cell(m["steady_state"], 4), _cell(m["response_time"]), _cell(m["peak_response_time"]),
                      f"{100 * m['overshoot']:.2f}"]
        cells += [f"{row['beta_drift_rad_s']:.1e}", f"{100 * row['yaw_rate_spread']:.2g}"]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def section(rows, amplitude, t1, compare=None):
    peaks = ", ".join(f"{t}/{s} {r['peak_front_slip_deg']:.1f} deg" for (t, s), r in rows.items() if s == "icy")
    errors = [f"{t}/{s} {sig}: {r[sig]['error']}" for (t, s), r in rows.items() for sig in SIGNALS if "error" in r[sig]]
    text = [
        SECTION,
        "",
        "Straight running at V = 20 m/s on a flat road, then a handwheel ramp of 0.15 s "
        f"(`jaxsbw.STEP_STEER_RAMP_TIME`) from t = {T0:g} s to {math.degrees(amplitude):.1f} deg, held to "
        f"t = {t1:g} s: the angle that gives 0.4 g of steady lateral acceleration in the linear bicycle "
        "model, the same on every surface and tire. ISO 7401 asks for a fast ramp (as we read it, a "
        "10%-90% rise within 0.15 s; a linear ramp of 0.15 s rises in 0.12 s). Tuned scale factors "
        "(`preset=\"tuned\"`), so the feedback torque is the handwheel torque the driver feels.",
        "",
        "Read off each trace by `jaxsbw.step_response_metrics`: the steady state is the mean over "
        "the last second; the response time T_R runs from the instant the handwheel passes 50% of "
        "its angle to the first instant the signal reaches 90% of its steady state, and the peak "
        "response time T_peak to its maximum (\"-\" where the signal approaches its steady state "
        "monotonically, with no peak: overshoot 0; a flat top, as on ice, is reached at T_peak with "
        "overshoot 0). r: yaw rate, a_y: lateral acceleration, T_fb: feedback torque.",
        "",
        table(rows),
        "",
        "The linear tire knows no friction: its rows differ between surfaces only in the feedback "
        "torque (the tuned scale factors of Eq. (48) differ per surface). With mu = 0.1 the brush and Magic Formula "
        "tires saturate on ice, as they should: 0.4 g is four times the grip. The lateral "
        f"acceleration stays near mu g = {0.1 * 9.81:.2f} m/s^2 and the front slip angle grows well "
        f"past the linear model's (peak front slip on ice: {peaks}). Neither car settles into a steady "
        "turn: with the brush tire both axles slide (this car has lf = lr and equal axle "
        "stiffnesses), so the yaw moment vanishes and the yaw rate keeps the value it had when grip "
        "ran out, above mu g / V, while the side slip drifts (column beta drift: a_y = V (dbeta/dt + "
        "r)); with the Magic Formula tire the force falls past its peak and the yaw rate oscillates "
        "(column r spread). On ice the \"steady state\" is therefore the last second's mean, and the "
        "times and overshoots are relative to it; the last two columns say where the car settled "
        "(drift and spread near zero).",
        "",
        "Measured by `.venv/bin/python experiments/step_steer.py --docs`.",
    ]
    if compare is not None:
        c = compare
        pct = lambda x: f"{100 * x:.2f}%"  # noqa: E731
        text[-1:-1] = [
            "The controller's part (linear tire, dry): the ramp asks more voltage than the 100 V limit "
            f"(at the limit in {c['clamp']['saturated_percent']:.1f}% of the samples). Without anti-windup "
            "(`ctrl_antiwindup=\"none\"`, the loop of earlier releases) the integral winds up during the ramp and "
            f"the yaw rate overshoots by {pct(c['none']['yaw_rate'])}, the feedback torque by "
            f"{pct(c['none']['feedback_torque'])}; with the default clamp {pct(c['clamp']['yaw_rate'])} and "
            f"{pct(c['clamp']['feedback_torque'])} (the table); without the limit {pct(c['no limit']['yaw_rate'])} and "
            f"{pct(c['no limit']['feedback_torque'])}.",
            "",
        ]
    if errors:
        text += ["", "Not computed: " + "; ".join(errors) + "."]
    return "\n".join(text) + "\n"


def write_section(path, body):
    """Replace (or append) the section of `path` whose "## " header is `body`'s first line,
    leaving the others (docs/inputs.md is shared with other analyses' sections)."""
    path = Path(path)
    header = body.splitlines()[0].rstrip()
    old = path.read_text() if path.exists() else "# Inputs and analyses\n"
    lines = old.splitlines(keepends=True)
    start = next((i for i, line in enumerate(lines) if line.rstrip() == header), None)
    if start is None:
        new = old.rstrip("\n") + "\n\n" + body
    else:
        end = next((i for i in range(start + 1, len(lines)) if lines[i].startswith("## ")), len(lines))
        tail = "".join(lines[end:])
        new = "".join(lines[:start]) + body + ("\n" + tail if tail else "")
    # Whole or not at all: a reader of docs/inputs.md never sees half a file.
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(new)
    os.replace(tmp, path)


def main(out="results/step_steer", smoke: bool = False, docs: bool = False, tires=TIRES, windup: bool = True):
    """Run the experiment; returns the results dict (also written to `out`). `tires`: the
    tires of the table; `windup`: also the anti-windup comparison (linear tire)."""
    start = time.perf_counter()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    t1 = 2.5 if smoke else 5.0
    amplitude = handwheel_amplitude()
    rows = run(t1, amplitude, tires)
    body = section(rows, amplitude, t1, windup_comparison(t1, amplitude) if windup else None)
    result = dict(config=dict(V=V, t0=T0, ramp_time=jaxsbw.STEP_STEER_RAMP_TIME, handwheel_rad=amplitude,
                              t1=t1, smoke=smoke),
                  rows={f"{t}/{s}": r for (t, s), r in rows.items()}, wall_time_s=time.perf_counter() - start)
    text = json.dumps(result, indent=2, default=float).replace("NaN", "null")
    (out / "results.json").write_text(text)
    (out / "results.md").write_text(body)
    if docs:
        write_section(DOCS / "inputs.md", body)
    print(body)
    return result


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--out", default="results/step_steer")
    parser.add_argument("--smoke", action="store_true")
    parser.add_argument("--docs", action="store_true")
    args = parser.parse_args()
    main(out=args.out, smoke=args.smoke, docs=args.docs)
