"""A discrete-time road-feel controller for a 1 kHz real-time loop (docs/tires.md).

In the simulation the road-feel law (Eq. 48, or the network) is evaluated on the states at
each sample, unfiltered. On a car it runs on a controller that samples its three measurements
every millisecond (the paper's sampling time), and a sampled measurement is filtered before use:

$$z_k = z_{k-1} + \\lambda (u_k - z_{k-1}), \\quad \\lambda = 1 - e^{-2\\pi f_c\\, \\Delta t},
\\qquad I_k = \\mathrm{law}(z_k),$$

a first-order low-pass of cut-off `f_c` (exact for an input held over the sample) on
`u = (X2 [cm], delta_fw [rad], tau_e [N m])`. The filter state `z` `(3,)` is the controller's
state. The default cut-off, 100 Hz, is far above the road-feel content (the weave's 0.2 Hz,
the 1 Hz road, wheel hop at 2-3 Hz) and far below the 500 Hz Nyquist frequency: it costs a
1.6 ms lag. `cutoff_hz=None` passes the samples through, and the controller then equals the
simulation's law on the sampled signals.
"""

import math
from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from .._custom_types import ParamValue
from .._model.params import Params
from .._model.road_feel import ScaleFactors, eq48_current
from .._simulation.validation import refuse_tracers


class RoadFeelController(eqx.Module):
    """Discrete-time road-feel controller: `step(state, measurements) -> (state, current)`.

    **Arguments:**

    - `law`: a trained [`jaxsbw.RoadFeelMLP`][] (or any callable on the `(3,)` input, such as
      [`jaxsbw.SurfaceRoadFeel`][]), or `None` for Eq. (48) with `params`' scale factors.
    - `params`: a [`jaxsbw.Params`][] whose `(a, b, c)` Eq. (48) uses (needed when `law` is
      `None`, ignored otherwise).
    - `dt`: sampling interval (s), default the paper's 1 ms.
    - `cutoff_hz`: cut-off of the input low-pass filter (Hz), default 100; `None` for none.

    Fields: `law`, `factors` `(3,)` (A/cm, A/rad, A/(N m)), `gain` (the filter's `lambda`, -),
    `dt` and `cutoff_hz` (static).
    """

    law: Callable | None
    factors: Float[Array, " 3"]
    gain: Float[Array, ""]
    dt: float = eqx.field(static=True)
    cutoff_hz: float | None = eqx.field(static=True)

    def __init__(self, law=None, params: Params | None = None, *, dt: float = 1e-3, cutoff_hz: float | None = 100.0):
        if law is None and not isinstance(params, Params):
            raise ValueError("RoadFeelController needs a trained law or, for Eq. (48), params (a jaxsbw.Params)")
        refuse_tracers("RoadFeelController's dt and cutoff_hz", (dt, cutoff_hz),
                       "they fix the filter's gain and the compiled step: give Python numbers")
        if law is not None and not callable(law):
            raise ValueError(f"law={law!r} is not allowed; give a RoadFeelMLP (or a callable) or None")
        if not (isinstance(dt, (int, float)) and math.isfinite(dt) and dt > 0):
            raise ValueError(f"dt={dt!r} is not allowed; it must be a finite number > 0 (s)")
        if cutoff_hz is not None and not (isinstance(cutoff_hz, (int, float)) and math.isfinite(cutoff_hz)
                                          and cutoff_hz > 0):
            raise ValueError(f"cutoff_hz={cutoff_hz!r} is not allowed; it must be None or a finite number > 0 (Hz)")
        self.law = law
        if law is None:
            # The factors in effect at the parameters' speed (scheduled where params hold a schedule).
            self.factors = jnp.asarray(ScaleFactors.in_effect(params).as_array(), dtype=jnp.float64)
        else:
            self.factors = jnp.zeros(3)
        self.dt = float(dt)
        self.cutoff_hz = None if cutoff_hz is None else float(cutoff_hz)
        gain = 1.0 if cutoff_hz is None else -math.expm1(-2 * math.pi * float(cutoff_hz) * float(dt))
        self.gain = jnp.asarray(gain, dtype=jnp.float64)

    def init(self, measurements=None):
        """Initial filter state `(3,)`: the first measurements (no start-up transient), or zeros."""
        if measurements is None:
            return jnp.zeros(3)
        return jnp.asarray(measurements, dtype=jnp.float64).reshape(3)

    def current(self, filtered):
        """The law on filtered inputs `(X2 [cm], delta_fw [rad], tau_e [N m])`: current (A)."""
        if self.law is None:
            x2_cm, delta_fw, tau_e = filtered
            p = _Factors(*self.factors)
            return eq48_current(x2_cm, delta_fw, tau_e, p)
        return self.law(filtered)

    def _step(self, state, measurements):
        u = jnp.asarray(measurements, dtype=jnp.float64)
        state = state + self.gain * (u - state)
        return state, self.current(state)

    @eqx.filter_jit
    def step(self, state, measurements):
        """One sample: `(state, measurements) -> (state, current)`, jit-compiled.

        **Arguments:**

        - `state`: the filter state `(3,)` from [`RoadFeelController.init`][] or the last step.
        - `measurements`: `(X2 [cm], delta_fw [rad], tau_e [N m])` `(3,)`, sampled now.

        **Returns:** the new state `(3,)` and the feedback-motor current (A), Eq. (48) or the
        network; the handwheel torque is `Kwm` times it (Eq. 49).
        """
        return self._step(state, measurements)

    def compiled_step(self, state=None, measurements=None):
        """`step` compiled ahead of time (`jax.jit(...).lower(...).compile()`), for the
        lowest dispatch latency in a real-time loop; a function `(state, measurements) ->
        (state, current)` with this controller's weights baked into its arguments. Not inside
        `jit` (a `ValueError` there): it compiles a program of its own."""
        refuse_tracers("RoadFeelController.compiled_step", (self, state, measurements),
                       "it compiles a program of its own; call RoadFeelController.step (or run) inside jit")
        state = self.init() if state is None else state
        measurements = jnp.zeros(3) if measurements is None else jnp.asarray(measurements, dtype=jnp.float64)
        fn = jax.jit(RoadFeelController._step).lower(self, state, measurements).compile()
        return lambda s, m: fn(self, s, m)

    @eqx.filter_jit
    def run(self, measurements, state=None):
        """Run over a sampled record `(n, 3)` with `jax.lax.scan`: the currents `(n,)` (A) and
        the final state. `state` defaults to `init(measurements[0])`."""
        measurements = jnp.asarray(measurements, dtype=jnp.float64)
        state = measurements[0] if state is None else state
        state, currents = jax.lax.scan(lambda s, m: self._step(s, m), state, measurements)
        return currents, state


class _Factors(eqx.Module):
    # The three fields of Params that Eq. (48) reads.
    a: ParamValue
    b: ParamValue
    c: ParamValue
