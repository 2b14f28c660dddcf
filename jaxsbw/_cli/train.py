"""`jaxsbw train`: train road-feel networks on simulated data and write models, histories, plots."""

import argparse
import os
import warnings

import numpy as np

from .._fitting.optimise import TRAIN_METHODS
from .._model.params import SURFACES
from .common import OUT_HELP, add_accept_option, add_integrator_option, convergence_status

CLI_SURFACES = SURFACES + ("all",)


def add_train_parser(subparsers) -> argparse.ArgumentParser:
    """Add the `train` sub-command to an `argparse` sub-parser collection."""
    p = subparsers.add_parser(
        "train",
        help="train the neural road-feel estimator on simulated data",
        description="Train the road-feel network (paper Section 3) on Eq. (48) currents of simulated "
        "manoeuvres; write <name>.mlp, <name>_history.csv and plots to --out.",
    )
    p.add_argument("--surface", choices=CLI_SURFACES, default="dry",
                   help="one surface, or 'all' for one network per surface (see --shared)")
    p.add_argument("--shared", action="store_true",
                   help="with --surface all: one network for all surfaces, taking (a, b, c) as extra inputs")
    p.add_argument("--method", choices=TRAIN_METHODS, default="lm", help="lm (trainlm), adam or sgd (learngdm)")
    p.add_argument("--out", required=True, help=OUT_HELP)
    p.add_argument("--n-scenarios", type=int, default=20, help="simulated manoeuvres per surface")
    p.add_argument("--t1", type=float, default=3.0, help="duration of each manoeuvre (s)")
    p.add_argument("--subsample", type=int, default=10, help="keep every n-th 1 kHz sample")
    p.add_argument("--hidden", type=int, default=10, help="hidden tanh neurons (Table 3: 10)")
    p.add_argument("--skip", action="store_true", help="add a linear input-to-output term (not in the paper)")
    p.add_argument("--max-steps", type=int, default=1000, help="maximum training iterations")
    p.add_argument("--patience", type=int, default=200, help="early-stopping patience (iterations)")
    p.add_argument("--seed", type=int, default=0, help="seed of data draws and initial weights")
    add_integrator_option(p)
    add_accept_option(p)
    p.set_defaults(run=run_train)
    return p


def _check_args(args):
    for name in ("n_scenarios", "subsample", "hidden", "max_steps", "patience"):
        value = getattr(args, name)
        minimum = 3 if name == "n_scenarios" else 1
        if value < minimum:
            raise ValueError(f"--{name.replace('_', '-')}={value} is not allowed; it must be >= {minimum}")
    if not (args.t1 > 0 and np.isfinite(args.t1)):
        raise ValueError(f"--t1={args.t1} is not allowed; it must be finite and > 0 (s)")
    if args.shared and args.surface != "all":
        raise ValueError("--shared needs --surface all")


def _datasets(surfaces, args, with_factors):
    from .._fitting.dataset import make_dataset, split_by_scenario
    from .._network.mlp import add_scale_factors

    parts = {"train": [], "val": [], "test": []}
    for k, s in enumerate(surfaces):
        print(f"simulating {args.n_scenarios} scenarios on {s} (t1={args.t1} s) ...", flush=True)
        x, y = make_dataset(s, n_scenarios=args.n_scenarios, t1=args.t1, seed=args.seed + 1000 * k,
                            subsample=args.subsample, integrator=args.integrator)
        split = split_by_scenario(x, y, n_scenarios=args.n_scenarios, seed=args.seed)
        for name, (xi, yi) in zip(parts, split):
            parts[name].append((add_scale_factors(xi, s) if with_factors else xi, yi))
    return {k: (np.concatenate([a for a, _ in v]), np.concatenate([b for _, b in v])) for k, v in parts.items()}


def _train_one(name, surfaces, args, with_factors):
    from .._fitting.optimise import ConvergenceWarning
    from .._fitting.training import mse, train_mlp
    from .._model.params import paper_params
    from .._network.mlp import SurfaceRoadFeel, scale_factors
    from .._simulation.simulate import simulate

    data = _datasets(surfaces, args, with_factors)
    every = max(1, args.max_steps // 20)
    # Normalised MSE (-): the MSE over the variance of that set's targets.
    variance = {k: float(np.var(v[1])) or 1.0 for k, v in data.items()}

    def progress(it, tr, va):
        if it % every == 0:
            print(f"  iteration {it:6d}  train MSE {tr:.3e} A^2 (normalised {tr / variance['train']:.3e})  "
                  f"validation MSE {va:.3e} A^2 (normalised {va / variance['val']:.3e})", flush=True)

    print(f"training {name} ({args.method}, {len(data['train'][1])} samples) ...", flush=True)
    with warnings.catch_warnings():
        # run_train reports a training that did not converge itself, as one line and an exit status.
        warnings.simplefilter("ignore", ConvergenceWarning)
        model, hist = train_mlp(*data["train"], method=args.method, validation=data["val"], hidden=args.hidden,
                                skip=args.skip, seed=args.seed, max_steps=args.max_steps, patience=args.patience,
                                callback=progress)
    test_mse = mse(model, *data["test"])
    print(f"done: {hist.stop_reason} after {len(hist.iteration) - 1} iterations, best {hist.best_iteration}; "
          f"compile {hist.compile_time:.2f} s, train {hist.wall_time[-1]:.2f} s; test MSE {test_mse:.3e} A^2 "
          f"(normalised {test_mse / variance['test']:.3e})")
    # Fig. 10 kind: target and network current over time, on the surface's default manoeuvre.
    params = paper_params(surfaces[0])
    net = SurfaceRoadFeel(model, scale_factors(params)) if with_factors else model
    ref = simulate(params, t1=args.t1, integrator=args.integrator)
    out = simulate(params, t1=args.t1, road_feel=net, integrator=args.integrator)
    return model, hist, (np.asarray(ref.t), np.asarray(ref.road_feel_current), np.asarray(out.road_feel_current))


def run_train(args) -> int:
    """Run `jaxsbw train` with parsed `args`; returns the exit status.

    `--surface all` trains one network per surface (the paper's way), or with `--shared` one
    6-input network for all surfaces. Nothing is written until training has succeeded; the
    files are written as one set that replaces `--out` as a whole (docs/choices.md, "Output files").

    **Raises:** `ValueError` / `OSError` for bad arguments or unwritable output (the CLI
    prints them as one line).
    """
    from .._files import check_output_dir, output_set, write_text
    from .._network.serialise import save_model
    from .._report.plots import plot_currents, plot_losses

    _check_args(args)
    check_output_dir(args.out)
    if args.surface == "all" and args.shared:
        jobs = [("all", SURFACES, True)]
    elif args.surface == "all":
        jobs = [(s, (s,), False) for s in SURFACES]
    else:
        jobs = [(args.surface, (args.surface,), False)]
    results = [(name, *_train_one(name, surfaces, args, factors)) for name, surfaces, factors in jobs]
    with output_set(args.out, "train") as staging:
        for name, model, hist, (t, target, network) in results:
            stem = os.path.join(staging, name)
            save_model(stem + ".mlp", model)
            write_text(stem + "_history.csv", hist.csv_text())
            plot_losses({args.method: hist}, stem + "_loss.png", title=f"{name}: training")
            plot_currents(t, target, network, stem + "_current.png",
                          title=f"{name}: Eq. (48) target and network current")
    for name, *_ in results:
        stem = os.path.join(args.out, name)
        print(f"wrote {stem}.mlp, {stem}_history.csv, {stem}_loss.png, {stem}_current.png")
    from .._fitting.optimise import convergence_message

    status = 0
    for name, model, hist, _ in results:
        if not hist.converged:
            message = convergence_message(f"jaxsbw.train_mlp ({name})", hist.stop_reason, hist.train_mse)
            status = max(status, convergence_status("train", message, args.accept_unconverged))
    return status

