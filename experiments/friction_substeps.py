"""How many exponential substeps friction needs (docs/engine.md, "Friction"): the largest error
of any signal (over its peak) of the exponential step with 2, 4, 8 and 16 substeps per
controller period against diffrax's Dopri8 at rtol 1e-11, for three runs with column and rack
friction (0.5 N m and 20 N m): a 2 Hz driver torque with the Coulomb law, the hands about a
2 Hz intended angle with Dahl's law, and a 2 Hz steering robot with the Coulomb law.

    .venv/bin/python experiments/friction_substeps.py [--smoke]
"""

import argparse

import diffrax
import numpy as np

import jaxsbw

CASES = (("torque", "coulomb"), ("hands", "dahl"), ("angle", "coulomb"))
REFERENCE = jaxsbw.Adaptive(solver=diffrax.Dopri8(), rtol=1e-11, atol=1e-13, max_steps=100000)


def simulate(p, t1, integrator):
    traj = jaxsbw.simulate(p, t1=t1, integrator=integrator)
    return {k: np.asarray(getattr(traj, k)) for k in jaxsbw.SIGNAL_UNITS if k != "t"}


def main(smoke: bool = False, t1=None, cases=None, substeps=None):
    """Print and return `{(driver, law, substeps): (worst signal, its error over its peak)}`.
    `smoke`: 0.05 s, the first case, 2 and 4 substeps; `t1`, `cases`, `substeps` override."""
    t1 = (0.05 if smoke else 0.3) if t1 is None else float(t1)
    cases = (CASES[:1] if smoke else CASES) if cases is None else cases
    substeps = ((2, 4) if smoke else (2, 4, 8, 16)) if substeps is None else substeps
    rows = {}
    for driver, law in cases:
        p = jaxsbw.paper_params("dry", preset="tuned", handwheel="actuator", driver=driver, friction_law=law,
                                column_friction=0.5, rack_friction=20.0, steer_torque_amp=3.0, steer_freq=2.0)
        ref = simulate(p, t1, REFERENCE)
        for m in substeps:
            out = simulate(p, t1, jaxsbw.Exponential(substeps=m))
            errs = {k: float(np.abs(out[k] - ref[k]).max() / np.abs(ref[k]).max()) for k in ref
                    if np.abs(ref[k]).max() > 0}
            worst = max(errs, key=errs.get)
            rows[(driver, law, m)] = (worst, errs[worst])
            print(f"{driver:6s} {law:7s} substeps {m:2d}: worst {worst} {errs[worst]:.2e}", flush=True)
    return rows


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--smoke", action="store_true")
    main(parser.parse_args().smoke)
