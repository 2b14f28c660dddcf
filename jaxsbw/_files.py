"""Writing output files that a reader can trust.

Every command writes a *set* of files (CSVs, an NPZ, plots, a report). An output directory
holds exactly one complete set, from one run:

- the run writes its whole set into a staging folder beside the output directory
  (`.DIR.jaxsbw-staging.XXXXXXXX`, same file system), adds a manifest
  (`.jaxsbw-output.json`: the command, the version and each file's size and SHA-256), and
  only then swaps the folder in for the directory in one atomic `rename` (Linux
  `renameat2(RENAME_EXCHANGE)`; elsewhere two renames, see `_swap_in`);
- a run that is killed, interrupted or fails leaves the previous set where it was, untouched,
  and its own files only in the hidden staging folder, which the next run into the same
  directory removes;
- the directory is the command's: it is replaced as a whole, so it must be new, empty, or
  the output of an earlier jaxsbw run. A directory holding anything else is refused before
  any work is done (`check_output_dir`), so that a user's files are never deleted.

docs/choices.md ("Output files") gives the reasons for this design.
"""

import contextlib
import ctypes
import datetime
import errno
import fnmatch
import glob
import hashlib
import io
import json
import os
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from ._config import VERSION

try:
    import fcntl
except ImportError:  # not POSIX: no locks, so every staging folder counts as stale
    fcntl = None

MANIFEST_NAME = ".jaxsbw-output.json"
_STAGING_TAG = "jaxsbw-staging"
_PREVIOUS_TAG = "jaxsbw-previous"

# What the commands wrote before output directories carried a manifest: a directory holding
# only these names is recognised as an earlier jaxsbw run's and may be replaced.
_SURFACE_NAMES = ("dry", "wet", "icy", "all")
_UNMANIFESTED_OUTPUT_NAMES = (
    "trajectory_*.csv", "fig8_*.png", "fig9?_*.png", "fig10_*.png", "fig11_*.png",  # simulate, reproduce
    "tables_1_4_5.csv", "tables_2_and_6.csv", "report.md", "summary.json",  # reproduce
    "factors.json", "history.csv", "fit_torque.png",  # fit
    "sweep.csv", "sweep.npz", "heatmap_*.png",  # sweep
    *(f"{s}{suffix}" for s in _SURFACE_NAMES for suffix in (".mlp", "_history.csv", "_loss.png", "_current.png")),
)


def _is_temporary_of(name: str, patterns) -> bool:
    """Whether `name` is an `atomic_path` temporary (`.TARGET.XXXXXXXX.tmp`) of a matching target."""
    if not (name.startswith(".") and name.endswith(".tmp")):
        return False
    target = name[1:-4].rsplit(".", 1)[0]
    return any(fnmatch.fnmatchcase(target, p) for p in patterns)


def _lock(path, *, blocking: bool):
    """An exclusive `flock` on `path` (a file or a directory), or `None` if another process
    holds one. The kernel drops the lock when its holder dies, however it dies: that is how
    a killed run's leftovers are told from a live run's."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except FileNotFoundError:
        return None
    if fcntl is None:
        return fd
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | (0 if blocking else fcntl.LOCK_NB))
    except BlockingIOError:
        os.close(fd)
        return None
    return fd


# --------------------------------------------------------------------------------------------
# Single files
# --------------------------------------------------------------------------------------------


def _remove_stale_temporaries(path: Path) -> None:
    """Delete `.NAME.*.tmp` files that a killed writer of `path` left behind."""
    for leftover in path.parent.glob(f".{glob.escape(path.name)}.*.tmp"):
        fd = _lock(leftover, blocking=False)
        if fd is not None:
            try:
                leftover.unlink(missing_ok=True)
            finally:
                os.close(fd)


@contextlib.contextmanager
def atomic_path(path) -> Iterator[Path]:
    """Yield a temporary path beside `path`; on success it replaces `path` atomically.

    The temporary file is locked while it is written, so a later write of the same `path`
    can remove the temporary files of writers that were killed, and only those.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    _remove_stale_temporaries(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    if fcntl is not None:
        fcntl.flock(fd, fcntl.LOCK_EX)
    try:
        yield Path(tmp)
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise
    finally:
        os.close(fd)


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


def json_safe(obj, reasons: dict | None = None, _where: str = ""):
    """`(value, nulls)`: `obj` with every NaN or infinite float as `None`, and
    `{"key.path": reason}` for each, the reason the first of `reasons` (`{key prefix: why}`)
    whose prefix starts the key path, else "not a finite number (nan)" or "(inf)"."""
    nulls = {}
    if isinstance(obj, dict):
        out = {}
        for k, v in obj.items():
            out[k], more = json_safe(v, reasons, f"{_where}.{k}" if _where else str(k))
            nulls.update(more)
        return out, nulls
    if isinstance(obj, (list, tuple)):
        out = []
        for i, v in enumerate(obj):
            value, more = json_safe(v, reasons, f"{_where}[{i}]")
            out.append(value)
            nulls.update(more)
        return out, nulls
    if isinstance(obj, (float, np.floating)) and not np.isfinite(obj):
        why = next((r for prefix, r in (reasons or {}).items() if _where.startswith(prefix)),
                   f"not a finite number ({float(obj)})")
        return None, {_where: why}
    if isinstance(obj, np.integer):
        return int(obj), nulls
    if isinstance(obj, np.floating):
        return float(obj), nulls
    return obj, nulls


def write_json(path, obj: dict, reasons: dict | None = None) -> None:
    """Write `obj` as strict JSON: NaN and infinities become `null`, and the key `"nulls"`
    says why for each (`reasons`: `{key prefix: why}`; see `json_safe`)."""
    value, nulls = json_safe(obj, reasons)
    if nulls:
        value["nulls"] = nulls
    write_text(path, json.dumps(value, indent=2, allow_nan=False) + "\n")


def save_figure(fig, path, dpi: int = 120) -> None:
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=dpi, format=Path(path).suffix.lstrip(".") or "png")


# --------------------------------------------------------------------------------------------
# Output sets
# --------------------------------------------------------------------------------------------


def _read_manifest(directory: Path) -> dict | None:
    """The manifest of `directory`, or `None` if it has none.

    **Raises:** `ValueError` if the manifest is there but unreadable.
    """
    path = directory / MANIFEST_NAME
    if not path.is_file():
        return None
    try:
        manifest = json.loads(path.read_text())
        files = manifest["files"]
        if not isinstance(files, dict):
            raise TypeError
    except (ValueError, KeyError, TypeError):
        raise ValueError(f"{path} is not a jaxsbw output manifest (unreadable JSON or no 'files')") from None
    return manifest


def _signed_by_jaxsbw(directory: Path) -> bool:
    """Whether a file of `directory` carries jaxsbw's mark: a saved network, or a CSV or report
    whose first line names jaxsbw (every CSV the commands write starts `# jaxsbw <version>`)."""
    for entry in os.scandir(directory):
        if not entry.is_file(follow_symlinks=False):
            continue
        if entry.name.endswith(".mlp"):
            return True
        if entry.name.endswith((".csv", ".md")):
            try:
                with open(entry.path, encoding="utf-8", errors="replace") as f:
                    if "jaxsbw" in f.readline():
                        return True
            except OSError:
                continue
    return False


def _foreign_entries(directory: Path) -> list[str]:
    """The entries of `directory` that no jaxsbw run wrote, sorted."""
    manifest = _read_manifest(directory)
    owned = set(manifest["files"]) if manifest is not None else set()
    patterns = tuple(owned) if manifest is not None else _UNMANIFESTED_OUTPUT_NAMES
    # Without a manifest, names alone could be a user's own `report.md` and `history.csv`: one
    # of the files must also say that jaxsbw wrote it.
    signed = manifest is not None or _signed_by_jaxsbw(directory)
    foreign = []
    for entry in os.scandir(directory):
        name = entry.name
        if name == MANIFEST_NAME or _is_temporary_of(name, patterns):
            continue
        is_file = entry.is_file(follow_symlinks=False)
        if manifest is not None and name in owned and is_file:
            continue
        if manifest is None and signed and is_file and any(fnmatch.fnmatchcase(name, p) for p in patterns):
            continue
        foreign.append(name + ("" if is_file else "/"))
    return sorted(foreign)


def check_output_dir(out, *, argument: str = "--out") -> Path:
    """Check that `out` may take a new output set, and return it as an absolute real path.

    `out` may be absent, an empty directory, or a directory an earlier jaxsbw run wrote (its
    manifest lists every file in it; a directory from before manifests holds only the names
    the commands write). Call it before any work, so that a bad `out` costs nothing.

    **Raises:** `ValueError` naming `argument`, `out` and what is wrong: not a directory, the
    current directory (or one that holds it), a file system root, or holding entries that no
    jaxsbw run wrote (listed, so the user can move them).
    """
    given = out
    out = Path(os.path.realpath(os.path.expanduser(os.fspath(out))))
    if out.parent == out:
        raise ValueError(f"{argument} {given} is a file system root; give a directory for this run's files")
    cwd = Path(os.path.realpath(os.getcwd()))
    if cwd == out or out in cwd.parents:
        raise ValueError(
            f"{argument} {given} is the current directory or holds it; the directory is replaced as a whole, "
            "so run from elsewhere or give a subdirectory"
        )
    if os.path.lexists(out) and not out.is_dir():
        raise ValueError(f"{argument} {given} exists and is not a directory")
    if out.is_dir():
        foreign = _foreign_entries(out)
        if foreign:
            shown = ", ".join(foreign[:3]) + (f" and {len(foreign) - 3} more" if len(foreign) > 3 else "")
            raise ValueError(
                f"{argument} {given} holds {shown}, which no jaxsbw run wrote; the directory is replaced as a "
                "whole, so give a new or empty directory or an earlier run's output, or move those files"
            )
    return out


def _file_digest(path: Path) -> dict:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
        # The set is complete on disk before the rename that publishes it.
        os.fsync(f.fileno())
    return dict(bytes=path.stat().st_size, sha256=h.hexdigest())


def _write_manifest(staging: Path, command: str) -> None:

    files = {}
    for entry in sorted(os.scandir(staging), key=lambda e: e.name):
        if entry.name == MANIFEST_NAME:
            continue
        if not entry.is_file(follow_symlinks=False):
            raise RuntimeError(f"internal error: {command} wrote {entry.name}, which is not a plain file")
        files[entry.name] = _file_digest(Path(entry.path))
    manifest = dict(
        jaxsbw_version=VERSION,
        command=command,
        written=datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        files=files,
    )
    write_text(staging / MANIFEST_NAME, json.dumps(manifest, indent=2) + "\n")


def verify_output_dir(directory) -> dict:
    """Check that `directory` holds the complete set its manifest lists, byte for byte.

    **Returns:** the manifest.

    **Raises:** `ValueError` if the manifest is missing or unreadable, a listed file is
    missing or differs (size or SHA-256), or the directory holds anything the manifest does
    not list.
    """
    directory = Path(directory)
    manifest = _read_manifest(directory)
    if manifest is None:
        raise ValueError(f"{directory} has no {MANIFEST_NAME}; it is not a complete jaxsbw output set")
    extra = _foreign_entries(directory)
    if extra:
        raise ValueError(f"{directory} holds {', '.join(extra)}, which {MANIFEST_NAME} does not list")
    for name, expected in manifest["files"].items():
        path = directory / name
        if not path.is_file():
            raise ValueError(f"{directory}: {name} is listed in {MANIFEST_NAME} but missing")
        h = hashlib.sha256(path.read_bytes()).hexdigest()
        if path.stat().st_size != expected.get("bytes") or h != expected.get("sha256"):
            raise ValueError(f"{directory}: {name} differs from the file {MANIFEST_NAME} lists")
    return manifest


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _exchange(a: Path, b: Path) -> bool:
    """Swap two directories in one atomic step (Linux `renameat2(RENAME_EXCHANGE)`).

    **Returns:** `False` where the C library or the file system cannot do it.
    """
    try:
        renameat2 = ctypes.CDLL(None, use_errno=True).renameat2
    except (OSError, AttributeError):
        return False
    at_fdcwd, rename_exchange = -100, 2
    if renameat2(at_fdcwd, os.fsencode(a), at_fdcwd, os.fsencode(b), rename_exchange) == 0:
        return True
    err = ctypes.get_errno()
    if err in (errno.EINVAL, errno.ENOSYS, errno.EOPNOTSUPP, errno.ENOTSUP):
        return False
    raise OSError(err, os.strerror(err), os.fspath(b))


def _swap_in(staging: Path, out: Path) -> None:
    """Put the complete set in `staging` at `out`, removing the set that was there."""
    _fsync_dir(staging)
    if not os.path.lexists(out):
        os.rename(staging, out)
    elif _exchange(staging, out):
        shutil.rmtree(staging)  # the previous set, now under the staging name
    else:
        # Two renames: a run killed between them leaves `out` absent and the previous set
        # under the `jaxsbw-previous` name, which the next run puts back (`_remove_leftovers`).
        # The previous set is locked meanwhile, so that no other run puts it back early.
        previous = Path(tempfile.mkdtemp(prefix=f".{out.name}.{_PREVIOUS_TAG}.", dir=out.parent))
        fd = _lock(out, blocking=True)
        try:
            os.rename(out, previous)  # onto the empty folder just made: POSIX allows it
            os.rename(staging, out)
        finally:
            if fd is not None:
                os.close(fd)
        shutil.rmtree(previous)
    _fsync_dir(out.parent)


def _remove_leftovers(out: Path) -> None:
    """Remove the staging folders of killed runs into `out`; put back a previous set that a
    run killed in the middle of a two-rename swap left aside."""
    leftovers = sorted(out.parent.glob(f".{glob.escape(out.name)}.jaxsbw-*"), key=os.path.getmtime, reverse=True)
    for leftover in leftovers:
        if leftover.is_symlink() or not leftover.is_dir():
            continue
        if _STAGING_TAG not in leftover.name and _PREVIOUS_TAG not in leftover.name:
            continue
        fd = _lock(leftover, blocking=False)
        if fd is None:
            continue  # a live run's
        try:
            if _PREVIOUS_TAG in leftover.name and not os.path.lexists(out):
                os.rename(leftover, out)
            else:
                shutil.rmtree(leftover, ignore_errors=True)
        finally:
            os.close(fd)


@contextlib.contextmanager
def output_set(out, command: str, *, argument: str = "--out") -> Iterator[Path]:
    """Write one run's files as a set: yield an empty staging folder, and on success swap it in
    for `out` with a manifest; on any failure (an exception, Ctrl-C) `out` is left as it was.

    **Arguments:**

    - `out`: the output directory (created, with its parents). See `check_output_dir`.
    - `command`: what wrote the set, recorded in the manifest (e.g. `"sweep"`).
    - `argument`: how error messages name `out` (`"--out"` for the CLI).

    Write only plain files, directly into the staging folder.

    **Raises:** `ValueError` as `check_output_dir` (checked again just before the swap, in
    case files arrived in `out` during the run); `OSError` if the parent of `out` cannot be
    written.
    """
    out = check_output_dir(out, argument=argument)
    out.parent.mkdir(parents=True, exist_ok=True)
    _remove_leftovers(out)
    staging = Path(tempfile.mkdtemp(prefix=f".{out.name}.{_STAGING_TAG}.", dir=out.parent))
    lock = _lock(staging, blocking=True)
    try:
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(staging, 0o777 & ~umask)  # mkdtemp's 0o700 would make the outputs private
        yield staging
        _write_manifest(staging, command)
        check_output_dir(out, argument=argument)
        _swap_in(staging, out)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    finally:
        if lock is not None:
            os.close(lock)
