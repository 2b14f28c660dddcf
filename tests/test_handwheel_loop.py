"""The handwheel side in the linear analyses and the warnings (docs/choices.md, "The handwheel
side's damping"): the sampled loop's transition and frequency response against a state space
of the handwheel side built here from its equations (docs/model.md section 13) with scipy and
python-control, for each driver (the driver's torque; the robot and the arms, coupled with the
road-wheel loop of tests/test_frequency.py through the feel torque); the handwheel side's mode
and its warning; `jaxsbw response` with the handwheel side."""

import control
import numpy as np
import pytest
import scipy.linalg

import jaxsbw
from jaxsbw._simulation.frequency import RESPONSE_OUTPUTS
from jaxsbw._simulation.simulate import _handwheel_warnings, handwheel_modes

# The handwheel side alone: Eq. (48)'s factors at zero, so the feedback motor sees no road
# wheel (the road wheel still follows the handwheel), hands off but for the driver's torque.
ALONE = dict(preset="tuned", handwheel="actuator", driver="torque", a=0.0, b=0.0, c=0.0, road_input="flat",
             V=30.0, fm_active_damping=0.7, fm_active_damping_slope=0.03)


def handwheel_recursion(p):
    """`(A, B1, B2, C, D)` of the sampled handwheel side with the feel command at zero, written
    out here: `x_{k+1} = A x_k + B1 T_k + B2 T_{k+1}`, `y_k = C x_k + D T_k`, for
    `x = (theta_hw, omega_hw, theta_c, omega_c, i, u, I)` (the held voltage and the current
    loop's integral after the sample's update), the driver's torque `T_k` at the samples held
    first-order between them, `y = (theta_hw, T_tb, T_d)`."""
    f = {k: float(getattr(p, k)) for k in ("hw_inertia", "hw_damping", "tb_stiffness", "tb_damping", "fm_gear",
                                           "fm_inertia", "fm_damping", "fm_torque_constant", "fm_resistance",
                                           "fm_inductance", "fm_kp", "fm_ki", "fm_active_damping",
                                           "fm_active_damping_slope", "V")}
    Ts = p.ctrl_period
    J, c, k, ctb, N, Jm, cm, Kt, R, L = (f[n] for n in ("hw_inertia", "hw_damping", "tb_stiffness", "tb_damping",
                                                         "fm_gear", "fm_inertia", "fm_damping",
                                                         "fm_torque_constant", "fm_resistance", "fm_inductance"))
    c_ad = f["fm_active_damping"] + f["fm_active_damping_slope"] * f["V"]
    # Continuous states (theta, omega, theta_c, omega_c, i) and, held over the period, the
    # voltage u, the driver's torque T and its slope S (T' = S).
    M = np.zeros((8, 8))
    M[0, 1] = 1.0
    M[1, :] = np.array([-k, -c - ctb, k, ctb, 0, 0, 1.0, 0]) / J
    M[2, 3] = 1.0
    M[3, :] = np.array([k, ctb, -k, -ctb - N**2 * cm, N * Kt, 0, 0, 0]) / (N**2 * Jm)
    M[4, :] = np.array([0, 0, 0, -Kt * N, -R, 1.0, 0, 0]) / L
    M[6, 7] = 1.0
    E = scipy.linalg.expm(M * Ts)[:5]  # the continuous states one period on
    # x_{k+1}'s continuous part from (x_c, u, T_k, S_k), S_k = (T_{k+1} - T_k) / Ts.
    A = np.zeros((7, 7))
    B1, B2 = np.zeros(7), np.zeros(7)
    A[:5, :5], A[:5, 5] = E[:, :5], E[:, 5]
    B1[:5] = E[:, 6] - E[:, 7] / Ts
    B2[:5] = E[:, 7] / Ts
    # The ECU at sample k+1: e = i_cmd - i, i_cmd = -c_ad omega_c / (N Kt) (no road feel),
    # u = kp e + ki I + Kt N omega_c, I_{k+1} = I_k + Ts e.
    e = np.zeros(7)
    e_b1, e_b2 = 0.0, 0.0
    row_omega_c, row_i = A[3], A[4]
    e = -c_ad / (N * Kt) * row_omega_c - row_i
    e_b1 = -c_ad / (N * Kt) * B1[3] - B1[4]
    e_b2 = -c_ad / (N * Kt) * B2[3] - B2[4]
    integral = np.eye(7)[6]
    A[5] = f["fm_kp"] * e + f["fm_ki"] * integral + Kt * N * row_omega_c
    B1[5] = f["fm_kp"] * e_b1 + Kt * N * B1[3]
    B2[5] = f["fm_kp"] * e_b2 + Kt * N * B2[3]
    A[6] = integral + Ts * e
    B1[6], B2[6] = Ts * e_b1, Ts * e_b2
    C = np.zeros((3, 7))
    C[0, 0] = 1.0
    C[1, :4] = [k, ctb, -k, -ctb]
    D = np.array([0.0, 0.0, 1.0])
    return A, B1, B2, C, D


@pytest.fixture(scope="module")
def alone():
    return jaxsbw.paper_params("dry", **ALONE)


@pytest.mark.slow  # a second compilation of the loop's matrices; the frequency response below checks the same recursion
def test_transition_holds_the_handwheel_side_s_own_eigenvalues(alone):
    """With the feel command at zero the whole loop's transition is block-triangular: its
    eigenvalues are the road-wheel loop's and those of the handwheel side written out here
    (the column free, the current loop, the active damping, the free handwheel's integrator)."""
    A, *_ = handwheel_recursion(alone)
    T = np.asarray(jaxsbw.closed_loop_transition(alone))
    assert T.shape == (len(jaxsbw.state_names(False, "actuator")),) * 2
    z_all = np.linalg.eigvals(T)
    for z in np.linalg.eigvals(A):
        assert np.min(np.abs(z_all - z)) <= 1e-9 * max(abs(z), 1e-3), z
    assert np.any(np.abs(np.linalg.eigvals(A) - 1.0) < 1e-12)  # hands off, no feel: the rim is free


def test_frequency_response_from_the_driver_s_torque_matches_python_control(alone):
    """The handwheel angle and the torsion bar's torque per N m of the driver's torque,
    against python-control's response of the recursion written out here (the torque's
    straight line over each period: the input `T_k` and `T_{k+1} = z T_k`)."""
    A, B1, B2, C, D = handwheel_recursion(alone)
    freqs = np.array([0.3, 2.0, 15.0, 120.0])
    omega = 2 * np.pi * freqs
    z = np.exp(1j * omega * alone.ctrl_period)
    sys = control.ss(A, np.stack([B1, B2], axis=1), C, np.stack([D, np.zeros(3)], axis=1), dt=alone.ctrl_period)
    H = control.frequency_response(sys, omega).complex  # (3 outputs, 2 inputs, freqs)
    expected = H[:, 0] + z * H[:, 1]
    got = jaxsbw.frequency_response(alone, freqs, input="steering_torque",
                                    outputs=("delta_sw", "torsion_bar_torque", "handwheel_torque"))
    for k, name in enumerate(("delta_sw", "torsion_bar_torque", "handwheel_torque")):
        np.testing.assert_allclose(np.asarray(got[name]), expected[k], rtol=1e-9, err_msg=name)
    with pytest.raises(ValueError, match="input='delta_sw' is not allowed.*steering_torque"):
        jaxsbw.frequency_response(alone, freqs, input="delta_sw")


def _ecu_rows(p, omega_c, current, integral, feel):
    """The ECU's current loop at a sample as rows over a recursion's state and inputs:
    `(u, I_next)` from the rows of the column rate `omega_c`, the current `current`, the
    integral before the update `integral` and the road-feel torque `feel` (Eq. 49) at that
    sample: `e = -(T_fb + c_ad omega_c) / (N Kt) - i`, `u = kp e + ki I + Kt N omega_c`,
    `I_next = I + Ts e` (the voltage limit removed)."""
    N, Kt = float(p.fm_gear), float(p.fm_torque_constant)
    c_ad = float(p.fm_active_damping) + float(p.fm_active_damping_slope) * float(p.V)
    e = -(feel + c_ad * omega_c) / (N * Kt) - current
    return float(p.fm_kp) * e + float(p.fm_ki) * integral + Kt * N * omega_c, integral + float(p.ctrl_period) * e


def robot_recursion(p):
    """`(A, B, C, D, n_in)` of the sampled handwheel side with `driver="angle"`, written out
    here: the robot's angle is the straight line from `theta_k` to `theta_{k+1}` (rate `S_k`
    held over the period), the column, the motor and the ECU follow it and the road-feel
    torque `T_fb`. `x = (theta_c, omega_c, i, u, I)`, the inputs
    `(theta_{k-1}, theta_k, theta_{k+1}, T_fb,k, T_fb,k+1)`, `y = (theta_hw, T_tb, T_robot)`
    with the robot's torque `J_hw alpha_k + c_hw S_k + T_tb`, `alpha_k` the kink of its line at
    `t_k`, `(theta_{k+1} - 2 theta_k + theta_{k-1}) / Ts^2`."""
    f = {k: float(getattr(p, k)) for k in ("hw_inertia", "hw_damping", "tb_stiffness", "tb_damping", "fm_gear",
                                           "fm_inertia", "fm_damping", "fm_torque_constant", "fm_resistance",
                                           "fm_inductance")}
    Ts = float(p.ctrl_period)
    J, c, k, ctb, N, Jm, cm, Kt, R, L = f.values()
    # Over the period: (theta, S, theta_c, omega_c, i, u), the angle's rate and the voltage held.
    M = np.zeros((6, 6))
    M[0, 1] = 1.0
    M[2, 3] = 1.0
    M[3, :] = np.array([k, ctb, -k, -ctb - N**2 * cm, N * Kt, 0]) / (N**2 * Jm)
    M[4, :] = np.array([0, 0, 0, -Kt * N, -R, 1.0]) / L
    E = scipy.linalg.expm(M * Ts)[2:5]  # (theta_c, omega_c, i) one period on
    # As rows over (x | inputs): theta_k, S_k = (theta_{k+1} - theta_k) / Ts.
    n, n_in = 5, 5
    row = lambda i: np.eye(n + n_in)[i]  # noqa: E731
    theta_prev, theta, theta_next, feel, feel_next = (row(n + j) for j in range(n_in))
    slope = (theta_next - theta) / Ts
    nxt = [E[j, 0] * theta + E[j, 1] * slope + E[j, 2:5] @ np.stack([row(0), row(1), row(2)]) + E[j, 5] * row(3)
           for j in range(3)]
    u, integral = _ecu_rows(p, nxt[1], nxt[2], row(4), feel_next)
    AB = np.stack(nxt + [u, integral])
    bar = k * (theta - row(0)) + ctb * (slope - row(1))
    robot = J * (theta_next - 2 * theta + theta_prev) / Ts**2 + c * slope + bar
    CD = np.stack([theta, bar, robot])
    return AB[:, :n], AB[:, n:], CD[:, :n], CD[:, n:], n_in


def hands_recursion(p):
    """`(A, B, C, D, n_in)` of the sampled handwheel side with `driver="hands"`, written out
    here: the arms pull the handwheel towards the intended angle `q`, its straight line from
    `q_k` to `q_{k+1}`, `T_d = k_arm (q - theta) - c_arm omega`, their inertia added to the
    handwheel's; the motor follows the road-feel torque `T_fb`. `x = (theta, omega, theta_c,
    omega_c, i, u, I)`, the inputs `(q_k, q_{k+1}, T_fb,k+1)`, `y = (theta_hw, T_tb, T_d)`."""
    f = {k: float(getattr(p, k)) for k in ("hw_inertia", "hw_damping", "tb_stiffness", "tb_damping", "fm_gear",
                                           "fm_inertia", "fm_damping", "fm_torque_constant", "fm_resistance",
                                           "fm_inductance", "arm_stiffness", "arm_damping", "arm_inertia")}
    Ts = float(p.ctrl_period)
    J, c, k, ctb, N, Jm, cm, Kt, R, L, ka, ca, Ja = f.values()
    # Over the period: (theta, omega, theta_c, omega_c, i, u, q, Q), the voltage and Q held.
    M = np.zeros((8, 8))
    M[0, 1] = 1.0
    M[1, :] = np.array([-k - ka, -c - ctb - ca, k, ctb, 0, 0, ka, 0]) / (J + Ja)
    M[2, 3] = 1.0
    M[3, :] = np.array([k, ctb, -k, -ctb - N**2 * cm, N * Kt, 0, 0, 0]) / (N**2 * Jm)
    M[4, :] = np.array([0, 0, 0, -Kt * N, -R, 1.0, 0, 0]) / L
    M[6, 7] = 1.0
    E = scipy.linalg.expm(M * Ts)[:5]
    n, n_in = 7, 3
    row = lambda i: np.eye(n + n_in)[i]  # noqa: E731
    q, q_next, feel_next = row(n), row(n + 1), row(n + 2)
    nxt = [E[j, :6] @ np.stack([row(i) for i in range(6)]) + E[j, 6] * q + E[j, 7] * (q_next - q) / Ts
           for j in range(5)]
    u, integral = _ecu_rows(p, nxt[3], nxt[4], row(6), feel_next)
    AB = np.stack(nxt + [u, integral])
    bar = k * (row(0) - row(2)) + ctb * (row(1) - row(3))
    CD = np.stack([row(0), bar, ka * (q - row(0)) - ca * row(1)])
    return AB[:, :n], AB[:, n:], CD[:, :n], CD[:, n:], n_in


def _closed_with_the_road_wheel(p, driver):
    """`(A, B, C)` of the whole sampled loop with the tuned feel on, from `(q_k, q_{k+1})`
    (the arms' intended angle) or, for the robot, `(theta_{k-1}, theta_k, theta_{k+1}, rate_k)`
    (its angle's samples and the exact rate the road-wheel controller reads), to
    `(theta_hw, T_tb, T_hands, yaw_rate, feedback_torque)`: the road-wheel loop of
    tests/test_frequency.py (`_steering_loop`: the plant's Jacobians, scipy's expm, the
    controller written out) driven by the handwheel's angle and rate at the samples over the
    steering ratio, its feel torque driving the handwheel side's recursion above."""
    from test_frequency import _steering_loop

    Ar, Br, Cr = _steering_loop(p.replace(handwheel="none", driver="angle"))  # the road wheel alone: (ref, rate) -> outputs
    feel, yaw = Cr[RESPONSE_OUTPUTS.index("feedback_torque")], Cr[RESPONSE_OUTPUTS.index("yaw_rate")]
    ratio = float(p.steering_ratio)
    if driver == "hands":
        Ah, Bh, Ch, Dh, _ = hands_recursion(p)
        # x = (road wheel | handwheel side); the reference is the handwheel's angle and rate at t_k,
        # the feel torque at t_{k+1} the road wheel's one period on.
        nr, nh = Ar.shape[0], Ah.shape[0]
        ref = Br @ np.eye(nh)[:2] / ratio  # (nr, nh): the road wheel's input from (theta, omega)
        A = np.block([[Ar, ref], [np.outer(Bh[:, 2], feel @ Ar), Ah + np.outer(Bh[:, 2], feel @ ref)]])
        B = np.concatenate([np.zeros((nr, 2)), Bh[:, :2]])
        C = np.block([[np.zeros((3, nr)), Ch], [np.stack([yaw, feel]), np.zeros((2, nh))]])
        return A, B, C, np.concatenate([Dh[:, :2], np.zeros((2, 2))])
    Ah, Bh, Ch, Dh, _ = robot_recursion(p)
    # The robot's angle drives the road wheel (its sample and exact rate), which does not see
    # the handwheel side; the feel torque at t_k and t_{k+1} drives the side.
    nr, nh = Ar.shape[0], Ah.shape[0]
    Bin = np.zeros((nr, 4))
    Bin[:, 1], Bin[:, 3] = Br[:, 0] / ratio, Br[:, 1] / ratio
    A = np.block([[Ar, np.zeros((nr, nh))], [np.outer(Bh[:, 4], feel @ Ar) + np.outer(Bh[:, 3], feel), Ah]])
    B = np.concatenate([Bin, np.concatenate([Bh[:, :3], np.zeros((nh, 1))], axis=1) + np.outer(Bh[:, 4], feel @ Bin)])
    C = np.block([[np.outer(Dh[:, 3], feel), Ch], [np.stack([yaw, feel]), np.zeros((2, nh))]])
    D = np.concatenate([np.concatenate([Dh[:, :3], np.zeros((3, 1))], axis=1), np.zeros((2, 4))])
    return A, B, C, D


@pytest.mark.parametrize("driver", ["angle", "hands"])
def test_frequency_response_of_the_robot_and_the_arms_matches_python_control(driver):
    """The handwheel angle, the torsion bar's torque, the torque at the hands (the robot's, or
    the arms'), the yaw rate and the feel torque per radian of the driver's angle (the robot's,
    or the arms' intended angle) with the tuned road feel on, against python-control's response
    of the whole loop written out here: the road-wheel loop and the handwheel side, coupled
    through the reference and the feel torque (`_closed_with_the_road_wheel`). At 0.3 Hz the
    robot holds the feel torque plus the dampers' drag."""
    p = jaxsbw.paper_params("dry", preset="tuned", handwheel="actuator", driver=driver, V=30.0,
                            fm_active_damping=0.7, fm_active_damping_slope=0.03)
    freqs = np.array([0.3, 2.0, 15.0, 120.0])
    names = ("delta_sw", "torsion_bar_torque", "handwheel_torque", "yaw_rate", "feedback_torque")
    got = jaxsbw.frequency_response(p, freqs, input="delta_sw", outputs=names)
    omega = 2 * np.pi * freqs
    z = np.exp(1j * omega * float(p.ctrl_period))
    H = control.frequency_response(control.ss(*_closed_with_the_road_wheel(p, driver), dt=float(p.ctrl_period)),
                                   omega).complex
    # Each input's phasor relative to the driver's angle at t_k.
    phasors = [np.ones_like(z), z] if driver == "hands" else [1 / z, np.ones_like(z), z, 1j * omega]
    expected = sum(H[:, j] * phasor for j, phasor in enumerate(phasors))
    for k, name in enumerate(names):
        np.testing.assert_allclose(np.asarray(got[name]), expected[k], rtol=1e-9, err_msg=name)
    feel = np.asarray(got["feedback_torque"])
    assert abs(feel[0]) > 1.0  # N m/rad at 0.3 Hz: the feel is on, and the coupling is tested
    if driver == "angle":
        np.testing.assert_array_equal(np.asarray(got["delta_sw"]), 1.0)  # the robot's own angle
        # Slowly the column follows the handwheel and the current loop the command: the robot
        # holds the feel torque plus the dampers' drag j omega (c_hw + N^2 c_fm + c_ad), within
        # the current loop's lag (about 0.03 rad of the feel's phase at 0.3 Hz).
        drag = float(p.hw_damping) + float(p.fm_gear) ** 2 * float(p.fm_damping) + 0.7 + 0.03 * 30.0
        slow = feel[0] + 2j * np.pi * freqs[0] * drag
        assert abs(got["handwheel_torque"][0] - slow) < 0.05 * abs(feel[0])


def test_the_handwheel_mode_and_its_warning():
    """Hands off at 40 m/s without the active damping the handwheel's coupling with the car has
    a lightly damped mode (1.36 Hz, damping ratio 0.057, experiments/handwheel_modes.py): its
    warning names it; with the default damping the mode is damped beyond 0.3 and no line
    appears. (One compilation: both scenarios in one batch of the modes' transition.)"""
    base = dict(preset="sbw", V=40.0, driver="torque", road_input="flat")
    batch = jaxsbw.stack_params([jaxsbw.paper_params("dry", **base, fm_active_damping=0.0,
                                                     fm_active_damping_slope=0.0), jaxsbw.paper_params("dry", **base)])
    before, after = handwheel_modes(batch, single=False)
    radius, freq, zeta, growth, linear = before
    assert radius < 1.0 and freq == pytest.approx(1.36, abs=0.01) and zeta == pytest.approx(0.057, abs=0.001)
    (line,) = _handwheel_warnings(before, "torque")
    assert "1.36 Hz" in line and "0.057" in line and "lightly damped" in line and "driver='torque'" in line
    assert after[2] > 0.3 and _handwheel_warnings(after, "torque") == []
    # A growing mode is called unstable; the loop's own line, when it names the mode, is not repeated.
    assert "is unstable" in _handwheel_warnings(np.array([1.01, 2.0, -0.01, 1.01, 1.0]), "hands")[0]
    assert _handwheel_warnings(before, "torque", reported=before) == []


@pytest.mark.slow  # compiles the sbw preset's simulation; test_the_handwheel_mode_and_its_warning covers the lines
def test_trajectory_warnings_carry_the_handwheel_line():
    base = dict(preset="sbw", V=40.0, driver="torque", steer_torque_amp=0.0, road_input="flat")
    before = jaxsbw.simulate(jaxsbw.paper_params("dry", **base, fm_active_damping=0.0, fm_active_damping_slope=0.0),
                             t1=0.01)
    assert len([w for w in before.warnings if "handwheel side" in w and "1.36 Hz" in w]) == 1
    assert np.all(np.isnan(np.asarray(jaxsbw.simulate(jaxsbw.paper_params("dry"), t1=0.01).limits.handwheel_mode)))


# --- Gradients of one controller sample through the new parts ----------------------------

HAND_VOLTAGE = 5  # fm_voltage among the handwheel side's rows (HANDWHEEL_STATES)

def _one_sample(base, names, k=3.0):
    """`(x, z0) -> (held rows, road-wheel voltage, next error integral, friction forcing)` of one
    controller sample of the engine at state `z0`: the driver's straight line and the ECU's
    current loop with the active damping (`hold_handwheel`), the road-wheel controller with
    its anti-windup (`sampled_controller`, `next_error_integral`) and the friction's forcing
    of the exponential step (`nonlinear_forcing`), the parameters `names` set to `x`."""
    import jax.numpy as jnp

    from jaxsbw._engine.integrator import Exponential
    from jaxsbw._engine.plant import forcing_maps, nonlinear_forcing
    from jaxsbw._engine.sampling import Traces, hold_handwheel, sampled_controller
    from jaxsbw._engine.state import engine_rows
    from jaxsbw._model.position_controller import next_error_integral

    rows = engine_rows(base)

    def f(x, z0):
        p = base.replace(**dict(zip(names, x)))
        z = hold_handwheel(z0, jnp.asarray(k), p, Traces())
        u, ref, _, _, v = sampled_controller(z, k, p, Exponential(), unclipped=True)
        integral = next_error_integral(z[rows["error_integral"]], ref, z[rows["delta_fw"]], p, v)
        _, P = forcing_maps(p)
        forcing = nonlinear_forcing(P @ jnp.concatenate([z[rows.steering], u[None]]), p)
        return jnp.concatenate([z[rows.hand], jnp.stack([u, v, integral]), forcing])

    return f, rows


def _state(base, rows, hw_angle):
    """A state away from every switch: the column and the rack turning (friction's smooth
    slope), the current loop inside its limit, the road-wheel error set by `hw_angle`."""
    z = np.zeros(rows.size)
    values = dict(hw_angle=hw_angle, hw_rate=0.4, column_angle=hw_angle - 0.01, column_rate=0.5, fm_current=1.0,
                  fm_integral=0.01, p18=0.3 * float(base.Jt), delta_fw=0.002, error_integral=1e-4, beta=0.01, r=0.05)
    for name, value in values.items():
        z[rows[name]] = value
    return z


@pytest.mark.parametrize("law, states", [("back_calculation", ((0.4, True),)),
                                         ("clamp", ((0.4, True), (0.045, False)))])
def test_gradients_of_one_sample_match_central_differences(law, states):
    """`jax.jacfwd` of one sample in a parameter of each new part (the active damping's slope
    and the current loop's gain, the column's and the rack's friction, the back-calculation's
    tracking time, the integral gain that the clamp switches off) against central
    differences. The anti-windup laws are piecewise: each state lies well inside one piece
    (the unclipped voltage beyond 1.5 times the limit, or below half of it), where the
    derivative is that piece's, and the clamp's integral does not move with the gain beyond
    the limit."""
    import jax
    import jax.numpy as jnp

    base = jaxsbw.paper_params("dry", preset="tuned", handwheel="actuator", driver="torque", column_friction=0.5,
                               rack_friction=20.0, ctrl_antiwindup=law, steer_torque_amp=2.0, steer_input="ramp_hold",
                               steer_t0=0.0)
    names = ("fm_active_damping_slope", "fm_kp", "column_friction", "rack_friction", "ctrl_tracking_time", "ctrl_ki")
    f, rows = _one_sample(base, names)
    f = jax.jit(f)  # one program for every state and evaluation below
    jacobian = jax.jit(jax.jacfwd(f))
    x0 = jnp.array([float(getattr(base, n)) for n in names])
    hand = rows.hand.stop - rows.hand.start
    for hw_angle, beyond in states:
        z0 = jnp.asarray(_state(base, rows, hw_angle))
        out = np.asarray(f(x0, z0))
        u, v, integral = out[hand : hand + 3]
        assert (abs(v) > 1.5 * float(base.v_max)) if beyond else (abs(v) < 0.5 * float(base.v_max)), v
        assert abs(out[HAND_VOLTAGE]) < 0.8 * float(base.fm_v_max)  # the current loop inside its limit
        jac = np.asarray(jacobian(x0, z0))
        for i, name in enumerate(names):
            h = 1e-6 * float(x0[i])
            e = jnp.zeros(len(names)).at[i].set(h)
            fd = (np.asarray(f(x0 + e, z0)) - np.asarray(f(x0 - e, z0))) / (2 * h)
            np.testing.assert_allclose(jac[:, i], fd, rtol=1e-6, atol=1e-9 * np.max(np.abs(fd)) + 1e-14,
                                       err_msg=f"{name} ({hw_angle})")
        # Each part answers to its own parameter: the current loop's voltage to the damping and
        # the gain, the forcing to the frictions, the integral to the anti-windup's.
        col = {n: jac[:, i] for i, n in enumerate(names)}
        assert col["fm_active_damping_slope"][HAND_VOLTAGE] != 0 and col["fm_kp"][HAND_VOLTAGE] != 0
        assert col["column_friction"][-1] != 0 and col["rack_friction"][-2] != 0
        tracking, gain = col["ctrl_tracking_time"][hand + 2], col["ctrl_ki"][hand + 2]
        if law == "back_calculation":
            assert tracking != 0 and gain != 0
        elif beyond:  # the clamp beyond the limit: the integral is held, whatever the gain
            assert tracking == 0 and gain == 0 and integral == pytest.approx(1e-4, rel=1e-15)
        else:  # below it the clamp is the rectangle rule: no tracking time, the gain acts through v only
            assert tracking == 0 and integral != pytest.approx(1e-4, rel=1e-6)


@pytest.mark.slow  # about 60 s on two loaded cores (the loop's forward-mode rule compiles); the one-sample test covers the parts by default
def test_gradients_through_a_short_simulation_match_central_differences():
    """`jax.jacfwd` of a loss of a 0.2-s simulation (the handwheel side, friction, the
    back-calculation anti-windup with the road-wheel voltage at its limit in most samples)
    in one parameter of each, against central differences. The loss is piecewise smooth in
    the parameters (a sample's voltage crossing the limit switches the law); no sample of
    this run sits at a switch, so the derivative is the piece's."""
    import jax
    import jax.numpy as jnp

    base = jaxsbw.paper_params("dry", preset="sbw", driver="torque", steer_torque_amp=3.0, steer_freq=2.0,
                               road_input="flat", ctrl_antiwindup="back_calculation", v_max=40.0)
    names = ("fm_active_damping_slope", "column_friction", "ctrl_tracking_time")
    traj = jaxsbw.simulate(base, t1=0.2, dt=0.01)
    assert np.mean(np.abs(np.asarray(traj.motor_voltage)) >= 40.0 - 1e-9) > 0.5

    @jax.jit
    def loss(x):
        p = base.replace(**dict(zip(names, x)))
        t = jaxsbw.simulate(p, t1=0.2, dt=0.01)
        return jnp.mean(t.handwheel_torque * t.delta_sw) + jnp.mean(t.torsion_bar_torque**2) + 10 * jnp.mean(t.delta_fw)

    x0 = jnp.array([float(getattr(base, n)) for n in names])
    grad = np.asarray(jax.jacfwd(loss)(x0))
    for i, name in enumerate(names):
        h = 1e-5 * float(x0[i])
        e = jnp.zeros(len(names)).at[i].set(h)
        fd = (float(loss(x0 + e)) - float(loss(x0 - e))) / (2 * h)
        assert grad[i] == pytest.approx(fd, rel=1e-5, abs=1e-10), name
        assert fd != 0, name


def test_handwheel_modes_experiment_at_one_speed():
    # experiments/handwheel_modes.py (docs/choices.md, "The handwheel side's damping") hands off
    # at 40 m/s and a 1-s step: without the active damping the coupled mode is the 1.36 Hz one
    # of test_the_handwheel_mode_and_its_warning, with it damped beyond 0.3; the step with the
    # damping peaks below the undamped one.
    from helpers import load_experiment

    out = load_experiment("handwheel_modes").main(speeds=(40.0,), step_t1=1.0, drivers=("torque",))
    (_, f_without, zeta_without, _, _), = out["torque", "without"]
    (_, _, zeta_with, _, _), = out["torque", "defaults"]
    assert f_without == pytest.approx(1.36, abs=0.01) and zeta_without == pytest.approx(0.057, abs=0.001)
    assert zeta_with > 0.3
    steps = out["step"]
    assert set(steps) == {"without active damping", "without, no voltage limit", "defaults"}
    assert 0 < steps["defaults"][0] < steps["without active damping"][0]


# --- `jaxsbw response` with the handwheel side ---------------------------------------------

def test_cli_response_writes_the_handwheel_pairs(tmp_path, capsys):
    """`jaxsbw response --set handwheel=actuator --set driver=torque`: the driver's torque is
    the input (the handwheel angle is an output), the torques at the hands and the bar are
    written and plotted, each column the API's gain (the shapes of the test above: one
    compiled program)."""
    from jaxsbw._cli import main

    out = tmp_path / "response"
    side = ["--set", "handwheel=actuator", "--set", "driver=torque", "--set", "V=30"]
    argv = ["response", "--surface", "dry", "--preset", "tuned", "--fmin", "0.3", "--fmax", "120", "--points", "4"]
    assert main(argv + side + ["--out", str(out)]) == 0
    assert sorted(p.name for p in out.glob("[!.]*")) == ["bode_dry.png", "response_dry.csv"]
    lines = (out / "response_dry.csv").read_text().splitlines()
    assert "handwheel=actuator; driver=torque" in lines[0]
    header = [line for line in lines if not line.startswith("#")][0].split(",")
    data = np.loadtxt(out / "response_dry.csv", delimiter=",", skiprows=3)
    p = jaxsbw.paper_params("dry", preset="tuned", handwheel="actuator", driver="torque", V=30.0)
    freqs = np.geomspace(0.3, 120.0, 4)
    pairs = {("steering_torque", "delta_sw"): "rad/N m", ("steering_torque", "torsion_bar_torque"): "N m/N m",
             ("steering_torque", "yaw_rate"): "(rad/s)/N m", ("w", "torsion_bar_torque"): "N m/m",
             ("w", "delta_sw"): "rad/m"}
    for (i, o), unit in pairs.items():
        expected = jaxsbw.frequency_response(p, freqs, input=i, outputs=o)[o]
        column = f"{i}_to_{o}"
        got = data[:, header.index(f"{column}_re [{unit}]")] + 1j * data[:, header.index(f"{column}_im [{unit}]")]
        np.testing.assert_allclose(got, expected, rtol=1e-8, err_msg=column)
    # The driver's own torque is the input: no trivial pair, and no handwheel-angle input.
    assert not any(h.startswith(("steering_torque_to_handwheel_torque", "delta_sw_to_")) for h in header)
    capsys.readouterr()


@pytest.mark.parametrize("extra, pattern", [
    (["--pair", "steering_torque:delta_fw"], "the input steering_torque needs the handwheel side driven by a torque"),
    (["--pair", "delta_sw:handwheel_torque"], "the output handwheel_torque needs the handwheel side"),
    (["--pair", "delta_sw:torsion_bar_torque", "--set", "handwheel=actuator", "--set", "driver=torque"],
     "with driver=torque the driver's input is steering_torque"),
    (["--pair", "delta_sw"], "--pair 'delta_sw' is not allowed; give INPUT:OUTPUT"),
    (["--pair", "delta_sw:torque"], "an output from ('delta_fw'"),
])
def test_cli_response_refuses_handwheel_pairs_it_cannot_compute(extra, pattern, tmp_path, capsys):
    from jaxsbw._cli import main

    out = tmp_path / "never"
    assert main(["response", "--surface", "dry"] + extra + ["--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and pattern in err and "Traceback" not in err, err
    assert not out.exists()
