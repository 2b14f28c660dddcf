"""What one step of the sweep's compiled loop costs in kernels: the optimised HLO of one chunk
(linear tire, sine, default metrics), each `while` loop's trip count and the kernels its body
runs per iteration (fusions, copies, concatenations, conditionals), with their output shapes.

    .venv/bin/python experiments/engine_kernels.py [--chunk 128] [--time]

`--time` also times the chunk (10 s, best of 3) and prints ns per scenario-step.
"""

import argparse
import re
import time

import jax
import numpy as np

import jaxsbw
from jaxsbw._engine.metrics import metric_specs
from jaxsbw._engine.sampling import Traces, fades_in
from jaxsbw._simulation import sweep as _sweep
from jaxsbw._simulation.scenarios import batched_params


def _computations(text):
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
    return blocks


def main(chunk=128, timed=False, n=10001):
    """Print the kernels of one chunk of `chunk` scenarios over `n` samples (10 s by default);
    return the number of `while` loops found."""
    base = jaxsbw.paper_params("dry")
    params = jax.tree.map(np.asarray, batched_params(base, {"V": jax.numpy.linspace(6.0, 34.0, chunk)}, chunk))
    options = _sweep.SweepOptions(n=n, decimation=1, specs=metric_specs(None), keep=False,
                                  integrator=jaxsbw.Exponential(), fade_in=fades_in(params))  # as sweep builds it
    mesh = _sweep.mesh_of(None)
    compiled = _sweep._run_chunk.lower((params, Traces()), jaxsbw.Eq48RoadFeel(), options, mesh).compile()
    text = compiled.compiled.as_text()
    blocks = _computations(text)
    loops = 0
    for line in (x for x in text.splitlines() if " while(" in x):
        body = re.search(r"body=(%[\w.\-]+)", line).group(1)
        trips = re.search(r'known_trip_count":\{"n":"(\d+)"', line)
        trips = trips.group(1) if trips else None
        kernels = []
        for line in blocks.get(body, []):
            k = re.search(r"(%[\w.\-]+) = (\S+) (fusion|copy|concatenate|conditional|custom-call|dot|while|call)\(",
                          line)
            if k:
                kernels.append(f"{k.group(3)} -> {k.group(2).split('{')[0]}")
        print(f"while body {body}: trip count {trips or '?'}, {len(kernels)} kernels an iteration")
        loops += 1
        for x in kernels:
            print("   ", x)
    if timed:
        def call():
            jax.block_until_ready(compiled((params, Traces()), None, options, mesh))

        call()
        best = min((lambda s: (call(), time.perf_counter() - s)[1])(time.perf_counter()) for _ in range(3))
        steps = n - 1
        print(f"chunk of {chunk}, one core: {best * 1e3:.1f} ms, {best / chunk / steps * 1e9:.1f} ns per "
              f"scenario-step, {best / steps * 1e6:.2f} us per step")
    return loops


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--chunk", type=int, default=128)
    parser.add_argument("--time", action="store_true")
    a = parser.parse_args()
    main(a.chunk, a.time)
