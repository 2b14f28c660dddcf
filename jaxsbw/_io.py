"""Atomic file writing: every output goes to a temporary file beside its target and is
renamed into place, so an interrupted run leaves the previous file or none, never half a file."""

import contextlib
import io
import os
import tempfile
from pathlib import Path

import numpy as np


@contextlib.contextmanager
def atomic_path(path):
    """Yield a temporary path beside `path`; on success it replaces `path` atomically."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        yield Path(tmp)
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def write_bytes(path, data: bytes) -> None:
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)


def write_text(path, text: str) -> None:
    write_bytes(path, text.encode("utf-8"))


def write_csv(path, columns: dict, units: dict | None = None, comment: str | None = None) -> None:
    """Write equal-length 1-D columns as CSV; the header is `name [unit]` when units are given."""
    names = list(columns)
    header = ",".join(f"{n} [{units[n]}]" if units and n in units else n for n in names)
    data = np.column_stack([np.asarray(columns[n], dtype=np.float64) for n in names])
    buf = io.StringIO()
    if comment:
        for line in comment.splitlines():
            buf.write(f"# {line}\n")
    buf.write(header + "\n")
    np.savetxt(buf, data, delimiter=",", fmt="%.10g")
    write_text(path, buf.getvalue())


def save_figure(fig, path, dpi: int = 120) -> None:
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=dpi, format=Path(path).suffix.lstrip(".") or "png")
