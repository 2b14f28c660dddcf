"""Saving and loading a trained [`jaxsbw.RoadFeelMLP`][]: one self-describing file.

Layout: a magic line, one line of JSON (format version, hyperparameters, payload length and
SHA-256), then the leaves as written by `eqx.tree_serialise_leaves`. The header alone is
enough to rebuild the model's skeleton, and the checksum catches truncation and corruption.
"""

import hashlib
import io
import json
import os
import tempfile

import equinox as eqx
import jax
import jax.numpy as jnp

from .._config import VERSION
from .._simulation.validation import refuse_tracers
from .mlp import RoadFeelMLP

MAGIC = b"JAXSBW-ROADFEEL-MLP\n"
FORMAT_VERSION = 1


class ModelFileError(ValueError):
    """A model file is missing, truncated, foreign or does not match the expected model."""


def save_model(path, model: RoadFeelMLP) -> None:
    """Write `model` (weights, standardisation, hyperparameters) to `path`, atomically.

    The file is written to a temporary file in the same directory and moved into place with
    `os.replace`, so `path` holds either the old file or the complete new one.

    **Raises:** `ValueError` if `model` is not a `RoadFeelMLP` or is traced (inside `jit`);
    `OSError` if the directory cannot be written.
    """
    if not isinstance(model, RoadFeelMLP):
        raise ValueError(f"model must be a jaxsbw.RoadFeelMLP, not {type(model).__name__}")
    refuse_tracers("save_model", model, "return the model from the jitted call and save it outside jit")
    buf = io.BytesIO()
    eqx.tree_serialise_leaves(buf, model)
    payload = buf.getvalue()

    header = dict(
        format=FORMAT_VERSION,
        kind="RoadFeelMLP",
        jaxsbw_version=VERSION,
        n_inputs=model.n_inputs,
        hidden=model.hidden,
        skip=model.skip,
        input_box=model.input_box is not None,
        payload_bytes=len(payload),
        sha256=hashlib.sha256(payload).hexdigest(),
    )
    path = os.fspath(path)
    directory = os.path.dirname(os.path.abspath(path))
    fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix=".mlp", dir=directory)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(MAGIC)
            f.write(json.dumps(header).encode() + b"\n")
            f.write(payload)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def load_model(path) -> RoadFeelMLP:
    """Read a model written by [`jaxsbw.save_model`][].

    **Raises:** [`jaxsbw.ModelFileError`][] (a `ValueError`) naming `path` when the file is
    missing, not a jaxsbw model file, of another format version, truncated or corrupted.
    """
    path = os.fspath(path)
    try:
        with open(path, "rb") as f:
            data = f.read()
    except FileNotFoundError:
        raise ModelFileError(f"model file {path!r} does not exist") from None
    except OSError as e:
        raise ModelFileError(f"model file {path!r} cannot be read: {e.strerror or e}") from None
    if not data.startswith(MAGIC):
        raise ModelFileError(f"{path!r} is not a jaxsbw road-feel model file (wrong magic bytes)")
    rest = data[len(MAGIC) :]
    line_end = rest.find(b"\n")
    try:
        header = json.loads(rest[:line_end].decode()) if line_end >= 0 else None
    except (UnicodeDecodeError, json.JSONDecodeError):
        header = None
    if not isinstance(header, dict):
        raise ModelFileError(f"model file {path!r} has a truncated or corrupt header")
    if header.get("format") != FORMAT_VERSION or header.get("kind") != "RoadFeelMLP":
        raise ModelFileError(
            f"model file {path!r} has format {header.get('format')!r} / kind {header.get('kind')!r}; "
            f"this version reads format {FORMAT_VERSION} / RoadFeelMLP"
        )
    payload = rest[line_end + 1 :]
    if len(payload) != header.get("payload_bytes"):
        raise ModelFileError(
            f"model file {path!r} is truncated or padded: {len(payload)} payload bytes, "
            f"header says {header.get('payload_bytes')}"
        )
    if hashlib.sha256(payload).hexdigest() != header.get("sha256"):
        raise ModelFileError(f"model file {path!r} is corrupt (checksum mismatch)")
    try:
        n_inputs = int(header["n_inputs"])
        # Files written before the training box was stored have none.
        box = jnp.zeros((2, n_inputs)) if header.get("input_box", False) else None
        skeleton = RoadFeelMLP(
            n_inputs, int(header["hidden"]), key=jax.random.PRNGKey(0), skip=bool(header["skip"]), input_box=box
        )
        return eqx.tree_deserialise_leaves(io.BytesIO(payload), skeleton)
    except Exception as e:  # a header that does not match its payload
        raise ModelFileError(f"model file {path!r} does not match its header: {e}") from None
