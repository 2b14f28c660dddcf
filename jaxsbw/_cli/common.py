"""What every subcommand shares: `--set NAME=VALUE` overrides, the model options (`--tire`,
`--preset`, `--steer`, `--road`, `--throw`), one-line usage errors and "did you mean"."""

import argparse
import difflib

import numpy as np

from .._model.params import structure_names

OUT_HELP = (
    "output directory, replaced as a whole when the run succeeds (a failed or killed run "
    "leaves it as it was): new, empty, or an earlier jaxsbw run's output; see docs/choices.md"
)

# Parameters whose value is a name, not a number (`--set tire=brush`, `--set handwheel=actuator`):
# every structural field of Params but the implied `relaxation` flag and the numeric period.
STRING_FIELDS = tuple(name for name in structure_names() if name not in ("relaxation", "ctrl_period"))


def did_you_mean(name: str, choices) -> str:
    """`"; did you mean 'V'?"` for the closest of `choices`, or `""`."""
    close = difflib.get_close_matches(str(name), [str(c) for c in choices], n=1, cutoff=0.6)
    if not close and isinstance(name, str):
        # Case slips (`vv`, `K2`) are the commonest typo of a one- or two-letter name.
        lower = [c for c in choices if str(c).lower() == name.lower()]
        close = lower[:1]
    return f"; did you mean {close[0]!r}?" if close else ""


def parse_overrides(items):
    overrides = {}
    for item in items:
        name, sep, value = item.partition("=")
        name = name.strip()
        if not sep or not name:
            raise ValueError(f"--set {item!r} is not allowed; use NAME=VALUE, e.g. --set V=20")
        if name in STRING_FIELDS:
            overrides[name] = value.strip()
            continue
        try:
            overrides[name] = float(value)
        except ValueError:
            raise ValueError(f"--set {item!r}: value {value!r} of {name} is not a number") from None
    return overrides


class OneLineParser(argparse.ArgumentParser):
    """Usage errors as one line on stderr and exit status 2, like every other CLI error."""

    def error(self, message):
        self.exit(2, f"{self.prog}: error: {message} (see --help)\n")


def add_set_option(parser, help: str = "override a parameter, e.g. --set V=20 or --set tire=brush (repeatable)") -> None:
    """`--set NAME=VALUE` (repeatable), read by `parse_overrides`."""
    parser.add_argument("--set", action="append", default=[], metavar="NAME=VALUE", help=help)


def add_integrator_option(parser) -> None:
    """`--integrator NAME`: the shorthand names of `integrator=` (their defaults)."""
    from .._engine.integrator import INTEGRATOR_NAMES

    parser.add_argument("--integrator", default="exponential", choices=list(INTEGRATOR_NAMES),
                        help="the engine's exponential step (default) or diffrax's adaptive reference (docs/engine.md)")


def add_model_options(p, *, preset: bool = True, throw: bool = True) -> None:
    """`--tire`, `--preset`, `--steer`, `--road`, `--throw/--no-throw` and the trace options,
    the same on every command that simulates."""
    from .._model.params import STEER_INPUTS, TIRES
    from .._model.presets import PRESETS
    from .inputs import add_trace_options

    p.add_argument("--tire", default=None, choices=list(TIRES),
                   help="tire model (docs/tires.md; default the paper's linear tire)")
    if preset:
        p.add_argument("--preset", default="paper", choices=list(PRESETS),
                       help="scale factors a, b, c of Eq. (48): the paper's Table 1, or tuned to a handwheel "
                       "torque (docs/tuning.md)")
    p.add_argument(
        "--steer",
        default="sine",
        metavar="INPUT|FILE.csv",
        help=f"driver input: one of {', '.join(STEER_INPUTS)}, or a CSV file of a measured handwheel trace "
        "with columns t and delta_sw, units in the header (e.g. t [s],delta_sw [deg]); converted to SI "
        "and put on the controller's grid (docs/inputs.md)",
    )
    p.add_argument(
        "--road",
        default="sine",
        metavar="INPUT|FILE.csv|iso8608:CLASS[:SEED]",
        help="road input: sine or flat, a CSV file with columns t and w (e.g. t [s],w [mm]), or a random "
        "ISO 8608 road of class A-H (e.g. iso8608:C or iso8608:C:7) at the vehicle's speed",
    )
    add_trace_options(p)
    if throw:
        p.add_argument("--throw", action=argparse.BooleanOptionalAction, default=True,
                       help="stop with an error when a simulation fails (default); --no-throw writes the "
                       "outputs with the failure recorded (NaN after the failure)")


def model_overrides(args, overrides: dict) -> dict:
    """`overrides` with `--tire`, `--preset` and the analytic `--steer`/`--road` added."""
    from .._model.params import ROAD_INPUTS, STEER_INPUTS

    out = dict(overrides)
    if getattr(args, "tire", None) is not None:
        if "tire" in out and out["tire"] != args.tire:
            raise ValueError(f"--tire {args.tire} and --set tire={out['tire']} disagree; give one")
        out["tire"] = args.tire
    if args.steer in STEER_INPUTS:
        out.setdefault("steer_input", args.steer)
    if args.road in ROAD_INPUTS:
        out.setdefault("road_input", args.road)
    return out


def strip_unit(name: str) -> str:
    """A CSV header's column name without its unit: `"t [s]"` -> `"t"`."""
    return name.split("[", 1)[0].strip()


ACCEPT_HELP = ("exit 0 even when the fit did not converge (the files are written either way; without this "
               "flag a fit that did not converge exits 1)")


def add_accept_option(parser) -> None:
    """`--accept-unconverged`: a fit that did not converge still exits 0."""
    parser.add_argument("--accept-unconverged", action="store_true", help=ACCEPT_HELP)


def convergence_status(command: str, message: str | None, accept: bool) -> int:
    """Print a fit's convergence message (one line, stderr) and return the exit status:
    0 when it converged or `accept` is set, 1 otherwise."""
    import sys

    if message is None:
        return 0
    print(f"jaxsbw {command}: {'warning' if accept else 'error'}: {message}", file=sys.stderr, flush=True)
    return 0 if accept else 1


def add_schedule_option(parser) -> None:
    """`--schedule FILE`: Eq. (48)'s factors scheduled by speed, from `jaxsbw tune`'s output."""
    parser.add_argument("--schedule", default=None, metavar="FILE",
                        help="a factor schedule over speed: the schedule.json that jaxsbw tune writes")


def read_schedule(path, surfaces, preset: str):
    """The `FactorSchedule` of a `jaxsbw tune` output file, for `surfaces` on `preset`.

    **Raises:** `ValueError` starting "--schedule", for an unreadable file, a missing or bad
    entry, or a schedule tuned on another surface or preset (its multipliers scale that preset's
    factors on that surface)."""
    import json

    from .._model.schedule import FactorSchedule

    what = f"--schedule {path}"
    try:
        with open(path) as f:
            doc = json.load(f)
    except OSError as e:
        raise ValueError(f"{what}: cannot read it ({e.strerror or e})") from None
    except ValueError as e:
        raise ValueError(f"{what}: not a JSON file ({e})") from None
    if not isinstance(doc, dict) or not all(k in doc for k in ("speeds_m_per_s", "multipliers", "interpolation")):
        raise ValueError(f"{what}: not a schedule (it needs speeds_m_per_s, multipliers and interpolation, as jaxsbw "
                         "tune writes them)")
    if doc.get("preset") not in (None, preset):
        raise ValueError(f"{what} was tuned on preset {doc['preset']!r}; its multipliers scale those factors: give "
                         f"--preset {doc['preset']}")
    other = [s for s in surfaces if doc.get("surface") not in (None, s)]
    if other:
        raise ValueError(f"{what} was tuned on surface {doc['surface']!r}, not {other[0]!r}: give --surface "
                         f"{doc['surface']}")
    try:
        multipliers = {k: doc["multipliers"][k] for k in ("a", "b", "c") if k in doc["multipliers"]}
        return FactorSchedule(doc["speeds_m_per_s"], **multipliers, interpolation=doc["interpolation"])
    except (TypeError, ValueError, KeyError) as e:
        raise ValueError(f"{what}: {str(e).splitlines()[0] if str(e) else type(e).__name__}") from None


def schedule_note(schedule) -> str:
    """A CSV comment's words for a factor schedule (empty without one): its knots and multipliers."""
    if schedule is None:
        return ""
    table = schedule.table()
    knots = ",".join(f"{v:g}" for v in schedule.speeds)
    rows = "; ".join(f"{k} x " + ",".join(f"{float(v):.6g}" for v in np.asarray(table[k]).ravel()) for k in table)
    return f"; feel_schedule ({schedule.interpolation}) at {knots} m/s: {rows}"
