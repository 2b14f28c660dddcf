"""docs/model.md states what the code does: its parameter and state tables against the code.

The tables are read from the page's Markdown, so an edit to either side that the other does
not follow fails here: units, admissible ranges and sources against `Params.describe()`, the
listed values against `paper_params`, the state orders against `STATE_NAMES`.
"""

import re
from pathlib import Path

import numpy as np
import pytest

import jaxsbw
from jaxsbw._model.actuator import ACTUATOR_STATES

PAGE = (Path(__file__).resolve().parents[1] / "docs" / "model.md").read_text(encoding="utf-8")


def _section(number: int) -> str:
    match = re.search(rf"^## {number}\. .*?(?=^## |\Z)", PAGE, re.MULTILINE | re.DOTALL)
    assert match, f"docs/model.md has no section {number}"
    return match.group(0)


def _rows(text: str, header_start: str) -> list[list[str]]:
    """The body rows of the Markdown table whose header row starts with `header_start`."""
    lines = text.splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith(header_start))
    rows = []
    for line in lines[start + 2 :]:
        if not line.startswith("|"):
            break
        rows.append([cell.strip() for cell in line.strip().strip("|").split("|")])
    return rows


def _number(cell: str) -> float:
    return float(cell.split()[0])


def test_parameter_table_is_params_describe():
    rows = _rows(_section(10), "| name |")
    described = jaxsbw.Params.describe()
    names = [row[0].strip("`") for row in rows]
    assert sorted(names) == sorted(described), "every numeric field of Params, once"
    p = jaxsbw.paper_params("dry")
    for name, unit, allowed, source, _meaning, value in rows:
        name = name.strip("`")
        assert (unit, allowed, source) == (
            described[name]["unit"], described[name]["allowed"], described[name]["source"]
        ), name
        # The page rounds to four significant figures (30 deg is written 0.5236).
        assert _number(value) == pytest.approx(float(getattr(p, name)), rel=1e-4), name


def test_surface_table_is_paper_params():
    rows = _rows(_section(10), "| surface |")
    assert [row[0] for row in rows] == list(jaxsbw.SURFACES)
    names = ("k2", "w_amp", "a", "b", "c", "mu")
    for surface, *values in rows:
        p = jaxsbw.paper_params(surface)
        np.testing.assert_allclose([_number(v) for v in values], [float(getattr(p, n)) for n in names],
                                   rtol=1e-12, err_msg=surface)


def test_state_orders_are_the_code_s():
    actuator = [row[1].strip("`") for row in _rows(_section(1), "| # |")]
    assert tuple(actuator) == ACTUATOR_STATES
    loop = " ".join(row[1] for row in _rows(_section(8), "| index |"))
    listed = [name for name in re.findall(r"[A-Za-z_]\w*", loop)
              if name not in ("actuator", "bicycle", "quarter", "car", "controller", "I_k")]
    assert tuple(listed) == jaxsbw.STATE_NAMES


def test_every_name_the_page_cites_exists():
    cited = set(re.findall(r"\bjaxsbw((?:\.[A-Za-z_]\w*)+)", PAGE))
    assert cited, "the page cites the API"
    missing = []
    for dotted in cited:
        obj = jaxsbw
        for part in dotted.strip(".").split("."):
            obj = getattr(obj, part, None)
        if obj is None:
            missing.append("jaxsbw" + dotted)
    assert not missing, f"docs/model.md cites names jaxsbw does not have: {missing}"


def test_recorded_signals_are_signal_units():
    text = _section(8)
    listed = text[text.index("The recorded signals"):].split("\n\n")[0]
    names = re.findall(r"`(\w+)`", listed)
    assert set(names) - {"SIGNAL_UNITS"} == set(jaxsbw.SIGNAL_UNITS)
