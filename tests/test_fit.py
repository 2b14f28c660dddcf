"""Scale-factor fitting (docs/tuning.md): recovery against the closed-form least-squares oracle,
Gauss-Newton standard errors against the textbook OLS ones, gradients against central
differences, the tuned preset against the feel objective, and the `jaxsbw fit` command."""

import json

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxsbw
from jaxsbw._cli import main as cli_main
from jaxsbw._files import write_csv
from jaxsbw._fitting.scale_factors import make_fit_loss

# Small grid: every test shares these shapes, so each jit-compiled function compiles once.
T1, DT = 0.5, 0.01
TABLE_1 = np.array([[5.0, 2.0, 10.0], [3.5, 4.0, 7.0], [2.5, 5.5, 5.0]])


@pytest.fixture(scope="module")
def table_1_torque():
    return np.asarray(jaxsbw.simulate_factors(TABLE_1, t1=T1, dt=DT).feedback_torque)


# Slow (about 19 s); test_fit_scale_factors_experiment_recovers_table_1_and_checks_its_gradients and
# test_tuned_preset_meets_the_feel keep the fit covered by default.
@pytest.mark.slow
def test_recovery_from_factors_off_by_two(table_1_torque):
    fit = jaxsbw.fit_scale_factors(table_1_torque, t1=T1, dt=DT, init=2.0 * TABLE_1)
    assert fit.converged and fit.stop_reason == "converged"
    assert fit.scale_factors.shape == (3, 3) and fit.surfaces == jaxsbw.SURFACES
    # The torque is linear in (a, b, c): Gauss-Newton solves it in one step; what is left
    # is rounding, far below the 1e-6 relative this test allows.
    np.testing.assert_allclose(fit.scale_factors, TABLE_1, rtol=1e-6, atol=0)
    closed, _ = jaxsbw.closed_form_factors(table_1_torque, t1=T1, dt=DT)
    np.testing.assert_allclose(closed, TABLE_1, rtol=1e-6, atol=0)
    assert fit.history[0] > 0.5 and fit.history[-1] < 1e-20
    assert fit.stop_reason == "converged"


@pytest.mark.slow  # another fit program; the recovery and the gradient through the solve stay in the default run
def test_noisy_fit_equals_ols_and_its_standard_errors(table_1_torque):
    rng = np.random.default_rng(0)
    noise = 0.02 * np.sqrt(np.mean(table_1_torque**2, axis=1, keepdims=True))
    target = table_1_torque + noise * rng.standard_normal(table_1_torque.shape)
    fit = jaxsbw.fit_scale_factors(target, t1=T1, dt=DT, init=2.0 * TABLE_1, method="lm")
    closed, closed_se = jaxsbw.closed_form_factors(target, t1=T1, dt=DT)
    # Same linear least-squares problem: the same minimiser, and J^T J = X^T X.
    np.testing.assert_allclose(fit.scale_factors, closed, rtol=1e-7)
    np.testing.assert_allclose(fit.standard_errors, closed_se, rtol=1e-6)
    # The noise-free truth lies within a few standard errors (a loose, seed-fixed check).
    assert np.all(np.abs(fit.scale_factors - TABLE_1) < 5 * fit.standard_errors)
    np.testing.assert_allclose(fit.residual_rms, noise[:, 0], rtol=0.3)


@pytest.mark.slow  # compiles two more optimisers through the simulation; test_optimise.py runs every method on closed forms by default
@pytest.mark.parametrize("method, steps", [("bfgs", 10), ("adam", 10)])
def test_minimisers_lower_the_loss_through_the_simulation(table_1_torque, method, steps):
    # Gauss-Newton and LM solve this linear problem (the tests above); BFGS and Adam minimise
    # the sum of squares through jax.grad. From 20 % off, both must go downhill, BFGS far.
    with pytest.warns(jaxsbw.ConvergenceWarning, match=rf"jaxsbw\.fit_scale_factors did not converge: it stopped "
                                                       rf"on 'max_steps' after {steps} iterations, last two losses") as caught:
        fit = jaxsbw.fit_scale_factors(table_1_torque, t1=T1, dt=DT, init=1.2 * TABLE_1, method=method,
                                       max_steps=steps)
    assert caught[0].filename == __file__  # the warning points at the caller's line
    assert fit.method == method and len(fit.history) == steps + 1 and fit.stop_reason == "max_steps"
    assert not fit.converged and fit.as_dict()["converged"] is False
    assert fit.history[0] == pytest.approx(0.12, rel=1e-6)  # 3 surfaces x (0.2)^2: the torque is linear
    assert fit.loss == fit.history.min() < fit.history[0] * (0.1 if method == "bfgs" else 1.0)
    if method == "adam":
        assert np.all(np.diff(fit.history) < 0)  # small steps on a convex quadratic: every one downhill
    # The returned factors are the best iterate's: their own loss is the reported one.
    loss, _ = make_fit_loss(table_1_torque, t1=T1, dt=DT)
    assert float(loss(jnp.asarray(fit.scale_factors))) == pytest.approx(fit.loss, rel=1e-9)


def test_fit_loss_is_make_fit_loss_in_one_call(table_1_torque):
    x = 1.3 * TABLE_1
    loss, init = make_fit_loss(table_1_torque, t1=T1, dt=DT)
    once = jaxsbw.fit_loss(x, table_1_torque, t1=T1, dt=DT)
    assert float(once) == float(loss(jnp.asarray(x)))  # one implementation: the same bits
    np.testing.assert_array_equal(init, [jaxsbw.ScaleFactors.of(jaxsbw.paper_params(s)).as_array()
                                         for s in jaxsbw.SURFACES])
    # The torque is linear in the factors: 30 % too large everywhere is a relative mean squared
    # error of 0.3^2 on each of the three surfaces.
    assert float(once) == pytest.approx(3 * 0.3**2, rel=1e-9)


def _central_difference(f, x, rel_step=1e-4):
    g = np.zeros_like(x)
    for idx in np.ndindex(x.shape):
        h = rel_step * abs(x[idx])
        xp, xm = x.copy(), x.copy()
        xp[idx] += h
        xm[idx] -= h
        g[idx] = (float(f(jnp.asarray(xp))) - float(f(jnp.asarray(xm)))) / (2 * h)
    return g


# Slow: test_fit_scale_factors_experiment_recovers_table_1_and_checks_its_gradients runs the same
# check (jax.grad of make_fit_loss against central differences, both targets, the same points,
# 1e-5, every component nonzero) through experiments/fit_scale_factors.py in the default run.
@pytest.mark.slow
@pytest.mark.parametrize("target", ["torque", "feel"])
def test_grad_through_solve_matches_finite_differences(target, table_1_torque):
    loss, _ = make_fit_loss(table_1_torque if target == "torque" else "feel", t1=T1, dt=DT)
    # Away from the optimum, with the feel's band and order penalties active at this point.
    x = 1.3 * TABLE_1 if target == "torque" else np.array([[0.3, 20.0, 0.01], [0.2, 15.0, 0.004], [0.1, 10.0, 0.002]])
    g = np.asarray(jax.jit(jax.grad(lambda z: loss(z)))(jnp.asarray(x)))
    fd = _central_difference(jax.jit(lambda z: loss(z)), x)
    # The loss is piecewise quadratic in the factors: central differences are exact up to
    # rounding (~1e-9 here), so 1e-5 catches a wrong derivative.
    np.testing.assert_allclose(g, fd, rtol=1e-5, atol=0)
    assert np.all(g != 0)


def test_tuned_preset_meets_the_feel():
    tuned = np.array([[jaxsbw.TUNED_SCALE_FACTORS[s][k] for k in "abc"] for s in jaxsbw.SURFACES])
    # One steering period: the peaks are reached at the first quarter-periods. (At
    # t1 = 0.5 s the rise alone gives a torque gradient 11 % off the feel's.)
    after = jaxsbw.simulate_factors(tuned, t1=2.0, dt=DT)
    report = jaxsbw.default_feel().report(after.feedback_torque, after, jaxsbw.SURFACES)
    peaks = [report[s]["peak_torque"] for s in jaxsbw.SURFACES]
    assert 1.0 <= peaks[0] <= 5.0
    assert peaks[0] > peaks[1] > peaks[2] > 0
    for s, gradient in zip(jaxsbw.SURFACES, (1.5, 1.0, 0.6)):
        assert report[s]["torque_gradient"] == pytest.approx(gradient, rel=0.1)
    # Table 1's factors with physical tau_e give hundreds of N m (docs/model.md section 12).
    assert np.max(np.abs(np.asarray(after.feedback_torque))) < 5.0


def test_paper_params_preset():
    for s in jaxsbw.SURFACES:
        p = jaxsbw.paper_params(s, preset="tuned")
        assert float(p.c) == jaxsbw.TUNED_SCALE_FACTORS[s]["c"]
        assert float(p.k2) == float(jaxsbw.paper_params(s).k2)
    assert float(jaxsbw.paper_params("wet").b) == 4.0  # the default is still Table 1
    assert float(jaxsbw.paper_params("wet", preset="tuned", b=1.5).b) == 1.5  # overrides win
    with pytest.raises(ValueError, match="preset='nice'.*'paper', 'tuned'"):
        jaxsbw.paper_params("dry", preset="nice")


def test_bad_arguments_are_rejected_before_simulating(table_1_torque):
    with pytest.raises(ValueError, match="shape"):
        jaxsbw.fit_scale_factors(table_1_torque[:, :-1], t1=T1, dt=DT)
    with pytest.raises(ValueError, match="shape"):
        jaxsbw.fit_scale_factors(table_1_torque[:2], t1=T1, dt=DT)
    bad = table_1_torque.copy()
    bad[1, 7] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        jaxsbw.fit_scale_factors(bad, t1=T1, dt=DT)
    with pytest.raises(ValueError, match="init has shape"):
        jaxsbw.fit_scale_factors(table_1_torque, t1=T1, dt=DT, init=np.ones(3))
    with pytest.raises(ValueError, match="method"):
        jaxsbw.fit_scale_factors(table_1_torque, t1=T1, dt=DT, method="newton")
    with pytest.raises(ValueError, match="SURFACES order"):
        jaxsbw.fit_scale_factors("feel", surfaces=("icy", "dry"), t1=T1, dt=DT)
    with pytest.raises(ValueError, match="target='nice'"):
        jaxsbw.fit_scale_factors("nice", t1=T1, dt=DT)


def _target_file(path, torque, columns=("t", "feedback_torque_dry"), n=None):
    n = torque.shape[-1] if n is None else n
    t = np.arange(n) * DT
    data = {"t": t, "feedback_torque_dry": np.resize(torque, n)}
    write_csv(path, {c: data[c] for c in columns}, dict(t="s", feedback_torque_dry="N m"))
    return path


def test_cli_fit_writes_factors_history_and_plot(tmp_path, table_1_torque):
    # All three surfaces: the same problem as test_recovery_from_factors_off_by_two, so the
    # fit is already compiled.
    t = np.arange(table_1_torque.shape[-1]) * DT
    columns = {"t": t, **{f"feedback_torque_{s}": table_1_torque[i] for i, s in enumerate(jaxsbw.SURFACES)}}
    target = tmp_path / "target.csv"
    write_csv(target, columns, {c: "s" if c == "t" else "N m" for c in columns})
    out = tmp_path / "out"
    rc = cli_main(["fit", "--target", str(target), "--surface", "all", "--t1", str(T1), "--dt", str(DT),
                   "--init", "tuned", "--out", str(out)])
    assert rc == 0
    summary = json.loads((out / "factors.json").read_text())
    got = [[summary["scale_factors"][s][k] for k in "abc"] for s in jaxsbw.SURFACES]
    np.testing.assert_allclose(got, TABLE_1, rtol=1e-6)
    assert (out / "history.csv").is_file() and (out / "fit_torque.png").stat().st_size > 1000
    assert summary["converged"] is True


def test_cli_fit_exits_1_unless_it_converged(tmp_path, capsys, table_1_torque):
    # BFGS for 10 steps from the tuned factors (the shapes of test_minimisers_...): not converged.
    t = np.arange(table_1_torque.shape[-1]) * DT
    columns = {"t": t, **{f"feedback_torque_{s}": table_1_torque[i] for i, s in enumerate(jaxsbw.SURFACES)}}
    target = tmp_path / "target.csv"
    write_csv(target, columns, {c: "s" if c == "t" else "N m" for c in columns})
    args = ["fit", "--target", str(target), "--surface", "all", "--t1", str(T1), "--dt", str(DT), "--method", "bfgs",
            "--max-steps", "10", "--init", "tuned"]
    rc = cli_main(args + ["--out", str(tmp_path / "a")])
    err = capsys.readouterr().err.strip()
    assert rc == 1 and len(err.splitlines()) == 1
    assert err.startswith("jaxsbw fit: error: jaxsbw.fit_scale_factors did not converge: it stopped on 'max_steps'")
    summary = json.loads((tmp_path / "a" / "factors.json").read_text())  # written all the same
    assert summary["converged"] is False and summary["stop_reason"] == "max_steps"
    rc = cli_main(args + ["--accept-unconverged", "--out", str(tmp_path / "b")])
    err = capsys.readouterr().err.strip()
    assert rc == 0 and err.startswith("jaxsbw fit: warning: jaxsbw.fit_scale_factors did not converge")


@pytest.mark.parametrize(
    "case, message",
    [("missing", "no column feedback_torque_dry"), ("length", "the trace covers"), ("nan", "feedback_torque_dry=inf is not finite"),
     ("absent", "No such file")],
)
def test_cli_fit_rejects_bad_target_files(tmp_path, capsys, table_1_torque, case, message):
    torque = table_1_torque[0].copy()
    path = tmp_path / "target.csv"
    if case == "missing":
        _target_file(path, torque, columns=("t",))
    elif case == "length":
        _target_file(path, torque, n=torque.size - 3)
    elif case == "nan":
        torque[5] = np.inf
        _target_file(path, torque)
    out = tmp_path / "out"
    rc = cli_main(["fit", "--target", str(path), "--surface", "dry", "--t1", str(T1), "--dt", str(DT),
                   "--out", str(out)])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and message in err and len(err.splitlines()) == 1
    assert not out.exists()  # nothing written


@pytest.mark.slow
def test_tuned_preset_is_the_feel_optimum_at_the_default_manoeuvre():
    # What experiments/fit_scale_factors.py does to produce jaxsbw/_model/presets.py.
    fit = jaxsbw.fit_scale_factors("feel", t1=10.0, dt=0.001)
    tuned = np.array([[jaxsbw.TUNED_SCALE_FACTORS[s][k] for k in "abc"] for s in jaxsbw.SURFACES])
    np.testing.assert_allclose(fit.scale_factors, tuned, rtol=1e-6)


# The feel fit at motorway speed (docs/tuning.md, "Fits that say when they fail"): its bounds bind,
# its minimum sits on a kink, and optimistix's Cauchy test cannot pass there; the driver's
# stationarity test stops it. About 3 minutes on 2 busy cores.
@pytest.mark.slow
def test_the_feel_fit_at_motorway_speed_converges_on_its_kinked_minimum():
    import warnings

    V = 27.78
    with warnings.catch_warnings():
        warnings.simplefilter("error", jaxsbw.ConvergenceWarning)
        fit = jaxsbw.fit_scale_factors("feel", t1=10.0, dt=0.01, V=V)
    assert fit.converged and fit.stop_reason == "stationary" and len(fit.history) - 1 < 300
    # The minimum measured without the test, by 300 iterations of the same solver: 0.6937458.
    assert fit.loss == pytest.approx(0.6937458, rel=1e-6)
    # An oracle of its own: no coordinate move of any factor, either way, lowers the loss.
    loss, _ = make_fit_loss("feel", t1=10.0, dt=0.01, V=V)
    loss = eqx.filter_jit(loss)
    x = jnp.asarray(fit.scale_factors)
    f0 = float(loss(x))
    assert f0 == pytest.approx(fit.loss, rel=1e-12)
    for i in range(3):
        for j in range(3):
            for h in (1e-3, -1e-3, 1e-5, -1e-5):
                assert float(loss(x.at[i, j].multiply(1.0 + h))) >= f0 * (1.0 - 1e-10)
    # The bounds bind there: dry and wet at the band's upper edge, every peak in order.
    report = jaxsbw.default_feel().report(*(lambda t: (t.feedback_torque, t))(
        jaxsbw.simulate_factors(fit.scale_factors, t1=10.0, dt=0.01, V=V)), fit.surfaces)
    assert report["dry"]["peak_torque"] > 5.0 and report["wet"]["below_previous"] and report["icy"]["below_previous"]


def test_fit_scale_factors_experiment_recovers_table_1_and_checks_its_gradients():
    # experiments/fit_scale_factors.py's recovery and gradient check (docs/tuning.md) on this
    # file's grid: the fit is test_cli_fit_writes_factors_history_and_plot's program, the
    # gradients those of test_grad_through_solve_matches_finite_differences (slow; this is its
    # default-run cover).
    from helpers import load_experiment

    experiment = load_experiment("fit_scale_factors")
    rec = experiment.recovery(T1, DT)
    assert rec["max_relative_error_vs_table_1"] < 1e-6 and rec["max_relative_difference_fit_vs_closed_form"] < 1e-6
    assert rec["iterations"] >= 1 and rec["history"][0] > 0.5
    # jax.grad through the solve against central differences, for the torque target and the
    # feel objective (its band and order penalties active at the experiment's point).
    for name, check in experiment.gradient_check(T1, DT).items():
        assert check["max_relative_error"] < 1e-5, (name, check["max_relative_error"])
        assert np.all(np.asarray(check["grad"]) != 0), name


def test_fit_convergence_experiment_two_steps():
    # experiments/fit_convergence.py (docs/tuning.md's motorway fit) on this file's grid and
    # two steps: the loss falls, and the fit says it stopped on max_steps.
    from helpers import load_experiment

    fit = load_experiment("fit_convergence").main(max_steps=2, t1=T1, dt=DT)
    assert fit.stop_reason == "max_steps" and not fit.converged
    assert len(fit.history) == 3 and fit.history[-1] < fit.history[0]
