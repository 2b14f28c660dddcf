"""Front-wheel position controller: the piece of a steer-by-wire system the paper omits.

The motor's back-EMF constant is large (Kwm = 2 V s/rad against Rwa = 0.21 ohm), so the
electrical damping Kwm^2/Rwa ~ 19 N m s/rad dwarfs every mechanical one and the motor behaves
as a velocity source: omega_m ~ Vw / Kwm, and the wheel turns at Gr Gmr omega_m. The
controller therefore feeds the reference rate forward through that inverse gain and closes a
proportional (optionally PI-D) loop on the measured front-wheel angle, with a symmetric
voltage limit. docs/choices.md gives the design and its measured tracking.
"""

import jax.numpy as jnp

from ._params import Params


def motor_voltage(delta_ref, delta_ref_rate, delta_fw, wheel_rate, error_integral, params: Params):
    """Motor voltage `Vw` (V) commanded by the position controller.

    **Arguments:**

    - `delta_ref`, `delta_ref_rate`: reference front-wheel angle (rad) and its rate (rad/s).
    - `delta_fw`, `wheel_rate`: measured front-wheel angle (rad) and rate (rad/s).
    - `error_integral`: time integral of `delta_ref - delta_fw` (rad s).
    - `params`: a [`jaxsbw.Params`][] (gains `ctrl_*`, limit `v_max`).
    """
    p = params
    velocity_gain = p.Kwm / (p.Gr * p.Gmr)  # V per rad/s of wheel rate, back-EMF only
    error = delta_ref - delta_fw
    v = (
        p.ctrl_ff * velocity_gain * delta_ref_rate
        + p.ctrl_kp * error
        + p.ctrl_ki * error_integral
        + p.ctrl_kd * (delta_ref_rate - wheel_rate)
    )
    return jnp.clip(v, -p.v_max, p.v_max)
