"""README's Quickstart and .ci/run stay in step, and README's API tour runs."""

import re
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]


def test_ci_runs_readme_test_command_verbatim():
    readme = (ROOT / "README.md").read_text()
    quickstart = readme.split("## Quickstart", 1)[1].split("\n## ", 1)[0]
    commands = [line.strip() for line in quickstart.splitlines() if line.startswith("    ")]
    assert len(commands) == 2, commands
    install_and_run, install_and_test = commands
    assert "pip install ." in install_and_run and "jaxsbw " in install_and_run
    assert "pytest" in install_and_test
    ci = (ROOT / ".ci" / "run").read_text()
    assert install_and_test in ci.splitlines()


def _tour_blocks():
    readme = (ROOT / "README.md").read_text()
    tour = readme.split("## API tour", 1)[1].split("\n## ", 1)[0]
    blocks = re.findall(r"```python\n(.*?)```", tour, re.S)
    assert len(blocks) == 2
    return [b.replace("t1=10.0", "t1=0.2") for b in blocks]


# Slow (about 20 s): the tour runs every README example; test_readme's other tests keep the
# README's commands and .ci/run in agreement by default.
@pytest.mark.slow
def test_readme_simulation_tour_runs():
    namespace = {}
    exec(compile(_tour_blocks()[0], "README.md", "exec"), namespace)
    assert namespace["batch"].feedback_torque.shape == (3, 201)
    assert float(abs(namespace["dJ_dk2"])) > 0


@pytest.mark.slow  # trains a network, fits, sweeps: about a minute of compilation
def test_readme_whole_tour_runs(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # the tour saves a model file
    namespace = {}
    exec(compile("\n".join(_tour_blocks()), "README.md", "exec"), namespace)
    np.testing.assert_allclose(namespace["fit"].scale_factors[0], [5.0, 2.0, 10.0], rtol=1e-6)
    assert namespace["result"].metrics["peak_feedback_torque"].shape == (6,)
    assert (tmp_path / "dry.mlp").is_file()
