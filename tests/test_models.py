"""The three sub-models: state-space forms, independent oracles, closed forms, energy."""

import control
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import rel_err, sine_amplitude, solve_submodel

import jaxsbw

# Values chosen away from the paper's symmetric car (lf = lr, Caf = Car), so that a swapped
# lf/lr or Caf/Car anywhere would show.
ASYMMETRIC = dict(lf=1.1, lr=1.5, Caf=90000.0, Car=120000.0, Cf=80000.0, tp=0.03, tm=0.02)


def bicycle_field(x, u, p):
    return jaxsbw.bicycle_vector_field(x, u[0], p)


def _models(params):
    return [
        (jaxsbw.actuator_vector_field, jaxsbw.actuator_state_space(params), 7, 2),
        (bicycle_field, jaxsbw.bicycle_state_space(params), 2, 1),
        (jaxsbw.quarter_car_vector_field, jaxsbw.quarter_car_state_space(params), 4, 2),
    ]


@pytest.mark.parametrize("surface", jaxsbw.SURFACES)
def test_state_space_is_jacobian_of_vector_field(surface, getkey):
    params = jaxsbw.paper_params(surface, **ASYMMETRIC, V=17.0)
    for field, (A, B, C, D), n, m in _models(params):
        assert A.shape == (n, n) and B.shape == (n, m) and C.shape[1] == n and D.shape[1] == m
        assert A.dtype == jnp.float64
        x = jax.random.normal(getkey(), (n,))
        u = jax.random.normal(getkey(), (m,))
        Jx = jax.jacfwd(field, argnums=0)(x, u, params)
        Ju = jax.jacfwd(field, argnums=1)(x, u, params)
        np.testing.assert_allclose(A, Jx, rtol=1e-13, atol=1e-13 * float(jnp.max(jnp.abs(A))))
        np.testing.assert_allclose(B, Ju, rtol=1e-13, atol=1e-13 * float(jnp.max(jnp.abs(B))))
        # Linear with no offset: f(x, u) = A x + B u exactly.
        np.testing.assert_allclose(field(x, u, params), A @ x + B @ u, rtol=1e-10, atol=1e-9)


# Input signals: sums of two sines per channel, theta = (amp, freq_hz) pairs.
def two_channel_sines(t, theta):
    return jnp.stack(
        [theta[0] * jnp.sin(2 * jnp.pi * theta[1] * t), theta[2] * jnp.sin(2 * jnp.pi * theta[3] * t)]
    )


def steer_sines(t, theta):
    return two_channel_sines(t, theta)[:1] + two_channel_sines(t, theta)[1:]


def road_sine(t, theta):
    omega = 2 * jnp.pi * theta[1]
    return jnp.stack([theta[0] * jnp.sin(omega * t), theta[0] * omega * jnp.cos(omega * t)])


def _forced_response_check(field, ss, inputs_fn, theta, params, t_end, dt=1e-4, stiff=True):
    A, B, C, D = (np.asarray(M) for M in ss)
    ts = np.arange(0.0, t_end + dt / 2, dt)
    U = np.asarray(jax.vmap(lambda t: inputs_fn(t, jnp.asarray(theta)))(jnp.asarray(ts))).T
    sys = control.ss(A, B, C, D)
    oracle = control.forced_response(sys, T=ts, U=U, X0=np.zeros(A.shape[0])).outputs
    xs = solve_submodel(field, np.zeros(A.shape[0]), inputs_fn, params, ts, theta, stiff=stiff)
    ours = xs @ C.T + U.T @ D.T
    return rel_err(ours[:, 0], np.squeeze(oracle))


def test_actuator_matches_python_control():
    params = jaxsbw.paper_params("dry")
    err = _forced_response_check(
        jaxsbw.actuator_vector_field,
        jaxsbw.actuator_state_space(params),
        two_channel_sines,
        (5.0, 0.5, 20.0, 1.3),
        params,
        0.5,  # the transient and 2.5 periods of the slower sine: a wrong matrix shows at once
    )
    assert err < 1e-6


@pytest.mark.parametrize("V", [5.0, 20.0])
def test_bicycle_matches_python_control(V):
    params = jaxsbw.paper_params("dry", **ASYMMETRIC, V=V)
    err = _forced_response_check(
        bicycle_field,
        jaxsbw.bicycle_state_space(params),
        steer_sines,
        (0.02, 0.7, 0.01, 2.1),
        params,
        3.0,
        stiff=False,
    )
    assert err < 1e-6


@pytest.mark.parametrize("surface", jaxsbw.SURFACES)
def test_quarter_car_matches_python_control(surface):
    params = jaxsbw.paper_params(surface)
    err = _forced_response_check(
        jaxsbw.quarter_car_vector_field,
        jaxsbw.quarter_car_state_space(params),
        road_sine,
        (0.01, 1.7),
        params,
        3.0,
        stiff=False,
    )
    assert err < 1e-6


def power_inputs(t, theta):
    # The two inputs, and theta[0] passed on: 1 flips a sign in the field below.
    return jnp.stack([8.0 * jnp.sin(2 * jnp.pi * 0.9 * t) + 3.0, 40.0 * jnp.sin(2 * jnp.pi * 2.3 * t), theta[0]])


def actuator_with_energy(x, u, p):
    """The actuator with its supplied energy as an extra state; with u[2] = 1 the p6/Jwm term is
    flipped (a sign slip), with u[2] = 0 it is the model (adding 0 changes no bit). One field for
    both, so that both tests run one compiled solver."""
    dx = jaxsbw.actuator_vector_field(x[:7], u[:2], p).at[2].add(-2 * u[2] * x[1] / p.Jwm)
    return jnp.concatenate([dx, jaxsbw.actuator_power_balance(x[:7], u[:2], p)[None]])


def _energy_defect(wrong_sign, t_end):
    params = jaxsbw.paper_params("dry")
    ts = np.linspace(0.0, t_end, 201)
    xs = solve_submodel(actuator_with_energy, np.zeros(8), power_inputs, params, ts, (wrong_sign,))
    H = np.asarray(jax.vmap(lambda x: jaxsbw.actuator_energy(x[:7], params))(jnp.asarray(xs)))
    return H, xs[:, 7]


def test_actuator_energy_balance():
    """H(t) - H(0) equals the integral of the power balance (docs/model.md section 1).

    The energy integral rides along as an extra state, so the check is limited only by the
    solver tolerance (rtol 1e-11), not by a quadrature of sampled power.
    """
    H, supplied = _energy_defect(0.0, 0.5)
    assert H.max() > 1e-3  # energy is stored and moved: the check is not vacuous
    scale = np.abs(supplied).max() + H.max()
    np.testing.assert_allclose(H - H[0], supplied, atol=1e-8 * scale)


def test_energy_balance_detects_a_wrong_sign():
    """The same balance fails for a sign slip in one coupling term."""
    H, supplied = _energy_defect(1.0, 0.05)  # it grows unbounded
    assert np.max(np.abs(H - H[0] - supplied)) > 1e-2 * np.max(np.abs(H))


def constant_steer(t, theta):
    return theta[0]


def bicycle_scalar_field(x, u, p):
    return jaxsbw.bicycle_vector_field(x, u, p)


@pytest.mark.parametrize("V", [5.0, 12.0, 25.0, 40.0])
def test_bicycle_steady_state_closed_forms(V):
    p = jaxsbw.paper_params("dry", **ASYMMETRIC, V=V)
    L = p.lf + p.lr
    K = (p.m / L) * (p.lr / p.Caf - p.lf / p.Car)  # understeer gradient (rad s^2/m)
    assert K > 0
    gain = V / (L + K * V**2)
    delta = 0.01

    # Simulated: hold delta_fw constant until the transient has died.
    xs = solve_submodel(bicycle_scalar_field, np.zeros(2), constant_steer, p, np.array([0.0, 30.0]), (delta,))
    r = xs[-1, 1]
    np.testing.assert_allclose(r / delta, gain, rtol=1e-7)
    a_y = V * r  # steady: dbeta/dt = 0
    tau_expected = p.Cf * (p.tp + p.tm) * p.m * a_y * p.lr / (L * p.Caf)
    tau = float(jaxsbw.aligning_moment(jnp.asarray(xs[-1]), delta, p))
    np.testing.assert_allclose(tau, tau_expected, rtol=1e-7)

    # The state-space DC gain says the same.
    A, B, C, D = (np.asarray(M) for M in jaxsbw.bicycle_state_space(p))
    x_ss = -np.linalg.solve(A, B[:, 0] * delta)
    np.testing.assert_allclose(x_ss[1] / delta, gain, rtol=1e-10)
    np.testing.assert_allclose((C @ x_ss + D[:, 0] * delta)[0], tau_expected, rtol=1e-10)


def _x2_over_w(params, omega):
    # Transfer function derived by hand from Eqs. (32)-(33), independent of the state space.
    m1, m2, k1, k2, b1, b2 = (float(getattr(params, n)) for n in ("m1", "m2", "k1", "k2", "b1", "b2"))
    s = 1j * omega
    sprung = m1 * s**2 + b1 * s + k1
    unsprung = m2 * s**2 + (b1 + b2) * s + k1 + k2
    coupling = b1 * s + k1
    return (b2 * s + k2) * sprung / (sprung * unsprung - coupling**2)


@pytest.mark.parametrize("surface", jaxsbw.SURFACES)
def test_quarter_car_amplitude_ratio(surface):
    params = jaxsbw.paper_params(surface)
    for f in [0.4, 1.0, 3.0, 8.0]:
        # 40 s lets the slowest mode (decay ~0.3 1/s) fade to e^-12; fit 4 whole periods, saved
        # at as many times as test_quarter_car_matches_python_control's (one compiled solver).
        ts = np.linspace(40.0, 40.0 + 4.0 / f, 30000)
        xs = solve_submodel(
            jaxsbw.quarter_car_vector_field,
            np.zeros(4),
            road_sine,
            params,
            np.concatenate([[0.0], ts]),
            (0.01, f),
            stiff=False,
        )[1:]
        ratio = sine_amplitude(ts, xs[:, 2], f) / 0.01
        np.testing.assert_allclose(ratio, abs(_x2_over_w(params, 2 * np.pi * f)), rtol=1e-5)
