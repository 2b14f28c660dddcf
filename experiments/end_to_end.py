"""End-to-end training through the simulation (issue 4, section 4).

The target is the handwheel torque of Eq. (48) with the tuned factors (`preset="tuned"`) at
the default manoeuvre, on every surface. Two paths to a network-driven loop that reproduces it:

- two-stage: train the 6-input road-feel network (`(X2, delta_fw, tau_e, a, b, c)`, the
  all-surfaces option of issue 3, with the linear skip term) by Levenberg-Marquardt on
  (input, Eq. 48 target) pairs from simulated scenarios, then simulate with it;
- end-to-end: train the same network's weights and the per-surface factors `(a, b, c)` it
  takes as inputs (starting from Table 1's) jointly by Levenberg-Marquardt, with the loss on
  the torque trace of the network-driven loop (`jaxsbw.simulate(..., road_feel=net)` inside
  the residual, forward-mode Jacobian through the solve).

Both are scored by the relative RMS error of the network-driven loop's torque trace against
the target. Kept small (t1 = 2 s, dt = 10 ms) so that it finishes in minutes.

    .venv/bin/python experiments/end_to_end.py [--smoke] [--out results/end_to_end]
"""

import argparse
import json
import math
import time
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree

import jaxsbw
from jaxsbw._fit import minimise
from jaxsbw._io import write_text

DEFAULT_OUT = Path("results/end_to_end")


def _loop_torque(model, factors, base, t1, dt):
    """Feedback torque `(S, n)` of the loop driven by the network bound to each surface's factors."""
    return jax.vmap(
        lambda p, f: jaxsbw.simulate(p, t1=t1, dt=dt, road_feel=jaxsbw.SurfaceRoadFeel(model, f), throw=False).feedback_torque
    )(base, factors)


class _EndToEnd(eqx.Module):
    model: jaxsbw.RoadFeelMLP
    base: jaxsbw.Params
    target: jax.Array
    scale: jax.Array
    n_weights: int = eqx.field(static=True)
    t1: float = eqx.field(static=True)
    dt: float = eqx.field(static=True)

    def unpack(self, y):
        _, unravel = ravel_pytree(self.model.trainable())
        return self.model.with_trainable(unravel(y[: self.n_weights])), y[self.n_weights :].reshape(-1, 3)

    def __call__(self, y, args):
        model, factors = self.unpack(y)
        torque = _loop_torque(model, factors, self.base, self.t1, self.dt)
        n = torque.shape[-1]
        return ((torque - self.target) / (self.scale[:, None] * math.sqrt(n))).ravel(), None


def relative_rms(torque, target):
    torque, target = np.asarray(torque), np.asarray(target)
    return (np.sqrt(np.mean((torque - target) ** 2, axis=1)) / np.sqrt(np.mean(target**2, axis=1))).tolist()


def main(
    *,
    smoke: bool = False,
    out=DEFAULT_OUT,
    t1: float | None = None,
    dt: float = 0.01,
    hidden: int | None = None,
    steps: int | None = None,
    n_scenarios: int | None = None,
    seed: int = 0,
) -> dict:
    """Run both paths; return the figures (also written to `out`). `smoke`: t1 = 0.5 s,
    4 hidden units, 8 iterations, 3 scenarios per surface."""
    out = Path(out)
    t1 = (0.5 if smoke else 2.0) if t1 is None else float(t1)
    hidden = (4 if smoke else 10) if hidden is None else hidden
    steps = (8 if smoke else 200) if steps is None else steps
    n_scenarios = (3 if smoke else 12) if n_scenarios is None else n_scenarios
    surfaces = jaxsbw.SURFACES
    tuned = np.array([[jaxsbw.TUNED_SCALE_FACTORS[s][k] for k in "abc"] for s in surfaces])
    table_1 = np.array([[float(getattr(jaxsbw.paper_params(s), k)) for k in "abc"] for s in surfaces])
    target = np.asarray(jaxsbw.simulate_factors(tuned, t1=t1, dt=dt).feedback_torque)
    base = jaxsbw._params.stack_params([jaxsbw.paper_params(s) for s in surfaces])

    # Two-stage: (input, Eq. 48 target) pairs from a family of simulated scenarios.
    start = time.perf_counter()
    xs, ys = [], []
    for i, s in enumerate(surfaces):
        x, y = jaxsbw.make_dataset(s, n_scenarios=n_scenarios, t1=t1, dt=dt, seed=seed + i, subsample=2, preset="tuned")
        xs.append(jaxsbw.add_scale_factors(x, jaxsbw.paper_params(s, preset="tuned")))
        ys.append(y)
    x_train, y_train = np.concatenate(xs), np.concatenate(ys)
    norm = jaxsbw.fit_normalisation(x_train, y_train)
    two_stage, history = jaxsbw.train_mlp(x_train, y_train, method="lm", hidden=hidden, skip=True, seed=seed,
                                          max_steps=steps)
    torque_two = _loop_torque(two_stage, jnp.asarray(tuned), base, t1, dt)
    two_time = time.perf_counter() - start

    # End-to-end: weights and factors together, loss on the loop's torque trace.
    start = time.perf_counter()
    model0 = jaxsbw.RoadFeelMLP(6, hidden, key=jax.random.PRNGKey(seed), skip=True, **norm)
    flat0, _ = ravel_pytree(model0.trainable())
    problem = _EndToEnd(
        model=model0,
        base=base,
        target=jnp.asarray(target),
        scale=jnp.asarray(np.sqrt(np.mean(target**2, axis=1))),
        n_weights=int(flat0.size),
        t1=t1,
        dt=dt,
    )
    y0 = jnp.concatenate([flat0, jnp.asarray(table_1).ravel()])
    y, loss_history, reason = minimise(problem, y0, method="lm", max_steps=steps, rtol=1e-12, atol=1e-14)
    model_e2e, factors_e2e = problem.unpack(y)
    torque_e2e = _loop_torque(model_e2e, factors_e2e, base, t1, dt)
    e2e_time = time.perf_counter() - start

    results = dict(
        config=dict(smoke=smoke, t1=t1, dt=dt, hidden=hidden, steps=steps, n_scenarios=n_scenarios, seed=seed),
        two_stage=dict(
            relative_rms_torque_error=relative_rms(torque_two, target),
            train_mse_A2=float(history.train_mse[history.best_iteration]),
            iterations=int(history.iteration[-1]),
            wall_time_s=two_time,
        ),
        end_to_end=dict(
            relative_rms_torque_error=relative_rms(torque_e2e, target),
            initial_relative_rms_torque_error=relative_rms(_loop_torque(model0, jnp.asarray(table_1), base, t1, dt),
                                                           target),
            loss_history=np.asarray(loss_history).tolist(),
            iterations=len(loss_history) - 1,
            stop_reason=reason,
            factors=np.asarray(factors_e2e).tolist(),
            wall_time_s=e2e_time,
        ),
    )
    results["end_to_end_reaches_two_stage"] = bool(
        max(results["end_to_end"]["relative_rms_torque_error"])
        <= max(results["two_stage"]["relative_rms_torque_error"]) * 1.0001
    )
    write_text(out / "results.json", json.dumps(results, indent=2))
    lines = [f"# End-to-end training (t1 = {t1} s, dt = {dt} s, hidden = {hidden}, smoke = {smoke})", "",
             "| surface | two-stage rel. RMS torque error | end-to-end rel. RMS torque error |", "|---|---|---|"]
    for i, s in enumerate(surfaces):
        lines.append(f"| {s} | {results['two_stage']['relative_rms_torque_error'][i]:.3e} | "
                     f"{results['end_to_end']['relative_rms_torque_error'][i]:.3e} |")
    lines += ["", f"two-stage: {two_time:.1f} s; end-to-end: {e2e_time:.1f} s, {len(loss_history) - 1} LM "
              f"iterations ({reason}); reaches the two-stage fit: {results['end_to_end_reaches_two_stage']}"]
    md = "\n".join(lines) + "\n"
    write_text(out / "results.md", md)
    print(md)
    return results


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--smoke", action="store_true", help="t1 = 0.5 s, tiny network, 8 iterations")
    parser.add_argument("--out", default=str(DEFAULT_OUT))
    parser.add_argument("--steps", type=int, default=None)
    args = parser.parse_args()
    main(smoke=args.smoke, out=args.out, steps=args.steps)
