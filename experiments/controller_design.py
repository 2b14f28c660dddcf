"""The road-wheel controller's gains on the sampled model: eigenvalue tables and the search.

Below the voltage limit the sampled loop is `x_{k+1} = T x_k` (`jaxsbw.closed_loop_transition`),
and `T` is affine in the feedback gains: `T = T0 + kp Tp + ki Ti + kd Td + kt Tt + kc Tc`
(each gain multiplies one row of the held voltage). The script takes `T0` and the columns of
each gain from `closed_loop_transition` itself at V = 3..40 m/s, with the paper's road load and
with the wheel unloaded (`Cf` -> 0), and prints, for a set of gains, every oscillatory mode of
the steering loop (actuator, bicycle, integral) as natural frequency and damping ratio
(`s = ln(z) / Ts`), and the tracking error at 10 m/s on the dry road. docs/choices.md quotes it.

    .venv/bin/python experiments/controller_design.py [--smoke]
"""

import argparse

import numpy as np

import jaxsbw

STEERING = [0, 1, 2, 3, 4, 5, 6, 7, 8, 13]
SPEEDS = (3.0, 5.0, 10.0, 20.0, 30.0, 40.0)
LOADS = (165000.0, 1e-6)
GAINS = ("ctrl_kp", "ctrl_ki", "ctrl_kd", "ctrl_kt", "ctrl_kc", "ctrl_ff")  # ff: tracking only
# The gain set the search (Nelder-Mead over kp, ki, kd, kt, kc, ff from the grid's best, the
# objective below) found, rounded: docs/choices.md explains why it is not the default.
DAMPED = (3.1e4, 1.1e6, 530.0, 6.75e4, 0.62, 2.26)
DESIGNS = {
    "old defaults (PID + feed-forward)": (1.2e4, 2e5, 300.0, 0.0, 0.0, 1.0),
    "best PID within 2% tracking (grid search)": (2159.0, 5.623e4, 0.0, 0.0, 0.0, 1.0),
    "damped set (PID + tie-rod wind-up + current feedback)": DAMPED,
}


def basis(V, Cf):
    zero = dict.fromkeys(GAINS[:5], 0.0)

    def T(**g):
        p = jaxsbw.paper_params("dry", V=V, Cf=Cf, **{**zero, **g})
        return np.asarray(jaxsbw.closed_loop_transition(p))[np.ix_(STEERING, STEERING)]

    T0 = T()
    return T0, [T(**{name: 1.0}) - T0 for name in GAINS[:5]]


def modes(T, Ts=1e-3):
    z = np.linalg.eigvals(T)
    s = np.log(z.astype(complex)) / Ts
    keep = z.imag > 1e-12
    return np.abs(s[keep]) / (2 * np.pi), -s[keep].real / np.abs(s[keep]), np.max(np.abs(z))


def tracking(gains, V=10.0, **overrides):
    """RMS of `delta_ref - delta_fw` over 10 s of the default sine, in % of its amplitude."""
    p = jaxsbw.paper_params("dry", V=V, **dict(zip(GAINS, gains)), **overrides)
    traj = jaxsbw.simulate(p, t1=10.0)
    e = np.asarray(traj.delta_ref - traj.delta_fw)
    return 100 * np.sqrt(np.mean(e**2)) / float(p.steer_amp / p.steering_ratio)


def requirements(gains, bases):
    """`(smallest damping ratio in 1-100 Hz, smallest margin of a structural mode's damping over
    its open-loop value (modes above 300 Hz in frequency order), largest spectral radius)`."""
    worst, margin, radius = 1.0, 1.0, 0.0
    for T0, Ts in bases.values():
        f0, z0, _ = modes(T0)
        f, zeta, r = modes(T0 + sum(g * Tg for g, Tg in zip(gains, Ts)))
        radius = max(radius, r)
        band = (f >= 1) & (f <= 100)
        if band.any():
            worst = min(worst, zeta[band].min())
        hi, hi0 = zeta[np.argsort(f)][np.sort(f) > 300], z0[np.argsort(f0)][np.sort(f0) > 300]
        margin = min(margin, np.min(hi - hi0)) if len(hi) == len(hi0) else -1.0
    return worst, margin, radius


def search_objective(gains, bases):
    """What the search minimised: minus the smallest damping ratio, plus penalties for a
    structural mode less damped than open loop and for tracking beyond 1.9% at 10 m/s."""
    worst, margin, radius = requirements(gains, bases)
    if radius >= 0.99999:
        return 10.0 + radius
    return -worst + 50 * max(0.0, -margin) + 0.2 * max(0.0, tracking(gains) - 1.9)


def main(smoke=False):
    speeds = SPEEDS[::5] if smoke else SPEEDS
    bases = {(V, Cf): basis(V, Cf) for V in speeds for Cf in LOADS}
    print("open loop (all gains 0):")
    for (V, Cf), (T0, _) in bases.items():
        f, zeta, r = modes(T0)
        print(f"  V={V:4.0f} Cf={Cf:8.3g}: " + ", ".join(f"{a:.1f} Hz/{b:.3f}" for a, b in zip(f, zeta)))
    for name, gains in DESIGNS.items():
        print(f"\n{name}: " + ", ".join(f"{g}={v:g}" for g, v in zip(GAINS, gains)))
        worst = 1.0
        for (V, Cf), (T0, Ts) in bases.items():
            f, zeta, r = modes(T0 + sum(g * Tg for g, Tg in zip(gains, Ts)))
            band = (f >= 1) & (f <= 100)
            worst = min(worst, zeta[band].min()) if band.any() else worst
            print(f"  V={V:4.0f} Cf={Cf:8.3g}: " + ", ".join(f"{a:.1f} Hz/{b:.3f}" for a, b in zip(f, zeta))
                  + f"  (spectral radius {r:.5f})")
        _, margin, _ = requirements(gains, bases)
        print(f"  structural modes' damping over open loop, smallest margin: {margin:+.2e}")
        print(f"  smallest damping ratio 1-100 Hz: {worst:.3f}; RMS tracking error at 10 m/s dry: "
              f"{tracking(gains):.2f}% of the amplitude")
        if not smoke:
            for V in (20.0, 34.0):
                print(f"  RMS tracking error at {V:g} m/s dry without the voltage limit: "
                      f"{tracking(gains, V, v_max=1e5):.2f}%")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--smoke", action="store_true")
    main(smoke=parser.parse_args().smoke)
