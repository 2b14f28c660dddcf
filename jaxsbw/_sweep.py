"""Parameter sweeps: thousands of scenarios in fixed-size, jit-compiled, sharded chunks.

Two integrators sit behind [`jaxsbw.sweep`][]:

- **exact** (the fast path). Below the voltage limit the closed loop is linear and its
  sinusoidal inputs are themselves the solution of a linear ODE (two harmonic oscillators), so
  the augmented 18-state system `dz/dt = M z` is autonomous and its exact discretisation on
  the output grid is `z_{k+1} = expm(M dt) z_k`: one 18 x 18 matrix-vector product per sample,
  exact to rounding whatever the stiffness. It applies to the sine steering input (sine or
  flat road) while the controller's voltage stays inside `v_max`; every sample's voltage is
  checked, and a scenario that reaches the limit is handed to the ODE path.
- **ode**: diffrax (Tsit5 by default, as `jaxsbw.simulate`) over one batched state of shape
  `(chunk, 14)`: the vector field is vmapped inside the term and the chunk shares one adaptive
  step, whose error norm is the *largest* per-scenario RMS error, so every scenario meets the
  tolerance (the default RMS over the batch would let one scenario's error be averaged away).
  A shared step has a price, documented in docs/sweeps.md: one stiff scenario shrinks the step
  of its whole chunk, and one failure would stop it. Failures are kept local by freezing
  (zero derivative) each scenario as soon as its state leaves the physical bounds of
  `jaxsbw.simulate`'s divergence event, and by re-running a chunk whose shared solve fails
  (step limit, step-size collapse) as a `vmap` over per-scenario solves, each with its own
  step control and status.

Metrics are reductions over the 1 kHz output grid (the samples `jaxsbw.simulate` returns):
the exact path accumulates them in the time loop without storing trajectories; the ODE path
saves only the signals the metrics need.
"""

import dataclasses
import math
import os
import sys
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import diffrax
import equinox as eqx
import equinox.internal as eqxi
import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from ._actuator import actuator_state_space
from ._bicycle import bicycle_state_space
from ._config import require_x64
from ._errors import (
    STATUS_DIVERGED,
    STATUS_MAX_STEPS,
    STATUS_MESSAGES,
    STATUS_OK,
    STATUS_SOLVER_FAILED,
)
from ._inputs import steering_discontinuities
from ._io import atomic_path, write_csv
from ._loop import N_STATES, closed_loop_vector_field, loop_signals
from ._params import Params, numeric_names
from ._quarter_car import quarter_car_state_space
from ._simulate import DIVERGENCE_BOUNDS, SIGNAL_UNITS, _grid, _options, out_of_bounds

# Only with method="exact": a scenario the exact path cannot represent is reported, not run.
STATUS_NEEDS_ODE = 4
SWEEP_STATUS_MESSAGES = {
    **STATUS_MESSAGES,
    STATUS_NEEDS_ODE: (
        "the motor voltage reaches v_max (or the input is not a sine), so the loop is not "
        "linear and method='exact' does not apply; use method='auto' or 'ode'"
    ),
}

# Signals a metric can reduce: everything `jaxsbw.simulate` records, plus the tracking error.
SWEEP_SIGNAL_UNITS = {**{k: v for k, v in SIGNAL_UNITS.items() if k != "t"}, "tracking_error": "rad"}
REDUCTIONS = ("peak", "rms", "mean", "max", "min", "final")

# name -> (signal, reduction); "peak" is max |signal| over the samples, "rms" the root mean square.
METRICS = dict(
    peak_feedback_torque=("feedback_torque", "peak"),
    rms_feedback_torque=("feedback_torque", "rms"),
    peak_tau_e=("tau_e", "peak"),
    peak_x2=("x2", "peak"),
    tracking_rms_error=("tracking_error", "rms"),
    peak_motor_voltage=("motor_voltage", "peak"),
    peak_motor_current=("motor_current", "peak"),
)

METHODS = ("auto", "exact", "ode", "ode_vmap")
PATH_EXACT, PATH_ODE, PATH_ODE_VMAP = 0, 1, 2
PATH_NAMES = ("exact", "ode", "ode_vmap")

# The exact path is trusted while every sample's voltage stays this far inside the limit: the
# voltage between two 1-ms samples cannot reach v_max from 1% below it in this loop (its
# fastest mode, 3200 rad/s, is mostly the electrical one, which the voltage does not follow).
CLIP_MARGIN = 0.01

N_AUG = N_STATES + 4  # loop states + steering oscillator (2) + road oscillator (2)


class SweepResult(eqx.Module):
    """The outcome of [`jaxsbw.sweep`][]: one row per scenario.

    **Fields:**

    - `params`: swept name -> `(n,)` float64 array of its values (SI units, as `Params`).
    - `metrics`: metric name -> `(n,)` float64 array; `nan` where the scenario failed.
    - `status`: `(n,)` int32 status code (0 = ok; see `reasons`).
    - `path`: `(n,)` int32: which integrator produced the row (0 exact, 1 batched ODE,
      2 per-scenario ODE after a failed shared solve), see `PATH_NAMES`.
    - `metric_specs`: metric name -> `(signal, reduction)`.
    - `trajectories`: `None`, or signal name -> `(n, samples)` array with `keep_trajectories=True`.
    - `t1`, `dt`: the simulated time and the sampling interval (s).
    """

    params: dict
    metrics: dict
    status: Any
    path: Any
    metric_specs: dict = eqx.field(static=True)
    trajectories: dict | None
    t1: float = eqx.field(static=True)
    dt: float = eqx.field(static=True)
    # The unswept parameters as "name=value ..." (empty when they were traced), for the CSV.
    base_description: str = eqx.field(static=True, default="")

    @property
    def n(self) -> int:
        return int(np.shape(self.status)[0])

    @property
    def ok(self):
        """Boolean `(n,)`: `True` where the scenario's solve succeeded."""
        return np.asarray(self.status) == STATUS_OK

    @property
    def reasons(self) -> list[str]:
        """Per scenario: `"ok"`, or why it failed."""
        return [SWEEP_STATUS_MESSAGES[int(s)] for s in np.asarray(self.status)]

    def failures(self) -> dict[int, str]:
        """Index -> reason, for the failed scenarios only."""
        status = np.asarray(self.status)
        return {int(i): SWEEP_STATUS_MESSAGES[int(status[i])] for i in np.flatnonzero(status != STATUS_OK)}

    def units(self) -> dict[str, str]:
        units = {k: Params.describe()[k]["unit"] for k in self.params}
        units.update({k: SWEEP_SIGNAL_UNITS[s] for k, (s, _) in self.metric_specs.items()})
        return units

    def save(self, directory, name: str = "sweep") -> dict[str, Path]:
        """Write `name.npz` (every array, plus status and reasons) and `name.csv` (parameters,
        metrics, ok and status, one row per scenario) to `directory`, atomically.

        **Returns:** `{"npz": path, "csv": path}`.
        """
        directory = Path(directory)
        units = self.units()
        arrays = {f"param_{k}": np.asarray(v) for k, v in self.params.items()}
        arrays.update({f"metric_{k}": np.asarray(v) for k, v in self.metrics.items()})
        arrays.update(status=np.asarray(self.status), path=np.asarray(self.path), ok=self.ok)
        arrays["reasons"] = np.asarray(self.reasons)
        arrays["units"] = np.asarray([f"{k}={u}" for k, u in units.items()])
        arrays["t1"], arrays["dt"] = np.float64(self.t1), np.float64(self.dt)
        if self.trajectories is not None:
            arrays.update({f"trajectory_{k}": np.asarray(v) for k, v in self.trajectories.items()})
        npz = directory / f"{name}.npz"
        with atomic_path(npz) as tmp:
            with open(tmp, "wb") as f:
                np.savez(f, **arrays)
        columns = {**{k: np.asarray(v) for k, v in self.params.items()}}
        columns.update({k: np.asarray(v) for k, v in self.metrics.items()})
        columns["ok"] = self.ok.astype(np.float64)
        columns["status"] = np.asarray(self.status).astype(np.float64)
        codes = sorted({int(s) for s in np.asarray(self.status)})
        from . import __version__

        comment = f"jaxsbw {__version__} sweep: {self.n} scenarios, t1={self.t1} s, dt={self.dt} s\n"
        if self.base_description:
            comment += f"other parameters: {self.base_description}\n"
        comment += "\n".join(
            f"status {c}: {SWEEP_STATUS_MESSAGES[c]}" for c in codes
        )
        csv = directory / f"{name}.csv"
        write_csv(csv, columns, units, comment=comment)
        return dict(npz=npz, csv=csv)


def _describe_base(base_params: Params, swept) -> str:
    from ._params import numeric_names

    if _is_traced(base_params):
        return ""
    values = [f"{n}={float(getattr(base_params, n)):g}" for n in numeric_names() if n not in swept]
    structure = [f"{f}={getattr(base_params, f)}" for f in ("steer_input", "road_input", "tire")]
    return " ".join(values + structure)


def enable_compilation_cache(directory=None) -> str:
    """Turn on JAX's persistent compilation cache, so a second process skips compilation.

    `directory` defaults to `$JAXSBW_CACHE_DIR` or `~/.cache/jaxsbw/xla`. Returns the path.
    """
    if directory is None:
        directory = os.environ.get("JAXSBW_CACHE_DIR") or Path.home() / ".cache" / "jaxsbw" / "xla"
    directory = str(Path(directory).expanduser())
    Path(directory).mkdir(parents=True, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", directory)
    # Cache every compiled chunk, not only the ones that took over a second.
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    return directory


def keep_host_memory() -> bool:
    """Stop glibc's `malloc` from handing large freed blocks back to the operating system.

    XLA CPU allocates each call's temporary buffers afresh. glibc serves blocks over its mmap
    threshold (128 KiB to 32 MiB, adaptive) with `mmap` and unmaps them on free, so every call
    page-faults its buffers in again: measured, a quarter of a sweep chunk's time on this
    project's CPU (docs/sweeps.md). With the mmap and trim thresholds at 1 GiB, freed blocks
    stay in the heap and are reused. Process-wide and irreversible; the cost is that the
    process keeps its peak memory. `jaxsbw sweep` calls it. Returns `False` (and does
    nothing) where the C library is not glibc.
    """
    import ctypes
    import platform

    if platform.system() != "Linux" or platform.libc_ver()[0] != "glibc":
        return False
    libc = ctypes.CDLL("libc.so.6")
    M_TRIM_THRESHOLD, M_MMAP_THRESHOLD = -1, -3
    return bool(libc.mallopt(M_MMAP_THRESHOLD, 1 << 30)) and bool(libc.mallopt(M_TRIM_THRESHOLD, 1 << 30))


# ---------------------------------------------------------------------------------------------
# Scenarios
# ---------------------------------------------------------------------------------------------


def _as_values(name, values) -> Any:
    if isinstance(values, (str, bytes)) or isinstance(values, Mapping):
        raise ValueError(f"values of {name!r} must be a sequence or array of numbers, not {type(values).__name__}")
    if isinstance(values, jax.Array):
        arr = values
    else:
        try:
            arr = np.asarray(values, dtype=np.float64)
        except (TypeError, ValueError):
            raise ValueError(f"values of {name!r} must be numbers, got {values!r}") from None
    if arr.ndim != 1 or arr.shape[0] == 0:
        raise ValueError(f"values of {name!r} must be a non-empty 1-D sequence, got shape {tuple(arr.shape)}")
    return jnp.asarray(arr, dtype=jnp.float64)


def _check_names(names) -> None:
    allowed = numeric_names()
    for name in names:
        if name not in allowed:
            raise ValueError(f"unknown or non-numeric parameter {name!r}; sweepable names: {', '.join(allowed)}")


def _scenarios(grid, samples) -> dict:
    """Swept name -> `(n,)` values: every combination of `grid`, or the rows of `samples`."""
    if grid is not None and samples is not None:
        raise ValueError("give grid= or samples=, not both")
    spec = grid if grid is not None else samples
    if spec is None:
        return {}
    if not isinstance(spec, Mapping) or not spec:
        raise ValueError("grid= and samples= must be non-empty dicts of parameter name -> values")
    _check_names(spec)
    values = {k: _as_values(k, v) for k, v in spec.items()}
    if samples is not None:
        lengths = {k: v.shape[0] for k, v in values.items()}
        if len(set(lengths.values())) != 1:
            raise ValueError(f"every samples= array must have the same length, got {lengths}")
        return values
    # Row-major: the last name varies fastest, as itertools.product.
    mesh = jnp.meshgrid(*values.values(), indexing="ij")
    return {k: m.reshape(-1) for k, m in zip(values, mesh)}


def _batched_params(base: Params, swept: dict, n: int) -> Params:
    """One `Params` whose numeric leaves are `(n,)`; validated as `paper_params` validates."""
    fields = {f.name: getattr(base, f.name) for f in dataclasses.fields(base)}
    for name in numeric_names():
        value = swept[name] if name in swept else jnp.broadcast_to(jnp.asarray(fields[name]), (n,))
        fields[name] = value
    return Params(**fields)  # __check_init__ checks every concrete value, naming the bad one


def _take(params: Params, start: int, size: int, n: int) -> Params:
    """Rows `start .. start + size` of a batched Params, padded by repeating the last row."""
    idx = np.minimum(np.arange(start, start + size), n - 1)
    return jax.tree.map(lambda x: x[idx], params)


# ---------------------------------------------------------------------------------------------
# Metrics: one reduction per metric over the samples
# ---------------------------------------------------------------------------------------------


def _metric_specs(metrics) -> dict:
    if metrics is None:
        return dict(METRICS)
    if isinstance(metrics, str):
        metrics = [metrics]
    if isinstance(metrics, Mapping):
        specs = dict(metrics)
    else:
        specs = {}
        for name in metrics:
            if name not in METRICS:
                raise ValueError(f"unknown metric {name!r}; known: {', '.join(METRICS)} (or pass a dict "
                                 "name -> (signal, reduction))")
            specs[name] = METRICS[name]
    if not specs:
        raise ValueError("metrics= must name at least one metric")
    for name, spec in specs.items():
        if not (isinstance(spec, tuple) and len(spec) == 2):
            raise ValueError(f"metric {name!r}: give (signal, reduction), got {spec!r}")
        signal, reduction = spec
        if signal not in SWEEP_SIGNAL_UNITS:
            raise ValueError(f"metric {name!r}: unknown signal {signal!r}; known: {', '.join(SWEEP_SIGNAL_UNITS)}")
        if reduction not in REDUCTIONS:
            raise ValueError(f"metric {name!r}: unknown reduction {reduction!r}; known: {', '.join(REDUCTIONS)}")
    return specs


def _signals(t, y, p: Params, road_feel) -> dict:
    s = loop_signals(t, y, p, road_feel)
    s["tracking_error"] = s["delta_ref"] - s["delta_fw"]
    return s


# Running accumulators for the exact path's time loop: init from the first sample, update per
# sample, finish with the sample count.
def _acc_init(red, x):
    return {"peak": jnp.abs(x), "rms": x * x, "mean": x}.get(red, x)


def _acc_update(red, acc, x):
    if red == "peak":
        return jnp.maximum(acc, jnp.abs(x))
    if red == "rms":
        return acc + x * x
    if red == "mean":
        return acc + x
    if red == "max":
        return jnp.maximum(acc, x)
    if red == "min":
        return jnp.minimum(acc, x)
    return x  # final


def _acc_finish(red, acc, n):
    if red == "rms":
        return jnp.sqrt(acc / n)
    if red == "mean":
        return acc / n
    return acc


def _reduce(red, xs):
    """The same reductions over a saved `(samples, batch)` array (ODE path)."""
    if red == "peak":
        return jnp.max(jnp.abs(xs), axis=0)
    if red == "rms":
        return jnp.sqrt(jnp.mean(xs * xs, axis=0))
    if red == "mean":
        return jnp.mean(xs, axis=0)
    if red == "max":
        return jnp.max(xs, axis=0)
    if red == "min":
        return jnp.min(xs, axis=0)
    return xs[-1]


# Bookkeeping reductions every path needs: voltage (for the exact path's validity) and the
# divergence bounds of `jaxsbw.simulate`.
_CHECKS = dict(
    motor_voltage=("motor_voltage", "peak"),
    delta_fw=("delta_fw", "peak"),
    beta=("beta", "peak"),
    x2=("x2", "peak"),
)


def _within_bounds(checks):
    return (
        (checks["delta_fw"] <= DIVERGENCE_BOUNDS["delta_fw"])
        & (checks["beta"] <= DIVERGENCE_BOUNDS["beta"])
        & (checks["x2"] <= DIVERGENCE_BOUNDS["x2"])
    )  # False for nan as well


# ---------------------------------------------------------------------------------------------
# Exact path: zero-order-hold-free exact discretisation of the augmented linear system
# ---------------------------------------------------------------------------------------------


def _rows(p: Params):
    # Controller voltage (without its clip) and aligning moment (Eq. 31) as rows over z.
    _, _, C_bic, D_bic = bicycle_state_space(p)
    ws = 2 * jnp.pi * p.steer_freq
    rate_gain = p.ctrl_ff * p.Kwm / (p.Gr * p.Gmr) + p.ctrl_kd
    v_row = jnp.zeros(N_AUG)
    v_row = v_row.at[14].set(p.ctrl_kp / p.steering_ratio).at[15].set(rate_gain * ws / p.steering_ratio)
    v_row = v_row.at[6].set(-p.ctrl_kp).at[13].set(p.ctrl_ki).at[5].set(-p.ctrl_kd / p.Jt)
    tau_row = jnp.zeros(N_AUG).at[6].set(D_bic[0, 0]).at[7].set(C_bic[0, 0]).at[8].set(C_bic[0, 1])
    return v_row, tau_row


def augmented_matrix(p: Params):
    """`M` (18 x 18) with `dz/dt = M z` for `z = (loop state (14), a_s sin, a_s cos,
    w_amp sin, w_amp cos)` of the steering and road oscillators; valid below the voltage limit.

    The same equations as `closed_loop_vector_field` (tests check `M z` against it): actuator,
    Eqs. (3)-(9) and (13); bicycle, Eqs. (17)-(23) and (31); quarter car, Eqs. (32)-(33); the
    controller of `jaxsbw/_controller.py` without its clip.
    """
    A_act, B_act, _, _ = actuator_state_space(p)
    A_bic, B_bic, _, _ = bicycle_state_space(p)
    A_qc, B_qc, _, _ = quarter_car_state_space(p)
    v_row, tau_row = _rows(p)
    ws = 2 * jnp.pi * p.steer_freq
    wr = 2 * jnp.pi * p.road_freq
    M = jnp.zeros((N_AUG, N_AUG))
    M = M.at[0:7, 0:7].set(A_act)
    M = M.at[0:7, :].add(jnp.outer(B_act[:, 0], v_row) + jnp.outer(B_act[:, 1], tau_row))
    M = M.at[7:9, 7:9].set(A_bic).at[7:9, 6].add(B_bic[:, 0])
    M = M.at[9:13, 9:13].set(A_qc).at[9:13, 16].add(B_qc[:, 0]).at[9:13, 17].add(B_qc[:, 1] * wr)
    M = M.at[13, 6].set(-1.0).at[13, 14].set(1.0 / p.steering_ratio)
    M = M.at[14, 15].set(ws).at[15, 14].set(-ws)
    if p.road_input == "sine":
        M = M.at[16, 17].set(wr).at[17, 16].set(-wr)
    return M


def output_matrix(p: Params, names=None):
    """`C` with `signals = C z` (rows in the order of `names`, default `SWEEP_SIGNAL_UNITS`):
    every signal of `loop_signals` (Eq. 48 road feel, voltage unclipped) is linear in `z`."""
    v_row, tau_row = _rows(p)
    e = jnp.eye(N_AUG)
    current = 100.0 * p.a * e[11] + p.b * e[6] + p.c * tau_row  # Eq. (48), X2 in cm
    rows = dict(
        delta_sw=e[14],
        delta_ref=e[14] / p.steering_ratio,
        delta_fw=e[6],
        beta=e[7],
        yaw_rate=e[8],
        alpha_f=e[6] - e[7] - (p.lf / p.V) * e[8],  # Eq. (17)
        lateral_acceleration=p.V * (augmented_matrix(p)[7] + e[8]),
        tau_e=tau_row,
        x1=e[9],
        x2=e[11],
        w=e[16],
        motor_voltage=v_row,
        motor_current=e[0] / p.Lwa,
        road_feel_current=current,
        feedback_torque=p.Kwm * current,  # Eq. (49)
        tracking_error=e[14] / p.steering_ratio - e[6],
    )
    return jnp.stack([rows[k] for k in (SWEEP_SIGNAL_UNITS if names is None else names)])


def _initial_z(p: Params):
    z = jnp.zeros(N_AUG).at[15].set(p.steer_amp)
    if p.road_input == "sine":
        z = z.at[17].set(p.w_amp)
    return z


def _transition(params: Params, dt):
    """`Phi = expm(M dt)` for a batch of scenarios, `(B, 18, 18)`."""
    # Balance first: the states span ~10 decades of scale (flux linkage vs momenta), and expm's
    # scaling and squaring is accurate relative to the norm of the matrix it is given.
    M = jax.vmap(augmented_matrix)(params) * dt
    # One scaling for the chunk, from the largest magnitude of each entry: the spread of scales
    # comes from the units of the states, which every scenario shares (and it costs 1/B).
    d = _balance(jnp.max(jnp.abs(M), axis=0))
    return d[:, None] * _expm(M * (1 / d)[:, None] * d[None, :]) / d[None, :]


# Taylor polynomial of degree 16 on A / 2^s with ||A / 2^s||_1 <= 0.82, then s squarings: the
# truncation error ||X||^17 / 17! is below 2^-53 there. By measurement this is ~3x faster than
# `jax.scipy.linalg.expm` under vmap, which evaluates every Pade degree's branch and all 16
# possible squarings for every scenario (a batched condition becomes a select), and it needs
# no linear solve. Scenario b takes its own s_b; the loop runs max_b s_b times.
_TAYLOR_THETA = 0.82
_TAYLOR_COEFFICIENTS = [1.0 / math.factorial(k) for k in range(17)]


def _expm(A):
    norm = jnp.max(jnp.sum(jnp.abs(A), axis=-2), axis=-1)  # 1-norm per scenario
    s = jax.lax.stop_gradient(jnp.maximum(0.0, jnp.ceil(jnp.log2(norm / _TAYLOR_THETA))))
    s = jnp.where(jnp.isfinite(s), s, 0.0).astype(jnp.int32)  # non-finite M: nan Phi, marked later
    X = A * jnp.exp2(-s.astype(A.dtype))[:, None, None]
    c = _TAYLOR_COEFFICIENTS
    eye = jnp.eye(A.shape[-1], dtype=A.dtype)
    X2 = _bmm(X, X)
    X3 = _bmm(X2, X)
    X4 = _bmm(X2, X2)

    def block(i):  # c_{4i} I + c_{4i+1} X + c_{4i+2} X^2 + c_{4i+3} X^3
        return c[4 * i] * eye + c[4 * i + 1] * X + c[4 * i + 2] * X2 + c[4 * i + 3] * X3

    R = block(3) + c[16] * X4  # Paterson-Stockmeyer: Horner in X^4
    for i in (2, 1, 0):
        R = block(i) + _bmm(X4, R)

    def square(carry):
        i, R = carry
        return i + 1, jnp.where((i < s)[:, None, None], _bmm(R, R), R)

    _, R = eqxi.while_loop(lambda carry: carry[0] < jnp.max(s), square, (0, R), max_steps=64, kind="checkpointed")
    return R


def _balance(M, iterations=8):
    # Osborne's diagonal balancing (powers of two, so it is exact): equalise row and column norms.
    d = jnp.ones(M.shape[0])
    off = M * (1 - jnp.eye(M.shape[0]))
    for _ in range(iterations):
        B = off * (1 / d)[:, None] * d[None, :]
        c = jnp.sqrt(jnp.sum(B * B, axis=0))
        r = jnp.sqrt(jnp.sum(B * B, axis=1))
        f = jnp.where((c > 0) & (r > 0), jnp.sqrt(r / jnp.where(c > 0, c, 1.0)), 1.0)
        d = d * jnp.exp2(jnp.round(jnp.log2(f)))
    return jax.lax.stop_gradient(d)


# The exact path's time loop, by measurement (docs/sweeps.md, experiments/bench_sweep.py):
# stepping z_{k+1} = Phi z_k one sample at a time is a batch of tiny 18 x 18 matrix-vector
# products, bound by per-step overhead (~10 GFLOP/s on a 125 GFLOP/s CPU). Instead:
#  - the state is advanced only to block starts z_{jL} (a scan of Phi^L products);
#  - the L samples of signal k after a block start are the rows of
#    G_k = [C_k Phi; C_k Phi^2; ...; C_k Phi^L] (L x 18) times z_{jL};
#  - the signals of one reduction are stacked, and their product with [z_0, z_L, ...] is
#    reduced at once (max |x|, sum x^2, ...): XLA CPU fuses the small-contraction product into
#    the reduction (YNNPACK), so samples are never stored and the kernel runs near half the
#    CPU's GEMM rate (profiled); a mask or a second consumer inside that fusion breaks it.
EXACT_BLOCK = 64  # samples per block, L
EXACT_GROUP = 3  # signals per fused product-reduction
EXACT_SEGMENT = 256  # blocks per segment at most: bounds memory to chunk x 18 x segment doubles


def _exact_chunk(params: Params, road_feel, n: int, dt: float, specs: dict, keep: bool):
    """Metrics of a chunk by the exact discretisation; also the validity of each row."""
    Phi = _transition(params, dt)  # (B, 18, 18)
    z0 = jax.vmap(_initial_z)(params)  # (B, 18)
    names = tuple(SWEEP_SIGNAL_UNITS) if keep else tuple(
        sorted({s for s, _ in specs.values()} | {s for s, _ in _CHECKS.values()})
    )
    all_specs = {**{f"m_{k}": v for k, v in specs.items()}, **{f"c_{k}": v for k, v in _CHECKS.items()}}
    if road_feel is None:
        s0, acc, traj = _exact_linear(params, Phi, z0, n, names, all_specs, keep)
    else:
        s0, acc, traj = _exact_signals(params, Phi, z0, n, dt, names, all_specs, keep, road_feel)
    out = {k: _acc_finish(red, acc[k], n) for k, (_, red) in all_specs.items()}
    metrics = {k: out[f"m_{k}"] for k in specs}
    checks = {k: out[f"c_{k}"] for k in _CHECKS}
    linear = checks["motor_voltage"] < params.v_max * (1 - CLIP_MARGIN)
    finite = jnp.all(jnp.stack([jnp.isfinite(v) for v in metrics.values()]), axis=0)
    within = _within_bounds(checks) & finite
    status = jnp.where(within, STATUS_OK, STATUS_DIVERGED)
    status = jnp.where(linear, status, STATUS_NEEDS_ODE).astype(jnp.int32)
    return metrics, status, traj


def _acc_block(red, acc, x, axes=None):
    # Fold samples x (B, ...) over `axes` (default all but the first) into an accumulator
    # (`None`: just reduce). Padding never reaches here: padded blocks have neutral starts.
    if red == "peak":
        x = jnp.abs(x)
    elif red == "rms":
        x = x * x
    return _fold(red, acc, x, axes)


def _fold(red, acc, x, axes=None):
    # Reduce partial results x (absolute values for "peak", squares for "rms") into acc.
    axes = tuple(range(1, x.ndim)) if axes is None else axes
    if red in ("peak", "max"):
        part = jnp.max(x, axis=axes)
        return part if acc is None else jnp.maximum(acc, part)
    if red in ("rms", "mean"):
        part = jnp.sum(x, axis=axes)
        return part if acc is None else acc + part
    if red == "min":
        part = jnp.min(x, axis=axes)
        return part if acc is None else jnp.minimum(acc, part)
    raise AssertionError(red)  # "final" is read directly


def _bmm(x, y):
    """`x @ y` per scenario: `x` `(B, m, j)` or `(B, k, m, j)`, `y` `(B, j, i)`."""
    if x.ndim == 3:
        return jnp.einsum("bmj,bji->bmi", x, y)
    return jnp.einsum("bkmj,bji->bkmi", x, y)


def _bmv(x, z):
    return jnp.einsum("bij,bj->bi", x, z)


class _Powers:
    """`base^k` for a batch of matrices, squarings computed once and shared."""

    def __init__(self, base):
        self.squares = [base]  # base^(2^i)

    def square(self, i):
        while len(self.squares) <= i:
            self.squares.append(_bmm(self.squares[-1], self.squares[-1]))
        return self.squares[i]

    def __call__(self, k):
        result, i = None, 0
        while k:
            if k & 1:
                result = self.square(i) if result is None else _bmm(result, self.square(i))
            k >>= 1
            i += 1
        return result


def _doubling_powers(first, powers: _Powers, count):
    """`[first, first base, ..., first base^(count-1)]` as `(B, m, count, 18)` for `first`
    `(B, m, 18)`, by doubling: log2(count) batched products instead of `count` sequential ones."""
    out, i = first[:, :, None], 0
    while out.shape[2] < count:
        take = min(out.shape[2], count - out.shape[2])
        out = jnp.concatenate([out, _bmm(out[:, :, :take], powers.square(i))], axis=2)
        i += 1
    return out


def _power_table(first, powers: _Powers, count):
    """The same stack as `_doubling_powers`, in two levels: `count = n1 n2` is split as
    `first base^(a n2) base^c`; the `n1 x n2` table is then one elementwise product, with no
    concatenation of the large result (XLA fuses a product into a concatenation and runs it
    ~3x slower, measured)."""
    n2 = 1 << max(math.isqrt(count - 1).bit_length(), 0)  # a power of two near sqrt(count)
    n1 = -(-count // n2)
    eye = jnp.broadcast_to(jnp.eye(first.shape[-1], dtype=first.dtype), first.shape[:1] + (first.shape[-1],) * 2)
    low = _doubling_powers(eye, powers, n2)  # (B, 18, n2, 18): base^c
    high = _doubling_powers(first, _Powers(powers(n2)), n1)  # (B, m, n1, 18): first base^(a n2)
    # Written out as a sum of 18 broadcast products, one elementwise fusion: ~2x faster here
    # than XLA CPU's batched dot for these shapes (measured).
    table = sum(high[:, :, :, j, None, None] * low[:, None, None, j] for j in range(first.shape[-1]))
    return table.reshape(first.shape[:2] + (n1 * n2, first.shape[-1]))[:, :, :count]


def _exact_linear(params, Phi, z0, n, names, all_specs, keep):
    C = jax.vmap(lambda p: output_matrix(p, names))(params)  # (B, K, 18)
    B, K = C.shape[0], len(names)
    col = {name: i for i, name in enumerate(names)}
    s0 = jnp.einsum("bkj,bj->bk", C, z0)
    L = min(EXACT_BLOCK, n - 1)
    q, tail = divmod(n - 1, L)  # full blocks; samples after the last full block
    n_seg = -(-q // EXACT_SEGMENT)
    Qs = -(-q // n_seg)  # blocks per segment
    padded = n_seg * Qs > q
    phi = _Powers(Phi)
    Phi_L = phi(L)

    def table(rows):
        # T[b, k, l] = C[b, rows[k]] Phi^(l+1): signal k, l+1 samples after a block start.
        return _power_table(_bmm(C[:, rows], Phi), phi, L)  # (B, len(rows), L, 18)

    # Signals of one reduction are stacked, EXACT_GROUP at a time, into one product of
    # (signals x L) rows: measured faster (L = 64) than one fused product-reduction per signal
    # and than all of a reduction's signals in one.
    pairs = sorted({(sig, red) for sig, red in all_specs.values() if red != "final"})
    by_reduction = {}
    for sig, red in pairs:
        by_reduction.setdefault(red, []).append(sig)
    groups = {
        (red, i): sigs[i : i + EXACT_GROUP] for red, sigs in by_reduction.items() for i in range(0, len(sigs), EXACT_GROUP)
    }
    tables = {key: table([col[s] for s in sigs]) for key, sigs in groups.items()}
    acc = {(sig, red): _acc_init(red, s0[:, col[sig]]) for sig, red in pairs}
    G = table(list(range(K))) if keep else None

    def segment(carry, s_index):
        z, acc = carry

        def advance(z, _):
            return _bmv(Phi_L, z), z

        # Sequential, by measurement: a two-level recursion (Phi^(L Q2) steps, then one batched
        # product with a table of Phi^(p L)) cost more than it saved in steps, and R starts
        # per step (one product with [Phi^L, ..., Phi^(R L)]) was no faster.
        z_next, starts = jax.lax.scan(advance, z, None, length=Qs)  # (Qs, B, 18)
        starts = jnp.transpose(starts, (1, 2, 0))  # (B, 18, Qs)
        # Blocks past the last full one are neutralised in the starts, not by masking the
        # samples: a mask inside the fused product-reduction stops XLA fusing it (2.5x slower,
        # measured). A zero start gives zero samples, which no peak, sum or mean notices; max
        # and min see a copy of the segment's first block instead.
        zeroed = duplicated = starts
        if padded:
            valid = (s_index * Qs + jnp.arange(Qs) < q)[None, None]
            zeroed = jnp.where(valid, starts, 0.0)
            duplicated = jnp.where(valid, starts, starts[:, :, :1])
        new = dict(acc)
        for (red, i), sigs in groups.items():
            rows = tables[red, i].reshape(B, len(sigs) * L, N_AUG)
            x = jnp.einsum("bmj,bjq->bmq", rows, duplicated if red in ("max", "min") else zeroed)
            per_lane = _acc_block(red, None, x, axes=(2,)).reshape(B, len(sigs), L)  # over the blocks
            part = _fold(red, None, per_lane, axes=(2,))  # over the lanes
            for k, sig in enumerate(sigs):
                new[(sig, red)] = _fold(red, acc[(sig, red)], part[:, k], axes=())
        out = jnp.einsum("bklj,bjq->bkql", G, zeroed).reshape(B, K, Qs * L) if keep else None
        return (z_next, new), out

    (_, acc), ys = jax.lax.scan(segment, (z0, acc), jnp.arange(n_seg))
    z_tail = _bmv(phi(q * L), z0) if tail else None  # the state at the last full block's end
    if tail:
        for (red, i), sigs in groups.items():
            x_tail = jnp.einsum("bklj,bj->bkl", tables[red, i][:, :, :tail], z_tail)
            for k, sig in enumerate(sigs):
                acc[(sig, red)] = _acc_block(red, acc[(sig, red)], x_tail[:, k])
    acc = {key: acc[spec] if spec[1] != "final" else None for key, spec in all_specs.items()}
    final = None
    for key, (sig, red) in all_specs.items():
        if red == "final":
            if final is None:
                final = jnp.einsum("bkj,bj->bk", C, _bmv(phi(n - 1), z0))
            acc[key] = final[:, col[sig]]
    traj = None
    if keep:
        # (n_seg, B, K, Qs L) -> (B, samples, K)
        allv = jnp.transpose(ys, (1, 0, 3, 2)).reshape(B, n_seg * Qs * L, K)[:, : q * L]
        parts = [s0[:, None, :], allv]
        if tail:
            parts.append(jnp.transpose(jnp.einsum("bklj,bj->bkl", G[:, :, :tail], z_tail), (0, 2, 1)))
        allv = jnp.concatenate(parts, axis=1)
        traj = {name: allv[:, :, col[name]] for name in SWEEP_SIGNAL_UNITS}
    return s0, acc, traj


def _exact_signals(params, Phi, z0, n, dt, names, all_specs, keep, road_feel):
    # A road-feel network is not linear in z: evaluate the loop's signals at every sample.
    def signals(k, z):
        t = k * dt
        s = jax.vmap(lambda zi, p: _signals(t, zi[:N_STATES], p, road_feel))(z, params)
        return {name: s[name] for name in names}

    s0 = signals(0.0, z0)
    acc0 = {k: _acc_init(red, s0[sig]) for k, (sig, red) in all_specs.items()}

    def body(carry, k):
        z, acc = carry
        z = jnp.einsum("bij,bj->bi", Phi, z)
        s = signals(k, z)
        acc = {key: _acc_update(red, acc[key], s[sig]) for key, (sig, red) in all_specs.items()}
        return (z, acc), (s if keep else None)

    ks = jnp.arange(1, n, dtype=jnp.float64)
    (_, acc), ys = jax.lax.scan(body, (z0, acc0), ks)
    traj = {k: jnp.concatenate([s0[k][None], v], axis=0).T for k, v in ys.items()} if keep else None
    return s0, acc, traj


# ---------------------------------------------------------------------------------------------
# ODE paths
# ---------------------------------------------------------------------------------------------


def _out_of_bounds(y):
    # The divergence event of `jaxsbw.simulate`, per scenario.
    return out_of_bounds(y)


def _controller(rtol, atol, norm, params):
    pid = diffrax.PIDController(rtol=rtol, atol=atol, **({} if norm is None else dict(norm=norm)))
    jumps = steering_discontinuities(params)
    if jumps is None:
        return pid
    # Step and ramp inputs jump: step exactly to every scenario's jump times (a shared step
    # visits all of the chunk's).
    return diffrax.ClipStepSizeController(pid, jump_ts=jnp.sort(jnp.ravel(jumps)))


def _max_rms_norm(y):
    # Shared step control: accept a step only if *every* scenario meets the tolerance.
    return jnp.max(jnp.sqrt(jnp.mean(y * y, axis=-1)))


def _solver_code(result):
    """diffrax's verdict as a status code (a stop at the divergence event counts as success:
    the bounds check then reports the divergence)."""
    ok = (result == diffrax.RESULTS.successful) | (result == diffrax.RESULTS.event_occurred)
    failed = jnp.where(result == diffrax.RESULTS.max_steps_reached, STATUS_MAX_STEPS, STATUS_SOLVER_FAILED)
    return jnp.where(ok, STATUS_OK, failed).astype(jnp.int32)


def _ode_status(solver_code, checks, metrics):
    finite = jnp.all(jnp.stack([jnp.isfinite(v) for v in metrics.values()]), axis=0)
    ok = _within_bounds(checks) & finite
    return jnp.where(solver_code == STATUS_OK, jnp.where(ok, STATUS_OK, STATUS_DIVERGED), solver_code).astype(
        jnp.int32
    )


def _ode_common(params, road_feel, n, dt, specs, keep):
    ts = jnp.arange(n, dtype=jnp.float64) * dt
    names = tuple(SWEEP_SIGNAL_UNITS) if keep else tuple(
        sorted({s for s, _ in specs.values()} | {s for s, _ in _CHECKS.values()})
    )
    return ts, names


def _ode_finish(saved, specs, keep, solver_code):
    # saved: name -> (samples, B)
    metrics = {k: _reduce(red, saved[sig]) for k, (sig, red) in specs.items()}
    checks = {k: _reduce(red, saved[sig]) for k, (sig, red) in _CHECKS.items()}
    status = _ode_status(solver_code, checks, metrics)
    traj = {k: v.T for k, v in saved.items()} if keep else None
    return metrics, status, traj


def _ode_chunk(params: Params, road_feel, n, dt, specs, keep, solver, rtol, atol, max_steps):
    """Metrics of a chunk by one diffeqsolve over the batched state `(B, 14)`."""
    ts, names = _ode_common(params, road_feel, n, dt, specs, keep)
    batch = jax.tree.leaves(params)[0].shape[0]

    def vector_field(t, y, p):
        dy = jax.vmap(lambda yi, pi: closed_loop_vector_field(t, yi, pi))(y, p)
        # Freeze a diverged scenario: it stops driving the shared step, and its final state
        # (beyond the bounds) marks it as diverged.
        return jnp.where(_out_of_bounds(y)[:, None], 0.0, dy)

    def save(t, y, p):
        s = jax.vmap(lambda yi, pi: _signals(t, yi, pi, road_feel))(y, p)
        return {k: s[k] for k in names}

    sol = diffrax.diffeqsolve(
        diffrax.ODETerm(vector_field),
        solver,
        t0=0.0,
        t1=ts[-1],
        dt0=None,
        y0=jnp.zeros((batch, N_STATES)),
        args=params,
        saveat=diffrax.SaveAt(ts=ts, fn=save),
        stepsize_controller=_controller(rtol, atol, _max_rms_norm, params),
        max_steps=max_steps,
        throw=False,
    )
    code = jnp.broadcast_to(_solver_code(sol.result), (batch,))
    metrics, status, traj = _ode_finish(sol.ys, specs, keep, code)
    return metrics, status, traj, jnp.broadcast_to(sol.stats["num_accepted_steps"], (batch,))


def _ode_vmap_chunk(params: Params, road_feel, n, dt, specs, keep, solver, rtol, atol, max_steps):
    """Metrics of a chunk by `vmap` over per-scenario diffeqsolves (own step, own status)."""
    ts, names = _ode_common(params, road_feel, n, dt, specs, keep)

    def one(p):
        def save(t, y, args):
            s = _signals(t, y, p, road_feel)
            return {k: s[k] for k in names}

        sol = diffrax.diffeqsolve(
            diffrax.ODETerm(lambda t, y, args: closed_loop_vector_field(t, y, p)),
            solver,
            t0=0.0,
            t1=ts[-1],
            dt0=None,
            y0=jnp.zeros(N_STATES),
            saveat=diffrax.SaveAt(ts=ts, fn=save),
            stepsize_controller=_controller(rtol, atol, None, p),
            max_steps=max_steps,
            event=diffrax.Event(lambda t, y, args, **kw: _out_of_bounds(y)),
            throw=False,
        )
        # A stopped (diverged) solve pads its unsaved samples with inf: the bounds check sees it.
        return sol.ys, _solver_code(sol.result), sol.stats["num_accepted_steps"]

    saved, codes, steps = jax.vmap(one)(params)
    saved = {k: v.T for k, v in saved.items()}  # (samples, B)
    metrics, status, traj = _ode_finish(saved, specs, keep, codes)
    return metrics, status, traj, steps


# ---------------------------------------------------------------------------------------------
# Chunk runners: jit-compiled once per (chunk size, grid, options), sharded over devices
# ---------------------------------------------------------------------------------------------


def _sharded(fn, mesh):
    if mesh is None:
        return fn
    # Each device runs its slice of the chunk on its own (its own shared step for the ODE path):
    # no communication inside the time loop.
    return jax.shard_map(fn, mesh=mesh, in_specs=PartitionSpec("scenarios"), out_specs=PartitionSpec("scenarios"),
                         check_vma=False)


@eqx.filter_jit
def _run_exact_jit(params, road_feel, n, dt, specs, keep, mesh):
    fn = _sharded(lambda p: _exact_chunk(p, road_feel, n, dt, specs, keep), mesh)
    return fn(params)


@eqx.filter_jit
def _run_ode_jit(params, road_feel, n, dt, specs, keep, solver, rtol, atol, max_steps, mesh, vmapped):
    inner = _ode_vmap_chunk if vmapped else _ode_chunk
    fn = _sharded(lambda p: inner(p, road_feel, n, dt, specs, keep, solver, rtol, atol, max_steps), mesh)
    return fn(params)


def _run_exact(params, road_feel, n, dt, specs, keep, mesh):
    return _gathered(_run_exact_jit(params, road_feel, n, dt, specs, keep, mesh), mesh)


def _run_ode(params, road_feel, n, dt, specs, keep, solver, rtol, atol, max_steps, mesh, vmapped):
    out = _run_ode_jit(params, road_feel, n, dt, specs, keep, solver, rtol, atol, max_steps, mesh, vmapped)
    return _gathered(out, mesh)


def _mesh(devices):
    # Default: every device of the job, `jax.devices()`; under `jax.distributed` that is a
    # mesh over every host, which each process drives with the same call (docs/sweeps.md).
    devices = list(jax.devices() if devices is None else devices)
    if len(devices) <= 1:
        return None
    return Mesh(np.asarray(devices), ("scenarios",))


def _spans_processes(mesh) -> bool:
    return mesh is not None and any(d.process_index != jax.process_index() for d in mesh.devices.flat)


def _put(params, mesh):
    if mesh is None:
        return params
    sharding = NamedSharding(mesh, PartitionSpec("scenarios"))
    if _spans_processes(mesh):
        # Every process holds the whole chunk (the same host arrays); each fills its own
        # devices' shards of the global array.
        return jax.tree.map(lambda x: jax.make_array_from_callback(x.shape, sharding, lambda i, x=x: x[i]), params)
    return jax.tree.map(lambda x: jax.device_put(x, sharding) if not isinstance(x, jax.core.Tracer) else x, params)


def _gathered(out, mesh):
    # A mesh over several hosts: give every process the whole chunk's results.
    if not _spans_processes(mesh):
        return out
    from jax.experimental import multihost_utils

    return jax.tree.map(np.asarray, multihost_utils.process_allgather(out, tiled=True))


def _is_traced(tree) -> bool:
    return any(isinstance(x, jax.core.Tracer) for x in jax.tree.leaves(tree))


def sweep(
    base_params: Params,
    *,
    grid: Mapping | None = None,
    samples: Mapping | None = None,
    t1: float,
    dt: float = 0.001,
    metrics=None,
    chunk_size: int = 256,
    keep_trajectories: bool = False,
    method: str = "auto",
    road_feel=None,
    solver=None,
    rtol: float = 1e-6,
    atol: float = 1e-9,
    max_steps: int | None = None,
    devices=None,
    progress: bool = True,
    compilation_cache=None,
) -> SweepResult:
    """Simulate many scenarios of the coupled loop and reduce each to a few metrics.

    **Arguments:**

    - `base_params`: a [`jaxsbw.Params`][]; every field not swept keeps its value.
    - `grid`: `{name: values}`, every combination (row-major: the last name varies fastest).
    - `samples`: `{name: (n,) array}`, the given rows. Names are numeric `Params` fields;
      values are validated as `paper_params` validates them.
    - `t1`, `dt`: simulated time and sampling interval (s); metrics reduce these samples.
    - `metrics`: `None` (all of `METRICS`), a sequence of names from `METRICS`, or a dict
      `name -> (signal, reduction)` with a signal of `SWEEP_SIGNAL_UNITS` and a reduction of
      `REDUCTIONS` (`"peak"` = max |x|, `"rms"`, `"mean"`, `"max"`, `"min"`, `"final"`).
    - `chunk_size`: scenarios per compiled call (rounded up to a multiple of the device count);
      the last chunk is padded, so any sweep size reuses one compilation.
    - `keep_trajectories`: also return every signal on the grid, `(n, samples)` per signal.
    - `method`: `"auto"` (exact discretisation where the loop is linear, batched ODE for the
      rest), `"exact"` (only the exact path; other rows fail with status 4), `"ode"` (batched
      diffrax solve for all) or `"ode_vmap"` (vmap over per-scenario solves).
    - `road_feel`, `solver`, `rtol`, `atol`, `max_steps`: as [`jaxsbw.simulate`][].
    - `devices`: devices to shard each chunk over (default `jax.devices()`). Under
      `jax.distributed` that spans every host: each process makes the same call and gets the
      whole result (docs/sweeps.md); `jax.local_devices()` keeps a process to its own.
    - `progress`: print one line per chunk (from process 0 only).
    - `compilation_cache`: a directory for JAX's persistent compilation cache (or `None`).

    **Returns:** a [`jaxsbw.SweepResult`][]. A failed scenario has `ok = False`, its reason in
    `reasons`, and `nan` metrics; the sweep itself does not raise for it.

    **Raises:** `ValueError` for a bad argument, before any computation.

    Works under `jax.grad` with respect to `base_params` or the swept values (use
    `method="exact"` or `"ode"`; `"auto"` chooses per scenario from concrete values).
    """
    require_x64()
    if not isinstance(base_params, Params):
        raise ValueError(f"base_params must be a jaxsbw.Params (from paper_params), not {type(base_params).__name__}")
    if method not in METHODS:
        raise ValueError(f"method={method!r} is not allowed; choose one of {METHODS}")
    if not (isinstance(chunk_size, int) and not isinstance(chunk_size, bool) and chunk_size > 0):
        raise ValueError(f"chunk_size={chunk_size!r} is not allowed; it must be a positive integer")
    if road_feel is not None and not callable(road_feel):
        raise ValueError("road_feel must be None (Eq. 48) or a callable")
    n_t, dt = _grid(t1, dt)
    rtol, atol, max_steps = _options(rtol, atol, max_steps, n_t, dt)
    specs = _metric_specs(metrics)
    swept = _scenarios(grid, samples)
    n = next(iter(swept.values())).shape[0] if swept else 1
    params = _batched_params(base_params, swept, n)
    # Concrete leaves go to the host once, so each chunk is sliced by NumPy: one jnp gather per
    # leaf and chunk cost ~1.4 ms each, about as much as the exact path's computation
    # (measured, 48 leaves).
    params = jax.tree.map(lambda x: x if isinstance(x, jax.core.Tracer) else np.asarray(x), params)
    if compilation_cache is not None:
        enable_compilation_cache(compilation_cache)
    solver = diffrax.Tsit5() if solver is None else solver
    mesh = _mesh(devices)
    n_dev = 1 if mesh is None else mesh.size
    chunk = -(-chunk_size // n_dev) * n_dev
    traced = _is_traced((base_params, swept))
    if traced and _spans_processes(mesh):
        raise ValueError("gradients through a sweep over several processes are not supported; "
                         "pass devices=jax.local_devices()")
    progress = progress and jax.process_index() == 0
    if traced and method == "auto":
        method = "exact"  # no per-scenario choice from traced values; failures stay reported
    # The exact path is the linear loop: sine steering and the linear tire (issue 7's brush and
    # magic tires are nonlinear and go to the ODE path).
    exact_ok = base_params.steer_input == "sine" and getattr(base_params, "tire", "linear") == "linear"
    keep = bool(keep_trajectories)

    n_chunks = -(-n // chunk)
    pieces, start_time = [], time.perf_counter()
    for i in range(n_chunks):
        start = i * chunk
        p = _put(_take(params, start, chunk, n), mesh)
        if method in ("auto", "exact") and exact_ok:
            m, s, tr = _run_exact(p, road_feel, n_t, dt, specs, keep, mesh)
            path = jnp.full(s.shape, PATH_EXACT, jnp.int32)
        elif method == "exact":
            m = {k: jnp.full((chunk,), jnp.nan) for k in specs}
            s = jnp.full((chunk,), STATUS_NEEDS_ODE, jnp.int32)
            tr = {k: jnp.full((chunk, n_t), jnp.nan) for k in SWEEP_SIGNAL_UNITS} if keep else None
            path = jnp.full((chunk,), PATH_EXACT, jnp.int32)
        else:
            m, s, tr, path = _ode_rows(p, road_feel, n_t, dt, specs, keep, solver, rtol, atol, max_steps,
                                       mesh, method == "ode_vmap", traced)
        pieces.append((m, s, tr, path))
        if progress:
            done = min(start + chunk, n)
            print(f"jaxsbw sweep: chunk {i + 1}/{n_chunks} ({done}/{n} scenarios), "
                  f"{time.perf_counter() - start_time:.1f} s", file=sys.stderr, flush=True)

    metrics_out = {k: jnp.concatenate([pc[0][k] for pc in pieces])[:n] for k in specs}
    status = jnp.concatenate([pc[1] for pc in pieces])[:n]
    path = jnp.concatenate([pc[3] for pc in pieces])[:n]
    traj = None
    if keep:
        traj = {k: jnp.concatenate([pc[2][k] for pc in pieces])[:n] for k in SWEEP_SIGNAL_UNITS}

    if method == "auto" and exact_ok and not traced:
        # Rows the exact path cannot represent (voltage at the limit): the batched ODE path,
        # in chunks of the same size, gathered so that no chunk runs mostly padding.
        redo = np.flatnonzero(np.asarray(status) == STATUS_NEEDS_ODE)
        if redo.size:
            sub = jax.tree.map(lambda x: x[redo], params)
            n_sub = redo.size
            for j in range(-(-n_sub // chunk)):
                p = _put(_take(sub, j * chunk, chunk, n_sub), mesh)
                m, s, tr, pth = _ode_rows(p, road_feel, n_t, dt, specs, keep, solver, rtol, atol, max_steps,
                                          mesh, False, traced)
                rows = redo[j * chunk:(j + 1) * chunk]
                k = rows.size
                metrics_out = {key: v.at[rows].set(m[key][:k]) for key, v in metrics_out.items()}
                status = status.at[rows].set(s[:k])
                path = path.at[rows].set(pth[:k])
                if keep:
                    traj = {key: v.at[rows].set(tr[key][:k]) for key, v in traj.items()}
                if progress:
                    print(f"jaxsbw sweep: ODE chunk {j + 1} for {n_sub} scenarios at the voltage limit, "
                          f"{time.perf_counter() - start_time:.1f} s", file=sys.stderr, flush=True)

    good = status == STATUS_OK
    # Never a number that looks like a result for a failed scenario.
    metrics_out = {k: jnp.where(good, v, jnp.nan) for k, v in metrics_out.items()}
    result = SweepResult(
        params={k: v for k, v in swept.items()},
        metrics=metrics_out,
        status=status,
        path=path,
        metric_specs=specs,
        trajectories=traj,
        t1=float(t1),
        dt=dt,
        base_description=_describe_base(base_params, swept),
    )
    # Concrete results as NumPy arrays (on the host); traced ones stay JAX arrays for grad.
    return result if _is_traced(result) else jax.tree.map(np.asarray, result)


def _ode_rows(p, road_feel, n_t, dt, specs, keep, solver, rtol, atol, max_steps, mesh, vmapped, traced):
    m, s, tr, _ = _run_ode(p, road_feel, n_t, dt, specs, keep, solver, rtol, atol, max_steps, mesh, vmapped)
    path = jnp.full(s.shape, PATH_ODE_VMAP if vmapped else PATH_ODE, jnp.int32)
    if vmapped or traced:
        return m, s, tr, path
    failed = np.isin(np.asarray(s), (STATUS_MAX_STEPS, STATUS_SOLVER_FAILED))
    if failed.any():
        # The shared solve failed for the whole chunk (one scenario can exhaust the step budget
        # of all): redo it scenario by scenario, so only the culprits are marked.
        m, s, tr, _ = _run_ode(p, road_feel, n_t, dt, specs, keep, solver, rtol, atol, max_steps, mesh, True)
        path = jnp.full(s.shape, PATH_ODE_VMAP, jnp.int32)
    return m, s, tr, path


def grid_shape(result: SweepResult, names) -> tuple[int, ...]:
    """Lengths of the unique values of each name (for reshaping a grid sweep)."""
    return tuple(int(np.unique(np.asarray(result.params[k])).size) for k in names)

