"""The road-feel law in the recorded signals: Eq. (48), a network shared by every scenario, or one
network per scenario (`PerScenario`).
"""

import equinox as eqx
import jax
import jax.numpy as jnp

from .._model.loop import loop_signals
from .._model.params import Params


class PerScenario(eqx.Module):
    """One road-feel network per scenario: a network pytree whose leaves have a leading `B`."""

    networks: object


def signals_function(p: Params, road_feel):
    """`signals(sample) -> dict` of every recorded signal (`loop_signals`, `jaxsbw/_model/loop.py`)."""
    road_feel = adapted_law(road_feel)

    def signals(sample):
        out = loop_signals(sample.state, sample.voltage, sample.delta_sw, sample.w, p, road_feel)
        # 1 where the held voltage sits at the limit (for the `saturated_fraction` metric).
        out["voltage_saturated"] = jnp.where(jnp.abs(sample.voltage) >= p.v_max, 1.0, 0.0)
        return out

    return signals


def adapted_law(road_feel):
    """The road-feel law as `jaxsbw/_model/loop.py`'s `feel_current` takes it: `None` (Eq. 48),
    a network, or one network per scenario mapped over the scenarios' axis."""
    if isinstance(road_feel, PerScenario):
        stacked = road_feel.networks

        def law(x):  # (3, ..., B): network b on the entries of column b
            def one(net, xb):  # (3, ...)
                flat = xb.reshape(3, -1)
                return jax.vmap(net, in_axes=-1)(flat).reshape(xb.shape[1:])

            return jnp.moveaxis(jax.vmap(one, in_axes=(0, -1))(stacked, x), 0, -1)

        return MappedLaw(law)
    return road_feel


class MappedLaw:
    """A road-feel law already mapped over the scenarios: `(3, B) -> (B,)`."""

    mapped = True

    def __init__(self, fn):
        self.fn = fn

    def __call__(self, x):
        return self.fn(x)
