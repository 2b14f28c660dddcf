"""Benchmark `jaxsbw.simulate`, `simulate_surfaces` and their gradients against scipy, in one run.

On whatever CPU it is started on:

1. the first call of `jaxsbw.simulate` in a fresh process (and the import before it);
2. repeated calls: `simulate` (one 10-s scenario, each tire), `simulate_surfaces` (three);
3. `scipy.integrate.solve_ivp` (RK45, rtol 1e-6, atol 1e-9) on the continuous loop
   (`peers.ContinuousLoop`), one scenario and the three surfaces; and the per-sample NumPy
   loop of the same sampled-data discretisation (`peers.sampled_loop`);
4. derivatives of a scalar of the trajectory: `jax.grad` and `jax.jacfwd` with respect to a
   controller gain, `jax.grad` with respect to two loop parameters and a factor of Eq. (48), to
   the three factors and to every parameter, over the forward run; the memory XLA reserves for
   each (its compiled memory analysis) at 1 s and at 10 s;
5. accuracy: the engine against `integrator="adaptive"` (Dopri8, rtol 1e-10) over 2 s, for
   each tire, below and at the voltage limit; and against the NumPy loop (linear tire).

    .venv/bin/python experiments/bench_simulate.py [--smoke] [--out DIR]

`--smoke` (seconds, the default test run's): 0.5 s, one repeat, and of the derivatives the
forward run, `jax.grad` and `jax.jacfwd` in one parameter (`SMOKE_GRADIENTS`).
"""

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import diffrax
import jax
import jax.numpy as jnp
import numpy as np
from _load import sibling
from scipy.integrate import solve_ivp

import jaxsbw

HERE = Path(__file__).resolve().parent
DEFAULT_OUT = Path("results/bench_simulate")
RTOL, ATOL = 1e-6, 1e-9
REF = dict(integrator=jaxsbw.Adaptive(solver=diffrax.Dopri8(), rtol=1e-10, atol=1e-12))


def timed(fn, repeats):
    """`(first, best of repeats, result)`, each call waited for."""
    start = time.perf_counter()
    out = jax.block_until_ready(fn())
    first = time.perf_counter() - start
    best = np.inf
    for _ in range(repeats):
        start = time.perf_counter()
        out = jax.block_until_ready(fn())
        best = min(best, time.perf_counter() - start)
    return first, best, out


FRESH = """
import time
t = time.perf_counter()
import jax, jaxsbw
t_import = time.perf_counter() - t
p = jaxsbw.paper_params("dry")
t = time.perf_counter()
jax.block_until_ready(jaxsbw.simulate(p, t1={t1}))
print("RESULT", t_import, time.perf_counter() - t)
"""


def fresh_process(t1):
    """Import time and first `simulate` call of a new Python process (no compilation cache)."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("JAX_COMPILATION_CACHE")}
    proc = subprocess.run([sys.executable, "-c", FRESH.format(t1=t1)], capture_output=True, text=True, env=env,
                          timeout=300)
    if proc.returncode:
        raise RuntimeError(proc.stderr[-2000:])
    import_s, first_s = proc.stdout.split("RESULT")[1].split()
    return dict(import_s=float(import_s), first_call_s=float(first_s))


def scipy_time(peers, params, t1):
    model = peers.ContinuousLoop(params)
    ts = np.arange(int(round(t1 / params.ctrl_period)) + 1) * params.ctrl_period
    start = time.perf_counter()
    sol = solve_ivp(model.rhs, (0.0, ts[-1]), np.zeros(14), method="RK45", t_eval=ts, rtol=RTOL, atol=ATOL)
    elapsed = time.perf_counter() - start
    assert sol.success, sol.message
    return elapsed


def peak_error(a, b):
    """Largest |a - b| over the samples, over the peak of |b| (each signal)."""
    out = {}
    for name in jaxsbw.SIGNAL_UNITS:
        x, ref = np.asarray(getattr(a, name)), np.asarray(getattr(b, name))
        scale = np.max(np.abs(ref))
        if scale > 0:
            out[name] = float(np.max(np.abs(x - ref)) / scale)
    return out


# The smoke run's derivatives: the forward run and the smallest program of each mode (reverse
# and forward). The other four are reverse mode too and differ from the first only in how many
# parameters they differentiate, so a smoke run of them checks nothing the first does not.
SMOKE_GRADIENTS = ("forward", "grad, 1 parameter of the loop (ctrl_kp)", "jacfwd, 1 parameter of the loop (ctrl_kp)")


def gradients(t1, repeats, only=None):
    """Forward and derivative times of one scalar of a `t1`-s trajectory; XLA's memory.
    `only`: the names of the cases to run (all six by default; `SMOKE_GRADIENTS`)."""
    base = jaxsbw.paper_params("dry", V=25.0)  # part of the time at the voltage limit

    def loss(p):
        traj = jaxsbw.simulate(p, t1=t1)
        return jnp.mean(traj.feedback_torque**2) + jnp.mean(traj.motor_voltage**2)

    def of(*names):
        return lambda *xs: loss(base.replace(**dict(zip(names, xs))))

    x3 = (float(base.ctrl_kp), float(base.Caf), float(base.c))
    cases = {
        "forward": (jax.jit(of("ctrl_kp")), x3[:1]),
        "grad, 1 parameter of the loop (ctrl_kp)": (jax.jit(jax.grad(of("ctrl_kp"))), x3[:1]),
        "jacfwd, 1 parameter of the loop (ctrl_kp)": (jax.jit(jax.jacfwd(of("ctrl_kp"))), x3[:1]),
        "grad, 2 of the loop and a factor of Eq. 48 (ctrl_kp, Caf, c)": (
            jax.jit(jax.grad(of("ctrl_kp", "Caf", "c"), argnums=(0, 1, 2))), x3),
        "grad, the three factors of Eq. 48 (a, b, c)": (
            jax.jit(jax.grad(of("a", "b", "c"), argnums=(0, 1, 2))), (float(base.a), float(base.b), float(base.c))),
        "grad, every parameter (JAX's reverse mode)": (jax.jit(jax.grad(loss)), (base,)),
    }
    rows = {}
    for name, (fn, args) in cases.items():
        if only is not None and name not in only:
            continue
        first, best, _ = timed(lambda fn=fn, args=args: fn(*args), repeats)
        memory = fn.lower(*args).compile().memory_analysis()
        rows[name] = dict(first_s=first, best_s=best, temp_bytes=int(getattr(memory, "temp_size_in_bytes", -1)))
    forward = rows["forward"]["best_s"]
    for row in rows.values():
        row["ratio_to_forward"] = row["best_s"] / forward
    return rows


def main(*, smoke=False, out=DEFAULT_OUT, t1=None, repeats=None):
    """Run the benchmark; return the raw figures (also written to `out`)."""
    t1 = (0.5 if smoke else 10.0) if t1 is None else float(t1)
    repeats = (1 if smoke else 5) if repeats is None else repeats
    t1_ref = min(2.0, t1)
    peers = sibling("peers")
    out = Path(out)
    load = [list(os.getloadavg())]
    fresh = fresh_process(t1)
    jax.block_until_ready(jnp.zeros(1) + 1)

    # 2. Repeated calls.
    dry = jaxsbw.paper_params("dry")
    calls = {
        "simulate, linear tire": lambda: jaxsbw.simulate(dry, t1=t1),
        "simulate, linear tire, at the voltage limit (34 m/s)": lambda: jaxsbw.simulate(dry.replace(V=34.0), t1=t1),
        "simulate, brush tire": lambda: jaxsbw.simulate(dry.replace(tire="brush"), t1=t1),
        "simulate, magic tire": lambda: jaxsbw.simulate(dry.replace(tire="magic"), t1=t1),
        "simulate_surfaces (3 scenarios)": lambda: jaxsbw.simulate_surfaces(t1=t1),
    }
    rows = {}
    for name, fn in calls.items():
        first, best, _ = timed(fn, repeats)
        rows[name] = dict(first_s=first, best_s=best)
    load.append(list(os.getloadavg()))

    # 3. Peers.
    scipy_single = scipy_time(peers, dry, t1)
    scipy_surfaces = sum(scipy_time(peers, jaxsbw.paper_params(s), t1) for s in jaxsbw.SURFACES)
    scipy_brush = scipy_time(peers, dry.replace(tire="brush"), t1)
    start = time.perf_counter()
    _, numpy_ref = peers.sampled_loop(dry, t1)
    numpy_loop = time.perf_counter() - start
    load.append(list(os.getloadavg()))
    ratios = {
        "simulate, linear tire": scipy_single / rows["simulate, linear tire"]["best_s"],
        "simulate, brush tire": scipy_brush / rows["simulate, brush tire"]["best_s"],
        "simulate_surfaces (3 scenarios)": scipy_surfaces / rows["simulate_surfaces (3 scenarios)"]["best_s"],
    }

    # 4. Gradients.
    grads = gradients(t1, repeats, only=SMOKE_GRADIENTS if smoke else None)
    memory_1s = gradients(1.0, 0) if t1 > 1.0 else None
    load.append(list(os.getloadavg()))

    # 5. Accuracy.
    accuracy = {}
    cases = {"linear, 10 m/s": dry, "linear, 34 m/s (at the limit)": dry.replace(V=34.0),
             "brush, 22 m/s, 1.2 rad handwheel": jaxsbw.paper_params("wet", tire="brush", V=22.0, steer_amp=1.2),
             "magic, 22 m/s, 1.2 rad handwheel": jaxsbw.paper_params("wet", tire="magic", V=22.0, steer_amp=1.2)}
    for name, p in cases.items():
        engine, ref = jaxsbw.simulate(p, t1=t1_ref), jaxsbw.simulate(p, t1=t1_ref, **REF)
        errors = peak_error(engine, ref)
        worst = max(errors, key=errors.get)
        accuracy[name] = dict(worst_signal=worst, worst=errors[worst], reference_steps=int(ref.num_steps),
                              peak_front_slip_rad=float(np.max(np.abs(ref.alpha_f))))
    engine = jaxsbw.simulate(dry, t1=t1)
    numpy_diff = max(float(np.max(np.abs(np.asarray(getattr(engine, k)) - v)) / np.max(np.abs(v)))
                     for k, v in numpy_ref.items() if np.max(np.abs(v)) > 0)

    results = dict(
        config=dict(smoke=smoke, t1=t1, t1_reference=t1_ref, repeats=repeats, cores=len(os.sched_getaffinity(0)),
                    versions=dict(jax=jax.__version__, diffrax=diffrax.__version__), loadavg=load),
        fresh_process=fresh, calls=rows,
        peers=dict(scipy_single_s=scipy_single, scipy_surfaces_s=scipy_surfaces, scipy_brush_s=scipy_brush,
                   numpy_sampled_loop_s=numpy_loop),
        ratios_scipy_over_jaxsbw=ratios, gradients=grads, gradient_memory_1s=memory_1s,
        accuracy=accuracy, numpy_loop_max_peak_difference=numpy_diff,
    )
    out.mkdir(parents=True, exist_ok=True)
    (out / "bench_simulate.json").write_text(json.dumps(results, indent=2, default=float) + "\n")
    table = markdown(results)
    print(table)
    (out / "bench_simulate.md").write_text(table)
    return results


def markdown(r) -> str:
    c, f, p, ra = r["config"], r["fresh_process"], r["peers"], r["ratios_scipy_over_jaxsbw"]
    ms = lambda x: f"{x * 1e3:.3g} ms"  # noqa: E731
    lines = [
        f"# simulate benchmark: {c['t1']} s simulated, 1 kHz controller",
        "",
        f"{c['cores']} cores; jax {c['versions']['jax']}, diffrax {c['versions']['diffrax']}; load average "
        + " -> ".join(f"{x[0]:.2f}" for x in c["loadavg"]) + f"; best of {c['repeats']}.",
        "",
        f"- a fresh process: `import jaxsbw` {f['import_s']:.2f} s, then the first `simulate` call "
        f"{f['first_call_s']:.2f} s (compilation included).",
        "",
        "| what | first call | repeated | ratio to scipy |",
        "|---|---|---|---|",
    ]
    for name, row in r["calls"].items():
        ratio = f"**{ra[name]:.0f}x**" if name in ra else ""
        lines.append(f"| `{name.split(',')[0]}`{name[len(name.split(',')[0]):]} | {row['first_s']:.2f} s "
                     f"| {ms(row['best_s'])} | {ratio} |")
    lines += [
        f"| scipy `solve_ivp` RK45 on the continuous loop, linear tire | - | {ms(p['scipy_single_s'])} | 1x |",
        f"| same, brush tire | - | {ms(p['scipy_brush_s'])} | 1x |",
        f"| same, the three surfaces | - | {ms(p['scipy_surfaces_s'])} | 1x |",
        f"| NumPy loop over the samples, the same discretisation (linear tire) | - "
        f"| {ms(p['numpy_sampled_loop_s'])} | {p['scipy_single_s'] / p['numpy_sampled_loop_s']:.0f}x |",
        "",
        f"Derivatives of one scalar of the {c['t1']}-s trajectory (the mean squares of the feedback torque and "
        "of the voltage, at 25 m/s), and the temporary memory XLA reserves for each:",
        "",
        "| what | repeated | / forward | memory at the full length |"
        + (" memory at 1 s |" if r["gradient_memory_1s"] else ""),
        "|---|---|---|---|" + ("---|" if r["gradient_memory_1s"] else ""),
    ]
    for name, row in r["gradients"].items():
        extra = ""
        if r["gradient_memory_1s"]:
            extra = f" {r['gradient_memory_1s'][name]['temp_bytes'] / 2**20:.1f} MiB |"
        lines.append(f"| {name} | {ms(row['best_s'])} | {row['ratio_to_forward']:.2f} "
                     f"| {row['temp_bytes'] / 2**20:.1f} MiB |" + extra)
    lines += ["", f"Accuracy against the adaptive reference (Dopri8, rtol 1e-10, {c['t1_reference']} s): largest "
              "difference of any signal over that signal's peak.", "",
              "| scenario | worst signal | error / peak | peak front slip (rad) |", "|---|---|---|---|"]
    for name, row in r["accuracy"].items():
        lines.append(f"| {name} | {row['worst_signal']} | {row['worst']:.1e} | {row['peak_front_slip_rad']:.3f} |")
    lines.append(f"\nThe NumPy loop and the engine (linear tire) differ by {r['numpy_loop_max_peak_difference']:.1e} "
                 "of a signal's peak at most.")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--smoke", action="store_true",
                        help="0.5 s, one repeat, three of the six derivatives (each mode once)")
    parser.add_argument("--out", default=str(DEFAULT_OUT))
    parser.add_argument("--t1", type=float, default=None, help="simulated time (s), default 10")
    parser.add_argument("--repeats", type=int, default=None)
    a = parser.parse_args()
    main(smoke=a.smoke, out=a.out, t1=a.t1, repeats=a.repeats)
