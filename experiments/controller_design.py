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
GAINS = ("ctrl_kp", "ctrl_ki", "ctrl_kd", "ctrl_kt", "ctrl_kc")
DESIGNS = {
    "old defaults (PID + feed-forward)": (1.2e4, 2e5, 300.0, 0.0, 0.0),
    "best PID within 2% tracking (grid search)": (2159.0, 5.623e4, 0.0, 0.0, 0.0),
    "PI + tie-rod wind-up + current feedback": (3.558e4, 8.489e5, 0.0, 9.82e4, 0.6107),
}


def basis(V, Cf):
    zero = dict.fromkeys(GAINS, 0.0)

    def T(**g):
        p = jaxsbw.paper_params("dry", V=V, Cf=Cf, **{**zero, **g})
        return np.asarray(jaxsbw.closed_loop_transition(p))[np.ix_(STEERING, STEERING)]

    T0 = T()
    return T0, [T(**{name: 1.0}) - T0 for name in GAINS]


def modes(T, Ts=1e-3):
    z = np.linalg.eigvals(T)
    s = np.log(z.astype(complex)) / Ts
    keep = z.imag > 1e-12
    return np.abs(s[keep]) / (2 * np.pi), -s[keep].real / np.abs(s[keep]), np.max(np.abs(z))


def tracking(gains, V=10.0):
    p = jaxsbw.paper_params("dry", V=V, **dict(zip(GAINS, gains)))
    traj = jaxsbw.simulate(p, t1=10.0)
    e = np.asarray(traj.delta_ref - traj.delta_fw)
    return 100 * np.sqrt(np.mean(e**2)) / float(p.steer_amp / p.steering_ratio)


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
        print(f"  smallest damping ratio 1-100 Hz: {worst:.3f}; RMS tracking error at 10 m/s dry: "
              f"{tracking(gains):.2f}% of the amplitude")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--smoke", action="store_true")
    main(smoke=parser.parse_args().smoke)
