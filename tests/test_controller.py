"""The road-wheel controller's anti-windup, the sine's fade-in and the warnings of results that
leave the model, against loops and closed forms written here."""

import math

import numpy as np
import pytest
from scipy.linalg import expm

import jaxsbw


def _loop_here(params, t1, law):
    """The sampled-data loop of the linear tire written once more, as small as it goes: the
    plant matrix from the independent peer, the controller and its anti-windup law here."""
    from helpers import load_experiment

    peers = load_experiment("peers")
    P = peers.values(params)
    Ts = P["ctrl_period"]
    M, _ = peers.plant_matrix(params)
    Phi = expm(M * Ts)
    n = int(round(t1 / Ts)) + 1
    t = np.arange(n) * Ts
    w = 2 * math.pi * P["steer_freq"]
    ref = P["steer_amp"] * np.sin(w * t) / P["steering_ratio"]
    rate = P["steer_amp"] * w * np.cos(w * t) / P["steering_ratio"]
    z = np.zeros(M.shape[0])
    z[15] = P["w_amp"]
    integral, out_u, out_d = 0.0, [], []
    for k in range(n):
        e = ref[k] - z[6]
        v = (P["ctrl_ff"] * P["Kwm"] / (P["Gr"] * P["Gmr"]) * rate[k] + P["ctrl_kp"] * e + P["ctrl_ki"] * integral
             + P["ctrl_kd"] * (rate[k] - z[5] / P["Jt"]) - P["ctrl_kt"] * z[4] - P["ctrl_kc"] * z[0] / P["Lwa"])
        u = min(max(v, -P["v_max"]), P["v_max"])
        out_u.append(u)
        out_d.append(z[6])
        if law == "none":
            integral += Ts * e
        elif law == "clamp":  # hold while clipped and the error pushes further into the limit
            if not (abs(v) > P["v_max"] and P["ctrl_ki"] * e * v > 0):
                integral += Ts * e
        else:
            integral += Ts * (e + (u - v) / (P["ctrl_ki"] * P["ctrl_tracking_time"]))
        z[13] = u
        z = Phi @ z
    return t, np.array(out_u), np.array(out_d), ref


@pytest.mark.parametrize("law", ["clamp", "back_calculation", "none"])
def test_anti_windup_laws_equal_a_loop_written_here(law):
    params = jaxsbw.paper_params("dry", V=34.0, ctrl_antiwindup=law)
    traj = jaxsbw.simulate(params, t1=1.5)
    _, u, delta, _ = _loop_here(params, 1.5, law)
    assert np.sum(np.abs(u) >= params.v_max) > 20  # the limit is exercised
    np.testing.assert_allclose(traj.motor_voltage, u, rtol=0, atol=1e-9 * params.v_max)
    np.testing.assert_allclose(traj.delta_fw, delta, rtol=0, atol=1e-9 * np.max(np.abs(delta)))


@pytest.mark.slow
def test_without_the_limit_every_law_is_the_same_loop():
    """Below the limit the anti-windup never acts: the three laws give one trajectory."""
    runs = [jaxsbw.simulate(jaxsbw.paper_params("dry", ctrl_antiwindup=law), t1=1.0)
            for law in ("clamp", "back_calculation", "none")]
    assert np.max(np.abs(runs[0].motor_voltage)) < 100.0
    for other in runs[1:]:
        np.testing.assert_allclose(other.state, runs[0].state, rtol=1e-11, atol=1e-14)


@pytest.mark.slow
def test_anti_windup_removes_the_windup_at_34_m_s():
    """The measured artefact: without anti-windup the integral winds up to many times v_max and
    the wheel lags the reference by about its amplitude; clamping keeps ki I within reach."""
    amp = None
    errors, integrals = {}, {}
    for law in ("none", "clamp"):
        params = jaxsbw.paper_params("dry", preset="tuned", V=34.0, ctrl_antiwindup=law)
        amp = float(params.steer_amp / params.steering_ratio)
        traj = jaxsbw.simulate(params, t1=6.0)
        late = np.asarray(traj.t) >= 2.0
        e = np.asarray(traj.delta_ref - traj.delta_fw)[late]
        errors[law] = np.sqrt(np.mean(e**2)) / amp
        integrals[law] = float(np.max(np.abs(params.ctrl_ki * np.asarray(traj.state)[:, 13])))
    assert errors["none"] > 1.0  # the wound-up loop: RMS error beyond the reference amplitude
    assert integrals["none"] > 20 * 100.0
    assert errors["clamp"] < 0.15
    assert integrals["clamp"] < 3 * 100.0


def test_fade_in_window_and_its_rate():
    from jaxsbw._model.inputs import fade_in, handwheel_angle

    T = 0.2
    params = jaxsbw.paper_params("dry", steer_fade_time=T)
    t = np.linspace(0.0, 0.4, 4001)
    h, dh = (np.asarray(x) for x in fade_in(t, params))
    np.testing.assert_allclose(h, np.where(t < T, 0.5 * (1 - np.cos(np.pi * t / T)), 1.0), atol=1e-15)
    # The rate is the derivative of the window (central differences), zero at both ends.
    np.testing.assert_allclose(np.gradient(h, t)[1:-1], dh[1:-1], atol=2e-3 * np.max(dh))
    angle, rate = (np.asarray(x) for x in handwheel_angle(t, params))
    np.testing.assert_allclose(np.gradient(angle, t)[1:-1], rate[1:-1], atol=1e-3 * np.max(np.abs(rate)))
    assert angle[0] == 0.0 and rate[0] == 0.0
    # 0 gives the old input exactly.
    old = jaxsbw.paper_params("dry")
    a0, r0 = handwheel_angle(t, old)
    np.testing.assert_array_equal(a0, old.steer_amp * np.sin(2 * np.pi * old.steer_freq * t))


@pytest.mark.slow
def test_fade_in_removes_the_start_transient():
    """The sine from its full rate rings the actuator's structural modes (tens of amperes in the
    first 100 ms); faded in over 0.2 s the motor current stays at its steady size."""
    first = {}
    for T in (0.0, 0.2):
        traj = jaxsbw.simulate(jaxsbw.paper_params("dry", steer_fade_time=T), t1=0.1)
        first[T] = float(np.max(np.abs(traj.motor_current)))
    assert first[0.0] > 20.0
    assert first[0.2] < 0.5


def test_warnings_flag_saturation_linear_tire_and_slip(dry_paper_run):
    traj = jaxsbw.simulate(jaxsbw.paper_params("dry", preset="tuned", V=34.0, ctrl_antiwindup="none"), t1=2.0)
    assert traj.status == 0
    saturation = [w for w in traj.warnings if "motor voltage at the limit" in w]
    assert len(saturation) == 1
    u = np.asarray(traj.motor_voltage)
    fraction = np.mean(np.abs(u) >= 100.0)
    assert f"{100 * fraction:.1f}%" in saturation[0]
    assert saturation[0].startswith(f"t = {float(traj.t[np.argmax(np.abs(u) >= 100.0)]):.3f} s")
    ay = np.abs(np.asarray(traj.lateral_acceleration))
    assert (any("beyond mu g" in w for w in traj.warnings)) == bool(np.any(ay > 9.81))
    # The paper's operating point leaves nothing to report.
    _, paper = dry_paper_run
    assert paper.warnings == ()
    # A side slip beyond the small-angle model (the brush tire's at 40 m/s, below): the line
    # gives the first sample beyond 10 deg and the peak.
    import equinox as eqx

    beta = np.where(np.asarray(paper.t) >= 0.5, 0.3, 0.0)
    slid = eqx.tree_at(lambda x: x.beta, paper, beta)
    assert [w for w in slid.warnings if "side slip beta" in w] == [
        "t = 0.500 s: side slip beta reaches 17.2 deg, beyond the small-angle model's 10 deg"]


@pytest.mark.slow  # the brush tire's program; the slip warning's line is checked in the default run above
def test_warnings_flag_the_brush_tire_sliding_beyond_the_small_angle_model():
    # The brush tire at 40 m/s slides far beyond the small-angle model, status ok.
    brush = jaxsbw.simulate(jaxsbw.paper_params("dry", V=40.0, tire="brush"), t1=2.0)
    assert brush.status == 0
    beta = np.abs(np.asarray(brush.beta))
    assert any("side slip beta" in w for w in brush.warnings) == bool(np.any(beta > math.radians(10)))
    assert np.any(beta > math.radians(10))
    assert not any("beyond mu g" in w for w in brush.warnings)  # the brush tire saturates itself
    # With the relaxing tires' growing loop the line says it is the linear tire's loop.
    relaxed = jaxsbw.paper_params("dry", V=20.0, relax_f=0.4, relax_r=0.5, v_max=100.0, steer_amp=0.5, tire="brush")
    assert any("small-slip linearisation" in w for w in jaxsbw.simulate(relaxed, t1=0.05).warnings)


def test_warnings_refuse_tracers():
    import jax

    params = jaxsbw.paper_params("dry")

    def f(V):
        return jaxsbw.simulate(params.replace(V=V), t1=0.01).warnings

    with pytest.raises(ValueError, match="Trajectory.warnings"):
        jax.jit(f)(10.0)


def test_sweep_saturation_and_tracking_metrics():
    base = jaxsbw.paper_params("dry")
    result = jaxsbw.sweep(base, grid=dict(V=[10.0, 34.0]), t1=1.0, metrics=["saturated_fraction", "rms_tracking_error"])
    for i, V in enumerate((10.0, 34.0)):
        traj = jaxsbw.simulate(base.replace(V=V), t1=1.0)
        u = np.asarray(traj.motor_voltage)
        np.testing.assert_allclose(result.metrics["saturated_fraction"][i], np.mean(np.abs(u) >= base.v_max), atol=1e-15)
        e = np.asarray(traj.delta_ref - traj.delta_fw)
        np.testing.assert_allclose(result.metrics["rms_tracking_error"][i], np.sqrt(np.mean(e**2)), rtol=1e-10)
    assert result.metrics["saturated_fraction"][0] == 0.0 and result.metrics["saturated_fraction"][1] > 0.1


def test_warning_for_a_network_outside_its_training_box(tmp_path, dry_paper_run):
    import jax

    base, train = dry_paper_run
    x = np.stack([100 * np.asarray(train.x2), np.asarray(train.delta_fw), np.asarray(train.tau_e)], axis=1)
    net = jaxsbw.RoadFeelMLP(3, 4, key=jax.random.PRNGKey(0), **jaxsbw.fit_normalisation(x, x @ [5.0, 2.0, 10.0]))
    np.testing.assert_array_equal(net.input_box, [x.min(axis=0), x.max(axis=0)])
    # The box survives a save and load.
    jaxsbw.save_model(tmp_path / "net.mlp", net)
    np.testing.assert_array_equal(jaxsbw.load_model(tmp_path / "net.mlp").input_box, net.input_box)
    inside = jaxsbw.simulate(base, t1=1.0, road_feel=net)
    assert not any("training box" in w for w in inside.warnings)
    fast = jaxsbw.simulate(base.replace(V=25.0), t1=1.0, road_feel=net)
    lines = [w for w in fast.warnings if "training box" in w]
    tau = np.asarray(fast.tau_e)
    outside = (tau < x[:, 2].min()) | (tau > x[:, 2].max())
    assert outside.any()
    assert any(w.startswith(f"t = {float(fast.t[np.argmax(outside)]):.3f} s: road-feel network input tau_e")
               for w in lines)
    # Eq. (48) has no box: nothing to report.
    assert not any("training box" in w for w in jaxsbw.simulate(base.replace(V=25.0), t1=1.0).warnings)


def test_the_damped_gain_set_meets_the_small_signal_requirements():
    """The gain set of experiments/controller_design.py (docs/choices.md): every oscillatory mode
    of the sampled loop between 1 and 100 Hz at damping >= 0.3, the structural modes (above
    300 Hz) no less damped than open loop, with and without the road load, at three speeds;
    eigenvalues of `closed_loop_transition` read here as s = ln(z) / Ts."""
    from helpers import load_experiment

    design = load_experiment("controller_design")
    gains = dict(zip(design.GAINS, design.DAMPED))
    steering = [0, 1, 2, 3, 4, 5, 6, 7, 8, 13]

    def oscillatory(params, stable=True):
        z = np.linalg.eigvals(np.asarray(jaxsbw.closed_loop_transition(params))[np.ix_(steering, steering)])
        assert not stable or np.max(np.abs(z)) < 1.0
        s = np.log(z[z.imag > 1e-12].astype(complex)) / params.ctrl_period
        order = np.argsort(np.abs(s))
        return (np.abs(s) / (2 * np.pi))[order], (-s.real / np.abs(s))[order]

    for V in (3.0, 10.0, 40.0):
        for Cf in (165000.0, 1e-6):
            f, zeta = oscillatory(jaxsbw.paper_params("dry", V=V, Cf=Cf, **gains))
            f0, zeta0 = oscillatory(jaxsbw.paper_params("dry", V=V, Cf=Cf, ctrl_kp=0.0, ctrl_ki=0.0, ctrl_kd=0.0),
                                    stable=False)  # open loop: the angle and the integral are free
            band = (f >= 1) & (f <= 100)
            assert band.any() and np.all(zeta[band] >= 0.3), (V, Cf, f[band], zeta[band])
            assert np.all(zeta[f > 300] >= zeta0[f0 > 300]), (V, Cf)


@pytest.mark.slow
def test_the_damped_gain_set_tracks_within_2_percent_at_10_m_s():
    from helpers import load_experiment

    design = load_experiment("controller_design")
    traj = jaxsbw.simulate(jaxsbw.paper_params("dry", **dict(zip(design.GAINS, design.DAMPED))), t1=10.0)
    e = np.asarray(traj.delta_ref - traj.delta_fw)
    assert np.sqrt(np.mean(e**2)) < 0.02 * float(traj.delta_ref.max())


def test_warning_for_an_unstable_loop():
    # With tire relaxation the default gains leave the ~19 Hz tracking mode growing at 20 m/s;
    # the warning's growth per period must be the one a run without the voltage limit shows.
    relaxed = jaxsbw.paper_params("dry", V=20.0, relax_f=0.4, relax_r=0.5, v_max=1e12, steer_amp=1e-4)
    traj = jaxsbw.simulate(relaxed, t1=1.5)
    loop = [w for w in traj.warnings if "closed loop is unstable" in w]
    assert len(loop) == 1 and "small-slip" not in loop[0]
    radius, freq, zeta, growth, linear = np.asarray(traj.limits.loop_mode)
    z = np.linalg.eigvals(np.asarray(jaxsbw.closed_loop_transition(relaxed)))
    np.testing.assert_allclose(radius, np.max(np.abs(z)), rtol=1e-12)
    assert radius > 1.0 and zeta < 0.0 and 15.0 < freq < 25.0 and linear == 1.0
    assert f"mode at {freq:.1f} Hz grows" in loop[0]
    # The sine's start excites the mode; its envelope (peaks of the wheel's angular
    # acceleration, where the 0.5 Hz response is 1400 times weaker) grows by `growth` per period.
    rate = np.diff(np.asarray(traj.delta_fw), 2)
    t = np.asarray(traj.t)[2:]
    early, late = np.abs(rate[(t > 0.8) & (t < 1.0)]).max(), np.abs(rate[(t > 1.3) & (t < 1.5)]).max()
    np.testing.assert_allclose(np.log(late / early) / 0.5, 1000 * np.log(growth), rtol=0.05)
    # A nonlinear tire gets the linear tire's loop, said as such (a brush-tire run: the slow
    # test_warnings_flag_the_brush_tire_sliding_beyond_the_small_angle_model).
    from jaxsbw._simulation.simulate import _loop_warnings, loop_modes

    brush_mode = loop_modes(relaxed.replace(tire="brush"), True)
    np.testing.assert_array_equal(brush_mode[:4], np.asarray(traj.limits.loop_mode)[:4])
    assert brush_mode[4] == 0.0 and "small-slip linearisation" in _loop_warnings(brush_mode)[0]
    # The paper's loop is damped at every speed: no line (its least damped mode is the
    # actuator's structural pair near 500 Hz).
    for V in (3.0, 40.0):
        paper = jaxsbw.simulate(jaxsbw.paper_params("dry", V=V), t1=1.0)  # the t1 of the paper runs above
        assert not any("closed loop" in w for w in paper.warnings)
        assert np.asarray(paper.limits.loop_mode)[0] < 1.0


def test_the_sbw_preset_meets_the_small_signal_requirements_with_and_without_relaxation():
    """`preset="sbw"` (docs/choices.md): at 3-40 m/s, with and without the road load, with its
    relaxing tires and with the paper's tire, the sampled loop is stable; every oscillatory mode
    between 1 and 100 Hz has a damping ratio >= 0.3, except the vehicle's own modes (those of
    the bicycle with the wheel held, from `bicycle_state_space`), which keep at least
    min(0.3, 0.9 of their wheel-held damping); the structural modes (above 300 Hz) are no less
    damped than open loop. Eigenvalues read here as s = ln(z) / Ts."""

    def oscillatory(params):
        names = jaxsbw.state_names(params.relaxation)
        rows = [i for i, n in enumerate(names) if n not in ("x1", "dx1", "x2", "dx2")]  # the quarter car
        z = np.linalg.eigvals(np.asarray(jaxsbw.closed_loop_transition(params))[np.ix_(rows, rows)])
        s = np.log(z[z.imag > 1e-12].astype(complex)) / params.ctrl_period
        return s[np.argsort(np.abs(s))], np.max(np.abs(z))

    zero = dict(ctrl_kp=0.0, ctrl_ki=0.0, ctrl_kd=0.0, ctrl_kt=0.0, ctrl_kc=0.0)
    # The road-wheel loop: the preset without its handwheel side and friction (with the robot
    # the whole loop's transition is block-triangular and holds these eigenvalues; the
    # handwheel side's are tests/test_handwheel_loop.py's).
    road_wheel = dict(handwheel="none", friction_law="none", column_friction=0.0, rack_friction=0.0)
    for relax in ({}, dict(relax_f=0.0, relax_r=0.0)):
        for V in (3.0, 5.0, 10.0, 20.0, 40.0):
            for Cf in (165000.0, 1e-6):
                params = jaxsbw.paper_params("dry", preset="sbw", V=V, Cf=Cf, **relax, **road_wheel)
                assert params.relaxation == (not relax) and params.ctrl_kt > 0 and params.ctrl_kc > 0
                s, radius = oscillatory(params)
                assert radius < 1.0, (V, Cf, relax, radius)
                f, zeta = np.abs(s) / (2 * np.pi), -s.real / np.abs(s)
                A = np.asarray(jaxsbw.bicycle_state_space(params)[0])
                held = [x for x in np.linalg.eigvals(A) if x.imag > 1e-9]
                vehicle = np.zeros(len(s), bool)
                for sv in held:
                    j = np.argmin(np.abs(s - sv) + 1e9 * (vehicle | (f > 300)))
                    vehicle[j] = True
                    assert zeta[j] >= min(0.3, 0.9 * -sv.real / abs(sv)), (V, Cf, relax, f[j], zeta[j])
                band = (f >= 1) & (f <= 100) & ~vehicle
                assert band.any() and np.all(zeta[band] >= 0.3), (V, Cf, relax, f[band], zeta[band])
                s0, _ = oscillatory(params.replace(**zero))
                f0, zeta0 = np.abs(s0) / (2 * np.pi), -s0.real / np.abs(s0)
                assert np.all(zeta[f > 300] >= zeta0[f0 > 300]), (V, Cf, relax)
        # The default gains with the same tires: the ~19 Hz mode grows from 5 m/s on.
        if not relax:
            _, radius = oscillatory(jaxsbw.paper_params("dry", V=20.0, relax_f=0.4, relax_r=0.5))
            assert radius > 1.0
    # And the warning stays quiet for the preset.
    traj = jaxsbw.simulate(jaxsbw.paper_params("dry", preset="sbw", V=20.0), t1=0.05)
    assert not any("closed loop" in w or "handwheel side" in w for w in traj.warnings)


@pytest.mark.slow
def test_the_sbw_preset_tracks_within_2_percent_at_10_m_s():
    for relax in ({}, dict(relax_f=0.0, relax_r=0.0)):
        traj = jaxsbw.simulate(jaxsbw.paper_params("dry", preset="sbw", V=10.0, **relax), t1=10.0)
        e = np.asarray(traj.delta_ref - traj.delta_fw)
        assert np.sqrt(np.mean(e**2)) < 0.02 * float(traj.delta_ref.max())


@pytest.mark.parametrize("name", ["loop_mode", "handwheel_mode"])
def test_the_modes_refuse_to_be_read_inside_jit_with_concrete_params(name):
    """Inside `jit` the trajectory is traced even for concrete parameters: the NumPy
    eigendecomposition refuses by name (a NaN would read as a result), and the trajectory the
    jitted call returns has the modes."""
    import jax

    params = jaxsbw.paper_params("dry", V=20.0, relax_f=0.4, relax_r=0.5)
    with pytest.raises(ValueError, match=f"ModelLimits.{name} cannot be traced.*outside jit"):
        jax.jit(lambda: getattr(jaxsbw.simulate(params, t1=0.01, throw=False).limits, name))()
    returned = jax.jit(lambda: jaxsbw.simulate(params, t1=0.01, throw=False))()
    assert np.asarray(getattr(returned.limits, name)).shape == (5,)
    assert np.isfinite(np.asarray(returned.limits.loop_mode)).all()


def test_the_loop_modes_are_computed_when_read_not_by_simulate(monkeypatch):
    # simulate must not pay for the eigendecomposition (it used to cost more than a short run);
    # reading the warnings computes it, and a trajectory returned from jit gets its line too.
    # (t1 = 1.5 s: the program test_warning_for_an_unstable_loop compiled.)
    import jax

    from jaxsbw._engine.blocks import closed_loop_transitions
    from jaxsbw._simulation import simulate as module

    calls = []
    real = module.mode_table  # the one eigendecomposition behind loop_mode, handwheel_mode and warnings
    monkeypatch.setattr(module, "mode_table", lambda params: calls.append(np.ndim(params.V) == 0) or real(params))
    relaxed = jaxsbw.paper_params("dry", V=20.0, relax_f=0.4, relax_r=0.5)
    traj = jaxsbw.simulate(relaxed, t1=1.5, throw=False)
    slow = jaxsbw.simulate(relaxed.replace(V=3.0), t1=1.5, throw=False)
    jitted = jax.jit(lambda p: jaxsbw.simulate(p, t1=0.01, throw=False))(relaxed)
    assert calls == []
    for result in (traj, jitted):
        assert any("closed loop is unstable" in w for w in result.warnings)
    assert calls == [True, True]
    np.testing.assert_array_equal(np.asarray(traj.limits.loop_mode), np.asarray(jitted.limits.loop_mode))
    # A batch: one eigendecomposition for all its scenarios, each its own line (the loop grows
    # from 5 m/s).
    batch = jax.tree.map(lambda *x: np.stack(x), slow, traj)
    calls.clear()
    lines = batch.warnings
    assert len(lines) == 2 and calls == [False]
    assert not any("closed loop is unstable" in w for w in lines[0]) and lines[1] == traj.warnings
    np.testing.assert_allclose(np.asarray(batch.limits.loop_mode)[1], np.asarray(traj.limits.loop_mode), rtol=1e-12)
    # The modes are computed with the road input and the anti-windup law normalised (neither
    # acts below the limit with the inputs at zero): the same transition as the raw structure's.
    other = relaxed.replace(road_input="flat", ctrl_antiwindup="none", steer_input="step")
    raw = np.asarray(closed_loop_transitions(jax.tree.map(lambda x: np.asarray(x)[None], other)))[0]
    np.testing.assert_allclose(module.loop_modes(other, True)[0], np.max(np.abs(np.linalg.eigvals(raw))), rtol=1e-12)


def test_controller_design_experiment_at_one_speed():
    # experiments/controller_design.py at 10 m/s for the sbw preset's gains, without its
    # tracking runs (test_the_damped_gain_set_tracks_within_2_percent_at_10_m_s, -m slow): the
    # steering modes damped to 0.3 with and without relaxation, a stable loop. The transitions
    # are those test_the_damped_gain_set_meets_the_small_signal_requirements compiled.
    from helpers import load_experiment

    design = load_experiment("controller_design")
    name = "sbw preset (the same feedbacks, chosen with relaxation)"
    results = design.main(speeds=(10.0,), designs=(name,), tracking_t1=None)
    for label in ("paper tire", "relaxation 0.4/0.5 m"):
        worst, vehicle, margin, radius = results[name][label]
        assert worst >= 0.3 and radius < 1.0, (label, results[name][label])
    assert "tracking_percent" not in results[name]
