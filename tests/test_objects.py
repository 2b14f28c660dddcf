"""The extension points as objects: the integrator (`Exponential`, `Adaptive`), the road-feel law
(`Eq48RoadFeel`, `NetworkRoadFeel`, `PerScenarioRoadFeel`) and what a tire says of itself. The
shorthands (strings, `None`, a bare network) give the same numbers as the objects; bad values
are refused in one line naming the parameter."""

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxsbw
from jaxsbw._model.friction import FRICTION_SUBSTEPS, friction_needs_forcing, friction_substeps_needed

T1 = 0.02  # s: 20 controller periods, enough to compare and cheap to compile


def _same(a, b):
    for name in jaxsbw.SIGNAL_UNITS:
        np.testing.assert_array_equal(np.asarray(getattr(a, name)), np.asarray(getattr(b, name)), err_msg=name)
    np.testing.assert_array_equal(np.asarray(a.num_steps), np.asarray(b.num_steps))


@pytest.fixture(scope="module")
def params():
    return jaxsbw.paper_params("dry", steer_amp=0.5)


def test_integrator_shorthands_equal_the_objects(params):
    # At the session's 1-s paper run (tests/conftest.py): its compiled program, not one of its own.
    _same(jaxsbw.simulate(params, t1=1.0), jaxsbw.simulate(params, t1=1.0, integrator=jaxsbw.Exponential()))
    _same(jaxsbw.simulate(params, t1=1.0, integrator="exponential"), jaxsbw.simulate(params, t1=1.0))


def test_road_feel_shorthands_equal_the_objects(params, getkey):
    # The law on rows of scenarios (the engine's layout), evaluated on the recorded signals.
    B = 2
    state = jnp.asarray(np.random.default_rng(1).normal(scale=1e-2, size=(len(jaxsbw.STATE_NAMES), B)))
    rows = jax.tree.map(lambda x: jnp.broadcast_to(x, (B,)), params)

    @eqx.filter_jit  # compiled: faster than the many small eager operations of the networks
    def signals(law):
        return jaxsbw.loop_signals(state, jnp.zeros(B), jnp.zeros(B), jnp.zeros(B), rows, law)

    def current(law):
        return signals(law)["road_feel_current"]

    eq48 = current(jaxsbw.Eq48RoadFeel())
    np.testing.assert_array_equal(current(None), eq48)
    # Eq. (48) as the law computes it, against the formula written here.
    x2, delta_fw = state[jaxsbw.STATE_NAMES.index("x2")], state[jaxsbw.STATE_NAMES.index("delta_fw")]
    tau_e = signals(None)["tau_e"]
    np.testing.assert_allclose(eq48, params.a * 100 * x2 + params.b * delta_fw + params.c * tau_e, rtol=1e-13)
    net = jaxsbw.RoadFeelMLP(key=getkey())
    by_network = current(jaxsbw.NetworkRoadFeel(net))
    np.testing.assert_array_equal(current(net), by_network)
    np.testing.assert_allclose(by_network, jax.vmap(net, in_axes=-1)(jnp.stack([100 * x2, delta_fw, tau_e])),
                               rtol=1e-13)
    # One network per scenario: column b through network b.
    nets = [jax.tree.map(lambda w, b=b: w * (1 + 0.1 * b) if eqx.is_inexact_array(w) else w, net) for b in range(B)]
    stacked = jaxsbw.PerScenarioRoadFeel(jax.tree.map(lambda *xs: jnp.stack(xs), *nets))
    features = jnp.stack([100 * x2, delta_fw, tau_e])
    np.testing.assert_allclose(current(stacked), [nets[b](features[:, b]) for b in range(B)], rtol=1e-13)


@pytest.mark.slow  # 30 s on two shared cores: five diffrax programs to compile
def test_adaptive_options_reach_diffrax(params):
    _same(jaxsbw.simulate(params, t1=T1, integrator="adaptive"),
          jaxsbw.simulate(params, t1=T1, integrator=jaxsbw.Adaptive(solver=diffrax.Tsit5(), rtol=1e-6, atol=1e-9,
                                                                       max_steps=4096)))
    # The step limit: one step cannot cross a period (the documented status and message).
    traj = jaxsbw.simulate(params, t1=T1, integrator=jaxsbw.Adaptive(max_steps=1), throw=False)
    assert int(traj.status) == jaxsbw.Status.MAX_STEPS and "max_steps" in traj.message
    # The tolerances: a tighter one takes more steps.
    loose = jaxsbw.simulate(params, t1=T1, integrator=jaxsbw.Adaptive(rtol=1e-3, atol=1e-6))
    tight = jaxsbw.simulate(params, t1=T1, integrator=jaxsbw.Adaptive(rtol=1e-10, atol=1e-13))
    assert int(tight.num_steps) > int(loose.num_steps) > 0
    # The solver: another tableau takes another number of steps to the same tolerance.
    bosh = jaxsbw.simulate(params, t1=T1, integrator=jaxsbw.Adaptive(solver=diffrax.Bosh3(), rtol=1e-10, atol=1e-13))
    assert int(bosh.num_steps) > int(tight.num_steps)
    np.testing.assert_allclose(bosh.delta_fw, tight.delta_fw, rtol=0, atol=1e-8 * np.max(np.abs(tight.delta_fw)))


@pytest.mark.parametrize(
    "make, pattern",
    [
        (lambda: jaxsbw.simulate(jaxsbw.paper_params(), t1=T1, integrator="rk4"), r"integrator='rk4' is not allowed"),
        (lambda: jaxsbw.simulate(jaxsbw.paper_params(), t1=T1, integrator=diffrax.Tsit5()),
         r"integrator=Tsit5\(\) is not allowed; it must be jaxsbw.Exponential"),
        (lambda: jaxsbw.sweep(jaxsbw.paper_params(), grid={"V": [10.0]}, t1=T1, integrator=None),
         r"integrator=None is not allowed"),
        (lambda: jaxsbw.Adaptive(rtol=0.0), r"Adaptive\(rtol=0.0\) is not allowed; it must be a finite number > 0"),
        (lambda: jaxsbw.Adaptive(atol=float("nan")), r"Adaptive\(atol=nan\)"),
        (lambda: jaxsbw.Adaptive(max_steps=0), r"Adaptive\(max_steps=0\) is not allowed; it must be an integer >= 1"),
        (lambda: jaxsbw.Adaptive(solver="tsit5"), r"Adaptive\(solver='tsit5'\) is not allowed; it must be a diffrax"),
        (lambda: jaxsbw.Adaptive(adjoint=1), r"Adaptive\(adjoint=1\) is not allowed"),
        (lambda: jaxsbw.Exponential(substeps=0), r"Exponential\(substeps=0\) is not allowed"),
        (lambda: jaxsbw.Exponential(order=3), r"Exponential\(order=3\) is not allowed; choose one of \(4, 2\)"),
        (lambda: jaxsbw.simulate(jaxsbw.paper_params(), t1=T1, road_feel=3.0), r"road_feel=3.0 is not allowed"),
        (lambda: jaxsbw.simulate(jaxsbw.paper_params(), t1=T1, road_feel=lambda x: x),
         r"road_feel returns \(3,\) for one input"),
        (lambda: jaxsbw.simulate_surfaces(t1=T1, road_feel=[None, None, None]), r"road_feel entry NoneType"),
    ],
)
def test_bad_integrators_and_laws_are_refused_in_one_line(make, pattern):
    with pytest.raises(ValueError, match=pattern) as info:
        make()
    assert "\n" not in str(info.value)


def test_the_loose_adaptive_keywords_are_gone(params):
    for kw in ("solver", "rtol", "atol", "max_steps", "adjoint"):
        with pytest.raises(TypeError, match=kw):
            jaxsbw.simulate(params, t1=T1, **{kw: 1})


def test_the_tires_say_what_they_need():
    linear, brush, magic = jaxsbw.LinearTire(), jaxsbw.BrushTire(), jaxsbw.MagicFormulaTire()
    assert not linear.needs_forcing and brush.needs_forcing and magic.needs_forcing
    assert not linear.saturates and brush.saturates and magic.saturates
    mu, g = jnp.array([1.0, 0.3]), 9.81
    assert np.all(np.isinf(linear.lateral_limit(mu, g)))
    np.testing.assert_allclose(brush.lateral_limit(mu, g), mu * g)
    # The slip angle of a force: the linear tire's closed form equals the base class's Newton
    # solve on the linear force; the brush tire's solve inverts its force below the peak.
    force, Fz, C = jnp.array([0.0, 1e3, -3e3]), 4e3, 6e4
    closed, ok = linear.slip_angle(force, mu=1.0, Fz=Fz, C_alpha=C)
    newton, ok_n = jax.jit(jaxsbw.AbstractTire.slip_angle, static_argnums=0)(linear, force, mu=1.0, Fz=Fz, C_alpha=C)
    np.testing.assert_allclose(closed, force / C, rtol=1e-15)
    np.testing.assert_allclose(newton, closed, rtol=1e-12, atol=1e-15)
    assert np.all(ok) and np.all(ok_n)
    # The brush tire's solve inverts its force below the peak (mu Fz), and finds none beyond it
    # (one solve for the whole array: one force beyond the peak fails it all).
    solve = jax.jit(brush.slip_angle)
    alpha, ok = solve(force, mu=1.0, Fz=Fz, C_alpha=C)
    assert np.all(ok)
    np.testing.assert_allclose(brush.lateral_force(alpha, mu=1.0, Fz=Fz, C_alpha=C), force, rtol=1e-9, atol=1e-9)
    assert not np.any(solve(force.at[0].set(1.1 * Fz), mu=1.0, Fz=Fz, C_alpha=C)[1])
    # The linear tire's forces as printed (Eqs. 19-23, 31) equal the general form with its laws.
    p = jaxsbw.paper_params("dry")
    af, ar = jnp.float64(0.01), jnp.float64(-0.004)
    printed = linear.axle_forces(af, ar, p, jaxsbw.axle_loads(p))
    general = jaxsbw.AbstractTire.axle_forces(linear, af, ar, p, jaxsbw.axle_loads(p))
    np.testing.assert_allclose(printed, general, rtol=1e-13)



def test_the_friction_says_what_it_needs():
    assert FRICTION_SUBSTEPS == 8  # the measured figure docs/engine.md states
    for law, forcing, substeps in (("none", False, 1), ("coulomb", True, 8), ("dahl", True, 8)):
        p = jaxsbw.paper_params("dry", friction_law=law)
        assert friction_needs_forcing(p) is forcing and friction_substeps_needed(p) == substeps
        # The exponential step asks the friction model (and the tire) for its substeps; a given
        # number overrides the default wherever there is a forcing.
        assert jaxsbw.Exponential()._substeps(p) == substeps
        assert jaxsbw.Exponential(substeps=3)._substeps(p) == (3 if forcing else 1)
        brush = jaxsbw.paper_params("dry", friction_law=law, tire="brush")
        assert jaxsbw.Exponential()._substeps(brush) == substeps

# --- Fitting: one problem shape, one result shape, the methods in one place ------------------


def test_every_fit_problem_is_one_abstract_problem():
    from jaxsbw._fitting.feel import FeelProblem
    from jaxsbw._fitting.identification import IdentificationProblem
    from jaxsbw._fitting.network_feel import NetworkFeelProblem
    from jaxsbw._fitting.optimise import METHODS
    from jaxsbw._fitting.problem import AbstractFitProblem
    from jaxsbw._fitting.scale_factors import ScaleFactorProblem
    from jaxsbw._fitting.training import TrainingProblem

    for problem in (ScaleFactorProblem, FeelProblem, NetworkFeelProblem, IdentificationProblem, TrainingProblem):
        assert issubclass(problem, AbstractFitProblem) and problem.ENTRY_POINT.startswith("jaxsbw.")
        assert problem.METHODS == (jaxsbw.TRAIN_METHODS if problem is TrainingProblem else jaxsbw.FIT_METHODS)
        assert set(problem.METHODS) <= set(METHODS)
    for result in (jaxsbw.FitResult, jaxsbw.SysIdResult, jaxsbw.TrainHistory, jaxsbw.FeelTuning,
                   jaxsbw.NetworkFeelTuning, jaxsbw.Optimisation):
        assert issubclass(result, jaxsbw.AbstractFitResult)


@pytest.mark.parametrize(
    "make, pattern",
    [
        (lambda: jaxsbw.fit_scale_factors(np.zeros((3, 11)), t1=0.01, method="sgd"),
         r"method='sgd' is not allowed; choose one of \('gauss_newton', 'lm', 'bfgs', 'adam'\)"),
        (lambda: jaxsbw.tune_feel({"torque_at_0p1g": 2.0}, method="newton"), r"method='newton' is not allowed"),
        (lambda: jaxsbw.identify_parameter("k2", np.zeros(11), params=jaxsbw.paper_params(), t1=0.01, method="sgd"),
         r"method='sgd' is not allowed"),
        (lambda: jaxsbw.train_mlp(np.zeros((4, 3)), np.zeros(4), method="bfgs"),
         r"method='bfgs' is not allowed; choose one of \('lm', 'adam', 'sgd'\)"),
        (lambda: jaxsbw.identify_parameter("k2", np.zeros(11), params=jaxsbw.paper_params(), t1=0.01,
                                           integrator="rk4"), r"integrator='rk4' is not allowed"),
    ],
)
def test_bad_methods_and_integrators_of_the_fits_are_refused(make, pattern):
    with pytest.raises(ValueError, match=pattern) as info:
        make()
    assert "\n" not in str(info.value)


def test_the_results_say_what_was_fitted():
    history = np.array([1.0, 0.1, 0.01])
    factors = np.array([[5.0, 2.0, 10.0], [3.5, 4.0, 7.0]])
    fit = jaxsbw.FitResult(surfaces=("dry", "wet"), scale_factors=factors, standard_errors=np.zeros((2, 3)),
                           history=history, loss=0.01, residual_rms=np.zeros(2), method="lm", stop_reason="converged",
                           wall_time=1.0, t1=1.0, dt=1e-3)
    assert isinstance(fit.params, jaxsbw.ScaleFactors) and fit.converged
    np.testing.assert_array_equal(fit.params.as_array(), factors)
    np.testing.assert_array_equal(fit.losses, history)
    sysid = jaxsbw.SysIdResult(name="k2", signal="x2", estimate=15000.0, initial=10000.0, standard_error=1.0,
                               residual_rms=0.0, history=history, stop_reason="max_steps", wall_time=1.0)
    assert sysid.params == 15000.0 and not sysid.converged and sysid.losses is history


def test_scale_factors_as_one_module():
    p = jaxsbw.paper_params("wet")
    f = jaxsbw.ScaleFactors.of(p)
    assert f.as_dict() == {"a": 3.5, "b": 4.0, "c": 7.0}  # Table 1, wet
    stacked = jaxsbw.stack_params([jaxsbw.paper_params("dry"), p])
    new = jaxsbw.ScaleFactors.from_array(jnp.array([[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]]))
    applied = new.apply(stacked)
    np.testing.assert_array_equal(jaxsbw.ScaleFactors.of(applied).as_array(), [[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]])
    assert float(applied.V[1]) == float(p.V)  # nothing else changed
    # Eq. (48), written out here.
    assert float(jaxsbw.eq48_current(0.5, 0.01, 20.0, p)) == pytest.approx(3.5 * 0.5 + 4.0 * 0.01 + 7.0 * 20.0)


# --- `integrator=` on the fitting entry points ---------------------------------------------


class _Reached(Exception):
    """Raised by `_Probe`: the integrator given to an entry point reached the engine."""


class _Probe(jaxsbw.AbstractIntegrator):
    # An integrator that stops the simulation where the engine first asks it for anything.
    def constants(self, p, road_trace):
        raise _Reached

    def advancer(self, p, road_trace, constants=None):
        raise _Reached

    oscillator_inputs = True
    per_scenario_derivatives = True
    block_method = False


_TABLE_1 = np.array([[5.0, 2.0, 10.0], [3.5, 4.0, 7.0], [2.0, 6.0, 3.0]])
_T1_FIT = 0.01  # s: 11 samples on the controller's grid
_FITTING_ENTRY_POINTS = {
    "simulate_factors": lambda integrator: jaxsbw.simulate_factors(_TABLE_1, t1=_T1_FIT, integrator=integrator),
    "fit_loss": lambda integrator: jaxsbw.fit_loss(_TABLE_1, np.zeros((3, 11)), t1=_T1_FIT, integrator=integrator),
    "make_fit_loss": lambda integrator: jaxsbw.make_fit_loss(np.zeros((3, 11)), t1=_T1_FIT, integrator=integrator),
    "closed_form_factors": lambda integrator: jaxsbw.closed_form_factors(np.zeros((3, 11)), t1=_T1_FIT,
                                                                         integrator=integrator),
    "make_dataset": lambda integrator: jaxsbw.make_dataset("dry", n_scenarios=2, t1=_T1_FIT, seed=0, subsample=1,
                                                           integrator=integrator),
}


@pytest.mark.parametrize("entry", sorted(_FITTING_ENTRY_POINTS))
def test_the_fitting_entry_points_take_an_integrator(entry):
    run = _FITTING_ENTRY_POINTS[entry]
    with pytest.raises(ValueError, match=r"^integrator='rk4' is not allowed; it must be jaxsbw.Exponential") as info:
        run("rk4")
    assert "\n" not in str(info.value)
    # The object itself reaches the engine (not a default put in its place).
    with pytest.raises(_Reached):
        run(_Probe())


@pytest.mark.slow  # 8 s on two shared cores: a diffrax program to compile
def test_simulate_factors_adaptive_shorthand_equals_the_object():
    # One diffrax program: the shorthand becomes an equal object before anything compiles.
    wet = _TABLE_1[1:2]
    by_name = jaxsbw.simulate_factors(wet, surfaces=("wet",), t1=_T1_FIT, integrator="adaptive")
    _same(by_name, jaxsbw.simulate_factors(wet, surfaces=("wet",), t1=_T1_FIT, integrator=jaxsbw.Adaptive()))
    # ... and it is the adaptive reference, not the exponential step: near it, not equal to it.
    exponential = jaxsbw.simulate_factors(wet, surfaces=("wet",), t1=_T1_FIT)
    assert int(np.sum(by_name.num_steps)) > int(np.sum(exponential.num_steps))
    torque = np.asarray(exponential.feedback_torque)
    np.testing.assert_allclose(by_name.feedback_torque, torque, rtol=0, atol=1e-6 * np.max(np.abs(torque)))
