"""The main job: `jaxsbw reproduce` writes every table, figure and the report."""

import contextlib
import io
import json

import numpy as np
import pytest
from helpers import load_experiment

import jaxsbw
from jaxsbw._cli import main
from jaxsbw._report.reproduction import eq48_columns, table6_relations


@pytest.fixture(scope="module")
def reproduced(tmp_path_factory):
    """`jaxsbw reproduce --smoke` once for this file: `(its directory, what it printed)`."""
    out = tmp_path_factory.mktemp("reproduce") / "rep"
    printed = io.StringIO()
    # The smoke run's networks train for 60 steps only and stop on max_steps on purpose: their
    # ConvergenceWarnings are expected (any other warning still shows: pytest.warns re-emits it).
    with contextlib.redirect_stdout(printed), pytest.warns(
            jaxsbw.ConvergenceWarning, match=r"jaxsbw\.train_mlp did not converge: it stopped on 'max_steps'"):
        assert main(["reproduce", "--smoke", "--out", str(out)]) == 0
    return out, printed.getvalue()


def test_reproduce_smoke_writes_everything(reproduced):
    out, printed = reproduced
    assert "[5/5]" in printed  # progress
    expected = {
        "report.md", "summary.json", "tables_1_4_5.csv", "tables_2_and_6.csv",
        "fig8_road_profiles.png", "fig9a_steering.png", "fig9b_vertical_displacement.png",
        "fig9c_aligning_moment.png", "fig10_network_current.png", "fig11_feedback_torque.png",
        "fig11_feedback_torque_network.png",
        "trajectory_dry.csv", "trajectory_wet.csv", "trajectory_icy.csv",
    }
    assert expected <= {p.name for p in out.iterdir()}
    report = (out / "report.md").read_text()
    for figure in sorted(n for n in expected if n.endswith(".png")):
        assert f"({figure})" in report, figure
    summary = json.loads((out / "summary.json").read_text())
    # The report's numbers are the code's: Table 6's MSE for icy is the digit slip's.
    assert summary["tables_2_and_6_mse"]["icy"]["paper_mse_A2"] > 0.1
    assert summary["tables_2_and_6_mse"]["dry"]["paper_mse_A2"] < 1e-5
    rows = np.loadtxt(out / "tables_2_and_6.csv", delimiter=",", comments="#", skiprows=2)
    assert rows.shape == (17, 12)


def test_inconsistencies_found_by_computation():
    from jaxsbw import paper_table

    table = paper_table()
    columns = eq48_columns(table)
    assert [k for k, c in columns.items() if c["can_produce"]] == ["target_wet", "nn_wet"]
    np.testing.assert_allclose(columns["nn_wet"]["abc"], [0.6, 0.6, 0.6], rtol=1e-4)
    relations = table6_relations(table)
    np.testing.assert_allclose(relations["ratio"], 0.999833, rtol=1e-6)
    assert relations["icy"]["rows_off_ratio"] == [4, 5, 6, 7, 10, 11, 12, 13]
    np.testing.assert_allclose(relations["icy"]["offsets_of_those_rows"], -1.0, atol=1e-3)
    assert relations["dry"]["rows_off_ratio"] == [] and relations["wet"]["rows_off_ratio"] == []


def test_reproduction_doc_experiment_writes_the_page_and_its_figures(reproduced, tmp_path):
    # experiments/reproduction_doc.py's page from this file's `reproduce --smoke` run, written
    # under tmp_path in place of the repository: the preamble, the report without its title,
    # every figure copied and linked from reproduction/.
    out, _ = reproduced
    experiment = load_experiment("reproduction_doc")
    summary = experiment.write_doc(out, root=tmp_path)
    page = (tmp_path / "docs" / "reproduction.md").read_text()
    assert page.startswith(experiment.PREAMBLE) and page.count("# Reproduction of the paper") == 1
    assert summary["figures"] and all(f"](reproduction/{name})" in page for name in summary["figures"])
    for name in summary["figures"]:
        assert (tmp_path / "docs" / "reproduction" / name).read_bytes() == (out / name).read_bytes()
