import os
import shutil
import tempfile

import jax
import pytest

import jaxsbw  # noqa: F401  (enables float64)
from jaxsbw._simulation.process import enable_compilation_cache

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_dtype_promotion", "strict")


# Most of the default run's time is XLA compiling: each distinct structure (tire, inputs, the
# anti-windup law, ctrl_period, a road-feel network), batch size and output grid (t1, dt) of a
# simulation is one program, compiled once per worker and loaded by the other from the
# persistent cache below. A default test therefore takes a shape other tests already use:
# t1 = 1.0 s for a run of the paper's model (tests/test_sweep.py's T1, test_controller.py),
# 1.5 s for tests/test_engine.py's linear cases (and test_mlp.py's network run), 5.0 s for a
# settled step or ramp (tests/test_loop.py), sweeps in chunks of 4 at t1 = 1.0 s. Measure what a
# change costs with tests/compile_stats.py.
PAPER_T1 = 1.0


@pytest.fixture(scope="session")
def dry_paper_run():
    """`(params, traj)`: `paper_params("dry")` simulated for `PAPER_T1` = 1.0 s (1001 samples at
    the controller's 1 ms), the paper's operating point. Shared by every file that needs the plain
    run; its compiled program also serves any `simulate(paper_params(surface, **values), t1=1.0)`
    of the default structure (a changed value is not a new program, a changed static field is)."""
    params = jaxsbw.paper_params("dry")
    return params, jaxsbw.simulate(params, t1=PAPER_T1)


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


def pytest_collection_modifyitems(config, items):
    # pyproject.toml runs `--dist loadgroup`: each file is one group, sent whole to one worker
    # (what `--dist loadfile` does), so its tests reuse what it compiled. A test marked
    # `@pytest.mark.xdist_group("tests/test_engine.py")` joins that file's group instead and runs
    # on its worker, so that it and that file's tests share the programs they compile (an
    # experiment's smoke run at the shapes of the file it names).
    for item in items:
        if item.get_closest_marker("xdist_group") is None:
            item.add_marker(pytest.mark.xdist_group(item.nodeid.split("::")[0]))


def pytest_unconfigure(config):
    directory = getattr(config, "_jaxsbw_cache_owner", None)
    if directory is not None:
        shutil.rmtree(directory, ignore_errors=True)
        os.environ.pop("JAXSBW_TEST_CACHE_DIR", None)
