"""The road-wheel controller's gains on the sampled model: eigenvalue tables and the search.

Below the voltage limit the sampled loop is `x_{k+1} = T x_k` (`jaxsbw.closed_loop_transition`),
and `T` is affine in the feedback gains: `T = T0 + kp Tp + ki Ti + kd Td + kt Tt + kc Tc`
(each gain multiplies one row of the held voltage). The script takes `T0` and the columns of
each gain from `closed_loop_transition` itself at V = 3..40 m/s, with the paper's road load and
with the wheel unloaded (`Cf` -> 0), with the paper's tire and with relaxing tires (`relax_f`
0.4 m, `relax_r` 0.5 m), and prints, for a set of gains, every oscillatory mode of the steering
loop (actuator, bicycle, tire lags, integral) as natural frequency and damping ratio
(`s = ln(z) / Ts`), each labelled: `s` a steering mode, `v` the vehicle's own mode (the one
nearest a mode of the bicycle with the front wheel held, `jaxsbw.bicycle_state_space`, which no
steering gain can move far: with the wheel unloaded the vehicle does not act on the wheel at
all), `h` a structural mode above 300 Hz; then the tracking error at 10 m/s on the dry road.
docs/choices.md quotes it.

    .venv/bin/python experiments/controller_design.py [--smoke] [--search]

`--search` reruns the search that found the `"sbw"` preset's gains (a few minutes).
"""

import argparse

import numpy as np

import jaxsbw
from jaxsbw._model.presets import SBW_VALUES

SUSPENSION = ("x1", "dx1", "x2", "dx2")  # the quarter car: not coupled to the steering loop
SPEEDS = (3.0, 4.0, 5.0, 7.0, 10.0, 15.0, 20.0, 25.0, 30.0, 35.0, 40.0)
LOADS = (165000.0, 1e-6)
RELAX = dict(relax_f=SBW_VALUES["relax_f"], relax_r=SBW_VALUES["relax_r"])
GAINS = ("ctrl_kp", "ctrl_ki", "ctrl_kd", "ctrl_kt", "ctrl_kc", "ctrl_ff")  # ff: tracking only
STRUCTURAL = 300.0  # Hz: the actuator's own modes lie above
VEHICLE_FRACTION = 0.9  # a vehicle mode keeps min(0.3, this times its wheel-held damping)
# The gain set an earlier search (Nelder-Mead over kp, ki, kd, kt, kc, ff from a grid's best)
# found for the paper's tire, rounded: docs/choices.md explains why it is not the default.
DAMPED = (3.1e4, 1.1e6, 530.0, 6.75e4, 0.62, 2.26)
SBW = tuple(SBW_VALUES[name] for name in GAINS)
DESIGNS = {
    "old defaults (PID + feed-forward)": (1.2e4, 2e5, 300.0, 0.0, 0.0, 1.0),
    "best PID within 2% tracking (grid search)": (2159.0, 5.623e4, 0.0, 0.0, 0.0, 1.0),
    "damped set (PID + tie-rod wind-up + current feedback)": DAMPED,
    "sbw preset (the same feedbacks, chosen with relaxation)": SBW,
}


def steering_rows(relax):
    names = jaxsbw.state_names(relax)
    return [i for i, name in enumerate(names) if name not in SUSPENSION]


def basis(V, Cf, relax=False):
    zero = dict.fromkeys(GAINS[:5], 0.0)
    rows = steering_rows(relax)

    def T(**g):
        p = jaxsbw.paper_params("dry", V=V, Cf=Cf, **(RELAX if relax else {}), **{**zero, **g})
        return np.asarray(jaxsbw.closed_loop_transition(p))[np.ix_(rows, rows)]

    T0 = T()
    return T0, [T(**{name: 1.0}) - T0 for name in GAINS[:5]]


def wheel_held(V, relax=False):
    """The vehicle's own oscillatory modes, `s` (1/s), with the front wheel held at zero."""
    p = jaxsbw.paper_params("dry", V=V, **(RELAX if relax else {}))
    s = np.linalg.eigvals(np.asarray(jaxsbw.bicycle_state_space(p)[0]))
    return s[s.imag > 1e-9]


def modes(T, held=(), Ts=1e-3):
    """`(frequency [Hz], damping ratio, label)` of each oscillatory mode of `T` (one of each
    pair), in frequency order, and the spectral radius."""
    z = np.linalg.eigvals(T)
    s = np.log(z.astype(complex)) / Ts
    keep = np.where(z.imag > 1e-12)[0]
    s = s[keep][np.argsort(np.abs(s[keep]))]
    f, zeta = np.abs(s) / (2 * np.pi), -s.real / np.abs(s)
    label = np.where(f > STRUCTURAL, "h", "s").astype("<U1")
    for sv in held:  # the closed-loop mode nearest each wheel-held vehicle mode
        label[np.argmin(np.abs(s - sv) + 1e9 * (label != "s"))] = "v"
    return f, zeta, label, np.max(np.abs(z))


def cases(speeds, relax=(False, True)):
    return {(V, Cf, r): (basis(V, Cf, r), wheel_held(V, r)) for r in relax for V in speeds for Cf in LOADS}


def requirements(gains, bases):
    """`(smallest damping ratio of a steering mode in 1-100 Hz, smallest margin of a vehicle mode
    over min(0.3, VEHICLE_FRACTION times its wheel-held damping), smallest margin of a structural
    mode's damping over its open-loop value (in frequency order), largest spectral radius)`."""
    worst, vehicle, margin, radius = 1.0, 1.0, 1.0, 0.0
    for (T0, Ts), held in bases.values():
        f0, z0, l0, _ = modes(T0)
        f, zeta, label, r = modes(T0 + sum(g * Tg for g, Tg in zip(gains, Ts)), held)
        radius = max(radius, r)
        band = (f >= 1) & (f <= 100) & (label == "s")
        if band.any():
            worst = min(worst, zeta[band].min())
        for sv in held:
            j = np.argmin(np.abs(2 * np.pi * f * np.exp(1j * np.arccos(-zeta)) - sv) + 1e9 * (label != "v"))
            vehicle = min(vehicle, zeta[j] - min(0.3, VEHICLE_FRACTION * -sv.real / abs(sv)))
        hi, hi0 = zeta[label == "h"], z0[l0 == "h"]
        margin = min(margin, np.min(hi - hi0)) if len(hi) == len(hi0) else -1.0
    return worst, vehicle, margin, radius


def tracking(gains, V=10.0, t1=10.0, **overrides):
    """RMS of `delta_ref - delta_fw` over `t1` (s, 10 by default) of the default sine, in % of its amplitude."""
    p = jaxsbw.paper_params("dry", V=V, **dict(zip(GAINS, gains)), **overrides)
    traj = jaxsbw.simulate(p, t1=t1)
    e = np.asarray(traj.delta_ref - traj.delta_fw)
    return 100 * np.sqrt(np.mean(e**2)) / float(p.steer_amp / p.steering_ratio)


def search_score(gains, bases):
    """What the search maximised: the smallest of the three margins of `requirements` (the
    steering modes' damping over 0.3, three times the vehicle modes' margin, ten times the
    structural margin), -10 - radius for an unstable loop."""
    worst, vehicle, margin, radius = requirements(gains, bases)
    if radius >= 1.0:
        return -10.0 - radius
    return min(worst - 0.3, 3 * vehicle, 10 * margin)


def search(bases, samples=1500, seed=2):
    """Log-uniform samples of (kp, ki, kd, kt, kc) in a box, then Nelder-Mead (in the gains'
    logarithms) from the best three; ff is left at 1 (tracking checked after)."""
    from scipy.optimize import minimize

    rng = np.random.default_rng(seed)
    lo, hi = np.log([3e3, 3e4, 50.0, 3e3, 0.02]), np.log([1.5e5, 6e6, 5000.0, 4e5, 3.0])
    X = np.exp(lo + (hi - lo) * rng.random((samples, 5)))
    score = np.array([search_score(x, bases) for x in X])
    best = []
    for i in np.argsort(-score)[:3]:
        r = minimize(lambda u: -search_score(np.exp(u) * X[i], bases), np.zeros(5), method="Nelder-Mead",
                     options=dict(maxfev=2500, xatol=1e-5, fatol=1e-7, adaptive=True))
        best.append((-r.fun, np.exp(r.x) * X[i]))
        print(f"  from sample {score[i]:+.4f}: {-r.fun:+.4f} at " + ", ".join(f"{v:.4g}" for v in best[-1][1]))
    return max(best, key=lambda b: b[0])


def table(gains, bases):
    for (V, Cf, r), ((T0, Ts), held) in bases.items():
        T = T0 + sum(g * Tg for g, Tg in zip(gains, Ts)) if gains is not None else T0
        f, zeta, label, rad = modes(T, held)
        print(f"  V={V:4.0f} Cf={Cf:8.3g} relax={'0.4/0.5' if r else 'none   '}: "
              + ", ".join(f"{a:.1f} Hz/{b:.3f}{c}" for a, b, c in zip(f, zeta, label)) + f"  (radius {rad:.5f})")


def main(smoke=False, rerun_search=False, speeds=None, designs=None, tracking_t1=10.0):
    """Print the tables; return `{design: {"paper tire" | "relaxation 0.4/0.5 m": requirements,
    "tracking_percent": (without, with relaxation)}}` (`requirements` as the function of that
    name). `smoke`: the slowest and fastest speeds, two designs; `speeds`, `designs` (names of
    `DESIGNS`) and `tracking_t1` (s, `None`: no tracking runs) override."""
    speeds = ((SPEEDS[0], SPEEDS[-1]) if smoke else SPEEDS) if speeds is None else tuple(speeds)
    bases = cases(speeds)
    print("open loop (all gains 0); s steering, v vehicle (wheel held:", end=" ")
    print(", ".join(f"{V:g} m/s{' relaxed' if r else ''} " + "/".join(
        f"{abs(s) / (2 * np.pi):.2f} Hz {-s.real / abs(s):.3f}" for s in wheel_held(V, r))
        for V in speeds for r in (False, True)) + "), h structural:")
    table(None, bases)
    if designs is None:
        designs = DESIGNS if not smoke else {k: v for k, v in DESIGNS.items() if k.startswith(("old", "sbw"))}
    else:
        designs = {k: DESIGNS[k] for k in designs}
    results = {}
    for name, gains in designs.items():
        print(f"\n{name}: " + ", ".join(f"{g}={v:g}" for g, v in zip(GAINS, gains)))
        table(gains, bases)
        results[name] = {}
        for r in (False, True):
            sub = {k: v for k, v in bases.items() if k[2] == r}
            worst, vehicle, margin, radius = requirements(gains, sub)
            label = "relaxation 0.4/0.5 m" if r else "paper tire"
            results[name][label] = (worst, vehicle, margin, radius)
            print(f"  {label}: smallest damping ratio of a steering mode "
                  f"1-100 Hz: {worst:.3f}; vehicle modes' margin: {vehicle:+.3f}; structural modes over open loop, "
                  f"smallest margin: {margin:+.2e}; largest spectral radius {radius:.5f}")
        if tracking_t1 is not None:
            plain, relaxed = tracking(gains, t1=tracking_t1), tracking(gains, t1=tracking_t1, **RELAX)
            results[name]["tracking_percent"] = (plain, relaxed)
            print(f"  RMS tracking error at 10 m/s dry over {tracking_t1:g} s: {plain:.2f}% of the amplitude, with "
                  f"relaxation {relaxed:.2f}%")
        if not smoke and tracking_t1 is not None:  # tracking_t1=None: no tracking runs at all
            for V in (20.0, 34.0):
                print(f"  RMS tracking error at {V:g} m/s dry without the voltage limit: "
                      f"{tracking(gains, V, t1=tracking_t1, v_max=1e5):.2f}%, with it "
                      f"{tracking(gains, V, t1=tracking_t1):.2f}%")
    if rerun_search:
        print("\nsearch (random samples, then Nelder-Mead):")
        best = search(bases)
        print(f"  best: {best[0]:+.4f} at " + ", ".join(f"{v:.4g}" for v in best[1]))
    return results


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--smoke", action="store_true")
    parser.add_argument("--search", action="store_true", help="rerun the search (a few minutes)")
    args = parser.parse_args()
    main(smoke=args.smoke, rerun_search=args.search)
