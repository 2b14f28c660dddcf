"""The coupled steer-by-wire loop: driver -> controller -> actuator <-> bicycle; road -> quarter car.

One state vector of 14 entries (MODEL.md's orders, concatenated):

| index | state |
|---|---|
| 0-6 | actuator `(p2, p6, q9, p13, q16, p18, delta_fw)` |
| 7-8 | bicycle `(beta, r)` |
| 9-12 | quarter car `(x1, dx1/dt, x2, dx2/dt)` |
| 13 | controller: integral of the front-wheel angle error (rad s) |

The aligning moment tau_e of the bicycle model (Eq. 31) is the actuator's road torque
(Eq. 13): the only two-way coupling. The quarter car runs beside them and meets the rest only
in the road-feel law, Eq. (48).
"""

import jax.numpy as jnp

from ._actuator import ACTUATOR_STATES, actuator_vector_field
from ._bicycle import aligning_moment, bicycle_vector_field, front_slip_angle
from ._controller import motor_voltage
from ._inputs import handwheel_angle, road_height
from ._params import Params
from ._quarter_car import quarter_car_vector_field

STATE_NAMES = ACTUATOR_STATES + ("beta", "r", "x1", "dx1", "x2", "dx2", "error_integral")
N_STATES = len(STATE_NAMES)
ACT, BIC, QC, CTRL = slice(0, 7), slice(7, 9), slice(9, 13), 13

CM_PER_M = 100.0


def eq48_current(x2_cm, delta_fw, tau_e, params: Params):
    """Road-feel current `I_E = a X2 + b delta_fw + c tau_e` (A), Eq. (48).

    `X2` in cm (as the paper's tables quote it), `delta_fw` in rad, `tau_e` in N m.
    """
    return params.a * x2_cm + params.b * delta_fw + params.c * tau_e


def _controller_inputs(t, y, p: Params):
    delta_sw, delta_sw_rate = handwheel_angle(t, p)
    delta_ref = delta_sw / p.steering_ratio
    delta_ref_rate = delta_sw_rate / p.steering_ratio
    wheel_rate = y[5] / p.Jt
    vw = motor_voltage(delta_ref, delta_ref_rate, y[6], wheel_rate, y[CTRL], p)
    return delta_sw, delta_ref, vw


def closed_loop_vector_field(t, y, params: Params):
    """Time derivative of the 14-entry coupled state, Eqs. (3)-(9), (13), (17)-(23), (31)-(33).

    **Arguments:**

    - `t`: time (s), for the driver and road inputs.
    - `y`: the state `(14,)` in the order of `jaxsbw.STATE_NAMES` (SI units: Wb, N m s, rad,
      N s, rad, N m s, rad; rad, rad/s; m, m/s, m, m/s; rad s).
    - `params`: a [`jaxsbw.Params`][].

    **Returns:** `dy/dt` `(14,)`, each entry in its state's unit per second.
    """
    p = params
    _, delta_ref, vw = _controller_inputs(t, y, p)
    delta_fw = y[6]
    tau_e = aligning_moment(y[BIC], delta_fw, p)
    w, w_rate = road_height(t, p)
    return jnp.concatenate(
        [
            actuator_vector_field(y[ACT], jnp.stack([vw, tau_e]), p),
            bicycle_vector_field(y[BIC], delta_fw, p),
            quarter_car_vector_field(y[QC], jnp.stack([w, w_rate]), p),
            jnp.stack([delta_ref - delta_fw]),
        ]
    )


def loop_signals(t, y, params: Params, road_feel=None) -> dict:
    """Every recorded signal at one time `t` (s) from the coupled state `y`."""
    p = params
    delta_sw, delta_ref, vw = _controller_inputs(t, y, p)
    delta_fw = y[6]
    beta, r = y[BIC]
    tau_e = aligning_moment(y[BIC], delta_fw, p)
    w, _ = road_height(t, p)
    x2 = y[11]
    x2_cm = CM_PER_M * x2
    if road_feel is None:
        current = eq48_current(x2_cm, delta_fw, tau_e, p)
    else:
        current = road_feel(jnp.stack([x2_cm, delta_fw, tau_e]))
    dbeta = bicycle_vector_field(y[BIC], delta_fw, p)[0]
    return dict(
        delta_sw=delta_sw,
        delta_ref=delta_ref,
        delta_fw=delta_fw,
        beta=beta,
        yaw_rate=r,
        alpha_f=front_slip_angle(y[BIC], delta_fw, p),
        lateral_acceleration=p.V * (dbeta + r),
        tau_e=tau_e,
        x1=y[9],
        x2=x2,
        w=w,
        motor_voltage=vw,
        motor_current=y[0] / p.Lwa,
        road_feel_current=current,
        feedback_torque=p.Kwm * current,  # Eq. (49)
    )
