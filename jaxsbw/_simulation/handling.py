"""Steady-state handling: the figures steering engineers quote (SAE J266, ISO 4138, ISO 13674-1).

In a steady turn every derivative of the loop is zero. What that leaves (docs/handling.md):

- The controller's integral (docs/model.md section 7) drives the error to zero, so the front-wheel
  angle equals the reference, `delta_fw = delta_sw / steering_ratio`, as long as the voltage the
  actuator needs stays inside `v_max` (it is tiny: the motor holds the aligning moment through
  the gear with `Vw = Rwa Gmr Gr tau_e / Kwm`, reported as `motor_voltage`).
- The quarter car rests at `x2 = 0` on a flat road, so `a X2` drops out of Eq. (48) and the
  feedback torque of Eq. (49) is `T_fb = Kwm (b delta_fw + c tau_e)`.
- The bicycle model, Eqs. (17)-(23), in a steady turn of lateral acceleration `a_y` carries
  `Fy_f = m lr a_y / L`, `Fy_r = m lf a_y / L` (`L = lf + lr`) with yaw rate `r = a_y / V`;
  the slip angles are the tire's inverse at those forces, and
  `delta_fw = L a_y / V^2 + alpha_f - alpha_r`, `beta = lr a_y / V^2 - alpha_r`.

For the linear tire everything is in closed form; for the brush and Magic Formula tires (or any
`AbstractTire`) the slip angles come from `optimistix.Newton` on the tire's lateral force, which
converges from the linear guess (the force curves are concave up to their peak) and is
differentiated by the implicit function theorem. The curves are computed as functions of the
lateral acceleration, up to the tire's limit `mu g` (both axles saturate together, since the
static loads are shared in the ratio of the forces).
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float

from .._config import require_x64
from .._model.bicycle import axle_loads, slip_forces
from .._model.params import Params
from .._model.road_feel import eq48_current
from .._model.tire import tire_model
from .validation import holds_bools_or_text

DEFAULT_POINTS = 41
DEFAULT_LIMIT_FRACTION = 0.95

# Curves over the lateral acceleration (per speed) and their units.
CURVE_UNITS = dict(
    lateral_acceleration="m/s^2",
    handwheel_angle="rad",
    front_wheel_angle="rad",
    sideslip="rad",
    yaw_rate="rad/s",
    alpha_f="rad",
    alpha_r="rad",
    tau_e="N m",
    road_feel_current="A",
    torque="N m",
    torque_gradient="N m/(m/s^2)",
    understeer="rad/(m/s^2)",
    motor_voltage="V",
)
# Figures per speed and their units.
FIGURE_UNITS = dict(
    speed="m/s",
    understeer_gradient="rad/(m/s^2)",
    yaw_rate_gain="1/s",
    lateral_acceleration_gain="m/s^2/rad",
    sideslip_gradient="rad/(m/s^2)",
    characteristic_speed="m/s",
    critical_speed="m/s",
    torque_gradient_at_0g="N m/(m/s^2)",
    torque_at_0p1g="N m",
    torque_gradient_at_0p1g="N m/(m/s^2)",
    handwheel_angle_at_0p1g="rad",
    lateral_acceleration_at_zero_torque="m/s^2",
    lateral_acceleration_limit="m/s^2",
)


class SteadyStateHandling(eqx.Module):
    """Steady-state handling of the loop at each speed: what [`jaxsbw.steady_state_handling`][] returns.

    Every field has a trailing speed axis `S` (and, for the curves, a lateral-acceleration axis
    `N` after it); a batch of parameters adds its leading axes. Angles are in rad, as everywhere
    in jaxsbw (multiply the understeer gradient by `g 180/pi` for deg/g).

    **Figures per speed** (`(S,)`):

    - `speed`: V (m/s).
    - `understeer_gradient`: `K = d delta_fw/d a_y - L/V^2` on centre (rad of front-wheel angle
      per m/s^2), SAE J266's; `(m/L)(lr/Caf - lf/Car)` for the bicycle model. > 0 understeer.
    - `yaw_rate_gain`: `r / delta_sw` on centre (1/s per rad of handwheel),
      `V / ((L + K V^2) steering_ratio)`.
    - `lateral_acceleration_gain`: `a_y / delta_sw` on centre (m/s^2 per rad of handwheel).
    - `sideslip_gradient`: `d beta / d a_y` on centre (rad per m/s^2).
    - `characteristic_speed`: `sqrt(L / K)` (m/s) for an understeering car, where the yaw-rate
      gain per front-wheel angle peaks; `inf` otherwise. `critical_speed`: `sqrt(-L / K)` (m/s)
      for an oversteering car, where the gain becomes infinite; `inf` otherwise.
    - `torque_gradient_at_0g`: `d T_fb / d a_y` on centre (N m per m/s^2), ISO 13674-1's
      on-centre torque gradient for this model's feedback torque (Eq. 49); the torque itself is
      zero on centre, by symmetry.
    - `torque_at_0p1g`, `torque_gradient_at_0p1g`: the feedback torque (N m) and its gradient
      (N m per m/s^2) at `a_y = 0.1 g` (`0.1 params.g`, 0.981 m/s^2 by default); `handwheel_angle_at_0p1g` (rad).
      `nan` where the tire cannot reach 0.1 g (`lateral_acceleration_limit` below it).
    - `lateral_acceleration_at_zero_torque`: the smallest `a_y > 0` (m/s^2) at which the steady
      torque returns to zero, the point where the wheel goes light as the front tire's aligning
      moment falls; `inf` where the torque keeps its sign up to the end of the curves.
    - `lateral_acceleration_limit`: the largest steady lateral acceleration, `mu g` (m/s^2) for a
      tire with friction, `inf` for the linear tire.

    **Curves** (`(S, N)`) over `lateral_acceleration` (m/s^2): `handwheel_angle`,
    `front_wheel_angle`, `sideslip`, `alpha_f`, `alpha_r` (rad), `yaw_rate` (rad/s), `tau_e`
    (N m), `road_feel_current` (A), `torque` (N m), `torque_gradient` (N m per m/s^2),
    `understeer` (the local `d delta_fw/d a_y - L/V^2`, rad per m/s^2) and `motor_voltage`, the
    voltage (V) the actuator holds. `nan` beyond the limit.

    `converged` (`(S, N)` bool): the tire's inverse converged and the voltage stays inside
    `v_max` (so the integral controller holds `delta_fw` on its reference), at every point the
    tire can reach (a point beyond the limit is `nan` by definition and counts as converged).
    """

    speed: Float[Array, "*batch S"]
    understeer_gradient: Float[Array, "*batch S"]
    yaw_rate_gain: Float[Array, "*batch S"]
    lateral_acceleration_gain: Float[Array, "*batch S"]
    sideslip_gradient: Float[Array, "*batch S"]
    characteristic_speed: Float[Array, "*batch S"]
    critical_speed: Float[Array, "*batch S"]
    torque_gradient_at_0g: Float[Array, "*batch S"]
    torque_at_0p1g: Float[Array, "*batch S"]
    torque_gradient_at_0p1g: Float[Array, "*batch S"]
    handwheel_angle_at_0p1g: Float[Array, "*batch S"]
    lateral_acceleration_at_zero_torque: Float[Array, "*batch S"]
    lateral_acceleration_limit: Float[Array, "*batch S"]
    lateral_acceleration: Float[Array, "*batch S N"]
    handwheel_angle: Float[Array, "*batch S N"]
    front_wheel_angle: Float[Array, "*batch S N"]
    sideslip: Float[Array, "*batch S N"]
    yaw_rate: Float[Array, "*batch S N"]
    alpha_f: Float[Array, "*batch S N"]
    alpha_r: Float[Array, "*batch S N"]
    tau_e: Float[Array, "*batch S N"]
    road_feel_current: Float[Array, "*batch S N"]
    torque: Float[Array, "*batch S N"]
    torque_gradient: Float[Array, "*batch S N"]
    understeer: Float[Array, "*batch S N"]
    motor_voltage: Float[Array, "*batch S N"]
    converged: Bool[Array, "*batch S N"]


def lateral_acceleration_limit(params: Params):
    """The largest steady lateral acceleration (m/s^2): `mu g` for a tire with friction (both axles
    saturate at once, their loads being in the ratio of their steady forces), `inf` for the linear tire."""
    return tire_model(params.tire).lateral_limit(params.mu, params.g)


def _slip_angles(p: Params, ay):
    """Front and rear slip angles (rad) of the steady turns at the lateral accelerations `ay` `(M,)`."""
    L = p.lf + p.lr
    Fyf = p.m * p.lr * ay / L
    Fyr = p.m * p.lf * ay / L
    tire = tire_model(p.tire)
    Fzf, Fzr = axle_loads(p)
    # Beyond the limit there is no steady state; solve at zero force and mask it out later.
    reachable = ay < lateral_acceleration_limit(p)
    n = ay.shape[0]
    target = jnp.where(jnp.concatenate([reachable, reachable]), jnp.concatenate([Fyf, Fyr]), 0.0)
    Fz = jnp.concatenate([jnp.full(n, Fzf), jnp.full(n, Fzr)])
    C = jnp.concatenate([jnp.full(n, p.Caf), jnp.full(n, p.Car)])
    alpha, ok = tire.slip_angle(target, mu=p.mu, Fz=Fz, C_alpha=C)
    # Beyond the limit the figures are nan by definition (documented), not a solver failure.
    return alpha[:n], alpha[n:], jnp.broadcast_to(ok, (2 * n,))[:n] & jnp.broadcast_to(ok, (2 * n,))[n:] | ~reachable


def _turns(p: Params, ay):
    """The loop's steady turns at the lateral accelerations `ay` `(M,)` (m/s^2): a dict of `(M,)`."""
    alpha_f, alpha_r, ok = _slip_angles(p, ay)
    L = p.lf + p.lr
    r = ay / p.V
    delta_fw = L * r / p.V + alpha_f - alpha_r  # Eqs. (17)-(18) with beta eliminated
    beta = p.lr * r / p.V - alpha_r  # Eq. (18)
    _, _, tau_e = slip_forces(alpha_f, alpha_r, p)  # Eq. (31), or the tire's moment
    current = eq48_current(0.0, delta_fw, tau_e, p)  # Eq. (48) with X2 = 0 at rest on a flat road
    torque = p.Kwm * current  # Eq. (49)
    voltage = p.Rwa * p.Gmr * p.Gr * tau_e / p.Kwm  # the actuator at rest holding tau_e
    ok = ok & (jnp.abs(voltage) < p.v_max)
    return dict(
        handwheel_angle=p.steering_ratio * delta_fw,
        front_wheel_angle=delta_fw,
        sideslip=beta,
        yaw_rate=r,
        alpha_f=alpha_f,
        alpha_r=alpha_r,
        tau_e=tau_e,
        road_feel_current=current,
        torque=torque,
        motor_voltage=voltage,
        converged=ok,
    )


def _points(p: Params, ay):
    """`_turns` and the slopes in `a_y` (forward mode; the turns are independent, so one tangent
    of ones gives every point's own slope)."""
    def f(a):
        out = _turns(p, a)
        # The understeer as the slope of alpha_f - alpha_r: free of the cancellation in
        # d delta_fw/d a_y - L/V^2 for a neutral car.
        return (out["alpha_f"] - out["alpha_r"], out["torque"], out["sideslip"]), out

    _, (d_slip, d_torque, d_beta), out = jax.jvp(f, (ay,), (jnp.ones_like(ay),), has_aux=True)
    reachable = ay < lateral_acceleration_limit(p)
    result = {k: (v if k == "converged" else jnp.where(reachable, v, jnp.nan)) for k, v in out.items()}
    result["torque_gradient"] = jnp.where(reachable, d_torque, jnp.nan)
    result["understeer"] = jnp.where(reachable, d_slip, jnp.nan)
    result["sideslip_gradient"] = jnp.where(reachable, d_beta, jnp.nan)
    return result


def _zero_torque(grid, torque, slope):
    """The smallest `a_y > 0` where the torque's sign differs from its sign just off centre: the
    grid interval that brackets the change, then the root of the cubic Hermite interpolant of the
    torque and its exact slope at both ends (Newton on the cubic); `inf` if there is none."""
    sign = jnp.sign(torque[1])
    flipped = (jnp.sign(torque) != sign) & (jnp.arange(grid.shape[0]) > 1) & jnp.isfinite(torque)
    any_flip = jnp.any(flipped)
    i = jnp.maximum(jnp.argmax(flipped), 1)
    a0, a1 = grid[i - 1], grid[i]
    h = a1 - a0
    t0, t1, d0, d1 = torque[i - 1], torque[i], h * slope[i - 1], h * slope[i]

    def cubic(s):
        s2, s3 = s * s, s * s * s
        value = (2 * s3 - 3 * s2 + 1) * t0 + (s3 - 2 * s2 + s) * d0 + (-2 * s3 + 3 * s2) * t1 + (s3 - s2) * d1
        deriv = (6 * s2 - 6 * s) * t0 + (3 * s2 - 4 * s + 1) * d0 + (-6 * s2 + 6 * s) * t1 + (3 * s2 - 2 * s) * d1
        return value, deriv

    def newton(_, s):
        value, deriv = cubic(s)
        safe = jnp.where(deriv == 0, 1.0, deriv)
        return jnp.clip(s - value / safe, 0.0, 1.0)

    start = jnp.clip(t0 / jnp.where(t0 == t1, 1.0, t0 - t1), 0.0, 1.0)
    s = jax.lax.fori_loop(0, 30, newton, start)
    return jnp.where(any_flip, a0 + h * s, jnp.inf)


def _figures(p: Params, grid):
    L = p.lf + p.lr
    n = grid.shape[0]
    # The curve, on centre and at 0.1 g, in one solve.
    pts = _points(p, jnp.concatenate([grid, jnp.stack([jnp.zeros_like(p.V), 0.1 * p.g])]))
    curves = {k: v[:n] for k, v in pts.items()}
    on_centre = {k: v[n] for k, v in pts.items()}
    at_0p1g = {k: v[n + 1] for k, v in pts.items()}
    K = on_centre["understeer"]
    delta_rate = L / p.V**2 + K  # d delta_fw / d a_y on centre
    positive = K > 0
    negative = K < 0
    safe_pos = jnp.where(positive, K, 1.0)
    safe_neg = jnp.where(negative, -K, 1.0)
    if not tire_model(p.tire).saturates:  # the torque grows with the turn: it never falls back to zero
        zero_torque = jnp.full_like(p.V, jnp.inf)
    else:
        zero_torque = _zero_torque(grid, curves["torque"], curves["torque_gradient"])
    return dict(
        speed=p.V,
        understeer_gradient=K,
        yaw_rate_gain=1.0 / (p.V * delta_rate * p.steering_ratio),
        lateral_acceleration_gain=1.0 / (delta_rate * p.steering_ratio),
        sideslip_gradient=on_centre["sideslip_gradient"],
        characteristic_speed=jnp.where(positive, jnp.sqrt(L / safe_pos), jnp.inf),
        critical_speed=jnp.where(negative, jnp.sqrt(L / safe_neg), jnp.inf),
        torque_gradient_at_0g=on_centre["torque_gradient"],
        torque_at_0p1g=at_0p1g["torque"],
        torque_gradient_at_0p1g=at_0p1g["torque_gradient"],
        handwheel_angle_at_0p1g=at_0p1g["handwheel_angle"],
        lateral_acceleration_at_zero_torque=zero_torque,
        lateral_acceleration_limit=lateral_acceleration_limit(p),
        lateral_acceleration=grid,
        **{k: curves[k] for k in CURVE_UNITS if k != "lateral_acceleration"},
        converged=curves["converged"] & on_centre["converged"] & at_0p1g["converged"],
    )


def _check_speeds(speeds):
    if isinstance(speeds, jax.core.Tracer):
        return jnp.atleast_1d(speeds)
    if holds_bools_or_text(speeds):
        raise ValueError(f"speeds={speeds!r} is not allowed; give one or more finite speeds > 0 (m/s), not booleans "
                         "or text")
    arr = np.atleast_1d(np.asarray(speeds, dtype=np.float64))
    if arr.ndim != 1 or arr.size == 0 or not np.all(np.isfinite(arr)) or not np.all(arr > 0):
        raise ValueError(f"speeds={speeds!r} is not allowed; give one or more finite speeds > 0 (m/s)")
    return jnp.asarray(arr)


def _check_grid(lateral_accelerations):
    if lateral_accelerations is None or isinstance(lateral_accelerations, jax.core.Tracer):
        return lateral_accelerations
    arr = None if holds_bools_or_text(lateral_accelerations) else np.asarray(lateral_accelerations, np.float64)
    if (arr is None or arr.ndim != 1 or arr.size < 2 or not np.all(np.isfinite(arr)) or arr[0] != 0.0
            or not np.all(np.diff(arr) > 0)):
        raise ValueError(
            f"lateral_accelerations={lateral_accelerations!r} is not allowed; give an increasing 1-D array of "
            "at least 2 lateral accelerations (m/s^2) starting at 0"
        )
    return jnp.asarray(arr)


def steady_state_handling(params: Params, speeds=None, *, lateral_accelerations=None,
                          points: int = DEFAULT_POINTS) -> SteadyStateHandling:
    """Steady-state handling and steering feel of the loop at each speed (SAE J266, ISO 4138,
    ISO 13674-1), from the loop's equilibrium (docs/handling.md).

    In a steady turn the controller's integral holds the front-wheel angle on its reference and
    the quarter car rests (`X2 = 0` on the flat road), so the feedback torque of Eq. (49) is
    `Kwm (b delta_fw + c tau_e)`; the bicycle model gives `delta_fw`, `beta` and `tau_e` at each
    lateral acceleration, in closed form for the linear tire and through `optimistix.Newton` on
    the tire's force for the brush and Magic Formula tires. Differentiable in every numeric
    parameter (and in `speeds`); `jax.vmap`-able.

    **Arguments:**

    - `params`: a [`jaxsbw.Params`][] (its `V` is replaced by each speed; its inputs are not
      used), or a batch of them (leaves `(B,)`, e.g. from [`jaxsbw.stack_params`][]).
    - `speeds`: vehicle speeds (m/s), > 0, shape `(S,)`; default `params.V`.
    - `lateral_accelerations`: the grid of the curves (m/s^2), increasing from 0, `(N,)`;
      default `points` values from 0 to 0.95 of the tire's limit `mu g` (0.95 g for the linear
      tire, which has no limit).
    - `points`: the default grid's size, >= 2.

    **Returns:** a [`jaxsbw.SteadyStateHandling`][]: figures `(S,)` and curves `(S, N)` (with the
    batch's axes in front).

    **Raises:** `ValueError` for a speed that is not finite and positive, or a grid that is not
    increasing from 0.
    """
    require_x64()
    if not isinstance(params, Params):
        raise ValueError(f"params={type(params).__name__} is not allowed; pass a jaxsbw.Params")
    if points < 2:
        raise ValueError(f"points={points!r} is not allowed; it must be an integer >= 2")
    grid = _check_grid(lateral_accelerations)
    batch_shape = jnp.shape(params.V)
    if speeds is None:
        if batch_shape:
            speeds = params.V[(0,) * len(batch_shape)][None]
        else:
            speeds = params.V
    speeds = _check_speeds(speeds)

    return SteadyStateHandling(**_compute(params, speeds, grid, points, len(batch_shape)))


@eqx.filter_jit
def _compute(params, speeds, grid, points, batch_dims):
    # Module level, so that a second call with the same shapes reuses the compiled code.
    def one(p, v):
        p = eqx.tree_at(lambda q: q.V, p, v)
        if grid is None:
            top = p.mu * p.g if tire_model(p.tire).saturates else p.g
            g = DEFAULT_LIMIT_FRACTION * top * jnp.linspace(0.0, 1.0, points)
        else:
            g = grid
        return _figures(p, g)

    fn = jax.vmap(one, in_axes=(None, 0))
    for _ in range(batch_dims):
        fn = jax.vmap(fn, in_axes=(0, None))
    return fn(params, speeds)


def handling_columns(result: SteadyStateHandling, index=()) -> tuple[dict, dict]:
    """The figures per speed of one parameter set as CSV columns and units."""
    cols = {k: np.asarray(getattr(result, k))[index] for k in FIGURE_UNITS}
    return cols, dict(FIGURE_UNITS)
