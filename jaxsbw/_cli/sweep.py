"""`jaxsbw sweep`: a grid of scenarios to metrics (CSV, NPZ) and heat maps (PNG)."""

import math
import time

import numpy as np

from .common import (
    OUT_HELP,
    add_integrator_option,
    add_model_options,
    add_set_option,
    model_overrides,
    parse_overrides,
)


def add_sweep_parser(subparsers):
    from .._model.params import SURFACES

    p = subparsers.add_parser(
        "sweep",
        help="sweep parameters over a grid; write metrics (CSV, NPZ) and heat maps",
        description="Every combination of the --param values, simulated for --t1 seconds. "
        "VALUES is START:STOP:COUNT (COUNT evenly spaced values, both ends included) or a "
        "comma-separated list.",
    )
    p.add_argument(
        "--param",
        action="append",
        default=[],
        required=True,
        metavar="NAME=VALUES",
        help="a swept parameter, e.g. --param V=5:30:26 or --param k2=3000,8000,15000 (repeatable)",
    )
    p.add_argument("--surface", default="dry", choices=list(SURFACES), help="base parameters (default dry)")
    add_set_option(p, help="fix a parameter, e.g. --set w_amp=0.01 or --set tire=brush (repeatable)")
    add_model_options(p, throw=False)
    p.add_argument("--t1", type=float, default=10.0, help="simulated time [s]")
    p.add_argument("--dt", type=float, default=None, help="output interval [s] (default: the controller's period)")
    p.add_argument("--chunk-size", type=int, default=None,
                   help="scenarios per compiled call (default: chosen so that every core gets a chunk)")
    add_integrator_option(p)
    p.add_argument(
        "--cache-dir", default=None, help="persistent compilation cache (default ~/.cache/jaxsbw/xla; 'none' to disable)"
    )
    p.add_argument("--steering-torque", default=None, metavar="FILE",
                   help="the driver's torque on the rim as a trace (columns t and T_d, units in the header), one for "
                        "every scenario, for --set handwheel=actuator --set driver=torque")
    p.add_argument("--no-plots", action="store_true", help="write only the CSV and NPZ files")
    p.add_argument("--out", required=True, help=OUT_HELP)
    p.set_defaults(run=_run_sweep)


def _parse_values(item):
    name, sep, text = item.partition("=")
    name = name.strip()
    if not sep or not name or not text.strip():
        raise ValueError(f"--param {item!r} is not allowed; use NAME=START:STOP:COUNT or NAME=V1,V2,...")
    if ":" in text:
        parts = text.split(":")
        if len(parts) != 3:
            raise ValueError(f"--param {item!r}: a range is START:STOP:COUNT, e.g. V=5:30:26")
        try:
            start, stop = float(parts[0]), float(parts[1])
            count = int(parts[2])
        except ValueError:
            raise ValueError(f"--param {item!r}: START and STOP must be numbers, COUNT an integer") from None
        if count < 1 or not (math.isfinite(start) and math.isfinite(stop)):
            raise ValueError(f"--param {item!r}: COUNT must be >= 1 and START, STOP finite")
        return name, np.linspace(start, stop, count)
    try:
        values = [float(v) for v in text.split(",")]
    except ValueError:
        raise ValueError(f"--param {item!r}: values must be numbers separated by commas") from None
    return name, np.asarray(values)


def _run_sweep(args) -> int:
    import jax

    from .._files import check_output_dir, output_set
    from .._model.params import ROAD_INPUTS, STEER_INPUTS, paper_params
    from .._report.plots import write_heatmaps
    from .._simulation.process import enable_compilation_cache, keep_host_memory
    from .._simulation.scenarios import batched_params, scenarios
    from .._simulation.sweep import sweep
    from .._simulation.validation import check_driver_traces, output_grid
    from .inputs import check_input_spec, handwheel_trace, road_input, trace_on_grid

    # Validate everything before any work or any file.
    grid = {}
    for item in args.param:
        name, values = _parse_values(item)
        if name in grid:
            raise ValueError(f"--param {name} is given twice")
        grid[name] = values
    overrides = parse_overrides(args.set)
    clash = set(grid) & set(overrides)
    if clash:
        raise ValueError(f"{', '.join(sorted(clash))} is both swept (--param) and fixed (--set)")
    overrides = model_overrides(args, overrides)
    check_input_spec("--steer", args.steer, STEER_INPUTS)
    check_input_spec("--road", args.road, ROAD_INPUTS, road=True)
    base = paper_params(args.surface, preset=args.preset, **overrides)
    swept = scenarios(grid, None)  # checks the names
    count = len(next(iter(swept.values())))
    params = batched_params(base, swept, count)  # checks every value's range
    if args.chunk_size is not None and args.chunk_size < 1:
        raise ValueError(f"--chunk-size {args.chunk_size} is not allowed; it must be >= 1")
    n_t, dt_out, _ = output_grid(args.t1, args.dt, base.ctrl_period)  # t1, dt and the controller's period
    t_end = (n_t - 1) * dt_out
    road = None
    steering = handwheel_trace(args, t1=t_end, ctrl_period=base.ctrl_period, command="sweep")
    steering_torque = None
    if args.steering_torque is not None:
        check_driver_traces(base, steering, args.steering_torque)  # the driver it needs, before reading it
        steering_torque, notes = trace_on_grid(args.steering_torque, "T_d", t1=t_end, ctrl_period=base.ctrl_period,
                                               args=args, label="driver torque trace")
        for note in notes:
            print(f"jaxsbw sweep: {note}", flush=True)
    if args.road not in ROAD_INPUTS:
        # An ISO 8608 road in time depends on the speed: one per scenario where V is swept.
        speeds = np.atleast_1d(np.asarray(params.V, dtype=np.float64))
        if args.road.lower().startswith("iso8608:") and "V" in grid:
            roads = [road_input(args.road, V=float(v), t1=t_end, ctrl_period=base.ctrl_period, args=args)
                     for v in speeds]
            road = np.stack([r for r, _ in roads])
            print(f"jaxsbw sweep: {roads[0][1][0].split(', at V=')[0]}, drawn at each scenario's speed", flush=True)
        else:
            road, notes = road_input(args.road, V=float(base.V), t1=t_end, ctrl_period=base.ctrl_period, args=args)
            for note in notes:
                print(f"jaxsbw sweep: {note}", flush=True)
    check_output_dir(args.out)

    if (args.cache_dir or "").lower() != "none":
        enable_compilation_cache(args.cache_dir)
    keep_host_memory()  # reuse XLA's freed buffers instead of page-faulting them in again
    n = int(np.prod([len(v) for v in grid.values()]))
    print(f"jaxsbw sweep: {n} scenarios ({' x '.join(f'{k}[{len(v)}]' for k, v in grid.items())}), "
          f"t1={args.t1} s, surface {args.surface}, preset {args.preset}, tire {base.tire}, on {len(jax.local_devices())} "
          f"{jax.local_devices()[0].platform} device(s)", flush=True)
    start = time.perf_counter()
    result = sweep(base, grid=grid, t1=args.t1, dt=args.dt, chunk_size=args.chunk_size, integrator=args.integrator,
                   steering=steering, road=road, steering_torque=steering_torque)
    elapsed = time.perf_counter() - start
    ok = result.ok
    print(f"  {int(ok.sum())}/{n} scenarios ok in {elapsed:.1f} s (compilation included)", flush=True)
    for i, reason in list(result.failures().items())[:5]:
        row = ", ".join(f"{k}={float(np.asarray(v)[i]):g}" for k, v in result.params.items())
        print(f"  failed: {row}: {reason}", flush=True)
    with output_set(args.out, "sweep") as staging:
        written = list(result._write_files(staging).values())
        if not args.no_plots:
            written += write_heatmaps(result, grid, staging)
    print(f"  wrote {len(written)} files to {args.out}", flush=True)
    return 0

