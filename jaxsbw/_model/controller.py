"""Front-wheel position controller: the piece of a steer-by-wire system the paper omits.

The motor's back-EMF constant is large (Kwm = 2 V s/rad against Rwa = 0.21 ohm), so the
electrical damping Kwm^2/Rwa ~ 19 N m s/rad dwarfs every mechanical one and the motor behaves
as a velocity source: omega_m ~ Vw / Kwm, and the wheel turns at Gr Gmr omega_m. The
controller therefore feeds the reference rate forward through that inverse gain and closes a
PID loop on the measured front-wheel angle, with a symmetric voltage limit.

It runs as an ECU runs it (docs/engine.md): every
`ctrl_period` Ts it samples the handwheel and the wheel, computes one voltage, clips it and
holds it until the next sample; the error integral advances by the rectangle rule.
docs/choices.md gives the design and its measured tracking.
"""

import jax.numpy as jnp

from .params import Params


def motor_voltage(delta_ref, delta_ref_rate, delta_fw, wheel_rate, error_integral, params: Params):
    """The voltage `u_k` (V) the controller computes at sample `t_k` and holds until `t_{k+1}`.

    $$u_k = \\mathrm{clip}\\Big(f \\tfrac{K_{wm}}{G_r G_{mr}} \\dot\\delta_{ref,k} + k_p e_k + k_i I_k
    + k_d (\\dot\\delta_{ref,k} - \\omega_k),\\ -v_{max},\\ v_{max}\\Big),\\quad e_k = \\delta_{ref,k} - \\delta_{fw,k}.$$

    **Arguments:**

    - `delta_ref`, `delta_ref_rate`: reference front-wheel angle (rad) and its rate (rad/s)
      at the sample.
    - `delta_fw`, `wheel_rate`: measured front-wheel angle (rad) and rate (rad/s).
    - `error_integral`: the error integral `I_k` (rad s) before this sample's update.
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


def next_error_integral(error_integral, delta_ref, delta_fw, params: Params):
    """`I_{k+1} = I_k + Ts (delta_ref_k - delta_fw_k)` (rad s): the forward rectangle rule."""
    return error_integral + params.ctrl_period * (delta_ref - delta_fw)
