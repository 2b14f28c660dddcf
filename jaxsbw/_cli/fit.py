"""`jaxsbw fit`: fit Eq. (48)'s scale factors to a torque file or to the road-feel objective.

    jaxsbw fit --target FILE|feel [--surface dry|wet|icy|all] [--t1 10] [--dt 0.001]
               [--integrator exponential|adaptive] --out DIR

A target FILE is a CSV (lines starting with `#` are comments) with a column `t` and one
column `feedback_torque_<surface>` (N m) per fitted surface, on the grid 0, dt, ..., t1;
a one-surface fit also takes a plain `feedback_torque` column, so the `trajectory_<surface>.csv`
of `jaxsbw simulate` is a valid target. Header names may carry a unit, `name [unit]`.
Writes `factors.json`, `history.csv` and `fit_torque.png` to DIR; exits 1 (after writing) when the
fit did not converge, unless `--accept-unconverged` is given.
"""

import warnings

import numpy as np

from .._config import VERSION
from .common import (
    OUT_HELP,
    add_accept_option,
    add_integrator_option,
    add_model_options,
    add_set_option,
    convergence_status,
    model_overrides,
    parse_overrides,
)


def add_fit_parser(subparsers) -> None:
    from .._fitting.optimise import FIT_METHODS
    from .._model.params import SURFACES
    from .._model.presets import PRESETS

    p = subparsers.add_parser("fit", help="fit the Eq. (48) scale factors (a, b, c) to a torque file or the feel")
    p.add_argument("--target", required=True, help="a torque CSV file, or 'feel' for the road-feel objective")
    p.add_argument("--surface", default="all", choices=list(SURFACES) + ["all"])
    p.add_argument("--t1", type=float, default=10.0, help="final time [s]")
    p.add_argument("--dt", type=float, default=None, help="output interval [s] (default: the controller's period)")
    p.add_argument("--method", default="gauss_newton", choices=FIT_METHODS)
    p.add_argument("--init", "--preset", dest="init", default="paper", choices=PRESETS,
                   help="starting factors: the paper's Table 1 (default) or the tuned preset (docs/tuning.md)")
    p.add_argument("--max-steps", type=int, default=None,
                   help="iteration limit (default 50 for a torque target, 300 for 'feel')")
    add_integrator_option(p)
    add_set_option(p)
    add_model_options(p, preset=False, throw=False)
    add_accept_option(p)
    p.add_argument("--out", required=True, help=OUT_HELP)
    p.set_defaults(run=_run_fit)


def read_target(path, surfaces, t1: float, dt: float | None, ctrl_period: float, *, assume_si: bool = False,
                time_offset=None) -> tuple[np.ndarray, list]:
    """`(target, notes)`: the `(len(surfaces), n)` torque target (N m) of a trace file on the grid
    `0, dt, ..., t1`, read by [`jaxsbw.read_trace`][] (units converted) and put on the grid by
    [`jaxsbw.resample`][], and what was converted.

    **Raises:** `ValueError` starting "target file", for an unreadable file, missing columns,
    units, gaps, times that do not increase or do not cover the grid, or non-finite values.
    """
    from .._simulation.traces import read_trace, resample, resample_note
    from .._simulation.validation import output_grid

    n, dt, _ = output_grid(t1, dt, ctrl_period)
    t_end = (n - 1) * dt
    wanted = [f"feedback_torque_{s}" for s in surfaces]
    rows, notes = [], []
    for i, column in enumerate(wanted):
        try:
            try:
                trace = read_trace(path, column=column, assume_si=assume_si, time_offset=time_offset)
            except ValueError as e:
                # A one-surface fit also takes a plain feedback_torque column (a simulate CSV).
                if len(surfaces) != 1 or f"no column {column}" not in str(e):
                    raise
                try:
                    trace = read_trace(path, column="feedback_torque", assume_si=assume_si, time_offset=time_offset)
                except ValueError:
                    raise e from None
            rows.append(resample(trace.t, trace.x, t_end, dt))
        except ValueError as e:
            raise ValueError(f"target file: {e} (need t and feedback_torque_<surface> [N m] for "
                             f"{', '.join(surfaces)})") from None
        if i == 0:
            notes += [f"{path}: {note}" for note in trace.notes]
            how = resample_note(trace.t, t_end, dt)
            if how:
                notes.append(f"{path}: {how}")
    return np.stack(rows), notes


def _run_fit(args) -> int:
    from .._files import check_output_dir, output_set, write_csv, write_json
    from .._fitting.optimise import ConvergenceWarning, convergence_message
    from .._fitting.scale_factors import fit_scale_factors, simulate_factors
    from .._model.params import ROAD_INPUTS, STEER_INPUTS, SURFACES, paper_params
    from .._model.road_feel import ScaleFactors
    from .._report.plots import plot_fit_torque
    from .._simulation.validation import output_grid
    from .inputs import _offset as _time_offset, check_input_spec, handwheel_trace, road_input

    surfaces = tuple(SURFACES) if args.surface == "all" else (args.surface,)
    overrides = parse_overrides(args.set)
    for bad in ("a", "b", "c"):
        if bad in overrides:
            raise ValueError(f"--set {bad}=...: the scale factors are what fit fits; use --init to choose the start")
    if args.max_steps is not None and args.max_steps < 1:
        raise ValueError(f"--max-steps={args.max_steps} is not allowed; it must be >= 1")
    overrides = model_overrides(args, overrides)
    check_input_spec("--steer", args.steer, STEER_INPUTS)
    check_input_spec("--road", args.road, ROAD_INPUTS, road=True)
    init_params = [paper_params(s, preset=args.init, **overrides) for s in surfaces]
    ctrl_period = init_params[0].ctrl_period
    n, dt_out, _ = output_grid(args.t1, args.dt, ctrl_period)  # t1, dt and their fit to the controller's period
    t_end = (n - 1) * dt_out
    init = np.array([ScaleFactors.of(p).as_array() for p in init_params])
    # Validate the inputs and the target before any simulation or file.
    inputs = {}
    if args.steer not in STEER_INPUTS:
        inputs["steering"] = handwheel_trace(args, t1=t_end, ctrl_period=ctrl_period, command="fit")
    if args.road not in ROAD_INPUTS:
        roads = [road_input(args.road, V=float(p.V), t1=t_end, ctrl_period=ctrl_period, args=args)
                 for p in init_params]
        for note in roads[0][1]:
            print(f"jaxsbw fit: {note}", flush=True)
        inputs["road"] = np.stack([r for r, _ in roads])
    is_feel = args.target == "feel"
    target = "feel"
    if not is_feel:
        target, notes = read_target(args.target, surfaces, args.t1, args.dt, ctrl_period, assume_si=args.assume_si,
                                    time_offset=_time_offset(args))
        for note in notes:
            print(f"jaxsbw fit: {note}", flush=True)
    check_output_dir(args.out)
    print(f"jaxsbw fit: {', '.join(surfaces)} to {args.target}; t1={args.t1} s, "
          f"dt={init_params[0].ctrl_period if args.dt is None else args.dt} s", flush=True)
    with warnings.catch_warnings():
        # The CLI reports a fit that did not converge itself, as one line and an exit status.
        warnings.simplefilter("ignore", ConvergenceWarning)
        fit = fit_scale_factors(
            target, surfaces=surfaces, t1=args.t1, dt=args.dt, init=init, method=args.method,
            max_steps=args.max_steps, integrator=args.integrator, **inputs, **overrides,
        )
    before = simulate_factors(init, surfaces=surfaces, t1=args.t1, dt=args.dt, integrator=args.integrator, **inputs,
                              **overrides)
    after = simulate_factors(fit.scale_factors, surfaces=surfaces, t1=args.t1, dt=args.dt,
                             integrator=args.integrator, **inputs, **overrides)
    summary = fit.as_dict()
    summary["target"] = str(args.target)
    summary["init"] = args.init
    summary["integrator"] = args.integrator

    summary["jaxsbw_version"] = VERSION
    summary["overrides"] = overrides
    summary["steer"], summary["road"] = args.steer, args.road
    from .._fitting.scale_factors import default_feel

    if is_feel:
        summary["feel"] = default_feel().report(after.feedback_torque, after, surfaces)
    with output_set(args.out, "fit") as out:
        write_json(out / "factors.json", summary, reasons={
            "residual_rms_N_m": "no torque target: the feel objective has no torque residual",
            "standard_errors": "the Jacobian of the residuals is singular or not finite there",
            "loss": "no finite iterate: every simulation of the fit failed",
        })
        write_csv(
            out / "history.csv",
            dict(iteration=np.arange(len(fit.history)), loss=fit.history),
            dict(iteration="-", loss="-"),
            comment=f"jaxsbw fit: method={fit.method} stop_reason={fit.stop_reason}",
        )
        if is_feel:
            feel = default_feel()
            references = tuple(np.stack([np.asarray(feel.reference(_surface_row(traj, k), SURFACES.index(s)))
                                         for k, s in enumerate(surfaces)]) for traj in (before, after))
            plot_fit_torque(before, after, references, surfaces, out / "fit_torque.png",
                            target_label="feel reference T*")
        else:
            plot_fit_torque(before, after, target, surfaces, out / "fit_torque.png", target_label="target")
    for i, s in enumerate(surfaces):
        a, b, c = fit.scale_factors[i]
        print(f"  {s}: a={a:.6g} A/cm, b={b:.6g} A/rad, c={c:.6g} A/(N m)", flush=True)
    print(f"  {fit.stop_reason} after {len(fit.history) - 1} iterations; wrote factors.json, "
          f"history.csv, fit_torque.png to {args.out}", flush=True)
    message = None if fit.converged else convergence_message("jaxsbw.fit_scale_factors", fit.stop_reason,
                                                             fit.history)
    return convergence_status("fit", message, args.accept_unconverged)



def _surface_row(traj, k):
    import jax

    return jax.tree.map(lambda x: x[k], traj)
