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
from collections.abc import Callable
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.custom_derivatives import SymbolicZero

# Perturbed leaves up to which one forward pass with that many tangents beats reverse mode
# (docs/engine.md).
MAX_JACOBIAN_COLUMNS = 16


def per_scenario_jvp(fn, leaves, extra=(), program=None):
    """`fn(*leaves, *extra)`, differentiated by forward-mode Jacobians of the perturbed leaves.

    Every leaf is `(B,)`, one value per scenario; every output has the scenarios on its last
    axis, `(..., B)`, and output `[..., b]` depends on scenario `b`'s inputs only. Outputs
    must be float arrays. `extra` are arrays of any shape `(..., B)` (sampled input traces):
    with one of them perturbed there are too many columns for forward mode, and the rule
    is JAX's own `jvp` (reverse mode through `checkpointed_scan`).

    `program`: `fn` as a `ScanProgram` (`program.run` is `fn`). With more than
    `MAX_JACOBIAN_COLUMNS` perturbed leaves (and no trace perturbed) the rule is then the
    program's `adjoint_jvp`, whose transpose is the discrete adjoint of the loop.
    """
    for leaf in leaves:
        if jnp.ndim(leaf) != 1:
            raise ValueError(f"per_scenario_jvp takes leaves of shape (B,), got {jnp.shape(leaf)}")
    return _jvp_rule_call(fn, len(leaves), program, *leaves, *extra)


@functools.partial(jax.custom_jvp, nondiff_argnums=(0, 1, 2))
def _jvp_rule_call(fn, n_leaves, program, *leaves):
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


def _jvp_rule(fn, n_leaves, program, primals, tangents):
    perturbed = [i for i, t in enumerate(tangents) if not isinstance(t, SymbolicZero)]
    if not perturbed:
        out = fn(*primals)
        return batch_first(out), jax.tree.map(jnp.zeros_like, out)
    if len(perturbed) > MAX_JACOBIAN_COLUMNS or max(perturbed) >= n_leaves:
        dense = tuple(jnp.zeros_like(p) if isinstance(t, SymbolicZero) else t for p, t in zip(primals, tangents))
        if program is not None and max(perturbed) < n_leaves:
            out, dots = adjoint_jvp(program, primals, dense)
        else:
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


class ScanProgram(NamedTuple):
    """A time loop in four parts, so that its derivative rules can see its structure:
    `run(*leaves) = finish(scan(body, init(consts)), consts)` with `consts = setup(*leaves)`.

    - `setup(*leaves) -> consts`: everything the loop reads that depends on the inputs (the
      parameters, the discretisation's matrices), computed once;
    - `init(consts) -> carry`; `body(carry, i, consts) -> (carry, out)` for `i` in
      `range(length)`; `finish(carry, outs, consts) -> outputs`.

    The body must read the inputs only through `consts`: `adjoint_jvp` differentiates it
    with respect to them at every step at once.
    """

    setup: Callable
    init: Callable
    body: Callable
    finish: Callable
    length: int
    progress: bool = False

    def run(self, *leaves):
        consts = self.setup(*leaves)
        carry, outs = checkpointed_scan(lambda c, i: self.body(c, i, consts), self.init(consts), self.length,
                                        progress=self.progress)
        return self.finish(carry, outs, consts)


# Steps times scenarios of one segment of the adjoint: enough lanes that the segment's
# parameter derivatives run as large vectorised kernels (docs/engine.md).
ADJOINT_SEGMENT_LANES = 4096
# Up to this size of all the carries together the adjoint's forward pass keeps every carry
# rather than recomputing them segment by segment.
ADJOINT_STORE_BYTES = 16 * 2**20


def _is_float(x):
    return eqx.is_array(x) and jnp.issubdtype(x.dtype, jnp.inexact)


def _floats(tree):
    """The float leaves of `tree`, `None` in place of the others (integer, bool, float0)."""
    return eqx.filter(tree, _is_float)


def _tangent_like(primal, float_tangent):
    """A tangent of `primal`: `float_tangent`'s leaves, float0 zeros for the non-float leaves."""
    return jax.tree.map(lambda x, t: t if _is_float(x) else np.zeros(jnp.shape(x), jax.dtypes.float0),
                        primal, float_tangent)


def _add(a, b):
    return jax.tree.map(lambda x, y: x + y, a, b)


def _rows(tree, leading=1):
    """The array leaves of `tree` (each `(*lead, ..., B)`, `leading` axes first) as one array of
    rows `(*lead, rows, B)`, and the inverse for trees with the same leading axes."""
    leaves, treedef = jax.tree.flatten(tree)
    lead = leaves[0].shape[:leading]
    shapes = [x.shape[leading:-1] for x in leaves]
    rows = jnp.concatenate([x.reshape(lead + (-1, x.shape[-1])) for x in leaves], axis=leading)

    def unravel(r):
        out, start = [], 0
        for shape in shapes:
            size = int(np.prod(shape, dtype=int))
            out.append(r[..., start : start + size, :].reshape(r.shape[:-2] + shape + r.shape[-1:]))
            start += size
        return jax.tree.unflatten(treedef, out)

    return rows, unravel


def _unrows(r, like):
    """`r` `(rows, B)` as a tree shaped as `like` (no leading axes)."""
    return _rows(like, leading=0)[1](r)


def adjoint_segment(length: int, batch: int) -> int:
    """Steps per segment of `adjoint_jvp`: about `ADJOINT_SEGMENT_LANES / batch`, at least
    `sqrt(length)`, a divisor of `length` where one is near."""
    target = max(math.isqrt(length), ADJOINT_SEGMENT_LANES // max(batch, 1), 1)
    if target >= length:
        return length
    # The divisor of `length` nearest below the target, unless that is far below it.
    best = max(d for d in range(1, target + 1) if length % d == 0)
    return best if best * 2 >= target else target


def adjoint_jvp(program: ScanProgram, primals, tangents, every: int | None = None):
    """`jax.jvp(program.run, primals, tangents)`, written so that its transpose (what
    `jax.grad` runs) is the discrete adjoint of the loop at a few forward runs' cost.

    The loop is `c_{i+1} = body(c_i, i, q)` with `q = setup(theta)`. Its tangent is the
    recursion `dc_{i+1} = J_i dc_i + w_i`, `J_i` the body's Jacobian in the carry at `c_i`
    (for the exact linear-tire loop the transition with the saturation mask) and
    `w_i = d body / d q (c_i) dq` its derivative in the constants. Written that way, the
    transpose is a backward scan of `J_i^T` alone (the adjoint `lambda_i`), and everything the
    parameters add, `sum_i (d body / d q (c_i))^T lambda_{i+1}` (for the matrices the sum of
    `lambda_{i+1} c_i^T`), is computed for all the steps of a segment at once, as large
    vectorised products, then taken to the parameters by one derivative of `setup` (the
    discretisation's matrix exponential). Reverse mode through the loop itself would instead
    accumulate the constants' cotangents step by step (many small kernels a step).

    Memory stays bounded: the forward pass keeps the carry at the start of every segment of
    `every` steps (`adjoint_segment`), and the transpose recomputes one segment's carries at a
    time (`jax.checkpoint`).
    """
    consts, consts_dot = jax.jvp(program.setup, primals, tangents)
    carry0, carry0_dot = jax.jvp(program.init, (consts,), (consts_dot,))
    length = program.length
    if length == 0:
        return jax.jvp(program.finish, (carry0, None, consts), (carry0_dot, None, consts_dot))
    batch = max((int(np.prod(jnp.shape(x)[-1:])) for x in jax.tree.leaves(carry0)), default=1)
    every = min(length, every or adjoint_segment(length, batch))
    n_seg, tail = divmod(length, every)
    body = program.body

    # The forward pass, keeping each segment's first carry, or every carry where they fit in
    # `ADJOINT_STORE_BYTES` (then the transpose need not recompute them: one forward run less).
    carry_bytes = sum(x.size * x.dtype.itemsize for x in jax.tree.leaves(carry0))
    store = length * carry_bytes <= ADJOINT_STORE_BYTES

    def step(c, j):
        c_next, y = body(c, j, consts)
        return c_next, (y, c) if store else y

    def segment(c, s):
        if program.progress:
            jax.debug.callback(_Progress(length), s * every)
        c_next, ys = jax.lax.scan(step, c, s * every + jnp.arange(every))
        return c_next, (ys, c)

    carry, (ys, starts) = jax.lax.scan(segment, carry0, jnp.arange(n_seg))
    tail_start = carry
    if tail:
        carry, ys_tail = jax.lax.scan(step, carry, n_seg * every + jnp.arange(tail))
    if store:
        (outs, stored), (outs_tail, stored_tail) = ys, ys_tail if tail else (None, None)
    else:
        outs, outs_tail, stored, stored_tail = ys, ys_tail if tail else None, starts, tail_start
    outs = jax.tree.map(lambda y: y.reshape((n_seg * every,) + y.shape[2:]), outs)
    if tail:
        outs = jax.tree.map(lambda a, b: jnp.concatenate([a, b]), outs, outs_tail)

    q_dot = _floats(consts_dot)

    def tangent_segment(steps):
        @jax.checkpoint
        def run_segment(cs, c_dot, first, consts, q_dot):
            i = first + jnp.arange(steps)
            full_q_dot = _tangent_like(consts, q_dot)
            if not store:  # this segment's carries, recomputed from its first
                _, cs = jax.lax.scan(lambda c, j: (body(c, j, consts)[0], c), cs, i)

            def forcing(c, j):  # w_i: the derivative in the constants at a fixed carry
                _, (cd, yd) = jax.jvp(lambda q: body(c, j, q), (consts,), (full_q_dot,))
                return _floats(cd), yd

            w_c, w_y = jax.vmap(forcing)(cs, i)

            # The recursion's matrices J_i, one column per row of the carry's float leaves,
            # for all the steps at once; then the sequential part is one small matrix-vector
            # product a step (and its transpose one more), the rest time-parallel.
            fixed = eqx.filter(cs, _is_float, inverse=True)
            xs, unravel = _rows(_floats(cs))
            n_c = xs.shape[1]

            def next_rows(x, c_fixed, j):
                c_next, _ = body(eqx.combine(unravel(x), c_fixed), j, consts)
                return _rows(_floats(c_next), leading=0)[0]

            basis = jnp.broadcast_to(jnp.eye(n_c)[:, :, None], (n_c,) + xs.shape[1:])

            def jacobian(x, c_fixed, j):  # (n_c, n_c, B): column k is the tangent of row k
                cols = jax.vmap(lambda e: jax.jvp(lambda x: next_rows(x, c_fixed, j), (x,), (e,))[1])(basis)
                return jnp.moveaxis(cols, 0, 1)

            J = jax.vmap(jacobian)(xs, fixed, i)
            w = _rows(w_c)[0]

            def linear(dx, xs):  # dx_{i+1} = J_i dx_i + w_i
                # One product and reduction over whole arrays, not a sum over column slices:
                # each slice of J_i would be a residual and a reduction a step in the transpose
                # (measured: loops of 18-20 kernels a step); `einsum` ran 1.2x slower than this.
                J_i, w_i = xs
                return w_i + jnp.sum(J_i * dx[None], axis=1), dx

            dx0 = _rows(c_dot, leading=0)[0]
            dx_end, dxs = jax.lax.scan(linear, dx0, (J, w))

            def out_tangent(c, j, dx, wy):  # the output's tangent from the carry's
                c_fixed = eqx.filter(c, _is_float, inverse=True)
                _, yd = jax.jvp(lambda cf: body(eqx.combine(cf, c_fixed), j, consts)[1], (_floats(c),),
                                (unravel_one(dx, c),))
                return _add(yd, wy)

            def unravel_one(dx, c):
                return _unrows(dx, _floats(c))

            y_dot = jax.vmap(out_tangent)(cs, i, dxs, w_y)
            return _unrows(dx_end, c_dot), y_dot

        return run_segment

    c_dot = _floats(carry0_dot)
    main = tangent_segment(every)
    c_dot, outs_dot = jax.lax.scan(lambda cd, xs: main(xs[0], cd, xs[1] * every, consts, q_dot), c_dot,
                                   (stored, jnp.arange(n_seg)))
    outs_dot = jax.tree.map(lambda y: y.reshape((n_seg * every,) + y.shape[2:]), outs_dot)
    if tail:
        c_dot, tail_dot = tangent_segment(tail)(stored_tail, c_dot, n_seg * every, consts, q_dot)
        outs_dot = jax.tree.map(lambda a, b: jnp.concatenate([a, b]), outs_dot, tail_dot)
    return jax.jvp(program.finish, (carry, outs, consts),
                   (_tangent_like(carry, c_dot), outs_dot, consts_dot))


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
