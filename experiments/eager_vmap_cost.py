"""Cost of eager `jax.vmap(simulate)` against `jax.jit(jax.vmap(simulate))`: 16 scenarios.

    PYTHONPATH=. python experiments/eager_vmap_cost.py

Prints, for t1 = 0.01 s and 10 s, the first call (compilation included) and the median of
repeated calls of each, in milliseconds; and `jax.vmap(jax.jit(f))`, the user's whole function
jitted and then vmapped eagerly: one batched jitted call and nothing else, the floor of any eager
`vmap` of a jitted function under JAX's dispatch.
"""

import statistics
import time

import jax
import jax.numpy as jnp

import jaxsbw


def main(cases=((0.01, 20), (10.0, 5)), n=16):
    """Time each `(t1, repeats)` of `cases` over `n` scenarios; print and return
    `{(t1, label): (first_ms, median_ms)}`."""
    p = jaxsbw.paper_params("dry")
    V = jnp.linspace(8.0, 30.0, n)
    results = {}
    for t1, reps in cases:
        f = lambda v, t1=t1: jaxsbw.simulate(p.replace(V=v), t1=t1).feedback_torque  # noqa: E731
        for label, g in (("eager vmap", jax.vmap(f)), ("jit(vmap)", jax.jit(jax.vmap(f))),
                         ("vmap(jit)", jax.vmap(jax.jit(f)))):
            t0 = time.perf_counter()
            jax.block_until_ready(g(V))
            first = time.perf_counter() - t0
            times = []
            for _ in range(reps):
                t0 = time.perf_counter()
                jax.block_until_ready(g(V))
                times.append(time.perf_counter() - t0)
            results[(t1, label)] = (1e3 * first, 1e3 * statistics.median(times))
            print(f"t1={t1:5} s  {label:10}  first {1e3 * first:8.1f} ms   median {1e3 * statistics.median(times):8.2f} ms")
    return results


if __name__ == "__main__":
    main()
