"""One controller period, discretised: one balanced matrix exponential per scenario gives the
exact step of the linear plant and, for the nonlinear tires, ETDRK4's (or ETD2RK's)
coefficients (docs/engine.md).
"""

import equinox as eqx
import jax
import jax.numpy as jnp

from .._model.friction import friction_needs_forcing
from .._model.params import Params
from .._model.tire import tire_model
from .expm import balanced_expm
from .plant import forcing_maps, quarter_car_matrix, steering_matrix
from .state import engine_rows

# The exponential integrator of the nonlinear tires, by measurement (docs/engine.md,
# experiments/engine_choices.py): Cox and Matthews' fourth-order ETDRK4, one step per period.
NONLINEAR_ORDER = 4
ETD_ORDERS = (4, 2)  # ETDRK4, ETD2RK
NONLINEAR_SUBSTEPS = 1

def has_forcing(params: Params) -> bool:
    """Whether the steering step has a nonlinear forcing: a nonlinear tire, or friction (each
    says so itself: `AbstractTire.needs_forcing`, `friction_needs_forcing`)."""
    return tire_model(params.tire).needs_forcing or friction_needs_forcing(params)


class Discretisation(eqx.Module):
    """Everything the exponential integrator needs for one period, for a batch (last axis).

    - `steer` `(9, 10, B)`: `e^{hL}` on `(actuator, beta, r | voltage)`, `h = Ts / substeps`
      (`(11, 12, B)` with the lag states after `r`); below, `n = 10` (12).
    - `quarter` `(4, 6, B)`: the exact quarter-car step from `(quarter car | road oscillator)`.
    - `road_rot`, `steer_rot` `(2, B)`: `(cos, sin)` of the oscillators' phase advance per period.
    - `valid` `(B,)`: `False` where the exponential could not be computed (`_engine/expm.py`).
    - `etd`: the exponential integrator's constants (nonlinear tires), else `None`. ETDRK4:
      `P E^{1/2}`, `P E` `(2, n, B)`; `P Q`, `P E^{1/2} Q` `(2, 3, B)`; `F1`, `F2`, `F3`
      `(n - 1, 3, B)`, with `Q = (h/2) phi_1(hL/2) W` and `F_i` ETDRK4's combinations of
      `h phi_j(hL) W`. ETD2RK: `P E`, `P h phi_1 W`, `h phi_1 W`, `h phi_2 W`. Both: `P`.
    """

    steer: jax.Array
    quarter: jax.Array
    road_rot: jax.Array
    steer_rot: jax.Array
    etd: dict | None
    valid: jax.Array  # (B,): the exponential is finite


def scenarios_last(x):
    """`(B, ...)` -> `(..., B)`: scenarios to the last axis."""
    return jnp.moveaxis(x, 0, -1)


def discretise(params: Params, substeps: int = 1, order: int = NONLINEAR_ORDER,
               road_trace: bool = False) -> Discretisation:
    """The matrices of one controller period for a batch of `params` (leaves `(B,)`).

    One balanced matrix exponential per scenario, of one block-diagonal matrix holding the
    steering plant (for the nonlinear tires, augmented so that its exponential also gives
    ETDRK4's phi functions) and the quarter car with its road (docs/engine.md); `road_trace`:
    the road is a sampled trace held first-order ([`jaxsbw._engine.plant.quarter_car_matrix`][]).
    """
    nonlinear = has_forcing(params)
    h = params.ctrl_period / substeps
    Ls = jax.vmap(steering_matrix)(params)  # (B, 10, 10)
    Qs = jax.vmap(lambda q: quarter_car_matrix(q, road_trace))(params)  # (B, 6, 6)
    B = Ls.shape[0]
    n_steer = engine_rows(params).steering.stop
    n_s = n_steer + 1
    if nonlinear:
        W, P = jax.vmap(forcing_maps)(params)  # (B, 10, 3), (B, 2, 10)
        # expm([[A, hW, 0, 0], [0, 0, I, 0], [0, 0, 0, I], [0, 0, 0, 0]]) has top row
        # [e^A, phi_1(A) hW, phi_2(A) hW, phi_3(A) hW] (Sidje 1998); at half the step and
        # squared once it gives both steps ETDRK4 needs from one exponential.
        nf = W.shape[-1]  # forcing terms: the tire's 3 (with friction 5)
        aug = n_s + 3 * nf
        X = jnp.zeros((B, aug, aug)).at[:, :n_s, :n_s].set(h * Ls).at[:, :n_s, n_s : n_s + nf].set(h * W)
        X = X.at[:, n_s : n_s + nf, n_s + nf : n_s + 2 * nf].set(jnp.eye(nf))
        X = X.at[:, n_s + nf : n_s + 2 * nf, n_s + 2 * nf :].set(jnp.eye(nf))
        steer_block = X / 2
    else:
        steer_block = h * Ls
    size_s = steer_block.shape[-1]
    M = jnp.zeros((B, size_s + 6, size_s + 6))
    M = M.at[:, :size_s, :size_s].set(steer_block).at[:, size_s:, size_s:].set(params.ctrl_period * Qs)
    E = balanced_expm(M)
    valid = jnp.all(jnp.isfinite(E), axis=(1, 2))
    quarter = scenarios_last(E[:, size_s : size_s + 4, size_s:])
    wr = 2 * jnp.pi * params.road_freq if params.road_input == "sine" else jnp.zeros_like(params.road_freq)
    ws = 2 * jnp.pi * params.steer_freq
    road_rot = jnp.stack([jnp.cos(wr * params.ctrl_period), jnp.sin(wr * params.ctrl_period)])
    steer_rot = jnp.stack([jnp.cos(ws * params.ctrl_period), jnp.sin(ws * params.ctrl_period)])
    if not nonlinear:
        return Discretisation(scenarios_last(E[:, :n_steer, :n_s]), quarter, road_rot, steer_rot, None, valid)
    half = E[:, :size_s, :size_s]
    full = jnp.einsum("bij,bjk->bik", half, half)
    nf = W.shape[-1]
    E_half, Q = half[:, :n_s, :n_s], half[:, :n_s, n_s : n_s + nf]  # Q = phi_1(hL/2) hW/2
    E_full = full[:, :n_s, :n_s]
    phi1, phi2, phi3 = (full[:, :n_s, n_s + nf * i : n_s + nf * i + nf] for i in range(3))  # h phi_i(hL) W
    mm = lambda a, b: jnp.einsum("bij,bjk->bik", a, b)  # noqa: E731
    if order == 2:  # ETD2RK: y+ = E y + h phi_1 g(y) + h phi_2 (g(a) - g(y)), a = E y + h phi_1 g(y)
        etd = dict(PE=scenarios_last(mm(P, E_full)), PPhi1=scenarios_last(mm(P, phi1)), Phi1=scenarios_last(phi1[:, :n_steer]),
                   Phi2=scenarios_last(phi2[:, :n_steer]), P=scenarios_last(P))
        return Discretisation(scenarios_last(E_full[:, :n_steer]), quarter, road_rot, steer_rot, etd, valid)
    etd = dict(
        PEh=scenarios_last(mm(P, E_half)),
        PE=scenarios_last(mm(P, E_full)),
        PQ=scenarios_last(mm(P, Q)),
        PEhQ=scenarios_last(mm(mm(P, E_half), Q)),
        F1=scenarios_last((phi1 - 3 * phi2 + 4 * phi3)[:, :n_steer]),
        F2=scenarios_last((2 * phi2 - 4 * phi3)[:, :n_steer]),
        F3=scenarios_last((4 * phi3 - phi2)[:, :n_steer]),
        P=scenarios_last(P),
    )
    return Discretisation(scenarios_last(E_full[:, :n_steer]), quarter, road_rot, steer_rot, etd, valid)
