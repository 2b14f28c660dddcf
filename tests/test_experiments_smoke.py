"""Smoke runs of the experiment scripts: each finishes in seconds and checks its own result."""

import json

import numpy as np
import pytest
from helpers import load_experiment


def _load(name):
    return load_experiment(name)


@pytest.mark.slow  # about 90 s on 2 busy cores: LM compiles for every configuration
def test_train_mlp_smoke(tmp_path):
    experiment = _load("train_mlp")
    result = experiment.main(out=str(tmp_path), smoke=True)
    assert (tmp_path / "results.json").is_file() and (tmp_path / "table6.csv").is_file()
    columns = result["tables_2_and_6"]["columns"]
    # docs/model.md section 12, as measured: Eq. (48) produces the wet column, not dry or icy.
    assert columns["nn_wet"]["can_produce"] and not columns["target_dry"]["can_produce"]
    assert not columns["target_icy"]["can_produce"]
    np.testing.assert_allclose(columns["nn_wet"]["abc"], [0.6, 0.6, 0.6], rtol=1e-4)
    for surface in ("dry", "wet", "icy"):
        row = result["simulated"][surface]
        # Even the smoke run's network (skip term, 60 LM steps) beats the target's variance
        # by many orders of magnitude; a broken training loop would not.
        assert row["lm_skip"]["test_mse_A2"] < 1e-4 * row["target_std_A"] ** 2


# --- Tuning through the simulation (docs/tuning.md): fit_scale_factors, end_to_end, sysid ---

FIT_T1, FIT_DT = 0.5, 0.01  # tests/test_fit.py's grid: the jit-compiled fit is shared


@pytest.mark.slow  # tests/test_fit.py covers recovery in the default run
def test_fit_scale_factors_recovery_smoke():
    experiment = _load("fit_scale_factors")
    rec = experiment.recovery(FIT_T1, FIT_DT)
    # Recovery to 1e-6 relative from factors 2x off; the closed form agrees.
    assert rec["max_relative_error_vs_table_1"] < 1e-6
    assert rec["max_relative_difference_fit_vs_closed_form"] < 1e-6
    assert rec["iterations"] >= 1 and rec["history"][0] > 0.5


@pytest.mark.slow  # tests/test_fit.py checks the same gradients in the default run
def test_fit_scale_factors_gradient_check_smoke():
    experiment = _load("fit_scale_factors")
    # jax.grad through the solve against central differences.
    for name, check in experiment.gradient_check(FIT_T1, FIT_DT).items():
        assert check["max_relative_error"] < 1e-5, (name, check["max_relative_error"])


@pytest.mark.slow  # the feel fit compiles
def test_fit_scale_factors_main_smoke(tmp_path):
    experiment = _load("fit_scale_factors")
    results = experiment.main(smoke=True, out=tmp_path)
    assert (tmp_path / "results.json").is_file() and (tmp_path / "tuning_before_after.png").is_file()
    assert results["recovery"]["max_relative_error_vs_table_1"] < 1e-6
    for loss in ("k2", "scale_factors"):
        assert set(results["gradient_cost"][loss]) == {"grad", "jacfwd"}
        assert all(v["ratio"] > 0 for v in results["gradient_cost"][loss].values())
    after = results["feel_after"]
    assert after["dry"]["in_band"] and after["wet"]["below_previous"] and after["icy"]["below_previous"]


@pytest.mark.slow  # tests/test_sysid.py covers identification in the default run
def test_sysid_smoke(tmp_path):
    experiment = _load("sysid")
    results = experiment.main(smoke=True, out=tmp_path, names=("k2",), noises=(0.0, 0.05), seeds=2,
                              gradients=False)
    assert (tmp_path / "results.md").read_text().count("| k2 | x2 |") == 2
    clean, noisy = results["k2"]["fits"]
    assert clean["max_abs_relative_error"] < 1e-8  # noise-free: the truth, to rounding
    assert 0 < noisy["mean_relative_standard_error"] < 0.1
    # Seed-fixed: both estimates within 4 standard errors, and the fit leaves the noise.
    assert noisy["max_abs_relative_error"] < 4 * noisy["mean_relative_standard_error"]
    assert noisy["residual_rms_over_noise"] == pytest.approx(1.0, rel=0.2)


@pytest.mark.slow  # about a minute: three parameters, two noise levels, gradient checks
def test_sysid_main_smoke(tmp_path):
    experiment = _load("sysid")
    results = experiment.main(smoke=True, out=tmp_path)
    for name in experiment.TRUTH:
        assert results[name]["fits"][0]["max_abs_relative_error"] < 1e-8
        check = results[name]["gradient_check"]
        assert check["relative_error_grad"] < 1e-5 and check["relative_error_jacfwd"] < 1e-5


@pytest.mark.slow  # tests/test_end_to_end.py covers joint training in the default run
def test_end_to_end_smoke(tmp_path):
    experiment = _load("end_to_end")
    results = experiment.main(smoke=True, out=tmp_path, t1=0.3, hidden=4, steps=30, adam_steps=0, n_scenarios=2)
    assert (tmp_path / "results.md").is_file() and json.loads((tmp_path / "results.json").read_text())
    e2e, two = results["end_to_end"], results["two_stage"]
    assert max(e2e["initial_relative_rms_torque_error"]) > 0.03
    # Joint training through the loop reaches the two-stage fit (tests/test_end_to_end.py
    # explains the bounds).
    assert results["end_to_end_reaches_two_stage"] and max(e2e["relative_rms_torque_error"]) < 1e-2
    assert max(two["relative_rms_torque_error"]) < 0.1


# --- Inputs and analyses (docs/inputs.md) ---


@pytest.mark.slow  # tests/test_frequency.py checks the same agreement in the default run
def test_frequency_response_smoke(tmp_path):
    experiment = _load("frequency_response")
    experiment.main(str(tmp_path), smoke=True)
    report = json.loads((tmp_path / "results.json").read_text())["report"]
    for surface, row in report.items():
        for input, errors in row["max_relative_error"].items():
            assert max(errors.values()) < 1e-6, (surface, input, errors)


@pytest.mark.slow  # tests/test_traces.py checks the command line on traces in the default run
def test_measured_trace_smoke(tmp_path):
    experiment = _load("measured_trace")
    result = experiment.main(str(tmp_path), smoke=True)
    assert result["worst"] < 1e-8  # the command's CSV equals the API's run to its digits
    assert (tmp_path / "measured_trace.png").is_file()


@pytest.mark.slow
def test_controller_design_smoke(capsys):
    load_experiment("controller_design").main(smoke=True)
    out = capsys.readouterr().out
    assert "sbw preset" in out and out.count("smallest damping ratio of a steering mode 1-100 Hz: 0.3") == 2


@pytest.mark.slow  # the feel fit's Gauss-Newton loop over three surfaces compiles for about 20 s however short
def test_fit_convergence_smoke():
    # experiments/fit_convergence.py (docs/tuning.md's motorway fit) at the default tests' grid
    # and two steps: the loss falls, and the fit says it stopped on max_steps.
    fit = _load("fit_convergence").main(max_steps=2, t1=FIT_T1, dt=FIT_DT)
    assert fit.stop_reason == "max_steps" and not fit.converged
    assert len(fit.history) == 3 and fit.history[-1] < fit.history[0]


@pytest.mark.slow  # clears JAX's caches and compiles the discrete adjoint's gradient (tens of seconds)
def test_bench_adjoint_smoke():
    # experiments/bench_adjoint.py over 0.05 s, one repeat: both timed, every float leaf.
    out = _load("bench_adjoint").main(t1=0.05, repeats=1)
    (row,) = out["rows"].values()
    assert row["forward_ms"] > 0 and row["grad_ms"] > 0 and row["leaves"] > 40


@pytest.mark.slow  # it compiles the sweep's chunk, the block-start path and the switch pass (20-40 s)
def test_saturating_blocks_smoke():
    experiment = _load("saturating_blocks")
    r = experiment.main(L=16, repeats=0, t1=0.3)
    assert r["block_start_rel_diff_to_step_loop"] < 1e-9  # the block-start path's metrics are the engine's
    assert r["saturating_scenarios"] > 0 and r["switches_max"] > 0  # the sweep crosses the limit
    assert all(v > 0 for v in r["ns_per_scenario_sample"].values())


@pytest.mark.slow  # two processes each compile a program, one of them the adjoint's reverse pass
def test_adjoint_memory_smoke():
    experiment = _load("adjoint_memory")
    forward, grad = experiment.main(t1=0.05)
    assert grad["temp_mib"] > forward["temp_mib"] > 0
    assert 0 < grad["stored_carries_mib"] < grad["store_limit_mib"]


@pytest.mark.slow  # the handwheel side's transitions and simulations compile (tens of seconds)
def test_handwheel_modes_smoke():
    # experiments/handwheel_modes.py at two speeds: a least damped mode per driver, with and
    # without active damping, at each speed, finite.
    experiment = _load("handwheel_modes")
    out = experiment.main(smoke=True)
    steps = out.pop("step")  # the driver-torque step: (peak, final (deg), peak-to-peak per second)
    assert len(out) == 2 * len(experiment.DRIVERS)
    for key, m in out.items():
        assert np.shape(m)[0] == 2 and np.all(np.isfinite(m)), key
    assert set(steps) == {"without active damping", "without, no voltage limit", "defaults"}
    for label, (peak, final, _) in steps.items():
        assert np.isfinite(peak) and np.isfinite(final) and abs(peak) >= abs(final) > 0, label

