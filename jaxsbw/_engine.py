"""The sampled-data engine: every simulation of the steer-by-wire loop runs here.

The loop is a continuous plant closed by a controller that samples every `ctrl_period` Ts,
computes one voltage, clips it and holds it (docs/engine.md). So the simulation is a
recursion over the samples `t_k = k Ts`:

1. read the inputs at `t_k`; compute and clip `u_k` (`_model.controller.motor_voltage`);
2. record the signals at `t_k` (every `decimation`-th sample is an output sample);
3. advance the plant over `[t_k, t_{k+1}]` with `Vw = u_k` held, and `I_{k+1} = I_k + Ts e_k`.

Only step 3 depends on the integrator (docs/engine.md):

- `"exponential"` (default). With the voltage held, the steering plant (actuator and bicycle,
  9 states) and the quarter car with its sinusoidal road are linear ODEs with constant input,
  so for the linear tire one matrix exponential per scenario gives the next sample exactly,
  saturation included (the clip acts on a number computed once per sample). For the brush and
  Magic Formula tires the same linear-tire plant is the stiff linear part of an exponential
  Runge-Kutta step (ETDRK4, Cox and Matthews 2002), and the difference between the tire's
  forces and the linear tire's is the forcing: it acts on three states (the wheel's momentum
  through tau_e, beta and r through the axle forces) and depends on two numbers (the slip
  angles), so the four stages cost a few small products.
- `"adaptive"`: diffrax's adaptive solvers integrate the same plant over each period, with the
  same held voltage: the reference the engine is tested against.

Layout, chosen by measurement (docs/engine.md): the scenarios of a batch sit on the last axis.
The state is one array of rows `(18, B)`; each transition matrix is `(rows, cols, B)` and a
matrix-vector product is a sum over columns of rows times a broadcast state entry, which XLA
fuses into one vectorised loop (a batched `einsum` of such small matrices ran 2-4x slower).
"""

import math
from typing import NamedTuple

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp

from ._autodiff import checkpointed_scan, per_scenario_jvp
from ._errors import (
    STATUS_DIVERGED,
    STATUS_MAX_STEPS,
    STATUS_NOT_DISCRETISED,
    STATUS_OK,
    STATUS_SOLVER_FAILED,
)
from ._expm import balanced_expm
from ._model.actuator import actuator_state_space
from ._model.bicycle import bicycle_state_space, slip_forces
from ._model.controller import next_error_integral, unclipped_voltage
from ._model.inputs import fade_in, handwheel_angle, road_height
from ._model.loop import N_STATES, loop_signals, plant_vector_field
from ._model.params import Params
from ._model.quarter_car import quarter_car_state_space
from ._model.tire import tire_model

INTEGRATORS = ("exponential", "adaptive")

# Rows of the engine's state: the 14 loop states, then the two oscillators that carry the
# sinusoidal road (w_amp sin, w_amp cos of w_r t) and steering (steer_amp sin, cos of w_s t)
# exactly from sample to sample.
N_ENGINE = N_STATES + 4
ROAD_OSC = slice(14, 16)
STEER_OSC = slice(16, 18)
STEER = slice(0, 9)  # actuator and bicycle: the tire's part of the plant
N_STEER = 9

# Bounds no physical run of this model reaches; a state beyond them means the loop diverged
# (for instance a destabilising controller). With the voltage clipped a destabilised loop runs
# away at a bounded speed and never overflows, so non-finiteness alone would not catch it.
DIVERGENCE_BOUNDS = dict(delta_fw=math.pi, beta=math.pi / 2, x2=1.0)  # rad, rad, m

# The exponential integrator of the nonlinear tires, by measurement (docs/engine.md,
# experiments/engine_choices.py): Cox and Matthews' fourth-order ETDRK4, one step per period.
NONLINEAR_ORDER = 4  # 4 (ETDRK4) or 2 (ETD2RK)
NONLINEAR_SUBSTEPS = 1


def within_bounds(delta_fw, beta, x2):
    """`True` where the state is inside `DIVERGENCE_BOUNDS` (`False` for nan as well)."""
    b = DIVERGENCE_BOUNDS
    return (jnp.abs(delta_fw) <= b["delta_fw"]) & (jnp.abs(beta) <= b["beta"]) & (jnp.abs(x2) <= b["x2"])


# ---------------------------------------------------------------------------------------------
# The continuous plant with the voltage held: dz/dt = M z (linear tire)
# ---------------------------------------------------------------------------------------------


def steering_matrix(p: Params):
    """`L` `(10, 10)` with `dy/dt = L y` for `y = (actuator (7), beta, r, held voltage)`:
    Eqs. (3)-(9), (13), (17)-(23) and (31) with the linear tire; the voltage row is zero."""
    A_act, B_act, _, _ = actuator_state_space(p)
    A_bic, B_bic, C_bic, D_bic = bicycle_state_space(p)
    # The aligning moment (Eq. 31) over (actuator, beta, r) is the road torque of Eq. (13).
    tau = jnp.concatenate([jnp.zeros(6), D_bic[0], C_bic[0]])
    actuator = jnp.concatenate([A_act, jnp.zeros((7, 2))], axis=1) + jnp.outer(B_act[:, 1], tau)
    bicycle = jnp.concatenate([jnp.zeros((2, 6)), B_bic, A_bic], axis=1)
    # Assembled from blocks rather than by indexed updates: a third less compile time.
    rows = jnp.concatenate([jnp.concatenate([actuator, B_act[:, :1]], axis=1),
                            jnp.concatenate([bicycle, jnp.zeros((2, 1))], axis=1)])
    return jnp.concatenate([rows, jnp.zeros((1, N_STEER + 1))])


def quarter_car_matrix(p: Params, road_trace: bool = False):
    """`(6, 6)` with `dq/dt = Q q` for `q = (x1, dx1/dt, x2, dx2/dt, w_amp sin, w_amp cos)`,
    Eqs. (32)-(43) driven by the sinusoidal road `w = w_amp sin(w_r t)` (zero rows if flat).

    With `road_trace`, the road is a sampled trace held first-order between samples: the last
    two rows are `(w, s)` with `dw/dt = s` and `ds/dt = 0`, so over one period the exponential
    integrates the quarter car exactly under the straight line from `w_k` with slope `s_k`."""
    A_qc, B_qc, _, _ = quarter_car_state_space(p)
    if road_trace:
        z = jnp.zeros_like(p.m2)
        one = jnp.ones_like(p.m2)
        car = jnp.concatenate([A_qc, B_qc], axis=1)
        road = jnp.stack([jnp.stack([z, z, z, z, z, one]), jnp.stack([z, z, z, z, z, z])])
        return jnp.concatenate([car, road])
    wr = 2 * jnp.pi * p.road_freq if p.road_input == "sine" else jnp.zeros_like(p.road_freq)
    z = jnp.zeros_like(wr)
    car = jnp.concatenate([A_qc, B_qc[:, :1], B_qc[:, 1:] * wr], axis=1)
    road = jnp.stack([jnp.stack([z, z, z, z, z, wr]), jnp.stack([z, z, z, z, -wr, z])])
    return jnp.concatenate([car, road])


def _forcing_maps(p: Params):
    """`W` `(10, 3)`: how the tire's excess `(d tau_e, d Fy_f, d Fy_r)` over the linear tire
    enters `dy/dt`; `P` `(2, 10)`: the slip angles `(alpha_f, alpha_r)` from `y`, Eqs. (17)-(18)."""
    one = jnp.ones_like(p.m)
    mV = p.m * p.V
    W = jnp.zeros((N_STEER + 1, 3))
    W = W.at[5, 0].set(-one)  # Eq. (8): the aligning moment opposes the wheel
    W = W.at[7, 1].set(1 / mV).at[7, 2].set(1 / mV)  # Eqs. (19), (21)
    W = W.at[8, 1].set(p.lf / p.Iz).at[8, 2].set(-p.lr / p.Iz)  # Eqs. (20), (23)
    P = jnp.zeros((2, N_STEER + 1))
    P = P.at[0, 6].set(one).at[0, 7].set(-one).at[0, 8].set(-p.lf / p.V)
    P = P.at[1, 7].set(-one).at[1, 8].set(p.lr / p.V)
    return W, P


def tire_excess(alpha_f, alpha_r, p: Params):
    """`(d tau_e, d Fy_f, d Fy_r)`: the tire's aligning moment (N m) and axle forces (N) minus
    the linear tire's, the nonlinear forcing of the exponential integrator."""
    Fyf, Fyr, tau = slip_forces(alpha_f, alpha_r, p)
    return jnp.stack([tau - p.Cf * (p.tp + p.tm) * alpha_f, Fyf - p.Caf * alpha_f, Fyr - p.Car * alpha_r])


# ---------------------------------------------------------------------------------------------
# Discretisation over one controller period
# ---------------------------------------------------------------------------------------------


class Discretisation(eqx.Module):
    """Everything the exponential integrator needs for one period, for a batch (last axis).

    - `steer` `(9, 10, B)`: `e^{hL}` on `(actuator, beta, r | voltage)`, `h = Ts / substeps`.
    - `quarter` `(4, 6, B)`: the exact quarter-car step from `(quarter car | road oscillator)`.
    - `road_rot`, `steer_rot` `(2, B)`: `(cos, sin)` of the oscillators' phase advance per period.
    - `valid` `(B,)`: `False` where the exponential could not be computed (`_expm.py`).
    - `etd`: the exponential integrator's constants (nonlinear tires), else `None`. ETDRK4:
      `P E^{1/2}`, `P E` `(2, 10, B)`; `P Q`, `P E^{1/2} Q` `(2, 3, B)`; `F1`, `F2`, `F3`
      `(9, 3, B)`, with `Q = (h/2) phi_1(hL/2) W` and `F_i` ETDRK4's combinations of
      `h phi_j(hL) W`. ETD2RK: `P E`, `P h phi_1 W`, `h phi_1 W`, `h phi_2 W`. Both: `P`.
    """

    steer: jax.Array
    quarter: jax.Array
    road_rot: jax.Array
    steer_rot: jax.Array
    etd: dict | None
    valid: jax.Array  # (B,): the exponential is finite


def _last(x):
    """`(B, ...)` -> `(..., B)`: scenarios to the last axis."""
    return jnp.moveaxis(x, 0, -1)


def discretise(params: Params, substeps: int = 1, order: int = NONLINEAR_ORDER,
               road_trace: bool = False) -> Discretisation:
    """The matrices of one controller period for a batch of `params` (leaves `(B,)`).

    One balanced matrix exponential per scenario, of one block-diagonal matrix holding the
    steering plant (for the nonlinear tires, augmented so that its exponential also gives
    ETDRK4's phi functions) and the quarter car with its road (docs/engine.md); `road_trace`:
    the road is a sampled trace held first-order ([`jaxsbw._engine.quarter_car_matrix`][]).
    """
    nonlinear = not tire_model(params.tire).linear
    h = params.ctrl_period / substeps
    Ls = jax.vmap(steering_matrix)(params)  # (B, 10, 10)
    Qs = jax.vmap(lambda q: quarter_car_matrix(q, road_trace))(params)  # (B, 6, 6)
    B = Ls.shape[0]
    n_s = N_STEER + 1
    if nonlinear:
        W, P = jax.vmap(_forcing_maps)(params)  # (B, 10, 3), (B, 2, 10)
        # expm([[A, hW, 0, 0], [0, 0, I, 0], [0, 0, 0, I], [0, 0, 0, 0]]) has top row
        # [e^A, phi_1(A) hW, phi_2(A) hW, phi_3(A) hW] (Sidje 1998); at half the step and
        # squared once it gives both steps ETDRK4 needs from one exponential.
        aug = n_s + 9
        X = jnp.zeros((B, aug, aug)).at[:, :n_s, :n_s].set(h * Ls).at[:, :n_s, n_s : n_s + 3].set(h * W)
        X = X.at[:, n_s : n_s + 3, n_s + 3 : n_s + 6].set(jnp.eye(3)).at[:, n_s + 3 : n_s + 6, n_s + 6 :].set(jnp.eye(3))
        steer_block = X / 2
    else:
        steer_block = h * Ls
    size_s = steer_block.shape[-1]
    M = jnp.zeros((B, size_s + 6, size_s + 6))
    M = M.at[:, :size_s, :size_s].set(steer_block).at[:, size_s:, size_s:].set(params.ctrl_period * Qs)
    E = balanced_expm(M)
    valid = jnp.all(jnp.isfinite(E), axis=(1, 2))
    quarter = _last(E[:, size_s : size_s + 4, size_s:])
    wr = 2 * jnp.pi * params.road_freq if params.road_input == "sine" else jnp.zeros_like(params.road_freq)
    ws = 2 * jnp.pi * params.steer_freq
    road_rot = jnp.stack([jnp.cos(wr * params.ctrl_period), jnp.sin(wr * params.ctrl_period)])
    steer_rot = jnp.stack([jnp.cos(ws * params.ctrl_period), jnp.sin(ws * params.ctrl_period)])
    if not nonlinear:
        return Discretisation(_last(E[:, :N_STEER, :n_s]), quarter, road_rot, steer_rot, None, valid)
    half = E[:, :size_s, :size_s]
    full = jnp.einsum("bij,bjk->bik", half, half)
    E_half, Q = half[:, :n_s, :n_s], half[:, :n_s, n_s : n_s + 3]  # Q = phi_1(hL/2) hW/2
    E_full = full[:, :n_s, :n_s]
    phi1, phi2, phi3 = (full[:, :n_s, n_s + 3 * i : n_s + 3 * i + 3] for i in range(3))  # h phi_i(hL) W
    mm = lambda a, b: jnp.einsum("bij,bjk->bik", a, b)  # noqa: E731
    if order == 2:  # ETD2RK: y+ = E y + h phi_1 g(y) + h phi_2 (g(a) - g(y)), a = E y + h phi_1 g(y)
        etd = dict(PE=_last(mm(P, E_full)), PPhi1=_last(mm(P, phi1)), Phi1=_last(phi1[:, :N_STEER]),
                   Phi2=_last(phi2[:, :N_STEER]), P=_last(P))
        return Discretisation(_last(E_full[:, :N_STEER]), quarter, road_rot, steer_rot, etd, valid)
    etd = dict(
        PEh=_last(mm(P, E_half)),
        PE=_last(mm(P, E_full)),
        PQ=_last(mm(P, Q)),
        PEhQ=_last(mm(mm(P, E_half), Q)),
        F1=_last((phi1 - 3 * phi2 + 4 * phi3)[:, :N_STEER]),
        F2=_last((2 * phi2 - 4 * phi3)[:, :N_STEER]),
        F3=_last((4 * phi3 - phi2)[:, :N_STEER]),
        P=_last(P),
    )
    return Discretisation(_last(E_full[:, :N_STEER]), quarter, road_rot, steer_rot, etd, valid)


def _matvec(A, rows):
    """`A` `(m, n, B)` times the rows `(n, B)`: one fused loop over the columns (see above)."""
    out = A[:, 0] * rows[0]
    for j in range(1, A.shape[1]):
        out = out + A[:, j] * rows[j]
    return out


def _rotate(rot, osc):
    c, s = rot
    return jnp.stack([osc[0] * c + osc[1] * s, osc[1] * c - osc[0] * s])


def _exponential_advance(d: Discretisation, p: Params, substeps: int):
    """`advance(z, u, I_next) -> z`: the engine's state `(18, B)` one period on, with the
    voltage `u` held and the error integral set to `I_next`; exact for the linear tire,
    ETDRK4 (or ETD2RK) for the others."""

    def steer_step(y):
        if d.etd is None:
            return _matvec(d.steer, y)
        e = d.etd

        def g(sigma):
            # Each stage's forcing is computed once and kept: left to itself, XLA fuses the
            # tire's arithmetic into every later stage that reads it (measured: 10x slower).
            return jax.lax.optimization_barrier(tire_excess(sigma[0], sigma[1], p))

        g_u = g(_matvec(e["P"], y))
        if "Phi2" in e:  # second order
            g_a = g(_matvec(e["PE"], y) + _matvec(e["PPhi1"], g_u))
            return _matvec(d.steer, y) + _matvec(e["Phi1"], g_u) + _matvec(e["Phi2"], g_a - g_u)
        PEh_y = _matvec(e["PEh"], y)
        g_a = g(PEh_y + _matvec(e["PQ"], g_u))
        g_b = g(PEh_y + _matvec(e["PQ"], g_a))
        g_c = g(_matvec(e["PE"], y) + _matvec(e["PEhQ"], g_u) + _matvec(e["PQ"], 2 * g_b - g_u))
        return _matvec(d.steer, y) + _matvec(e["F1"], g_u) + _matvec(e["F2"], g_a + g_b) + _matvec(e["F3"], g_c)

    def advance(z, u, error_integral_next):
        y = jnp.concatenate([z[STEER], u[None]])
        for _ in range(substeps):
            y = jnp.concatenate([steer_step(y), u[None]])
        quarter = _matvec(d.quarter, jnp.concatenate([z[9:13], z[ROAD_OSC]]))
        return jnp.concatenate(
            [y[:N_STEER], quarter, error_integral_next[None], _rotate(d.road_rot, z[ROAD_OSC]),
             _rotate(d.steer_rot, z[STEER_OSC])]
        )

    return advance


class AdaptiveOptions(eqx.Module):
    """The diffrax set-up of `integrator="adaptive"`: solver, tolerances, step limit, adjoint."""

    solver: diffrax.AbstractSolver
    rtol: float = eqx.field(static=True)
    atol: float = eqx.field(static=True)
    max_steps: int = eqx.field(static=True)
    adjoint: diffrax.AbstractAdjoint


def _adaptive_advance(p: Params, options: AdaptiveOptions):
    """`advance(z, u, I_next, t_k, segment) -> (z, code, steps)`: diffrax integrates the plant
    of every scenario over `[t_k, t_k + Ts]` with the voltage held; `code` is a status per
    scenario and `steps` the accepted steps. `segment` `(w_k, s_k)` `(2, B)` is a road trace's
    straight line over the period (`None`: the analytic road)."""

    def road(t, t0, q, segment):
        if segment is None:
            return jnp.stack(road_height(t, q))
        w0, slope = segment  # the trace's straight line over this period
        return jnp.stack([w0 + slope * (t - t0), slope])

    def one(x, u, t0, q, segment):
        sol = diffrax.diffeqsolve(
            diffrax.ODETerm(lambda t, x, args: plant_vector_field(x, args[0], road(t, t0, args[1], segment), args[1])),
            options.solver,
            t0=t0,
            t1=t0 + q.ctrl_period,
            dt0=None,
            y0=x,
            args=(u, q),
            stepsize_controller=diffrax.PIDController(rtol=options.rtol, atol=options.atol),
            max_steps=options.max_steps,
            adjoint=options.adjoint,
            throw=False,
        )
        code = jnp.where(
            sol.result == diffrax.RESULTS.successful,
            STATUS_OK,
            jnp.where(sol.result == diffrax.RESULTS.max_steps_reached, STATUS_MAX_STEPS, STATUS_SOLVER_FAILED),
        )
        return sol.ys[-1], code.astype(jnp.int32), sol.stats["num_accepted_steps"]

    def advance(z, u, error_integral_next, t0, segment=None):
        x, code, steps = jax.vmap(one, in_axes=(-1, -1, None, 0, -1), out_axes=-1)(z[:13], u, t0, p, segment)
        # The oscillator rows stay as they are: the adaptive path reads the inputs at t.
        return jnp.concatenate([x, error_integral_next[None], z[14:]]), code, steps

    return advance


# ---------------------------------------------------------------------------------------------
# The loop driver
# ---------------------------------------------------------------------------------------------


def initial_state(p: Params):
    """The engine's state at rest, `(18, B)`: zero but the oscillators' `(sin, cos)` rows."""
    z = jnp.zeros((N_ENGINE,) + jnp.shape(p.V))
    if p.road_input == "sine":
        z = z.at[15].set(p.w_amp)
    if p.steer_input == "sine":
        z = z.at[17].set(p.steer_amp)
    return z


class Traces(NamedTuple):
    """Sampled inputs on the controller's grid `t_k = k Ts`, or `None` for the analytic input
    of `Params`: `(B, K + 1)` as `run` takes them, `(K + 1, B)` (samples first, scenarios last)
    inside the time loop.

    - `steering`: handwheel angles (rad); the controller's rate is the backward difference
      `(delta_k - delta_{k-1}) / Ts`, zero at `k = 0`, as an ECU computes it.
    - `road`: road heights (m), held first-order between samples (`dw/dt` is the slope of
      each interval), integrated exactly with the quarter car.
    """

    steering: jax.Array | None = None
    road: jax.Array | None = None


def _at(trace, k):
    return jax.lax.dynamic_index_in_dim(trace, k, axis=0, keepdims=False)


def _inputs_at(z, k, p: Params, integrator: str, traces: Traces):
    """Handwheel angle, its rate (rad, rad/s) and road height (m) at sample `k` (float).

    The exponential integrator carries the sines in its oscillator rows (exact rotations);
    the adaptive one evaluates them at `t`: the two paths agree without sharing this code.
    A trace is read at its sample.
    """
    t = k * p.ctrl_period
    i = k.astype(jnp.int32)
    if traces.steering is not None:
        delta_sw = _at(traces.steering, i)
        rate = (delta_sw - _at(traces.steering, jnp.maximum(i - 1, 0))) / p.ctrl_period
    elif p.steer_input == "sine" and integrator == "exponential":
        # The oscillator carries the sine exactly; the fade-in window multiplies at the sample.
        window, window_rate = fade_in(t, p)
        delta_sw = window * z[16]
        rate = window * 2 * jnp.pi * p.steer_freq * z[17] + window_rate * z[16]
    else:
        delta_sw, rate = handwheel_angle(t, p)
    if traces.road is not None:
        w = _at(traces.road, i)
    elif p.road_input == "sine" and integrator == "exponential":
        w = z[14]
    else:
        w, _ = road_height(t, p)
    return delta_sw, rate, w


def sampled_controller(z, k, p: Params, integrator: str, traces: Traces = Traces(), unclipped: bool = False):
    """The controller at sample `k` (a float, `t_k = k Ts`) of state `z`: `(u, delta_ref,
    delta_sw, w)`, the clipped voltage it holds (V), the front-wheel reference (rad), the
    handwheel angle (rad) and the road height (m) there (`motor_voltage` of
    `jaxsbw/_model/controller.py`, docs/model.md); with `unclipped`, the voltage before the
    limit `v_k` (V) as a fifth entry (the anti-windup reads it)."""
    delta_sw, rate, w = _inputs_at(z, jnp.asarray(k, jnp.float64), p, integrator, traces)
    delta_ref, rate_ref = delta_sw / p.steering_ratio, rate / p.steering_ratio
    v = unclipped_voltage(delta_ref, rate_ref, z[6], z[5] / p.Jt, z[13], p, z[4], z[0] / p.Lwa)
    out = (jnp.clip(v, -p.v_max, p.v_max), delta_ref, delta_sw, w)
    return out + (v,) if unclipped else out


def run(
    params: Params,
    *,
    n: int,
    decimation: int,
    integrator: str,
    road_feel,
    observer,
    adaptive: AdaptiveOptions | None = None,
    substeps: int = NONLINEAR_SUBSTEPS,
    order: int = NONLINEAR_ORDER,
    progress: bool = False,
    traces: Traces = Traces(),
):
    """Simulate a batch of scenarios from rest; return what `observer` keeps and the status.

    **Arguments:**

    - `params`: a `Params` whose leaves are `(B,)` (one scenario per entry).
    - `n`: output samples `t = 0, dt, ..., (n - 1) dt` with `dt = decimation * ctrl_period`.
    - `integrator`: `"exponential"` or `"adaptive"` (then `adaptive` holds the diffrax set-up).
    - `road_feel`: `None` (Eq. 48), a callable on `(3,)`, or `PerScenario(stacked)` for one
      network per scenario (leading axis `B`).
    - `observer`: what to keep of the output samples (`_observers.py`): every signal, or
      running reductions.
    - `traces`: sampled steering and road inputs `(B, K + 1)`, `K = (n - 1) decimation`, in
      place of the analytic inputs of `params` ([`Traces`][]); differentiable.

    **Returns:** `(observed, status (B,) int32, steps (B,) int32)`; `steps` counts controller
    periods (exponential) or accepted diffrax steps (adaptive).
    """
    config = dict(n=n, decimation=decimation, integrator=integrator, observer=observer, adaptive=adaptive,
                  substeps=substeps, order=order, progress=progress)
    # The signals (and with them the road-feel law) enter the time loop only if the observer
    # reduces them there; otherwise they are evaluated after it, from the recorded samples.
    loop_params = params
    if not observer.signals_in_loop:
        # Then the factors of Eq. (48) enter only those signals, and the loop's derivative
        # rule has no Jacobian column to compute for them.
        loop_params = eqx.tree_at(lambda q: (q.a, q.b, q.c), params, replace_fn=jax.lax.stop_gradient)
    leaves, treedef = jax.tree.flatten(loop_params)
    n_params = len(leaves)
    # Samples first, scenarios last, as every other array of the loop.
    trace_leaves = [None if x is None else jnp.moveaxis(x, 0, -1) for x in traces]
    present = [x is not None for x in trace_leaves]
    network_in_loop = observer.signals_in_loop and road_feel is not None

    def rollout(*leaves):
        p = jax.tree.unflatten(treedef, leaves[:n_params])
        extra = iter(leaves[n_params:])
        tr = Traces(*(next(extra) if here else None for here in present))
        loop_signals = _signals_fn(p, road_feel) if observer.signals_in_loop else None
        partial, outs, last, code, steps = _rollout(p, loop_signals, tr, **config)
        # Floats only, for the forward-mode rule (the counts are exact in float64).
        return partial, outs, last, code.astype(jnp.float64), steps.astype(jnp.float64)

    if integrator == "exponential" and not network_in_loop:
        # Derivatives by forward-mode Jacobians of the perturbed parameters (`_autodiff.py`);
        # a network inside the loop has weights shared by every scenario, which that rule
        # does not cover, so it takes JAX's own reverse mode.
        out = per_scenario_jvp(rollout, leaves, extra=[x for x in trace_leaves if x is not None])
    else:
        out = rollout(*leaves, *[x for x in trace_leaves if x is not None])
    partial, outs, last, status, steps = out
    status, steps = status.astype(jnp.int32), steps.astype(jnp.int32)
    return observer.finish(partial, outs, last, n, _signals_fn(params, road_feel)), status, steps


def _rollout(p: Params, signals, traces: Traces, *, n, decimation, integrator, observer, adaptive, substeps, order,
             progress):
    """The time loop: `(partial, outs, out_last, status, steps)` of `run`.

    `code` is each scenario's status, carried through the loop: the first failure (a period
    the adaptive solver could not do, a sample beyond the physical bounds) stays, and every
    sample from then on is masked (`alive` is `code == STATUS_OK`)."""
    Ts = p.ctrl_period
    batch = jnp.shape(p.V)
    code0 = jnp.full(batch, STATUS_OK, jnp.int32)
    if integrator == "exponential":
        m = 1 if tire_model(p.tire).linear else substeps
        disc = discretise(p, m, order, road_trace=traces.road is not None)
        exp_advance = _exponential_advance(disc, p, m)
        code0 = jnp.where(disc.valid, code0, STATUS_NOT_DISCRETISED)
    else:
        ad_advance = _adaptive_advance(p, adaptive)

    def period(z, u, code, steps, k):
        """From sample k (state z, its held voltage u) to sample k + 1 and its voltage."""
        _, delta_ref, _, _, v = sampled_controller(z, k, p, integrator, traces, unclipped=True)
        integral = next_error_integral(z[13], delta_ref, z[6], p, v)
        segment = None
        if traces.road is not None:  # the trace's straight line over [t_k, t_k+1]: (w_k, slope)
            i = k.astype(jnp.int32)
            w0 = _at(traces.road, i)
            segment = jnp.stack([w0, (_at(traces.road, i + 1) - w0) / Ts])
            z = jnp.concatenate([z[:14], segment, z[16:]])
        if integrator == "exponential":
            z, steps = exp_advance(z, u, integral), steps + 1
        else:
            z, c, s = ad_advance(z, u, integral, k * Ts, segment)
            code, steps = jnp.where(code == STATUS_OK, c, code), steps + s
        return z, sampled_controller(z, k + 1, p, integrator, traces)[0], code, steps

    def observe(partial, code, z, u, k):
        """Record output sample k (state z, voltage u): the observer's partial results."""
        _, _, delta_sw, w = sampled_controller(z, k, p, integrator, traces)
        code = jnp.where((code == STATUS_OK) & ~within_bounds(z[6], z[7], z[11]), STATUS_DIVERGED, code)
        partial, out = observer.update(partial, Sample(z[:N_STATES], u, delta_sw, w), code == STATUS_OK, signals)
        return partial, code, out

    def interval(carry, i):
        """Output interval i: record output sample i, then `decimation` periods to i + 1.

        Every signal comes from the state and voltage the iteration starts with, so XLA
        computes each piece once. Measured alternatives (docs/engine.md): signals of the new
        state fused a copy of the state update into every reduction; recomputing the voltage
        where the update needs it copied it into every row of the steering step; one carry
        array for everything made XLA copy the carry every step."""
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

    z0 = initial_state(p)
    u0 = sampled_controller(z0, jnp.zeros(()), p, integrator, traces)[0]
    carry = (z0, u0, observer.init(batch), code0, jnp.zeros(batch, jnp.int32))
    (z, u, partial, code, steps), outs = checkpointed_scan(interval, carry, n - 1, progress=progress)
    partial, code, last = observe(partial, code, z, u, jnp.asarray((n - 1) * decimation, jnp.float64))
    return partial, outs, last, code, steps


class Sample(NamedTuple):
    """What the loop is at one output sample: the 14 states `(14, ...)`, the held voltage (V),
    the handwheel angle (rad) and the road height (m) (rows over the scenarios)."""

    state: jax.Array
    voltage: jax.Array
    delta_sw: jax.Array
    w: jax.Array


class PerScenario(eqx.Module):
    """One road-feel network per scenario: a network pytree whose leaves have a leading `B`."""

    networks: object


def _signals_fn(p: Params, road_feel):
    """`signals(sample) -> dict` of every recorded signal (`loop_signals`, `jaxsbw/_model/loop.py`)."""
    if isinstance(road_feel, PerScenario):
        stacked = road_feel.networks

        def law(x):  # (3, ..., B): network b on the entries of column b
            def one(net, xb):  # (3, ...)
                flat = xb.reshape(3, -1)
                return jax.vmap(net, in_axes=-1)(flat).reshape(xb.shape[1:])

            return jnp.moveaxis(jax.vmap(one, in_axes=(0, -1))(stacked, x), 0, -1)

        road_feel = _MappedLaw(law)
    def signals(sample):
        out = loop_signals(sample.state, sample.voltage, sample.delta_sw, sample.w, p, road_feel)
        # 1 where the held voltage sits at the limit (for the `saturated_fraction` metric).
        out["voltage_saturated"] = jnp.where(jnp.abs(sample.voltage) >= p.v_max, 1.0, 0.0)
        return out

    return signals


class _MappedLaw:
    """A road-feel law already mapped over the scenarios: `(3, B) -> (B,)`."""

    mapped = True

    def __init__(self, fn):
        self.fn = fn

    def __call__(self, x):
        return self.fn(x)
