"""The command line: outputs, one-line errors, non-zero exits, nothing half-written."""

import subprocess
import sys

import numpy as np
import pytest

import jaxsbw._fitting.dataset
import jaxsbw._fitting.scale_factors
from jaxsbw._cli import main
from jaxsbw._files import MANIFEST_NAME, verify_output_dir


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
        + [MANIFEST_NAME]
    )
    # The manifest lists exactly the files of the set, with their digests.
    assert set(verify_output_dir(out)["files"]) == set(names) - {MANIFEST_NAME}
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


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    out = tmp_path_factory.mktemp("train")
    argv = ["train", "--surface", "wet", "--method", "lm", "--n-scenarios", "4", "--t1", "0.5",
            "--subsample", "5", "--max-steps", "40", "--skip", "--out", str(out)]
    # 40 steps do not converge: accepted here (tests/test_fit.py checks the exit status 1 without it).
    assert main(argv + ["--accept-unconverged"]) == 0
    return out


@pytest.mark.slow  # trains a network (about a minute on busy cores); the train command's bad inputs stay in the default run
def test_train_writes_model_history_and_plots(trained):
    names = sorted(p.name for p in trained.iterdir())
    assert names == [MANIFEST_NAME, "wet.mlp", "wet_current.png", "wet_history.csv", "wet_loss.png"]
    verify_output_dir(trained)
    history = np.loadtxt(trained / "wet_history.csv", delimiter=",")
    names = next(line for line in (trained / "wet_history.csv").read_text().splitlines()
                 if line.startswith("# iteration"))[2:].split(",")
    assert names[:3] == ["iteration", "train_mse_A2", "val_mse_A2"] and history.shape[1] == len(names)
    assert history[-1, 1] < history[0, 1]  # training lowered the MSE
    # The normalised MSE is the MSE over one fixed variance: a constant ratio, below 1 at the end.
    train, normalised = history[:, names.index("train_mse_A2")], history[:, names.index("train_normalised_mse")]
    np.testing.assert_allclose(normalised / train, normalised[0] / train[0], rtol=1e-12)
    assert normalised[-1] < 1


def test_simulate_with_saved_model(trained, tmp_path):
    out = tmp_path / "sim"
    assert main(["simulate", "--surface", "wet", "--t1", "0.5", "--model", str(trained / "wet.mlp"), "--out", str(out)]) == 0
    data = np.loadtxt(out / "trajectory_wet.csv", delimiter=",", comments="#", skiprows=3)
    # The network learnt Eq. (48) (linear, exactly representable with --skip): the current
    # it drives agrees with the law recomputed from the recorded signals.
    header = (out / "trajectory_wet.csv").read_text().splitlines()[2].split(",")
    col = {h.split(" [")[0]: i for i, h in enumerate(header)}
    law = 3.5 * 100 * data[:, col["x2"]] + 4.0 * data[:, col["delta_fw"]] + 7.0 * data[:, col["tau_e"]]
    np.testing.assert_allclose(data[:, col["road_feel_current"]], law, atol=1e-3 * np.abs(law).max())


@pytest.mark.parametrize("content", [None, b"", b"JAXSBW-ROADFEEL-MLP\n{", b"not a model at all"])
def test_simulate_with_missing_or_corrupt_model(content, tmp_path, capsys):
    model = tmp_path / "model.mlp"
    if content is not None:
        model.write_bytes(content)
    out = tmp_path / "never"
    code = main(["simulate", "--t1", "0.1", "--model", str(model), "--out", str(out)])
    err = capsys.readouterr().err
    assert code == 2
    assert len(err.strip().splitlines()) == 1 and str(model) in err
    assert not out.exists()


@pytest.mark.parametrize(
    "argv, pattern",
    [
        (["train", "--n-scenarios", "1"], "--n-scenarios=1 is not allowed"),
        (["train", "--t1", "-1"], "--t1=-1.0 is not allowed"),
        (["train", "--method", "bfgs"], "invalid choice: 'bfgs'"),
        (["train", "--surface", "dry", "--shared"], "--shared needs --surface all"),
    ],
)
def test_train_bad_input(argv, pattern, tmp_path, capsys):
    out = tmp_path / "never"
    assert main(argv + ["--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert pattern in err and len(err.strip().splitlines()) == 1
    assert not out.exists()


def test_simulate_prints_where_the_result_leaves_the_model(tmp_path, capsys):
    out = tmp_path / "fast"
    assert main(["simulate", "--surface", "icy", "--t1", "0.5", "--set", "V=34", "--out", str(out)]) == 0
    lines = [line for line in capsys.readouterr().out.splitlines() if "warning" in line]
    # 34 m/s on ice with the linear tire: the voltage at the limit and far beyond mu g.
    assert any("motor voltage at the limit" in line for line in lines)
    assert any("beyond mu g" in line for line in lines)
    assert all(line.startswith("  warning (icy): t = ") for line in lines)


class _Stop(Exception):
    """Raised by a stand-in for the library call: what the command passed it is recorded."""


@pytest.mark.parametrize("command", ["fit", "train"])
def test_fit_and_train_take_the_integrator(command, tmp_path, capsys, monkeypatch):
    argv = [command, "--out", str(tmp_path / "never")] + (["--target", "feel", "--t1", "0.01"] if command == "fit"
                                                         else ["--t1", "0.01", "--n-scenarios", "3"])
    # A bad name: argparse's one line, naming the option and what is allowed.
    assert main(argv + ["--integrator", "rk4"]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "--integrator: invalid choice: 'rk4'" in err
    assert "'exponential', 'adaptive'" in err
    # A good one reaches the library call that simulates (the call is stopped there).
    seen = {}

    def stand_in(*args, integrator, **kwargs):
        seen["integrator"] = integrator
        raise _Stop

    module, name = ((jaxsbw._fitting.scale_factors, "fit_scale_factors") if command == "fit"
                    else (jaxsbw._fitting.dataset, "make_dataset"))
    monkeypatch.setattr(module, name, stand_in)
    with pytest.raises(_Stop):
        main(argv + ["--integrator", "adaptive"])
    assert seen == {"integrator": "adaptive"}
    assert not (tmp_path / "never").exists()
