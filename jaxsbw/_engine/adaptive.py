"""The adaptive reference: diffrax integrates the same plant over each controller period, with
the same held voltage (docs/engine.md).
"""

import diffrax
import jax
import jax.numpy as jnp

from .._errors import Status
from .._model.inputs import road_height
from .._model.loop import plant_vector_field
from .._model.params import Params
from .state import engine_rows


def adaptive_advance(p: Params, options):
    """`advance(z, u, I_next, t_k, segment) -> (z, code, steps)`: diffrax integrates the plant
    of every scenario over `[t_k, t_k + Ts]` with the voltage held; `code` is a status per
    scenario and `steps` the accepted steps; `options` is the `Adaptive` integrator (its solver,
    tolerances, step limit and adjoint, `_engine/integrator.py`). `segment` `(w_k, s_k)` `(2, B)` is a road trace's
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
            Status.OK,
            jnp.where(sol.result == diffrax.RESULTS.max_steps_reached, Status.MAX_STEPS, Status.SOLVER_FAILED),
        )
        return sol.ys[-1], code.astype(jnp.int32), sol.stats["num_accepted_steps"]

    rows = engine_rows(p)
    integral = rows["error_integral"]

    def advance(z, u, error_integral_next, t0, segment=None):
        x, code, steps = jax.vmap(one, in_axes=(-1, -1, None, 0, -1), out_axes=-1)(z[rows.plant], u, t0, p, segment)
        # The oscillator rows stay as they are: the adaptive path reads the inputs at t.
        return jnp.concatenate([x, error_integral_next[None], z[integral + 1 :]]), code, steps

    return advance
