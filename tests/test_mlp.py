"""Tests of the road-feel network (docs/model.md section 6): model, training, data, save/load, loop."""

import re

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxsbw
from jaxsbw._fitting.training import train_loss

SURFACE = "dry"


@pytest.fixture(scope="module")
def sim_data():
    # 8 short scenarios of the documented family: 6 to train, 1 to validate, 1 to test; every
    # 30th sample (50 a scenario): the LM training below costs in proportion to the rows, and
    # at 30 it reaches its target on held-out rows as it does at 15 (3e-13 against 1e-11 A^2,
    # 137 against 126 steps, 15 against 24 CPU s, measured at load 8-9).
    n = 8
    x, y = jaxsbw.make_dataset(SURFACE, n_scenarios=n, t1=1.5, seed=3, subsample=30)
    return jaxsbw.split_by_scenario(x, y, n_scenarios=n, fractions=(6, 1, 1), seed=0)


@pytest.fixture(scope="module")
def trained(sim_data):
    train, val, _ = sim_data
    return jaxsbw.train_mlp(*train, method="lm", validation=val, skip=True, max_steps=400, patience=100,
                            target_mse=1e-11)


def _stopped_on_max_steps():
    """The ConvergenceWarning of a training cut short on purpose (a few steps, to test what it
    returns): expected, so it is asserted here and the run prints none."""
    return pytest.warns(jaxsbw.ConvergenceWarning, match=r"jaxsbw\.train_mlp did not converge: it stopped on 'max_steps'")


def _mse(model, x, y):
    return float(jnp.mean((jax.vmap(model)(jnp.asarray(x)) - jnp.asarray(y)) ** 2))


def test_call_shape_and_vmap_equals_loop(getkey):
    model = jaxsbw.RoadFeelMLP(key=getkey())
    xs = jax.random.normal(getkey(), (5, 3))
    out = jax.vmap(model)(xs)
    assert model(xs[0]).shape == ()
    assert out.shape == (5,)
    # Batched and single matrix products may round differently in the last bit.
    np.testing.assert_allclose(np.asarray(out), np.array([float(model(x)) for x in xs]), rtol=1e-13, atol=1e-15)
    with pytest.raises(ValueError, match=r"shape \(3,\)"):
        model(xs)


def test_gradient_matches_finite_differences(sim_data, getkey):
    (x, y), _, _ = sim_data
    model = jaxsbw.RoadFeelMLP(key=getkey(), **jaxsbw.fit_normalisation(x, y))
    flat, _ = jax.flatten_util.ravel_pytree(model.trainable())
    x, y = jnp.asarray(x), jnp.asarray(y)
    grad = jax.grad(train_loss)(flat, model, x, y)
    # Central differences along random directions: truncation O(h^2) ~ 1e-10, rounding
    # ~ eps / h ~ 1e-10 relative; 1e-6 relative leaves a wide margin yet catches a wrong sign
    # or a missing term.
    h = 1e-5
    for _ in range(3):
        v = jax.random.normal(getkey(), flat.shape)
        fd = (train_loss(flat + h * v, model, x, y) - train_loss(flat - h * v, model, x, y)) / (2 * h)
        assert float(jnp.abs(fd - grad @ v)) <= 1e-6 * float(jnp.abs(grad @ v)) + 1e-12


def test_lm_reaches_target_on_held_out_scenarios(sim_data, trained):
    _, _, test = sim_data
    model, hist = trained
    # The target MSE of 1e-8 A^2 (absolute), on a scenario that neither training nor early
    # stopping saw (currents of hundreds of A).
    assert np.std(test[1]) > 10.0
    assert _mse(model, *test) <= 1e-8
    assert hist.train_mse[-1] < 1e-10 * hist.train_mse[0]
    assert hist.compile_time > 0 and np.all(np.diff(hist.wall_time) >= 0)
    assert hist.val_mse[hist.best_iteration] == np.nanmin(hist.val_mse)


def test_history_reports_normalised_mse(sim_data, trained):
    (_, y), (xv, yv), _ = sim_data
    model, hist = trained
    # The normalised MSE is the MSE over the variance of that set's targets; at the best
    # iteration it is the returned network's, computed here independently.
    np.testing.assert_allclose(hist.train_normalised_mse, hist.train_mse / np.var(y), rtol=1e-14)
    np.testing.assert_allclose(hist.val_normalised_mse, hist.val_mse / np.var(yv), rtol=1e-14)
    assert _mse(model, xv, yv) / np.var(yv) == pytest.approx(hist.val_normalised_mse[hist.best_iteration], rel=1e-8)
    assert hist.train_normalised_mse[0] > 1e-3 and hist.train_normalised_mse[-1] < 1e-12  # -: no units
    lines = hist.csv_text().splitlines()
    columns = lines[1].lstrip("# ").split(",")
    assert columns == ["iteration", "train_mse_A2", "val_mse_A2", "wall_time_s", "train_normalised_mse",
                       "val_normalised_mse"]
    table = np.loadtxt(lines, delimiter=",")
    np.testing.assert_array_equal(table[:, 4], hist.train_normalised_mse)
    with _stopped_on_max_steps():
        _, no_val = jaxsbw.train_mlp(*sim_data[0], max_steps=2)
    assert np.all(np.isnan(no_val.val_normalised_mse)) and np.all(np.isfinite(no_val.train_normalised_mse))
    # The history is a fit result: the network it returned, its losses, its stop.
    assert hist.params is model and hist.losses is hist.train_mse and hist.converged == (hist.stop_reason in
                                                                                          jaxsbw.CONVERGED_REASONS)


@pytest.mark.slow  # 9-14 s; test_history_reports_normalised_mse covers the reporting in the default run
def test_defaults_reach_1e_12_normalised_held_out_mse_on_a_linear_law():
    # The paper's plain 3-10-1 network with every default (no skip term, no validation set),
    # Eq. (48) with Table 1's dry factors at 3,000 points drawn over the box of Table 2's
    # inputs, scored on 1,000 others. 5-14 s on 2 cores.
    box = jaxsbw.paper_table()["inputs"]
    lo, hi = box.min(axis=0), box.max(axis=0)
    rng = np.random.default_rng(1)
    x, x_test = (lo + (hi - lo) * rng.random((n, 3)) for n in (3000, 1000))
    law = np.array([5.0, 2.0, 10.0])
    model, hist = jaxsbw.train_mlp(x, x @ law)
    assert (model.hidden, model.skip, len(hist.iteration) - 1) == (10, False, 500)
    held_out = _mse(model, x_test, x_test @ law) / np.var(x_test @ law)
    assert held_out <= 1e-12, held_out
    assert hist.train_normalised_mse[hist.best_iteration] <= 1e-12


@pytest.mark.slow  # trains through the CLI again; tests/test_cli.py's training run checks the same lines
def test_cli_train_prints_normalised_mse(tmp_path, capsys):
    from jaxsbw._cli import main

    rc = main(["train", "--surface", "icy", "--n-scenarios", "3", "--t1", "0.3", "--subsample", "20",
               "--max-steps", "4", "--accept-unconverged", "--out", str(tmp_path / "out")])
    out = capsys.readouterr().out
    assert rc == 0
    done = next(line for line in out.splitlines() if line.startswith("done:"))
    mse, normalised = (float(v) for v in re.search(r"test MSE (\S+) A\^2 \(normalised (\S+)\)", done).groups())
    assert 0 < normalised < 1 and mse > normalised  # currents of tens of A: variance > 1 A^2
    assert re.search(r"iteration +4 +train MSE \S+ A\^2 \(normalised \S+\)", out)


@pytest.mark.slow  # trains twice more; the trained fixture's tests stay in the default run
def test_lm_beats_first_order_in_iterations(sim_data):
    (x, y), val, _ = sim_data
    mses = {}
    for method in ("lm", "adam", "sgd"):
        _, h = jaxsbw.train_mlp(x, y, method=method, validation=val, max_steps=40, patience=40)
        assert np.nanmin(h.val_mse) < h.val_mse[0]
        mses[method] = np.nanmin(h.val_mse)
    assert mses["lm"] < 1e-3 * min(mses["adam"], mses["sgd"])


def test_deterministic_for_seed(sim_data):
    (x, y), _, _ = sim_data
    with _stopped_on_max_steps():
        a, _ = jaxsbw.train_mlp(x, y, max_steps=5, seed=1)
    with _stopped_on_max_steps():
        b, _ = jaxsbw.train_mlp(x, y, max_steps=5, seed=1)
    with _stopped_on_max_steps():
        c, _ = jaxsbw.train_mlp(x, y, max_steps=5, seed=2)
    assert bool(eqx.tree_equal(a, b))
    assert not np.array_equal(np.asarray(a.w1), np.asarray(c.w1))


def test_training_invariant_to_unit_of_x2(sim_data):
    (x, y), _, _ = sim_data
    x_m = np.array(x, copy=True)
    x_m[:, 0] /= 100.0  # X2 in m instead of cm
    # Five steps, test_deterministic_for_seed's training (its compiled loop): any step that
    # depended on the unit would part the two histories.
    with _stopped_on_max_steps():
        m_cm, h_cm = jaxsbw.train_mlp(x, y, max_steps=5)
    with _stopped_on_max_steps():
        m_m, h_m = jaxsbw.train_mlp(x_m, y, max_steps=5)
    np.testing.assert_allclose(h_m.train_mse, h_cm.train_mse, rtol=1e-6)
    np.testing.assert_allclose(
        np.asarray(jax.vmap(m_m)(x_m)), np.asarray(jax.vmap(m_cm)(x)), rtol=1e-7, atol=1e-7
    )


@pytest.mark.parametrize(
    "inputs, targets, match",
    [
        (np.zeros((4, 2)), np.zeros(4), r"training inputs have shape \(4, 2\)"),
        (np.zeros(4), np.zeros(4), r"training inputs have shape \(4,\)"),
        (np.zeros((4, 3)), np.zeros((4, 1)), r"training targets have shape \(4, 1\)"),
        (np.zeros((4, 3)), np.zeros(5), r"4 rows but targets have 5"),
        (np.array([[0.0, np.nan, 0.0]] * 4), np.zeros(4), r"training inputs contain 4 non-finite"),
        (np.zeros((4, 3)), np.array([0.0, np.inf, 0.0, 0.0]), r"training targets contain 1 non-finite"),
    ],
)
def test_bad_data_raises(inputs, targets, match):
    with pytest.raises(ValueError, match=match):
        jaxsbw.train_mlp(inputs, targets)


def test_bad_options_raise():
    x, y = np.random.default_rng(0).normal(size=(10, 3)), np.zeros(10)
    with pytest.raises(ValueError, match=r"method='bfgs' is not allowed.*'lm', 'adam', 'sgd'"):
        jaxsbw.train_mlp(x, y, method="bfgs")
    with pytest.raises(ValueError, match=r"validation inputs have shape \(3, 6\)"):
        jaxsbw.train_mlp(x, y, validation=(np.zeros((3, 6)), np.zeros(3)))
    with pytest.raises(ValueError, match=r"hidden=0"):
        jaxsbw.train_mlp(x, y, hidden=0)


def test_save_load_identical(tmp_path, trained):
    model, _ = trained
    path = tmp_path / "dry.mlp"
    jaxsbw.save_model(path, model)
    assert [p.name for p in tmp_path.iterdir()] == ["dry.mlp"]  # no temp file left behind
    loaded = jaxsbw.load_model(path)
    assert (loaded.n_inputs, loaded.hidden, loaded.skip) == (model.n_inputs, model.hidden, model.skip)
    xs = jax.random.normal(jax.random.key(0), (20, 3)) * jnp.array([1.0, 0.1, 100.0])
    np.testing.assert_array_equal(np.asarray(jax.vmap(loaded)(xs)), np.asarray(jax.vmap(model)(xs)))
    assert bool(eqx.tree_equal(loaded, model))


def test_bad_files_raise_naming_path(tmp_path, trained):
    model, _ = trained
    good = tmp_path / "good.mlp"
    jaxsbw.save_model(good, model)
    data = good.read_bytes()
    cases = {
        "missing.mlp": None,
        "truncated.mlp": data[: len(data) - 7],
        "header_only.mlp": data[:30],
        "foreign.mlp": b"PK\x03\x04 not a model at all",
        "corrupt.mlp": data[:-1] + bytes([data[-1] ^ 1]),
        "empty.mlp": b"",
    }
    for name, content in cases.items():
        path = tmp_path / name
        if content is not None:
            path.write_bytes(content)
        with pytest.raises(jaxsbw.ModelFileError, match=str(path)):
            jaxsbw.load_model(path)
    assert issubclass(jaxsbw.ModelFileError, ValueError)


def test_simulate_with_network_agrees_with_eq48(trained):
    model, _ = trained
    # A manoeuvre from inside the training family but not one of its draws.
    params = jaxsbw.paper_params(SURFACE, steer_amp=0.3, steer_freq=0.6, V=15.0, road_freq=1.5)
    ref = jaxsbw.simulate(params, t1=1.5)
    net = jaxsbw.simulate(params, t1=1.5, road_feel=model)
    # The current does not feed back into the vehicle states, so they agree exactly and
    # only the current (and the torque, Eq. 49) differ, by the network's error.
    np.testing.assert_array_equal(np.asarray(net.state), np.asarray(ref.state))
    err = np.asarray(net.road_feel_current - ref.road_feel_current)
    assert np.sqrt(np.mean(err**2)) < 1e-3
    assert np.max(np.abs(ref.road_feel_current)) > 10.0
    np.testing.assert_allclose(np.asarray(net.feedback_torque), float(params.Kwm) * np.asarray(net.road_feel_current))


def test_all_surfaces_network_inputs(getkey):
    x = np.ones((4, 3))
    x6 = jaxsbw.add_scale_factors(x, "wet")
    assert x6.shape == (4, 6)
    np.testing.assert_array_equal(x6[:, 3:], np.broadcast_to([3.5, 4.0, 7.0], (4, 3)))
    model = jaxsbw.RoadFeelMLP(n_inputs=6, key=getkey())
    bound = jaxsbw.SurfaceRoadFeel(model, jaxsbw.scale_factors("wet"))
    assert float(bound(jnp.ones(3))) == float(model(jnp.asarray(x6[0])))
    traj = jaxsbw.simulate(jaxsbw.paper_params("wet"), t1=0.05, road_feel=bound)
    assert np.all(np.isfinite(traj.road_feel_current))


def test_dataset_split_by_scenario():
    # The sim_data fixture's shapes (8 scenarios of 1.5 s): its compiled simulation serves.
    x, y = jaxsbw.make_dataset("icy", n_scenarios=8, t1=1.5, seed=0, subsample=15)
    assert x.shape == (800, 3) and y.shape == (800,)
    params = jaxsbw.paper_params("icy")
    np.testing.assert_allclose(y, x @ np.array([float(params.a), float(params.b), float(params.c)]), rtol=1e-12)
    parts = jaxsbw.split_by_scenario(x, y, n_scenarios=8, fractions=(2, 1, 1))
    rows = [{tuple(r) for r in p[0]} for p in parts]
    assert [len(r) for r in rows] == [400, 200, 200]
    assert not (rows[0] & rows[1]) and not (rows[0] & rows[2]) and not (rows[1] & rows[2])
    x2, _ = jaxsbw.make_dataset("icy", n_scenarios=8, t1=1.5, seed=0, subsample=15)
    np.testing.assert_array_equal(x, x2)


def test_paper_table():
    t = jaxsbw.paper_table()
    assert t["inputs"].shape == (17, 3)
    assert t["target_dry"][0] == 1.240002 and t["nn_icy"][-1] == 1.519758
    # docs/model.md section 12: the wet column is linear, I = k (X2 + delta_fw + tau_e) with
    # k = 0.6 in Table 6 and 0.6 / 0.999833 in Table 2; dry and icy are not linear.
    np.testing.assert_allclose(t["nn_wet"], 0.6 * t["inputs"].sum(axis=1), atol=5e-6)
    np.testing.assert_allclose(t["target_wet"], 0.6 / 0.999833 * t["inputs"].sum(axis=1), atol=5e-6)
    for name, linear in (("target_wet", True), ("target_dry", False), ("target_icy", False)):
        abc, *_ = np.linalg.lstsq(t["inputs"], t[name], rcond=None)
        rms = np.sqrt(np.mean((t["inputs"] @ abc - t[name]) ** 2))
        assert (rms < 1e-5) == linear, (name, rms)


def test_training_is_a_fit_problem_whose_warning_names_the_callers_line_in_amperes():
    # train_mlp solves a TrainingProblem by the fits' one `solve`: an unconverged run warns at
    # the caller's line, with the training MSE in A^2 (the driver's loss converted), not the
    # driver's standardised sum of squares.
    rng = np.random.default_rng(1)
    x = rng.normal(size=(8, 3))
    y = 50.0 * np.tanh(x[:, 0]) + 3.0 * x[:, 1] ** 2
    with pytest.warns(jaxsbw.ConvergenceWarning, match="jaxsbw.train_mlp did not converge") as caught:
        _, history = jaxsbw.train_mlp(x, y, hidden=2, max_steps=2, method="adam")
    (warning,) = caught
    assert warning.filename == __file__
    assert f"last two losses {history.train_mse[-2]:.6g}, {history.train_mse[-1]:.6g}" in str(warning.message)
    assert history.train_mse[-1] > 1.0  # A^2: the standardised loss would be of order 1 / N


def test_train_mlp_experiment_defaults_on_a_linear_law(sim_data, trained):
    # experiments/train_mlp.py's measurement of train_mlp's defaults (its --defaults-only), on
    # as many rows as test_history_reports_normalised_mse's two-step run, whose compiled loop
    # it takes: the paper's plain network started in tanh's linear regime fits the linear law
    # on held-out points after two steps.
    from helpers import load_experiment

    (x, _), _, _ = sim_data
    with _stopped_on_max_steps():
        result = load_experiment("train_mlp").defaults_on_linear_law(n_train=len(x), n_test=len(x), seeds=(0,),
                                                                      max_steps=2)
    row = result["seeds"]["0"]
    assert row["iterations"] == 2 and row["held_out_normalised_mse"] < 1e-6, row
    assert result["worst_normalised_mse"] == row["held_out_normalised_mse"] and result["n_train"] == len(x)

