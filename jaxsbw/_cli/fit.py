"""`jaxsbw fit`: fit Eq. (48)'s scale factors to a torque file or to the road-feel objective.

    jaxsbw fit --target FILE|feel [--surface dry|wet|icy|all] [--t1 10] [--dt 0.001] --out DIR

A target FILE is a CSV (lines starting with `#` are comments) with a column `t` and one
column `feedback_torque_<surface>` (N m) per fitted surface, on the grid 0, dt, ..., t1;
a one-surface fit also takes a plain `feedback_torque` column, so the `trajectory_<surface>.csv`
of `jaxsbw simulate` is a valid target. Header names may carry a unit, `name [unit]`.
Writes `factors.json`, `history.csv` and `fit_torque.png` to DIR; exits 1 (after writing) when the
fit did not converge, unless `--accept-unconverged` is given.
"""

import json
import warnings
from pathlib import Path

import numpy as np

from .common import (
    OUT_HELP,
    add_accept_option,
    add_set_option,
    convergence_status,
    parse_overrides,
    strip_unit,
)


def add_fit_parser(subparsers) -> None:
    from .._fit import FIT_METHODS
    from .._model.params import SURFACES
    from .._model.presets import PRESETS

    p = subparsers.add_parser("fit", help="fit the Eq. (48) scale factors (a, b, c) to a torque file or the feel")
    p.add_argument("--target", required=True, help="a torque CSV file, or 'feel' for the road-feel objective")
    p.add_argument("--surface", default="all", choices=list(SURFACES) + ["all"])
    p.add_argument("--t1", type=float, default=10.0, help="final time [s]")
    p.add_argument("--dt", type=float, default=None, help="output interval [s] (default: the controller's period)")
    p.add_argument("--method", default="gauss_newton", choices=FIT_METHODS)
    p.add_argument("--init", default="paper", choices=PRESETS, help="starting factors (default Table 1)")
    p.add_argument("--max-steps", type=int, default=50, help="iteration limit")
    add_set_option(p)
    add_accept_option(p)
    p.add_argument("--out", required=True, help=OUT_HELP)
    p.set_defaults(run=_run_fit)


def read_target(path, surfaces, t1: float, dt: float | None, ctrl_period: float) -> np.ndarray:
    """The `(len(surfaces), n)` torque target of a CSV file, validated against the grid.

    **Raises:** `ValueError` for an unreadable file, missing columns, a wrong number of rows,
    times off the grid, or non-finite values; `OSError` if the file cannot be opened.
    """
    from .._validation import output_grid

    n, dt, _ = output_grid(t1, dt, ctrl_period)
    path = Path(path)
    try:
        text = path.read_text()
    except UnicodeDecodeError:
        raise ValueError(f"target file {path} is not a text CSV file") from None
    lines = [ln for ln in text.splitlines() if ln.strip() and not ln.lstrip().startswith("#")]
    if not lines:
        raise ValueError(f"target file {path} has no header and no data")
    header = [strip_unit(h) for h in lines[0].split(",")]
    wanted = {s: f"feedback_torque_{s}" for s in surfaces}
    if len(surfaces) == 1 and wanted[surfaces[0]] not in header and "feedback_torque" in header:
        wanted[surfaces[0]] = "feedback_torque"
    missing = [c for c in ["t", *wanted.values()] if c not in header]
    if missing:
        raise ValueError(
            f"target file {path} lacks column(s) {', '.join(missing)}; it has {', '.join(header)} "
            f"(need t and feedback_torque_<surface> for {', '.join(surfaces)})"
        )
    try:
        data = np.array([[float(v) for v in ln.split(",")] for ln in lines[1:]], dtype=np.float64)
    except ValueError as e:
        raise ValueError(f"target file {path}: a value is not a number ({e})") from None
    if data.ndim != 2 or data.shape[0] == 0 or data.shape[1] != len(header):
        raise ValueError(f"target file {path}: every row must have {len(header)} values")
    if data.shape[0] != n:
        raise ValueError(
            f"target file {path} has {data.shape[0]} rows; the grid 0, {dt:g}, ..., {t1:g} s has {n} "
            "(check --t1 and --dt)"
        )
    columns = ["t", *wanted.values()]
    for c in columns:
        col = data[:, header.index(c)]
        bad = ~np.isfinite(col)
        if np.any(bad):
            raise ValueError(
                f"target file {path}: column {c} has {int(bad.sum())} non-finite value(s) "
                f"(first in data row {int(np.argmax(bad)) + 1})"
            )
    t = data[:, header.index("t")]
    grid = np.arange(n) * dt
    if np.max(np.abs(t - grid)) > 1e-6 * max(dt, 1e-300) + 1e-9:
        raise ValueError(f"target file {path}: column t is not the grid 0, {dt:g}, ..., {t1:g} s")
    return np.stack([data[:, header.index(wanted[s])] for s in surfaces])


def _run_fit(args) -> int:
    from .._fit import fit_scale_factors, simulate_factors
    from .._optimise import ConvergenceWarning, convergence_message
    from .._io import check_output_dir, output_set, write_csv, write_text
    from .._model.params import SURFACES, paper_params
    from .._plots import plot_fit_torque
    from .._validation import output_grid

    surfaces = tuple(SURFACES) if args.surface == "all" else (args.surface,)
    overrides = parse_overrides(args.set)
    for bad in ("a", "b", "c"):
        if bad in overrides:
            raise ValueError(f"--set {bad}=...: the scale factors are what fit fits; use --init to choose the start")
    if args.max_steps < 1:
        raise ValueError(f"--max-steps={args.max_steps} is not allowed; it must be >= 1")
    init_params = [paper_params(s, preset=args.init, **overrides) for s in surfaces]
    output_grid(args.t1, args.dt, init_params[0].ctrl_period)  # t1, dt and their fit to the controller's period
    init = np.array([[float(p.a), float(p.b), float(p.c)] for p in init_params])
    # Validate the target before any simulation or file.
    is_feel = args.target == "feel"
    target = "feel" if is_feel else read_target(args.target, surfaces, args.t1, args.dt, init_params[0].ctrl_period)
    check_output_dir(args.out)
    print(f"jaxsbw fit: {', '.join(surfaces)} to {args.target}; t1={args.t1} s, "
          f"dt={init_params[0].ctrl_period if args.dt is None else args.dt} s", flush=True)
    with warnings.catch_warnings():
        # The CLI reports a fit that did not converge itself, as one line and an exit status.
        warnings.simplefilter("ignore", ConvergenceWarning)
        fit = fit_scale_factors(
            target, surfaces=surfaces, t1=args.t1, dt=args.dt, init=init, method=args.method,
            max_steps=args.max_steps, **overrides,
        )
    before = simulate_factors(init, surfaces=surfaces, t1=args.t1, dt=args.dt, **overrides)
    after = simulate_factors(fit.scale_factors, surfaces=surfaces, t1=args.t1, dt=args.dt, **overrides)
    summary = fit.as_dict()
    summary["target"] = str(args.target)
    summary["init"] = args.init
    from .. import __version__

    summary["jaxsbw_version"] = __version__
    summary["overrides"] = overrides
    if is_feel:
        from .._fit import default_feel

        summary["feel"] = default_feel().report(after.feedback_torque, after, surfaces)
    with output_set(args.out, "fit") as out:
        write_text(out / "factors.json", json.dumps(summary, indent=2) + "\n")
        write_csv(
            out / "history.csv",
            dict(iteration=np.arange(len(fit.history)), loss=fit.history),
            dict(iteration="-", loss="-"),
            comment=f"jaxsbw fit: method={fit.method} stop_reason={fit.stop_reason}",
        )
        plot_fit_torque(before, after, None if is_feel else target, surfaces, out / "fit_torque.png")
    for i, s in enumerate(surfaces):
        a, b, c = fit.scale_factors[i]
        print(f"  {s}: a={a:.6g} A/cm, b={b:.6g} A/rad, c={c:.6g} A/(N m)", flush=True)
    print(f"  {fit.stop_reason} after {len(fit.history) - 1} iterations; wrote factors.json, "
          f"history.csv, fit_torque.png to {args.out}", flush=True)
    message = None if fit.converged else convergence_message("jaxsbw.fit_scale_factors", fit.stop_reason,
                                                             fit.history)
    return convergence_status("fit", message, args.accept_unconverged)

