"""The outcome of a sweep and its files."""

from pathlib import Path

import equinox as eqx
import numpy as np

from .._config import VERSION
from .._engine.metrics import METRIC_SIGNAL_UNITS
from .._errors import Status
from .._files import atomic_path, output_set, write_csv
from .._model.params import Params
from .validation import is_traced, refuse_tracers


class SweepResult(eqx.Module):
    """The outcome of [`jaxsbw.sweep`][]: one row per scenario.

    **Fields:**

    - `params`: swept name -> `(n,)` float64 array of its values (SI units, as `Params`).
    - `metrics`: metric name -> `(n,)` float64 array; `nan` where the scenario failed.
    - `status`: `(n,)` int32 status code (0 = ok; see `reasons`).
    - `metric_specs`: metric name -> `(signal, reduction)`.
    - `trajectories`: `None`, or signal name -> `(n, samples)` array with `keep_trajectories=True`.
    - `t1`, `dt`: the simulated time and the output interval (s); `dt` is `nan` when
      `ctrl_period` was swept without `dt=` (each period is then its own interval).
    """

    params: dict
    metrics: dict
    status: object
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
        """Boolean `(n,)`: `True` where the scenario's simulation succeeded (a JAX array when
        the result is traced, inside `jit` or `grad`)."""
        if is_traced(self.status):
            return self.status == Status.OK
        return np.asarray(self.status) == Status.OK

    @property
    def reasons(self) -> list[str]:
        """Per scenario: `"ok"`, or why it failed (concrete results only)."""
        refuse_tracers("SweepResult.reasons", self.status, "use SweepResult.ok or SweepResult.status inside jit/grad")
        return [Status(int(s)).message for s in np.asarray(self.status)]

    def failures(self) -> dict[int, str]:
        """Index -> reason, for the failed scenarios only (concrete results only)."""
        refuse_tracers("SweepResult.failures", self.status, "use SweepResult.ok or SweepResult.status inside jit/grad")
        status = np.asarray(self.status)
        return {int(i): Status(int(status[i])).message for i in np.flatnonzero(status != Status.OK)}

    def units(self) -> dict[str, str]:
        units = {k: Params.describe()[k]["unit"] for k in self.params}
        units.update({k: METRIC_SIGNAL_UNITS[s] for k, (s, _) in self.metric_specs.items()})
        return units

    def save(self, directory, name: str = "sweep") -> dict[str, Path]:
        """Write `name.npz` (every array, plus status and reasons) and `name.csv` (parameters,
        metrics, ok and status, one row per scenario) as one output set: `directory` is
        replaced as a whole, atomically, so it holds either the previous set or this one.

        `directory` must be new, empty, or an earlier jaxsbw output (it then holds a
        `.jaxsbw-output.json` manifest); docs/choices.md ("Output files") explains why.

        **Returns:** `{"npz": path, "csv": path}`.

        **Raises:** `ValueError` if `directory` holds files that no jaxsbw run wrote, or if
        `name` is not a plain file name.
        """

        refuse_tracers("SweepResult.save", self, "save the result outside jit/grad")
        if not isinstance(name, str) or not name or name != Path(name).name or name.startswith("."):
            raise ValueError(f"name={name!r} is not allowed; it must be a plain file name such as 'sweep'")
        with output_set(directory, "sweep", argument="directory") as staging:
            self._write_files(staging, name)
        directory = Path(directory)
        return dict(npz=directory / f"{name}.npz", csv=directory / f"{name}.csv")

    @classmethod
    def load(cls, path) -> "SweepResult":
        """The `SweepResult` that [`jaxsbw.SweepResult.save`][] wrote: `path` is its `.npz`
        file, or the directory it wrote (holding one `.npz`). Every field comes back as it was
        saved, the arrays as NumPy arrays.

        **Raises:** `ValueError` if `path` is not such a file or directory.
        """
        path = Path(path)
        if path.is_dir():
            found = sorted(path.glob("*.npz"))
            if len(found) != 1:
                raise ValueError(f"path={str(path)!r} is not allowed; give the .npz file that SweepResult.save wrote "
                                 f"(the directory holds {len(found)} .npz files)")
            path = found[0]
        try:
            with np.load(path, allow_pickle=False) as data:
                arrays = {k: data[k] for k in data.files}
        except (OSError, ValueError) as e:
            raise ValueError(f"path={str(path)!r} is not allowed; it must be a .npz file that SweepResult.save "
                             f"wrote ({e})") from None
        if not {"status", "t1", "dt", "metric_specs"} <= set(arrays):
            raise ValueError(f"path={str(path)!r} is not allowed; it is not a file that SweepResult.save wrote")
        specs = {}
        for entry in arrays["metric_specs"].tolist():  # "name=signal:reduction"
            name, spec = entry.split("=", 1)
            specs[name] = tuple(spec.split(":", 1))
        metrics = {k.removeprefix("metric_"): v for k, v in arrays.items() if k.startswith("metric_")}
        trajectories = {k.removeprefix("trajectory_"): v for k, v in arrays.items() if k.startswith("trajectory_")}
        return cls(
            params={k.removeprefix("param_"): v for k, v in arrays.items() if k.startswith("param_")},
            metrics=metrics,
            status=arrays["status"],
            metric_specs=specs,
            trajectories=trajectories or None,
            t1=float(arrays["t1"]),
            dt=float(arrays["dt"]),
            base_description=str(arrays["base_description"]) if "base_description" in arrays else "",
        )

    def _write_files(self, directory, name: str = "sweep") -> dict[str, Path]:
        """Write `name.npz` and `name.csv` into `directory`, each file atomically but not as a
        set; `save` (and `jaxsbw sweep`) call it inside a staging folder."""
        directory = Path(directory)
        units = self.units()
        arrays = {f"param_{k}": np.asarray(v) for k, v in self.params.items()}
        arrays.update({f"metric_{k}": np.asarray(v) for k, v in self.metrics.items()})
        arrays.update(status=np.asarray(self.status), ok=self.ok)
        arrays["reasons"] = np.asarray(self.reasons)
        arrays["units"] = np.asarray([f"{k}={u}" for k, u in units.items()])
        arrays["t1"], arrays["dt"] = np.float64(self.t1), np.float64(self.dt)
        arrays["metric_specs"] = np.asarray([f"{k}={s}:{r}" for k, (s, r) in self.metric_specs.items()], dtype=str)
        arrays["base_description"] = np.asarray(self.base_description)
        if self.trajectories is not None:
            arrays.update({f"trajectory_{k}": np.asarray(v) for k, v in self.trajectories.items()})
        npz = directory / f"{name}.npz"
        with atomic_path(npz) as tmp:
            with open(tmp, "wb") as f:
                np.savez(f, **arrays)
        columns = {k: np.asarray(v) for k, v in self.params.items()}
        columns.update({k: np.asarray(v) for k, v in self.metrics.items()})
        columns["ok"] = self.ok.astype(np.float64)
        columns["status"] = np.asarray(self.status).astype(np.float64)
        codes = sorted({int(s) for s in np.asarray(self.status)})

        comment = f"jaxsbw {VERSION} sweep: {self.n} scenarios, t1={self.t1} s, dt={self.dt} s\n"
        if self.base_description:
            comment += f"other parameters: {self.base_description}\n"
        comment += "\n".join(f"status {c}: {Status(c).message}" for c in codes)
        csv = directory / f"{name}.csv"
        write_csv(csv, columns, units, comment=comment)
        return dict(npz=npz, csv=csv)

