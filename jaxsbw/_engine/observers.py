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
import numpy as np

from .._model.loop import SIGNAL_UNITS
from . import metrics as _metrics
from .loop import Sample, _fence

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
# The divergence bounds (`within_bounds`, `jaxsbw/_engine/state.py`) as peaks: every sample is
# inside them exactly when these peaks are (a NaN sample makes its peak NaN, outside).
BOUND_PAIRS = (("delta_fw", "peak"), ("beta", "peak"), ("x2", "peak"))
# Signals read directly by the accumulators' kernel, not through the stack of signals: the
# saturation indicator reads only the held voltage and the limit.
_DIRECT = ("voltage_saturated",)


class MetricsObserver(eqx.Module):
    """Running reductions of the signals the metrics name (no samples are kept).

    `finish` gives `name -> (B,)` for every metric of `specs` (`name -> (signal, reduction)`).
    `aliases`: `(signal, same_as)` pairs of signals that are one quantity in this loop
    (`identical_signals`, `jaxsbw/_model/loop.py`): their reductions are kept once.

    For the linear step (`one_array`, `for_loop`) a sample is two kernels (docs/engine.md, "A
    sweep's step in 8 kernels"): the distinct signals the
    reductions read, stacked (in stacks of at most `MAX_FUSED_ROWS` rows, behind a barrier: a
    kernel of their own), and one elementwise update of every reduction at once, a row each of one
    `(R, B)` array, each row's transform and combination chosen by constant masks. The
    reductions include the peaks of the divergence bounds (`BOUND_PAIRS`), so that the loop
    checks them once at the end (`reduces_bounds`, `bounds`) rather than at every sample.
    """

    specs: dict = eqx.field(static=True)
    aliases: tuple = eqx.field(static=True, default=())
    one_array: bool = eqx.field(static=True, default=True)
    signals_in_loop = True

    def for_loop(self, nonlinear: bool) -> "MetricsObserver":
        """The observer for a loop whose step is nonlinear (a nonlinear tire or friction) or
        not. With a nonlinear step the signals' stack is fused into the reductions and every
        reduction of a signal recomputed it (the brush tire's aligning moment three times a
        sample, measured slower): there the reductions stay in arrays of at most
        `MAX_FUSED_ROWS` rows, each a kernel, and the loop checks the bounds every sample."""
        return MetricsObserver(self.specs, self.aliases, not nonlinear)

    @property
    def reduces_bounds(self) -> bool:
        return self.one_array

    def _groups(self):
        pairs = sorted({self._pair(*spec) for spec in self.specs.values()})
        n_groups = -(-len(pairs) // MAX_FUSED_ROWS)
        size = -(-len(pairs) // n_groups)
        return [pairs[i : i + size] for i in range(0, len(pairs), size)]

    def _pair(self, signal, reduction):
        return dict(self.aliases).get(signal, signal), reduction

    def _pairs(self):
        """The reductions, one row each: the metrics' distinct `(signal, reduction)` pairs and the
        bounds' peaks, those read directly last."""
        pairs = {self._pair(*spec) for spec in self.specs.values()} | set(BOUND_PAIRS)
        return sorted(pairs, key=lambda pair: (pair[0] in _DIRECT, pair))

    def _stacked(self):
        """The signals stacked for the reductions (the current after the start is the current)."""
        sources = {_metrics.source_signal(sig) for sig, _ in self._pairs() if sig not in _DIRECT}
        return sorted(sources)

    def init(self, batch_shape):
        if not self.one_array:
            return tuple(jnp.stack([_metrics.neutral(red, batch_shape) for _, red in group])
                         for group in self._groups())
        return jnp.stack([_metrics.neutral(red, batch_shape) for _, red in self._pairs()])

    def update(self, partial, sample, alive, signals):
        if not self.one_array:
            values = _metrics.with_tracking_error(signals(sample), t=sample.t)
            return tuple(jnp.stack([_metrics.update(red, rows[i], values[sig]) for i, (sig, red) in enumerate(group)])
                         for rows, group in zip(partial, self._groups())), None
        values = _metrics.with_tracking_error(signals(sample))
        names = self._stacked()
        stacks = [_fence(jnp.stack([values[k] for k in names[i : i + MAX_FUSED_ROWS]]))
                  for i in range(0, len(names), MAX_FUSED_ROWS)]
        pairs = self._pairs()
        direct = [values[sig] for sig, _ in pairs if sig in _DIRECT]
        rows = [names.index(_metrics.source_signal(sig)) for sig, _ in pairs if sig not in _DIRECT]
        stacked = stacks[0] if len(stacks) == 1 else jnp.concatenate(stacks)
        x = jnp.take(stacked, np.asarray(rows), axis=0) if rows != list(range(len(names))) else stacked
        if direct:
            x = jnp.concatenate([x, jnp.stack(direct)])
        gated = np.asarray([sig == _metrics.AFTER_START for sig, _ in pairs])[:, None]
        if gated.any():
            x = jnp.where(gated, _metrics.after_start(x, sample.t), x)
        return _metrics.update_rows([red for _, red in pairs], partial, x), None

    def bounds(self, partial):
        """The peaks `(delta_fw, beta, x2)` of the samples so far (rad, rad, m)."""
        pairs = self._pairs()
        return tuple(partial[pairs.index(pair)] for pair in BOUND_PAIRS)

    def finish(self, partial, outs, out_last, n, signals):
        if not self.one_array:
            index = {pair: (g, i) for g, group in enumerate(self._groups()) for i, pair in enumerate(group)}
            return {name: _metrics.finish(red, partial[index[self._pair(sig, red)][0]][index[self._pair(sig, red)][1]], n)
                    for name, (sig, red) in self.specs.items()}
        index = {pair: i for i, pair in enumerate(self._pairs())}
        return {name: _metrics.finish(red, partial[index[self._pair(sig, red)]], n)
                for name, (sig, red) in self.specs.items()}

