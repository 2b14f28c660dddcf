"""The continuous plant with the voltage held, as matrices (linear tire): `dz/dt = M z` for the
steering plant (actuator, bicycle, tire lags) and for the quarter car with its road; and the
nonlinear tires' excess over the linear tire, the forcing of the exponential integrator.
"""

import jax
import jax.numpy as jnp

from .._model.actuator import actuator_state_space
from .._model.bicycle import bicycle_state_space, slip_forces
from .._model.friction import coulomb_torque, kingpin_scale, smooth_abs
from .._model.handwheel import HANDWHEEL_STATES, handwheel_inertia, handwheel_vector_field
from .._model.params import Params
from .._model.quarter_car import quarter_car_state_space
from .state import engine_rows


def steering_matrix(p: Params):
    """`L` `(10, 10)` with `dy/dt = L y` for `y = (actuator (7), beta, r, held voltage)`:
    Eqs. (3)-(9), (13), (17)-(23) and (31) with the linear tire; the voltage row is zero.
    With relaxation `(12, 12)`: `y = (actuator, beta, r, alpha_f_eff, alpha_r_eff, voltage)`."""
    A_act, B_act, _, _ = actuator_state_space(p)
    A_bic, B_bic, C_bic, D_bic = bicycle_state_space(p)
    n_act, n_bic = A_act.shape[0], A_bic.shape[0]
    rows = engine_rows(p)
    n_steer = rows.bicycle.stop
    # The aligning moment (Eq. 31) over (actuator, bicycle) is the road torque of Eq. (13).
    tau = jnp.concatenate([jnp.zeros(n_act - 1), D_bic[0], C_bic[0]])
    actuator = jnp.concatenate([A_act, jnp.zeros((n_act, n_bic))], axis=1) + jnp.outer(B_act[:, 1], tau)
    bicycle = jnp.concatenate([jnp.zeros((n_bic, n_act - 1)), B_bic, A_bic], axis=1)
    # Assembled from blocks rather than by indexed updates: a third less compile time.
    blocks = jnp.concatenate([jnp.concatenate([actuator, B_act[:, :1]], axis=1),
                              jnp.concatenate([bicycle, jnp.zeros((n_bic, 1))], axis=1)])
    L = jnp.concatenate([blocks, jnp.zeros((1, n_steer + 1))])
    if rows.steering.stop == n_steer:  # the paper's plant
        return L
    return _with_handwheel_and_friction(L, rows, p)


def _with_handwheel_and_friction(L, rows, p: Params):
    """`L` grown by the handwheel side's rows (its own block: within a period it meets the
    road wheel only through held values) and the linear part of friction's: Dahl's bristles
    `ds/dt = omega / phi` and their torques `T s` (docs/model.md section 14); the Coulomb
    law is all forcing (`forcing_maps`)."""
    n_ab, n = rows.bicycle.stop, rows.steering.stop
    M = jnp.zeros((n + 1, n + 1), L.dtype)
    M = M.at[:n_ab, :n_ab].set(L[:n_ab, :n_ab]).at[:n_ab, n].set(L[:n_ab, n_ab])
    if rows.handwheel:
        # The handwheel side is linear without friction: its matrix is its field's Jacobian.
        hand = jax.jacfwd(lambda x: handwheel_vector_field(x, 0.0, p))(jnp.zeros(len(HANDWHEEL_STATES)))
        M = M.at[rows.hand, rows.hand].set(hand)
    if p.friction_law == "dahl":
        s_r, p18 = rows["rack_bristle"], rows["p18"]
        M = M.at[s_r, p18].set(1 / (p.Jt * p.friction_presliding * kingpin_scale(p))).at[p18, s_r].set(-p.rack_friction)
        if rows.handwheel:
            s_c, w = rows["column_bristle"], rows["hw_rate"]
            M = M.at[s_c, w].set(1 / p.friction_presliding)
            if p.driver != "angle":
                M = M.at[w, s_c].set(-p.column_friction / handwheel_inertia(p))
    return M


def quarter_car_matrix(p: Params, road_trace: bool = False):
    """`(6, 6)` with `dq/dt = Q q` for `q = (x1, dx1/dt, x2, dx2/dt, w_amp sin, w_amp cos)`,
    Eqs. (32)-(43) driven by the sinusoidal road `w = w_amp sin(w_r t)` (zero rows if flat).

    With `road_trace`, the road is a sampled trace held first-order between samples: the last
    two rows are `(w, s)` with `dw/dt = s` and `ds/dt = 0`, so over one period the exponential
    integrates the quarter car exactly under the straight line from `w_k` with slope `s_k`."""
    A_qc, B_qc, _, _ = quarter_car_state_space(p)
    if road_trace:
        z = jnp.zeros_like(p.m2)
        one = jnp.ones_like(p.m2)
        car = jnp.concatenate([A_qc, B_qc], axis=1)
        road = jnp.stack([jnp.stack([z, z, z, z, z, one]), jnp.stack([z, z, z, z, z, z])])
        return jnp.concatenate([car, road])
    wr = 2 * jnp.pi * p.road_freq if p.road_input == "sine" else jnp.zeros_like(p.road_freq)
    z = jnp.zeros_like(wr)
    car = jnp.concatenate([A_qc, B_qc[:, :1], B_qc[:, 1:] * wr], axis=1)
    road = jnp.stack([jnp.stack([z, z, z, z, z, wr]), jnp.stack([z, z, z, z, -wr, z])])
    return jnp.concatenate([car, road])


def forcing_maps(p: Params):
    """`W` `(n, 3)`: how the tire's excess `(d tau_e, d Fy_f, d Fy_r)` over the linear tire
    enters `dy/dt`; `P` `(2, n)`: the slip angles the tires act on from `y`, the kinematic
    `(alpha_f, alpha_r)` of Eqs. (17)-(18), or with relaxation the lag states (whose own rows
    are linear in the kinematic slip, so the forcing does not reach them); `n = 10` (12)."""
    rows = engine_rows(p)
    if p.friction_law != "none":
        return _friction_forcing_maps(p, rows)
    return _tire_forcing_maps(p, rows)


def _tire_forcing_maps(p: Params, rows):
    one = jnp.ones_like(p.m)
    mV = p.m * p.V
    n = rows.steering.stop + 1
    p18, beta, r = rows["p18"], rows["beta"], rows["r"]
    W = jnp.zeros((n, 3))
    W = W.at[p18, 0].set(-one)  # Eq. (8): the aligning moment opposes the wheel
    W = W.at[beta, 1].set(1 / mV).at[beta, 2].set(1 / mV)  # Eqs. (19), (21)
    W = W.at[r, 1].set(p.lf / p.Iz).at[r, 2].set(-p.lr / p.Iz)  # Eqs. (20), (23)
    P = jnp.zeros((2, n))
    if p.relaxation:
        return W, P.at[0, rows["alpha_f_eff"]].set(one).at[1, rows["alpha_r_eff"]].set(one)
    P = P.at[0, rows["delta_fw"]].set(one).at[0, beta].set(-one).at[0, r].set(-p.lf / p.V)
    P = P.at[1, beta].set(-one).at[1, r].set(p.lr / p.V)
    return W, P


def _friction_forcing_maps(p: Params, rows):
    """`forcing_maps` with friction: `W` `(n, 5)`, `P` `(6, n)`. The forcing is the tire's
    excess (3), then the rack's and the column's friction terms (`nonlinear_forcing`); the
    projections the slip angles (2), the wheel's and the handwheel's rates, the two bristles."""
    W3, P2 = _tire_forcing_maps(p, rows)
    one = jnp.ones_like(p.m)
    n = rows.steering.stop + 1
    W = jnp.zeros((n, 5)).at[:, :3].set(W3)
    P = jnp.zeros((6, n)).at[:2].set(P2)
    p18 = rows["p18"]
    P = P.at[2, p18].set(1 / p.Jt)
    dahl = p.friction_law == "dahl"
    W = W.at[rows["rack_bristle"], 3].set(one) if dahl else W.at[p18, 3].set(-one)  # Eq. (8)'s sign
    if dahl:
        P = P.at[4, rows["rack_bristle"]].set(one)
    if rows.handwheel:
        w = rows["hw_rate"]
        P = P.at[3, w].set(one)
        if dahl:
            W = W.at[rows["column_bristle"], 4].set(one)
            P = P.at[5, rows["column_bristle"]].set(one)
        elif p.driver != "angle":  # a prescribed angle: the friction is in the robot's torque only
            W = W.at[w, 4].set(-one / handwheel_inertia(p))
    return W, P


def nonlinear_forcing(sigma, p: Params):
    """The exponential integrator's forcing from the projections `sigma = P y`
    (`forcing_maps`): the tire's excess; with friction also the rack's and the column's
    terms, the Coulomb torques `T tanh(omega / omega_s)` (N m) or Dahl's `-|omega| s / phi`
    (`|omega|` rounded, `smooth_abs`)
    (1/s)."""
    tire = tire_excess(sigma[0], sigma[1], p)
    if p.friction_law == "none":
        return tire
    scale = kingpin_scale(p)
    if p.friction_law == "coulomb":
        rack = coulomb_torque(sigma[2], p.rack_friction, p.friction_speed * scale)
        column = coulomb_torque(sigma[3], p.column_friction, p.friction_speed)
    else:
        rack = -smooth_abs(sigma[2], p.friction_speed * scale) * sigma[4] / (p.friction_presliding * scale)
        column = -smooth_abs(sigma[3], p.friction_speed) * sigma[5] / p.friction_presliding
    return jnp.concatenate([tire, jnp.stack([rack, column])])


def tire_excess(alpha_f, alpha_r, p: Params):
    """`(d tau_e, d Fy_f, d Fy_r)`: the tire's aligning moment (N m) and axle forces (N) minus
    the linear tire's, the nonlinear forcing of the exponential integrator."""
    Fyf, Fyr, tau = slip_forces(alpha_f, alpha_r, p)
    return jnp.stack([tau - p.Cf * (p.tp + p.tm) * alpha_f, Fyf - p.Caf * alpha_f, Fyr - p.Car * alpha_r])
