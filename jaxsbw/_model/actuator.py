"""Front-wheel actuator: the bond-graph model of Eqs. (3)-(14).

DC motor -> rotor inertia -> shaft compliance -> pinion -> rack -> steering arm -> tie-rod
compliance -> wheel inertia about the steering axis, loaded by the aligning torque tau_e.

State (docs/model.md section 1), in this order:
`(p2, p6, q9, p13, q16, p18, delta_fw)` =
(flux linkage Wb, rotor momentum N m s, shaft twist rad, rack momentum N s,
tie-rod deflection rad, wheel momentum N m s, front-wheel angle rad).
Inputs `(Vw, tau_e)` = (motor voltage V, road torque N m); output `delta_fw` (rad).
"""

import jax.numpy as jnp
from jaxtyping import Array, Float

from .._config import require_x64
from .params import Params

ACTUATOR_STATES = ("p2", "p6", "q9", "p13", "q16", "p18", "delta_fw")


def actuator_vector_field(
    state: Float[Array, " 7"], inputs: Float[Array, " 2"], params: Params
) -> Float[Array, " 7"]:
    """Time derivative of the actuator state, Eqs. (3)-(9) and (13).

    **Arguments:**

    - `state`: `(p2, p6, q9, p13, q16, p18, delta_fw)` in (Wb, N m s, rad, N s, rad, N m s, rad).
    - `inputs`: `(Vw, tau_e)`: motor voltage (V) and aligning torque on the wheel (N m).
    - `params`: a [`jaxsbw.Params`][].

    **Returns:** the derivative of `state`, in the state's units per second.
    """
    require_x64()
    p = params
    p2, p6, q9, p13, q16, p18, _ = state
    Vw, tau_e = inputs
    return jnp.stack(
        [
            -(p.Rwa / p.Lwa) * p2 - (p.Kwm / p.Jwm) * p6 + Vw,  # Eq. (3)
            (p.Kwm / p.Lwa) * p2 - (p.Bwm / p.Jwm) * p6 - q9 / p.Cwm,  # Eq. (4)
            p6 / p.Jwm - p13 / (p.Gmr * p.Mr),  # Eq. (5)
            q9 / (p.Gmr * p.Cwm) - (p.Br / p.Mr) * p13 - (p.Gr / p.Ctr) * q16,  # Eq. (6)
            (p.Gr / p.Mr) * p13 - p18 / p.Jt,  # Eq. (7)
            q16 / p.Ctr - (p.Bt / p.Jt) * p18 - tau_e,  # Eq. (8), road torque as in Eq. (13)
            p18 / p.Jt,  # wheel angle
        ]
    )


def actuator_state_space(params: Params):
    """State-space form `(A, B, C, D)` of the actuator, Eqs. (12)-(14).

    `dx/dt = A x + B u`, `delta_fw = C x + D u` with `x` as in
    [`jaxsbw.actuator_vector_field`][] and `u = (Vw, tau_e)` (V, N m).

    **Returns:** `A` `(7, 7)`, `B` `(7, 2)`, `C` `(1, 7)`, `D` `(1, 2)`, float64 arrays.
    """
    require_x64()
    p = params
    z = jnp.zeros_like(p.Rwa)
    one = jnp.ones_like(p.Rwa)
    A = jnp.array(
        [
            [-p.Rwa / p.Lwa, -p.Kwm / p.Jwm, z, z, z, z, z],
            [p.Kwm / p.Lwa, -p.Bwm / p.Jwm, -1 / p.Cwm, z, z, z, z],
            [z, 1 / p.Jwm, z, -1 / (p.Gmr * p.Mr), z, z, z],
            [z, z, 1 / (p.Gmr * p.Cwm), -p.Br / p.Mr, -p.Gr / p.Ctr, z, z],
            [z, z, z, p.Gr / p.Mr, z, -1 / p.Jt, z],
            [z, z, z, z, 1 / p.Ctr, -p.Bt / p.Jt, z],
            [z, z, z, z, z, 1 / p.Jt, z],
        ]
    )
    B = jnp.array(
        [[one, z], [z, z], [z, z], [z, z], [z, z], [z, -one], [z, z]]
    )
    C = jnp.array([[z, z, z, z, z, z, one]])
    D = jnp.zeros((1, 2))
    return A, B, C, D


def actuator_energy(state: Float[Array, " 7"], params: Params):
    """Stored energy `H` (J) of the actuator: inductance, inertias and compliances."""
    require_x64()
    p = params
    p2, p6, q9, p13, q16, p18, _ = state
    return (
        p2**2 / (2 * p.Lwa)
        + p6**2 / (2 * p.Jwm)
        + q9**2 / (2 * p.Cwm)
        + p13**2 / (2 * p.Mr)
        + q16**2 / (2 * p.Ctr)
        + p18**2 / (2 * p.Jt)
    )


def actuator_power_balance(state: Float[Array, " 7"], inputs: Float[Array, " 2"], params: Params):
    """Right-hand side of `dH/dt` (W): supplied electrical power minus dissipation minus
    the power delivered to the road, `Vw i - Rwa i^2 - Bwm w_m^2 - Br v^2 - Bt w_t^2 - tau_e w_t`."""
    require_x64()
    p = params
    p2, p6, _, p13, _, p18, _ = state
    Vw, tau_e = inputs
    i, w_m, v, w_t = p2 / p.Lwa, p6 / p.Jwm, p13 / p.Mr, p18 / p.Jt
    return Vw * i - p.Rwa * i**2 - p.Bwm * w_m**2 - p.Br * v**2 - p.Bt * w_t**2 - tau_e * w_t
