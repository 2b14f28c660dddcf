"""Bad input gets a ValueError that names the parameter, its value and what is allowed."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxsbw


def test_unknown_surface():
    with pytest.raises(ValueError, match=r"surface='snow'.*dry.*wet.*icy"):
        jaxsbw.paper_params("snow")


def test_unknown_override():
    with pytest.raises(ValueError, match=r"unknown parameter 'mass'.*allowed names"):
        jaxsbw.paper_params("dry", mass=1300.0)


@pytest.mark.parametrize(
    "name, value",
    [
        ("m", -1.0),  # mass
        ("m2", 0.0),
        ("Jt", 0.0),  # inertia
        ("Iz", -5.0),
        ("Ctr", -1e-5),  # compliance
        ("Cwm", 0.0),
        ("k2", 0.0),  # stiffness
        ("Caf", -1.0),
        ("V", 0.0),  # speed
        ("Lwa", 0.0),  # inductance
        ("Rwa", -0.1),  # resistance
    ],
)
def test_non_positive_physical_parameter(name, value):
    with pytest.raises(ValueError, match=rf"parameter {name}={value!r} .*>=? [01]"):
        jaxsbw.paper_params("dry", **{name: value})


@pytest.mark.parametrize("name", ["Br", "tp", "b1"])
def test_negative_damping_or_trail(name):
    with pytest.raises(ValueError, match=rf"parameter {name}=-1.0 .*>= 0"):
        jaxsbw.paper_params("dry", **{name: -1.0})
    jaxsbw.paper_params("dry", **{name: 0.0})  # zero is admissible


@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf])
def test_non_finite_values(value):
    with pytest.raises(ValueError, match=r"parameter a=.*finite"):
        jaxsbw.paper_params("dry", a=value)


def test_replace_validates_too():
    p = jaxsbw.paper_params("dry")
    with pytest.raises(ValueError, match=r"parameter V=-3.0"):
        p.replace(V=-3.0)
    with pytest.raises(ValueError, match=r"unknown parameter 'speed'"):
        p.replace(speed=3.0)


def test_bad_structure_choice():
    with pytest.raises(ValueError, match=r"steer_input='zigzag'.*sine"):
        jaxsbw.paper_params("dry", steer_input="zigzag")


@pytest.mark.parametrize(
    "kwargs, pattern",
    [
        (dict(t1=0.0), r"t1=0.0 .*> 0"),
        (dict(t1=-1.0), r"t1=-1.0 .*> 0"),
        (dict(t1=math.nan), r"t1=nan"),
        (dict(t1=1.0, dt=0.0), r"dt=0.0 .*> 0"),
        (dict(t1=1.0, dt=-1e-3), r"dt=-0.001"),
        (dict(t1=1.0, dt=2.0), r"dt=2.0 .*<= t1"),
        (dict(t1="10"), r"t1='10'"),
        (dict(t1=1.0, integrator="rk4"), r"integrator='rk4'"),
        (dict(t1=1.0, dt=0.0025), r"dt=0.0025 is not allowed with ctrl_period=0.001"),
        (dict(t1=1.0, road_feel=3.0), r"road_feel=3.0"),
    ],
)
def test_bad_simulation_options(kwargs, pattern):
    with pytest.raises(ValueError, match=pattern):
        jaxsbw.simulate(jaxsbw.paper_params("dry"), **kwargs)


def test_simulate_surfaces_validates_overrides():
    with pytest.raises(ValueError, match=r"parameter k2=-1.0"):
        jaxsbw.simulate_surfaces(t1=1.0, k2=-1.0)


def test_params_are_float64_pytree_leaves():
    p = jaxsbw.paper_params("dry")
    leaves = jax.tree.leaves(p)
    # Every described field is a leaf but the controller's period, which fixes the number of
    # steps and is therefore static (known inside jit, vmap and grad).
    assert len(leaves) == len(jaxsbw.Params.describe()) - 1
    assert jaxsbw.Params.describe()["ctrl_period"]["unit"] == "s"
    assert all(leaf.dtype == jnp.float64 for leaf in leaves)
    assert jaxsbw.Params.describe()["Ctr"]["unit"] == "rad/(N m)"


def test_float32_is_refused():
    jax.config.update("jax_enable_x64", False)
    try:
        with pytest.raises(RuntimeError, match="jax_enable_x64"):
            jaxsbw.paper_params("dry")
    finally:
        jax.config.update("jax_enable_x64", True)


def test_traced_parameter_out_of_range_raises_under_jit_and_vmap():
    def peak(V):
        return jnp.max(jnp.abs(jaxsbw.simulate(jaxsbw.paper_params("dry").replace(V=V), t1=0.05).tau_e))

    assert float(jax.jit(peak)(12.0)) > 0
    with pytest.raises(Exception, match=r"parameter V=-1 is not allowed; it must be finite and >= 1 \(m/s\)"):
        jax.block_until_ready(jax.jit(peak)(-1.0))
    # Under vmap the message names the first failing element of the batch; run eagerly (the
    # check runs inside the compiled function) it is the documented ValueError.
    with pytest.raises(ValueError, match=r"^parameter V=0 \(at batch index \[1\]\) is not allowed; it must be finite and >= 1 \(m/s\)\n"):
        jax.vmap(peak)(jnp.array([10.0, 0.0, 20.0, -3.0]))
    # Good values through the same program: one batched call (the cached jit(vmap) program of
    # _simulation/eager_vmap.py, which the refusal above compiled), equal to the jitted one's.
    from jaxsbw._simulation import eager_vmap

    calls, speeds = eager_vmap.calls, [10.0, 15.0, 20.0, 25.0]
    np.testing.assert_allclose(jax.vmap(peak)(jnp.array(speeds)), [jax.jit(peak)(v) for v in speeds], rtol=1e-12)
    assert eager_vmap.calls == calls + 1


def test_traced_check_batch_index_under_nested_vmap_jit_and_grad():
    # The check itself, on a cheap function: nested vmaps count the flattened batch row-major.
    from jaxsbw._model.params import check_params_in_graph

    def k2(value):
        p = jaxsbw.paper_params("dry").replace(k2=value)
        p = jax.tree.map(lambda x: jnp.asarray(x)[None], p)
        return check_params_in_graph(p, ("k2",), single=True)[0].k2[0] ** 2

    assert float(jax.jit(k2)(3.0)) == 9.0
    np.testing.assert_array_equal(jax.vmap(jax.grad(k2))(jnp.array([1.0, 2.0])), [2.0, 4.0])
    with pytest.raises(Exception, match=r"parameter k2=-1 is not allowed; it must be finite and > 0 \(N/m\)\n") as info:
        jax.block_until_ready(jax.jit(k2)(-1.0))
    assert "batch index" not in str(info.value)  # not batched: no index to give
    with pytest.raises(Exception, match=r"k2=-5 \(at batch index \[4\]\)"):
        jax.block_until_ready(jax.vmap(jax.vmap(k2))(jnp.array([[1.0, 2.0, 3.0], [4.0, -5.0, np.nan]])))
    with pytest.raises(Exception, match=r"k2=0 \(at batch index \[0\]\)"):
        jax.block_until_ready(jax.jit(jax.vmap(jax.grad(k2)))(jnp.array([0.0, 1.0])))


@pytest.mark.parametrize("value", [0.0, -1e-3, math.nan, math.inf])
def test_controller_period_is_validated(value):
    with pytest.raises(ValueError, match=rf"parameter ctrl_period={value!r} is not allowed; it must be finite and > 0 \(s\)"):
        jaxsbw.paper_params("dry", ctrl_period=value)


def test_controller_period_is_static_and_known_under_jit():
    p = jaxsbw.paper_params("dry", ctrl_period=2e-3)
    assert p.ctrl_period == 2e-3 and isinstance(p.ctrl_period, float)
    # Under jit the leaves are traced and the period is not: the grid still follows it.
    n = jax.jit(lambda q: jaxsbw.simulate(q, t1=0.1).t)(p).shape[0]
    assert n == 51


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(mu=3.0), r"parameter mu=3.0 is not allowed; it must be finite and in \[0.05, 2.0\] \(-\)"),
        (dict(mu=0.01), r"parameter mu=0.01 is not allowed; it must be finite and in \[0.05, 2.0\]"),
        (dict(V=0.01), r"parameter V=0.01 is not allowed; it must be finite and >= 1 \(m/s\)"),
        (dict(k2="abc"), r"parameter k2='abc' is not allowed; it must be a number \(N/m\)"),
        (dict(VV=20.0), r"unknown parameter 'VV'; did you mean 'V'\?"),
        (dict(k_2=1.0), r"unknown parameter 'k_2'; did you mean 'k2'\?"),
    ],
)
def test_values_outside_the_model_are_refused_naming_the_parameter(kwargs, message):
    with pytest.raises(ValueError, match=message) as info:
        jaxsbw.paper_params("dry", **kwargs)
    assert "\n" not in str(info.value)
    # replace() refuses them the same way.
    with pytest.raises(ValueError, match=message):
        jaxsbw.paper_params("dry").replace(**kwargs)
    # The bounds themselves are allowed.
    jaxsbw.paper_params("icy", mu=0.05, V=1.0)
    jaxsbw.paper_params("dry", mu=2.0)


@pytest.mark.parametrize(
    "t1, dt, ctrl_period, message",
    [
        (1.0005, None, 1e-3, r"t1=1.0005 is not allowed with the controller's period ctrl_period=0.001; .* e.g. 1 or 1.001"),
        (1.005, 0.01, 1e-3, r"t1=1.005 is not allowed with dt=0.01; .* e.g. 1 or 1.01"),
        (1.0, None, 0.0015, r"t1=1.0 is not allowed with the controller's period ctrl_period=0.0015; .* 0.999 or 1.0005"),
    ],
)
def test_t1_off_the_grid_is_refused_not_rounded(t1, dt, ctrl_period, message):
    params = jaxsbw.paper_params("dry", ctrl_period=ctrl_period)
    with pytest.raises(ValueError, match=message):
        jaxsbw.simulate(params, t1=t1, dt=dt)


def test_sweep_and_frequency_response_check_traced_parameters_in_the_graph():
    # A gradient through a sweep or a frequency response traces the parameters themselves: the
    # range check runs in the graph as simulate's does, naming the value and the scenario,
    # before any program of the sweep is compiled. (The fitting entry points simulate through
    # simulate, which checks.)
    base = jaxsbw.paper_params("dry")

    def sweep_loss(V):
        return jnp.sum(jaxsbw.sweep(base, samples={"V": V}, t1=0.05, progress=False).metrics["peak_tau_e"])

    with pytest.raises(ValueError, match=r"^parameter V=-2 \(at batch index \[1\]\) is not allowed; it must be "
                                         r"finite and >= 1 \(m/s\)"):
        jax.grad(sweep_loss)(jnp.array([10.0, -2.0]))

    def gain(k2):
        return jnp.abs(jaxsbw.frequency_response(base.replace(k2=k2), [1.0], input="w", outputs=["x2"])["x2"]).sum()

    with pytest.raises(ValueError, match=r"^parameter k2=-5 is not allowed; it must be finite and > 0 \(N/m\)"):
        jax.grad(gain)(-5.0)


def test_the_cache_of_eager_programs_is_bounded():
    # A new static leaf on every call (a fresh lambda as the law) compiles on every call; the
    # cache of eager programs (jaxsbw/_simulation/eager_vmap.py) keeps the newest, not all.
    from jaxsbw._simulation import eager_vmap

    saved = dict(eager_vmap._PROGRAMS)
    try:
        for i in range(eager_vmap._MAX_PROGRAMS + 10):
            eager_vmap._remember(("a test's key", i), object())
        assert len(eager_vmap._PROGRAMS) == eager_vmap._MAX_PROGRAMS
        assert ("a test's key", eager_vmap._MAX_PROGRAMS + 9) in eager_vmap._PROGRAMS
        assert ("a test's key", 0) not in eager_vmap._PROGRAMS
    finally:
        eager_vmap._PROGRAMS.clear()
        eager_vmap._PROGRAMS.update(saved)
