"""The recorded signals of the engine's samples, with the road-feel law (`_model/road_feel.py`)."""

import jax.numpy as jnp

from .._model.loop import loop_signals
from .._model.params import Params
from .._model.road_feel import AbstractRoadFeel


def signals_function(p: Params, road_feel: AbstractRoadFeel):
    """`signals(sample) -> dict` of every recorded signal (`loop_signals`, `jaxsbw/_model/loop.py`)."""

    def signals(sample):
        out = loop_signals(sample.state, sample.voltage, sample.delta_sw, sample.w, p, road_feel)
        # 1 where the held voltage sits at the limit (for the `saturated_fraction` metric).
        out["voltage_saturated"] = jnp.where(jnp.abs(sample.voltage) >= p.v_max, 1.0, 0.0)
        return out

    return signals
