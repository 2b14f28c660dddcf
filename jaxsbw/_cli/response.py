"""`jaxsbw response`: the loop's frequency response on one or all surfaces, to Bode plots and CSVs."""

import math
import time

import numpy as np

from .._config import VERSION
from .common import OUT_HELP, add_set_option, parse_overrides

# (input, output) pairs written and plotted: what the driver feels and how the car answers
# the handwheel, and what the road sends to the wheel and to the driver.
PAIRS = (
    ("delta_sw", "feedback_torque"),
    ("delta_sw", "yaw_rate"),
    ("delta_sw", "lateral_acceleration"),
    ("w", "x2"),
    ("w", "feedback_torque"),
)
INPUT_LABELS = {"delta_sw": "handwheel angle delta_sw", "w": "road height w"}


def add_response_parser(sub):
    from .._model.params import SURFACES

    p = sub.add_parser(
        "response",
        help="frequency response of the loop below the voltage limit; write Bode plots and CSVs",
        description="Gains of the sampled-data loop (linear tire, no voltage clip) from the handwheel "
        "angle and the road height, at --points log-spaced frequencies from --fmin to --fmax.",
    )
    p.add_argument("--surface", default="all", choices=list(SURFACES) + ["all"])
    p.add_argument("--fmin", type=float, default=0.05, help="lowest frequency [Hz] (default 0.05)")
    p.add_argument("--fmax", type=float, default=50.0, help="highest frequency [Hz], below 1/(2 ctrl_period) (default 50)")
    p.add_argument("--points", type=int, default=200, help="number of log-spaced frequencies (default 200)")
    add_set_option(p)
    from .._model.presets import PRESETS

    # No --tire: every tire's linearisation about straight running is the linear tire.
    p.add_argument("--preset", default="paper", choices=list(PRESETS),
                   help="scale factors a, b, c of Eq. (48): the paper's Table 1, or tuned (docs/tuning.md)")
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
    nyquist = 1.0 / (2.0 * params.ctrl_period)
    if freqs[-1] >= nyquist:
        raise ValueError(f"--fmax={args.fmax!r} is not allowed; it must be below the Nyquist frequency "
                         f"1/(2 ctrl_period) = {nyquist:g} Hz")
    check_output_dir(args.out)
    print(f"jaxsbw response: {', '.join(surfaces)}; {len(freqs)} frequencies, {freqs[0]:g}-{freqs[-1]:g} Hz",
          flush=True)
    start = time.perf_counter()
    gains = {}
    for input in dict.fromkeys(i for i, _ in PAIRS):
        outputs = [o for i, o in PAIRS if i == input]
        for output, g in frequency_response(params, freqs, input=input, outputs=outputs).items():
            gains[input, output] = np.asarray(jax.device_get(g))  # (surfaces, freqs)
    print(f"  computed in {time.perf_counter() - start:.1f} s (compilation included)", flush=True)


    with output_set(args.out, "response") as out:
        for s_index, surface in enumerate(surfaces):
            columns, units = {"f": freqs}, {"f": "Hz"}
            for input, output in PAIRS:
                g = gains[input, output][s_index]
                for part, values in (("re", g.real), ("im", g.imag)):
                    name = f"{input}_to_{output}_{part}"
                    columns[name], units[name] = values, gain_unit(output, input)
            values = " ".join(f"{n}={float(np.asarray(getattr(params, n))[s_index]):g}" for n in numeric_names())
            comment = (f"jaxsbw {VERSION}; surface={surface}; frequency response below the voltage limit "
                       f"(linear tire), gains at the controller's samples, ctrl_period={params.ctrl_period:g} s\n"
                       f"params: {values}")
            write_csv(out / f"response_{surface}.csv", columns, units, comment=comment)
            panels = {}
            for input, output in PAIRS:
                label = f"{output} [{gain_unit(output, input)}]"
                panels.setdefault(f"from the {INPUT_LABELS[input]}", {})[label] = gains[input, output][s_index]
            plot_bode(freqs, panels, f"Frequency response below the voltage limit ({surface})",
                      out / f"bode_{surface}.png")
    print(f"  wrote {len(surfaces)} CSV files and {len(surfaces)} Bode plots to {args.out}", flush=True)
    return 0
