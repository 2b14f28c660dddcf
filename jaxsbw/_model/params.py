"""The parameter pytree: Tables 1, 4 and 5 of the paper plus the project's own choices.

Every number is a float64 array leaf, so `jax.grad` and `jax.vmap` reach each one. Structural
choices (which driver and road input) are static fields. Each field's unit, admissible range
and source live once, in its metadata, and drive validation, documentation and CSV headers.
"""

import dataclasses
import difflib
import functools
import math
import weakref
from typing import Literal

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._config import require_x64
from .._custom_types import ParamValue
from .presets import PRESETS, SBW_VALUES, TUNED_SCALE_FACTORS
from .schedule import FactorSchedule, check_schedule_values
from .tire import TIRE_MODELS, AbstractTire, check_zero_slip_slope, tire_model

SURFACES: tuple[str, ...] = ("dry", "wet", "icy")
STEER_INPUTS: tuple[str, ...] = ("sine", "step", "ramp_hold")
ROAD_INPUTS: tuple[str, ...] = ("sine", "flat")
TIRES: tuple[str, ...] = tuple(TIRE_MODELS)
ANTIWINDUP: tuple[str, ...] = ("clamp", "back_calculation", "none")
HANDWHEELS: tuple[str, ...] = ("none", "actuator")
DRIVERS: tuple[str, ...] = ("angle", "torque", "hands")
FRICTION_LAWS: tuple[str, ...] = ("none", "coulomb", "dahl")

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


def _param(unit: str, kind: str, source: str, doc: str, **default):
    return eqx.field(
        converter=_to_float64,
        metadata=dict(unit=unit, kind=kind, source=source, doc=doc),
        **default,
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
    if _not_a_number(x):  # left as it is, for `__check_init__` to refuse by name
        return x
    if not isinstance(x, jax.Array):  # on the host first: JAX converts a float64 array 3x faster
        try:
            return jnp.asarray(np.asarray(x, dtype=np.float64))
        except (TypeError, ValueError):
            pass
    return jnp.asarray(x, dtype=jnp.float64)


def _not_a_number(x) -> bool:
    """Booleans and strings: NumPy would read `True` as 1.0 and `"12"` as 12.0."""
    if isinstance(x, (bool, np.bool_, str, bytes)):
        return True
    dtype = getattr(x, "dtype", None)
    return dtype is not None and np.dtype(dtype).kind in "bUSO"


class _plain_method:
    """A method reached as a plain bound function. Equinox makes every method read from a
    Module a pytree (a `BoundMethod`, so that it can be passed to `jax.jit`), which costs more
    than a `replace` itself (about 85 us); nobody jits `params.replace`."""

    def __init__(self, function):
        self.function = function
        functools.update_wrapper(self, function)

    def __get__(self, instance, owner=None):
        return self.function if instance is None else functools.partial(self.function, instance)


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
    steer_fade_time: ParamValue = _param("s", "nonnegative", "project",
                                         "raised-cosine fade-in of the sine input from t = 0 (0: none)")
    # --- Front-wheel position controller, project ------------------------------------------
    ctrl_kp: ParamValue = _param("V/rad", "real", "project", "proportional gain on the front-wheel angle error")
    ctrl_ki: ParamValue = _param("V/(rad s)", "real", "project", "integral gain on the front-wheel angle error")
    ctrl_kd: ParamValue = _param("V s/rad", "real", "project", "derivative gain on the front-wheel rate error")
    ctrl_ff: ParamValue = _param("-", "real", "project", "fraction of back-EMF feed-forward (1 = full)")
    ctrl_kt: ParamValue = _param("V/rad", "real", "project",
                                 "gain on the tie-rod wind-up (rack steering angle minus wheel angle)")
    ctrl_kc: ParamValue = _param("V/A", "real", "project", "gain on the motor current (a virtual resistance)")
    v_max: ParamValue = _param("V", "positive", "project", "motor voltage limit (symmetric clip)")
    ctrl_tracking_time: ParamValue = _param("s", "positive", "project",
                                            "tracking time T_t of the back-calculation anti-windup")
    # --- Tire friction, project (docs/tires.md) --------------------------------------------
    mu: ParamValue = _param("-", "friction", "project",
                            "tire-road friction coefficient, 0.05-2 (per surface; brush and magic tires)")
    g: ParamValue = _param("m/s^2", "positive", "project", "gravitational acceleration (static axle loads)")
    # --- Tire relaxation, project (docs/model.md section 9) -------------------------------
    relax_f: ParamValue = _param("m", "nonnegative", "project",
                                 "front tire relaxation length (0: no lag, the paper's tire; > 0 with relaxation)",
                                 default=0.0)
    relax_r: ParamValue = _param("m", "nonnegative", "project",
                                 "rear tire relaxation length (0: no lag, the paper's tire; > 0 with relaxation)",
                                 default=0.0)
    # --- Handwheel side, project (docs/model.md section 13) ----------------------------------
    hw_inertia: ParamValue = _param("kg m^2", "positive", "project",
                                    "handwheel and upper-column inertia above the torsion bar", default=0.04)
    hw_damping: ParamValue = _param("N m s/rad", "nonnegative", "project", "upper-column viscous damping",
                                    default=0.05)
    tb_stiffness: ParamValue = _param("N m/rad", "positive", "project",
                                      "torsion-bar (torque sensor) stiffness", default=140.0)
    tb_damping: ParamValue = _param("N m s/rad", "nonnegative", "project", "torsion-bar damping", default=0.1)
    fm_gear: ParamValue = _param("-", "positive", "project",
                                 "feedback-motor gear ratio (motor angle / column angle)", default=15.0)
    fm_inertia: ParamValue = _param("kg m^2", "positive", "project", "feedback-motor rotor inertia (at the motor)",
                                    default=5.0e-5)
    fm_damping: ParamValue = _param("N m s/rad", "nonnegative", "project",
                                    "feedback-motor and gear viscous damping (at the motor)", default=2.0e-3)
    fm_torque_constant: ParamValue = _param("N m/A", "positive", "project",
                                            "feedback-motor torque constant (= back-EMF constant, V s/rad)",
                                            default=0.05)
    fm_resistance: ParamValue = _param("ohm", "positive", "project", "feedback-motor winding resistance",
                                       default=0.1)
    fm_inductance: ParamValue = _param("H", "positive", "project", "feedback-motor winding inductance",
                                       default=2.0e-4)
    fm_v_max: ParamValue = _param("V", "positive", "project", "feedback-motor voltage limit (symmetric clip)",
                                  default=12.0)
    fm_kp: ParamValue = _param("V/A", "real", "project", "current controller's proportional gain", default=0.1)
    fm_ki: ParamValue = _param("V/(A s)", "real", "project", "current controller's integral gain", default=50.0)
    fm_active_damping: ParamValue = _param("N m s/rad", "real", "project",
                                           "active damping at standstill: torque per column rate the feedback "
                                           "motor adds against the sampled column rate", default=0.5)
    fm_active_damping_slope: ParamValue = _param("N m s^2/(rad m)", "real", "project",
                                                 "growth of the active damping with speed V (adds slope * V)",
                                                 default=0.06)
    steer_torque_amp: ParamValue = _param("N m", "real", "project",
                                          "driver torque amplitude (sine) or final value (step, ramp) with "
                                          "driver='torque'", default=1.0)
    arm_stiffness: ParamValue = _param("N m/rad", "nonnegative", "project",
                                       "driver's arm stiffness about the intended angle (driver='hands')",
                                       default=20.0)
    arm_damping: ParamValue = _param("N m s/rad", "nonnegative", "project",
                                     "driver's arm damping (driver='hands')", default=2.0)
    arm_inertia: ParamValue = _param("kg m^2", "nonnegative", "project",
                                     "driver's arm inertia, added to the handwheel's (driver='hands')", default=0.1)
    # --- Friction, project (docs/model.md section 14) -------------------------------------
    column_friction: ParamValue = _param("N m", "nonnegative", "project",
                                         "Coulomb friction torque of the upper column (0: none)", default=0.0)
    rack_friction: ParamValue = _param("N m", "nonnegative", "project",
                                       "Coulomb friction torque of the rack, at the kingpin (0: none)", default=0.0)
    friction_speed: ParamValue = _param("rad/s", "positive", "project",
                                        "velocity scale of the smooth Coulomb law T tanh(omega / scale), at the "
                                        "handwheel (the kingpin's is this / steering_ratio)", default=0.1)
    friction_presliding: ParamValue = _param("rad", "positive", "project",
                                             "Dahl pre-sliding angle T / sigma0 at the handwheel (the kingpin's is "
                                             "this / steering_ratio)", default=0.005)
    # --- Road-feel factors scheduled by speed, project (docs/tuning.md) -----------------------
    # None: Eq. (48)'s factors are `a, b, c` at every speed (the paper). A `FactorSchedule`:
    # they are `a, b, c` times its multipliers, interpolated in `V`; its multipliers are leaves
    # (one scalar per knot, so that sweeps batch them as every other leaf), its knots structure.
    feel_schedule: "FactorSchedule | None" = None
    # --- Structure ------------------------------------------------------------------------
    steer_input: Literal["sine", "step", "ramp_hold"] = eqx.field(static=True, default="sine")
    road_input: Literal["sine", "flat"] = eqx.field(static=True, default="sine")
    # How the error integral stops winding up at the voltage limit (docs/choices.md).
    ctrl_antiwindup: Literal["clamp", "back_calculation", "none"] = eqx.field(static=True, default="clamp")
    # A built-in tire is kept as its name (so `params.tire == "brush"` reads as it always has);
    # any other `AbstractTire` is kept as the object.
    tire: "str | AbstractTire" = eqx.field(static=True, default="linear", converter=_tire_name)
    # Whether the tires relax: two lag states `(alpha_f_eff, alpha_r_eff)` join the loop. It
    # changes the shape of the state, so it is structure (static), not a leaf; `paper_params`
    # and `replace` switch it on when given nonzero relaxation lengths (docs/choices.md).
    relaxation: bool = eqx.field(static=True, default=False)
    # The handwheel side (docs/model.md section 13): "none" (the paper: the feedback torque is
    # the output) or "actuator" (handwheel, torsion bar, feedback motor and its current loop).
    handwheel: Literal["none", "actuator"] = eqx.field(static=True, default="none")
    # Who moves the handwheel: a steering robot ("angle"), a prescribed driver torque
    # ("torque"), or the driver's arms about an intended angle ("hands").
    driver: Literal["angle", "torque", "hands"] = eqx.field(static=True, default="angle")
    # Friction's law (docs/model.md section 14): "none" (no friction terms, the paper's model),
    # "coulomb" (smooth Coulomb) or "dahl" (a state model with pre-sliding). `paper_params` and
    # `replace` switch "none" to "coulomb" when given a nonzero friction torque.
    friction_law: Literal["none", "coulomb", "dahl"] = eqx.field(static=True, default="none")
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
        if self.ctrl_antiwindup not in ANTIWINDUP:
            raise ValueError(f"ctrl_antiwindup={self.ctrl_antiwindup!r} is not allowed; choose one of {ANTIWINDUP}")
        if isinstance(self.ctrl_period, jax.core.Tracer):
            raise ValueError("ctrl_period must be a Python number (it fixes the number of controller steps), "
                             "not a traced value")
        if not isinstance(self.ctrl_period, float):
            raise ValueError(f"parameter ctrl_period={self.ctrl_period!r} is not allowed; it must be a finite "
                             "number > 0 (s)")
        for name in numeric_names() + ("ctrl_period",):
            _check_value(name, getattr(self, name))
        _check_relaxation(self)
        _check_handwheel(self)
        _check_schedule(self.feel_schedule)
        _ALL_CHECKED[id(self)] = self  # what `concrete_leaves_checked` checks, checked

    @_plain_method
    def replace(self, **overrides) -> "Params":
        """Return a copy with the named fields replaced (validated as in `paper_params`)."""
        _check_names(overrides)
        for name, value in overrides.items():
            _check_one_scenario(name, value, getattr(self, name))
        _check_convertible(overrides)
        if overrides.keys() <= _independent_names():
            # Only values that no other check reads: a copy with them converted and checked, what
            # `Params(**values)` would give without rebuilding the other 80 fields (equinox's
            # construction cost most of a short simulation, and it runs again under every eager
            # `vmap` of a function that calls `replace`).
            copy = object.__new__(Params)
            fields = copy.__dict__
            fields.update(self.__dict__)
            for name, value in overrides.items():
                fields[name] = _checked_float64(name, value)
            if _ALL_CHECKED.get(id(self)) is self:  # and so is the copy: its new values were checked now
                _ALL_CHECKED[id(copy)] = copy
            return copy
        values = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        values.update(overrides)
        if "relaxation" not in overrides and implies_relaxation(overrides):
            values["relaxation"] = True
        if "friction_law" not in overrides and values["friction_law"] == "none" and implies_friction(overrides):
            values["friction_law"] = "coulomb"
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


@functools.cache
def numeric_names() -> tuple[str, ...]:
    """The float64 array leaves of `Params` (what `jax.grad`, `jax.vmap` and sweeps reach)."""
    return tuple(f.name for f in dataclasses.fields(Params) if "unit" in f.metadata and not f.metadata.get("static"))


@functools.cache
def _numeric_set() -> frozenset[str]:
    return frozenset(numeric_names())


@functools.cache
def _independent_names() -> frozenset[str]:
    """The numeric fields whose check reads no other field: their range alone (not the
    relaxation lengths and friction torques, which are checked against the structure)."""
    return frozenset(numeric_names()) - {"relax_f", "relax_r", "column_friction", "rack_friction"}


def structure_names() -> tuple[str, ...]:
    """The static fields of `Params`: the inputs, the tire and the controller's sample period."""
    return tuple(f.name for f in dataclasses.fields(Params) if f.name not in numeric_names() + ("feel_schedule",))


@functools.cache
def _all_names() -> tuple[str, ...]:
    return tuple(f.name for f in dataclasses.fields(Params))


@functools.cache
def _all_names_set() -> frozenset[str]:
    return frozenset(_all_names())


def _check_names(overrides: dict) -> None:
    for name in overrides:
        if name not in _all_names_set():
            allowed = _all_names()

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


def _check_schedule(schedule) -> None:
    if schedule is None:
        return
    if not isinstance(schedule, FactorSchedule):
        raise ValueError(f"feel_schedule={schedule!r} is not allowed; give None (the paper's factors at every "
                         "speed) or a jaxsbw.FactorSchedule")
    check_schedule_values(schedule)


def same_structure(name: str, x, y) -> bool:
    """Whether the static field or schedule `name` of two `Params` fixes the same computation."""
    if name == "feel_schedule":
        if x is None or y is None:
            return x is None and y is None
        return (x.speeds, x.interpolation) == (y.speeds, y.interpolation)
    return x == y


def implies_relaxation(values: dict) -> bool:
    """Whether `values` give a concrete nonzero relaxation length (which needs the lag states)."""
    for name in ("relax_f", "relax_r"):
        value = values.get(name)
        if value is not None and not isinstance(value, jax.core.Tracer) and np.any(np.asarray(value) != 0):
            return True
    return False


def implies_friction(values: dict) -> bool:
    """Whether `values` give a concrete nonzero friction torque (which needs a friction law)."""
    for name in ("column_friction", "rack_friction"):
        value = values.get(name)
        if value is not None and not isinstance(value, jax.core.Tracer) and np.any(np.asarray(value) != 0):
            return True
    return False


def _check_handwheel(p: "Params") -> None:
    """The handwheel side's structure: allowed names, and the combinations that have a model."""
    for name, allowed in (("handwheel", HANDWHEELS), ("driver", DRIVERS), ("friction_law", FRICTION_LAWS)):
        if getattr(p, name) not in allowed:
            raise ValueError(f"{name}={getattr(p, name)!r} is not allowed; choose one of {allowed}")
    if p.driver != "angle" and p.handwheel != "actuator":
        raise ValueError(f"driver={p.driver!r} is not allowed with handwheel='none'; it needs handwheel='actuator' "
                         "(a handwheel the driver can turn), or use driver='angle'")
    for name, needs_handwheel in (("column_friction", True), ("rack_friction", False)):
        value = getattr(p, name)
        if isinstance(value, jax.core.Tracer):
            continue
        arr = np.asarray(value)
        if np.any(arr != 0):
            shown = arr[arr != 0].flat[0].item() if arr.ndim else arr.item()
            if p.friction_law == "none":
                raise ValueError(f"parameter {name}={shown!r} is not allowed with friction_law='none'; it must be 0 "
                                 "(N m), or choose friction_law='coulomb' or 'dahl'")
            if needs_handwheel and p.handwheel != "actuator":
                raise ValueError(f"parameter {name}={shown!r} is not allowed with handwheel='none'; it must be 0 "
                                 "(N m): the column has no model there, choose handwheel='actuator'")


def _check_relaxation(p: "Params") -> None:
    if not isinstance(p.relaxation, bool):
        raise ValueError(f"relaxation={p.relaxation!r} is not allowed; it must be True or False")
    for name in ("relax_f", "relax_r"):
        value = getattr(p, name)
        if isinstance(value, jax.core.Tracer):
            continue
        arr = np.asarray(value)
        if p.relaxation and np.any(arr <= 0):
            shown = arr[arr <= 0].flat[0].item() if arr.ndim else arr.item()
            raise ValueError(
                f"parameter {name}={shown!r} is not allowed with relaxation=True; it must be > 0 (m): the lag "
                "(relax / V) d(alpha_eff)/dt + alpha_eff = alpha has no state at 0. Run zero lengths with "
                "relaxation=False (the paper's tire), or give a length well below V ctrl_period"
            )
        if not p.relaxation and np.any(arr != 0):
            shown = arr[arr != 0].flat[0].item() if arr.ndim else arr.item()
            raise ValueError(
                f"parameter {name}={shown!r} is not allowed with relaxation=False; it must be 0 (m), or pass "
                "relaxation=True to add the two lag states"
            )


# Concrete arrays already checked, by id and range (with the array itself, so that a reused
# id is not taken for a checked one): `replace` and every entry point check each Params again, and
# reading 48 device arrays back to NumPy each time cost about as much as a short simulation.
_CHECKED: "weakref.WeakValueDictionary[tuple[int, str], jax.Array]" = weakref.WeakValueDictionary()


def _check_value(name: str, value) -> None:
    # Only concrete values can be checked in Python; traced values are checked inside the
    # compiled computation (`check_params_in_graph`).
    if isinstance(value, jax.core.Tracer):
        return
    key = (id(value), Params.__dataclass_fields__[name].metadata["kind"])  # checked for this range
    if isinstance(value, jax.Array) and _CHECKED.get(key) is value:
        return
    _check_value_now(name, value)
    if isinstance(value, jax.Array):
        _CHECKED[key] = value


def _checked_float64(name: str, value):
    """`value` converted by the field's converter, checked (`ValueError`) on the host before
    it is sent to the device (a Python number is not read back)."""
    if isinstance(value, jax.Array):
        value = _to_float64(value)
        _check_value(name, value)
        return value
    _check_value(name, value)
    value = _to_float64(value)
    if isinstance(value, jax.Array):
        _CHECKED[(id(value), Params.__dataclass_fields__[name].metadata["kind"])] = value
    return value


def _check_value_now(name: str, value) -> None:
    kind = Params.__dataclass_fields__[name].metadata["kind"]
    if _not_a_number(value):
        unit = Params.__dataclass_fields__[name].metadata["unit"]
        raise ValueError(f"parameter {name}={value!r} is not allowed; it must be a number ({unit}), not "
                         f"{'a boolean' if np.asarray(value).dtype == bool else 'text'}")
    allowed, ok = _RANGES[kind]
    arr = np.asarray(value)
    bad = ~(np.isfinite(arr) & ok(arr))
    if np.any(bad):
        shown = arr[bad].flat[0].item() if arr.ndim else arr.item()
        where = "" if arr.ndim == 0 else f" (at batch index {np.argwhere(bad)[0].tolist()})"
        rule = "finite" if allowed == "finite" else f"finite and {allowed}"
        unit = Params.__dataclass_fields__[name].metadata["unit"]
        raise ValueError(f"parameter {name}={shown!r}{where} is not allowed; it must be {rule} ({unit})")


def _check_one_scenario(name: str, value, current) -> None:
    """`replace` of a one-scenario `Params` takes one value per field."""
    if name in _numeric_set() and not isinstance(value, jax.core.Tracer) and not _not_a_number(value):
        shape, have = np.shape(value), np.shape(current)
        if shape != have and shape != ():
            raise ValueError(
                f"parameter {name} has shape {shape}; this Params holds {'one scenario' if have == () else have} "
                "(scalars). For a batch of scenarios use jaxsbw.simulate_batch on jaxsbw.stack_params([...]), "
                "jaxsbw.sweep, or jax.vmap over a function of one scenario"
            )


# `Params` whose concrete leaves all passed `concrete_leaves_checked` (a `Params` is immutable),
# and the copies `replace` made of them: an entry point called again on one (in a loop, or
# under an eager `vmap` of a function that calls `replace`) does not check its 77 leaves again.
_ALL_CHECKED: "weakref.WeakValueDictionary[int, Params]" = weakref.WeakValueDictionary()


def concrete_leaves_checked(params: "Params") -> tuple[str, ...]:
    """Check every concrete numeric leaf of `params` now (`ValueError` naming it), whatever
    built the `Params` (`eqx.tree_at`, `eqx.apply_updates` and `jax.tree.map` skip
    `__check_init__`); return the names of the traced leaves, for `check_params_in_graph`."""
    fields = params.__dict__  # not 77 reads through equinox's attribute lookup
    if _ALL_CHECKED.get(id(params)) is params:
        return tuple(name for name in numeric_names() if isinstance(fields[name], jax.core.Tracer))
    traced = []
    for name in numeric_names():
        value = fields[name]
        if isinstance(value, jax.core.Tracer):
            traced.append(name)
        else:
            _check_value(name, value)
    _check_relaxation(params)  # the lengths against the structure (traced ones are skipped)
    _check_handwheel(params)
    _check_schedule(params.feel_schedule)
    _ALL_CHECKED[id(params)] = params
    return tuple(traced)


@functools.cache
def _kind_rows() -> tuple[tuple[str, np.ndarray], ...]:
    """For each range but "real": the rows of `numeric_names()` that must obey it."""
    kinds = np.array([Params.__dataclass_fields__[name].metadata["kind"] for name in numeric_names()])
    return tuple((kind, np.flatnonzero(kinds == kind)) for kind in _RANGES if kind != "real" and np.any(kinds == kind))


def _all_in_range(values: np.ndarray) -> bool:
    """Whether every row of `values` `(len(numeric_names()), n)` obeys its field's range."""
    ok = np.isfinite(values)
    for kind, rows in _kind_rows():
        ok[rows] &= _RANGES[kind][1](values[rows])
    return bool(ok.all())


def broadcast_params(base: "Params", swept: dict, n: int) -> "Params | None":
    """`base` with every numeric leaf a NumPy `(n,)` float64 array: the `swept` rows where given
    (concrete `(n,)` float64 arrays), `base`'s value elsewhere; checked as `Params(**fields)`
    checks them (ranges, relaxation, friction, schedule), at once over one array of all leaves.

    `None` where a check fails (or `base` itself is not valid): the caller then builds the
    `Params` field by field, whose checks raise the one-line message naming the value. A sweep
    of a few hundred scenarios spent most of its fixed cost on those per-leaf conversions and
    checks (docs/engine.md, "The step's arithmetic, and the sweep's fixed cost").
    """
    try:
        concrete_leaves_checked(base)  # every leaf of `base` valid, whatever built it
    except ValueError:
        return None
    names = numeric_names()
    fields = base.__dict__
    values = np.empty((len(names), n))
    for i, name in enumerate(names):
        values[i] = swept[name] if name in swept else np.asarray(fields[name])
    if not _all_in_range(values):
        return None
    copy = object.__new__(Params)
    copy.__dict__.update(fields)
    copy.__dict__.update(zip(names, values))
    if base.feel_schedule is not None:  # its multipliers are leaves too: one per scenario, as the others
        copy.__dict__["feel_schedule"] = jax.tree.map(
            lambda x: np.broadcast_to(np.asarray(x, np.float64), (n,)), base.feel_schedule)
    if implies_relaxation(swept):  # swept relaxation lengths > 0 need the lag states, as in `paper_params`
        copy.__dict__["relaxation"] = True
    try:
        _check_relaxation(copy)  # the lengths and friction torques against the structure
        _check_handwheel(copy)
        _check_schedule(copy.feel_schedule)
    except ValueError:
        return None
    _ALL_CHECKED[id(copy)] = copy
    return copy


# The error code of `check_params_in_graph`: the failing scenario's flat batch position (the
# smallest has the largest code, which is the one `eqx.branched_error_if` reports under vmap),
# the failing input and what to show of it, packed into one int64.
_POSITION_BITS, _INPUT_SHIFT, _POSITION_SHIFT = 24, 32, 38


def check_params_in_graph(params: "Params", names: tuple[str, ...], traces=(), single: bool = False):
    """Range checks of the traced leaves `names` of `params` `(B,)` and of traced input traces
    `(name, (B, samples))`, inside the compiled computation (eager, jitted and vmapped alike).

    One `eqx.branched_error_if` for all of them: it raises at run time with the first failing
    input's name, value, allowed range and batch index (row-major over nested vmaps, then
    the rows of a batched call), the message `Params` gives for a concrete value.
    """
    inputs = [(name, getattr(params, name)) for name in names] + list(traces)
    if not inputs:
        return params, traces
    bads, payloads = [], []
    if names:
        # Every parameter at once, as rows of one array with each row's rule by mask: a few
        # operations over (names, B) rather than a few per parameter (a third of a jitted
        # simulate's compile time went to the per-parameter form, docs/engine.md).
        values = jax.lax.stop_gradient(jnp.stack(jnp.broadcast_arrays(*[jnp.asarray(v) for _, v in inputs[:len(names)]])))
        kinds = np.array([Params.__dataclass_fields__[name].metadata["kind"] for name in names])
        ok = jnp.isfinite(values)
        for kind in ("positive", "nonnegative", "friction", "speed"):
            rows = kinds == kind
            if rows.any():
                rule = _RANGES[kind][1](values)
                ok = ok & (rule | ~rows.reshape((-1,) + (1,) * (values.ndim - 1)))
        bads.append(~ok)
        payloads.append(jax.lax.bitcast_convert_type(values.astype(jnp.float32), jnp.uint32).astype(jnp.int64))
    for _, value in inputs[len(names):]:  # a trace (B, samples): the first non-finite sample and what it is
        value = jax.lax.stop_gradient(value)
        bad = ~jnp.isfinite(value)
        k = jnp.argmax(bad, axis=-1)
        at = jnp.take_along_axis(value, k[:, None], axis=-1)[:, 0]
        sort = jnp.where(jnp.isnan(at), 0, jnp.where(at > 0, 1, 2))
        bads.append(jnp.any(bad, axis=-1)[None])
        payloads.append((sort << 30 | k).astype(jnp.int64)[None])
    bad = jnp.concatenate(bads)  # (inputs, B)
    first = jnp.argmax(bad, axis=0)  # the first failing input of each scenario
    payload = jnp.take_along_axis(jnp.concatenate(payloads), first[None], axis=0)[0]
    failed = jnp.any(bad, axis=0)  # (B,)
    rows = bad.shape[1]
    position = batch_position(bad.astype(jnp.int32)).astype(jnp.int64)  # -1 outside vmap; `bad` is batched if any input is
    if single:
        flat = jnp.broadcast_to(position, (rows,))
    else:
        flat = jnp.where(position >= 0, position * rows, 0) + jnp.arange(rows, dtype=jnp.int64)
    field = (2**_POSITION_BITS - 1 - flat).astype(jnp.int64)  # flat = -1 (no index): the largest
    code = jnp.where(failed, field << _POSITION_SHIFT | first.astype(jnp.int64) << _INPUT_SHIFT | payload, 0)
    messages = InputMessages(tuple(name for name, _ in inputs))
    params, traces = eqx.branched_error_if((params, traces), jnp.any(failed), jnp.max(code), messages)
    return params, traces


class InputMessages:
    """`eqx.branched_error_if`'s messages, made from the code when one is raised."""

    last = None  # the last message made, for the entry point that turns it into a ValueError

    def __init__(self, names: tuple[str, ...]):
        self.names = names

    def __getitem__(self, code: int) -> str:
        flat = 2**_POSITION_BITS - 1 - (code >> _POSITION_SHIFT)
        name = self.names[(code >> _INPUT_SHIFT) & 63]
        payload = code & (2**_INPUT_SHIFT - 1)
        where = "" if flat < 0 else f" (at batch index [{flat}])"
        if name in Params.__dataclass_fields__:
            meta = Params.__dataclass_fields__[name].metadata
            value = float(np.array(payload, np.uint32).view(np.float32))
            allowed = _RANGES[meta["kind"]][0]
            rule = "finite" if allowed == "finite" else f"finite and {allowed}"
            message = (f"parameter {name}={value:.7g}{where} is not allowed; it must be {rule} ({meta['unit']})")
        else:
            shown = ("nan", "inf", "-inf")[payload >> 30]
            message = (f"{name}[{payload & (2**30 - 1)}]={shown}{where} is not allowed; every sample of the {name} "
                       "trace must be finite")
        InputMessages.last = message
        return message

    def __len__(self) -> int:
        return 2**63 - 1

    def __hash__(self) -> int:
        return hash(self.names)

    def __eq__(self, other) -> bool:
        return isinstance(other, InputMessages) and other.names == self.names


@jax.custom_batching.custom_vmap
def batch_position(x):
    """-1 outside `vmap`; under `vmap`, each element's position in the (flattened) batch."""
    del x
    return jnp.asarray(-1, jnp.int32)


@batch_position.def_vmap
def batch_position_rule(axis_size, in_batched, x):
    (batched,) = in_batched
    if not batched:
        return batch_position(x), False
    outer = batch_position(x[0])  # the position among enclosing vmaps, if any
    return jnp.where(outer >= 0, outer * axis_size, 0) + jnp.arange(axis_size, dtype=jnp.int32), True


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
    relax_f=0.0,
    relax_r=0.0,
    steer_fade_time=0.0,
    ctrl_kp=1.2e4,
    ctrl_ki=2.0e5,
    ctrl_kd=300.0,
    ctrl_ff=1.0,
    ctrl_kt=0.0,
    ctrl_kc=0.0,
    v_max=100.0,
    ctrl_tracking_time=0.01,
    g=9.81,
)


def paper_params(surface: str = "dry", *, preset: str = "paper", **overrides) -> Params:
    """The paper's parameters for one road surface, with optional overrides.

    **Arguments:**

    - `surface`: one of `SURFACES` (`"dry"`, `"wet"`, `"icy"`); selects Table 5's tire
      stiffness `k2` (N/m) and road amplitude `w_amp` (m), and Table 1's scale factors
      `a` (A/cm), `b` (A/rad), `c` (A/(N m)).
    - `preset`: `"paper"` (Table 1's scale factors), `"tuned"` (the factors tuned to a
      plausible road feel, `jaxsbw._model.presets`, docs/tuning.md) or `"sbw"` (the tuned
      factors with relaxing tires, `relax_f` 0.4 m and `relax_r` 0.5 m, the road-wheel
      gains chosen for them on the sampled loop, docs/choices.md, the handwheel actuator and
      Coulomb friction in the column and at the rack, docs/model.md sections 13-14); `**overrides` apply on top.
    - `**overrides`: any field of [`jaxsbw.Params`][] by its name (docs/model.md section 10), for example
      `paper_params("wet", V=25.0, lf=1.1, Caf=90000.0, k2=9000.0)`; also
      `steer_input="sine" | "step" | "ramp_hold"`, `road_input="sine" | "flat"` and
      `tire="linear" | "brush" | "magic"` or a `jaxsbw.AbstractTire` (the paper's linear tire by
      default; docs/tires.md); `relax_f`, `relax_r` (m) > 0 switch `relaxation` on (the
      tires' lag, docs/model.md section 9).

    **Returns:** a [`jaxsbw.Params`][] of float64 scalars.

    **Raises:** `ValueError` for an unknown surface, preset or parameter name, or a value outside
    its admissible range (the message names the parameter, its value and what is allowed).
    """
    require_x64()
    if surface not in SURFACES:
        raise ValueError(f"surface={surface!r} is not allowed; choose one of {SURFACES}")

    if preset not in PRESETS:
        raise ValueError(f"preset={preset!r} is not allowed; choose one of {PRESETS}")
    _check_names(overrides)
    tuned = TUNED_SCALE_FACTORS[surface] if preset in ("tuned", "sbw") else {}
    sbw = SBW_VALUES if preset == "sbw" else {}
    values = {**_TABLE_4, **_SURFACE_VALUES[surface], **_SURFACE_FRICTION[surface], **tuned, **_PROJECT, **sbw,
              **overrides}
    _check_convertible(overrides)
    if "relaxation" not in overrides and implies_relaxation({**sbw, **overrides}):
        values["relaxation"] = True
    if "friction_law" not in values and implies_friction({**sbw, **overrides}):
        values["friction_law"] = "coulomb"
    return Params(**values)


def stack_params(params_list) -> Params:
    """Stack several `Params` along a new leading axis (for `jax.vmap`); they must share their
    structure (inputs, tire, controller period)."""
    first = params_list[0]
    for p in params_list[1:]:
        for name in structure_names() + ("feel_schedule",):
            if not same_structure(name, getattr(p, name), getattr(first, name)):
                raise ValueError(f"cannot stack parameters with different {name} ({getattr(first, name)!r} and "
                                 f"{getattr(p, name)!r}): it fixes the structure of the computation")
    return jax.tree.map(lambda *xs: jnp.stack(xs), *params_list)
