"""What the controller reads at a sample: the analytic inputs (from the oscillator rows where the
step is exponential) or sampled traces, and the voltage it computes and holds there.
"""

from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._model.handwheel import current_command, current_controller
from .._model.inputs import driver_torque_input, fade_in, handwheel_angle, road_height
from .._model.loop import state_feel_current
from .._model.params import Params
from .._model.position_controller import unclipped_voltage
from .state import engine_rows


class Traces(NamedTuple):
    """Sampled inputs on the controller's grid `t_k = k Ts`, or `None` for the analytic input
    of `Params`: `(B, K + 1)` as `run` takes them, `(K + 1, B)` (samples first, scenarios last)
    inside the time loop.

    - `steering`: handwheel angles (rad); the controller's rate is the backward difference
      `(delta_k - delta_{k-1}) / Ts`, zero at `k = 0`, as an ECU computes it.
    - `road`: road heights (m), held first-order between samples (`dw/dt` is the slope of
      each interval), integrated exactly with the quarter car.
    - `steering_torque`: the driver's torque on the handwheel (N m, `driver="torque"`), held
      first-order between samples. With `driver="hands"`, `steering` is the intended angle.
    """

    steering: jax.Array | None = None
    road: jax.Array | None = None
    steering_torque: jax.Array | None = None


def sample_at(trace, k):
    return jax.lax.dynamic_index_in_dim(trace, k, axis=0, keepdims=False)


def inputs_at(z, k, p: Params, integrator, traces: Traces):
    """Handwheel angle, its rate (rad, rad/s) and road height (m) at sample `k` (float).

    An integrator with `oscillator_inputs` (the exponential one) carries the sines in the
    oscillator rows (exact rotations); the adaptive one evaluates them at `t`: the two paths
    agree without sharing this code. `integrator` is an `AbstractIntegrator`.
    A trace is read at its sample.
    """
    rows = engine_rows(p)
    t = k * p.ctrl_period
    i = k.astype(jnp.int32)
    if p.driver != "angle":
        # The handwheel is free: its sensor's angle and rate are the road wheel's reference.
        delta_sw, rate = z[rows["hw_angle"]], z[rows["hw_rate"]]
    elif traces.steering is not None:
        delta_sw = sample_at(traces.steering, i)
        rate = (delta_sw - sample_at(traces.steering, jnp.maximum(i - 1, 0))) / p.ctrl_period
    elif p.steer_input == "sine" and integrator.oscillator_inputs:
        # The oscillator carries the sine exactly; the fade-in window multiplies at the sample.
        window, window_rate = fade_in_at_sample(t, p)
        sine, cosine = z[rows["steer_sin"]], z[rows["steer_cos"]]
        delta_sw = window * sine
        rate = window * 2 * jnp.pi * p.steer_freq * cosine + window_rate * sine
    else:
        delta_sw, rate = handwheel_angle(t, p)
    if traces.road is not None:
        w = sample_at(traces.road, i)
    elif p.road_input == "sine" and integrator.oscillator_inputs:
        w = z[rows["road_sin"]]
    else:
        w, _ = road_height(t, p)
    return delta_sw, rate, w


def fade_in_at_sample(t, p: Params):
    """`fade_in(t, p)` at one sample time `t` (a scalar, s) of a batch: the same numbers, but
    the window's cosine and sine are evaluated only while some scenario still fades in
    (`t < max steer_fade_time`); after that, and with no fade-in at all (the default), the
    window is exactly 1 and its rate 0 without them. In the time loop the trigonometry was a
    third of a step's time (docs/engine.md, "Where the engine's time goes")."""
    T = p.steer_fade_time
    shape = jnp.broadcast_shapes(jnp.shape(t), jnp.shape(T))
    if not isinstance(T, jax.core.Tracer) and not np.any(np.asarray(T) != 0):  # `without_fade_in`
        return jnp.ones(shape), jnp.zeros(shape)
    if jnp.ndim(t) != 0:
        return fade_in(t, p)
    return jax.lax.cond(t < jnp.max(p.steer_fade_time), lambda: fade_in(t, p),
                        lambda: (jnp.ones(shape), jnp.zeros(shape)))


def fades_in(params: Params) -> bool:
    """Whether the loop must evaluate the fade-in window: `False` only where `steer_fade_time`
    is concrete and zero in every scenario (the default), so that the compiled loop leaves the
    window out (`without_fade_in`); traced values keep it (`fade_in_at_sample`)."""
    T = params.steer_fade_time
    return params.steer_input == "sine" and (isinstance(T, jax.core.Tracer) or bool(np.any(np.asarray(T) != 0)))


def without_fade_in(params: Params) -> Params:
    """`params` with `steer_fade_time` the constant 0 (s), for a loop compiled where
    `fades_in(params)` was `False`: the window is then 1 and its rate 0 exactly, as
    `fade_in` gives them for a zero fade-in time, with nothing evaluated."""
    return eqx.tree_at(lambda q: q.steer_fade_time, params, 0.0)


def sampled_controller(z, k, p: Params, integrator, traces: Traces = Traces(), unclipped: bool = False):
    """The controller at sample `k` (a float, `t_k = k Ts`) of state `z`: `(u, delta_ref,
    delta_sw, w)`, the clipped voltage it holds (V), the front-wheel reference (rad), the
    handwheel angle (rad) and the road height (m) there (`motor_voltage` of
    `jaxsbw/_model/position_controller.py`, docs/model.md); with `unclipped`, the voltage before the
    limit `v_k` (V) as a fifth entry (the anti-windup reads it)."""
    rows = engine_rows(p)
    delta_sw, rate, w = inputs_at(z, jnp.asarray(k, jnp.float64), p, integrator, traces)
    # Products by reciprocals, not divisions: XLA computes a division read by several kernels
    # once, in a kernel of its own, where it copies a product into each reader (four kernels
    # a step less in the time loop, docs/engine.md); the reciprocals are the loop's constants.
    per_ratio = 1 / p.steering_ratio
    delta_ref, rate_ref = delta_sw * per_ratio, rate * per_ratio
    v = unclipped_voltage(delta_ref, rate_ref, z[rows["delta_fw"]], z[rows["p18"]] * (1 / p.Jt),
                          z[rows["error_integral"]], p, z[rows["q16"]], z[rows["p2"]] * (1 / p.Lwa))
    out = (jnp.clip(v, -p.v_max, p.v_max), delta_ref, delta_sw, w)
    return out + (v,) if unclipped else out


def driver_sample(k, p: Params, traces: Traces, integrator: str = "exponential"):
    """The driver's prescribed input at sample `k` (an integer array): the handwheel angle
    (`driver="angle"`, rad; `"hands"`: the intended angle) or torque (`"torque"`, N m), from
    its trace or the analytic input. Read at the samples only (no oscillator rows): both
    integrators see the same straight lines between them."""
    t = k.astype(jnp.float64) * p.ctrl_period
    if p.driver == "torque":
        if traces.steering_torque is not None:
            return sample_at(traces.steering_torque, k)
        return driver_torque_input(t, p)[0]
    if traces.steering is not None:
        return sample_at(traces.steering, k)
    return handwheel_angle(t, p)[0]


def oscillator_driver_samples(z, p: Params):
    """The driver's samples `(before, now, ahead)` at `k - 1, k, k + 1` from the steering
    oscillator's rows `(A sin(w t_k), A cos(w t_k))` of `z`: `A sin(w t_k -+ w Ts)` by the
    rotation of one period. The linear analyses (`jaxsbw/_engine/blocks.py`) drive the
    handwheel side by it, so that a sine input of the driver is a state of the recursion."""
    rows = engine_rows(p)
    sine, cosine = z[rows["steer_sin"]], z[rows["steer_cos"]]
    phase = 2 * jnp.pi * p.steer_freq * p.ctrl_period
    c, s = jnp.cos(phase), jnp.sin(phase)
    return sine * c - cosine * s, sine, sine * c + cosine * s


def hold_handwheel(z, k, p: Params, traces: Traces, road_feel=None, oscillator: bool = False):
    """`z` with the handwheel side's held rows set for the period from sample `k` (a float):
    the driver's straight line to sample `k + 1` (`jaxsbw/_model/handwheel.py`), and the
    feedback motor's voltage from the ECU's current loop, tracking the road-feel torque of
    the samples at `t_k` (Eq. 48 or the network `road_feel`, a law on the loop's rows).

    With `oscillator`, the driver's samples are the steering oscillator's
    (`oscillator_driver_samples`: the sine of `steer_freq` with the amplitude the rows hold,
    an angle in rad or with `driver="torque"` a torque in N m), not `params`' input."""
    rows = engine_rows(p)
    if not rows.handwheel:
        return z
    Ts = p.ctrl_period
    i = jnp.asarray(k).astype(jnp.int32)
    if oscillator:
        before, now, ahead = oscillator_driver_samples(z, p)
    else:
        now, ahead = driver_sample(i, p, traces), driver_sample(i + 1, p, traces)
        # Before t = 0 the handwheel is at rest at its first sample.
        before = driver_sample(jnp.maximum(i - 1, 0), p, traces) if p.driver == "angle" else None
    slope = (ahead - now) / Ts
    if p.driver == "angle":
        held = dict(hw_angle=now, hw_rate=slope, driver_input=(ahead - 2 * now + before) / Ts**2,
                    driver_slope=jnp.zeros_like(now))
    else:
        held = dict(driver_input=now, driver_slope=slope)
    feedback = p.Kwm * state_feel_current(z[rows.loop], p, road_feel)  # Eq. (49)
    column_rate = z[rows["column_rate"]]
    command = current_command(feedback, p, column_rate)
    voltage, integral = current_controller(command, z[rows["fm_current"]], column_rate, z[rows["fm_integral"]], p)
    held.update(fm_voltage=voltage, fm_integral=integral)
    for name, value in held.items():
        z = z.at[rows[name]].set(jnp.broadcast_to(value, z.shape[1:]))
    return z
