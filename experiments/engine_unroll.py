"""Samples per iteration of the sweep's time loop (`loop_unroll`, `jaxsbw/_engine/integrator.py`):
one sweep chunk compiled with each setting in one process, timed in turn (so that the load other
work puts on the machine hits every variant alike), with its kernels an iteration, its compile
time and its metrics against the first setting's.

    .venv/bin/python experiments/engine_unroll.py [--chunk 128] [--unroll 1 2 3] [--brush] [--repeats 5]

The linear tire's chunk is `experiments/bench_peers.py`'s sine sweep (V 6-34 m/s, k2 and Caf at
random, 10 s); `--brush` takes the brush tire's step steers (5 s). Prints us per step (the
chunk's time over its steps, one core) and ns per scenario-step.
"""

import argparse
import re
import time

import jax
import numpy as np

import jaxsbw
from jaxsbw._engine import integrator as _integrator
from jaxsbw._engine.metrics import metric_specs
from jaxsbw._engine.sampling import Traces, fades_in
from jaxsbw._simulation import sweep as _sweep
from jaxsbw._simulation.scenarios import batched_params


def chunk_rows(chunk: int, brush: bool):
    rng = np.random.default_rng(0)
    if brush:
        base = jaxsbw.paper_params("dry", tire="brush", steer_input="step", steer_t0=0.5)
        swept = dict(V=np.linspace(8.0, 30.0, chunk), steer_amp=rng.uniform(0.3, 1.5, chunk))
        t1 = 5.0
    else:
        base = jaxsbw.paper_params("dry")
        swept = dict(V=np.linspace(6.0, 34.0, chunk), k2=rng.uniform(5e3, 2e4, chunk),
                     Caf=base.Caf * rng.uniform(0.7, 1.3, chunk))
        t1 = 10.0
    params = jax.tree.map(np.asarray, batched_params(base, swept, chunk))
    return base, params, int(round(t1 / base.ctrl_period)) + 1


def kernels_an_iteration(text: str) -> list[int]:
    """Kernels of each `while` body with a known trip count of 25 or more (the time loop)."""
    out = []
    for line in (x for x in text.splitlines() if " while(" in x):
        body = re.search(r"body=(%[\w.\-]+)", line).group(1)
        trips = re.search(r'known_trip_count":\{"n":"(\d+)"', line)
        if not trips or int(trips.group(1)) < 25:
            continue
        block = re.search(re.escape(body) + r" .*?\n(.*?)\n}", text, re.S)
        count = len(re.findall(r"= \S+ (fusion|copy|concatenate|conditional|custom-call|dot|while|call)\(",
                               block.group(1)))
        out.append(f"{trips.group(1)} x {count}")
    return out


def main(chunk=128, unrolls=(1, 2), brush=False, repeats=5):
    base, params, n = chunk_rows(chunk, brush)
    options = _sweep.SweepOptions(n=n, decimation=1, specs=metric_specs(None), keep=False,
                                  integrator=jaxsbw.Exponential(), fade_in=fades_in(params))
    rows = (params, Traces())
    calls, info, metrics = {}, {}, {}
    original = _integrator.Exponential.loop_unroll
    for u in unrolls:
        # A fresh function per setting, so that nothing traced before is reused.
        _integrator.Exponential.loop_unroll = lambda self, p, u=u: u
        fn = jax.jit(lambda r: _sweep._chunk(r, jaxsbw.Eq48RoadFeel(), options))
        cpu = time.process_time()
        compiled = fn.lower(rows).compile()
        info[u] = dict(compile_cpu_s=round(time.process_time() - cpu, 2),
                       loops=kernels_an_iteration(compiled.as_text()))
        calls[u] = compiled
    _integrator.Exponential.loop_unroll = original
    best = {u: np.inf for u in unrolls}
    best_cpu = dict(best)
    for u in unrolls:
        metrics[u] = jax.tree.map(np.asarray, calls[u](rows)[0])
    for _ in range(repeats):
        for u in unrolls:
            start, cpu = time.perf_counter(), time.process_time()
            jax.block_until_ready(calls[u](rows))
            best[u] = min(best[u], time.perf_counter() - start)
            # CPU time of the process as well: under load it moves less than the wall clock.
            best_cpu[u] = min(best_cpu[u], time.process_time() - cpu)
    first = unrolls[0]
    for u in unrolls:
        diff = max(float(np.max(np.abs(metrics[u][k] - metrics[first][k])
                                / np.maximum(np.abs(metrics[first][k]), 1e-300))) for k in metrics[u])
        print(f"unroll {u}: {best[u] / (n - 1) * 1e6:.2f} us a step, {best[u] / (n - 1) / chunk * 1e9:.1f} ns a "
              f"scenario-step (CPU {best_cpu[u] / (n - 1) * 1e6:.2f} us a step); while loops (trips x kernels) {info[u]['loops']}; compile {info[u]['compile_cpu_s']} "
              f"CPU s; metrics vs unroll {first}: {diff:.1e}")
    return best, info


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--chunk", type=int, default=None)
    parser.add_argument("--unroll", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--brush", action="store_true")
    parser.add_argument("--repeats", type=int, default=5)
    a = parser.parse_args()
    main(a.chunk or (64 if a.brush else 128), tuple(a.unroll), a.brush, a.repeats)
