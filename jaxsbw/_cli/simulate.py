"""`jaxsbw simulate`: the coupled loop on one or all surfaces, to CSVs and plots."""

import time

import numpy as np

from .._config import VERSION
from .common import (
    OUT_HELP,
    add_integrator_option,
    add_model_options,
    add_schedule_option,
    add_set_option,
    model_overrides,
    parse_overrides,
    read_schedule,
    schedule_note,
)


def add_simulate_parser(sub):
    from .._model.params import SURFACES

    p = sub.add_parser("simulate", help="simulate the coupled loop; write CSVs and plots")
    p.add_argument("--surface", default="all", choices=list(SURFACES) + ["all"])
    p.add_argument("--t1", type=float, default=10.0, help="final time [s]")
    p.add_argument("--dt", type=float, default=None, help="output interval [s] (default: the controller's period)")
    add_set_option(p)
    add_model_options(p)
    add_integrator_option(p)
    p.add_argument("--model", default=None, help="a saved road-feel network to use in place of Eq. (48)")
    p.add_argument("--steering-torque", default=None, metavar="FILE",
                   help="the driver's torque on the rim as a trace (columns t and T_d, units in the header, "
                        "e.g. 't [s],T_d [N m]'), for --set handwheel=actuator --set driver=torque and one --surface")
    add_schedule_option(p)
    p.add_argument("--out", required=True, help=OUT_HELP)
    p.set_defaults(run=_run_simulate)


def _run_simulate(args) -> int:
    import jax

    from .._files import check_output_dir, output_set, write_csv
    from .._model.loop import SIGNAL_UNITS
    from .._model.params import ROAD_INPUTS, STEER_INPUTS, SURFACES, paper_params, stack_params
    from .._report.plots import write_paper_figures
    from .._simulation.simulate import simulate, simulate_surfaces
    from .inputs import check_input_spec, handwheel_trace, road_input, trace_on_grid

    overrides = model_overrides(args, parse_overrides(args.set))
    overrides["preset"] = args.preset
    surfaces = list(SURFACES) if args.surface == "all" else [args.surface]
    if args.schedule is not None:
        if args.model is not None:
            raise ValueError("--schedule and --model are not allowed together: the schedule scales Eq. (48)'s "
                             "factors, which the network replaces")
        overrides["feel_schedule"] = read_schedule(args.schedule, surfaces, args.preset)
    check_input_spec("--steer", args.steer, STEER_INPUTS)
    check_input_spec("--road", args.road, ROAD_INPUTS, road=True)
    # Validate everything before any work or any file.
    for s in surfaces:
        paper_params(s, **overrides)
    base = paper_params(surfaces[0], **overrides)
    from .._simulation.validation import output_grid

    # t1 and dt first: a trace is read, or a road drawn, for the grid they give.
    n, dt_out, decimation = output_grid(args.t1, args.dt, base.ctrl_period)
    t_end = (n - 1) * dt_out
    road = None
    steering = handwheel_trace(args, t1=t_end, ctrl_period=base.ctrl_period, command="simulate")
    steering_torque = None
    if args.steering_torque is not None:
        if len(surfaces) != 1:
            raise ValueError(f"--steering-torque {args.steering_torque!r} needs one surface; "
                             f"pass --surface with one of {list(SURFACES)}")
        steering_torque, notes = trace_on_grid(args.steering_torque, "T_d", t1=t_end, ctrl_period=base.ctrl_period,
                                               args=args, label="driver torque trace")
        for note in notes:
            print(f"jaxsbw simulate: {note}", flush=True)
    if args.road not in ROAD_INPUTS:
        roads = [road_input(args.road, V=float(paper_params(s, **overrides).V), t1=t_end,
                            ctrl_period=base.ctrl_period, args=args) for s in surfaces]
        for note in roads[0][1]:
            print(f"jaxsbw simulate: {note}", flush=True)
        road = roads[0][0] if len(surfaces) == 1 else np.stack([r for r, _ in roads])
    road_feel = None
    if args.model is not None:
        from .._network.serialise import load_model

        road_feel = load_model(args.model)
    check_output_dir(args.out)
    dt = paper_params(surfaces[0], **overrides).ctrl_period if args.dt is None else args.dt
    print(f"jaxsbw simulate: {', '.join(surfaces)}; t1={args.t1} s, dt={dt} s", flush=True)
    start = time.perf_counter()
    options = dict(t1=args.t1, dt=args.dt, steering=steering, road=road, road_feel=road_feel, progress=True,
                   throw=args.throw, integrator=args.integrator)
    if len(surfaces) == 1:
        traj = simulate(paper_params(surfaces[0], **overrides), **options, steering_torque=steering_torque)
    else:
        traj = simulate_surfaces(**options, **overrides)
    jax.block_until_ready(traj)
    print(f"  simulated in {time.perf_counter() - start:.1f} s (compilation included)", flush=True)
    for s, ok, message in zip(surfaces, np.atleast_1d(traj.ok), np.atleast_1d(traj.message)):
        if not ok:
            print(f"  failed: {s}: {message} (written with --no-throw: NaN from the failure on)", flush=True)
    # Where a result leaves the model (Trajectory.warnings): one line each, the status stays ok.
    warnings = traj.warnings
    for i, lines in enumerate([warnings] if np.ndim(traj.t) == 1 else warnings):
        for line in lines:
            print(f"  warning ({surfaces[i]}): {line}", flush=True)

    batched = np.ndim(traj.t) == 2
    params = stack_params([paper_params(s, **overrides) for s in surfaces])
    with output_set(args.out, "simulate") as out:
        for i, s in enumerate(surfaces):
            columns = {k: (v[i] if batched else v) for k, v in traj.signals().items()}
            write_csv(
                out / f"trajectory_{s}.csv",
                columns,
                SIGNAL_UNITS,
                comment=_provenance(s, params, i, args.steer, args.road),
            )
        figures = write_paper_figures(traj, surfaces, out)
    print(f"  wrote {len(surfaces)} CSV files and {len(figures)} plots to {args.out}", flush=True)
    return 0


def _provenance(surface, params, i, steer, road):
    from .._model.params import numeric_names

    values = {n: float(np.asarray(getattr(params, n))[i]) for n in numeric_names()}
    pairs = " ".join(f"{k}={v:g}" for k, v in values.items())
    from .._model.params import ROAD_INPUTS, STEER_INPUTS

    driver = f"steer_input={steer}" if steer in STEER_INPUTS else f"steering={steer}"
    ground = f"road_input={road}" if road in ROAD_INPUTS else f"road={road}"
    side = (f"; handwheel={params.handwheel}; driver={params.driver}; friction_law={params.friction_law}"
            if params.handwheel != "none" or params.friction_law != "none" else "")  # the paper's header otherwise
    return (f"jaxsbw {VERSION}; surface={surface}; {driver}; {ground}; tire={params.tire}{side}"
            f"{schedule_note(params.feel_schedule)}\nparams: {pairs}")
