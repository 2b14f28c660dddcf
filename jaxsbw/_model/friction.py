"""Friction in the steering: the upper column's and the rack's (docs/model.md section 14).

Two laws, chosen by `Params.friction_law`:

- `"coulomb"`: a smooth Coulomb law `T_f = T_c tanh(omega / omega_s)`, `omega_s` =
  `friction_speed` (rad/s at the handwheel; at the kingpin `friction_speed / steering_ratio`,
  the same handwheel rate seen through the steering ratio). It has no state; below `omega_s`
  it is a steep viscous damper (slope `T_c / omega_s`), so it cannot hold a torque at rest.
- `"dahl"`: Dahl's model (Dahl 1968), a bristle that deflects before it slides. With the
  normalised deflection `s` (-1..1), `T_f = T_c s` and

      ds/dt = (omega - |omega| s) / phi,

  (`|omega|` rounded below `friction_speed` as `omega tanh(omega / omega_s)`, `smooth_abs`),
  `phi` = `friction_presliding` (rad at the handwheel; at the kingpin `phi / steering_ratio`),
  the angle over which the friction builds up from rest to `T_c` (its pre-sliding stiffness
  is `T_c / phi`). At rest the bristle holds any torque below `T_c` as a stiff spring (the
  stick of stiction, without a breakaway peak above `T_c`); in steady sliding `s -> sign
  omega` and `T_f -> T_c sign omega`, the Coulomb law; reversing, the torque crosses zero
  after a pre-sliding angle of order `phi`: the on-centre hysteresis.

The rows each law adds to the loop's state (`friction_states`): none for `"coulomb"`, the
bristles of `"dahl"` (the rack's, and the column's when the handwheel side is modelled).
"""

import jax.numpy as jnp

from .params import Params

# The exponential integrator's substeps per controller period friction needs, by measurement
# (docs/engine.md, experiments/friction_substeps.py): the smooth Coulomb law is steep near zero
# rate (at the kingpin 20 N m over 0.0067 rad/s, a damper 75 times the wheel's Bt), and ETDRK4
# treats it explicitly. The error falls as the fourth power of the substep; with 8 substeps
# (0.125 ms) every signal of a 2 Hz torque-driven run with column and rack friction stays within
# 1e-6 of its peak from the adaptive reference (4 substeps: 8.7e-6).
FRICTION_SUBSTEPS = 8


def friction_needs_forcing(params: Params) -> bool:
    """Whether friction adds a nonlinear forcing to the steering (either law; not `"none"`),
    as a tire says so of itself (`AbstractTire.needs_forcing`)."""
    return params.friction_law != "none"


def friction_substeps_needed(params: Params) -> int:
    """The exponential integrator's steps per controller period that friction needs:
    `FRICTION_SUBSTEPS` (8) with either law, 1 without friction (docs/engine.md)."""
    return FRICTION_SUBSTEPS if friction_needs_forcing(params) else 1


def friction_states(params: Params) -> tuple[str, ...]:
    """The loop states friction adds: `rack_bristle` and, with `handwheel="actuator"`,
    `column_bristle` (both `s`, dimensionless) for `friction_law="dahl"`; none otherwise."""
    if params.friction_law != "dahl":
        return ()
    return ("rack_bristle",) + (("column_bristle",) if params.handwheel == "actuator" else ())


def kingpin_scale(params: Params):
    """The kingpin's rate per handwheel rate (`1 / steering_ratio`): the rack friction's
    velocity scale and pre-sliding angle are the column's divided by the steering ratio."""
    return 1.0 / params.steering_ratio


def coulomb_torque(omega, torque, speed):
    """Smooth Coulomb friction `torque tanh(omega / speed)` (N m) at rate `omega` (rad/s)."""
    return torque * jnp.tanh(omega / speed)


def smooth_abs(omega, speed):
    """`|omega|` rounded below `speed`: `omega tanh(omega / speed)` (rad/s). Dahl's law has a
    kink at zero rate; rounded, it is smooth, so the exponential integrator keeps its order
    through every reversal (docs/engine.md). Above a few `speed` it is `|omega|`."""
    return omega * jnp.tanh(omega / speed)


def dahl_rate(omega, bristle, presliding, speed):
    """Dahl's `ds/dt = (omega - |omega| s) / phi` (1/s) for the normalised deflection `s`, with
    `|omega|` rounded below `speed` (`smooth_abs`)."""
    return (omega - smooth_abs(omega, speed) * bristle) / presliding


def column_friction_torque(omega_hw, bristle, params: Params):
    """The upper column's friction torque (N m) at handwheel rate `omega_hw` (rad/s); `bristle`
    is the column's Dahl state (`None` for the Coulomb law)."""
    p = params
    if p.friction_law == "dahl":
        return p.column_friction * bristle
    if p.friction_law == "coulomb":
        return coulomb_torque(omega_hw, p.column_friction, p.friction_speed)
    return jnp.zeros_like(omega_hw)


def rack_friction_torque(omega_t, bristle, params: Params):
    """The rack's friction torque at the kingpin (N m) at wheel rate `omega_t` (rad/s)."""
    p = params
    if p.friction_law == "dahl":
        return p.rack_friction * bristle
    if p.friction_law == "coulomb":
        return coulomb_torque(omega_t, p.rack_friction, p.friction_speed * kingpin_scale(p))
    return jnp.zeros_like(omega_t)
