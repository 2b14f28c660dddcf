"""Tracking, voltage and current of the sampled-data position controller at the defaults.

Prints the figures quoted in docs/choices.md (the controller section) for each surface and
input, and the stability check of the discrete loop: the spectral radius of its transition
over one controller period, with and without the road load, at three controller periods.

    .venv/bin/python experiments/controller_tracking.py [--t1 10] [--smoke]
"""

import argparse

import numpy as np

import jaxsbw


def tracking_figures(params, t1, settle=2.0):
    traj = jaxsbw.simulate(params, t1=t1)
    amplitude = float(params.steer_amp / params.steering_ratio)
    error = np.asarray(traj.delta_ref - traj.delta_fw)
    after = np.asarray(traj.t) >= min(settle, t1 / 2)
    return dict(
        rms_error_pct=100 * np.sqrt(np.mean(error**2)) / amplitude,
        rms_error_after_settle_pct=100 * np.sqrt(np.mean(error[after] ** 2)) / amplitude,
        peak_voltage=float(np.max(np.abs(traj.motor_voltage))),
        peak_voltage_after_settle=float(np.max(np.abs(traj.motor_voltage[after]))),
        peak_current=float(np.max(np.abs(traj.motor_current))),
        peak_current_after_settle=float(np.max(np.abs(traj.motor_current[after]))),
        peak_lateral_acceleration=float(np.max(np.abs(traj.lateral_acceleration))),
        peak_tau_e=float(np.max(np.abs(traj.tau_e))),
        peak_feedback_torque=float(np.max(np.abs(traj.feedback_torque))),
    )


# Actuator, bicycle and the controller's integral: every loop state but the quarter car's.
STEERING = [i for i, name in enumerate(jaxsbw.STATE_NAMES) if name not in ("x1", "dx1", "x2", "dx2")]


def spectral_radius(params):
    """Largest |eigenvalue| of the steering loop's transition over one period (the quarter
    car, whose slowest mode decays at 0.28 1/s whatever the controller, left out)."""
    T = np.asarray(jaxsbw.closed_loop_transition(params))[np.ix_(STEERING, STEERING)]
    return float(np.max(np.abs(np.linalg.eigvals(T))))


def main(t1=10.0, smoke=False):
    # --smoke: 5 s of each input on dry, one period and stiffness at the extreme speeds (seconds;
    # the t1 of tests/test_loop.py's runs, so the test suite compiles these programs once).
    surfaces, periods, stiffnesses, speeds = (jaxsbw.SURFACES, (5e-4, 1e-3, 2e-3), (1e-6, 165000.0, 500000.0),
                                              (3.0, 5.0, 10.0, 20.0, 30.0, 40.0))
    if smoke:
        t1, surfaces, periods, stiffnesses, speeds = 5.0, ("dry",), (1e-3,), (165000.0,), (3.0, 40.0)
    rows = []
    for surface in surfaces:
        for steer in jaxsbw.STEER_INPUTS:
            figures = tracking_figures(jaxsbw.paper_params(surface, steer_input=steer), t1)
            rows.append((surface, steer, figures))
    keys = list(rows[0][2])
    print("| surface | input | " + " | ".join(keys) + " |")
    print("|---|---|" + "---|" * len(keys))
    for surface, steer, figures in rows:
        print(f"| {surface} | {steer} | " + " | ".join(f"{figures[k]:.4g}" for k in keys) + " |")
    print("\nspectral radius of the discrete steering loop over one period, worst (largest) over V in 3..40 m/s:")
    radii = {}
    for period in periods:
        for Cf in stiffnesses:
            values = [spectral_radius(jaxsbw.paper_params("dry", Cf=Cf, V=V, ctrl_period=period)) for V in speeds]
            radii[(period, Cf)] = max(values)
            # As a continuous decay rate: ln(radius) / Ts (1/s).
            print(f"  Ts = {period * 1e3:g} ms, Cf = {Cf:g} N/rad: {max(values):.6f} "
                  f"(slowest decay {np.log(max(values)) / period:.3g} 1/s)")
    return rows, radii


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--t1", type=float, default=10.0)
    parser.add_argument("--smoke", action="store_true")
    args = parser.parse_args()
    main(t1=args.t1, smoke=args.smoke)
