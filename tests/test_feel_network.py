"""Tuning the road-feel network's weights to feel metrics through the simulation (docs/tires.md, "Tuning the network to feel")."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxsbw
from jaxsbw._fitting.network_feel import initial_network

TARGETS = {"torque_at_0p1g": 2.0, "torque_gradient_0g": 2.1, "hysteresis_ay": 0.1}
TOL = 0.02  # relative


def _eq48_network(surface="dry"):
    """Eq. (48) with the tuned factors as the network's skip term, in closed form (no training)."""
    p = jaxsbw.paper_params(surface, preset="tuned")
    std = np.array([1.0, 0.01, 50.0])  # cm, rad, N m
    model = jaxsbw.RoadFeelMLP(3, 6, key=jax.random.PRNGKey(0), skip=True, in_std=std)
    w = jnp.asarray([float(p.a), float(p.b), float(p.c)]) * std
    return model.with_trainable((model.w1, model.b1, model.w2, model.b2, w))


def _errors(metrics):
    return {k: abs(metrics[k] - v) / abs(v) for k, v in TARGETS.items()}


@pytest.mark.slow  # 17 s; the default run tunes with adam below and checks the default start
def test_tuned_network_meets_feel_targets_it_missed_at_the_start():
    start = _eq48_network()
    model, history = jaxsbw.tune_network_feel(TARGETS, "dry", model=start, max_steps=6)
    before, after = _errors(history.metrics_before), _errors(history.metrics_after)
    assert all(e > 0.4 for e in before.values()), before  # the tuned preset is far from the targets
    assert all(e < TOL for e in after.values()), (after, history.loss)
    assert history.loss[-1] < 1e-3 * history.loss[0]
    # Still a network: (3,) -> scalar current, and no longer Eq. (48).
    x = jnp.asarray([0.5, 0.004, 60.0])
    out = model(x)
    assert jnp.shape(out) == () and np.isfinite(float(out))
    assert abs(float(out) - float(start(x))) > 1e-3 * abs(float(start(x)))
    with pytest.raises(ValueError):
        model(jnp.ones(4))


# The default run keeps one method besides the default (each compiles the tuning loop anew,
# 6-9 s); `-m slow` runs the others.
@pytest.mark.parametrize("method", [pytest.param("gauss_newton", marks=pytest.mark.slow),
                                    pytest.param("bfgs", marks=pytest.mark.slow),
                                    pytest.param("adam", marks=pytest.mark.slow)])
def test_every_other_method_goes_downhill(method):
    # Levenberg-Marquardt is the test above (brush tire). Here the linear tire keeps it cheap;
    # two targets, each about 70 % off at the start.
    targets = {"torque_at_0p1g": 2.0, "torque_gradient_0g": 2.1}
    _, history = jaxsbw.tune_network_feel(targets, "dry", model=_eq48_network(), method=method, max_steps=4,
                                          tire="linear")
    loss = np.asarray(history.loss)
    errors = {k: abs(history.metrics_after[k] / v - 1) for k, v in targets.items()}
    assert all(abs(history.metrics_before[k] / v - 1) > 0.6 for k, v in targets.items())
    if method == "gauss_newton":
        # Undamped steps overshoot after the first; the best iterate is the one returned.
        assert loss.min() < 1e-5 * loss[0] and all(e < 1e-3 for e in errors.values()), (loss, errors)
    elif method == "bfgs":
        assert loss.min() < 0.1 * loss[0] and all(e < 0.3 for e in errors.values()), (loss, errors)
    else:
        assert np.all(np.diff(loss) < 0) and all(e < 0.7 for e in errors.values()), (loss, errors)


def test_default_start_is_eq48_with_the_tuned_factors():
    model = initial_network("dry")
    p = jaxsbw.paper_params("dry", preset="tuned")
    x = jnp.asarray([[0.3, 0.01, 40.0], [-0.5, -0.002, 120.0], [0.0, 0.0, 0.0]])
    eq48 = float(p.a) * x[:, 0] + float(p.b) * x[:, 1] + float(p.c) * x[:, 2]
    out = jax.vmap(model)(x)
    assert out.shape == (3,)
    np.testing.assert_allclose(out, eq48, rtol=1e-6, atol=1e-9)


def test_bad_targets_are_refused():
    with pytest.raises(ValueError, match="unknown feel metric"):
        jaxsbw.tune_network_feel({"nope": 1.0}, model=_eq48_network())
    with pytest.raises(ValueError, match="non-zero"):
        jaxsbw.tune_network_feel({"torque_at_0p1g": 0.0}, model=_eq48_network())
