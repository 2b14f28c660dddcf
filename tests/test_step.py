"""Step-steer metrics on responses known in closed form, and on one simulated step steer."""

import math
from types import SimpleNamespace

import numpy as np
import pytest
import scipy.optimize

import jaxsbw

DT = 1e-3  # s


def _ideal_step(t_step, t1, signal):
    """A handwheel step between the samples around `t_step` (so its 50% instant, linearly
    interpolated, is exactly `t_step`) and the response `signal(t - t_step)`."""
    t = np.arange(round(t1 / DT) + 1) * DT
    steer = np.where(t > t_step, 0.1, 0.0)
    s = t - t_step
    return SimpleNamespace(t=t, delta_sw=steer, yaw_rate=np.where(s > 0, signal(np.maximum(s, 0.0)), 0.0))


def _second_order(zeta, wn, K):
    wd = wn * math.sqrt(1 - zeta**2)
    return lambda s: K * (1 - np.exp(-zeta * wn * s) * (np.cos(wd * s) + zeta / math.sqrt(1 - zeta**2)
                                                          * np.sin(wd * s)))


def test_first_order_lag():
    tau, K, t_step = 0.4, 2.5, 0.5 - DT / 2
    traj = _ideal_step(t_step, 8.0, lambda s: K * (1 - np.exp(-s / tau)))
    m = jaxsbw.step_response_metrics(traj)
    # The record's last second starts 6.5 s after the step: the mean lags K by ~tau e^-16 K.
    np.testing.assert_allclose(m["steady_state"], K, rtol=1e-6)
    # Linear interpolation of a curve y of curvature y''/y' = -1/tau errs by <= dt^2 / (8 tau).
    np.testing.assert_allclose(m["response_time"], tau * math.log(10), atol=DT**2 / (8 * tau) + 1e-12)
    # A monotone approach has no peak before the steady state: no overshoot, no peak time.
    assert m["overshoot"] == 0.0 and math.isnan(m["peak_response_time"])


@pytest.mark.parametrize("zeta, wn", [(0.3, 10.0), (0.7, 6.0)])
def test_underdamped_second_order(zeta, wn):
    K, t_step = 0.2, 0.3 - DT / 2
    y = _second_order(zeta, wn, K)
    traj = _ideal_step(t_step, 5.0, y)
    m = jaxsbw.step_response_metrics(traj)
    wd = wn * math.sqrt(1 - zeta**2)
    np.testing.assert_allclose(m["steady_state"], K, rtol=1e-6)
    # The peak is the largest sample: its time within half a sample, its value within the
    # curvature over half a sample, |y''| (dt/2)^2 / 2 <= K wn^2 (dt/2)^2 / 2.
    assert abs(m["peak_response_time"] - math.pi / wd) <= DT / 2 + 1e-12
    np.testing.assert_allclose(m["overshoot"], math.exp(-math.pi * zeta / math.sqrt(1 - zeta**2)),
                               atol=wn**2 * (DT / 2) ** 2 / 2 + 1e-9)
    t90 = scipy.optimize.brentq(lambda s: y(s) - 0.9 * K, 1e-9, math.pi / wd, xtol=1e-14)
    np.testing.assert_allclose(m["response_time"], t90, atol=1e-6)


def test_ramp_input_is_timed_from_its_midpoint():
    # A first-order lag driven through a ramp from t0 over T, in closed form; t50 = t0 + T/2.
    tau, K, t0, T = 0.25, -1.5, 0.5, jaxsbw.STEP_STEER_RAMP_TIME
    t = np.arange(6001) * DT  # the last second starts 4.5 s (18 tau) after the ramp
    s = t - t0
    steer = -0.3 * np.clip(s / T, 0.0, 1.0)
    rising = K * (s - tau * (1 - np.exp(-s / tau))) / T
    held = K * (1 - tau / T * (np.exp(-(s - T) / tau) - np.exp(-s / tau)))
    y = np.where(s <= 0, 0.0, np.where(s <= T, rising, held))
    traj = SimpleNamespace(t=t, delta_sw=steer, lateral_acceleration=y)
    m = jaxsbw.step_response_metrics(traj, "lateral_acceleration")

    def closed(sv):
        return K * (1 - tau / T * (math.exp(-(sv - T) / tau) - math.exp(-sv / tau)))

    t90 = t0 + scipy.optimize.brentq(lambda sv: closed(sv) - 0.9 * K, T, 10.0, xtol=1e-14)
    np.testing.assert_allclose(m["steady_state"], K, rtol=1e-5)
    np.testing.assert_allclose(m["response_time"], t90 - (t0 + T / 2), atol=DT**2 / (8 * tau) + 1e-9)
    assert m["overshoot"] == 0.0 and math.isnan(m["peak_response_time"])


def test_batch_equals_rows():
    rows = [_ideal_step(0.2 - DT / 2, 3.0, _second_order(z, 8.0, k)) for z, k in ((0.2, 1.0), (0.5, -3.0))]
    batch = SimpleNamespace(**{name: np.stack([getattr(r, name) for r in rows])
                               for name in ("t", "delta_sw", "yaw_rate")})
    m = jaxsbw.step_response_metrics(batch)
    for i, row in enumerate(rows):
        one = jaxsbw.step_response_metrics(row)
        for key, value in one.items():
            assert m[key].shape == (2,)
            np.testing.assert_array_equal(m[key][i], value)


def test_simulated_step_steer_settles_at_the_bicycle_models_yaw_gain():
    V, Car = 20.0, 200000.0  # a stiffer rear axle: an understeering car (K > 0)
    params = jaxsbw.paper_params("dry", V=V, Car=Car, steer_input="ramp_hold", steer_t0=0.2,
                                 steer_ramp_time=jaxsbw.STEP_STEER_RAMP_TIME, steer_amp=math.radians(20.0),
                                 road_input="flat")
    traj = jaxsbw.simulate(params, t1=3.0)
    yaw = jaxsbw.step_response_metrics(traj, "yaw_rate")
    ay = jaxsbw.step_response_metrics(traj, "lateral_acceleration")
    delta_fw = jaxsbw.step_response_metrics(traj, "delta_fw")["steady_state"]
    # Steady cornering: r / delta = V / (L (1 + K V^2)), K = m (lr / Caf - lf / Car) / L^2.
    p = {k: float(getattr(params, k)) for k in ("m", "lf", "lr", "Caf")}
    L = p["lf"] + p["lr"]
    stability = p["m"] * (p["lr"] / p["Caf"] - p["lf"] / Car) / L**2
    gain = V / (L * (1 + stability * V**2))
    A, B, _, _ = (np.asarray(x) for x in jaxsbw.bicycle_state_space(params))
    np.testing.assert_allclose(-np.linalg.solve(A, B)[1, 0], gain, rtol=1e-12)
    # The last second starts 1.7 s after the step, with the transients not quite gone: measured
    # 5e-6 (yaw rate) and 2e-7 (a_y) from the steady state. A wrong understeer term is 11% off.
    np.testing.assert_allclose(yaw["steady_state"], gain * delta_fw, rtol=5e-5)
    np.testing.assert_allclose(ay["steady_state"], V * yaw["steady_state"], rtol=5e-6)  # dbeta/dt = 0
    assert 0 < yaw["response_time"] < 1.0 and yaw["overshoot"] > 0


def _errors_case(case):
    t = np.arange(3001) * DT
    steer = np.where(t >= 0.5, 0.1, 0.0)
    y = np.where(t >= 0.5, 1.0 - np.exp(-(t - 0.5) / 0.2), 0.0)
    args = dict(t=t, delta_sw=steer, yaw_rate=y)
    if case == "short":
        args = {k: v[:901] for k, v in args.items()}
    elif case == "no_step":
        args["delta_sw"] = np.zeros_like(t)
    elif case == "moving":
        args["delta_sw"] = 0.1 * np.sin(2 * np.pi * 0.5 * t)
    elif case == "zero":
        args["yaw_rate"] = np.zeros_like(t)
    elif case == "nan":
        args["yaw_rate"] = np.where(t > 2.0, np.nan, y)
    return SimpleNamespace(**args)


@pytest.mark.parametrize(
    "case, signal, match",
    [
        ("short", "yaw_rate", r"^traj is not allowed"),
        ("no_step", "yaw_rate", r"^traj\.delta_sw is not allowed"),
        ("moving", "yaw_rate", r"^traj\.delta_sw is not allowed"),
        ("zero", "yaw_rate", r"^signal='yaw_rate' is not allowed: its steady state"),
        ("nan", "yaw_rate", r"^traj\.yaw_rate is not allowed"),
        ("ok", "yaw", r"^signal='yaw' is not allowed; choose one of"),
        ("ok", "t", r"^signal='t' is not allowed"),
        ("ok", "feedback_torque", r"^traj=SimpleNamespace is not allowed"),
    ],
)
def test_bad_inputs_name_the_argument(case, signal, match):
    with pytest.raises(ValueError, match=match):
        jaxsbw.step_response_metrics(_errors_case(case), signal)


def test_a_bad_row_of_a_batch_is_named():
    good, bad = _errors_case("ok"), _errors_case("no_step")
    batch = SimpleNamespace(**{k: np.stack([getattr(good, k), getattr(bad, k)]) for k in ("t", "delta_sw", "yaw_rate")})
    with pytest.raises(ValueError, match=r"at batch index 1"):
        jaxsbw.step_response_metrics(batch)


def test_experiment_writes_only_its_own_section(tmp_path):
    from helpers import load_experiment

    experiment = load_experiment("step_steer")
    doc = tmp_path / "inputs.md"
    experiment.write_section(doc, experiment.SECTION + "\n\nfirst\n")
    assert doc.read_text().startswith("# Inputs and analyses\n") and "first" in doc.read_text()
    doc.write_text(doc.read_text() + "\n## Frequency response\n\ntheirs\n")
    experiment.write_section(doc, experiment.SECTION + "\n\nsecond\n")
    text = doc.read_text()
    assert "first" not in text and "second" in text and "## Frequency response\n\ntheirs\n" in text
    assert text.count(experiment.SECTION) == 1


@pytest.mark.slow  # nine step steers, three tires compiled: about 10 s on 2 cores
def test_experiment_smoke(tmp_path):
    from helpers import load_experiment

    experiment = load_experiment("step_steer")
    result = experiment.main(out=tmp_path, smoke=True)
    rows = result["rows"]
    # The handwheel was sized for 0.4 g in the linear model; the linear tire gets it, and the
    # brush tire on ice (mu = 0.1) stays at its friction limit.
    np.testing.assert_allclose(rows["linear/dry"]["lateral_acceleration"]["steady_state"], 0.4 * 9.81, rtol=1e-3)
    assert rows["brush/icy"]["lateral_acceleration"]["steady_state"] < 0.1 * 9.81 * 1.001
    assert (tmp_path / "results.md").read_text().startswith(experiment.SECTION)


def test_what_the_signal_did_before_the_step_is_not_the_response():
    # A first-order lag after the step, and before it a bump above 90% of the steady state (a
    # road, a transient): the response time is still measured from the step, tau ln 10.
    tau, K, t_step = 0.4, 2.5, 0.5 - DT / 2
    traj = _ideal_step(t_step, 8.0, lambda s: K * (1 - np.exp(-s / tau)))
    before = traj.t < t_step - 0.1
    traj.yaw_rate = np.where(before, 2.0 * K * np.sin(np.pi * traj.t / 0.4) ** 2, traj.yaw_rate)
    m = jaxsbw.step_response_metrics(traj)
    np.testing.assert_allclose(m["response_time"], tau * math.log(10), atol=DT**2 / (8 * tau) + 1e-12)
    assert m["overshoot"] == 0.0  # the bump (2 K) came before the step


def test_experiment_at_a_tiny_size(tmp_path):
    # experiments/step_steer.py with the linear tire only and no anti-windup comparison: the
    # handwheel sized for 0.4 g in the linear model gives 0.4 g on dry.
    from helpers import load_experiment

    experiment = load_experiment("step_steer")
    result = experiment.main(out=tmp_path, smoke=True, tires=("linear",), windup=False)
    rows = result["rows"]
    assert set(rows) == {f"linear/{s}" for s in jaxsbw.SURFACES}
    np.testing.assert_allclose(rows["linear/dry"]["lateral_acceleration"]["steady_state"], 0.4 * 9.81, rtol=1e-3)
    text = (tmp_path / "results.md").read_text()
    assert text.startswith(experiment.SECTION) and text.count("| linear |") == 3
