"""The discrete-time road-feel controller (docs/tires.md) against the continuous law."""

import jax
import numpy as np
import pytest

import jaxsbw


@pytest.fixture(scope="module")
def simulated():
    params = jaxsbw.paper_params("wet", preset="tuned")
    mlp = jaxsbw.RoadFeelMLP(key=jax.random.key(0), in_std=[1.0, 0.05, 30.0], out_std=2.0)
    traj = jaxsbw.simulate(params, t1=2.0, road_feel=mlp)
    meas = np.stack([100 * np.asarray(traj.x2), np.asarray(traj.delta_fw), np.asarray(traj.tau_e)], axis=1)
    return params, mlp, traj, meas


def test_unfiltered_controller_equals_the_continuous_law_on_sampled_data(simulated):
    params, mlp, traj, meas = simulated
    ctrl = jaxsbw.RoadFeelController(mlp, cutoff_hz=None)
    currents, _ = ctrl.run(meas)
    np.testing.assert_allclose(currents, traj.road_feel_current, rtol=1e-12, atol=1e-12)
    # Sample by sample through the jit-compiled step, as a real-time loop calls it.
    state = ctrl.init(meas[0])
    for k in range(50):
        state, current = ctrl.step(state, meas[k])
        np.testing.assert_allclose(current, traj.road_feel_current[k], rtol=1e-12, atol=1e-12)
    # Eq. (48) when no network is given.
    eq48 = jaxsbw.RoadFeelController(params=params, cutoff_hz=None)
    expected = jaxsbw.eq48_current(meas[:, 0], meas[:, 1], meas[:, 2], params)
    np.testing.assert_allclose(eq48.run(meas)[0], expected, rtol=1e-12, atol=1e-12)
    compiled = eq48.compiled_step()
    np.testing.assert_allclose(compiled(eq48.init(), meas[7])[1], expected[7], rtol=1e-12)


def test_filter_is_the_exact_first_order_step_response():
    fc, dt = 100.0, 1e-3
    ctrl = jaxsbw.RoadFeelController(params=jaxsbw.paper_params("dry"), cutoff_hz=fc, dt=dt)
    u = np.tile([1.0, -2.0, 3.0], (40, 1))
    state = ctrl.init()
    k = np.arange(1, 41)
    states = []
    for row in u:
        state, _ = ctrl.step(state, row)
        states.append(np.asarray(state))
    expected = (1 - np.exp(-2 * np.pi * fc * k * dt))[:, None] * u
    np.testing.assert_allclose(np.array(states), expected, rtol=1e-12, atol=1e-14)


def test_filtered_controller_lags_the_continuous_law_by_about_one_time_constant(simulated):
    _, mlp, traj, meas = simulated
    fc = 100.0
    currents, _ = jaxsbw.RoadFeelController(mlp, cutoff_hz=fc).run(meas)
    ref = np.asarray(traj.road_feel_current)
    # A first-order lag of tau = 1/(2 pi fc) = 1.6 ms: the error is about tau times the
    # current's rate of change (here after the filter's own start-up of a few tau).
    tau = 1 / (2 * np.pi * fc)
    rate = np.gradient(ref, 1e-3)
    err = np.abs(np.asarray(currents) - ref)[20:]
    assert np.max(err) < 1.5 * tau * np.max(np.abs(rate)) + 1e-9


def test_bad_construction_raises():
    with pytest.raises(ValueError, match="params"):
        jaxsbw.RoadFeelController()
    with pytest.raises(ValueError, match="cutoff_hz"):
        jaxsbw.RoadFeelController(params=jaxsbw.paper_params("dry"), cutoff_hz=-1.0)
    with pytest.raises(ValueError, match="dt"):
        jaxsbw.RoadFeelController(params=jaxsbw.paper_params("dry"), dt=0.0)


@pytest.mark.slow  # timing: run alone, not beside other jobs
def test_controller_latency_experiment_smoke(tmp_path):
    from helpers import load_experiment

    module = load_experiment("controller_latency")
    result = module.main(out=str(tmp_path), smoke=True)
    for row in result["laws"].values():
        assert row["agreement"]["unfiltered"]["max_rel"] < 1e-12
        assert row["latency"]["compiled_step_aot"]["median_us"] < 1000.0


def test_controller_latency_experiment_at_a_tiny_size(tmp_path):
    # experiments/controller_latency.py with 0.2 s, a few timed steps and Eq. (48) only: the
    # controller run sample by sample equals the simulation's current unfiltered, and the
    # 100 Hz filter departs from it. No timing is asserted (the machine is shared).
    from helpers import load_experiment

    result = load_experiment("controller_latency").main(out=tmp_path, t1=0.2, n_steps=20, n_warm=2, model=None)
    assert set(result["laws"]) == {"eq48"}
    agreement = result["laws"]["eq48"]["agreement"]
    assert agreement["unfiltered"]["max_rel"] < 1e-12
    assert agreement["lowpass_100Hz"]["max_rel"] > 1e3 * max(agreement["unfiltered"]["max_rel"], 1e-16)
    latency = result["laws"]["eq48"]["latency"]
    assert latency["compiled_step_aot"]["n"] == 20 and latency["scan_per_sample_us"] > 0
    assert (tmp_path / "results.md").read_text().count("| eq48 |") == 5
