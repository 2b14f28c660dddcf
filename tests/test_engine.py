"""The sampled-data engine against references it shares no code with: an independent NumPy
loop over scipy's matrix exponential (linear tire), diffrax's adaptive solvers over each
controller period (every tire), central differences for derivatives."""

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import sampled_data_reference

import jaxsbw
from jaxsbw._engine import autodiff
from jaxsbw._engine.plant import quarter_car_matrix, steering_matrix
from jaxsbw._model.params import numeric_names

# Scenarios the linear-tire engine must reproduce exactly (to rounding), saturation included.
LINEAR_CASES = {
    "sine, below the limit": dict(),
    "sine at 34 m/s, saturating": dict(V=34.0),
    "step, saturating": dict(steer_input="step", V=20.0, steer_t0=0.25),
    "ramp and hold, flat road": dict(steer_input="ramp_hold", road_input="flat", steer_t0=0.2,
                                     steer_ramp_time=0.5),
    "period 2 ms": dict(ctrl_period=2e-3, V=15.0),
    "step, back-calculation, tie-rod and current feedback": dict(steer_input="step", V=20.0, steer_t0=0.25,
                                                                  ctrl_antiwindup="back_calculation",
                                                                  ctrl_kt=3e4, ctrl_kc=0.5),
    "sine faded in over 0.3 s": dict(steer_fade_time=0.3),
}


def _peak_error(actual, expected):
    return float(np.max(np.abs(np.asarray(actual) - expected)) / max(np.max(np.abs(expected)), 1e-300))


@pytest.mark.parametrize("case", list(LINEAR_CASES))
def test_linear_tire_equals_an_independent_sampled_data_loop(case):
    params = jaxsbw.paper_params("wet", **LINEAR_CASES[case])
    t1 = 1.5
    traj = jaxsbw.simulate(params, t1=t1)
    t, ref = sampled_data_reference(params, t1)
    np.testing.assert_allclose(traj.t, t, rtol=0, atol=1e-12)
    for name, expected in ref.items():
        if np.max(np.abs(expected)) == 0:
            np.testing.assert_array_equal(getattr(traj, name), 0.0, err_msg=name)
            continue
        # Both sides are exact discretisations; what is left is rounding (the engine's
        # oscillator rotations and balanced Taylor exponential against scipy's Pade).
        assert _peak_error(getattr(traj, name), expected) < 1e-9, name
    if "saturating" in case:
        assert np.sum(np.abs(ref["motor_voltage"]) == params.v_max) > 10  # the clip is exercised


def test_the_recorded_voltage_is_the_held_clipped_sample():
    params = jaxsbw.paper_params("dry", V=30.0, ctrl_antiwindup="none")
    # t1 = 1.5 s: the compiled program of tests/test_controller.py's run without anti-windup
    # (test_anti_windup_laws_equal_a_loop_written_here[none]); 655 of its samples are clipped.
    traj = jaxsbw.simulate(params, t1=1.5)
    s = np.asarray(traj.state)
    rate = params.steer_amp * 2 * np.pi * params.steer_freq * np.cos(2 * np.pi * params.steer_freq * traj.t)
    rate_ref = rate / params.steering_ratio
    error = traj.delta_ref - s[:, 6]
    u = (params.ctrl_ff * params.Kwm / (params.Gr * params.Gmr) * rate_ref + params.ctrl_kp * error
         + params.ctrl_ki * s[:, 13] + params.ctrl_kd * (rate_ref - s[:, 5] / params.Jt))
    assert np.sum(np.abs(u) > params.v_max) > 100  # the clip is exercised, not only the law
    np.testing.assert_allclose(traj.motor_voltage, np.clip(u, -params.v_max, params.v_max), rtol=1e-9, atol=1e-9)
    # The error integral advances by the rectangle rule: I_{k+1} = I_k + Ts e_k.
    np.testing.assert_allclose(np.diff(s[:, 13]), params.ctrl_period * error[:-1], rtol=1e-9, atol=1e-15)
    assert s[0, 13] == 0.0


def test_output_interval_only_decimates():
    params = jaxsbw.paper_params("icy", V=22.0)
    # Programs other tests compile: the session's 1-s paper run (tests/conftest.py) and, at
    # dt = 0.01 s, tests/test_sysid.py's grid.
    fine = jaxsbw.simulate(params, t1=1.0)
    coarse = jaxsbw.simulate(params, t1=1.0, dt=0.01)
    assert coarse.t.shape == (101,)
    for name in jaxsbw.SIGNAL_UNITS:
        np.testing.assert_allclose(getattr(coarse, name), getattr(fine, name)[::10], rtol=1e-12, atol=1e-13,
                                   err_msg=name)


@pytest.mark.parametrize("dt", [0.0015, 0.0005])
def test_output_interval_must_be_a_multiple_of_the_period(dt):
    with pytest.raises(ValueError, match=rf"dt={dt}.*ctrl_period=0.001"):
        jaxsbw.simulate(jaxsbw.paper_params("dry"), t1=1.0, dt=dt)


@pytest.mark.slow  # two more programs; tests/test_params.py checks the period under jit by default
def test_controller_period_changes_the_dynamics():
    # A slower ECU lags more: the discrete loop at 4 ms is not the one at 1 ms.
    base = jaxsbw.paper_params("dry")
    a = jaxsbw.simulate(base, t1=1.0, dt=0.004)
    b = jaxsbw.simulate(base.replace(ctrl_period=4e-3), t1=1.0, dt=0.004)
    assert _peak_error(b.delta_fw, np.asarray(a.delta_fw)) > 1e-4


@pytest.mark.parametrize("tire, steer_input", [("brush", "sine"), pytest.param("magic", "step", marks=pytest.mark.slow)])
def test_nonlinear_tires_match_the_adaptive_reference(tire, steer_input):
    """ETDRK4 with the linear-tire loop as its linear part, one step per period, against
    Dopri8 at rtol 1e-10 over each period, deep in the tire's nonlinear range."""
    params = jaxsbw.paper_params("wet", tire=tire, V=22.0, steer_amp=1.2, steer_input=steer_input, steer_t0=0.05)
    t1 = 0.5
    engine = jaxsbw.simulate(params, t1=t1)
    ref = jaxsbw.simulate(params, t1=t1, integrator=jaxsbw.Adaptive(solver=diffrax.Dopri8(), rtol=1e-10, atol=1e-12))
    # Full sliding of the brush tire on the wet road: tan(alpha) = 3 mu Fz / C ~ 0.081 rad.
    assert np.max(np.abs(ref.alpha_f)) > 0.05
    for name in jaxsbw.SIGNAL_UNITS:
        expected = np.asarray(getattr(ref, name))
        if np.max(np.abs(expected)) > 0:
            assert _peak_error(getattr(engine, name), expected) < 1e-6, name


def test_adaptive_reference_agrees_with_the_exact_linear_engine():
    params = jaxsbw.paper_params("dry", V=30.0)  # saturates
    exact = jaxsbw.simulate(params, t1=0.5)
    ref = jaxsbw.simulate(params, t1=0.5, integrator=jaxsbw.Adaptive(solver=diffrax.Dopri8(), rtol=1e-10, atol=1e-13))
    for name in ("delta_fw", "tau_e", "motor_voltage", "motor_current", "x2", "feedback_torque"):
        assert _peak_error(getattr(exact, name), np.asarray(getattr(ref, name))) < 1e-8, name
    assert int(ref.num_steps) > int(exact.num_steps)


# Slow (about 9 s); tests/test_transforms.py's derivative matrix runs simulate under vmap by default.
@pytest.mark.slow
def test_vmapped_simulate_equals_single_calls():
    Vs = jnp.array([8.0, 33.0])  # one below, one at the voltage limit
    base = jaxsbw.paper_params("wet", tire="brush")
    batch = jax.vmap(lambda V: jaxsbw.simulate(base.replace(V=V), t1=0.4, throw=False))(Vs)
    for i, V in enumerate(Vs):
        single = jaxsbw.simulate(base.replace(V=float(V)), t1=0.4)
        for name in jaxsbw.SIGNAL_UNITS:
            np.testing.assert_allclose(getattr(batch, name)[i], getattr(single, name), rtol=1e-12, atol=1e-12,
                                       err_msg=name)


def test_closed_loop_transition_equals_an_independent_construction():
    """`closed_loop_transition` (taken from the engine's step) against the transition built
    here from the independent plant matrix, scipy's expm and the controller's law written out
    again: u = -kp delta_fw - kd p18/Jt + ki I, I+ = I - Ts delta_fw (inputs at zero)."""
    from helpers import load_experiment
    from scipy.linalg import expm

    peers = load_experiment("peers")
    params = jaxsbw.paper_params("dry", V=23.0, ctrl_period=2e-3, ctrl_kt=5e4, ctrl_kc=0.6)
    M, _ = peers.plant_matrix(params)
    Ts = params.ctrl_period
    Phi = expm(M * Ts)[:13]  # over (plant 13, held voltage, road oscillator)
    gain = np.zeros(14)
    gain[6], gain[5], gain[13] = -params.ctrl_kp, -params.ctrl_kd / params.Jt, params.ctrl_ki
    gain[4], gain[0] = -params.ctrl_kt, -params.ctrl_kc / params.Lwa  # tie-rod wind-up, motor current
    T = np.zeros((14, 14))
    T[:13, :13] = Phi[:, :13]
    T[:13] += np.outer(Phi[:, 13], gain)
    T[13, 13], T[13, 6] = 1.0, -Ts
    np.testing.assert_allclose(np.asarray(jaxsbw.closed_loop_transition(params)), T, rtol=1e-10, atol=1e-13)


def test_engine_matrices_are_the_plant():
    """`L y` and the quarter car's matrix equal `plant_vector_field` (linear tire)."""
    p = jaxsbw.paper_params("icy", V=17.0, road_freq=1.7)
    L = np.asarray(steering_matrix(p))
    Q = np.asarray(quarter_car_matrix(p))
    rng = np.random.default_rng(0)
    for t in (0.0, 0.37):
        x = rng.normal(size=13) * 1e-3
        u = 37.0
        wr = 2 * np.pi * p.road_freq
        osc = p.w_amp * np.array([np.sin(wr * t), np.cos(wr * t)])
        road = jnp.asarray([osc[0], wr * osc[1]])
        f = np.asarray(jaxsbw.plant_vector_field(jnp.asarray(x), u, road, p))
        np.testing.assert_allclose(L @ np.append(x[:9], u), np.append(f[:9], 0.0), rtol=1e-10,
                                   atol=1e-12 * np.max(np.abs(f)))
        np.testing.assert_allclose((Q @ np.concatenate([x[9:], osc]))[:4], f[9:], rtol=1e-10, atol=1e-14)


# The brush tire's case compiles the exponential Runge-Kutta step's reverse pass (13-20 s): slow.
@pytest.mark.parametrize("tire, names, steps", [("linear", ("k2", "ctrl_kp", "Caf"), (1.0, 1.0, 10.0)),
                                                pytest.param("brush", ("Caf",), (10.0,), marks=pytest.mark.slow)])
def test_gradients_match_central_differences(tire, names, steps, monkeypatch):
    """Parameters of the quarter car, of the tire and of the controller, through the exact
    linear step and through ETDRK4, both with the voltage at its limit part of the time (the
    clamp's hold): reverse and forward mode against central differences to 1e-5.

    For the linear tire both derivative rules of the engine (`_engine/autodiff.py`) are taken,
    in the two programs this test compiles: forward mode (`jax.jacfwd`, two leaves) by the
    per-scenario Jacobians, reverse mode (`jax.grad`, three leaves) by the discrete adjoint
    (`adjoint_jvp`, which `jax.grad` takes with more than `MAX_JACOBIAN_COLUMNS` perturbed
    leaves; the threshold is lowered here so that a short loss of a few leaves takes it). The
    two rules agree to 1e-10; the slow tests take every leaf at once. (`jax.grad` through the
    Jacobians is the default case of tests/test_transforms.py.) 64 s against the 50 s of the
    test before the adjoint joined it, measured one after the other at load average 12-14."""
    base = jaxsbw.paper_params("dry", tire=tire, V=28.0, ctrl_antiwindup="clamp")  # reaches the voltage limit

    def loss(theta, names=names):
        traj = jaxsbw.simulate(base.replace(**dict(zip(names, theta))), t1=0.2)
        return jnp.mean(traj.feedback_torque**2) + jnp.mean(traj.motor_voltage**2) + 1e6 * jnp.mean(traj.x2**2)

    x = jnp.asarray([float(getattr(base, n)) for n in names])
    calls = []
    adjoint = autodiff.adjoint_jvp
    monkeypatch.setattr(autodiff, "adjoint_jvp", lambda *a, **k: calls.append(1) or adjoint(*a, **k))
    if tire == "linear":
        # Another set of perturbed leaves than the gradient's: JAX keeps the derivative it traced
        # for a set, so the gradient below is traced afresh, with the threshold lowered.
        forward = jax.jacfwd(lambda th: loss(th, names[:2]))(x[:2])
        assert not calls
        monkeypatch.setattr(autodiff, "MAX_JACOBIAN_COLUMNS", 0)
    reverse = jax.grad(loss)(x)
    if tire == "linear":
        assert calls, "jax.grad did not take the discrete adjoint"
        np.testing.assert_allclose(forward, reverse[:2], rtol=1e-10)
    for i, h in enumerate(steps):
        fd = (loss(x.at[i].add(h)) - loss(x.at[i].add(-h))) / (2 * h)
        np.testing.assert_allclose(reverse[i], fd, rtol=1e-5, err_msg=names[i])
        assert abs(float(fd)) > 0


@pytest.mark.slow  # 17 s; the dense fallback is also taken (and checked) by trace gradients, tests/test_traces.py
def test_gradient_of_the_scale_factors_and_of_many_parameters_at_once():
    base = jaxsbw.paper_params("wet")

    def loss(params):
        return jnp.mean(jaxsbw.simulate(params, t1=0.3).feedback_torque ** 2)

    g = jax.grad(loss)(base)  # every leaf perturbed: the discrete adjoint (`_engine/autodiff.py`)
    for name, h in (("c", 1e-4), ("ctrl_kd", 0.01)):
        fd = (loss(base.replace(**{name: float(getattr(base, name)) + h}))
              - loss(base.replace(**{name: float(getattr(base, name)) - h}))) / (2 * h)
        np.testing.assert_allclose(getattr(g, name), fd, rtol=1e-5, err_msg=name)


def test_divergence_is_reported_with_nan_after_it():
    params = jaxsbw.paper_params("dry", ctrl_kp=-2.5e4, ctrl_ki=0.0, ctrl_kd=-300.0)
    traj = jaxsbw.simulate(params, t1=30.0, dt=0.01, throw=False)
    assert not bool(traj.ok) and "diverged" in traj.message
    stopped = ~np.isfinite(traj.delta_fw)
    assert stopped.any() and np.all(np.abs(traj.delta_fw[~stopped]) <= np.pi)
    assert np.all(stopped[np.argmax(stopped):])  # nothing after it is passed off as data
    with pytest.raises(jaxsbw.SimulationError, match="diverged"):
        jaxsbw.simulate(params, t1=30.0, dt=0.01)


def test_a_failed_adaptive_period_masks_every_later_sample():
    params = jaxsbw.paper_params("dry")
    traj = jaxsbw.simulate(params, t1=0.02, integrator=jaxsbw.Adaptive(max_steps=2), throw=False)
    assert int(traj.status) == 1 and "max_steps" in traj.message
    failed = ~np.isfinite(np.asarray(traj.motor_voltage))
    assert failed[-1] and np.all(failed[np.argmax(failed):])  # no plausible number after it
    assert np.all(~np.isfinite(np.asarray(traj.delta_fw)[failed]))


@pytest.mark.slow  # 8 s of compiling ForwardMode through diffrax
def test_forward_mode_through_the_adaptive_reference():
    base = jaxsbw.paper_params("dry", V=28.0)

    def loss(kp):
        traj = jaxsbw.simulate(base.replace(ctrl_kp=kp), t1=0.03, integrator=jaxsbw.Adaptive(
                               rtol=1e-10, atol=1e-13, adjoint=diffrax.ForwardMode()))
        return jnp.mean(traj.motor_voltage**2) + jnp.mean(traj.feedback_torque**2)

    h = 1.0
    fd = (loss(1.2e4 + h) - loss(1.2e4 - h)) / (2 * h)
    np.testing.assert_allclose(jax.jacfwd(loss)(1.2e4), fd, rtol=1e-5)


@pytest.fixture(scope="module")
def every_parameter_gradient():
    """`eqx.filter_grad` over every float leaf of `Params` (the engine's discrete adjoint) of a
    short loss at the voltage limit part of the time, and central differences of every leaf,
    all `2 x 48` perturbed runs as one vmapped batch (one compilation)."""
    base = jaxsbw.paper_params("dry", V=28.0, ctrl_antiwindup="clamp")

    def loss(p):
        traj = jaxsbw.simulate(p, t1=0.2)
        return jnp.mean(traj.feedback_torque**2) + 1e-2 * jnp.mean(traj.motor_voltage**2) + 1e6 * jnp.mean(traj.x2**2)

    g = eqx.filter_grad(loss)(base)
    # Leaves at zero are switched-off features (the tires' relaxation lengths): their loss is not
    # defined on both sides.
    names = [n for n in numeric_names() if float(getattr(base, n)) != 0.0]
    h = {n: 1e-6 * abs(float(getattr(base, n))) for n in names}
    plus = [base.replace(**{n: float(getattr(base, n)) + h[n]}) for n in names]
    minus = [base.replace(**{n: float(getattr(base, n)) - h[n]}) for n in names]
    dyn, static = eqx.partition(base, eqx.is_inexact_array)
    stacked = jax.tree.map(lambda *xs: jnp.stack(xs), *[eqx.partition(p, eqx.is_inexact_array)[0] for p in plus + minus])
    values = np.asarray(jax.jit(jax.vmap(lambda d: loss(eqx.combine(d, static))))(stacked))
    fd = {n: (values[i] - values[len(names) + i]) / (2 * h[n]) for i, n in enumerate(names)}
    return base, g, fd


# Both compile the adjoint's reverse pass (10-40 s with other work on the machine): slow.
@pytest.mark.slow
def test_gradient_in_every_parameter_equals_central_differences(every_parameter_gradient):
    """Every float leaf at once takes the discrete adjoint (`_engine/autodiff.py`): the transposed
    recursion with the saturation mask, the parameters' part for all steps at once. Each
    log-derivative `x dL/dx` within 1e-5 of the largest."""
    base, g, fd = every_parameter_gradient
    assert np.sum(np.abs(np.asarray(jaxsbw.simulate(base, t1=0.2).motor_voltage)) >= base.v_max) > 10
    scale = max(abs(fd[n] * float(getattr(base, n))) for n in fd)
    for n, d in fd.items():
        x = float(getattr(base, n))
        assert abs(float(getattr(g, n)) - d) * abs(x) <= 1e-5 * scale, (n, float(getattr(g, n)), d)
    moved = [n for n in fd if abs(fd[n] * float(getattr(base, n))) > 1e-3 * scale]
    assert len(moved) > 20, moved  # the loss depends on most parameters: the check has teeth


@pytest.mark.slow
def test_the_adjoint_recomputing_its_segments_gives_the_same_gradient(monkeypatch, every_parameter_gradient):
    """With no room to keep every carry the adjoint keeps one per segment and recomputes the rest
    (bounded memory): the same gradient to rounding."""
    base, g, _ = every_parameter_gradient
    monkeypatch.setattr(autodiff, "ADJOINT_STORE_BYTES", 0)
    monkeypatch.setattr(autodiff, "ADJOINT_SEGMENT_LANES", 30)  # 97 intervals: 3 segments of 30 and a tail

    def loss(p):
        traj = jaxsbw.simulate(p, t1=0.194, dt=2e-3)  # two periods an interval
        return jnp.mean(traj.feedback_torque**2)

    jax.clear_caches()  # the engine's compiled programs hold the constants above
    segmented = eqx.filter_grad(loss)(base)
    monkeypatch.undo()
    jax.clear_caches()
    stored = eqx.filter_grad(loss)(base)
    for n in numeric_names():
        np.testing.assert_allclose(float(getattr(segmented, n)), float(getattr(stored, n)), rtol=1e-9, atol=1e-300,
                                   err_msg=n)



def test_adjoint_experiments_time_and_size_the_gradient():
    # experiments/adjoint_memory.py (docs/engine.md) in this process over 0.05 s, which runs
    # experiments/bench_adjoint.py's main on the same loss (one repeat): both programs timed,
    # every float leaf; the gradient's temporaries exceed the forward run's and its stored
    # carries stay under the cap. (A program with simulate inside the user's jit is not written
    # to the persistent cache, so the two scripts share their programs only this way.)
    from helpers import load_experiment

    forward, grad = load_experiment("adjoint_memory").main(t1=0.05, in_process=True)
    row = grad["bench_adjoint"]
    _, leaves = load_experiment("bench_adjoint").loss_of(0.05)
    assert row["forward_ms"] > 0 and row["grad_ms"] > 0 and row["leaves"] == len(jax.tree.leaves(leaves)) > 40
    assert grad["temp_mib"] > forward["temp_mib"] > 0
    assert 0 < grad["stored_carries_mib"] < grad["store_limit_mib"]
