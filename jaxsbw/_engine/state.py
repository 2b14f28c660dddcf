"""The rows of the engine's state: the loop's states by name (`jaxsbw/_model/loop.py`) and the
two oscillators that carry the sinusoidal road and steering; the bounds beyond which a run has
diverged; the state at rest.
"""

import math

import jax.numpy as jnp

from .._model.loop import StateLayout, params_layout
from .._model.params import Params

# Rows of the engine's state: the loop states (`jaxsbw/_model/loop.py`), then the two
# oscillators that carry the sinusoidal road (w_amp sin, w_amp cos of w_r t) and steering
# (steer_amp sin, cos of w_s t) exactly from sample to sample. With a road trace the road's
# rows hold the trace's height and slope over the period instead.
ROAD_ROWS = ("road_sin", "road_cos")


STEER_ROWS = ("steer_sin", "steer_cos")


def engine_rows(params: Params) -> StateLayout:
    """The rows of the engine's state for the structure of `params` (with or without the
    tires' lag states), oscillators included."""
    return params_layout(params, ROAD_ROWS + STEER_ROWS)


# Bounds no physical run of this model reaches; a state beyond them means the loop diverged
# (for instance a destabilising controller). With the voltage clipped a destabilised loop runs
# away at a bounded speed and never overflows, so non-finiteness alone would not catch it.
DIVERGENCE_BOUNDS = dict(delta_fw=math.pi, beta=math.pi / 2, x2=1.0)  # rad, rad, m


def within_bounds(delta_fw, beta, x2):
    """`True` where the state is inside `DIVERGENCE_BOUNDS` (`False` for nan as well)."""
    b = DIVERGENCE_BOUNDS
    return (jnp.abs(delta_fw) <= b["delta_fw"]) & (jnp.abs(beta) <= b["beta"]) & (jnp.abs(x2) <= b["x2"])


def initial_state(p: Params):
    """The engine's state at rest, `(18, B)` (`(20, B)` with relaxation): zero but the
    oscillators' `(sin, cos)` rows."""
    rows = engine_rows(p)
    z = jnp.zeros((rows.size,) + jnp.shape(p.V))
    if p.road_input == "sine":
        z = z.at[rows["road_cos"]].set(p.w_amp)
    if p.steer_input == "sine":
        z = z.at[rows["steer_cos"]].set(p.steer_amp)
    return z
