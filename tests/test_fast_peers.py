"""The speed peers of `experiments/fast_peers.py` compute what the engine computes.

The benchmark's ratios mean something only if its peers run the same model: the Numba and
NumPy loops of the exact discretisation must give the engine's sweep metrics to 1e-9, the Numba
ETDRK4 loop of the brush tire the adaptive reference's to 1e-6 of each peak, and the lean
scipy right-hand side the right-hand side of `experiments/peers.py`.
"""

import diffrax
import numpy as np
import pytest
from helpers import load_experiment
from scipy.linalg import expm

import jaxsbw

fp = load_experiment("fast_peers")


def _rel(a, b):
    return float(np.max(np.abs(np.asarray(a) - np.asarray(b)) / np.abs(np.asarray(b))))


def _linear_set():
    """Six sine scenarios of random V, k2, Caf, half of them at the voltage limit."""
    rng = np.random.default_rng(3)
    base = jaxsbw.paper_params("dry")
    V = np.array([6.0, 12.0, 18.0, 26.0, 30.0, 34.0])
    k2 = rng.uniform(5e3, 2e4, V.size)
    Caf = base.Caf * rng.uniform(0.7, 1.3, V.size)
    return base, dict(V=V, k2=k2, Caf=Caf)


# Slow (about 7 s, Numba's compilation); experiments/bench_peers.py checks the same equality.
@pytest.mark.slow
def test_numba_and_numpy_loops_equal_the_engine_sweep_below_and_at_the_limit():
    base, samples = _linear_set()
    t1 = 1.0
    engine = jaxsbw.sweep(base, samples=samples, t1=t1, progress=False)
    assert 2 <= int(np.sum(engine.metrics["peak_motor_voltage"] >= base.v_max * (1 - 1e-12))) <= 4
    d = fp.discretise([base.replace(**{k: float(v[i]) for k, v in samples.items()}) for i in range(6)])
    for metrics in (fp.numba_linear(d, t1), fp.NumpyLoop(d).run(t1)):
        for name in fp.METRIC_NAMES:
            assert _rel(metrics[name], engine.metrics[name]) < 1e-9, name


@pytest.mark.slow  # the default run keeps the sine sweep below and at the limit
def test_numba_loop_equals_the_engine_for_a_step_on_a_flat_road():
    base = jaxsbw.paper_params("icy", steer_input="step", steer_amp=0.8, steer_t0=0.2, road_input="flat")
    V = np.array([10.0, 28.0])
    engine = jaxsbw.sweep(base, samples=dict(V=V), t1=0.6, progress=False)
    metrics = fp.numba_linear(fp.discretise([base.replace(V=float(v)) for v in V]), 0.6)
    for name in fp.METRIC_NAMES:
        if name != "peak_x2":  # zero on a flat road, in both
            assert _rel(metrics[name], engine.metrics[name]) < 1e-9, name
    np.testing.assert_array_equal(metrics["peak_x2"], 0.0)


def _clamped_reference(params, t1):
    """A plain loop of the sampled controller with conditional integration, from the
    equations (`peers.plant_matrix` and scipy's `expm`): the integral holds while the
    unclipped voltage is beyond the limit and the error drives it further out."""
    P = fp.peers.values(params)
    Ts, vmax = P["ctrl_period"], P["v_max"]
    M, _ = fp.peers.plant_matrix(params)
    Phi = expm(M * Ts)
    z = np.zeros(16)
    z[15] = P["w_amp"]
    ws, amp = 2 * np.pi * P["steer_freq"], P["steer_amp"] / P["steering_ratio"]
    integral, errs, held = 0.0, [], 0
    for k in range(fp.n_samples(t1, Ts)):
        t = k * Ts
        ref, rate = amp * np.sin(ws * t), amp * ws * np.cos(ws * t)
        e = ref - z[6]
        v = (P["ctrl_ff"] * P["Kwm"] / (P["Gr"] * P["Gmr"]) * rate + P["ctrl_kp"] * e + P["ctrl_ki"] * integral
             + P["ctrl_kd"] * (rate - z[5] / P["Jt"]))
        z[13] = min(max(v, -vmax), vmax)
        errs.append(e)
        if abs(v) > vmax and np.sign(e) == np.sign(v):
            held += 1
        else:
            integral += Ts * e
        z = Phi @ z
    return float(np.sqrt(np.mean(np.square(errs)))), held


@pytest.mark.slow  # the default run keeps the sine sweep below and at the limit
def test_clamp_antiwindup_holds_the_integral_at_the_limit_as_a_plain_loop_does():
    base = jaxsbw.paper_params("dry")
    params = [base.replace(V=30.0), base.replace(V=8.0)]  # at the limit, and never near it
    d = fp.discretise(params)
    t1 = 0.5
    numba_clamp, numba_none = fp.numba_linear(d, t1, "clamp"), fp.numba_linear(d, t1, "none")
    numpy_clamp = fp.NumpyLoop(d).run(t1, "clamp")
    expected, held = _clamped_reference(params[0], t1)
    assert held > 10  # the rule acted
    assert abs(numba_clamp["tracking_rms_error"][0] - expected) < 1e-9 * expected
    assert abs(numpy_clamp["tracking_rms_error"][0] - expected) < 1e-9 * expected
    assert abs(numba_none["tracking_rms_error"][0] - expected) > 1e-3 * expected  # and it changed the run
    for name in fp.METRIC_NAMES:  # below the limit the rule never acts
        assert numba_clamp[name][1] == numba_none[name][1]
    if hasattr(base, "ctrl_antiwindup"):  # the engine's own anti-windup, where it has one
        for law, peer in (("clamp", numba_clamp), ("none", numba_none)):
            engine = jaxsbw.sweep(base.replace(ctrl_antiwindup=law), samples={"V": np.array([30.0, 8.0])}, t1=t1,
                                  progress=False)
            for name in fp.METRIC_NAMES:
                assert _rel(peer[name], engine.metrics[name]) < 1e-9, (law, name)


def _brush_set():
    base = jaxsbw.paper_params("wet", tire="brush", steer_input="step", steer_amp=1.2, steer_t0=0.1)
    V = np.array([12.0, 26.0])  # front slip deep in the sliding range at 26 m/s
    return base, V, fp.numba_brush(fp.brush_discretise([base.replace(V=float(v)) for v in V]), 0.4)


@pytest.mark.slow  # the default run keeps the sine sweep below and at the limit
def test_numba_etdrk4_brush_loop_equals_the_engine():
    base, V, metrics = _brush_set()
    engine = jaxsbw.sweep(base, samples=dict(V=V), t1=0.4, progress=False)
    for name in fp.METRIC_NAMES:
        assert _rel(metrics[name], engine.metrics[name]) < 1e-9, name


@pytest.mark.slow
def test_numba_etdrk4_brush_loop_equals_the_adaptive_reference():
    base, V, metrics = _brush_set()
    ref = jaxsbw.sweep(base, samples=dict(V=V), t1=0.4, progress=False, integrator=jaxsbw.Adaptive(
                       solver=diffrax.Dopri8(), rtol=1e-10, atol=1e-12))
    for name in fp.METRIC_NAMES:
        assert _rel(metrics[name], ref.metrics[name]) < 1e-6, name


def test_lean_rhs_equals_the_continuous_loop_of_peers():
    params = jaxsbw.paper_params("dry").replace(V=25.0)
    lean, plain = fp.lean_rhs(params), fp.peers.ContinuousLoop(params).rhs
    rng = np.random.default_rng(1)
    for _ in range(50):  # states up to the voltage limit and beyond
        y, t = rng.normal(size=14) * 10.0 ** rng.uniform(-4, -1), rng.uniform(0, 10)
        np.testing.assert_allclose(lean(t, y), plain(t, y), rtol=1e-12, atol=1e-12 * np.max(np.abs(plain(t, y))))
