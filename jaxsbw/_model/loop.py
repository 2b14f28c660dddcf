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

from .actuator import ACTUATOR_STATES, actuator_vector_field
from .bicycle import aligning_moment, bicycle_vector_field, front_slip_angle
from .params import Params
from .quarter_car import quarter_car_vector_field
from .road_feel import road_feel_law

BICYCLE_STATES = ("beta", "r")
LAG_STATES = ("alpha_f_eff", "alpha_r_eff")  # the tires' relaxation (docs/model.md section 9)
QUARTER_CAR_STATES = ("x1", "dx1", "x2", "dx2")


def state_names(relaxation: bool = False) -> tuple[str, ...]:
    """The loop's states in order: actuator, bicycle (with relaxation its two lag states),
    quarter car, the controller's error integral.

    **Arguments:** `relaxation`, as `Params.relaxation`: whether the tires' lag states
    `alpha_f_eff`, `alpha_r_eff` (rad) follow `(beta, r)`.

    **Returns:** the names, `jaxsbw.STATE_NAMES` (14) without relaxation, 16 with it.
    """
    bicycle = BICYCLE_STATES + (LAG_STATES if relaxation else ())
    return ACTUATOR_STATES + bicycle + QUARTER_CAR_STATES + ("error_integral",)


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
    def steering(self) -> slice:
        """Actuator and bicycle: the part of the plant the tire acts in."""
        return slice(0, self.bicycle.stop)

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
def state_layout(relaxation: bool = False, extra: tuple[str, ...] = ()) -> StateLayout:
    """The `StateLayout` of the loop's states (`state_names(relaxation)`) and `extra` rows."""
    return StateLayout(state_names(relaxation) + tuple(extra))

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
)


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
    p = params
    rows = state_layout(p.relaxation)
    delta_fw = x[rows["delta_fw"]]
    tau_e = aligning_moment(x[rows.bicycle], delta_fw, p)
    return jnp.concatenate(
        [
            actuator_vector_field(x[rows.actuator], jnp.stack([voltage, tau_e]), p),
            bicycle_vector_field(x[rows.bicycle], delta_fw, p),
            quarter_car_vector_field(x[rows.quarter_car], road, p),
        ]
    )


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
    p = params
    rows = state_layout(p.relaxation)
    delta_fw = state[rows["delta_fw"]]
    bic = state[rows.bicycle]
    tau_e = aligning_moment(bic, delta_fw, p)
    x2 = state[rows["x2"]]
    x2_cm = CM_PER_M * x2
    current = road_feel_law(road_feel).current(x2_cm, delta_fw, tau_e, p)
    dbeta = bicycle_vector_field(bic, delta_fw, p)[0]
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
        feedback_torque=p.Kwm * current,  # Eq. (49)
    )
