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


_SCRIPTS = sorted(p.stem for p in EXPERIMENTS.glob("*.py") if not p.stem.startswith("_"))
_LIBRARIES = ("peers", "fast_peers")  # imported by the other scripts; no main of their own


@pytest.mark.parametrize("name", _SCRIPTS)
def test_every_experiment_script_loads_and_has_a_main(name):
    # Not a smoke run (most scripts have one, above or `-m slow`): the cheap guard that a
    # refactor of the package has not broken a script's imports or its top-level code.
    module = load_experiment(name)
    assert name in _LIBRARIES or callable(getattr(module, "main", None)), f"experiments/{name}.py has no main()"
