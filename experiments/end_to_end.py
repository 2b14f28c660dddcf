"""End-to-end training through the simulation (docs/tuning.md, "End-to-end training").

The target is the handwheel torque of Eq. (48) with the tuned factors (`preset="tuned"`) at
the default manoeuvre, on every surface. Two paths to a network-driven loop that reproduces it:

- two-stage: train the 6-input road-feel network (`(X2, delta_fw, tau_e, a, b, c)`, the
  one network for every surface, with the linear skip term) by Levenberg-Marquardt on
  (input, Eq. 48 target) pairs from simulated scenarios, then simulate with it;
- end-to-end: train a fresh network's weights and the per-surface factors `(a, b, c)` it
  takes as inputs (starting from Table 1's) jointly, with the loss on the torque trace of the
  network-driven loop (`jaxsbw.simulate(..., road_feel=net)` inside the residual), by
  Levenberg-Marquardt with a forward-mode Jacobian through the solve (optionally after a
  few Adam steps).

Both are scored by the relative RMS error of the network-driven loop's torque trace against
the target.

Why the end-to-end path needs its own standardisation: the factors are network inputs, and
the two-stage standardisation is fitted to the tuned factors' spread across surfaces. Table 1's
factors sit thousands of standard deviations away from it (c = 10 A/(N m) against the tuned
0.0033 +- 0.0012), so every tanh unit saturates and LM stalls at 21-46 % error (the first
version of this script). Here the factor columns are standardised by the *starting* factors'
mean and spread across surfaces, and the factors are trained in that standardised space,
`factors = in_mean + in_std * u`, so `u` is exactly what the network sees and starts O(1).
The signal columns are standardised from the simulated default manoeuvre (which does not
depend on the factors: the feedback motor does not act on the vehicle), the output from the
target current. The network's skip term starts at the least-squares linear fit of the target
on these inputs (the tanh layer starts at zero output), rather than at zero: from there LM
takes the bilinear rest (Eq. 48's factors times the signals) in the hidden layer.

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
from jaxsbw import make_solver, optimise, stack_params

DEFAULT_OUT = Path("results/end_to_end")


def _loop_torque(model, factors, base, t1, dt):
    """Feedback torque `(S, n)` of the loop driven by the network bound to each surface's factors."""
    return jax.vmap(
        lambda p, f: jaxsbw.simulate(
            p, t1=t1, dt=dt, road_feel=jaxsbw.SurfaceRoadFeel(model, f), throw=False
        ).feedback_torque
    )(base, factors)


_loop_torque_jit = eqx.filter_jit(_loop_torque)


class EndToEnd(eqx.Module):
    """Residuals of the network-driven loop's torque trace against the target, as a function
    of `y = (network weights, u)`, with the factors `(S, 3) = in_mean[3:] + in_std[3:] * u`."""

    model: jaxsbw.RoadFeelMLP
    base: jaxsbw.Params
    target: jax.Array  # (S, n) torque (N m)
    scale: jax.Array  # (S,) RMS of each surface's target (N m)
    n_weights: int = eqx.field(static=True)
    t1: float = eqx.field(static=True)
    dt: float = eqx.field(static=True)

    def unpack(self, y):
        _, unravel = ravel_pytree(self.model.trainable())
        model = self.model.with_trainable(unravel(y[: self.n_weights]))
        u = y[self.n_weights :].reshape(-1, 3)
        return model, self.model.in_mean[3:] + self.model.in_std[3:] * u

    def pack(self, model, factors):
        flat, _ = ravel_pytree(model.trainable())
        u = (jnp.asarray(factors) - self.model.in_mean[3:]) / self.model.in_std[3:]
        return jnp.concatenate([flat, u.ravel()])

    def __call__(self, y, args):
        model, factors = self.unpack(y)
        torque = _loop_torque(model, factors, self.base, self.t1, self.dt)
        n = torque.shape[-1]
        # Each surface's sum of squares is its relative mean squared error.
        return ((torque - self.target) / (self.scale[:, None] * math.sqrt(n))).ravel()


def relative_rms(torque, target):
    torque, target = np.asarray(torque), np.asarray(target)
    return (np.sqrt(np.mean((torque - target) ** 2, axis=1)) / np.sqrt(np.mean(target**2, axis=1))).tolist()


def setup(t1, dt, surfaces=jaxsbw.SURFACES):
    """The target torque `(S, n)` (tuned factors, Eq. 48), the stacked parameters, the tuned
    and Table 1 factors `(S, 3)`, and the simulated network inputs `(S, n, 3)`."""
    tuned = np.array([[jaxsbw.TUNED_SCALE_FACTORS[s][k] for k in "abc"] for s in surfaces])
    table_1 = np.array([[float(getattr(jaxsbw.paper_params(s), k)) for k in "abc"] for s in surfaces])
    traj = jaxsbw.simulate_factors(tuned, surfaces=surfaces, t1=t1, dt=dt)
    signals = np.stack([100.0 * np.asarray(traj.x2), np.asarray(traj.delta_fw), np.asarray(traj.tau_e)], axis=-1)
    base = stack_params([jaxsbw.paper_params(s) for s in surfaces])
    return np.asarray(traj.feedback_torque), base, tuned, table_1, signals


def train_two_stage(*, t1, dt, hidden, steps, n_scenarios, seed, surfaces=jaxsbw.SURFACES):
    """Two-stage: LM on (input, Eq. 48 target) pairs from `n_scenarios` random manoeuvres per
    surface with the tuned factors. **Returns:** `(model, history)`."""
    xs, ys = [], []
    for i, s in enumerate(surfaces):
        x, y = jaxsbw.make_dataset(s, n_scenarios=n_scenarios, t1=t1, dt=dt, seed=seed + i, subsample=2,
                                   preset="tuned")
        xs.append(jaxsbw.add_scale_factors(x, jaxsbw.paper_params(s, preset="tuned")))
        ys.append(y)
    return jaxsbw.train_mlp(np.concatenate(xs), np.concatenate(ys), method="lm", hidden=hidden, skip=True,
                            seed=seed, max_steps=steps)


def end_to_end_problem(target, base, init_factors, signals, *, t1, dt, hidden, seed, model=None,
                       linear_init=True):
    """The joint problem and its starting point `y0`. `model`: start from these weights and
    their standardisation (for a warm start) instead of a fresh network standardised as the
    module docstring says. `linear_init`: start the skip term at the least-squares linear
    fit of the target current (the hidden layer starts at zero output either way)."""
    target = np.asarray(target)
    kwm = np.asarray(base.Kwm)
    if model is None:
        x = signals.reshape(-1, 3)
        current = (target / kwm[:, None]).ravel()
        f = np.asarray(init_factors)
        f_std = f.std(axis=0)
        # One surface (or equal factors): fall back to the factors' own size.
        f_std = np.where(f_std > 1e-12 * np.abs(f).max(axis=0), f_std, np.maximum(np.abs(f).mean(axis=0), 1.0))
        model = jaxsbw.RoadFeelMLP(
            6, hidden, key=jax.random.PRNGKey(seed), skip=True,
            in_mean=np.concatenate([x.mean(axis=0), f.mean(axis=0)]),
            in_std=np.concatenate([x.std(axis=0), f_std]),
            out_mean=float(current.mean()), out_std=float(current.std()),
        )
    if linear_init:
        model = _linear_start(model, signals, target / kwm[:, None], init_factors)
    flat0, _ = ravel_pytree(model.trainable())
    problem = EndToEnd(
        model=model,
        base=base,
        target=jnp.asarray(target),
        scale=jnp.asarray(np.sqrt(np.mean(target**2, axis=1))),
        n_weights=int(flat0.size),
        t1=float(t1),
        dt=float(dt),
    )
    return problem, problem.pack(model, init_factors)


def _linear_start(model, signals, current, factors):
    """`model` with `(w_skip, b2)` the least-squares fit of the standardised current on the
    standardised inputs: the best the network does before its tanh layer contributes."""
    S, n, _ = signals.shape
    x = np.concatenate([signals, np.broadcast_to(np.asarray(factors)[:, None, :], (S, n, 3))], axis=-1)
    z = ((x - np.asarray(model.in_mean)) / np.asarray(model.in_std)).reshape(-1, 6)
    y = (np.asarray(current).ravel() - float(model.out_mean)) / float(model.out_std)
    coef, *_ = np.linalg.lstsq(np.column_stack([z, np.ones(len(z))]), y, rcond=None)
    return eqx.tree_at(lambda m: (m.w_skip, m.b2), model, (jnp.asarray(coef[:6]), jnp.asarray(coef[6])))


def train_end_to_end(problem, y0, *, adam_steps, lm_steps, learning_rate=1e-2):
    """Adam for `adam_steps` (0: none), then LM for at most `lm_steps`.

    **Returns:** `(model, factors, info)` with the loss history of each stage."""
    y, info = y0, {}
    if adam_steps:
        adam = make_solver("adam", rtol=0.0, atol=0.0, learning_rate=learning_rate)
        run = optimise(problem, adam, y, max_steps=adam_steps)
        y = run.y
        info["adam"] = dict(loss_history=run.loss.tolist(), stop_reason=run.stop_reason)
    run = optimise(problem, make_solver("lm", rtol=1e-12, atol=1e-14), y, max_steps=lm_steps)
    info["lm"] = dict(loss_history=run.loss.tolist(), iterations=run.n_iterations, stop_reason=run.stop_reason)
    model, factors = problem.unpack(run.y)
    return model, np.asarray(factors), info


def main(
    *,
    smoke: bool = False,
    out=DEFAULT_OUT,
    t1: float | None = None,
    dt: float = 0.01,
    hidden: int | None = None,
    steps: int | None = None,
    adam_steps: int | None = None,
    n_scenarios: int | None = None,
    seed: int = 0,
    linear_init: bool = True,
) -> dict:
    """Run both paths; return the figures (also written to `out`).

    `steps` bounds the LM iterations of both paths; `adam_steps` (default 0) optionally warms
    the end-to-end path up with Adam. `linear_init`: start the end-to-end skip term at the
    least-squares linear fit. `smoke`: t1 = 0.5 s, 6 hidden units, 3 scenarios per surface,
    60 LM steps."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    t1 = (0.5 if smoke else 2.0) if t1 is None else float(t1)
    hidden = (6 if smoke else 10) if hidden is None else hidden
    steps = (60 if smoke else 200) if steps is None else steps
    adam_steps = 0 if adam_steps is None else adam_steps
    n_scenarios = (3 if smoke else 12) if n_scenarios is None else n_scenarios
    surfaces = jaxsbw.SURFACES
    target, base, tuned, table_1, signals = setup(t1, dt)

    start = time.perf_counter()
    two_stage, history = train_two_stage(t1=t1, dt=dt, hidden=hidden, steps=steps, n_scenarios=n_scenarios,
                                         seed=seed)
    torque_two = _loop_torque_jit(two_stage, jnp.asarray(tuned), base, t1, dt)
    two_time = time.perf_counter() - start

    start = time.perf_counter()
    problem, y0 = end_to_end_problem(target, base, table_1, signals, t1=t1, dt=dt, hidden=hidden, seed=seed,
                                     linear_init=linear_init)
    model0, factors0 = problem.unpack(y0)
    initial = relative_rms(_loop_torque_jit(model0, factors0, base, t1, dt), target)
    model_e2e, factors_e2e, info = train_end_to_end(problem, y0, adam_steps=adam_steps, lm_steps=steps)
    torque_e2e = _loop_torque_jit(model_e2e, jnp.asarray(factors_e2e), base, t1, dt)
    e2e_time = time.perf_counter() - start

    results = dict(
        config=dict(smoke=smoke, t1=t1, dt=dt, hidden=hidden, steps=steps, adam_steps=adam_steps,
                    n_scenarios=n_scenarios, seed=seed, linear_init=linear_init),
        two_stage=dict(
            relative_rms_torque_error=relative_rms(torque_two, target),
            train_mse_A2=float(history.train_mse[history.best_iteration]),
            iterations=int(history.iteration[-1]),
            stop_reason=history.stop_reason,
            wall_time_s=two_time,
        ),
        end_to_end=dict(
            relative_rms_torque_error=relative_rms(torque_e2e, target),
            initial_relative_rms_torque_error=initial,
            initial_factors=table_1.tolist(),
            factors=factors_e2e.tolist(),
            wall_time_s=e2e_time,
            **info,
        ),
    )
    results["end_to_end_reaches_two_stage"] = bool(
        max(results["end_to_end"]["relative_rms_torque_error"])
        <= max(results["two_stage"]["relative_rms_torque_error"]) * 1.0001
    )
    (out / "results.json").write_text(json.dumps(results, indent=2))
    e = results["end_to_end"]
    lines = [f"# End-to-end training (t1 = {t1} s, dt = {dt} s, hidden = {hidden}, smoke = {smoke})", "",
             "| surface | two-stage rel. RMS torque error | end-to-end, start | end-to-end rel. RMS torque error |",
             "|---|---|---|---|"]
    for i, s in enumerate(surfaces):
        lines.append(f"| {s} | {results['two_stage']['relative_rms_torque_error'][i]:.3e} | "
                     f"{e['initial_relative_rms_torque_error'][i]:.3e} | {e['relative_rms_torque_error'][i]:.3e} |")
    lines += ["", f"two-stage: {two_time:.1f} s, {results['two_stage']['iterations']} LM iterations on "
              f"{n_scenarios} scenarios per surface; end-to-end: {e2e_time:.1f} s, {adam_steps} Adam + "
              f"{e['lm']['iterations']} LM iterations ({e['lm']['stop_reason']}); reaches the two-stage fit: "
              f"{results['end_to_end_reaches_two_stage']}"]
    md = "\n".join(lines) + "\n"
    (out / "results.md").write_text(md)
    print(md)
    return results


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--smoke", action="store_true", help="t1 = 0.5 s, small network, 60 LM steps")
    parser.add_argument("--out", default=str(DEFAULT_OUT))
    parser.add_argument("--steps", type=int, default=None)
    parser.add_argument("--adam-steps", type=int, default=None)
    parser.add_argument("--hidden", type=int, default=None)
    parser.add_argument("--t1", type=float, default=None)
    parser.add_argument("--scenarios", type=int, default=None)
    parser.add_argument("--no-linear-init", action="store_true", help="start the skip term at zero")
    args = parser.parse_args()
    main(smoke=args.smoke, out=args.out, steps=args.steps, adam_steps=args.adam_steps, hidden=args.hidden,
         t1=args.t1, n_scenarios=args.scenarios, linear_init=not args.no_linear_init)
