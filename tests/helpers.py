"""Shared test utilities: independent integration of sub-models and amplitude fitting."""

import functools
import importlib
import sys
from pathlib import Path

import diffrax
import equinox as eqx
import jax.numpy as jnp
import numpy as np


@functools.partial(eqx.filter_jit)
def _solve(vector_field, inputs_fn, theta, params, x0, ts, rtol, atol, stiff):
    def rhs(t, x, args):
        return vector_field(x, inputs_fn(t, theta), params)

    sol = diffrax.diffeqsolve(
        diffrax.ODETerm(rhs),
        diffrax.Kvaerno5() if stiff else diffrax.Tsit5(),
        t0=ts[0],
        t1=ts[-1],
        dt0=None,
        y0=x0,
        saveat=diffrax.SaveAt(ts=ts),
        stepsize_controller=diffrax.PIDController(rtol=rtol, atol=atol),
        max_steps=500_000,
    )
    return sol.ys


def solve_submodel(vector_field, x0, inputs_fn, params, ts, theta=(), rtol=1e-11, atol=1e-13, stiff=True):
    """Integrate `dx/dt = vector_field(x, inputs_fn(t, theta), params)` tightly, saving at `ts`.

    Pass module-level functions and put what varies in `theta` (traced), so repeated calls
    reuse one compilation.
    """
    ys = _solve(
        vector_field,
        inputs_fn,
        jnp.asarray(theta, dtype=jnp.float64),
        params,
        jnp.asarray(x0, dtype=jnp.float64),
        jnp.asarray(ts, dtype=jnp.float64),
        rtol,
        atol,
        stiff,
    )
    return np.asarray(ys)


def sine_amplitude(t, y, freq_hz):
    """Least-squares amplitude of the `freq_hz` component of `y(t)` (with an offset)."""
    omega = 2 * np.pi * freq_hz
    basis = np.stack([np.sin(omega * t), np.cos(omega * t), np.ones_like(t)], axis=1)
    coef, *_ = np.linalg.lstsq(basis, y, rcond=None)
    return float(np.hypot(coef[0], coef[1]))


def rel_err(actual, expected):
    actual, expected = np.asarray(actual), np.asarray(expected)
    return float(np.max(np.abs(actual - expected)) / np.max(np.abs(expected)))


EXPERIMENTS = Path(__file__).resolve().parent.parent / "experiments"


@functools.cache
def load_experiment(name):
    """Load `experiments/<name>.py` (a folder of scripts, not a package) as a module, by the
    folder's own loader (`experiments/_load.py`), with the folder on the path as when a script
    runs. Once per process: the tests that load a script share its module, and with it the
    programs its module-level jitted functions compiled (a program with `simulate` inside a
    user's jit is not written to the persistent cache, so a fresh module compiles them again)."""
    if str(EXPERIMENTS) not in sys.path:
        sys.path.insert(0, str(EXPERIMENTS))
    return importlib.import_module("_load").sibling(name)


def sampled_data_reference(params, t1, steering=None, road=None):
    """The independent NumPy and scipy reference of the sampled-data loop (linear tire):
    `experiments/peers.py`, which shares no code with the package."""
    return load_experiment("peers").sampled_loop(params, t1, steering=steering, road=road)
