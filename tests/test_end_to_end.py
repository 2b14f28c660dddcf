"""End-to-end training (docs/tuning.md, "End-to-end training"): the network's weights and the scale factors it
takes as inputs, trained jointly with the loss on the network-driven loop's torque trace,
reach the fit of the two-stage path (train on Eq. 48 targets, then simulate).

The machinery lives in experiments/end_to_end.py; these tests run it at a tiny size."""


import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import load_experiment

import jaxsbw

T1, DT, HIDDEN = 0.3, 0.01, 4


@pytest.fixture(scope="module")
def e2e():
    return load_experiment("end_to_end")


@pytest.fixture(scope="module")
def setup(e2e):
    return e2e.setup(T1, DT)


def _error(e2e, model, factors, base, target):
    return max(e2e.relative_rms(e2e._loop_torque_jit(model, jnp.asarray(factors), base, T1, DT), target))


@pytest.mark.slow  # ~65 s; the Jacobian test below keeps the gradient path in the default run
def test_joint_training_reaches_the_two_stage_fit(e2e, setup):
    target, base, tuned, table_1, signals = setup
    two_stage, _ = e2e.train_two_stage(t1=T1, dt=DT, hidden=HIDDEN, steps=30, n_scenarios=2, seed=0)
    err_two = _error(e2e, two_stage, tuned, base, target)

    problem, y0 = e2e.end_to_end_problem(target, base, table_1, signals, t1=T1, dt=DT, hidden=HIDDEN, seed=0)
    model0, factors0 = problem.unpack(y0)
    np.testing.assert_allclose(factors0, table_1, rtol=1e-14)  # the standardised space round-trips
    # The factors the network sees start O(1), not thousands of standard deviations out
    # (what made the first version stall at 21-46 % error).
    assert np.all(np.abs(y0[problem.n_weights :]) < 3)
    err0 = _error(e2e, model0, factors0, base, target)
    model, factors, info = e2e.train_end_to_end(problem, y0, adam_steps=0, lm_steps=30)
    err = _error(e2e, model, factors, base, target)
    # As measured: the start (the least-squares linear map) is 4-7 % off, the two-stage
    # network 0.5-2.3 %, joint training 0.15-0.4 %. It must get at least as close as the
    # two-stage network, below 1 %, and ten times closer than its start. A broken loss, a
    # gradient that does not reach the weights, or saturated factor inputs (the first
    # version: 21-46 %) fail this.
    assert err0 > 0.03
    assert err_two < 0.1
    assert err <= err_two and err < 1e-2 and err < 0.1 * err0, (err, err_two, err0)
    assert info["lm"]["loss_history"][-1] < 1e-2 * info["lm"]["loss_history"][0]  # measured: 2.7e-3
    # Trained jointly: the factors moved too (they are network inputs, so any change is free).
    assert np.max(np.abs(factors / table_1 - 1)) > 1e-4


def test_end_to_end_jacobian_matches_finite_differences(e2e, setup):
    target, base, _, table_1, signals = setup
    problem, y0 = e2e.end_to_end_problem(target, base, table_1, signals, t1=T1, dt=DT, hidden=HIDDEN, seed=0)
    # Move off the initial point, where w2 = 0 makes the hidden layer's gradient vanish.
    y = y0 + 0.3 * jax.random.normal(jax.random.PRNGKey(1), y0.shape)

    def residuals(z):
        return problem(z, None)

    f = jax.jit(residuals)
    jvp = jax.jit(lambda z, v: jax.jvp(residuals, (z,), (v,))[1])
    # One entry of w1, one of w2, the skip term, and a factor of each surface.
    n = problem.n_weights
    for i in (0, HIDDEN * 7 + 1, n - 2, n, n + 4, n + 8):
        e = jnp.zeros_like(y).at[i].set(1.0)
        h = 1e-5
        fd = (np.asarray(f(y + h * e)) - np.asarray(f(y - h * e))) / (2 * h)
        g = np.asarray(jvp(y, e))
        # Central differences of a smooth function at h = 1e-5: truncation ~1e-10 relative.
        np.testing.assert_allclose(g, fd, rtol=1e-6, atol=1e-7 * np.max(np.abs(fd)))
        assert np.max(np.abs(g)) > 0


def test_end_to_end_experiment_at_this_file_s_size(tmp_path):
    # experiments/end_to_end.py at this file's t1, dt and network, two scenarios and three LM
    # steps a path: both paths run and are written, the start is the least-squares linear map's
    # few percent off, and three steps already lower the joint loss.
    from helpers import load_experiment

    # The two-stage path's training stops after its three steps on purpose: its warning is expected.
    with pytest.warns(jaxsbw.ConvergenceWarning, match=r"jaxsbw\.train_mlp did not converge: it stopped on 'max_steps'"):
        results = load_experiment("end_to_end").main(smoke=True, out=tmp_path, t1=T1, dt=DT, hidden=HIDDEN, steps=3,
                                                     adam_steps=0, n_scenarios=2)
    assert (tmp_path / "results.md").is_file() and (tmp_path / "results.json").is_file()
    e2e = results["end_to_end"]
    assert max(e2e["initial_relative_rms_torque_error"]) > 0.03
    assert max(e2e["relative_rms_torque_error"]) < max(e2e["initial_relative_rms_torque_error"])
    assert np.isfinite(results["two_stage"]["relative_rms_torque_error"]).all()
