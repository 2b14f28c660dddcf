"""Frequency response of the sampled-data loop below the voltage limit.

Below `v_max` the controller's law is linear, and with the linear tire (which is also the
linearisation of the brush and Magic Formula tires about straight running: every tire has the
linear tire's slope at zero slip, docs/tires.md) the loop from one controller sample to the
next is a linear recursion. The engine carries its sine inputs as oscillator rows of its
18-row state (docs/engine.md), so one period of the loop with the clip removed,
`zeta_{k+1} = Psi zeta_k` (`_blocks.loop_matrices`, taken from the engine's own step and
signals), already holds the exact input maps of a continuous sinusoid: for the handwheel, the
controller's samples of the angle and of its exact derivative; for the road, the integral over
the period of the quarter car driven by the sine (the engine's exact quarter-car step).

Splitting the 18 rows into the 14 loop states `x` and an input's two oscillator rows `o`,

    x_{k+1} = A x_k + B_o o_k,   o_{k+1} = R o_k,   y_k = C_x x_k + C_o o_k,

where `R` rotates the oscillator by `omega Ts`. The complex input `e^{j omega t}` is the
oscillator `o_k = (1, j) e^{j omega t_k}` (its rows are the input and its derivative over
`omega`), an eigenvector of `R` with eigenvalue `z = e^{j omega Ts}`, and the steady state at
the samples is `x_k = (zI - A)^{-1} B_o (1, j) z^k`:

    G(f) = C_x (zI - A)^{-1} B_o (1, j)^T + C_o (1, j)^T,   z = exp(j 2 pi f Ts).

A real input `sin(omega t)` then gives `|G| sin(omega t_k + arg G)` at the samples once the
loop's transients have died out (docs/inputs.md).
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._config import require_x64
from .._engine.blocks import loop_matrices
from .._engine.state import ROAD_ROWS, STEER_ROWS, engine_rows
from .._model.loop import SIGNAL_UNITS, frictionless_loop
from .._model.params import Params, numeric_names
from .validation import check_traced_params, holds_bools_or_text

# The inputs a response is taken from: name -> (unit, the names of the engine's oscillator rows).
# The driver's input is the steering oscillator: the handwheel angle (the robot's, or with
# `driver="hands"` the intended one) or, with `driver="torque"`, the driver's torque.
RESPONSE_INPUTS = {"delta_sw": ("rad", STEER_ROWS), "w": ("m", ROAD_ROWS), "steering_torque": ("N m", STEER_ROWS)}
RESPONSE_OUTPUTS = ("delta_fw", "yaw_rate", "lateral_acceleration", "tau_e", "x2", "road_feel_current",
                    "feedback_torque")
# With `handwheel="actuator"` also what the driver's hands meet (docs/model.md section 13): the
# handwheel angle (the input itself with `driver="angle"`), the torque at the hands, the torsion bar's.
HANDWHEEL_OUTPUTS = ("delta_sw", "handwheel_torque", "torsion_bar_torque")


def gain_unit(output: str, input: str) -> str:
    """The unit of a gain from `input` to `output`, e.g. `"N m/rad"` for the feedback torque
    per radian of handwheel angle."""
    out, per = SIGNAL_UNITS[output], RESPONSE_INPUTS[input][0]
    return f"{out}/{per}" if "/" not in out else f"({out})/{per}"


def _check_freqs(freqs, ctrl_period: float):
    nyquist = 1.0 / (2.0 * ctrl_period)
    allowed = f"frequencies in Hz, > 0 and < the Nyquist frequency 1/(2 ctrl_period) = {nyquist:g} Hz"
    if isinstance(freqs, jax.core.Tracer):
        # A traced frequency is checked when the program runs.
        bad = ~(jnp.isfinite(freqs) & (freqs > 0) & (freqs < nyquist))
        return eqx.error_if(freqs, bad, f"freqs is not allowed; it must hold {allowed}")
    if holds_bools_or_text(freqs):  # 1.0 Hz from `True` would hide the caller's mistake
        raise ValueError(f"freqs={freqs!r} is not allowed; it must be an array of {allowed}, not booleans or text")
    try:
        values = np.asarray(freqs, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"freqs={freqs!r} is not allowed; it must be an array of {allowed}") from None
    if values.ndim > 1 or values.size == 0:
        raise ValueError(f"freqs of shape {values.shape} is not allowed; it must be a number or a non-empty 1-D "
                         f"array of {allowed}")
    bad = ~(np.isfinite(values) & (values > 0) & (values < nyquist))
    if np.any(bad):
        shown = values[bad].flat[0].item() if values.ndim else values.item()
        raise ValueError(f"freqs holds {shown!r}, which is not allowed; it must hold {allowed}")
    return jnp.asarray(values)


def _check_names(input, outputs, params: Params):
    torque = params.handwheel != "none" and params.driver == "torque"
    allowed = ("steering_torque", "w") if torque else ("delta_sw", "w")
    if input not in allowed:
        why = ("the driver's torque is the input with handwheel='actuator' and driver='torque'" if torque else
               "'steering_torque' needs handwheel='actuator' and driver='torque'")
        raise ValueError(f"input={input!r} is not allowed; choose one of {allowed} ({why})")
    names = RESPONSE_OUTPUTS + (HANDWHEEL_OUTPUTS if params.handwheel != "none" else ())
    if outputs is None:
        return names
    if isinstance(outputs, str):
        outputs = (outputs,)
    outputs = tuple(outputs)
    unknown = [name for name in outputs if name not in names]
    if unknown or not outputs:
        shown = unknown[0] if unknown else outputs
        raise ValueError(f"outputs={shown!r} is not allowed; choose names from {names}")
    return outputs


def _batch_shape(params: Params):
    shapes = {jnp.shape(getattr(params, name)) for name in numeric_names()}
    if len(shapes) != 1 or len(next(iter(shapes))) > 1:
        raise ValueError(f"params with leaves of shapes {sorted(shapes)} are not allowed; every leaf must be a "
                         "scalar, or of one shape (batch,) as from stacking Params")
    return next(iter(shapes))


@eqx.filter_jit
def _gains(params: Params, freqs, outputs):
    """`input -> (B, F, K)` complex gains of the outputs `outputs` (names), for params
    with leaves `(B,)` and frequencies `(F,)` (Hz)."""
    (B,), (F,) = jnp.shape(params.V), jnp.shape(freqs)
    # One scenario per (parameter set, frequency): the oscillators of both inputs turn at f.
    scenarios = jax.tree.map(lambda x: jnp.repeat(x, F), params)
    f = jnp.tile(freqs, B)
    scenarios = eqx.tree_at(lambda q: (q.steer_freq, q.road_freq), scenarios, (f, f))
    Psi, C = loop_matrices(scenarios, outputs)  # (B F, 18, 18), (B F, K, 18)
    phase = 2 * jnp.pi * f * params.ctrl_period  # omega Ts (rad)
    z = jax.lax.complex(jnp.cos(phase), jnp.sin(phase))
    layout = engine_rows(params)
    loop = layout.loop
    A = Psi[:, loop, loop].astype(jnp.complex128)
    shifted = z[:, None, None] * jnp.eye(A.shape[-1], dtype=jnp.complex128) - A
    phasor = jnp.array([1.0, 1.0j])  # the oscillator (sin, cos rows) of the input e^{j omega t}
    gains = {}
    for name, (_, oscillator) in ((k, RESPONSE_INPUTS[k]) for k in ("delta_sw", "w")):  # "steering_torque": as delta_sw
        rows = layout.span(*oscillator)
        b = Psi[:, loop, rows].astype(jnp.complex128) @ phasor
        d = C[:, :, rows].astype(jnp.complex128) @ phasor
        x = jnp.linalg.solve(shifted, b[:, :, None])[:, :, 0]
        g = jnp.einsum("nkj,nj->nk", C[:, :, loop].astype(jnp.complex128), x) + d
        gains[name] = g.reshape(B, F, len(outputs))
    return gains


def frequency_response(params: Params, freqs, *, input: str = "delta_sw", outputs=None) -> dict:
    """The gain of the sampled-data loop below the voltage limit at the frequencies `freqs`.

    The loop is linearised as the engine runs it without the clip: the controller samples
    every `params.ctrl_period` Ts, the linear tire (the linearisation of the brush and Magic
    Formula tires about straight running), with `params.relaxation` the tires' lag
    (docs/model.md section 9), and Eq. (48). For the input `e^{j 2 pi f t}` each
    output at the controller's samples `t_k` is, once the transients have died out,
    `G(f) e^{j 2 pi f t_k}`, with

    $$G(f) = C_x (zI - A)^{-1} B_o \\binom{1}{j} + C_o \\binom{1}{j},\\qquad z = e^{j 2\\pi f T_s},$$

    `A` the loop's transition over one period, `B_o`, `C_o` how the input's oscillator (its
    value and its derivative over `2 pi f`) enters it and the outputs (docs/inputs.md). The
    handwheel enters only through the controller's samples of the reference
    `delta_sw / steering_ratio` and of its exact rate (`j 2 pi f` times the angle); the road
    acts on the quarter car continuously between the samples. So a real input
    `sin(2 pi f t)` gives `|G| sin(2 pi f t_k + arg G)`. The response is the loop's steady
    state only where the loop is stable (`jaxsbw.closed_loop_transition`).

    With `handwheel="actuator"` the whole loop is linearised (the handwheel side and the
    ECU's current loop too, its voltage limit removed; friction left out, docs/choices.md): the
    driver's input drives the handwheel side as the engine does between its samples (the
    robot's straight lines, the driver's torque or the intended angle of the arms), and the
    outputs include the handwheel angle `delta_sw`, `handwheel_torque` and
    `torsion_bar_torque` (N m): for example the robot's torque per radian of handwheel angle,
    or the handwheel angle per N m of the driver's torque, hands off.

    **Arguments:**

    - `params`: a [`jaxsbw.Params`][]; scalar leaves, or leaves of one shape `(batch,)`
      (several `Params` stacked by [`jaxsbw.stack_params`][]).
      Its inputs (their kinds, amplitudes and frequencies), tire, `mu`, `g` and `v_max` are
      not used.
    - `freqs`: frequencies (Hz), a number or a 1-D array, each > 0 and below the Nyquist
      frequency `1 / (2 ctrl_period)`.
    - `input`: `"delta_sw"`, the handwheel angle (rad; with `driver="hands"` the intended
      angle), `"steering_torque"`, the driver's torque (N m; only with `handwheel="actuator"`
      and `driver="torque"`, where it replaces `"delta_sw"`), or `"w"`, the road height (m).
    - `outputs`: names from `delta_fw` (rad), `yaw_rate` (rad/s), `lateral_acceleration`
      (m/s^2), `tau_e` (N m), `x2` (m), `road_feel_current` (A), `feedback_torque` (N m), and
      with `handwheel="actuator"` `delta_sw` (rad), `handwheel_torque`, `torsion_bar_torque`
      (N m); default all.

    **Returns:** a dict `output -> complex128 array` of shape `freqs.shape`, or
    `(batch,) + freqs.shape` for batched `params`: each gain in the output's unit per unit
    of the input (for example N m/rad from `delta_sw` to `feedback_torque`, m/m from `w` to
    `x2`). `jax.grad` of a real function of the gains reaches every numeric parameter.

    **Raises:** `ValueError` for a bad `freqs` (the message names the value and the allowed
    range), `input` or `outputs` name, or `params` of mixed shapes.
    """
    require_x64()
    if not isinstance(params, Params):
        raise ValueError(f"params must be a jaxsbw.Params (from paper_params), not {type(params).__name__}")
    outputs = _check_names(input, outputs, params)
    batch = _batch_shape(params)
    freqs = _check_freqs(freqs, params.ctrl_period)
    shape = jnp.shape(freqs)
    # Only the linear loop's structure matters: normalising it keeps one compilation for all.
    computed = RESPONSE_OUTPUTS + (HANDWHEEL_OUTPUTS if params.handwheel != "none" else ())
    params = frictionless_loop(params).replace(tire="linear", steer_input="sine", road_input="sine")
    if not batch:
        params = jax.tree.map(lambda x: x[None], params)
    params = check_traced_params(params, single=not batch)  # traced leaves, as simulate checks them
    gains = _gains(params, jnp.atleast_1d(freqs), computed)["w" if input == "w" else "delta_sw"]
    out_shape = batch + shape
    return {name: gains[:, :, computed.index(name)].reshape(out_shape) for name in outputs}
