"""System identification through the simulation (docs/tuning.md): k2 from X2, Caf and Cf from tau_e.

A "true" vehicle (dry surface with k2 = 12000 N/m instead of Table 5's 15000, Caf or Cf =
120000 N/rad instead of Table 4's 165000) is simulated at the default manoeuvre; Gaussian
measurement noise of a given fraction of the signal's RMS is added; the parameter is
identified from the table value by Gauss-Newton through the solve. Reports, per noise level
over several noise seeds, the error of the estimate against the truth and the Gauss-Newton
standard error, and checks `jax.grad` of each identification loss against central differences.

    .venv/bin/python experiments/sysid.py [--smoke] [--out results/sysid]
"""

import argparse
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import jaxsbw

DEFAULT_OUT = Path("results/sysid")
TRUTH = dict(k2=12000.0, Caf=120000.0, Cf=120000.0)


def measure(name, noise, seed, t1, dt):
    """The true trace of `jaxsbw.IDENTIFIABLE[name]` plus noise of `noise` times its RMS."""
    truth = jaxsbw.paper_params("dry", **{name: TRUTH[name]})
    clean = np.asarray(getattr(jaxsbw.simulate(truth, t1=t1, dt=dt), jaxsbw.IDENTIFIABLE[name]))
    rng = np.random.default_rng(seed)
    sigma = noise * float(np.sqrt(np.mean(clean**2)))
    return clean + sigma * rng.standard_normal(clean.shape), sigma


def gradient_check(name, t1, dt, rel_step=1e-4):
    """`jax.grad` and `jax.jacfwd` of the identification loss `mean((signal(theta) - measured)^2)`
    against central differences, at the table value (away from the optimum)."""
    measured, _ = measure(name, 0.0, 0, t1, dt)
    base = jaxsbw.paper_params("dry")
    signal = jaxsbw.IDENTIFIABLE[name]

    def loss(theta):
        tr = jaxsbw.simulate(base.replace(**{name: theta}), t1=t1, dt=dt)
        return jnp.mean((getattr(tr, signal) - measured) ** 2)

    x = float(getattr(base, name))
    h = rel_step * x
    f = jax.jit(loss)
    fd = (float(f(x + h)) - float(f(x - h))) / (2 * h)
    g_rev = float(jax.jit(jax.grad(loss))(x))
    g_fwd = float(jax.jit(jax.jacfwd(loss))(x))
    return dict(
        finite_difference=fd,
        grad=g_rev,
        jacfwd=g_fwd,
        relative_error_grad=abs(g_rev - fd) / abs(fd),
        relative_error_jacfwd=abs(g_fwd - fd) / abs(fd),
    )


def main(
    *,
    smoke: bool = False,
    out=DEFAULT_OUT,
    noises=None,
    seeds: int | None = None,
    names=tuple(TRUTH),
    t1: float | None = None,
    dt: float = 0.01,
    gradients: bool = True,
) -> dict:
    """Run the study; return the figures (also written to `out`). `smoke`: t1 = 1 s, two
    noise levels, two seeds. `names`: the parameters to identify (default all three);
    `gradients`: also run the gradient check."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    unknown = [n for n in names if n not in TRUTH]
    if unknown:
        raise ValueError(f"names={names!r} is not allowed; choose from {tuple(TRUTH)}")
    t1 = (1.0 if smoke else 4.0) if t1 is None else float(t1)
    noises = ((0.0, 0.05) if smoke else (0.0, 0.01, 0.05, 0.1)) if noises is None else tuple(noises)
    seeds = (2 if smoke else 10) if seeds is None else seeds
    results = dict(config=dict(smoke=smoke, t1=t1, dt=dt, noises=list(noises), seeds=seeds, names=list(names),
                               truth=TRUTH))
    base = jaxsbw.paper_params("dry")
    for name in names:
        rows = []
        for noise in noises:
            fits = []
            for seed in range(1 if noise == 0 else seeds):
                measured, sigma = measure(name, noise, seed, t1, dt)
                r = jaxsbw.identify_parameter(name, measured, params=base, t1=t1, dt=dt)
                fits.append((r, sigma))
            errors = np.array([(r.estimate - TRUTH[name]) / TRUTH[name] for r, _ in fits])
            ses = np.array([r.standard_error / TRUTH[name] for r, _ in fits])
            rows.append(
                dict(
                    noise_fraction_of_rms=noise,
                    noise_std=fits[0][1],
                    n_seeds=len(fits),
                    rms_relative_error=float(np.sqrt(np.mean(errors**2))),
                    max_abs_relative_error=float(np.max(np.abs(errors))),
                    mean_relative_standard_error=float(np.mean(ses)),
                    within_2_standard_errors=float(np.mean(np.abs(errors) <= 2 * ses)) if noise > 0 else None,
                    residual_rms_over_noise=(
                        float(np.mean([r.residual_rms for r, _ in fits]) / fits[0][1]) if noise > 0 else None
                    ),
                    iterations=[len(r.history) - 1 for r, _ in fits],
                    initial=fits[0][0].initial,
                    truth=TRUTH[name],
                )
            )
        results[name] = dict(signal=jaxsbw.IDENTIFIABLE[name], fits=rows,
                             gradient_check=gradient_check(name, t1, dt) if gradients else None)
    (out / "results.json").write_text(json.dumps(results, indent=2))
    md = _markdown(results)
    (out / "results.md").write_text(md)
    print(md)
    return results


def _markdown(r) -> str:
    c = r["config"]
    lines = [
        f"# System identification (t1 = {c['t1']} s, dt = {c['dt']} s, {c['seeds']} noise seeds, smoke={c['smoke']})",
        "",
        "| parameter | from | truth | noise (x RMS) | RMS rel. error | max rel. error | mean rel. std. error | "
        "within 2 SE | residual RMS / noise |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    names = c["names"]
    for name in names:
        for row in r[name]["fits"]:
            w2 = "-" if row["within_2_standard_errors"] is None else f"{row['within_2_standard_errors']:.0%}"
            rr = "-" if row["residual_rms_over_noise"] is None else f"{row['residual_rms_over_noise']:.3f}"
            lines.append(
                f"| {name} | {r[name]['signal']} | {row['truth']:g} | {row['noise_fraction_of_rms']:g} | "
                f"{row['rms_relative_error']:.2e} | {row['max_abs_relative_error']:.2e} | "
                f"{row['mean_relative_standard_error']:.2e} | {w2} | {rr} |"
            )
    checked = [name for name in names if r[name]["gradient_check"] is not None]
    if checked:
        lines += ["", "Gradient check of the identification loss (relative error against central differences):"]
    for name in checked:
        g = r[name]["gradient_check"]
        lines.append(
            f"- {name}: jax.grad {g['relative_error_grad']:.2e}, jax.jacfwd {g['relative_error_jacfwd']:.2e}"
        )
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--smoke", action="store_true", help="t1 = 1 s, two noise levels, two seeds")
    parser.add_argument("--out", default=str(DEFAULT_OUT))
    parser.add_argument("--seeds", type=int, default=None)
    args = parser.parse_args()
    main(smoke=args.smoke, out=args.out, seeds=args.seeds)
