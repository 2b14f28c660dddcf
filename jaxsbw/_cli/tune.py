"""`jaxsbw tune`: tune Eq. (48)'s factors as a schedule over speed to feel targets.

    jaxsbw tune --speeds 5,10,20,30,40 --target torque_gradient_at_0p1g=1.5 [--target NAME=V1,V2,...]
                [--surface dry] [--preset tuned] [--factors b] [--interpolation linear|monotone_cubic]
                [--smoothness 1e-3] [--regularisation 0] [--max-steps 50] [--accept-unconverged] --out DIR

Each `--target NAME=VALUE` is a figure of `jaxsbw.steady_state_handling` (`torque_at_0p1g`,
`torque_gradient_at_0p1g`, `torque_gradient_at_0g`) or of the weave (`torque_gradient_0g`,
`hysteresis_ay`, ...; one weave simulated per speed), with one value for every speed or one per
speed. Writes `schedule.json` (the schedule, which `jaxsbw simulate --schedule` and
`jaxsbw handling --schedule` read, with the figures before and after) and `figures.csv`; exits 1
(after writing) when the tuning did not converge, unless `--accept-unconverged` is given.
"""

import warnings

import numpy as np

from .._config import VERSION
from .common import OUT_HELP, add_accept_option, add_set_option, convergence_status, parse_overrides

SCHEDULE_FILE = "schedule.json"


def add_tune_parser(sub) -> None:
    from .._model.params import SURFACES, TIRES
    from .._model.presets import PRESETS
    from .._model.schedule import INTERPOLATIONS

    p = sub.add_parser("tune", help="tune the Eq. (48) factors as a schedule over speed to feel targets",
                       description="Tune the multipliers of Eq. (48)'s factors at a few speeds so that steady-state "
                       "(and weave) feel figures meet targets at every speed (docs/tuning.md, 'Feel across "
                       "speed').")
    p.add_argument("--speeds", required=True, metavar="START:STOP:COUNT|V1,V2,...",
                   help="the schedule's knots [m/s], at least 2, increasing")
    p.add_argument("--target", action="append", required=True, metavar="NAME=VALUE[,VALUE...]",
                   help="a feel figure and its target: one value, or one per speed (repeatable)")
    p.add_argument("--surface", default="dry", choices=list(SURFACES))
    p.add_argument("--preset", default="tuned", choices=list(PRESETS),
                   help="the factors the multipliers scale (default tuned)")
    p.add_argument("--tire", default=None, choices=list(TIRES), help="tire model (default: the paper's linear)")
    p.add_argument("--factors", default="b", help="the scheduled factors, b or b,c (default b)")
    p.add_argument("--interpolation", default="linear", choices=list(INTERPOLATIONS))
    p.add_argument("--smoothness", type=float, default=1e-3, help="weight of the table's curvature (default 1e-3)")
    p.add_argument("--regularisation", type=float, default=0.0,
                   help="pull towards the preset's factors (default 0; > 0 with more factors than figures)")
    p.add_argument("--max-steps", type=int, default=50, help="iteration limit (default 50)")
    add_set_option(p)
    add_accept_option(p)
    p.add_argument("--out", required=True, help=OUT_HELP)
    p.set_defaults(run=_run_tune)


def parse_targets(items, n_speeds: int) -> dict:
    """`NAME=VALUE[,VALUE...]` items to `{name: value or [values]}`; one value, or one per speed."""
    out = {}
    for item in items:
        name, sep, text = item.partition("=")
        name = name.strip()
        if not sep or not name or not text.strip():
            raise ValueError(f"--target {item!r} is not allowed; give NAME=VALUE or NAME=V1,V2,... (one per speed)")
        if name in out:
            raise ValueError(f"--target {name} is given twice; give each figure once")
        try:
            values = [float(v) for v in text.split(",")]
        except ValueError:
            raise ValueError(f"--target {item!r} is not allowed; the values must be numbers") from None
        if len(values) not in (1, n_speeds):
            raise ValueError(f"--target {item!r} has {len(values)} values; give one, or one per speed ({n_speeds})")
        out[name] = values[0] if len(values) == 1 else values
    return out


def _run_tune(args) -> int:
    from .._files import check_output_dir, output_set, write_csv, write_json
    from .._fitting.feel import tune_feel
    from .._fitting.optimise import ConvergenceWarning, convergence_message
    from .handling import parse_speeds

    # Validate everything before any work or any file.
    speeds = parse_speeds(args.speeds)
    targets = parse_targets(args.target, len(speeds))
    overrides = parse_overrides(args.set)
    if args.tire is not None:
        overrides["tire"] = args.tire
    factors = tuple(f.strip() for f in args.factors.split(","))
    if args.max_steps < 1:
        raise ValueError(f"--max-steps={args.max_steps} is not allowed; it must be >= 1")
    check_output_dir(args.out)
    print(f"jaxsbw tune: {args.surface}, {args.preset} factors, {len(speeds)} knots {speeds[0]:g}-{speeds[-1]:g} m/s; "
          f"targets {', '.join(targets)}", flush=True)
    with warnings.catch_warnings():
        # The convergence is reported below, as one line.
        warnings.simplefilter("ignore", ConvergenceWarning)
        result = tune_feel(targets, args.surface, speeds=speeds, factors=factors, interpolation=args.interpolation,
                           smoothness=args.smoothness, regularisation=args.regularisation, max_steps=args.max_steps,
                           preset=args.preset, **overrides)
    schedule = result.schedule
    table = {k: [float(v) for v in np.asarray(x)] for k, x in schedule.table().items()}
    doc = dict(
        jaxsbw_version=VERSION,
        surface=args.surface,
        preset=args.preset,
        overrides={k: v for k, v in overrides.items()},
        speeds_m_per_s=[float(v) for v in result.speeds],
        interpolation=schedule.interpolation,
        multipliers=table,
        factors={name: [float(v) for v in row] for name, row in zip(("a_A_per_cm", "b_A_per_rad", "c_A_per_N_m"),
                                                                       result.factors)},
        targets={k: [float(v) for v in np.asarray(x)] for k, x in result.targets.items()},
        before={k: [float(v) for v in np.asarray(x)] for k, x in result.before.items()},
        after={k: [float(v) for v in np.asarray(x)] for k, x in result.after.items()},
        history=[float(h) for h in result.history],
        stop_reason=result.stop_reason,
        converged=result.converged,
    )
    with output_set(args.out, "tune") as out:
        write_json(out / SCHEDULE_FILE, doc)
        columns = {"V [m/s]": np.asarray(result.speeds)}
        for k in result.targets:
            columns[f"{k} target"] = np.asarray(result.targets[k])
            columns[f"{k} before"] = np.asarray(result.before[k])
            columns[f"{k} after"] = np.asarray(result.after[k])
        write_csv(out / "figures.csv", columns, comment=f"jaxsbw tune: stop_reason={result.stop_reason}")
    print(f"  {result.stop_reason} after {len(result.history) - 1} iterations; wrote {SCHEDULE_FILE}, figures.csv "
          f"to {args.out}", flush=True)
    message = None if result.converged else convergence_message("jaxsbw.tune_feel", result.stop_reason,
                                                                 result.history)
    return convergence_status("tune", message, args.accept_unconverged)
