"""Measured inputs for `jaxsbw simulate`: handwheel and road traces from CSV files, ISO 8608 roads.

A trace file is a CSV (lines starting with `#` are comments) with a header row naming a time
column `t` (s) and the signal's column (`delta_sw` in rad, or `w` in m); a header may carry a
unit, `name [unit]`. Samples on the controller's grid `t_k = k ctrl_period` are used as they
are; any other sampling is interpolated linearly onto that grid, and the command says so.
"""

from pathlib import Path

import numpy as np

from .common import strip_unit


def read_trace(path, column: str, *, t1: float, ctrl_period: float) -> tuple[np.ndarray, str | None]:
    """`(samples, note)`: the column `column` of the CSV file `path` on the controller's grid
    `0, ctrl_period, ..., t1` (s), and a note saying how it was resampled (`None` if it was
    already on the grid).

    **Raises:** `ValueError` naming the file, the line and the problem: a missing column, a
    value that is not a finite number, times that do not increase, a trace that does not
    cover `[0, t1]`, or a file that cannot be read.
    """
    path = Path(path)
    try:
        text = path.read_text()
    except UnicodeDecodeError:
        raise ValueError(f"{path}: not a text CSV file") from None
    except OSError as e:
        raise ValueError(f"{path}: cannot be read ({e.strerror or e})") from None
    rows = [(i + 1, ln) for i, ln in enumerate(text.splitlines()) if ln.strip() and not ln.lstrip().startswith("#")]
    if not rows:
        raise ValueError(f"{path}: no header and no data")
    header_line, header_text = rows[0]
    header = [strip_unit(h) for h in header_text.split(",")]
    missing = [c for c in ("t", column) if c not in header]
    if missing:
        raise ValueError(f"{path}, line {header_line}: no column {' or '.join(missing)} in the header "
                         f"({', '.join(header)}); need t [s] and {column}")
    it, ic = header.index("t"), header.index(column)
    t, x = [], []
    for line, text_row in rows[1:]:
        cells = text_row.split(",")
        if len(cells) != len(header):
            raise ValueError(f"{path}, line {line}: {len(cells)} values, the header has {len(header)}")
        for name, cell in (("t", cells[it]), (column, cells[ic])):
            try:
                value = float(cell)
            except ValueError:
                raise ValueError(f"{path}, line {line}: {name}={cell.strip()!r} is not a number") from None
            if not np.isfinite(value):
                raise ValueError(f"{path}, line {line}: {name}={cell.strip()} is not finite")
        t.append(float(cells[it]))
        x.append(float(cells[ic]))
        if len(t) > 1 and not t[-1] > t[-2]:
            raise ValueError(f"{path}, line {line}: t={t[-1]:g} s does not increase (the previous is {t[-2]:g} s)")
    if len(t) < 2:
        raise ValueError(f"{path}: {len(t)} data row(s); a trace needs at least two")
    t, x = np.asarray(t), np.asarray(x)
    tol = 1e-9 * max(ctrl_period, t1)
    if t[0] > tol or t[-1] < t1 - tol:
        last = rows[-1][0]
        raise ValueError(f"{path}, line {last}: the trace covers {t[0]:g}-{t[-1]:g} s; --t1 {t1:g} needs 0-{t1:g} s")
    n = int(np.floor(t1 / ctrl_period * (1 + 1e-12))) + 1
    grid = np.arange(n) * ctrl_period
    start = int(np.searchsorted(t, -tol))
    if t.size - start >= n and np.max(np.abs(t[start:start + n] - grid)) <= 1e-6 * ctrl_period:
        return x[start:start + n], None
    note = (f"{path}: {t.size} samples at {np.mean(np.diff(t)):g} s on average, interpolated linearly onto "
            f"the controller's grid of {ctrl_period:g} s ({n} samples)")
    return np.interp(grid, t, x), note


def road_input(spec: str, *, V: float, t1: float, ctrl_period: float) -> tuple[np.ndarray, str]:
    """`(heights, description)` of `--road`: a CSV file (`t`, `w` [m]) or `iso8608:CLASS[:SEED]`,
    on the controller's grid at speed `V` (m/s)."""
    from .._road import iso8608_road

    if spec.lower().startswith("iso8608:"):
        parts = spec.split(":")
        if len(parts) not in (2, 3) or not parts[1]:
            raise ValueError(f"--road {spec!r} is not allowed; use iso8608:CLASS or iso8608:CLASS:SEED, e.g. iso8608:C:7")
        seed = 0
        if len(parts) == 3:
            try:
                seed = int(parts[2])
            except ValueError:
                raise ValueError(f"--road {spec!r}: SEED={parts[2]!r} is not an integer") from None
        road = iso8608_road(parts[1].upper(), V=V, t1=t1, dt=ctrl_period, seed=seed)
        return road, f"ISO 8608 class {parts[1].upper()} road, seed {seed}, at V={V:g} m/s"
    road, note = read_trace(spec, "w", t1=t1, ctrl_period=ctrl_period)
    return road, note or f"road heights from {spec}"
