"""Derivatives through the engine's time loop: forward-mode Jacobians, checkpointed scans.

Reverse mode through a `lax.scan` of ten thousand small steps is slow on XLA's CPU runtime:
the transposed step is some eighty small kernels, dispatched one by one to a thread pool, and
it cost 12-50x the forward run (measured, docs/engine.md). Forward mode costs little: the
tangents ride in the same fused loops as the values (one tangent about 1.3x the forward run).
Almost every derivative users take here is with respect to a few parameters (a gain, a
stiffness, the scale factors a, b, c), and each scenario's outputs depend only on that
scenario's parameters. So `per_scenario_jvp` gives a function a JVP rule that, for the few
parameter leaves actually being differentiated (`symbolic_zeros`), computes the Jacobian
columns in one forward-mode pass and returns `J t`. JAX transposes `J t` for `jax.grad`, so
reverse mode costs the same forward pass, and forward mode (`jax.jvp`, `jax.jacfwd`) keeps
working. With more than `MAX_JACOBIAN_COLUMNS` perturbed leaves the rule falls back to plain
`jax.jvp` of the function (JAX's own reverse mode, through `checkpointed_scan`).
"""

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
from jax.custom_derivatives import SymbolicZero

# Perturbed leaves up to which one forward pass with that many tangents beats reverse mode
# (docs/engine.md).
MAX_JACOBIAN_COLUMNS = 16


def per_scenario_jvp(fn, leaves, extra=()):
    """`fn(*leaves, *extra)`, differentiated by forward-mode Jacobians of the perturbed leaves.

    Every leaf is `(B,)`, one value per scenario; every output has the scenarios on its last
    axis, `(..., B)`, and output `[..., b]` depends on scenario `b`'s inputs only. Outputs
    must be float arrays. `extra` are arrays of any shape `(..., B)` (sampled input traces):
    with one of them perturbed there are too many columns for forward mode, and the rule
    is JAX's own `jvp` (reverse mode through `checkpointed_scan`).
    """
    for leaf in leaves:
        if jnp.ndim(leaf) != 1:
            raise ValueError(f"per_scenario_jvp takes leaves of shape (B,), got {jnp.shape(leaf)}")
    return _jvp_rule_call(fn, len(leaves), *leaves, *extra)


@functools.partial(jax.custom_jvp, nondiff_argnums=(0, 1))
def _jvp_rule_call(fn, n_leaves, *leaves):
    return batch_first(fn(*leaves))


# Under `jax.vmap`, JAX batches a `custom_jvp` function twice, its primal function and its rule,
# and gives the outputs the batch axes of the first while the rule's come where its own
# operations put them (the forward-mode pass inside the rule moves them). Both pass their
# outputs through `batch_first`, which puts the batch axis of every output first, so the two
# agree whatever mix of batched and shared leaves, tangents and traces comes in.


@jax.custom_batching.custom_vmap
def _batch_first(outs):
    return outs


@_batch_first.def_vmap
def _batch_first_rule(axis_size, in_batched, outs):
    # custom_vmap has moved every batched axis to the front already; broadcast the others.
    (batched,) = in_batched
    outs = jax.tree.map(lambda x, b: x if b else jnp.broadcast_to(x, (axis_size,) + jnp.shape(x)), outs, batched)
    return outs, jax.tree.map(lambda _: True, outs)


@jax.custom_jvp
def batch_first(outs):
    """The identity; under `jax.vmap` every output leaf is batched along its first axis."""
    return _batch_first(outs)


@batch_first.defjvp
def _batch_first_jvp(primals, tangents):
    # The identity's tangent is the tangent: no custom_vmap on the tangent path, so that it
    # stays linear and `jax.grad` can transpose it.
    (outs,), (dots,) = primals, tangents
    return batch_first(outs), dots


def _jvp_rule(fn, n_leaves, primals, tangents):
    perturbed = [i for i, t in enumerate(tangents) if not isinstance(t, SymbolicZero)]
    if not perturbed:
        out = fn(*primals)
        return batch_first(out), jax.tree.map(jnp.zeros_like, out)
    if len(perturbed) > MAX_JACOBIAN_COLUMNS or max(perturbed) >= n_leaves:
        dense = tuple(jnp.zeros_like(p) if isinstance(t, SymbolicZero) else t for p, t in zip(primals, tangents))
        out, dots = jax.jvp(fn, primals, dense)
        return batch_first(out), dots
    # One tangent per perturbed leaf, equal to one in every scenario: scenario b's outputs then
    # carry d(output_b)/d(leaf_b), the Jacobian column of that leaf for every scenario at once.
    basis = [
        tuple(jnp.ones_like(p) if j == i else jnp.zeros_like(p) for j, p in enumerate(primals)) for i in perturbed
    ]
    basis = jax.tree.map(lambda *xs: jnp.stack(xs), *basis)
    out, columns = jax.vmap(lambda t: jax.jvp(fn, primals, t), out_axes=(None, 0))(basis)

    def contract(column):  # column (P, ..., B): the sum over leaves of column * tangent (B,)
        return sum(column[k] * tangents[i] for k, i in enumerate(perturbed))

    return batch_first(out), jax.tree.map(contract, columns)


_jvp_rule_call.defjvp(_jvp_rule, symbolic_zeros=True)


def checkpointed_scan(body, carry, length: int, every: int | None = None, progress: bool = False):
    """`lax.scan(body, carry, arange(length))` in segments of `every` iterations (default about
    sqrt(length)), each under `jax.checkpoint`: reverse mode keeps one carry per segment and
    one segment's residuals (about `2 sqrt(length)` carries instead of `length`) for one more
    forward pass."""
    if length == 0:
        return carry, None
    if every is None:
        # The divisor of `length` nearest below sqrt(length), so that no tail loop (a third
        # compiled copy of the body) is needed; a tail only if that divisor is too small.
        root = max(1, math.isqrt(length))
        every = max(d for d in range(1, root + 1) if length % d == 0)
        if every < root // 4:
            every = root
    every = min(length, every)
    n_seg, tail = divmod(length, every)
    report = _Progress(length)

    @jax.checkpoint
    def segment(carry, s):
        if progress:
            jax.debug.callback(report, s * every)
        return jax.lax.scan(lambda c, j: body(c, s * every + j), carry, jnp.arange(every))

    carry, ys = jax.lax.scan(segment, carry, jnp.arange(n_seg))
    ys = jax.tree.map(lambda y: y.reshape((n_seg * every,) + y.shape[2:]), ys)
    if tail:
        carry, ys_tail = jax.lax.scan(lambda c, j: body(c, n_seg * every + j), carry, jnp.arange(tail))
        ys = jax.tree.map(lambda a, b: jnp.concatenate([a, b]), ys, ys_tail)
    return carry, ys


class _Progress:
    """Prints the share of the samples done, at every tenth."""

    def __init__(self, length: int):
        self.length, self.tenths = length, -1

    def __call__(self, i):
        i = float(np.asarray(i))
        tenths = int(10 * i / self.length)
        if i == 0:  # a new run of the same compiled function
            self.tenths = -1
        if tenths > self.tenths:
            self.tenths = tenths
            print(f"jaxsbw: {10 * tenths:3d}% of the samples", flush=True)
