"""Output sets: a directory holds one complete run's files; an interrupted or killed run leaves
the previous set readable, and the next run clears what it left; a user's files are never
replaced."""

import json
import os
import signal
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from jaxsbw import _files as _io
from jaxsbw._cli import main
from jaxsbw._files import MANIFEST_NAME, check_output_dir, output_set, verify_output_dir


def _write_set(out, files: dict, command="test"):
    with output_set(out, command) as staging:
        for name, text in files.items():
            _io.write_text(staging / name, text)


def _leftovers(out):
    return sorted(p.name for p in out.parent.iterdir() if p.name.startswith(f".{out.name}."))


def test_a_set_replaces_the_previous_one_as_a_whole(tmp_path):
    out = tmp_path / "nested" / "out"
    _write_set(out, {"a.csv": "1\n", "b.csv": "2\n"})
    assert verify_output_dir(out)["files"].keys() == {"a.csv", "b.csv"}
    _write_set(out, {"c.csv": "3\n"})
    # Nothing of the previous run stays beside the new one.
    assert sorted(p.name for p in out.iterdir()) == sorted(["c.csv", MANIFEST_NAME])
    manifest = verify_output_dir(out)
    assert manifest["command"] == "test" and manifest["files"]["c.csv"]["bytes"] == 2
    assert _leftovers(out) == []


def test_a_failed_run_leaves_the_previous_set_and_no_staging(tmp_path):
    out = tmp_path / "out"
    _write_set(out, {"a.csv": "old\n"})
    for error in (RuntimeError("simulated failure"), KeyboardInterrupt()):
        with pytest.raises(type(error)):
            with output_set(out, "test") as staging:
                _io.write_text(staging / "a.csv", "new\n")
                raise error
        assert (out / "a.csv").read_text() == "old\n" and verify_output_dir(out)
        assert _leftovers(out) == []


def test_verify_finds_a_changed_or_missing_file(tmp_path):
    out = tmp_path / "out"
    _write_set(out, {"a.csv": "1\n", "b.csv": "2\n"})
    (out / "a.csv").write_text("9\n")
    with pytest.raises(ValueError, match="a.csv differs"):
        verify_output_dir(out)
    (out / "a.csv").write_text("1\n")
    verify_output_dir(out)
    (out / "extra.csv").write_text("")
    with pytest.raises(ValueError, match="holds extra.csv, which .* does not list"):
        verify_output_dir(out)
    (out / "extra.csv").unlink()
    (out / "b.csv").unlink()
    with pytest.raises(ValueError, match="b.csv is listed .* but missing"):
        verify_output_dir(out)


@pytest.mark.parametrize(
    "make, pattern",
    [
        (lambda d: (d / "notes.txt").write_text("mine"), r"holds notes.txt, which no jaxsbw run wrote"),
        (lambda d: (d / "data").mkdir(), r"holds data/, which no jaxsbw run wrote"),
    ],
)
def test_a_directory_with_user_files_is_refused_and_kept(tmp_path, make, pattern):
    out = tmp_path / "out"
    out.mkdir()
    make(out)
    before = sorted(p.name for p in out.iterdir())
    with pytest.raises(ValueError, match=r"--out .*out " + pattern):
        with output_set(out, "test") as staging:
            _io.write_text(staging / "a.csv", "1\n")
    assert sorted(p.name for p in out.iterdir()) == before and _leftovers(out) == []


def test_a_user_file_added_to_an_output_set_is_refused(tmp_path):
    out = tmp_path / "out"
    _write_set(out, {"a.csv": "1\n"})
    (out / "my_notes.md").write_text("mine")
    with pytest.raises(ValueError, match="my_notes.md, which no jaxsbw run wrote"):
        check_output_dir(out)
    # A file the user dropped in during the run is found before the swap, and kept.
    out2 = tmp_path / "out2"
    with pytest.raises(ValueError, match="late.txt"):
        with output_set(out2, "test") as staging:
            _io.write_text(staging / "a.csv", "1\n")
            out2.mkdir()
            (out2 / "late.txt").write_text("mine")
    assert (out2 / "late.txt").read_text() == "mine" and _leftovers(out2) == []


def test_other_refusals(tmp_path, monkeypatch):
    (tmp_path / "file").write_text("x")
    with pytest.raises(ValueError, match="exists and is not a directory"):
        check_output_dir(tmp_path / "file")
    with pytest.raises(ValueError, match="file system root"):
        check_output_dir("/")
    monkeypatch.chdir(tmp_path)
    with pytest.raises(ValueError, match="current directory or holds it"):
        check_output_dir(".")
    with pytest.raises(ValueError, match="current directory or holds it"):
        check_output_dir(tmp_path.parent)
    (tmp_path / "out").mkdir()
    (tmp_path / "out" / MANIFEST_NAME).write_text("{not json")
    with pytest.raises(ValueError, match="not a jaxsbw output manifest"):
        check_output_dir(tmp_path / "out")


def test_an_output_directory_from_before_manifests_is_recognised(tmp_path):
    out = tmp_path / "old"
    out.mkdir()
    for name in ("sweep.csv", "sweep.npz", "heatmap_peak_x2.png", ".sweep.npz.abcd1234.tmp"):
        (out / name).write_text("")
    # The names alone could be a user's: refused until a file says jaxsbw wrote it.
    with pytest.raises(ValueError, match="which no jaxsbw run wrote"):
        check_output_dir(out)
    (out / "sweep.csv").write_text("# jaxsbw 0.1.0; sweep of V\nV [m/s],peak_x2 [m]\n")
    assert check_output_dir(out) == out.resolve()
    (out / "sweep_notes.txt").write_text("")
    with pytest.raises(ValueError, match="sweep_notes.txt"):
        check_output_dir(out)


def test_the_two_rename_swap_and_its_recovery(tmp_path, monkeypatch):
    # Where the file system cannot exchange two directories, the set moves in with two renames.
    monkeypatch.setattr(_io, "_exchange", lambda a, b: False)
    out = tmp_path / "out"
    _write_set(out, {"a.csv": "1\n"})
    _write_set(out, {"b.csv": "2\n"})
    assert sorted(os.listdir(out)) == sorted(["b.csv", MANIFEST_NAME]) and _leftovers(out) == []
    # A run killed between the two renames: `out` is gone, the previous set lies aside and the
    # new one in its staging folder. The next run puts the previous set back first.
    os.rename(out, tmp_path / f".out.{_io._PREVIOUS_TAG}.x1y2z3")
    (tmp_path / f".out.{_io._STAGING_TAG}.q9w8e7").mkdir()
    assert check_output_dir(out) == out.resolve()
    _io._remove_leftovers(out.resolve())
    assert (out / "b.csv").read_text() == "2\n" and verify_output_dir(out) and _leftovers(out) == []


def test_atomic_write_removes_a_killed_writers_temporary_and_spares_a_live_one(tmp_path):
    target = tmp_path / "report.md"
    stale = tmp_path / ".report.md.k1ll3d.tmp"
    stale.write_text("half")
    live = tmp_path / ".report.md.l1v3ee.tmp"
    live.write_text("being written")
    fd = _io._lock(live, blocking=True)  # held as a live writer holds its own
    try:
        _io.write_text(target, "done\n")
    finally:
        os.close(fd)
    assert target.read_text() == "done\n" and not stale.exists() and live.exists()


# A real `jaxsbw sweep` process that is killed (SIGKILL) in the middle of writing its files:
# its NPZ lies in a temporary file in the staging folder, its CSV is not written yet. numpy.savez
# is wrapped so that the process says when the NPZ's bytes are out and then waits to be killed.
_KILLED_SWEEP = textwrap.dedent(
    """
    import sys, time
    import numpy as np
    savez = np.savez
    def savez_then_wait(*args, **kwargs):
        savez(*args, **kwargs)
        print("NPZ WRITTEN", flush=True)
        time.sleep(300)
    np.savez = savez_then_wait
    from jaxsbw._cli import main
    sys.exit(main(sys.argv[1:]))
    """
)


def _sweep_argv(values, out):
    return ["sweep", "--param", f"V={values}", "--t1", "0.05", "--no-plots", "--cache-dir", "none", "--out", str(out)]


def test_a_killed_sweep_leaves_the_previous_set_and_the_next_run_cleans_up(tmp_path, capsys):
    out = tmp_path / "out"
    assert main(_sweep_argv("5,10", out)) == 0
    previous = {name: (out / name).read_bytes() for name in os.listdir(out)}

    env = dict(os.environ, JAX_PLATFORMS="cpu")
    proc = subprocess.Popen([sys.executable, "-c", _KILLED_SWEEP, *_sweep_argv("7,12,20", out)],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
    try:
        lines = []
        for line in proc.stdout:
            lines.append(line)
            if "NPZ WRITTEN" in line:
                break
        assert lines and "NPZ WRITTEN" in lines[-1], "".join(lines)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == -signal.SIGKILL
    # The killed run's half-written set lies in its staging folder only ...
    staged = _leftovers(out)
    assert len(staged) == 1 and _io._STAGING_TAG in staged[0]
    (half,) = os.listdir(tmp_path / staged[0])
    assert half.startswith(".sweep.npz.") and half.endswith(".tmp")  # killed inside the NPZ's atomic write
    # ... and the previous set is there, complete, byte for byte, and readable.
    assert {name: (out / name).read_bytes() for name in os.listdir(out)} == previous
    verify_output_dir(out)
    np.testing.assert_array_equal(np.load(out / "sweep.npz")["param_V"], [5.0, 10.0])

    # The next run removes the killed run's folder and writes its own complete set.
    capsys.readouterr()
    assert main(_sweep_argv("7,12,20", out)) == 0
    assert _leftovers(out) == []
    manifest = verify_output_dir(out)
    assert set(manifest["files"]) == {"sweep.csv", "sweep.npz"} and manifest["command"] == "sweep"
    np.testing.assert_array_equal(np.load(out / "sweep.npz")["param_V"], [7.0, 12.0, 20.0])
    rows = [line for line in (out / "sweep.csv").read_text().splitlines() if not line.startswith("#")][1:]
    np.testing.assert_array_equal([float(row.split(",")[0]) for row in rows], [7.0, 12.0, 20.0])
    assert json.loads((out / MANIFEST_NAME).read_text())["jaxsbw_version"]
