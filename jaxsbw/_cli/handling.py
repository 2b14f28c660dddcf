"""`jaxsbw handling`: steady-state handling and steering feel across speed, to CSVs and plots."""

import math
import time

import numpy as np

from .._config import VERSION
from .common import (
    OUT_HELP,
    add_schedule_option,
    add_set_option,
    parse_overrides,
    read_schedule,
    schedule_note,
)


def add_handling_parser(sub):
    from .._model.params import SURFACES, TIRES
    from .._model.presets import PRESETS

    p = sub.add_parser(
        "handling",
        help="steady-state handling and feedback torque against lateral acceleration and speed; CSVs and plots",
        description="The loop's steady turns (SAE J266, ISO 4138, ISO 13674-1 figures): understeer gradient, "
        "yaw-rate gain, feedback torque and its gradient at 0 g and 0.1 g, per speed, and the torque and "
        "handwheel angle against lateral acceleration up to the tire's limit (docs/handling.md).",
    )
    p.add_argument("--surface", default="dry", choices=list(SURFACES) + ["all"], help="road surface (default dry)")
    p.add_argument("--preset", default="paper", choices=list(PRESETS),
                   help="scale factors of Eq. (48): Table 1's or the tuned ones (default paper)")
    p.add_argument("--tire", default="linear", choices=list(TIRES), help="tire model (default linear)")
    p.add_argument("--speeds", default="5:40:8", metavar="START:STOP:COUNT|V1,V2,...",
                   help="vehicle speeds [m/s]: COUNT evenly spaced values, both ends included, or a list "
                   "(default 5:40:8)")
    p.add_argument("--points", type=int, default=41,
                   help="lateral accelerations per curve, from 0 to 0.95 of the tire's limit (default 41)")
    add_set_option(p)
    add_schedule_option(p)
    p.add_argument("--out", required=True, help=OUT_HELP)
    p.set_defaults(run=_run_handling)


def parse_speeds(text: str) -> np.ndarray:
    """`START:STOP:COUNT` or `V1,V2,...` (m/s) to an array of speeds, each finite and > 0."""
    what = f"--speeds {text!r}"
    if ":" in text:
        parts = text.split(":")
        if len(parts) != 3:
            raise ValueError(f"{what} is not allowed; a range is START:STOP:COUNT, e.g. 5:40:8")
        try:
            start, stop, count = float(parts[0]), float(parts[1]), int(parts[2])
        except ValueError:
            raise ValueError(f"{what} is not allowed; START and STOP must be numbers, COUNT an integer") from None
        if count < 1:
            raise ValueError(f"{what} is not allowed; COUNT must be >= 1")
        values = np.linspace(start, stop, count)
    else:
        try:
            values = np.asarray([float(v) for v in text.split(",")])
        except ValueError:
            raise ValueError(f"{what} is not allowed; give numbers separated by commas or START:STOP:COUNT") from None
    if not all(math.isfinite(v) and v > 0 for v in values):
        raise ValueError(f"{what} is not allowed; every speed must be finite and > 0 (m/s)")
    return values


def _run_handling(args) -> int:
    from .._files import check_output_dir, output_set, write_csv
    from .._model.params import SURFACES, numeric_names, paper_params
    from .._simulation.handling import CURVE_UNITS, FIGURE_UNITS, steady_state_handling

    # Validate everything before any work or any file.
    overrides = parse_overrides(args.set)
    speeds = parse_speeds(args.speeds)
    if args.points < 2:
        raise ValueError(f"--points={args.points!r} is not allowed; it must be an integer >= 2")
    surfaces = list(SURFACES) if args.surface == "all" else [args.surface]
    if args.schedule is not None:
        overrides["feel_schedule"] = read_schedule(args.schedule, surfaces, args.preset)
    params = {s: paper_params(s, preset=args.preset, tire=args.tire, **overrides) for s in surfaces}
    check_output_dir(args.out)
    print(f"jaxsbw handling: {', '.join(surfaces)}; {args.tire} tire, {args.preset} factors; "
          f"{len(speeds)} speeds {speeds[0]:g}-{speeds[-1]:g} m/s", flush=True)
    start = time.perf_counter()
    results = {s: steady_state_handling(p, speeds, points=args.points) for s, p in params.items()}
    print(f"  computed in {time.perf_counter() - start:.1f} s (compilation included)", flush=True)
    failed = {s: int((~np.asarray(r.converged)).sum()) for s, r in results.items()}

    with output_set(args.out, "handling") as out:
        written = 0
        for surface, r in results.items():
            p = params[surface]
            values = " ".join(f"{n}={float(np.asarray(getattr(p, n))):g}" for n in numeric_names() if n != "V")
            comment = (f"jaxsbw {VERSION}; surface={surface}; tire={args.tire}; preset={args.preset}; "
                       f"steady turns on a flat road (docs/handling.md){schedule_note(p.feel_schedule)}\nparams: "
                       + values)
            columns = {k: np.asarray(getattr(r, k)) for k in FIGURE_UNITS}
            write_csv(out / f"handling_{surface}.csv", columns, FIGURE_UNITS, comment=comment)
            n = r.lateral_acceleration.shape[-1]
            curves = {"speed": np.repeat(np.asarray(r.speed), n)}
            curves.update({k: np.asarray(getattr(r, k)).ravel() for k in CURVE_UNITS})
            write_csv(out / f"curves_{surface}.csv", curves, {"speed": "m/s", **CURVE_UNITS}, comment=comment)
            _plot_curves(r, surface, args, out / f"torque_and_angle_{surface}.png")
            _plot_gradients(r, surface, args, out / f"gradients_{surface}.png", float(p.g))
            written += 4
    print(f"  wrote {written} files to {args.out}", flush=True)
    for surface, r in results.items():
        row = np.asarray(r.torque_gradient_at_0p1g)
        print(f"  {surface}: feedback-torque gradient at 0.1 g [N m per m/s^2]: "
              + ", ".join(f"{v:g} m/s: {g:.3g}" for v, g in zip(np.asarray(r.speed), row)), flush=True)
    if any(failed.values()):
        for surface, count in failed.items():
            if count:
                print(f"jaxsbw handling: error: {surface}: {count} steady turns did not converge (the tire's "
                      "inverse or the voltage limit); they are nan in the files", flush=True)
        return 1
    return 0


def _plot_curves(r, surface, args, path):
    from .._files import save_figure
    from .._report.plots import pyplot

    plt = pyplot()
    fig, (ax_t, ax_a) = plt.subplots(1, 2, figsize=(11, 4))
    colours = plt.cm.viridis(np.linspace(0.0, 0.9, len(np.asarray(r.speed))))
    for i, v in enumerate(np.asarray(r.speed)):
        ay = np.asarray(r.lateral_acceleration[i])
        ax_t.plot(ay, np.asarray(r.torque[i]), color=colours[i], label=f"{v:g} m/s")
        ax_a.plot(ay, np.degrees(np.asarray(r.handwheel_angle[i])), color=colours[i], label=f"{v:g} m/s")
    ax_t.set_ylabel("feedback torque T_fb [N m]")
    ax_a.set_ylabel("handwheel angle [deg]")
    for ax in (ax_t, ax_a):
        ax.set_xlabel("lateral acceleration [m/s^2]")
        ax.grid(alpha=0.3)
    ax_a.legend(fontsize=8, title="speed")
    fig.suptitle(f"Steady turns: {surface}, {args.tire} tire, {args.preset} factors")
    fig.tight_layout()
    save_figure(fig, path)
    plt.close(fig)


def _plot_gradients(r, surface, args, path, g):
    from .._files import save_figure
    from .._report.plots import pyplot

    plt = pyplot()
    v = np.asarray(r.speed)
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.8))
    ax = axes[0]
    ax.plot(v, np.asarray(r.torque_gradient_at_0g), "o-", label="on centre (0 g)")
    ax.plot(v, np.asarray(r.torque_gradient_at_0p1g), "s--", label="at 0.1 g")
    ax.set_ylabel("torque gradient [N m per m/s^2]")
    ax.legend(fontsize=8)
    ax = axes[1]
    ax.plot(v, np.asarray(r.yaw_rate_gain), "o-")
    ax.set_ylabel("yaw-rate gain [1/s per rad of handwheel]")
    ax = axes[2]
    ax.plot(v, np.degrees(np.asarray(r.understeer_gradient)) * g, "o-")
    ax.set_ylabel("understeer gradient [deg/g of wheel angle]")
    for ax in axes:
        ax.set_xlabel("speed [m/s]")
        ax.grid(alpha=0.3)
    fig.suptitle(f"Gradients against speed: {surface}, {args.tire} tire, {args.preset} factors")
    fig.tight_layout()
    save_figure(fig, path)
    plt.close(fig)
