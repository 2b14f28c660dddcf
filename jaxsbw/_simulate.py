"""Integration of the coupled loop with diffrax, sampled on the paper's uniform 1 kHz grid."""

import math
from typing import Any

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ._config import require_x64
from ._errors import (
    STATUS_DIVERGED,
    STATUS_MAX_STEPS,
    STATUS_MESSAGES,
    STATUS_OK,
    STATUS_SOLVER_FAILED,
    SimulationError,
)
from ._inputs import steering_discontinuities
from ._loop import N_STATES, closed_loop_vector_field, loop_signals
from ._params import SURFACES, Params, check_traced_params, paper_params, stack_params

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


class Trajectory(eqx.Module):
    """Every signal of one simulation on the grid `t = 0, dt, ..., t1`.

    Fields (each `(n,)`, or `(batch, n)` from a vmapped call):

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
    - `motor_voltage` (V) and `motor_current` (A) of the front-wheel motor.
    - `road_feel_current` (A): feedback-motor current, Eq. (48) or the network.
    - `feedback_torque` (N m): `Kwm * road_feel_current`, Eq. (49).
    - `state`: the full 14-entry state (see `jaxsbw.STATE_NAMES`), `(n, 14)`.
    - `status` (int): 0 when the solve succeeded; see `message`.
    - `num_steps` (int): accepted solver steps.
    """

    t: Any
    delta_sw: Any
    delta_ref: Any
    delta_fw: Any
    beta: Any
    yaw_rate: Any
    alpha_f: Any
    lateral_acceleration: Any
    tau_e: Any
    x1: Any
    x2: Any
    w: Any
    motor_voltage: Any
    motor_current: Any
    road_feel_current: Any
    feedback_torque: Any
    state: Any
    status: Any
    num_steps: Any

    @property
    def ok(self):
        """`True` where the solve succeeded (boolean array for a batch)."""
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


def _default_solver():
    return diffrax.Tsit5()


# Bounds no physical run of this model reaches; a state beyond them means the loop diverged
# (for instance a destabilising controller), and the solve stops there instead of returning
# astronomically large but finite numbers.
DIVERGENCE_BOUNDS = dict(delta_fw=jnp.pi, beta=jnp.pi / 2, x2=1.0)  # rad, rad, m


def out_of_bounds(y):
    """`True` where a state `(..., 14)` is non-finite or beyond `DIVERGENCE_BOUNDS`."""
    return ~jnp.all(jnp.isfinite(y), axis=-1) | ~(
        (jnp.abs(y[..., 6]) <= DIVERGENCE_BOUNDS["delta_fw"])
        & (jnp.abs(y[..., 7]) <= DIVERGENCE_BOUNDS["beta"])
        & (jnp.abs(y[..., 11]) <= DIVERGENCE_BOUNDS["x2"])
    )


def _diverged(t, y, args, **kwargs):
    return out_of_bounds(y)


def _status(result, ys):
    # The solver's own verdict first: after a failed or stopped solve diffrax pads unsaved
    # times with inf, which is a symptom, not the cause.
    finite = jnp.all(jnp.isfinite(ys))
    solver_code = jnp.where(
        result == diffrax.RESULTS.max_steps_reached, STATUS_MAX_STEPS, STATUS_SOLVER_FAILED
    )
    code = jnp.where(
        result == diffrax.RESULTS.successful,
        jnp.where(finite, STATUS_OK, STATUS_DIVERGED),
        jnp.where(result == diffrax.RESULTS.event_occurred, STATUS_DIVERGED, solver_code),
    )
    return code.astype(jnp.int32)


def _solve(params: Params, road_feel, n: int, dt: float, solver, rtol, atol, max_steps, adjoint, progress):
    ts = jnp.arange(n, dtype=jnp.float64) * dt
    pid = diffrax.PIDController(rtol=rtol, atol=atol)
    jumps = steering_discontinuities(params)
    controller = pid if jumps is None else diffrax.ClipStepSizeController(pid, jump_ts=jumps)
    sol = diffrax.diffeqsolve(
        diffrax.ODETerm(lambda t, y, p: closed_loop_vector_field(t, y, p)),
        solver,
        t0=0.0,
        t1=ts[-1],
        dt0=None,
        y0=jnp.zeros(N_STATES),
        args=params,
        saveat=diffrax.SaveAt(ts=ts),
        stepsize_controller=controller,
        max_steps=max_steps,
        adjoint=adjoint,
        event=diffrax.Event(_diverged),
        progress_meter=diffrax.TextProgressMeter(minimum_increase=0.1) if progress else diffrax.NoProgressMeter(),
        throw=False,
    )
    ys = sol.ys
    signals = jax.vmap(lambda t, y: loop_signals(t, y, params, road_feel))(ts, ys)
    return Trajectory(
        t=ts,
        **{k: signals[k] for k in SIGNAL_UNITS if k != "t"},
        state=ys,
        status=_status(sol.result, ys),
        num_steps=sol.stats["num_accepted_steps"],
    )


_solve_jit = eqx.filter_jit(_solve)
_solve_vmap_jit = eqx.filter_jit(eqx.filter_vmap(_solve, in_axes=(0,) + (None,) * 9))
# One road-feel network per surface: the networks are stacked and mapped with the parameters.
_solve_vmap_each_jit = eqx.filter_jit(eqx.filter_vmap(_solve, in_axes=(0, 0) + (None,) * 8))


def _grid(t1, dt) -> tuple[int, float]:
    for name, value in (("t1", t1), ("dt", dt)):
        if isinstance(value, jax.core.Tracer):
            raise ValueError(f"{name} must be a Python number (it fixes the output grid), not a traced value")
        if not isinstance(value, (int, float, np.floating, np.integer)) or isinstance(value, bool):
            raise ValueError(f"{name}={value!r} is not allowed; it must be a positive number of seconds")
        if not math.isfinite(value) or value <= 0:
            raise ValueError(f"{name}={value!r} is not allowed; it must be finite and > 0 (s)")
    if dt > t1:
        raise ValueError(f"dt={dt!r} is not allowed; it must be <= t1={t1!r} (s)")
    # The grid is 0, dt, ..., n dt with n dt <= t1 (t1 rounded down to a multiple of dt).
    n = int(math.floor(t1 / dt * (1 + 1e-12))) + 1
    return n, float(dt)


def _options(rtol, atol, max_steps, n, dt):
    for name, value in (("rtol", rtol), ("atol", atol)):
        if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
            raise ValueError(f"{name}={value!r} is not allowed; it must be a finite number > 0")
    if max_steps is None:
        # Tsit5 needs about 1,700 steps per simulated second here (the actuator's fastest
        # mode caps explicit steps near 0.6 ms); leave a wide margin.
        max_steps = 4096 + int(10_000 * (n - 1) * dt)
    if not (isinstance(max_steps, int) and max_steps > 0):
        raise ValueError(f"max_steps={max_steps!r} is not allowed; it must be a positive integer")
    return float(rtol), float(atol), max_steps


def _raise_on_failure(traj: Trajectory, labels=None):
    status = np.atleast_1d(np.asarray(traj.status))
    bad = np.flatnonzero(status != STATUS_OK)
    if bad.size:
        i = int(bad[0])
        where = "" if labels is None else f" for {labels[i]}"
        raise SimulationError(
            f"simulation failed{where}: {STATUS_MESSAGES[int(status[i])]} "
            f"(status {int(status[i])}); pass throw=False to get the trajectory with its status"
        )


def _is_traced(tree) -> bool:
    return any(isinstance(x, jax.core.Tracer) for x in jax.tree.leaves(tree))


def _check_road_feel(road_feel):
    if road_feel is not None and not callable(road_feel):
        raise ValueError(
            f"road_feel={road_feel!r} is not allowed; it must be None (Eq. 48) or a callable "
            "mapping (X2 [cm], delta_fw [rad], tau_e [N m]) to a current [A]"
        )


def _prepare(t1, dt, rtol, atol, max_steps, solver, adjoint):
    """Validated static options shared by `simulate` and `simulate_surfaces`."""
    n, dt = _grid(t1, dt)
    rtol, atol, max_steps = _options(rtol, atol, max_steps, n, dt)
    solver = _default_solver() if solver is None else solver
    adjoint = diffrax.RecursiveCheckpointAdjoint() if adjoint is None else adjoint
    return n, dt, solver, rtol, atol, max_steps, adjoint


def simulate(
    params: Params,
    *,
    t1: float,
    dt: float = 0.001,
    road_feel=None,
    solver=None,
    rtol: float = 1e-6,
    atol: float = 1e-9,
    max_steps: int | None = None,
    adjoint=None,
    throw: bool = True,
    progress: bool = False,
) -> Trajectory:
    """Simulate the coupled steer-by-wire loop from rest.

    **Arguments:**

    - `params`: a [`jaxsbw.Params`][], for example `paper_params("dry")`.
    - `t1`: final time (s), > 0.
    - `dt`: sampling interval of the output grid (s); the paper samples at 1 kHz.
    - `road_feel`: `None` for Eq. (48), or a callable (such as a trained
      [`jaxsbw.RoadFeelMLP`][]) mapping the `(3,)` input `(X2 [cm], delta_fw [rad],
      tau_e [N m])` to the feedback-motor current (A).
    - `solver`: a diffrax solver (default `diffrax.Tsit5()`, chosen by measurement in
      `experiments/bench_simulate.py`).
    - `rtol`, `atol`: tolerances of diffrax's PID step-size controller.
    - `max_steps`: solver step limit (default: about 10,000 per simulated second).
    - `adjoint`: a diffrax adjoint for gradients (default `RecursiveCheckpointAdjoint`).
    - `throw`: raise [`jaxsbw.SimulationError`][] when the solve fails; with `False` the
      failure is reported in `Trajectory.status` instead.
    - `progress`: print the solve's progress in percent (for long runs).

    **Returns:** a [`jaxsbw.Trajectory`][] on the grid `0, dt, ..., t1`.

    **Raises:** `ValueError` for a bad argument; `SimulationError` for a failed solve.
    """
    require_x64()
    if not isinstance(params, Params):
        raise ValueError(f"params must be a jaxsbw.Params (from paper_params), not {type(params).__name__}")
    _check_road_feel(road_feel)
    n, dt, solver, rtol, atol, max_steps, adjoint = _prepare(t1, dt, rtol, atol, max_steps, solver, adjoint)
    if _is_traced(params):
        params = check_traced_params(params)
    traj = _solve_jit(params, road_feel, n, dt, solver, rtol, atol, max_steps, adjoint, progress)
    if throw:
        if _is_traced(traj.status):
            # Inside a user's jit/grad: fail at run time rather than return garbage.
            traj = eqx.error_if(
                traj, traj.status != STATUS_OK, "jaxsbw.simulate: the solve failed (see Trajectory.status)"
            )
        else:
            _raise_on_failure(traj)
    return traj


def simulate_surfaces(
    *,
    t1: float,
    dt: float = 0.001,
    road_feel=None,
    solver=None,
    rtol: float = 1e-6,
    atol: float = 1e-9,
    max_steps: int | None = None,
    adjoint=None,
    throw: bool = True,
    progress: bool = False,
    **overrides,
) -> Trajectory:
    """Simulate every surface of `SURFACES` in one jit-compiled, vmapped call.

    Takes the options of [`jaxsbw.simulate`][] and the parameter overrides of
    [`jaxsbw.paper_params`][] (applied to every surface). `road_feel` may also be a
    sequence of one network per surface (in `SURFACES` order, all of one architecture).
    Every field of the returned [`jaxsbw.Trajectory`][] gains a leading axis of length 3 in
    `SURFACES` order (dry, wet, icy), equal to three separate `simulate` calls.
    """
    require_x64()
    per_surface = isinstance(road_feel, (list, tuple))
    if per_surface:
        if len(road_feel) != len(SURFACES):
            raise ValueError(
                f"road_feel has {len(road_feel)} entries; give one per surface ({len(SURFACES)}, in SURFACES order)"
            )
        for law in road_feel:
            _check_road_feel(law)
        try:
            road_feel = jax.tree.map(lambda *xs: jnp.stack(xs), *road_feel)
        except ValueError as e:
            raise ValueError(f"the per-surface road_feel networks must share one architecture ({e})") from None
    else:
        _check_road_feel(road_feel)
    params = stack_params([paper_params(s, **overrides) for s in SURFACES])
    n, dt, solver, rtol, atol, max_steps, adjoint = _prepare(t1, dt, rtol, atol, max_steps, solver, adjoint)
    solve = _solve_vmap_each_jit if per_surface else _solve_vmap_jit
    traj = solve(params, road_feel, n, dt, solver, rtol, atol, max_steps, adjoint, progress)
    if throw:
        _raise_on_failure(traj, labels=[f"surface {s!r}" for s in SURFACES])
    return traj
