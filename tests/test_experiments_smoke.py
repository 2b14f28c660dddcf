"""Smoke runs of the experiment scripts: each finishes in seconds and checks its own result."""

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest

EXPERIMENTS = Path(__file__).resolve().parent.parent / "experiments"


def _load(name):
    # experiments/ is a folder of scripts, not a package: load the file itself.
    spec = importlib.util.spec_from_file_location(f"experiments_{name}", EXPERIMENTS / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_bench_simulate_smoke(tmp_path):
    bench = _load("bench_simulate")
    results = bench.main(smoke=True, out=tmp_path)
    md, js = tmp_path / "bench_simulate.md", tmp_path / "bench_simulate.json"
    assert md.is_file() and js.is_file()
    assert json.loads(js.read_text())["config"]["smoke"] is True
    assert "| tsit5 |" in md.read_text()
    assert not list(tmp_path.glob(".*.tmp"))  # no temp file left behind by the atomic write
    # The hand-written NumPy model under scipy and jaxsbw under diffrax are the same model:
    # both solve it far below rtol (the step size is stability-capped), so they agree to
    # ~1e-10; 1e-6 leaves margin yet catches a wrong coefficient or sign.
    for signal, diff in results["agreement"]["scipy_vs_jaxsbw"].items():
        assert diff < 1e-6, (signal, diff)
    clipped = results["agreement"]["clipped"]
    assert clipped["fraction_of_samples_at_limit"] > 0.01  # the voltage limit is exercised
    for signal, diff in clipped["scipy_vs_jaxsbw"].items():
        assert diff < 1e-6, ("clipped", signal, diff)
    assert results["jaxsbw"]["surfaces"]["steps"][0] > 0
    assert results["solvers"]["tsit5"]["error"]["delta_fw"] < 1e-6


@pytest.mark.slow  # about 90 s on 2 busy cores: LM compiles for every configuration
def test_train_mlp_smoke(tmp_path):
    experiment = _load("train_mlp")
    result = experiment.main(out=str(tmp_path), smoke=True)
    assert (tmp_path / "results.json").is_file() and (tmp_path / "table6.csv").is_file()
    columns = result["tables_2_and_6"]["columns"]
    # MODEL.md section 6, as measured: Eq. (48) produces the wet column, not dry or icy.
    assert columns["nn_wet"]["can_produce"] and not columns["target_dry"]["can_produce"]
    assert not columns["target_icy"]["can_produce"]
    np.testing.assert_allclose(columns["nn_wet"]["abc"], [0.6, 0.6, 0.6], rtol=1e-4)
    for surface in ("dry", "wet", "icy"):
        row = result["simulated"][surface]
        # Even the smoke run's network (skip term, 60 LM steps) beats the target's variance
        # by many orders of magnitude; a broken training loop would not.
        assert row["lm_skip"]["test_mse_A2"] < 1e-4 * row["target_std_A"] ** 2
