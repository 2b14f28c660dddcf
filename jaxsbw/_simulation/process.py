"""Process-wide settings that long sweeps benefit from: a persistent compilation cache, and
glibc keeping XLA's freed buffers for reuse."""

import ctypes
import os
import platform
from pathlib import Path

import jax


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
    page-faults its buffers in again. With the mmap and trim thresholds at 1 GiB, freed blocks
    stay in the heap and are reused. Process-wide and irreversible; the cost is that the
    process keeps its peak memory. `jaxsbw sweep` calls it. Returns `False` (and does
    nothing) where the C library is not glibc.
    """

    if platform.system() != "Linux" or platform.libc_ver()[0] != "glibc":
        return False
    libc = ctypes.CDLL("libc.so.6")
    M_TRIM_THRESHOLD, M_MMAP_THRESHOLD = -1, -3
    return bool(libc.mallopt(M_MMAP_THRESHOLD, 1 << 30)) and bool(libc.mallopt(M_TRIM_THRESHOLD, 1 << 30))
