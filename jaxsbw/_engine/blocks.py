"""The sampled-data loop below the voltage limit as a linear recursion: its transition over one
period (for stability), and the block-start path of large sweeps of the sine input.

While no sample's voltage reaches `v_max` the controller's law is linear, and with the sine
steering and road carried by their oscillators the sampled-data loop is an autonomous linear
recursion on the engine's 18 rows (20 with the tires' relaxation), `zeta_{k+1} = Psi zeta_k`, whose signals are rows
`s_k = C zeta_k`. `Psi` and `C` are taken from the engine itself (its step and its signals,
evaluated on the unit vectors: both are linear there), so this module repeats no model.

Stepping that recursion one sample at a time is what the engine does. Here the state only
advances to the starts of blocks of `BLOCK` samples (`Psi^L`), and the `L` samples of a signal
after a start are the rows of `[C Psi; C Psi^2; ...; C Psi^L]` times that start: the signals
of one reduction are stacked and their product with every block start is reduced at once,
which XLA's CPU backend fuses into one product-reduction near its matrix-product rate, with no
sample stored. Measured on 16,384 scenarios of the sine input below the limit this runs at 1.6x
the engine's rate; a scenario whose voltage reaches the limit is run again by the engine, which
costs about 10% when half of them do (docs/sweeps.md). It compiles in about 1.7 s against the
engine's 1.2 s, so `sweep` takes this path only for large sweeps.
"""

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._model.loop import frictionless_loop
from .._model.params import Params
from .._model.position_controller import next_error_integral
from .._model.road_feel import Eq48RoadFeel
from .._model.tire import tire_model
from . import metrics as _metrics
from .discretisation import discretise
from .exponential import exponential_advance
from .integrator import Exponential
from .loop import Sample
from .sampling import Traces, hold_handwheel, sampled_controller
from .signals import signals_function
from .state import engine_rows, initial_state

BLOCK = 64  # samples per block, L
GROUP = 3  # signals per fused product-reduction
SEGMENT = 256  # blocks per segment at most: bounds memory to chunk x 18 x segment doubles


def applies(params: Params, road_feel) -> bool:
    """Whether the loop is autonomous and linear below the limit: sine steering without a
    fade-in, the linear tire, a road-feel law linear in the signals (Eq. 48; a network would make
    the current nonlinear)."""
    # The fade-in makes the loop time-varying over its first `steer_fade_time` seconds.
    no_fade = not isinstance(params.steer_fade_time, jax.core.Tracer) and bool(np.all(np.asarray(params.steer_fade_time) == 0))
    plain = params.handwheel == "none" and params.friction_law == "none"  # the handwheel side runs in `run`
    return params.steer_input == "sine" and (not tire_model(params.tire).needs_forcing and road_feel.linear_in_signals
                                          and no_fade and plain)


def loop_matrices(params: Params, names=(), road_feel=Eq48RoadFeel()):
    """`Psi` `(B, 18, 18)` of one controller period with the clip removed, and `C` `(B, K, 18)`
    of the signals `names` (`tracking_error` among them), from the engine's own step and signals
    (20 rows with relaxation, `engine_rows`). Needs the sine steering (and a sine or flat road),
    whose inputs live in the state."""
    # No clip (so no anti-windup either, in neither controller), and the sine without its
    # fade-in: the autonomous loop. The handwheel side's driver reads the steering oscillator.
    p = eqx.tree_at(lambda q: (q.v_max, q.fm_v_max, q.steer_fade_time), params,
                    (jnp.full_like(params.v_max, jnp.inf), jnp.full_like(params.fm_v_max, jnp.inf),
                     jnp.zeros_like(params.steer_fade_time)))
    advance = exponential_advance(discretise(p), p, 1)
    signals = signals_function(p, road_feel)
    layout = engine_rows(p)

    def step(z):
        u, ref, _, _, v = sampled_controller(z, 0.0, p, Exponential(), unclipped=True)
        z = advance(z, u, next_error_integral(z[layout["error_integral"]], ref, z[layout["delta_fw"]], p, v))
        # The engine's `period`: the handwheel side's held rows for the next period.
        return hold_handwheel(z, 1.0, p, Traces(), road_feel, oscillator=True)

    def rows(z):
        u, _, delta_sw, w = sampled_controller(z, 0.0, p, Exponential())
        s = _metrics.with_tracking_error(signals(Sample(z[layout.loop], u, delta_sw, w)))
        return jnp.stack([s[name] for name in names]) if names else jnp.zeros((0,) + z.shape[1:])

    batch, n = jnp.shape(p.V)[0], layout.size
    basis = jnp.broadcast_to(jnp.eye(n)[:, :, None], (n, n, batch))  # column j: e_j
    Psi = jax.vmap(step, in_axes=1, out_axes=1)(basis)  # (18 out, 18 in, B)
    C = jax.vmap(rows, in_axes=1, out_axes=1)(basis)  # (K, 18, B)
    return jnp.moveaxis(Psi, -1, 0), jnp.moveaxis(C, -1, 0)


@eqx.filter_jit
def closed_loop_transition(params: Params):
    """The sampled-data loop from one controller sample to the next, below the voltage limits:
    `x_{k+1} = T x_k` for the loop's states (`jaxsbw.state_names`: the 14 of
    `jaxsbw.STATE_NAMES`; 16 with `params.relaxation`, the tires' lag states after `r`; 23 (25)
    with `handwheel="actuator"`, the handwheel side's nine after them) with the driver and road
    inputs at zero and the linear tire.

    With the handwheel side the whole loop is linearised: the road wheel, the handwheel, the
    column and the feedback motor with the ECU's current loop (its voltage limit removed, as
    the road wheel's), coupled through Eq. (48) and, with `driver="torque"` or `"hands"`, through
    the handwheel angle that is the road wheel's reference. Friction is left out (a run's
    friction law is not linearised: `frictionless_loop`, docs/choices.md). The handwheel side's
    held rows are states of the recursion (the driver's rows, zero here, give eigenvalues 0).

    The loop is stable when every eigenvalue of `T` lies inside the unit circle; its spectral
    radius tells how fast the slowest mode decays per period (docs/choices.md).

    **Arguments:** `params`, a [`jaxsbw.Params`][] (one scenario; its inputs, tire and friction
    are not used).

    **Returns:** `T`, `(n, n)` float64, `n` the number of loop states.
    """
    linear = jax.tree.map(lambda x: jnp.asarray(x)[None], _linear_structure(params))
    Psi, _ = loop_matrices(linear)
    # With the inputs at zero the oscillator rows stay zero: the loop's states are the block.
    loop = engine_rows(linear).loop
    return Psi[0, loop, loop]


@eqx.filter_jit
def closed_loop_transitions(params: Params):
    """[`jaxsbw.closed_loop_transition`][] for a batch: `params` with `(B,)` leaves, `(B, n, n)`."""
    linear = _linear_structure(params)
    Psi, _ = loop_matrices(linear)
    loop = engine_rows(linear).loop
    return Psi[:, loop][:, :, loop]


def _linear_structure(params: Params) -> Params:
    return frictionless_loop(params).replace(tire="linear", steer_input="sine")


def _bmm(x, y):
    """`x @ y` per scenario: `x` `(B, m, j)` or `(B, k, m, j)`, `y` `(B, j, i)`."""
    if x.ndim == 3:
        return jnp.einsum("bmj,bji->bmi", x, y)
    return jnp.einsum("bkmj,bji->bkmi", x, y)


def _bmv(x, z):
    return jnp.einsum("bij,bj->bi", x, z)


class _Powers:
    """`base^k` for a batch of matrices, squarings computed once and shared."""

    def __init__(self, base):
        self.squares = [base]  # base^(2^i)

    def square(self, i):
        while len(self.squares) <= i:
            self.squares.append(_bmm(self.squares[-1], self.squares[-1]))
        return self.squares[i]

    def __call__(self, k):
        result, i = None, 0
        while k:
            if k & 1:
                result = self.square(i) if result is None else _bmm(result, self.square(i))
            k >>= 1
            i += 1
        return result


def _doubling_powers(first, powers: _Powers, count):
    """`[first, first base, ..., first base^(count-1)]` as `(B, m, count, 18)` for `first`
    `(B, m, 18)`, by doubling: log2(count) batched products instead of `count` sequential ones."""
    out, i = first[:, :, None], 0
    while out.shape[2] < count:
        take = min(out.shape[2], count - out.shape[2])
        out = jnp.concatenate([out, _bmm(out[:, :, :take], powers.square(i))], axis=2)
        i += 1
    return out


def _power_table(first, powers: _Powers, count):
    """The same stack as `_doubling_powers`, in two levels: `count = n1 n2` is split as
    `first base^(a n2) base^c`; the `n1 x n2` table is then one elementwise product, with no
    concatenation of the large result (XLA fuses a product into a concatenation and runs it
    ~3x slower, measured)."""
    n2 = 1 << max(math.isqrt(count - 1).bit_length(), 0)  # a power of two near sqrt(count)
    n1 = -(-count // n2)
    n = first.shape[-1]
    eye = jnp.broadcast_to(jnp.eye(n, dtype=first.dtype), first.shape[:1] + (n, n))
    low = _doubling_powers(eye, powers, n2)  # (B, 18, n2, 18): base^c
    high = _doubling_powers(first, _Powers(powers(n2)), n1)  # (B, m, n1, 18): first base^(a n2)
    # Written out as a sum of 18 broadcast products, one elementwise fusion: ~2x faster here
    # than XLA CPU's batched dot for these shapes (measured).
    table = sum(high[:, :, :, j, None, None] * low[:, None, None, j] for j in range(n))
    return table.reshape(first.shape[:2] + (n1 * n2, n))[:, :, :count]


def block_metrics(params: Params, n: int, specs: dict, road_feel=Eq48RoadFeel(), start: int = 0):
    """Metrics `name -> (B,)` over the controller samples `start .. start + n - 1` (each an
    output sample) with the road-feel law `road_feel` (linear in the signals, `applies`),
    the peak of the unclipped voltage (V) and the peaks of `delta_fw`, `beta`, `x2` (the
    divergence bounds), all `(B,)`."""
    gated = {k: spec for k, spec in specs.items() if spec[0] == _metrics.AFTER_START}
    if gated:
        # The motor current after the start transient is `motor_current`'s reduction over the
        # samples from the transient's end on: the run is split there (the inputs live in the
        # state, so the state there starts them at the right phase). The long part reduces
        # every metric (the current's peak is one pair more at most, none beside the default
        # `peak_motor_current_incl_start`), the start only the others; they are combined as the
        # running accumulators combine partial results. Needs `2 <= k0 <= n - 2` (`sweep` checks).
        k0 = _metrics.start_sample(float(params.ctrl_period))
        rest = {k: spec for k, spec in specs.items() if k not in gated}
        late_specs = {**rest, **{k: ("motor_current", red) for k, (_, red) in gated.items()}}
        early, v0, bounds0 = block_metrics(params, k0, rest, road_feel, start)
        late, v1, bounds1 = block_metrics(params, n - k0, late_specs, road_feel, start + k0)
        out = {k: late[k] for k in gated}
        for k, (_, red) in rest.items():
            out[k] = _metrics.join(red, early[k], k0, late[k], n - k0)
        return ({k: out[k] for k in specs}, jnp.maximum(v0, v1),
                tuple(jnp.maximum(a, b) for a, b in zip(bounds0, bounds1)))
    checks = {"_voltage": ("motor_voltage", "peak"), "_delta_fw": ("delta_fw", "peak"), "_beta": ("beta", "peak"),
              "_x2": ("x2", "peak")}
    # Below the limit (the only case this path returns) no sample is saturated: that indicator,
    # the one signal here that is not linear in the state, is zero at every sample.
    zero = {k: spec for k, spec in specs.items() if spec[0] == "voltage_saturated"}
    specs_in = {k: spec for k, spec in specs.items() if k not in zero}
    every = {**specs_in, **checks}
    names = tuple(sorted({sig for sig, _ in every.values()}))
    col = {name: i for i, name in enumerate(names)}
    Phi, C = loop_matrices(params, names, road_feel)
    z0 = jnp.moveaxis(initial_state(params), -1, 0)  # (B, 18)
    if start:
        z0 = _bmv(_Powers(Phi)(start), z0)
    B, width = z0.shape
    s0 = jnp.einsum("bkj,bj->bk", C, z0)
    L = min(BLOCK, n - 1)
    q, tail = divmod(n - 1, L)  # full blocks; samples after the last full block
    n_seg = -(-q // SEGMENT)
    per_seg = -(-q // n_seg)  # blocks per segment
    padded = n_seg * per_seg > q
    phi = _Powers(Phi)
    Phi_L = phi(L)

    def table(rows):
        # T[b, k, l] = C[b, rows[k]] Phi^(l+1): signal k, l + 1 samples after a block start.
        return _power_table(_bmm(C[:, rows], Phi), phi, L)  # (B, len(rows), L, 18)

    # The signals of one reduction are stacked, GROUP at a time, into one product of
    # (signals x L) rows: measured faster (L = 64) than one fused product-reduction per signal
    # and than all of a reduction's signals in one.
    pairs = sorted({(sig, red) for sig, red in every.values() if red != "final"})
    by_reduction = {}
    for sig, red in pairs:
        by_reduction.setdefault(red, []).append(sig)
    groups = {(red, i): sigs[i : i + GROUP] for red, sigs in by_reduction.items() for i in range(0, len(sigs), GROUP)}
    tables = {key: table([col[s] for s in sigs]) for key, sigs in groups.items()}
    acc = {(sig, red): _metrics.partial_over(red, s0[:, col[sig]][:, None], 1) for sig, red in pairs}

    def segment(carry, s_index):
        z, acc = carry
        z_next, starts = jax.lax.scan(lambda z, _: (_bmv(Phi_L, z), z), z, None, length=per_seg)
        starts = jnp.transpose(starts, (1, 2, 0))  # (B, 18, blocks)
        # Blocks past the last full one are neutralised in the starts, not by masking the
        # samples: a mask inside the fused product-reduction stops XLA fusing it (2.5x slower,
        # measured). A zero start gives zero samples, which no peak, sum or mean notices; max
        # and min see a copy of the segment's first block instead.
        zeroed = duplicated = starts
        if padded:
            valid = (s_index * per_seg + jnp.arange(per_seg) < q)[None, None]
            zeroed = jnp.where(valid, starts, 0.0)
            duplicated = jnp.where(valid, starts, starts[:, :, :1])
        new = dict(acc)
        for (red, i), sigs in groups.items():
            rows = tables[red, i].reshape(B, len(sigs) * L, width)
            x = jnp.einsum("bmj,bjq->bmq", rows, duplicated if red in ("max", "min") else zeroed)
            lanes = _metrics.partial_over(red, x, 2).reshape(B, len(sigs), L)  # over the blocks
            part = _metrics.fold(red, lanes, 2)  # over the lanes
            for k, sig in enumerate(sigs):
                new[(sig, red)] = _metrics.combine(red, acc[(sig, red)], part[:, k])
        return (z_next, new), None

    (_, acc), _ = jax.lax.scan(segment, (z0, acc), jnp.arange(n_seg))
    if tail:
        z_tail = _bmv(phi(q * L), z0)  # the state at the last full block's end
        for (red, i), sigs in groups.items():
            x_tail = jnp.einsum("bklj,bj->bkl", tables[red, i][:, :, :tail], z_tail)
            for k, sig in enumerate(sigs):
                acc[(sig, red)] = _metrics.combine(red, acc[(sig, red)], _metrics.partial_over(red, x_tail[:, k], 1))
    last = jnp.einsum("bkj,bj->bk", C, _bmv(phi(n - 1), z0))
    out = {key: (last[:, col[sig]] if red == "final" else _metrics.finish(red, acc[(sig, red)], n))
           for key, (sig, red) in every.items()}
    out.update({k: jnp.zeros(B) for k in zero})
    return {k: out[k] for k in specs}, out["_voltage"], (out["_delta_fw"], out["_beta"], out["_x2"])
