"""Per-step latency of the 1 kHz road-feel controller on this CPU, and its agreement with the
continuous simulation (docs/tires.md, "The 1 kHz controller").

    .venv/bin/python experiments/controller_latency.py [--out results/controller_latency] [--smoke]

The law is the trained network `results/train_mlp/dry.mlp` when it exists (written by
`experiments/train_mlp.py`), and Eq. (48) with the dry surface's factors in any case. For each
law and each way of calling the step (`RoadFeelController.step`, an `eqx.filter_jit` method;
`compiled_step()`, compiled ahead of time), it times every call of a sample-by-sample loop
from Python (a NumPy measurement in, the current back on the host, `block_until_ready`),
and reports the median and 99th percentile. It then feeds the simulated signals
`(X2 [cm], delta_fw, tau_e)` sample by sample and compares the current with the simulation's
`road_feel_current`: unfiltered (it must agree to rounding) and with the default 100 Hz filter.
"""

import argparse
import json
import os
import time
from pathlib import Path

import jax
import numpy as np

import jaxsbw

MODEL = Path(__file__).resolve().parent.parent / "results" / "train_mlp" / "dry.mlp"


def _laws(model):
    laws = {"eq48": None}
    if model is not None and Path(model).is_file():
        laws["mlp"] = jaxsbw.load_model(model)
    return laws


def _time_loop(fn, state, meas, n_warm=200):
    for k in range(n_warm):
        state, cur = fn(state, meas[k % len(meas)])
        cur.block_until_ready()
    ns = np.empty(len(meas))
    for k in range(len(meas)):
        t0 = time.perf_counter_ns()
        state, cur = fn(state, meas[k])
        cur.block_until_ready()
        ns[k] = time.perf_counter_ns() - t0
    us = ns / 1e3
    return dict(median_us=float(np.median(us)), p99_us=float(np.percentile(us, 99)),
                p999_us=float(np.percentile(us, 99.9)), max_us=float(us.max()), mean_us=float(us.mean()),
                n=len(us), over_1ms=int((us > 1000).sum()))


def main(out="results/controller_latency", smoke: bool = False, t1=None, n_steps=None, n_warm=200, model=MODEL):
    """Run the measurement; returns the results dict (also written to `out`). `smoke`: 2 s
    and 2000 timed steps; `t1` (s), `n_steps`, `n_warm` (untimed steps first) override;
    `model`: the network file (`None`: Eq. (48) alone)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    t1 = (2.0 if smoke else 10.0) if t1 is None else float(t1)
    n_steps = (2000 if smoke else 20000) if n_steps is None else int(n_steps)
    params = jaxsbw.paper_params("dry")
    result = dict(config=dict(smoke=smoke, t1=t1, n_steps=n_steps, device=str(jax.devices()[0]),
                              cpu_count=os.cpu_count(), load_average_start=list(os.getloadavg())),
                  laws={})
    for name, law in _laws(model).items():
        traj = jaxsbw.simulate(params, t1=t1, road_feel=law)
        meas = np.stack([100 * np.asarray(traj.x2), np.asarray(traj.delta_fw), np.asarray(traj.tau_e)], axis=1)
        ref = np.asarray(traj.road_feel_current)
        scale = float(np.max(np.abs(ref)))
        row = dict(agreement={}, latency={})
        for label, fc in (("unfiltered", None), ("lowpass_100Hz", 100.0)):
            ctrl = jaxsbw.RoadFeelController(law, params, cutoff_hz=fc)
            step = ctrl.compiled_step()
            state = ctrl.init(meas[0])
            currents = np.empty(len(meas))
            for k in range(len(meas)):  # sample by sample, as the real-time loop
                state, cur = step(state, meas[k])
                currents[k] = float(cur)
            err = np.abs(currents - ref)
            row["agreement"][label] = dict(max_abs_A=float(err.max()), max_rel=float(err.max() / scale),
                                           rms_rel=float(np.sqrt(np.mean(err**2)) / scale))
        ctrl = jaxsbw.RoadFeelController(law, params)
        reps = int(np.ceil(n_steps / len(meas)))
        stream = np.tile(meas, (reps, 1))[:n_steps]
        row["latency"]["step_filter_jit"] = _time_loop(ctrl.step, ctrl.init(meas[0]), stream, n_warm)
        row["latency"]["compiled_step_aot"] = _time_loop(ctrl.compiled_step(), ctrl.init(meas[0]), stream, n_warm)
        run = jax.jit(lambda m, c=ctrl: c.run(m)[0])
        run(stream).block_until_ready()
        t0 = time.perf_counter()
        run(stream).block_until_ready()
        row["latency"]["scan_per_sample_us"] = (time.perf_counter() - t0) / len(stream) * 1e6
        result["laws"][name] = row
    result["config"]["load_average_end"] = list(os.getloadavg())
    (out / "results.json").write_text(json.dumps(result, indent=2))
    lines = ["# Road-feel controller at 1 kHz: latency and agreement", "",
             f"CPU: {result['config']['cpu_count']} cores, load average {result['config']['load_average_start'][0]:.1f} "
             f"at start, {result['config']['load_average_end'][0]:.1f} at end; {n_steps} timed steps per row.", "",
             "| law | call | median (us) | p99 (us) | p99.9 (us) | max (us) | steps over 1 ms |", "|---|---|---|---|---|---|---|"]
    for name, row in result["laws"].items():
        for call in ("step_filter_jit", "compiled_step_aot"):
            r = row["latency"][call]
            lines.append(f"| {name} | {call} | {r['median_us']:.1f} | {r['p99_us']:.1f} | {r['p999_us']:.1f} | "
                         f"{r['max_us']:.0f} | {r['over_1ms']} |")
    lines += ["", "| law | scan over the record, per sample (us) |", "|---|---|"]
    lines += [f"| {n} | {r['latency']['scan_per_sample_us']:.3f} |" for n, r in result["laws"].items()]
    lines += ["", "| law | filter | max abs error (A) | max error / peak current | RMS error / peak |", "|---|---|---|---|---|"]
    for name, row in result["laws"].items():
        for label, a in row["agreement"].items():
            lines.append(f"| {name} | {label} | {a['max_abs_A']:.3g} | {a['max_rel']:.3g} | {a['rms_rel']:.3g} |")
    (out / "results.md").write_text("\n".join(lines) + "\n")
    return result


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="results/controller_latency")
    parser.add_argument("--smoke", action="store_true")
    args = parser.parse_args()
    main(out=args.out, smoke=args.smoke)
    print(Path(args.out, "results.md").read_text())
