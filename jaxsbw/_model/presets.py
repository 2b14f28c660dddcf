"""Preset scale factors `(a [A/cm], b [A/rad], c [A/(N m)])` of Eq. (48), per surface.

`"tuned"`: fitted to the project's road feel ([`jaxsbw.default_feel`][], docs/tuning.md) at the
default manoeuvre (30 deg handwheel sine at 0.5 Hz, 1 Hz road, V = 10 m/s, t1 = 10 s,
dt = 1 ms, the sampled-data controller at 1 kHz) by `.venv/bin/python experiments/fit_scale_factors.py`,
which prints this table.
With physically simulated tau_e, Table 1's factors give handwheel torques near 1500 N m
(docs/model.md section 12); these give a peak of 1-5 N m on dry, less on wet, less still on icy.
"""

PRESETS: tuple[str, ...] = ("paper", "tuned")

# Produced by experiments/fit_scale_factors.py (full size); do not edit by hand.
TUNED_SCALE_FACTORS: dict[str, dict[str, float]] = {
    "dry": dict(a=0.197990199, b=21.5154433, c=0.00480601341),
    "wet": dict(a=0.263425389, b=14.3435512, c=0.00320410817),
    "icy": dict(a=0.246561681, b=8.60621857, c=0.00192243913),
}
