"""The road-feel network's figures: what `train_mlp`'s defaults reach on a linear law, held-out
MSE per surface, LM time, LM against Adam, Tables 2 and 6.

Run `python experiments/train_mlp.py [--smoke] [--defaults-only] [--out DIR]`. Writes
`results.json` (or `defaults.json`), `table6.csv`, loss histories and PNG plots to `--out`
(default `results/train_mlp`).
"""

import argparse
import json
import os
import time
from pathlib import Path

import numpy as np

import jaxsbw

TARGET_MSE = 1e-8  # A^2: the validation MSE whose time to reach is measured


def _first_time_below(hist, level):
    below = np.flatnonzero(hist.val_mse <= level)
    return (None, None) if below.size == 0 else (int(below[0]), float(hist.wall_time[below[0]]))


def simulated(out, *, n_scenarios, t1, subsample, max_steps, adam_steps, seed, surfaces=jaxsbw.SURFACES):
    rows = {}
    for k, surface in enumerate(surfaces):
        t = time.perf_counter()
        x, y = jaxsbw.make_dataset(surface, n_scenarios=n_scenarios, t1=t1, seed=seed + k, subsample=subsample)
        sim_time = time.perf_counter() - t
        train, val, test = jaxsbw.split_by_scenario(x, y, n_scenarios=n_scenarios, seed=seed)
        row = dict(n_train=len(train[1]), n_val=len(val[1]), n_test=len(test[1]),
                   target_std_A=float(np.std(y)), target_max_abs_A=float(np.max(np.abs(y))),
                   simulate_time_s=sim_time)
        hists = {}
        for label, skip in (("lm_skip", True), ("lm_plain", False)):
            model, h = jaxsbw.train_mlp(*train, method="lm", validation=val, skip=skip, seed=seed,
                                        max_steps=max_steps, patience=max_steps)
            it, secs = _first_time_below(h, TARGET_MSE)
            row[label] = dict(test_mse_A2=jaxsbw.mse(model, *test), best_val_mse_A2=float(np.nanmin(h.val_mse)),
                              iterations=len(h.iteration) - 1, stop_reason=h.stop_reason,
                              compile_time_s=h.compile_time, train_time_s=float(h.wall_time[-1]),
                              first_iteration_val_below_target=it, time_to_val_below_target_s=secs)
            h.to_csv(os.path.join(out, f"{surface}_{label}_history.csv"))
            hists[label] = h
            if skip:
                jaxsbw.save_model(os.path.join(out, f"{surface}.mlp"), model)
                best = model
        model, h = jaxsbw.train_mlp(*train, method="adam", validation=val, seed=seed, max_steps=adam_steps,
                                    patience=adam_steps)
        row["adam_plain"] = dict(test_mse_A2=jaxsbw.mse(model, *test), iterations=len(h.iteration) - 1,
                                 compile_time_s=h.compile_time, train_time_s=float(h.wall_time[-1]))
        hists["adam_plain"] = h
        h.to_csv(os.path.join(out, f"{surface}_adam_plain_history.csv"))
        jaxsbw.plot_losses(hists, os.path.join(out, f"{surface}_lm_vs_adam.png"),
                           title=f"{surface}: LM (with / without skip term) against Adam")
        # Fig. 10 kind: the network in the loop on the default manoeuvre.
        params = jaxsbw.paper_params(surface)
        ref = jaxsbw.simulate(params, t1=t1)
        net = jaxsbw.simulate(params, t1=t1, road_feel=best)
        err = np.asarray(net.road_feel_current - ref.road_feel_current)
        row["in_loop_rms_error_A"] = float(np.sqrt(np.mean(err**2)))
        jaxsbw.plot_currents(np.asarray(ref.t), np.asarray(ref.road_feel_current), np.asarray(net.road_feel_current),
                             os.path.join(out, f"{surface}_current.png"), title=f"{surface}: Eq. (48) and network")
        rows[surface] = row
        print(f"{surface}: test MSE {row['lm_skip']['test_mse_A2']:.3e} A^2 (LM, skip term), "
              f"{row['lm_plain']['test_mse_A2']:.3e} A^2 (LM, paper's plain MLP), "
              f"{row['adam_plain']['test_mse_A2']:.3e} A^2 (Adam, {row['adam_plain']['iterations']} steps); "
              f"LM time to val MSE <= {TARGET_MSE:g}: {row['lm_skip']['time_to_val_below_target_s']} s "
              f"(compile {row['lm_skip']['compile_time_s']:.2f} s)", flush=True)
    return rows


def tables(out, *, max_steps, seed):
    t = jaxsbw.paper_table()
    x = t["inputs"]
    res = dict(columns={})
    lines = ["x2_cm,delta_fw_rad,tau_e_nm," + ",".join(f"target_{s},paper_nn_{s},ours_{s}" for s in jaxsbw.SURFACES)]
    ours = {}
    for surface in jaxsbw.SURFACES:
        y = t[f"target_{surface}"]
        model, h = jaxsbw.train_mlp(x, y, method="lm", seed=seed, max_steps=max_steps, patience=max_steps)
        ours[surface] = np.asarray([float(model(xi)) for xi in x])
        res[surface] = dict(our_mse_A2=float(np.mean((ours[surface] - y) ** 2)),
                            paper_mse_A2=float(np.mean((t[f"nn_{surface}"] - y) ** 2)))
    for i in range(len(x)):
        lines.append(",".join(f"{v:.6g}" for v in x[i]) + "," + ",".join(
            f"{t[f'target_{s}'][i]:.6f},{t[f'nn_{s}'][i]:.6f},{ours[s][i]:.6f}" for s in jaxsbw.SURFACES))
    Path(os.path.join(out, "table6.csv")).write_text("\n".join(lines) + "\n")
    print("\nTables 2 and 6: target (Table 2), paper's network (Table 6), ours")
    print("\n".join(line.replace(",", "  ") for line in lines))
    for s in jaxsbw.SURFACES:
        print(f"{s}: MSE ours {res[s]['our_mse_A2']:.3e} A^2, paper's Table 6 {res[s]['paper_mse_A2']:.3e} A^2")
    # Which columns can Eq. (48), I = a X2 + b delta_fw + c tau_e, produce? Least squares.
    print("\nEq. (48) least-squares fit to each column (docs/model.md section 12):")
    for col in [f"{k}_{s}" for k in ("target", "nn") for s in jaxsbw.SURFACES]:
        abc, *_ = np.linalg.lstsq(x, t[col], rcond=None)
        rms = float(np.sqrt(np.mean((x @ abc - t[col]) ** 2)))
        table1 = jaxsbw.scale_factors(col.split("_")[1])
        rms_table1 = float(np.sqrt(np.mean((x @ table1 - t[col]) ** 2)))
        can = rms < 1e-4
        res["columns"][col] = dict(abc=abc.tolist(), residual_rms_A=rms, can_produce=can,
                                   table1_abc=table1.tolist(), residual_rms_with_table1_A=rms_table1)
        print(f"  {col:11s}: best (a, b, c) = ({abc[0]:.6f}, {abc[1]:.6f}, {abc[2]:.6f}), residual RMS "
              f"{rms:.3e} A -> Eq. (48) {'CAN' if can else 'CANNOT'} produce it; with Table 1's "
              f"{tuple(table1.tolist())}: RMS {rms_table1:.3g} A")
    return res


# The law of the defaults check: Table 1's dry factors (A/cm, A/rad, A/(N m)), Eq. (48).
LINEAR_LAW = np.array([5.0, 2.0, 10.0])


def defaults_on_linear_law(*, n_train=3000, n_test=1000, seeds=(0, 1, 2, 3, 4), data_seed=0, **train_options):
    """What `train_mlp`'s defaults reach: the paper's plain 3-10-1 network (no skip term, no
    validation set) trained on Eq. (48) with `LINEAR_LAW` at `n_train` points drawn uniformly
    from the box of the paper's Table 2 inputs, scored on `n_test` other points of the box.

    **Returns:** per seed of the initial weights, the held-out MSE (A^2) and normalised MSE
    (the MSE over the held-out targets' variance, -), the iterations, stop reason and times (s).
    """
    box = jaxsbw.paper_table()["inputs"]
    lo, hi = box.min(axis=0), box.max(axis=0)
    rng = np.random.default_rng(data_seed)
    x, x_test = (lo + (hi - lo) * rng.random((n, 3)) for n in (n_train, n_test))
    y, y_test = x @ LINEAR_LAW, x_test @ LINEAR_LAW
    rows = {}
    for seed in seeds:
        start = time.perf_counter()
        model, h = jaxsbw.train_mlp(x, y, seed=seed, **train_options)
        total = time.perf_counter() - start
        held_out = jaxsbw.mse(model, x_test, y_test)
        rows[seed] = dict(held_out_mse_A2=held_out, held_out_normalised_mse=held_out / float(np.var(y_test)),
                          train_normalised_mse=float(h.train_normalised_mse[h.best_iteration]),
                          iterations=len(h.iteration) - 1, stop_reason=h.stop_reason,
                          compile_time_s=h.compile_time, train_time_s=float(h.wall_time[-1]), total_time_s=total)
        print(f"defaults, seed {seed}: held-out normalised MSE {rows[seed]['held_out_normalised_mse']:.3e} "
              f"(MSE {held_out:.3e} A^2) after {rows[seed]['iterations']} iterations ({h.stop_reason}); "
              f"{total:.1f} s with compilation", flush=True)
    worst = max(r["held_out_normalised_mse"] for r in rows.values())
    print(f"defaults: worst held-out normalised MSE over seeds {list(seeds)}: {worst:.3e}")
    return dict(law=LINEAR_LAW.tolist(), box_low=lo.tolist(), box_high=hi.tolist(), n_train=n_train, n_test=n_test,
                options=train_options, seeds={str(k): v for k, v in rows.items()}, worst_normalised_mse=worst)


def main(*, out="results/train_mlp", smoke=False, seed=0, defaults_only=False, **options):
    """Measure the network's figures; `smoke=True` runs in seconds (tiny data, few steps).
    `defaults_only`: only `defaults_on_linear_law` (five seeds; one, with 60 steps, in a smoke run)."""
    os.makedirs(out, exist_ok=True)
    defaults = dict(n_train=200, n_test=100, seeds=(seed,), max_steps=60) if smoke else dict(seeds=range(5))
    if defaults_only:
        result = dict(defaults_linear_law=defaults_on_linear_law(**defaults))
        Path(os.path.join(out, "defaults.json")).write_text(json.dumps(result, indent=2))
        print(f"\nwrote {out}/defaults.json")
        return result
    size = dict(n_scenarios=5, t1=1.0, subsample=20, max_steps=60, adam_steps=200) if smoke else dict(
        n_scenarios=30, t1=3.0, subsample=10, max_steps=1500, adam_steps=15000)
    size.update(options)
    result = dict(options=dict(smoke=smoke, seed=seed, **size), target_mse_A2=TARGET_MSE)
    result["defaults_linear_law"] = defaults_on_linear_law(**defaults)
    result["simulated"] = simulated(out, seed=seed, **size)
    result["tables_2_and_6"] = tables(out, max_steps=size["max_steps"] * (1 if smoke else 2), seed=seed)
    Path(os.path.join(out, "results.json")).write_text(json.dumps(result, indent=2))
    print(f"\nwrote {out}/results.json")
    return result


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--out", default="results/train_mlp")
    ap.add_argument("--smoke", action="store_true")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--defaults-only", action="store_true",
                    help="only the train_mlp defaults on a linear law (held-out normalised MSE)")
    main(**vars(ap.parse_args()))
