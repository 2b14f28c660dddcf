"""Scale-factor fitting through the simulation: recovery, gradient check, the cost of a
gradient by reverse and forward mode, and the feel tuning that produces the "tuned" preset.

    .venv/bin/python experiments/fit_scale_factors.py [--smoke] [--out results/fit_scale_factors]

Full size: recovery and gradients at t1 = 2 s, dt = 10 ms; the feel tuning at the default
manoeuvre (t1 = 10 s, dt = 1 ms). Prints the `TUNED_SCALE_FACTORS` table of
jaxsbw/_model/presets.py and writes results.json, results.md and the before/after plot.
"""

import argparse
import json
import time
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

import jaxsbw

DEFAULT_OUT = Path("results/fit_scale_factors")
TABLE_1 = np.array([[5.0, 2.0, 10.0], [3.5, 4.0, 7.0], [2.5, 5.5, 5.0]])


def recovery(t1, dt):
    """Torque from Table 1's factors, fitted from factors off by 2x; against the closed form."""
    target = np.asarray(jaxsbw.simulate_factors(TABLE_1, t1=t1, dt=dt).feedback_torque)
    fit = jaxsbw.fit_scale_factors(target, t1=t1, dt=dt, init=2.0 * TABLE_1)
    closed, _ = jaxsbw.closed_form_factors(target, t1=t1, dt=dt)
    return dict(
        max_relative_error_vs_table_1=float(np.max(np.abs(fit.scale_factors / TABLE_1 - 1))),
        max_relative_error_closed_form_vs_table_1=float(np.max(np.abs(closed / TABLE_1 - 1))),
        max_relative_difference_fit_vs_closed_form=float(np.max(np.abs(fit.scale_factors / closed - 1))),
        iterations=len(fit.history) - 1,
        history=fit.history.tolist(),
        fitted=fit.scale_factors.tolist(),
    )


def central_difference(f, x, rel_step):
    x = np.asarray(x, dtype=np.float64)
    g = np.zeros_like(x)
    for idx in np.ndindex(x.shape):
        h = rel_step * max(abs(x[idx]), 1e-12)
        xp, xm = x.copy(), x.copy()
        xp[idx] += h
        xm[idx] -= h
        g[idx] = (float(f(jnp.asarray(xp))) - float(f(jnp.asarray(xm)))) / (2 * h)
    return g


def gradient_check(t1, dt):
    """`jax.grad` of the torque-target loss and of the feel loss against central differences,
    every fitted factor, at a point away from the optimum (the loss is quadratic in the
    factors for a torque target, so central differences are exact up to rounding)."""
    target = np.asarray(jaxsbw.simulate_factors(TABLE_1, t1=t1, dt=dt).feedback_torque)
    out = {}
    for name, tgt, point in (
        ("torque_target", target, 1.3 * TABLE_1),
        ("feel", "feel", np.array([[0.3, 20.0, 0.01], [0.2, 15.0, 0.004], [0.1, 10.0, 0.002]])),
    ):
        loss, _ = jaxsbw.make_fit_loss(tgt, t1=t1, dt=dt)
        f = eqx.filter_jit(loss)
        g = np.asarray(_grad(loss, jnp.asarray(point)))
        fd = central_difference(f, point, 1e-4)
        out[name] = dict(
            max_relative_error=float(np.max(np.abs(g - fd) / np.abs(fd))),
            grad=g.tolist(),
            finite_difference=fd.tolist(),
        )
    return out


@eqx.filter_jit
def _grad(loss, x):
    return jax.grad(loss)(x)


def _time(fn, x, repeats):
    jax.block_until_ready(fn(x))  # compile
    best = np.inf
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(fn(x))
        best = min(best, time.perf_counter() - start)
    return best


def gradient_cost(t1, dt, repeats):
    """Time of one derivative over one forward run, by `jax.grad` and by `jax.jacfwd`, for
    two losses: the scale-factor loss (9 parameters, which enter only the signals computed
    after the time loop) and the k2 identification loss (1 parameter, which the loop's
    dynamics depend on). Minimum of `repeats`."""
    params = jaxsbw.paper_params("dry")
    x2_meas = jaxsbw.simulate(params.replace(k2=12000.0), t1=t1, dt=dt).x2

    def k2_loss(k2):
        tr = jaxsbw.simulate(params.replace(k2=k2), t1=t1, dt=dt)
        return jnp.mean((tr.x2 - x2_meas) ** 2)

    target = np.asarray(jaxsbw.simulate_factors(TABLE_1, t1=t1, dt=dt).feedback_torque)
    factor_loss, _ = jaxsbw.make_fit_loss(target, t1=t1, dt=dt)
    results = {}
    for loss_name, f, x in (("scale_factors", factor_loss, jnp.asarray(1.3 * TABLE_1)),
                            ("k2", k2_loss, jnp.asarray(15000.0))):
        forward = _time(jax.jit(lambda z, f=f: f(z)), x, repeats)
        results[loss_name] = {
            name: dict(forward_s=forward, gradient_s=(g := _time(jax.jit(lambda z, f=f, d=d: d(f)(z)), x, repeats)),
                       ratio=g / forward)
            for name, d in (("grad", jax.grad), ("jacfwd", jax.jacfwd))
        }
    return results


def tune(t1, dt, smoke):
    """Fit the feel objective on all surfaces from Table 1's factors."""
    fit = jaxsbw.fit_scale_factors("feel", t1=t1, dt=dt)
    before = jaxsbw.simulate_factors(TABLE_1, t1=t1, dt=dt)
    after = jaxsbw.simulate_factors(fit.scale_factors, t1=t1, dt=dt)
    feel = jaxsbw.default_feel()
    return fit, before, after, feel.report(after.feedback_torque, after, jaxsbw.SURFACES), feel.report(
        before.feedback_torque, before, jaxsbw.SURFACES
    )


def plot(before, after, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 2, figsize=(9, 5.5))
    colours = dict(dry="C3", wet="C0", icy="C2")
    for i, s in enumerate(jaxsbw.SURFACES):
        t = np.asarray(before.t[i])
        axes[0, 0].plot(t, np.asarray(before.feedback_torque[i]), colours[s], lw=0.8, label=s)
        axes[0, 1].plot(t, np.asarray(after.feedback_torque[i]), colours[s], lw=0.8, label=s)
        ay = np.asarray(after.lateral_acceleration[i])
        axes[1, 0].plot(np.asarray(before.lateral_acceleration[i]), np.asarray(before.feedback_torque[i]),
                        colours[s], lw=0.6)
        axes[1, 1].plot(ay, np.asarray(after.feedback_torque[i]), colours[s], lw=0.6)
    axes[0, 0].set_title("before: Table 1 factors")
    axes[0, 1].set_title("after: tuned to the feel objective")
    axes[0, 1].axhspan(1.0, 5.0, color="0.9", zorder=0)
    axes[0, 1].axhspan(-5.0, -1.0, color="0.9", zorder=0, label="dry peak band")
    for ax in axes[0]:
        ax.set_xlabel("t [s]")
        ax.set_ylabel("handwheel torque [N m]")
        ax.legend(fontsize=7, loc="upper right")
    for ax in axes[1]:
        ax.set_xlabel("lateral acceleration [m/s^2]")
        ax.set_ylabel("handwheel torque [N m]")
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)


def main(*, smoke: bool = False, out=DEFAULT_OUT, figure=None, repeats: int | None = None) -> dict:
    """Run everything; return the figures (also written to `out`). `smoke`: t1 = 1 s,
    dt = 10 ms throughout, one repeat; `figure`: where to put the plot
    (default `out/tuning_before_after.png`)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    small = (1.0, 0.01)
    t_fit = small if smoke else (2.0, 0.01)
    t_feel = small if smoke else (10.0, 0.001)
    repeats = (1 if smoke else 5) if repeats is None else repeats
    results = dict(config=dict(smoke=smoke, t_fit=t_fit, t_feel=t_feel, repeats=repeats))
    results["recovery"] = recovery(*t_fit)
    results["gradient_check"] = gradient_check(*t_fit)
    results["gradient_cost"] = gradient_cost(*t_fit, repeats)
    fit, before, after, report_after, report_before = tune(*t_feel, smoke)
    results["tuned"] = fit.as_dict()
    results["feel_after"] = report_after
    results["feel_before"] = report_before
    figure = out / "tuning_before_after.png" if figure is None else Path(figure)
    plot(before, after, figure)
    results["figure"] = str(figure)
    (out / "results.json").write_text(json.dumps(results, indent=2))
    (out / "results.md").write_text(_markdown(results))
    print(_markdown(results))
    if not smoke:
        print("TUNED_SCALE_FACTORS: dict[str, dict[str, float]] = {")
        for i, s in enumerate(fit.surfaces):
            a, b, c = fit.scale_factors[i]
            print(f'    "{s}": dict(a={a:.9g}, b={b:.9g}, c={c:.9g}),')
        print("}")
    return results


def _markdown(r) -> str:
    lines = [f"# Scale-factor fitting (smoke={r['config']['smoke']})", ""]
    rec = r["recovery"]
    lines += [
        f"Recovery from 2x Table 1: max relative error {rec['max_relative_error_vs_table_1']:.2e} "
        f"after {rec['iterations']} iterations (closed form {rec['max_relative_error_closed_form_vs_table_1']:.2e}).",
        "",
        "Gradient check (jax.grad vs central differences, max relative error over all 9 factors):",
    ]
    for k, v in r["gradient_check"].items():
        lines.append(f"- {k}: {v['max_relative_error']:.2e}")
    lines += ["", "| loss | derivative | forward (s) | derivative (s) | / forward |", "|---|---|---|---|---|"]
    for loss, row in r["gradient_cost"].items():
        for name, v in row.items():
            lines.append(f"| {loss} | {name} | {v['forward_s']:.4f} | {v['gradient_s']:.4f} | {v['ratio']:.2f} |")
    lines += ["", "| surface | a (A/cm) | b (A/rad) | c (A/(N m)) | peak before (N m) | peak after (N m) | "
              "dT/da_y after (N m per m/s^2) |", "|---|---|---|---|---|---|---|"]
    for s in r["tuned"]["surfaces"]:
        f = r["tuned"]["scale_factors"][s]
        lines.append(
            f"| {s} | {f['a']:.4g} | {f['b']:.4g} | {f['c']:.4g} | {r['feel_before'][s]['peak_torque']:.4g} | "
            f"{r['feel_after'][s]['peak_torque']:.4g} | {r['feel_after'][s]['torque_gradient']:.4g} |"
        )
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--smoke", action="store_true", help="t1 = 1 s, dt = 10 ms, one repeat")
    parser.add_argument("--out", default=str(DEFAULT_OUT))
    parser.add_argument("--figure", default=None, help="path of the before/after plot")
    parser.add_argument("--repeats", type=int, default=None)
    args = parser.parse_args()
    main(smoke=args.smoke, out=args.out, figure=args.figure, repeats=args.repeats)
