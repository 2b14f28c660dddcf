"""JAX transformations around `simulate`: derivatives under vmap, validation, tracing, doors.

The derivative matrix takes {grad, jacfwd, jacrev} x {vmap outside, vmap inside, none} of a
scalar loss of one scenario with respect to four kinds of input (a loop parameter, a factor of
Eq. (48), a road-feel network weight, a sampled steering trace) and compares each with
central differences of the loss, computed without any transformation.
"""

import functools
import pathlib
import re
import tempfile
import types

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxsbw

T1 = 0.02  # s: twenty controller periods, enough for every derivative to be nonzero
P = jaxsbw.paper_params("dry")
NET = jaxsbw.RoadFeelMLP(key=jax.random.PRNGKey(0), in_std=[0.5, 0.02, 5.0], out_std=2.0)
STEER = 0.05 * np.sin(2 * np.pi * 2.0 * np.arange(int(round(T1 / P.ctrl_period)) + 1) * P.ctrl_period)


def _loss_of(kind):
    """A scalar loss of one scenario and the scalar input `theta` it is differentiated by."""

    def loss(traj):
        return jnp.mean(traj.feedback_torque**2) + jnp.mean(traj.delta_fw**2) * 1e4

    if kind == "V":  # a parameter of the time loop
        return lambda th: loss(jaxsbw.simulate(P.replace(V=th), t1=T1)), np.array([10.0, 20.0])
    if kind == "k2":  # a stiffness, changed as eqx users do
        return (lambda th: loss(jaxsbw.simulate(eqx.tree_at(lambda q: q.k2, P, th), t1=T1)),
                np.array([15000.0, 8000.0]))
    if kind == "a":  # a factor of Eq. (48), outside the loop
        return lambda th: loss(jaxsbw.simulate(P.replace(a=th), t1=T1)), np.array([5.0, 2.0])
    if kind == "weight":  # one weight of a road-feel network
        def f(th):
            net = eqx.tree_at(lambda n: n.b2, NET, th)
            return loss(jaxsbw.simulate(P, t1=T1, road_feel=net))
        return f, np.array([0.3, -0.2])
    if kind == "trace":  # the amplitude of a sampled steering trace
        return lambda th: loss(jaxsbw.simulate(P, t1=T1, steering=th * STEER)), np.array([1.0, 2.0])
    raise AssertionError(kind)


def _central(f, thetas, rel=1e-5):
    out = []
    for th in thetas:
        h = rel * max(abs(th), 1.0)
        out.append((float(f(th + h)) - float(f(th - h))) / (2 * h))
    return np.array(out)


def _derivative(transform, where, f, thetas):
    d = dict(grad=jax.grad, jacfwd=jax.jacfwd, jacrev=jax.jacrev)[transform]
    thetas = jnp.asarray(thetas)
    if where == "none":
        return np.array([float(d(f)(th)) for th in thetas])
    if where == "outside":  # vmap(grad(f))
        return np.asarray(jax.vmap(d(f))(thetas))
    # vmap inside: the derivative of a batch loss (grad) or the batch's Jacobian (diagonal)
    if transform == "grad":
        return np.asarray(jax.grad(lambda z: jnp.sum(jax.vmap(f)(z)))(thetas))
    J = np.asarray(d(jax.vmap(f))(thetas))
    assert J.shape == (2, 2)
    np.testing.assert_allclose(J - np.diag(np.diag(J)), 0.0, atol=1e-12 * np.abs(J).max())
    return np.diag(J)


@functools.cache
def _reference(kind):
    f, thetas = _loss_of(kind)
    return _central(f, thetas)


# The case users hit first (a vmapped batch loss under jax.grad) by default; the rest of the
# 3 x 3 x 5 matrix is `-m slow` (each case compiles a derivative of the loop: 10-50 s each on
# the shared 2-core machine).
_DEFAULT = {("grad", "inside", "V")}
_CASES = [
    pytest.param(t, w, k, marks=() if (t, w, k) in _DEFAULT else pytest.mark.slow, id=f"{t}-{w}-{k}")
    for t in ("grad", "jacfwd", "jacrev")
    for w in ("outside", "inside", "none")
    for k in ("V", "k2", "a", "weight", "trace")
]


@pytest.mark.parametrize("transform,where,kind", _CASES)
def test_derivative_matrix(transform, where, kind):
    f, thetas = _loss_of(kind)
    got = _derivative(transform, where, f, thetas)
    ref = _reference(kind)
    assert np.all(np.abs(ref) > 1e-8), ref  # a derivative that is there to be checked
    np.testing.assert_allclose(got, ref, rtol=2e-5)


@pytest.mark.slow
def test_grad_of_vmapped_batch_loss_with_a_shared_leaf_broadcast():
    """A Params stacked from scenarios, one leaf (V) batched and the others shared."""
    base = jax.tree.map(lambda x: jnp.broadcast_to(x, (2,)), P)

    def batch_loss(V, kd):
        q = eqx.tree_at(lambda q: (q.V, q.ctrl_kd), base, (V, jnp.broadcast_to(kd, (2,))))
        return jnp.sum(jax.vmap(lambda s: jnp.mean(jaxsbw.simulate(s, t1=T1).feedback_torque**2))(q))

    V, kd = jnp.array([10.0, 20.0]), jnp.asarray(300.0)
    gV, gkd = jax.grad(batch_loss, argnums=(0, 1))(V, kd)
    h = 1e-4
    for i in range(2):
        e = np.zeros(2)
        e[i] = h * 10
        np.testing.assert_allclose(gV[i], (batch_loss(V + e, kd) - batch_loss(V - e, kd)) / (2 * h * 10), rtol=1e-5)
    np.testing.assert_allclose(gkd, (batch_loss(V, kd + h * 300) - batch_loss(V, kd - h * 300)) / (2 * h * 300),
                               rtol=1e-5)


@pytest.mark.slow
def test_hessian_of_a_loop_parameter():
    f, thetas = _loss_of("V")
    g = jax.grad(f)
    h = 1e-4 * 10
    ref = (float(g(thetas[0] + h)) - float(g(thetas[0] - h))) / (2 * h)
    np.testing.assert_allclose(float(jax.hessian(f)(thetas[0])), ref, rtol=1e-4)
    np.testing.assert_allclose(np.asarray(jax.vmap(jax.hessian(f))(jnp.asarray(thetas)))[0], ref, rtol=1e-4)
    # Reverse over reverse, alone and through a vmapped batch loss, gives the same.
    np.testing.assert_allclose(float(jax.jacrev(jax.jacrev(f))(thetas[0])), ref, rtol=1e-4)
    H = np.asarray(jax.jacrev(jax.grad(lambda z: jnp.sum(jax.vmap(f)(z))))(jnp.asarray(thetas)))
    np.testing.assert_allclose(H[0, 0], ref, rtol=1e-4)
    np.testing.assert_allclose([H[0, 1], H[1, 0]], 0.0, atol=1e-12 * abs(ref))


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["k2", "a", "weight", "trace"])
def test_hessian_of_a_vmapped_batch_loss(kind):
    """The Hessian of a batch loss (forward over reverse through a vmap) for the other kinds of
    input: diagonal, each entry the central difference of the (checked) gradient."""
    f, thetas = _loss_of(kind)
    g = jax.grad(f)
    H = np.asarray(jax.hessian(lambda z: jnp.sum(jax.vmap(f)(z)))(jnp.asarray(thetas)))
    ref = []
    for th in thetas:
        h = 1e-4 * max(abs(th), 1.0)
        ref.append((float(g(th + h)) - float(g(th - h))) / (2 * h))
    # A curvature that is there to be checked, in the input's own scale (k2 is 1e4 N/m).
    assert all(abs(r) * th**2 > 1e-7 * abs(float(f(th))) for r, th in zip(ref, thetas)), ref
    np.testing.assert_allclose(H - np.diag(np.diag(H)), 0.0, atol=1e-12 * np.abs(H).max())
    np.testing.assert_allclose(np.diag(H), ref, rtol=1e-4)


# --- One validation, eager, jitted and vmapped -------------------------------------------------

NEGATED = jax.tree.map(lambda x: -x, P)  # every mass, stiffness and inertia negative, no __check_init__
FIRST_BAD = r"parameter Gmr=-0.007367 is not allowed; it must be finite and > 0 \(m\)"


def test_params_built_without_init_are_checked_eager_and_jitted_alike():
    with pytest.raises(ValueError, match="^" + FIRST_BAD):
        jaxsbw.simulate(NEGATED, t1=0.01, throw=False)
    with pytest.raises(ValueError, match=r"^parameter V=-3.0 is not allowed; it must be finite and >= 1 \(m/s\)"):
        jaxsbw.simulate(eqx.tree_at(lambda q: q.V, P, -3.0), t1=0.01)
    # Inside the user's jit the same check runs when the program runs; eqx.filter_jit reports it
    # briefly, plain jax.jit inside a longer runtime error.
    with pytest.raises(eqx.EquinoxRuntimeError, match=FIRST_BAD):
        eqx.filter_jit(lambda q: jaxsbw.simulate(q, t1=0.01, throw=False).status)(NEGATED)
    with pytest.raises(Exception, match=FIRST_BAD):
        jax.block_until_ready(jax.jit(lambda q: jaxsbw.simulate(q, t1=0.01, throw=False).status)(NEGATED))


@pytest.mark.slow
def test_eager_vmap_raises_the_documented_error_with_the_batch_index():
    f = jax.vmap(lambda V: jaxsbw.simulate(P.replace(V=V), t1=0.01).status)
    np.testing.assert_array_equal(f(jnp.array([10.0, 20.0])), [0, 0])
    with pytest.raises(ValueError, match=r"^parameter V=-3 \(at batch index \[2\]\) is not allowed; it must be "
                                         r"finite and >= 1 \(m/s\)"):
        f(jnp.array([10.0, 20.0, -3.0]))
    with pytest.raises(eqx.EquinoxRuntimeError, match=r"parameter V=0 \(at batch index \[1\]\)"):
        eqx.filter_jit(f)(jnp.array([10.0, 0.0, -3.0]))


def test_the_in_graph_check_of_a_trace_names_the_sample_and_the_batch_index():
    """The check `simulate` runs on traced traces, alone (cheap), under jit and vmap; the
    batch index under nested vmaps is test_params.py's (the same code)."""
    from jaxsbw._model.params import InputMessages, check_params_in_graph

    @eqx.filter_jit
    @jax.vmap
    def checked(steering, road):  # one scenario's traces, as simulate passes them: (1, samples)
        traces = (("steering", steering[None]), ("road", road[None]))
        return check_params_in_graph(P, (), traces, single=True)[1][0][1][0]

    good = jnp.zeros((3, 5))
    np.testing.assert_array_equal(checked(good, good), good)
    message = r"steering\[3\]=inf \(at batch index \[1\]\) is not allowed; every sample of the steering trace must be finite"
    with pytest.raises(eqx.EquinoxRuntimeError, match=message):
        checked(good.at[1, 3].set(jnp.inf).at[2, 0].set(jnp.nan), good)
    assert re.fullmatch(message, InputMessages.last)  # the line simulate raises as the ValueError
    with pytest.raises(eqx.EquinoxRuntimeError, match=r"road\[4\]=-inf \(at batch index \[2\]\) is not allowed"):
        checked(good, good.at[2, 4].set(-jnp.inf))


def test_the_readme_error_paragraph_says_what_the_code_raises():
    text = " ".join(open(pathlib.Path(__file__).parents[1] / "README.md").read().split())
    # The message of an eager vmap (test_params.py and the slow test below raise it) ...
    assert ('"parameter V=-3 (at batch index [2]) is not allowed; it must be finite and >= 1 (m/s)"' in text)
    # ... and the advice for the user's own jit, which equinox's runtime error needs.
    assert "wrap it with `eqx.filter_jit`" in text and "plain `jax.jit` buries the same message" in text


@pytest.mark.slow
def test_a_nan_in_a_traced_trace_names_the_input_sample_and_batch_index():
    good = np.asarray(STEER)
    bad = good.copy()
    bad[7] = np.inf
    f = jax.vmap(lambda s: jaxsbw.simulate(P, t1=T1, steering=s).status)
    with pytest.raises(ValueError, match=r"^steering\[7\]=inf \(at batch index \[1\]\) is not allowed; every "
                                         "sample of the steering trace must be finite"):
        f(jnp.stack([good, bad]))
    bad[3] = np.nan
    with pytest.raises(eqx.EquinoxRuntimeError, match=r"steering\[3\]=nan is not allowed"):
        eqx.filter_jit(lambda s: jaxsbw.simulate(P, t1=T1, steering=s).status)(bad)


@pytest.mark.slow
def test_a_failed_simulation_under_jit_names_the_reason_and_the_scenario():
    p = jaxsbw.paper_params("dry", ctrl_ki=0.0, ctrl_kd=-300.0)
    f = jax.vmap(lambda kp: jaxsbw.simulate(p.replace(ctrl_kp=kp), t1=30.0, dt=0.01).status)
    with pytest.raises(jaxsbw.SimulationError, match=r"^simulation failed for batch index \[1\]: the loop diverged"):
        f(jnp.array([1.2e4, -2.5e4]))
    with pytest.raises(eqx.EquinoxRuntimeError, match=r"simulation failed for batch index \[1\]: the loop diverged"):
        eqx.filter_jit(f)(jnp.array([1.2e4, -2.5e4]))
    # throw=False reports it in the status, jitted or not.
    g = jax.jit(jax.vmap(lambda kp: jaxsbw.simulate(p.replace(ctrl_kp=kp), t1=30.0, dt=0.01, throw=False).ok))
    np.testing.assert_array_equal(g(jnp.array([1.2e4, -2.5e4])), [True, False])


@pytest.mark.slow  # compiles its own batched program; test_params.py's traced-range test takes the path by default
def test_eager_vmap_runs_one_batched_program_equal_to_single_calls():
    from jaxsbw._simulation import eager_vmap

    before = eager_vmap.calls
    traj = jax.vmap(lambda v: jaxsbw.simulate(P.replace(V=v), t1=0.01))(jnp.array([10.0, 20.0]))
    # One cached jit(vmap) program ran on the batch's arrays (not JAX's batching of the call).
    assert eager_vmap.calls == before + 1
    for i, v in enumerate([10.0, 20.0]):
        one = jaxsbw.simulate(P.replace(V=v), t1=0.01)
        for name in ("t", "feedback_torque", "delta_fw", "tau_e", "state", "limits.abc"):
            got = functools.reduce(getattr, name.split("."), traj)[i]
            want = functools.reduce(getattr, name.split("."), one)
            np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-13 * np.abs(want).max(), err_msg=name)
        for name in ("status", "num_steps"):
            np.testing.assert_array_equal(getattr(traj, name)[i], getattr(one, name), err_msg=name)
    np.testing.assert_array_equal(traj.limits.params.V, [10.0, 20.0])  # the caller's parameters ride along
    assert traj.ok.tolist() == [True, True] and traj.warnings == [(), ()]
    # A road-feel law closed over the batch (directly, or a closure deeper) cannot be built
    # apart from the vmap: JAX batches the call, with the same result as under jit.
    def law_of(s, deeper):
        inner = lambda x: 10.0 * s * x[1]  # noqa: E731
        return (lambda x: inner(x)) if deeper else inner

    for deeper in (False, True):
        f = lambda v, s: jaxsbw.simulate(P.replace(V=v), t1=0.01, road_feel=law_of(s, deeper)).road_feel_current  # noqa: E731
        args = jnp.array([10.0, 20.0]), jnp.array([1.0, 2.0])
        np.testing.assert_allclose(jax.vmap(f)(*args), jax.jit(jax.vmap(f))(*args), rtol=1e-12, atol=1e-15)


def test_the_eager_vmap_path_is_taken_only_inside_a_plain_eager_vmap():
    """Under jit, grad, nested vmap or a vmap inside grad, JAX's own transformations run."""
    from jaxsbw._simulation.eager_vmap import _batch_trace

    seen = []

    def probe(x):
        seen.append(_batch_trace([x, jnp.ones(())]) is not None)
        return x

    x = jnp.array([1.0, 2.0])
    jax.vmap(probe)(x)
    jax.jit(jax.vmap(probe))(x)
    jax.vmap(jax.vmap(probe))(x[None])
    jax.grad(lambda z: jnp.sum(jax.vmap(probe)(z)))(x)
    jax.vmap(jax.grad(probe))(x)
    jax.vmap(probe, axis_name="i")(x)  # a named axis, which a collective in a road-feel law may use
    assert seen == [True, False, False, False, False, False]


# --- Shapes and types at the door --------------------------------------------------------------


def test_shapes_and_types_are_checked_in_the_users_terms():
    with pytest.raises(ValueError, match=r"params holds several scenarios .*use jaxsbw.simulate_batch .* or jax.vmap"):
        jaxsbw.simulate(jaxsbw.stack_params([P, P]), t1=0.01)
    with pytest.raises(ValueError, match=r"parameter V has shape \(2,\); this Params holds one scenario .*"
                                         r"simulate_batch.*jax.vmap"):
        P.replace(V=jnp.array([10.0, 20.0]))
    with pytest.raises(ValueError, match=r"parameter V='12' is not allowed; it must be a number \(m/s\), not text"):
        P.replace(V="12")
    with pytest.raises(ValueError, match=r"parameter V=True is not allowed; it must be a number \(m/s\), not a bool"):
        P.replace(V=True)
    with pytest.raises(ValueError, match=r"parameter k2=.*not a boolean"):
        jaxsbw.paper_params("dry", k2=np.array(False))
    with pytest.raises(ValueError, match=r"road_feel returns \(3,\) for one input of shape \(3,\); it must return "
                                         r"one current \(A\), a scalar"):
        jaxsbw.simulate(P, t1=0.01, road_feel=lambda x: 2.0 * x)
    # A concrete scalar array is its number; a traced t1 is refused with the reason.
    assert jaxsbw.simulate(P, t1=jnp.array(0.01)).t.shape == (11,)
    with pytest.raises(ValueError, match=r"t1 cannot be traced .*it fixes the number of output samples"):
        jax.jit(lambda t: jaxsbw.simulate(P, t1=t).t)(0.01)


# --- Every public function jit-safe or refusing tracers -----------------------------------------


def test_public_functions_under_jit_work_or_say_what_to_use():
    status = jax.jit(lambda V: jaxsbw.simulate_surfaces(t1=0.01, V=V).status)(12.0)  # throw=True by default
    np.testing.assert_array_equal(status, [0, 0, 0])
    assert bool(jax.jit(lambda V: jaxsbw.simulate(P.replace(V=V), t1=0.01).ok)(12.0))
    with pytest.raises(ValueError, match=r"scale_factors\(params\) cannot be traced .*; use jaxsbw.ScaleFactors.in_effect"):
        jax.jit(lambda q: jnp.asarray(jaxsbw.scale_factors(q)))(P)
    with pytest.raises(ValueError, match=r"iso8608_road's V cannot be traced .*pass it to simulate\(..., road=\)"):
        jax.jit(lambda V: jnp.asarray(jaxsbw.iso8608_road("C", V=V, t1=0.1)))(10.0)
    with pytest.raises(ValueError, match=r"Trajectory.message cannot be traced .*use Trajectory.ok"):
        jax.jit(lambda V: jnp.asarray(len(jaxsbw.simulate(P.replace(V=V), t1=0.01).message)))(12.0)


_UNDER_JIT = {  # each a function of a traced scalar v: what it returns, or the start of its refusal
    "add_scale_factors": (lambda v: jaxsbw.add_scale_factors(jnp.full((2, 3), v), P.replace(a=v))[:, 3], None),
    "add_scale_factors(surface)": (lambda v: jaxsbw.add_scale_factors(jnp.full((2, 3), v), "wet")[:, 3], None),
    "iso8608_psd": (lambda v: jaxsbw.iso8608_psd(0.01 * v, "C"), None),
    "scale_factors": (lambda v: jnp.asarray(jaxsbw.scale_factors(P.replace(V=v))), None),  # (a, b, c) concrete
    "fit_normalisation": (lambda v: jaxsbw.fit_normalisation(jnp.ones((4, 3)) * v, jnp.arange(4.0))["out_std"],
                          r"fit_normalisation cannot be traced .*concrete training data"),
    "resample": (lambda v: jaxsbw.resample(np.linspace(0, 0.01, 11), jnp.ones(11) * v, 0.01, P.ctrl_period),
                 r"resample cannot be traced .*before jit"),
    "step_response_metrics": (lambda v: jaxsbw.step_response_metrics(
        types.SimpleNamespace(t=jnp.arange(3.0) * v, delta_sw=jnp.ones(3), yaw_rate=jnp.ones(3))),
        r"step_response_metrics cannot be traced .*the trajectory the jitted call returns"),
    "weave_params": (lambda v: jaxsbw.weave_params("dry", ay_peak=v).V,
                     r"weave_params's ay_peak cannot be traced .*pass a Python number"),
    "simulate_factors": (lambda v: jaxsbw.simulate_factors(jnp.ones((3, 3)) * v, t1=0.01).status,
                         r"simulate_factors cannot be traced .*make_fit_loss"),
    "fit_loss": (lambda v: jaxsbw.fit_loss(jnp.ones((3, 3)) * v, "feel", t1=0.01),
                 r"make_fit_loss \(and fit_loss\) cannot be traced .*build the loss outside jit"),
    "Trajectory.warnings": (lambda v: jnp.asarray(len(jaxsbw.simulate(P.replace(V=v), t1=0.01).warnings)),
                            r"Trajectory.warnings cannot be traced .*the trajectory the jitted call returns"),
}


@pytest.mark.parametrize("name", list(_UNDER_JIT))
def test_public_functions_under_jit_are_jit_safe_or_refuse_tracers_by_name(name):
    f, refusal = _UNDER_JIT[name]
    if refusal is None:
        assert np.all(np.isfinite(np.asarray(jax.jit(f)(12.0))))
    else:
        with pytest.raises(ValueError, match=refusal):
            jax.jit(f)(12.0)


@pytest.mark.slow
def test_gradient_through_a_sweep_with_respect_to_a_network():
    def loss(b2):
        net = eqx.tree_at(lambda n: n.b2, NET, b2)
        r = jaxsbw.sweep(P, t1=T1, grid={"V": [10.0, 20.0]}, metrics=["rms_feedback_torque"], road_feel=net)
        return jnp.sum(r.metrics["rms_feedback_torque"] ** 2)

    h = 1e-4
    np.testing.assert_allclose(float(jax.grad(loss)(0.3)), (float(loss(0.3 + h)) - float(loss(0.3 - h))) / (2 * h),
                               rtol=1e-5)
    # SweepResult.ok is a JAX array when traced.
    ok = jax.jit(lambda b2: jaxsbw.sweep(P, t1=T1, grid={"V": [10.0, 20.0]}, metrics=["rms_feedback_torque"],
                                         road_feel=eqx.tree_at(lambda n: n.b2, NET, b2)).ok)
    np.testing.assert_array_equal(ok(0.3), [True, True])


_FLOAT64_ONLY = dict(frequency_response=lambda: jaxsbw.frequency_response(P, 1.0),
                     actuator_state_space=lambda: jaxsbw.actuator_state_space(P),
                     bicycle_state_space=lambda: jaxsbw.bicycle_state_space(P),
                     quarter_car_state_space=lambda: jaxsbw.quarter_car_state_space(P),
                     steady_state_handling=lambda: jaxsbw.steady_state_handling(P),
                     RoadFeelMLP=lambda: jaxsbw.RoadFeelMLP(key=jax.random.PRNGKey(0)),
                     # The model's pointwise functions of a Params, which the engine calls too.
                     actuator_vector_field=lambda: jaxsbw.actuator_vector_field(jnp.zeros(7), jnp.zeros(2), P),
                     actuator_energy=lambda: jaxsbw.actuator_energy(jnp.zeros(7), P),
                     bicycle_vector_field=lambda: jaxsbw.bicycle_vector_field(jnp.zeros(2), 0.01, P),
                     axle_loads=lambda: jaxsbw.axle_loads(P),
                     quarter_car_vector_field=lambda: jaxsbw.quarter_car_vector_field(jnp.zeros(4), jnp.zeros(2), P),
                     eq48_current=lambda: jaxsbw.eq48_current(0.1, 0.01, 1.0, P))


@pytest.mark.parametrize("call", list(_FLOAT64_ONLY))
def test_float32_after_import_is_refused(call):
    fns = _FLOAT64_ONLY
    jax.config.update("jax_enable_x64", False)
    try:
        with pytest.raises(RuntimeError, match="jax_enable_x64"):
            fns[call]()
    finally:
        jax.config.update("jax_enable_x64", True)


def test_sweep_result_load_is_the_inverse_of_save():
    r = jaxsbw.sweep(P, t1=0.05, grid={"V": [10.0, 20.0], "w_amp": [0.009, 0.02]}, metrics=["peak_tau_e", "peak_x2"],
                     keep_trajectories=True)
    r = eqx.tree_at(lambda r: r.status, r, np.array([0, 3, 0, 0], np.int32))  # a failed row goes through too
    with tempfile.TemporaryDirectory() as d:
        r.save(f"{d}/out")
        back = jaxsbw.SweepResult.load(f"{d}/out")
        assert jaxsbw.SweepResult.load(f"{d}/out/sweep.npz").metric_specs == r.metric_specs
        with pytest.raises(ValueError, match="path=.* is not allowed"):
            jaxsbw.SweepResult.load(f"{d}/out/sweep.csv")
    assert back.metric_specs == r.metric_specs and back.t1 == r.t1 and back.dt == r.dt
    assert back.base_description == r.base_description
    for k in r.params:
        np.testing.assert_array_equal(back.params[k], r.params[k])
    for k in r.metrics:
        np.testing.assert_array_equal(back.metrics[k], r.metrics[k])
    for k in r.trajectories:
        np.testing.assert_array_equal(back.trajectories[k], r.trajectories[k])
    np.testing.assert_array_equal(back.status, r.status)
    # SweepResult.ok of a traced result is a JAX array (inside jit), the concrete one's NumPy.
    ok = jax.jit(lambda status: eqx.tree_at(lambda x: x.status, r, status).ok)(jnp.asarray(r.status))
    np.testing.assert_array_equal(ok, [True, False, True, True])
    np.testing.assert_array_equal(r.ok, [True, False, True, True])
    for what, read in (("reasons", lambda x: x.reasons), ("failures", lambda x: x.failures()),
                       ("save", lambda x: x.save(tempfile.mkdtemp()))):
        with pytest.raises(ValueError, match=rf"SweepResult.{what} cannot be traced .*; "):
            jax.jit(lambda status: read(eqx.tree_at(lambda x: x.status, r, status)))(jnp.asarray(r.status))
    assert back.reasons == r.reasons and back.units() == r.units()
