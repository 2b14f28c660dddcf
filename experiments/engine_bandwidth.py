"""What bounds a step of the sweep's loop on this CPU: the bytes it streams per scenario-step,
and the kernels XLA's runtime dispatches per step.

    .venv/bin/python experiments/engine_bandwidth.py [--repeats 5]

1. **The bare product**: a `fori_loop` of 10,000 steps doing only the steering block's
   `(9, 10, B)` matrix-vector product (the engine's layout: scenarios on the last axis, a sum
   over columns), for B from 8 to 256: ns per scenario-step and the bytes of the matrix read a
   nanosecond. Each scenario's matrix is 720 bytes; 32 scenarios' fit this CPU's 32 kB L1 cache,
   128 scenarios' (92 kB) only its L2.
2. **The dispatch threshold**: a loop updating k arrays of `(9, 128)` (2k + 1 kernels an
   iteration: a fusion and a copy each, and the counter) for k = 3, 4: XLA's CPU runtime runs a
   body of at most 8 kernels in sequence on the calling thread, a larger one through its
   thread pool.
3. **The sweep's step**: the bytes each kernel of the compiled time loop reads (its operands,
   whole: an upper bound where a kernel reads only some rows) and writes, per scenario, for
   `sweep`'s linear-tire chunk (128 scenarios) and brush-tire chunk (32 scenarios).
"""

import argparse
import re
import time

import jax
import jax.numpy as jnp
import numpy as np

import jaxsbw
from jaxsbw._engine.metrics import metric_specs
from jaxsbw._engine.sampling import Traces, fades_in
from jaxsbw._simulation import sweep as _sweep
from jaxsbw._simulation.scenarios import batched_params

STEPS = 10_000


def _best(fns, args, repeats):
    """Best wall time of each function, the calls taken in turn."""
    for f in fns.values():
        jax.block_until_ready(f(*args))
    best = {k: np.inf for k in fns}
    for _ in range(repeats):
        for k, f in fns.items():
            start = time.perf_counter()
            jax.block_until_ready(f(*args))
            best[k] = min(best[k], time.perf_counter() - start)
    return best


def bare_product(lanes=(8, 16, 32, 64, 128, 256), repeats=5):
    rng = np.random.default_rng(0)
    out = {}
    for B in lanes:
        A = jnp.asarray(rng.normal(size=(9, 10, B)) * 0.1)

        def loop(y, u, A=A):
            def body(_, c):
                y, u = c
                new = A[:, 9] * u
                for j in range(9):
                    new = new + A[:, j] * y[j]
                return new, u

            return jax.lax.fori_loop(0, STEPS, body, (y, u))

        y0, u0 = jnp.asarray(rng.normal(size=(9, B))), jnp.asarray(rng.normal(size=B))
        t = _best({B: jax.jit(loop)}, (y0, u0), repeats)[B] / STEPS
        out[B] = dict(us_a_step=t * 1e6, ns_a_scenario_step=t / B * 1e9, matrix_bytes_a_ns=720 * B / (t * 1e9))
        print(f"bare 9 x 10 product, {B:3d} scenarios: {t * 1e6:.2f} us a step, {t / B * 1e9:.1f} ns a "
              f"scenario-step, {720 * B / (t * 1e9):.0f} bytes of matrix a ns")
    return out


def dispatch(repeats=5, B=128):
    rng = np.random.default_rng(1)
    xs = tuple(jnp.asarray(rng.normal(size=(9, B))) for _ in range(4))

    def make(k):
        def loop(*xs):
            def body(_, c):
                return tuple(jax.lax.optimization_barrier(x * 0.999 + c[(j + 1) % k] * 0.001) for j, x in enumerate(c))

            return jax.lax.fori_loop(0, STEPS, body, xs)

        return jax.jit(loop)

    out = {}
    for k in (3, 4):
        t = _best({k: make(k)}, xs[:k], repeats)[k] / STEPS
        out[2 * k + 1] = t * 1e6
        print(f"{k} arrays of (9, {B}) updated ({2 * k + 1} kernels an iteration): {t * 1e6:.2f} us an iteration")
    return out


def _size(shape: str) -> int:
    m = re.match(r"(f64|s64|s32|pred)\[([\d,]*)\]", shape)
    if not m:
        return 0
    n = int(np.prod([int(d) for d in m.group(2).split(",") if d], dtype=np.int64))
    return n * {"f64": 8, "s64": 8, "s32": 4, "pred": 1}[m.group(1)]


def step_bytes(text: str, lanes: int):
    """`(kernels, bytes read, bytes written)` per scenario of the `while` body that updates the
    engine's state `(18, lanes)`."""
    blocks, current = {}, None
    for line in text.splitlines():
        m = re.match(r"^(ENTRY )?(%[\w.\-]+) .*\{\s*$", line)
        if m:
            current = m.group(2)
            blocks[current] = []
        elif line.startswith("}"):
            current = None
        elif current:
            blocks[current].append(line)
    for name, lines in blocks.items():
        if name.startswith("%main") or "ENTRY" in name:
            continue
        if not any(f"= f64[18,{lanes}]" in x and " fusion(" in x for x in lines):
            continue
        if not any("get-tuple-element" in x for x in lines):
            continue
        shapes = {m.group(1): m.group(2) for m in (re.match(r"\s*(?:ROOT )?(%[\w.\-]+) = (\S+)", x) for x in lines) if m}
        kernels, read, written = 0, 0, 0
        for x in lines:
            m = re.match(r"\s*(%[\w.\-]+) = (\S+) (fusion|copy)\((.*?)\)(, kind|, metadata|$)", x)
            if m:
                kernels += 1
                read += sum(_size(shapes.get(o.strip(), "")) for o in m.group(4).split(","))
                written += _size(m.group(2))
        return kernels, read / lanes, written / lanes
    raise RuntimeError("no time loop found")


def sweep_steps():
    out = {}
    for tire, lanes, n in (("linear", 128, 10001), ("brush", 32, 5001)):
        base = (jaxsbw.paper_params("dry") if tire == "linear"
                else jaxsbw.paper_params("dry", tire="brush", steer_input="step", steer_t0=0.5))
        params = jax.tree.map(np.asarray, batched_params(base, {"V": np.linspace(8.0, 30.0, lanes)}, lanes))
        options = _sweep.SweepOptions(n=n, decimation=1, specs=metric_specs(None), keep=False,
                                      integrator=jaxsbw.Exponential(), fade_in=fades_in(params))
        compiled = _sweep._run_chunk.lower((params, Traces()), jaxsbw.Eq48RoadFeel(), options,
                                           _sweep.mesh_of(None)).compile()
        kernels, read, written = step_bytes(compiled.compiled.as_text(), lanes)
        out[tire] = dict(kernels=kernels, bytes_read=read, bytes_written=written)
        print(f"sweep chunk, {tire} tire, {lanes} scenarios: {kernels} kernels a step, reads at most {read:.0f} "
              f"bytes a scenario-step, writes {written:.0f}")
    return out


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--repeats", type=int, default=5)
    a = parser.parse_args()
    bare_product(repeats=a.repeats)
    dispatch(repeats=a.repeats)
    sweep_steps()
