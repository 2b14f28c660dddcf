"""Exogenous inputs: the driver's handwheel angle and the road height, as functions of time.

The paper drives its models with a sinusoidal handwheel angle and a sinusoidal road but gives
neither frequency nor the steering amplitude; docs/choices.md records the values chosen.
"""

import equinox as eqx
import jax.numpy as jnp

from .params import Params

# A breakpoint of the step or ramp within this much of a sample time counts as at the sample:
# the controller reads the input at t_k = k Ts, and whether k Ts >= t0 must not depend on how
# the product was rounded (XLA may fuse it into a multiply-add).
_EDGE = 1e-12  # s


def fade_in(t, params: Params):
    """The sine input's fade-in window `h(t)` (-) and its rate (1/s): a raised cosine
    `h = (1 - cos(pi t / T)) / 2` for `0 <= t < T` and 1 after, `T` = `steer_fade_time` (s);
    `T = 0` gives `h = 1`, the sine from its full rate at t = 0. `h` and its derivative are
    continuous (zero slope at both ends), so the faded sine starts from rest and the
    feed-forward rate `d(h sin)/dt` has no step (docs/choices.md)."""
    T = params.steer_fade_time
    on = T > 0
    T_safe = jnp.where(on, T, 1.0)
    inside = on & (t < T)
    phase = jnp.pi * jnp.clip(t / T_safe, 0.0, 1.0)
    window = jnp.where(inside, 0.5 * (1 - jnp.cos(phase)), 1.0)
    rate = jnp.where(inside, 0.5 * jnp.pi / T_safe * jnp.sin(phase), 0.0)
    return window, rate


def handwheel_angle(t, params: Params):
    """Driver's handwheel angle `delta_sw(t)` (rad) and its rate (rad/s).

    - `"sine"`: `h(t) steer_amp sin(2 pi steer_freq t)`, `h` the fade-in window of `fade_in`
      (1 with `steer_fade_time` = 0);
    - `"step"`: `steer_amp` from `t = steer_t0` on;
    - `"ramp_hold"`: a linear ramp from 0 at `steer_t0` to `steer_amp` over
      `steer_ramp_time`, held afterwards.

    The rate is the input's exact derivative (zero at the ramp's corners): the controller
    reads both at its samples.
    """
    p = params
    if p.steer_input == "sine":
        omega = 2 * jnp.pi * p.steer_freq
        window, window_rate = fade_in(t, p)
        angle = p.steer_amp * jnp.sin(omega * t)
        return window * angle, window * p.steer_amp * omega * jnp.cos(omega * t) + window_rate * angle
    if p.steer_input == "step":
        on = t >= p.steer_t0 - _EDGE
        return jnp.where(on, p.steer_amp, 0.0), jnp.zeros_like(t * p.steer_amp)
    if p.steer_input == "ramp_hold":
        s = (t - p.steer_t0) / p.steer_ramp_time
        ramping = (t > p.steer_t0 + _EDGE) & (t < p.steer_t0 + p.steer_ramp_time - _EDGE)
        angle = p.steer_amp * jnp.clip(s, 0.0, 1.0)
        return angle, jnp.where(ramping, p.steer_amp / p.steer_ramp_time, 0.0)
    raise ValueError(f"steer_input={p.steer_input!r} is not allowed")


def driver_torque_input(t, params: Params):
    """The driver's torque on the handwheel (N m) and its rate (N m/s) with `driver="torque"`:
    the shape of `handwheel_angle` (`steer_input`, its times and fade-in) with amplitude or
    final value `steer_torque_amp` (N m) in place of `steer_amp`."""
    return handwheel_angle(t, eqx.tree_at(lambda q: q.steer_amp, params, params.steer_torque_amp))


def road_height(t, params: Params):
    """Road height `w(t)` (m) under the front wheel and its rate `dw/dt` (m/s).

    `"sine"`: `w_amp sin(2 pi road_freq t)` (Table 5 amplitudes); `"flat"`: zero.
    """
    p = params
    if p.road_input == "sine":
        omega = 2 * jnp.pi * p.road_freq
        return p.w_amp * jnp.sin(omega * t), p.w_amp * omega * jnp.cos(omega * t)
    if p.road_input == "flat":
        zero = jnp.zeros_like(t * p.w_amp)
        return zero, zero
    raise ValueError(f"road_input={p.road_input!r} is not allowed")
