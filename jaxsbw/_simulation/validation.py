"""The checks every entry point shares: output grids, road-feel laws, integers, tracers.

Each check raises `ValueError` naming the argument, its value and what is allowed, before any
work is done (docs/choices.md, "Bad input").
"""

import math

import equinox as eqx
import jax
import numpy as np

from .._errors import SimulationError, Status
from .._model.params import InputMessages, Params, check_params_in_graph, numeric_names
from .._model.road_feel import AbstractRoadFeel, road_feel_law


def check_int(name: str, value, minimum: int) -> int:
    """`value` as a Python int, or `ValueError` if it is not an integer >= `minimum`."""
    if not isinstance(value, (int, np.integer)) or isinstance(value, bool) or value < minimum:
        raise ValueError(f"{name}={value!r} is not allowed; it must be an integer >= {minimum}")
    return int(value)


def check_traced_params(params: Params, single: bool = False) -> Params:
    """`params` with the range check of its traced leaves in the graph (the check `simulate`
    runs inside its compiled function, here for the entry points that trace the parameters
    themselves: `sweep`, `frequency_response`); its concrete leaves were checked when the
    `Params` was made. Run eagerly (under `jax.grad`, say) a bad value is the documented
    `ValueError`, with its batch index; under `jit` equinox's runtime error says the same."""
    names = tuple(name for name in numeric_names() if isinstance(getattr(params, name), jax.core.Tracer))
    if not names:
        return params
    try:
        checked, _ = check_params_in_graph(params, names, (), single)
    except eqx.EquinoxRuntimeError as e:
        if InputMessages.last is not None and InputMessages.last in str(e):
            raise ValueError(InputMessages.last) from None
        raise
    return checked


def is_traced(tree) -> bool:
    """Whether any leaf of `tree` is a JAX tracer (inside `jit`, `vmap` or `grad`)."""
    return any(isinstance(x, jax.core.Tracer) for x in jax.tree.leaves(tree))


def holds_bools_or_text(values) -> bool:
    """Whether `values` (a number, a sequence or an array) holds a boolean or a string where
    numbers belong: NumPy turns `True` into 1.0 and `[True, 20.0]` into `[1.0, 20.0]` silently."""
    if isinstance(values, (bool, np.bool_, str, bytes)):
        return True
    if isinstance(values, (list, tuple)):
        return any(holds_bools_or_text(v) for v in values)
    dtype = getattr(values, "dtype", None)
    return dtype is not None and np.dtype(dtype).kind in "bUS"


def refuse_tracers(what: str, tree, instead: str) -> None:
    """`ValueError` if `tree` is traced: `what` needs concrete values (NumPy, files, Python
    numbers); `instead` says what to do inside `jit`, `vmap` or `grad`."""
    if is_traced(tree):
        raise ValueError(f"{what} cannot be traced (inside jax.jit, jax.vmap or jax.grad); {instead}")


# What a fit, tuning or training says when traced.
RUNS_ITS_OWN_LOOP = ("it runs its own compiled optimisation loop and reads NumPy results: call it outside jit, "
                     "with concrete data")


def output_grid(t1, dt, ctrl_period: float) -> tuple[int, float, int]:
    """`(n, dt, decimation)`: output samples `0, dt, ..., (n - 1) dt <= t1`, `dt` a whole
    multiple `decimation` of the controller's period. `dt=None` is the period itself."""
    if dt is None:
        dt = ctrl_period
    for name, value in (("t1", t1), ("dt", dt)):
        if isinstance(value, jax.core.Tracer):
            raise ValueError(f"{name} cannot be traced (inside jax.jit, jax.vmap or jax.grad): it fixes the number of "
                             "output samples, so it must be a Python number; pass it as a static argument "
                             "(closed over, or static_argnums)")
        if isinstance(value, (jax.Array, np.ndarray)) and np.ndim(value) == 0 and value.dtype != bool:
            value = value.item()  # a concrete scalar array: its number
        if name == "t1":
            t1 = value
        else:
            dt = value
        if not isinstance(value, (int, float, np.floating, np.integer)) or isinstance(value, bool):
            raise ValueError(f"{name}={value!r} is not allowed; it must be a positive number of seconds")
        if not math.isfinite(value) or value <= 0:
            raise ValueError(f"{name}={value!r} is not allowed; it must be finite and > 0 (s)")
    dt = float(dt)
    if dt > t1:
        raise ValueError(f"dt={dt!r} is not allowed; it must be <= t1={t1!r} (s)")
    ratio = dt / ctrl_period
    decimation = round(ratio)
    if decimation < 1 or abs(ratio - decimation) > 1e-9 * ratio:
        raise ValueError(
            f"dt={dt!r} is not allowed with ctrl_period={ctrl_period!r}; the output interval must be a "
            "whole multiple of the controller's sample period (s)"
        )
    # The grid is 0, dt, ..., t1: t1 must be on it. Rounding it would simulate another
    # manoeuvre than the one asked for (t1=1.005 with dt=0.01 would end at 1.0 s).
    steps = t1 / dt
    if abs(steps - round(steps)) > 1e-9 * max(1.0, steps):
        lower, upper = math.floor(steps) * dt, math.ceil(steps) * dt
        what = "the controller's period ctrl_period" if decimation == 1 and dt == ctrl_period else "dt"
        raise ValueError(
            f"t1={t1!r} is not allowed with {what}={dt!r}; the grid 0, dt, ..., t1 needs t1 a whole multiple of "
            f"{what} (s), e.g. {lower:.10g} or {upper:.10g}"
        )
    n = int(round(steps)) + 1
    return n, decimation * ctrl_period, decimation


def check_road_feel(road_feel) -> AbstractRoadFeel:
    """`road_feel=` at the door, as an `AbstractRoadFeel`: a law as it is, `None` as Eq. (48),
    a callable as the network of every scenario, after checking that it returns one current
    for one input (`ValueError` otherwise)."""
    if road_feel is None or isinstance(road_feel, AbstractRoadFeel):
        return road_feel_law(road_feel)
    if not callable(road_feel):
        raise ValueError(
            f"road_feel={road_feel!r} is not allowed; it must be None (Eq. 48), a jaxsbw.AbstractRoadFeel or a "
            "callable mapping (X2 [cm], delta_fw [rad], tau_e [N m]) to a current [A]"
        )
    try:  # its output for one input, without computing it
        out = jax.eval_shape(road_feel, jax.ShapeDtypeStruct((3,), np.float64))
    except Exception:  # noqa: BLE001 - a law that cannot be traced alone fails in the simulation with its own error
        return road_feel_law(road_feel)
    shapes = [getattr(x, "shape", None) for x in jax.tree.leaves(out)]
    if len(shapes) != 1 or shapes[0] != ():
        shown = shapes[0] if len(shapes) == 1 else f"a pytree of {len(shapes)} arrays"
        raise ValueError(
            f"road_feel returns {shown} for one input of shape (3,); it must return one current (A), a scalar: "
            "the input is (X2 [cm], delta_fw [rad], tau_e [N m]) of one sample"
        )
    return road_feel_law(road_feel)


def raise_on_failure(traj, labels=None):
    """Raise `SimulationError` for the first failed scenario of a concrete `traj`."""
    status = np.atleast_1d(np.asarray(traj.status))
    bad = np.flatnonzero(status != Status.OK)
    if bad.size:
        i = int(bad[0])
        where = "" if labels is None else f" for {labels[i]}"
        raise SimulationError(
            f"simulation failed{where}: {Status(int(status[i])).message} "
            f"(status {int(status[i])}); pass throw=False to get the trajectory with its status"
        )


def check_trace(name: str, trace, *, periods: int, ctrl_period: float, rows: int | None = None):
    """A sampled input as float64 `(rows, periods + 1)` (or `(periods + 1,)` if `rows` is None
    and it is one trace), its samples on the controller's grid `t_k = k ctrl_period`.

    `trace` is `(samples,)`, one trace (for every scenario where `rows` is given), or
    `(rows, samples)`, one per scenario; `samples >= periods + 1` (longer traces are cut).
    Traced values (inside `jax.grad`) are taken as they are, after the shape checks.
    """
    unit = {"steering": "rad", "steering_torque": "N m"}.get(name, "m")
    what = f"{name} must be an array of {unit} on the controller's grid t_k = k ctrl_period"
    if isinstance(trace, (str, bytes, dict)) or trace is None:
        raise ValueError(f"{name}={trace!r} is not allowed; {what}")
    if "file_unit" in getattr(trace, "_fields", ()):  # a jaxsbw.Trace, on its file's own times
        raise ValueError(f"{name} is a jaxsbw.Trace, sampled on its file's own times; {what}: pass "
                         f"jaxsbw.resample(trace.t, trace.x, t1, params.ctrl_period)")
    if holds_bools_or_text(trace):
        raise ValueError(f"{name} is not allowed: it is not an array of numbers (it holds booleans or text); "
                         f"{what}")
    traced = is_traced(trace)
    if not traced:
        try:
            trace = np.asarray(trace, dtype=np.float64)
        except (TypeError, ValueError):
            raise ValueError(f"{name} is not allowed: it is not an array of numbers; {what}") from None
    shape = np.shape(trace)
    allowed_ndim = (1,) if rows is None else (1, 2)
    if len(shape) not in allowed_ndim:
        more = "" if rows is None else f" or (n_scenarios={rows}, samples)"
        raise ValueError(f"{name} has shape {shape}; it must be (samples,){more}")
    if len(shape) == 2 and shape[0] != rows:
        raise ValueError(f"{name} has {shape[0]} rows; give one trace for all or one per scenario ({rows})")
    needed = periods + 1
    if shape[-1] < needed:
        raise ValueError(
            f"{name} has {shape[-1]} samples; t1 needs at least {needed} (t1/ctrl_period + 1, "
            f"ctrl_period={ctrl_period!r} s)"
        )
    if not traced:
        bad = ~np.isfinite(trace)
        if np.any(bad):
            index = tuple(int(i) for i in np.argwhere(bad)[0])
            raise ValueError(f"{name}[{', '.join(map(str, index))}]={float(trace[index])!r} is not allowed; "
                             "every sample must be finite")
        _check_plausible(name, trace[..., :needed])
    trace = trace[..., :needed]
    xp = jax.numpy if traced else np
    if rows is not None and len(shape) == 1:
        trace = xp.broadcast_to(trace, (rows, needed))
    return xp.asarray(trace, dtype=np.float64)


# Beyond these a sampled input is no car's (docs/inputs.md, "Plausibility"): a handwheel turns
# about 1.5 turns each way from centre to lock, a road's height varies by centimetres.
MAX_HANDWHEEL_ANGLE = 4 * math.pi  # rad: two turns each way
MAX_ROAD_HEIGHT = 1.0  # m


def _check_plausible(name: str, trace) -> None:
    """Refuse a concrete trace no car's input could be, naming the likely unit mistake."""
    peak = float(np.max(np.abs(trace))) if np.size(trace) else 0.0
    if name == "steering" and peak > MAX_HANDWHEEL_ANGLE:
        raise ValueError(
            f"steering reaches {peak:.4g} rad ({peak / (2 * math.pi):.3g} turns) of handwheel angle; more than "
            f"{MAX_HANDWHEEL_ANGLE / (2 * math.pi):g} turns is no car's handwheel: is the trace in degrees? "
            "(steering is in rad: np.deg2rad(trace))"
        )
    if name == "road" and peak > MAX_ROAD_HEIGHT:
        raise ValueError(
            f"road reaches {peak:.4g} m of height; more than {MAX_ROAD_HEIGHT:g} m is no road: is the trace in mm "
            "or cm? (road is in m: trace / 1000 from mm)"
        )


def check_driver_traces(params: Params, steering, steering_torque) -> None:
    """A driver trace must match `params.driver`: `steering_torque` (N m) the torque driver's,
    `steering` (rad) the robot's angle or the hands' intended angle."""
    if steering_torque is not None and params.driver != "torque":
        raise ValueError(f"steering_torque is not allowed with driver={params.driver!r}; it needs driver='torque' "
                         "(with handwheel='actuator')")
    if steering is not None and params.driver == "torque":
        raise ValueError("steering is not allowed with driver='torque' (the handwheel angle is then a state); give "
                         "the driver's torque as steering_torque= (N m), or use driver='angle' or 'hands'")
