"""Measured traces: one reader for every CSV file a user gives, and the resampler onto the
controller's grid.

A trace file is a text table: lines starting with `#` are comments, the first other line is
the header, one name per column with its unit in brackets (`t [s],delta_sw [deg]`). The
separator is found from the header (`,`, `;`, a tab, or blanks); with `;`, a tab or blanks
as separator a decimal comma (`0,25`) is read as a decimal point. Units are parsed and
converted to SI with `pint`, so `[ms]`, `[deg]`, `[mm]`, `[cm]`, `[kN m]`, `[m/s^2]` and the
like all work; a column's unit must fit what the column is (an angle for `delta_sw`, a length
for `w`, a torque for `feedback_torque`, ...). docs/inputs.md ("Trace files") has the rules.
"""

import math
import re
from pathlib import Path
from typing import NamedTuple

import numpy as np

from .._model.loop import SIGNAL_UNITS
from .validation import refuse_tracers

# A gap longer than this many median sampling intervals is refused: a logger that dropped
# samples, which a straight line would bridge without a word.
MAX_GAP_INTERVALS = 5.0

# The SI unit each known column is read in (what the model takes); any other column is
# converted to its unit's SI base units.
_COLUMN_UNITS = {**SIGNAL_UNITS, "tracking_error": "rad", "T_d": "N m"}  # T_d: a driver-torque trace


def _column_unit(name: str) -> str | None:
    if name in _COLUMN_UNITS:
        return _COLUMN_UNITS[name]
    for known in ("feedback_torque", "road_feel_current", "tau_e"):
        if name.startswith(known + "_"):  # feedback_torque_dry, ... (a fit target's columns)
            return _COLUMN_UNITS[known]
    return None


_REGISTRY = None


def _units():
    global _REGISTRY
    if _REGISTRY is None:
        # Imported here, not at the top: pint takes about 1 s to import (python -X importtime on
        # two busy cores) and only a trace whose header carries units needs it.
        import pint

        _REGISTRY = pint.UnitRegistry(autoconvert_offset_to_baseunit=True)
    return _REGISTRY


def _parse_unit(text: str):
    """A pint unit of a header's `[...]` text; `-` and `1` are dimensionless."""
    text = text.strip()
    if text in ("-", "1", ""):
        return _units().dimensionless
    # "N m" and "N*m" both mean newton metre; "^" is a power (pint reads "**").
    return _units().parse_units(text.replace("^", "**"))


class Trace(NamedTuple):
    """One column of a trace file, in SI units, on the file's own times.

    - `t` (s): the sample times, after the unit of the time column and `time_offset`.
    - `x`: the column's values in `unit`.
    - `name`: the column's name; `unit`: its SI unit (`"rad"`, `"m"`, `"N m"`, ...).
    - `file_unit`: the unit the header gave it (`None` where it gave none).
    - `notes`: what the reader converted, one line each (empty if nothing), for the user.
    """

    t: np.ndarray
    x: np.ndarray
    name: str
    unit: str
    file_unit: str | None
    notes: tuple[str, ...]


def _split_header(name_text: str):
    m = re.fullmatch(r"\s*([^\[\]]*?)\s*(?:\[([^\[\]]*)\])?\s*", name_text)
    if m is None:
        return name_text.strip(), None
    return m.group(1), m.group(2)


def _separator(header: str) -> str | None:
    for sep in (";", "\t", ","):
        if sep in header:
            return sep
    return None  # blanks


def _cells(line: str, sep: str | None) -> list[str]:
    cells = line.split(sep) if sep is not None else line.split()
    return [c.strip().strip('"').strip("'").strip() for c in cells]


def _number(cell: str, decimal_comma: bool) -> float:
    if decimal_comma:
        cell = cell.replace(",", ".")
    return float(cell)


def _conversion(path, line, name, unit_text, si_unit, assume_si):
    """`(factor, note)` taking the column from `unit_text` to `si_unit` (or to SI base units)."""
    if unit_text is None:
        if assume_si:
            return 1.0, None
        wanted = si_unit or "SI units"
        raise ValueError(
            f"{path}, line {line}: column {name} has no unit in the header; write it as {name} [{wanted}] "
            f"(or [deg], [ms], [mm], ... as the data are), or pass assume_si=True (CLI: --assume-si) to read it in {wanted}"
        )
    import pint  # here, as in `_units`: only a header with units needs it

    try:
        unit = _parse_unit(unit_text)
    except (pint.errors.PintError, ValueError, TypeError, AttributeError, SyntaxError, AssertionError):
        raise ValueError(f"{path}, line {line}: column {name} has the unit [{unit_text}], which is not a unit "
                         "jaxsbw knows (e.g. s, ms, rad, deg, m, mm, cm, N m, A)") from None
    q = _units().Quantity(1.0, unit)
    try:
        target = _parse_unit(si_unit) if si_unit is not None else q.to_base_units().units
        factor = float(q.to(target).magnitude)
    except pint.errors.DimensionalityError:
        raise ValueError(f"{path}, line {line}: column {name} [{unit_text}] cannot be converted to {si_unit}: "
                         f"{unit_text} is a unit of {q.dimensionality}, not of what {name} is") from None
    si_text = si_unit if si_unit is not None else f"{target:~}"
    if not math.isfinite(factor) or factor <= 0:
        raise ValueError(f"{path}, line {line}: column {name} [{unit_text}] has no finite positive factor to {si_text}")
    note = None if factor == 1.0 else f"{name} [{unit_text}] converted to {si_text} (x {factor:.6g})"
    return factor, note


def read_trace(path, *, column: str | None = None, time_offset=None, assume_si: bool = False,
               time_column: str = "t") -> Trace:
    """Read one column of a measured trace file, in SI units, on the file's own times.

    **Arguments:**

    - `path`: a text table (CSV, `;`- or tab-separated; `#` starts a comment line) whose
      header names a time column `t` and the signal's column, each with its unit in brackets,
      e.g. `t [ms];delta_sw [deg]`. Units are converted to SI (`t` to s, `delta_sw` to rad,
      `w` to m, `feedback_torque*` to N m, other columns to SI base units).
    - `column`: the column to read; `None` takes the one column besides `t` (refused if there
      are several).
    - `time_offset`: `None` keeps the file's times; a number (s, after the time unit's
      conversion) is subtracted from them; `"start"` subtracts the first time, so the trace
      starts at 0 s.
    - `assume_si`: read a column whose header has no unit in its SI unit; without it such a
      column is refused, since a unit that is not written is a unit that is guessed.
    - `time_column`: the name of the time column (default `t`).

    **Returns:** a [`jaxsbw.Trace`][] `(t [s], x [SI], name, unit, file_unit, notes)`.

    **Raises:** `ValueError` in one line naming the file, the line and the problem: no such
    column (several columns and none chosen), an unknown unit or one of the wrong kind, a
    column without a unit (without `assume_si`), a value that is not a finite number, times
    that do not increase, a gap longer than `MAX_GAP_INTERVALS` median sampling intervals,
    fewer than two rows, or a file that cannot be read.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8-sig")
    except UnicodeDecodeError:
        raise ValueError(f"{path}: not a text CSV file") from None
    except OSError as e:
        raise ValueError(f"{path}: cannot be read ({e.strerror or e})") from None
    rows = [(i + 1, ln) for i, ln in enumerate(text.splitlines()) if ln.strip() and not ln.lstrip().startswith("#")]
    if not rows:
        raise ValueError(f"{path}: no header and no data")
    header_line, header_text = rows[0]
    sep = _separator(header_text)
    # Blank-separated headers: a unit in brackets may hold blanks itself ("tau_e [N m]").
    header_cells = (_cells(header_text, sep) if sep is not None
                    else re.findall(r"[^\s\[\]]+(?:\s*\[[^\]]*\])?", header_text))
    fields = [_split_header(c) for c in header_cells]
    names = [n for n, _ in fields]
    if time_column not in names:
        raise ValueError(f"{path}, line {header_line}: no time column {time_column} in the header "
                         f"({', '.join(names)}); need {time_column} [s] and the signal's column")
    others = [n for n in names if n != time_column]
    if column is None:
        if len(others) != 1:
            raise ValueError(f"{path}, line {header_line}: {len(others)} columns besides {time_column} "
                             f"({', '.join(others) or 'none'}); choose one with column=")
        column = others[0]
    if column not in names:
        raise ValueError(f"{path}, line {header_line}: no column {column} in the header ({', '.join(names)}); "
                         f"need {time_column} [s] and {column}")
    it, ic = names.index(time_column), names.index(column)
    si_unit = _column_unit(column)
    t_factor, t_note = _conversion(path, header_line, time_column, fields[it][1], "s", assume_si)
    x_factor, x_note = _conversion(path, header_line, column, fields[ic][1], si_unit, assume_si)
    # A decimal comma only where the separator is not a comma.
    decimal_comma = sep is not None and sep != "," and any("," in ln for _, ln in rows[1:])
    lines, t, x = [], [], []
    for line, row_text in rows[1:]:
        cells = _cells(row_text, sep)
        if len(cells) != len(names):
            raise ValueError(f"{path}, line {line}: {len(cells)} values, the header has {len(names)}")
        values = []
        for name, cell in ((time_column, cells[it]), (column, cells[ic])):
            try:
                value = _number(cell, decimal_comma)
            except ValueError:
                raise ValueError(f"{path}, line {line}: {name}={cell!r} is not a number") from None
            if not math.isfinite(value):
                raise ValueError(f"{path}, line {line}: {name}={cell} is not finite")
            values.append(value)
        if t and not values[0] > t[-1]:
            raise ValueError(f"{path}, line {line}: {time_column}={values[0]:g} does not increase "
                             f"(the previous is {t[-1]:g})")
        lines.append(line)
        t.append(values[0])
        x.append(values[1])
    if len(t) < 2:
        raise ValueError(f"{path}: {len(t)} data row(s); a trace needs at least two")
    t = np.asarray(t) * t_factor
    x = np.asarray(x) * x_factor
    steps = np.diff(t)
    typical = float(np.median(steps))
    worst = int(np.argmax(steps))
    if steps[worst] > MAX_GAP_INTERVALS * typical:
        raise ValueError(f"{path}, line {lines[worst + 1]}: a gap of {steps[worst]:g} s after t={t[worst]:g} s, "
                         f"{steps[worst] / typical:.3g} times the median sampling interval {typical:g} s; "
                         f"fill the gap or cut the trace there (at most {MAX_GAP_INTERVALS:g} intervals)")
    notes = [n for n in (t_note, x_note) if n]
    if decimal_comma:
        notes.append(f"decimal commas read as decimal points ({sep!r}-separated)")
    if time_offset is not None:
        if isinstance(time_offset, str):
            if time_offset != "start":
                raise ValueError(f"time_offset={time_offset!r} is not allowed; give a number of seconds or 'start'")
            offset = float(t[0])
        else:
            try:
                offset = float(time_offset)
            except (TypeError, ValueError):
                raise ValueError(f"time_offset={time_offset!r} is not allowed; give a number of seconds or 'start'"
                                 ) from None
            if not math.isfinite(offset) or isinstance(time_offset, bool):
                raise ValueError(f"time_offset={time_offset!r} is not allowed; give a finite number of seconds or 'start'")
        if offset != 0.0:
            t = t - offset
            notes.append(f"{time_column} shifted by {-offset:g} s (the trace starts at {t[0]:g} s)")
    unit = si_unit if si_unit is not None else _si_text(fields[ic][1])
    return Trace(t=t, x=x, name=column, unit=unit, file_unit=fields[ic][1], notes=tuple(notes))


def _si_text(unit_text):
    if unit_text is None:
        return "-"
    return f"{_units().Quantity(1.0, _parse_unit(unit_text)).to_base_units().units:~}" or "-"


def _box_average(t, x, centres, half):
    """The mean of the linear interpolant of `(t, x)` over `[c - half, c + half]` (clipped to
    the data's span) for each centre `c`: exact, from the interpolant's running integral."""
    area = np.concatenate([[0.0], np.cumsum(0.5 * (x[1:] + x[:-1]) * np.diff(t))])

    def integral(tau):
        tau = np.clip(tau, t[0], t[-1])
        k = np.clip(np.searchsorted(t, tau, side="right") - 1, 0, t.size - 2)
        xt = np.interp(tau, t, x)
        return area[k] + 0.5 * (x[k] + xt) * (tau - t[k])

    lo = np.clip(centres - half, t[0], t[-1])
    hi = np.clip(centres + half, t[0], t[-1])
    return (integral(hi) - integral(lo)) / (hi - lo)


def resample(t, x, t1: float, ctrl_period: float) -> np.ndarray:
    """A trace `(t, x)` on the controller's grid `t_k = k ctrl_period`, `k = 0, ..., t1 / ctrl_period`.

    **Arguments:**

    - `t` (s): increasing sample times covering `[0, t1]`; `x`: the values (any unit, kept).
    - `t1` (s): the grid's end, a whole multiple of `ctrl_period` (s).

    Samples already on the grid are taken as they are. A trace sampled as finely as the grid
    or more coarsely is interpolated linearly. A trace sampled more finely than the grid
    (median interval below `ctrl_period`) is first averaged over one period around each grid
    point (the mean of its linear interpolant over `[t_k - ctrl_period/2, t_k + ctrl_period/2]`,
    half of that at the ends): content at the grid's sampling frequency and its multiples,
    which plain sampling would fold down to low frequencies, is removed.

    **Returns:** `(t1 / ctrl_period + 1,)` float64 values.

    **Raises:** `ValueError` for times that do not increase or do not cover `[0, t1]`, a `t1`
    that is not a whole multiple of `ctrl_period`, or non-finite values.
    """
    refuse_tracers("resample", (t, x), "resample the measured trace before jit (it is read with NumPy) and pass "
                   "the result to simulate")
    t = np.asarray(t, dtype=np.float64)
    x = np.asarray(x, dtype=np.float64)
    if t.ndim != 1 or x.shape != t.shape or t.size < 2:
        raise ValueError(f"t and x must be 1-D of one length >= 2; got shapes {t.shape} and {x.shape}")
    for name, v in (("t", t), ("x", x)):
        if not np.all(np.isfinite(v)):
            raise ValueError(f"{name}[{int(np.argmax(~np.isfinite(v)))}] is not finite; every sample must be")
    if not np.all(np.diff(t) > 0):
        i = int(np.argmax(~(np.diff(t) > 0))) + 1
        raise ValueError(f"t[{i}]={t[i]:g} s does not increase (t[{i - 1}]={t[i - 1]:g} s)")
    for name, v in (("t1", t1), ("ctrl_period", ctrl_period)):
        if isinstance(v, bool) or not isinstance(v, (int, float, np.floating, np.integer)) or not (math.isfinite(v)
                                                                                                  and v > 0):
            raise ValueError(f"{name}={v!r} is not allowed; it must be a finite number > 0 (s)")
    periods = round(t1 / ctrl_period)
    if abs(t1 / ctrl_period - periods) > 1e-9 * max(1.0, t1 / ctrl_period):
        raise ValueError(f"t1={t1!r} is not allowed with ctrl_period={ctrl_period!r}; it must be a whole multiple "
                         "of the controller's period (s)")
    tol = 1e-9 * max(ctrl_period, t1)
    if t[0] > tol or t[-1] < t1 - tol:
        raise ValueError(f"the trace covers {t[0]:g}-{t[-1]:g} s; t1={t1:g} s needs 0-{t1:g} s "
                         "(shift its times with read_trace's time_offset)")
    grid = np.arange(periods + 1) * ctrl_period
    start = int(np.searchsorted(t, -tol))
    if t.size - start >= grid.size and np.max(np.abs(t[start:start + grid.size] - grid)) <= 1e-6 * ctrl_period:
        return x[start:start + grid.size].copy()
    if np.median(np.diff(t)) < ctrl_period * (1 - 1e-9):
        return _box_average(t, x, grid, 0.5 * ctrl_period)
    return np.interp(grid, t, x)


def resample_note(t, t1: float, ctrl_period: float) -> str | None:
    """What `resample` does to times `t` (s), in words for the user (`None`: on the grid)."""
    t = np.asarray(t, dtype=np.float64)
    n = round(t1 / ctrl_period) + 1
    grid = np.arange(n) * ctrl_period
    tol = 1e-9 * max(ctrl_period, t1)
    start = int(np.searchsorted(t, -tol))
    if t.size - start >= n and np.max(np.abs(t[start:start + n] - grid)) <= 1e-6 * ctrl_period:
        return None
    interval = float(np.median(np.diff(t)))
    how = ("averaged over each period (anti-aliasing) onto" if interval < ctrl_period * (1 - 1e-9)
           else "interpolated linearly onto")
    return (f"{t.size} samples at {interval:g} s (median interval), {how} the controller's grid of "
            f"{ctrl_period:g} s ({n} samples)")
