"""Eq. (48)'s factors scheduled by speed (`FactorSchedule`) and the schedule's tuning.

Oracles: `numpy.interp` and `scipy.interpolate.PchipInterpolator` for the interpolation; the
linear tire's steady-state torque gradient in closed form (docs/handling.md),
`dT/da_y = Kwm [b(V) (L/V^2 + K) + c(V) Cf (tp + tm) m lr / (L Caf)]`, linear in the factors,
so that the schedule that meets a target at the knots is known exactly; central differences.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.interpolate import PchipInterpolator

import jaxsbw
from jaxsbw import FactorSchedule, scheduled_factors

KNOTS = (5.0, 10.0, 20.0, 30.0, 40.0)


def closed_form_gradient(p, V, gb=1.0, gc=1.0):
    """The linear tire's steady torque gradient (N m per m/s^2) at speed V, multipliers gb, gc."""
    p = {k: float(getattr(p, k)) for k in ("Kwm", "b", "c", "lf", "lr", "m", "Caf", "Car", "Cf", "tp", "tm")}
    L = p["lf"] + p["lr"]
    K = p["m"] / L * (p["lr"] / p["Caf"] - p["lf"] / p["Car"])
    return p["Kwm"] * (p["b"] * gb * (L / V**2 + K) + p["c"] * gc * p["Cf"] * (p["tp"] + p["tm"]) * p["m"] * p["lr"]
                       / (L * p["Caf"]))


def test_no_schedule_is_the_papers_law_bit_for_bit():
    p = jaxsbw.paper_params("dry", preset="tuned")
    assert p.feel_schedule is None
    assert all(x is y for x, y in zip(scheduled_factors(p), (p.a, p.b, p.c)))
    x2, d, tau = jnp.array(0.3), jnp.array(0.01), jnp.array(12.0)
    assert float(jaxsbw.eq48_current(x2, d, tau, p)) == float(p.a * x2 + p.b * d + p.c * tau)
    # A schedule of ones is the same law (to one rounding of the interpolation weights).
    ones = p.replace(feel_schedule=FactorSchedule(KNOTS))
    for V in (3.0, 5.0, 12.5, 40.0, 55.0):
        got = scheduled_factors(ones.replace(V=V))
        np.testing.assert_allclose([float(g) for g in got], [float(p.a), float(p.b), float(p.c)], rtol=2e-16)


@pytest.mark.parametrize("interpolation", ["linear", "monotone_cubic"])
def test_interpolation_matches_numpy_and_scipy(interpolation):
    rng = np.random.default_rng(0)
    knots = np.array([2.0, 5.0, 6.0, 15.0, 27.0, 40.0])
    values = rng.uniform(0.2, 3.0, knots.size)
    values[3] = values[2]  # a flat piece: the monotone cubic stays flat on it
    s = FactorSchedule(knots, b=values, interpolation=interpolation)
    V = np.concatenate([np.linspace(0.5, 45.0, 301), knots])
    _, gb, _ = jax.jit(lambda s, V: s.multipliers(V))(s, jnp.asarray(V))
    inside = np.clip(V, knots[0], knots[-1])  # held at the end values outside the knots
    if interpolation == "linear":
        expected = np.interp(inside, knots, values)
    else:
        expected = PchipInterpolator(knots, values)(inside)
    np.testing.assert_allclose(np.asarray(gb), expected, rtol=1e-13, atol=1e-14)


def test_two_knots_and_batches():
    s = FactorSchedule([10.0, 30.0], c=[1.0, 3.0], interpolation="monotone_cubic")
    assert float(s.multipliers(20.0)[2]) == pytest.approx(2.0, rel=1e-15)
    # Stacked scenarios: every multiplier a leaf of shape (B,), the speed (B,).
    p = jaxsbw.paper_params("wet", feel_schedule=FactorSchedule(KNOTS, b=[1, 2, 3, 4, 5]))
    batch = jaxsbw.stack_params([p.replace(V=v) for v in (5.0, 15.0, 40.0)])
    _, b, _ = jax.jit(scheduled_factors)(batch)
    np.testing.assert_allclose(np.asarray(b), float(p.b) * np.array([1.0, 2.5, 5.0]), rtol=1e-15)
    vmapped = jax.jit(jax.vmap(lambda q: scheduled_factors(q)[1]))(batch)
    np.testing.assert_array_equal(np.asarray(vmapped), np.asarray(b))
    with pytest.raises(ValueError, match="feel_schedule"):
        jaxsbw.stack_params([p, jaxsbw.paper_params("wet")])


def test_gradient_in_the_tables_values_against_central_differences():
    """Through the monotone cubic (the nonlinear interpolation) and Eq. (48), by `jax.jacfwd`."""
    p = jaxsbw.paper_params("dry", preset="tuned")
    x = jnp.array([0.4, 0.02, 30.0])
    V = jnp.array([5.0, 7.0, 23.0, 38.0])

    def currents(values):  # (K,) multipliers of b, reversed for c -> (len(V),) currents (A)
        s = FactorSchedule(KNOTS, b=values, c=values[::-1], interpolation="monotone_cubic")
        q = eqx.tree_at(lambda q: (q.V, q.feel_schedule), p, (V, s), is_leaf=lambda v: v is None)
        return jaxsbw.eq48_current(*x, q)

    h = 1e-6
    steps = h * jnp.eye(len(KNOTS))

    @jax.jit
    def both(values):
        fd = jax.vmap(lambda e: (currents(values + e) - currents(values - e)) / (2 * h))(steps).T
        return jax.jacfwd(currents)(values), fd

    jac, fd = both(jnp.array([0.5, 1.0, 1.7, 2.2, 3.5]))
    np.testing.assert_allclose(np.asarray(jac), np.asarray(fd), rtol=1e-7, atol=1e-9)
    assert np.all(np.any(np.asarray(jac) != 0, axis=0))  # every knot's value reaches some speed


def test_steady_state_torque_gradient_with_a_schedule_is_the_closed_form():
    p = jaxsbw.paper_params("dry", preset="tuned")
    gb, gc = np.array([0.25, 1.0, 4.0, 9.0, 16.0]), np.array([1.0, 1.2, 1.5, 1.5, 2.0])
    q = p.replace(feel_schedule=FactorSchedule(KNOTS, b=gb, c=gc))
    speeds = np.array([5.0, 7.5, 10.0, 25.0, 40.0])
    h = jaxsbw.steady_state_handling(q, speeds)
    mult_b, mult_c = np.interp(speeds, KNOTS, gb), np.interp(speeds, KNOTS, gc)
    expected = [closed_form_gradient(p, V, b, c) for V, b, c in zip(speeds, mult_b, mult_c)]
    np.testing.assert_allclose(np.asarray(h.torque_gradient_at_0p1g), expected, rtol=1e-12)


def test_bad_schedules_and_targets_are_refused():
    with pytest.raises(ValueError, match="increasing"):
        FactorSchedule([10.0, 5.0])
    with pytest.raises(ValueError, match=">= 1"):
        FactorSchedule([0.5, 5.0])
    with pytest.raises(ValueError, match="b has 2 values; it must have 3"):
        FactorSchedule([5.0, 10.0, 20.0], b=[1.0, 2.0])
    with pytest.raises(ValueError, match="finite"):
        FactorSchedule([5.0, 10.0], c=[1.0, np.nan])
    with pytest.raises(ValueError, match="interpolation"):
        FactorSchedule([5.0, 10.0], interpolation="cubic")
    with pytest.raises(ValueError, match="feel_schedule"):
        jaxsbw.paper_params("dry", feel_schedule=[1.0, 2.0])
    with pytest.raises(ValueError, match="unknown target 'steering_sensitivity'"):  # the factors cannot move it
        jaxsbw.tune_feel({"steering_sensitivity": 0.5}, speeds=KNOTS)
    with pytest.raises(ValueError, match="one per speed"):
        jaxsbw.tune_feel({"torque_gradient_at_0p1g": [1.0, 2.0]}, speeds=KNOTS)
    with pytest.raises(ValueError, match="underdetermined"):
        jaxsbw.tune_feel({"torque_gradient_at_0p1g": 1.5}, speeds=KNOTS, factors=("b", "c"))
    with pytest.raises(ValueError, match="t1= is not allowed with speeds"):
        jaxsbw.tune_feel({"torque_gradient_at_0p1g": 1.5}, speeds=KNOTS, t1=3.0)
    with pytest.raises(ValueError, match="speeds"):
        jaxsbw.tune_feel({"torque_gradient_at_0p1g": 1.5}, speeds=[10.0])


@pytest.mark.slow
def test_simulate_with_a_schedule_is_simulate_with_the_scheduled_factors():
    p = jaxsbw.paper_params("dry", preset="tuned", V=20.0)
    q = p.replace(feel_schedule=FactorSchedule(KNOTS, a=[1, 1, 3, 1, 1], b=[1, 1, 2, 1, 1], c=[1, 2, 4, 1, 1]))
    got = jaxsbw.simulate(q, t1=0.5)
    ref = jaxsbw.simulate(p.replace(a=3 * p.a, b=2 * p.b, c=4 * p.c), t1=0.5)
    np.testing.assert_array_equal(np.asarray(got.feedback_torque), np.asarray(ref.feedback_torque))
    np.testing.assert_array_equal(np.asarray(got.delta_fw), np.asarray(ref.delta_fw))
    # The warnings read the loop's modes from the scheduled Params (its multipliers padded too).
    assert got.warnings == ref.warnings == ()


@pytest.mark.slow
def test_tuned_schedule_meets_the_target_exactly_at_the_knots():
    """b alone, one figure per knot, no smoothness: the linear tire's closed form gives the answer."""
    p = jaxsbw.paper_params("dry", preset="tuned")

    def target(V):
        return 1.0 + 0.015 * V  # lighter at parking speeds, firmer on the motorway

    r = jaxsbw.tune_feel({"torque_gradient_at_0p1g": target}, "dry", speeds=KNOTS, smoothness=0.0)
    assert r.converged and r.stop_reason == "converged"
    # Closed form: b g_b (L/V^2 + K) Kwm = target - c part, so g_b is known at each knot.
    exact = [(target(V) - closed_form_gradient(p, V, 0.0, 1.0)) / (closed_form_gradient(p, V, 1.0, 0.0)
                                                                  - closed_form_gradient(p, V, 0.0, 0.0))
             for V in KNOTS]
    np.testing.assert_allclose(np.asarray(r.schedule.table()["b"]), exact, rtol=1e-9)
    np.testing.assert_allclose(r.factors[1], float(p.b) * np.asarray(exact), rtol=1e-9)
    np.testing.assert_allclose(r.after["torque_gradient_at_0p1g"], [target(V) for V in KNOTS], rtol=1e-9)
    np.testing.assert_allclose(r.before["torque_gradient_at_0p1g"], [4.64, 1.49, 0.70, 0.55, 0.50], atol=6e-3)
    # result.params is ready for steady_state_handling and simulate.
    h = jaxsbw.steady_state_handling(r.params, np.array(KNOTS))
    np.testing.assert_allclose(np.asarray(h.torque_gradient_at_0p1g), [target(V) for V in KNOTS], rtol=1e-9)
    # With the smoothness penalty (a power law of V is free) and b and c together, close.
    both = jaxsbw.tune_feel({"torque_gradient_at_0p1g": 1.5}, "dry", speeds=KNOTS, factors=("b", "c"),
                            regularisation=1e-3, interpolation="monotone_cubic")
    np.testing.assert_allclose(both.after["torque_gradient_at_0p1g"], 1.5, rtol=0.02)
    assert np.all(both.factors[1:] > 0)  # the log parametrisation keeps every factor's sign


def test_speed_road_feel_gives_the_network_the_scenarios_speed():
    p = jaxsbw.paper_params("dry")
    law = jaxsbw.SpeedRoadFeel(lambda x: x[3] * x[1] + x[0])  # V delta_fw + X2
    one = law.current(jnp.array(0.5), jnp.array(0.01), jnp.array(3.0), p.replace(V=20.0))
    assert float(one) == pytest.approx(20.0 * 0.01 + 0.5, rel=1e-15)
    # The engine's layout: rows over the scenarios (..., B), the speed one per scenario (B,).
    batch = jaxsbw.stack_params([p.replace(V=v) for v in (5.0, 30.0)])
    d = jnp.array([[0.01, 0.02], [0.03, 0.04]])  # (2 samples, B = 2)
    rows = law.current(jnp.zeros_like(d), d, jnp.zeros_like(d), batch)
    np.testing.assert_allclose(np.asarray(rows), d * jnp.array([5.0, 30.0]), rtol=1e-15)


@pytest.mark.slow
def test_a_network_with_the_speed_learns_a_schedule_that_one_without_cannot():
    """`make_dataset(..., with_speed=True)` over speeds, `train_mlp`, then the network in the loop."""
    schedule = FactorSchedule(KNOTS, b=[0.25, 1.0, 4.0, 9.0, 16.0], interpolation="monotone_cubic")
    common = dict(n_scenarios=6, t1=1.0, seed=3, subsample=20, road_input="flat", preset="tuned", feel_schedule=schedule)
    x, y = jaxsbw.make_dataset("dry", with_speed=True, **common)
    assert x.shape[1] == 4 and np.all((x[:, 3] >= 5.0) & (x[:, 3] <= 25.0))
    with_speed, _ = jaxsbw.train_mlp(x, y, hidden=6, skip=True, max_steps=100, seed=0)
    without, _ = jaxsbw.train_mlp(x[:, :3], y, hidden=6, skip=True, max_steps=100, seed=0)
    rms = float(np.sqrt(np.mean(y**2)))
    err_with = float(np.sqrt(jaxsbw.mse(with_speed, x, y))) / rms
    err_without = float(np.sqrt(jaxsbw.mse(without, x[:, :3], y))) / rms
    assert err_with < 0.05 and err_with < 0.3 * err_without
    # In the loop: the scheduled Eq. (48) against the network reading the scenario's speed.
    p = jaxsbw.paper_params("dry", preset="tuned", V=15.0, road_input="flat", feel_schedule=schedule)
    eq48 = jaxsbw.simulate(p, t1=1.0)
    net = jaxsbw.simulate(p, t1=1.0, road_feel=jaxsbw.SpeedRoadFeel(with_speed))
    scale = float(np.max(np.abs(np.asarray(eq48.road_feel_current))))
    assert float(np.max(np.abs(np.asarray(net.road_feel_current - eq48.road_feel_current)))) < 0.1 * scale


def test_feel_schedule_experiment_one_target():
    # experiments/feel_schedule.py (docs/tuning.md, "Feel across speed") for its constant
    # target with the monotone cubic: the tuned gradient is the target at every knot.
    from helpers import load_experiment

    results = load_experiment("feel_schedule").main(targets=(("1.5", 1.5),), interpolations=("monotone_cubic",),
                                                     between=())
    (r, wall), = results.values()
    assert r.converged and wall > 0
    np.testing.assert_allclose(r.after["torque_gradient_at_0p1g"], 1.5, rtol=1e-6)
    assert r.before["torque_gradient_at_0p1g"][0] > 3 * r.before["torque_gradient_at_0p1g"][-1]  # not flat before


# --- The command line: jaxsbw tune, and simulate / handling reading its schedule -----------------


def _read_csv(path) -> dict:
    """A jaxsbw CSV (comment lines first, then `name [unit]` headers) as {name: column}."""
    lines = [line for line in path.read_text().splitlines() if not line.startswith("#")]
    names = [h.split("[", 1)[0].strip() for h in lines[0].split(",")]
    values = np.array([[float(v) for v in line.split(",")] for line in lines[1:]])
    return {n: values[:, i] for i, n in enumerate(names)}


def _cli_error(argv, tmp_path, capsys):
    from jaxsbw._cli.main import main

    out = tmp_path / "never"
    code = main(argv + ["--out", str(out)])
    err = capsys.readouterr().err
    assert code != 0 and len(err.strip().splitlines()) == 1 and "Traceback" not in err, err
    assert not out.exists()
    return err


@pytest.mark.parametrize("argv, pattern", [
    (["tune", "--speeds", "10,20", "--target", "torque_gradient_at_0p1g"], "give NAME=VALUE"),
    (["tune", "--speeds", "10,20", "--target", "torque_gradient_at_0p1g=1,2,3"], "has 3 values; give one, or one per"),
    (["tune", "--speeds", "10,20", "--target", "torque_gradient_at_0p1g=heavy"], "the values must be numbers"),
    (["tune", "--speeds", "10,20", "--target", "wobble=1"], "unknown target 'wobble'"),
    (["tune", "--speeds", "20,10", "--target", "torque_gradient_at_0p1g=1.5"], "strictly increasing"),
    (["tune", "--speeds", "10,20", "--target", "torque_gradient_at_0p1g=1.5", "--factors", "a"], "factors=('a',)"),
    (["tune", "--speeds", "10,20", "--target", "torque_gradient_at_0p1g=1", "--target", "torque_gradient_at_0p1g=2"],
     "given twice"),
])
def test_tune_command_refuses_bad_input_in_one_line(argv, pattern, tmp_path, capsys):
    assert pattern in _cli_error(argv, tmp_path, capsys)


def test_simulate_and_handling_refuse_a_bad_schedule_file_in_one_line(tmp_path, capsys):
    import json

    good = dict(surface="dry", preset="tuned", speeds_m_per_s=[10.0, 20.0], interpolation="linear",
                multipliers=dict(a=[1.0, 1.0], b=[1.0, 2.0], c=[1.0, 1.0]))
    files = {}
    for name, doc in (("good", good), ("nan", dict(good, multipliers=dict(b=[1.0, float("nan")]))),
                      ("short", dict(good, multipliers=dict(b=[1.0])))):
        files[name] = tmp_path / f"{name}.json"
        files[name].write_text(json.dumps(doc))
    (tmp_path / "text.json").write_text("not json")
    base = ["simulate", "--surface", "dry", "--t1", "0.1", "--preset", "tuned", "--schedule"]
    assert "cannot read it" in _cli_error(base + [str(tmp_path / "missing.json")], tmp_path, capsys)
    assert "not a JSON file" in _cli_error(base + [str(tmp_path / "text.json")], tmp_path, capsys)
    assert "must be finite" in _cli_error(base + [str(files["nan"])], tmp_path, capsys)
    assert "b has 1 values; it must have 2" in _cli_error(base + [str(files["short"])], tmp_path, capsys)
    err = _cli_error(["simulate", "--surface", "dry", "--schedule", str(files["good"])], tmp_path, capsys)
    assert "was tuned on preset 'tuned'" in err and "--preset tuned" in err
    err = _cli_error(["handling", "--surface", "wet", "--preset", "tuned", "--schedule", str(files["good"])], tmp_path,
                     capsys)
    assert "was tuned on surface 'dry', not 'wet'" in err
    assert "not allowed together" in _cli_error(base + [str(files["good"]), "--model", "m.eqx"], tmp_path, capsys)


@pytest.mark.slow
def test_tune_command_writes_a_schedule_that_handling_and_simulate_read(tmp_path, capsys):
    import json

    from jaxsbw._cli.main import main

    out = tmp_path / "tuned"
    assert main(["tune", "--speeds", "10,20,30", "--target", "torque_gradient_at_0p1g=1.2,1.4,1.6",
                 "--interpolation", "monotone_cubic", "--smoothness", "0", "--out", str(out)]) == 0
    doc = json.loads((out / "schedule.json").read_text())
    assert doc["converged"] and doc["preset"] == "tuned" and doc["surface"] == "dry"
    np.testing.assert_allclose(doc["after"]["torque_gradient_at_0p1g"], [1.2, 1.4, 1.6], rtol=1e-9)
    # handling reads it: the closed form of the linear tire's gradient with the tuned multipliers.
    assert main(["handling", "--preset", "tuned", "--speeds", "10,20,30", "--schedule", str(out / "schedule.json"),
                 "--out", str(tmp_path / "h")]) == 0
    gradient = _read_csv(tmp_path / "h" / "handling_dry.csv")["torque_gradient_at_0p1g"]
    p = jaxsbw.paper_params("dry", preset="tuned")
    expected = [closed_form_gradient(p, V, gb) for V, gb in zip((10.0, 20.0, 30.0), doc["multipliers"]["b"])]
    np.testing.assert_allclose(gradient, expected, rtol=1e-9)
    np.testing.assert_allclose(gradient, [1.2, 1.4, 1.6], rtol=1e-9)
    # simulate reads it: at V = 20 m/s the feedback torque is that of b times the knot's multiplier.
    assert main(["simulate", "--surface", "dry", "--preset", "tuned", "--set", "V=20", "--t1", "0.2", "--schedule",
                 str(out / "schedule.json"), "--out", str(tmp_path / "s")]) == 0
    torque = _read_csv(next((tmp_path / "s").glob("trajectory_dry*.csv")))["feedback_torque"]
    ref = jaxsbw.simulate(p.replace(V=20.0, b=p.b * doc["multipliers"]["b"][1]), t1=0.2)
    np.testing.assert_allclose(torque, np.asarray(ref.feedback_torque), rtol=1e-9, atol=1e-12)


@pytest.mark.slow
def test_a_weave_target_over_speed_is_met_by_the_simulated_schedule():
    """The weave's torque gradient at 0 g tuned at two speeds (one weave per speed, simulated once,
    the torque linear in the factors); checked by simulating the tuned Params afresh."""
    r = jaxsbw.tune_feel({"torque_gradient_0g": 1.5}, "dry", speeds=[10.0, 27.78], t1=11.0, t_start=1.0, dt=0.01)
    assert r.converged
    np.testing.assert_allclose(r.after["torque_gradient_0g"], 1.5, rtol=1e-9)
    np.testing.assert_allclose(r.before["torque_gradient_0g"], [1.475, 0.564], atol=2e-3)  # one factor set
    for V in (10.0, 27.78):
        p = jaxsbw.weave_params("dry", V=V).replace(feel_schedule=r.params.feel_schedule)
        m = jaxsbw.feel_metrics(jaxsbw.simulate(p, t1=11.0, dt=0.01), t_start=1.0)
        assert float(m["torque_gradient_0g"]) == pytest.approx(1.5, rel=1e-9)
