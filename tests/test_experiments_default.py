"""Smoke runs, in the default test run, of the experiment scripts whose other smoke tests are
marked slow: each runs its smallest configuration and checks its own result, so that a docs
table can always be regenerated (a signature change in the engine fails here, not months later)."""

import json

import numpy as np
import pytest
from helpers import EXPERIMENTS, load_experiment

import jaxsbw
from jaxsbw._model.params import numeric_names


def test_engine_choices_diffrax_section(tmp_path):
    # docs/engine.md cites this script's diffrax table: diffeqsolve driving the exponential
    # step against the engine's own lax.scan must give the same states.
    experiment = load_experiment("engine_choices")
    experiment.main(smoke=True, only=("diffrax",), out=tmp_path)
    results = json.loads((tmp_path / "engine_choices.json").read_text())
    rows = results["diffrax"]["rows"]
    assert set(rows) == {"1"}
    for row in rows.values():
        assert row["max_difference"] < 1e-12 and row["diffeqsolve_ms"] > 0 and row["scan_ms"] > 0
    assert (tmp_path / "engine_choices.md").is_file()


# On tests/test_engine.py's worker, after its tests: its 0.5-s runs of the linear and the brush
# tire and the brush tire's adaptive reference are programs this smoke run needs.
@pytest.mark.xdist_group("tests/test_engine.py")
def test_bench_simulate_smoke(tmp_path):
    bench = load_experiment("bench_simulate")
    r = bench.main(smoke=True, out=tmp_path)
    assert (tmp_path / "bench_simulate.md").is_file() and json.loads((tmp_path / "bench_simulate.json").read_text())
    assert not list(tmp_path.glob(".*.tmp"))  # no temp file left behind by the atomic write
    # The engine against the adaptive reference and against the independent NumPy loop.
    for name, row in r["accuracy"].items():
        assert row["worst"] < 1e-6, (name, row)
    assert r["numpy_loop_max_peak_difference"] < 1e-9
    assert r["accuracy"]["brush, 22 m/s, 1.2 rad handwheel"]["peak_front_slip_rad"] > 0.05
    # The forward run and one derivative of each mode (the full run's other four are reverse
    # mode in more parameters).
    assert set(r["gradients"]) == set(bench.SMOKE_GRADIENTS)
    assert all(row["best_s"] > 0 and row["temp_bytes"] > 0 for row in r["gradients"].values())
    assert r["fresh_process"]["import_s"] > 0 and r["fresh_process"]["first_call_s"] > 0


# On tests/test_sweep.py's worker: 8 sine scenarios over its 1 s are two of its chunks of 4, and
# two brush-tire scenarios over 1 s its bench_sweep smoke run's chunk of one.
@pytest.mark.xdist_group("tests/test_sweep.py")
def test_bench_peers_smoke(tmp_path):
    bench = load_experiment("bench_peers")
    r = bench.main(smoke=True, out=tmp_path, n=8, brush_n=2, t1=1.0, brush_t1=1.0)
    assert (tmp_path / "bench_peers.md").is_file() and json.loads((tmp_path / "bench_peers.json").read_text())
    assert r["sine"]["jaxsbw"]["at_limit"] >= 2  # the sweep saturates
    for row in (r["sine"]["numba"], r["sine"]["numpy"], r["sine"]["numpy_peers"]):
        assert row["max_rel_diff_to_jaxsbw"] < 1e-9
    assert r["brush"]["numba_rel_diff_to_jaxsbw"] < 1e-9 and r["brush"]["numba_rel_to_adaptive"] < 1e-6
    p0 = jaxsbw.paper_params("dry", V=18.0)  # the leaves bench_peers.gradient differentiates: every nonzero float
    leaves = [n for n in numeric_names() if float(getattr(p0, n)) != 0.0]
    assert r["gradient"]["max_diff_over_largest_log_derivative"] < 1e-5 and r["gradient"]["leaves"] == len(leaves)
    assert r["sine"]["rhs_us"]["max_rel_diff"] < 1e-12
    assert 0 < r["flops"]["numba_gflops"] < r["flops"]["peak_gflops"]


def test_bad_inputs_each_give_a_one_line_error():
    experiment = load_experiment("bad_inputs")
    results, nothing_written = experiment.main(smoke=True)
    assert nothing_written and len(results) > 20
    for label, outcome in results.items():
        assert outcome != "no error", label
        if label.startswith("CLI"):
            assert outcome.startswith("exit 2: ") and "(+" not in outcome, (label, outcome)  # one line
    assert "unknown parameter 'mass'" in results["API: unknown parameter"]
    assert "no column feedback_torque_dry" in results["CLI: fit, target missing a column"]


def test_controller_tracking_reports_a_stable_loop():
    experiment = load_experiment("controller_tracking")
    rows, radii = experiment.main(smoke=True)
    assert len(rows) == 3 and all(np.isfinite(v) for _, _, f in rows for v in f.values())
    # The discrete steering loop over one period is a contraction at every period and stiffness.
    assert all(0 < r < 1 for r in radii.values()), radii


def test_eager_vmap_cost_times_both_ways():
    # The script behind the eager-vmap figure (docs/engine.md): 2 scenarios, 0.01 s, one repeat.
    experiment = load_experiment("eager_vmap_cost")
    results = experiment.main(cases=((0.01, 1),), n=2)
    assert set(results) == {(0.01, "eager vmap"), (0.01, "jit(vmap)"), (0.01, "vmap(jit)"),
                            (0.01, "jit(vmap) all"), (0.01, "vmap(identity)")}
    assert all(first > 0 and 0 < fastest <= median for first, fastest, median in results.values())
    # And what custom_vmap would add (a function of two values: no simulation to compile).
    costs = experiment.custom_vmap_cost(n=2, reps=1)
    assert set(costs) == {"vmap(custom_vmap)", "vmap(identity)", "jit(vmap)"}
    assert all(0 < fastest <= median for _, fastest, median in costs.values())


def test_engine_kernels_lists_the_time_loop():
    # The kernels of a chunk of 2 scenarios over 11 samples: the time loop is a while loop.
    assert load_experiment("engine_kernels").main(chunk=2, n=11) >= 1


_SCRIPTS = sorted(p.stem for p in EXPERIMENTS.glob("*.py") if not p.stem.startswith("_"))
_LIBRARIES = ("peers", "fast_peers")  # imported by the other scripts; no main of their own

# Where each script's smoke run stands in the default run: beside the tests whose compiled
# programs it shares (the same t1, grid and structure), so that it costs little more than its
# own run time.
DEFAULT_SMOKE = {
    "adjoint_memory": "test_engine.py::test_adjoint_experiments_time_and_size_the_gradient",
    "bad_inputs": "test_experiments_default.py::test_bad_inputs_each_give_a_one_line_error",
    "bench_adjoint": "test_engine.py::test_adjoint_experiments_time_and_size_the_gradient",
    "bench_chunks": "test_sweep.py::test_bench_chunks_experiment_tables_one_chunk",
    "bench_peers": "test_experiments_default.py::test_bench_peers_smoke",
    "bench_simulate": "test_experiments_default.py::test_bench_simulate_smoke",
    "bench_sweep": "test_sweep.py::test_bench_sweep_experiment_at_this_file_s_size",
    "controller_design": "test_controller.py::test_controller_design_experiment_at_one_speed",
    "controller_latency": "test_controller_rt.py::test_controller_latency_experiment_at_a_tiny_size",
    "controller_tracking": "test_experiments_default.py::test_controller_tracking_reports_a_stable_loop",
    "eager_vmap_cost": "test_experiments_default.py::test_eager_vmap_cost_times_both_ways",
    "end_to_end": "test_end_to_end.py::test_end_to_end_experiment_at_this_file_s_size",
    "engine_choices": "test_experiments_default.py::test_engine_choices_diffrax_section",
    "engine_kernels": "test_experiments_default.py::test_engine_kernels_lists_the_time_loop",
    "feel_schedule": "test_schedule.py::test_feel_schedule_experiment_one_target",
    "fit_convergence": "test_fit.py::test_fit_convergence_experiment_two_steps",
    "fit_scale_factors": "test_fit.py::test_fit_scale_factors_experiment_recovers_table_1_and_checks_its_gradients",
    "frequency_response": "test_frequency.py::test_frequency_response_experiment_on_one_surface",
    "friction_substeps": "test_handwheel.py::test_friction_substeps_experiment_error_falls_with_the_substeps",
    "handling_table": "test_handling.py::test_handling_table_experiment_checks_the_table_against_slow_ramps",
    "handwheel_modes": "test_handwheel_loop.py::test_handwheel_modes_experiment_at_one_speed",
    "iso8608_psd": "test_road.py::test_experiment_smoke",
    "measured_trace": "test_traces.py::test_measured_trace_experiment_through_the_command",
    "relaxation": "test_relaxation.py::test_relaxation_experiment_at_one_speed",
    "reproduction_doc": "test_reproduce.py::test_reproduction_doc_experiment_writes_the_page_and_its_figures",
    "saturating_blocks": "test_sweep.py::test_saturating_blocks_experiment_at_the_block_start_test_s_size",
    "step_steer": "test_step.py::test_experiment_at_a_tiny_size",
    "sysid": "test_sysid.py::test_sysid_experiment_at_the_default_tests_size",
    "tires_and_feel": "test_feel.py::test_tires_and_feel_experiment_at_the_weave_s_length",
    "trace_substeps": "test_traces.py::test_trace_substeps_experiment_smoke",
    "train_mlp": "test_mlp.py::test_train_mlp_experiment_defaults_on_a_linear_law",
}


@pytest.mark.parametrize("name", _SCRIPTS)
def test_every_experiment_script_loads_and_has_a_main(name):
    # Not a smoke run (most scripts have one, above or `-m slow`): the cheap guard that a
    # refactor of the package has not broken a script's imports or its top-level code.
    module = load_experiment(name)
    assert name in _LIBRARIES or callable(getattr(module, "main", None)), f"experiments/{name}.py has no main()"


def test_every_experiment_script_has_a_smoke_run_in_the_default_run():
    # A new script must be listed above; each default smoke test named must exist and not be
    # marked slow.
    tests = EXPERIMENTS.parent / "tests"
    assert sorted(set(DEFAULT_SMOKE) | set(_LIBRARIES)) == _SCRIPTS
    for script, where in DEFAULT_SMOKE.items():
        file, name = where.split("::")
        lines = (tests / file).read_text().splitlines()
        index = next((i for i, line in enumerate(lines) if line.startswith(f"def {name}(")), None)
        assert index is not None, f"{where} (the smoke run of experiments/{script}.py) does not exist"
        decorators = []
        for line in reversed(lines[:index]):
            if not line.startswith("@"):
                break
            decorators.append(line)
        assert not any("mark.slow" in d for d in decorators), f"{where} is marked slow"
        body = "\n".join(lines[index:index + 40])
        assert f'load_experiment("{script}")' in body or f'_load("{script}")' in body, where
