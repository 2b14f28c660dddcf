import os
import shutil
import tempfile

import jax
import pytest

import jaxsbw  # noqa: F401  (enables float64)
from jaxsbw._simulation.process import enable_compilation_cache

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_dtype_promotion", "strict")


@pytest.fixture
def getkey():
    keys = iter(jax.random.split(jax.random.key(5678), 1000))
    return lambda: next(keys)


def pytest_configure(config):
    # One persistent compilation cache per test session, fresh every time (so a run measures what
    # CI sees), shared by the xdist workers and the `jaxsbw` subprocesses the CLI tests start: a
    # program compiled by one process is loaded by the others instead of compiled again. The
    # controller creates it; workers inherit the variable.
    if "JAXSBW_TEST_CACHE_DIR" not in os.environ:
        directory = tempfile.mkdtemp(prefix="jaxsbw-test-xla-")
        os.environ["JAXSBW_TEST_CACHE_DIR"] = os.environ["JAXSBW_CACHE_DIR"] = directory
        config._jaxsbw_cache_owner = directory
    enable_compilation_cache(os.environ["JAXSBW_TEST_CACHE_DIR"])
    # Opt-in measurement of compilations and CPU time per test (tests/compile_stats.py).
    if os.environ.get("JAXSBW_COMPILE_STATS"):
        from compile_stats import CompileStats

        config.pluginmanager.register(CompileStats(os.environ["JAXSBW_COMPILE_STATS"]), "compile_stats")


def pytest_unconfigure(config):
    directory = getattr(config, "_jaxsbw_cache_owner", None)
    if directory is not None:
        shutil.rmtree(directory, ignore_errors=True)
        os.environ.pop("JAXSBW_TEST_CACHE_DIR", None)
