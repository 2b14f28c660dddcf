"""On-centre steering feel: the weave manoeuvre and its metrics (docs/tires.md).

The weave is the classic on-centre test (Norman, SAE 840069, 1984): a sinusoidal handwheel
input at constant speed, 0.2 Hz at 100 km/h, of an amplitude that gives about +/-0.2 g of
lateral acceleration. The feel is read off the loop of handwheel torque against lateral
acceleration (and against handwheel angle): its slopes at 0 g and 0.1 g, the torque at 0.1 g,
and the lateral acceleration left when the torque crosses zero (the loop's hysteresis).

Every metric is a kernel-weighted local cubic regression on one branch of the loop (handwheel
turning left, or right), averaged over the two branches, so the metrics are smooth functions
of the traces: `jax.grad` goes through them, to scale factors or network weights.
"""

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from .._custom_types import History
from .._engine.integrator import as_integrator
from .._model.bicycle import bicycle_state_space
from .._model.params import Params, paper_params, stack_params
from .._model.road_feel import ScaleFactors
from .._simulation.simulate import simulate_batch
from .._simulation.validation import (
    RUNS_ITS_OWN_LOOP,
    output_grid,
    raise_on_failure,
    refuse_tracers,
)
from .feel_schedule import (
    DEFAULT_FACTORS,
    DEFAULT_REGULARISATION,
    DEFAULT_SMOOTHNESS,
    SCHEDULE_TARGETS,
    WEAVE_SCHEDULE_TARGETS,
    FeelScheduleResult,
    tune_schedule,
)
from .optimise import FIT_METHODS, AbstractFitResult, make_solver
from .problem import AbstractFitProblem, relative_loss_floor, solve
from .scale_factors import _basis, simulate_with_factors

G = 9.81  # m/s^2 per g, as the default `Params.g`
WEAVE_SPEED = 100.0 / 3.6  # m/s
WEAVE_FREQ = 0.2  # Hz
WEAVE_AY = 0.2 * G  # m/s^2
WEAVE_T1 = 15.0  # s: three periods; `feel_metrics` drops the first by default

FEEL_METRIC_UNITS = dict(
    torque_at_0p1g="N m",
    torque_gradient_0g="N m/(m/s^2)",
    torque_gradient_0p1g="N m/(m/s^2)",
    hysteresis_ay="m/s^2",
    steering_stiffness="N m/rad",
    steering_sensitivity="(m/s^2)/rad",
    ay_peak="m/s^2",
    torque_peak="N m",
)


def _lateral_gain(p: Params, freq):
    """|a_y / delta_fw| (m/s^2 per rad) of the linear bicycle model at `freq` (Hz)."""
    A, B, _, _ = (np.asarray(x) for x in bicycle_state_space(p))
    s = 2j * np.pi * freq
    x = np.linalg.solve(s * np.eye(A.shape[0]) - A, B[:, 0])  # (beta, r[, lags]) per rad of steer
    return float(abs(float(p.V) * (s * x[0] + x[1])))


def weave_params(surface: str = "dry", *, ay_peak: float = WEAVE_AY, **overrides) -> Params:
    """Parameters of the weave manoeuvre on one surface.

    A handwheel sine at 0.2 Hz at 100 km/h (`V` = 27.78 m/s) on a flat road, with the brush
    tire and the tuned scale factors. Its amplitude gives `ay_peak` in the *linear* bicycle
    model at 0.2 Hz, and is the same on every surface: the driver makes the same input, and
    on ice (mu = 0.1) the car reaches its friction limit of about 0.1 g instead.

    **Arguments:**

    - `surface`: one of `SURFACES`.
    - `ay_peak`: lateral acceleration amplitude (m/s^2) of the linear model, default 0.2 g.
    - `**overrides`: [`jaxsbw.paper_params`][] overrides (and `preset=`), applied on top of
      the weave's `V=27.78, steer_input="sine", steer_freq=0.2, road_input="flat",
      tire="brush", preset="tuned"`; a `steer_amp` given here replaces the computed one.

    **Returns:** a [`jaxsbw.Params`][]; simulate it for `WEAVE_T1` = 15 s.
    """
    refuse_tracers("weave_params's ay_peak", ay_peak, "pass a Python number: it sets the handwheel amplitude "
                   "through a NumPy frequency response; trace steer_amp through Params.replace instead")
    if not (isinstance(ay_peak, (int, float)) and math.isfinite(ay_peak) and ay_peak > 0):
        raise ValueError(f"ay_peak={ay_peak!r} is not allowed; it must be a finite number > 0 (m/s^2)")
    options = dict(V=WEAVE_SPEED, steer_input="sine", steer_freq=WEAVE_FREQ, road_input="flat", tire="brush",
                   preset="tuned")
    options.update(overrides)
    preset = options.pop("preset")
    p = paper_params(surface, preset=preset, **options)
    if "steer_amp" not in overrides:
        amp = float(p.steering_ratio) * ay_peak / _lateral_gain(p, float(p.steer_freq))
        p = p.replace(steer_amp=amp)
    return p


def _local_cubic(x, y, weights, x0, h):
    """Value and slope at `x0` of a cubic fitted to `(x, y)` under the kernel `exp(-d^2/2)`,
    `d = (x - x0)/h`, times `weights`."""
    d = (x - x0) / h
    k = weights * jnp.exp(-0.5 * d**2)
    X = jnp.stack([jnp.ones_like(d), d, d**2, d**3], axis=-1)
    XtK = X.T * k
    coef = jnp.linalg.solve(XtK @ X, XtK @ y)
    return coef[0], coef[1] / h, jnp.sum(k)


def _branches(t, delta_sw, t_start):
    rate = jnp.gradient(delta_sw, t)
    used = (t >= t_start).astype(t.dtype)
    rising = (rate > 0).astype(t.dtype)
    return used * rising, used * (1.0 - rising), used


def feel_metrics_from_signals(
    t, delta_sw, ay, torque, *, t_start: float = 5.0, bandwidth: float = 0.1, min_samples: float = 20.0
) -> dict:
    """[`jaxsbw.feel_metrics`][] on plain arrays `(n,)`: time (s), handwheel angle (rad),
    lateral acceleration (m/s^2) and handwheel torque (N m)."""
    t_given = t
    t, delta_sw, ay, torque = (jnp.asarray(v, dtype=jnp.float64) for v in (t, delta_sw, ay, torque))
    if not (t.ndim == 1 and t.shape == delta_sw.shape == ay.shape == torque.shape):
        raise ValueError(
            "feel_metrics takes one unbatched trace: t, delta_sw, ay and torque must have the same shape (n,), "
            f"got {t.shape}, {delta_sw.shape}, {ay.shape}, {torque.shape}; use jax.vmap for a batch"
        )
    if not (isinstance(t_start, (int, float)) and math.isfinite(t_start) and t_start >= 0):
        raise ValueError(f"t_start={t_start!r} is not allowed; it must be a number of seconds >= 0")
    # Read from the given array with NumPy: inside a trace (jit, eval_shape) even an operation on
    # a concrete JAX array is staged, and its value unknown.
    if not isinstance(t_given, jax.core.Tracer) and not t_start < float(np.asarray(t_given)[-1]):
        raise ValueError(f"t_start={t_start!r} is not allowed; it must be below t[-1] = "
                         f"{float(np.asarray(t_given)[-1])} (s)")
    up, down, used = _branches(t, delta_sw, t_start)
    ay_peak = jnp.max(jnp.abs(ay) * used)
    torque_peak = jnp.max(jnp.abs(torque) * used)
    sw_peak = jnp.max(jnp.abs(delta_sw) * used)
    h_ay, h_T, h_sw = bandwidth * ay_peak, bandwidth * torque_peak, bandwidth * sw_peak

    nan = jnp.full((), jnp.nan)

    def both(x, y, x0, h):
        (v1, s1, n1), (v2, s2, n2) = _local_cubic(x, y, up, x0, h), _local_cubic(x, y, down, x0, h)
        # A branch that passes x0 too fast to leave samples under the kernel (a saturated
        # tire's lateral acceleration jumps through zero) gives no fit: NaN, not noise.
        ok = jnp.minimum(n1, n2) >= min_samples
        v1, s1, v2, s2 = (jnp.where(ok, v, nan) for v in (v1, s1, v2, s2))
        return 0.5 * (v1 + v2), 0.5 * (s1 + s2), v1, v2

    a = 0.1 * G
    _, slope0, _, _ = both(ay, torque, 0.0, h_ay)
    vp, sp, _, _ = both(ay, torque, a, h_ay)
    vm, sm, _, _ = both(ay, torque, -a, h_ay)
    # Beyond the reach of the trace (on ice the friction limit is about 0.1 g) the 0.1 g
    # metrics would be extrapolations: NaN says so.
    reach = ay_peak >= a + h_ay
    _, _, ay_up, ay_down = both(torque, ay, 0.0, h_T)
    _, stiffness, _, _ = both(delta_sw, torque, 0.0, h_sw)
    _, sensitivity, _, _ = both(delta_sw, ay, 0.0, h_sw)
    return dict(
        torque_at_0p1g=jnp.where(reach, 0.5 * (vp - vm), nan),
        torque_gradient_0g=slope0,
        torque_gradient_0p1g=jnp.where(reach, 0.5 * (sp + sm), nan),
        hysteresis_ay=0.5 * jnp.abs(ay_up - ay_down),
        steering_stiffness=stiffness,
        steering_sensitivity=sensitivity,
        ay_peak=ay_peak,
        torque_peak=torque_peak,
    )


def feel_metrics(trajectory, *, t_start: float = 5.0, bandwidth: float = 0.1, min_samples: float = 20.0) -> dict:
    """On-centre steering-feel metrics of a weave (or any sinusoidal-steer) trajectory.

    The handwheel torque is `trajectory.feedback_torque` (Eq. 49), the lateral acceleration
    `trajectory.lateral_acceleration`. Each metric fits a local cubic (Gaussian kernel of
    width `bandwidth` times the signal's peak) to each branch of the loop (handwheel angle
    rising, falling) and averages the two branches; "at 0.1 g" averages +0.1 g and -0.1 g
    (odd part), with 1 g = 9.81 m/s^2.

    **Arguments:**

    - `trajectory`: an unbatched [`jaxsbw.Trajectory`][] (use `jax.vmap` over a batch).
    - `t_start`: samples before this time (s) are the start transient and are dropped
      (default 5 s, one weave period).
    - `bandwidth`: kernel width as a fraction of the peak of the abscissa (-).
    - `min_samples`: a metric is NaN where a branch has less kernel weight than this many
      samples (the trace passes the point too fast, or not at all).

    **Returns:** a dict of float64 scalars (units in `FEEL_METRIC_UNITS`):

    - `torque_at_0p1g` (N m): handwheel torque at 0.1 g (NaN if the trace does not reach it).
    - `torque_gradient_0g`, `torque_gradient_0p1g` (N m per m/s^2): slope of torque against
      lateral acceleration at 0 g and at 0.1 g.
    - `hysteresis_ay` (m/s^2): lateral acceleration at zero handwheel torque (half the
      loop's width at zero torque).
    - `steering_stiffness` (N m/rad): slope of torque against handwheel angle at zero angle.
    - `steering_sensitivity` ((m/s^2)/rad), `ay_peak` (m/s^2), `torque_peak` (N m).
    """
    return feel_metrics_from_signals(
        trajectory.t,
        trajectory.delta_sw,
        trajectory.lateral_acceleration,
        trajectory.feedback_torque,
        t_start=t_start,
        bandwidth=bandwidth,
        min_samples=min_samples,
    )


def as_floats(metrics: dict) -> dict:
    """A dict of scalar arrays as Python floats (for results and files)."""
    return {k: float(v) for k, v in jax.device_get(metrics).items()}


# --------------------------------------------------------------------------------------------
# Tuning (b, c) of Eq. (48) to target feel metrics through the nonlinear-tire simulation
# --------------------------------------------------------------------------------------------


class FeelProblem(AbstractFitProblem):
    """Relative errors of the chosen feel metrics as a function of the scaled `(b, c)`."""

    ENTRY_POINT = "jaxsbw.tune_feel"
    METHODS = FIT_METHODS

    base: Params  # stacked over one surface, leading axis 1 (for `simulate_with_factors`)
    a: Float[Array, ""]
    scale: Float[Array, " 2"]  # (2,) starting (b, c)
    targets: Float[Array, " k"]  # (k,)
    names: tuple = eqx.field(static=True)
    t1: float = eqx.field(static=True)
    dt: float = eqx.field(static=True)
    t_start: float = eqx.field(static=True)
    integrator: object = "exponential"  # an AbstractIntegrator (or its name)

    def metrics(self, bc):
        factors = jnp.concatenate([self.a[None], bc])[None, :]
        traj = simulate_with_factors(self.base, factors, self.t1, self.dt, integrator=self.integrator)
        row = jax.tree.map(lambda x: x[0], traj)
        return feel_metrics(row, t_start=self.t_start)

    def __call__(self, y, args):
        m = self.metrics(y * self.scale)
        values = jnp.stack([m[k] for k in self.names])
        return (values - self.targets) / jnp.abs(self.targets)

    def loss_floor(self) -> float:
        # One relative error per target metric.
        return relative_loss_floor(len(self.names))


class _WeaveAtKnots(eqx.Module):
    """The weave's metrics at each knot's speed as a function of the factors there `(3, K)`.

    With the paper's loop (`handwheel="none"`) the feedback torque does not act on the vehicle:
    `X2`, `delta_fw`, `tau_e` and the lateral acceleration of a weave do not depend on the
    factors, and its torque is `Kwm (a X2 + b delta_fw + c tau_e)` (Eqs. 48-49), linear in them.
    So one simulation per speed, at the start, serves every iteration of the tuning, and the
    metrics' derivatives are those of the local regressions alone."""

    basis: Float[Array, "K n 3"]  # Kwm (X2 [cm], delta_fw, tau_e) per knot (N m per unit factor)
    t: Float[Array, " n"]
    delta_sw: Float[Array, "K n"]
    ay: Float[Array, "K n"]
    t_start: float = eqx.field(static=True)

    def __call__(self, factors):
        torque = jnp.einsum("knj,jk->kn", self.basis, factors)
        return jax.vmap(lambda d, a, T: feel_metrics_from_signals(self.t, d, a, T, t_start=self.t_start))(
            self.delta_sw, self.ay, torque)


def _weave_at_knots(surface, speeds, *, ay_peak, t1, dt, t_start, integrator, overrides) -> _WeaveAtKnots:
    """One weave per knot speed (`weave_params(surface, V=v, ...)`), simulated in one batch."""
    ps = [weave_params(surface, ay_peak=ay_peak, **dict(overrides, V=float(v))) for v in speeds]
    if ps[0].handwheel != "none":
        raise ValueError(f"weave targets over speeds need handwheel='none' (got {ps[0].handwheel!r}): only then does "
                         "the feedback torque not act on the vehicle, so that one weave per speed serves every "
                         "iteration; tune the weave at one speed (tune_feel without speeds=) instead")
    base = stack_params(ps)
    _, dt, _ = output_grid(t1, dt, base.ctrl_period)
    traj = jax.block_until_ready(eqx.filter_jit(simulate_batch)(base, t1=float(t1), dt=dt, integrator=integrator))
    raise_on_failure(traj, labels=[f"the weave at V = {float(v):g} m/s" for v in speeds])
    return _WeaveAtKnots(basis=jnp.asarray(_basis(traj, base)), t=traj.t[0], delta_sw=traj.delta_sw,
                         ay=traj.lateral_acceleration, t_start=float(t_start))


def check_feel_targets(targets) -> None:
    """Raise `ValueError` unless `targets` maps names of `FEEL_METRIC_UNITS` to finite, non-zero values."""
    if not isinstance(targets, dict) or not targets:
        raise ValueError("targets must be a non-empty dict of metric name -> value")
    for name, value in targets.items():
        if name not in FEEL_METRIC_UNITS:
            raise ValueError(f"unknown feel metric {name!r}; choose from {tuple(FEEL_METRIC_UNITS)}")
        if not (isinstance(value, (int, float)) and math.isfinite(value) and value != 0):
            raise ValueError(f"target {name}={value!r} is not allowed; it must be finite and non-zero")


class FeelTuning(AbstractFitResult):
    """The outcome of [`jaxsbw.tune_feel`][] (an [`jaxsbw.AbstractFitResult`][]: `params` is the
    tuned `ScaleFactors`, `losses` the `history`).

    Fields: `surface`; `factors` and `initial` ([`jaxsbw.ScaleFactors`][], `a` in A/cm, `b` in
    A/rad, `c` in A/(N m)); `targets`, `metrics_before`, `metrics_after` (metric name -> value,
    `FEEL_METRIC_UNITS`); `history` (the loss, dimensionless, at the start and after each
    iteration); `stop_reason`. `a`, `b`, `c` (properties) are the tuned factors as floats (concrete
    results only: inside `jit` read `factors`).
    """

    surface: str
    factors: ScaleFactors
    initial: ScaleFactors
    targets: dict
    metrics_before: dict
    metrics_after: dict
    history: History
    stop_reason: str

    @property
    def params(self) -> ScaleFactors:
        return self.factors

    @property
    def losses(self) -> np.ndarray:
        return self.history

    @property
    def a(self) -> float:
        return self._float("a")

    @property
    def b(self) -> float:
        return self._float("b")

    @property
    def c(self) -> float:
        return self._float("c")

    def _float(self, name: str) -> float:
        value = getattr(self.factors, name)
        refuse_tracers(f"FeelTuning.{name}", value, f"read FeelTuning.factors.{name} (a JAX array) inside jit")
        return float(value)

    def as_dict(self) -> dict:
        """JSON-ready summary: the factors before and after, the metrics, the losses (concrete
        results only)."""
        refuse_tracers("FeelTuning.as_dict", self, "read FeelTuning.factors and FeelTuning.history inside jit")
        return dict(surface=self.surface, **self.factors.as_dict(),
                    initial={k: v for k, v in self.initial.as_dict().items() if k != "a"},
                    targets=dict(self.targets), metrics_before=dict(self.metrics_before),
                    metrics_after=dict(self.metrics_after), history=[float(h) for h in self.history],
                    stop_reason=self.stop_reason, converged=self.converged)


def tune_feel(
    targets: dict,
    surface: str = "dry",
    *,
    ay_peak: float = WEAVE_AY,
    t1: float = WEAVE_T1,
    dt: float | None = None,
    t_start: float = 5.0,
    method: str = "gauss_newton",
    max_steps: int | None = None,
    integrator="exponential",
    speeds=None,
    factors=DEFAULT_FACTORS,
    interpolation: str = "linear",
    smoothness: float = DEFAULT_SMOOTHNESS,
    regularisation: float = DEFAULT_REGULARISATION,
    **overrides,
) -> "FeelTuning | FeelScheduleResult":
    """Tune `(b, c)` of Eq. (48) so that the weave's feel metrics hit `targets`; with `speeds=`,
    tune them as a schedule over speed so that steady-state figures hit `targets` at every speed.

    The loss is the sum of squared relative errors of the metrics of [`jaxsbw.feel_metrics`][]
    on the weave of [`jaxsbw.weave_params`][] (brush tire by default), each evaluation a
    simulation; derivatives go through the simulation and the metrics (`jax.jacfwd`), and
    the optimiser driver (`jaxsbw/_fitting/optimise.py`) is shared with [`jaxsbw.fit_scale_factors`][]. The
    weave's road is flat, so `X2 = 0` and `a` has no effect: it is kept.

    **Arguments:**

    - `targets`: metric name -> target value, in `FEEL_METRIC_UNITS`; for example
      `{"torque_at_0p1g": 2.0, "torque_gradient_0g": 2.5}` (two metrics for two factors).
    - `surface`, `ay_peak`, `**overrides`: the weave, as in `weave_params`.
    - `t1`, `dt`, `t_start`: simulation length, sampling interval (a whole multiple of
      `ctrl_period`, default the period) and transient cut (s).
    - `method`, `max_steps`: as for `fit_scale_factors` (`"gauss_newton"`, `"lm"`, ...);
      `max_steps` defaults to 10 for the weave and 50 for a schedule.
    - `integrator`: as in [`jaxsbw.simulate`][].

    **Returns:** a [`jaxsbw.FeelTuning`][]: the tuned `b` (A/rad), `c` (A/(N m)) and the
    unchanged `a` (A/cm), the metrics before and after, the loss history, the stop reason and
    `converged` (a tuning that did not converge issues a `jaxsbw.ConvergenceWarning`).

    **With `speeds=`** (a schedule over speed, docs/tuning.md "Feel across speed"):

    - `targets`: steady-state figures of [`jaxsbw.steady_state_handling`][]: `torque_at_0p1g`
      (N m), `torque_gradient_at_0p1g`, `torque_gradient_at_0g` (N m per m/s^2), each a number
      (the same at every speed), one value per speed, or a function of the speed (m/s), e.g.
      `{"torque_gradient_at_0p1g": lambda V: 1.0 + 0.02 * V}` (lighter when parking).
    - `speeds`: the schedule's knots (m/s), increasing, >= 1; the targets hold there.
    - `factors`: which factors are scheduled, `("b",)` by default, or `("b", "c")` (`a` acts on
      the road's X2, zero in a steady turn); `interpolation`: `"linear"` or `"monotone_cubic"`
      between knots.
    - `smoothness` (-, default 1e-3): weight of the squared second derivative of the log
      multipliers over the normalised log speed (a power law of V costs nothing);
      `regularisation` (-, default 0): weight of the squared log multipliers, the pull towards the
      preset's factors, needed (> 0) where there are more factors than figures.
    - The weave's metrics that the factors move, `torque_gradient_0g`, `torque_gradient_0p1g`
      (N m per m/s^2), `hysteresis_ay` (m/s^2), `steering_stiffness` (N m/rad), `torque_peak`
      (N m), may be targets too, in the same three forms: one weave per knot speed
      (`weave_params(surface, V=knot, ay_peak=ay_peak, **overrides)`, `t1`, `dt`, `t_start` as
      above) is simulated once, before the first iteration (with `handwheel="none"` the torque is
      linear in the factors and the weave's other signals do not depend on them; the handwheel
      side is refused).
    - `surface`, `preset` (in `**overrides`, default `"tuned"`) and `**overrides`: the car, as
      `jaxsbw.paper_params` (the paper's linear tire by default); `ay_peak`, `t1`, `dt` and
      `t_start` apply only to the weave's targets (the steady-state figures are the loop's
      equilibrium).

    Returns a [`jaxsbw.FeelScheduleResult`][]: `params` (with `feel_schedule`), the figures
    before and after, `converged`.

    **Raises:** `ValueError` for an unknown metric or a non-finite or zero target.
    """
    refuse_tracers("tune_feel", locals(), RUNS_ITS_OWN_LOOP)
    if speeds is not None:
        weave_targets = isinstance(targets, dict) and any(k in WEAVE_SCHEDULE_TARGETS and k not in SCHEDULE_TARGETS
                                                          for k in targets)
        weave_only = dict(ay_peak=(ay_peak, WEAVE_AY), t1=(t1, WEAVE_T1), dt=(dt, None), t_start=(t_start, 5.0))
        given = [k for k, (v, default) in weave_only.items() if v != default]
        if given and not weave_targets:
            raise ValueError(f"{given[0]}= is not allowed with speeds= and steady-state targets only: it sets the "
                             f"weave, which only the weave's targets {tuple(WEAVE_SCHEDULE_TARGETS)} use")
        weave = None
        if weave_targets:
            schedule_keys = ("preset",)
            weave_overrides = {k: v for k, v in overrides.items() if k not in schedule_keys}
            weave_overrides["preset"] = overrides.get("preset", "tuned")

            def weave(knots):
                return _weave_at_knots(surface, knots, ay_peak=ay_peak, t1=t1, dt=dt, t_start=t_start,
                                       integrator=as_integrator(integrator), overrides=weave_overrides)

        return tune_schedule(targets, surface, speeds=speeds, factors=factors, interpolation=interpolation,
                             smoothness=smoothness, regularisation=regularisation, method=method,
                             max_steps=50 if max_steps is None else max_steps, weave=weave, **overrides)
    if max_steps is None:
        max_steps = 10
    check_feel_targets(targets)
    solver = make_solver(method, rtol=1e-10, atol=1e-12, allowed=FeelProblem.METHODS)
    integrator = as_integrator(integrator)
    p = weave_params(surface, ay_peak=ay_peak, **overrides)
    _, dt, _ = output_grid(t1, dt, p.ctrl_period)
    names = tuple(targets)
    scale = jnp.stack([p.b, p.c])
    problem = FeelProblem(
        base=stack_params([p]),
        a=p.a,
        scale=scale,
        targets=jnp.asarray([float(targets[k]) for k in names]),
        names=names,
        t1=float(t1),
        dt=float(dt),
        t_start=float(t_start),
        integrator=integrator,
    )
    before = as_floats(eqx.filter_jit(problem.metrics)(scale))
    run = solve(problem, solver, jnp.ones(2), max_steps=max_steps)
    bc = run.y * scale
    after = as_floats(eqx.filter_jit(problem.metrics)(bc))
    return FeelTuning(
        surface=surface,
        factors=ScaleFactors(p.a, bc[0], bc[1]),
        initial=ScaleFactors.of(p),
        targets={k: float(v) for k, v in targets.items()},
        metrics_before=before,
        metrics_after=after,
        history=np.asarray(run.loss),
        stop_reason=run.stop_reason,
    )
