"""The handwheel side in the linear analyses and the warnings (docs/choices.md, "The handwheel
side's damping"): the sampled loop's transition and frequency response against a state space
of the handwheel side built here from its equations (docs/model.md section 13) with scipy and
python-control; the handwheel side's mode and its warning."""

import control
import numpy as np
import pytest
import scipy.linalg

import jaxsbw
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
