"""The continuous plant with the voltage held, as matrices (linear tire): `dz/dt = M z` for the
steering plant (actuator, bicycle, tire lags) and for the quarter car with its road; and the
nonlinear tires' excess over the linear tire, the forcing of the exponential integrator.
"""

import jax.numpy as jnp

from .._model.actuator import actuator_state_space
from .._model.bicycle import bicycle_state_space, slip_forces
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
    n_steer = engine_rows(p).steering.stop
    # The aligning moment (Eq. 31) over (actuator, bicycle) is the road torque of Eq. (13).
    tau = jnp.concatenate([jnp.zeros(n_act - 1), D_bic[0], C_bic[0]])
    actuator = jnp.concatenate([A_act, jnp.zeros((n_act, n_bic))], axis=1) + jnp.outer(B_act[:, 1], tau)
    bicycle = jnp.concatenate([jnp.zeros((n_bic, n_act - 1)), B_bic, A_bic], axis=1)
    # Assembled from blocks rather than by indexed updates: a third less compile time.
    rows = jnp.concatenate([jnp.concatenate([actuator, B_act[:, :1]], axis=1),
                            jnp.concatenate([bicycle, jnp.zeros((n_bic, 1))], axis=1)])
    return jnp.concatenate([rows, jnp.zeros((1, n_steer + 1))])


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


def tire_excess(alpha_f, alpha_r, p: Params):
    """`(d tau_e, d Fy_f, d Fy_r)`: the tire's aligning moment (N m) and axle forces (N) minus
    the linear tire's, the nonlinear forcing of the exponential integrator."""
    Fyf, Fyr, tau = slip_forces(alpha_f, alpha_r, p)
    return jnp.stack([tau - p.Cf * (p.tp + p.tm) * alpha_f, Fyf - p.Caf * alpha_f, Fyr - p.Car * alpha_r])
