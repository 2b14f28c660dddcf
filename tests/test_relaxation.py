"""Tire relaxation (docs/model.md section 9): the lag `(sigma / V) alpha_eff' + alpha_eff = alpha`
per axle, against an independent state space written here from the equations, the adaptive
reference, the limit sigma -> 0, central differences and the lag's own time constant."""

import control
import diffrax
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg

import jaxsbw

SIGMA_F, SIGMA_R = 0.4, 0.5  # m: passenger-car relaxation lengths (docs/model.md section 9)
STEP = dict(steer_input="step", steer_t0=0.0, steer_amp=0.05, road_input="flat")  # one compiled loop
STEER_OUTPUTS = ("delta_fw", "yaw_rate", "lateral_acceleration", "tau_e", "feedback_torque")


def _relaxed(surface="dry", **overrides):
    return jaxsbw.paper_params(surface, relax_f=SIGMA_F, relax_r=SIGMA_R, **overrides)


def _independent_steering_loop(p):
    """The sampled steering loop with relaxation, written out here from the paper's Eqs.
    (3)-(9), (13), (17)-(23), (31), the lag and the controller's law (docs/model.md sections
    1, 2, 7, 9), exponentiated with scipy: `(A, B, C)` on the states `(p2, p6, q9, p13, q16,
    p18, delta_fw, beta, r, alpha_f_eff, alpha_r_eff, I)`, inputs `(reference, its rate)` at
    the samples, outputs `STEER_OUTPUTS` (the road at rest, so `X2 = 0` in Eq. 48)."""
    g = {name: float(getattr(p, name)) for name in jaxsbw.Params.describe()}
    Rwa, Lwa, Kwm, Jwm, Bwm, Cwm = (g[n] for n in ("Rwa", "Lwa", "Kwm", "Jwm", "Bwm", "Cwm"))
    Gmr, Mr, Br, Gr, Ctr, Jt, Bt = (g[n] for n in ("Gmr", "Mr", "Br", "Gr", "Ctr", "Jt", "Bt"))
    Caf, Car, m, Iz, lf, lr, V = (g[n] for n in ("Caf", "Car", "m", "Iz", "lf", "lr", "V"))
    k = g["Cf"] * (g["tp"] + g["tm"])  # Eq. (31): tau_e = k alpha_f_eff
    gf, gr = V / g["relax_f"], V / g["relax_r"]
    P2, P6, Q9, P13, Q16, P18, D, BETA, R, AF, AR = range(11)
    Ac = np.zeros((11, 11))
    Ac[P2, [P2, P6]] = -Rwa / Lwa, -Kwm / Jwm  # Eq. (3), + Vw
    Ac[P6, [P2, P6, Q9]] = Kwm / Lwa, -Bwm / Jwm, -1 / Cwm  # Eq. (4)
    Ac[Q9, [P6, P13]] = 1 / Jwm, -1 / (Gmr * Mr)  # Eq. (5)
    Ac[P13, [Q9, P13, Q16]] = 1 / (Gmr * Cwm), -Br / Mr, -Gr / Ctr  # Eq. (6)
    Ac[Q16, [P13, P18]] = Gr / Mr, -1 / Jt  # Eq. (7)
    Ac[P18, [Q16, P18, AF]] = 1 / Ctr, -Bt / Jt, -k  # Eq. (8), the road torque of Eq. (13)
    Ac[D, P18] = 1 / Jt
    Ac[BETA, [R, AF, AR]] = -1.0, Caf / (m * V), Car / (m * V)  # Eqs. (19), (21) on the lagged slip
    Ac[R, [AF, AR]] = lf * Caf / Iz, -lr * Car / Iz  # Eqs. (20), (23)
    Ac[AF, [D, BETA, R, AF]] = gf, -gf, -gf * lf / V, -gf  # the lag of Eq. (17)
    Ac[AR, [BETA, R, AR]] = -gr, gr * lr / V, -gr  # the lag of Eq. (18)
    bu = np.zeros(11)
    bu[P2] = 1.0
    Ts = p.ctrl_period
    aug = np.zeros((12, 12))
    aug[:11, :11], aug[:11, 11] = Ac * Ts, bu * Ts
    E = scipy.linalg.expm(aug)
    Ad, bd = E[:11, :11], E[:11, 11]
    kp, ki, kd, ff = g["ctrl_kp"], g["ctrl_ki"], g["ctrl_kd"], g["ctrl_ff"]
    # u_k = ff Kwm/(Gr Gmr) rate + kp (ref - delta_fw) + ki I + kd (rate - p18/Jt)
    k_state = np.zeros(12)
    k_state[D], k_state[P18], k_state[11] = -kp, -kd / Jt, ki
    A = np.zeros((12, 12))
    A[:11] = np.concatenate([Ad, np.zeros((11, 1))], axis=1) + np.outer(bd, k_state)
    A[11, 11], A[11, D] = 1.0, -Ts  # I_{k+1} = I_k + Ts (ref - delta_fw)
    B = np.zeros((12, 2))
    B[:11, 0], B[:11, 1] = bd * kp, bd * (ff * Kwm / (Gr * Gmr) + kd)
    B[11, 0] = Ts
    C = np.zeros((5, 12))
    C[0, D] = 1.0
    C[1, R] = 1.0
    C[2, [AF, AR]] = Caf / m, Car / m  # V (beta' + r) = (Fy_f + Fy_r) / m
    C[3, AF] = k
    C[4, [D, AF]] = Kwm * g["b"], Kwm * g["c"] * k  # Eqs. (48)-(49)
    return A, B, C


def test_bicycle_state_space_gains_the_lags_after_beta_r():
    p = _relaxed(V=15.0)
    A, B, C, D = (np.asarray(x) for x in jaxsbw.bicycle_state_space(p))
    V, m, Iz, lf, lr, Caf, Car = 15.0, 1300.0, 1808.0, 1.22, 1.22, 165000.0, 165000.0
    gf, gr, k = V / SIGMA_F, V / SIGMA_R, 165000.0 * 0.07
    np.testing.assert_allclose(A, [[0, -1, Caf / (m * V), Car / (m * V)],
                                   [0, 0, lf * Caf / Iz, -lr * Car / Iz],
                                   [-gf, -gf * lf / V, -gf, 0],
                                   [-gr, gr * lr / V, 0, -gr]], rtol=1e-14)
    np.testing.assert_allclose(B[:, 0], [0, 0, gf, 0], rtol=1e-14)
    np.testing.assert_allclose(C[0], [0, 0, k, 0], rtol=1e-14)
    assert D[0, 0] == 0
    assert jaxsbw.state_names(True)[7:11] == ("beta", "r", "alpha_f_eff", "alpha_r_eff")
    # Its steady state is the paper's: the lag has unit gain.
    plain = [np.asarray(x) for x in jaxsbw.bicycle_state_space(jaxsbw.paper_params("dry", V=15.0))]
    gain = -C @ np.linalg.solve(A, B) + D
    np.testing.assert_allclose(gain, -plain[2] @ np.linalg.solve(plain[0], plain[1]) + plain[3], rtol=1e-12)


@pytest.mark.parametrize("V", [4.0, 40.0])
def test_loop_and_frequency_response_match_the_independent_state_space(V):
    p = _relaxed(V=V)
    A, B, C = _independent_steering_loop(p)
    # The library's one-period transition, on the same states (quarter car apart).
    names = jaxsbw.state_names(True)
    order = [names.index(n) for n in names if n not in ("x1", "dx1", "x2", "dx2")]
    T = np.asarray(jaxsbw.closed_loop_transition(p))
    assert T.shape == (16, 16)
    np.testing.assert_allclose(T[np.ix_(order, order)], A, rtol=1e-9, atol=1e-11 * np.max(np.abs(A)))
    freqs = np.geomspace(0.1, 400.0, 40)
    omega = 2 * np.pi * freqs
    H = control.frequency_response(control.ss(A, B, C, np.zeros((5, 2)), dt=p.ctrl_period), omega).complex
    expected = (H[:, 0] + 1j * omega * H[:, 1]) / float(p.steering_ratio)
    got = jaxsbw.frequency_response(p, freqs, outputs=STEER_OUTPUTS)
    for i, name in enumerate(STEER_OUTPUTS):
        np.testing.assert_allclose(got[name], expected[i], rtol=1e-9, atol=1e-12 * np.max(np.abs(expected[i])),
                                   err_msg=name)


# 60-70 s each on two shared cores (diffrax's Dopri8 per period compiles): slow.
@pytest.mark.slow
@pytest.mark.parametrize("tire", ["linear", "brush"])
def test_exponential_step_matches_the_adaptive_reference(tire):
    """The exact step (linear tire) and ETDRK4 (brush tire, on ice, where it saturates)
    against Dopri8 at rtol 1e-10 over each period, at 3 m/s (the slowest lag) and 40 m/s."""
    surface, amp = ("icy", 0.3) if tire == "brush" else ("dry", 0.1)
    p = _relaxed(surface, tire=tire, steer_amp=amp, steer_freq=2.0)
    Vs = jnp.array([3.0, 40.0])

    def run(V, **how):
        return jaxsbw.simulate(p.replace(V=V), t1=0.15, **how)

    exact = jax.vmap(run)(Vs)
    reference = jax.vmap(lambda V: run(V, integrator=jaxsbw.Adaptive(solver=diffrax.Dopri8(), rtol=1e-10,
                                                                      atol=1e-12)))(Vs)
    assert np.all(exact.ok) and np.all(reference.ok) and exact.state.shape == (2, 151, 16)
    if tire == "brush":  # beyond the brush tire's full sliding on ice, tan(alpha) ~ 0.012 rad
        assert np.max(np.abs(exact.state[1, :, jaxsbw.state_names(True).index("alpha_f_eff")])) > 0.012
    for name in jaxsbw.SIGNAL_UNITS:
        a, b = np.asarray(getattr(exact, name)), np.asarray(getattr(reference, name))
        for i in range(2):
            if np.max(np.abs(b[i])) > 0:
                error = np.max(np.abs(a[i] - b[i])) / np.max(np.abs(b[i]))
                assert error < 1e-6, (name, float(Vs[i]), error)


def test_zero_length_is_the_paper_s_model_and_short_lengths_converge_to_it():
    paper = jaxsbw.paper_params("dry", V=10.0, **STEP)
    zero = paper.replace(relax_f=0.0, relax_r=0.0)
    assert not zero.relaxation and zero == paper
    base = jaxsbw.simulate(paper, t1=0.3)
    np.testing.assert_array_equal(jaxsbw.simulate(zero, t1=0.3).tau_e, base.tau_e)
    # With the lag states present, a relaxation length -> 0 tends to the paper's model, at
    # first order in sigma / V.
    errors = []
    for sigma in (1e-3, 5e-4):
        traj = jaxsbw.simulate(paper.replace(relax_f=sigma, relax_r=sigma), t1=0.3)
        for name in ("tau_e", "yaw_rate", "delta_fw"):
            peak = np.max(np.abs(getattr(base, name)))
            errors.append(np.max(np.abs(np.asarray(getattr(traj, name)) - getattr(base, name))) / peak)
    assert max(errors[:3]) < 1e-2, errors
    np.testing.assert_allclose(errors[3:], np.asarray(errors[:3]) / 2, rtol=0.05)


@pytest.mark.slow  # 30-80 s on two shared cores: the reverse pass of the relaxed loop compiles
def test_gradient_in_the_relaxation_lengths_matches_central_differences():
    base = _relaxed(V=10.0, steer_amp=0.1)
    names = ("relax_f", "relax_r")

    def loss(theta):
        traj = jaxsbw.simulate(base.replace(**dict(zip(names, theta))), t1=0.2)
        return jnp.mean(traj.tau_e**2) + 1e4 * jnp.mean(traj.yaw_rate**2)

    x = jnp.asarray([SIGMA_F, SIGMA_R])
    grad = jax.grad(loss)(x)
    h = 1e-4
    for i, name in enumerate(names):
        fd = (loss(x.at[i].add(h)) - loss(x.at[i].add(-h))) / (2 * h)
        np.testing.assert_allclose(grad[i], fd, rtol=1e-5, err_msg=name)
        assert abs(float(fd)) > 0


@pytest.mark.parametrize("V", [3.0, 5.0, 40.0])
def test_aligning_moment_lags_the_kinematic_slip_by_sigma_over_V(V):
    """tau_e = k alpha_f_eff and (sigma/V) alpha_f_eff' + alpha_f_eff = alpha_f: the recorded
    aligning moment and the recorded (kinematic) slip angle give the time constant back."""
    p = _relaxed(V=V, **STEP)
    traj = jaxsbw.simulate(p, t1=0.3)
    assert traj.ok
    k = float(p.Cf * (p.tp + p.tm))
    t, tau_e, drive = np.asarray(traj.t), np.asarray(traj.tau_e), k * np.asarray(traj.alpha_f)
    # tau (tau_e(t_{k+1}) - tau_e(t_k)) = integral of (k alpha_f - tau_e): trapezoids.
    rise = np.diff(tau_e)
    area = 0.5 * np.diff(t) * ((drive - tau_e)[1:] + (drive - tau_e)[:-1])
    tau = np.dot(area, rise) / np.dot(rise, rise)
    assert tau == pytest.approx(SIGMA_F / V, rel=2e-3), tau
    # Without relaxation the moment is the kinematic slip's at once.
    plain = jaxsbw.simulate(p.replace(relaxation=False, relax_f=0.0, relax_r=0.0), t1=0.3)
    np.testing.assert_allclose(plain.tau_e, k * np.asarray(plain.alpha_f), rtol=1e-12, atol=1e-12)
    # With relaxation the lag is visible: the moment differs from the kinematic slip's.
    assert np.max(np.abs(drive - tau_e)) > 0.05 * np.max(np.abs(tau_e))


def test_bad_relaxation_settings_are_refused_by_name():
    p = jaxsbw.paper_params("dry", relax_f=0.3, relax_r=0.3)
    assert p.relaxation
    with pytest.raises(ValueError, match="relax_r=0.0 is not allowed with relaxation=True"):
        p.replace(relax_r=0.0)
    with pytest.raises(ValueError, match="relax_f=0.3 is not allowed with relaxation=False"):
        jaxsbw.paper_params("dry", relax_f=0.3, relaxation=False)
    with pytest.raises(ValueError, match="relax_f=-0.1"):
        jaxsbw.paper_params("dry", relax_f=-0.1)


def test_relaxation_experiment_at_one_speed():
    # experiments/relaxation.py (docs/choices.md's relaxation table) at one speed, its sine over
    # the paper's 1 s (the plain one is conftest's dry_paper_run program; the lag's step is this
    # file's): with the 0.4/0.5 m lengths the default gains' loop grows at 20 m/s, without them
    # it is damped; the fitted lag is sigma_f / V's order.
    from helpers import load_experiment

    plain, relaxed = load_experiment("relaxation").main(speeds=(20.0,), t1=1.0)
    assert plain["relax"] == (0.0, 0.0) and plain["spectral_radius"] < 1.0 < relaxed["spectral_radius"]
    assert 0.3 < relaxed["lag_s"] / relaxed["sigma_over_V_s"] < 3.0
    assert plain["message"] and 0.0 <= plain["saturated_fraction"] <= 1.0 and plain["peak_error_pct"] > 0
