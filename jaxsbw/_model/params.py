"""The parameter pytree: Tables 1, 4 and 5 of the paper plus the project's own choices.

Every number is a float64 array leaf, so `jax.grad` and `jax.vmap` reach each one. Structural
choices (which driver and road input) are static fields. Each field's unit, admissible range
and source live once, in its metadata, and drive validation, documentation and CSV headers.
"""

import dataclasses
import math
from typing import Literal

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._config import require_x64
from .._custom_types import ParamValue
from .tire import TIRE_MODELS, AbstractTire, check_zero_slip_slope, tire_model

SURFACES: tuple[str, ...] = ("dry", "wet", "icy")
STEER_INPUTS: tuple[str, ...] = ("sine", "step", "ramp_hold")
ROAD_INPUTS: tuple[str, ...] = ("sine", "flat")
TIRES: tuple[str, ...] = tuple(TIRE_MODELS)

# Admissible ranges, by kind of quantity.
_RANGES = {
    "positive": ("> 0", lambda v: v > 0),
    "nonnegative": (">= 0", lambda v: v >= 0),
    "real": ("finite", lambda v: np.isfinite(v)),
    # Where the model holds (docs/model.md, "Where the model holds"): a tire-road friction
    # coefficient of ice to racing slicks, and a speed at which the bicycle model's slip
    # angles (lf r / V, growing as 1/V) stay small.
    "friction": (f"in [{0.05}, {2.0}]", lambda v: (v >= 0.05) & (v <= 2.0)),
    "speed": (">= 1", lambda v: v >= 1.0),
}


def _param(unit: str, kind: str, source: str, doc: str):
    return eqx.field(
        converter=_to_float64,
        metadata=dict(unit=unit, kind=kind, source=source, doc=doc),
    )


def _check_convertible(values: dict) -> None:
    """Refuse a numeric field that is no number with a message naming it (`k2='abc'`), before
    the field's converter (which does not know the field's name) sees it."""
    for name, value in values.items():
        field = Params.__dataclass_fields__.get(name)
        if field is None or "unit" not in field.metadata or isinstance(value, jax.core.Tracer):
            continue
        try:
            np.asarray(value, dtype=np.float64)
        except (TypeError, ValueError):
            unit = field.metadata["unit"]
            raise ValueError(f"parameter {name}={value!r} is not allowed; it must be a number ({unit})") from None


def _to_period(x):
    # A plain float (hashable, for the static field); anything that is not a real number is
    # left as it is, for `__check_init__` to refuse with a message naming the parameter.
    if x is None or isinstance(x, (bool, np.bool_, str)) or isinstance(x, jax.core.Tracer):
        return x
    try:
        return float(np.asarray(x, dtype=np.float64))
    except (TypeError, ValueError):
        return x


def _tire_name(tire):
    if isinstance(tire, AbstractTire) and TIRE_MODELS.get(tire.name) == tire:
        return tire.name
    return tire


def _to_float64(x):
    # Leave tracers and existing float64 arrays alone (vmap, grad, tree_at); convert the rest.
    if isinstance(x, jax.Array) and x.dtype == jnp.float64:
        return x
    return jnp.asarray(x, dtype=jnp.float64)


class Params(eqx.Module):
    """All parameters of the coupled steer-by-wire model, in SI units unless stated.

    Build one with [`jaxsbw.paper_params`][]; change fields with `params.replace(name=value)`.
    Every numeric field is a float64 scalar array (or a batch of them under `jax.vmap`).
    The metadata of each field (`Params.describe()`) gives its unit, admissible range and
    source (the paper's table, or "project" for the choices the paper leaves open).
    """

    # --- Front-wheel actuator, Table 4, Eqs. (3)-(14) -------------------------------------
    Gmr: ParamValue = _param("m", "positive", "Table 4", "pinion radius (transformer motor shaft -> rack)")
    Mr: ParamValue = _param("kg", "positive", "Table 4", "rack mass")
    Ctr: ParamValue = _param("rad/(N m)", "positive", "Table 4", "tie-rod compliance")
    Btr: ParamValue = _param("N m s/rad", "nonnegative", "Table 4", "tie-rod damping (listed; unused by Eqs. 3-9)")
    Jwm: ParamValue = _param("kg m^2", "positive", "Table 4", "front-wheel motor rotor inertia")
    Bwm: ParamValue = _param("N m s/rad", "nonnegative", "Table 4", "motor rotor damping")
    Cwm: ParamValue = _param("rad/(N m)", "positive", "Table 4", "motor shaft compliance")
    Gr: ParamValue = _param("rad/m", "positive", "Table 4", "steering-arm ratio (wheel angle per rack travel)")
    Kwm: ParamValue = _param("N m/A", "positive", "Table 4", "motor torque constant (= back-EMF constant, V s/rad)")
    Rwa: ParamValue = _param("ohm", "positive", "Table 4", "motor armature resistance")
    Lwa: ParamValue = _param("H", "positive", "Table 4", "motor armature inductance")
    Br: ParamValue = _param("N s/m", "nonnegative", "Table 4", "rack damping")
    Bt: ParamValue = _param("N m s/rad", "nonnegative", "Table 4", "wheel damping about the steering axis")
    Ktr: ParamValue = _param("A/(N m)", "real", "Table 4", "listed; unused by the printed equations")
    Jt: ParamValue = _param("kg m^2", "positive", "Table 4", "wheel inertia about the steering axis")
    # --- Bicycle model, Table 4, Eqs. (15)-(31) --------------------------------------------
    Caf: ParamValue = _param("N/rad", "positive", "Table 4", "front axle cornering stiffness")
    Car: ParamValue = _param("N/rad", "positive", "Table 4", "rear axle cornering stiffness")
    Cf: ParamValue = _param("N/rad", "positive", "Table 4", "cornering stiffness in the aligning moment, Eq. (31)")
    Iz: ParamValue = _param("kg m^2", "positive", "Table 4", "yaw moment of inertia")
    m: ParamValue = _param("kg", "positive", "Table 4", "vehicle mass")
    lf: ParamValue = _param("m", "positive", "Table 4", "distance from centre of gravity to front axle")
    lr: ParamValue = _param("m", "positive", "Table 4", "distance from centre of gravity to rear axle")
    V: ParamValue = _param("m/s", "speed", "Table 4", "vehicle speed (the bicycle model needs V >= 1 m/s)")
    tp: ParamValue = _param("m", "nonnegative", "Table 4", "pneumatic trail")
    tm: ParamValue = _param("m", "nonnegative", "Table 4", "mechanical trail")
    # --- Quarter car, Table 4, Eqs. (32)-(45) ----------------------------------------------
    m1: ParamValue = _param("kg", "positive", "Table 4", "sprung mass")
    m2: ParamValue = _param("kg", "positive", "Table 4", "unsprung mass")
    k1: ParamValue = _param("N/m", "positive", "Table 4", "suspension stiffness")
    k2: ParamValue = _param("N/m", "positive", "Table 5", "tire vertical stiffness (per surface)")
    b1: ParamValue = _param("N s/m", "nonnegative", "Table 4", "suspension damping")
    b2: ParamValue = _param("N s/m", "nonnegative", "Table 4", "tire damping")
    # --- Road-feel law, Table 1, Eqs. (48)-(49) --------------------------------------------
    a: ParamValue = _param("A/cm", "real", "Table 1", "scale factor of X2 (in cm, as the paper's tables) in Eq. (48)")
    b: ParamValue = _param("A/rad", "real", "Table 1", "scale factor of delta_fw in Eq. (48)")
    c: ParamValue = _param("A/(N m)", "real", "Table 1", "scale factor of tau_e in Eq. (48)")
    # --- Road input, Table 5 and project ---------------------------------------------------
    w_amp: ParamValue = _param("m", "nonnegative", "Table 5", "amplitude of the sinusoidal road (per surface)")
    road_freq: ParamValue = _param("Hz", "nonnegative", "project", "frequency of the sinusoidal road")
    # --- Driver input, project -------------------------------------------------------------
    steer_amp: ParamValue = _param("rad", "real", "project", "handwheel angle amplitude (sine) or final value (step, ramp)")
    steer_freq: ParamValue = _param("Hz", "nonnegative", "project", "handwheel sine frequency")
    steer_t0: ParamValue = _param("s", "nonnegative", "project", "start time of the step or ramp")
    steer_ramp_time: ParamValue = _param("s", "positive", "project", "duration of the ramp of the ramp-and-hold input")
    steering_ratio: ParamValue = _param("-", "positive", "project", "handwheel angle / front-wheel reference angle")
    # --- Front-wheel position controller, project ------------------------------------------
    ctrl_kp: ParamValue = _param("V/rad", "real", "project", "proportional gain on the front-wheel angle error")
    ctrl_ki: ParamValue = _param("V/(rad s)", "real", "project", "integral gain on the front-wheel angle error")
    ctrl_kd: ParamValue = _param("V s/rad", "real", "project", "derivative gain on the front-wheel rate error")
    ctrl_ff: ParamValue = _param("-", "real", "project", "fraction of back-EMF feed-forward (1 = full)")
    v_max: ParamValue = _param("V", "positive", "project", "motor voltage limit (symmetric clip)")
    # --- Tire friction, project (docs/tires.md) --------------------------------------------
    mu: ParamValue = _param("-", "friction", "project",
                            "tire-road friction coefficient, 0.05-2 (per surface; brush and magic tires)")
    g: ParamValue = _param("m/s^2", "positive", "project", "gravitational acceleration (static axle loads)")
    # --- Structure ------------------------------------------------------------------------
    steer_input: Literal["sine", "step", "ramp_hold"] = eqx.field(static=True, default="sine")
    road_input: Literal["sine", "flat"] = eqx.field(static=True, default="sine")
    # A built-in tire is kept as its name (so `params.tire == "brush"` reads as it always has);
    # any other `AbstractTire` is kept as the object.
    tire: "str | AbstractTire" = eqx.field(static=True, default="linear", converter=_tire_name)
    # The controller's sample period fixes how many steps a simulation takes, so it is part of
    # the structure (static), not a traced leaf: it is known inside `jit`, `vmap` and `grad`.
    ctrl_period: float = eqx.field(
        static=True,
        default=1e-3,
        converter=lambda x: _to_period(x),
        metadata=dict(unit="s", kind="positive", source="project",
                      doc="sample period of the position controller (sample, compute, hold)"),
    )

    def __check_init__(self):
        _check_structure(self.steer_input, self.road_input, self.tire)
        if isinstance(self.ctrl_period, jax.core.Tracer):
            raise ValueError("ctrl_period must be a Python number (it fixes the number of controller steps), "
                             "not a traced value")
        if not isinstance(self.ctrl_period, float):
            raise ValueError(f"parameter ctrl_period={self.ctrl_period!r} is not allowed; it must be a finite "
                             "number > 0 (s)")
        for name in numeric_names() + ("ctrl_period",):
            _check_value(name, getattr(self, name))

    def replace(self, **overrides) -> "Params":
        """Return a copy with the named fields replaced (validated as in `paper_params`)."""
        _check_names(overrides)
        values = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        values.update(overrides)
        _check_convertible(overrides)
        return Params(**values)

    @staticmethod
    def describe() -> dict[str, dict[str, str]]:
        """Unit, admissible range, source and meaning of every numeric field."""
        return {
            f.name: dict(
                unit=f.metadata["unit"],
                allowed=_RANGES[f.metadata["kind"]][0],
                source=f.metadata["source"],
                doc=f.metadata["doc"],
            )
            for f in dataclasses.fields(Params)
            if "unit" in f.metadata
        }


def numeric_names() -> tuple[str, ...]:
    """The float64 array leaves of `Params` (what `jax.grad`, `jax.vmap` and sweeps reach)."""
    return tuple(f.name for f in dataclasses.fields(Params) if "unit" in f.metadata and not f.metadata.get("static"))


def structure_names() -> tuple[str, ...]:
    """The static fields of `Params`: the inputs, the tire and the controller's sample period."""
    return tuple(f.name for f in dataclasses.fields(Params) if f.name not in numeric_names())


def _all_names() -> tuple[str, ...]:
    return tuple(f.name for f in dataclasses.fields(Params))


def _check_names(overrides: dict) -> None:
    allowed = _all_names()
    for name in overrides:
        if name not in allowed:
            import difflib

            close = difflib.get_close_matches(str(name), allowed, n=1, cutoff=0.6)
            close = close or [a for a in allowed if a.lower() == str(name).lower()][:1]
            hint = f"did you mean {close[0]!r}? " if close else ""
            raise ValueError(
                f"unknown parameter {name!r}; {hint}allowed names: {', '.join(allowed)}"
            )


def _check_structure(steer_input, road_input, tire="linear") -> None:
    if steer_input not in STEER_INPUTS:
        raise ValueError(
            f"steer_input={steer_input!r} is not allowed; choose one of {STEER_INPUTS}"
        )
    if road_input not in ROAD_INPUTS:
        raise ValueError(
            f"road_input={road_input!r} is not allowed; choose one of {ROAD_INPUTS}"
        )
    model = tire_model(tire)  # a built-in tire's name or an AbstractTire, else ValueError
    if not isinstance(tire, str):
        check_zero_slip_slope(model)


def _check_value(name: str, value) -> None:
    # Only concrete values can be checked in Python; traced values (inside jit, vmap or
    # grad) were checked when the concrete Params they came from was built.
    if isinstance(value, jax.core.Tracer):
        return
    kind = Params.__dataclass_fields__[name].metadata["kind"]
    allowed, ok = _RANGES[kind]
    arr = np.asarray(value)
    bad = ~(np.isfinite(arr) & ok(arr))
    if np.any(bad):
        shown = arr[bad].flat[0].item() if arr.ndim else arr.item()
        where = "" if arr.ndim == 0 else f" (at batch index {np.argwhere(bad)[0].tolist()})"
        rule = "finite" if allowed == "finite" else f"finite and {allowed}"
        unit = Params.__dataclass_fields__[name].metadata["unit"]
        raise ValueError(f"parameter {name}={shown!r}{where} is not allowed; it must be {rule} ({unit})")


def check_traced_params(params: "Params") -> "Params":
    """Range checks for traced parameters (inside the user's `jit`, `vmap` or `grad`).

    Concrete values were checked when their `Params` was built; a traced one can only be
    checked at run time, with `eqx.branched_error_if`, which raises there with a message
    naming the parameter, its allowed range and, under `vmap`, the first failing batch index
    (row-major over the flattened batch when vmaps are nested).
    """
    values = {}
    for f in dataclasses.fields(params):
        value = getattr(params, f.name)
        if "unit" in f.metadata and isinstance(value, jax.core.Tracer):
            kind, unit = f.metadata["kind"], f.metadata["unit"]
            ok = jnp.isfinite(value)
            if kind == "positive":
                ok = ok & (value > 0)
            elif kind == "nonnegative":
                ok = ok & (value >= 0)
            elif kind in ("friction", "speed"):
                ok = ok & _RANGES[kind][1](value)
            rule = "finite" if kind == "real" else f"finite and {_RANGES[kind][0]}"
            value = _error_if_with_index(value, ~ok, f"parameter {f.name} is not allowed; it must be {rule} ({unit})")
        values[f.name] = value
    return Params(**values)


@jax.custom_batching.custom_vmap
def _batch_position(x):
    """-1 outside `vmap`; under `vmap`, each element's position in the (flattened) batch."""
    del x
    return jnp.asarray(-1, jnp.int32)


@_batch_position.def_vmap
def _batch_position_rule(axis_size, in_batched, x):
    (batched,) = in_batched
    if not batched:
        return _batch_position(x), False
    outer = _batch_position(x[0])  # the position among enclosing vmaps, if any
    return jnp.where(outer >= 0, outer * axis_size, 0) + jnp.arange(axis_size, dtype=jnp.int32), True


_INDEX_CODE = 2**30  # codes: 0 = not batched; _INDEX_CODE - i = batch index i


class _IndexedMessages:
    """`eqx.branched_error_if`'s messages, made on demand: the code of the first failing
    batch index is the largest, which is the one equinox reports under vmap."""

    def __init__(self, message: str):
        self.message = message

    def __getitem__(self, code: int) -> str:
        return self.message if code <= 0 else f"{self.message} (at batch index [{_INDEX_CODE - code}])"

    def __len__(self) -> int:
        return _INDEX_CODE + 1

    def __hash__(self) -> int:
        return hash(self.message)

    def __eq__(self, other) -> bool:
        return isinstance(other, _IndexedMessages) and other.message == self.message


def _error_if_with_index(value, bad, message: str):
    position = _batch_position(jax.lax.stop_gradient(value))
    code = jnp.where(bad, jnp.where(position >= 0, _INDEX_CODE - position, 0), 0)
    return eqx.branched_error_if(value, bad, code, _IndexedMessages(message))


# Table 4 (vehicle), with Table 5's dry k2 replaced per surface below.
_TABLE_4 = dict(
    Gmr=7.367e-3, Mr=2.0, Ctr=6.72e-5, Btr=40.0, Jwm=9.8e-4, Bwm=5.7e-4, Cwm=1.29e-3,
    Gr=0.49, Kwm=2.00, Rwa=0.21, Lwa=0.52e-3, Br=90.0, Bt=40.0, Ktr=2.00, Jt=1.8,
    Caf=165000.0, Car=165000.0, Cf=165000.0, Iz=1808.0, m=1300.0, lf=1.22, lr=1.22,
    V=10.0, tp=0.035, tm=0.035,
    m1=466.5, m2=49.8, k1=5700.0, b1=290.0, b2=1400.0,
)

# Tables 1 and 5. w_amp in metres (the paper prints cm).
_SURFACE_VALUES = {
    "dry": dict(k2=15000.0, w_amp=0.009, a=5.0, b=2.0, c=10.0),
    "wet": dict(k2=8000.0, w_amp=0.005, a=3.5, b=4.0, c=7.0),
    "icy": dict(k2=3000.0, w_amp=0.003, a=2.5, b=5.5, c=5.0),
}

# Friction coefficients per surface (sources in docs/tires.md). The paper has none:
# its linear tire does not saturate. Only the "brush" and "magic" tires use them.
_SURFACE_FRICTION = {"dry": dict(mu=1.0), "wet": dict(mu=0.7), "icy": dict(mu=0.1)}

# The project's choices where the paper is silent (docs/choices.md explains each).
_PROJECT = dict(
    road_freq=1.0,
    steer_amp=math.radians(30.0),
    steer_freq=0.5,
    steer_t0=0.5,
    steer_ramp_time=1.0,
    steering_ratio=15.0,
    ctrl_kp=1.2e4,
    ctrl_ki=2.0e5,
    ctrl_kd=300.0,
    ctrl_ff=1.0,
    v_max=100.0,
    g=9.81,
)


def paper_params(surface: str = "dry", *, preset: str = "paper", **overrides) -> Params:
    """The paper's parameters for one road surface, with optional overrides.

    **Arguments:**

    - `surface`: one of `SURFACES` (`"dry"`, `"wet"`, `"icy"`); selects Table 5's tire
      stiffness `k2` (N/m) and road amplitude `w_amp` (m), and Table 1's scale factors
      `a` (A/cm), `b` (A/rad), `c` (A/(N m)).
    - `preset`: `"paper"` (Table 1's scale factors) or `"tuned"` (the factors tuned to a
      plausible road feel, `jaxsbw._model.presets`, docs/tuning.md); `**overrides` apply on top.
    - `**overrides`: any field of [`jaxsbw.Params`][] by its name (docs/model.md section 10), for example
      `paper_params("wet", V=25.0, lf=1.1, Caf=90000.0, k2=9000.0)`; also
      `steer_input="sine" | "step" | "ramp_hold"`, `road_input="sine" | "flat"` and
      `tire="linear" | "brush" | "magic"` or a `jaxsbw.AbstractTire` (the paper's linear tire by
      default; docs/tires.md).

    **Returns:** a [`jaxsbw.Params`][] of float64 scalars.

    **Raises:** `ValueError` for an unknown surface, preset or parameter name, or a value outside
    its admissible range (the message names the parameter, its value and what is allowed).
    """
    require_x64()
    if surface not in SURFACES:
        raise ValueError(f"surface={surface!r} is not allowed; choose one of {SURFACES}")
    from .presets import PRESETS, TUNED_SCALE_FACTORS

    if preset not in PRESETS:
        raise ValueError(f"preset={preset!r} is not allowed; choose one of {PRESETS}")
    _check_names(overrides)
    tuned = TUNED_SCALE_FACTORS[surface] if preset == "tuned" else {}
    values = {**_TABLE_4, **_SURFACE_VALUES[surface], **_SURFACE_FRICTION[surface], **tuned, **_PROJECT, **overrides}
    _check_convertible(overrides)
    return Params(**values)


def stack_params(params_list) -> Params:
    """Stack several `Params` along a new leading axis (for `jax.vmap`); they must share their
    structure (inputs, tire, controller period)."""
    first = params_list[0]
    for p in params_list[1:]:
        for name in structure_names():
            if getattr(p, name) != getattr(first, name):
                raise ValueError(f"cannot stack parameters with different {name} ({getattr(first, name)!r} and "
                                 f"{getattr(p, name)!r}): it fixes the structure of the computation")
    return jax.tree.map(lambda *xs: jnp.stack(xs), *params_list)
