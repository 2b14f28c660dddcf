"""System identification (docs/tuning.md): k2 from X2, Caf and Cf from tau_e, through the solve."""

import warnings

import jax
import numpy as np
import pytest

import jaxsbw

T1, DT = 1.0, 0.01
TRUTH = dict(k2=12000.0, Caf=120000.0, Cf=120000.0)
SIGNAL = dict(k2="x2", Caf="tau_e", Cf="tau_e")


def _measured(name, noise=0.0, seed=0):
    clean = np.asarray(getattr(jaxsbw.simulate(jaxsbw.paper_params("dry", **{name: TRUTH[name]}), t1=T1, dt=DT),
                               SIGNAL[name]))
    sigma = noise * np.sqrt(np.mean(clean**2))
    return clean + sigma * np.random.default_rng(seed).standard_normal(clean.shape), sigma


# All slow (about 20 s each); test_sysid_experiment_at_the_default_tests_size identifies k2 by default.
@pytest.mark.parametrize("name", [pytest.param("k2", marks=pytest.mark.slow), pytest.param("Caf", marks=pytest.mark.slow), pytest.param("Cf", marks=pytest.mark.slow)])
def test_recovers_the_truth_without_noise(name):
    measured, _ = _measured(name)
    # Start from the table value (15000 N/m, 165000 N/rad): 25 % and 38 % off.
    r = jaxsbw.identify_parameter(name, measured, params=jaxsbw.paper_params("dry"), t1=T1, dt=DT)
    assert r.signal == SIGNAL[name] and r.initial != TRUTH[name]
    assert abs(r.estimate / TRUTH[name] - 1) < 1e-8
    assert r.stop_reason == "converged"


# Each compiles the fit loop anew (6-7 s): `-m slow` runs them; the default method is
# test_recovers_the_truth_without_noise, in the default run.
@pytest.mark.parametrize("method", [pytest.param(m, marks=pytest.mark.slow) for m in ("lm", "bfgs", "adam")])
def test_every_method_identifies_k2(method):
    measured, _ = _measured("k2")
    r = jaxsbw.identify_parameter("k2", measured, params=jaxsbw.paper_params("dry"), t1=T1, dt=DT, method=method,
                                  max_steps=20)
    assert r.history[-1] < r.history[0]
    if method == "adam":
        # Steps of 0.01 in log k2 from 25 % off: downhill, most of the way, not there.
        assert abs(r.estimate - TRUTH["k2"]) < 0.2 * abs(r.initial - TRUTH["k2"])
    else:
        assert r.stop_reason == "converged" and abs(r.estimate / TRUTH["k2"] - 1) < 1e-8


# Slow: test_sysid_experiment_at_the_default_tests_size makes the same noisy identification of k2
# on this grid (seed 0 where this has seed 1) with the same three checks, in the default run.
@pytest.mark.slow
def test_noisy_k2_error_is_within_its_standard_error():
    measured, sigma = _measured("k2", noise=0.05, seed=1)
    r = jaxsbw.identify_parameter("k2", measured, params=jaxsbw.paper_params("dry"), t1=T1, dt=DT)
    err = r.estimate - TRUTH["k2"]
    assert 0 < r.standard_error < 0.1 * TRUTH["k2"]
    assert abs(err) < 4 * r.standard_error  # seed-fixed; a biased estimator would miss
    assert r.residual_rms == pytest.approx(sigma, rel=0.2)  # the fit leaves the noise


@pytest.mark.slow  # the fit loop compiles anew (about 30 s on two loaded cores); tests/test_optimise.py checks the floors by default
def test_a_fit_through_the_simulation_at_round_off_converges_and_one_above_it_warns():
    """`identify_parameter` (relative residuals: the error over the measured signal's RMS)
    with the solver's own termination test off (`rtol = atol = 0`) and a budget of 6 steps:
    from 0.1 % off, Gauss-Newton reaches round-off in three or four steps and spends the rest
    there, which is `"round-off"`, converged, with no warning; on a measurement with 5 % noise
    the same budget ends far above the floor, `"max_steps"`, with the warning. (One compiled
    program for both.)"""
    from jaxsbw._fitting.problem import ROUND_OFF_RMS

    truth, t1, dt = 12000.0, 0.5, 0.01
    clean = np.asarray(jaxsbw.simulate(jaxsbw.paper_params("dry", k2=truth), t1=t1, dt=dt).x2)
    kwargs = dict(params=jaxsbw.paper_params("dry"), t1=t1, dt=dt, init=1.001 * truth, max_steps=6, rtol=0.0, atol=0.0)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        r = jaxsbw.identify_parameter("k2", clean, **kwargs)
    floor = ROUND_OFF_RMS**2  # one trace of relative residuals
    assert r.stop_reason == "round-off" and r.converged and len(r.history) == 7
    assert r.history[0] > 1e6 * floor and r.history.min() <= floor  # it got there, from well above
    assert abs(r.estimate / truth - 1) < 1e-10
    noisy = clean + 0.05 * np.sqrt(np.mean(clean**2)) * np.random.default_rng(0).standard_normal(clean.shape)
    with pytest.warns(jaxsbw.ConvergenceWarning, match="jaxsbw.identify_parameter did not converge: it stopped on 'max_steps'"):
        r = jaxsbw.identify_parameter("k2", noisy, **kwargs)
    assert r.stop_reason == "max_steps" and not r.converged and r.history.min() > 1e-4  # (0.05)^2 of noise


# Slow: the default run checks jax.grad with respect to k2 against central differences in
# tests/test_engine.py::test_gradients_match_central_differences, and the identification
# itself uses forward mode, which test_recovers_the_truth_without_noise exercises.
@pytest.mark.slow
def test_grad_of_identification_loss_matches_finite_differences():
    measured, _ = _measured("k2")
    base = jaxsbw.paper_params("dry")

    def loss(k2):
        x2 = jaxsbw.simulate(base.replace(k2=k2), t1=T1, dt=DT).x2
        return ((x2 - measured) ** 2).mean()

    x, h = 15000.0, 1.5
    f = jax.jit(loss)
    fd = (float(f(x + h)) - float(f(x - h))) / (2 * h)
    g = float(jax.jit(jax.grad(loss))(x))
    # The engine's step is exact, so the solution is smooth in k2 and central differences are
    # accurate to ~1e-8 here.
    assert g == pytest.approx(fd, rel=1e-5)


def test_bad_arguments():
    p = jaxsbw.paper_params("dry")
    with pytest.raises(ValueError, match="name='m1'"):
        jaxsbw.identify_parameter("m1", np.zeros(101), params=p, t1=T1, dt=DT)
    with pytest.raises(ValueError, match="shape"):
        jaxsbw.identify_parameter("k2", np.zeros(100), params=p, t1=T1, dt=DT)
    with pytest.raises(ValueError, match="non-finite"):
        jaxsbw.identify_parameter("k2", np.full(101, np.nan), params=p, t1=T1, dt=DT)
    with pytest.raises(ValueError, match="init"):
        jaxsbw.identify_parameter("k2", np.zeros(101), params=p, t1=T1, dt=DT, init=-1.0)


def test_sysid_experiment_at_the_default_tests_size(tmp_path):
    # experiments/sysid.py for k2 on this file's grid, one noise-free fit and one noisy seed:
    # the truth to rounding, the noisy estimate within four standard errors (seed-fixed; a
    # biased estimator would miss), and the fit leaves the noise. The default run's
    # identification of k2 (test_noisy_k2_error_is_within_its_standard_error is slow).
    from helpers import load_experiment

    results = load_experiment("sysid").main(out=tmp_path, names=("k2",), noises=(0.0, 0.05), seeds=1,
                                             t1=T1, dt=DT, gradients=False)
    clean, noisy = results["k2"]["fits"]
    assert clean["max_abs_relative_error"] < 1e-8
    assert 0 < noisy["mean_relative_standard_error"] < 0.1
    assert noisy["max_abs_relative_error"] < 4 * noisy["mean_relative_standard_error"]
    assert noisy["residual_rms_over_noise"] == pytest.approx(1.0, rel=0.2)
    assert (tmp_path / "results.md").read_text().count("| k2 | x2 |") == 2
