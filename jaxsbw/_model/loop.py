"""The coupled steer-by-wire loop: a continuous plant closed by a sampled-data controller.

driver -> controller (samples, computes, holds) -> actuator <-> bicycle; road -> quarter car.

The plant has 13 continuous states; the controller adds one discrete state, the integral of
the front-wheel angle error. A simulation records all 14 (docs/engine.md):

| index | state |
|---|---|
| 0-6 | actuator `(p2, p6, q9, p13, q16, p18, delta_fw)` |
| 7-8 | bicycle `(beta, r)` |
| 9-12 | quarter car `(x1, dx1/dt, x2, dx2/dt)` |
| 13 | controller: the error integral `I_k` (rad s), advanced once per sample |

With `Params.relaxation` the tires' two lag states `(alpha_f_eff, alpha_r_eff)` follow `(beta,
r)` (16 states, 15 of the plant). Every row is addressed by its name through `StateLayout`,
which derives the rows from the names (`state_layout`).

The aligning moment tau_e of the bicycle model (Eq. 31) is the actuator's road torque
(Eq. 13): the only two-way coupling. The quarter car runs beside them and meets the rest only
in the road-feel law, Eq. (48). Between two controller samples the motor voltage is held, so
the plant is an ODE with a constant input (`plant_vector_field`).

Every function here is elementwise in the scenario: a state given as rows `(14, B)` with
parameter leaves of shape `(B,)` evaluates `B` scenarios at once (the engine's layout).
"""

import dataclasses
import functools

import jax.numpy as jnp

from .._config import require_x64
from .actuator import ACTUATOR_STATES, actuator_vector_field
from .bicycle import aligning_moment, bicycle_vector_field, front_slip_angle
from .friction import column_friction_torque, dahl_rate, friction_states, kingpin_scale, rack_friction_torque
from .handwheel import HANDWHEEL_STATES, handwheel_torque, handwheel_vector_field, torsion_bar_torque
from .params import Params
from .quarter_car import quarter_car_vector_field
from .road_feel import road_feel_law

BICYCLE_STATES = ("beta", "r")
LAG_STATES = ("alpha_f_eff", "alpha_r_eff")  # the tires' relaxation (docs/model.md section 9)
QUARTER_CAR_STATES = ("x1", "dx1", "x2", "dx2")


def state_names(relaxation: bool = False, handwheel: str = "none", friction: tuple[str, ...] = ()) -> tuple[str, ...]:
    """The loop's states in order: actuator, bicycle (with relaxation its two lag states), the
    handwheel side, friction's states, quarter car, the controller's error integral.

    **Arguments:** `relaxation`, as `Params.relaxation`: whether the tires' lag states
    `alpha_f_eff`, `alpha_r_eff` (rad) follow `(beta, r)`; `handwheel`, as `Params.handwheel`
    (`"actuator"` adds `jaxsbw/_model/handwheel.py`'s nine states); `friction`, the states of
    the friction law (`jaxsbw/_model/friction.py`, `friction_states`).

    **Returns:** the names, `jaxsbw.STATE_NAMES` (14) for the paper's model, 16 with relaxation.
    """
    bicycle = BICYCLE_STATES + (LAG_STATES if relaxation else ())
    side = HANDWHEEL_STATES if handwheel == "actuator" else ()
    return ACTUATOR_STATES + bicycle + side + tuple(friction) + QUARTER_CAR_STATES + ("error_integral",)


def params_state_names(params: Params) -> tuple[str, ...]:
    """`state_names` for the structure of `params`."""
    return state_names(params.relaxation, params.handwheel, friction_states(params))


STATE_NAMES = state_names(False)  # the paper's model
N_STATES = len(STATE_NAMES)


@dataclasses.dataclass(frozen=True)
class StateLayout:
    """The rows of a state vector, by name: the loop's states (`state_names`), optionally
    followed by rows of the engine's own (its oscillators, `jaxsbw/_engine/`).

    Every index and slice is derived from `names`, so a state added to `state_names` moves
    every row that follows it, everywhere."""

    names: tuple[str, ...]

    def __getitem__(self, name: str) -> int:
        return self.names.index(name)

    def span(self, first: str, last: str) -> slice:
        """The rows from `first` to `last`, both included."""
        return slice(self[first], self[last] + 1)

    @property
    def size(self) -> int:
        return len(self.names)

    @property
    def relaxation(self) -> bool:
        return LAG_STATES[0] in self.names

    @property
    def actuator(self) -> slice:
        return self.span(ACTUATOR_STATES[0], ACTUATOR_STATES[-1])

    @property
    def bicycle(self) -> slice:
        """`(beta, r)`, with relaxation `(beta, r, alpha_f_eff, alpha_r_eff)`."""
        return self.span("beta", LAG_STATES[-1] if self.relaxation else "r")

    @property
    def handwheel(self) -> bool:
        return HANDWHEEL_STATES[0] in self.names

    @property
    def hand(self) -> slice:
        """The handwheel side's states (empty without it)."""
        if not self.handwheel:
            return slice(self.bicycle.stop, self.bicycle.stop)
        return self.span(HANDWHEEL_STATES[0], HANDWHEEL_STATES[-1])

    @property
    def steering(self) -> slice:
        """Actuator, bicycle, the handwheel side and friction's states: everything the engine's
        steering step carries (all but the quarter car)."""
        return slice(0, self.quarter_car.start)

    @property
    def quarter_car(self) -> slice:
        return self.span(QUARTER_CAR_STATES[0], QUARTER_CAR_STATES[-1])

    @property
    def plant(self) -> slice:
        """The continuous states: everything before the error integral."""
        return slice(0, self["error_integral"])

    @property
    def loop(self) -> slice:
        """The loop's states (what a simulation records)."""
        return slice(0, self["error_integral"] + 1)


@functools.cache
def state_layout(relaxation: bool = False, extra: tuple[str, ...] = (), handwheel: str = "none",
                 friction: tuple[str, ...] = ()) -> StateLayout:
    """The `StateLayout` of the loop's states (`state_names(relaxation, handwheel, friction)`)
    and `extra` rows."""
    return StateLayout(state_names(relaxation, handwheel, friction) + tuple(extra))


def params_layout(params: Params, extra: tuple[str, ...] = ()) -> StateLayout:
    """The `StateLayout` of the loop's states for the structure of `params`, and `extra` rows."""
    return state_layout(params.relaxation, tuple(extra), params.handwheel, friction_states(params))

CM_PER_M = 100.0

# Unit of every recorded signal; the CSV header and the docs read them from here.
SIGNAL_UNITS = dict(
    t="s",
    delta_sw="rad",
    delta_ref="rad",
    delta_fw="rad",
    beta="rad",
    yaw_rate="rad/s",
    alpha_f="rad",
    lateral_acceleration="m/s^2",
    tau_e="N m",
    x1="m",
    x2="m",
    w="m",
    motor_voltage="V",
    motor_current="A",
    road_feel_current="A",
    feedback_torque="N m",
    handwheel_torque="N m",
    torsion_bar_torque="N m",
)


def state_feel_current(state, params: Params, road_feel=None):
    """The road-feel current (A) from the loop's states (rows first), by the law `road_feel`
    (`jaxsbw/_model/road_feel.py`; `None` for Eq. 48): what the ECU computes at a sample."""
    p = params
    rows = params_layout(p)
    delta_fw = state[rows["delta_fw"]]
    tau_e = aligning_moment(state[rows.bicycle], delta_fw, p)
    return road_feel_law(road_feel).current(CM_PER_M * state[rows["x2"]], delta_fw, tau_e, p)


def frictionless_loop(params: Params) -> Params:
    """`params` without friction, the handwheel side kept: the loop whose linearisation
    `closed_loop_transition` and `frequency_response` take. Friction is left out rather than
    linearised: its slope at rest (`T_c / omega_s`, a steep damper) describes only motions
    slower than `friction_speed`, and over a larger motion its damping per cycle falls as one
    over the amplitude, so the loop without it is the one a large motion sees, the least
    damped (docs/model.md section 14)."""
    p = params
    if p.friction_law == "none":
        return p
    zero = lambda x: jnp.zeros_like(x)  # noqa: E731
    return p.replace(friction_law="none", column_friction=zero(p.column_friction), rack_friction=zero(p.rack_friction))


def plant_vector_field(x, voltage, road, params: Params):
    """Time derivative of the 13 plant states, Eqs. (3)-(9), (13), (17)-(23), (31), (32)-(43).

    **Arguments:**

    - `x`: the plant state `(13,)`, the first 13 entries of `jaxsbw.STATE_NAMES` (SI units:
      Wb, N m s, rad, N s, rad, N m s, rad; rad, rad/s; m, m/s, m, m/s); with
      `params.relaxation` `(15,)`, the lag states `alpha_f_eff, alpha_r_eff` (rad) after `r`.
    - `voltage`: the motor voltage `Vw` (V) the controller holds over the current sample.
    - `road`: `(w, dw/dt)`, road height (m) and its rate (m/s) under the front wheel.
    - `params`: a [`jaxsbw.Params`][].

    **Returns:** `dx/dt` `(13,)` (`(15,)`), each entry in its state's unit per second.
    """
    require_x64()
    p = params
    rows = params_layout(p)
    delta_fw = x[rows["delta_fw"]]
    tau_e = aligning_moment(x[rows.bicycle], delta_fw, p)
    omega_t = x[rows["p18"]] / p.Jt
    bristle = lambda name: x[rows[name]] if name in rows.names else None  # noqa: E731
    # The rack's friction opposes the wheel's turning as the road torque does (Eq. 8).
    rack = rack_friction_torque(omega_t, bristle("rack_bristle"), p) if p.friction_law != "none" else 0.0
    parts = [actuator_vector_field(x[rows.actuator], jnp.stack([voltage, tau_e + rack]), p),
             bicycle_vector_field(x[rows.bicycle], delta_fw, p)]
    if rows.handwheel:
        hw = x[rows.hand]
        column = column_friction_torque(hw[1], bristle("column_bristle"), p) if p.friction_law != "none" else 0.0
        parts.append(handwheel_vector_field(hw, column, p))
    if p.friction_law == "dahl":
        scale = kingpin_scale(p)
        parts.append(dahl_rate(omega_t, x[rows["rack_bristle"]], p.friction_presliding * scale,
                               p.friction_speed * scale)[None])
        if rows.handwheel:
            parts.append(dahl_rate(x[rows["hw_rate"]], x[rows["column_bristle"]], p.friction_presliding,
                                   p.friction_speed)[None])
    parts.append(quarter_car_vector_field(x[rows.quarter_car], road, p))
    return jnp.concatenate(parts)


def identical_signals(params: Params) -> tuple[tuple[str, str], ...]:
    """`(signal, same_as)` pairs of `loop_signals` that are one quantity for the structure of
    `params`: without the handwheel side the hands hold the feedback torque itself, so the
    handwheel's and the torsion bar's torques are the feedback torque. A running reduction
    needs only one of each (`_engine/observers.py`)."""
    if params_layout(params).handwheel:
        return ()
    return (("handwheel_torque", "feedback_torque"), ("torsion_bar_torque", "feedback_torque"))


def loop_signals(state, voltage, delta_sw, w, params: Params, road_feel=None) -> dict:
    """Every recorded signal at one controller sample.

    **Arguments:**

    - `state`: the 14 loop states at the sample (`jaxsbw.STATE_NAMES`; 16 with relaxation,
      `state_names`).
    - `voltage`: the voltage `u_k` (V) the controller computed at this sample and holds.
    - `delta_sw`: the handwheel angle (rad) at the sample; `w`: the road height (m).
    - `params`: a [`jaxsbw.Params`][]; `road_feel`: the law, a [`jaxsbw.AbstractRoadFeel`][]
      (`None` for Eq. (48); a callable on `(X2 [cm], delta_fw [rad], tau_e [N m])` giving the
      current (A) for that network).

    **Returns:** a dict with the signals of `jaxsbw.SIGNAL_UNITS` (but `t`).
    """
    require_x64()
    p = params
    rows = params_layout(p)
    delta_fw = state[rows["delta_fw"]]
    bic = state[rows.bicycle]
    tau_e = aligning_moment(bic, delta_fw, p)
    x2 = state[rows["x2"]]
    x2_cm = CM_PER_M * x2
    current = road_feel_law(road_feel).current(x2_cm, delta_fw, tau_e, p)
    dbeta = bicycle_vector_field(bic, delta_fw, p)[0]
    feedback = p.Kwm * current  # Eq. (49)
    if rows.handwheel:
        hw = state[rows.hand]
        bristle = state[rows["column_bristle"]] if "column_bristle" in rows.names else None
        column = column_friction_torque(hw[1], bristle, p)
        felt, bar = handwheel_torque(hw, column, p), torsion_bar_torque(hw, p)
    else:  # the paper's model: the hands hold the feedback torque itself
        felt, bar = feedback, feedback
    return dict(
        delta_sw=delta_sw,
        delta_ref=delta_sw / p.steering_ratio,
        delta_fw=delta_fw,
        beta=bic[0],
        yaw_rate=bic[1],
        alpha_f=front_slip_angle(bic, delta_fw, p),
        lateral_acceleration=p.V * (dbeta + bic[1]),
        tau_e=tau_e,
        x1=state[rows["x1"]],
        x2=x2,
        w=w,
        motor_voltage=voltage,
        motor_current=state[rows["p2"]] / p.Lwa,
        road_feel_current=current,
        feedback_torque=feedback,
        handwheel_torque=felt,
        torsion_bar_torque=bar,
    )
