"""System identification through the simulation: a vehicle parameter from a measured trace.

The tire's vertical stiffness `k2` (Table 5) from the front axle's vertical displacement `X2`
(the quarter car, Eqs. 32-45), and the front cornering stiffness `Caf` or the aligning-moment
stiffness `Cf` (Table 4) from the aligning moment `tau_e` (the bicycle model, Eqs. 15-31): a
nonlinear least-squares fit of the simulated trace to the measured one, by Gauss-Newton with
the Jacobian from forward-mode differentiation through the simulation (one parameter:
one tangent, the cheapest derivative measured, docs/tuning.md).
"""

import math
import time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from .._config import require_x64
from .._custom_types import History
from .._engine.integrator import as_integrator
from .._model.loop import SIGNAL_UNITS
from .._model.params import Params
from .._simulation.simulate import simulate
from .._simulation.validation import RUNS_ITS_OWN_LOOP, output_grid, refuse_tracers
from .optimise import FIT_METHODS, AbstractFitResult, make_solver
from .problem import AbstractFitProblem, relative_loss_floor, solve

# Identifiable parameter -> the signal it is identified from by default.
IDENTIFIABLE: dict[str, str] = dict(k2="x2", Caf="tau_e", Cf="tau_e")
SIGNALS: tuple[str, ...] = ("x2", "tau_e", "delta_fw", "yaw_rate", "lateral_acceleration", "beta")


class SysIdResult(AbstractFitResult):
    """The outcome of [`jaxsbw.identify_parameter`][] (an [`jaxsbw.AbstractFitResult`][]:
    `params` is the `estimate`, `losses` the `history`).

    Fields:

    - `name`, `signal`: the identified parameter and the measured signal.
    - `estimate`, `initial`: the identified value and the starting guess (the parameter's unit).
    - `standard_error`: Gauss-Newton standard error, $\\sigma / \\sqrt{J^\\top J}$ with
      $J = \\partial\\,\\mathrm{signal} / \\partial\\theta$ (by `jax.jacfwd` through the solve)
      and $\\sigma^2 = \\mathrm{RSS} / (n - 1)$.
    - `residual_rms`: RMS of measured minus simulated signal at the estimate (the signal's
      unit); with a right model it estimates the measurement noise.
    - `history`: loss (relative mean squared error) at the start and after each iteration.
    - `stop_reason`, `wall_time` (s, compilation included).
    - `converged` (property): whether the identification converged (`stop_reason` is
      `"converged"` or `"target"`); one that did not issues a `jaxsbw.ConvergenceWarning`.
    """

    name: str
    signal: str
    estimate: float
    initial: float
    standard_error: float
    residual_rms: float
    history: History
    stop_reason: str
    wall_time: float

    @property
    def params(self) -> float:
        return self.estimate

    @property
    def losses(self) -> np.ndarray:
        return self.history


class IdentificationProblem(AbstractFitProblem):
    """Relative residuals of the simulated against the measured signal as a function of the
    log of the parameter's ratio to its start, `y = log(theta / init)`."""

    ENTRY_POINT = "jaxsbw.identify_parameter"
    METHODS = FIT_METHODS

    params: Params
    measured: Float[Array, " n"]
    init: Float[Array, ""]
    scale: Float[Array, ""]
    name: str = eqx.field(static=True)
    signal: str = eqx.field(static=True)
    t1: float = eqx.field(static=True)
    dt: float = eqx.field(static=True)
    integrator: object = "exponential"  # an AbstractIntegrator (or its name)

    def simulated(self, theta):
        p = eqx.tree_at(lambda q: getattr(q, self.name), self.params, theta)
        return getattr(simulate(p, t1=self.t1, dt=self.dt, integrator=self.integrator), self.signal)

    def theta(self, y):
        # Log parameterisation: the stiffness stays positive whatever step the solver takes.
        return self.init * jnp.exp(y[0])

    def __call__(self, y, args):
        # Relative residuals: their sum of squares is the relative mean squared error.
        r = self.simulated(self.theta(y)) - self.measured
        return r / (self.scale * math.sqrt(r.shape[0]))

    def loss_floor(self) -> float:
        # One trace of relative residuals (the error over the measured signal's RMS).
        return relative_loss_floor(1)


@eqx.filter_jit
def _signal_and_jacobian(problem: IdentificationProblem, theta):
    return problem.simulated(theta), jax.jacfwd(problem.simulated)(theta)


def identify_parameter(
    name: str,
    measured,
    *,
    params: Params,
    t1: float,
    dt: float | None = None,
    signal: str | None = None,
    init: float | None = None,
    method: str = "gauss_newton",
    max_steps: int = 30,
    rtol: float = 1e-10,
    atol: float = 1e-12,
    integrator="exponential",
) -> SysIdResult:
    """Identify one parameter of `params` from a measured trace by least squares through the simulation.

    **Arguments:**

    - `name`: the parameter, one of `IDENTIFIABLE` (`"k2"`, `"Caf"`, `"Cf"`).
    - `measured`: the measured signal `(n,)` on the `simulate` grid `0, dt, ..., t1`, in the
      signal's unit (`x2` in m, `tau_e` in N m, see `jaxsbw.SIGNAL_UNITS`).
    - `params`: every other parameter (the manoeuvre and the known vehicle values).
    - `t1`, `dt`: the grid (s; `dt` a whole multiple of `ctrl_period`, default the period).
    - `signal`: the measured signal (default `IDENTIFIABLE[name]`).
    - `init`: starting value (default `params`' own value of `name`).
    - `method`: `"gauss_newton"` (default), `"lm"`, `"bfgs"` or `"adam"`.
    - `max_steps`, `rtol`, `atol`: iteration limit and optimistix tolerances.
    - `integrator`: as in [`jaxsbw.simulate`][] (with [`jaxsbw.Adaptive`][] the standard
      error's `jax.jacfwd` needs `Adaptive(adjoint=diffrax.ForwardMode())`).

    **Returns:** a [`jaxsbw.SysIdResult`][].

    **Raises:** `ValueError` for an unknown parameter or signal, a measured trace of the
    wrong shape or with non-finite values, or a non-positive `init`.
    """
    refuse_tracers("identify_parameter", locals(), RUNS_ITS_OWN_LOOP)
    require_x64()
    start = time.perf_counter()
    if name not in IDENTIFIABLE:
        raise ValueError(f"name={name!r} is not allowed; choose one of {tuple(IDENTIFIABLE)}")
    signal = IDENTIFIABLE[name] if signal is None else signal
    if signal not in SIGNALS:
        raise ValueError(f"signal={signal!r} is not allowed; choose one of {SIGNALS}")
    if not isinstance(params, Params):
        raise ValueError(f"params must be a jaxsbw.Params, not {type(params).__name__}")
    solver = make_solver(method, rtol=rtol, atol=atol, allowed=IdentificationProblem.METHODS)
    integrator = as_integrator(integrator)
    n, dt, _ = output_grid(t1, dt, params.ctrl_period)
    y = np.asarray(measured)
    if y.shape != (n,):
        raise ValueError(f"measured has shape {y.shape}; it must be ({n},), the {signal} trace on the simulate grid")
    if not np.all(np.isfinite(y)):
        raise ValueError(f"measured contains {int((~np.isfinite(y)).sum())} non-finite value(s)")
    theta0 = float(getattr(params, name)) if init is None else float(init)
    if not (math.isfinite(theta0) and theta0 > 0):
        raise ValueError(f"init={init!r} is not allowed; {name} must be finite and > 0 ({SIGNAL_UNITS.get(signal)})")
    scale = float(np.sqrt(np.mean(y**2))) or 1.0
    problem = IdentificationProblem(
        params=params,
        measured=jnp.asarray(y, dtype=jnp.float64),
        init=jnp.asarray(theta0),
        scale=jnp.asarray(scale),
        name=name,
        signal=signal,
        t1=float(t1),
        dt=dt,
        integrator=integrator,
    )
    run = solve(problem, solver, jnp.zeros(1), max_steps=max_steps)
    history, reason = run.loss, run.stop_reason
    theta = problem.theta(run.y)
    # Standard error from the forward-mode Jacobian (one tangent), whatever the method.
    sim, jac = (np.asarray(v) for v in _signal_and_jacobian(problem, theta))
    res = y - sim
    sigma2 = float(res @ res) / max(n - 1, 1)
    se = math.sqrt(sigma2 / float(jac @ jac)) if float(jac @ jac) > 0 else math.inf
    return SysIdResult(
        name=name,
        signal=signal,
        estimate=float(theta),
        initial=theta0,
        standard_error=se,
        residual_rms=float(np.sqrt(np.mean(res**2))),
        history=history,
        stop_reason=reason,
        wall_time=time.perf_counter() - start,
    )

