"""Vertical dynamics: the 2-DOF quarter car of Eqs. (32)-(45).

State `(x1, dx1/dt, x2, dx2/dt)` = sprung and unsprung displacement (m) and velocity (m/s);
inputs `(w, dw/dt)` = road height (m) and its rate (m/s); output `x2` (m), the front axle's
vertical displacement used by the road-feel law.
"""

import jax.numpy as jnp
from jaxtyping import Array, Float

from .._config import require_x64
from .params import Params


def quarter_car_vector_field(
    state: Float[Array, " 4"], road: Float[Array, " 2"], params: Params
) -> Float[Array, " 4"]:
    """Time derivative of the quarter-car state, Eqs. (32)-(43).

    **Arguments:**

    - `state`: `(x1, dx1/dt, x2, dx2/dt)` (m, m/s, m, m/s).
    - `road`: `(w, dw/dt)` (m, m/s).
    - `params`: a [`jaxsbw.Params`][].

    **Returns:** the derivative of `state` (m/s, m/s^2, m/s, m/s^2).
    """
    require_x64()
    p = params
    x1, v1, x2, v2 = state
    w, dw = road
    suspension = p.k1 * (x1 - x2) + p.b1 * (v1 - v2)
    tire = p.k2 * (x2 - w) + p.b2 * (v2 - dw)
    return jnp.stack([v1, -suspension / p.m1, v2, (suspension - tire) / p.m2])


def quarter_car_state_space(params: Params):
    """State-space form `(A, B, C, D)` of the quarter car with output `x2`.

    **Returns:** `A` `(4, 4)`, `B` `(4, 2)`, `C` `(1, 4)`, `D` `(1, 2)`, float64 arrays;
    inputs `(w, dw/dt)` (m, m/s), output `x2` (m).
    """
    require_x64()
    p = params
    z = jnp.zeros_like(p.k1)
    one = jnp.ones_like(p.k1)
    A = jnp.array(
        [
            [z, one, z, z],
            [-p.k1 / p.m1, -p.b1 / p.m1, p.k1 / p.m1, p.b1 / p.m1],
            [z, z, z, one],
            [p.k1 / p.m2, p.b1 / p.m2, -(p.k1 + p.k2) / p.m2, -(p.b1 + p.b2) / p.m2],
        ]
    )
    B = jnp.array([[z, z], [z, z], [z, z], [p.k2 / p.m2, p.b2 / p.m2]])
    C = jnp.array([[z, z, one, z]])
    D = jnp.zeros((1, 2))
    return A, B, C, D
