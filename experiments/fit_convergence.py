"""A feel fit at motorway speed, where the default feel's bounds bind: the losses per iteration.

    .venv/bin/python experiments/fit_convergence.py [--V 27.78] [--method gauss_newton] [--max-steps 50]

`fit_scale_factors(default_feel(), t1=10, dt=0.01, V=V)`; prints the loss history, the stop
reason, the factors, the feel report and the warning, for docs/tuning.md.
"""

import argparse
import time
import warnings

import numpy as np

import jaxsbw


def main(V=27.78, method="gauss_newton", max_steps=50, t1=10.0, dt=0.01):
    """Run the fit; print its history and report; return the `FitResult`."""
    start = time.perf_counter()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", jaxsbw.ConvergenceWarning)
        fit = jaxsbw.fit_scale_factors(jaxsbw.default_feel(), t1=t1, dt=dt, V=V, method=method, max_steps=max_steps)
    print(f"{method}, V={V} m/s: {fit.stop_reason} after {len(fit.history) - 1} iterations, "
          f"converged={fit.converged}, {time.perf_counter() - start:.0f} s")
    accepted = np.concatenate([[True], np.diff(fit.history) != 0])
    print("losses (a repeated value is a rejected, halved step):")
    print(" ".join(f"{v:.6g}" for v in fit.history))
    print("distinct losses:", " ".join(f"{v:.6g}" for v in fit.history[accepted]))
    for s, f in zip(fit.surfaces, fit.scale_factors):
        print(f"  {s}: a={f[0]:.4g} A/cm, b={f[1]:.4g} A/rad, c={f[2]:.4g} A/(N m)")
    traj = jaxsbw.simulate_factors(fit.scale_factors, t1=t1, dt=dt, V=V)
    for s, r in jaxsbw.default_feel().report(traj.feedback_torque, traj, fit.surfaces).items():
        print(f"  {s}: peak {r['peak_torque']:.3f} N m (band {r['peak_band']}), dT/da_y {r['torque_gradient']:.3f} "
              f"(target {r['target_torque_gradient']}), relative RMS error {r['relative_rms_error']:.3f}, "
              f"below previous: {r['below_previous']}")
    print(f"  peak lateral acceleration {float(np.max(np.abs(traj.lateral_acceleration))):.2f} m/s^2")
    for w in caught:
        print("warning:", w.message)
    return fit


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--V", type=float, default=27.78)
    parser.add_argument("--method", default="gauss_newton")
    parser.add_argument("--max-steps", type=int, default=50)
    args = parser.parse_args()
    main(args.V, args.method, args.max_steps)
