"""Steady-state handling: closed forms of the bicycle model and the loop, the loop's equilibrium,
the tires' inverses in closed form, gradients against finite differences, slow-ramp simulations."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxsbw
from jaxsbw._model.loop import plant_vector_field

SPEEDS = np.array([5.0, 12.0, 25.0, 40.0])


def _car(**overrides):
    # An understeering car (lr > lf with the rear stiffer): the neutral Table 4 car would make
    # the understeer terms vanish and hide sign errors.
    values = dict(lf=1.1, lr=1.34, Caf=150000.0, Car=190000.0, Cf=140000.0, tp=0.03, tm=0.02, preset="tuned")
    values.update(overrides)
    preset = values.pop("preset")
    return jaxsbw.paper_params("dry", preset=preset, **values)


def _closed_form(p, V):
    """The bicycle model's steady turn and Eqs. (48)-(49) with X2 = 0, written out here."""
    m, lf, lr, Caf, Car = (float(getattr(p, n)) for n in ("m", "lf", "lr", "Caf", "Car"))
    L = lf + lr
    K = m / L * (lr / Caf - lf / Car)
    delta_per_ay = L / V**2 + K
    tau_per_ay = float(p.Cf) * (float(p.tp) + float(p.tm)) * m * lr / (L * Caf)
    torque_per_ay = float(p.Kwm) * (float(p.b) * delta_per_ay + float(p.c) * tau_per_ay)
    return dict(
        K=K,
        yaw_rate_gain=V / (L + K * V**2) / float(p.steering_ratio),
        lateral_acceleration_gain=V**2 / (L + K * V**2) / float(p.steering_ratio),
        sideslip_gradient=lr / V**2 - m * lf / (L * Car),
        torque_gradient=torque_per_ay,
        characteristic_speed=np.sqrt(L / K) if K > 0 else np.inf,
        critical_speed=np.sqrt(-L / K) if K < 0 else np.inf,
        delta_per_ay=delta_per_ay,
    )


@pytest.fixture(scope="module")
def linear_result():
    return jaxsbw.steady_state_handling(_car(), SPEEDS)


def test_linear_tire_matches_the_closed_forms(linear_result):
    r, p = linear_result, _car()
    for i, V in enumerate(SPEEDS):
        cf = _closed_form(p, V)
        np.testing.assert_allclose(r.understeer_gradient[i], cf["K"], rtol=1e-12)
        np.testing.assert_allclose(r.yaw_rate_gain[i], cf["yaw_rate_gain"], rtol=1e-12)
        np.testing.assert_allclose(r.lateral_acceleration_gain[i], cf["lateral_acceleration_gain"], rtol=1e-12)
        np.testing.assert_allclose(r.sideslip_gradient[i], cf["sideslip_gradient"], rtol=1e-12)
        np.testing.assert_allclose(r.characteristic_speed[i], cf["characteristic_speed"], rtol=1e-12)
        assert np.isinf(r.critical_speed[i])
        np.testing.assert_allclose(r.torque_gradient_at_0g[i], cf["torque_gradient"], rtol=1e-12)
        np.testing.assert_allclose(r.torque_gradient_at_0p1g[i], cf["torque_gradient"], rtol=1e-12)
        np.testing.assert_allclose(r.torque_at_0p1g[i], cf["torque_gradient"] * 0.1 * 9.81, rtol=1e-12)
        np.testing.assert_allclose(r.handwheel_angle_at_0p1g[i], 15.0 * cf["delta_per_ay"] * 0.981, rtol=1e-12)
        ay = np.asarray(r.lateral_acceleration[i])
        np.testing.assert_allclose(r.torque[i], cf["torque_gradient"] * ay, rtol=1e-12, atol=1e-14)
        np.testing.assert_allclose(r.understeer[i], cf["K"], rtol=1e-12)
    # Linear torque through the origin: it never returns to zero, and the tire has no limit.
    assert np.all(np.isinf(r.lateral_acceleration_at_zero_torque))
    assert np.all(np.isinf(r.lateral_acceleration_limit))
    assert bool(np.all(r.converged))
    # The default grid runs to 0.95 g for the linear tire.
    np.testing.assert_allclose(r.lateral_acceleration[0, -1], 0.95 * 9.81, rtol=1e-14)


def test_oversteer_gives_the_critical_speed():
    p = _car(lf=1.4, lr=1.04, Caf=190000.0, Car=150000.0)
    r = jaxsbw.steady_state_handling(p, SPEEDS)  # the fixture's shapes: no new compilation
    for i, V in enumerate(SPEEDS):
        cf = _closed_form(p, V)
        assert cf["K"] < 0
        np.testing.assert_allclose(r.critical_speed[i], cf["critical_speed"], rtol=1e-12)
        assert np.isinf(r.characteristic_speed[i])
        np.testing.assert_allclose(r.yaw_rate_gain[i], cf["yaw_rate_gain"], rtol=1e-12)
        np.testing.assert_allclose(r.understeer_gradient[i], cf["K"], rtol=1e-12)


def _equilibrium_state(p, r, i, j):
    """The loop's 14 states in the steady turn of row (i, j), built here from the actuator at
    rest holding tau_e: q16 = Ctr tau_e, q9 = Gmr Cwm Gr tau_e, i = Gmr Gr tau_e / Kwm."""
    tau = float(r.tau_e[i, j])
    current = float(p.Gmr) * float(p.Gr) * tau / float(p.Kwm)
    x = np.zeros(13)
    x[0] = float(p.Lwa) * current
    x[2] = float(p.Gmr) * float(p.Cwm) * float(p.Gr) * tau
    x[4] = float(p.Ctr) * tau
    x[6] = float(r.front_wheel_angle[i, j])
    x[7] = float(r.sideslip[i, j])
    x[8] = float(r.yaw_rate[i, j])
    return jnp.asarray(x), float(p.Rwa) * current


GRID = np.linspace(0.0, 0.95 * 9.81, 40)  # one grid for the saturating tires' tests: one compilation


@pytest.mark.parametrize("tire", [pytest.param("linear", marks=pytest.mark.slow), "brush",
                                  pytest.param("magic", marks=pytest.mark.slow)])
def test_every_steady_turn_is_an_equilibrium_of_the_plant(tire):
    p = _car(tire=tire, V=17.0)
    r = jaxsbw.steady_state_handling(p, [17.0], lateral_accelerations=GRID)
    scale = np.array([1.0] * 13)
    for j in range(0, 40, 3):
        x, voltage = _equilibrium_state(p, r, 0, j)
        np.testing.assert_allclose(float(r.motor_voltage[0, j]), voltage, rtol=1e-12, atol=1e-15)
        dx = np.asarray(plant_vector_field(x, jnp.float64(voltage), jnp.zeros(2), p))
        # Each row against the size of its terms: forces of up to ~1e4 N, moments of ~1e2 N m.
        assert np.max(np.abs(dx) / scale) < 1e-8, (j, dx)
        # The controller holds that voltage with zero error: the integral is Vw / ki.
        u = jaxsbw._model.position_controller.motor_voltage(x[6], 0.0, x[6], 0.0, voltage / float(p.ctrl_ki), p)
        np.testing.assert_allclose(float(u), voltage, rtol=1e-12, atol=1e-15)
    assert bool(np.all(r.converged))
    # The controller holds delta_fw on delta_sw / steering_ratio.
    np.testing.assert_allclose(r.handwheel_angle, r.front_wheel_angle * float(p.steering_ratio), rtol=1e-14)


def _brush_alpha(F, mu, Fz, C):
    f = F / (mu * Fz)
    theta = 1.0 - (1.0 - f) ** (1.0 / 3.0)  # Fy/(mu Fz) = 1 - (1 - theta)^3
    return np.arctan(3.0 * mu * Fz * theta / C)


def _magic_alpha(F, mu, Fz, C_alpha, C=1.3):
    D = mu * Fz
    B = C_alpha / (C * D)
    return np.tan(np.arcsin(F / D) / C) / B


@pytest.mark.parametrize("tire", ["brush", pytest.param("magic", marks=pytest.mark.slow)])
def test_saturating_tires_match_their_inverses_in_closed_form(tire):
    p = _car(tire=tire, mu=0.7, V=22.0)
    r = jaxsbw.steady_state_handling(p, [22.0], lateral_accelerations=GRID * 0.7)
    m, lf, lr, g, mu = (float(getattr(p, n)) for n in ("m", "lf", "lr", "g", "mu"))
    L = lf + lr
    Fzf, Fzr = m * g * lr / L, m * g * lf / L
    ay = np.asarray(r.lateral_acceleration[0])
    np.testing.assert_allclose(ay[-1], 0.95 * mu * g, rtol=1e-14)
    inverse = _brush_alpha if tire == "brush" else _magic_alpha
    alpha_f = inverse(m * lr * ay / L, mu, Fzf, float(p.Caf))
    alpha_r = inverse(m * lf * ay / L, mu, Fzr, float(p.Car))
    np.testing.assert_allclose(r.alpha_f[0], alpha_f, rtol=1e-9, atol=1e-15)
    np.testing.assert_allclose(r.alpha_r[0], alpha_r, rtol=1e-9, atol=1e-15)
    delta = L * ay / 22.0**2 + alpha_f - alpha_r
    np.testing.assert_allclose(r.front_wheel_angle[0], delta, rtol=1e-9, atol=1e-15)
    # The torque from the tire's own moment at that slip: Eq. (49) with X2 = 0.
    tire_obj = jaxsbw.BrushTire() if tire == "brush" else jaxsbw.MagicFormulaTire()
    tau = (tire_obj.aligning_moment(alpha_f, mu=mu, Fz=Fzf, C_alpha=float(p.Cf), trail=float(p.tp))
           + float(p.tm) * tire_obj.lateral_force(alpha_f, mu=mu, Fz=Fzf, C_alpha=float(p.Cf)))
    torque = float(p.Kwm) * (float(p.b) * delta + float(p.c) * np.asarray(tau))
    np.testing.assert_allclose(r.torque[0], torque, rtol=1e-9, atol=1e-13)
    # The limit and the on-centre figures (the tire's slopes at zero slip are the linear ones).
    np.testing.assert_allclose(r.lateral_acceleration_limit[0], mu * g, rtol=1e-14)
    np.testing.assert_allclose(r.understeer_gradient[0], _closed_form(p, 22.0)["K"], rtol=1e-9)
    np.testing.assert_allclose(r.torque_gradient_at_0g[0], _closed_form(p, 22.0)["torque_gradient"], rtol=1e-9)
    # The torque gradient curve is the slope of the torque curve (central differences).
    slope = np.gradient(np.asarray(r.torque[0]), ay)
    np.testing.assert_allclose(r.torque_gradient[0, 2:-2], slope[2:-2], rtol=2e-2)


def test_beyond_the_limit_is_nan_and_the_zero_torque_point():
    # Icy, brush: the limit mu g = 0.981 m/s^2 is 0.1 g itself, so the 0.1 g figures do not exist.
    p = jaxsbw.paper_params("icy", preset="tuned", tire="brush", V=20.0)
    r = jaxsbw.steady_state_handling(p, [20.0], lateral_accelerations=GRID * 0.12)
    assert np.isnan(r.torque_at_0p1g[0]) and np.isnan(r.torque_gradient_at_0p1g[0])
    ay = np.asarray(r.lateral_acceleration[0])
    assert np.all(np.isnan(np.asarray(r.torque[0])[ay >= 0.981]))
    assert np.all(np.isfinite(np.asarray(r.torque[0])[ay < 0.981]))
    assert bool(np.all(r.converged))
    # A negative b (a feel that pulls the wheel into the turn) against c tau_e: once the brush
    # tire's aligning moment falls past its peak the torque returns to zero. The oracle: the
    # steady turn along a fine grid of front slip angles, with the rear axle's slip from the
    # brush model's inverse in closed form, and the first sign change of the torque.
    q = jaxsbw.paper_params("dry", preset="tuned", tire="brush", V=20.0, b=-20.0)
    r = jaxsbw.steady_state_handling(q, [20.0], lateral_accelerations=GRID)
    m, lf, lr, g, V = 1300.0, 1.22, 1.22, 9.81, 20.0
    L = lf + lr
    Fzf, Fzr = m * g * lr / L, m * g * lf / L
    tire = jaxsbw.BrushTire()
    alpha_sl = np.arctan(3.0 * Fzf / 165000.0)
    alpha_f = np.linspace(1e-6, 0.999 * alpha_sl, 400001)
    Fyf = np.asarray(tire.lateral_force(alpha_f, mu=1.0, Fz=Fzf, C_alpha=165000.0))
    ay = Fyf * L / (m * lr)
    alpha_r = _brush_alpha(m * lf * ay / L, 1.0, Fzr, 165000.0)
    delta = L * ay / V**2 + alpha_f - alpha_r
    tau = (np.asarray(tire.aligning_moment(alpha_f, mu=1.0, Fz=Fzf, C_alpha=165000.0, trail=0.035))
           + 0.035 * Fyf)
    torque = 2.0 * (-20.0 * delta + float(q.c) * tau)
    assert torque[10] > 0
    k = np.argmax(torque < 0)
    assert k > 0
    np.testing.assert_allclose(r.lateral_acceleration_at_zero_torque[0], ay[k], rtol=1e-4)


def test_vmapped_over_parameters_and_speeds():
    batch = jaxsbw.stack_params([_car(), _car(b=5.0, Car=170000.0)])
    r = jaxsbw.steady_state_handling(batch, SPEEDS)
    assert r.torque_gradient_at_0p1g.shape == (2, 4) and r.torque.shape == (2, 4, 41)
    for k, p in enumerate([_car(), _car(b=5.0, Car=170000.0)]):
        for i, V in enumerate(SPEEDS):
            cf = _closed_form(p, V)
            np.testing.assert_allclose(r.torque_gradient_at_0p1g[k, i], cf["torque_gradient"], rtol=1e-12)
            np.testing.assert_allclose(r.understeer_gradient[k, i], cf["K"], rtol=1e-12)


@pytest.mark.slow
def test_under_the_users_vmap():
    batch = jaxsbw.stack_params([_car(), _car(b=5.0, Car=170000.0, tire="linear")])
    r = jaxsbw.steady_state_handling(batch, SPEEDS)
    r2 = jax.vmap(lambda p: jaxsbw.steady_state_handling(p, SPEEDS).torque_gradient_at_0g)(batch)
    np.testing.assert_allclose(r2, r.torque_gradient_at_0g, rtol=1e-14)


@pytest.mark.parametrize("tire", ["linear", pytest.param("brush", marks=pytest.mark.slow)])
def test_gradients_match_finite_differences(tire):
    # Brush tire: through the implicit derivative of the Newton solve.
    base = _car(tire=tire, mu=0.8)

    def f(b, c, lr, Caf, mu, V):
        p = base.replace(b=b, c=c, lr=lr, Caf=Caf, mu=mu)
        r = jaxsbw.steady_state_handling(p, jnp.atleast_1d(V), points=3)
        return r.torque_gradient_at_0p1g[0] + r.torque_at_0p1g[0] + 100.0 * r.sideslip_gradient[0]

    x = [float(base.b), float(base.c), float(base.lr), float(base.Caf), float(base.mu), 18.0]
    grads = jax.grad(f, argnums=tuple(range(6)))(*map(jnp.float64, x))
    for k, g in enumerate(grads):
        h = 1e-6 * max(abs(x[k]), 1e-3)
        up, down = list(x), list(x)
        up[k] += h
        down[k] -= h
        fd = (float(f(*map(jnp.float64, up))) - float(f(*map(jnp.float64, down)))) / (2 * h)
        np.testing.assert_allclose(float(g), fd, rtol=1e-5, atol=1e-9)


def test_bad_arguments_are_named():
    p = _car()
    with pytest.raises(ValueError, match="speeds"):
        jaxsbw.steady_state_handling(p, [10.0, -1.0])
    with pytest.raises(ValueError, match="lateral_accelerations"):
        jaxsbw.steady_state_handling(p, [10.0], lateral_accelerations=[1.0, 2.0])
    with pytest.raises(ValueError, match="points"):
        jaxsbw.steady_state_handling(p, [10.0], points=1)


def _ramp(params, V, t1, ramp, amp):
    p = params.replace(V=V, steer_input="ramp_hold", road_input="flat", steer_amp=amp, steer_t0=0.5,
                       steer_ramp_time=ramp)
    return p, jaxsbw.simulate(p, t1=t1, dt=0.01)


def _check_ramp(p, traj, V, hold_rtol, ramp_tol, points=201):
    ay = np.asarray(traj.lateral_acceleration)
    T = np.asarray(traj.feedback_torque)
    t = np.asarray(traj.t)
    r = jaxsbw.steady_state_handling(p, [V], lateral_accelerations=np.linspace(0.0, 1.05 * ay.max(), points))
    grid = np.asarray(r.lateral_acceleration[0])
    steady_T = np.interp(ay, grid, np.asarray(r.torque[0]))
    steady_sw = np.interp(ay, grid, np.asarray(r.handwheel_angle[0]))
    # At the end of the hold the loop is in its steady turn.
    np.testing.assert_allclose(T[-1], steady_T[-1], rtol=hold_rtol)
    np.testing.assert_allclose(np.asarray(traj.delta_sw)[-1], steady_sw[-1], rtol=hold_rtol)
    # Along the slow ramp, within the lag of the yaw response.
    ramp = (t > 1.0) & (t < 0.5 + float(p.steer_ramp_time))
    assert np.max(np.abs(T[ramp] - steady_T[ramp])) < ramp_tol * abs(T[-1])


def test_slow_ramp_simulation_ends_in_the_steady_turn_linear():
    p, traj = _ramp(_car(), 20.0, t1=8.0, ramp=5.0, amp=0.5)
    _check_ramp(p, traj, 20.0, hold_rtol=1e-6, ramp_tol=0.02)


@pytest.mark.slow
@pytest.mark.parametrize("tire", ["brush", "magic"])
def test_slow_ramp_simulation_ends_in_the_steady_turn_saturating(tire):
    # Up to about 0.95 g on dry, where the brush tire's moment has passed its peak. Past the
    # peak the steady turn is reached slowly: after a 3.5-s hold the feedback torque still
    # moves by 6e-5 of itself a second, after 11.5 s by 2e-10, so the hold is 11.5 s.
    p, traj = _ramp(_car(tire=tire), 25.0, t1=24.0, ramp=12.0, amp=1.0)
    assert 6.0 < float(np.max(traj.lateral_acceleration)) < 9.5
    # A fine grid: near the Magic Formula's peak, linear interpolation on 201 points is off by
    # 1.1e-5 of the torque (on 2001 points by 4e-7).
    _check_ramp(p, traj, 25.0, hold_rtol=1e-5, ramp_tol=0.02, points=2001)


def test_cli_handling_writes_csvs_and_plots(tmp_path, capsys):
    from jaxsbw._cli import main as cli_main

    out = tmp_path / "out"
    # The fixture's shapes (4 speeds, 41 points, linear tire): no new compilation.
    rc = cli_main(["handling", "--surface", "dry", "--preset", "tuned", "--speeds", "5,12,25,40", "--out", str(out)])
    assert rc == 0
    text = (out / "handling_dry.csv").read_text().splitlines()
    header = [h for h in text if not h.startswith("#")][0]
    assert header.startswith("speed [m/s],understeer_gradient [rad/(m/s^2)]")
    rows = np.loadtxt(out / "handling_dry.csv", delimiter=",", comments="#", skiprows=3)
    p = jaxsbw.paper_params("dry", preset="tuned")
    names = header.split(",")
    col = [n.split(" [")[0] for n in names].index("torque_gradient_at_0p1g")
    for row, V in zip(rows, [5.0, 12.0, 25.0, 40.0]):
        np.testing.assert_allclose(row[col], _closed_form(p, V)["torque_gradient"], rtol=1e-9)
    curves = np.loadtxt(out / "curves_dry.csv", delimiter=",", comments="#", skiprows=3)
    assert curves.shape[0] == 4 * 41
    for name in ("torque_and_angle_dry.png", "gradients_dry.png"):
        assert (out / name).stat().st_size > 10000
    assert "feedback-torque gradient at 0.1 g" in capsys.readouterr().out


@pytest.mark.parametrize("speeds, message", [("5:40", "START:STOP:COUNT"), ("10,-5", "finite and > 0"),
                                             ("a,b", "numbers")])
def test_cli_handling_rejects_bad_speeds(tmp_path, capsys, speeds, message):
    from jaxsbw._cli import main as cli_main

    out = tmp_path / "out"
    rc = cli_main(["handling", "--speeds", speeds, "--out", str(out)])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and message in err and len(err.splitlines()) == 1 and "--speeds" in err
    assert not out.exists()


def test_handling_table_experiment_checks_the_table_against_slow_ramps():
    # experiments/handling_table.py (docs/handling.md's table) at the four speeds of the
    # fixture and the ramp of test_slow_ramp_simulation_ends_in_the_steady_turn_linear (8 s at
    # dt = 0.01): the compiled programs are theirs. The ramp's torque slope over 0.05-0.15 g is
    # the steady gradient at 0.1 g (the linear tire's is constant), and the hold ends on the
    # steady torque.
    from helpers import load_experiment

    rows = load_experiment("handling_table").main(tires=("linear",), speeds=SPEEDS, ramp_time=5.0, hold_time=2.5)
    assert set(rows) == {("linear", V) for V in SPEEDS}
    for (_, V), row in rows.items():
        np.testing.assert_allclose(row["ramp_slope"], row["gradient_at_0p1g"], rtol=2e-3, err_msg=f"V={V}")
        np.testing.assert_allclose(row["end_of_hold"], row["steady_at_end"], rtol=1e-6, err_msg=f"V={V}")
        assert row["gradient_at_0p1g"] > 0 and 0.15 * 9.81 < row["ay_end"] < 0.25 * 9.81
