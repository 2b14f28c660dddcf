"""How `jaxsbw.sweep` should cut a sweep into chunks: time per scenario over tire x sweep size
x chunk size, with the default workers (one thread per core), on this machine.

    .venv/bin/python experiments/bench_chunks.py [--smoke] [--repeats 3] [--tire brush] [--sizes 64 128]

Prints a Markdown table (ms per scenario, best of `repeats` after a first, compiling call) and
the chunk the default rule (`jaxsbw._simulation.sweep.default_chunk`) picks for each row.
"""

import argparse
import os
import time

import numpy as np

import jaxsbw
from jaxsbw._simulation.sweep import default_chunk

CASES = dict(
    linear=(jaxsbw.paper_params("dry"), 10.0, (16, 64, 256)),  # sine, V 6-34 m/s, many at the limit
    brush=(jaxsbw.paper_params("dry", tire="brush", steer_input="step", steer_amp=0.9, steer_t0=0.5), 5.0,
           (16, 64, 128)),
)


def per_scenario(base, n, t1, chunk, repeats):
    samples = {"V": np.linspace(6.0, 34.0, n)}
    jaxsbw.sweep(base, samples=samples, t1=t1, chunk_size=chunk, progress=False)
    best = np.inf
    for _ in range(repeats):
        start = time.perf_counter()
        jaxsbw.sweep(base, samples=samples, t1=t1, chunk_size=chunk, progress=False)
        best = min(best, time.perf_counter() - start)
    return best / n


def main(smoke=False, repeats=2, tires=tuple(CASES), sizes=None, t1=None):
    """Print the table; return its rows, `{(tire, scenarios, chunk): (ms per scenario, the
    default rule's chunk)}`. `smoke`: 0.2 s, the first size; `t1` overrides the time."""
    print(f"load average {os.getloadavg()[0]:.2f}, {len(os.sched_getaffinity(0))} cores")
    print("| tire | scenarios | chunk | ms per scenario | default rule picks |")
    print("|---|---|---|---|---|")
    rows = {}
    for tire in tires:
        base, tire_t1, default_sizes = CASES[tire]
        ns = default_sizes if sizes is None else sizes
        if smoke:
            tire_t1, ns = 0.2, ns[:1]
        tire_t1 = tire_t1 if t1 is None else float(t1)
        for n in ns:
            chunks = [c for c in (8, 16, 32, 64, 128, 256) if c <= n]
            for c in chunks:
                ms = per_scenario(base, n, tire_t1, c, repeats) * 1e3
                pick = default_chunk(n, base, 2)
                rows[(tire, n, c)] = (ms, pick)
                print(f"| {tire} | {n} | {c} | {ms:.3f} | {'**' + str(pick) + '**' if pick == c else pick} |",
                      flush=True)
    print(f"load average {os.getloadavg()[0]:.2f}")
    return rows


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--smoke", action="store_true")
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--tire", choices=tuple(CASES), action="append", help="default: every tire")
    parser.add_argument("--sizes", type=int, nargs="+", help="sweep sizes (default: per tire)")
    a = parser.parse_args()
    main(a.smoke, a.repeats, tuple(a.tire or CASES), a.sizes)
