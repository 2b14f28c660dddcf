"""Scenarios of a sweep: parsing `grid=` and `samples=`, batched parameters, chunks."""

import dataclasses
from collections.abc import Mapping

import jax
import jax.numpy as jnp
import numpy as np

from .._model.params import Params, broadcast_params, implies_relaxation, numeric_names, structure_names
from .validation import holds_bools_or_text, is_traced


def _as_values(name, values):
    if isinstance(values, (str, bytes)) or isinstance(values, Mapping):
        raise ValueError(f"values of {name!r} must be a sequence or array of numbers, not {type(values).__name__}")
    if holds_bools_or_text(values):
        raise ValueError(f"values of {name!r} must be numbers, not booleans or text: got {values!r}")
    if isinstance(values, jax.core.Tracer):
        arr = values
    else:
        try:
            arr = np.asarray(values, dtype=np.float64)  # NumPy for concrete values: no eager JAX operation
        except (TypeError, ValueError):
            raise ValueError(f"values of {name!r} must be numbers, got {values!r}") from None
    if arr.ndim != 1 or arr.shape[0] == 0:
        raise ValueError(f"values of {name!r} must be a non-empty 1-D sequence, got shape {tuple(arr.shape)}")
    return jnp.asarray(arr, dtype=jnp.float64) if isinstance(arr, jax.core.Tracer) else arr


def check_names(names) -> None:
    allowed = numeric_names()
    for name in names:
        # ctrl_period is static (it fixes the number of steps): `sweep` runs one program per value.
        if name not in allowed and name != "ctrl_period":
            raise ValueError(f"unknown or non-numeric parameter {name!r}; sweepable names: {', '.join(allowed)}, ctrl_period")


def scenarios(grid, samples) -> dict:
    """Swept name -> `(n,)` values: every combination of `grid`, or the rows of `samples`."""
    if grid is not None and samples is not None:
        raise ValueError("give grid= or samples=, not both")
    spec = grid if grid is not None else samples
    if spec is None:
        return {}
    if not isinstance(spec, Mapping) or not spec:
        raise ValueError("grid= and samples= must be non-empty dicts of parameter name -> values")
    check_names(spec)
    values = {k: _as_values(k, v) for k, v in spec.items()}
    if samples is not None:
        lengths = {k: v.shape[0] for k, v in values.items()}
        if len(set(lengths.values())) != 1:
            raise ValueError(f"every samples= array must have the same length, got {lengths}")
        return values
    # Row-major: the last name varies fastest, as itertools.product.
    traced = any(isinstance(v, jax.core.Tracer) for v in values.values())
    mesh = (jnp if traced else np).meshgrid(*values.values(), indexing="ij")
    return {k: m.reshape(-1) for k, m in zip(values, mesh)}


def batched_params(base: Params, swept: dict, n: int) -> Params:
    """One `Params` whose numeric leaves are `(n,)`; validated as `paper_params` validates.
    Concrete values give NumPy leaves (what the chunks are sliced from)."""
    if not is_traced((base, swept)):
        fast = broadcast_params(base, swept, n)
        if fast is not None:
            return fast
        # A value failed a check: the field-by-field construction below names it.
    fields = {f.name: getattr(base, f.name) for f in dataclasses.fields(base)}

    def rows(x):
        # NumPy for a concrete value: one eager JAX operation per leaf cost about 0.3 ms, some
        # 20 ms of a sweep's fixed cost for the 74 leaves (docs/engine.md).
        return jnp.broadcast_to(x, (n,)) if isinstance(x, jax.core.Tracer) else np.broadcast_to(np.asarray(x), (n,))

    for name in numeric_names():
        fields[name] = swept[name] if name in swept else rows(fields[name])
    if base.feel_schedule is not None:  # its multipliers are leaves too: one per scenario, as the others
        fields["feel_schedule"] = jax.tree.map(rows, base.feel_schedule)
    if implies_relaxation(swept):  # swept relaxation lengths > 0 need the lag states, as in `paper_params`
        fields["relaxation"] = True
    return Params(**fields)  # __check_init__ checks every concrete value, naming the bad one


def take(params, start: int, size: int, n: int):
    """Rows `start .. start + size` of a batched pytree (Params, traces), padded by repeating the last row."""
    idx = np.minimum(np.arange(start, start + size), n - 1)
    return jax.tree.map(lambda x: x[idx], params)


def describe_base(base: Params, swept, steering=None, road=None, steering_torque=None) -> str:
    """The unswept parameters as `name=value ...` (empty when they are traced), for files. A
    trace replaces the analytic input it stands for, named `trace` without the analytic input's
    parameters, which drive nothing: a steering trace `steer_input=trace`, a road trace
    `road_input=trace`, a driver-torque trace (`driver=torque`) `steer_input=trace` (the shape
    `steer_input` gives the analytic torque) and `steering_torque=trace`."""
    if any(isinstance(x, jax.core.Tracer) for x in jax.tree.leaves(base)):
        return ""
    unused = set()
    if steering is not None or steering_torque is not None:
        unused |= {"steer_amp", "steer_freq", "steer_t0", "steer_ramp_time", "steer_fade_time"}
    if steering_torque is not None:
        unused.add("steer_torque_amp")
    if road is not None:
        unused |= {"w_amp", "road_freq"}
    fields = base.__dict__  # NumPy's float of a JAX scalar costs a fifth of JAX's
    values = [f"{n}={float(np.asarray(fields[n])):g}" for n in numeric_names() if n not in swept and n not in unused]
    traced_input = {"steer_input": steering is not None or steering_torque is not None, "road_input": road is not None}
    structure = [f"{f}={'trace' if traced_input.get(f) else getattr(base, f)}" for f in structure_names()]
    return " ".join(values + structure + (["steering_torque=trace"] if steering_torque is not None else []))
