"""Lateral dynamics: the linear 2-DOF bicycle model of Eqs. (15)-(31).

State `(beta, r)` = (side-slip angle rad, yaw rate rad/s); input `delta_fw` (rad);
output the self-aligning moment `tau_e` (N m).
"""

import jax.numpy as jnp
from jaxtyping import Array, Float

from ._params import Params


def front_slip_angle(state, delta_fw, params: Params):
    """Front axle slip angle `alpha_f = delta_fw - beta - lf r / V` (rad), Eq. (17)."""
    beta, r = state
    return delta_fw - beta - params.lf * r / params.V


def rear_slip_angle(state, params: Params):
    """Rear axle slip angle `alpha_r = -beta + lr r / V` (rad), Eq. (18)."""
    beta, r = state
    return -beta + params.lr * r / params.V


def aligning_moment(state, delta_fw, params: Params):
    """Self-aligning moment `tau_e = Cf (tp + tm) alpha_f` (N m), Eqs. (30)-(31)."""
    return params.Cf * (params.tp + params.tm) * front_slip_angle(state, delta_fw, params)


def bicycle_vector_field(
    state: Float[Array, " 2"], delta_fw, params: Params
) -> Float[Array, " 2"]:
    """Time derivative of `(beta, r)`, Eqs. (19)-(23).

    **Arguments:**

    - `state`: `(beta, r)` (rad, rad/s).
    - `delta_fw`: front-wheel angle (rad).
    - `params`: a [`jaxsbw.Params`][].

    **Returns:** `(dbeta/dt, dr/dt)` (rad/s, rad/s^2).
    """
    p = params
    beta, r = state
    Fyf = p.Caf * front_slip_angle(state, delta_fw, p)
    Fyr = p.Car * rear_slip_angle(state, p)
    dbeta = (Fyf + Fyr) / (p.m * p.V) - r  # Eqs. (19), (21)
    dr = (p.lf * Fyf - p.lr * Fyr) / p.Iz  # Eqs. (20), (23)
    return jnp.stack([dbeta, dr])


def bicycle_state_space(params: Params):
    """State-space form `(A, B, C, D)` of the bicycle model with output `tau_e`, Eq. (31).

    **Returns:** `A` `(2, 2)`, `B` `(2, 1)`, `C` `(1, 2)`, `D` `(1, 1)`, float64 arrays;
    state `(beta, r)` (rad, rad/s), input `delta_fw` (rad), output `tau_e` (N m).
    """
    p = params
    mV = p.m * p.V
    A = jnp.array(
        [
            [-(p.Caf + p.Car) / mV, (p.lr * p.Car - p.lf * p.Caf) / (mV * p.V) - 1.0],
            [(p.lr * p.Car - p.lf * p.Caf) / p.Iz, -(p.lf**2 * p.Caf + p.lr**2 * p.Car) / (p.Iz * p.V)],
        ]
    )
    B = jnp.array([[p.Caf / mV], [p.lf * p.Caf / p.Iz]])
    k = p.Cf * (p.tp + p.tm)
    C = jnp.array([[-k, -k * p.lf / p.V]])
    D = jnp.array([[k]])
    return A, B, C, D
