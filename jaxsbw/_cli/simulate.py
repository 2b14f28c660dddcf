"""`jaxsbw simulate`: the coupled loop on one or all surfaces, to CSVs and plots."""

import time

import numpy as np

from .common import OUT_HELP, parse_overrides


def add_simulate_parser(sub):
    from .._model.params import STEER_INPUTS, SURFACES

    p = sub.add_parser("simulate", help="simulate the coupled loop; write CSVs and plots")
    p.add_argument("--surface", default="all", choices=list(SURFACES) + ["all"])
    p.add_argument("--t1", type=float, default=10.0, help="final time [s]")
    p.add_argument("--dt", type=float, default=None, help="output interval [s] (default: the controller's period)")
    p.add_argument("--steer", default="sine", choices=STEER_INPUTS, help="driver input")
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="NAME=VALUE",
        help="override a parameter, e.g. --set V=20 (repeatable)",
    )
    p.add_argument("--model", default=None, help="a saved road-feel network to use in place of Eq. (48)")
    p.add_argument("--out", required=True, help=OUT_HELP)
    p.set_defaults(run=_run_simulate)


def _run_simulate(args) -> int:
    import jax

    from .._io import check_output_dir, output_set, write_csv
    from .._model.loop import SIGNAL_UNITS
    from .._model.params import SURFACES, paper_params, stack_params
    from .._plots import write_paper_figures
    from .._simulate import simulate, simulate_surfaces

    overrides = parse_overrides(args.set)
    overrides["steer_input"] = args.steer
    surfaces = list(SURFACES) if args.surface == "all" else [args.surface]
    # Validate everything before any work or any file.
    for s in surfaces:
        paper_params(s, **overrides)
    road_feel = None
    if args.model is not None:
        from .._serialise import load_model

        road_feel = load_model(args.model)
    check_output_dir(args.out)
    dt = paper_params(surfaces[0], **overrides).ctrl_period if args.dt is None else args.dt
    print(f"jaxsbw simulate: {', '.join(surfaces)}; t1={args.t1} s, dt={dt} s", flush=True)
    start = time.perf_counter()
    options = dict(t1=args.t1, dt=args.dt, road_feel=road_feel, progress=True)
    if len(surfaces) == 1:
        traj = simulate(paper_params(surfaces[0], **overrides), **options)
    else:
        traj = simulate_surfaces(**options, **overrides)
    jax.block_until_ready(traj)
    print(f"  simulated in {time.perf_counter() - start:.1f} s (compilation included)", flush=True)

    batched = np.ndim(traj.t) == 2
    params = stack_params([paper_params(s, **overrides) for s in surfaces])
    with output_set(args.out, "simulate") as out:
        for i, s in enumerate(surfaces):
            columns = {k: (v[i] if batched else v) for k, v in traj.signals().items()}
            write_csv(
                out / f"trajectory_{s}.csv",
                columns,
                SIGNAL_UNITS,
                comment=_provenance(s, params, i),
            )
        figures = write_paper_figures(traj, surfaces, out)
    print(f"  wrote {len(surfaces)} CSV files and {len(figures)} plots to {args.out}", flush=True)
    return 0


def _provenance(surface, params, i):
    from .. import __version__
    from .._model.params import numeric_names

    values = {n: float(np.asarray(getattr(params, n))[i]) for n in numeric_names()}
    pairs = " ".join(f"{k}={v:g}" for k, v in values.items())
    return f"jaxsbw {__version__}; surface={surface}; steer_input={params.steer_input}\nparams: {pairs}"
