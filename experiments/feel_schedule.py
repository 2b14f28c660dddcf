"""The steady-state torque gradient over speed before and after tuning a factor schedule.

    .venv/bin/python experiments/feel_schedule.py [--surface dry] [--tire linear] [--network]

`jaxsbw.steady_state_handling(paper_params(surface, preset="tuned"), speeds)` at 5-40 m/s, then
`jaxsbw.tune_feel(targets, surface, speeds=(5, 10, 20, 30, 40))` for a constant target (1.5 N m
per m/s^2, the tuned preset's dry figure at 10 m/s) and for one that rises with speed (lighter
when parking, firmer on the motorway), with linear and monotone cubic interpolation; prints the
tables of docs/tuning.md ("Feel across speed"), including speeds between the knots. With
`--network`: a road-feel network trained over speeds (`make_dataset(..., with_speed=True)`) on
the tuned schedule, with the speed as an input and without it, and in the loop
(`jaxsbw.SpeedRoadFeel`) against the scheduled Eq. (48).
"""

import argparse
import time

import numpy as np

import jaxsbw

KNOTS = (5.0, 10.0, 20.0, 30.0, 40.0)
BETWEEN = (7.5, 15.0, 25.0, 35.0)


def rising(V):
    """A target that rises with speed (N m per m/s^2): 1.1 at 5 m/s, 1.8 at 40 m/s."""
    return 1.0 + 0.02 * V


def row(label, values):
    return f"| {label} | " + " | ".join(f"{v:.3g}" for v in values) + " |"


def network(schedule, surface, tire):
    """Train the road-feel network over speeds on the scheduled Eq. (48), with and without V."""
    data = dict(n_scenarios=12, t1=2.0, seed=0, subsample=20, preset="tuned", feel_schedule=schedule, tire=tire)
    x, y = jaxsbw.make_dataset(surface, with_speed=True, **data)
    rms = float(np.sqrt(np.mean(y**2)))
    print(f"network over speeds: {x.shape[0]} rows of 12 scenarios at V = {x[:, 3].min():.1f}-{x[:, 3].max():.1f} m/s")
    models = {}
    for label, cols in (("(X2, delta_fw, tau_e, V)", 4), ("(X2, delta_fw, tau_e)", 3)):
        start = time.perf_counter()
        model, history = jaxsbw.train_mlp(x[:, :cols], y, hidden=8, skip=True, max_steps=100, seed=0)
        err = float(np.sqrt(jaxsbw.mse(model, x[:, :cols], y))) / rms
        print(f"  inputs {label}: relative RMS error {err:.3g} ({history.stop_reason}, "
              f"{time.perf_counter() - start:.0f} s)")
        models[cols] = model
    for V in (7.5, 15.0, 22.5):
        p = jaxsbw.paper_params(surface, preset="tuned", tire=tire, V=V, feel_schedule=schedule)
        eq48 = jaxsbw.simulate(p, t1=2.0)
        net = jaxsbw.simulate(p, t1=2.0, road_feel=jaxsbw.SpeedRoadFeel(models[4]))
        ref = np.asarray(eq48.feedback_torque)
        err = np.sqrt(np.mean((np.asarray(net.feedback_torque) - ref) ** 2) / np.mean(ref**2))
        print(f"  in the loop at {V:g} m/s: feedback torque relative RMS error {err:.3g} (SpeedRoadFeel)")


TARGETS = (("1.5", 1.5), ("1 + 0.02 V", rising))
INTERPOLATIONS = ("linear", "monotone_cubic")


def main(surface="dry", tire="linear", with_network=False, targets=TARGETS, interpolations=INTERPOLATIONS,
         between=BETWEEN):
    """Print the tables; return `{(target name, interpolation): (FeelScheduleResult, wall s)}`.
    `targets` are `(name, N m per m/s^2 or a function of V)` pairs; `between` the speeds
    between the knots the tables add."""
    speeds = np.array(sorted(KNOTS + tuple(between)))
    base = jaxsbw.paper_params(surface, preset="tuned", tire=tire)
    before = jaxsbw.steady_state_handling(base, speeds)
    print(f"{surface}, preset tuned, {tire} tire: torque gradient at 0.1 g (N m per m/s^2)")
    print("| V (m/s) | " + " | ".join(f"{v:g}" for v in speeds) + " |")
    print("|---" * (speeds.size + 1) + "|")
    print(row("before (one factor set)", np.asarray(before.torque_gradient_at_0p1g)))
    results = {}
    for name, target in targets:
        for interpolation in interpolations:
            start = time.perf_counter()
            r = jaxsbw.tune_feel({"torque_gradient_at_0p1g": target}, surface, speeds=KNOTS,
                                 interpolation=interpolation, tire=tire)
            wall = time.perf_counter() - start
            after = jaxsbw.steady_state_handling(r.params, speeds)
            results[(name, interpolation)] = (r, wall)
            print(row(f"target {name}, {interpolation}", np.asarray(after.torque_gradient_at_0p1g)))
    print("| target 1 + 0.02 V | " + " | ".join(f"{rising(v):.3g}" for v in speeds) + " |")
    print()
    for (name, interpolation), (r, wall) in results.items():
        print(f"target {name}, {interpolation}: {r.stop_reason} after {len(r.history) - 1} iterations "
              f"({wall:.1f} s, compilation included), loss {r.history[-1]:.3g}")
        print("  b at the knots (A/rad):", " ".join(f"{v:.4g}" for v in r.factors[1]))
        print("  torque gradient at the knots:", " ".join(f"{v:.4f}" for v in r.after["torque_gradient_at_0p1g"]))
        print("  torque at 0.1 g at the knots (N m):",
              " ".join(f"{v:.3f}" for v in np.asarray(jaxsbw.steady_state_handling(r.params, np.array(KNOTS))
                                                      .torque_at_0p1g)))
    if with_network:
        network(results[("1.5", "monotone_cubic")][0].schedule, surface, tire)
    return results


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--surface", default="dry")
    parser.add_argument("--tire", default="linear")
    parser.add_argument("--network", action="store_true")
    args = parser.parse_args()
    main(args.surface, args.tire, args.network)
