"""Training data for the road-feel network: simulated trajectories and the paper's Tables 2 and 6.

`make_dataset` samples `(X2 [cm], delta_fw [rad], tau_e [N m])` and the Eq. (48) current from
`jaxsbw.simulate` trajectories over a random family of sinusoidal manoeuvres and roads
(one vmapped, jit-compiled solve). Rows are ordered scenario by scenario, so that
`split_by_scenario` can keep every trajectory within one of train / validation / test.
With the paper's parameters the Eq. (48) current reaches hundreds of amperes (docs/model.md
section 12); the network's standardisation handles the scale.
"""

import csv
import importlib.resources

import jax
import numpy as np

from .._config import require_x64
from .._engine.integrator import as_integrator
from .._model.params import SURFACES, numeric_names, paper_params, stack_params
from .._simulation.simulate import simulate_batch
from .._simulation.validation import check_int, raise_on_failure, refuse_tracers

# Ranges of the scenario family (uniform draws). Handwheel amplitude in rad (the front
# wheel sees it divided by the steering ratio), frequencies in Hz, speed in m/s. They span
# gentle to brisk sine steering at town-to-road speeds and road wavelengths of metres.
SCENARIO_RANGES: dict[str, tuple[float, float]] = dict(
    steer_amp=(0.05, 0.6),
    steer_freq=(0.2, 1.0),
    V=(5.0, 25.0),
    road_freq=(0.5, 3.0),
)


def sample_scenarios(surface: str, *, n_scenarios: int, seed: int, ranges=None, **overrides) -> list:
    """Draw `n_scenarios` parameter sets of one surface (uniform in `SCENARIO_RANGES`).

    **Returns:** a list of [`jaxsbw.Params`][].
    """
    ranges = {**SCENARIO_RANGES, **(ranges or {})}
    for name in ranges:
        if name not in numeric_names():
            raise ValueError(f"ranges[{name!r}] is not allowed; only numeric parameters can be drawn "
                             f"(ctrl_period and the structure are fixed per dataset; pass them as overrides)")
    for name, (lo, hi) in ranges.items():
        if not (np.isfinite(lo) and np.isfinite(hi) and lo <= hi):
            raise ValueError(f"ranges[{name!r}]=({lo!r}, {hi!r}) is not allowed; it must be finite with lo <= hi")
    keys = jax.random.split(jax.random.PRNGKey(seed), len(ranges))
    draws = {
        name: np.asarray(jax.random.uniform(k, (n_scenarios,), minval=lo, maxval=hi))
        for k, (name, (lo, hi)) in zip(keys, ranges.items())
    }
    return [
        paper_params(surface, **{name: float(v[i]) for name, v in draws.items()}, **overrides)
        for i in range(n_scenarios)
    ]


def make_dataset(
    surface: str,
    *,
    n_scenarios: int,
    t1: float,
    seed: int,
    dt: float | None = None,
    subsample: int = 10,
    ranges: dict | None = None,
    with_speed: bool = False,
    integrator="exponential",
    **overrides,
) -> tuple[np.ndarray, np.ndarray]:
    """Simulated `(inputs, targets)` for one surface, Eq. (48) as target.

    **Arguments:**

    - `surface`: `"dry"`, `"wet"` or `"icy"` (Tables 1 and 5).
    - `n_scenarios`: number of simulated manoeuvres.
    - `t1`: duration of each simulation (s).
    - `seed`: seed of the scenario draws (`jax.random`); same seed, same data.
    - `dt`: simulation output interval (s), a whole multiple of `ctrl_period` (default: the
      period, the paper's 1 kHz).
    - `subsample`: keep every `subsample`-th sample of each trajectory (neighbouring
      1 kHz samples are nearly identical).
    - `ranges`: overrides of `SCENARIO_RANGES`, `{name: (lo, hi)}` for any `Params` field.
    - `with_speed`: add each scenario's speed `V` (m/s) as a fourth column, for a network of a
      law that changes with speed (`feel_schedule=` among the overrides; `jaxsbw.SpeedRoadFeel`
      runs such a network in the loop).
    - `integrator`: as in [`jaxsbw.simulate`][] (an [`jaxsbw.AbstractIntegrator`][], or its name).
    - `**overrides`: fixed `Params` overrides for every scenario.

    **Returns:** `inputs` `(n_scenarios * n_per, 3)` with columns `(X2 [cm], delta_fw [rad],
    tau_e [N m])` (then `V` [m/s] with `with_speed`) and `targets` `(n_scenarios * n_per,)`, the Eq. (48) current (A). Rows are
    scenario-major: scenario `k` owns rows `k * n_per ... (k + 1) * n_per - 1`.

    **Raises:** `ValueError` for a bad argument; `SimulationError` if a scenario fails.
    """
    refuse_tracers("make_dataset", locals(), "build the data set outside jit (its arrays are NumPy arrays) and "
                   "pass them in")

    require_x64()
    if surface not in SURFACES:
        raise ValueError(f"surface={surface!r} is not allowed; choose one of {SURFACES}")
    for name, value, minimum in (("n_scenarios", n_scenarios, 1), ("subsample", subsample, 1), ("seed", seed, 0)):
        check_int(name, value, minimum)
    integrator = as_integrator(integrator)
    params = stack_params(sample_scenarios(surface, n_scenarios=n_scenarios, seed=seed, ranges=ranges, **overrides))
    # One batched simulation; failures are reported per scenario.
    traj = simulate_batch(params, t1=t1, dt=dt, integrator=integrator)
    raise_on_failure(traj, labels=[f"scenario {k}" for k in range(n_scenarios)])
    # Skip t = 0: every trajectory starts from rest at the same point.
    sl = slice(subsample, None, subsample)
    x = np.stack([100.0 * np.asarray(traj.x2), np.asarray(traj.delta_fw), np.asarray(traj.tau_e)], axis=-1)
    if with_speed:  # the scenario's speed on each of its rows
        x = np.concatenate([x, np.broadcast_to(np.asarray(params.V)[:, None, None], x.shape[:2] + (1,))], axis=-1)
    inputs = x[:, sl].reshape(-1, x.shape[-1])
    targets = np.asarray(traj.road_feel_current)[:, sl].reshape(-1)
    return inputs, targets


def split_by_scenario(inputs, targets, *, n_scenarios: int, fractions=(0.7, 0.15, 0.15), seed: int = 0):
    """Split scenario-major data into train / validation / test by whole scenarios.

    No trajectory contributes to two parts, so the validation and test errors measure
    generalisation to unseen manoeuvres, not interpolation between neighbouring samples.

    **Arguments:**

    - `inputs`, `targets`: as returned by [`jaxsbw.make_dataset`][].
    - `n_scenarios`: the number of scenarios they hold (rows must divide evenly).
    - `fractions`: shares of scenarios for each part (at least one scenario each).
    - `seed`: seed of the scenario permutation.

    **Returns:** a tuple of `(inputs, targets)` pairs, one per fraction.
    """
    refuse_tracers("split_by_scenario", locals(), "split the concrete data with NumPy before jit")
    x = np.asarray(inputs)
    y = np.asarray(targets)
    if x.shape[0] != y.shape[0] or x.shape[0] % n_scenarios:
        raise ValueError(
            f"inputs {x.shape} and targets {y.shape} do not hold n_scenarios={n_scenarios} equal scenarios"
        )
    f = np.asarray(fractions, dtype=float)
    if f.ndim != 1 or np.any(f <= 0) or len(f) > n_scenarios:
        raise ValueError(f"fractions={fractions!r} is not allowed; give positive shares, at most n_scenarios")
    counts = np.maximum(1, np.floor(f / f.sum() * n_scenarios).astype(int))
    counts[0] = n_scenarios - counts[1:].sum()
    if counts[0] < 1:
        raise ValueError(f"fractions={fractions!r} leave no training scenario out of {n_scenarios}")
    order = np.random.default_rng(seed).permutation(n_scenarios)
    xs = x.reshape(n_scenarios, -1, x.shape[-1]) if x.ndim == 2 else x.reshape(n_scenarios, -1)
    ys = y.reshape(n_scenarios, -1)
    parts, start = [], 0
    for c in counts:
        idx = np.sort(order[start : start + c])
        start += c
        parts.append((xs[idx].reshape(-1, x.shape[-1]), ys[idx].reshape(-1)))
    return tuple(parts)


def paper_table() -> dict[str, np.ndarray]:
    """The paper's Tables 2 and 6: 17 published points (docs/model.md section 12).

    **Returns:** a dict of `(17,)` float64 arrays: inputs `x2_cm` (cm), `delta_fw_rad`
    (rad), `tau_e_nm` (N m); Table 2's targets `target_dry`, `target_wet`, `target_icy`
    (A); Table 6's network estimates `nn_dry`, `nn_wet`, `nn_icy` (A); and `inputs`, the
    `(17, 3)` stack of the three input columns.
    """
    text = importlib.resources.files("jaxsbw").joinpath("data/tables_2_and_6.csv").read_text()
    rows = [r for r in csv.reader(line for line in text.splitlines() if not line.startswith("#"))]
    header, body = rows[0], np.array(rows[1:], dtype=np.float64)
    table = {name: body[:, i].copy() for i, name in enumerate(header)}
    table["inputs"] = np.stack([table["x2_cm"], table["delta_fw_rad"], table["tau_e_nm"]], axis=1)
    return table
