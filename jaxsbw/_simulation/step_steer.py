"""Step-steer metrics in the style of ISO 7401: steady state, response and peak times, overshoot.

ISO 7401 (lateral transient response, open loop) turns the handwheel quickly from straight
running to a fixed angle and holds it at constant speed, then reads each response off its time
history, with time measured from the instant the handwheel passes 50% of its final angle. The
standard asks for a fast steering ramp: as we read it, the handwheel's 10%-90% rise within
0.15 s. `STEP_STEER_RAMP_TIME` (0.15 s, a 10%-90% rise of 0.12 s for a linear ramp) is the
project's default; build the input with

    jaxsbw.paper_params("dry", steer_input="ramp_hold", steer_t0=0.5,
                        steer_ramp_time=jaxsbw.STEP_STEER_RAMP_TIME, steer_amp=..., road_input="flat")

NumPy, not JAX: the metrics take first crossings and maxima of recorded traces, which are
not smooth in the signal; for gradients use the smooth metrics of `jaxsbw.feel_metrics`.
"""

import math

import numpy as np

from .._model.loop import SIGNAL_UNITS
from .validation import refuse_tracers

STEP_STEER_RAMP_TIME = 0.15  # s: a linear ramp with a 10%-90% rise of 0.12 s (ISO 7401 asks <= 0.15 s)
STEADY_WINDOW = 1.0  # s: the steady state is the mean over the record's last second

STEP_METRIC_UNITS = dict(
    steady_state="unit of the signal",
    response_time="s",
    peak_response_time="s",
    overshoot="-",
)

# Signals a step-steer metric makes sense of: any recorded signal but the time itself and the
# input the step is read from.
_SIGNALS = tuple(name for name in SIGNAL_UNITS if name not in ("t", "delta_sw"))


def step_response_metrics(traj, signal: str = "yaw_rate") -> dict:
    """ISO 7401-style metrics of one signal's response to a handwheel step (or fast ramp).

    With $t_{50}$ the instant the handwheel angle `delta_sw` first passes 50% of its step
    (from its first sample to its final value), and $y$ the signal, taken as zero before the
    step (straight running on a flat road):

    - `steady_state`: $y_{ss}$, the mean of $y$ over the record's last second (unit of the
      signal; `jaxsbw.SIGNAL_UNITS`).
    - `response_time` (s): from $t_{50}$ to the first instant $y$ reaches $0.9\\,y_{ss}$.
    - `peak_response_time` (s): from $t_{50}$ to the first instant $y$ reaches its maximum in
      the direction of $y_{ss}$ (its largest $y / y_{ss}$), when that maximum lies before the
      last second. A response without a peak before it (a monotone approach, whose maximum
      is the end of the record) has none: `nan`.
    - `overshoot` (-): peak / $y_{ss}$ - 1; 0 for a response without a peak.

    Crossing instants ($t_{50}$ and the 90% crossing) are interpolated linearly between the
    two samples around them; the peak is the largest sample, so its time is good to one sample
    interval and its value to the signal's curvature over one interval.

    **Arguments:**

    - `traj`: a [`jaxsbw.Trajectory`][] of a step or ramp-and-hold input (for example
      `steer_input="ramp_hold"`, `road_input="flat"`), or any object with arrays `t` (s),
      `delta_sw` (rad) and the signal as attributes, each `(n,)` or, for a batch, `(B, n)`.
      The handwheel must be at its final value over the whole of the last second.
    - `signal`: the name of a recorded signal (`jaxsbw.SIGNAL_UNITS`, but `t` and
      `delta_sw`), such as `"yaw_rate"`, `"lateral_acceleration"`, `"feedback_torque"`.

    **Returns:** a dict of the four metrics (`jaxsbw.STEP_METRIC_UNITS`): Python floats for a
    single trajectory, `(B,)` NumPy arrays for a batch.

    **Raises:** `ValueError` (naming the argument) for an unknown signal, a record shorter than
    the last second plus the step, a handwheel without a step (no change, or still moving in
    the last second), a signal that is not finite, or a zero steady state.
    """
    if not isinstance(signal, str) or signal not in _SIGNALS:
        raise ValueError(f"signal={signal!r} is not allowed; choose one of {_SIGNALS}")
    refuse_tracers("step_response_metrics", [getattr(traj, name, None) for name in ("t", "delta_sw", signal)],
                   "compute it from the trajectory the jitted call returns (the metrics are read with NumPy)")
    try:
        t, steer, y = (np.asarray(getattr(traj, name), dtype=np.float64) for name in ("t", "delta_sw", signal))
    except AttributeError as e:
        raise ValueError(f"traj={type(traj).__name__} is not allowed; it must have arrays t, delta_sw and "
                         f"{signal} ({e})") from None
    if not (t.shape == steer.shape == y.shape) or t.ndim not in (1, 2):
        raise ValueError(f"traj is not allowed: t {t.shape}, delta_sw {steer.shape} and {signal} {y.shape} must "
                         "share one shape, (n,) or (batch, n)")
    if t.ndim == 1:
        return _one(t, steer, y, signal, "")
    rows = [_one(t[i], steer[i], y[i], signal, f" (at batch index {i})") for i in range(t.shape[0])]
    return {key: np.array([row[key] for row in rows]) for key in STEP_METRIC_UNITS}


def _one(t, steer, y, signal, where) -> dict:
    if t.size < 3 or not np.all(np.diff(t) > 0):
        raise ValueError(f"traj.t{where} is not allowed; it must hold at least 3 increasing sample times (s)")
    window = t >= t[-1] - STEADY_WINDOW * (1 + 1e-9)
    if t[-1] - t[0] < STEADY_WINDOW or np.all(window):
        raise ValueError(f"traj{where} is not allowed: it spans {t[-1] - t[0]:g} s; the steady state is the "
                         f"mean over the last {STEADY_WINDOW:g} s, which must follow the step")
    start, final = steer[0], steer[-1]
    step = final - start
    held = np.max(np.abs(steer[window] - final)) <= 1e-9 * abs(step)
    if step == 0 or not held or not np.all(np.isfinite(steer)):
        raise ValueError(f"traj.delta_sw{where} is not allowed: it has no handwheel step (from {start:g} to "
                         f"{final:g} rad, held over the last {STEADY_WINDOW:g} s)")
    t50 = _first_crossing(t, (steer - start) / step, 0.5)
    if not np.all(np.isfinite(y)):
        raise ValueError(f"traj.{signal}{where} is not allowed: it is not finite (a failed simulation?)")
    steady = float(np.mean(y[window]))
    if steady == 0 or abs(steady) <= 1e-12 * np.max(np.abs(y)):
        raise ValueError(f"signal={signal!r}{where} is not allowed: its steady state (mean over the last "
                         f"{STEADY_WINDOW:g} s) is {steady:g}; the metrics are relative to it")
    relative = y / steady
    if t50 >= t[window][0]:
        raise ValueError(f"traj{where} is not allowed: the handwheel passes 50% of its step at {t50:g} s, "
                         f"inside the last {STEADY_WINDOW:g} s")
    # From the step on: what the signal did before it (a road, a transient) is not the response.
    after = max(int(np.searchsorted(t, t50)) - 1, 0)
    response = _first_crossing(t[after:], relative[after:], 0.9, not_before=t50) - t50
    peak = after + int(np.argmax(relative[after:]))
    if window[peak]:
        peak_time, overshoot = math.nan, 0.0
    else:
        peak_time, overshoot = float(t[peak] - t50), float(relative[peak] - 1.0)
    return dict(steady_state=steady, response_time=float(response), peak_response_time=peak_time,
                overshoot=overshoot)


def _first_crossing(t, y, level, not_before=-math.inf) -> float:
    """The first instant (not before `not_before`) `y` reaches `level`, linearly interpolated
    between samples."""
    above = np.flatnonzero(y >= level)
    i = int(above[0])  # exists: the callers' signals end near 1 > level
    if i == 0:
        return max(float(t[0]), not_before)
    frac = (level - y[i - 1]) / (y[i] - y[i - 1])
    return max(float(t[i - 1] + frac * (t[i] - t[i - 1])), not_before)
