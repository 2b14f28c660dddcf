"""The coupled loop and its simulation: recorded signals obey the paper's equations, the
sampled-data controller is stable and tracks, batches equal single runs, failures are reported."""

import diffrax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxsbw


@pytest.fixture(scope="module")
def dry():
    params = jaxsbw.paper_params("dry")
    # 5 s: the t1 of the step and ramp below and of experiments/controller_tracking.py's smoke run.
    return params, jaxsbw.simulate(params, t1=5.0)


def test_grid_dtype_and_status(dry):
    params, traj = dry
    assert traj.t.shape == (5001,)
    np.testing.assert_allclose(np.diff(traj.t), 1e-3, rtol=1e-12)
    for name in jaxsbw.SIGNAL_UNITS:
        value = getattr(traj, name)
        assert value.shape == (5001,), name
        assert value.dtype == jnp.float64, name
        assert np.all(np.isfinite(value)), name
    assert traj.state.shape == (5001, len(jaxsbw.STATE_NAMES))
    assert bool(traj.ok) and traj.message == "ok"


def test_signals_satisfy_eqs_17_31_48_49(dry):
    p, tr = dry
    alpha_f = tr.delta_fw - tr.beta - p.lf * tr.yaw_rate / p.V  # Eq. (17)
    np.testing.assert_allclose(tr.alpha_f, alpha_f, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(tr.tau_e, p.Cf * (p.tp + p.tm) * alpha_f, rtol=1e-12, atol=1e-12)  # (31)
    current = p.a * 100.0 * tr.x2 + p.b * tr.delta_fw + p.c * tr.tau_e  # Eq. (48), X2 in cm
    np.testing.assert_allclose(tr.road_feel_current, current, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(tr.feedback_torque, p.Kwm * current, rtol=1e-12, atol=1e-12)  # (49)
    np.testing.assert_allclose(tr.motor_current, tr.state[:, 0] / p.Lwa, rtol=1e-12)
    np.testing.assert_allclose(tr.delta_ref, tr.delta_sw / p.steering_ratio, rtol=1e-12)
    np.testing.assert_allclose(tr.delta_sw, p.steer_amp * np.sin(2 * np.pi * p.steer_freq * tr.t), atol=1e-14)
    np.testing.assert_allclose(tr.w, p.w_amp * np.sin(2 * np.pi * p.road_freq * tr.t), atol=1e-14)
    # Every signal is excited: the equations above are not trivially satisfied by zeros.
    for name in ("tau_e", "x2", "delta_fw", "road_feel_current", "motor_voltage"):
        assert np.max(np.abs(getattr(tr, name))) > 0


def test_loop_coupling_tau_e_loads_the_actuator():
    """The aligning moment enters the actuator (Eq. 13): with Cf -> 0 the rack force and the
    steady tie-rod deflection vanish; with the paper's Cf the deflection is Ctr * tau_e."""
    base = jaxsbw.paper_params("dry", steer_input="step", steer_t0=0.1)
    traj = jaxsbw.simulate(base, t1=5.0)  # the t1 of the step below: one compiled program for both
    q16 = traj.state[-1, 4]
    np.testing.assert_allclose(q16, base.Ctr * traj.tau_e[-1], rtol=1e-4)
    unloaded = jaxsbw.simulate(base.replace(Cf=1e-6), t1=5.0)
    assert abs(unloaded.state[-1, 4]) < 1e-4 * abs(q16)  # residual of the settling transient


@pytest.mark.parametrize("ctrl_period", [5e-4, 1e-3, 2e-3])
@pytest.mark.parametrize("Cf", [1e-6, 165000.0, 500000.0])
@pytest.mark.parametrize("V", [3.0, 10.0, 40.0])
def test_sampled_controller_is_stable_with_and_without_road_load(Cf, V, ctrl_period):
    """Below the voltage limit the sampled-data loop is linear: every eigenvalue of its
    transition over one period lies inside the unit circle, for a wheel unloaded (Cf -> 0),
    at the paper's load and at three times it, at three ECU rates."""
    params = jaxsbw.paper_params("dry", Cf=Cf, V=V, ctrl_period=ctrl_period)
    radius = np.max(np.abs(np.linalg.eigvals(np.asarray(jaxsbw.closed_loop_transition(params)))))
    assert radius < 1.0
    # ... and the slowest mode (the quarter car's sprung mass, about -0.28 1/s) is the limit:
    # a radius that close to 1 per period is physics, not a marginal controller.
    assert radius > np.exp(-1.0 * ctrl_period)


def test_front_wheel_tracks_reference_within_two_percent(dry):
    params, traj = dry
    amplitude = params.steer_amp / params.steering_ratio
    rms = np.sqrt(np.mean((traj.delta_ref - traj.delta_fw) ** 2))
    assert rms / amplitude < 0.02
    assert params.steer_freq == 0.5


@pytest.mark.parametrize("kind", ["step", "ramp_hold"])
def test_step_and_ramp_settle_on_the_reference(kind):
    params = jaxsbw.paper_params("dry", steer_input=kind, steer_t0=0.5, steer_ramp_time=1.0)
    traj = jaxsbw.simulate(params, t1=5.0)
    target = params.steer_amp / params.steering_ratio
    assert np.all(traj.delta_sw[traj.t < 0.5] == 0)
    np.testing.assert_allclose(traj.delta_sw[-1], params.steer_amp, rtol=1e-12)
    # The integral action removes the offset the aligning moment would leave.
    np.testing.assert_allclose(traj.delta_fw[-1], target, rtol=1e-4)
    assert np.max(np.abs(traj.motor_voltage)) <= params.v_max + 1e-9


@pytest.mark.slow  # tests/test_traces.py checks simulate_surfaces against three simulate calls by default
def test_simulate_surfaces_equals_three_simulate_calls():
    batch = jaxsbw.simulate_surfaces(t1=1.0, V=15.0)
    assert batch.delta_fw.shape == (3, 1001)
    # The same fixed steps in a batch of three and alone: equal but for the rounding of
    # batched kernels.
    for i, surface in enumerate(jaxsbw.SURFACES):
        single = jaxsbw.simulate(jaxsbw.paper_params(surface, V=15.0), t1=1.0)
        for name in jaxsbw.SIGNAL_UNITS:
            expected = getattr(single, name)
            np.testing.assert_allclose(
                getattr(batch, name)[i], expected, rtol=0, atol=1e-12 * np.max(np.abs(expected)), err_msg=name
            )
    # The surfaces differ where the paper says they do (k2, w_amp, a, b, c).
    assert not np.allclose(batch.x2[0], batch.x2[2])


def test_surface_values_are_tables_1_and_5():
    expected = {
        "dry": (15000.0, 0.009, 5.0, 2.0, 10.0),
        "wet": (8000.0, 0.005, 3.5, 4.0, 7.0),
        "icy": (3000.0, 0.003, 2.5, 5.5, 5.0),
    }
    for surface, values in expected.items():
        p = jaxsbw.paper_params(surface)
        assert tuple(float(getattr(p, n)) for n in ("k2", "w_amp", "a", "b", "c")) == values


def test_overrides_reach_the_model():
    p = jaxsbw.paper_params("wet", V=25.0, lf=1.1, Caf=90000.0, k2=9000.0)
    assert (float(p.V), float(p.lf), float(p.Caf), float(p.k2)) == (25.0, 1.1, 90000.0, 9000.0)
    assert float(p.a) == 3.5  # the rest of the surface stays
    A, _, _, _ = jaxsbw.bicycle_state_space(p)
    np.testing.assert_allclose(A[0, 0], -(90000.0 + 165000.0) / (1300.0 * 25.0))


@pytest.mark.slow  # the adaptive program; tests/test_sweep.py reports the step limit by default
def test_step_limit_of_the_adaptive_integrator_is_reported():
    params = jaxsbw.paper_params("dry")
    with pytest.raises(jaxsbw.SimulationError, match="max_steps"):
        jaxsbw.simulate(params, t1=0.05, integrator=jaxsbw.Adaptive(max_steps=1))
    traj = jaxsbw.simulate(params, t1=0.05, integrator=jaxsbw.Adaptive(max_steps=1), throw=False)
    assert not bool(traj.ok) and "max_steps" in traj.message


@pytest.mark.slow  # 8 s: compiles an implicit diffrax solver
def test_implicit_adaptive_solver_agrees_with_the_engine():
    params = jaxsbw.paper_params("icy")
    a = jaxsbw.simulate(params, t1=0.2)
    b = jaxsbw.simulate(params, t1=0.2, integrator=jaxsbw.Adaptive(solver=diffrax.Kvaerno5(), rtol=1e-9, atol=1e-12))
    np.testing.assert_allclose(a.delta_fw, b.delta_fw, rtol=0, atol=1e-6 * np.max(np.abs(b.delta_fw)))
    np.testing.assert_allclose(a.tau_e, b.tau_e, rtol=0, atol=1e-5 * np.max(np.abs(b.tau_e)))


@pytest.mark.slow  # a batched network program; tests/test_traces.py checks simulate_surfaces by default
def test_simulate_surfaces_with_one_network_per_surface(getkey):
    nets = [jaxsbw.RoadFeelMLP(key=getkey()) for _ in jaxsbw.SURFACES]
    batch = jaxsbw.simulate_surfaces(t1=0.2, road_feel=nets)
    for i, surface in enumerate(jaxsbw.SURFACES):
        single = jaxsbw.simulate(jaxsbw.paper_params(surface), t1=0.2, road_feel=nets[i])
        np.testing.assert_allclose(batch.road_feel_current[i], single.road_feel_current, rtol=1e-9, atol=1e-9)
    # A different network per surface gives a different current on the same signals.
    assert not np.allclose(batch.road_feel_current[0], batch.road_feel_current[1])
    with pytest.raises(ValueError, match="one per surface"):
        jaxsbw.simulate_surfaces(t1=0.2, road_feel=nets[:2])
    with pytest.raises(ValueError, match="share one architecture"):
        jaxsbw.simulate_surfaces(t1=0.2, road_feel=nets[:2] + [jaxsbw.RoadFeelMLP(hidden=4, key=getkey())])
