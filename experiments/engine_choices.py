"""The measurements behind the engine's design choices (docs/engine.md), in one run.

1. `schemes`: the exponential integrator of the nonlinear tires, ETD2RK and ETDRK4 with 1, 2
   and 4 steps per controller period: the largest error of any signal (over its peak) against
   Dopri8 at rtol 1e-10, and the time per scenario of a 64-scenario brush-tire batch.
2. `diffrax`: the exponential step written as a `diffrax.AbstractSolver` and driven by
   `diffeqsolve` (constant steps, a saved state at every sample) against the engine's own
   `lax.scan`, for one scenario and for a batch of 256.
3. `layout`: one step of the steering plant (a 9 x 10 matrix per scenario) as a batched
   `einsum` with the scenarios first against a sum over columns with the scenarios last.
4. `chunks`: the 256-scenario sine sweep for chunk sizes and worker threads.
5. `block_start`: the sweep's block-start path (`jaxsbw/_engine/blocks.py`) against the engine alone,
   on 16,384 scenarios below the voltage limit and across it.
6. `gradient`: `jax.grad` of a 10-s trajectory with respect to one parameter, by the
   engine's forward-mode Jacobian rule and by JAX's own reverse mode through the loop.

    .venv/bin/python experiments/engine_choices.py [--smoke] [--only schemes,diffrax,...] [--out DIR]
"""

import argparse
import json
import os
import time
from pathlib import Path

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

import jaxsbw
from jaxsbw._engine import autodiff as _autodiff  # private: this benchmark compares the engine's internals
from jaxsbw._engine.discretisation import Discretisation, discretise
from jaxsbw._engine.exponential import exponential_advance, matvec
from jaxsbw._engine.loop import loop_program, run
from jaxsbw._engine.observers import MetricsObserver, TrajectoryObserver
from jaxsbw._engine.sampling import Traces, inputs_at
from jaxsbw._engine.state import engine_rows, initial_state

DEFAULT_OUT = Path("results/engine_choices")
REF = dict(integrator=jaxsbw.Adaptive(solver=diffrax.Dopri8(), rtol=1e-10, atol=1e-12))
SECTIONS = ("schemes", "diffrax", "layout", "chunks", "block_start", "gradient")


def best_time(fn, repeats=3):
    jax.block_until_ready(fn())
    best = np.inf
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(fn())
        best = min(best, time.perf_counter() - start)
    return best


def batch_of(base, **columns):
    """`base` with leaves `(B,)`, the named ones set to the given values."""
    B = len(next(iter(columns.values())))
    p = jax.tree.map(lambda x: jnp.broadcast_to(x, (B,)), base)
    for name, values in columns.items():
        p = eqx.tree_at(lambda q, name=name: getattr(q, name), p, jnp.asarray(values, dtype=jnp.float64))
    return p


def schemes(t1, batch, smoke):
    cases = {"brush": jaxsbw.paper_params("wet", tire="brush", V=22.0, steer_amp=1.2),
             "magic": jaxsbw.paper_params("wet", tire="magic", V=22.0, steer_amp=1.2)}
    refs = {k: jaxsbw.simulate(p, t1=t1, **REF) for k, p in cases.items()}
    timing_base = jaxsbw.paper_params("dry", tire="brush", steer_input="step", steer_amp=0.3)
    timing_params = batch_of(timing_base, V=np.linspace(6.0, 34.0, batch))
    n_timing = int(round((1.0 if smoke else 10.0) / 1e-3)) + 1
    rows = []
    for order in (2, 4):
        for substeps in (1, 2, 4):
            errors = {}
            for name, p in cases.items():
                n = int(round(t1 / p.ctrl_period)) + 1
                one = jax.tree.map(lambda x: jnp.asarray(x)[None], p)
                (sig, _), _, _ = jax.jit(lambda q: run(q, n=n, decimation=1,
                                                       integrator=jaxsbw.Exponential(substeps=substeps, order=order),
                                                       road_feel=jaxsbw.Eq48RoadFeel(),
                                                       observer=TrajectoryObserver()))(one)
                errors[name] = max(float(np.max(np.abs(np.asarray(sig[k][0]) - np.asarray(getattr(refs[name], k))))
                                         / np.max(np.abs(np.asarray(getattr(refs[name], k)))))
                                   for k in sig if np.max(np.abs(np.asarray(getattr(refs[name], k)))) > 0)
            fn = jax.jit(lambda q: run(q, n=n_timing, decimation=1,
                                       integrator=jaxsbw.Exponential(substeps=substeps, order=order),
                                       road_feel=jaxsbw.Eq48RoadFeel(),
                                       observer=MetricsObserver(dict(jaxsbw.METRICS))))
            seconds = best_time(lambda: fn(timing_params), 1 if smoke else 3)
            rows.append(dict(order=order, substeps=substeps, error=errors,
                             ms_per_scenario_one_core=seconds / batch * 1e3 * (10.0 / ((n_timing - 1) * 1e-3))))
    return dict(t1_reference=t1, rows=rows)


class _SampledStep(diffrax.AbstractSolver):
    """One controller period of the linear-tire loop as a diffrax solver: the state is
    `(z, u)`, the engine's rows and the held voltage; the term is never evaluated."""

    params: jaxsbw.Params
    disc: Discretisation
    term_structure = diffrax.AbstractTerm
    interpolation_cls = diffrax.LocalLinearInterpolation

    def order(self, terms):
        return None

    def init(self, terms, t0, t1, y0, args):
        return None

    def _voltage(self, z, t):
        # The engine's own controller at sample t / ctrl_period: the held voltage and the reference.
        p = self.params
        k = jnp.asarray(t / p.ctrl_period, jnp.float64)  # the sample index, as the engine counts
        delta_sw, rate, _ = inputs_at(z, k, p, jaxsbw.Exponential(), Traces())
        ref = delta_sw / p.steering_ratio
        rows = engine_rows(p)
        v = jaxsbw._model.position_controller.unclipped_voltage(
            ref, rate / p.steering_ratio, z[rows["delta_fw"]], z[rows["p18"]] / p.Jt, z[rows["error_integral"]], p,
            z[rows["q16"]], z[rows["p2"]] / p.Lwa)
        return jnp.clip(v, -p.v_max, p.v_max), ref, v

    def step(self, terms, t0, t1, y0, args, solver_state, made_jump):
        z, u = y0
        p = self.params
        _, ref, v = self._voltage(z, t0)
        rows = engine_rows(p)
        integral = jaxsbw._model.position_controller.next_error_integral(z[rows["error_integral"]], ref, z[rows["delta_fw"]], p, v)
        z1 = exponential_advance(self.disc, p, 1)(z, u, integral)
        y1 = (z1, self._voltage(z1, t1)[0])
        return y1, None, dict(y0=y0, y1=y1), None, diffrax.RESULTS.successful

    def func(self, terms, t0, y0, args):
        raise NotImplementedError


def diffrax_driven(t1, smoke):
    rows = {}
    n = int(round(t1 / 1e-3)) + 1
    for B in (1,) if smoke else (1, 256):
        params = batch_of(jaxsbw.paper_params("dry"), V=np.linspace(6.0, 34.0, B))

        @jax.jit
        def with_diffrax(p):
            disc = discretise(p)
            solver = _SampledStep(p, disc)
            z0 = initial_state(p)
            u0 = solver._voltage(z0, 0.0)[0]
            ts = jnp.arange(n, dtype=jnp.float64) * 1e-3
            sol = diffrax.diffeqsolve(diffrax.ODETerm(lambda t, y, a: y), solver, t0=0.0, t1=ts[-1], dt0=1e-3,
                                      y0=(z0, u0), saveat=diffrax.SaveAt(ts=ts),
                                      stepsize_controller=diffrax.ConstantStepSize(), max_steps=n + 1)
            return sol.ys

        @jax.jit
        def with_scan(p):
            # The engine's loop with what it records (states, voltage, inputs: (n - 1, 17, B)),
            # before the signals are evaluated and laid out per scenario.
            leaves, treedef = jax.tree.flatten(p)
            program = loop_program(treedef, len(leaves), [False] * len(Traces()), signals_in_loop=False,
                                   road_feel=None, n=n, decimation=1,
                                   integrator=jaxsbw.Exponential(substeps=1, order=4),
                                   observer=TrajectoryObserver(), progress=False)
            _, outs, _, _, _ = program.run(*leaves)
            return outs

        repeats = 1 if smoke else 3
        a, b = best_time(lambda: with_diffrax(params), repeats), best_time(lambda: with_scan(params), repeats)
        za = np.asarray(with_diffrax(params)[0])[: n - 1, :14]  # (n - 1, 14, B)
        zb = np.asarray(with_scan(params))[:, :14]
        rows[B] = dict(diffeqsolve_ms=a * 1e3, scan_ms=b * 1e3, ratio=a / b,
                       max_difference=float(np.max(np.abs(za - zb)) / np.max(np.abs(zb))))
    return dict(t1=t1, rows=rows)


def layout(smoke):
    rows = {}
    steps = 2000 if smoke else 10000
    for B in (1, 64, 256):
        A = jnp.asarray(np.random.default_rng(0).normal(size=(B, 9, 10)) * 0.05)
        first = jax.jit(lambda A: jax.lax.scan(
            lambda y, _: (jnp.concatenate([jnp.einsum("bij,bj->bi", A, y), y[:, 9:]], axis=1), None),
            jnp.ones((B, 10)), None, length=steps)[0])
        At = jnp.moveaxis(A, 0, -1)
        last = jax.jit(lambda At: jax.lax.scan(
            lambda y, _: (jnp.concatenate([matvec(At, y), y[9:]]), None),
            jnp.ones((10, B)), None, length=steps)[0])
        rows[B] = dict(einsum_scenarios_first_us=best_time(lambda: first(A)) / steps * 1e6,
                       columns_scenarios_last_us=best_time(lambda: last(At)) / steps * 1e6)
    return rows


def chunks(smoke):
    n, t1 = (16, 1.0) if smoke else (256, 10.0)
    base = jaxsbw.paper_params("dry")
    rows = []
    for chunk in (32, 64, 128, 256):
        for workers in (1, 2):
            kw = dict(grid={"V": np.linspace(6.0, 34.0, n)}, t1=t1, chunk_size=chunk, workers=workers,
                      progress=False)
            rows.append(dict(chunk=chunk, workers=workers,
                             ms_per_scenario=best_time(lambda kw=kw: jaxsbw.sweep(base, **kw).status, 2) / n * 1e3))
    return rows


def block_start(smoke):
    """The sweep's block-start path against the engine alone, below and across the voltage limit:
    first call (compilation included) and the best of two, per scenario."""
    from jaxsbw._simulation import sweep as _sweep

    n, t1 = (512, 1.0) if smoke else (16384, 10.0)
    base = jaxsbw.paper_params("dry")
    saved = _sweep.BLOCK_MIN_SAMPLES
    rows = {}
    try:
        for label, hi in (("below the limit, V 6-20 m/s", 20.0), ("across it, V 6-34 m/s", 34.0)):
            kw = dict(grid={"V": np.linspace(6.0, hi, n)}, t1=t1, progress=False)
            for path, threshold in (("engine", 10**30), ("block-start", 0)):
                _sweep.BLOCK_MIN_SAMPLES = threshold
                jax.clear_caches()
                start = time.perf_counter()
                r = jaxsbw.sweep(base, **kw)
                first = time.perf_counter() - start
                best = best_time(lambda kw=kw: jaxsbw.sweep(base, **kw).status, 2)
                rows[(label, path)] = dict(first_s=first, ms_per_scenario=best / n * 1e3,
                                           at_limit=int(np.sum(r.metrics["peak_motor_voltage"] >= 100.0 - 1e-9)))
    finally:
        _sweep.BLOCK_MIN_SAMPLES = saved
    return dict(n=n, t1=t1, rows=[dict(case=c, path=p, **v) for (c, p), v in rows.items()])


# Parameters the loop's dynamics depend on (the steering plant and the controller).
LOOP_PARAMETERS = ("ctrl_kp", "ctrl_kd", "ctrl_ki", "Caf", "Car", "Cf", "m", "Iz", "lf", "lr", "Jt", "Bt", "Ctr",
                   "Mr", "Br", "Jwm")


def gradient(smoke):
    """`jax.grad` of a 10-s trajectory's scalar with respect to P loop parameters (and to k2,
    which only the decoupled quarter car sees), by the engine's forward-mode Jacobian rule
    and by JAX's own reverse mode through the checkpointed loop."""
    t1 = 1.0 if smoke else 10.0
    base = jaxsbw.paper_params("dry", V=25.0)
    counts = (1, 4) if smoke else (1, 2, 4, 8, 16)

    def loss_of(names):
        def loss(xs):
            traj = jaxsbw.simulate(base.replace(**dict(zip(names, xs))), t1=t1)
            return jnp.mean(traj.feedback_torque**2) + jnp.mean(traj.motor_voltage**2)

        return loss, tuple(float(getattr(base, n)) for n in names)

    forward_fn, x = loss_of(("k2",))
    forward_jit = jax.jit(forward_fn)
    forward = best_time(lambda: forward_jit(x))
    rows = dict(forward_ms=forward * 1e3, rows=[])
    saved = _autodiff.MAX_JACOBIAN_COLUMNS
    for names in [("k2",)] + [LOOP_PARAMETERS[:k] for k in counts]:
        loss, x = loss_of(names)
        rule = jax.jit(jax.grad(loss))
        rule_s = best_time(lambda: rule(x))
        try:
            # Every derivative through JAX's own reverse mode. The compiled simulation caches
            # its traced derivative rule, so the caches go first.
            _autodiff.MAX_JACOBIAN_COLUMNS = 0
            jax.clear_caches()
            plain = jax.jit(jax.grad(loss))
            plain_s = best_time(lambda: plain(x))
        finally:
            _autodiff.MAX_JACOBIAN_COLUMNS = saved
            jax.clear_caches()
        rows["rows"].append(dict(parameters=list(names), rule_ratio=rule_s / forward, reverse_ratio=plain_s / forward))
    return rows


def main(*, smoke=False, only=SECTIONS, out=DEFAULT_OUT):
    results = dict(config=dict(smoke=smoke, cores=len(os.sched_getaffinity(0)), jax=jax.__version__,
                               loadavg=[list(os.getloadavg())]))
    runs = dict(schemes=lambda: schemes(0.5 if smoke else 2.0, 8 if smoke else 64, smoke),
                diffrax=lambda: diffrax_driven(0.5 if smoke else 10.0, smoke), layout=lambda: layout(smoke),
                chunks=lambda: chunks(smoke), block_start=lambda: block_start(smoke), gradient=lambda: gradient(smoke))
    for name in only:
        results[name] = runs[name]()
        results["config"]["loadavg"].append(list(os.getloadavg()))
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "engine_choices.json").write_text(json.dumps(results, indent=2, default=float) + "\n")
    table = markdown(results)
    print(table)
    (out / "engine_choices.md").write_text(table)
    return results


def markdown(r) -> str:
    c = r["config"]
    lines = [f"# engine choices ({c['cores']} cores, jax {c['jax']}; load average "
             + " -> ".join(f"{x[0]:.2f}" for x in c["loadavg"]) + ")", ""]
    if "schemes" in r:
        s = r["schemes"]
        lines += [f"## Nonlinear tires: scheme and steps per period (error against Dopri8 at rtol 1e-10 over "
                  f"{s['t1_reference']} s, wet, 22 m/s, 1.2 rad handwheel)", "",
                  "| scheme | steps per period | brush: error / peak | magic: error / peak | ms per 10-s scenario, "
                  "one core |", "|---|---|---|---|---|"]
        for row in s["rows"]:
            lines.append(f"| {'ETDRK4' if row['order'] == 4 else 'ETD2RK'} | {row['substeps']} "
                         f"| {row['error']['brush']:.1e} | {row['error']['magic']:.1e} "
                         f"| {row['ms_per_scenario_one_core']:.2f} |")
        lines.append("")
    if "diffrax" in r:
        lines += [f"## The exponential step driven by diffrax's `diffeqsolve` against a `lax.scan` "
                  f"({r['diffrax']['t1']} s, every state saved)", "",
                  "| scenarios | diffeqsolve (ms) | lax.scan (ms) | ratio | largest difference |", "|---|---|---|---|---|"]
        for B, row in r["diffrax"]["rows"].items():
            lines.append(f"| {B} | {row['diffeqsolve_ms']:.3g} | {row['scan_ms']:.3g} | {row['ratio']:.2f} "
                         f"| {row['max_difference']:.1e} |")
        lines.append("")
    if "layout" in r:
        lines += ["## One step of the 9 x 10 steering plant, microseconds per step", "",
                  "| scenarios | batched einsum, scenarios first | sum over columns, scenarios last |", "|---|---|---|"]
        for B, row in r["layout"].items():
            lines.append(f"| {B} | {row['einsum_scenarios_first_us']:.3g} | {row['columns_scenarios_last_us']:.3g} |")
        lines.append("")
    if "chunks" in r:
        lines += ["## Sine sweep, V 6-34 m/s: chunk size and worker threads (ms per scenario)", "",
                  "| chunk | 1 worker | 2 workers |", "|---|---|---|"]
        by = {(row["chunk"], row["workers"]): row["ms_per_scenario"] for row in r["chunks"]}
        for chunk in sorted({row["chunk"] for row in r["chunks"]}):
            lines.append(f"| {chunk} | {by[(chunk, 1)]:.3g} | {by[(chunk, 2)]:.3g} |")
        lines.append("")
    if "block_start" in r:
        b = r["block_start"]
        lines += [f"## The block-start path against the engine alone ({b['n']} sine scenarios of {b['t1']} s)", "",
                  "| scenarios | path | first call (s) | ms per scenario, repeated | at the voltage limit |",
                  "|---|---|---|---|---|"]
        for row in b["rows"]:
            lines.append(f"| {row['case']} | {row['path']} | {row['first_s']:.2f} | {row['ms_per_scenario']:.3g} "
                         f"| {row['at_limit']} |")
        lines.append("")
    if "gradient" in r:
        g = r["gradient"]
        lines += [f"## Gradient of a 10-s trajectory's scalar, over the forward run ({g['forward_ms']:.3g} ms)", "",
                  "| parameters | forward-mode Jacobian rule | JAX's reverse mode |", "|---|---|---|"]
        for row in g["rows"]:
            names = row["parameters"]
            label = names[0] if len(names) == 1 else f"{len(names)} loop parameters ({names[0]}, ...)"
            lines.append(f"| {label} | {row['rule_ratio']:.2f} | {row['reverse_ratio']:.2f} |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--smoke", action="store_true")
    parser.add_argument("--only", default=",".join(SECTIONS), help=f"comma-separated subset of {','.join(SECTIONS)}")
    parser.add_argument("--out", default=str(DEFAULT_OUT))
    a = parser.parse_args()
    main(smoke=a.smoke, only=tuple(a.only.split(",")), out=a.out)
