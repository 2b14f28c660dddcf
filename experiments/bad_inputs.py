"""Try a catalogue of bad inputs against the API and the CLI; print what each gives.

    .venv/bin/python experiments/bad_inputs.py

Each row is run here, not written by hand: the message is the exception's (API) or the
CLI's one stderr line and exit status.
"""

import math
import subprocess
import sys
import tempfile
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

import jaxsbw


def _api(call):
    try:
        call()
    except Exception as e:  # the point is to show what comes out
        lines = str(e).splitlines()
        # A run-time (eqx.error_if) error leads with equinox's note on stacks; show our line.
        line = next((ln for ln in lines if "EquinoxRuntimeError: " in ln), lines[0] if lines else "").split("EquinoxRuntimeError: ")[-1]
        return f"{type(e).__name__}: {line.strip()}"
    return "no error"


def _cli(argv, in_process=False):
    # The installed command, as a user runs it: its exit status and its stderr (in this
    # process with `in_process`, the same code without a new interpreter's start).
    if in_process:
        import contextlib
        import io

        from jaxsbw._cli import main as cli_main

        err = io.StringIO()
        with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
            code = cli_main(argv)
        returncode, stderr = code, err.getvalue()
    else:
        proc = subprocess.run([sys.executable, "-m", "jaxsbw", *argv], capture_output=True, text=True)
        returncode, stderr = proc.returncode, proc.stderr
    lines = stderr.strip().splitlines()
    return f"exit {returncode}: {lines[0] if lines else ''}" + ("" if len(lines) <= 1 else f" (+{len(lines) - 1} lines)")


# The rows that take seconds (a 30-s divergence, training, a subprocess each): left out by
# `--smoke`, which checks the rest in the default test run.
SLOW_ROWS = ("diverging controller", "training inputs (N, 2)", "training targets with NaN", "unknown training method")


def main(smoke=False):
    p = jaxsbw.paper_params("dry")
    tmp = Path(tempfile.mkdtemp())
    (tmp / "bad.mlp").write_bytes(b"JAXSBW-ROADFEEL-MLP\n{broken")
    (tmp / "short.csv").write_text("t [s],feedback_torque_dry [N m]\n0,1\n0.001,2\n")
    rows = "".join(f"{i / 1000},{'nan' if i == 3 else 1}\n" for i in range(1001))
    (tmp / "nan.csv").write_text("t [s],feedback_torque_dry [N m]\n" + rows)
    (tmp / "columns.csv").write_text("t [s],dry [N m]\n" + rows)
    api = [
        ("unknown surface", lambda: jaxsbw.paper_params("snow")),
        ("unknown parameter", lambda: jaxsbw.paper_params("dry", mass=1.0)),
        ("negative mass", lambda: jaxsbw.paper_params("dry", m=-1.0)),
        ("zero inertia", lambda: jaxsbw.paper_params("dry", Jt=0.0)),
        ("negative compliance", lambda: jaxsbw.paper_params("dry", Ctr=-1e-5)),
        ("zero stiffness", lambda: jaxsbw.paper_params("dry", k2=0.0)),
        ("zero speed", lambda: jaxsbw.paper_params("dry", V=0.0)),
        ("negative damping", lambda: jaxsbw.paper_params("dry", Br=-1.0)),
        ("NaN value", lambda: jaxsbw.paper_params("dry", a=math.nan)),
        ("infinite value", lambda: jaxsbw.paper_params("dry", c=math.inf)),
        ("unknown tire", lambda: jaxsbw.paper_params("dry", tire="slick")),
        ("t1 = 0", lambda: jaxsbw.simulate(p, t1=0.0)),
        ("dt = 0", lambda: jaxsbw.simulate(p, t1=1.0, dt=0.0)),
        ("dt > t1", lambda: jaxsbw.simulate(p, t1=1.0, dt=2.0)),
        ("t1 as a string", lambda: jaxsbw.simulate(p, t1="10")),
        ("road_feel not callable", lambda: jaxsbw.simulate(p, t1=1.0, road_feel=3.0)),
        ("diverging controller", lambda: jaxsbw.simulate(p.replace(ctrl_kp=-2.5e4, ctrl_ki=0.0, ctrl_kd=-300.0), t1=30.0)),
        ("step limit", lambda: jaxsbw.simulate(p, t1=1.0, max_steps=50)),
        ("traced V = -1 under eqx.filter_jit", lambda: eqx.filter_jit(lambda V: jaxsbw.simulate(p.replace(V=V), t1=0.05).tau_e)(-1.0).block_until_ready()),
        ("traced V = 0 in element 2 under jax.vmap", lambda: jax.vmap(lambda V: jaxsbw.simulate(p.replace(V=V), t1=0.05).tau_e)(jnp.array([10.0, 12.0, 0.0])).block_until_ready()),
        ("training inputs (N, 2)", lambda: jaxsbw.train_mlp(np.zeros((5, 2)), np.zeros(5))),
        ("training targets with NaN", lambda: jaxsbw.train_mlp(np.zeros((5, 3)), np.array([0, 1, np.nan, 0, 0.0]))),
        ("unknown training method", lambda: jaxsbw.train_mlp(np.zeros((5, 3)), np.zeros(5), method="bfgs")),
        ("missing model file", lambda: jaxsbw.load_model(tmp / "absent.mlp")),
        ("corrupt model file", lambda: jaxsbw.load_model(tmp / "bad.mlp")),
        ("sweep of an unknown name", lambda: jaxsbw.sweep(p, grid={"speed": [1.0]}, t1=1.0)),
        ("sweep with a negative k2", lambda: jaxsbw.sweep(p, samples={"k2": np.array([1e4, -1.0])}, t1=1.0)),
        ("fit target of wrong shape", lambda: jaxsbw.fit_scale_factors(np.zeros((3, 5)), t1=1.0)),
    ]
    cli_rows = [
        ("simulate, unknown surface", ["simulate", "--surface", "snow", "--out", str(tmp / "o")]),
        ("simulate, m = -1", ["simulate", "--set", "m=-1", "--out", str(tmp / "o")]),
        ("simulate, malformed --set", ["simulate", "--set", "V", "--out", str(tmp / "o")]),
        ("simulate, t1 = nan", ["simulate", "--t1", "nan", "--out", str(tmp / "o")]),
        ("simulate, corrupt model", ["simulate", "--model", str(tmp / "bad.mlp"), "--out", str(tmp / "o")]),
        ("train, unknown method", ["train", "--method", "bfgs", "--out", str(tmp / "o")]),
        ("train, 1 scenario", ["train", "--n-scenarios", "1", "--out", str(tmp / "o")]),
        ("sweep, bad range", ["sweep", "--param", "V=5:x:3", "--t1", "1", "--out", str(tmp / "o")]),
        ("fit, target too short", ["fit", "--target", str(tmp / "short.csv"), "--surface", "dry", "--t1", "1", "--out", str(tmp / "o")]),
        ("fit, target with NaN", ["fit", "--target", str(tmp / "nan.csv"), "--surface", "dry", "--t1", "1", "--out", str(tmp / "o")]),
        ("fit, target missing a column", ["fit", "--target", str(tmp / "columns.csv"), "--surface", "dry", "--t1", "1", "--out", str(tmp / "o")]),
        ("no subcommand", []),
    ]
    if smoke:
        api = [row for row in api if row[0] not in SLOW_ROWS]
        cli_rows = cli_rows[:1] + cli_rows[-4:-1]  # the parser and the fit targets
    results = {}
    print("| bad input | what it gives |")
    print("|---|---|")
    for label, call in api:
        results[f"API: {label}"] = _api(call)
        print(f"| API: {label} | {results[f'API: {label}'].replace('|', '/')} |")
    for label, argv in cli_rows:
        results[f"CLI: {label}"] = _cli(argv, in_process=smoke)
        print(f"| CLI: {label} | {results[f'CLI: {label}'].replace('|', '/')} |")
    print(f"\nnothing written to {tmp / 'o'}: {not (tmp / 'o').exists()}")
    return results, not (tmp / "o").exists()


if __name__ == "__main__":
    import argparse

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--smoke", action="store_true", help="leave out the rows that take seconds")
    main(smoke=parser.parse_args().smoke)
