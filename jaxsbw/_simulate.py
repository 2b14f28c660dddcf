"""Simulations of the coupled loop on a uniform grid: one scenario, or every surface at once."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ._config import require_x64
from ._custom_types import InputTrace, Signal, StateSignal, Status
from ._engine import PerScenario, Traces, run
from ._errors import STATUS_MESSAGES, STATUS_NONFINITE_SIGNAL, STATUS_OK
from ._model.loop import SIGNAL_UNITS
from ._model.params import SURFACES, Params, check_traced_params, paper_params, stack_params
from ._observers import TrajectoryObserver
from ._validation import (
    adaptive_options,
    check_road_feel,
    check_trace,
    is_traced,
    output_grid,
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
        """`True` where the simulation succeeded (boolean array for a batch)."""
        return np.asarray(self.status) == STATUS_OK

    @property
    def message(self):
        """Human-readable status of each scenario."""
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
                    adaptive, progress: bool, single: bool = False, traces: Traces = Traces()) -> Trajectory:
    if single:  # one scenario: a batch of one inside the compiled function (no dispatch per leaf)
        params = jax.tree.map(lambda x: jnp.asarray(x)[None], params)
        traces = Traces(*(None if x is None else jnp.asarray(x)[None] for x in traces))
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
    # A NaN signal with the state in bounds (a network's NaN output, say) is a failure too.
    finite = jnp.all(jnp.stack([jnp.all(jnp.isfinite(v), axis=-1) for v in signals.values()]), axis=0)
    status = jnp.where((status == STATUS_OK) & ~finite, STATUS_NONFINITE_SIGNAL, status).astype(status.dtype)
    batch = status.shape[0]
    t = jnp.broadcast_to(jnp.arange(n, dtype=jnp.float64) * dt, (batch, n))
    traj = Trajectory(t=t, **signals, state=state, status=status, num_steps=steps)
    return jax.tree.map(lambda x: x[0], traj) if single else traj


def simulate_batch(params: Params, *, t1, dt=None, steering=None, road=None, road_feel=None, integrator="exponential",
                   solver=None, rtol=None, atol=None, max_steps=None, adjoint=None, progress=False,
                   single=False) -> Trajectory:
    """[`jaxsbw.simulate`][] for `params` whose leaves are `(B,)`: a `Trajectory` with a leading
    axis `B`, without raising for failed scenarios. `road_feel` may be a `PerScenario`;
    `steering` and `road` one trace `(samples,)` or one per scenario `(B, samples)`.
    `single=True` takes one scenario's `params` (scalar leaves) and returns no batch axis."""
    require_x64()
    if not isinstance(road_feel, PerScenario):
        check_road_feel(road_feel)
    n, dt, decimation = output_grid(t1, dt, params.ctrl_period)
    adaptive = adaptive_options(integrator, solver, rtol, atol, max_steps, adjoint)
    rows = None if single else int(np.shape(params.V)[0])
    traces = Traces(*(None if x is None else check_trace(name, x, periods=(n - 1) * decimation,
                                                         ctrl_period=params.ctrl_period, rows=rows)
                      for name, x in (("steering", steering), ("road", road))))
    if is_traced(params):
        params = check_traced_params(params)
    return _simulate_batch(params, road_feel, n, dt, decimation, integrator, adaptive, bool(progress), single,
                           traces)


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
    if not isinstance(params, Params):
        raise ValueError(f"params must be a jaxsbw.Params (from paper_params), not {type(params).__name__}")
    traj = simulate_batch(params, t1=t1, dt=dt, steering=steering, road=road, road_feel=road_feel,
                          integrator=integrator, solver=solver, rtol=rtol, atol=atol, max_steps=max_steps,
                          adjoint=adjoint, progress=progress, single=True)
    if throw:
        if is_traced(traj.status):
            # Inside a user's jit/grad: fail at run time rather than return garbage.
            traj = eqx.error_if(
                traj, traj.status != STATUS_OK, "jaxsbw.simulate: the simulation failed (see Trajectory.status)"
            )
        else:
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
                          rtol=rtol, atol=atol, max_steps=max_steps, adjoint=adjoint, progress=progress)
    if throw:
        raise_on_failure(traj, labels=[f"surface {s!r}" for s in SURFACES])
    return traj
