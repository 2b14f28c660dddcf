"""Parameter sweeps: thousands of scenarios through the engine in fixed-size chunks.

Each chunk is one call of the jit-compiled engine (`_engine.run`) on a batch of scenarios,
with running reductions for the metrics (`_observers.MetricsObserver`), so no trajectory is
stored unless asked for. The last chunk is padded, so any sweep size reuses one compilation.
XLA runs one engine call on one core (its time loop is sequential); on a CPU the chunks are
therefore run by `workers` threads side by side, and with several devices each chunk is split
over a mesh (`_simulation/sharding.py`). Large sweeps of the sine input (linear tire, Eq. 48) first take
the block-start path (`_engine/blocks.py`), and the engine runs again the scenarios whose voltage
reached its limit. docs/sweeps.md gives the measured choices.
"""

import functools
import os
import sys
import time
from collections.abc import Mapping
from concurrent.futures import ThreadPoolExecutor

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._config import require_x64
from .._engine import blocks as _blocks, metrics as _metrics
from .._engine.integrator import AbstractIntegrator, as_integrator
from .._engine.loop import run
from .._engine.observers import MetricsObserver, TrajectoryObserver
from .._engine.sampling import Traces, fades_in
from .._engine.state import within_bounds
from .._errors import Status
from .._model.loop import identical_signals
from .._model.params import Params
from .._model.tire import tire_model
from .process import enable_compilation_cache
from .scenarios import batched_params, describe_base, scenarios, take
from .sharding import gathered, mesh_of, put, sharded, size_of, spans_processes
from .sweep_result import SweepResult
from .validation import (
    check_driver_traces,
    check_int,
    check_road_feel,
    check_trace,
    check_traced_params,
    is_traced,
    output_grid,
)


class SweepOptions(eqx.Module):
    """The static set-up of one sweep's chunks (one compilation per distinct value)."""

    n: int = eqx.field(static=True)  # output samples
    decimation: int = eqx.field(static=True)  # controller periods per output interval
    specs: dict = eqx.field(static=True)  # metric name -> (signal, reduction)
    keep: bool = eqx.field(static=True)  # also return every signal
    integrator: AbstractIntegrator
    fade_in: bool = eqx.field(static=True, default=True)  # some scenario's sine fades in (`fades_in`)


def _after_start_possible(specs: dict, t1: float, default: bool) -> dict:
    """`specs`, less the metrics of the samples after the start transient when `t1` leaves
    none: left out of the default set, refused when asked for by name."""
    gated = [k for k, (sig, _) in specs.items() if sig == _metrics.AFTER_START]
    if not gated or float(t1) >= _metrics.START_TRANSIENT * (1 - 1e-12):
        return specs
    if default:
        return {k: v for k, v in specs.items() if k not in gated}
    raise ValueError(f"metric {gated[0]!r} reduces the samples after the start transient (t >= "
                     f"{_metrics.START_TRANSIENT:g} s), and t1={float(t1):g} has none; take t1 >= "
                     f"{_metrics.START_TRANSIENT:g} s, or peak_motor_current_incl_start")


def _chunk(rows, road_feel, options: SweepOptions):
    """Metrics (and, with `keep`, every signal) of one chunk of scenarios: `rows` is the
    chunk's `(params, traces)`."""
    params, traces = rows
    observer = TrajectoryObserver() if options.keep else MetricsObserver(options.specs, identical_signals(params))
    observed, status, _ = run(params, n=options.n, decimation=options.decimation, integrator=options.integrator,
                              road_feel=road_feel, observer=observer, traces=traces, fade_in=options.fade_in)
    if not options.keep:
        return observed, status, None
    t = jnp.arange(options.n, dtype=jnp.float64) * (options.decimation * params.ctrl_period)
    signals = _metrics.with_tracking_error(observed[0], params.v_max[:, None], t)  # name -> (B, n)
    metrics = {k: _metrics.reduce_samples(red, signals[sig], axis=-1) for k, (sig, red) in options.specs.items()}
    return metrics, status, signals


@eqx.filter_jit
def _run_chunk(rows, road_feel, options, mesh):
    return sharded(lambda r: _chunk(r, road_feel, options), mesh)(rows)


# A status the block-start path gives a row it cannot represent (the voltage reached the limit);
# the engine runs such rows again, so it never reaches a result.
_NEEDS_ENGINE = -1
# The block-start path runs at 1.6x the engine's rate on the sine input below the voltage limit
# and compiles in 0.5 s more (docs/sweeps.md): it pays from about this many samples of all
# scenarios together (10,000 scenarios of 10 s).
BLOCK_MIN_SAMPLES = 10**8


def _block_chunk(params: Params, road_feel, options: SweepOptions):
    metrics, voltage, (delta_fw, beta, x2) = _blocks.block_metrics(params, options.n, options.specs, road_feel)
    finite = jnp.all(jnp.stack([jnp.isfinite(v) for v in metrics.values()]), axis=0)
    status = jnp.where(within_bounds(delta_fw, beta, x2) & finite, Status.OK, Status.DIVERGED)
    # A row that reaches the limit, or whose sine fades in (a time-varying start), is the engine's.
    autonomous = (voltage < params.v_max) & (params.steer_fade_time == 0)
    status = jnp.where(autonomous, status, _NEEDS_ENGINE).astype(jnp.int32)
    return metrics, status, None


@eqx.filter_jit
def _run_block_chunk(params, road_feel, options, mesh):
    return sharded(lambda p: _block_chunk(p, road_feel, options), mesh)(params)


# The most scenarios one compiled call takes by default (chunk_size=None), by tire: measured over
# tire x sweep size x chunk (experiments/bench_chunks.py, docs/sweeps.md).
CHUNK_CAP = dict(linear=128, nonlinear=64)


def default_chunk(n: int, params: Params, workers: int) -> int:
    """The chunk of a sweep of `n` scenarios when `chunk_size` is not given: at most
    `CHUNK_CAP` for the tire, and small enough that every worker gets a chunk (each compiled
    call keeps one core busy). A power of two, so sweeps of nearby sizes share one compilation."""
    cap = CHUNK_CAP["nonlinear" if tire_model(params.tire).needs_forcing else "linear"]
    per_worker = max(1, n // max(1, workers))
    return min(cap, 1 << (per_worker.bit_length() - 1))


@functools.cache
def _pool(workers: int) -> ThreadPoolExecutor:
    """The threads that run a sweep's chunks side by side, kept from sweep to sweep: starting
    them cost about 0.25 ms a sweep, a fifth of its Python (docs/engine.md, "the sweep's fixed cost")."""
    return ThreadPoolExecutor(max_workers=workers, thread_name_prefix="jaxsbw-sweep")


def _default_workers(mesh) -> int:
    # One engine call keeps one core busy; CPU threads beside it use the others. A mesh of
    # several devices already runs its shards side by side.
    if size_of(mesh) > 1 or jax.devices()[0].platform != "cpu":
        return 1
    return max(1, len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1))


def sweep(
    base_params: Params,
    *,
    grid: Mapping | None = None,
    samples: Mapping | None = None,
    t1: float,
    dt: float | None = None,
    steering=None,
    road=None,
    steering_torque=None,
    metrics=None,
    chunk_size: int | None = None,
    keep_trajectories: bool = False,
    integrator: AbstractIntegrator | str = "exponential",
    road_feel=None,
    devices=None,
    workers: int | None = None,
    progress: bool = True,
    compilation_cache=None,
) -> SweepResult:
    """Simulate many scenarios of the coupled loop and reduce each to a few metrics.

    **Arguments:**

    - `base_params`: a [`jaxsbw.Params`][]; every field not swept keeps its value.
    - `grid`: `{name: values}`, every combination (row-major: the last name varies fastest).
    - `samples`: `{name: (n,) array}`, the given rows. Names are numeric `Params` fields;
      values are validated as `paper_params` validates them. The controller's period
      `ctrl_period` (s) may be swept too: the scenarios of each distinct period run as one
      sweep of their own (one compilation per period), concrete values only.
    - `t1`, `dt`: simulated time and output interval (s), `dt` a whole multiple of
      `ctrl_period` (of every swept period; default: each scenario's period); metrics reduce
      the samples of this grid.
    - `steering`, `road`: sampled inputs as in [`jaxsbw.simulate`][] (handwheel angles in rad,
      road heights in m, on the controller's grid): one trace for every scenario
      `(samples,)`, or one per scenario `(n_scenarios, samples)` in the order of the rows.
    - `steering_torque`: with `driver="torque"`, the driver's torque on the handwheel (N m) on
      the controller's grid, shaped as `steering` (it replaces the analytic torque).
    - `metrics`: `None` (all of `METRICS`), a sequence of names from `METRICS`, or a dict
      `name -> (signal, reduction)` with a signal of `METRIC_SIGNAL_UNITS` and a reduction of
      `REDUCTIONS` (`"peak"` = max |x|, `"rms"`, `"mean"`, `"max"`, `"min"`, `"final"`).
    - `chunk_size`: scenarios per compiled call (rounded up to a multiple of the device count);
      the last chunk is padded, so any sweep size reuses one compilation. Default: at most 128
      (linear tire) or 64 (brush, Magic Formula), a power of two, and small enough that every
      worker gets a chunk (docs/sweeps.md gives the measurements).
    - `keep_trajectories`: also return every signal on the grid, `(n, samples)` per signal.
    - `integrator`, `road_feel`: as [`jaxsbw.simulate`][].
    - `devices`: devices to shard each chunk over (default `jax.devices()`). Under
      `jax.distributed` that spans every host: each process makes the same call and gets the
      whole result (docs/sweeps.md); `jax.local_devices()` keeps a process to its own.
    - `workers`: chunks run side by side by that many threads (default: the number of CPU
      cores on one CPU device, else 1).
    - `progress`: print one line per chunk (from process 0 only).
    - `compilation_cache`: a directory for JAX's persistent compilation cache (or `None`).

    **Returns:** a [`jaxsbw.SweepResult`][]. A failed scenario has `ok = False`, its reason in
    `reasons`, and `nan` metrics; the sweep itself does not raise for it.

    **Raises:** `ValueError` for a bad argument, before any computation.

    Works under `jax.grad` and `jax.jacfwd` with respect to `base_params` or the swept values
    (with [`jaxsbw.Adaptive`][], forward mode needs `Adaptive(adjoint=diffrax.ForwardMode())`).
    """
    require_x64()
    if not isinstance(base_params, Params):
        raise ValueError(f"base_params must be a jaxsbw.Params (from paper_params), not {type(base_params).__name__}")
    chunk_size = None if chunk_size is None else check_int("chunk_size", chunk_size, 1)
    workers = None if workers is None else check_int("workers", workers, 1)
    road_feel = check_road_feel(road_feel)
    integrator = as_integrator(integrator)
    spec = grid if grid is not None else samples
    if isinstance(spec, Mapping) and "ctrl_period" in spec:
        swept = scenarios(grid, samples)
        n = next(iter(swept.values())).shape[0]
        return _sweep_periods(base_params, swept, n, dict(
            t1=t1, dt=dt, steering=steering, road=road, steering_torque=steering_torque, metrics=metrics, chunk_size=chunk_size,
            keep_trajectories=keep_trajectories, integrator=integrator, road_feel=road_feel, devices=devices, workers=workers, progress=progress,
            compilation_cache=compilation_cache))
    n_t, dt, decimation = output_grid(t1, dt, base_params.ctrl_period)
    specs = _after_start_possible(_metrics.metric_specs(metrics), t1, metrics is None)
    swept = scenarios(grid, samples)
    n = next(iter(swept.values())).shape[0] if swept else 1
    # Concrete leaves are NumPy arrays, so each chunk is sliced by NumPy (a jnp gather per leaf
    # and chunk cost about as much as a chunk's computation, measured).
    params = batched_params(base_params, swept, n)
    if is_traced((base_params, swept)):
        params = jax.tree.map(lambda x: x if isinstance(x, jax.core.Tracer) else np.asarray(x), params)
        # Traced parameters (a gradient through the sweep, eqx.tree_at values) are range-checked
        # in the graph, as simulate checks them; concrete ones were checked above.
        params = check_traced_params(params)
    if compilation_cache is not None:
        enable_compilation_cache(compilation_cache)
    mesh = mesh_of(devices)
    n_dev = size_of(mesh)
    workers = _default_workers(mesh) if workers is None else workers
    if chunk_size is None:
        chunk_size = default_chunk(n, base_params, workers)
    chunk = -(-chunk_size // n_dev) * n_dev
    periods = (n_t - 1) * decimation
    check_driver_traces(base_params, steering, steering_torque)
    traces = Traces(*(None if x is None else check_trace(name, x, periods=periods, ctrl_period=base_params.ctrl_period,
                                                         rows=n)
                      for name, x in (("steering", steering), ("road", road), ("steering_torque", steering_torque))))
    rows = (params, traces)
    traced = is_traced((base_params, swept, traces, road_feel))
    if traced and spans_processes(mesh):
        raise ValueError("gradients through a sweep over several processes are not supported; "
                         "pass devices=jax.local_devices()")
    options = SweepOptions(n=n_t, decimation=decimation, specs=specs, keep=bool(keep_trajectories),
                           integrator=integrator, fade_in=fades_in(params))
    progress = progress and jax.process_index() == 0
    start_time = time.perf_counter()

    def run_rows(rows, count, chunk_fn, label):
        """`chunk_fn` over the `count` scenarios of `rows` in chunks, side by side on the workers."""
        n_chunks = -(-count // chunk)
        done = []

        def one(i):
            out = gathered(chunk_fn(put(take(rows, i * chunk, chunk, count), mesh)), mesh)
            if not traced:
                out = jax.tree.map(np.asarray, out)  # wait here, so the progress line is true
            if progress:
                done.append(i)
                print(f"jaxsbw sweep: {label}chunk {len(done)}/{n_chunks} ({min(len(done) * chunk, count)}/{count} "
                      f"scenarios), {time.perf_counter() - start_time:.1f} s", file=sys.stderr, flush=True)
            return out

        if traced or workers == 1 or n_chunks == 1:
            pieces = [one(i) for i in range(n_chunks)]
        else:
            # JAX releases the GIL while a compiled call runs: the threads keep every core busy.
            pieces = list(_pool(min(workers, n_chunks)).map(one, range(n_chunks)))
        cat = (lambda xs: jnp.concatenate(xs)[:count]) if traced else (lambda xs: np.concatenate(xs)[:count])
        metrics_part = {k: cat([pc[0][k] for pc in pieces]) for k in specs}
        traj_part = None if pieces[0][2] is None else {k: cat([pc[2][k] for pc in pieces]) for k in pieces[0][2]}
        return metrics_part, cat([pc[1] for pc in pieces]), traj_part

    engine_fn = lambda p: _run_chunk(p, road_feel, options, mesh)  # noqa: E731
    # The block-start path steps from output sample to output sample, so it sees the voltage
    # only there: it needs every controller sample to be an output sample.
    use_blocks = (integrator.block_method and _blocks.applies(base_params, road_feel) and not options.keep
                  and decimation == 1 and not traced and n * (n_t - 1) >= BLOCK_MIN_SAMPLES
                  # it splits the run at the start transient's end for the metrics after it
                  and (2 <= _metrics.start_sample(base_params.ctrl_period) <= n_t - 2
                       or all(sig != _metrics.AFTER_START for sig, _ in specs.values()))
                  and all(x is None for x in traces))
    if use_blocks:
        metrics_out, status, traj = run_rows(params, n, lambda p: _run_block_chunk(p, road_feel, options, mesh), "block-start ")
        redo = np.flatnonzero(status == _NEEDS_ENGINE)
        if redo.size:  # the rows whose voltage reached the limit, through the engine
            sub = jax.tree.map(lambda x: x[redo], rows)
            m, st, _ = run_rows(sub, redo.size, engine_fn, "at the voltage limit: ")
            for k in specs:
                metrics_out[k][redo] = m[k]
            status[redo] = st
    else:
        metrics_out, status, traj = run_rows(rows, n, engine_fn, "")
    where = jnp.where if traced else np.where
    # A NaN metric with the state in bounds: a signal became NaN, which is a failure too.
    finite = np.all(np.stack([np.isfinite(np.asarray(v)) for v in metrics_out.values()]), axis=0) if not traced \
        else jnp.all(jnp.stack([jnp.isfinite(v) for v in metrics_out.values()]), axis=0)
    status = where((status == Status.OK) & ~finite, Status.NONFINITE_SIGNAL, status).astype(status.dtype)
    good = status == Status.OK
    # Never a number that looks like a result for a failed scenario.
    metrics_out = {k: where(good, v, np.nan) for k, v in metrics_out.items()}
    return SweepResult(
        params=dict(swept) if traced else {k: np.asarray(v) for k, v in swept.items()},
        metrics=metrics_out,
        status=status,
        metric_specs=specs,
        trajectories=traj,
        t1=float(t1),
        dt=dt,
        base_description=describe_base(base_params, swept, steering, road, steering_torque),
    )


def _sweep_periods(base_params: Params, swept: dict, n: int, kwargs: dict) -> SweepResult:
    """`sweep` with `ctrl_period` among the swept names: one sweep per distinct period (the
    period fixes the number of controller steps, so each is its own compiled program), the
    rows put back in the caller's order."""
    if is_traced((base_params, swept, kwargs["road_feel"])):
        raise ValueError("ctrl_period cannot be swept under a JAX transformation (it fixes the number of "
                         "controller steps); sweep it with concrete values")
    if any(kwargs[k] is not None for k in ("steering", "road", "steering_torque")):
        raise ValueError("ctrl_period cannot be swept with steering=, road= or steering_torque= traces (they are sampled on one "
                         "controller grid); run one sweep per period")
    periods = np.asarray(swept["ctrl_period"])
    rest = {k: np.asarray(v) for k, v in swept.items() if k != "ctrl_period"}
    # Validate every row (and every period against t1 and dt) before any computation.
    batched_params(base_params, rest, n)
    groups = []
    for period in np.unique(periods):
        base_params.replace(ctrl_period=float(period))
        n_t, _, _ = output_grid(kwargs["t1"], kwargs["dt"], float(period))
        groups.append((float(period), np.flatnonzero(periods == period), n_t))
    if kwargs["keep_trajectories"] and len({g[2] for g in groups}) > 1:
        raise ValueError("keep_trajectories=True with several ctrl_period values needs one output grid: give dt= "
                         "as a common multiple of the periods")
    metrics_out, status, traj, dt_out = None, np.zeros(n, np.int32), None, None
    for period, rows, _ in groups:
        base = base_params.replace(ctrl_period=float(period))
        # With the period swept alone, its rows are one scenario each: run it once.
        part = sweep(base, samples={k: v[rows] for k, v in rest.items()}, **kwargs) if rest else sweep(base, **kwargs)
        if metrics_out is None:
            metrics_out = {k: np.full(n, np.nan) for k in part.metrics}
            specs = part.metric_specs
            if part.trajectories is not None:
                traj = {k: np.zeros((n,) + np.shape(v)[1:]) for k, v in part.trajectories.items()}
        for k, v in part.metrics.items():
            metrics_out[k][rows] = np.asarray(v)
        status[rows] = np.asarray(part.status)
        if traj is not None:
            for k, v in part.trajectories.items():
                traj[k][rows] = np.asarray(v)
        # Without dt= each period is its own output interval: then the result's dt is nan.
        dt_out = part.dt if dt_out is None or dt_out == part.dt else float("nan")
    return SweepResult(params={k: np.asarray(v) for k, v in swept.items()}, metrics=metrics_out, status=status,
                       metric_specs=specs, trajectories=traj, t1=float(kwargs["t1"]), dt=dt_out,
                       base_description=describe_base(base_params, swept, kwargs["steering"], kwargs["road"],
                                                      kwargs["steering_torque"]))
