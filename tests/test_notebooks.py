"""Every notebook runs top to bottom in a fresh kernel, at a small size, and is committed
without outputs."""

from pathlib import Path

import nbformat
import pytest
from nbclient import NotebookClient

NOTEBOOKS = sorted((Path(__file__).resolve().parents[1] / "notebooks").glob("*.ipynb"))


def test_there_are_notebooks():
    assert NOTEBOOKS


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.name)
def test_committed_without_outputs(path):
    nb = nbformat.read(path, as_version=4)
    for cell in nb.cells:
        if cell.cell_type == "code":
            assert not cell.outputs and cell.execution_count is None, f"{path.name} has stale outputs"


# The three that train through the simulator take 25-40 s each even at smoke size (06: its
# three compilations of a derivative, 100 s or more on a loaded 2-core machine): they run
# with `-m slow` (their APIs are tested in test_end_to_end.py, test_fit.py, test_mlp.py,
# test_transforms.py).
# 01_tour runs a minute on busy cores; tests/test_readme.py runs the README's simulation tour by default.
HEAVY = {"01_tour.ipynb", "02_training.ipynb", "03_gradient_tuning.ipynb", "06_jax_patterns.ipynb"}
# The explorer runs whole (and then some) in test_feel_explorer_redraws_for_new_values.
RUN_ELSEWHERE = {"05_feel_explorer.ipynb"}


@pytest.mark.parametrize(
    "path",
    [pytest.param(p, marks=pytest.mark.slow) if p.name in HEAVY else p for p in NOTEBOOKS if p.name not in RUN_ELSEWHERE],
    ids=lambda p: p.name,
)
def test_notebook_runs(path, monkeypatch):
    monkeypatch.setenv("JAXSBW_NOTEBOOK_SMOKE", "1")
    monkeypatch.setenv("MPLBACKEND", "Agg")
    nb = nbformat.read(path, as_version=4)
    NotebookClient(nb, timeout=250, kernel_name="python3", resources={"metadata": {"path": str(path.parent)}}).execute()


# Slow (about 17 s); test_notebook_runs runs a notebook by default.
@pytest.mark.slow
def test_feel_explorer_redraws_for_new_values(monkeypatch):
    """The explorer's update function, called with new values, puts the simulation and the
    frequency response of exactly those values into the figure, and its controls drive it:
    choosing the icy surface puts the icy values on the sliders."""
    from nbformat.v4 import new_code_cell

    monkeypatch.setenv("JAXSBW_NOTEBOOK_SMOKE", "1")
    monkeypatch.setenv("MPLBACKEND", "Agg")
    path = next(p for p in NOTEBOOKS if p.name == "05_feel_explorer.ipynb")
    nb = nbformat.read(path, as_version=4)
    nb.cells.append(new_code_cell("""
values = {name: w.value for name, w in controls.items()}
slow = update(**{**values, "V": 10.0})
torque_slow, image_slow = np.abs(torque_line.get_ydata()).max(), canvas.value
fast = update(**{**values, "V": 30.0, "c": 0.004})
torque_fast = np.abs(torque_line.get_ydata()).max()
assert torque_fast != torque_slow
assert canvas.value != image_slow and canvas.value[:4] == b"\\x89PNG"
assert set(fast) == {"compute", "draw", "total", "full_redraw"} and 0 < fast["compute"] < fast["total"]
p = jaxsbw.paper_params("dry", V=30.0, c=0.004, k2=values["k2"], mu=values["mu"], a=values["a"], b=values["b"])
traj = jaxsbw.simulate(p, t1=T1, dt=DT)
np.testing.assert_allclose(torque_line.get_ydata(), traj.feedback_torque, rtol=1e-12)
gain = jaxsbw.frequency_response(p, FREQS, outputs=["feedback_torque"])["feedback_torque"]
np.testing.assert_allclose(gain_line.get_ydata(), 20 * np.log10(np.abs(gain)), rtol=1e-12)
# Curves far outside the drawn limits redraw the axes; the same curves again only blit.
assert update(**{**values, "V": 35.0, "c": 0.02})["full_redraw"]
assert not update(**{**values, "V": 35.0, "c": 0.02})["full_redraw"]
controls["surface"].value = "icy"
icy = jaxsbw.paper_params("icy", preset="tuned")
assert abs(controls["c"].value - float(icy.c)) < 1e-4 and abs(controls["k2"].value - float(icy.k2)) <= 250
assert status.value.startswith("update: ")
"""))
    NotebookClient(nb, timeout=250, kernel_name="python3", resources={"metadata": {"path": str(path.parent)}}).execute()
