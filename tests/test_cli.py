"""The command line: outputs, one-line errors, non-zero exits, nothing half-written."""

import subprocess
import sys

import numpy as np
import pytest

from jaxsbw._cli import main


def test_simulate_writes_csv_and_plots(tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["simulate", "--surface", "all", "--t1", "0.5", "--out", str(out)]) == 0
    names = sorted(p.name for p in out.iterdir())
    assert names == sorted(
        [f"trajectory_{s}.csv" for s in ("dry", "wet", "icy")]
        + [
            "fig8_road_profiles.png",
            "fig9a_steering.png",
            "fig9b_vertical_displacement.png",
            "fig9c_aligning_moment.png",
            "fig11_feedback_torque.png",
        ]
    )
    lines = (out / "trajectory_wet.csv").read_text().splitlines()
    assert lines[0].startswith("# jaxsbw ") and "surface=wet" in lines[0]
    header = [line for line in lines if not line.startswith("#")][0].split(",")
    assert header[0] == "t [s]" and "tau_e [N m]" in header and "feedback_torque [N m]" in header
    data = np.loadtxt(out / "trajectory_wet.csv", delimiter=",", comments="#", skiprows=3)
    assert data.shape == (501, len(header))
    assert "%" in capsys.readouterr().out  # progress was shown


def test_single_surface_with_override(tmp_path):
    out = tmp_path / "one"
    assert main(["simulate", "--surface", "icy", "--t1", "0.2", "--set", "V=20", "--steer", "step", "--out", str(out)]) == 0
    text = (out / "trajectory_icy.csv").read_text()
    assert " V=20 " in text and "steer_input=step" in text


@pytest.mark.parametrize(
    "argv, pattern",
    [
        (["simulate", "--surface", "snow"], "invalid choice: 'snow'"),
        (["simulate", "--set", "m=-1"], "parameter m=-1.0 is not allowed"),
        (["simulate", "--set", "mass=1"], "unknown parameter 'mass'"),
        (["simulate", "--set", "V"], "use NAME=VALUE"),
        (["simulate", "--set", "V=fast"], "is not a number"),
        (["simulate", "--t1", "0"], "t1=0.0 is not allowed"),
        (["simulate", "--t1", "-3"], "t1=-3.0 is not allowed"),
        (["simulate", "--dt", "0"], "dt=0.0 is not allowed"),
        (["simulate", "--t1", "nan"], "t1=nan is not allowed"),
        (["simulate", "--t1", "ten"], "invalid float value: 'ten'"),
    ],
)
def test_bad_input_one_line_nonzero_and_nothing_written(argv, pattern, tmp_path, capsys):
    out = tmp_path / "never"
    code = main(argv + ["--out", str(out)])
    err = capsys.readouterr().err
    assert code != 0
    assert len(err.strip().splitlines()) == 1, err
    assert pattern in err
    assert "Traceback" not in err
    assert not out.exists()


def test_no_traceback_from_the_installed_command(tmp_path):
    out = tmp_path / "never"
    proc = subprocess.run(
        [sys.executable, "-m", "jaxsbw", "simulate", "--set", "k2=0", "--out", str(out)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines() == [
        "jaxsbw simulate: error: parameter k2=0.0 is not allowed; it must be finite and > 0 (N/m)"
    ]
    assert not out.exists()
