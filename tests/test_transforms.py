"""JAX transformations around `simulate`: derivatives under vmap, validation, tracing, doors.

The derivative matrix takes {grad, jacfwd, jacrev} x {vmap outside, vmap inside, none} of a
scalar loss of one scenario with respect to four kinds of input (a loop parameter, a factor of
Eq. (48), a road-feel network weight, a sampled steering trace) and compares each with
central differences of the loss, computed without any transformation.
"""

import functools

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


# Every transform, every vmap placement and every kind of input at least once by default; the
# rest of the 3 x 3 x 5 matrix is `-m slow` (each case is one compilation of a few seconds).
_DEFAULT = {
    ("grad", "inside", "V"), ("grad", "inside", "k2"), ("jacfwd", "inside", "a"), ("jacrev", "inside", "V"),
    ("grad", "outside", "weight"), ("jacrev", "outside", "trace"), ("jacfwd", "none", "trace"),
    ("grad", "inside", "weight"), ("grad", "inside", "trace"), ("jacrev", "none", "k2"),
}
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
