"""README's Quickstart and .ci/run stay in step, and README's API tour runs."""

import re
from pathlib import Path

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


def test_readme_api_tour_runs():
    readme = (ROOT / "README.md").read_text()
    code = re.search(r"## API tour\n\n```python\n(.*?)```", readme, re.S).group(1)
    code = code.replace("t1=10.0", "t1=0.2").replace("(10001,)", "")
    namespace = {}
    exec(compile(code, "README.md", "exec"), namespace)
    assert namespace["batch"].feedback_torque.shape == (3, 201)
    assert float(abs(namespace["dJ_dk2"])) > 0
