"""The extension points as objects: the integrator (`Exponential`, `Adaptive`), the road-feel law
(`Eq48RoadFeel`, `NetworkRoadFeel`, `PerScenarioRoadFeel`) and what a tire says of itself. The
shorthands (strings, `None`, a bare network) give the same numbers as the objects; bad values
are refused in one line naming the parameter."""

import diffrax
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxsbw

T1 = 0.02  # s: 20 controller periods, enough to compare and cheap to compile


def _same(a, b):
    for name in jaxsbw.SIGNAL_UNITS:
        np.testing.assert_array_equal(np.asarray(getattr(a, name)), np.asarray(getattr(b, name)), err_msg=name)
    np.testing.assert_array_equal(np.asarray(a.num_steps), np.asarray(b.num_steps))


@pytest.fixture(scope="module")
def params():
    return jaxsbw.paper_params("dry", steer_amp=0.5)


def test_integrator_shorthands_equal_the_objects(params):
    _same(jaxsbw.simulate(params, t1=T1), jaxsbw.simulate(params, t1=T1, integrator=jaxsbw.Exponential()))
    _same(jaxsbw.simulate(params, t1=T1, integrator="exponential"), jaxsbw.simulate(params, t1=T1))


def test_road_feel_shorthands_equal_the_objects(params, getkey):
    _same(jaxsbw.simulate(params, t1=T1), jaxsbw.simulate(params, t1=T1, road_feel=jaxsbw.Eq48RoadFeel()))
    net = jaxsbw.RoadFeelMLP(key=getkey())
    _same(jaxsbw.simulate(params, t1=T1, road_feel=net),
          jaxsbw.simulate(params, t1=T1, road_feel=jaxsbw.NetworkRoadFeel(net)))
    # Eq. (48) as the law computes it, against the formula written here.
    traj = jaxsbw.simulate(params, t1=T1)
    expected = params.a * 100 * traj.x2 + params.b * traj.delta_fw + params.c * traj.tau_e
    np.testing.assert_allclose(traj.road_feel_current, expected, rtol=1e-12, atol=1e-15)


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
    newton, ok_n = jaxsbw.AbstractTire.slip_angle(linear, force, mu=1.0, Fz=Fz, C_alpha=C)
    np.testing.assert_allclose(closed, force / C, rtol=1e-15)
    np.testing.assert_allclose(newton, closed, rtol=1e-12, atol=1e-15)
    assert np.all(ok) and np.all(ok_n)
    alpha, ok = brush.slip_angle(force, mu=1.0, Fz=Fz, C_alpha=C)
    assert np.all(ok)
    np.testing.assert_allclose(brush.lateral_force(alpha, mu=1.0, Fz=Fz, C_alpha=C), force, rtol=1e-9, atol=1e-9)
    _, beyond = brush.slip_angle(jnp.array([1.1 * Fz]), mu=1.0, Fz=Fz, C_alpha=C)
    assert not bool(beyond[0])
    # The linear tire's forces as printed (Eqs. 19-23, 31) equal the general form with its laws.
    p = jaxsbw.paper_params("dry")
    af, ar = jnp.float64(0.01), jnp.float64(-0.004)
    printed = linear.axle_forces(af, ar, p, jaxsbw.axle_loads(p))
    general = jaxsbw.AbstractTire.axle_forces(linear, af, ar, p, jaxsbw.axle_loads(p))
    np.testing.assert_allclose(printed, general, rtol=1e-13)
