"""Smoke runs, in the default test run, of the experiment scripts whose other smoke tests are
marked slow: each runs its smallest configuration and checks its own result, so that a docs
table can always be regenerated (a signature change in the engine fails here, not months later)."""

import json

import numpy as np
import pytest
from helpers import EXPERIMENTS, load_experiment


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


@pytest.mark.slow  # eager vmap's first call compiles op by op (seconds): over the smoke set's budget
def test_eager_vmap_cost_times_both_ways():
    # The script behind the eager-vmap figure (docs/engine.md): 2 scenarios, 0.01 s, one repeat.
    results = load_experiment("eager_vmap_cost").main(cases=((0.01, 1),), n=2)
    assert set(results) == {(0.01, "eager vmap"), (0.01, "jit(vmap)"), (0.01, "vmap(jit)")}
    assert all(first > 0 and median > 0 for first, median in results.values())


def test_engine_kernels_lists_the_time_loop():
    # The kernels of a chunk of 2 scenarios over 11 samples: the time loop is a while loop.
    assert load_experiment("engine_kernels").main(chunk=2, n=11) >= 1


@pytest.mark.slow  # four programs and two transitions: over the smoke set's budget
def test_relaxation_table_at_one_speed():
    # One speed, 0.05 s of sine: with the 0.4/0.5 m lengths the default gains' loop grows at
    # 20 m/s (docs/choices.md), without them it is damped; the fitted lag is sigma_f / V's order.
    rows = load_experiment("relaxation").main(speeds=(20.0,), t1=0.05)
    plain, relaxed = rows
    assert plain["relax"] == (0.0, 0.0) and plain["spectral_radius"] < 1.0 < relaxed["spectral_radius"]
    assert 0.3 < relaxed["lag_s"] / relaxed["sigma_over_V_s"] < 3.0


_SCRIPTS = sorted(p.stem for p in EXPERIMENTS.glob("*.py") if not p.stem.startswith("_"))
_LIBRARIES = ("peers", "fast_peers")  # imported by the other scripts; no main of their own


@pytest.mark.parametrize("name", _SCRIPTS)
def test_every_experiment_script_loads_and_has_a_main(name):
    # Not a smoke run (most scripts have one, above or `-m slow`): the cheap guard that a
    # refactor of the package has not broken a script's imports or its top-level code.
    module = load_experiment(name)
    assert name in _LIBRARIES or callable(getattr(module, "main", None)), f"experiments/{name}.py has no main()"
