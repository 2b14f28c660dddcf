"""Metrics: reductions of a recorded signal over the output samples, each defined once.

A reduction is three pieces, so that the same definition serves a running accumulator (the
engine's time loop, which keeps no samples) and an array of stored samples:

- `transform` of each sample (`|x|` for a peak, `x^2` for an RMS);
- `combine`, associative, of two partial results (max, min, +, or "the later one"), with its
  neutral element as the partial result of no samples;
- `finish` of the combined value with the sample count (`sqrt(s / n)` for an RMS).
"""

import math
from collections.abc import Mapping

import jax.numpy as jnp
import numpy as np

from .._model.loop import SIGNAL_UNITS

# Signals a metric can reduce: everything a simulation records, plus the tracking error.
# `voltage_saturated` is 1 at a sample whose held voltage sits at the limit `v_max`, else 0.
# `motor_current_after_start` is the motor current from `START_TRANSIENT` on, zero before it.
METRIC_SIGNAL_UNITS = {**{k: v for k, v in SIGNAL_UNITS.items() if k != "t"}, "tracking_error": "rad",
                       "voltage_saturated": "-", "motor_current_after_start": "A"}
AFTER_START = "motor_current_after_start"
# s: the loop starts from rest with the sine at its full rate, and the front-wheel motor's
# current peaks at 28.5 A at 5 ms whatever the speed; by 0.05 s it is below 0.5 A at 5-30 m/s
# (docs/sweeps.md gives the measurement). The transient is taken to end at twice that.
START_TRANSIENT = 0.1

def _later(a, b):
    return b


# Written as selects: their derivative is one select too (jnp.maximum's splits ties in half,
# several more operations a sample in the engine's loop).
# A NaN sample wins and stays: a running peak of [1, nan, 0.5] is nan, never a plausible 1.
def _larger(a, b):
    return jnp.where((b > a) | jnp.isnan(b), b, a)


def _smaller(a, b):
    return jnp.where((b < a) | jnp.isnan(b), b, a)


def _identity(x):
    return x


# name -> (transform, combine, neutral element of combine, finish)
_REDUCTIONS = {
    "peak": (jnp.abs, _larger, 0.0, lambda s, n: s),
    "rms": (jnp.square, jnp.add, 0.0, lambda s, n: jnp.sqrt(s / n)),
    "mean": (_identity, jnp.add, 0.0, lambda s, n: s / n),
    "max": (_identity, _larger, -jnp.inf, lambda s, n: s),
    "min": (_identity, _smaller, jnp.inf, lambda s, n: s),
    "final": (_identity, _later, jnp.nan, lambda s, n: s),
}
REDUCTIONS = tuple(_REDUCTIONS)

# name -> (signal, reduction); "peak" is max |signal| over the samples, "rms" the root mean square.
METRICS = dict(
    peak_feedback_torque=("feedback_torque", "peak"),
    rms_feedback_torque=("feedback_torque", "rms"),
    peak_tau_e=("tau_e", "peak"),
    peak_x2=("x2", "peak"),
    tracking_rms_error=("tracking_error", "rms"),
    rms_tracking_error=("tracking_error", "rms"),
    saturated_fraction=("voltage_saturated", "mean"),
    peak_motor_voltage=("motor_voltage", "peak"),
    peak_motor_current=(AFTER_START, "peak"),
    peak_motor_current_incl_start=("motor_current", "peak"),
    peak_handwheel_torque=("handwheel_torque", "peak"),
    peak_torsion_bar_torque=("torsion_bar_torque", "peak"),
)


def neutral(reduction: str, shape):
    """The partial result of no samples."""
    return jnp.full(shape, _REDUCTIONS[reduction][2], dtype=jnp.float64)


def update(reduction: str, partial, x):
    """The partial result after one more sample `x`."""
    transform, combine_, _, _ = _REDUCTIONS[reduction]
    return combine_(partial, transform(x))


def source_signal(signal: str) -> str:
    """The signal `signal` is computed from at a sample: the current after the start transient
    from the current (`after_start`), every other from itself."""
    return "motor_current" if signal == AFTER_START else signal


def update_rows(reductions, partial, x):
    """`update` of every row at once: `partial` and `x` `(R, ...)`, row `i` reduced by
    `reductions[i]`; one elementwise expression whose rows take their transform and their
    combination by constant masks (the same operations as `update`'s, so the same numbers)."""
    rows = lambda names: np.asarray([r in names for r in reductions])[(slice(None),) + (None,) * (x.ndim - 1)]  # noqa: E731
    t = jnp.where(rows(("peak",)), jnp.abs(x), jnp.where(rows(("rms",)), jnp.square(x), x))
    out = jnp.where(rows(("peak", "max")), _larger(partial, t), t)  # "final": the later one
    out = jnp.where(rows(("min",)), _smaller(partial, t), out)
    return jnp.where(rows(("rms", "mean")), partial + t, out)


def finish(reduction: str, partial, n: int):
    """The metric from the partial result of `n` samples."""
    return _REDUCTIONS[reduction][3](partial, n)


def combine(reduction: str, a, b):
    """Two partial results as one."""
    return _REDUCTIONS[reduction][1](a, b)


def join(reduction: str, a, n_a: int, b, n_b: int):
    """The metric of `n_a` samples then `n_b` more, from the two parts' finished metrics `a`
    and `b` (an RMS or a mean weighted by its count, "final" the later part's)."""
    if reduction == "rms":
        return jnp.sqrt((n_a * a**2 + n_b * b**2) / (n_a + n_b))
    if reduction == "mean":
        return (n_a * a + n_b * b) / (n_a + n_b)
    return combine(reduction, a, b)


def fold(reduction: str, partials, axes):
    """Partial results combined over `axes` (for a reduction other than `"final"`)."""
    combine_ = _REDUCTIONS[reduction][1]
    if combine_ is jnp.add:
        return jnp.sum(partials, axis=axes)
    return (jnp.max if combine_ is _larger else jnp.min)(partials, axis=axes)


def partial_over(reduction: str, xs, axes):
    """The partial result of the samples `xs` along `axes`."""
    return fold(reduction, _REDUCTIONS[reduction][0](xs), axes)


def reduce_samples(reduction: str, xs, axis: int = -1):
    """The metric of stored samples `xs` along `axis` (the same definition as above)."""
    xs = jnp.moveaxis(jnp.asarray(xs), axis, 0)
    partial = xs[-1] if reduction == "final" else partial_over(reduction, xs, 0)
    return finish(reduction, partial, xs.shape[0])


def start_sample(ctrl_period: float) -> int:
    """The first controller sample at or after `START_TRANSIENT` (the period is static)."""
    return math.ceil(START_TRANSIENT / ctrl_period - 1e-9)


def after_start(x, t):
    """`x` at the samples from `START_TRANSIENT` on, zero before; `0 * x` keeps a NaN sample
    of the transient a NaN, so no reduction hides it."""
    return jnp.where(t >= START_TRANSIENT * (1 - 1e-12), x, 0.0 * x)


def with_tracking_error(signals: dict, v_max=None, t=None) -> dict:
    """The recorded signals plus `tracking_error = delta_ref - delta_fw` (rad), given the limit
    `v_max` (V, broadcast against the signals) `voltage_saturated` (-), and given the samples'
    times `t` (s, broadcast likewise) `motor_current_after_start` (A)."""
    out = {**signals, "tracking_error": signals["delta_ref"] - signals["delta_fw"]}
    if v_max is not None:
        out["voltage_saturated"] = jnp.where(jnp.abs(signals["motor_voltage"]) >= v_max, 1.0, 0.0)
    if t is not None:
        out[AFTER_START] = after_start(signals["motor_current"], t)
    return out


def metric_specs(metrics) -> dict:
    """Validated `name -> (signal, reduction)` from `None` (all of `METRICS`), a sequence of
    names from `METRICS`, or a dict of specs. **Raises:** `ValueError` naming what is wrong."""
    if metrics is None:
        return dict(METRICS)
    if isinstance(metrics, str):
        metrics = [metrics]
    if isinstance(metrics, Mapping):
        specs = dict(metrics)
    else:
        specs = {}
        for name in metrics:
            if name not in METRICS:
                raise ValueError(f"unknown metric {name!r}; known: {', '.join(METRICS)} (or pass a dict "
                                 "name -> (signal, reduction))")
            specs[name] = METRICS[name]
    if not specs:
        raise ValueError("metrics= must name at least one metric")
    for name, spec in specs.items():
        if not (isinstance(spec, tuple) and len(spec) == 2):
            raise ValueError(f"metric {name!r}: give (signal, reduction), got {spec!r}")
        signal, reduction = spec
        if signal not in METRIC_SIGNAL_UNITS:
            raise ValueError(f"metric {name!r}: unknown signal {signal!r}; known: {', '.join(METRIC_SIGNAL_UNITS)}")
        if reduction not in REDUCTIONS:
            raise ValueError(f"metric {name!r}: unknown reduction {reduction!r}; known: {', '.join(REDUCTIONS)}")
    return specs
