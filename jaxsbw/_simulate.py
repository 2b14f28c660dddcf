"""Simulations of the coupled loop on a uniform grid: one scenario, or every surface at once."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ._config import require_x64
from ._custom_types import InputTrace, Signal, StateSignal, Status
from ._engine import PerScenario, Traces, run
from ._errors import STATUS_MESSAGES, STATUS_OK, SimulationError
from ._model.loop import SIGNAL_UNITS
from ._model.params import (
    SURFACES,
    Params,
    check_params_in_graph,
    concrete_leaves_checked,
    numeric_names,
    paper_params,
    stack_params,
)
from ._observers import TrajectoryObserver
from ._validation import (
    adaptive_options,
    check_road_feel,
    check_trace,
    is_traced,
    output_grid,
    refuse_tracers,
    raise_on_failure,
)


class Trajectory(eqx.Module):
    """Every signal of one simulation on the grid `t = 0, dt, ..., t1`.

    Fields (each `(n,)`, or `(batch, n)` from a batched call):

    - `t` (s): sample times.
    - `delta_sw` (rad): driver's handwheel angle.
    - `delta_ref` (rad): front-wheel reference, `delta_sw / steering_ratio`.
    - `delta_fw` (rad): front-wheel angle (actuator output).
    - `beta` (rad): side-slip angle; `yaw_rate` (rad/s).
    - `alpha_f` (rad): front slip angle, Eq. (17).
    - `lateral_acceleration` (m/s^2): `V (dbeta/dt + r)`.
    - `tau_e` (N m): self-aligning moment, Eq. (31).
    - `x1`, `x2` (m): sprung and unsprung (front axle) vertical displacement.
    - `w` (m): road height.
    - `motor_voltage` (V): the voltage the controller holds from this sample to the next;
      `motor_current` (A) of the front-wheel motor.
    - `road_feel_current` (A): feedback-motor current, Eq. (48) or the network.
    - `feedback_torque` (N m): `Kwm * road_feel_current`, Eq. (49).
    - `state`: the 14 loop states (see `jaxsbw.STATE_NAMES`) at each sample, `(n, 14)`.
    - `status` (int): 0 when the simulation succeeded; see `message`.
    - `num_steps` (int): controller periods simulated (`integrator="exponential"`) or
      accepted diffrax steps (`"adaptive"`).

    After a divergence every later sample is `nan`.
    """

    t: Signal
    delta_sw: Signal
    delta_ref: Signal
    delta_fw: Signal
    beta: Signal
    yaw_rate: Signal
    alpha_f: Signal
    lateral_acceleration: Signal
    tau_e: Signal
    x1: Signal
    x2: Signal
    w: Signal
    motor_voltage: Signal
    motor_current: Signal
    road_feel_current: Signal
    feedback_torque: Signal
    state: StateSignal
    status: Status
    num_steps: Status

    @property
    def ok(self):
        """`True` where the simulation succeeded (boolean array for a batch; a JAX array when
        the trajectory is traced, inside `jit` or `vmap`)."""
        if is_traced(self.status):
            return self.status == STATUS_OK
        return np.asarray(self.status) == STATUS_OK

    @property
    def message(self):
        """Human-readable status of each scenario (concrete trajectories only)."""
        refuse_tracers("Trajectory.message", self.status, "use Trajectory.ok or Trajectory.status inside jit/vmap")
        status = np.asarray(self.status)
        if status.ndim == 0:
            return STATUS_MESSAGES[int(status)]
        return [STATUS_MESSAGES[int(s)] for s in status.ravel()]

    def signals(self) -> dict:
        """The recorded signals (not `state`, `status`, `num_steps`) as a dict of arrays."""
        return {name: getattr(self, name) for name in SIGNAL_UNITS}


# ---------------------------------------------------------------------------------------------
# The batched simulation every entry point calls
# ---------------------------------------------------------------------------------------------


@eqx.filter_jit
def _simulate_batch(params: Params, road_feel, n: int, dt: float, decimation: int, integrator: str,
                    adaptive, progress: bool, single: bool = False, traces: Traces = Traces(),
                    check: tuple[str, ...] = (), throw: bool = False) -> Trajectory:
    if single:  # one scenario: a batch of one inside the compiled function (no dispatch per leaf)
        params = jax.tree.map(lambda x: jnp.asarray(x)[None], params)
        traces = Traces(*(None if x is None else jnp.asarray(x)[None] for x in traces))
    # Traced parameters and traces are checked here, inside the compiled computation: eager,
    # jitted and vmapped calls run the same check at the cost of one fused reduction.
    checked_traces = tuple((name, x) for name, x in zip(Traces._fields, traces) if name in check)
    params, checked_traces = check_params_in_graph(params, tuple(c for c in check if c not in Traces._fields),
                                                   checked_traces, single)
    traces = traces._replace(**dict(checked_traces))
    (signals, state), status, steps = run(
        params,
        n=n,
        decimation=decimation,
        integrator=integrator,
        road_feel=road_feel,
        observer=TrajectoryObserver(),
        adaptive=adaptive,
        progress=progress,
        traces=traces,
    )
    batch = status.shape[0]
    t = jnp.broadcast_to(jnp.arange(n, dtype=jnp.float64) * dt, (batch, n))
    traj = Trajectory(t=t, **signals, state=state, status=status, num_steps=steps)
    if throw:  # inside a user's jit or vmap: fail at run time, naming the reason and the scenario
        traj = fail_if_status(traj, status, single)
    return jax.tree.map(lambda x: x[0], traj) if single else traj


def simulate_batch(params: Params, *, t1, dt=None, steering=None, road=None, road_feel=None, integrator="exponential",
                   solver=None, rtol=None, atol=None, max_steps=None, adjoint=None, progress=False,
                   single=False, throw=False) -> Trajectory:
    """[`jaxsbw.simulate`][] for `params` whose leaves are `(B,)`: a `Trajectory` with a leading
    axis `B`, without raising for failed scenarios. `road_feel` may be a `PerScenario`;
    `steering` and `road` one trace `(samples,)` or one per scenario `(B, samples)`.
    `single=True` takes one scenario's `params` (scalar leaves) and returns no batch axis."""
    require_x64()
    if not isinstance(params, Params):
        raise ValueError(f"params must be a jaxsbw.Params (from paper_params), not {type(params).__name__}")
    rows = check_batch_shape(params, single)
    if not isinstance(road_feel, PerScenario):
        check_road_feel(road_feel)
    n, dt, decimation = output_grid(t1, dt, params.ctrl_period)
    adaptive = adaptive_options(integrator, solver, rtol, atol, max_steps, adjoint)
    traces = Traces(*(None if x is None else check_trace(name, x, periods=(n - 1) * decimation,
                                                         ctrl_period=params.ctrl_period, rows=rows)
                      for name, x in (("steering", steering), ("road", road))))
    # Concrete values are checked here (ValueError), whatever built the Params; traced ones
    # inside the compiled function.
    check = concrete_leaves_checked(params) + tuple(name for name, x in zip(Traces._fields, traces) if is_traced(x))
    traced = is_traced((params, traces, road_feel))
    try:
        return _simulate_batch(params, road_feel, n, dt, decimation, integrator, adaptive, bool(progress), single,
                               traces, check, bool(throw) and traced)
    except eqx.EquinoxRuntimeError as e:
        reraise_readable(e)
        raise


def check_batch_shape(params: Params, single: bool) -> int | None:
    """The number of scenarios of `params` (`None` for one scenario), or `ValueError` in the
    user's terms when its leaves do not have the shape the entry point takes."""
    shapes = {name: jnp.shape(getattr(params, name)) for name in numeric_names()}
    if single:
        stacked = {k: v for k, v in shapes.items() if v != ()}
        if stacked:
            name, shape = next(iter(stacked.items()))
            raise ValueError(
                f"params holds several scenarios (parameter {name} has shape {shape}); jaxsbw.simulate takes "
                "one scenario: use jaxsbw.simulate_batch for a stacked Params, or jax.vmap over simulate"
            )
        return None
    bad = {k: v for k, v in shapes.items() if len(v) != 1}
    if bad or len(set(shapes.values())) != 1:
        name, shape = next(iter(bad.items())) if bad else next(iter(shapes.items()))
        raise ValueError(
            f"params must hold one value per scenario in every field, all of one length (B,) (parameter {name} has "
            f"shape {shape}); build it with jaxsbw.stack_params([...]), or pass one scenario to jaxsbw.simulate"
        )
    return int(shapes["V"][0])


def fail_if_status(traj, status, single: bool):
    """`traj`, raising at run time where a scenario's `status` is not ok: the reason and, for a
    batch (or under vmap), the first failing scenario's index."""
    from ._model.params import _batch_position

    rows = status.shape[0]
    position = _batch_position(status).astype(jnp.int64)
    flat = (jnp.broadcast_to(position, (rows,)) if single
            else jnp.where(position >= 0, position * rows, 0) + jnp.arange(rows, dtype=jnp.int64))
    failed = status != STATUS_OK
    code = jnp.where(failed, (2**24 - 1 - flat).astype(jnp.int64) << 8 | status.astype(jnp.int64), 0)
    return eqx.branched_error_if(traj, jnp.any(failed), jnp.max(code), _StatusMessages())


class _StatusMessages:
    def __getitem__(self, code: int) -> str:
        flat = 2**24 - 1 - (code >> 8)
        where = "" if flat < 0 else f" for batch index [{flat}]"
        status = code & 255
        return (f"jaxsbw.simulate: simulation failed{where}: {STATUS_MESSAGES[status]} (status {status}); pass "
                "throw=False to get the trajectory with its status")

    def __len__(self) -> int:
        return 2**63 - 1

    def __hash__(self) -> int:
        return 0

    def __eq__(self, other) -> bool:
        return isinstance(other, _StatusMessages)


def reraise_readable(error: Exception) -> None:
    """Equinox's runtime error of a call that ran now (not inside the user's jit), raised again
    as the documented error: `ValueError` for a bad input, `SimulationError` for a failure."""
    from ._model.params import _InputMessages

    text = str(error)
    message = _InputMessages.last
    if message is not None and message in text:
        raise ValueError(message) from None
    for line in text.splitlines():
        if line.startswith("equinox.EquinoxRuntimeError: jaxsbw.simulate: "):
            raise SimulationError(line.removeprefix("equinox.EquinoxRuntimeError: jaxsbw.simulate: ")) from None


def simulate(
    params: Params,
    *,
    t1: float,
    dt: float | None = None,
    steering: InputTrace | None = None,
    road: InputTrace | None = None,
    road_feel=None,
    integrator: str = "exponential",
    solver=None,
    rtol: float | None = None,
    atol: float | None = None,
    max_steps: int | None = None,
    adjoint=None,
    throw: bool = True,
    progress: bool = False,
) -> Trajectory:
    """Simulate the coupled steer-by-wire loop from rest.

    The position controller runs as an ECU runs it: every `params.ctrl_period` (s) it samples,
    computes one voltage, clips it and holds it (docs/engine.md); the plant is continuous.

    **Arguments:**

    - `params`: a [`jaxsbw.Params`][], for example `paper_params("dry")`.
    - `t1`: final time (s), > 0.
    - `dt`: interval of the output grid (s), a whole multiple of `params.ctrl_period`
      (default: the period itself, the paper's 1 ms); `dt = 10 ctrl_period` records every
      tenth sample and leaves the dynamics as they are.
    - `steering`: `None` for the analytic input of `params.steer_input`, or a measured
      handwheel trace: angles (rad) at `t_k = k ctrl_period`, `k = 0, 1, ...`, at least
      `t1 / ctrl_period + 1` of them (longer traces are cut). The controller reads the angle
      at its samples and computes the rate as an ECU does, `(delta_k - delta_{k-1}) /
      ctrl_period`, zero at `k = 0` (the analytic inputs use their exact derivative).
      Differentiable with respect to the trace values.
    - `road`: `None` for the analytic road of `params.road_input`, or road heights (m) on the
      same grid, held first-order between samples (the road's rate is the slope of each
      interval) and integrated exactly with the quarter car; see [`jaxsbw.iso8608_road`][].
    - `road_feel`: `None` for Eq. (48), or a callable (such as a trained
      [`jaxsbw.RoadFeelMLP`][]) mapping the `(3,)` input `(X2 [cm], delta_fw [rad],
      tau_e [N m])` to the feedback-motor current (A).
    - `integrator`: `"exponential"` (default): the engine's exact step for the linear tire and
      an exponential Runge-Kutta step for the brush and Magic Formula tires
      (docs/engine.md); or `"adaptive"`: diffrax integrates the same sampled-data loop over
      each controller period, the reference the engine is tested against.
    - `solver`, `rtol`, `atol`, `max_steps`, `adjoint`: only with `integrator="adaptive"`: a
      diffrax solver (default `Tsit5`), the PID step-size controller's tolerances (default
      1e-6, 1e-9), the step limit within one controller period (default 4096) and the
      adjoint (default `RecursiveCheckpointAdjoint`, for `jax.grad`; `diffrax.ForwardMode()`
      for `jax.jvp` and `jax.jacfwd`).
    - `throw`: raise [`jaxsbw.SimulationError`][] when the simulation fails; with `False`
      the failure is reported in `Trajectory.status` instead.
    - `progress`: print the progress in percent (for long runs).

    **Returns:** a [`jaxsbw.Trajectory`][] on the grid `0, dt, ..., t1`.

    **Raises:** `ValueError` for a bad argument; `SimulationError` for a failed simulation.
    """
    traj = simulate_batch(params, t1=t1, dt=dt, steering=steering, road=road, road_feel=road_feel,
                          integrator=integrator, solver=solver, rtol=rtol, atol=atol, max_steps=max_steps,
                          adjoint=adjoint, progress=progress, single=True, throw=throw)
    if throw and not is_traced(traj.status):
        raise_on_failure(traj)
    return traj


def simulate_surfaces(
    *,
    t1: float,
    dt: float | None = None,
    steering: InputTrace | None = None,
    road: InputTrace | None = None,
    road_feel=None,
    integrator: str = "exponential",
    solver=None,
    rtol: float | None = None,
    atol: float | None = None,
    max_steps: int | None = None,
    adjoint=None,
    throw: bool = True,
    progress: bool = False,
    **overrides,
) -> Trajectory:
    """Simulate every surface of `SURFACES` in one batched call.

    Takes the options of [`jaxsbw.simulate`][] and the parameter overrides of
    [`jaxsbw.paper_params`][] (applied to every surface). `road_feel` may also be a
    sequence of one network per surface (in `SURFACES` order, all of one architecture).
    Every field of the returned [`jaxsbw.Trajectory`][] gains a leading axis of length 3 in
    `SURFACES` order (dry, wet, icy), equal to three separate `simulate` calls. `steering` and
    `road` are one trace for every surface `(samples,)` or one per surface `(3, samples)`.
    """
    if isinstance(road_feel, (list, tuple)):
        if len(road_feel) != len(SURFACES):
            raise ValueError(
                f"road_feel has {len(road_feel)} entries; give one per surface ({len(SURFACES)}, in SURFACES order)"
            )
        for law in road_feel:
            check_road_feel(law)
        try:
            road_feel = PerScenario(jax.tree.map(lambda *xs: jnp.stack(xs), *road_feel))
        except ValueError as e:
            raise ValueError(f"the per-surface road_feel networks must share one architecture ({e})") from None
    params = stack_params([paper_params(s, **overrides) for s in SURFACES])
    traj = simulate_batch(params, t1=t1, dt=dt, steering=steering, road=road, road_feel=road_feel, integrator=integrator, solver=solver,
                          rtol=rtol, atol=atol, max_steps=max_steps, adjoint=adjoint, progress=progress, throw=throw)
    if throw and not is_traced(traj.status):
        raise_on_failure(traj, labels=[f"surface {s!r}" for s in SURFACES])
    return traj
