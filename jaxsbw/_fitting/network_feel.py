"""Tuning the road-feel network's weights to target feel metrics (docs/tires.md, "Tuning the network to feel").

The counterpart of [`jaxsbw.tune_feel`][] for the network: instead of Eq. (48)'s `(b, c)`, the
weights of a [`jaxsbw.RoadFeelMLP`][] are trained so that [`jaxsbw.feel_metrics`][] of the
network-driven weave (`jaxsbw.simulate(weave_params(surface), road_feel=model)`, brush tire)
hit their targets. The residuals are the metrics' relative errors, as in `tune_feel`, plus a
small Tikhonov term on the weights' change (the network has more weights than there are
targets; the term picks the smallest change that reaches them and keeps the problem well
posed for Gauss-Newton / Levenberg-Marquardt). Derivatives go through the simulation and the
metrics by `jax.jacfwd`, and the optimiser driver (`jaxsbw/_fitting/optimise.py`) is the one of the
scale-factor fit and end-to-end training.

The starting network is fitted to Eq. (48) with the surface's tuned factors (the two-stage path
of `experiments/end_to_end.py`): `train_mlp(..., skip=True)` on `make_dataset(...,
preset="tuned")`. Its standardisation comes from that data and stays fixed, and its skip term
is the linear law, so training starts from the tuned preset's feel.
"""

import math
import time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree

from .._custom_types import History
from .._engine.integrator import as_integrator
from .._model.params import Params
from .._network.mlp import RoadFeelMLP
from .._simulation.simulate import simulate
from .._simulation.validation import RUNS_ITS_OWN_LOOP, refuse_tracers
from .dataset import make_dataset
from .feel import WEAVE_AY, as_floats, check_feel_targets, feel_metrics, weave_params
from .optimise import FIT_METHODS, AbstractFitResult, make_solver
from .problem import AbstractFitProblem, relative_loss_floor, solve
from .training import train_mlp

NETWORK_FEEL_T1 = 7.5  # s: one and a half weave periods; the first half is dropped as the start transient


class NetworkFeelProblem(AbstractFitProblem):
    """Relative errors of the chosen feel metrics, and the weights' change, as a function
    of the flat trainable weights `y`."""

    ENTRY_POINT = "jaxsbw.tune_network_feel"
    METHODS = FIT_METHODS

    model: RoadFeelMLP
    params: Params
    y0: jax.Array
    targets: jax.Array  # (k,)
    regularisation: jax.Array
    names: tuple = eqx.field(static=True)
    t1: float = eqx.field(static=True)
    dt: float = eqx.field(static=True)
    t_start: float = eqx.field(static=True)
    min_samples: float = eqx.field(static=True)
    integrator: object = "exponential"  # an AbstractIntegrator (or its name)

    def unpack(self, y) -> RoadFeelMLP:
        _, unravel = ravel_pytree(self.model.trainable())
        return self.model.with_trainable(unravel(y))

    def metrics(self, y):
        traj = simulate(self.params, t1=self.t1, dt=self.dt, road_feel=self.unpack(y), integrator=self.integrator,
                        throw=False)
        return feel_metrics(traj, t_start=self.t_start, min_samples=self.min_samples)

    def __call__(self, y, args):
        m = self.metrics(y)
        values = jnp.stack([m[k] for k in self.names])
        errors = (values - self.targets) / jnp.abs(self.targets)
        return jnp.concatenate([errors, self.regularisation * (y - self.y0)])

    def loss_floor(self) -> float:
        # One relative error per target metric (the weights' pull adds to the loss, so a
        # regularised tuning reaches the floor only where the weights did not move).
        return relative_loss_floor(len(self.names))


def initial_network(
    surface: str = "dry",
    *,
    hidden: int = 6,
    n_scenarios: int = 2,
    t1: float = 1.0,
    dt: float = 0.01,
    seed: int = 0,
    max_steps: int = 50,
) -> RoadFeelMLP:
    """A 3-input network with the skip term fitted by Levenberg-Marquardt to Eq. (48) with
    `surface`'s tuned factors on `n_scenarios` random manoeuvres of `t1` (s) sampled every
    `dt` (s) ([`jaxsbw.make_dataset`][] with `preset="tuned"`, [`jaxsbw.train_mlp`][])."""
    x, y = make_dataset(surface, n_scenarios=n_scenarios, t1=t1, dt=dt, seed=seed, subsample=2, preset="tuned")
    model, _ = train_mlp(x, y, method="lm", hidden=hidden, skip=True, seed=seed, max_steps=max_steps)
    return model


def tune_network_feel(
    targets: dict,
    surface: str = "dry",
    *,
    model: RoadFeelMLP | None = None,
    t1: float = NETWORK_FEEL_T1,
    dt: float = 0.01,
    t_start: float = 2.5,
    tire: str = "brush",
    ay_peak: float = WEAVE_AY,
    method: str = "lm",
    max_steps: int = 8,
    regularisation: float = 1e-3,
    min_samples: float = 5.0,
    hidden: int = 6,
    seed: int = 0,
    integrator="exponential",
    **overrides,
) -> tuple[RoadFeelMLP, "NetworkFeelTuning"]:
    """Train a road-feel network's weights so that the weave's feel metrics hit `targets`.

    Minimises, over the network's trainable weights `w` (`RoadFeelMLP.trainable()`; the
    standardisation stays fixed),

    $$\\sum_k \\left(\\frac{m_k(w) - m_k^\\star}{|m_k^\\star|}\\right)^2
    + \\lambda^2 \\lVert w - w_0 \\rVert^2,$$

    with `m_k` the metrics of [`jaxsbw.feel_metrics`][] on
    `jaxsbw.simulate(weave_params(surface, tire=tire), t1=t1, dt=dt, road_feel=network)`.
    Derivatives go through the simulation and the metrics (`jax.jacfwd`); the optimiser is
    optimistix Levenberg-Marquardt by default, stepped by the project's optimiser driver
    (`jaxsbw/_fitting/optimise.py`).

    **Arguments:**

    - `targets`: metric name -> target value, in `FEEL_METRIC_UNITS`, as for
      [`jaxsbw.tune_feel`][]; for example `{"torque_at_0p1g": 2.0, "torque_gradient_0g": 2.1}`
      (N m, N m/(m/s^2)).
    - `surface`: one of `SURFACES`.
    - `model`: the starting 3-input [`jaxsbw.RoadFeelMLP`][]; default: one fitted to Eq. (48)
      with the surface's tuned factors (`hidden` tanh units, `seed`), see the module docstring.
    - `t1`, `dt`: simulation length and output interval (s); the default 7.5 s at 0.01 s holds
      one and a half 5 s weave periods.
    - `t_start`: samples before this time (s) are dropped by the metrics (half a period: the
      start transient; what is left is one whole period).
    - `tire`, `ay_peak`, `**overrides`: the weave, as in [`jaxsbw.weave_params`][] (`ay_peak`
      in m/s^2).
    - `method`, `max_steps`: optimiser (`"lm"`, `"gauss_newton"`, `"bfgs"`, `"adam"`) and its
      iteration limit.
    - `regularisation`: `lambda` (-), weight of the weights' change against the relative errors.
    - `min_samples`: as for `feel_metrics`; lower than its default 20 for the coarse `dt`.
    - `integrator`: as in [`jaxsbw.simulate`][].

    **Returns:** `(model, tuning)`: the tuned network (a map from `(3,)` inputs to a scalar
    current in A), and a [`jaxsbw.NetworkFeelTuning`][] with `targets`, `metrics_before` and
    `metrics_after` (all metrics, `FEEL_METRIC_UNITS`), `loss` (the objective at the start and
    after each iteration, dimensionless), `stop_reason`, `converged` (a tuning that did not
    converge issues a `jaxsbw.ConvergenceWarning`), `wall_time` (s) and the network as
    `params`.

    **Raises:** `ValueError` for an unknown metric, a non-finite or zero target, a model that
    is not a 3-input `RoadFeelMLP`, or a start whose targeted metrics are not finite.
    """
    refuse_tracers("tune_network_feel", locals(), RUNS_ITS_OWN_LOOP)
    start = time.perf_counter()
    check_feel_targets(targets)
    solver = make_solver(method, rtol=1e-10, atol=1e-12, allowed=NetworkFeelProblem.METHODS)
    integrator = as_integrator(integrator)
    if not (isinstance(regularisation, (int, float)) and math.isfinite(regularisation) and regularisation >= 0):
        raise ValueError(f"regularisation={regularisation!r} is not allowed; it must be a finite number >= 0")
    if model is None:
        model = initial_network(surface, hidden=hidden, dt=dt, seed=seed)
    if not isinstance(model, RoadFeelMLP) or model.n_inputs != 3:
        raise ValueError("model must be a 3-input jaxsbw.RoadFeelMLP (inputs X2 [cm], delta_fw [rad], tau_e [N m])")
    params = weave_params(surface, ay_peak=ay_peak, tire=tire, **overrides)
    names = tuple(targets)
    y0, _ = ravel_pytree(model.trainable())
    problem = NetworkFeelProblem(
        model=model,
        params=params,
        y0=y0,
        targets=jnp.asarray([float(targets[k]) for k in names]),
        regularisation=jnp.asarray(float(regularisation)),
        names=names,
        t1=float(t1),
        dt=float(dt),
        t_start=float(t_start),
        min_samples=float(min_samples),
        integrator=integrator,
    )
    metrics = problem.metrics  # the solve inside is jit-compiled; the metrics are cheap eagerly
    before = as_floats(metrics(y0))
    bad = [k for k in names if not np.isfinite(before[k])]
    if bad:
        raise ValueError(
            f"the starting network's {bad} are not finite on this weave (too few samples or no reach); "
            "lower min_samples or dt, or choose other metrics"
        )
    run = solve(problem, solver, y0, max_steps=max_steps)
    tuned = problem.unpack(run.y)
    after = as_floats(metrics(run.y))
    return tuned, NetworkFeelTuning(
        surface=surface,
        model=tuned,
        targets={k: float(v) for k, v in targets.items()},
        metrics_before=before,
        metrics_after=after,
        loss=np.asarray(run.loss),
        stop_reason=run.stop_reason,
        wall_time=time.perf_counter() - start,
    )


class NetworkFeelTuning(AbstractFitResult):
    """The outcome of [`jaxsbw.tune_network_feel`][] (an [`jaxsbw.AbstractFitResult`][]: `params`
    is the tuned network, `losses` the `loss`).

    Fields: `surface`; `model` (the tuned [`jaxsbw.RoadFeelMLP`][]); `targets`,
    `metrics_before`, `metrics_after` (metric name -> value, `FEEL_METRIC_UNITS`); `loss` (the
    objective, dimensionless, at the start and after each iteration); `stop_reason`;
    `wall_time` (s, compilation included).
    """

    surface: str
    model: RoadFeelMLP
    targets: dict
    metrics_before: dict
    metrics_after: dict
    loss: History
    stop_reason: str
    wall_time: float

    @property
    def params(self) -> RoadFeelMLP:
        return self.model

    @property
    def losses(self) -> np.ndarray:
        return self.loss
