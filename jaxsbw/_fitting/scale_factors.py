"""Fitting Eq. (48)'s scale factors (a, b, c) by gradient through the simulation (docs/tuning.md).

The handwheel torque is `T = Kwm (a X2 + b delta_fw + c tau_e)` (Eqs. 48-49, X2 in cm). In this
simulator the driver's handwheel angle is prescribed and the feedback motor does not act on
the vehicle, so `X2`, `delta_fw` and `tau_e` do not depend on `(a, b, c)` and the torque is
linear in them: fitting a torque trace is a linear least-squares problem, whose closed-form
answer ([`jaxsbw.closed_form_factors`][]) is the oracle of the gradient-based fit.
"""

import math
import time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from .._config import require_x64
from .._custom_types import FloatArray, History
from .._engine.integrator import as_integrator
from .._model.loop import CM_PER_M
from .._model.params import SURFACES, Params, paper_params, stack_params
from .._model.road_feel import SCALE_FACTOR_UNITS, ScaleFactors
from .._simulation.simulate import simulate_batch
from .._simulation.validation import (
    RUNS_ITS_OWN_LOOP,
    check_int,
    check_trace,
    is_traced,
    output_grid,
    raise_on_failure,
    refuse_tracers,
)
from .optimise import FIT_METHODS, AbstractFitResult, make_solver
from .problem import AbstractFitProblem, relative_loss_floor, solve

# The smooth peak's temperature, as a fraction of the band's upper edge (FeelObjective.residuals).
PEAK_TEMPERATURE = 0.01
# A feel fit's default step budget: where its bounds bind, the minimum sits on a kink that
# damped Gauss-Newton reaches with halved steps (220 iterations at 27.78 m/s, docs/tuning.md).
FEEL_MAX_STEPS = 300


# --------------------------------------------------------------------------------------------
# The feel objective
# --------------------------------------------------------------------------------------------


class FeelObjective(eqx.Module):
    """A target road feel for the handwheel torque, per surface (docs/tuning.md; why Table 1's factors need tuning: docs/model.md section 12).

    The feel is a reference torque trace built from the same simulation,

    $$T^\\star_s(t) = G_s\\, a_y(t) + R_s\\, X_2(t) / \\max_t |X_2|,$$

    a build-up of torque with lateral acceleration `a_y` (gradient `G_s`) plus a road
    texture of amplitude `R_s` from the wheel's vertical travel, together with bounds on the
    peak torque: inside `peak_band[s]`, and lower on each surface than on the one before it
    in `SURFACES` order (dry, wet, icy) by at least `order_margin`.

    Fields (each per surface, in `SURFACES` order):

    - `torque_gradient` `(3,)` (N m per m/s^2): target `G_s`.
    - `road_torque` `(3,)` (N m): target `R_s`.
    - `peak_band` `(3, 2)` (N m): admissible `(lower, upper)` peak handwheel torque.
    - `order_margin` (N m): how much lower each surface's peak must be than the previous one's.
    - `penalty_weight` (-): weight of the band and order penalties against the trace error.
    """

    torque_gradient: FloatArray = eqx.field(converter=lambda x: jnp.asarray(x, dtype=jnp.float64))
    road_torque: FloatArray = eqx.field(converter=lambda x: jnp.asarray(x, dtype=jnp.float64))
    peak_band: FloatArray = eqx.field(converter=lambda x: jnp.asarray(x, dtype=jnp.float64))
    order_margin: FloatArray = eqx.field(converter=lambda x: jnp.asarray(x, dtype=jnp.float64))
    penalty_weight: FloatArray = eqx.field(converter=lambda x: jnp.asarray(x, dtype=jnp.float64))

    def __check_init__(self):
        n = len(SURFACES)
        for name, shape in (
            ("torque_gradient", (n,)),
            ("road_torque", (n,)),
            ("peak_band", (n, 2)),
            ("order_margin", ()),
            ("penalty_weight", ()),
        ):
            got = jnp.shape(getattr(self, name))
            if got != shape:
                raise ValueError(f"FeelObjective.{name} has shape {got}; it must be {shape} (SURFACES order)")
        if is_traced(self):  # made inside jit (its converter stages the values): nothing to check here
            return
        values = [np.asarray(getattr(self, f)) for f in ("torque_gradient", "road_torque", "peak_band")]
        if not all(np.all(np.isfinite(v) & (v > 0)) for v in values):
            raise ValueError("FeelObjective: torque_gradient, road_torque and peak_band must be finite and > 0")
        band = np.asarray(self.peak_band)
        if np.any(band[:, 0] >= band[:, 1]):
            raise ValueError(f"FeelObjective.peak_band={band.tolist()} needs lower < upper on every surface")

    def reference(self, traj, index: int):
        """The reference torque trace `T*` (N m) of surface `SURFACES[index]` on `traj`'s grid."""
        x2 = traj.x2
        return self.torque_gradient[index] * traj.lateral_acceleration + self.road_torque[index] * x2 / jnp.max(
            jnp.abs(x2)
        )

    def residuals(self, torque, traj, indices):
        """Dimensionless residuals: the trace error relative to the reference's RMS (each
        surface's sum of squares is its relative mean squared error), then the penalties."""
        n = torque.shape[-1]
        out = []
        # The lower edge and the order compare peaks, which have no per-sample form: a smooth
        # peak, the log-mean-exp of |T| at a temperature of 1 % of the band's upper edge, whose
        # derivative spreads over the near-equal peaks instead of jumping between them. It
        # sits within a few temperatures below the maximum, and does not depend on dt.
        temperature = PEAK_TEMPERATURE * self.peak_band[jnp.asarray(indices), 1][:, None]
        peaks = temperature[:, 0] * (jax.nn.logsumexp(jnp.abs(torque) / temperature, axis=-1) - math.log(n))
        w = self.penalty_weight
        for row, i in enumerate(indices):
            ref = self.reference(_row(traj, row), i)
            scale = jnp.sqrt(jnp.mean(ref**2))
            out.append((torque[row] - ref) / (scale * math.sqrt(n)))
            lo, hi = self.peak_band[i, 0], self.peak_band[i, 1]
            out.append(w * jnp.stack([jax.nn.relu(lo - peaks[row]) / lo]))
            # The upper edge as a bound on every sample, not on the maximum: "peak <= hi" is the
            # same statement, but a trace with several near-equal peaks (a sine over several
            # periods) then gives one smooth penalty instead of a maximum that jumps from peak
            # to peak between iterates, which made Gauss-Newton alternate (docs/tuning.md).
            out.append(w * jax.nn.relu(jnp.abs(torque[row]) - hi) / (hi * math.sqrt(n)))
        for row in range(1, len(indices)):
            # "less on wet and less still on icy": each surface below the previous one.
            excess = peaks[row] - (peaks[row - 1] - self.order_margin)
            out.append(w * jnp.stack([jax.nn.relu(excess) / self.order_margin]))
        return jnp.concatenate(out)

    def report(self, torque, traj, surfaces) -> dict:
        """What the feel looks like: per surface the peak torque (N m), the torque gradient
        against lateral acceleration (N m per m/s^2, least squares), the peak of the road
        part (N m), the relative RMS error against the reference, and the band and order checks."""
        torque = np.asarray(torque)
        out = {}
        prev_peak = None
        for row, s in enumerate(surfaces):
            i = SURFACES.index(s)
            tr = _row(traj, row)
            ay = np.asarray(tr.lateral_acceleration)
            ref = np.asarray(self.reference(tr, i))
            peak = float(np.max(np.abs(torque[row])))
            lo, hi = (float(v) for v in np.asarray(self.peak_band[i]))
            out[s] = dict(
                peak_torque=peak,
                torque_gradient=float(ay @ torque[row] / (ay @ ay)),
                target_torque_gradient=float(self.torque_gradient[i]),
                relative_rms_error=float(np.sqrt(np.mean((torque[row] - ref) ** 2) / np.mean(ref**2))),
                peak_band=[lo, hi],
                in_band=bool(lo <= peak <= hi),
                below_previous=None if prev_peak is None else bool(peak <= prev_peak - float(self.order_margin)),
            )
            prev_peak = peak
        return out


def default_feel() -> FeelObjective:
    """The project's road feel (docs/tuning.md): 1.5, 1.0 and 0.6 N m per m/s^2 of lateral
    acceleration and 0.3, 0.2 and 0.1 N m of road texture on dry, wet and icy; peak torque
    within 1-5 N m on dry, lower by at least 0.2 N m on wet and lower again on icy."""
    return FeelObjective(
        torque_gradient=[1.5, 1.0, 0.6],
        road_torque=[0.3, 0.2, 0.1],
        peak_band=[[1.0, 5.0], [0.5, 5.0], [0.25, 5.0]],
        order_margin=0.2,
        penalty_weight=10.0,
    )


def _row(traj, row):
    return jax.tree.map(lambda x: x[row], traj)


# --------------------------------------------------------------------------------------------
# The fit problem: residuals of the torque traces as a function of the factors
# --------------------------------------------------------------------------------------------


def simulate_with_factors(base: Params, factors, t1, dt, steering=None, road=None, integrator="exponential"):
    """Trajectories of the stacked `base` parameters with `(a, b, c) = factors` `(S, 3)`, traced;
    `steering`, `road`: sampled inputs as in `simulate` (rad, m; `None` for the analytic ones)."""
    params = ScaleFactors.from_array(factors).apply(base)
    return simulate_batch(params, t1=t1, dt=dt, steering=steering, road=road, integrator=integrator)


class ScaleFactorProblem(AbstractFitProblem):
    """Residuals of a fit of Eq. (48)'s factors as a function of the scaled factors
    `y = factors / scale`."""

    ENTRY_POINT = "jaxsbw.fit_scale_factors"
    METHODS = FIT_METHODS

    base: Params
    target: "Float[Array, 'S n'] | FeelObjective"  # (S, n) torque (N m), or a FeelObjective
    target_scale: Float[Array, " S"]  # (S,) RMS of each surface's target torque (N m)
    scale: Float[Array, "S 3"]  # (S, 3) typical size of each factor (its column's inverse RMS)
    indices: tuple = eqx.field(static=True)
    t1: float = eqx.field(static=True)
    dt: float = eqx.field(static=True)
    steering: "Float[Array, '...'] | None" = None  # a measured handwheel trace (rad), or None
    road: "Float[Array, '...'] | None" = None  # a measured road trace (m), or None
    integrator: object = "exponential"  # an AbstractIntegrator (or its name)

    def torque(self, factors):
        traj = simulate_with_factors(self.base, factors, self.t1, self.dt, self.steering, self.road, self.integrator)
        return traj.feedback_torque, traj

    def raw_residuals(self, factors):
        """Unscaled residuals: `T - target` (N m) `(S, n)`, or the feel residuals (flat)."""
        torque, traj = self.torque(factors)
        if isinstance(self.target, FeelObjective):
            return self.target.residuals(torque, traj, self.indices)
        return torque - self.target

    def residuals(self, factors):
        r = self.raw_residuals(factors)
        if isinstance(self.target, FeelObjective):
            return r
        n = r.shape[-1]
        return (r / (self.target_scale[:, None] * math.sqrt(n))).ravel()

    def loss(self, factors):
        """Sum over surfaces of the relative mean squared error (dimensionless)."""
        return jnp.sum(self.residuals(factors) ** 2)

    def __call__(self, y, args):
        # The residuals in the scaled factors, for `jaxsbw._fitting.optimise.optimise`.
        return self.residuals(y * self.scale)

    def loss_floor(self) -> float:
        # Each surface's torque trace is one group of relative residuals (its error over the
        # target's, or the feel reference's, RMS); the feel's penalties vanish at the answer.
        return relative_loss_floor(len(self.indices))


# --------------------------------------------------------------------------------------------
# Public entry points
# --------------------------------------------------------------------------------------------


class FitResult(AbstractFitResult):
    """The outcome of [`jaxsbw.fit_scale_factors`][] (an [`jaxsbw.AbstractFitResult`][]:
    `params` is the fitted `ScaleFactors`, `(S,)` each, `losses` the `history`).

    Fields:

    - `surfaces`: the fitted surfaces, in the order of the rows below.
    - `scale_factors` `(S, 3)`: fitted `(a [A/cm], b [A/rad], c [A/(N m)])` per surface.
    - `standard_errors` `(S, 3)`: each factor's standard error from the Gauss-Newton
      approximation of the Hessian, $\\sqrt{\\operatorname{diag}(\\sigma^2 (J^\\top J)^{-1})}$
      with $J$ the Jacobian of the residuals by `jax.jacfwd` and
      $\\sigma^2 = \\mathrm{RSS}/(m - 3)$ per surface ($m$ residuals). For a torque target they
      are in the factors' units; for a feel objective they describe the flatness of the feel
      loss and are no statistical statement.
    - `history` `(iterations + 1,)`: the loss at the start and at each iterate the solver
      takes (dimensionless: the sum over surfaces of the relative mean squared error of the
      torque); an iterate repeats where a trust-region step was rejected.
    - `loss`: the loss at `scale_factors`, the best finite iterate; `residual_rms` `(S,)`: RMS torque error (N m) against a torque
      target (NaN for a feel objective).
    - `method`, `stop_reason`, `wall_time` (s, compilation included), `t1`, `dt` (s).
    - `converged` (property): whether the fit converged (`stop_reason` is `"converged"` or
      `"target"`); a fit that did not issues a `jaxsbw.ConvergenceWarning`.
    """

    surfaces: tuple
    scale_factors: Float[np.ndarray, "S 3"]
    standard_errors: Float[np.ndarray, "S 3"]
    history: History
    loss: float
    residual_rms: Float[np.ndarray, " S"]
    method: str
    stop_reason: str
    wall_time: float
    t1: float
    dt: float

    @property
    def params(self) -> ScaleFactors:
        return ScaleFactors.from_array(self.scale_factors)

    @property
    def losses(self) -> np.ndarray:
        return self.history

    def as_dict(self) -> dict:
        """JSON-ready summary: factors and standard errors per surface, loss, iterations
        (concrete results only)."""
        refuse_tracers("FitResult.as_dict", self, "read FitResult.scale_factors or FitResult.params inside jit")
        return dict(
            surfaces=list(self.surfaces),
            scale_factors={s: ScaleFactors.from_array(self.scale_factors[i]).as_dict()
                           for i, s in enumerate(self.surfaces)},
            standard_errors={s: ScaleFactors.from_array(self.standard_errors[i]).as_dict()
                             for i, s in enumerate(self.surfaces)},
            units=dict(SCALE_FACTOR_UNITS),
            loss=float(self.loss),
            residual_rms_N_m={s: float(self.residual_rms[i]) for i, s in enumerate(self.surfaces)},
            iterations=len(self.history) - 1,
            method=self.method,
            stop_reason=self.stop_reason,
            converged=self.converged,
            wall_time_s=float(self.wall_time),
            t1=self.t1,
            dt=self.dt,
        )


def _check_surfaces(surfaces) -> tuple[str, ...]:
    if isinstance(surfaces, str):
        surfaces = (surfaces,)
    surfaces = tuple(surfaces)
    if not surfaces or any(s not in SURFACES for s in surfaces) or len(set(surfaces)) != len(surfaces):
        raise ValueError(f"surfaces={surfaces!r} is not allowed; give distinct names from {SURFACES}")
    # SURFACES order, so that "less on wet, less still on icy" compares neighbours.
    if isinstance(surfaces, tuple) and list(surfaces) != sorted(surfaces, key=SURFACES.index):
        raise ValueError(f"surfaces={surfaces!r} must be in SURFACES order {SURFACES}")
    return surfaces


def _check_factors(name, value, n_surfaces):
    arr = np.asarray(value, dtype=np.float64) if value is not None else None
    if arr is None:
        return None
    if arr.shape != (n_surfaces, 3):
        raise ValueError(f"{name} has shape {arr.shape}; it must be (len(surfaces), 3) = ({n_surfaces}, 3)")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} contains non-finite values; all must be finite")
    return arr


def _check_target(target, surfaces, n):
    if isinstance(target, str):
        if target != "feel":
            raise ValueError(f"target={target!r} is not allowed; give a torque array or 'feel'")
        return default_feel()
    if isinstance(target, FeelObjective):
        return target
    arr = np.asarray(target)
    if not np.issubdtype(arr.dtype, np.number) or np.issubdtype(arr.dtype, np.complexfloating):
        raise ValueError(f"target has dtype {arr.dtype}; it must be real torques (N m)")
    if arr.shape != (len(surfaces), n):
        raise ValueError(
            f"target has shape {arr.shape}; it must be (len(surfaces), n_samples) = ({len(surfaces)}, {n}), "
            "the feedback torque (N m) on the simulate grid 0, dt, ..., t1"
        )
    bad = ~np.isfinite(arr)
    if np.any(bad):
        raise ValueError(
            f"target contains {int(bad.sum())} non-finite value(s) (first at {np.argwhere(bad)[0].tolist()})"
        )
    return jnp.asarray(arr, dtype=jnp.float64)


def _build_problem(target, surfaces, t1, dt, init, overrides, steering=None, road=None, integrator="exponential"):
    """`(problem, surfaces, init, trajectory at init)` of a scale-factor fit, every input checked."""
    require_x64()
    integrator = as_integrator(integrator)
    surfaces = _check_surfaces(surfaces)
    params = [paper_params(s, **overrides) for s in surfaces]
    n, dt, _ = output_grid(t1, dt, params[0].ctrl_period)
    t1 = float(t1)
    target = _check_target(target, surfaces, n)
    base = stack_params(params)
    init = _check_factors("init", init, len(surfaces))
    if init is None:
        init = np.array([ScaleFactors.of(p).as_array() for p in params])
    steering, road = _check_inputs(steering, road, base, n, dt)
    traj = jax.block_until_ready(_simulate_jit(base, jnp.asarray(init), t1, dt, steering, road, integrator))
    raise_on_failure(traj, labels=[f"surface {s!r}" for s in surfaces])
    basis = _basis(traj, base)
    rms = np.sqrt(np.mean(basis**2, axis=1))  # (S, 3) N m per unit factor
    scale = np.where(rms > 0, 1.0 / np.where(rms > 0, rms, 1.0), 1.0)
    if isinstance(target, FeelObjective):
        target_scale = jnp.ones(len(surfaces))
    else:
        ts = np.sqrt(np.mean(np.asarray(target) ** 2, axis=1))
        target_scale = jnp.asarray(np.where(ts > 0, ts, 1.0))
    problem = ScaleFactorProblem(
        base=base,
        target=target,
        target_scale=target_scale,
        scale=jnp.asarray(scale),
        indices=tuple(SURFACES.index(s) for s in surfaces),
        t1=t1,
        dt=dt,
        steering=steering,
        road=road,
        integrator=integrator,
    )
    return problem, surfaces, jnp.asarray(init), traj


def _check_inputs(steering, road, base, n, dt):
    """The sampled inputs, checked as `simulate` checks them (`None` stays `None`)."""
    periods = (n - 1) * round(dt / base.ctrl_period)
    rows = int(np.shape(base.V)[0])
    return tuple(None if x is None else jnp.asarray(check_trace(name, x, periods=periods, ctrl_period=base.ctrl_period,
                                                                rows=rows))
                 for name, x in (("steering", steering), ("road", road)))


@eqx.filter_jit
def _simulate_jit(base, factors, t1, dt, steering=None, road=None, integrator="exponential"):
    return simulate_with_factors(base, factors, t1, dt, steering, road, integrator)


def _basis(traj, base) -> np.ndarray:
    """`Kwm (X2 [cm], delta_fw, tau_e)` `(S, n, 3)`: the torque per unit of each factor (N m)."""
    kwm = np.asarray(base.Kwm)[:, None, None]
    cols = np.stack([CM_PER_M * np.asarray(traj.x2), np.asarray(traj.delta_fw), np.asarray(traj.tau_e)], axis=-1)
    return kwm * cols


def fit_scale_factors(
    target,
    *,
    surfaces=SURFACES,
    t1: float,
    dt: float | None = None,
    init=None,
    method: str = "gauss_newton",
    max_steps: int | None = None,
    rtol: float = 1e-12,
    atol: float = 1e-14,
    learning_rate: float = 1e-2,
    steering=None,
    road=None,
    integrator="exponential",
    **overrides,
) -> FitResult:
    """Fit per-surface Eq. (48) scale factors `(a, b, c)` by gradient through the simulation.

    Each loss evaluation simulates the surfaces in one batch (as [`jaxsbw.simulate_surfaces`][])
    with the factors as traced leaves of the parameters; derivatives come from `jax.jacfwd`
    (Gauss-Newton, Levenberg-Marquardt) or `jax.grad` (BFGS, Adam) through the simulation.

    **Arguments:**

    - `target`: the feedback torque (N m) to match, `(len(surfaces), n_samples)` on the
      `simulate` grid `0, dt, ..., t1`; or `"feel"` for [`jaxsbw.default_feel`][]; or a
      [`jaxsbw.FeelObjective`][].
    - `surfaces`: names from `SURFACES`, in that order (default all three).
    - `t1`, `dt`: the simulated manoeuvre's duration and output interval (s; `dt` a whole
      multiple of `ctrl_period`, default the period).
    - `init`: `(len(surfaces), 3)` starting factors (default Table 1's).
    - `method`: `"gauss_newton"` (`optimistix.GaussNewton`, default: the torque is linear in
      the factors, so one step solves a torque target), `"lm"` (`optimistix.LevenbergMarquardt`),
      `"bfgs"` (`optimistix.BFGS`) or `"adam"` (`optax.adam` at `learning_rate` through
      `optimistix.OptaxMinimiser`); the last two minimise the loss, the sum of squared
      residuals, all four stepped by the project's optimiser driver (`jaxsbw/_fitting/optimise.py`).
    - `max_steps`: iteration limit (default 50 for a torque target, 300 for a feel objective:
      where its bounds bind, the minimum sits on a kink that Gauss-Newton approaches with
      halved steps, 220 iterations at motorway speed, docs/tuning.md); `rtol`, `atol`:
      optimistix's termination tolerances. Besides optimistix's test, the driver stops a fit
      whose loss has stopped falling at a stationary point (`stop_reason` `"stationary"`,
      converged; docs/tuning.md "Fits that say when they fail").
    - `steering`, `road`: the manoeuvre's sampled inputs as in [`jaxsbw.simulate`][]
      (handwheel angles in rad, road heights in m, on the controller's grid; one trace for
      every surface or one per surface), e.g. from [`jaxsbw.read_trace`][] and
      [`jaxsbw.resample`][]; `None` for the analytic inputs.
    - `integrator`: as in [`jaxsbw.simulate`][] (an [`jaxsbw.AbstractIntegrator`][], or its
      name; with [`jaxsbw.Adaptive`][] the Jacobians by `jax.jacfwd` need
      `Adaptive(adjoint=diffrax.ForwardMode())`).
    - `**overrides`: [`jaxsbw.paper_params`][] overrides applied to every surface (the
      manoeuvre, the vehicle); `a`, `b`, `c` given here are starting values only if `init`
      is not.

    **Returns:** a [`jaxsbw.FitResult`][].

    **Raises:** `ValueError` for a target of the wrong shape or with non-finite values, an
    unknown surface or method, or a bad option; `SimulationError` if a simulation fails.
    """
    refuse_tracers("fit_scale_factors", locals(),
                   RUNS_ITS_OWN_LOOP + " (jaxsbw.make_fit_loss gives a loss to differentiate)")
    start = time.perf_counter()
    solver = make_solver(method, rtol=rtol, atol=atol, learning_rate=learning_rate, allowed=ScaleFactorProblem.METHODS)
    if max_steps is not None:
        max_steps = check_int("max_steps", max_steps, 1)
    problem, surfaces, init, _ = _build_problem(target, surfaces, t1, dt, init, overrides, steering, road, integrator)
    if max_steps is None:
        max_steps = FEEL_MAX_STEPS if isinstance(problem.target, FeelObjective) else 50
    run = solve(problem, solver, init / problem.scale, max_steps=max_steps,
                advice=lambda r: _advice(problem, r.y * problem.scale, surfaces, r.loss))
    history, reason = run.loss, run.stop_reason
    factors = run.y * problem.scale
    se, rms = _standard_errors(problem, factors)
    return FitResult(
        surfaces=surfaces,
        scale_factors=np.asarray(factors),
        standard_errors=se,
        history=history,
        loss=float(np.nanmin(history)) if np.any(np.isfinite(history)) else float("nan"),
        residual_rms=rms,
        method=method,
        stop_reason=reason,
        wall_time=time.perf_counter() - start,
        t1=problem.t1,
        dt=problem.dt,
    )


def _advice(problem: ScaleFactorProblem, factors, surfaces, history=()) -> str | None:
    """What to try after a feel fit that did not converge: where the feel's bounds bind at the
    result, the loss has a kink there (a penalty switches on), which is the usual reason: the
    Gauss-Newton model of one side of the kink does not see the other, its steps are cut short,
    and the iterates creep along the kink (docs/tuning.md, "Fits that say when they fail")."""
    if not isinstance(problem.target, FeelObjective):
        return None
    history = np.asarray(history, dtype=np.float64)
    steps = max(history.size - 1, 0)
    rejected = int(np.sum(np.diff(history) == 0)) if steps else 0
    tail = history[-min(11, history.size):]
    falling = (tail[0] - tail[-1]) / abs(tail[0]) if tail.size > 1 and tail[0] != 0 else 0.0
    traj = _simulate_jit(problem.base, factors, problem.t1, problem.dt, integrator=problem.integrator)
    report = problem.target.report(traj.feedback_torque, traj, surfaces)
    out = [f"{s} peak {r['peak_torque']:.3g} N m outside {r['peak_band']}" for s, r in report.items()
           if not r["in_band"]]
    out += [f"{s} not {float(problem.target.order_margin):g} N m below the previous surface" for s, r in report.items()
            if r["below_previous"] is False]
    out += _order_binding(problem.target, traj.feedback_torque, problem.indices, surfaces)
    if not out:
        return None
    where = ("the loss has stopped falling, but the Gauss-Newton model at the result still promises descent, so "
             "the stationarity test did not pass: more steps, or another start" if falling < 1e-9 else
             "more steps converge only slowly (the default budget for a feel objective is 300; the driver stops "
             "as 'stationary' once the loss has stopped falling at a stationary point)")
    return ("the feel's bounds bind at the result (" + "; ".join(out) + "), so the loss has a kink at its "
            f"minimum, where Gauss-Newton's steps overshoot and are halved ({rejected} of {steps} steps rejected; "
            f"the loss fell by {falling:.2g} of itself over the last {tail.size - 1} steps): {where}. The target asks "
            "for more than the bounds allow at this manoeuvre: loosen peak_band or order_margin, lower the "
            "manoeuvre's lateral acceleration (steer_amp, V), or take the result as the best compromise (its loss "
            "falls monotonically)")


def _order_binding(feel: FeelObjective, torque, indices, surfaces) -> list[str]:
    """The order bounds that bind in the objective's own terms (its smooth peaks, a few
    temperatures below the maxima): within 2 % of the margin of the limit, or beyond it."""
    torque = np.abs(np.asarray(torque))
    temperature = PEAK_TEMPERATURE * np.asarray(feel.peak_band)[list(indices), 1][:, None]
    x = torque / temperature
    top = x.max(axis=1, keepdims=True)
    peaks = temperature[:, 0] * (top[:, 0] + np.log(np.mean(np.exp(x - top), axis=1)))
    margin = float(feel.order_margin)
    out = []
    for row in range(1, len(surfaces)):
        excess = peaks[row] - (peaks[row - 1] - margin)
        if excess > -0.02 * margin:
            out.append(f"{surfaces[row]}'s smooth peak {margin + excess:.4g} N m below {surfaces[row - 1]}'s, "
                       f"against an order margin of {margin:g} N m")
    return out


@eqx.filter_jit
def _residuals_and_jacobian(problem, factors):
    r = problem.raw_residuals(factors)
    return r, jax.jacfwd(problem.raw_residuals)(factors)


def _standard_errors(problem: ScaleFactorProblem, factors):
    """Gauss-Newton standard errors, $\\sqrt{\\mathrm{diag}(\\sigma^2 (J^\\top J)^{-1})}$."""
    r, jac = (np.asarray(x) for x in _residuals_and_jacobian(problem, factors))
    S = factors.shape[0]
    se = np.full((S, 3), np.nan)
    if isinstance(problem.target, FeelObjective):
        jf = jac.reshape(r.size, S * 3)
        dof = max(r.size - S * 3, 1)
        cov = float(r @ r) / dof * np.linalg.pinv(jf.T @ jf)
        se = np.sqrt(np.abs(np.diag(cov))).reshape(S, 3)
        return se, np.full(S, np.nan)
    rms = np.sqrt(np.mean(r**2, axis=1))
    for s in range(S):
        # The torque of surface s depends only on its own factors: J is block diagonal.
        js = jac[s, :, s, :]
        dof = max(r.shape[1] - 3, 1)
        cov = float(r[s] @ r[s]) / dof * np.linalg.pinv(js.T @ js)
        se[s] = np.sqrt(np.abs(np.diag(cov)))
    return se, rms


def make_fit_loss(target, *, surfaces=SURFACES, t1: float, dt: float | None = None, integrator="exponential",
                  **overrides):
    """`(loss, init)`: the loss [`jaxsbw.fit_scale_factors`][] minimises (dimensionless, the sum
    over surfaces of the relative mean squared torque error, or the feel residuals' sum of
    squares) as a function of the factors `(len(surfaces), 3)` (A/cm, A/rad, A/(N m)) alone,
    and the starting factors `(len(surfaces), 3)` (Table 1's, or those `**overrides` give).

    The one implementation of the loss: [`jaxsbw.fit_loss`][] is its one-call form. Use this
    one wherever the loss is evaluated more than once (custom optimisers, gradient checks,
    scans): the problem is checked and built once here, and `loss` is an `eqx.Module` holding
    it, so `jax.jit(jax.grad(loss))` compiles once and runs under any transformation.

    **Arguments:** `target`, `surfaces`, `t1`, `dt` (s), `**overrides` as in
    [`jaxsbw.fit_scale_factors`][]; `integrator`: as in [`jaxsbw.simulate`][] (an
    [`jaxsbw.AbstractIntegrator`][], or its name).
    """
    try:
        problem, _, init, _ = _build_problem(target, surfaces, t1, dt, None, overrides, integrator=integrator)
    except (jax.errors.TracerArrayConversionError, jax.errors.ConcretizationTypeError):
        # Inside the user's jit: the problem's build reads a simulation at the start with NumPy.
        raise ValueError("make_fit_loss (and fit_loss) cannot be traced (inside jax.jit); build the loss outside "
                         "jit, `loss, init = jaxsbw.make_fit_loss(target, ...)`, then jit `loss` (or "
                         "jax.grad(loss)), which runs under any transformation") from None
    return _Loss(problem), np.asarray(init)


def fit_loss(factors, target, *, surfaces=SURFACES, t1: float, dt: float | None = None, integrator="exponential",
             **overrides):
    """The loss of [`jaxsbw.make_fit_loss`][] at `factors` `(len(surfaces), 3)` in one call
    (dimensionless): `make_fit_loss(target, ...)[0](factors)`.

    For a single evaluation or a single `jax.grad(fit_loss)(factors, target, ...)`, which
    differentiates through the simulation. Every call checks and builds the problem again
    (one simulation at the starting factors besides the loss's own), so a loop of calls should
    take [`jaxsbw.make_fit_loss`][] instead. Arguments as there.
    """
    loss, _ = make_fit_loss(target, surfaces=surfaces, t1=t1, dt=dt, integrator=integrator, **overrides)
    return loss(jnp.asarray(factors, dtype=jnp.float64))


class _Loss(eqx.Module):
    # make_fit_loss's loss: the built problem, called on the factors.
    problem: ScaleFactorProblem

    def __call__(self, factors):
        return self.problem.loss(factors)


def closed_form_factors(target, *, surfaces=SURFACES, t1: float, dt: float | None = None, integrator="exponential",
                        **overrides):
    """The least-squares oracle: `(a, b, c)` per surface by `numpy.linalg.lstsq` of the
    torque target on `Kwm (X2 [cm], delta_fw, tau_e)`, the simulated regressors (Eqs. 48-49).

    **Returns:** `(factors, standard_errors)`, both `(len(surfaces), 3)`, the latter the
    textbook $\\sqrt{\\mathrm{diag}(s^2 (X^\\top X)^{-1})}$ with $s^2 = \\mathrm{RSS}/(n-3)$.

    `integrator` simulates the regressors: as in [`jaxsbw.simulate`][] (an
    [`jaxsbw.AbstractIntegrator`][], or its name).
    """
    refuse_tracers("closed_form_factors", locals(), "it solves with NumPy: call it outside jit")
    problem, surfaces, init, traj = _build_problem(target, surfaces, t1, dt, None, overrides, integrator=integrator)
    if isinstance(problem.target, FeelObjective):
        raise ValueError("closed_form_factors needs a torque target array, not a feel objective")
    basis = _basis(traj, problem.base)
    y = np.asarray(problem.target)
    factors, ses = [], []
    for s in range(len(surfaces)):
        coef, *_ = np.linalg.lstsq(basis[s], y[s], rcond=None)
        res = y[s] - basis[s] @ coef
        s2 = float(res @ res) / max(len(res) - 3, 1)
        factors.append(coef)
        ses.append(np.sqrt(np.diag(s2 * np.linalg.inv(basis[s].T @ basis[s]))))
    return np.asarray(factors), np.asarray(ses)


def simulate_factors(factors, *, surfaces=SURFACES, t1: float, dt: float | None = None, steering=None, road=None,
                     integrator="exponential", **overrides):
    """The stacked trajectories of `surfaces` with scale factors `factors` `(S, 3)`
    (a leading surface axis on every field, as [`jaxsbw.simulate_surfaces`][]); `steering`,
    `road`, `integrator` as in [`jaxsbw.fit_scale_factors`][]."""
    refuse_tracers("simulate_factors", factors, "it raises for a failed surface, which needs the result; use "
                   "jaxsbw.make_fit_loss for a loss of the factors, or simulate_batch with throw=False")
    integrator = as_integrator(integrator)
    surfaces = _check_surfaces(surfaces)
    base = stack_params([paper_params(s, **overrides) for s in surfaces])
    n, dt, _ = output_grid(t1, dt, base.ctrl_period)
    factors = _check_factors("factors", factors, len(surfaces))
    steering, road = _check_inputs(steering, road, base, n, dt)
    traj = _simulate_jit(base, jnp.asarray(factors), float(t1), dt, steering, road, integrator)
    raise_on_failure(traj, labels=[f"surface {s!r}" for s in surfaces])
    return traj

