"""The integrator of one controller period, as an object (docs/engine.md): the engine's
exponential step (`Exponential`) or diffrax's adaptive reference (`Adaptive`).

As diffrax's solvers do, every integrator subclasses one abstract Module and the engine calls
only its methods; the concrete classes are final. The entry points take an instance, or the
strings `"exponential"` and `"adaptive"` as a shorthand for the defaults (`as_integrator`).
"""

import abc
import functools
import math

import diffrax
import equinox as eqx
import jax.numpy as jnp
import numpy as np

from .._model.friction import friction_substeps_needed
from .._model.params import Params
from .._model.tire import tire_model
from .adaptive import adaptive_advance
from .discretisation import (
    ETD_ORDERS,
    NONLINEAR_ORDER,
    NONLINEAR_SUBSTEPS,
    discretise,
    has_forcing,
)
from .exponential import exponential_advance

# ETDRK4 steps per period for the nonlinear tires when a driver's trace (the handwheel angle or
# torque, sampled) drives the loop, by measurement (docs/engine.md, "The adaptive reference",
# experiments/trace_substeps.py): on a random-walk handwheel trace on ice at 20 m/s one step a
# period leaves the brush tire's aligning moment 1.15e-6 of its peak from the adaptive
# reference, two leave 1.4e-7. A road trace does not drive the tires and takes one.
TRACE_SUBSTEPS = 2


class AbstractIntegrator(eqx.Module):
    """How the engine advances the plant over one controller period, the voltage held.

    The engine calls `advancer` once per simulation and the function it returns once per
    period; the two properties say what the integrator offers the rest of the engine.
    """

    def constants(self, p: Params, road_trace: bool):
        """What the integrator computes once per simulation from the parameters (a pytree of
        arrays, or `None`), such as the exact step's matrices: the engine computes it once and
        passes it to `advancer`, so that its derivative rules differentiate it once
        (`_engine/autodiff.py`)."""
        return None

    @abc.abstractmethod
    def advancer(self, p: Params, road_trace: bool, constants=None):
        """`(advance, valid)` from `constants` (`self.constants(p, road_trace)` when `None`): `advance(z, u, I_next, t_k, segment) -> (z, code, steps)`, the
        engine's state `(rows, B)` one period on with the voltage `u` (V) held and the error
        integral set to `I_next`, each scenario's status code and the steps taken; `segment`
        `(2, B)` is a road trace's straight line over the period (`None`: the analytic road).
        `code` is `None` for an integrator that cannot fail within a period, and `steps` is
        `steps_per_period` where that is not `None`.
        `valid` `(B,)` is `False` where the integrator cannot be set up for a scenario."""

    def for_traces(self, p: Params, traced: bool) -> "AbstractIntegrator":
        """The integrator the engine runs for `p` when a driver's trace (`steering=` or
        `steering_torque=`) drives the loop (`traced`): itself, unless it needs finer steps
        for it."""
        return self

    @property
    def can_fail(self) -> bool:
        """Whether `advance` may report a failure (a status code) within a period."""
        return True

    @property
    def steps_per_period(self) -> int | None:
        """The steps `advance` counts in every period, when that is fixed (the engine then
        counts them after the loop rather than in it); `None` where they vary."""
        return None

    @property
    @abc.abstractmethod
    def oscillator_inputs(self) -> bool:
        """Whether the sinusoidal inputs are read from the state's oscillator rows (advanced
        exactly by the step) rather than evaluated at the sample time."""

    @property
    @abc.abstractmethod
    def per_scenario_derivatives(self) -> bool:
        """Whether derivatives may use the engine's per-scenario forward-mode rule
        (`_engine/autodiff.py`); otherwise JAX differentiates the loop itself (through the
        adjoint, for diffrax)."""

    @property
    @abc.abstractmethod
    def block_method(self) -> bool:
        """Whether a period is the engine's exact linear step, so that long unsaturated sweeps
        may take the block method (`_engine/blocks.py`)."""


class Exponential(AbstractIntegrator):
    """The engine's step (the default): the exact matrix exponential of the plant for the
    linear tire, an exponential Runge-Kutta step with the linear tire as its linear part for the
    brush and Magic Formula tires (docs/engine.md).

    **Arguments:**

    - `substeps`: exponential Runge-Kutta steps per controller period for the nonlinear
      tires and friction (default `None`: the measured default, 1 for the tires, `TRACE_SUBSTEPS`
      = 2 for them where a driver's trace (`steering=` or `steering_torque=`) drives the
      loop, and `FRICTION_SUBSTEPS` = 8 with friction (`_model/friction.py`, docs/engine.md);
      the linear step, the linear tire's without friction, is exact and takes one).
    - `order`: 4 (ETDRK4, default) or 2 (ETD2RK), for the nonlinear tires.
    """

    substeps: int | None = eqx.field(default=None, static=True)
    order: int = eqx.field(default=NONLINEAR_ORDER, static=True)

    def __check_init__(self):
        if self.substeps is None:
            pass
        elif not isinstance(self.substeps, (int, np.integer)) or isinstance(self.substeps, bool) or self.substeps < 1:
            raise ValueError(f"Exponential(substeps={self.substeps!r}) is not allowed; it must be an integer >= 1")
        if self.order not in ETD_ORDERS:
            raise ValueError(f"Exponential(order={self.order!r}) is not allowed; choose one of {ETD_ORDERS}")

    def _substeps(self, p: Params) -> int:
        # Substeps of the nonlinear step: given, or the measured default, the tires' or more
        # where the friction model says it needs more.
        default = max(NONLINEAR_SUBSTEPS, friction_substeps_needed(p))
        return (default if self.substeps is None else self.substeps) if has_forcing(p) else 1

    def for_traces(self, p: Params, traced: bool) -> "Exponential":
        # A driver's trace moves the nonlinear tires more abruptly than the analytic inputs
        # do: the measured default for it (`TRACE_SUBSTEPS`), unless substeps were given.
        if self.substeps is not None or not traced or not tire_model(p.tire).needs_forcing:
            return self
        return Exponential(substeps=max(TRACE_SUBSTEPS, friction_substeps_needed(p)), order=self.order)

    def constants(self, p: Params, road_trace: bool):
        return discretise(p, self._substeps(p), self.order, road_trace=road_trace)

    def advancer(self, p: Params, road_trace: bool, constants=None):
        disc = self.constants(p, road_trace) if constants is None else constants
        step = exponential_advance(disc, p, self._substeps(p))

        def advance(z, u, error_integral_next, t0, segment=None):
            # The exact step cannot fail once discretised (`valid`); it is one step a period.
            return step(z, u, error_integral_next), None, self.steps_per_period

        return advance, disc.valid

    @property
    def can_fail(self) -> bool:
        return False  # exact once discretised (`valid`)

    @property
    def steps_per_period(self) -> int:
        return 1

    @property
    def oscillator_inputs(self) -> bool:
        return True

    @property
    def per_scenario_derivatives(self) -> bool:
        return True

    @property
    def block_method(self) -> bool:
        return True


class Adaptive(AbstractIntegrator):
    """diffrax integrates the same plant over each controller period with the same held voltage:
    the reference the engine is tested against (docs/engine.md).

    **Arguments:**

    - `solver`: a diffrax solver (default `diffrax.Tsit5()`).
    - `rtol`, `atol`: the PID step-size controller's tolerances (default 1e-6, 1e-9).
    - `max_steps`: the step limit within one controller period (default 4096); a period that
      needs more ends the scenario with the status `max_steps` (`jaxsbw.Status.MAX_STEPS`).
    - `adjoint`: a diffrax adjoint (default `diffrax.RecursiveCheckpointAdjoint()`, for
      `jax.grad`; `diffrax.ForwardMode()` for `jax.jvp` and `jax.jacfwd`).
    """

    solver: diffrax.AbstractSolver = eqx.field(default_factory=diffrax.Tsit5)
    rtol: float = eqx.field(default=1e-6, static=True)
    atol: float = eqx.field(default=1e-9, static=True)
    max_steps: int = eqx.field(default=4096, static=True)
    adjoint: diffrax.AbstractAdjoint = eqx.field(default_factory=diffrax.RecursiveCheckpointAdjoint)

    def __check_init__(self):
        if not isinstance(self.solver, diffrax.AbstractSolver):
            raise ValueError(f"Adaptive(solver={self.solver!r}) is not allowed; it must be a diffrax solver, such as "
                             "diffrax.Tsit5()")
        if not isinstance(self.adjoint, diffrax.AbstractAdjoint):
            raise ValueError(f"Adaptive(adjoint={self.adjoint!r}) is not allowed; it must be a diffrax adjoint, such "
                             "as diffrax.RecursiveCheckpointAdjoint() or diffrax.ForwardMode()")
        for name in ("rtol", "atol"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
                    and value > 0):
                raise ValueError(f"Adaptive({name}={value!r}) is not allowed; it must be a finite number > 0")
        steps = self.max_steps
        if not isinstance(steps, (int, np.integer)) or isinstance(steps, bool) or steps < 1:
            raise ValueError(f"Adaptive(max_steps={steps!r}) is not allowed; it must be an integer >= 1")

    def advancer(self, p: Params, road_trace: bool, constants=None):
        return adaptive_advance(p, self), jnp.ones(jnp.shape(p.V), bool)

    @property
    def oscillator_inputs(self) -> bool:
        return False

    @property
    def per_scenario_derivatives(self) -> bool:
        return False

    @property
    def block_method(self) -> bool:
        return False


# The string shorthands the entry points accept for `integrator=`.
INTEGRATOR_NAMES = {"exponential": Exponential, "adaptive": Adaptive}


@functools.cache
def _by_name(name: str) -> AbstractIntegrator:
    return INTEGRATOR_NAMES[name]()  # made once: an equinox Module costs tens of us to build


def as_integrator(integrator) -> AbstractIntegrator:
    """`integrator` as an `AbstractIntegrator`: an instance as it is, `"exponential"` or
    `"adaptive"` as that class with its defaults; `ValueError` for anything else."""
    if isinstance(integrator, AbstractIntegrator):
        return integrator
    if isinstance(integrator, str) and integrator in INTEGRATOR_NAMES:
        return _by_name(integrator)
    raise ValueError(f"integrator={integrator!r} is not allowed; it must be jaxsbw.Exponential(...), "
                     f"jaxsbw.Adaptive(...) or one of the names {tuple(INTEGRATOR_NAMES)}")
