"""Lateral dynamics: the 2-DOF bicycle model of Eqs. (15)-(31).

State `(beta, r)` = (side-slip angle rad, yaw rate rad/s); input `delta_fw` (rad);
output the self-aligning moment `tau_e` (N m). With `params.relaxation` the tires relax: the
state gains `(alpha_f_eff, alpha_r_eff)` (rad), the slip angles the tires act on, which lag the
kinematic ones of Eqs. (17)-(18) over the relaxation lengths (docs/model.md section 9):

    (relax_f / V) d(alpha_f_eff)/dt + alpha_f_eff = alpha_f,   likewise at the rear.

The axle forces and the aligning moment come from the tire chosen by `params.tire`: the
paper's linear tire (default, Eqs. 19-23 and 31 exactly), or the brush model or Magic Formula
with friction `mu` and the static axle loads (`jaxsbw.AbstractTire`, docs/tires.md).
"""

import jax.numpy as jnp
from jaxtyping import Array, Float

from .._config import require_x64
from .params import Params
from .tire import tire_model


def front_slip_angle(state, delta_fw, params: Params):
    """Front axle slip angle `alpha_f = delta_fw - beta - lf r / V` (rad), Eq. (17): the
    kinematic one (without relaxation also the one the tire acts on)."""
    beta, r = state[0], state[1]
    return delta_fw - beta - params.lf * r / params.V


def rear_slip_angle(state, params: Params):
    """Rear axle slip angle `alpha_r = -beta + lr r / V` (rad), Eq. (18), kinematic."""
    beta, r = state[0], state[1]
    return -beta + params.lr * r / params.V


def axle_loads(params: Params):
    """Static vertical axle loads `(Fz_f, Fz_r) = (m g lr / L, m g lf / L)` (N), `L = lf + lr`."""
    require_x64()
    p = params
    weight_per_length = p.m * p.g / (p.lf + p.lr)
    return weight_per_length * p.lr, weight_per_length * p.lf


def slip_forces(alpha_f, alpha_r, params: Params):
    """Lateral axle forces `(Fy_f, Fy_r)` (N) and aligning moment `tau_e` (N m) of the tire
    `params.tire` at the slip angles `alpha_f`, `alpha_r` (rad).

    Linear (Eqs. 19-23, 30-31): `(Caf alpha_f, Car alpha_r, Cf (tp + tm) alpha_f)`. Brush or
    magic: the saturating forces of [`jaxsbw.brush_lateral_force`][] or the Magic Formula
    with friction `mu`, each axle's cornering stiffness and static load
    ([`jaxsbw.axle_loads`][]); the aligning moment is the tire's own (pneumatic trail `tp` at
    zero slip, so the brush model's contact half length is `a = 3 tp`) plus the mechanical
    trail times the lateral force, `tau_e = Mz(alpha_f) + tm Fy(alpha_f)`, both with
    stiffness `Cf`. For small slip every tire is the linear one.
    """
    return tire_model(params.tire).axle_forces(alpha_f, alpha_r, params, axle_loads(params))


def tire_slip_angles(state, delta_fw, params: Params):
    """The slip angles `(alpha_f, alpha_r)` (rad) the tires act on: the kinematic ones of
    Eqs. (17)-(18), or with `params.relaxation` the lag states `(alpha_f_eff, alpha_r_eff)`."""
    if params.relaxation:
        return state[2], state[3]
    return front_slip_angle(state, delta_fw, params), rear_slip_angle(state, params)


def axle_forces(state, delta_fw, params: Params):
    """Lateral axle forces `(Fy_f, Fy_r)` (N) of the tire `params.tire` at the bicycle state
    (`(beta, r)`, with relaxation `(beta, r, alpha_f_eff, alpha_r_eff)`) and front-wheel angle
    `delta_fw` (rad), as `slip_forces` in `jaxsbw/_model/bicycle.py`."""
    require_x64()
    Fyf, Fyr, _ = slip_forces(*tire_slip_angles(state, delta_fw, params), params)
    return Fyf, Fyr


def aligning_moment(state, delta_fw, params: Params):
    """Self-aligning moment `tau_e` (N m) about the steering axis: Eq. (31) for the linear
    tire, the tire's own moment plus `tm Fy` for the brush and magic tires
    (`slip_forces` in `jaxsbw/_model/bicycle.py`), at the slip angle the front tire acts on
    (`tire_slip_angles`)."""
    require_x64()
    p = params
    alpha_f, alpha_r = tire_slip_angles(state, delta_fw, p)
    return slip_forces(alpha_f, alpha_r, p)[2]


def bicycle_vector_field(
    state: Float[Array, " n"], delta_fw, params: Params
) -> Float[Array, " n"]:
    """Time derivative of the bicycle state, Eqs. (19)-(23), and of the tires' lag.

    **Arguments:**

    - `state`: `(beta, r)` (rad, rad/s); with `params.relaxation`, `(beta, r, alpha_f_eff,
      alpha_r_eff)` (rad, rad/s, rad, rad).
    - `delta_fw`: front-wheel angle (rad).
    - `params`: a [`jaxsbw.Params`][].

    **Returns:** `(dbeta/dt, dr/dt)` (rad/s, rad/s^2), then with relaxation
    `d(alpha_eff)/dt = (V / relax) (alpha - alpha_eff)` per axle (rad/s).
    """
    require_x64()
    p = params
    r = state[1]
    Fyf, Fyr = axle_forces(state, delta_fw, p)
    dbeta = (Fyf + Fyr) / (p.m * p.V) - r  # Eqs. (19), (21)
    dr = (p.lf * Fyf - p.lr * Fyr) / p.Iz  # Eqs. (20), (23)
    if not p.relaxation:
        return jnp.stack([dbeta, dr])
    lag_f = p.V / p.relax_f * (front_slip_angle(state, delta_fw, p) - state[2])
    lag_r = p.V / p.relax_r * (rear_slip_angle(state, p) - state[3])
    return jnp.stack([dbeta, dr, lag_f, lag_r])


def bicycle_state_space(params: Params):
    """State-space form `(A, B, C, D)` of the bicycle model with output `tau_e`, Eq. (31).

    This is the linear tire whatever `params.tire` says: the brush and magic tires have the
    same slopes at zero slip, so it is also their linearisation about straight running.

    **Returns:** `A` `(n, n)`, `B` `(n, 1)`, `C` `(1, n)`, `D` `(1, 1)`, float64 arrays;
    state `(beta, r)` (rad, rad/s), `n = 2`, or with `params.relaxation` `(beta, r,
    alpha_f_eff, alpha_r_eff)` (rad, rad/s, rad, rad), `n = 4`; input `delta_fw` (rad),
    output `tau_e` (N m) (then `D = 0`: the moment acts on the lagged slip).
    """
    require_x64()
    p = params
    mV = p.m * p.V
    k = p.Cf * (p.tp + p.tm)
    if p.relaxation:
        # The forces act on the lag states; each lag is driven by its kinematic slip angle.
        z = jnp.zeros_like(p.V)
        gf, gr = p.V / p.relax_f, p.V / p.relax_r
        A = jnp.array(
            [
                [z, -1.0 + z, p.Caf / mV, p.Car / mV],  # Eqs. (19), (21)
                [z, z, p.lf * p.Caf / p.Iz, -p.lr * p.Car / p.Iz],  # Eqs. (20), (23)
                [-gf, -gf * p.lf / p.V, -gf, z],  # Eq. (17) through the front lag
                [-gr, gr * p.lr / p.V, z, -gr],  # Eq. (18) through the rear lag
            ]
        )
        B = jnp.array([[z], [z], [gf], [z]])
        C = jnp.array([[z, z, k, z]])
        return A, B, C, jnp.zeros((1, 1))
    A = jnp.array(
        [
            [-(p.Caf + p.Car) / mV, (p.lr * p.Car - p.lf * p.Caf) / (mV * p.V) - 1.0],
            [(p.lr * p.Car - p.lf * p.Caf) / p.Iz, -(p.lf**2 * p.Caf + p.lr**2 * p.Car) / (p.Iz * p.V)],
        ]
    )
    B = jnp.array([[p.Caf / mV], [p.lf * p.Caf / p.Iz]])
    C = jnp.array([[-k, -k * p.lf / p.V]])
    D = jnp.array([[k]])
    return A, B, C, D
