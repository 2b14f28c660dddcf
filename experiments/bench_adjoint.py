"""The gradient in every float leaf of `Params` against one forward run, and the adjoint's choices.

`eqx.filter_grad` of the mean square feedback torque of a `simulate` at 18 m/s takes the
engine's discrete adjoint (`jaxsbw/_engine/autodiff.py`, docs/engine.md). This script times the
forward run and the gradient alternately (the best of `--repeats` each, so that the machine's
drift hits both alike), for the adjoint's settings given:

    .venv/bin/python experiments/bench_adjoint.py                   # 10 s, the defaults
    .venv/bin/python experiments/bench_adjoint.py --lanes 1024,4096,16384
    .venv/bin/python experiments/bench_adjoint.py --store-bytes 0   # recompute every segment
    .venv/bin/python experiments/bench_adjoint.py --jvp             # also jax.jvp in every leaf

`--jvp` also times `jax.jvp` with a tangent in every leaf: the same rule run forwards (the
forward pass keeping the carries, the segments' vectorised passes, the tangent recursion), without
the transpose; the gradient minus it is what the transpose adds.

Each setting is compiled in a fresh process state (`jax.clear_caches`), so the ratios of one
run share the machine's load; the load average is printed with them.
"""

import argparse
import json
import os
import time

import equinox as eqx
import jax
import jax.numpy as jnp

import jaxsbw
from jaxsbw._engine import autodiff


def _best(fns, repeats):
    best = {k: float("inf") for k in fns}
    for _ in range(repeats):
        for k, fn in fns.items():
            start = time.perf_counter()
            jax.block_until_ready(fn())
            best[k] = min(best[k], time.perf_counter() - start)
    return best


def loss_of(t1):
    """`(loss, leaves)`: the mean square feedback torque of a `t1`-s `simulate` at 18 m/s as a
    function of every float leaf of `Params`, and those leaves' values (experiments/adjoint_memory.py
    measures the same loss, so that its programs are these)."""
    p0 = jaxsbw.paper_params("dry", V=18.0)
    dyn, static = eqx.partition(p0, eqx.is_inexact_array)

    def loss(d):
        return jnp.mean(jaxsbw.simulate(eqx.combine(d, static), t1=t1).feedback_torque ** 2)

    return loss, dyn


def main(*, t1=10.0, lanes=(autodiff.ADJOINT_SEGMENT_LANES,), store_bytes=autodiff.ADJOINT_STORE_BYTES, repeats=5,
         jvp=False, memory=False):
    """Time each setting; print and return the rows. `memory`: also XLA's planned bytes of the
    two programs timed (`memory_analysis`, of the executables already compiled: nothing more is
    compiled), as `forward_bytes` and `grad_bytes` (temporaries, outputs, arguments)."""
    loss, dyn = loss_of(t1)

    rows = {}
    saved = autodiff.ADJOINT_SEGMENT_LANES, autodiff.ADJOINT_STORE_BYTES
    try:
        for lane in lanes:
            autodiff.ADJOINT_SEGMENT_LANES, autodiff.ADJOINT_STORE_BYTES = lane, store_bytes
            jax.clear_caches()  # the engine's compiled programs hold the settings
            forward, grad = jax.jit(loss), jax.jit(jax.grad(loss))
            start = time.perf_counter()
            jax.block_until_ready(grad(dyn))
            compile_s = time.perf_counter() - start
            jax.block_until_ready(forward(dyn))
            fns = {"forward": lambda: forward(dyn), "grad": lambda: grad(dyn)}
            if jvp:
                ones = jax.tree.map(jnp.ones_like, dyn)
                tangent = jax.jit(lambda d: jax.jvp(loss, (d,), (ones,)))
                jax.block_until_ready(tangent(dyn))
                fns["jvp"] = lambda: tangent(dyn)
            best = _best(fns, repeats)
            rows[lane] = dict(forward_ms=best["forward"] * 1e3, grad_ms=best["grad"] * 1e3,
                              grad_over_forward=best["grad"] / best["forward"], grad_first_call_s=compile_s,
                              leaves=len(jax.tree.leaves(dyn)))
            if jvp:
                rows[lane].update(jvp_ms=best["jvp"] * 1e3, jvp_over_forward=best["jvp"] / best["forward"])
            if memory:
                for name, fn in (("forward", forward), ("grad", grad)):
                    m = fn.lower(dyn).compile().memory_analysis()
                    rows[lane][f"{name}_bytes"] = dict(temp=m.temp_size_in_bytes, output=m.output_size_in_bytes,
                                                       argument=m.argument_size_in_bytes)
    finally:
        autodiff.ADJOINT_SEGMENT_LANES, autodiff.ADJOINT_STORE_BYTES = saved
    out = dict(t1=t1, store_bytes=store_bytes, rows=rows, load_average=os.getloadavg())
    print(json.dumps(out, indent=1))
    return out


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--t1", type=float, default=10.0)
    ap.add_argument("--lanes", default=str(autodiff.ADJOINT_SEGMENT_LANES),
                    help="comma-separated steps x scenarios per adjoint segment")
    ap.add_argument("--store-bytes", type=int, default=autodiff.ADJOINT_STORE_BYTES)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--jvp", action="store_true", help="also time jax.jvp with a tangent in every leaf")
    a = ap.parse_args()
    main(t1=a.t1, lanes=tuple(int(x) for x in a.lanes.split(",")), store_bytes=a.store_bytes, repeats=a.repeats,
         jvp=a.jvp)
