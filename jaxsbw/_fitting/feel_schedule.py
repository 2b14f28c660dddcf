"""Tuning Eq. (48)'s factors as a schedule over speed, to a steady-state feel (docs/tuning.md).

With one factor set the steering gets lighter as the car goes faster: in a steady turn the
torque is `Kwm (b delta_fw + c tau_e)` (docs/handling.md), and the `b delta_fw` part falls as
`1/V^2` (the front-wheel angle a lateral acceleration needs), so the torque gradient of the
tuned preset on dry goes from 4.64 N m per m/s^2 at 5 m/s to 0.50 at 40 m/s. Here the factors'
multipliers at a few speeds (a `jaxsbw.FactorSchedule`) are tuned by Gauss-Newton through
`jaxsbw.steady_state_handling`, so that the torque figures at 0.1 g meet a target at every knot
(one value, or one per speed), with a smoothness penalty over the table and a small pull
towards the unscheduled factors.

The unknowns are the logarithms of the multipliers: every factor keeps its sign (a handwheel
torque that turns against the driver is no feel), each unknown is O(1) whatever the factor's
unit, and zero is the preset.
"""

import math
from collections.abc import Callable

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from .._model.params import Params, paper_params
from .._model.schedule import INTERPOLATIONS, FactorSchedule
from .._simulation.handling import steady_state_handling
from .optimise import FIT_METHODS, AbstractFitResult, make_solver, optimise, warn_unless_converged
from .problem import at_round_off, relative_loss_floor

# The steady-state figures a schedule can be tuned to (`jaxsbw.SteadyStateHandling`'s names).
SCHEDULE_TARGETS: dict[str, str] = dict(
    torque_at_0p1g="N m",
    torque_gradient_at_0p1g="N m/(m/s^2)",
    torque_gradient_at_0g="N m/(m/s^2)",
)
# The weave's metrics (`jaxsbw.feel_metrics`) a schedule can be tuned to, simulated once at each
# knot's speed: those the factors move (`torque_at_0p1g` is the steady state's figure above).
WEAVE_SCHEDULE_TARGETS: dict[str, str] = dict(
    torque_gradient_0g="N m/(m/s^2)",
    torque_gradient_0p1g="N m/(m/s^2)",
    hysteresis_ay="m/s^2",
    steering_stiffness="N m/rad",
    torque_peak="N m",
)
TUNABLE_FACTORS: tuple[str, ...] = ("b", "c")  # `a` acts on X2, which is 0 in a steady turn
# By default `b` alone: one unknown per knot for one figure per knot, a well-posed problem that
# Gauss-Newton solves quadratically. `b` and `c` together for one figure leave a direction along
# which the figure does not change (both parts of the torque grow with a_y), held only by
# `regularisation`: Gauss-Newton then converges linearly, slowly (docs/tuning.md).
DEFAULT_FACTORS: tuple[str, ...] = ("b",)
DEFAULT_SMOOTHNESS = 1e-3
DEFAULT_REGULARISATION = 0.0


class FeelScheduleResult(AbstractFitResult):
    """The outcome of [`jaxsbw.tune_feel`][] with `speeds=`: a factor schedule over speed (an
    [`jaxsbw.AbstractFitResult`][]: `params` is the tuned `Params`, `losses` the `history`).

    Fields:

    - `params` (property, the field `tuned`): the tuned [`jaxsbw.Params`][],
      `params.feel_schedule` the schedule; ready for `jaxsbw.simulate` (at any `V`) and
      `jaxsbw.steady_state_handling`.
    - `schedule`: that [`jaxsbw.FactorSchedule`][] (multipliers of `params.a, b, c`, -).
    - `speeds` `(K,)` (m/s): the knots, where the targets are met.
    - `targets`, `before`, `after`: dicts of the tuned figures `(K,)` (units in
      `SCHEDULE_TARGETS`): the targets, the figures of the unscheduled preset and of the schedule.
    - `factors` `(3, K)`: the scheduled `a (A/cm), b (A/rad), c (A/(N m))` at the knots.
    - `history` `(iterations + 1,)`: the loss (sum of squared relative errors and penalties, -).
    - `stop_reason`; `converged` (property); a tuning that did not converge issues a
      `jaxsbw.ConvergenceWarning`.
    """

    tuned: Params
    schedule: FactorSchedule
    speeds: Float[np.ndarray, " K"]
    targets: dict
    before: dict
    after: dict
    factors: Float[np.ndarray, "3 K"]
    history: Float[np.ndarray, " n"]
    stop_reason: str

    @property
    def params(self) -> Params:
        return self.tuned

    @property
    def losses(self) -> np.ndarray:
        return self.history


def _check_speeds(speeds) -> np.ndarray:
    try:
        arr = np.asarray(speeds, dtype=np.float64)
    except (TypeError, ValueError):
        arr = np.array([np.nan])
    if arr.ndim != 1 or arr.size < 2 or not np.all(np.isfinite(arr)) or np.any(arr < 1) or np.any(np.diff(arr) <= 0):
        raise ValueError(f"speeds={speeds!r} is not allowed; give at least 2 strictly increasing speeds >= 1 (m/s), "
                         "the knots of the schedule")
    return arr


def _check_targets(targets, speeds, weave_units=None) -> dict:
    """The targets `(K,)` per name; `weave_units`: the weave metrics also allowed (name -> unit)."""
    units = dict(SCHEDULE_TARGETS, **(weave_units or {}))
    if not isinstance(targets, dict) or not targets:
        raise ValueError("targets must be a non-empty dict of figure name -> value (a number, one per speed, or a "
                         f"function of the speed); figures: {tuple(units)}")
    out = {}
    for name, value in targets.items():
        if name not in units:
            raise ValueError(f"unknown target {name!r} for a schedule over speed; choose from "
                             f"{tuple(SCHEDULE_TARGETS)} (the steady-state figures of jaxsbw.steady_state_handling) "
                             f"or {tuple(WEAVE_SCHEDULE_TARGETS)} (the weave's, jaxsbw.feel_metrics)")
        if callable(value):
            value = [value(float(v)) for v in speeds]
        try:
            arr = np.broadcast_to(np.asarray(value, dtype=np.float64), speeds.shape).copy()
        except (TypeError, ValueError):
            raise ValueError(f"target {name}={value!r} is not allowed; give a number, {speeds.size} numbers (one "
                             "per speed) or a function of the speed (m/s)") from None
        if not np.all(np.isfinite(arr) & (arr != 0)):
            raise ValueError(f"target {name}={value!r} is not allowed; every value must be finite and non-zero "
                             f"({units[name]})")
        out[name] = arr
    return out


class _ScheduleProblem(eqx.Module):
    """Residuals of the schedule's log multipliers `u` `(F, K)`."""

    base: Params
    targets: Float[Array, "n K"]
    names: tuple = eqx.field(static=True)
    factors: tuple = eqx.field(static=True)
    speeds: tuple = eqx.field(static=True)
    interpolation: str = eqx.field(static=True)
    smoothness: float = eqx.field(static=True)
    regularisation: float = eqx.field(static=True)
    # The weave's metrics at the knots, as a function of the factors there `(3, K)`, or None.
    weave: "Callable | None" = None
    weave_targets: "Float[Array, 'm K'] | None" = None
    weave_names: tuple = eqx.field(static=True, default=())

    def knot_factors(self, u):
        """`(3, K)`: `a, b, c` at the knots (the base's times the multipliers there)."""
        g = {f: jnp.exp(u[i]) for i, f in enumerate(self.factors)}
        ones = jnp.ones(len(self.speeds))
        return jnp.stack([getattr(self.base, f) * g.get(f, ones) for f in ("a", "b", "c")])

    def weave_figures(self, u):
        """`(m, K)`: the weave's metrics `weave_names` at the knots."""
        metrics = self.weave(self.knot_factors(u))
        return jnp.stack([metrics[name] for name in self.weave_names])

    def all_figures(self, u):
        """`(n + m, K)`: the steady-state figures `names`, then the weave's `weave_names`."""
        rows = [self.figures(u)] if self.names else []
        rows += [self.weave_figures(u)] if self.weave_names else []
        return jnp.concatenate(rows)

    def schedule(self, u):
        return FactorSchedule(self.speeds, **{f: jnp.exp(u[i]) for i, f in enumerate(self.factors)},
                              interpolation=self.interpolation)

    def figures(self, u):
        p = self.base.replace(feel_schedule=self.schedule(u))
        # Only the figures at 0 g and 0.1 g are used: a two-point curve costs least.
        h = steady_state_handling(p, np.asarray(self.speeds), lateral_accelerations=np.array([0.0, 0.1 * 9.81]))
        return jnp.stack([getattr(h, name) for name in self.names])  # (n, K)

    def __call__(self, u, args):
        out = []
        if self.names:
            out.append(((self.figures(u) - self.targets) / jnp.abs(self.targets)).ravel())
        if self.weave_names:
            out.append(((self.weave_figures(u) - self.weave_targets) / jnp.abs(self.weave_targets)).ravel())
        xs = np.log(np.asarray(self.speeds))
        s = (xs - xs[0]) / (xs[-1] - xs[0])  # the knots' log speeds on [0, 1]
        if self.smoothness > 0 and len(xs) > 2:
            # The second derivative of log g over log V, normalised (knots may be uneven): a
            # power law g ~ V^n is smooth, and it is what holds a figure whose parts scale with
            # powers of V (the b delta_fw part of the torque as 1/V^2).
            slope = jnp.diff(u, axis=1) / np.diff(s)
            curvature = 2 * jnp.diff(slope, axis=1) / (s[2:] - s[:-2])
            out.append(math.sqrt(self.smoothness / curvature.shape[1]) * curvature.ravel())
        if self.regularisation > 0:
            out.append(math.sqrt(self.regularisation) * u.ravel())
        return jnp.concatenate(out)

    def loss_floor(self) -> float:
        """The round-off floor (`AbstractFitProblem.loss_floor`): one relative error per figure
        and knot (the smoothness and the pull towards the preset add to the loss)."""
        return relative_loss_floor((len(self.names) + len(self.weave_names)) * len(self.speeds))


def tune_schedule(targets: dict, surface: str = "dry", *, speeds, factors=DEFAULT_FACTORS,
                  interpolation: str = "linear", smoothness: float = DEFAULT_SMOOTHNESS,
                  regularisation: float = DEFAULT_REGULARISATION, method: str = "gauss_newton",
                  max_steps: int = 50, preset: str = "tuned", weave=None, **overrides) -> FeelScheduleResult:
    """[`jaxsbw.tune_feel`][] with `speeds=`: see there. `weave(speeds)`, if given, returns the
    function from the factors at the knots `(3, K)` to the weave's metrics there (a dict of
    `(K,)`), for the targets among `WEAVE_SCHEDULE_TARGETS`."""
    speeds = _check_speeds(speeds)
    target_values = _check_targets(targets, speeds, WEAVE_SCHEDULE_TARGETS if weave is not None else None)
    factors = tuple(factors) if not isinstance(factors, str) else (factors,)
    if not factors or any(f not in TUNABLE_FACTORS for f in factors) or len(set(factors)) != len(factors):
        raise ValueError(f"factors={factors!r} is not allowed; give distinct names from {TUNABLE_FACTORS} (a acts on "
                         "the road's X2, which is zero in a steady turn)")
    if interpolation not in INTERPOLATIONS:
        raise ValueError(f"interpolation={interpolation!r} is not allowed; choose one of {INTERPOLATIONS}")
    if len(factors) > len(target_values) and not regularisation > 0:
        raise ValueError(f"factors={factors!r} for {len(target_values)} target(s) is underdetermined: give "
                         "regularisation > 0 (the pull towards the preset's factors), or as many figures as factors")
    for name, value in (("smoothness", smoothness), ("regularisation", regularisation)):
        if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
            raise ValueError(f"{name}={value!r} is not allowed; it must be a finite number >= 0 (-)")
    if method not in FIT_METHODS:
        raise ValueError(f"method={method!r} is not allowed; choose one of {FIT_METHODS}")
    if "feel_schedule" in overrides:
        raise ValueError("feel_schedule is not allowed among the overrides of tune_feel(speeds=...): the tuning "
                         "builds the schedule (it starts from multipliers of 1, the preset's factors)")
    base = paper_params(surface, preset=preset, **overrides)
    names = tuple(k for k in target_values if k in SCHEDULE_TARGETS)
    weave_names = tuple(k for k in target_values if k not in SCHEDULE_TARGETS)
    problem = _ScheduleProblem(
        base=base,
        targets=jnp.asarray(np.stack([target_values[k] for k in names])) if names else jnp.zeros((0, speeds.size)),
        names=names,
        weave=weave(speeds) if weave_names else None,
        weave_targets=jnp.asarray(np.stack([target_values[k] for k in weave_names])) if weave_names else None,
        weave_names=weave_names,
        factors=factors,
        speeds=tuple(float(v) for v in speeds),
        interpolation=interpolation,
        smoothness=float(smoothness),
        regularisation=float(regularisation),
    )
    u0 = jnp.zeros((len(factors), speeds.size))
    figures = eqx.filter_jit(problem.all_figures)
    before = np.asarray(figures(u0))
    run = optimise(problem, make_solver(method, rtol=1e-10, atol=1e-12, allowed=FIT_METHODS), u0, max_steps=max_steps)
    run = at_round_off(run, problem.loss_floor())
    u = run.y
    after = np.asarray(figures(u))
    names = names + weave_names
    schedule = problem.schedule(u)
    params = base.replace(feel_schedule=schedule)
    ga, gb, gc = (np.asarray(g) for g in schedule.table().values())
    table = np.stack([float(base.a) * ga, float(base.b) * gb, float(base.c) * gc])
    warn_unless_converged("jaxsbw.tune_feel", run.stop_reason, run.loss, stacklevel=4)
    return FeelScheduleResult(
        tuned=params,
        schedule=schedule,
        speeds=speeds,
        targets=target_values,
        before={k: before[i] for i, k in enumerate(names)},
        after={k: after[i] for i, k in enumerate(names)},
        factors=table,
        history=np.asarray(run.loss),
        stop_reason=run.stop_reason,
    )
