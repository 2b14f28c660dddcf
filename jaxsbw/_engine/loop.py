"""The sampled-data engine: every simulation of the steer-by-wire loop runs here.

The loop is a continuous plant closed by a controller that samples every `ctrl_period` Ts,
computes one voltage, clips it and holds it (docs/engine.md). So the simulation is a
recursion over the samples `t_k = k Ts`:

1. read the inputs at `t_k`; compute and clip `u_k` (`_model.controller.motor_voltage`);
2. record the signals at `t_k` (every `decimation`-th sample is an output sample);
3. advance the plant over `[t_k, t_{k+1}]` with `Vw = u_k` held, and `I_{k+1} = I_k + Ts e_k`.

Only step 3 depends on the integrator, an `AbstractIntegrator` (`_engine/integrator.py`,
docs/engine.md):

- `Exponential()` (default). With the voltage held, the steering plant (actuator and bicycle,
  9 states; 11 with the tires' relaxation) and the quarter car with its sinusoidal road are linear ODEs with constant input,
  so for the linear tire one matrix exponential per scenario gives the next sample exactly,
  saturation included (the clip acts on a number computed once per sample). For the brush and
  Magic Formula tires the same linear-tire plant is the stiff linear part of an exponential
  Runge-Kutta step (ETDRK4, Cox and Matthews 2002), and the difference between the tire's
  forces and the linear tire's is the forcing: it acts on three states (the wheel's momentum
  through tau_e, beta and r through the axle forces) and depends on two numbers (the slip
  angles the tires act on: the kinematic ones, or with relaxation the lag states), so the
  four stages cost a few small products.
- `Adaptive(...)`: diffrax's adaptive solvers integrate the same plant over each period, with the
  same held voltage: the reference the engine is tested against.

Layout, chosen by measurement (docs/engine.md): the scenarios of a batch sit on the last axis.
The state is one array of rows `(18, B)` (`(20, B)` with relaxation), addressed by name
through `engine_rows` (`StateLayout`, `jaxsbw/_model/loop.py`); each transition matrix is `(rows, cols, B)` and a
matrix-vector product is a sum over columns of rows times a broadcast state entry, which XLA
fuses into one vectorised loop (a batched `einsum` of such small matrices ran 2-4x slower).
"""

from typing import NamedTuple

import jax
import jax.numpy as jnp

from .._errors import Status
from .._model.actuator import ACTUATOR_STATES
from .._model.params import Params
from .._model.position_controller import next_error_integral
from .._model.road_feel import ScaleFactors
from .autodiff import ScanProgram, per_scenario_jvp
from .discretisation import has_forcing
from .integrator import AbstractIntegrator
from .sampling import Traces, hold_handwheel, sample_at, sampled_controller, without_fade_in
from .signals import signals_function
from .state import ROAD_ROWS, engine_rows, initial_state, within_bounds

# The steering matrix puts the bicycle's input column at the actuator's last state.
assert ACTUATOR_STATES[-1] == "delta_fw"


def run(
    params: Params,
    *,
    n: int,
    decimation: int,
    integrator: AbstractIntegrator,
    road_feel,
    observer,
    progress: bool = False,
    traces: Traces = Traces(),
    fade_in: bool = True,
):
    """Simulate a batch of scenarios from rest; return what `observer` keeps and the status.

    **Arguments:**

    - `params`: a `Params` whose leaves are `(B,)` (one scenario per entry).
    - `n`: output samples `t = 0, dt, ..., (n - 1) dt` with `dt = decimation * ctrl_period`.
    - `integrator`: an `AbstractIntegrator` (`Exponential(...)` or `Adaptive(...)`).
    - `road_feel`: the law, an `AbstractRoadFeel` (`_model/road_feel.py`): Eq. (48), one
      network for every scenario, or one per scenario.
    - `observer`: what to keep of the output samples (`_engine/observers.py`): every signal, or
      running reductions.
    - `traces`: sampled steering and road inputs `(B, K + 1)`, `K = (n - 1) decimation`, in
      place of the analytic inputs of `params` ([`Traces`][]); differentiable.
    - `fade_in`: `False` where the sine has no fade-in in any scenario (`fades_in`,
      `_engine/sampling.py`, decided on the caller's concrete values): the loop is then compiled
      without the window.

    **Returns:** `(observed, status (B,) int32, steps (B,) int32)`; `steps` counts controller
    periods (exponential) or accepted diffrax steps (adaptive).
    """
    # A driver's trace (the handwheel angle or torque) may ask the integrator for finer steps.
    integrator = integrator.for_traces(params, traces.steering is not None or traces.steering_torque is not None)
    if hasattr(observer, "for_loop"):  # the reductions' layout by the step (`MetricsObserver`)
        observer = observer.for_loop(has_forcing(params))
    config = dict(n=n, decimation=decimation, integrator=integrator, observer=observer, progress=progress,
                  fade_in=fade_in)
    # The signals (and with them the road-feel law) enter the time loop only if the observer
    # reduces them there; otherwise they are evaluated after it, from the recorded samples.
    loop_params = params
    # With the handwheel side the road-feel law drives the feedback motor: it is in the loop.
    feel_in_loop = params.handwheel != "none"
    if not observer.signals_in_loop and not feel_in_loop:
        # Then the factors of Eq. (48) enter only those signals, and the loop's derivative
        # rule has no Jacobian column to compute for them.
        loop_params = jax.tree.map(jax.lax.stop_gradient, ScaleFactors.of(params)).apply(params)
    leaves, treedef = jax.tree.flatten(loop_params)
    n_params = len(leaves)
    # Samples first, scenarios last, as every other array of the loop.
    trace_leaves = [None if x is None else jnp.moveaxis(x, 0, -1) for x in traces]
    present = [x is not None for x in trace_leaves]
    weights_in_loop = (observer.signals_in_loop or feel_in_loop) and road_feel.weights_outside_params

    program = loop_program(treedef, n_params, present, signals_in_loop=observer.signals_in_loop,
                           road_feel=road_feel,
                           feel_law=road_feel if feel_in_loop else None, **config)

    if integrator.per_scenario_derivatives and not weights_in_loop:
        # Derivatives by forward-mode Jacobians of the perturbed parameters, or for many of them
        # by the discrete adjoint of the loop (`_engine/autodiff.py`); a network inside the loop
        # has weights shared by every scenario, which that rule does not cover, so it takes
        # JAX's own reverse mode.
        out = per_scenario_jvp(program.run, leaves, extra=[x for x in trace_leaves if x is not None],
                               program=program)
    else:
        out = program.run(*leaves, *[x for x in trace_leaves if x is not None])
    partial, outs, last, status, steps = out
    status, steps = status.astype(jnp.int32), steps.astype(jnp.int32)
    return observer.finish(partial, outs, last, n, signals_function(params, road_feel)), status, steps


def loop_program(treedef, n_params: int, present, *, signals_in_loop: bool, road_feel, feel_law=None,
                 n, decimation,
                 integrator: AbstractIntegrator, observer, progress, fade_in: bool = True) -> ScanProgram:
    """The time loop as a `ScanProgram` (`_engine/autodiff.py`): its constants from the leaves
    (the parameters, the traces present and the integrator's constants, such as the
    discretisation), the carry at rest, one output interval as the scan's body, and
    `(partial, outs, out_last, status, steps)` of `run` (floats only, for the derivative rules)
    at the end.

    `code` in the carry is each scenario's status: the first failure (a period the adaptive
    solver could not do, a sample beyond the physical bounds) stays, and every sample from
    then on is masked (`alive` is `code == Status.OK`)."""

    def setup(*leaves):
        p = jax.tree.unflatten(treedef, leaves[:n_params])
        extra = iter(leaves[n_params:])
        traces = Traces(*(next(extra) if here else None for here in present))
        return dict(p=p, traces=traces, integrator=integrator.constants(p, road_trace=traces.road is not None))

    def params_of(consts):
        # Without a fade-in the loop reads the constant 0: the window is 1, nothing computed.
        return consts["p"] if fade_in else without_fade_in(consts["p"])

    def advancer(consts):
        p, traces = consts["p"], consts["traces"]
        return integrator.advancer(p, road_trace=traces.road is not None, constants=consts["integrator"])

    def steps_of(consts):
        """`(period, observe)` of the loop with these constants (closures built at trace time)."""
        p, traces = params_of(consts), consts["traces"]
        Ts = p.ctrl_period
        rows = engine_rows(p)
        road_rows = rows.span(*ROAD_ROWS)
        signals = signals_function(p, road_feel) if signals_in_loop else None
        advance, _ = advancer(consts)
        # The bounds' peaks among the observer's reductions: the check at the end tells the same
        # (`_final_bounds`), where no failure of the integrator could come first.
        bounds_at_end = _bounds_at_end(observer, integrator)

        def period(z, u, code, steps, k):
            """From sample k (state z, its held voltage u) to sample k + 1 and its voltage."""
            _, delta_ref, _, _, v = sampled_controller(z, k, p, integrator, traces, unclipped=True)
            integral = next_error_integral(z[rows["error_integral"]], delta_ref, z[rows["delta_fw"]], p, v)
            segment = None
            if traces.road is not None:  # the trace's straight line over [t_k, t_k+1]: (w_k, slope)
                i = k.astype(jnp.int32)
                w0 = sample_at(traces.road, i)
                segment = jnp.stack([w0, (sample_at(traces.road, i + 1) - w0) / Ts])
                z = jnp.concatenate([z[: road_rows.start], segment, z[road_rows.stop :]])
            z, c, s = advance(z, u, integral, k * Ts, segment)
            # An integrator that cannot fail, with a fixed count of steps, adds no work a step
            # (two kernels a step otherwise, docs/engine.md).
            if c is not None:
                code = jnp.where(code == Status.OK, c, code)
            if steps is not None:
                steps = steps + s
            z = hold_handwheel(z, k + 1, p, traces, feel_law)
            # The next voltage reads the new state as computed, not a copy of the rows it needs
            # of the step fused into its own kernel (the step is the loop's largest kernel;
            # measured: 17% less CPU time a step, docs/engine.md).
            z = _fence(z)
            return z, sampled_controller(z, k + 1, p, integrator, traces)[0], code, steps

        def observe(partial, code, z, u, k):
            """Record output sample k (state z, voltage u): the observer's partial results."""
            _, _, delta_sw, w = sampled_controller(z, k, p, integrator, traces)
            if not bounds_at_end:
                inside = within_bounds(z[rows["delta_fw"]], z[rows["beta"]], z[rows["x2"]])
                code = jnp.where((code == Status.OK) & ~inside, Status.DIVERGED, code)
            sample = Sample(z[rows.loop], u, delta_sw, w, k * Ts)
            partial, out = observer.update(partial, sample, code == Status.OK, signals)
            return partial, code, out

        return period, observe

    def init(consts):
        p, traces = params_of(consts), consts["traces"]
        batch = jnp.shape(p.V)
        _, valid = advancer(consts)
        code0 = jnp.where(valid, jnp.full(batch, Status.OK, jnp.int32), Status.NOT_DISCRETISED)
        z0 = hold_handwheel(initial_state(p), jnp.zeros(()), p, traces, feel_law)
        u0 = sampled_controller(z0, jnp.zeros(()), p, integrator, traces)[0]
        steps0 = jnp.zeros(batch, jnp.int32) if integrator.steps_per_period is None else None
        return (z0, u0, observer.init(batch), code0, steps0)

    def interval(carry, i, consts):
        """Output interval i: record output sample i, then `decimation` periods to i + 1.

        Every signal comes from the state and voltage the iteration starts with, so XLA
        computes each piece once. Measured alternatives (docs/engine.md): signals of the new
        state fused a copy of the state update into every reduction; recomputing the voltage
        where the update needs it copied it into every row of the steering step; one carry
        array for everything made XLA copy the carry every step."""
        period, observe = steps_of(consts)
        z, u, partial, code, steps = carry
        k0 = (i * decimation).astype(jnp.float64)
        partial, code, out = observe(partial, code, z, u, k0)
        if decimation == 1:
            z, u, code, steps = period(z, u, code, steps, k0)
        else:
            # A loop, not an unrolled body: compile time would grow with the decimation.
            (z, u, code, steps), _ = jax.lax.scan(lambda c, k: (period(*c, k), None), (z, u, code, steps),
                                                  k0 + jnp.arange(decimation, dtype=jnp.float64))
        return (z, u, partial, code, steps), out

    def finish(carry, outs, consts):
        _, observe = steps_of(consts)
        z, u, partial, code, steps = carry
        partial, code, last = observe(partial, code, z, u, jnp.asarray((n - 1) * decimation, jnp.float64))
        if _bounds_at_end(observer, integrator):
            code = jnp.where((code == Status.OK) & ~within_bounds(*observer.bounds(partial)), Status.DIVERGED, code)
        if steps is None:  # a fixed count a period, every period taken
            steps = jnp.full(code.shape, (n - 1) * decimation * integrator.steps_per_period)
        # Floats only, for the forward-mode rule (the counts are exact in float64).
        return partial, outs, last, code.astype(jnp.float64), steps.astype(jnp.float64)

    return ScanProgram(setup, init, interval, finish, n - 1, progress)


def _bounds_at_end(observer, integrator: AbstractIntegrator) -> bool:
    """Whether the loop checks the divergence bounds once, from the observer's peaks of them,
    rather than at every sample: where the observer keeps those peaks and the integrator
    cannot fail within a period (then the bounds are the only failure after the start, and a
    sample outside them anywhere gives the same status as the first one). A kernel a step less
    (docs/engine.md)."""
    return getattr(observer, "reduces_bounds", False) and not integrator.can_fail


@jax.custom_jvp
def _fence(x):
    """`x`, computed before anything that reads it (`lax.optimization_barrier`); its tangent
    passes unfenced, so that the derivative rules' loops fuse as they did without it (a fenced
    tangent made the gradient of a 10-s `simulate` 5-10% slower, docs/engine.md)."""
    return jax.lax.optimization_barrier(x)


@_fence.defjvp
def _fence_jvp(primals, tangents):
    return _fence(primals[0]), tangents[0]


class Sample(NamedTuple):
    """What the loop is at one output sample: the loop's states `(14, ...)` (16 with
    relaxation), the held voltage (V),
    the handwheel angle (rad) and the road height (m) (rows over the scenarios), and the
    sample's time (s; `None` where no reduction needs it)."""

    state: jax.Array
    voltage: jax.Array
    delta_sw: jax.Array
    w: jax.Array
    t: jax.Array | None = None
