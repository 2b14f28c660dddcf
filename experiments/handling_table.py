"""The steady-state handling table of docs/handling.md, checked against slow-ramp simulations.

    .venv/bin/python experiments/handling_table.py [--preset tuned] [--tires linear,brush]

For each speed, `jaxsbw.steady_state_handling` gives the feedback-torque gradient at 0 g and at
0.1 g; a ramp-and-hold simulation in the style of ISO 4138 (handwheel ramped over 10 s to the
angle of 0.2 g, then held 3 s, flat road) gives the same gradient as the least-squares slope of
the feedback torque against the lateral acceleration between 0.05 g and 0.15 g of the ramp,
and the torque at the end of the hold against the steady torque at that lateral acceleration.
Prints a Markdown table.
"""

import argparse
import time

import numpy as np

import jaxsbw

SPEEDS = (5.0, 10.0, 20.0, 30.0, 40.0)


def ramp_check(params, V, handwheel_per_ay, ramp_time=10.0, hold_time=3.0):
    """The slow ramp at `V`: `(slope of the torque over 0.05-0.15 g of the ramp (N m per m/s^2),
    the torque at the end of the hold (N m), the steady torque at that lateral acceleration
    (N m), that lateral acceleration (m/s^2))`."""
    g = float(params.g)
    amp = 0.2 * g * handwheel_per_ay
    p = params.replace(V=V, steer_input="ramp_hold", road_input="flat", steer_amp=amp, steer_t0=0.5,
                       steer_ramp_time=ramp_time)
    traj = jaxsbw.simulate(p, t1=0.5 + ramp_time + hold_time, dt=0.01)
    ay = np.asarray(traj.lateral_acceleration)
    T = np.asarray(traj.feedback_torque)
    t = np.asarray(traj.t)
    window = (t < 0.5 + ramp_time) & (ay > 0.05 * g) & (ay < 0.15 * g)
    slope = np.polyfit(ay[window], T[window], 1)[0]
    steady = jaxsbw.steady_state_handling(p, [V], lateral_accelerations=np.array([0.0, ay[-1]]))
    return slope, T[-1], float(steady.torque[0, 1]), ay[-1]


def main(preset="tuned", surface="dry", tires=("linear", "brush"), speeds=SPEEDS, ramp_time=10.0, hold_time=3.0):
    """Print the table; return its rows, `{(tire, V): dict}` (N m, m/s^2)."""
    print("| tire | V (m/s) | dT/da_y at 0 g | dT/da_y at 0.1 g | slow ramp, 0.05-0.15 g | T at 0.1 g (N m) | "
          "end of hold: simulated / steady (N m) |")
    print("|---|---|---|---|---|---|---|")
    rows = {}
    for tire in tires:
        params = jaxsbw.paper_params(surface, preset=preset, tire=tire)
        start = time.perf_counter()
        r = jaxsbw.steady_state_handling(params, speeds)
        elapsed = time.perf_counter() - start
        for i, V in enumerate(speeds):
            handwheel_per_ay = float(r.handwheel_angle_at_0p1g[i]) / (0.1 * float(params.g))
            slope, T_end, T_steady, ay_end = ramp_check(params, V, handwheel_per_ay, ramp_time, hold_time)
            rows[(tire, V)] = dict(gradient_at_0g=float(r.torque_gradient_at_0g[i]),
                                   gradient_at_0p1g=float(r.torque_gradient_at_0p1g[i]), ramp_slope=slope,
                                   torque_at_0p1g=float(r.torque_at_0p1g[i]), end_of_hold=T_end,
                                   steady_at_end=T_steady, ay_end=ay_end)
            print(f"| {tire} | {V:g} | {float(r.torque_gradient_at_0g[i]):.4f} | "
                  f"{float(r.torque_gradient_at_0p1g[i]):.4f} | {slope:.4f} | {float(r.torque_at_0p1g[i]):.4f} | "
                  f"{T_end:.6f} / {T_steady:.6f} at {ay_end:.3f} m/s^2 |", flush=True)
        print(f"<!-- {tire}: steady_state_handling {elapsed:.1f} s (compilation included) -->")
    return rows


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="tuned")
    parser.add_argument("--surface", default="dry")
    parser.add_argument("--tires", default="linear,brush")
    args = parser.parse_args()
    main(args.preset, args.surface, tuple(args.tires.split(",")))
