"""The road-feel law: the feedback-motor current from the road and the steering, Eq. (48) or a
network, as an object.

As the tires are, every law subclasses one abstract Module; the concrete classes are final.
A law says how it is applied to the recorded signals (`current`): one sample `()`, or rows
over the scenarios `(..., B)` (the engine's layout). `road_feel_law` converts the shorthands
the entry points take (`None` for Eq. 48, a bare callable such as a `RoadFeelMLP`).
"""

import abc
import functools
from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp

from .._config import require_x64
from .params import Params
from .schedule import scheduled_factors


class ScaleFactors(eqx.Module):
    """Eq. (48)'s scale factors: `a` (A/cm), `b` (A/rad), `c` (A/(N m)), arrays of one shape
    (a scalar each for one scenario, `(S,)` for a stack of them)."""

    a: jax.Array
    b: jax.Array
    c: jax.Array

    @classmethod
    def of(cls, params: Params) -> "ScaleFactors":
        """The factors of `params`."""
        return cls(params.a, params.b, params.c)

    @classmethod
    def from_array(cls, x) -> "ScaleFactors":
        """From an array `(..., 3)` of `(a, b, c)`."""
        return cls(x[..., 0], x[..., 1], x[..., 2])

    @classmethod
    def in_effect(cls, params: Params) -> "ScaleFactors":
        """The factors Eq. (48) uses at `params.V`: those of `params`, times the multipliers of
        `params.feel_schedule` at that speed where there is one (`jaxsbw.FactorSchedule`)."""
        return cls(*scheduled_factors(params))

    def as_array(self):
        """`(..., 3)`: `(a, b, c)` on the last axis."""
        return jnp.stack([self.a, self.b, self.c], axis=-1)

    def as_dict(self) -> dict:
        """`{"a": a, "b": b, "c": c}` as Python floats (one scenario)."""
        return {"a": float(self.a), "b": float(self.b), "c": float(self.c)}

    def apply(self, params: Params) -> Params:
        """`params` with these factors."""
        return eqx.tree_at(lambda p: (p.a, p.b, p.c), params, (self.a, self.b, self.c))

    def current(self, x2_cm, delta_fw, tau_e):
        """Eq. (48): `I_E = a X2 + b delta_fw + c tau_e` (A), `X2` in cm, `delta_fw` in rad,
        `tau_e` in N m."""
        return self.a * x2_cm + self.b * delta_fw + self.c * tau_e


# The factors' units, for files and messages.
SCALE_FACTOR_UNITS = {"a": "A/cm", "b": "A/rad", "c": "A/(N m)"}


def eq48_current(x2_cm, delta_fw, tau_e, params: Params):
    """Road-feel current `I_E = a X2 + b delta_fw + c tau_e` (A), Eq. (48).

    `X2` in cm (as the paper's tables quote it), `delta_fw` in rad, `tau_e` in N m. With
    `params.feel_schedule` the factors are scheduled by speed, `a(V), b(V), c(V)`
    (`jaxsbw.FactorSchedule`, docs/tuning.md); without one they are `params.a, b, c`.
    """
    require_x64()
    return ScaleFactors.in_effect(params).current(x2_cm, delta_fw, tau_e)


class AbstractRoadFeel(eqx.Module):
    """A road-feel law: the feedback-motor current (A) from the front axle's vertical
    displacement `X2` (cm), the front-wheel angle `delta_fw` (rad) and the aligning moment
    `tau_e` (N m)."""

    # Whether the current is a linear function of `(X2, delta_fw, tau_e)` without offset, for
    # each scenario: then the loop below the voltage limit stays linear, and long sweeps may take
    # the block method (`_engine/blocks.py`).
    linear_in_signals: ClassVar[bool] = False
    # Whether the law has parameters of its own (a network's weights), beyond those of
    # `Params`: the engine's per-scenario derivative rule covers only `Params`, so such a law
    # inside the loop is differentiated by JAX's reverse mode (`_engine/loop.py`).
    weights_outside_params: ClassVar[bool] = True

    @abc.abstractmethod
    def current(self, x2_cm, delta_fw, tau_e, params: Params):
        """The current (A), of the shape of the signals: one sample `()`, or rows over the
        scenarios `(..., B)` with `params` leaves `(B,)`."""

    def input_box(self, batch: int):
        """`(batch, 2, n)`: the training box of the law's inputs (`X2` cm, `delta_fw` rad,
        `tau_e` N m, then any further inputs), or `None` where the law has none."""
        return None


class Eq48RoadFeel(AbstractRoadFeel):
    """Eq. (48), the default: `I_E = a X2 + b delta_fw + c tau_e` with the factors `a` (A/cm),
    `b` (A/rad), `c` (A/(N m)) of `Params`, scheduled by speed where `Params.feel_schedule`
    holds a `jaxsbw.FactorSchedule` (constant in a simulation, whose speed is)."""

    linear_in_signals: ClassVar[bool] = True
    weights_outside_params: ClassVar[bool] = False

    def current(self, x2_cm, delta_fw, tau_e, params: Params):
        return eq48_current(x2_cm, delta_fw, tau_e, params)


class NetworkRoadFeel(AbstractRoadFeel):
    """One network for every scenario: `network` maps the `(3,)` input `(X2 [cm], delta_fw
    [rad], tau_e [N m])` of one sample to the current (A), such as a trained
    [`jaxsbw.RoadFeelMLP`][] or any JAX-traceable callable."""

    network: object

    def current(self, x2_cm, delta_fw, tau_e, params: Params):
        features = jnp.stack([x2_cm, delta_fw, tau_e])
        if features.ndim == 1:
            return self.network(features)
        # Rows of scenarios (the engine's layout): the network over every entry.
        flat = features.reshape(3, -1)
        return jax.vmap(self.network, in_axes=-1)(flat).reshape(features.shape[1:])

    def input_box(self, batch: int):
        box = getattr(self.network, "input_box", None)
        return None if box is None else jnp.broadcast_to(box, (batch,) + box.shape)


class SpeedRoadFeel(AbstractRoadFeel):
    """One network for every scenario that also reads the speed: `network` maps the `(4,)` input
    `(X2 [cm], delta_fw [rad], tau_e [N m], V [m/s])` of one sample to the current (A), for a
    law that changes with speed (Eq. 48 with a `jaxsbw.FactorSchedule`), such as a
    [`jaxsbw.RoadFeelMLP`][] trained by `train_mlp` on `make_dataset(..., with_speed=True)`."""

    network: object

    def current(self, x2_cm, delta_fw, tau_e, params: Params):
        speed = jnp.broadcast_to(params.V, jnp.shape(x2_cm))  # (B,) in the engine's layout
        features = jnp.stack([x2_cm, delta_fw, tau_e, speed])
        if features.ndim == 1:
            return self.network(features)
        flat = features.reshape(4, -1)
        return jax.vmap(self.network, in_axes=-1)(flat).reshape(features.shape[1:])

    def input_box(self, batch: int):
        # The box's columns in the order of `Trajectory.limits.feel_box`: V after (a, b, c).
        box = getattr(self.network, "input_box", None)
        if box is None:
            return None
        full = jnp.full((2, 7), jnp.nan).at[:, :3].set(box[:, :3]).at[:, 6].set(box[:, 3])
        return jnp.broadcast_to(full, (batch, 2, 7))


class PerScenarioRoadFeel(AbstractRoadFeel):
    """One network per scenario: `networks` is a network pytree whose leaves have a leading
    axis `B` (all of one architecture), network `b` driving scenario `b`."""

    networks: object

    def current(self, x2_cm, delta_fw, tau_e, params: Params):
        x = jnp.stack([x2_cm, delta_fw, tau_e])  # (3, ..., B): network b on the entries of column b

        def one(net, xb):  # (3, ...)
            flat = xb.reshape(3, -1)
            return jax.vmap(net, in_axes=-1)(flat).reshape(xb.shape[1:])

        return jnp.moveaxis(jax.vmap(one, in_axes=(0, -1))(self.networks, x), 0, -1)

    def input_box(self, batch: int):
        return getattr(self.networks, "input_box", None)  # (B, 2, n)


@functools.cache
def _eq48() -> "Eq48RoadFeel":
    return Eq48RoadFeel()  # made once: an equinox Module costs tens of us to build


def road_feel_law(road_feel) -> AbstractRoadFeel:
    """`road_feel` as an `AbstractRoadFeel`: a law as it is, `None` as Eq. (48), a callable as
    the network of every scenario. (The entry points check a callable's output at the door,
    `_simulation/validation.py`.)"""
    if road_feel is None:
        return _eq48()
    if isinstance(road_feel, AbstractRoadFeel):
        return road_feel
    if callable(road_feel):
        return NetworkRoadFeel(road_feel)
    raise ValueError(
        f"road_feel={road_feel!r} is not allowed; it must be None (Eq. 48), a jaxsbw.AbstractRoadFeel or a "
        "callable mapping (X2 [cm], delta_fw [rad], tau_e [N m]) to a current [A]"
    )
