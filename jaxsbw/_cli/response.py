"""`jaxsbw response`: the loop's frequency response on one or all surfaces, to Bode plots and CSVs."""

import math
import time

import numpy as np

from .._config import VERSION
from .common import OUT_HELP, add_set_option, parse_overrides

# (input, output) pairs written and plotted by default: what the driver feels and how the car
# answers the handwheel, and what the road sends to the wheel and to the driver.
PAIRS = (
    ("delta_sw", "feedback_torque"),
    ("delta_sw", "yaw_rate"),
    ("delta_sw", "lateral_acceleration"),
    ("w", "x2"),
    ("w", "feedback_torque"),
)
# With the handwheel side (`--set handwheel=actuator`, or `--preset sbw`), also what reaches the
# hands: the torque at the rim and the torsion bar's (the sensor's), and the handwheel's own
# angle where the driver does not prescribe it. A pair whose gain is the input itself (the
# robot's angle, the driver's torque) or zero (the road to a prescribed angle or torque) is left out.
HANDWHEEL_PAIRS = ("handwheel_torque", "torsion_bar_torque", "delta_sw")
PAIR_HELP = ("an input:output pair to write and plot, e.g. --pair steering_torque:delta_sw (repeatable). Default: "
             "delta_sw to feedback_torque, yaw_rate and lateral_acceleration, w to x2 and feedback_torque; with the "
             "handwheel side (--set handwheel=actuator) also both inputs to handwheel_torque, torsion_bar_torque and "
             "delta_sw (where that is not the input itself), and with --set driver=torque the driver's torque "
             "steering_torque [N m] as the input in place of delta_sw [rad]. Outputs: delta_fw, yaw_rate, "
             "lateral_acceleration, tau_e, x2, road_feel_current, feedback_torque, and with the handwheel side "
             "delta_sw, handwheel_torque, torsion_bar_torque")


def driver_input(params) -> str:
    """The name of the driver's input of `frequency_response` for `params`' handwheel mode."""
    return "steering_torque" if params.handwheel != "none" and params.driver == "torque" else "delta_sw"


def default_pairs(params) -> tuple:
    """The pairs written without `--pair`: `PAIRS` with the driver's input, and with the
    handwheel side what reaches the hands (`HANDWHEEL_PAIRS`) from both inputs, the driver's first."""
    driver = driver_input(params)
    pairs = [(driver if i == "delta_sw" else i, o) for i, o in PAIRS]
    if params.handwheel != "none":
        own = {"angle": "delta_sw", "torque": "handwheel_torque"}.get(params.driver)  # the driver's input itself
        extra = [o for o in HANDWHEEL_PAIRS if o != own]
        pairs = ([q for q in pairs if q[0] == driver] + [(driver, o) for o in extra]
                 + [q for q in pairs if q[0] == "w"] + [("w", o) for o in extra])
    return tuple(pairs)


def parse_pairs(items, params) -> tuple:
    """The `--pair IN:OUT` items checked against `params`' handwheel mode (one-line
    `ValueError`s naming the pair and what it needs), or `default_pairs`."""
    from .._simulation.frequency import HANDWHEEL_OUTPUTS, RESPONSE_INPUTS, RESPONSE_OUTPUTS

    if not items:
        return default_pairs(params)
    side = params.handwheel != "none"
    driver = driver_input(params)
    outputs = RESPONSE_OUTPUTS + HANDWHEEL_OUTPUTS
    pairs = []
    for item in items:
        input, sep, output = (part.strip() for part in item.partition(":"))
        if not sep or input not in RESPONSE_INPUTS or output not in outputs:
            raise ValueError(f"--pair {item!r} is not allowed; give INPUT:OUTPUT with an input from "
                             f"{tuple(RESPONSE_INPUTS)} and an output from {outputs}")
        if input == "steering_torque" and driver != "steering_torque":
            raise ValueError(f"--pair {item!r} is not allowed: the input steering_torque needs the handwheel side "
                             "driven by a torque (--set handwheel=actuator --set driver=torque)")
        if input == "delta_sw" and driver != "delta_sw":
            raise ValueError(f"--pair {item!r} is not allowed: with driver=torque the driver's input is "
                             "steering_torque (the handwheel angle is an output)")
        if output in HANDWHEEL_OUTPUTS and not side:
            raise ValueError(f"--pair {item!r} is not allowed: the output {output} needs the handwheel side "
                             "(--set handwheel=actuator, or --preset sbw); without it the hands hold feedback_torque")
        if (input, output) not in pairs:
            pairs.append((input, output))
    return tuple(pairs)


def input_label(input: str, params) -> str:
    """The Bode panel's title word for `input`."""
    if input == "w":
        return "road height w"
    if input == "steering_torque":
        return "driver's torque steering_torque"
    hands = params.handwheel != "none" and params.driver == "hands"
    return "intended handwheel angle delta_sw" if hands else "handwheel angle delta_sw"


def add_response_parser(sub):
    from .._model.params import SURFACES

    p = sub.add_parser(
        "response",
        help="frequency response of the loop below the voltage limit; write Bode plots and CSVs",
        description="Gains of the sampled-data loop (linear tire, no voltage clip) from the handwheel "
        "angle (or the driver's torque) and the road height, at --points log-spaced frequencies from --fmin to "
        "--fmax. With the handwheel side (--set handwheel=actuator and --set driver=angle|torque|hands, or "
        "--preset sbw) also to what the driver's hands meet: handwheel_torque, torsion_bar_torque and the "
        "handwheel angle delta_sw (docs/inputs.md).",
    )
    p.add_argument("--surface", default="all", choices=list(SURFACES) + ["all"])
    p.add_argument("--fmin", type=float, default=0.05, help="lowest frequency [Hz] (default 0.05)")
    p.add_argument("--fmax", type=float, default=50.0, help="highest frequency [Hz], below 1/(2 ctrl_period) (default 50)")
    p.add_argument("--points", type=int, default=200, help="number of log-spaced frequencies (default 200)")
    p.add_argument("--pair", action="append", default=[], metavar="INPUT:OUTPUT", help=PAIR_HELP)
    add_set_option(p, help="override a parameter, e.g. --set V=20, or the handwheel side: --set handwheel=actuator "
                   "--set driver=torque (repeatable)")
    from .._model.presets import PRESETS

    # No --tire: every tire's linearisation about straight running is the linear tire.
    p.add_argument("--preset", default="paper", choices=list(PRESETS),
                   help="the parameter set: the paper's Table 1 factors of Eq. (48), tuned (docs/tuning.md), or "
                   "sbw, the steer-by-wire car with its handwheel side (docs/model.md)")
    p.add_argument("--out", required=True, help=OUT_HELP)
    p.set_defaults(run=_run_response)


def _frequencies(fmin, fmax, points):
    if not (math.isfinite(fmin) and fmin > 0):
        raise ValueError(f"--fmin={fmin!r} is not allowed; it must be a finite frequency > 0 (Hz)")
    if not (math.isfinite(fmax) and fmax > fmin):
        raise ValueError(f"--fmax={fmax!r} is not allowed; it must be > --fmin={fmin!r} (Hz)")
    if points < 2:
        raise ValueError(f"--points={points!r} is not allowed; it must be an integer >= 2")
    return np.geomspace(fmin, fmax, points)


def _run_response(args) -> int:
    import jax

    from .._files import check_output_dir, output_set, write_csv
    from .._model.params import SURFACES, numeric_names, paper_params, stack_params
    from .._report.plots import plot_bode
    from .._simulation.frequency import frequency_response, gain_unit

    # Validate everything before any work or any file.
    overrides = parse_overrides(args.set)
    surfaces = list(SURFACES) if args.surface == "all" else [args.surface]
    freqs = _frequencies(args.fmin, args.fmax, args.points)
    params = stack_params([paper_params(s, preset=args.preset, **overrides) for s in surfaces])
    pairs = parse_pairs(args.pair, params)
    nyquist = 1.0 / (2.0 * params.ctrl_period)
    if freqs[-1] >= nyquist:
        raise ValueError(f"--fmax={args.fmax!r} is not allowed; it must be below the Nyquist frequency "
                         f"1/(2 ctrl_period) = {nyquist:g} Hz")
    check_output_dir(args.out)
    print(f"jaxsbw response: {', '.join(surfaces)}; {len(freqs)} frequencies, {freqs[0]:g}-{freqs[-1]:g} Hz",
          flush=True)
    start = time.perf_counter()
    gains = {}
    for input in dict.fromkeys(i for i, _ in pairs):
        outputs = [o for i, o in pairs if i == input]
        for output, g in frequency_response(params, freqs, input=input, outputs=outputs).items():
            gains[input, output] = np.asarray(jax.device_get(g))  # (surfaces, freqs)
    print(f"  computed in {time.perf_counter() - start:.1f} s (compilation included)", flush=True)


    with output_set(args.out, "response") as out:
        for s_index, surface in enumerate(surfaces):
            columns, units = {"f": freqs}, {"f": "Hz"}
            for input, output in pairs:
                g = gains[input, output][s_index]
                for part, values in (("re", g.real), ("im", g.imag)):
                    name = f"{input}_to_{output}_{part}"
                    columns[name], units[name] = values, gain_unit(output, input)
            values = " ".join(f"{n}={float(np.asarray(getattr(params, n))[s_index]):g}" for n in numeric_names())
            side = (f"; handwheel={params.handwheel}; driver={params.driver}" if params.handwheel != "none" else "")
            comment = (f"jaxsbw {VERSION}; surface={surface}{side}; frequency response below the voltage limit "
                       f"(linear tire), gains at the controller's samples, ctrl_period={params.ctrl_period:g} s\n"
                       f"params: {values}")
            write_csv(out / f"response_{surface}.csv", columns, units, comment=comment)
            panels = {}
            for input, output in pairs:
                label = f"{output} [{gain_unit(output, input)}]"
                panels.setdefault(f"from the {input_label(input, params)}", {})[label] = gains[input, output][s_index]
            plot_bode(freqs, panels, f"Frequency response below the voltage limit ({surface})",
                      out / f"bode_{surface}.png")
    print(f"  wrote {len(surfaces)} CSV files and {len(surfaces)} Bode plots to {args.out}", flush=True)
    return 0
