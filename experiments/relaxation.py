"""Tire relaxation (docs/model.md section 9): what the lag does to the loop at the defaults.

Prints, for 3-40 m/s and relaxation lengths 0 (the paper) and 0.4 m front / 0.5 m rear:
the oscillatory modes of the sampled-data loop between 1 and 100 Hz with their damping
ratios (from `closed_loop_transition`), its spectral radius, the time constant of the
aligning moment's lag identified from a simulated step, and a 2 s default sine's status,
peak front-wheel tracking error and fraction of samples at the voltage limit.

    .venv/bin/python experiments/relaxation.py [--speeds 3 5 10 20 40] [--t1 2]
"""

import argparse

import numpy as np

import jaxsbw

LENGTHS = (0.4, 0.5)  # m, front and rear: passenger-car tires (docs/model.md section 9)


def modes(params, low=1.0, high=100.0):
    """`[(f Hz, damping ratio)]` of the loop's oscillatory modes in `[low, high]` Hz, and the
    spectral radius of its transition over one period."""
    T = np.asarray(jaxsbw.closed_loop_transition(params))
    ev = np.linalg.eigvals(T)
    s = np.log(ev.astype(complex)) / params.ctrl_period
    pairs = sorted((abs(x.imag) / (2 * np.pi), -x.real / abs(x)) for x in s if x.imag > 0)
    return [(f, z) for f, z in pairs if low <= f <= high], float(np.max(np.abs(ev)))


def lag_time_constant(params, t1=0.3):
    """The aligning moment's lag behind the kinematic slip, `tau` with
    `tau d(tau_e)/dt = Cf (tp + tm) alpha_f - tau_e`, fitted to a simulated step (s)."""
    p = params.replace(steer_input="step", steer_t0=0.0, steer_amp=0.05, road_input="flat")
    traj = jaxsbw.simulate(p, t1=t1)
    k = float(p.Cf * (p.tp + p.tm))
    tau_e, drive, t = np.asarray(traj.tau_e), k * np.asarray(traj.alpha_f), np.asarray(traj.t)
    rise = np.diff(tau_e)
    area = 0.5 * np.diff(t) * ((drive - tau_e)[1:] + (drive - tau_e)[:-1])
    return float(np.dot(area, rise) / np.dot(rise, rise))


def sine_run(params, t1):
    traj = jaxsbw.simulate(params, t1=t1, throw=False)
    amplitude = float(params.steer_amp / params.steering_ratio)
    error = np.asarray(traj.delta_ref - traj.delta_fw)
    at_limit = np.mean(np.abs(np.asarray(traj.motor_voltage)) >= float(params.v_max) * (1 - 1e-12))
    return dict(message=str(traj.message), peak_error_pct=100 * float(np.nanmax(np.abs(error))) / amplitude,
                saturated_fraction=float(at_limit))


def main(speeds=(3.0, 5.0, 10.0, 20.0, 40.0), t1=2.0):
    rows = []
    for V in speeds:
        for lengths in ((0.0, 0.0), LENGTHS):
            p = jaxsbw.paper_params("dry", V=V, relax_f=lengths[0], relax_r=lengths[1])
            found, radius = modes(p)
            row = dict(V=V, relax=lengths, modes=found, spectral_radius=radius, **sine_run(p, t1))
            if p.relaxation:
                row["lag_s"], row["sigma_over_V_s"] = lag_time_constant(p), lengths[0] / V
            rows.append(row)
            shown = ", ".join(f"{f:.1f} Hz {z:.3f}" for f, z in found)
            lag = f"  lag {row['lag_s'] * 1e3:.2f} ms (sigma_f/V {row['sigma_over_V_s'] * 1e3:.2f})" if p.relaxation else ""
            print(f"V {V:4.0f} m/s  relax {lengths}  rho {radius:.6f}  modes [{shown}]{lag}  sine {t1:g} s: "
                  f"{row['message']}, peak error {row['peak_error_pct']:.0f}% of the amplitude, "
                  f"at the limit {100 * row['saturated_fraction']:.1f}%")
    return rows


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--speeds", type=float, nargs="+", default=[3.0, 5.0, 10.0, 20.0, 40.0])
    parser.add_argument("--t1", type=float, default=2.0)
    args = parser.parse_args()
    main(tuple(args.speeds), args.t1)
