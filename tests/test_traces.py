"""Sampled inputs: a measured handwheel trace and a road-height trace on the controller's grid.

The engine is held to the independent NumPy and scipy loop of `experiments/peers.py`, which
reads the same traces its own way (backward-difference rate, first-order-hold road)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import sampled_data_reference

import jaxsbw

T1 = 1.0


def _walk(seed, n, scale):
    """A smooth random trace: a random walk, low-passed (a driver's hand, a road)."""
    rng = np.random.default_rng(seed)
    x = np.cumsum(rng.normal(size=n))
    kernel = np.ones(25) / 25
    return scale * np.convolve(x, kernel, mode="same")


def _n(params, t1=T1):
    return int(round(t1 / params.ctrl_period)) + 1


def _peak_error(actual, expected):
    return float(np.max(np.abs(np.asarray(actual) - expected)) / max(np.max(np.abs(expected)), 1e-300))


@pytest.mark.parametrize(
    "case",
    [
        dict(surface="dry", steer=0.02, road=2e-3),
        dict(surface="icy", steer=0.25, road=0.0),  # saturates the motor voltage (under two turns)
        dict(surface="wet", steer=0.0, road=5e-3),
    ],
    ids=["steer+road", "saturating steer", "road only"],
)
def test_traces_equal_an_independent_sampled_data_loop(case):
    params = jaxsbw.paper_params(case["surface"], V=20.0)
    n = _n(params)
    steering = _walk(0, n + 5, case["steer"])  # longer than needed: cut
    road = _walk(1, n, case["road"])
    traj = jaxsbw.simulate(params, t1=T1, steering=steering, road=road)
    _, ref = sampled_data_reference(params, T1, steering=steering, road=road)
    for name, expected in ref.items():
        if np.max(np.abs(expected)) == 0:
            np.testing.assert_array_equal(getattr(traj, name), 0.0, err_msg=name)
            continue
        assert _peak_error(getattr(traj, name), expected) < 1e-9, name
    np.testing.assert_array_equal(traj.delta_sw, steering[:n])
    np.testing.assert_allclose(traj.w, road, rtol=0, atol=1e-15)
    if case["steer"] == 0.25:
        assert np.sum(np.abs(ref["motor_voltage"]) == params.v_max) > 10  # the clip is exercised


@pytest.mark.slow  # four programs (ramp and step, trace and analytic); the traces against an independent loop stay in the default run
def test_the_controller_reads_the_backward_difference_of_a_trace():
    # A ramp sampled on the grid: its backward difference is the ramp's slope from k = 1 on and
    # 0 at k = 0, which is what the analytic ramp's exact rate is at those samples (0 at the
    # corner): the two runs are the same run.
    params = jaxsbw.paper_params("dry", steer_input="ramp_hold", steer_t0=0.0, steer_ramp_time=2.0, steer_amp=0.2)
    t = np.arange(_n(params)) * params.ctrl_period
    trace = jaxsbw.simulate(params, t1=T1, steering=0.1 * t)
    analytic = jaxsbw.simulate(params, t1=T1)
    for name in ("motor_voltage", "delta_fw", "feedback_torque"):
        assert _peak_error(getattr(trace, name), np.asarray(getattr(analytic, name))) < 1e-12, name
    # A step: the analytic step's rate is 0, the trace's difference is amp / Ts at the step's
    # sample, so there the voltage differs by the rate's gains (feed-forward and D) times it.
    step = jaxsbw.paper_params("dry", steer_input="step", steer_t0=0.1, steer_amp=1e-3)
    k = int(round(0.1 / step.ctrl_period))
    # (`params` with a trace runs the same loop as `step` with it: the trace replaces the input.)
    trace = jaxsbw.simulate(params, t1=T1, steering=np.where(np.arange(_n(step)) >= k, 1e-3, 0.0))
    analytic = jaxsbw.simulate(step, t1=T1)
    p = {name: float(getattr(step, name)) for name in step.describe()}
    rate_ref = 1e-3 / p["steering_ratio"] / p["ctrl_period"]
    gain = p["ctrl_ff"] * p["Kwm"] / (p["Gr"] * p["Gmr"]) + p["ctrl_kd"]
    expected = np.clip(float(analytic.motor_voltage[k]) + gain * rate_ref, -p["v_max"], p["v_max"])
    np.testing.assert_array_equal(trace.motor_voltage[:k], analytic.motor_voltage[:k])
    np.testing.assert_allclose(trace.motor_voltage[k], expected, rtol=1e-12)


def test_a_road_trace_of_a_sine_approaches_the_analytic_sine_road():
    # First-order hold of a 1 Hz sine at 1 kHz: the error of the hold is O((w Ts)^2).
    params = jaxsbw.paper_params("dry", steer_amp=0.0)
    n = _n(params)
    t = np.arange(n) * params.ctrl_period
    road = float(params.w_amp) * np.sin(2 * np.pi * float(params.road_freq) * t)
    held = jaxsbw.simulate(params, t1=T1, steering=np.zeros(n), road=road)
    exact = jaxsbw.simulate(params, t1=T1)
    error = _peak_error(held.x2, np.asarray(exact.x2))
    assert 1e-8 < error < 1e-4  # close, and not identical: the hold is not the sine


def test_a_trace_driving_a_nonlinear_tire_takes_two_substeps_by_default():
    """The exponential step's substeps for a sampled trace (no compilation; the slow test
    below holds the result to the adaptive reference): two for a nonlinear tire, the exact
    step's one for the linear tire, friction's eight with friction, and never a change of
    substeps the user gave or of the adaptive reference."""
    from jaxsbw._engine.integrator import TRACE_SUBSTEPS

    brush = jaxsbw.paper_params("icy", tire="brush")
    default = jaxsbw.Exponential()
    assert TRACE_SUBSTEPS == 2 and default.for_traces(brush, True) == jaxsbw.Exponential(substeps=2)
    assert default.for_traces(brush, False) is default  # the analytic inputs: one step a period
    assert default.for_traces(jaxsbw.paper_params("icy"), True) is default  # linear: exact, one step
    friction = brush.replace(friction_law="coulomb", rack_friction=20.0)
    assert default.for_traces(friction, True) == jaxsbw.Exponential(substeps=8)
    assert jaxsbw.Exponential(substeps=1).for_traces(brush, True) == jaxsbw.Exponential(substeps=1)
    order2 = jaxsbw.Exponential(order=2).for_traces(brush, True)
    assert (order2.substeps, order2.order) == (2, 2)
    adaptive = jaxsbw.Adaptive()
    assert adaptive.for_traces(brush, True) is adaptive


@pytest.mark.slow  # 6 s each; the engine's nonlinear step and the adaptive reference are tested in test_engine.py
@pytest.mark.parametrize("tire, substeps", [("brush", None), ("brush", 1), ("magic", None)])
def test_nonlinear_tires_with_traces_match_the_adaptive_reference(tire, substeps):
    """A random-walk handwheel and road trace on ice, against Dopri8: by default the exponential
    step takes `TRACE_SUBSTEPS` = 2 steps a period for a trace, and every signal stays within
    1e-6 of its peak; one step a period (`substeps=1`, the analytic inputs' default) leaves
    the brush tire's aligning moment at 1.15e-6, which is why (docs/engine.md)."""
    params = jaxsbw.paper_params("icy", tire=tire, V=20.0)
    n = _n(params, 0.5)
    steering, road = _walk(2, n, 0.1), _walk(3, n, 3e-3)  # well into the nonlinear range on ice
    fast = jaxsbw.simulate(params, t1=0.5, steering=steering, road=road,
                           integrator=jaxsbw.Exponential(substeps=substeps))
    ref = jaxsbw.simulate(params, t1=0.5, steering=steering, road=road, integrator=jaxsbw.Adaptive(rtol=1e-10, atol=1e-13))
    errors = {name: _peak_error(getattr(fast, name), np.asarray(getattr(ref, name)))
              for name in ("delta_fw", "yaw_rate", "tau_e", "x2", "feedback_torque", "motor_voltage")}
    if substeps == 1:  # the gap the default closes, measured
        assert 1e-6 < max(errors.values()) < 2e-6, errors
    else:
        assert max(errors.values()) < 1e-6, errors


def test_trace_substeps_experiment_smoke():
    # experiments/trace_substeps.py (docs/engine.md) over 0.05 s of the traces above and a
    # 4-scenario sweep: two substeps are more accurate than one, and both sweeps ran.
    from helpers import load_experiment

    rows, times = load_experiment("trace_substeps").main(smoke=True)
    ((_, errors),) = rows.items()
    assert errors[2][1] < errors[1][1] / 4 and errors[2][1] < 1e-6, errors
    assert set(times) == {1, 2} and all(best > 0 for _, best in times.values())


@pytest.mark.slow  # decimation is checked by default in tests/test_engine.py (test_output_interval_only_decimates)
def test_decimated_output_of_a_trace_run_is_every_tenth_sample():
    params = jaxsbw.paper_params("wet")
    n = _n(params)
    steering, road = _walk(4, n, 0.05), _walk(5, n, 1e-3)
    every = jaxsbw.simulate(params, t1=T1, steering=steering, road=road)
    tenth = jaxsbw.simulate(params, t1=T1, dt=10 * params.ctrl_period, steering=steering, road=road)
    np.testing.assert_allclose(tenth.feedback_torque, every.feedback_torque[::10], rtol=1e-12, atol=1e-12)


# Slow (about 9 s); test_traces' other sweep and CLI tests take traces by default.
@pytest.mark.slow
def test_sweep_and_surfaces_take_one_trace_or_one_per_scenario():
    params = jaxsbw.paper_params("dry")
    n = _n(params, 0.5)
    traces = np.stack([_walk(5 + i, n, 0.05) for i in range(3)])
    road = _walk(9, n, 2e-3)
    speeds = [10.0, 20.0, 30.0]
    per = jaxsbw.sweep(params, grid={"V": speeds}, t1=0.5, steering=traces, road=road, keep_trajectories=True,
                       progress=False)
    # Its files name the traces as the inputs (not the analytic sine they replace).
    assert "steer_input=trace" in per.base_description and "road_input=trace" in per.base_description
    for i, V in enumerate(speeds):
        one = jaxsbw.simulate(params.replace(V=V), t1=0.5, steering=traces[i], road=road)
        np.testing.assert_allclose(per.trajectories["feedback_torque"][i], one.feedback_torque, rtol=1e-12, atol=1e-9)
    surfaces = jaxsbw.simulate_surfaces(t1=0.5, steering=traces[0])
    for i, s in enumerate(jaxsbw.SURFACES):
        one = jaxsbw.simulate(jaxsbw.paper_params(s), t1=0.5, steering=traces[0])
        np.testing.assert_allclose(surfaces.feedback_torque[i], one.feedback_torque, rtol=1e-12, atol=1e-9)


def test_gradient_with_respect_to_trace_values_matches_central_differences():
    params = jaxsbw.paper_params("dry", V=20.0)
    n = _n(params, 0.2)
    steering, road = jnp.asarray(_walk(6, n, 0.05)), jnp.asarray(_walk(7, n, 2e-3))

    def final_torque(s, w):
        return jaxsbw.simulate(params, t1=0.2, steering=s, road=w).feedback_torque[-1]

    gs, gw = jax.grad(final_torque, argnums=(0, 1))(steering, road)
    h = 1e-6
    for grad, arg, k in ((gs, 0, 100), (gs, 0, 150), (gw, 1, 120)):
        def f(x):
            args = [steering, road]
            args[arg] = args[arg].at[k].add(x)
            return final_torque(*args)
        fd = (f(h) - f(-h)) / (2 * h)
        np.testing.assert_allclose(grad[k], fd, rtol=1e-5)


@pytest.mark.slow
def test_gradient_through_a_sweep_with_respect_to_trace_values():
    params = jaxsbw.paper_params("dry", V=20.0)
    steering, h = jnp.asarray(_walk(6, _n(params, 0.2), 0.05)), 1e-6

    def sweep_metric(s):
        return jaxsbw.sweep(params, grid={"V": [10.0, 20.0]}, t1=0.2, steering=s, metrics=["rms_feedback_torque"],
                            progress=False).metrics["rms_feedback_torque"].sum()

    g = jax.grad(sweep_metric)(steering)
    fd = (sweep_metric(steering.at[100].add(h)) - sweep_metric(steering.at[100].add(-h))) / (2 * h)
    np.testing.assert_allclose(g[100], fd, rtol=1e-5)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(steering=np.zeros(10)), r"steering has 10 samples; t1 needs at least 1001"),
        (dict(road=np.r_[np.zeros(500), np.nan, np.zeros(600)]), r"road\[500\]=nan is not allowed"),
        (dict(steering=np.zeros((2, 1001))), r"steering has shape \(2, 1001\)"),
        (dict(steering="trace.csv"), r"steering='trace.csv' is not allowed"),
        (dict(road=[[1.0, "x"]]), r"road is not allowed: it is not an array of numbers"),
    ],
)
def test_bad_traces_are_refused(kwargs, match):
    with pytest.raises(ValueError, match=match):
        jaxsbw.simulate(jaxsbw.paper_params("dry"), t1=1.0, **kwargs)


def test_a_sweep_refuses_traces_of_the_wrong_number_of_rows():
    with pytest.raises(ValueError, match=r"steering has 3 rows; give one trace for all or one per scenario \(2\)"):
        jaxsbw.sweep(jaxsbw.paper_params("dry"), grid={"V": [10.0, 20.0]}, t1=0.1, steering=np.zeros((3, 101)),
                     progress=False)


# --- The command line: jaxsbw simulate --steer FILE.csv --road FILE.csv | iso8608:CLASS[:SEED] ---


def _read_csv(path):
    lines = [ln for ln in path.read_text().splitlines() if not ln.startswith("#")]
    header = [h.split("[")[0].strip() for h in lines[0].split(",")]
    data = np.array([[float(v) for v in ln.split(",")] for ln in lines[1:]])
    return {h: data[:, i] for i, h in enumerate(header)}


def test_cli_reads_a_trace_at_another_rate_and_an_iso8608_road(tmp_path, capsys):
    from jaxsbw._cli import main

    t = np.arange(0, 0.5 + 1e-9, 0.002)  # 500 Hz: interpolated onto the 1 kHz grid
    steer = tmp_path / "steer.csv"
    steer.write_text("# a measured trace\nt [s],delta_sw [rad]\n" + "\n".join(f"{a},{0.05 * np.sin(4 * a)}" for a in t))
    out = tmp_path / "out"
    assert main(["simulate", "--surface", "dry", "--t1", "0.5", "--steer", str(steer), "--road", "iso8608:C:3",
                 "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "interpolated linearly onto the controller's grid" in printed and "ISO 8608 class C road, seed 3" in printed
    written = _read_csv(out / "trajectory_dry.csv")
    grid = np.arange(501) * 1e-3
    # (The CSV keeps ten significant digits.)
    np.testing.assert_allclose(written["delta_sw"], np.interp(grid, t, 0.05 * np.sin(4 * t)), rtol=1e-9, atol=1e-15)
    V = float(jaxsbw.paper_params("dry").V)
    np.testing.assert_allclose(written["w"], jaxsbw.iso8608_road("C", V=V, t1=0.5, seed=3), rtol=1e-9, atol=1e-15)


@pytest.mark.parametrize(
    "content, problem",
    [
        ("t [s],w [m]\n0,0\n1,0\n", "line 1: no column delta_sw in the header"),
        ("t [s],delta_sw [rad]\n0,0\n0.5,nan\n1,0\n", "line 3: delta_sw=nan is not finite"),
        ("t [s],delta_sw [rad]\n0,0\n0.5,x\n1,0\n", "line 3: delta_sw='x' is not a number"),
        ("t [s],delta_sw [rad]\n0,0\n0.6,0\n0.5,0\n1,0\n", "line 4: t=0.5 does not increase"),
        ("t [s],delta_sw [rad]\n0,0\n0.2,0\n", "the trace covers 0-0.2 s; t1=0.5 s needs 0-0.5 s"),
        ("t [s],delta_sw [rad]\n0,0\n0.5\n", "line 3: 1 values, the header has 2"),
        ("t [s],delta_sw\n0,0\n1,0\n", "line 1: column delta_sw has no unit in the header"),
        ("t [s],delta_sw [bananas]\n0,0\n1,0\n", "line 1: column delta_sw has the unit [bananas], which is not a unit"),
        ("t [s],delta_sw [mm]\n0,0\n1,0\n", "line 1: column delta_sw [mm] cannot be converted to rad"),
        ("t [s],delta_sw [rad]\n0,0\n0.1,0\n0.2,0\n0.3,0\n1,0\n", "line 6: a gap of 0.7 s after t=0.3 s"),
    ],
)
def test_cli_refuses_a_malformed_trace_in_one_line_and_writes_nothing(tmp_path, capsys, content, problem):
    from jaxsbw._cli import main

    trace = tmp_path / "trace.csv"
    trace.write_text(content)
    out = tmp_path / "out"
    assert main(["simulate", "--surface", "dry", "--t1", "0.5", "--steer", str(trace), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and str(trace) in err and problem in err, err
    assert not out.exists()


def test_cli_checks_t1_before_reading_a_trace_and_draws_the_road_for_the_grid(tmp_path, capsys):
    from jaxsbw._cli import main

    trace = tmp_path / "trace.csv"
    trace.write_text("t [s],delta_sw [rad]\n0,0\n1,0\n")
    for t1, problem in (("inf", "t1=inf is not allowed"), ("-1", "t1=-1.0 is not allowed"),
                        ("nan", "t1=nan is not allowed")):
        assert main(["simulate", "--surface", "dry", "--t1", t1, "--steer", str(trace),
                     "--out", str(tmp_path / "x")]) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and problem in err, err
    # t1 off the grid: refused, not rounded (simulate refuses it the same way).
    out = tmp_path / "road"
    assert main(["simulate", "--surface", "dry", "--t1", "0.2005", "--road", "iso8608:B", "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "t1=0.2005 is not allowed" in err and "e.g. 0.2 or 0.201" in err, err
    assert not out.exists()


def test_measured_trace_experiment_through_the_command(tmp_path):
    # experiments/measured_trace.py (docs/inputs.md) over 0.5 s, the command run through its
    # entry point in this process: the command's CSV equals the API's run to its digits.
    from helpers import load_experiment

    result = load_experiment("measured_trace").main(str(tmp_path), smoke=True, t1=0.5, in_process=True)
    assert result["worst"] < 1e-8
    assert (tmp_path / "measured_trace.png").is_file()
    assert set(result["peaks"]) == set(jaxsbw.SURFACES) and all(v > 0 for v in result["peaks"].values())
