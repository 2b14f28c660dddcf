"""The optimiser driver (jaxsbw/_fitting/optimise.py) on problems with closed-form answers: linear least
squares against numpy's lstsq, SGD's iterates against the momentum recursion done by hand,
every stop reason, the best-so-far iterate and the progress callback."""

import math
import warnings

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
import pytest

from jaxsbw._fitting.optimise import (
    CONVERGED_REASONS,
    METHODS,
    STOP_REASONS,
    ConvergenceWarning,
    Optimisation,
    Stationarity,
    gauss_newton_decrement,
    make_solver,
    optimise,
    warn_unless_converged,
)
from jaxsbw._fitting.problem import AbstractFitProblem, solve

RNG = np.random.default_rng(0)
A = RNG.standard_normal((20, 3))
B = RNG.standard_normal(20)
Y_LSTSQ, *_ = np.linalg.lstsq(A, B, rcond=None)
LOSS_MIN = float(np.sum((A @ Y_LSTSQ - B) ** 2))


def linear_residuals(y, args):
    return jnp.asarray(A) @ y - jnp.asarray(B)


def sum_of_squares(y):
    return float(np.sum((A @ np.asarray(y) - B) ** 2))


@pytest.mark.parametrize("method", METHODS)
def test_every_method_on_linear_least_squares(method):
    steps = dict(gauss_newton=5, lm=50, bfgs=100, adam=300, sgd=300)[method]
    rate = dict(adam=0.05, sgd=0.01).get(method)
    run = optimise(linear_residuals, make_solver(method, rtol=1e-12, atol=1e-12, learning_rate=rate), jnp.zeros(3),
                   max_steps=steps)
    # Entry k is the sum of squares at iterate k: the first is at y0 = 0, the best at the answer.
    assert run.loss[0] == pytest.approx(float(B @ B), rel=1e-14)
    assert sum_of_squares(run.y) == pytest.approx(run.loss[run.best_iteration], rel=1e-12)
    assert len(run.loss) == run.n_iterations + 1 == len(run.wall_time)
    assert np.all(np.diff(run.wall_time) >= 0) and run.compile_time > 0
    if method in ("gauss_newton", "lm", "bfgs"):
        # Levenberg-Marquardt's damped steps reach the answer before its Cauchy test agrees to
        # rtol: the driver's stationarity test stops it there (the loss flat, no descent left).
        assert run.stop_reason == ("stationary" if method == "lm" else "converged") and run.converged
        # BFGS stops on the loss's flatness, a few 1e-9 from the answer here.
        np.testing.assert_allclose(run.y, Y_LSTSQ, rtol=0, atol=1e-8 if method == "bfgs" else 1e-12)
    else:
        # First-order methods get close in a few hundred steps on this well-posed problem.
        assert run.stop_reason == "max_steps" and run.n_iterations == steps
        assert run.loss[run.best_iteration] - LOSS_MIN < 1e-4 * (run.loss[0] - LOSS_MIN)


def test_sgd_iterates_follow_the_momentum_recursion():
    # optax.sgd with momentum m: v <- g + m v, y <- y - lr v, g = grad of sum(r^2) = 2 A^T r.
    lr, m, steps = 0.005, 0.9, 25
    run = optimise(linear_residuals, make_solver("sgd", rtol=0.0, atol=0.0, learning_rate=lr, momentum=m),
                   jnp.zeros(3), max_steps=steps)
    y, v, expected = np.zeros(3), np.zeros(3), []
    for _ in range(steps + 1):
        expected.append(sum_of_squares(y))
        v = 2 * A.T @ (A @ y - B) + m * v
        y = y - lr * v
    np.testing.assert_allclose(run.loss, expected, rtol=1e-12)


def test_scalar_objective_goes_to_minimisers_only():
    def rosenbrock(y, args):
        return (1 - y[0]) ** 2 + 100 * (y[1] - y[0] ** 2) ** 2

    run = optimise(rosenbrock, optx.BFGS(rtol=1e-12, atol=1e-12), jnp.array([-1.2, 1.0]), max_steps=200)
    assert run.stop_reason == "converged"
    np.testing.assert_allclose(run.y, [1.0, 1.0], rtol=1e-7)
    with pytest.raises(ValueError, match="least-squares solver and needs residuals"):
        optimise(rosenbrock, optx.LevenbergMarquardt(rtol=1e-8, atol=1e-8), jnp.zeros(2), max_steps=5)
    with pytest.raises(ValueError, match="solver=str is not allowed"):
        optimise(rosenbrock, "bfgs", jnp.zeros(2), max_steps=5)


def test_target_stops_at_the_first_iterate_below_it():
    sgd = make_solver("sgd", rtol=0.0, atol=0.0, learning_rate=0.005)
    full = optimise(linear_residuals, sgd, jnp.zeros(3), max_steps=60)
    target = 0.5 * (full.loss[0] + LOSS_MIN)
    first = int(np.argmax(full.loss <= target))
    run = optimise(linear_residuals, sgd, jnp.zeros(3), max_steps=60, target_loss=target)
    assert run.stop_reason == "target" and run.n_iterations == first > 0
    np.testing.assert_array_equal(run.loss, full.loss[: first + 1])


def test_patience_and_best_so_far_follow_the_validation():
    # The validation loss grows with y[0] while the loss falls from y0: the best iterate for the
    # validation is y0, and patience runs out three iterations later.
    def validation(y, args):
        return (y[0] - 0.0) ** 2 + 1.0

    y0 = jnp.zeros(3)
    run = optimise(linear_residuals, make_solver("adam", rtol=0.0, atol=0.0), y0, max_steps=50,
                   validation=validation, patience=3)
    assert run.stop_reason == "patience" and run.n_iterations == 3 and run.best_iteration == 0
    np.testing.assert_array_equal(run.y, y0)
    assert run.validation_loss[0] == 1.0 and np.all(run.validation_loss[1:] > 1.0)
    assert np.all(np.diff(run.loss) < 0)


def test_non_finite_loss_stops_and_keeps_the_best_finite_iterate():
    # Minimising (y - 10)^2 from 0 walks y up; past y = 2 the residual is NaN.
    def residual(y, args):
        return jnp.where(y > 2.0, jnp.nan, y - 10.0)

    run = optimise(residual, make_solver("sgd", rtol=0.0, atol=0.0, learning_rate=0.05, momentum=0.0),
                   jnp.zeros(1), max_steps=100)
    assert run.stop_reason == "non-finite loss"
    assert np.isnan(run.loss[-1]) and np.all(np.isfinite(run.loss[:-1]))
    assert run.best_iteration == run.n_iterations - 1
    assert 0 < float(run.y[0]) <= 2.0
    assert run.loss[run.best_iteration] == pytest.approx((float(run.y[0]) - 10.0) ** 2, rel=1e-14)


def test_callback_sees_every_iterate_after_the_first():
    seen = []
    run = optimise(linear_residuals, make_solver("lm", rtol=1e-12, atol=1e-12), jnp.zeros(3), max_steps=50,
                   callback=lambda k, loss, val: seen.append((k, loss, val)))
    assert [k for k, _, _ in seen] == list(range(1, run.n_iterations + 1))
    np.testing.assert_array_equal([loss for _, loss, _ in seen], run.loss[1:])
    assert all(np.isnan(val) for _, _, val in seen)


def test_bad_options():
    with pytest.raises(ValueError, match=r"method='newton' is not allowed"):
        make_solver("newton", rtol=1e-8, atol=1e-8)
    with pytest.raises(ValueError, match=r"learning_rate=-1.0 is not allowed"):
        make_solver("adam", rtol=1e-8, atol=1e-8, learning_rate=-1.0)
    with pytest.raises(ValueError, match="max_steps"):
        optimise(linear_residuals, make_solver("lm", rtol=1e-8, atol=1e-8), jnp.zeros(3), max_steps=0)
    with pytest.raises(ValueError, match="target_loss"):
        optimise(linear_residuals, make_solver("lm", rtol=1e-8, atol=1e-8), jnp.zeros(3), max_steps=3,
                 target_loss=float("nan"))
    assert STOP_REASONS[0] == "running" and len(set(STOP_REASONS)) == len(STOP_REASONS)


def test_a_negative_objective_without_a_target_runs_to_its_minimum():
    # No target_loss means no target: an objective below any stand-in value must not stop early.
    run = optimise(lambda y, args: jnp.sum((y - 3.0) ** 2) - 100.0, make_solver("bfgs", rtol=1e-10, atol=1e-12),
                   jnp.zeros(2), max_steps=50)
    assert run.stop_reason == "converged"
    np.testing.assert_allclose(run.y, [3.0, 3.0], rtol=1e-8)


# A torque-like trace with several near-equal peaks (a sine over five periods) whose target peaks
# at 16 while a penalty holds the largest sample below 5: the maximum jumps from peak to peak
# between iterates, and undamped Gauss-Newton alternates between two points for ever.
T_GRID = np.linspace(0.0, 10.0, 400)
BASIS = np.stack([np.sin(np.pi * T_GRID), np.sin(np.pi * T_GRID - 0.3)], axis=1)
REFERENCE = 16.0 * np.sin(np.pi * T_GRID - 0.1)


def peak_penalty(y, args):
    torque = jnp.asarray(BASIS) @ y
    trace = (torque - REFERENCE) / (math.sqrt(400.0) * 11.3)
    band = 10.0 * jnp.atleast_1d(jax.nn.relu(jnp.max(jnp.abs(torque)) - 5.0)) / 5.0
    return jnp.concatenate([trace, band])


def sample_penalty(y, args):
    torque = jnp.asarray(BASIS) @ y
    trace = (torque - REFERENCE) / (math.sqrt(400.0) * 11.3)
    return jnp.concatenate([trace, 10.0 * jax.nn.relu(jnp.abs(torque) - 5.0) / (5.0 * math.sqrt(400.0))])


def test_damped_gauss_newton_descends_where_plain_gauss_newton_alternates():
    y0 = jnp.array([10.0, 10.0])
    plain = optimise(peak_penalty, optx.GaussNewton(rtol=1e-12, atol=1e-14), y0, max_steps=40)
    tail = plain.loss[-6:]
    # Its best loss stops falling, but the Gauss-Newton model still promises descent at the best
    # iterate: the driver's stationarity test does not call the 2-cycle converged.
    assert plain.stop_reason == "max_steps" and not plain.converged
    assert float(gauss_newton_decrement(lambda y: peak_penalty(y, None), plain.y)) > 1e-3
    np.testing.assert_allclose(tail[::2], tail[0], rtol=1e-12)  # a 2-cycle ...
    np.testing.assert_allclose(tail[1::2], tail[1], rtol=1e-12)
    assert abs(tail[0] - tail[1]) > 1.0  # ... between two different losses, far above the minimum
    damped = optimise(peak_penalty, make_solver("gauss_newton", rtol=1e-12, atol=1e-14), y0, max_steps=40)
    assert np.all(np.diff(damped.loss[1:]) <= 0.0)  # no step raises the loss
    lm = optimise(peak_penalty, make_solver("lm", rtol=1e-12, atol=1e-14), y0, max_steps=200)
    assert damped.loss.min() < 0.01 * tail.min()
    assert damped.loss.min() == pytest.approx(lm.loss.min(), rel=1e-3)
    # The same bound on every sample instead of on the maximum: a smooth penalty, converged.
    smooth = optimise(sample_penalty, make_solver("gauss_newton", rtol=1e-12, atol=1e-14), y0, max_steps=40)
    assert smooth.stop_reason == "converged" and smooth.converged and smooth.n_iterations < 20


def test_a_run_that_did_not_converge_warns_with_its_losses():
    with pytest.warns(ConvergenceWarning, match=r"jaxsbw\.demo did not converge: it stopped on 'max_steps' after "
                                                r"2 iterations, last two losses 2, 1\.5; raise max_steps"):
        assert warn_unless_converged("jaxsbw.demo", "max_steps", [3.0, 2.0, 1.5]) is False
    with pytest.warns(ConvergenceWarning, match="non-finite loss.*smaller steps"):
        warn_unless_converged("jaxsbw.demo", "non-finite loss", [3.0, np.nan])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        for reason in CONVERGED_REASONS:
            assert warn_unless_converged("jaxsbw.demo", reason, [1.0]) is True
    assert set(CONVERGED_REASONS) < set(STOP_REASONS) and "max_steps" not in CONVERGED_REASONS


# A fit whose minimum sits on a kink, as the feel fit at motorway speed (docs/tuning.md): a
# trace that two nearly collinear columns (b delta_fw and c tau_e at one speed) cannot match,
# and an order-like bound, 50 relu(peak - 4), that the target violates, so that it binds.
KINK_BASIS = np.stack([np.sin(np.pi * T_GRID), np.sin(np.pi * T_GRID - 0.05), np.cos(3 * np.pi * T_GRID)], axis=1)


def kinked(y, args):
    torque = jnp.asarray(KINK_BASIS) @ y
    trace = (torque - REFERENCE) / (math.sqrt(400.0) * 11.3)
    bound = 50.0 * jax.nn.relu(jnp.atleast_1d(y[0] + y[1]) - 4.0) / 4.0
    return jnp.concatenate([trace, bound])


class _RestartingBacktracking(optx.BacktrackingArmijo):
    """The line search before: every search starts again from the full step."""

    def step(self, first_step, y, y_eval, f_info, f_eval_info, state):
        accept = first_step | (f_eval_info.as_min() - f_info.as_min() <= 1e-13 * jnp.abs(f_info.as_min()))
        step_size = jnp.where(accept, self.step_init, self.decrease_factor * state.step_size)
        return step_size, accept, optx.RESULTS.successful, type(state)(step_size=step_size)


def test_gauss_newton_on_a_kink_is_invariant_to_the_scaling_and_the_line_search_remembers_its_step():
    from jaxsbw._fitting.optimise import DampedGaussNewton

    y0 = jnp.array([1.0, 1.0, 0.0])
    now = optimise(kinked, make_solver("gauss_newton", rtol=1e-12, atol=1e-14), y0, max_steps=40)
    before = optimise(kinked, DampedGaussNewton(rtol=1e-12, atol=1e-14, search=_RestartingBacktracking(
        decrease_factor=0.5)), y0, max_steps=40)
    for run in (now, before):
        assert np.all(np.diff(run.loss[1:]) <= 0.0)  # no step raises the loss
    rejected_now, rejected_before = (int(np.sum(np.diff(r.loss) == 0)) for r in (now, before))
    assert rejected_now < rejected_before  # fewer simulations spent on steps that cross the kink
    # Restarting from the full step, the halved steps stall at the kink short of the minimum.
    assert now.converged and not before.converged and now.loss.min() < before.loss.min() - 1e-3
    # Gauss-Newton's step is invariant to a linear change of the unknowns (y = S z): scaling the
    # factors, which differ by orders of magnitude in their effect, does not change its iterates.
    S = jnp.array([1e3, 1.0, 1e-3])
    scaled = optimise(lambda z, args: kinked(S * z, args), make_solver("gauss_newton", rtol=1e-12, atol=1e-14),
                      y0 / S, max_steps=40)
    np.testing.assert_allclose(scaled.loss[:20], now.loss[:20], rtol=1e-9)


def kinked_numpy(y):
    torque = KINK_BASIS @ y
    trace = (torque - REFERENCE) / (math.sqrt(400.0) * 11.3)
    return np.concatenate([trace, [50.0 * max(y[0] + y[1] - 4.0, 0.0) / 4.0]])


def test_the_stationarity_test_stops_a_kinked_minimum_the_cauchy_test_cannot_pass():
    from scipy.optimize import least_squares

    # rtol = atol = 0: optimistix's Cauchy test can never fire, as on the motorway feel fit.
    solver = make_solver("gauss_newton", rtol=0.0, atol=0.0)
    y0 = jnp.array([1.0, 1.0, 0.0])
    run = optimise(kinked, solver, y0, max_steps=200)
    assert run.stop_reason == "stationary" and run.converged and run.n_iterations < 200
    # The oracle: scipy's trust-region reflective least squares on the same residuals in NumPy.
    oracle = least_squares(kinked_numpy, np.asarray(y0), xtol=1e-15, ftol=1e-15, gtol=1e-15)
    loss_oracle = float(np.sum(oracle.fun**2))
    assert run.loss.min() == pytest.approx(loss_oracle, rel=1e-9)
    # The bound binds at the answer (the kink): y0 + y1 sits just above 4.
    assert 4.0 < float(run.y[0] + run.y[1]) < 4.01
    # What the test read: the Gauss-Newton decrement there, and far from the answer.
    assert float(gauss_newton_decrement(lambda y: kinked(y, None), run.y)) <= Stationarity().decrement_rtol
    assert float(gauss_newton_decrement(lambda y: kinked(y, None), y0)) > 0.1


def test_bad_stationarity_options():
    with pytest.raises(ValueError, match="Stationarity.window=1 is not allowed"):
        Stationarity(window=1)
    with pytest.raises(ValueError, match="Stationarity.loss_rtol=-1"):
        Stationarity(loss_rtol=-1.0)
    with pytest.raises(ValueError, match="needs residuals"):
        optimise(lambda y, args: jnp.sum(y**2), optx.BFGS(rtol=1e-8, atol=1e-8), jnp.ones(2), max_steps=5,
                 stationarity=Stationarity())
    with pytest.raises(ValueError, match="stationarity='yes' is not allowed"):
        optimise(linear_residuals, make_solver("lm", rtol=1e-8, atol=1e-8), jnp.zeros(3), max_steps=5,
                 stationarity="yes")


class _LinearProblem(AbstractFitProblem):
    """The linear least-squares problem above as a fit problem, with a settable round-off floor."""

    floor: float | None = eqx.field(static=True)

    ENTRY_POINT = "jaxsbw.demo"
    METHODS = METHODS

    def __call__(self, y, args):
        return linear_residuals(y, args)

    def loss_floor(self):
        return self.floor


def test_a_budget_spent_at_the_round_off_floor_counts_as_converged():
    sgd = make_solver("sgd", rtol=0.0, atol=0.0, learning_rate=0.005)
    y0 = jnp.asarray(Y_LSTSQ)  # the minimum: every iterate's loss is LOSS_MIN to round-off
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        run = solve(_LinearProblem(floor=LOSS_MIN * (1 + 1e-9)), sgd, y0, max_steps=3)
    assert run.stop_reason == "round-off" and run.converged and "round-off" in CONVERGED_REASONS
    # Above the floor, or where the problem knows none, the same run did not converge.
    for floor in (LOSS_MIN * (1 - 1e-6), None):
        with pytest.warns(ConvergenceWarning, match="jaxsbw.demo did not converge: it stopped on 'max_steps'"):
            run = solve(_LinearProblem(floor=floor), sgd, y0, max_steps=3)
        assert run.stop_reason == "max_steps" and not run.converged


def test_the_fits_through_the_simulation_have_a_relative_round_off_floor():
    """Every fit through the simulation states its floor (no compilation here): its residuals
    are relative, so 1e-24 (an RMS relative error of 1e-12) per group of them; `at_round_off`,
    which `solve` and the schedule's tuning apply, turns a spent budget at or below it into
    `"round-off"` and leaves every other run alone. The end-to-end check is
    tests/test_sysid.py::test_a_fit_through_the_simulation_at_round_off_converges_and_one_above_it_warns
    (slow)."""
    import dataclasses

    import jaxsbw
    from jaxsbw._fitting.feel import FeelProblem
    from jaxsbw._fitting.feel_schedule import _ScheduleProblem
    from jaxsbw._fitting.identification import IdentificationProblem
    from jaxsbw._fitting.network_feel import NetworkFeelProblem
    from jaxsbw._fitting.problem import ROUND_OFF_RMS, at_round_off, relative_loss_floor
    from jaxsbw._fitting.scale_factors import ScaleFactorProblem

    assert ROUND_OFF_RMS == 1e-12 and relative_loss_floor(3) == pytest.approx(3e-24, rel=1e-15)
    p = jaxsbw.paper_params("dry")
    floors = {
        # one trace of residuals per surface
        ScaleFactorProblem: dict(base=p, target=jnp.zeros((2, 5)), target_scale=jnp.ones(2), scale=jnp.ones((2, 3)),
                                 indices=(0, 2), t1=0.04, dt=0.01),
        # one relative error per metric
        FeelProblem: dict(base=p, a=p.a, scale=jnp.ones(2), targets=jnp.ones(2), names=("torque_peak", "ay_peak"),
                          t1=1.0, dt=0.01, t_start=0.5),
        NetworkFeelProblem: dict(model=None, params=p, y0=jnp.zeros(3), targets=jnp.ones(1), regularisation=0.0,
                                 names=("torque_peak",), t1=1.0, dt=0.01, t_start=0.5, min_samples=5.0),
        # one trace of the measured signal
        IdentificationProblem: dict(params=p, measured=jnp.zeros(5), init=1.0, scale=1.0, name="k2", signal="x2",
                                    t1=0.04, dt=0.01),
        # one relative error per figure and knot
        _ScheduleProblem: dict(base=p, targets=jnp.ones((1, 3)), names=("torque_at_0p1g",), factors=("b",),
                               speeds=(10.0, 20.0, 30.0), interpolation="linear", smoothness=0.0, regularisation=0.0),
    }
    groups = {ScaleFactorProblem: 2, FeelProblem: 2, NetworkFeelProblem: 1, IdentificationProblem: 1,
              _ScheduleProblem: 3}
    for cls, fields in floors.items():
        assert cls(**fields).loss_floor() == pytest.approx(groups[cls] * 1e-24, rel=1e-15), cls.__name__
    # A budget spent at 1.8e-31 (the dry weave tuning's losses, docs/tires.md), its best iterate the third.
    loss = np.array([1.07, 1.07, 1.8e-31, 1.9e-31, 1.8e-31])
    spent = Optimisation(y=jnp.zeros(2), loss=loss, validation_loss=np.full(5, np.nan), wall_time=np.zeros(5),
                         compile_time=0.0, best_iteration=2, stop_reason="max_steps")
    assert at_round_off(spent, relative_loss_floor(2)).stop_reason == "round-off"
    assert at_round_off(spent, relative_loss_floor(2)).converged and not spent.converged
    for floor in (1.7e-31, None):  # above the floor, or no floor: still spent, and warned about by solve
        assert at_round_off(spent, floor).stop_reason == "max_steps"
    for reason in ("converged", "solver failed", "non-finite loss"):  # only a spent budget is reconsidered
        assert at_round_off(dataclasses.replace(spent, stop_reason=reason), 1.0).stop_reason == reason
