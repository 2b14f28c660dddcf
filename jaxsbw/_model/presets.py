"""Presets of [`jaxsbw.paper_params`][]: the scale factors `(a [A/cm], b [A/rad], c [A/(N m)])`
of Eq. (48) per surface, and the steer-by-wire car's tires and controller.

`"tuned"`: fitted to the project's road feel ([`jaxsbw.default_feel`][], docs/tuning.md) at the
default manoeuvre (30 deg handwheel sine at 0.5 Hz, 1 Hz road, V = 10 m/s, t1 = 10 s,
dt = 1 ms, the sampled-data controller at 1 kHz) by `.venv/bin/python experiments/fit_scale_factors.py`,
which prints this table.
With physically simulated tau_e, Table 1's factors give handwheel torques near 1500 N m
(docs/model.md section 12); these give a peak of 1-5 N m on dry, less on wet, less still on icy.
"""

PRESETS: tuple[str, ...] = ("paper", "tuned", "sbw")

# `"sbw"`: the paper's vehicle as a steer-by-wire car runs it: the tuned factors, relaxing tires
# (relaxation lengths 0.4 m front, 0.5 m rear, docs/model.md section 9) and the road-wheel gains
# chosen on the sampled loop for them (docs/choices.md, "Gains chosen on the sampled loop",
# printed by `.venv/bin/python experiments/controller_design.py`). With relaxation the default
# gains leave the wheel's ~19 Hz mode growing at 5 m/s and above; these damp every steering mode
# between 1 and 100 Hz to a damping ratio of 0.3 or more at 3-40 m/s, with or without relaxation
# and the road load.
#
# It also models the handwheel side (docs/model.md section 13: the handwheel actuator with the
# parameters' defaults, its active damping scheduled by speed among them, a steering robot as
# the driver; docs/choices.md, "The handwheel side's damping") and friction (section 14, the
# smooth Coulomb law): 0.5 N m in the upper column (public range 0.2-1 N m) and 20 N m at the
# kingpin.
SBW_VALUES: dict[str, float | str] = dict(
    relax_f=0.4,
    relax_r=0.5,
    ctrl_kp=1.02e5,
    ctrl_ki=4.96e6,
    ctrl_kd=1330.0,
    ctrl_kt=9.54e4,
    ctrl_kc=0.525,
    ctrl_ff=1.0,
    handwheel="actuator",
    friction_law="coulomb",
    column_friction=0.5,
    rack_friction=20.0,
)

# Produced by experiments/fit_scale_factors.py (full size); do not edit by hand.
TUNED_SCALE_FACTORS: dict[str, dict[str, float]] = {
    "dry": dict(a=0.197990199, b=21.5154433, c=0.00480601341),
    "wet": dict(a=0.263425389, b=14.3435512, c=0.00320410817),
    "icy": dict(a=0.246561681, b=8.60621857, c=0.00192243913),
}
