"""Matrix exponentials for the engine's discretisation: batched, balanced, differentiable.

One call per batch of scenarios, `(B, n, n) -> (B, n, n)`. Two measured reasons not to use
`jax.scipy.linalg.expm` under `vmap`: it evaluates every Pade degree's branch and all of
its squarings for every scenario (a batched condition becomes a select), and on this
project's jax/jaxlib 0.10 CPU build a jitted `vmap` holding two independent
`jax.scipy.linalg.expm` calls never returns (every thread waits; docs/engine.md). The engine
therefore makes exactly one exponential per batch, of one block-diagonal matrix.
"""

import math

import jax
import jax.numpy as jnp

# Taylor polynomial of degree 16 on A / 2^s with ||A / 2^s||_1 <= 0.82, then s squarings: the
# truncation error ||X||^17 / 17! is below 2^-53 there. Scenario b takes its own s_b; the
# squarings run a fixed MAX_SQUARINGS times, masked per scenario, so the function has no data
# dependent loop and both forward and reverse mode differentiate it.
_TAYLOR_THETA = 0.82
_TAYLOR_COEFFICIENTS = [1.0 / math.factorial(k) for k in range(17)]
MAX_SQUARINGS = 20  # ||A||_1 up to 0.82 * 2^20 ~ 8.6e5; beyond it the result is nan


def _bmm(x, y):
    return jnp.einsum("bij,bjk->bik", x, y)


def taylor_expm(A):
    """`expm(A)` for a batch `A` `(B, n, n)` of matrices (a nan matrix if `||A||_1 > 8.6e5`)."""
    norm = jnp.max(jnp.sum(jnp.abs(A), axis=-2), axis=-1)  # 1-norm per scenario
    s = jax.lax.stop_gradient(jnp.maximum(0.0, jnp.ceil(jnp.log2(norm / _TAYLOR_THETA))))
    too_large = ~(s <= MAX_SQUARINGS)  # also for a non-finite norm
    s = jnp.where(too_large, 0.0, s)
    X = A * jnp.exp2(-s)[:, None, None]
    c = _TAYLOR_COEFFICIENTS
    eye = jnp.eye(A.shape[-1], dtype=A.dtype)
    X2 = _bmm(X, X)
    X3 = _bmm(X2, X)
    X4 = _bmm(X2, X2)

    def block(i):  # c_{4i} I + c_{4i+1} X + c_{4i+2} X^2 + c_{4i+3} X^3
        return c[4 * i] * eye + c[4 * i + 1] * X + c[4 * i + 2] * X2 + c[4 * i + 3] * X3

    R = block(3) + c[16] * X4  # Paterson-Stockmeyer: Horner in X^4
    for i in (2, 1, 0):
        R = block(i) + _bmm(X4, R)

    def square(R, i):
        return jnp.where((i < s)[:, None, None], _bmm(R, R), R), None

    R, _ = jax.lax.scan(square, R, jnp.arange(MAX_SQUARINGS, dtype=A.dtype))
    return jnp.where(too_large[:, None, None], jnp.nan, R)


def balance(M, iterations: int = 8):
    """Osborne's diagonal balancing of one matrix `(n, n)`, in powers of two (so exact):
    `d` with `diag(1/d) M diag(d)` of near-equal row and column norms."""
    off = M * (1 - jnp.eye(M.shape[0], dtype=M.dtype))

    def sweep(_, d):
        B = off * (1 / d)[:, None] * d[None, :]
        c = jnp.sqrt(jnp.sum(B * B, axis=0))
        r = jnp.sqrt(jnp.sum(B * B, axis=1))
        f = jnp.where((c > 0) & (r > 0), jnp.sqrt(r / jnp.where(c > 0, c, 1.0)), 1.0)
        return d * jnp.exp2(jnp.round(jnp.log2(f)))

    # A loop rather than unrolled sweeps: the same result, half the compile time (measured).
    d = jax.lax.fori_loop(0, iterations, sweep, jnp.ones(M.shape[0], dtype=M.dtype))
    return jax.lax.stop_gradient(d)


def balanced_expm(M):
    """`expm(M)` for a batch `(B, n, n)`, balanced first.

    The loop's states span about ten decades of scale (a flux linkage beside momenta), and a
    scaling-and-squaring exponential is accurate relative to the norm of the matrix it is
    given. The scales come from the units of the states, which every scenario shares, so one
    balancing from the largest magnitude of each entry serves the whole batch.
    """
    # A non-finite scenario must not spoil the scaling of the others.
    d = balance(jnp.max(jnp.where(jnp.isfinite(M), jnp.abs(M), 0.0), axis=0))
    return d[:, None] * taylor_expm(M * (1 / d)[:, None] * d[None, :]) / d[None, :]
