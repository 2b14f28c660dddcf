"""The brush and Magic Formula tires (docs/tires.md): closed forms, continuity, gradients, and the
simulation's small-slip limit, which must be the paper's linear tire."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxsbw
from jaxsbw._fitting.feel import G

FZ, C_ALPHA, A_HALF = 6000.0, 165000.0, 0.105  # N, N/rad, m


def _sliding_slip(mu, Fz=FZ, C=C_ALPHA):
    return float(np.arctan(3 * mu * Fz / C))  # theta = 1


def _peak_slip(mu, Fz=FZ, C=C_ALPHA):
    return float(np.arctan(3 * mu * Fz / (4 * C)))  # theta = 1/4


def fy(alpha, mu=1.0):
    return jaxsbw.brush_lateral_force(alpha, mu=mu, Fz=FZ, C_alpha=C_ALPHA)


def mz(alpha, mu=1.0):
    return jaxsbw.brush_aligning_moment(alpha, mu=mu, Fz=FZ, C_alpha=C_ALPHA, a=A_HALF)


def test_the_brush_tires_tan_is_numpys_to_rounding():
    """The brush model's slip ratio takes a tan written in vectorisable operations (Cephes'
    reduction and rational function, `jaxsbw/_model/tire.py`): NumPy's tan to 5e-16 relative
    up to 1e8 rad, the derivative JAX's rule `1 + tan^2`, nan for inf and nan."""
    from jaxsbw._model.tire import _tan

    x = np.concatenate([np.linspace(-1.56, 1.56, 20001), np.linspace(-1e3, 1e3, 20001), np.linspace(-1e8, 1e8, 2001),
                        np.geomspace(1e-300, 1.0, 601), -np.geomspace(1e-300, 1.0, 601)])
    got, want = np.asarray(jax.jit(_tan)(x)), np.tan(x)
    nonzero = want != 0
    assert np.max(np.abs(got - want)[nonzero] / np.abs(want[nonzero])) < 5e-16
    assert np.all(got[~nonzero] == 0)
    slope = jax.vmap(jax.grad(_tan))(x[:20001])
    np.testing.assert_allclose(slope, 1 + np.tan(x[:20001]) ** 2, rtol=2e-15)
    assert np.all(np.isnan(np.asarray(_tan(jnp.array([np.inf, -np.inf, np.nan])))))


def test_brush_initial_slopes():
    np.testing.assert_allclose(jax.grad(fy)(0.0), C_ALPHA, rtol=1e-14)
    np.testing.assert_allclose(jax.grad(mz)(0.0), A_HALF * C_ALPHA / 3, rtol=1e-14)


@pytest.mark.parametrize("mu", [0.1, 0.7, 1.0])
def test_brush_aligning_moment_peak(mu):
    alpha_peak = _peak_slip(mu)
    # At theta = 1/4 the slope vanishes and the moment is 27/256 mu Fz a; the force there is
    # 37/64 of its limit: the moment falls while grip remains.
    np.testing.assert_allclose(float(mz(alpha_peak, mu)), 27 / 256 * mu * FZ * A_HALF, rtol=1e-12)
    assert abs(float(jax.grad(mz)(alpha_peak, mu))) < 1e-9 * A_HALF * C_ALPHA
    np.testing.assert_allclose(float(fy(alpha_peak, mu)), 37 / 64 * mu * FZ, rtol=1e-12)
    # ...and it is the maximum over a fine grid of slips.
    grid = jnp.linspace(0.0, 1.5 * _sliding_slip(mu), 20001)
    values = jax.vmap(lambda a: mz(a, mu))(grid)
    np.testing.assert_allclose(float(grid[jnp.argmax(values)]), alpha_peak, atol=float(grid[1]))


def test_brush_peak_and_peak_slip_scale_linearly_with_mu():
    mus = np.array([0.1, 0.35, 0.7, 1.0])
    peaks = np.array([float(mz(_peak_slip(m), m)) for m in mus])
    np.testing.assert_allclose(peaks / mus, peaks[-1], rtol=1e-12)
    np.testing.assert_allclose(np.tan([_peak_slip(m) for m in mus]) / mus, np.tan(_peak_slip(1.0)), rtol=1e-12)
    # The full curve is self-similar: Mz(alpha; mu) / mu is a function of tan(alpha) / mu.
    t = jnp.linspace(-2.0, 2.0, 41) * np.tan(_peak_slip(1.0))
    for m in mus:
        np.testing.assert_allclose(mz(jnp.arctan(m * t), m) / m, mz(jnp.arctan(t), 1.0), rtol=1e-12, atol=1e-9)


@pytest.mark.parametrize("mu", [0.1, 1.0])
def test_brush_is_continuous_and_smooth_at_full_sliding(mu):
    a_sl = _sliding_slip(mu)
    eps = 1e-7
    for sign in (1.0, -1.0):
        below, at, above = (sign * (a_sl - eps), sign * a_sl, sign * (a_sl + eps))
        for f, limit in ((fy, sign * mu * FZ), (mz, 0.0)):
            values = np.array([float(f(x, mu)) for x in (below, at, above)])
            np.testing.assert_allclose(values, limit, atol=1e-6 * mu * FZ)
            # Both curves meet the sliding branch with zero slope (C1 joins).
            slopes = np.array([float(jax.grad(f)(x, mu)) for x in (below, at, above)])
            np.testing.assert_allclose(slopes, 0.0, atol=1e-3 * C_ALPHA * eps * 1e3)


def test_brush_is_odd_and_saturates():
    alpha = jnp.linspace(-0.5, 0.5, 101)
    np.testing.assert_allclose(fy(-alpha), -fy(alpha), rtol=0, atol=1e-9)
    np.testing.assert_allclose(mz(-alpha), -mz(alpha), rtol=0, atol=1e-12)
    assert float(jnp.max(jnp.abs(fy(alpha)))) <= FZ * (1 + 1e-12)
    np.testing.assert_allclose(fy(jnp.array(0.4)), FZ)
    assert float(mz(jnp.array(0.4))) == 0.0


def test_gradients_are_finite_everywhere():
    alphas = [0.0, -0.0, 1e-12, _peak_slip(1.0), _sliding_slip(1.0), -_sliding_slip(1.0), 0.3, -1.2]
    fns = [
        lambda a, m, f, c: jaxsbw.brush_lateral_force(a, mu=m, Fz=f, C_alpha=c),
        lambda a, m, f, c: jaxsbw.brush_aligning_moment(a, mu=m, Fz=f, C_alpha=c, a=A_HALF),
        lambda a, m, f, c: jaxsbw.magic_lateral_force(a, mu=m, Fz=f, C_alpha=c),
        lambda a, m, f, c: jaxsbw.magic_aligning_moment(a, mu=m, Fz=f, C_alpha=c, trail=0.035),
    ]
    for fn in fns:
        grad = jax.grad(fn, argnums=(0, 1, 2, 3))
        for alpha in alphas:
            g = grad(jnp.float64(alpha), jnp.float64(1.0), jnp.float64(FZ), jnp.float64(C_ALPHA))
            assert all(np.isfinite(float(x)) for x in g), (alpha, g)
        # and under vmap over a dense grid crossing both sliding limits
        g = jax.vmap(jax.grad(fn), in_axes=(0, None, None, None))(jnp.linspace(-0.6, 0.6, 2001), 0.1, FZ, C_ALPHA)
        assert bool(jnp.all(jnp.isfinite(g)))


def test_magic_formula_closed_forms():
    kw = dict(Fz=FZ, C_alpha=C_ALPHA)
    for mu in (0.1, 0.7, 1.0):
        f = lambda a, mu=mu: jaxsbw.magic_lateral_force(a, mu=mu, **kw)  # noqa: E731
        m = lambda a, mu=mu: jaxsbw.magic_aligning_moment(a, mu=mu, trail=0.035, **kw)  # noqa: E731
        np.testing.assert_allclose(jax.grad(f)(0.0), C_ALPHA, rtol=1e-12)
        np.testing.assert_allclose(jax.grad(m)(0.0), 0.035 * C_ALPHA, rtol=1e-12)
        grid = jnp.linspace(0.0, 0.8, 40001)
        np.testing.assert_allclose(float(jnp.max(f(grid))), mu * FZ, rtol=1e-6)  # D = mu Fz (grid resolution)
        # The moment peaks at the brush model's peak slip, which scales with mu.
        np.testing.assert_allclose(float(grid[jnp.argmax(m(grid))]), _peak_slip(mu), atol=float(grid[1]))
        assert abs(float(jax.grad(m)(_peak_slip(mu)))) < 1e-9 * C_ALPHA


def test_params_tire_and_friction():
    assert jaxsbw.paper_params("dry").tire == "linear"
    assert [float(jaxsbw.paper_params(s).mu) for s in jaxsbw.SURFACES] == [1.0, 0.7, 0.1]
    assert float(jaxsbw.paper_params("dry").g) == 9.81
    with pytest.raises(ValueError, match="tire="):
        jaxsbw.paper_params("dry", tire="slick")
    with pytest.raises(ValueError, match="mu"):
        jaxsbw.paper_params("dry", mu=0.0)
    fzf, fzr = jaxsbw.axle_loads(jaxsbw.paper_params("dry", lf=1.0, lr=1.44))
    np.testing.assert_allclose([fzf, fzr], [1300 * 9.81 * 1.44 / 2.44, 1300 * 9.81 * 1.0 / 2.44], rtol=1e-14)


def test_linear_tire_keeps_the_paper_expressions():
    p = jaxsbw.paper_params("wet")
    state, delta = jnp.array([0.01, -0.02]), jnp.float64(0.03)
    alpha_f = delta - state[0] - p.lf * state[1] / p.V
    assert float(jaxsbw.aligning_moment(state, delta, p)) == float(p.Cf * (p.tp + p.tm) * alpha_f)


@pytest.mark.parametrize("tire", ["brush", "magic"])
def test_state_space_is_the_linearisation_of_every_tire(tire):
    # The nonlinear tires have the linear tire's slopes at zero slip.
    p = jaxsbw.paper_params("icy", tire=tire)
    A, B, C, D = jaxsbw.bicycle_state_space(p)
    zero = jnp.zeros(2)
    np.testing.assert_allclose(jax.jacfwd(jaxsbw.bicycle_vector_field)(zero, 0.0, p), A, rtol=1e-12)
    np.testing.assert_allclose(jax.jacfwd(jaxsbw.bicycle_vector_field, argnums=1)(zero, 0.0, p), B[:, 0], rtol=1e-12)
    np.testing.assert_allclose(jax.grad(jaxsbw.aligning_moment)(zero, 0.0, p), C[0], rtol=1e-12)
    np.testing.assert_allclose(jax.grad(jaxsbw.aligning_moment, argnums=1)(zero, 0.0, p), D[0, 0], rtol=1e-12)


def test_brush_simulation_reduces_to_linear_for_small_slip():
    # On ice (the most nonlinear surface), at 0.01 g and 0.005 g. The brush force is
    # C tan(alpha) (1 - |theta| + ...), so the relative difference from the linear tire is
    # first order in theta: halving the amplitude halves it, and it is of the size of theta.
    p = jaxsbw.paper_params("icy")
    fzf, _ = (float(x) for x in jaxsbw.axle_loads(p))
    diffs, thetas = [], []
    for ay in (0.01 * G, 0.005 * G):
        lin = jaxsbw.simulate(jaxsbw.weave_params("icy", ay_peak=ay, tire="linear"), t1=jaxsbw.WEAVE_T1)
        bru = jaxsbw.simulate(jaxsbw.weave_params("icy", ay_peak=ay, tire="brush"), t1=jaxsbw.WEAVE_T1)
        ref = np.asarray(lin.tau_e)
        diffs.append(np.max(np.abs(np.asarray(bru.tau_e) - ref)) / np.max(np.abs(ref)))
        thetas.append(float(p.Cf) * np.max(np.abs(np.asarray(lin.alpha_f))) / (3 * 0.1 * fzf))
    assert 1.8 < diffs[0] / diffs[1] < 2.2, diffs
    # Mz = tp C alpha (1 - 3 theta + ...), the mechanical-trail part tm C alpha (1 - theta):
    # the moment's relative deficit is between theta and 3 theta.
    assert thetas[0] < diffs[0] < 3 * thetas[0], (diffs, thetas)


def test_a_user_tire_is_checked_and_runs_through_the_engine():
    class Halved(jaxsbw.AbstractTire):  # no `name`: labelled "custom"
        def lateral_force(self, alpha, *, mu, Fz, C_alpha):
            return jaxsbw.BrushTire().lateral_force(alpha, mu=mu, Fz=Fz, C_alpha=C_alpha)

        def aligning_moment(self, alpha, *, mu, Fz, C_alpha, trail):
            return 0.5 * C_alpha * trail * alpha  # half the linear tire's slope: refused

    with pytest.raises(ValueError, match=r"aligning_moment has slope 0.5 at zero slip"):
        jaxsbw.paper_params("icy", tire=Halved())

    class Brushlike(jaxsbw.AbstractTire):
        def lateral_force(self, alpha, *, mu, Fz, C_alpha):
            return jaxsbw.BrushTire().lateral_force(alpha, mu=mu, Fz=Fz, C_alpha=C_alpha)

        def aligning_moment(self, alpha, *, mu, Fz, C_alpha, trail):
            return jaxsbw.BrushTire().aligning_moment(alpha, mu=mu, Fz=Fz, C_alpha=C_alpha, trail=trail)

    mine = jaxsbw.paper_params("icy", tire=Brushlike(), V=20.0)
    assert mine.tire.name == "custom" and jaxsbw.paper_params("icy", tire=jaxsbw.BrushTire()).tire == "brush"
    ours = jaxsbw.simulate(jaxsbw.paper_params("icy", tire="brush", V=20.0), t1=0.3)
    np.testing.assert_allclose(jaxsbw.simulate(mine, t1=0.3).feedback_torque, ours.feedback_torque, rtol=0, atol=0)
