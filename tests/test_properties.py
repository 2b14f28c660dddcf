"""Properties over random admissible parameters (hypothesis): energy balance, the bicycle's
stability boundary, linearity of the loop, jit equals no-jit."""

import jax
import jax.numpy as jnp
import numpy as np
from helpers import solve_submodel
from hypothesis import given, settings, strategies as st

import jaxsbw

# Each example costs a solve; compilation is shared because parameters are traced leaves.
FEW = settings(max_examples=8, deadline=None, derandomize=True)


def scale(low=0.5, high=2.0):
    return st.floats(low, high, allow_nan=False, allow_infinity=False)


ACTUATOR_NAMES = ("Gmr", "Mr", "Ctr", "Jwm", "Bwm", "Cwm", "Gr", "Kwm", "Rwa", "Lwa", "Br", "Bt", "Jt")


def power_inputs(t, theta):
    return jnp.stack([theta[0] * jnp.sin(2 * jnp.pi * 1.1 * t) + 2.0, theta[1] * jnp.sin(2 * jnp.pi * 2.7 * t)])


def actuator_with_energy(x, u, p):
    return jnp.concatenate(
        [jaxsbw.actuator_vector_field(x[:7], u, p), jaxsbw.actuator_power_balance(x[:7], u, p)[None]]
    )


# Two examples: each is a scipy solve of about a second (test_models.py checks the balance at
# the paper's values, and that it catches a wrong sign).
@settings(max_examples=2, deadline=None, derandomize=True)
@given(factors=st.tuples(*[scale() for _ in ACTUATOR_NAMES]), volts=st.floats(1.0, 20.0), torque=st.floats(0.0, 80.0))
def test_actuator_energy_balance_for_random_parameters(factors, volts, torque):
    base = jaxsbw.paper_params("dry")
    params = base.replace(**{n: float(getattr(base, n)) * f for n, f in zip(ACTUATOR_NAMES, factors)})
    ts = np.linspace(0.0, 0.5, 51)
    xs = solve_submodel(actuator_with_energy, np.zeros(8), power_inputs, params, ts, (volts, torque))
    H = np.asarray(jax.vmap(lambda x: jaxsbw.actuator_energy(x[:7], params))(jnp.asarray(xs)))
    scale_ = np.abs(xs[:, 7]).max() + H.max()
    np.testing.assert_allclose(H - H[0], xs[:, 7], atol=1e-7 * scale_)


@FEW
@given(lf=st.floats(1.0, 1.8), lr=st.floats(1.0, 1.8), Caf=st.floats(5e4, 2e5), ratio=st.floats(0.3, 0.9))
def test_oversteering_bicycle_loses_stability_at_the_critical_speed(lf, lr, Caf, ratio):
    # Oversteer: lf Caf > lr Car. Critical speed from det(A) = 0:
    # V_crit^2 = Caf Car L^2 / (m (lf Caf - lr Car)).
    Car = ratio * lf * Caf / lr
    base = jaxsbw.paper_params("dry", lf=lf, lr=lr, Caf=Caf, Car=Car)
    L = lf + lr
    v_crit = np.sqrt(Caf * Car * L**2 / (float(base.m) * (lf * Caf - lr * Car)))

    def max_real(V):
        A, _, _, _ = jaxsbw.bicycle_state_space(base.replace(V=V))
        return np.max(np.linalg.eigvals(np.asarray(A)).real)

    assert max_real(0.95 * v_crit) < 0 < max_real(1.05 * v_crit)


LOOP_T1 = 1.0  # the paper's run at its controller's grid: the program of conftest's dry_paper_run


def _loop(params):
    traj = jaxsbw.simulate(params, t1=LOOP_T1)
    return np.stack([traj.delta_fw, traj.tau_e, traj.x2, traj.motor_current])


@settings(max_examples=4, deadline=None, derandomize=True)
@given(k=st.floats(-2.0, 2.0).filter(lambda k: abs(k) > 0.05), V=st.floats(5.0, 30.0))
def test_loop_is_linear_below_the_voltage_limit(k, V):
    """Superposition of the driver and road responses, and scaling with the steering amplitude
    (the voltage limit is raised out of reach, the only nonlinearity)."""
    base = jaxsbw.paper_params("dry", V=V, v_max=1e6, steer_amp=0.2)
    both = _loop(base)
    steer_only = _loop(base.replace(w_amp=0.0))
    road_only = _loop(base.replace(steer_amp=0.0))
    peak = np.max(np.abs(both), axis=1, keepdims=True)
    np.testing.assert_allclose(both, steer_only + road_only, atol=1e-6 * peak.max())
    scaled = _loop(base.replace(w_amp=0.0, steer_amp=0.2 * k))
    np.testing.assert_allclose(scaled, k * steer_only, atol=1e-6 * np.abs(k) * np.max(np.abs(steer_only)))


def test_voltage_limit_breaks_linearity():
    """The check above can fail: with the limit in reach, doubling the input does not double
    the response."""
    base = jaxsbw.paper_params("dry", w_amp=0.0, v_max=60.0)  # no road (the default structure: one program)
    one = _loop(base)
    two = _loop(base.replace(steer_amp=2 * float(base.steer_amp)))
    assert np.max(np.abs(two - 2 * one)) > 1e-3 * np.max(np.abs(two))


def test_jit_equals_no_jit():
    params = jaxsbw.paper_params("icy")
    x = jax.random.normal(jax.random.key(0), (13,))
    road = jnp.asarray([0.003, 0.01])
    eager = jaxsbw.plant_vector_field(x, 42.0, road, params)
    jitted = jax.jit(jaxsbw.plant_vector_field)(x, 42.0, road, params)
    np.testing.assert_allclose(jitted, eager, rtol=1e-13)
    direct = jaxsbw.simulate(params, t1=LOOP_T1).tau_e  # the dry_paper_run program (icy differs in values only)
    inside_jit = jax.jit(lambda p: jaxsbw.simulate(p, t1=LOOP_T1).tau_e)(params)
    np.testing.assert_allclose(inside_jit, direct, rtol=1e-12, atol=1e-12)
