"""Would the block method pay for the saturating loop? Its parts measured against the step loop.

Between switches the sampled loop is affine in each of its modes (below the limit; at +v_max or
-v_max, each with the error integral running or held by the clamp): a block of samples is then
one matrix power and one product, and the first sample whose mode differs ends the block. The
method has two parts, each measured here on the sweep of `bench_peers.py` (256 scenarios of
10 s, V 6-34 m/s, k2 and Caf at random) against the engine's step loop, all on one core
(`workers=1`, chunks of 128), timed in turn, the best of `--repeats` each:

1. **Mode switches** per scenario, counted by a plain Numba loop of the same discretisation
   (`fast_peers.discretise`): how many blocks of `L` samples each scenario needs.
2. **The switch-finding pass**: a loop over blocks, every scenario at its own sample:
   the mode's `L + 1` voltage and error rows (gathered by mode) times the start, the first sample
   of another mode, the state advanced by the mode's powers `Psi^(2^b)` for the bits of the
   block's length, the block recorded. Random stable matrices of the engine's shapes (19 rows
   with the constant, 5 modes), as many iterations as the chunk's most-switching scenario
   needs: the cost does not depend on the values.
3. **Every signal of every sample** from the block starts: the block-start path of the engine
   (`jaxsbw/_engine/blocks.py`, the unsaturated special case: one mode, no switches) on the 128
   scenarios below the limit, against the step loop on the same scenarios. With switches each
   mode needs its own tables, so this is a lower bound of that part.

The method pays only if (2) + (3) cost less than the step loop. Prints one JSON line.

    .venv/bin/python experiments/saturating_blocks.py [--L 16] [--repeats 3] [--t1 10]
"""

import argparse
import json
import os

import jax
import jax.numpy as jnp
import numba
import numpy as np
from _load import sibling

import jaxsbw
from jaxsbw._engine.metrics import metric_specs
from jaxsbw._engine.sampling import fades_in
from jaxsbw._simulation import sweep as _sweep
from jaxsbw._simulation.scenarios import batched_params

bench = sibling("bench_peers")
fp = bench.fp
MODES, ROWS = 5, 19  # below, +v_max, -v_max, +v_max held, -v_max held; 18 engine rows and the constant


@numba.njit
def _count(steer, gains, rot, inputs, n, L, out):
    """Per scenario: mode switches, saturated samples, blocks of at most L samples."""
    for b in range(steer.shape[0]):
        S, g, inp = steer[b], gains[b], inputs[b]
        cs, ss = rot[b, 0], rot[b, 1]
        y = np.zeros(10)
        y2 = np.zeros(9)
        osc_s, osc_c = 0.0, 1.0
        integral = 0.0
        prev, switches, saturated, blocks, run = -1, 0, 0, 0, 0
        for k in range(n):
            ref, rate = fp._reference(inp, osc_s, osc_c, k * g[7])
            err = ref - y[6]
            v, u = fp._voltage(g, ref, rate, y[6], y[5], integral)
            mode = 1 if v > g[5] else (2 if v < -g[5] else 0)
            if mode and g[6] * err * v > 0:
                mode += 2
            if mode != prev or run == L:
                blocks += 1
                run = 0
                switches += mode != prev
            run += 1
            saturated += mode > 0
            prev = mode
            y[9] = u
            integral = fp._integral(g, integral, err, v, True)
            for i in range(9):
                acc = 0.0
                for j in range(10):
                    acc += S[i, j] * y[j]
                y2[i] = acc
            y[:9] = y2
            osc_s, osc_c = osc_s * cs + osc_c * ss, osc_c * cs - osc_s * ss
        out[b, 0], out[b, 1], out[b, 2] = switches - 1, saturated, blocks


def switch_counts(n_scenarios, t1, L):
    base, samples = bench.sine_set(n_scenarios)
    d = fp.discretise(bench.rows(base, samples))
    out = np.zeros((n_scenarios, 3), np.int64)
    _count(d["steer"], d["gains"], d["rot"], d["inputs"], fp.n_samples(t1, d["Ts"]), L, out)
    return out


def switch_pass(B, L, iters, n):
    """The compiled switch-finding pass over `iters` blocks of `B` scenarios, and its inputs."""
    rng = np.random.default_rng(0)
    tables = jnp.asarray(rng.normal(size=(B, MODES, 2, L + 1, ROWS)))
    nb = L.bit_length()
    powers = jnp.asarray(rng.normal(size=(B, MODES, nb, ROWS, ROWS)) * 0.2)
    z0 = jnp.asarray(rng.normal(size=(B, ROWS)))

    @jax.jit
    def run(tables, powers, z0):
        def body(c, _):
            z, k, mode = c
            T = jnp.take_along_axis(tables, mode[:, None, None, None, None], 1)[:, 0]
            pred = jnp.einsum("bslj,bj->bsl", T, z)  # voltage and error, L + 1 samples on
            v, e = pred[:, 0], pred[:, 1]
            ml = jnp.where(v > 1.0, 1, jnp.where(v < -1.0, 2, 0))
            ml = jnp.where((ml > 0) & (e * v > 0), ml + 2, ml)
            other = (ml != mode[:, None]) & (jnp.arange(L + 1) >= 1)
            j = jnp.minimum(jnp.where(jnp.any(other[:, :L], 1), jnp.argmax(other, 1), L), n - 1 - k)
            record = jnp.concatenate([z, jnp.stack([k, mode, j], 1).astype(z.dtype)], 1)
            for bit in range(nb):
                P = jnp.take_along_axis(powers[:, :, bit], mode[:, None, None, None], 1)[:, 0]
                z = jnp.where(((j >> bit) & 1)[:, None] == 1, jnp.einsum("bij,bj->bi", P, z), z)
            mode = jnp.take_along_axis(ml, j[:, None], 1)[:, 0]
            return (z / (1 + jnp.abs(z).max(1, keepdims=True)), k + j, mode), record

        # The blocks recorded as the scan's outputs: a buffer in a `while` loop's carry was
        # copied every iteration (2.3x slower, measured).
        c0 = (z0, jnp.zeros(B, jnp.int64), jnp.zeros(B, jnp.int64))
        return jax.lax.scan(body, c0, None, length=iters)[1]

    return lambda: run(tables, powers, z0).block_until_ready()


def main(L=16, repeats=3, t1=10.0, n_scenarios=256, chunk=128):
    counts = switch_counts(n_scenarios, t1, L)
    n = fp.n_samples(t1, 1e-3)
    # The saturating scenarios sit at the high speeds, the last chunk.
    iters = [int(counts[i : i + chunk, 2].max()) for i in range(0, n_scenarios, chunk)]
    base, samples = bench.sine_set(n_scenarios)
    below = np.flatnonzero(counts[:, 1] == 0)[:chunk]  # scenarios that never reach the limit
    if below.size < chunk:
        raise RuntimeError(f"only {below.size} scenarios below the limit; need {chunk}")
    sub = {k: v[below] for k, v in samples.items()}
    params = jax.tree.map(np.asarray, batched_params(base, sub, chunk))
    options = _sweep.SweepOptions(n=n, decimation=1, specs=metric_specs(None), keep=False,
                                  integrator=jaxsbw.Exponential(), fade_in=fades_in(params))  # as sweep builds it
    mesh = _sweep.mesh_of(None)

    def step_loop():
        return jax.block_until_ready(_sweep._run_chunk((params, _sweep.Traces()), jaxsbw.Eq48RoadFeel(), options, mesh))

    def block_start():
        return jax.block_until_ready(_sweep._run_block_chunk(params, jaxsbw.Eq48RoadFeel(), options, mesh))

    fns = dict(step_loop=step_loop, block_start=block_start)
    for c, it in enumerate(iters):
        fns[f"switch_pass_chunk{c}"] = switch_pass(chunk, L, it, n)
    load = [os.getloadavg()[0]]
    timed = bench._interleaved(fns, repeats)
    load.append(os.getloadavg()[0])
    # The block-start path's metrics are the step loop's (below the limit): a check on the inputs.
    ref, got = timed["step_loop"][2][0], timed["block_start"][2][0]
    agree = max(float(np.max(np.abs(np.asarray(got[k]) - np.asarray(ref[k])) / np.abs(np.asarray(ref[k]))))
                for k in ref if k != "saturated_fraction")
    per = {k: v[1] / chunk / n * 1e9 for k, v in timed.items()}  # ns per scenario-sample
    step = per["step_loop"]
    out = dict(
        L=L, t1=t1, chunk=chunk, load_average=load, repeats=repeats,
        switches_mean=float(counts[:, 0].mean()), switches_max=int(counts[:, 0].max()),
        saturating_scenarios=int((counts[:, 1] > 0).sum()), blocks_mean=float(counts[:, 2].mean()),
        blocks_without_switches=-(-n // L), iterations_per_chunk=iters,
        ns_per_scenario_sample=per, block_start_rel_diff_to_step_loop=agree,
        # The method's cost per chunk over the step loop's: finding the switches plus every signal.
        method_over_step_loop=[(per[f"switch_pass_chunk{c}"] + per["block_start"]) / step for c in range(len(iters))],
    )
    print(json.dumps(out))
    return out


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--L", type=int, default=16)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--t1", type=float, default=10.0)
    a = ap.parse_args()
    main(L=a.L, repeats=a.repeats, t1=a.t1)
