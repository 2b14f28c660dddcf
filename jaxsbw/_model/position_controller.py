"""Front-wheel position controller: the piece of a steer-by-wire system the paper omits.

The motor's back-EMF constant is large (Kwm = 2 V s/rad against Rwa = 0.21 ohm), so the
electrical damping Kwm^2/Rwa ~ 19 N m s/rad dwarfs every mechanical one and the motor behaves
as a velocity source: omega_m ~ Vw / Kwm, and the wheel turns at Gr Gmr omega_m. The
controller therefore feeds the reference rate forward through that inverse gain and closes a
PID loop on the measured front-wheel angle, with a symmetric voltage limit.

It runs as an ECU runs it (docs/engine.md): every
`ctrl_period` Ts it samples the handwheel and the wheel, computes one voltage, clips it and
holds it until the next sample; the error integral advances by the rectangle rule, held
(`ctrl_antiwindup`) while the limit clips the voltage.
docs/choices.md gives the design and its measured tracking.
"""

import jax.numpy as jnp

from .params import Params


def unclipped_voltage(delta_ref, delta_ref_rate, delta_fw, wheel_rate, error_integral, params: Params,
                      tie_rod_windup=0.0, motor_current=0.0):
    """The controller's law before the limit, `v_k` (V): feed-forward, PID on the wheel angle,
    and the two inner feedbacks that damp the wheel's mode (see `motor_voltage`, which clips
    it; docs/choices.md): `tie_rod_windup` (rad), the rack's steering angle minus the wheel's
    (the tie-rod deflection, state `q16`), and `motor_current` (A)."""
    p = params
    velocity_gain = p.Kwm / (p.Gr * p.Gmr)  # V per rad/s of wheel rate, back-EMF only
    error = delta_ref - delta_fw
    return (
        p.ctrl_ff * velocity_gain * delta_ref_rate
        + p.ctrl_kp * error
        + p.ctrl_ki * error_integral
        + p.ctrl_kd * (delta_ref_rate - wheel_rate)
        - p.ctrl_kt * tie_rod_windup
        - p.ctrl_kc * motor_current
    )


def motor_voltage(delta_ref, delta_ref_rate, delta_fw, wheel_rate, error_integral, params: Params,
                  tie_rod_windup=0.0, motor_current=0.0):
    """The voltage `u_k` (V) the controller computes at sample `t_k` and holds until `t_{k+1}`.

    $$u_k = \\mathrm{clip}(v_k, -v_{max}, v_{max}),\\quad v_k = f \\tfrac{K_{wm}}{G_r G_{mr}} \\dot\\delta_{ref,k} + k_p e_k + k_i I_k
    + k_d (\\dot\\delta_{ref,k} - \\omega_k) - k_t q_{16,k} - k_c i_k,\\quad e_k = \\delta_{ref,k} - \\delta_{fw,k}.$$

    **Arguments:**

    - `delta_ref`, `delta_ref_rate`: reference front-wheel angle (rad) and its rate (rad/s)
      at the sample.
    - `delta_fw`, `wheel_rate`: measured front-wheel angle (rad) and rate (rad/s).
    - `error_integral`: the error integral `I_k` (rad s) before this sample's update.
    - `params`: a [`jaxsbw.Params`][] (gains `ctrl_*`, limit `v_max`).
    - `tie_rod_windup`: rack angle minus wheel angle `q16` (rad); `motor_current`: `i_k` (A).
    """
    v = unclipped_voltage(delta_ref, delta_ref_rate, delta_fw, wheel_rate, error_integral, params,
                          tie_rod_windup, motor_current)
    return jnp.clip(v, -params.v_max, params.v_max)


def next_error_integral(error_integral, delta_ref, delta_fw, params: Params, unclipped=None):
    """`I_{k+1}` (rad s) from `I_k`, the error `e_k = delta_ref_k - delta_fw_k` (rad) and the
    unclipped voltage `v_k` (V), by `params.ctrl_antiwindup` (docs/choices.md):

    - `"none"`: `I_{k+1} = I_k + Ts e_k`, the forward rectangle rule, whatever the limit;
    - `"clamp"` (conditional integration): the same, except that `I` is held while `v_k` is
      beyond the limit and the error would drive it further out (`ki e_k v_k > 0`);
    - `"back_calculation"`: `I_{k+1} = I_k + Ts (e_k + (u_k - v_k) / (ki T_t))`, `u_k` the
      clipped voltage and `T_t` = `ctrl_tracking_time` (s); with `ki = 0` it is `"none"`.

    Each is affine in the state on either side of the limit, so the engine's exact step holds.
    `unclipped` may be omitted only for `"none"` (or when the limit cannot be reached).
    """
    p = params
    error = delta_ref - delta_fw
    law = p.ctrl_antiwindup
    if law == "none":
        return error_integral + p.ctrl_period * error
    if unclipped is None:
        raise ValueError(f"ctrl_antiwindup={law!r} needs the unclipped voltage")
    v = unclipped
    if law == "clamp":
        winding = (jnp.abs(v) > p.v_max) & (p.ctrl_ki * error * v > 0)
        return error_integral + p.ctrl_period * jnp.where(winding, 0.0, error)
    if law == "back_calculation":
        u = jnp.clip(v, -p.v_max, p.v_max)
        # ki = 0 has no integral to wind up; the guard keeps the division finite there.
        ki = jnp.where(p.ctrl_ki == 0, 1.0, p.ctrl_ki)
        excess = jnp.where(p.ctrl_ki == 0, 0.0, (u - v) / (ki * p.ctrl_tracking_time))
        return error_integral + p.ctrl_period * (error + excess)
    raise ValueError(f"ctrl_antiwindup={law!r} is not allowed")
