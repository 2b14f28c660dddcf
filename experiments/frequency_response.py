"""Frequency response of the loop below the voltage limit (docs/inputs.md): Bode plots per
surface, and the agreement of `jaxsbw.frequency_response` with the steady state of simulated
sines.

    .venv/bin/python experiments/frequency_response.py [--out results/frequency_response] [--docs] [--smoke]

For every surface, input and check frequency the loop is simulated from rest with that input
as a sine (small enough that the voltage stays below v_max) and the amplitude and phase of
every output are fitted by least squares over the last whole periods; the fit also takes the
free oscillation of the quarter car's sprung mass (decaying at 0.3-0.7 1/s, too slowly to wait
for), with its eigenvalue from the quarter car's own matrix. Printed: the largest relative
error `|G_fit - G| / |G|` over the check frequencies, per surface, input and output, and the
resonances read off the curves. `--docs` writes the Bode plots to docs/ and this experiment's
section, "## Frequency response", into docs/inputs.md (the other sections are left as they are).
"""

import argparse
import json
from pathlib import Path

import numpy as np
from _load import sibling

import jaxsbw
from jaxsbw import RESPONSE_OUTPUTS, gain_unit, plot_bode

# The pairs `jaxsbw response` plots.
PAIRS = (
    ("delta_sw", "feedback_torque"),
    ("delta_sw", "yaw_rate"),
    ("delta_sw", "lateral_acceleration"),
    ("w", "x2"),
    ("w", "feedback_torque"),
)
INPUT_LABELS = {"delta_sw": "handwheel angle delta_sw", "w": "road height w"}

DOCS = Path(__file__).resolve().parent.parent / "docs"
AMPLITUDES = {"delta_sw": 0.01, "w": 1e-3}  # rad, m: far below the voltage limit (checked)


def fitted_gains(traj, f, amp, t0, modes=()):
    """`G` of every output from `y_k = amp Im(G e^{j w t_k}) + free modes` over `t_k >= t0`."""
    t = np.asarray(traj.t)
    keep = t >= t0 - 1e-9
    t = t[keep]
    w = 2 * np.pi * f
    columns = [np.sin(w * t), np.cos(w * t)]
    for lam in modes:
        columns += [np.exp(lam.real * t) * np.cos(lam.imag * t), np.exp(lam.real * t) * np.sin(lam.imag * t)]
    basis = np.stack(columns, axis=1)
    out = {}
    for name in RESPONSE_OUTPUTS:
        coef, *_ = np.linalg.lstsq(basis, np.asarray(getattr(traj, name))[keep], rcond=None)
        out[name] = (coef[0] + 1j * coef[1]) / amp
    return out


def agreement(params, check_freqs, t1, t0):
    """Largest relative error over `check_freqs` per input and driven output, and the peak
    voltage of the simulations (V)."""
    A = np.asarray(jaxsbw.quarter_car_state_space(params)[0])
    lam = np.linalg.eigvals(A)
    slow = lam[(lam.real > -3.0) & (lam.imag >= 0)]  # undecayed by t0: exp(-3 t0) ~ 1e-5 and less
    errors, peak_voltage = {}, 0.0
    for input, amp in AMPLITUDES.items():
        gains = jaxsbw.frequency_response(params, check_freqs, input=input)
        errors[input] = {}
        for i, f in enumerate(check_freqs):
            amps = dict(steer_amp=amp, w_amp=0.0) if input == "delta_sw" else dict(steer_amp=0.0, w_amp=amp)
            traj = jaxsbw.simulate(params.replace(steer_freq=f, road_freq=f, **amps), t1=t1)
            peak_voltage = max(peak_voltage, float(np.max(np.abs(traj.motor_voltage))))
            fitted = fitted_gains(traj, f, amp, t0, slow if input == "w" else ())
            for name in RESPONSE_OUTPUTS:
                g = complex(gains[name][i])
                if g != 0:  # the half of the loop the input does not drive has a zero gain
                    err = abs(fitted[name] - g) / abs(g)
                    errors[input][name] = max(errors[input].get(name, 0.0), err)
    return errors, peak_voltage


def resonances(freqs, gains):
    """Frequency (Hz) and magnitude of the largest gain of each pair."""
    out = {}
    for (input, output), g in gains.items():
        k = int(np.argmax(np.abs(g)))
        out[f"{input} -> {output}"] = dict(peak_hz=float(freqs[k]), peak_gain=float(np.abs(g[k])),
                                           unit=gain_unit(output, input), low_freq_gain=float(np.abs(g[0])))
    return out


SECTION = "## Frequency response"


def section(report, freqs, check_freqs, t1, t0):
    """This experiment's section of docs/inputs.md, from its measured `report`."""
    error_rows = []
    for surface, row in report.items():
        for input, errs in row["max_relative_error"].items():
            cells = " | ".join(f"{errs[name]:.1e}" if name in errs else "- (gain 0)" for name in RESPONSE_OUTPUTS)
            error_rows.append(f"| {surface} | {input} | {cells} |")
    peak_rows = []
    for surface, row in report.items():
        cells = " | ".join(f"{r['low_freq_gain']:.4g}; {r['peak_gain']:.4g} at {r['peak_hz']:.3g} Hz"
                           for r in row["resonances"].values())
        peak_rows.append(f"| {surface} | {cells} |")
    pair_units = " | ".join(f"{i} -> {o} ({gain_unit(o, i)})" for i, o in PAIRS)
    return "\n".join([
        SECTION,
        "",
        "`jaxsbw.frequency_response(params, freqs, input=\"delta_sw\", outputs=None)` gives the complex gain of "
        "the sampled-data loop below the voltage limit, from the handwheel angle `delta_sw` (rad) or the road "
        "height `w` (m) to `delta_fw` (rad), `yaw_rate` (rad/s), `lateral_acceleration` (m/s^2), `tau_e` "
        "(N m), `x2` (m), `road_feel_current` (A) and `feedback_torque` (N m), each in the output's unit per "
        "unit of the input (`jaxsbw.SIGNAL_UNITS`; e.g. N m/rad, m/m). Batched `Params` (leaves `(batch,)`) "
        "give `(batch, len(freqs))`, and `jax.grad` reaches every numeric parameter.",
        "",
        "What is linearised: the loop as the engine runs it (docs/engine.md) with the voltage clip removed, "
        "the linear tire (every tire of `jaxsbw.AbstractTire` has its slope at zero slip, so this is also "
        "the brush and Magic Formula tires' linearisation about straight running, docs/tires.md) and "
        "Eq. (48). The engine carries a sine input in two oscillator rows of its state, so its one-period "
        "map without the clip, `zeta_{k+1} = Psi zeta_k`, holds the exact input maps of a sinusoid. Split "
        "into the 14 loop states `x` (`jaxsbw.STATE_NAMES`) and the input's oscillator `o`:",
        "",
        "    x_{k+1} = A x_k + B_o o_k,    o_{k+1} = R(omega Ts) o_k,    y_k = C_x x_k + C_o o_k",
        "",
        "The complex input `e^{j omega t}` is the oscillator `o_k = (1, j) e^{j omega t_k}` (its rows are the "
        "input and its rate over omega), an eigenvector of the rotation `R` with eigenvalue "
        "`z = e^{j omega Ts}`, so at the controller's samples `t_k = k Ts` the steady state is",
        "",
        "$$G(f) = C_x (zI - A)^{-1} B_o \\binom{1}{j} + C_o \\binom{1}{j}, \\qquad z = e^{j 2 \\pi f T_s},$$",
        "",
        "with `T_s = ctrl_period`.",
        "",
        "- The handwheel enters only through the controller's samples: the reference `delta_sw / "
        "steering_ratio` and its exact rate, `j 2 pi f` times the angle, in the feed-forward and the "
        "derivative term (docs/model.md, the sampled controller). A measured trace (`simulate(..., "
        "steering=)`) is differentiated by the backward difference instead, so a sine given as a trace "
        "has the rate `(1 - z^-1) / Ts` times the angle, not `j 2 pi f`; the two agree for `2 pi f Ts` "
        "small (at 20 Hz the same magnitude to 0.07% and 3.6 degrees of phase lag: half a period of delay).",
        "- The road acts on the quarter car continuously between the samples; the discrete input map is "
        "`integral_0^Ts e^{A_q (Ts - s)} B_w e^{j omega s} ds` (with `B_w` taking `w` and `dw/dt = j omega w`, "
        "Eqs. (32)-(33)), which the engine's exponential of the quarter car with its road oscillator "
        "already is. The quarter car meets the rest of the loop only in Eq. (48), so from the road the "
        "current's gain is `100 a` times X2's (X2 in cm) and the torque's `Kwm` times that (Eq. 49).",
        "- The outputs that are not states (tau_e, Eq. 31, and the lateral acceleration `V (dbeta/dt + r)` "
        "from the bicycle states and `delta_fw`; the current and torque of Eqs. (48)-(49) from X2, "
        "`delta_fw` and tau_e) take their rows `C_x`, `C_o` from the engine's own signals, the function "
        "a simulation records them with.",
        "",
        "With the handwheel side (`handwheel=\"actuator\"`, docs/model.md section 13) the whole loop is "
        "linearised, the feedback motor's current loop included (its voltage limit removed; friction left "
        "out, docs/choices.md \"The handwheel side's damping\"): the driver's sine drives the handwheel side "
        "as the engine does (the robot's straight lines between samples, the driver's torque, or the arms' "
        "intended angle), and three outputs join, `delta_sw` (rad: the handwheel angle, a response with "
        "`driver=\"torque\"` or `\"hands\"`), `handwheel_torque` and `torsion_bar_torque` (N m). With "
        "`driver=\"torque\"` the input is `\"steering_torque\"` (N m) instead of `\"delta_sw\"`: "
        "`frequency_response(paper_params(\"dry\", preset=\"sbw\", driver=\"torque\"), freqs, "
        "input=\"steering_torque\", outputs=[\"delta_sw\"])` is the free handwheel's angle per N m of the "
        "driver's torque. tests/test_handwheel_loop.py checks it against a state space of the handwheel side "
        "written out in the test.",
        "",
        "A real input `sin(2 pi f t)` gives `|G| sin(2 pi f t_k + arg G)` at the samples once the loop's "
        "transients have died out; that is the steady state only where the loop is stable "
        "(`jaxsbw.closed_loop_transition`), and only below the voltage limit. Frequencies must lie in "
        "`0 < f < 1 / (2 ctrl_period)` (500 Hz at the default 1 ms).",
        "",
        "### Bode plots",
        "",
        f"Paper parameters (Table 1's scale factors), {freqs[0]:g}-{freqs[-1]:g} Hz. Low-frequency gain "
        f"(at {freqs[0]:g} Hz) and the peak of each pair: {pair_units}.",
        "",
        "| surface | " + " | ".join(f"{i} -> {o}" for i, o in PAIRS) + " |",
        "|---" * (len(PAIRS) + 1) + "|",
        *peak_rows,
        "",
        *[f"![Frequency response, {s}](inputs_frequency_response_{s}.png)" for s in report],
        "",
        "From the handwheel, the yaw rate is nearly flat up to a small peak near 2.2 Hz, by the slowest mode "
        "of the steering loop (eigenvalues -5.1 +- 14.4j 1/s of `closed_loop_transition`); the feedback "
        "torque and the lateral acceleration peak at 21.7 Hz, a lightly damped mode of the actuator whose "
        "eigenvector is mostly the rack's and the wheel's momenta (-9.7 +- 136j 1/s). These curves do not depend on the surface but through the scale factors of "
        "Eq. (48) (k2 moves only the quarter car). From the road, X2 follows the road at low frequency and "
        "peaks near the sprung mass's resonance, lower on the softer tires (k2); the torque is X2's curve scaled.",
        "",
        "### Agreement with simulated sines",
        "",
        f"For each surface, input and frequency ({', '.join(f'{f:g}' for f in check_freqs)} Hz) "
        f"`jaxsbw.simulate` runs the loop from rest for {t1:g} s with that input alone as a sine "
        f"(0.01 rad of handwheel, 1 mm of road; peak voltage "
        f"{max(r['peak_voltage_of_checks'] for r in report.values()):.3g} V, far below v_max); amplitude and "
        f"phase are fitted by least squares over t >= {t0:g} s (whole periods), together with the free "
        "oscillation of the sprung mass (it decays at 0.3-0.7 1/s, too slowly to wait for; its eigenvalue "
        "from `jaxsbw.quarter_car_state_space`). Largest `|G_fit - G| / |G|` over the frequencies:",
        "",
        "| surface | input | " + " | ".join(RESPONSE_OUTPUTS) + " |",
        "|---" * (len(RESPONSE_OUTPUTS) + 2) + "|",
        *error_rows,
        "",
        "tests/test_frequency.py checks the same to 1e-6 and, at 50 frequencies up to 450 Hz, matches "
        "python-control's response of a discrete loop built independently (scipy's `expm` of the plant's "
        "Jacobian, the controller written out) and of the continuous quarter car to 1e-10.",
        "",
        "### How to run",
        "",
        "    jaxsbw response --surface dry|wet|icy|all [--fmin 0.05] [--fmax 50] [--points 200] "
        "[--set NAME=VALUE ...] --out DIR",
        "",
        "writes `bode_<surface>.png` (the plots above) and `response_<surface>.csv`: a column `f [Hz]` and, "
        "for each pair, the gain's real and imaginary parts (`delta_sw_to_feedback_torque_re [N m/rad]`, ...). "
        "The figures and plots here come from `.venv/bin/python experiments/frequency_response.py --docs`.",
        "",
    ])


def main(out="results/frequency_response", points=200, fmin=0.05, fmax=50.0, check_freqs=(0.5, 2.0, 10.0),
         t1=6.0, t0=4.0, docs=False, smoke=False, surfaces=jaxsbw.SURFACES):
    """Run the experiment; returns the figures (also written to `out/results.json`)."""
    if smoke:
        points, check_freqs, t1, t0 = 5, (2.0,), 5.0, 3.0
    freqs = np.geomspace(fmin, fmax, points)
    report = {}
    for surface in surfaces:
        params = jaxsbw.paper_params(surface)
        gains = {}
        for input, output in PAIRS:
            gains[input, output] = np.asarray(jaxsbw.frequency_response(params, freqs, input=input)[output])
        errors, peak_voltage = agreement(params, list(check_freqs), t1, t0)
        report[surface] = dict(max_relative_error=errors, peak_voltage_of_checks=peak_voltage,
                               resonances=resonances(freqs, gains))
        if docs:
            panels = {}
            for input, output in PAIRS:
                label = f"{output} [{gain_unit(output, input)}]"
                panels.setdefault(f"from the {INPUT_LABELS[input]}", {})[label] = gains[input, output]
            plot_bode(freqs, panels, f"Frequency response below the voltage limit ({surface})",
                      DOCS / f"inputs_frequency_response_{surface}.png")
    print(f"check frequencies {list(check_freqs)} Hz; simulations of {t1} s fitted over t >= {t0} s")
    for surface, row in report.items():
        print(f"{surface}: peak voltage of the checks {row['peak_voltage_of_checks']:.3g} V")
        for input, errs in row["max_relative_error"].items():
            print(f"  from {input}: max relative error " + ", ".join(f"{k} {v:.1e}" for k, v in errs.items()))
        for pair, r in row["resonances"].items():
            print(f"  {pair}: |G| {r['low_freq_gain']:.4g} at {freqs[0]:g} Hz, peak {r['peak_gain']:.4g} "
                  f"{r['unit']} at {r['peak_hz']:.3g} Hz")
    Path(out).mkdir(parents=True, exist_ok=True)
    Path(out).joinpath("results.json").write_text(json.dumps(dict(check_freqs=list(check_freqs), t1=t1, t0=t0,
                                                           points=points, report=report), indent=1))
    if docs:
        sibling("step_steer").write_section(DOCS / "inputs.md", section(report, freqs, check_freqs, t1, t0))
    return report


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="results/frequency_response")
    parser.add_argument("--docs", action="store_true", help="write the Bode plots and the section of docs/inputs.md")
    parser.add_argument("--smoke", action="store_true")
    args = parser.parse_args()
    main(out=args.out, docs=args.docs, smoke=args.smoke)
