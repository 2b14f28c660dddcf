"""The public methods and properties of networks, fit results, traces, trajectories and sweep
results under `eqx.filter_jit`: each works on traced values or refuses them, saying that it
"cannot be traced" and what to use instead. And parameters built by equinox's and optax's own
tools are checked as `paper_params` checks them. (The functions of the API are
tests/test_transforms.py's.)

Nothing here runs a simulation: the results are built from their fields, and a check that
refuses does so before anything is compiled.
"""

import tempfile

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from helpers import load_experiment

import jaxsbw
from jaxsbw._fitting.feel import FeelTuning

P = jaxsbw.paper_params("dry")
NET = jaxsbw.RoadFeelMLP(key=jax.random.PRNGKey(0), in_std=[0.5, 0.02, 5.0], out_std=2.0)
X = np.array([0.1, 0.01, 1.0])  # one input of the network: X2 (cm), delta_fw (rad), tau_e (N m)
H = np.array([1.0, 0.5, 0.25])  # a loss history
SF = jaxsbw.ScaleFactors(a=jnp.asarray(5.0), b=jnp.asarray(2.0), c=jnp.asarray(1.5))

OPTIMISATION = jaxsbw.Optimisation(y=jnp.ones(3), loss=H, validation_loss=H, wall_time=H, compile_time=1.0,
                                   best_iteration=2, stop_reason="converged")
FIT = jaxsbw.FitResult(surfaces=("dry",), scale_factors=np.array([[5.0, 2.0, 1.5]]), standard_errors=np.ones((1, 3)),
                       history=H, loss=0.25, residual_rms=np.ones(1), method="lm", stop_reason="converged",
                       wall_time=1.0, t1=1.0, dt=0.001)
FEEL = FeelTuning(surface="dry", factors=SF, initial=SF, targets={"k": 1.0}, metrics_before={"k": 1.0},
                  metrics_after={"k": 1.0}, history=H, stop_reason="max_steps")
SYSID = jaxsbw.SysIdResult(name="k2", signal="x2", estimate=15000.0, initial=12000.0, standard_error=10.0,
                           residual_rms=1e-4, history=H, stop_reason="converged", wall_time=1.0)
TRAIN = jaxsbw.TrainHistory(iteration=np.arange(3), train_mse=H, val_mse=H, train_normalised_mse=H,
                            val_normalised_mse=H, wall_time=H, compile_time=1.0, best_iteration=2, method="lm",
                            stop_reason="converged", model=NET)
NETWORK_FEEL = jaxsbw.NetworkFeelTuning(surface="dry", model=NET, targets={}, metrics_before={}, metrics_after={},
                                        loss=H, stop_reason="converged", wall_time=1.0)
TRACE = jaxsbw.Trace(t=np.linspace(0.0, 0.02, 41), x=np.zeros(41), name="steering", unit="rad", file_unit="deg",
                     notes=())
CONTROLLER = jaxsbw.RoadFeelController(NET)


def _loss_history(r):
    return r.losses


# name: (function of one argument, the argument (traced by eqx.filter_jit), what it returns
# concretely, or the start of its refusal as a regular expression)
_WORKS, _REFUSES = {}, {}
_WORKS.update({
    "RoadFeelMLP.__call__": (lambda m: m(jnp.asarray(X)), NET, NET(X)),
    "RoadFeelMLP.standardised": (lambda m: m.standardised(jnp.asarray(X)), NET,
                                 NET.standardised(jnp.asarray(X))),
    "RoadFeelMLP.with_trainable": (lambda m: m.with_trainable([2 * w for w in m.trainable()]).b2, NET, 0.0),
    "RoadFeelMLP(traced standardisation)": (lambda s: jaxsbw.RoadFeelMLP(key=jax.random.PRNGKey(0), in_std=s)(
        jnp.asarray(X)), jnp.asarray([0.5, 0.02, 5.0]), jaxsbw.RoadFeelMLP(key=jax.random.PRNGKey(0),
                                                                           in_std=[0.5, 0.02, 5.0])(X)),
    "RoadFeelController.step": (lambda c: c.step(c.init(X), X)[1], CONTROLLER, NET(X)),
    "RoadFeelController.run": (lambda c: c.run(jnp.tile(X, (3, 1)))[0], CONTROLLER, np.full(3, NET(X))),
})
for _name, _r in (("Optimisation", OPTIMISATION), ("FitResult", FIT), ("FeelTuning", FEEL), ("SysIdResult", SYSID),
                  ("TrainHistory", TRAIN), ("NetworkFeelTuning", NETWORK_FEEL)):
    _WORKS[f"{_name}.losses"] = (_loss_history, _r, _r.losses)
    _WORKS[f"{_name}.converged"] = (lambda r: jnp.asarray(r.converged), _r, _r.converged)
_WORKS.update({
    "FitResult.params": (lambda r: r.params.as_array(), FIT, [[5.0, 2.0, 1.5]]),
    "FeelTuning.params": (lambda r: r.params.as_array(), FEEL, [5.0, 2.0, 1.5]),
    "SysIdResult.params": (lambda r: jnp.asarray(r.params), SYSID, 15000.0),
    "TrainHistory.params": (lambda r: r.params(jnp.asarray(X)), TRAIN, NET(X)),
    "NetworkFeelTuning.params": (lambda r: r.params(jnp.asarray(X)), NETWORK_FEEL, NET(X)),
    "Optimisation.n_iterations": (lambda r: jnp.asarray(r.n_iterations), OPTIMISATION, 2),
})
_REFUSES.update({
    "save_model": (lambda m: jaxsbw.save_model(tempfile.mktemp(suffix=".eqx"), m), NET,
                   r"save_model cannot be traced .*; return the model from the jitted call and save it outside jit"),
    "RoadFeelController.compiled_step": (lambda c: c.compiled_step()(c.init(), X)[1], CONTROLLER,
                                         r"RoadFeelController.compiled_step cannot be traced .*call "
                                         r"RoadFeelController.step \(or run\) inside jit"),
    "FitResult.as_dict": (lambda r: jnp.asarray(len(r.as_dict())), FIT,
                          r"FitResult.as_dict cannot be traced .*FitResult.scale_factors or FitResult.params"),
    "FeelTuning.a": (lambda r: jnp.asarray(r.a), FEEL, r"FeelTuning.a cannot be traced .*FeelTuning.factors.a"),
    "FeelTuning.c": (lambda r: jnp.asarray(r.c), FEEL, r"FeelTuning.c cannot be traced .*FeelTuning.factors.c"),
    "FeelTuning.as_dict": (lambda r: jnp.asarray(len(r.as_dict())), FEEL, r"FeelTuning.as_dict cannot be traced"),
    "TrainHistory.csv_text": (lambda r: jnp.asarray(len(r.csv_text())), TRAIN,
                              r"TrainHistory.csv_text \(and to_csv\) cannot be traced .*write it outside jit"),
    "TrainHistory.to_csv": (lambda r: r.to_csv(tempfile.mktemp()), TRAIN, r"TrainHistory.csv_text \(and to_csv\)"),
    # A Trace is on its file's own times, eager and traced alike (read_trace and resample run
    # before jit: resample refuses tracers, tests/test_transforms.py).
    "simulate(steering=Trace)": (lambda tr: jaxsbw.simulate(P, t1=0.02, steering=tr).status, TRACE,
                                 r"steering is a jaxsbw.Trace, sampled on its file's own times; .*pass "
                                 r"jaxsbw.resample\(trace.t, trace.x, t1, params.ctrl_period\)"),
})


@pytest.mark.parametrize("name", list(_WORKS))
def test_methods_that_work_traced_give_what_they_give_eagerly(name):
    f, arg, want = _WORKS[name]
    np.testing.assert_allclose(np.asarray(eqx.filter_jit(f)(arg)), want, rtol=1e-12)
    np.testing.assert_allclose(np.asarray(f(arg)), want, rtol=1e-12)


@pytest.mark.parametrize("name", list(_REFUSES))
def test_methods_that_need_concrete_values_refuse_tracers_by_name(name):
    f, arg, refusal = _REFUSES[name]
    with pytest.raises(ValueError, match=refusal):
        eqx.filter_jit(f)(arg)


def test_the_concrete_calls_behind_the_refusals_still_work(tmp_path):
    assert FEEL.a == 5.0 and FEEL.c == 1.5 and FEEL.as_dict()["converged"] is False
    assert FIT.as_dict()["scale_factors"]["dry"]["a"] == 5.0
    assert TRAIN.csv_text().count("\n") == 5  # two header lines, three rows
    jaxsbw.save_model(tmp_path / "m.eqx", NET)
    assert float(jaxsbw.load_model(tmp_path / "m.eqx")(X)) == float(NET(X))
    with pytest.raises(ValueError, match=r"steering is a jaxsbw.Trace"):
        jaxsbw.simulate(P, t1=0.02, steering=TRACE)
    step = CONTROLLER.compiled_step()
    np.testing.assert_allclose(step(CONTROLLER.init(X), X)[1], NET(X), rtol=1e-12)


# --- Parameters built by equinox's and optax's tools ----------------------------------------------


def test_params_from_apply_updates_and_an_optax_step_are_refused_like_paper_params():
    """`eqx.apply_updates` and an optax step build a `Params` without `__init__`; `simulate`
    checks it at the door (eagerly: before anything is compiled) as `paper_params` would."""
    updates = jax.tree.map(lambda x: jnp.zeros_like(x) if eqx.is_inexact_array(x) else None, P)
    with pytest.raises(ValueError, match=r"^parameter V=-3.0 is not allowed; it must be finite and >= 1 \(m/s\)"):
        jaxsbw.simulate(eqx.apply_updates(P, eqx.tree_at(lambda u: u.V, updates, jnp.asarray(-13.0))), t1=0.01)
    # One SGD step far too long: the gradient (here a made-up one) takes k2 below zero.
    trainable = eqx.filter(P, eqx.is_inexact_array)
    optimiser = optax.sgd(1.0)
    grads = eqx.tree_at(lambda g: g.k2, jax.tree.map(jnp.zeros_like, trainable), jnp.asarray(2e5))
    steps, _ = optimiser.update(grads, optimiser.init(trainable))
    stepped = eqx.combine(eqx.apply_updates(trainable, steps), P)
    assert float(stepped.k2) < 0
    with pytest.raises(ValueError, match=r"^parameter k2=-1[0-9.e+]* is not allowed; it must be finite and > 0 \(N/m\)"):
        jaxsbw.simulate(stepped, t1=0.01)


# --- Booleans and text where numbers belong ----------------------------------------------------

_NOT_NUMBERS = {  # each refused before anything runs; NumPy would read True as 1.0 and "10" as 10.0
    "sweep grid": (lambda: jaxsbw.sweep(P, t1=0.01, grid={"V": [True, 20.0]}, metrics=["peak_tau_e"]),
                   r"values of 'V' must be numbers, not booleans or text: got \[True, 20.0\]"),
    "sweep samples": (lambda: jaxsbw.sweep(P, t1=0.01, samples={"V": ["10", "20"]}, metrics=["peak_tau_e"]),
                      r"values of 'V' must be numbers, not booleans or text"),
    "steady_state_handling speeds": (lambda: jaxsbw.steady_state_handling(P, True),
                                     r"speeds=True is not allowed; .*\(m/s\), not booleans or text"),
    "steady_state_handling grid": (lambda: jaxsbw.steady_state_handling(P, lateral_accelerations=[0.0, "x"]),
                                   r"lateral_accelerations=\[0.0, 'x'\] is not allowed"),
    "frequency_response": (lambda: jaxsbw.frequency_response(P, [True, 2.0]),
                           r"freqs=\[True, 2.0\] is not allowed; .*, not booleans or text"),
    "simulate steering": (lambda: jaxsbw.simulate(P, t1=0.01, steering=np.zeros(11, bool)),
                          r"steering is not allowed: it is not an array of numbers \(it holds booleans or text\); "
                          r"steering must be an array of rad"),
}


@pytest.mark.parametrize("name", list(_NOT_NUMBERS))
def test_booleans_and_text_are_refused_where_numbers_belong(name):
    call, message = _NOT_NUMBERS[name]
    with pytest.raises(ValueError, match=message):
        call()


# --- Entry points that run their own loops or NumPy --------------------------------------------

_CONCRETE_ONLY = {  # each a function of a traced scalar v, refused before any work
    "train_mlp": lambda v: jaxsbw.train_mlp(jnp.ones((8, 3)) * v, jnp.arange(8.0), max_steps=2)[0].b2,
    "mse": lambda v: jnp.asarray(jaxsbw.mse(NET, jnp.ones((4, 3)) * v, jnp.zeros(4))),
    "split_by_scenario": lambda v: jaxsbw.split_by_scenario(jnp.ones((6, 3)) * v, jnp.zeros(6), n_scenarios=3)[0][0],
    "make_dataset": lambda v: jaxsbw.make_dataset("dry", n_scenarios=2, t1=0.01, seed=0, V=v)[0],
    "identify_parameter": lambda v: jnp.asarray(
        jaxsbw.identify_parameter("k2", jnp.zeros(11) * v, params=P, t1=0.01).estimate),
    "fit_scale_factors": lambda v: jnp.asarray(jaxsbw.fit_scale_factors(jnp.ones((3, 11)) * v, t1=0.01).loss),
    "closed_form_factors": lambda v: jaxsbw.closed_form_factors(jnp.ones((3, 11)) * v, t1=0.01)[0],
    "tune_feel": lambda v: jnp.asarray(jaxsbw.tune_feel({"torque_at_0p1g": v}).a),
    "tune_network_feel": lambda v: jnp.asarray(jaxsbw.tune_network_feel({"torque_at_0p1g": v}).loss),
}
_INSTEAD = {"mse": r"it reads NumPy results; inside jit use jnp.mean\(\(jax.vmap\(model\)\(inputs\) - targets\) \*\* 2\)",
            "split_by_scenario": "split the concrete data with NumPy before jit",
            "make_dataset": "build the data set outside jit", "closed_form_factors": "it solves with NumPy"}


@pytest.mark.parametrize("name", list(_CONCRETE_ONLY))
def test_fits_and_data_sets_refuse_tracers_by_name(name):
    instead = _INSTEAD.get(name, "it runs its own compiled optimisation loop .*: call it outside jit")
    with pytest.raises(ValueError, match=rf"^{name} cannot be traced \(inside jax.jit, jax.vmap or jax.grad\); {instead}"):
        jax.jit(_CONCRETE_ONLY[name])(1.0)


def test_roads_and_the_controller_refuse_tracers_in_their_numbers():
    with pytest.raises(ValueError, match=r"iso8608_variance cannot be traced .*integrate jaxsbw.iso8608_psd"):
        jax.jit(lambda w: jnp.asarray(jaxsbw.iso8608_variance("C", waviness=w)))(2.0)
    with pytest.raises(ValueError, match=r"RoadFeelController's dt and cutoff_hz cannot be traced .*Python numbers"):
        jax.jit(lambda d: jaxsbw.RoadFeelController(NET, dt=d).gain)(0.001)
    # Concretely, as before.
    assert jaxsbw.iso8608_variance("C") > 0 and float(jaxsbw.RoadFeelController(NET, dt=0.001).gain) > 0


@pytest.mark.slow  # compiles a derivative of the loop of its own
def test_eager_grad_cost_times_the_three_ways():
    """The script behind docs/engine.md's eager-grad figures, at a tiny size."""
    results = load_experiment("eager_vmap_cost").grad_cost(t1=0.01, reps=1)
    assert set(results) == {"eager grad", "jit(grad)", "grad(jit)"}
    assert all(first > 0 and 0 < fastest <= median for first, fastest, median in results.values())
