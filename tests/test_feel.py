"""On-centre feel metrics (docs/tires.md) on synthetic traces with known answers, and the weave."""

import contextlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.optimize import brentq

import jaxsbw
from jaxsbw._fitting.feel import G, feel_metrics_from_signals

W = 2 * np.pi * 0.2  # rad/s, the weave's 0.2 Hz
T = np.arange(0.0, 15.0, 1e-3)


def _trace(A=2.0, D=0.1, grad=1.2, k=0.05, H=0.3):
    # a_y = A sin(wt), handwheel D sin(wt), torque = grad a_y + k a_y^3 + H cos(wt):
    # the cos term opens a loop whose branches are grad a + k a^3 +/- H sqrt(1 - (a/A)^2).
    s, c = np.sin(W * T), np.cos(W * T)
    ay = A * s
    return D * s, ay, grad * ay + k * ay**3 + H * c


def test_metrics_on_a_synthetic_loop():
    A, D, grad, k, H = 2.0, 0.1, 1.2, 0.05, 0.3
    sw, ay, torque = _trace(A, D, grad, k, H)
    m = {key: float(v) for key, v in feel_metrics_from_signals(T, sw, ay, torque).items()}
    a = 0.1 * G
    # The +/-H branch terms are even in a_y and cancel in the branch average (odd part).
    np.testing.assert_allclose(m["torque_at_0p1g"], grad * a + k * a**3, rtol=1e-6)
    np.testing.assert_allclose(m["torque_gradient_0g"], grad, rtol=1e-6)
    np.testing.assert_allclose(m["torque_gradient_0p1g"], grad + 3 * k * a**2, rtol=1e-5)
    root = brentq(lambda x: grad * x + k * x**3 + H * np.sqrt(1 - (x / A) ** 2), -A, 0.0)
    np.testing.assert_allclose(m["hysteresis_ay"], abs(root), rtol=1e-3)
    np.testing.assert_allclose(m["steering_stiffness"], grad * A / D, rtol=1e-6)
    np.testing.assert_allclose(m["steering_sensitivity"], A / D, rtol=1e-9)
    np.testing.assert_allclose(m["ay_peak"], A, rtol=1e-6)


def test_cubic_without_hysteresis_is_exact():
    sw, ay, torque = _trace(H=0.0)
    m = feel_metrics_from_signals(T, sw, ay, torque)
    a = 0.1 * G
    np.testing.assert_allclose(float(m["torque_at_0p1g"]), 1.2 * a + 0.05 * a**3, rtol=1e-10)
    np.testing.assert_allclose(float(m["torque_gradient_0p1g"]), 1.2 + 0.15 * a**2, rtol=1e-10)
    assert float(m["hysteresis_ay"]) < 1e-10


def test_metrics_beyond_reach_are_nan_and_bad_shapes_raise():
    sw, ay, torque = _trace(A=0.5)  # never reaches 0.1 g = 0.981 m/s^2
    m = feel_metrics_from_signals(T, sw, ay, torque)
    assert np.isnan(float(m["torque_at_0p1g"])) and np.isnan(float(m["torque_gradient_0p1g"]))
    assert np.isfinite(float(m["torque_gradient_0g"]))
    with pytest.raises(ValueError, match="unbatched"):
        feel_metrics_from_signals(T, sw, ay, torque[:-1])
    with pytest.raises(ValueError, match="t_start"):
        feel_metrics_from_signals(T, sw, ay, torque, t_start=20.0)


def test_metrics_are_differentiable_in_the_torque():
    sw, ay, torque = _trace()
    # torque_gradient_0g is linear in the torque: d/ds of metric(torque * s) = metric.
    f = lambda s: feel_metrics_from_signals(T, sw, ay, s * jnp.asarray(torque))["torque_gradient_0g"]  # noqa: E731
    np.testing.assert_allclose(jax.grad(f)(1.0), 1.2, rtol=1e-6)


def test_weave_reaches_about_0p2g_and_feel_metrics_on_dry():
    p = jaxsbw.weave_params("dry", tire="linear")
    assert p.road_input == "flat" and float(p.V) == pytest.approx(27.78, abs=0.01)
    traj = jaxsbw.simulate(p, t1=jaxsbw.WEAVE_T1)
    m = {k: float(v) for k, v in jaxsbw.feel_metrics(traj).items()}
    assert m["ay_peak"] == pytest.approx(0.2 * G, rel=0.03)
    # With a linear tire and Eq. (48) the torque is linear in the states, so the loop's
    # slope is the same at 0 g and 0.1 g.
    assert m["torque_gradient_0p1g"] == pytest.approx(m["torque_gradient_0g"], rel=1e-3)
    assert m["torque_at_0p1g"] == pytest.approx(m["torque_gradient_0g"] * 0.1 * G, rel=0.03)
    assert set(jaxsbw.FEEL_METRIC_UNITS) == set(m)


# A cheap weave for the tuning tests: linear tire, one and a half periods at 10 ms.
CHEAP_WEAVE = dict(tire="linear", t1=7.5, dt=0.01, t_start=2.5)


# bfgs and adam were the broken ones; lm is the default method's trust-region sibling (slow).
# In the default run adam only (the first-order loop that was broken); the second-order ones
# compile Jacobians through the weave (a minute on busy cores) and run with -m slow.
@pytest.mark.parametrize("method", [pytest.param(m, marks=pytest.mark.slow) for m in ("gauss_newton", "lm", "bfgs")]
                         + ["adam"])
def test_tune_feel_every_method(method):
    # One metric, two factors: with the linear tire the torque at 0.1 g is linear in (b, c),
    # so Gauss-Newton (minimum-norm step) and BFGS hit the target exactly; LM (damped) and
    # Adam (steps of 1 % of the factors) go downhill.
    # Adam's five steps of 1 % stop on max_steps on purpose: its ConvergenceWarning is expected.
    expected = (pytest.warns(jaxsbw.ConvergenceWarning, match=r"jaxsbw\.tune_feel did not converge: it stopped on "
                             "'max_steps'") if method == "adam" else contextlib.nullcontext())
    with expected:
        r = jaxsbw.tune_feel({"torque_at_0p1g": 2.0}, "dry", method=method, max_steps=5, **CHEAP_WEAVE)
    before, after = r.metrics_before["torque_at_0p1g"], r.metrics_after["torque_at_0p1g"]
    assert abs(before / 2.0 - 1) > 0.5  # the tuned preset is far from this target
    history = np.asarray(r.history)
    assert history[0] == pytest.approx((before / 2.0 - 1) ** 2, rel=1e-9)
    assert (float(r.params.b), float(r.params.c)) == (r.b, r.c)  # the tuned factors
    if method in ("gauss_newton", "bfgs"):
        assert after == pytest.approx(2.0, rel=1e-9)
    elif method == "lm":
        assert history[-1] < 0.1 * history[0] and abs(after - 2.0) < abs(before - 2.0)
    else:
        assert np.all(np.diff(history) < 0) and before < after < 2.0
    assert r.a == float(jaxsbw.weave_params("dry", tire="linear").a)  # kept: the road is flat


@pytest.mark.slow  # the default weave: 15 s at the 1 ms controller period, brush tire
@pytest.mark.parametrize("method", ["bfgs", "adam"])
def test_tune_feel_defaults_with_minimisers(method):
    # These raised TypeError (a residual vector given to a scalar minimiser) before the
    # fits shared one driver; the default dt raised too.
    r = jaxsbw.tune_feel({"torque_at_0p1g": 2.0}, "dry", method=method, max_steps=3)
    assert r.history[-1] < r.history[0]


@pytest.mark.slow  # about 40 s on 2 busy cores: two tires compiled for the weave
def test_tires_and_feel_experiment_smoke(tmp_path):
    from helpers import load_experiment

    module = load_experiment("tires_and_feel")
    result = module.main(out=str(tmp_path), smoke=True)
    assert (tmp_path / "aligning_moment.png").is_file() and (tmp_path / "feel_loop.png").is_file()
    m = result["feel_metrics"]
    # Less friction, less aligning torque: the brush tire's loop is lower on wet than on dry,
    # and on ice the same input saturates the tires at 0.1 g.
    assert m["wet/brush"]["torque_gradient_0p1g"] < m["dry/brush"]["torque_gradient_0p1g"]
    assert m["icy/brush"]["ay_peak"] == pytest.approx(0.1 * G, rel=0.01)


def test_tires_and_feel_experiment_at_the_weave_s_length(tmp_path):
    # experiments/tires_and_feel.py without its tuning, at the weave's own length (the linear
    # tire's weave is test_weave_reaches_about_0p2g_and_feel_metrics_on_dry's program).
    from helpers import load_experiment

    result = load_experiment("tires_and_feel").main(out=str(tmp_path), smoke=True, t1=jaxsbw.WEAVE_T1, t_start=5.0)
    assert (tmp_path / "aligning_moment.png").is_file() and (tmp_path / "feel_loop.png").is_file()
    m = result["feel_metrics"]
    # Less friction, less aligning torque: the brush tire's loop is lower on wet than on dry,
    # and on ice the same input saturates the tires at 0.1 g.
    assert m["wet/brush"]["torque_gradient_0p1g"] < m["dry/brush"]["torque_gradient_0p1g"]
    assert m["icy/brush"]["ay_peak"] == pytest.approx(0.1 * G, rel=0.01)
    # The linear tire's metrics are the weave test's: its slope the same at 0 g and 0.1 g.
    assert m["dry/linear"]["torque_gradient_0p1g"] == pytest.approx(m["dry/linear"]["torque_gradient_0g"], rel=1e-3)
