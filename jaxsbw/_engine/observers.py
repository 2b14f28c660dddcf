"""What the engine keeps of its output samples: whole trajectories, or running metrics.

An observer has `signals_in_loop` (whether `update` evaluates signals), `init(batch_shape) ->
partial`; `update(partial, sample, alive, signals) ->
(partial, out)` for each output sample, where `sample` is the engine's `Sample` (the states,
the held voltage and the inputs, rows over the scenarios), `signals(sample)` evaluates every
recorded signal, and `out` (`None` or an array) is stacked by the engine's scan over all
samples but the last; and `finish(partial, outs, out_last, n, signals)`. `alive` is `False`
from the first sample at which a scenario left the physical bounds.
"""

import equinox as eqx
import jax.numpy as jnp

from .._model.loop import SIGNAL_UNITS
from . import metrics as _metrics
from .loop import Sample

_RECORDED = tuple(k for k in SIGNAL_UNITS if k != "t")


class TrajectoryObserver(eqx.Module):
    """Every signal and the state at every output sample; `nan` from divergence on.

    The time loop keeps only the sample (17 rows); the signals are evaluated afterwards on
    all samples at once, one vectorised pass instead of a dozen small operations a step.
    `finish` gives `(signals: name -> (B, n), state: (B, n, 14))` (16 states with relaxation).
    """

    signals_in_loop = False

    def init(self, batch_shape):
        return None

    def update(self, partial, sample, alive, signals):
        rows = jnp.concatenate([sample.state, jnp.stack([sample.voltage, sample.delta_sw, sample.w])])
        # Never a plausible-looking number after the loop left its bounds.
        return None, jnp.where(alive, rows, jnp.nan)

    def finish(self, partial, outs, out_last, n, signals):

        stacked = out_last[None] if outs is None else jnp.concatenate([outs, out_last[None]])  # (n, 17, B)
        rows = jnp.moveaxis(stacked, 1, 0)  # (17, n, B)
        states = rows.shape[0] - 3  # the loop's states, then the three rows `update` adds
        values = signals(Sample(rows[:states], rows[states], rows[states + 1], rows[states + 2]))
        out = {k: jnp.moveaxis(values[k], -1, 0) for k in _RECORDED}  # (B, n)
        return out, jnp.transpose(rows[:states], (2, 1, 0))


# XLA's CPU compiler fuses a concatenation of at most 8 operands into the kernels that compute
# them; the running reductions of more signals in one array became a kernel per signal and a
# concatenation every step (25 kernels a step for the 12 default metrics against 10 for 7).
MAX_FUSED_ROWS = 8


class MetricsObserver(eqx.Module):
    """Running reductions of the signals the metrics name (no samples are kept).

    `finish` gives `name -> (B,)` for every metric of `specs` (`name -> (signal, reduction)`).
    `aliases`: `(signal, same_as)` pairs of signals that are one quantity in this loop
    (`identical_signals`, `jaxsbw/_model/loop.py`): their reductions are kept once.
    The partial results are rows of a few arrays of at most `MAX_FUSED_ROWS` rows each, so
    that each array's update is one fused kernel a step.
    """

    specs: dict = eqx.field(static=True)
    aliases: tuple = eqx.field(static=True, default=())
    signals_in_loop = True

    def _pair(self, signal, reduction):
        return dict(self.aliases).get(signal, signal), reduction

    def _groups(self):
        pairs = sorted({self._pair(*spec) for spec in self.specs.values()})
        n_groups = -(-len(pairs) // MAX_FUSED_ROWS)
        size = -(-len(pairs) // n_groups)
        return [pairs[i : i + size] for i in range(0, len(pairs), size)]

    def init(self, batch_shape):
        return tuple(jnp.stack([_metrics.neutral(red, batch_shape) for _, red in group]) for group in self._groups())

    def update(self, partial, sample, alive, signals):
        values = _metrics.with_tracking_error(signals(sample), t=sample.t)
        return tuple(jnp.stack([_metrics.update(red, rows[i], values[sig]) for i, (sig, red) in enumerate(group)])
                     for rows, group in zip(partial, self._groups())), None

    def finish(self, partial, outs, out_last, n, signals):
        index = {pair: (g, i) for g, group in enumerate(self._groups()) for i, pair in enumerate(group)}
        out = {}
        for name, (sig, red) in self.specs.items():
            g, i = index[self._pair(sig, red)]
            out[name] = _metrics.finish(red, partial[g][i], n)
        return out
