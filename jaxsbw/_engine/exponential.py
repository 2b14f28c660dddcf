"""The exponential step over one period: exact for the linear tire, ETDRK4 (Cox and Matthews
2002) for the brush and Magic Formula tires, scenarios on the last axis.
"""

import jax
import jax.numpy as jnp

from .._model.params import Params
from .discretisation import Discretisation
from .plant import nonlinear_forcing
from .state import ROAD_ROWS, STEER_ROWS, engine_rows


def matvec(A, rows):
    """`A` `(m, n, B)` times the rows `(n, B)`: one fused loop over the columns (see above)."""
    out = A[:, 0] * rows[0]
    for j in range(1, A.shape[1]):
        out = out + A[:, j] * rows[j]
    return out


def rotate(rot, osc):
    c, s = rot
    return jnp.stack([osc[0] * c + osc[1] * s, osc[1] * c - osc[0] * s])


def exponential_advance(d: Discretisation, p: Params, substeps: int):
    """`advance(z, u, I_next) -> z`: the engine's state `(18, B)` one period on, with the
    voltage `u` held and the error integral set to `I_next`; exact for the linear tire,
    ETDRK4 (or ETD2RK) for the others."""

    def steer_step(y):
        if d.etd is None:
            return matvec(d.steer, y)
        e = d.etd

        def g(sigma):
            # Each stage's forcing is computed once and kept: left to itself, XLA fuses the
            # tire's arithmetic into every later stage that reads it (measured: 10x slower).
            return jax.lax.optimization_barrier(nonlinear_forcing(sigma, p))

        g_u = g(matvec(e["P"], y))
        if "Phi2" in e:  # second order
            g_a = g(matvec(e["PE"], y) + matvec(e["PPhi1"], g_u))
            return matvec(d.steer, y) + matvec(e["Phi1"], g_u) + matvec(e["Phi2"], g_a - g_u)
        PEh_y = matvec(e["PEh"], y)
        g_a = g(PEh_y + matvec(e["PQ"], g_u))
        g_b = g(PEh_y + matvec(e["PQ"], g_a))
        g_c = g(matvec(e["PE"], y) + matvec(e["PEhQ"], g_u) + matvec(e["PQ"], 2 * g_b - g_u))
        return matvec(d.steer, y) + matvec(e["F1"], g_u) + matvec(e["F2"], g_a + g_b) + matvec(e["F3"], g_c)

    rows = engine_rows(p)
    road, steer = rows.span(*ROAD_ROWS), rows.span(*STEER_ROWS)
    # The rows as concatenated below, in the layout's order.
    assert rows.steering.stop == rows.quarter_car.start and rows.quarter_car.stop == rows["error_integral"]
    assert rows["error_integral"] + 1 == road.start and road.stop == steer.start and steer.stop == rows.size

    def advance(z, u, error_integral_next):
        y = jnp.concatenate([z[rows.steering], u[None]])
        if substeps == 1:
            y = jnp.concatenate([steer_step(y), u[None]])
        else:  # a loop, not unrolled: the compile time stays that of one substep
            y = jax.lax.fori_loop(0, substeps, lambda _, y: jnp.concatenate([steer_step(y), u[None]]), y)
        quarter = matvec(d.quarter, jnp.concatenate([z[rows.quarter_car], z[road]]))
        return jnp.concatenate(
            [y[:-1], quarter, error_integral_next[None], rotate(d.road_rot, z[road]),
             rotate(d.steer_rot, z[steer])]
        )

    return advance
