"""The one trace reader (jaxsbw.read_trace, jaxsbw.resample) and what the CLI reaches with it:
units in headers converted, separators and decimal commas, gaps, time offsets, anti-aliasing,
plausibility of array inputs, string parameters on the command line, strict JSON."""

import json

import numpy as np
import pytest

import jaxsbw
from jaxsbw._cli import main


def _write(tmp_path, text, name="trace.csv"):
    path = tmp_path / name
    path.write_text(text)
    return path


def test_units_in_the_header_are_converted_to_si(tmp_path):
    t_ms = np.arange(0, 101) * 10.0  # 10 ms steps, in ms
    deg = 20 * np.sin(t_ms / 300)
    path = _write(tmp_path, "# logger\nt [ms],delta_sw [deg]\n" + "\n".join(f"{a:g},{float(b)!r}" for a, b in zip(t_ms, deg)))
    trace = jaxsbw.read_trace(path)
    np.testing.assert_allclose(trace.t, t_ms / 1000, rtol=1e-15)
    np.testing.assert_allclose(trace.x, np.deg2rad(deg), rtol=1e-14)
    assert trace.name == "delta_sw" and trace.unit == "rad" and trace.file_unit == "deg"
    assert trace.notes == ("t [ms] converted to s (x 0.001)", "delta_sw [deg] converted to rad (x 0.0174533)")
    # Road heights in mm and cm, a torque in kN m (a column of any name: to SI base units).
    road = jaxsbw.read_trace(_write(tmp_path, "t [s],w [mm]\n0,5\n0.1,-2\n"), column="w")
    np.testing.assert_allclose(road.x, [5e-3, -2e-3], rtol=1e-15)
    cm = jaxsbw.read_trace(_write(tmp_path, "t [s],w [cm],extra [-]\n0,1.5,0\n0.1,2,0\n"), column="w")
    np.testing.assert_allclose(cm.x, [0.015, 0.02], rtol=1e-15)
    torque = jaxsbw.read_trace(_write(tmp_path, "t [s],feedback_torque_dry [kN m]\n0,0.002\n0.1,0.001\n"))
    np.testing.assert_allclose(torque.x, [2.0, 1.0], rtol=1e-14)
    assert torque.unit == "N m"


def test_semicolons_tabs_and_decimal_commas(tmp_path):
    for sep in (";", "\t"):
        path = _write(tmp_path, f"t [s]{sep}delta_sw [rad]\n0{sep}0,25\n0,5{sep}-1,5\n1{sep}2\n")
        trace = jaxsbw.read_trace(path)
        np.testing.assert_array_equal(trace.t, [0.0, 0.5, 1.0])
        np.testing.assert_array_equal(trace.x, [0.25, -1.5, 2.0])
        assert any("decimal commas" in n for n in trace.notes)
    blanks = jaxsbw.read_trace(_write(tmp_path, "t [s]   delta_sw [rad]\n0   1\n1   2\n"))
    np.testing.assert_array_equal(blanks.x, [1.0, 2.0])


def test_time_offset_shifts_a_logger_clock(tmp_path):
    path = _write(tmp_path, "t [s],delta_sw [rad]\n1234.56,0\n1234.57,1\n1234.58,2\n")
    np.testing.assert_allclose(jaxsbw.read_trace(path, time_offset="start").t, [0, 0.01, 0.02], atol=1e-12)
    np.testing.assert_allclose(jaxsbw.read_trace(path, time_offset=1234.55).t, [0.01, 0.02, 0.03], atol=1e-12)
    with pytest.raises(ValueError, match=r"the trace covers 1234.56-1234.58 s; .* time_offset"):
        jaxsbw.resample(*jaxsbw.read_trace(path)[:2], t1=0.02, ctrl_period=0.01)
    with pytest.raises(ValueError, match=r"time_offset='begin' is not allowed"):
        jaxsbw.read_trace(path, time_offset="begin")


@pytest.mark.parametrize(
    "content, kwargs, problem",
    [
        ("t [s],delta_sw\n0,0\n1,0\n", {}, "line 1: column delta_sw has no unit in the header; write it as delta_sw [rad]"),
        ("t,delta_sw [rad]\n0,0\n1,0\n", {}, "line 1: column t has no unit in the header; write it as t [s]"),
        ("t [s],delta_sw [parsec/furlong/bananas]\n0,0\n1,0\n", {}, "which is not a unit jaxsbw knows"),
        ("t [s],w [deg]\n0,0\n1,0\n", dict(column="w"), "column w [deg] cannot be converted to m"),
        ("t [kg],w [m]\n0,0\n1,0\n", dict(column="w"), "column t [kg] cannot be converted to s"),
        ("t [s],delta_sw [rad]\n0,0\n0.01,0\n0.02,0\n0.52,0\n0.53,0\n", {},
         "line 5: a gap of 0.5 s after t=0.02 s, 50 times the median sampling interval 0.01 s"),
        ("t [s],delta_sw [rad]\n0,0\n0.01,0\n0.01,0\n", {}, "line 4: t=0.01 does not increase (the previous is 0.01)"),
        ("t [s],a [m],b [m]\n0,0,0\n1,0,0\n", {}, "line 1: 2 columns besides t (a, b); choose one with column="),
    ],
)
def test_malformed_traces_are_refused_in_one_line_naming_the_line(tmp_path, content, kwargs, problem):
    path = _write(tmp_path, content)
    with pytest.raises(ValueError) as info:
        jaxsbw.read_trace(path, **kwargs)
    message = str(info.value)
    assert "\n" not in message and str(path) in message and problem in message, message


def test_assume_si_reads_a_column_without_unit_in_si(tmp_path):
    trace = jaxsbw.read_trace(_write(tmp_path, "t,delta_sw\n0,0.1\n1,0.2\n"), assume_si=True)
    np.testing.assert_array_equal(trace.x, [0.1, 0.2])
    assert trace.notes == ()


def test_resample_on_the_grid_is_exact_and_off_it_linear():
    t = np.arange(0, 501) * 1e-3
    x = np.sin(3 * t)
    np.testing.assert_array_equal(jaxsbw.resample(t, x, 0.5, 1e-3), x)
    coarse = np.arange(0, 51) * 1e-2  # 100 Hz onto 1 kHz: linear interpolation
    np.testing.assert_allclose(jaxsbw.resample(coarse, np.sin(3 * coarse), 0.5, 1e-3),
                               np.interp(t, coarse, np.sin(3 * coarse)), rtol=0, atol=1e-15)
    with pytest.raises(ValueError, match=r"t1=0.5005 is not allowed with ctrl_period=0.001"):
        jaxsbw.resample(t, x, 0.5005, 1e-3)


def test_resample_anti_aliases_a_finer_trace():
    # 10 kHz onto a 1 kHz grid: a 1 kHz component sampled at the grid's points would alias to a
    # constant offset (plain sampling sees sin at its zero crossings, shifted by a phase: a DC
    # error); the period average removes it, and keeps a slow component to its curvature.
    h = 1e-3
    t = np.arange(0, 10001) * 1e-4
    slow = 0.2 * np.sin(2 * np.pi * 2 * t)
    fast = 0.5 * np.sin(2 * np.pi * 1000 * t + 0.7)
    grid = np.arange(1001) * h
    resampled = jaxsbw.resample(t, slow + fast, 1.0, h)
    plain = np.interp(grid, t, slow + fast)
    inner = slice(1, -1)  # the ends average over half a period
    aliased = np.max(np.abs(plain - 0.2 * np.sin(2 * np.pi * 2 * grid))[inner])
    assert aliased == pytest.approx(0.5 * np.sin(0.7), rel=1e-6)
    # The box average of the slow sine is sin x sinc(f h): 1 - (pi f h)^2 / 6 = 1 - 6.6e-6.
    expected = 0.2 * np.sin(2 * np.pi * 2 * grid) * np.sinc(2 * h)
    assert np.max(np.abs(resampled - expected)[inner]) < 1e-5  # what remains of the fast sine (piecewise linear)


def test_array_inputs_that_no_car_gives_are_refused_with_the_unit_mistake():
    params = jaxsbw.paper_params("dry")
    n = 51
    trace = 0.35 * np.sin(np.linspace(0, 3, n))  # 20 degrees, in rad: fine
    jaxsbw.simulate(params, t1=0.05, steering=trace)
    with pytest.raises(ValueError, match=r"steering reaches 20.05 rad \(3.19 turns\).*is the trace in degrees\?"):
        jaxsbw.simulate(params, t1=0.05, steering=np.rad2deg(trace))
    with pytest.raises(ValueError, match=r"road reaches 9 m of height; .*is the trace in mm or cm\?"):
        jaxsbw.simulate(params, t1=0.05, road=np.full(n, 9.0))


def _one_line_error(argv, capsys):
    code = main(argv)
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1 and "Traceback" not in err, err
    return err


def test_cli_says_what_it_converted_and_reads_string_parameters(tmp_path, capsys):
    t = np.arange(0, 51) * 1e-3
    steer = _write(tmp_path, "t [ms];delta_sw [deg]\n" + "\n".join(f"{a * 1000:g};{str(5 * a).replace('.', ',')}"
                                                                  for a in t))
    out = tmp_path / "out"
    assert main(["simulate", "--surface", "icy", "--t1", "0.05", "--steer", str(steer), "--set", "tire=brush",
                 "--set", "steer_input=step", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "t [ms] converted to s (x 0.001)" in printed and "delta_sw [deg] converted to rad" in printed
    assert "decimal commas read as decimal points" in printed
    lines = (out / "trajectory_icy.csv").read_text().splitlines()
    assert "tire=brush" in lines[0]
    header = lines[2].split(",")
    data = np.array([[float(v) for v in ln.split(",")] for ln in lines[3:]])
    np.testing.assert_allclose(data[:, header.index("delta_sw [rad]")], np.deg2rad(5 * t), rtol=1e-9, atol=1e-15)


@pytest.mark.parametrize(
    "argv, pattern",
    [
        (["simulate", "--set", "VV=20"], "unknown parameter 'VV'; did you mean 'V'?"),
        (["simulate", "--set", "tire=brsh"], "tire='brsh' is not allowed; choose one of ('linear', 'brush', 'magic') or pass a jaxsbw.AbstractTire; did you mean 'brush'?"),
        (["simulate", "--set", "steer_input=stepp"], "steer_input='stepp' is not allowed"),
        (["simulate", "--steer", "stepp"], "did you mean 'step'?"),
        (["simulate", "--set", "mu=50"], "parameter mu=50.0 is not allowed; it must be finite and in [0.05, 2.0]"),
        (["simulate", "--set", "V=0.01"], "parameter V=0.01 is not allowed; it must be finite and >= 1 (m/s)"),
        (["simulate", "--t1", "1.0005"], "t1=1.0005 is not allowed"),
        (["simulate", "--set", "ctrl_period=0.0015", "--t1", "1"], "t1=1.0 is not allowed with the controller's period"),
        (["sweep", "--param", "V=5,10", "--set", "VV=1"], "did you mean 'V'?"),
        (["sweep", "--param", "V=5,10", "--steer", "nofile"], "--steer 'nofile' is not allowed"),
        (["fit", "--target", "feel", "--set", "k_2=1"], "did you mean 'k2'?"),
        (["simulate", "--tire", "slick"], "invalid choice: 'slick'"),
    ],
)
def test_cli_refusals_in_one_line(argv, pattern, tmp_path, capsys):
    err = _one_line_error(argv + ["--out", str(tmp_path / "never")], capsys)
    assert pattern in err, err
    assert not (tmp_path / "never").exists()


def test_cli_no_throw_writes_a_diverged_run_and_throw_names_the_option(tmp_path, capsys):
    road = _write(tmp_path, "t [s],w [m]\n0,0\n0.02,0.9\n0.05,0.9\n", "road.csv")  # a 0.9 m kerb: |x2| > 1 m
    argv = ["simulate", "--surface", "dry", "--t1", "0.05", "--road", str(road), "--set", "k2=2e6"]
    err = _one_line_error(argv + ["--out", str(tmp_path / "a")], capsys)
    assert "simulation failed" in err and "pass --no-throw" in err and "throw=False" not in err, err
    assert main(argv + ["--no-throw", "--out", str(tmp_path / "b")]) == 0
    assert "failed: dry: the loop diverged" in capsys.readouterr().out
    assert (tmp_path / "b" / "trajectory_dry.csv").is_file()


def test_json_outputs_hold_no_nan():
    from jaxsbw._files import json_safe

    value, nulls = json_safe({"a": 1.0, "b": {"dry": float("nan")}, "c": [np.inf, 2]},
                             reasons={"b": "no torque target"})
    assert value == {"a": 1.0, "b": {"dry": None}, "c": [None, 2]}
    assert nulls == {"b.dry": "no torque target", "c[0]": "not a finite number (inf)"}
    json.loads(json.dumps(value, allow_nan=False))


def test_sweep_cli_takes_a_trace_file_and_an_iso8608_road_per_speed(tmp_path, capsys):
    t = np.arange(0, 51) * 1e-3
    steer = _write(tmp_path, "t [s],delta_sw [deg]\n" + "\n".join(f"{a:g},{float(30 * np.sin(20 * a))!r}" for a in t))
    out = tmp_path / "sweep"
    assert main(["sweep", "--param", "V=10,20", "--t1", "0.05", "--steer", str(steer), "--road", "iso8608:C:2",
                 "--preset", "tuned", "--no-plots", "--out", str(out)]) == 0
    assert "delta_sw [deg] converted to rad" in capsys.readouterr().out
    data = np.load(out / "sweep.npz")
    params = jaxsbw.paper_params("dry", preset="tuned")
    steering = np.deg2rad(30 * np.sin(20 * t))
    for i, V in enumerate((10.0, 20.0)):
        road = jaxsbw.iso8608_road("C", V=V, t1=0.05, seed=2)
        one = jaxsbw.simulate(params.replace(V=V), t1=0.05, steering=steering, road=road)
        assert data["metric_peak_feedback_torque"][i] == pytest.approx(float(np.max(np.abs(one.feedback_torque))), rel=1e-12)


@pytest.mark.slow  # compiles a fit; the reader itself is tested by default
def test_fit_simulates_the_measured_inputs_it_is_given():
    t1 = 0.05
    steering = 0.1 * np.sin(np.arange(51) * 0.06)
    road = 2e-3 * np.cos(np.arange(51) * 0.1)
    factors = np.array([[1.0, 2.0, 0.01]])
    traj = jaxsbw.simulate_factors(factors, surfaces=("wet",), t1=t1, steering=steering, road=road)
    one = jaxsbw.simulate(jaxsbw.paper_params("wet", a=1.0, b=2.0, c=0.01), t1=t1, steering=steering, road=road)
    np.testing.assert_allclose(traj.feedback_torque[0], one.feedback_torque, rtol=1e-12, atol=1e-15)
    with pytest.raises(ValueError, match=r"steering reaches .* is the trace in degrees\?"):
        jaxsbw.simulate_factors(factors, surfaces=("wet",), t1=t1, steering=np.rad2deg(steering) * 10)
