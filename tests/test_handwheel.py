"""The handwheel side and friction (docs/model.md sections 13-14): the energy balance of the
handwheel's equations, closed forms (the friction's loop widening, the static feel), the
adaptive reference, central differences, and the refusals of combinations without a model."""

import diffrax
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import solve_submodel

import jaxsbw
from jaxsbw._cli.common import parse_overrides
from jaxsbw._model.friction import coulomb_torque
from jaxsbw._model.handwheel import (
    HANDWHEEL_STATES,
    handwheel_energy,
    handwheel_power_balance,
    handwheel_vector_field,
)

ACTUATOR = dict(preset="tuned", handwheel="actuator", road_input="flat")


# --- The handwheel's equations: energy balance -------------------------------------------

def handwheel_inputs(t, theta):
    """Motor voltage (V), then the driver's torque (N m) or intended angle (rad) and its rate."""
    w = 2 * jnp.pi * 1.3
    return jnp.stack([2.0 * jnp.sin(2 * jnp.pi * 7.0 * t), theta[0] * jnp.sin(w * t), theta[0] * w * jnp.cos(w * t)])


def _with_inputs(x, u):
    return x[:9].at[5].set(u[0]).at[7].set(u[1]).at[8].set(u[2])


def handwheel_with_energy(x, u, p):
    hw = _with_inputs(x, u)
    friction = coulomb_torque(hw[1], p.column_friction, p.friction_speed)
    return jnp.concatenate([handwheel_vector_field(hw, friction, p), handwheel_power_balance(hw, friction, p)[None]])


def handwheel_with_energy_wrong_back_emf(x, u, p):
    dx = handwheel_with_energy(x, u, p)
    return dx.at[4].add(2 * p.fm_torque_constant * p.fm_gear * x[3] / p.fm_inductance)  # back-EMF sign flipped


def _energy_defect(field, driver, amplitude, t_end=0.5):
    p = jaxsbw.paper_params("dry", **ACTUATOR, driver=driver, column_friction=0.5)
    ts = np.linspace(0.0, t_end, 201)
    xs = solve_submodel(field, np.zeros(10), handwheel_inputs, p, ts, theta=(amplitude,), stiff=False)
    us = np.asarray(jax.vmap(lambda t: handwheel_inputs(t, jnp.array([amplitude])))(jnp.asarray(ts)))
    H = np.asarray(jax.vmap(lambda x, u: handwheel_energy(_with_inputs(x, u), p))(jnp.asarray(xs), jnp.asarray(us)))
    return H, xs[:, 9]


@pytest.mark.parametrize("driver, amplitude", [("torque", 3.0), ("hands", 0.3)])
def test_handwheel_energy_balance(driver, amplitude):
    """H(t) - H(0) equals the integral of power in minus dissipation, friction's included
    (the tolerance of the actuator's energy test, tests/test_models.py)."""
    H, supplied = _energy_defect(handwheel_with_energy, driver, amplitude)
    assert H.max() > 1e-3  # energy is stored and moved: the check is not vacuous
    scale = np.abs(supplied).max() + H.max()
    np.testing.assert_allclose(H - H[0], supplied, atol=1e-8 * scale)


@pytest.mark.slow
def test_handwheel_energy_balance_detects_a_wrong_sign():
    H, supplied = _energy_defect(handwheel_with_energy_wrong_back_emf, "torque", 3.0, t_end=0.1)
    assert np.max(np.abs(H - H[0] - supplied)) > 1e-3 * np.max(np.abs(H))


# --- Closed forms ---------------------------------------------------------------------

@pytest.mark.parametrize("law", ["coulomb", pytest.param("dahl", marks=pytest.mark.slow)])
def test_column_friction_widens_the_handwheel_torque_loop_by_2_Tc(law):
    """Under a slow sine in "angle" mode the column's Coulomb friction T_c adds T_c sign(omega)
    to the robot's torque and nothing else: the loop at zero angle widens by 2 T_c (by
    2 T_c tanh(omega_0 / omega_s) for the smooth law; Dahl's bristle has slid to +-1 there)."""
    Tc = 0.5
    base = dict(**ACTUATOR, steer_amp=0.5, steer_freq=0.5, friction_law=law)
    runs = [jaxsbw.simulate(jaxsbw.paper_params("dry", **base, column_friction=c), t1=2.0, dt=0.01) for c in (0.0, Tc)]
    t = np.asarray(runs[0].t)
    down, up = np.argmin(np.abs(t - 1.0)), np.argmin(np.abs(t - 2.0))  # the sine's zeros, falling and rising
    torque = np.stack([np.asarray(r.handwheel_torque) for r in runs])
    width = torque[:, up] - torque[:, down]
    assert abs(float(runs[0].delta_sw[up])) < 1e-9 and abs(width[0]) > 0.05  # a loop without friction too
    omega = np.asarray(runs[1].state)[up, jaxsbw.state_names(False, "actuator", ()).index("hw_rate")]
    expected = 2 * Tc * (np.tanh(omega / 0.1) if law == "coulomb" else 1.0)
    assert width[1] - width[0] == pytest.approx(expected, rel=1e-9 if law == "coulomb" else 1e-6)


@pytest.mark.parametrize("driver", [pytest.param("angle", marks=pytest.mark.slow), "torque"])
def test_held_handwheel_feels_the_feedback_torque_of_eq49(driver):
    """At rest the column balances the torsion bar against the motor, whose current tracks
    `-T_fb / (N Kt)`: the hands hold Eq. (49)'s torque. A robot holding an angle applies
    `T_fb`; a driver holding a torque steers until `T_fb` equals it."""
    ramp = dict(steer_input="ramp_hold", steer_t0=0.0, steer_ramp_time=0.5)
    amp = dict(steer_amp=0.3) if driver == "angle" else dict(steer_torque_amp=2.0)
    traj = jaxsbw.simulate(jaxsbw.paper_params("dry", **ACTUATOR, driver=driver, **ramp, **amp), t1=3.0, dt=0.01)
    end = -1
    fb, bar, hands = (float(np.asarray(getattr(traj, k))[end]) for k in
                      ("feedback_torque", "torsion_bar_torque", "handwheel_torque"))
    # Still creeping at 3 s (the active damping slows the last approach): the motor adds
    # c_ad(V) omega_c to T_fb (docs/model.md section 13) and the gear its N^2 c_fm omega_c,
    # which the bar carries too.
    p = jaxsbw.paper_params("dry", **ACTUATOR, driver=driver)
    omega_c = float(np.asarray(traj.state)[end, jaxsbw.state_names(False, "actuator").index("column_rate")])
    damping = float(p.fm_active_damping + p.fm_active_damping_slope * p.V + p.fm_gear**2 * p.fm_damping) * omega_c
    assert fb > 0.5 and abs(damping) < 0.01 * fb
    assert bar == pytest.approx(fb + damping, rel=1e-4) and hands == pytest.approx(fb + damping, rel=1e-4)
    if driver == "torque":
        assert fb + damping == pytest.approx(2.0, rel=1e-4)


# --- Against the adaptive reference ------------------------------------------------------

REFERENCE = jaxsbw.Adaptive(solver=diffrax.Dopri8(), rtol=1e-11, atol=1e-13, max_steps=100000)


# Slow: about 50 s on two shared cores, most of it compiling Dopri8 over the 25-row loop.
@pytest.mark.slow
@pytest.mark.parametrize("driver, law", [("torque", "coulomb"), ("hands", "dahl")])
def test_friction_against_the_adaptive_reference(driver, law):
    """The exponential step with friction (substeps, docs/engine.md) within 1e-6 of every
    signal's peak from diffrax at rtol 1e-11, friction at the column and at the rack."""
    p = jaxsbw.paper_params("dry", preset="tuned", handwheel="actuator", driver=driver, friction_law=law,
                            column_friction=0.5, rack_friction=20.0, steer_torque_amp=3.0, steer_freq=2.0)
    t1 = 0.15 if law == "coulomb" else 0.3
    fast = jaxsbw.simulate(p, t1=t1)
    ref = jaxsbw.simulate(p, t1=t1, integrator=REFERENCE)
    for name in jaxsbw.SIGNAL_UNITS:
        a, b = np.asarray(getattr(fast, name)), np.asarray(getattr(ref, name))
        peak = np.abs(b).max()
        if peak > 0:
            assert np.abs(a - b).max() <= 1e-6 * peak, name


# --- Gradients ---------------------------------------------------------------------------

@pytest.mark.slow  # about 33 s on two shared cores: the reverse pass through the balanced exponential compiles
def test_gradient_of_one_period_through_the_new_parts_matches_central_differences():
    """One controller period of the engine (the ECU's current loop at the sample, the
    exponential step with the friction's forcing and the handwheel's matrix) differentiated
    by `jax.grad` in the parameters of the new parts, against central differences."""
    from jaxsbw._engine.discretisation import discretise
    from jaxsbw._engine.exponential import exponential_advance
    from jaxsbw._engine.sampling import Traces, hold_handwheel
    from jaxsbw._engine.state import engine_rows, initial_state

    base = jaxsbw.paper_params("dry", preset="tuned", handwheel="actuator", driver="torque", column_friction=0.5,
                               rack_friction=20.0, steer_torque_amp=3.0)
    names = ("column_friction", "rack_friction", "tb_stiffness", "fm_kp", "fm_inductance", "friction_speed")
    rows = engine_rows(base)
    rng = np.random.default_rng(0)
    z0 = np.asarray(initial_state(jax.tree.map(lambda x: jnp.asarray(x)[None], base)))
    z0 = z0 + 1e-2 * rng.standard_normal(z0.shape) * (np.arange(rows.size) < rows.steering.stop)[:, None]

    @jax.jit
    def loss(x):
        p = jax.tree.map(lambda v: jnp.asarray(v)[None], base.replace(**dict(zip(names, x))))
        z = hold_handwheel(jnp.asarray(z0), jnp.asarray(3.0), p, Traces())
        advance = exponential_advance(discretise(p, 1), p, 1)
        z = advance(z, jnp.full((1,), 5.0), z[rows["error_integral"]])
        return jnp.sum(z[rows.steering] ** 2)

    x0 = jnp.array([float(getattr(base, n)) for n in names])
    grad = np.asarray(jax.grad(loss)(x0))
    for i, name in enumerate(names):
        h = 1e-5 * float(x0[i])
        e = jnp.zeros(len(names)).at[i].set(h)
        fd = (float(loss(x0 + e)) - float(loss(x0 - e))) / (2 * h)
        assert grad[i] == pytest.approx(fd, rel=1e-5), name
        assert fd != 0, name


@pytest.mark.slow  # about 70 s on two shared cores: the forward-mode rule of the whole loop compiles
def test_gradients_through_the_handwheel_side_match_central_differences():
    base = jaxsbw.paper_params("dry", preset="tuned", handwheel="actuator", driver="torque", column_friction=0.5,
                               rack_friction=20.0, steer_torque_amp=3.0, steer_freq=2.0)
    names = ("column_friction", "rack_friction", "tb_stiffness")

    def loss(x):
        p = base.replace(**dict(zip(names, x)))
        traj = jaxsbw.simulate(p, t1=0.05, dt=0.005)
        return jnp.mean(traj.handwheel_torque * traj.delta_sw) + jnp.mean(traj.torsion_bar_torque**2) \
            + 10 * jnp.mean(traj.delta_fw)

    x0 = jnp.array([float(getattr(base, n)) for n in names])
    grad = np.asarray(jax.grad(loss)(x0))
    for i, name in enumerate(names):
        h = 1e-4 * float(x0[i])
        e = jnp.zeros(len(names)).at[i].set(h)
        fd = (float(loss(x0 + e)) - float(loss(x0 - e))) / (2 * h)
        assert grad[i] == pytest.approx(fd, rel=1e-4, abs=1e-9), name
    assert np.all(grad != 0)


# --- Structure and refusals --------------------------------------------------------------

def test_the_paper_s_model_adds_no_rows():
    p = jaxsbw.paper_params("dry")
    assert (p.handwheel, p.driver, p.friction_law) == ("none", "angle", "none")
    assert jaxsbw.state_names(False) == jaxsbw.STATE_NAMES and len(jaxsbw.STATE_NAMES) == 14
    names = jaxsbw.state_names(False, "actuator", ("rack_bristle", "column_bristle"))
    # After (beta, r): the handwheel side, the bristles, then the quarter car as before.
    assert names[9:20] == HANDWHEEL_STATES + ("rack_bristle", "column_bristle")
    assert names[:9] == jaxsbw.STATE_NAMES[:9] and names[20:] == jaxsbw.STATE_NAMES[9:]
    traj = jaxsbw.simulate(p.replace(road_input="flat", steer_input="step", steer_t0=0.0), t1=0.01)
    np.testing.assert_array_equal(traj.handwheel_torque, traj.feedback_torque)
    np.testing.assert_array_equal(traj.torsion_bar_torque, traj.feedback_torque)


def test_nonzero_friction_selects_the_coulomb_law():
    assert jaxsbw.paper_params("dry", rack_friction=5.0).friction_law == "coulomb"
    p = jaxsbw.paper_params("dry", handwheel="actuator").replace(column_friction=0.5)
    assert p.friction_law == "coulomb"
    assert jaxsbw.paper_params("dry", handwheel="actuator", friction_law="dahl", column_friction=0.5).friction_law == "dahl"


@pytest.mark.parametrize("overrides, words", [
    (dict(handwheel="wheel"), "handwheel='wheel' is not allowed"),
    (dict(handwheel="actuator", driver="feet"), "driver='feet' is not allowed"),
    (dict(friction_law="lugre"), "friction_law='lugre' is not allowed"),
    (dict(driver="torque"), "driver='torque' is not allowed with handwheel='none'"),
    (dict(column_friction=0.5), "column_friction=0.5 is not allowed with handwheel='none'"),
    (dict(friction_law="none", rack_friction=3.0), "rack_friction=3.0 is not allowed with friction_law='none'"),
    (dict(handwheel="actuator", tb_stiffness=0.0), "tb_stiffness=0.0 is not allowed"),
    (dict(handwheel="actuator", column_friction=-1.0), "column_friction=-1.0 is not allowed"),
])
def test_refusals_name_the_parameter(overrides, words):
    with pytest.raises(ValueError, match=words.replace("(", r"\(").replace(")", r"\)")):
        jaxsbw.paper_params("dry", **overrides)


def test_driver_traces_must_match_the_driver():
    p = jaxsbw.paper_params("dry", handwheel="actuator")
    with pytest.raises(ValueError, match="steering_torque is not allowed with driver='angle'"):
        jaxsbw.simulate(p, t1=0.01, steering_torque=np.zeros(11))
    with pytest.raises(ValueError, match="steering is not allowed with driver='torque'"):
        jaxsbw.simulate(p.replace(driver="torque"), t1=0.01, steering=np.zeros(11))


def test_cli_set_reaches_the_structural_fields():
    out = parse_overrides(["handwheel=actuator", "driver=hands", "friction_law=dahl", "column_friction=0.4"])
    assert out == dict(handwheel="actuator", driver="hands", friction_law="dahl", column_friction=0.4)
    assert jaxsbw.paper_params("dry", **out).friction_law == "dahl"


def test_cli_takes_a_driver_torque_trace_with_its_units(tmp_path, capsys):
    from jaxsbw._cli.main import main

    t = np.arange(0, 51) * 1e-3
    trace = tmp_path / "torque.csv"
    trace.write_text("t [s],T_d [N cm]\n" + "\n".join(f"{a:g},{150.0 * np.sin(20 * a):.12g}" for a in t) + "\n")
    out = tmp_path / "out"
    argv = ["simulate", "--surface", "dry", "--t1", "0.05", "--set", "handwheel=actuator", "--set", "driver=torque",
            "--steering-torque", str(trace), "--out", str(out)]
    assert main(argv) == 0
    assert "T_d [N cm] converted to N m (x 0.01)" in capsys.readouterr().out
    lines = (out / "trajectory_dry.csv").read_text().splitlines()
    header = next(ln for ln in lines if ln.startswith("t")).split(",")
    data = np.array([[float(v) for v in ln.split(",")] for ln in lines[lines.index(",".join(header)) + 1:]])
    column = next(i for i, name in enumerate(header) if name.startswith("handwheel_torque"))
    # With driver="torque" the torque at the hands is the driver's own: the trace, in N m.
    np.testing.assert_allclose(data[:, column], 1.5 * np.sin(20 * t), rtol=1e-9, atol=1e-12)
    # One surface only, said in one line.
    assert main(argv[:2] + ["all"] + argv[3:-1] + [str(tmp_path / "out2")]) != 0
    assert "--steering-torque" in capsys.readouterr().err


def test_friction_substeps_experiment_error_falls_with_the_substeps():
    # experiments/friction_substeps.py (docs/engine.md, "Friction") on its first case over
    # 0.05 s: against Dopri8, four substeps are far more accurate than two.
    from helpers import load_experiment

    rows = load_experiment("friction_substeps").main(smoke=True)
    (_, e2), (_, e4) = rows[("torque", "coulomb", 2)], rows[("torque", "coulomb", 4)]
    assert e4 < e2 / 4 and e4 < 1e-4, (e2, e4)
