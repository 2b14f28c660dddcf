"""Measured inputs for the commands: handwheel and road traces from files, ISO 8608 roads.

Files are read by [`jaxsbw.read_trace`][] (units in the header converted to SI, separators and
decimal commas detected, gaps refused) and put on the controller's grid by
[`jaxsbw.resample`][]; every conversion is printed, so that the user sees what was done.
"""

from pathlib import Path

import numpy as np


def add_trace_options(p) -> None:
    """`--assume-si` and `--time-offset`, for every command that reads trace files."""
    p.add_argument("--assume-si", action="store_true",
                   help="read a trace column whose header has no [unit] in SI units (rad, m, s, N m); "
                   "without it such a column is refused")
    p.add_argument("--time-offset", default=None, metavar="SECONDS|start",
                   help="subtract this from a trace file's times (s), or 'start' to begin at its first sample")


def _offset(args):
    value = getattr(args, "time_offset", None)
    if value is None or value == "start":
        return value
    try:
        return float(value)
    except ValueError:
        raise ValueError(f"--time-offset {value!r} is not allowed; give a number of seconds or 'start'") from None


def trace_on_grid(path, column: str, *, t1: float, ctrl_period: float, args=None, label: str = "") -> tuple:
    """`(samples, notes)`: the column `column` of the trace file `path` in SI units on the
    controller's grid `0, ctrl_period, ..., t1` (s), and what was converted, one line each."""
    from .._simulation.traces import read_trace, resample, resample_note

    trace = read_trace(path, column=column, time_offset=_offset(args),
                       assume_si=bool(getattr(args, "assume_si", False)))
    try:
        samples = resample(trace.t, trace.x, t1, ctrl_period)
    except ValueError as e:
        raise ValueError(f"{path}: {e}") from None
    notes = [f"{path}: {n}" for n in trace.notes]
    how = resample_note(trace.t, t1, ctrl_period)
    notes.append(f"{path}: {how}" if how else f"{label or column} from {path}")
    return samples, notes


def handwheel_trace(args, *, t1: float, ctrl_period: float, command: str):
    """The handwheel trace `--steer FILE` asks for, on the controller's grid up to `t1` (s) (rad),
    its notes printed as `jaxsbw COMMAND: ...`; `None` where `--steer` names an analytic input."""
    from .._model.params import STEER_INPUTS

    if args.steer in STEER_INPUTS:
        return None
    steering, notes = trace_on_grid(args.steer, "delta_sw", t1=t1, ctrl_period=ctrl_period, args=args,
                                    label="handwheel trace")
    for note in notes:
        print(f"jaxsbw {command}: {note}", flush=True)
    return steering


def looks_like_file(spec: str) -> bool:
    return spec.lower().endswith((".csv", ".txt", ".tsv", ".dat")) or Path(spec).exists()


def road_input(spec: str, *, V: float, t1: float, ctrl_period: float, args=None) -> tuple[np.ndarray, list]:
    """`(heights, notes)` of `--road`: a trace file (`t`, `w`) or `iso8608:CLASS[:SEED]`,
    on the controller's grid at speed `V` (m/s)."""
    from .._simulation.roads import iso8608_road

    if spec.lower().startswith("iso8608:"):
        parts = spec.split(":")
        if len(parts) not in (2, 3) or not parts[1]:
            raise ValueError(f"--road {spec!r} is not allowed; use iso8608:CLASS or iso8608:CLASS:SEED, e.g. iso8608:C:7")
        seed = 0
        if len(parts) == 3:
            try:
                seed = int(parts[2])
            except ValueError:
                raise ValueError(f"--road {spec!r}: SEED={parts[2]!r} is not an integer") from None
        road = iso8608_road(parts[1].upper(), V=V, t1=t1, dt=ctrl_period, seed=seed)
        return road, [f"ISO 8608 class {parts[1].upper()} road, seed {seed}, at V={V:g} m/s"]
    return trace_on_grid(spec, "w", t1=t1, ctrl_period=ctrl_period, args=args, label="road heights")


def check_input_spec(option: str, spec: str, analytic, *, road: bool = False) -> None:
    """Refuse a `--steer`/`--road` value that is neither an analytic input nor a file."""
    from .common import did_you_mean

    if spec in analytic or looks_like_file(spec) or (road and spec.lower().startswith("iso8608:")):
        return
    extra = ", a trace file or iso8608:CLASS[:SEED]" if road else " or a trace file"
    raise ValueError(f"{option} {spec!r} is not allowed; give one of {', '.join(analytic)}{extra}"
                     f"{did_you_mean(spec, analytic)}")
