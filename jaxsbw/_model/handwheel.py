"""The handwheel side of a steer-by-wire car: what the driver's hands feel (docs/model.md section 13).

The paper stops at the road-feel current and its torque `T_fb = Kwm I_E` (Eqs. 48-49). In a
car that torque is a command: a handwheel actuator renders it. With `Params.handwheel =
"actuator"`:

    handwheel + upper column:  J_hw omega_hw' = T_d - T_tb - c_hw omega_hw - T_fc
    torsion bar (the sensor):  T_tb = k_tb (theta_hw - theta_c) + c_tb (omega_hw - omega_c)
    column and motor (gear N): N^2 J_fm omega_c' = T_tb + N Kt i - N^2 c_fm omega_c
    motor winding:             L i' = v - R i - Kt N omega_c

in the column's coordinates (`theta_c` the column angle below the torsion bar, the motor
turning `N theta_c`); `T_fc` the column friction (`jaxsbw/_model/friction.py`). The ECU
samples at `ctrl_period`: it computes the road-feel torque from the samples at `t_k` (Eq. 48
or the network, `T_fb = Kwm I_E`), commands the motor current `i_cmd = -(T_fb + c_ad omega_c) / (N Kt)` (the
motor resists the steer with `T_fb` at the column, and its motion with the active damping
`c_ad(V)`, `active_damping`), and a PI current controller with back-EMF
feed-forward computes the voltage, clips it at `fm_v_max` and holds it (`current_controller`).

The driver (`Params.driver`): `"angle"`, a steering robot: the handwheel angle is prescribed
(the straight line between its samples, so its rate is constant over a period) and the
robot's torque `T_d = J_hw alpha + c_hw omega_hw + T_tb + T_fc` is an output; `"torque"`, a
prescribed driver torque `T_d` (hands-off is `T_d = 0`); `"hands"`, the arms about an intended
angle, `T_d = k_arm (theta_int - theta_hw) - c_arm omega_hw`, their inertia added to `J_hw`.

State (`HANDWHEEL_STATES`), after the bicycle's in the loop:
`hw_angle` (rad), `hw_rate` (rad/s), `column_angle` (rad), `column_rate` (rad/s),
`fm_current` (A), `fm_voltage` (V, held over the period), `fm_integral` (A s, the current
error's integral after this sample's update), `driver_input` and `driver_slope`: the driver's
input over the period as a straight line (`"torque"`: N m and N m/s; `"hands"`: the intended
angle, rad and rad/s; `"angle"`: `driver_input` holds the prescribed acceleration `alpha_k`
(rad/s^2) for the robot's torque, `driver_slope` is zero).
"""

import jax.numpy as jnp

from .params import Params

HANDWHEEL_STATES = ("hw_angle", "hw_rate", "column_angle", "column_rate", "fm_current", "fm_voltage",
                    "fm_integral", "driver_input", "driver_slope")


def handwheel_inertia(params: Params):
    """The inertia the handwheel's rate equation carries (kg m^2): `hw_inertia`, plus the
    arms' `arm_inertia` with `driver="hands"`."""
    p = params
    return p.hw_inertia + p.arm_inertia if p.driver == "hands" else p.hw_inertia


def column_inertia(params: Params):
    """The motor rotor's inertia seen at the column, `N^2 J_fm` (kg m^2)."""
    return params.fm_gear**2 * params.fm_inertia


def torsion_bar_torque(x, params: Params):
    """`T_tb = k_tb (theta_hw - theta_c) + c_tb (omega_hw - omega_c)` (N m): what the torque
    sensor reads; `x` the handwheel states (`HANDWHEEL_STATES`, rows first)."""
    p = params
    return p.tb_stiffness * (x[0] - x[2]) + p.tb_damping * (x[1] - x[3])


def driver_torque(x, params: Params):
    """The driver's torque on the rim `T_d` (N m) with `driver="torque"` or `"hands"`."""
    p = params
    if p.driver == "torque":
        return x[7]
    if p.driver == "hands":
        return p.arm_stiffness * (x[7] - x[0]) - p.arm_damping * x[1]
    raise ValueError(f"driver={p.driver!r} has no driver torque state; the robot's is handwheel_torque")


def handwheel_vector_field(x, friction_torque, params: Params):
    """Time derivative of the handwheel states `(9,)` (each in its unit per second), the
    column's friction torque `friction_torque` (N m) given (`jaxsbw/_model/friction.py`).

    With `driver="angle"` the handwheel's angle runs along its straight line (`hw_rate` held)
    and the friction acts on the robot's torque only (`handwheel_torque`)."""
    p = params
    theta, omega, theta_c, omega_c, i, v, _, drive, slope = x
    zero = jnp.zeros_like(theta)
    T_tb = torsion_bar_torque(x, p)
    N, Kt = p.fm_gear, p.fm_torque_constant
    if p.driver == "angle":
        d_omega = zero
    else:
        d_omega = (driver_torque(x, p) - T_tb - p.hw_damping * omega - friction_torque) / handwheel_inertia(p)
    return jnp.stack([
        omega,
        d_omega,
        omega_c,
        (T_tb + N * Kt * i - N**2 * p.fm_damping * omega_c) / column_inertia(p),
        (v - p.fm_resistance * i - Kt * N * omega_c) / p.fm_inductance,
        zero,  # the held voltage
        zero,  # the integral, advanced at the samples
        zero if p.driver == "angle" else slope,
        zero,
    ])


def handwheel_torque(x, friction_torque, params: Params):
    """The torque at the driver's hands (N m): the robot's with `driver="angle"`
    (`J_hw alpha_k + c_hw omega_hw + T_tb + T_fc`, `alpha_k` in `driver_input`), the
    driver's own otherwise."""
    p = params
    if p.driver == "angle":
        return p.hw_inertia * x[7] + p.hw_damping * x[1] + torsion_bar_torque(x, p) + friction_torque
    return driver_torque(x, p)


def active_damping(params: Params):
    """The active damping `c_ad(V) = fm_active_damping + fm_active_damping_slope V` (N m s/rad):
    the torque per column rate that the feedback motor adds against the column's motion,
    scheduled by speed (docs/choices.md, "The handwheel side's damping")."""
    return params.fm_active_damping + params.fm_active_damping_slope * params.V


def current_command(feedback_torque, params: Params, column_rate=0.0):
    """The feedback motor's commanded current (A) for the road-feel torque `T_fb` (N m, Eq. 49)
    and the active damping `c_ad(V) omega_c` (`active_damping`, the column rate `omega_c` in
    rad/s as the ECU samples it) at the column: `-(T_fb + c_ad omega_c) / (N Kt)`, so that the
    driver holds `T_fb` against it at rest and the motor resists the column's motion."""
    torque = feedback_torque + active_damping(params) * column_rate
    return -torque / (params.fm_gear * params.fm_torque_constant)


def current_controller(command, current, column_rate, integral, params: Params):
    """The ECU's current loop at one sample: `(u, I_next)`, the clipped voltage it holds (V) and
    the error integral after this sample (A s).

    `v = kp e + ki I + Kt N omega_c` with `e = i_cmd - i` (A), the back-EMF fed forward;
    `u = clip(v, +-fm_v_max)`; `I_next = I + Ts e`, held while `v` is beyond the limit and
    the error drives it further out (conditional integration, as the road-wheel controller's
    `"clamp"`)."""
    p = params
    error = command - current
    v = p.fm_kp * error + p.fm_ki * integral + p.fm_torque_constant * p.fm_gear * column_rate
    winding = (jnp.abs(v) > p.fm_v_max) & (p.fm_ki * error * v > 0)
    return jnp.clip(v, -p.fm_v_max, p.fm_v_max), integral + p.ctrl_period * jnp.where(winding, 0.0, error)


def handwheel_energy(x, params: Params):
    """Stored energy of the handwheel side (J): the handwheel's and the column's kinetic
    energy, the torsion bar's and (`driver="hands"`) the arms' springs, the winding's field."""
    p = params
    theta, omega, theta_c, omega_c, i = x[0], x[1], x[2], x[3], x[4]
    H = (0.5 * handwheel_inertia(p) * omega**2 + 0.5 * column_inertia(p) * omega_c**2
         + 0.5 * p.tb_stiffness * (theta - theta_c) ** 2 + 0.5 * p.fm_inductance * i**2)
    if p.driver == "hands":
        H = H + 0.5 * p.arm_stiffness * (x[7] - theta) ** 2
    return H


def handwheel_power_balance(x, friction_torque, params: Params):
    """`dH/dt` of `handwheel_energy` as power in minus dissipation (W): `T_d omega_hw + v i -
    c_hw omega_hw^2 - c_tb (omega_hw - omega_c)^2 - N^2 c_fm omega_c^2 - R i^2 - T_fc omega_hw`
    (`driver="torque"`; with `"hands"` the input is the intended angle's motion,
    `k_arm (theta_int - theta_hw) theta_int'`, and the arms' damping dissipates)."""
    p = params
    theta, omega, omega_c, i, v = x[0], x[1], x[3], x[4], x[5]
    loss = (p.hw_damping * omega**2 + p.tb_damping * (omega - omega_c) ** 2
            + p.fm_gear**2 * p.fm_damping * omega_c**2 + p.fm_resistance * i**2 + friction_torque * omega)
    if p.driver == "hands":
        supplied = p.arm_stiffness * (x[7] - theta) * x[8] - p.arm_damping * omega**2
    else:
        supplied = driver_torque(x, p) * omega
    return supplied + v * i - loss
