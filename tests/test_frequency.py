"""jaxsbw.frequency_response against simulated sines, python-control, loops, finite differences."""

import json

import control
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg

import jaxsbw
from jaxsbw._cli import main
from jaxsbw._model.params import stack_params
from jaxsbw._simulation.frequency import RESPONSE_OUTPUTS

FREQS = [0.5, 2.0, 10.0]  # Hz: below, near and above the position loop's 2.3 Hz mode
STEER_AMP = 0.01  # rad: keeps the voltage far below v_max at 10 Hz (checked)
ROAD_AMP = 1e-3  # m


def _fitted_gains(traj, f, amp, t0, modes=()):
    """Least-squares `G` with `y_k = amp Im(G e^{j w t_k}) + transients` over `t_k >= t0`, per
    signal; `modes` are continuous eigenvalues (1/s) of transients not yet decayed there."""
    t = np.asarray(traj.t)
    keep = t >= t0 - 1e-9
    t = t[keep]
    w = 2 * np.pi * f
    columns = [np.sin(w * t), np.cos(w * t)]
    for lam in modes:
        columns += [np.exp(lam.real * t) * np.cos(lam.imag * t), np.exp(lam.real * t) * np.sin(lam.imag * t)]
    basis = np.stack(columns, axis=1)
    gains = {}
    for name in RESPONSE_OUTPUTS:
        coef, *_ = np.linalg.lstsq(basis, np.asarray(getattr(traj, name))[keep], rcond=None)
        gains[name] = (coef[0] + 1j * coef[1]) / amp  # Im(G e^{jwt}) = Re G sin + Im G cos
    return gains


@pytest.mark.slow  # long simulated sines; test_matches_python_control_on_independently_built_matrices is the default run's oracle
@pytest.mark.parametrize("input", ["delta_sw", "w"])
def test_matches_the_steady_state_of_simulated_sines(input):
    params = jaxsbw.paper_params("dry")
    gains = jaxsbw.frequency_response(params, FREQS, input=input)
    t1, t0 = 6.0, 4.0  # two whole periods of every frequency in the window
    modes = ()
    if input == "w":
        # The steering loop's slowest mode decays at 5.1 1/s (exp(-20) by t0), but the sprung
        # mass of the quarter car, which the road drives, at 0.28 1/s: its free oscillation is
        # fitted beside the sine, with its eigenvalue from the quarter car's own matrix.
        A = np.asarray(jaxsbw.quarter_car_state_space(params)[0])
        lam = np.linalg.eigvals(A)
        modes = lam[(lam.real > -3.0) & (lam.imag > 0)]
        assert len(modes) == 1
    for i, f in enumerate(FREQS):
        # Both inputs as sines, one of them at zero amplitude: one compiled simulation for all.
        amps = dict(steer_amp=STEER_AMP, w_amp=0.0) if input == "delta_sw" else dict(steer_amp=0.0, w_amp=ROAD_AMP)
        traj = jaxsbw.simulate(params.replace(steer_freq=f, road_freq=f, **amps), t1=t1)
        assert np.max(np.abs(traj.motor_voltage)) < 0.5 * float(params.v_max)  # below the clip
        fitted = _fitted_gains(traj, f, STEER_AMP if input == "delta_sw" else ROAD_AMP, t0, modes)
        driven = ("x2", "road_feel_current", "feedback_torque") if input == "w" else RESPONSE_OUTPUTS[:4] + RESPONSE_OUTPUTS[5:]
        for name in RESPONSE_OUTPUTS:
            g = complex(gains[name][i])
            if name in driven:
                assert abs(fitted[name] - g) <= 1e-6 * abs(g), (name, f, fitted[name], g)
            else:  # the other half of the loop does not move
                assert g == 0 and fitted[name] == 0, (name, f, g)


def _signal_rows(x, p):
    s = jaxsbw.loop_signals(x, 0.0, 0.0, 0.0, p)
    return jnp.stack([s[name] for name in RESPONSE_OUTPUTS])


# Compiled once: op by op, the jacobians' many small operations cost seconds to dispatch.
_plant_jacobians = jax.jit(jax.jacfwd(jaxsbw.plant_vector_field, (0, 1)))
_output_rows = jax.jit(jax.jacfwd(_signal_rows))


def _steering_loop(p):
    """The discrete loop from (reference, reference rate) to the outputs, built here from the
    continuous plant (jacobians of `plant_vector_field`), scipy's expm and the controller's
    law written out: `(A, B, C)` over the 13 plant states and the error integral."""
    Ac, bu = (np.asarray(m) for m in _plant_jacobians(jnp.zeros(13), 0.0, jnp.zeros(2), p))
    Ts = p.ctrl_period
    # [[Ac, bu], [0, 0]] exponentiated: e^{Ac Ts} and the held voltage's input column.
    aug = np.zeros((14, 14))
    aug[:13, :13], aug[:13, 13] = Ac * Ts, bu * Ts
    E = scipy.linalg.expm(aug)
    Ad, bd = E[:13, :13], E[:13, 13]
    kp, ki, kd, ff = (float(getattr(p, n)) for n in ("ctrl_kp", "ctrl_ki", "ctrl_kd", "ctrl_ff"))
    velocity_gain = float(p.Kwm / (p.Gr * p.Gmr))
    # u_k = ff vg rdot + kp (r - delta_fw) + ki I + kd (rdot - p18 / Jt); I+ = I + Ts (r - delta_fw)
    k_state = np.zeros(14)
    k_state[6], k_state[5], k_state[13] = -kp, -kd / float(p.Jt), ki
    A = np.zeros((14, 14))
    A[:13] = np.concatenate([Ad, np.zeros((13, 1))], axis=1) + np.outer(bd, k_state)
    A[13, 13], A[13, 6] = 1.0, -Ts
    B = np.zeros((14, 2))
    B[:13, 0], B[:13, 1] = bd * kp, bd * (ff * velocity_gain + kd)
    B[13, 0] = Ts
    C = np.asarray(_output_rows(jnp.zeros(14), p))
    return A, B, C


def test_matches_python_control_on_independently_built_matrices():
    freqs = np.geomspace(0.05, 450.0, 50)
    omega = 2 * np.pi * freqs
    batch = stack_params([jaxsbw.paper_params(s) for s in jaxsbw.SURFACES])
    steer = jaxsbw.frequency_response(batch, freqs)
    road = jaxsbw.frequency_response(batch, freqs, input="w")
    for i, surface in enumerate(jaxsbw.SURFACES):
        p = jaxsbw.paper_params(surface)
        A, B, C = _steering_loop(p)
        sys = control.ss(A, B, C, np.zeros((C.shape[0], 2)), dt=p.ctrl_period)
        H = control.frequency_response(sys, omega).complex  # (outputs, (ref, rate), freqs)
        expected = (H[:, 0] + 1j * omega * H[:, 1]) / float(p.steering_ratio)
        for k, name in enumerate(RESPONSE_OUTPUTS):
            got = np.asarray(steer[name][i])
            np.testing.assert_allclose(got, expected[k], rtol=1e-10, atol=1e-12 * np.max(np.abs(expected[k])))
        # The road drives the quarter car alone, continuously and outside the controller: at
        # the samples its steady state is the continuous response to (w, dw/dt = j w w).
        Aq, Bq, _, _ = (np.asarray(m) for m in jaxsbw.quarter_car_state_space(p))
        x2 = control.ss(Aq, Bq, np.eye(4)[2:3], np.zeros((1, 2)))
        Hq = control.frequency_response(x2, omega).complex[0]
        expected_x2 = Hq[0] + 1j * omega * Hq[1]
        np.testing.assert_allclose(np.asarray(road["x2"][i]), expected_x2, rtol=1e-10)
        current = 100.0 * float(p.a) * expected_x2  # Eq. (48) with X2 in cm
        np.testing.assert_allclose(np.asarray(road["road_feel_current"][i]), current, rtol=1e-10)
        np.testing.assert_allclose(np.asarray(road["feedback_torque"][i]), float(p.Kwm) * current, rtol=1e-10)


def test_batch_equals_a_loop_over_single_params():
    freqs = np.geomspace(0.05, 450.0, 50)
    surfaces = [jaxsbw.paper_params(s, V=v) for s, v in zip(jaxsbw.SURFACES, (8.0, 15.0, 25.0))]
    for input in ("delta_sw", "w"):
        batch = jaxsbw.frequency_response(stack_params(surfaces), freqs, input=input, outputs=["tau_e", "x2"])
        assert set(batch) == {"tau_e", "x2"} and batch["x2"].shape == (3, 50)
        for i, p in enumerate(surfaces):
            single = jaxsbw.frequency_response(p, freqs, input=input, outputs=["tau_e", "x2"])
            for name in ("tau_e", "x2"):
                np.testing.assert_allclose(batch[name][i], single[name], rtol=1e-13, atol=0)
    # The nonlinear tires' linearisation about straight running is the linear tire.
    brush = jaxsbw.frequency_response(surfaces[0].replace(tire="brush"), freqs)["tau_e"]
    np.testing.assert_array_equal(brush, jaxsbw.frequency_response(surfaces[0], freqs)["tau_e"])


# Slow (about 15 s); test_engine's gradient test checks the engine's derivatives by default.
@pytest.mark.slow
def test_gradient_matches_central_differences():
    params = jaxsbw.paper_params("wet")

    def magnitudes(p):
        """|G| at 2 Hz from the handwheel and from the road to the feedback torque."""
        return jnp.stack([jnp.abs(jaxsbw.frequency_response(p, FREQS, input=i)["feedback_torque"][1])
                          for i in ("delta_sw", "w")])

    jacobian = jax.jacrev(magnitudes)(params)  # one reverse pass per magnitude
    for name in ("V", "ctrl_kp", "c", "k2"):
        value = float(getattr(params, name))
        h = 1e-5 * abs(value)
        fd = (magnitudes(params.replace(**{name: value + h})) - magnitudes(params.replace(**{name: value - h}))) / (2 * h)
        # The steering loop and the quarter car meet only in Eq. (48): V, ctrl_kp and c move
        # the handwheel's gain alone, k2 the road's alone (both differences exactly zero there).
        assert np.count_nonzero(fd) == 1, (name, fd)
        np.testing.assert_allclose(np.asarray(getattr(jacobian, name)), fd, rtol=1e-6, atol=0, err_msg=name)


@pytest.mark.parametrize(
    "kwargs, pattern",
    [
        (dict(freqs=[1.0, 0.0]), r"freqs holds 0.0, .*> 0 and < the Nyquist frequency .* = 500 Hz"),
        (dict(freqs=-2.0), r"freqs holds -2.0"),
        (dict(freqs=[500.0]), r"freqs holds 500.0, which is not allowed"),
        (dict(freqs=[np.nan]), r"freqs holds nan"),
        (dict(freqs=[[1.0]]), r"freqs of shape \(1, 1\) is not allowed"),
        (dict(freqs=[]), r"freqs of shape \(0,\) is not allowed"),
        (dict(freqs=[1.0], input="torque"), r"input='torque' is not allowed; choose one of \('delta_sw', 'w'\)"),
        (dict(freqs=[1.0], outputs=["x2", "x3"]), r"outputs='x3' is not allowed; choose names from"),
        (dict(freqs=[1.0], outputs=[]), r"outputs=\(\) is not allowed"),
    ],
)
def test_bad_input_raises_naming_it(kwargs, pattern):
    with pytest.raises(ValueError, match=pattern):
        jaxsbw.frequency_response(jaxsbw.paper_params("dry"), **kwargs)


def test_bad_params_raise():
    with pytest.raises(ValueError, match="params must be a jaxsbw.Params"):
        jaxsbw.frequency_response({"V": 10.0}, [1.0])
    with pytest.raises(ValueError, match=r"parameter V has shape \(2,\); this Params holds one scenario"):
        jaxsbw.paper_params("dry").replace(V=jnp.array([10.0, 20.0]))
    mixed = eqx.tree_at(lambda q: q.V, jaxsbw.paper_params("dry"), jnp.array([10.0, 20.0]))
    with pytest.raises(ValueError, match=r"leaves of shapes .* are not allowed"):
        jaxsbw.frequency_response(mixed, [1.0])
    with pytest.raises(ValueError, match="Nyquist frequency 1/\\(2 ctrl_period\\) = 250 Hz"):
        jaxsbw.frequency_response(jaxsbw.paper_params("dry", ctrl_period=2e-3), [300.0])


def test_cli_writes_bode_plots_and_csv(tmp_path, capsys):
    out = tmp_path / "response"
    argv = ["response", "--surface", "icy", "--fmin", "0.5", "--fmax", "10", "--points", "3", "--set", "V=20"]
    assert main(argv + ["--out", str(out)]) == 0
    assert sorted(p.name for p in out.glob("[!.]*")) == ["bode_icy.png", "response_icy.csv"]  # and a manifest
    lines = (out / "response_icy.csv").read_text().splitlines()
    assert lines[0].startswith("# jaxsbw ") and "surface=icy" in lines[0] and " V=20 " in lines[1]
    header = [line for line in lines if not line.startswith("#")][0].split(",")
    assert header[0] == "f [Hz]" and "delta_sw_to_feedback_torque_re [N m/rad]" in header
    assert "w_to_x2_im [m/m]" in header
    data = np.loadtxt(out / "response_icy.csv", delimiter=",", skiprows=3)  # 2 comment lines, header
    freqs = np.geomspace(0.5, 10.0, 3)
    np.testing.assert_allclose(data[:, 0], freqs, rtol=1e-9)
    expected = jaxsbw.frequency_response(jaxsbw.paper_params("icy", V=20.0), freqs, input="w")["x2"]
    got = data[:, header.index("w_to_x2_re [m/m]")] + 1j * data[:, header.index("w_to_x2_im [m/m]")]
    np.testing.assert_allclose(got, expected, rtol=1e-8)  # the CSV keeps 10 digits


@pytest.mark.parametrize(
    "extra, pattern",
    [
        (["--surface", "snow"], "invalid choice: 'snow'"),
        (["--fmin", "0"], "--fmin=0.0 is not allowed"),
        (["--fmin", "5", "--fmax", "2"], "--fmax=2.0 is not allowed; it must be > --fmin=5.0"),
        (["--fmax", "600"], "--fmax=600.0 is not allowed; it must be below the Nyquist frequency 1/(2 ctrl_period) = 500 Hz"),
        (["--points", "1"], "--points=1 is not allowed"),
        (["--set", "k2=0"], "parameter k2=0.0 is not allowed"),
    ],
)
def test_cli_bad_input_one_line_and_nothing_written(extra, pattern, tmp_path, capsys):
    out = tmp_path / "never"
    assert main(["response"] + extra + ["--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and pattern in err and "Traceback" not in err, err
    assert not out.exists()


def test_frequency_response_experiment_on_one_surface(tmp_path):
    # experiments/frequency_response.py (docs/inputs.md's Bode plots and agreement) on dry, at
    # three points and three check frequencies, the shapes test_cli_writes_bode_plots_and_csv
    # compiled: the simulated sines' steady state is frequency_response's.
    from helpers import load_experiment

    report = load_experiment("frequency_response").main(str(tmp_path), points=3, check_freqs=(2.0, 5.0, 10.0),
                                                         t1=5.0, t0=3.0, surfaces=("dry",))
    assert set(report) == {"dry"}
    for input, errors in report["dry"]["max_relative_error"].items():
        assert errors and max(errors.values()) < 1e-6, (input, errors)
    assert 0 < report["dry"]["peak_voltage_of_checks"] < float(jaxsbw.paper_params("dry").v_max)
    assert json.loads((tmp_path / "results.json").read_text())["points"] == 3
