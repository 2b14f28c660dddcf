"""Simulations of the coupled loop on a uniform grid: one scenario, or every surface at once."""

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._config import require_x64
from .._custom_types import InputTrace, Signal, StateSignal, StatusCodes
from .._engine.blocks import closed_loop_transitions
from .._engine.integrator import AbstractIntegrator, as_integrator
from .._engine.loop import run
from .._engine.observers import TrajectoryObserver
from .._engine.sampling import Traces, fades_in
from .._errors import SimulationError, Status
from .._model.loop import SIGNAL_UNITS, frictionless_loop, params_layout
from .._model.params import (
    SURFACES,
    InputMessages,
    Params,
    batch_position,
    check_params_in_graph,
    concrete_leaves_checked,
    numeric_names,
    paper_params,
    stack_params,
)
from .._model.road_feel import AbstractRoadFeel, PerScenarioRoadFeel, ScaleFactors
from .._model.tire import tire_model
from . import eager_vmap
from .validation import (
    check_driver_traces,
    check_road_feel,
    check_trace,
    is_traced,
    output_grid,
    raise_on_failure,
    refuse_tracers,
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
    - `handwheel_torque` (N m): the torque at the driver's hands: the steering robot's with
      `driver="angle"`, the driver's own with `"torque"` and `"hands"` (docs/model.md section
      13); with `handwheel="none"` the feedback torque (the hands hold it).
    - `torsion_bar_torque` (N m): what the handwheel's torque sensor reads (`handwheel="none"`:
      the feedback torque).
    - `state`: the 14 loop states (see `jaxsbw.STATE_NAMES`) at each sample, `(n, 14)`;
      with `Params.relaxation` 16 (`jaxsbw.state_names(True)`), `(n, 16)`.
    - `status` (int): 0 when the simulation succeeded; see `message`.
    - `num_steps` (int): controller periods simulated (`jaxsbw.Exponential`) or accepted
      diffrax steps (`jaxsbw.Adaptive`).
    - `limits`: the bounds [`Trajectory.warnings`][] checks against, per scenario (a
      `ModelLimits`: `v_max` (V), `lateral_limit` (m/s^2; `mu g` for the linear tire, `inf`
      for the others), `lr_over_V` (s), `feel_box` (the network's training box, `nan` if
      none), `abc` (Eq. 48's factors), `params` (the scenario's parameters), and the property
      `loop_mode` (the sampled loop's dominant mode, `jaxsbw.closed_loop_transition`,
      computed when read) and `handwheel_mode` (the handwheel side's, with
      `handwheel="actuator"`)).
    - `warnings` (property): one line for each way the run left the model, with its time.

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
    handwheel_torque: Signal
    torsion_bar_torque: Signal
    state: StateSignal
    status: StatusCodes
    num_steps: StatusCodes
    limits: "ModelLimits"

    @property
    def warnings(self) -> tuple:
        """Where the result leaves the model, as one-line strings (empty when it does not):

        - the voltage at the limit in more than `SATURATION_WARNING_FRACTION` of the samples
          (the controller cannot hold the wheel: the tracking error is the actuator's, not
          the controller's);
        - the linear tire beyond `mu g` of lateral acceleration (a real tire would slide);
        - the side slip `beta` or a slip angle beyond `SMALL_ANGLE_LIMIT` (rad), where the
          bicycle model's small-angle forms (Eqs. 17-23) stop holding;
        - a road-feel network driven outside the box of its training inputs
          ([`jaxsbw.RoadFeelMLP`][] `input_box`);
        - the sampled loop itself unstable (an eigenvalue of [`jaxsbw.closed_loop_transition`][]
          outside the unit circle) or nearly so (a mode's damping ratio below
          `LOOP_DAMPING_WARNING`), below the voltage limit; with a nonlinear tire that is the
          linear tire's loop, the small-slip linearisation, and the line says so; with
          `handwheel="actuator"` the whole loop, the handwheel side included, friction left
          out. Computed here, when the warnings are read (one eigendecomposition per
          scenario), not by `simulate`;
        - a mode of the handwheel side or of its coupling with the road wheel
          (`ModelLimits.handwheel_mode`) unstable or damped below `HANDWHEEL_DAMPING_WARNING`:
          the handwheel rings, and a road wheel at its voltage limit can drive it into a
          large swing (docs/choices.md, "The handwheel side's damping").

        Each line gives the sample time at which it starts. The status stays `ok` (the
        numbers are right for the model); a batched trajectory gives one tuple per scenario.
        Computed from the concrete arrays: not available inside `jit` (a `ValueError` there).
        """
        return trajectory_warnings(self)

    @property
    def ok(self):
        """`True` where the simulation succeeded (boolean array for a batch; a JAX array when
        the trajectory is traced, inside `jit` or `vmap`)."""
        if is_traced(self.status):
            return self.status == Status.OK
        return np.asarray(self.status) == Status.OK

    @property
    def message(self):
        """Human-readable status of each scenario (concrete trajectories only)."""
        refuse_tracers("Trajectory.message", self.status, "use Trajectory.ok or Trajectory.status inside jit/vmap")
        status = np.asarray(self.status)
        if status.ndim == 0:
            return Status(int(status)).message
        return [Status(int(s)).message for s in status.ravel()]

    def signals(self) -> dict:
        """The recorded signals (not `state`, `status`, `num_steps`) as a dict of arrays."""
        return {name: getattr(self, name) for name in SIGNAL_UNITS}


# Where a result leaves the model (docs/choices.md, "Results that say when they leave the model").
SATURATION_WARNING_FRACTION = 0.05  # of the samples at the voltage limit
SMALL_ANGLE_LIMIT = math.radians(10.0)  # rad: tan(x) differs from x by 1% there
# A mode of the sampled loop less damped than this is "nearly unstable": a step rings for
# more than 1 / (2 pi 0.02) = 8 periods of it. The paper's loop's least damped mode, the
# actuator's 510 Hz structural pair, has 0.033 (docs/choices.md).
LOOP_DAMPING_WARNING = 0.02
# A mode of the handwheel side (or of its coupling with the road wheel) less damped than this
# is felt: a handwheel released or pushed rings for more than 1 / (2 pi 0.1) = 1.6 periods of
# it, and a road wheel at its voltage limit lags the handwheel further, which can drive such a
# mode into a large swing (docs/choices.md, "The handwheel side's damping").
HANDWHEEL_DAMPING_WARNING = 0.1


class ModelLimits(eqx.Module):
    """The bounds `Trajectory.warnings` checks against, one entry per scenario: `v_max` (V),
    `lateral_limit` (m/s^2: `mu g` for the linear tire, `inf` otherwise), `lr_over_V` (s),
    `feel_box` `(2, 7)` (the road-feel network's training box over `(X2 [cm], delta_fw [rad],
    tau_e [N m], a, b, c, V [m/s])`, `nan` where there is none), `abc` `(3,)` (Eq. 48's
    factors, at the speed where they are scheduled), `speed` (m/s) and `params` (the
    scenario's [`jaxsbw.Params`][] as simulated, for the loop's modes).
    Indexing (`limits[i]`) indexes every field, as a `Trajectory`'s arrays are indexed."""

    v_max: jax.Array
    lateral_limit: jax.Array
    lr_over_V: jax.Array
    feel_box: jax.Array
    abc: jax.Array
    speed: jax.Array
    params: Params

    def __getitem__(self, index):
        return jax.tree.map(lambda x: x[index], self)

    @property
    def loop_mode(self):
        """The sampled loop's dominant mode, `(5,)` per scenario: spectral radius of
        [`jaxsbw.closed_loop_transition`][], the mode's frequency (Hz), damping ratio, growth
        per period, and 1 for the linear tire (0: the small-slip linearisation of a nonlinear
        one). Computed when read (one eigendecomposition per scenario, numpy): `simulate`
        does not pay for it. A `ValueError` when read inside `jit` or `vmap` (even with
        concrete parameters there): read it from the trajectory the jitted call returns."""
        refuse_tracers("ModelLimits.loop_mode", self, _READ_OUTSIDE)
        return loop_modes(self.params, single=jnp.shape(self.params.V) == ())

    @property
    def handwheel_mode(self):
        """The handwheel side's dominant mode, `(5,)` per scenario, as `loop_mode`: of the modes
        of [`jaxsbw.closed_loop_transition`][] that the road-wheel loop alone does not have
        (the handwheel, the column and the current loop, and their coupling with the road
        wheel), the largest beyond the unit circle, else the least damped; friction left out.
        `nan` with `handwheel="none"`; a `ValueError` inside `jit` or `vmap`, as `loop_mode`."""
        refuse_tracers("ModelLimits.handwheel_mode", self, _READ_OUTSIDE)
        return handwheel_modes(self.params, single=jnp.shape(self.params.V) == ())


# What the modes' properties say when read inside a transformation: they are NumPy
# eigendecompositions of the concrete transition.
_READ_OUTSIDE = ("the modes are an eigendecomposition in NumPy: read them from the trajectory the jitted call "
                 "returns (traj.limits.loop_mode outside jit)")


def trajectory_warnings(traj: "Trajectory"):
    """[`Trajectory.warnings`][]: a tuple of strings, or a list of them for a batch."""
    refuse_tracers("Trajectory.warnings", [traj.t, traj.motor_voltage, traj.limits],
                   "read it from the trajectory the jitted call returns")
    # Read back once (indexing device arrays scenario by scenario dispatches an op each), and
    # the loop's modes for the whole batch at once.
    params = traj.limits.params
    modes = mode_table(params)  # (B, 2, 5): the loop's and the handwheel side's
    driver = params.driver if params.handwheel != "none" else None
    traj = jax.tree.map(np.asarray, eqx.tree_at(lambda x: x.limits.params, traj, None))
    if traj.t.ndim == 2:
        return [_warnings(jax.tree.map(lambda x: x[i], traj), modes[i], driver) for i in range(traj.t.shape[0])]
    return _warnings(traj, modes[0], driver)


def _warnings(traj: "Trajectory", modes, driver=None) -> tuple:
    """The warnings of one scenario from its NumPy arrays and its modes `(2, 5)` (the loop's
    and the handwheel side's, `mode_table`); `driver` the handwheel side's, `None` without it."""
    loop_mode = modes[0]
    t = traj.t
    lim = {k: float(getattr(traj.limits, k)) for k in ("v_max", "lateral_limit", "lr_over_V")}
    out = []

    def first(mask):
        return float(t[np.argmax(mask)])

    u = traj.motor_voltage
    finite = np.isfinite(u)
    at_limit = finite & (np.abs(u) >= lim["v_max"])
    fraction = at_limit.sum() / max(int(finite.sum()), 1)
    if fraction > SATURATION_WARNING_FRACTION:
        out.append(f"t = {first(at_limit):.3f} s: motor voltage at the limit v_max = {lim['v_max']:g} V in "
                   f"{100 * fraction:.1f}% of the samples (more than {100 * SATURATION_WARNING_FRACTION:g}%): "
                   "the actuator cannot hold the wheel")
    ay = np.abs(traj.lateral_acceleration)
    over = ay > lim["lateral_limit"]
    if over.any():
        out.append(f"t = {first(over):.3f} s: lateral acceleration {np.nanmax(ay):.3g} m/s^2 beyond mu g = "
                   f"{lim['lateral_limit']:.3g} m/s^2 with the linear tire (a real tire would slide)")
    box = traj.limits.feel_box
    abc = traj.limits.abc
    inputs = (("X2", 100 * traj.x2, "cm"), ("delta_fw", traj.delta_fw, "rad"),
              ("tau_e", traj.tau_e, "N m"), ("a", np.full_like(t, abc[0]), "A/cm"),
              ("b", np.full_like(t, abc[1]), "A/rad"), ("c", np.full_like(t, abc[2]), "A/(N m)"),
              ("V", np.full_like(t, traj.limits.speed), "m/s"))
    for j, (name, x, unit) in enumerate(inputs):
        lo, hi = box[0, j], box[1, j]
        outside = (x < lo) | (x > hi)  # False where there is no box (nan)
        if outside.any():
            out.append(f"t = {first(outside):.3f} s: road-feel network input {name} = {x[np.argmax(outside)]:.4g} "
                       f"{unit} outside its training box [{lo:.4g}, {hi:.4g}] {unit} ({100 * outside.mean():.1f}% of "
                       "the samples)")
    loop_lines = _loop_warnings(loop_mode)
    out.extend(loop_lines)
    if driver is not None:
        out.extend(_handwheel_warnings(modes[1], driver, loop_mode if loop_lines else None))
    beta = traj.beta
    alpha_r = -beta + lim["lr_over_V"] * traj.yaw_rate  # Eq. (18)
    for name, x in (("side slip beta", beta), ("front slip angle alpha_f", traj.alpha_f),
                    ("rear slip angle alpha_r", alpha_r)):
        big = np.abs(x) > SMALL_ANGLE_LIMIT
        if big.any():
            out.append(f"t = {first(big):.3f} s: {name} reaches {math.degrees(np.nanmax(np.abs(x))):.1f} deg, beyond "
                       f"the small-angle model's {math.degrees(SMALL_ANGLE_LIMIT):g} deg")
    return tuple(out)


def _loop_warnings(mode) -> list:
    """The line for an unstable or nearly unstable sampled loop, from `ModelLimits.loop_mode`."""
    radius, freq, zeta, growth, linear = (float(x) for x in mode)
    if not np.isfinite(radius):
        return []
    where = "" if linear else " (the linear tire's loop: the small-slip linearisation)"
    if radius > 1.0:
        what = f"a real mode grows by {100 * (growth - 1):.3g}% per period" if freq == 0 else (
            f"mode at {freq:.1f} Hz grows (damping ratio {zeta:.3f}, {100 * (growth - 1):.3g}% per period)")
        return [f"t = 0.000 s: the closed loop is unstable{where}: {what}, spectral radius {radius:.5f} of "
                "closed_loop_transition: a small disturbance grows until the voltage limit bounds it"]
    if zeta < LOOP_DAMPING_WARNING:
        return [f"t = 0.000 s: the closed loop is nearly unstable{where}: mode at {freq:.1f} Hz with damping ratio "
                f"{zeta:.3f} (below {LOOP_DAMPING_WARNING:g}), spectral radius {radius:.5f} of closed_loop_transition"]
    return []


def _handwheel_warnings(mode, driver: str, reported=None) -> list:
    """The line for an unstable or lightly damped mode of the handwheel side
    (`ModelLimits.handwheel_mode`), unless the loop's line (`reported`, its mode) already gave it."""
    radius, freq, zeta, growth, linear = (float(x) for x in mode)
    if not np.isfinite(radius) or (reported is not None and np.allclose(mode[:3], reported[:3])):
        return []
    where = f"the handwheel side (driver={driver!r}; friction left out{'' if linear else ', the small-slip tire'})"
    at = f"{freq:.2f} Hz" if freq else "0 Hz (a real mode)"
    if radius > 1.0:
        return [f"t = 0.000 s: {where} is unstable: mode at {at} grows by {100 * (growth - 1):.3g}% per period "
                f"(damping ratio {zeta:.3f}), spectral radius {radius:.5f}: the handwheel runs away until a voltage "
                "limit bounds it"]
    if zeta < HANDWHEEL_DAMPING_WARNING:
        return [f"t = 0.000 s: {where} is lightly damped: mode at {at} with damping ratio {zeta:.3f} (below "
                f"{HANDWHEEL_DAMPING_WARNING:g}): the handwheel rings, and where the road wheel's voltage reaches "
                "its limit, the wheel's lag can drive this mode into a large swing"]
    return []


def loop_modes(params: Params, single: bool):
    """`ModelLimits.loop_mode` for concrete `params` (`(B, 5)`, or `(5,)` when `single`): one
    eigendecomposition of the sampled loop per scenario (numpy)."""
    out = mode_table(params)[:, 0]
    return out[0] if single else out


def handwheel_modes(params: Params, single: bool):
    """`ModelLimits.handwheel_mode` for concrete `params` (`(B, 5)`, or `(5,)` when `single`)."""
    out = mode_table(params)[:, 1]
    return out[0] if single else out


def _mode(z, s, zeta, mask, linear):
    """`(B, 5)`: the dominant mode among the eigenvalues `z` where `mask` (`(B, n)`): the
    largest modulus where it exceeds 1, else the least damped; `nan` where `mask` is empty."""
    anywhere = mask.any(axis=1)
    modulus = np.where(mask, np.abs(z), -np.inf)
    radius = modulus.max(axis=1)
    worst = np.where(radius > 1.0, np.argmax(modulus, axis=1), np.argmin(np.where(mask, zeta, np.inf), axis=1))
    pick = lambda x: np.take_along_axis(x, worst[:, None], axis=1)[:, 0]  # noqa: E731
    freq = np.where(np.abs(pick(z).imag) > 1e-12, np.abs(pick(s)) / (2 * np.pi), 0.0)
    out = np.stack([radius, freq, pick(zeta), np.abs(pick(z)), np.full(z.shape[0], linear)], axis=1)
    return np.where(anywhere[:, None], out, np.nan)


def mode_table(params: Params):
    """`(B, 2, 5)`: the sampled loop's dominant mode (`ModelLimits.loop_mode`) and that of the
    handwheel side (`ModelLimits.handwheel_mode`, `nan` without it), from one
    eigendecomposition per scenario of [`jaxsbw.closed_loop_transition`][] (numpy).

    A mode of the whole loop is the handwheel side's (its own, or its coupling with the road
    wheel through Eq. 48 and the reference) where the road-wheel loop alone, the transition's
    block without the handwheel side's rows, has no eigenvalue within 5% of it in `s = ln(z) /
    Ts`: in `driver="angle"` the transition is block-triangular and the split exact."""
    linear = 0.0 if tire_model(params.tire).needs_forcing else 1.0
    # The leaves on the host, `(B,)`, padded to a power of two (repeating the first scenario):
    # one compilation of the transition per loop structure serves every batch size, and the
    # padding costs no dispatch of device ops.
    leaves = {name: np.asarray(getattr(params, name), dtype=np.float64).reshape(-1) for name in numeric_names()}
    batch = leaves["V"].shape[0]
    rows = np.zeros(1 << (batch - 1).bit_length(), dtype=int)
    rows[:batch] = np.arange(batch)
    # Below the limit no anti-windup law acts, and the inputs are zero: the structure that
    # does not change the loop's block is normalised, so that it compiles once.
    padded = eqx.tree_at(lambda p: [getattr(p, name) for name in leaves], params,
                         [x[rows] for x in leaves.values()]).replace(tire="linear", steer_input="sine",
                                                                     road_input="sine", ctrl_antiwindup="clamp")
    if params.feel_schedule is not None:
        # The schedule's multipliers are leaves of one value per scenario too (a scalar for one).
        padded = padded.replace(feel_schedule=jax.tree.map(
            lambda x: np.asarray(x, dtype=np.float64).reshape(-1)[rows], params.feel_schedule))
    T = np.asarray(closed_loop_transitions(padded))[:batch]
    z, s, zeta = _eigen(T, params.ctrl_period)
    everything = np.ones(z.shape, bool)
    hand = params_layout(frictionless_loop(params)).hand
    if hand.start == hand.stop:
        return np.stack([_mode(z, s, zeta, everything, linear), np.full((batch, 5), np.nan)], axis=1)
    keep = np.r_[0 : hand.start, hand.stop : T.shape[-1]]
    _, s_road, _ = _eigen(T[:, keep][:, :, keep], params.ctrl_period)
    near = np.abs(s[:, :, None] - s_road[:, None, :]) <= 0.05 * np.maximum(np.abs(s[:, :, None]), 1e-300)
    handwheel = ~near.any(axis=2) & (np.abs(z) > 1e-12)
    return np.stack([_mode(z, s, zeta, everything, linear), _mode(z, s, zeta, handwheel, linear)], axis=1)


def _eigen(T, ctrl_period):
    """Eigenvalues `z` of the transitions `T` `(B, n, n)`, `s = ln(z) / Ts` and each one's
    damping ratio (1 for a real or deadbeat mode)."""
    z = np.linalg.eigvals(T).astype(complex)  # (B, n)
    s = np.log(np.where(z == 0, 1e-300, z)) / ctrl_period
    zeta = np.where(np.abs(s) > 0, -s.real / np.maximum(np.abs(s), 1e-300), 1.0)
    zeta = np.where(np.abs(z) > 1e-12, zeta, 1.0)  # a deadbeat mode is damped
    return z, s, zeta


# ---------------------------------------------------------------------------------------------
# The batched simulation every entry point calls
# ---------------------------------------------------------------------------------------------


def _feel_box(road_feel: AbstractRoadFeel, batch):
    """`(B, 2, 7)`: the training box of the road-feel network's inputs `(X2 [cm], delta_fw
    [rad], tau_e [N m], a, b, c, V [m/s])`, `nan` where there is none (Eq. 48, a network without a
    stored box, an input it does not take)."""
    box = road_feel.input_box(batch)
    out = jnp.full((batch, 2, 7), jnp.nan)
    if box is None:
        return out
    return out.at[:, :, : box.shape[-1]].set(jax.lax.stop_gradient(box))


def _simulate_batch_body(params: Params, road_feel: AbstractRoadFeel, traces: Traces, n: int, dt: float,
                         decimation: int, integrator: AbstractIntegrator, progress: bool, single: bool = False,
                         check: tuple[str, ...] = (), throw: bool = False, fade_in: bool = True) -> Trajectory:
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
        progress=progress,
        traces=traces,
        fade_in=fade_in,
    )
    # A NaN signal with the state in bounds (a network's NaN output, say) is a failure too.
    finite = jnp.all(jnp.stack([jnp.all(jnp.isfinite(v), axis=-1) for v in signals.values()]), axis=0)
    status = jnp.where((status == Status.OK) & ~finite, Status.NONFINITE_SIGNAL, status).astype(status.dtype)
    batch = status.shape[0]
    t = jnp.broadcast_to(jnp.arange(n, dtype=jnp.float64) * dt, (batch, n))
    # A tire that saturates slides by itself; one that does not is warned about beyond mu g.
    saturates = tire_model(params.tire).saturates
    limits = ModelLimits(v_max=params.v_max,
                         lateral_limit=jnp.full_like(params.mu, jnp.inf) if saturates else params.mu * params.g,
                         lr_over_V=params.lr / params.V,
                         feel_box=_feel_box(road_feel, batch), abc=ScaleFactors.in_effect(params).as_array(),
                         speed=params.V, params=None)  # params: the caller's, set outside (no output)
    traj = Trajectory(t=t, **signals, state=state, status=status, num_steps=steps, limits=limits)
    if throw:  # inside a user's jit or vmap: fail at run time, naming the reason and the scenario
        traj = fail_if_status(traj, status, single)
    return jax.tree.map(lambda x: x[0], traj) if single else traj


_simulate_batch_traced = eqx.filter_jit(_simulate_batch_body)


def _simulate_batch(params: Params, road_feel: AbstractRoadFeel, traces: Traces, *static) -> Trajectory:
    """`_simulate_batch_body` compiled: concrete arguments run one cached `jax.jit` program
    (`eager_vmap.concrete_call`), traced ones (inside the user's `jit` or `grad`) go through
    `eqx.filter_jit`."""
    traj = eager_vmap.concrete_call(_simulate_batch_body, (params, road_feel, traces), static)
    return _simulate_batch_traced(params, road_feel, traces, *static) if traj is None else traj


def simulate_batch(params: Params, *, t1, dt=None, steering=None, road=None, road_feel=None, integrator="exponential",
                   progress=False, single=False, throw=False, steering_torque=None) -> Trajectory:
    """[`jaxsbw.simulate`][] for `params` whose leaves are `(B,)`: a `Trajectory` with a leading
    axis `B`, without raising for failed scenarios. `road_feel` may be a
    [`jaxsbw.PerScenarioRoadFeel`][];
    `steering` (rad at the handwheel), `steering_torque` (N m) and `road` (m) one trace
    `(samples,)` or one per scenario `(B, samples)`; `t1` and `dt` in s, as for `simulate`.
    `single=True` takes one scenario's `params` (scalar leaves) and returns no batch axis."""
    require_x64()
    if not isinstance(params, Params):
        raise ValueError(f"params must be a jaxsbw.Params (from paper_params), not {type(params).__name__}")
    rows = check_batch_shape(params, single)
    road_feel = check_road_feel(road_feel)
    integrator = as_integrator(integrator)
    n, dt, decimation = output_grid(t1, dt, params.ctrl_period)
    check_driver_traces(params, steering, steering_torque)
    traces = Traces(*(None if x is None else check_trace(name, x, periods=(n - 1) * decimation,
                                                         ctrl_period=params.ctrl_period, rows=rows)
                      for name, x in (("steering", steering), ("road", road), ("steering_torque", steering_torque))))
    # Concrete values are checked here (ValueError), whatever built the Params; traced ones
    # inside the compiled function.
    traced_leaves = concrete_leaves_checked(params)
    traced_traces = tuple(name for name, x in zip(Traces._fields, traces) if is_traced(x))
    check = traced_leaves + traced_traces
    # Whether anything is traced, without flattening the 77 leaves again: the numeric leaves
    # are known from the check, the schedule's and the law's are few.
    traced = bool(check) or is_traced(params.feel_schedule) or is_traced(road_feel)
    static = (n, dt, decimation, integrator, bool(progress), single, check, bool(throw) and traced, fades_in(params))
    try:
        # Inside an eager vmap: one cached jit(vmap) program (eager_vmap.py); else the jitted one.
        traj = eager_vmap.call(_simulate_batch_body, (params, road_feel, traces), static) if traced else None
        if traj is None:
            traj = _simulate_batch(params, road_feel, traces, *static)
    except eqx.EquinoxRuntimeError as e:
        reraise_readable(e)
        raise
    # The parameters ride along for the loop's modes (computed when read): the caller's own
    # leaves, so the compiled program returns none of them (nor batches them under vmap). Set
    # on the trajectory just made, which nothing else holds (`eqx.tree_at` would rebuild it, at
    # the cost of a short simulation).
    object.__setattr__(traj.limits, "params", params)
    return traj


def check_batch_shape(params: Params, single: bool) -> int | None:
    """The number of scenarios of `params` (`None` for one scenario), or `ValueError` in the
    user's terms when its leaves do not have the shape the entry point takes."""
    fields = params.__dict__  # not 77 reads through equinox's attribute lookup
    if single and all(getattr(fields[name], "shape", None) == () for name in numeric_names()):
        return None  # the common case, without building the table below
    shapes = {name: np.shape(fields[name]) for name in numeric_names()}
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

    rows = status.shape[0]
    position = batch_position(status).astype(jnp.int64)
    flat = (jnp.broadcast_to(position, (rows,)) if single
            else jnp.where(position >= 0, position * rows, 0) + jnp.arange(rows, dtype=jnp.int64))
    failed = status != Status.OK
    code = jnp.where(failed, (2**24 - 1 - flat).astype(jnp.int64) << 8 | status.astype(jnp.int64), 0)
    return eqx.branched_error_if(traj, jnp.any(failed), jnp.max(code), _StatusMessages())


class _StatusMessages:
    def __getitem__(self, code: int) -> str:
        flat = 2**24 - 1 - (code >> 8)
        where = "" if flat < 0 else f" for batch index [{flat}]"
        status = code & 255
        return (f"jaxsbw.simulate: simulation failed{where}: {Status(status).message} (status {status}); pass "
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

    text = str(error)
    message = InputMessages.last
    if message is not None and message in text:
        raise ValueError(message) from None
    for line in text.splitlines():  # equinox's report, or the message alone (eager_vmap.py)
        head, found, reason = line.partition("jaxsbw.simulate: ")
        if found and head in ("", "equinox.EquinoxRuntimeError: "):
            raise SimulationError(reason) from None


def simulate(
    params: Params,
    *,
    t1: float,
    dt: float | None = None,
    steering: InputTrace | None = None,
    road: InputTrace | None = None,
    road_feel=None,
    integrator: AbstractIntegrator | str = "exponential",
    throw: bool = True,
    progress: bool = False,
    steering_torque: InputTrace | None = None,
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
      Differentiable with respect to the trace values. With `driver="hands"` it is the
      intended angle the arms pull toward; not with `driver="torque"`.
    - `steering_torque`: with `driver="torque"` (and `handwheel="actuator"`), `None` for the
      analytic input (the shape of `steer_input` with amplitude `steer_torque_amp`), or the
      driver's torque (N m) on the same grid, held first-order between samples.
    - `road`: `None` for the analytic road of `params.road_input`, or road heights (m) on the
      same grid, held first-order between samples (the road's rate is the slope of each
      interval) and integrated exactly with the quarter car; see [`jaxsbw.iso8608_road`][].
    - `road_feel`: the road-feel law, a [`jaxsbw.AbstractRoadFeel`][]: `None` (default) for
      Eq. (48) ([`jaxsbw.Eq48RoadFeel`][]), or a callable (such as a trained
      [`jaxsbw.RoadFeelMLP`][]) mapping the `(3,)` input `(X2 [cm], delta_fw [rad],
      tau_e [N m])` to the feedback-motor current (A), which is the shorthand for
      [`jaxsbw.NetworkRoadFeel`][].
    - `integrator`: an [`jaxsbw.AbstractIntegrator`][]: [`jaxsbw.Exponential`][] (default,
      `"exponential"`): the engine's exact step for the linear tire and an exponential
      Runge-Kutta step for the brush and Magic Formula tires (docs/engine.md); or
      [`jaxsbw.Adaptive`][] (`"adaptive"` for its defaults): diffrax integrates the same
      sampled-data loop over each controller period, the reference the engine is tested
      against, with the solver, tolerances, step limit and adjoint it holds
      (`Adaptive(solver=diffrax.Dopri8(), rtol=1e-10, atol=1e-12)`).
    - `throw`: raise [`jaxsbw.SimulationError`][] when the simulation fails; with `False`
      the failure is reported in `Trajectory.status` instead.
    - `progress`: print the progress in percent (for long runs).

    **Returns:** a [`jaxsbw.Trajectory`][] on the grid `0, dt, ..., t1`.

    **Raises:** `ValueError` for a bad argument; `SimulationError` for a failed simulation.
    """
    traj = simulate_batch(params, t1=t1, dt=dt, steering=steering, road=road, road_feel=road_feel,
                          integrator=integrator, progress=progress, single=True, throw=throw,
                          steering_torque=steering_torque)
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
    integrator: AbstractIntegrator | str = "exponential",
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
        for network in road_feel:
            if network is None or isinstance(network, AbstractRoadFeel):
                raise ValueError(f"road_feel entry {type(network).__name__} is not allowed; a sequence for road_feel holds one "
                                 "network per surface (a callable such as a RoadFeelMLP)")
            check_road_feel(network)
        try:
            road_feel = PerScenarioRoadFeel(jax.tree.map(lambda *xs: jnp.stack(xs), *road_feel))
        except ValueError as e:
            raise ValueError(f"the per-surface road_feel networks must share one architecture ({e})") from None
    params = stack_params([paper_params(s, **overrides) for s in SURFACES])
    traj = simulate_batch(params, t1=t1, dt=dt, steering=steering, road=road, road_feel=road_feel, integrator=integrator,
                          progress=progress, throw=throw)
    if throw and not is_traced(traj.status):
        raise_on_failure(traj, labels=[f"surface {s!r}" for s in SURFACES])
    return traj
