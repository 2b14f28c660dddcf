"""How many exponential substeps a sampled trace needs with the nonlinear tires (docs/engine.md,
"The adaptive reference"), and what the second one costs.

1. **Accuracy**: the largest error of any signal (over its peak) of the exponential step with 1
   and 2 substeps per controller period against diffrax's Dopri8 at rtol 1e-10, driven for
   0.5 s by a random-walk handwheel trace and road trace (low-passed over 25 samples, as
   tests/test_traces.py draws them), for the brush and Magic Formula tires on ice at 20 m/s,
   wet at 30 m/s and dry at 10 m/s, over several seeds; on ice also rougher walks (low-passed
   over 5 and 1 samples; each label gives the handwheel trace's largest change per period over
   its range), a road trace alone (the analytic handwheel sine) and a driver's torque trace
   through the handwheel side.
2. **Cost**: a brush-tire sweep driven by one handwheel trace (`n` scenarios at 6-34 m/s on
   wet, `t1` s, the default metrics), best of `repeats` calls after the first (compilation),
   with 1 and 2 substeps.

    .venv/bin/python experiments/trace_substeps.py [--smoke] [--only accuracy|cost] [--n 64] [--t1 10]
"""

import argparse
import time

import diffrax
import numpy as np

import jaxsbw

SIGNALS = ("delta_fw", "yaw_rate", "tau_e", "x2", "feedback_torque", "motor_voltage")
CASES = (("icy", 20.0), ("wet", 30.0), ("dry", 10.0))
REFERENCE = jaxsbw.Adaptive(solver=diffrax.Dopri8(), rtol=1e-10, atol=1e-13)


def walk(seed, n, scale, width=25):
    """The tests' random trace: a random walk low-passed over `width` samples (25)."""
    x = np.cumsum(np.random.default_rng(seed).normal(size=n))
    return scale * np.convolve(x, np.ones(width) / width, mode="same")


def roughness(x) -> float:
    """A trace's largest change per period over its range."""
    return float(np.max(np.abs(np.diff(x))) / np.ptp(x))


def runs(tires=("brush", "magic"), cases=CASES, seeds=(2, 10, 20, 30), t1=0.5, others=True):
    """`(label, params, inputs)` of the accuracy table: the handwheel and road traces of
    tests/test_traces.py on every surface, a road trace alone and a driver's torque trace
    (`handwheel="actuator"`, `driver="torque"`, `preset="tuned"`) on ice (`others`)."""
    out = []
    for tire in tires:
        for surface, V in cases:
            p = jaxsbw.paper_params(surface, tire=tire, V=V)
            n = int(round(t1 / p.ctrl_period)) + 1
            for seed in seeds:
                steering = walk(seed, n, 0.1)
                out.append((f"{tire:5s} {surface:4s} {V:2.0f} m/s, handwheel + road, seed {seed:2d} "
                            f"(roughness {roughness(steering):.3f})", p,
                            dict(steering=steering, road=walk(seed + 1, n, 3e-3))))
        if not others:
            continue
        p = jaxsbw.paper_params("icy", tire=tire, V=20.0)
        n = int(round(t1 / p.ctrl_period)) + 1
        for seed in seeds[:2]:
            out.append((f"{tire:5s} icy  20 m/s, road only,      seed {seed:2d}", p, dict(road=walk(seed + 1, n, 3e-3))))
        # Rougher walks of the same seed (low-passed over fewer samples): roughness against error.
        for width in (5, 1):
            steering, road = walk(seeds[0], n, 0.1, width), walk(seeds[0] + 1, n, 3e-3, width)
            out.append((f"{tire:5s} icy  20 m/s, handwheel + road, seed {seeds[0]:2d}, low-passed over {width:2d} "
                        f"(roughness {roughness(steering):.3f})", jaxsbw.paper_params("icy", tire=tire, V=20.0),
                        dict(steering=steering, road=road)))
        p = jaxsbw.paper_params("icy", tire=tire, V=20.0, preset="tuned", handwheel="actuator", driver="torque")
        for seed in seeds[:2]:
            out.append((f"{tire:5s} icy  20 m/s, driver torque,  seed {seed:2d}", p,
                        dict(steering_torque=walk(seed, n, 1.0))))
    return out


def accuracy(t1=0.5, substeps=(1, 2), **kwargs):
    """`{label: {substeps: (worst signal, its error over its peak)}}` of `runs(**kwargs)`."""
    rows = {}
    for label, p, inputs in runs(t1=t1, **kwargs):
        ref = jaxsbw.simulate(p, t1=t1, integrator=REFERENCE, **inputs)
        rows[label] = {}
        for m in substeps:
            out = jaxsbw.simulate(p, t1=t1, integrator=jaxsbw.Exponential(substeps=m), **inputs)
            errs = {}
            for k in SIGNALS + (("handwheel_torque",) if p.handwheel != "none" else ()):
                expected = np.asarray(getattr(ref, k))
                errs[k] = float(np.max(np.abs(np.asarray(getattr(out, k)) - expected)) / np.max(np.abs(expected)))
            worst = max(errs, key=errs.get)
            rows[label][m] = (worst, errs[worst])
        print(label, "  ".join(f"{m} substep(s): {w} {e:.2e}" for m, (w, e) in rows[label].items()), flush=True)
    return rows


def cost(n=64, t1=10.0, repeats=3, substeps=(1, 2)):
    """`{substeps: (first call s, best call s)}` of a brush sweep driven by one handwheel trace."""
    base = jaxsbw.paper_params("wet", tire="brush")
    grid = {"V": np.linspace(6.0, 34.0, n)}
    steps = int(round(t1 / base.ctrl_period)) + 1
    steering = walk(0, steps, 0.005)  # a driver's hand: about +-0.1 rad over 10 s
    out = {}
    for m in substeps:
        integrator = jaxsbw.Exponential(substeps=m)
        start = time.perf_counter()
        np.asarray(jaxsbw.sweep(base, grid=grid, t1=t1, steering=steering, integrator=integrator,
                                progress=False).metrics["peak_tau_e"])
        first = time.perf_counter() - start
        best = np.inf
        for _ in range(repeats):
            start = time.perf_counter()
            np.asarray(jaxsbw.sweep(base, grid=grid, t1=t1, steering=steering, integrator=integrator,
                                progress=False).metrics["peak_tau_e"])
            best = min(best, time.perf_counter() - start)
        out[m] = (first, best)
        print(f"brush sweep, {n} scenarios of {t1:g} s, {m} substep(s): first call {first:.2f} s, "
              f"best of {repeats} {best:.3f} s ({1e3 * best / n:.2f} ms per scenario)", flush=True)
    if len(substeps) == 2:
        (_, a), (_, b) = out[substeps[0]], out[substeps[1]]
        print(f"  {substeps[1]} substeps cost {b / a:.2f}x the time of {substeps[0]}", flush=True)
    return out


def main(smoke: bool = False, n=None, t1=None, only=None):
    """Print and return `(accuracy rows, cost)` (`None` for a part `only` leaves out: `"accuracy"`
    or `"cost"`). `smoke`: 0.05 s of one case and seed, and a 4-scenario sweep of 0.2 s."""
    rows = times = None
    if only in (None, "accuracy"):
        rows = accuracy(t1=0.05, tires=("brush",), cases=CASES[:1], seeds=(2,), others=False) if smoke else accuracy()
    if only in (None, "cost"):
        times = cost(n=n or 4, t1=t1 or 0.2, repeats=1) if smoke else cost(n=n or 64, t1=t1 or 10.0)
    return rows, times


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--smoke", action="store_true", help="one short case and a tiny sweep")
    parser.add_argument("--n", type=int, default=None, help="scenarios of the timed sweep (default 64)")
    parser.add_argument("--t1", type=float, default=None, help="simulated time of the timed sweep (s), default 10")
    parser.add_argument("--only", choices=("accuracy", "cost"), default=None, help="run one part only")
    args = parser.parse_args()
    main(smoke=args.smoke, n=args.n, t1=args.t1, only=args.only)
