"""Lateral tire models with road friction: the brush model and Pacejka's Magic Formula.

The paper's tire is linear (Eqs. 19-23, 31): the lateral force `C_alpha alpha` and the aligning
moment `Cf (tp + tm) alpha` grow without bound and know nothing of the road's friction. The
models here saturate at `mu Fz`, and their aligning moment falls *before* the grip runs out,
which is the cue a driver feels on ice (docs/tires.md).

Every function takes one slip angle `alpha` (rad) and is differentiable everywhere, including
`alpha = 0` and the brush model's sliding limit (the branches are joined with the double-`where`
pattern, so the unused branch never produces a NaN cotangent).
"""

import abc
import difflib
from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
import lineax as lx
import optimistix as optx

# Pacejka's Magic Formula shape factors (Pacejka, *Tire and Vehicle Dynamics*, 3rd ed., 2012,
# Sec. 4.3.2; Pacejka and Bakker 1992 give C about 1.3 for the lateral force and about 2.4 for
# the aligning moment of a passenger car tire). E = 0 keeps the curves simple; docs/tires.md.
MAGIC_C_FORCE = 1.3
MAGIC_E_FORCE = 0.0
MAGIC_C_MOMENT = 2.4


# Cephes' tan (S. L. Moshier): the argument reduced by the nearest multiple of pi/2, in three
# parts, then a rational function of degree (3, 4) in z^2. Written in elementwise operations,
# XLA vectorises it: its own `tan` is a scalar call, about 8.5 ns an element on this CPU
# against 2.3 (a loop over 128 lanes), and the brush tire's ETDRK4 step took 16 a step
# (docs/engine.md, "Where the engine's time goes").
_TAN_PI2 = (1.570796310901641845703125, 1.589325471229585672e-8, 6.123233995736765886e-17)
_TAN_P = (-1.30936939181383777646e4, 1.15351664838587416140e6, -1.79565251976484877988e7)
_TAN_Q = (1.36812963470692954678e4, -1.32089234440210967447e6, 2.50083801823357915839e7,
          -5.38695755929454629881e7)


@jax.custom_jvp
def _tan(x):
    """`tan(x)` (x in rad) in vectorisable operations: within 5e-16 of NumPy's, relative, for
    |x| <= 1e8 (tests/test_tire.py)."""
    n = jax.lax.round(x * (2 / jnp.pi))  # |z| <= pi/4
    d1, d2, d3 = _TAN_PI2
    z = ((x - n * d1) - n * d2) - n * d3
    zz = z * z
    num = (_TAN_P[0] * zz + _TAN_P[1]) * zz + _TAN_P[2]
    den = (((zz + _TAN_Q[0]) * zz + _TAN_Q[1]) * zz + _TAN_Q[2]) * zz + _TAN_Q[3]
    # tan(z) = z (den + zz num) / den, and tan(z + pi/2) = -1 / tan(z): one division either way.
    top = z * (den + zz * num)
    even = jax.lax.rem(n, 2.0) == 0
    return jnp.where(even, top, -den) / jnp.where(even, den, top)


@_tan.defjvp
def _tan_jvp(primals, tangents):
    (x,), (dx,) = primals, tangents
    y = _tan(x)
    return y, dx * (1.0 + y * y)  # as JAX's own rule for tan


def brush_slip_ratio(alpha, *, mu, Fz, C_alpha):
    """The brush model's normalised slip $\\theta = C_\\alpha \\tan\\alpha / (3 \\mu F_z)$ (-).

    $|\\theta| = 1$ is full sliding: every bristle of the contact patch slides.

    **Arguments:** `alpha` slip angle (rad), `mu` friction coefficient (-), `Fz` vertical
    load (N), `C_alpha` cornering stiffness (N/rad).
    """
    # A product by the reciprocal: XLA computes a division read by several kernels in a kernel
    # of its own, where it copies a product into each reader (docs/engine.md).
    return C_alpha * _tan(alpha) * (1.0 / (3.0 * mu * Fz))


def _adhesion(theta):
    # Double where: `inside` is evaluated only on a safe value, so that neither branch feeds
    # NaN or inf cotangents back through the other (the sliding branch is constant).
    inside = jnp.abs(theta) < 1.0
    safe = jnp.where(inside, theta, 0.0)
    return inside, safe


def brush_lateral_force(alpha, *, mu, Fz, C_alpha):
    """Lateral force (N) of the brush tire model with a parabolic pressure distribution.

    $$F_y = 3 \\mu F_z \\theta \\left(1 - |\\theta| + \\theta^2/3\\right)\\ \\ (|\\theta| < 1),
    \\qquad F_y = \\mu F_z \\operatorname{sign}\\alpha\\ \\ (|\\theta| \\ge 1),$$

    with $\\theta$ from [`jaxsbw.brush_slip_ratio`][] (Pacejka 2012, Sec. 3.2.2). Its slope at
    zero slip is `C_alpha`; force and slope are continuous at full sliding.

    **Arguments:**

    - `alpha`: slip angle (rad).
    - `mu`: friction coefficient (-), > 0.
    - `Fz`: vertical load (N), > 0.
    - `C_alpha`: cornering stiffness (N/rad), > 0.

    **Returns:** the lateral force (N), with the sign of `alpha`.
    """
    theta = brush_slip_ratio(alpha, mu=mu, Fz=Fz, C_alpha=C_alpha)
    inside, t = _adhesion(theta)
    adhesive = 3.0 * mu * Fz * (t - t * jnp.abs(t) + t**3 / 3.0)
    sliding = mu * Fz * jnp.sign(alpha)
    return jnp.where(inside, adhesive, sliding)


def brush_aligning_moment(alpha, *, mu, Fz, C_alpha, a):
    """Self-aligning moment (N m) of the brush tire model (the pneumatic-trail part).

    $$M_z = \\mu F_z a\\, \\theta (1 - |\\theta|)^3\\ \\ (|\\theta| < 1), \\qquad M_z = 0\\ \\ (|\\theta| \\ge 1).$$

    Slope `a C_alpha / 3` at zero slip (a pneumatic trail of `a/3`); peak `27/256 mu Fz a` at
    `theta = 1/4`, where the lateral force is still `37/64` (0.58) of `mu Fz`.

    **Arguments:**

    - `alpha`: slip angle (rad).
    - `mu`: friction coefficient (-); `Fz`: vertical load (N); `C_alpha`: cornering stiffness (N/rad).
    - `a`: half length of the contact patch (m).

    **Returns:** the aligning moment (N m), with the sign of `alpha` (it turns the wheel back
    towards zero slip).
    """
    theta = brush_slip_ratio(alpha, mu=mu, Fz=Fz, C_alpha=C_alpha)
    inside, t = _adhesion(theta)
    adhesive = mu * Fz * a * t * (1.0 - jnp.abs(t)) ** 3
    return jnp.where(inside, adhesive, jnp.zeros_like(adhesive))


def magic_lateral_force(alpha, *, mu, Fz, C_alpha, C=MAGIC_C_FORCE, E=MAGIC_E_FORCE):
    """Lateral force (N) of Pacejka's Magic Formula with friction scaling.

    $$F_y = D \\sin\\!\\big(C \\arctan(B\\alpha - E(B\\alpha - \\arctan B\\alpha))\\big),\\qquad
    D = \\mu F_z,\\ \\ B = C_\\alpha / (C D),$$

    so the peak scales with `mu` (Pacejka's friction scaling factor) while the slope at zero
    slip stays `C_alpha`, as for the brush model.

    **Arguments:**

    - `alpha`: slip angle (rad); `mu` (-); `Fz` (N); `C_alpha` (N/rad).
    - `C`, `E`: shape and curvature factors (-), default 1.3 and 0.

    **Returns:** the lateral force (N).
    """
    D = mu * Fz
    B = C_alpha / (C * D)
    x = B * alpha
    return D * jnp.sin(C * jnp.arctan(x - E * (x - jnp.arctan(x))))


def magic_aligning_moment(alpha, *, mu, Fz, C_alpha, trail, C=MAGIC_C_MOMENT):
    """Self-aligning moment (N m) of a Magic Formula with friction scaling.

    $$M_z = D_z \\sin(C \\arctan(B_z \\alpha)),$$

    with `B_z` putting the peak at the brush model's peak slip, `tan alpha = 3 mu Fz / (4 C_alpha)`,
    and `D_z = trail C_alpha / (B_z C)` giving the slope `trail * C_alpha` at zero slip. Both the
    peak moment and its slip scale linearly with `mu`; beyond the peak the moment falls and
    turns slightly negative, as measured tires do.

    **Arguments:**

    - `alpha`: slip angle (rad); `mu` (-); `Fz` (N); `C_alpha` (N/rad).
    - `trail`: pneumatic trail at zero slip (m).
    - `C`: shape factor (-), default 2.4.

    **Returns:** the aligning moment (N m).
    """
    alpha_peak = jnp.arctan(3.0 * mu * Fz / (4.0 * C_alpha))
    Bz = jnp.tan(jnp.pi / (2.0 * C)) / alpha_peak
    Dz = trail * C_alpha / (Bz * C)
    return Dz * jnp.sin(C * jnp.arctan(Bz * alpha))


# ---------------------------------------------------------------------------------------------
# Tires as objects: what the bicycle model and the engine ask of a tire
# ---------------------------------------------------------------------------------------------


class AbstractTire(eqx.Module):
    """A lateral tire model: what the bicycle model and the engine ask of a tire.

    Subclass it to add a tire, as diffrax's solvers subclass `AbstractSolver`; the built-in
    tires are [`jaxsbw.LinearTire`][], [`jaxsbw.BrushTire`][] and [`jaxsbw.MagicFormulaTire`][].
    `Params(tire=...)` takes an instance or, for the built-in ones, its `name`.

    A tire must have the slope of the linear tire at zero slip (lateral force `C_alpha alpha`,
    aligning moment `C_alpha trail alpha`): the engine uses the linear tire as the linear part
    of its exponential integrator and the frequency response as the linearisation.
    `Params(tire=...)` checks it for a tire it does not know. A tire is part of the model's
    structure (a static field of `Params`), so its own fields are not differentiated; give it
    Python numbers, not JAX arrays. `name` labels it in files and messages.
    """

    name: ClassVar[str] = "custom"
    # Whether the forces saturate at the friction limit `mu Fz`: then the steady turns end at
    # `mu g` and the steering torque falls before; a tire that does not saturate runs on
    # beyond `mu g`, and the simulation says so (`Trajectory.warnings`).
    saturates: ClassVar[bool] = True
    # Whether the forces differ from the linear tire's, the linear part of the engine's
    # exponential step: then the step needs the forcing (ETDRK stages, docs/engine.md); the
    # linear tire's step is the exact matrix exponential.
    needs_forcing: ClassVar[bool] = True

    @abc.abstractmethod
    def lateral_force(self, alpha, *, mu, Fz, C_alpha):
        """Lateral force (N) at slip angle `alpha` (rad), friction `mu` (-), load `Fz` (N),
        cornering stiffness `C_alpha` (N/rad)."""

    @abc.abstractmethod
    def aligning_moment(self, alpha, *, mu, Fz, C_alpha, trail):
        """The tire's own aligning moment (N m), with pneumatic trail `trail` (m) at zero slip."""

    def lateral_limit(self, mu, g):
        """The largest steady lateral acceleration (m/s^2) on friction `mu` (-) with gravity
        `g` (m/s^2): `mu g` for a tire that saturates (both axles saturate at once, their loads
        being in the ratio of their steady forces), `inf` for one that does not."""
        return mu * g if self.saturates else jnp.full_like(mu, jnp.inf)

    def axle_forces(self, alpha_f, alpha_r, p, loads):
        """`(Fy_f, Fy_r, tau_e)` (N, N, N m) at the slip angles `alpha_f`, `alpha_r` (rad) of the
        parameters `p` (a `Params`) with axle loads `loads = (Fz_f, Fz_r)` (N): the saturating
        forces with each axle's cornering stiffness, and the aligning moment the tire's own
        (pneumatic trail `tp` at zero slip) plus the mechanical trail times the lateral force,
        both with stiffness `Cf`."""
        Fzf, Fzr = loads
        Mz = self.aligning_moment(alpha_f, mu=p.mu, Fz=Fzf, C_alpha=p.Cf, trail=p.tp)
        tau_e = Mz + p.tm * self.lateral_force(alpha_f, mu=p.mu, Fz=Fzf, C_alpha=p.Cf)
        Fyf = self.lateral_force(alpha_f, mu=p.mu, Fz=Fzf, C_alpha=p.Caf)
        Fyr = self.lateral_force(alpha_r, mu=p.mu, Fz=Fzr, C_alpha=p.Car)
        return Fyf, Fyr, tau_e

    def slip_angle(self, force, *, mu, Fz, C_alpha):
        """The slip angles (rad) at which the lateral force is `force` (N), elementwise, and
        whether each was found: `(alpha, found)`. By Newton from the linear guess
        `force / C_alpha`: for a force curve concave up to its peak the iterates rise
        monotonically to the root. The Jacobian is diagonal (the elements are independent), so
        one forward pass gives it. A force beyond the peak has no slip angle (`found` False)."""
        guess = force / C_alpha

        def residual(a, _):  # in rad (force over stiffness): one absolute tolerance fits every load
            return (self.lateral_force(a, mu=mu, Fz=Fz, C_alpha=C_alpha) - force) / C_alpha

        solver = optx.Newton(rtol=1e-10, atol=1e-13, linear_solver=lx.Diagonal())
        sol = optx.root_find(residual, solver, guess, max_steps=NEWTON_STEPS, throw=False,
                             tags=frozenset({lx.diagonal_tag}))
        found = (sol.result == optx.RESULTS.successful) & (jnp.abs(residual(sol.value, None)) <= 1e-10)
        return sol.value, found


class LinearTire(AbstractTire):
    """The paper's tire, Eqs. (19)-(23) and (31): force `C_alpha alpha`, moment
    `C_alpha trail alpha`, unbounded and independent of friction."""

    name: ClassVar[str] = "linear"
    saturates: ClassVar[bool] = False
    needs_forcing: ClassVar[bool] = False

    def lateral_force(self, alpha, *, mu, Fz, C_alpha):
        del mu, Fz
        return C_alpha * alpha

    def aligning_moment(self, alpha, *, mu, Fz, C_alpha, trail):
        del mu, Fz
        return C_alpha * trail * alpha

    def axle_forces(self, alpha_f, alpha_r, p, loads):
        # Eqs. (19)-(23), (31) as printed: no loads, no friction.
        del loads
        return p.Caf * alpha_f, p.Car * alpha_r, p.Cf * (p.tp + p.tm) * alpha_f

    def slip_angle(self, force, *, mu, Fz, C_alpha):
        del mu, Fz
        return force / C_alpha, jnp.ones(jnp.shape(force), bool)


class BrushTire(AbstractTire):
    """The brush model ([`jaxsbw.brush_lateral_force`][], [`jaxsbw.brush_aligning_moment`][]);
    the contact half length is `3 trail`, so the pneumatic trail at zero slip is `trail`."""

    name: ClassVar[str] = "brush"

    def lateral_force(self, alpha, *, mu, Fz, C_alpha):
        return brush_lateral_force(alpha, mu=mu, Fz=Fz, C_alpha=C_alpha)

    def aligning_moment(self, alpha, *, mu, Fz, C_alpha, trail):
        return brush_aligning_moment(alpha, mu=mu, Fz=Fz, C_alpha=C_alpha, a=3.0 * trail)


class MagicFormulaTire(AbstractTire):
    """Pacejka's Magic Formula with friction scaling ([`jaxsbw.magic_lateral_force`][],
    [`jaxsbw.magic_aligning_moment`][]), with the default shape factors."""

    name: ClassVar[str] = "magic"

    def lateral_force(self, alpha, *, mu, Fz, C_alpha):
        return magic_lateral_force(alpha, mu=mu, Fz=Fz, C_alpha=C_alpha)

    def aligning_moment(self, alpha, *, mu, Fz, C_alpha, trail):
        return magic_aligning_moment(alpha, mu=mu, Fz=Fz, C_alpha=C_alpha, trail=trail)


# Newton steps of `AbstractTire.slip_angle` at most (it converges in about ten).
NEWTON_STEPS = 200

TIRE_MODELS: dict[str, AbstractTire] = {t.name: t for t in (LinearTire(), BrushTire(), MagicFormulaTire())}


def check_zero_slip_slope(tire: AbstractTire) -> None:
    """`ValueError` unless `tire` has the linear tire's slopes at zero slip (see `AbstractTire`)."""

    one = jnp.float64(1.0)
    _, force = jax.jvp(lambda a: tire.lateral_force(a, mu=one, Fz=one, C_alpha=one), (jnp.float64(0.0),), (one,))
    _, moment = jax.jvp(lambda a: tire.aligning_moment(a, mu=one, Fz=one, C_alpha=one, trail=one),
                        (jnp.float64(0.0),), (one,))
    for what, slope in (("lateral_force", force), ("aligning_moment", moment)):
        if not abs(float(slope) - 1.0) <= 1e-6:
            raise ValueError(
                f"tire={tire!r} is not allowed: its {what} has slope {float(slope):g} at zero slip for unit "
                "C_alpha (and trail); it must be 1, the linear tire's (jaxsbw.AbstractTire)"
            )


def tire_model(tire) -> AbstractTire:
    """The tire object for `Params.tire` (a built-in tire's name or an `AbstractTire`)."""
    if isinstance(tire, AbstractTire):
        return tire
    try:
        return TIRE_MODELS[tire]
    except (KeyError, TypeError):

        close = difflib.get_close_matches(str(tire), list(TIRE_MODELS), n=1) if isinstance(tire, str) else []
        hint = f"; did you mean {close[0]!r}?" if close else ""
        raise ValueError(
            f"tire={tire!r} is not allowed; choose one of {tuple(TIRE_MODELS)} or pass a jaxsbw.AbstractTire{hint}"
        ) from None
