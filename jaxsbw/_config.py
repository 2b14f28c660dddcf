"""Configuration shared by every module: float64, and the package version.

jaxsbw computes in float64. The actuator's electrical and mechanical time constants span
four decades (its eigenvalues reach about 3200 rad/s against vehicle modes of 3-30 rad/s),
and float32 loses the slow signals under the fast ones, so importing jaxsbw enables JAX's
64-bit mode. `require_x64` guards every public entry point, so a later
`jax.config.update("jax_enable_x64", False)` by the user gives an error, never a silent
float32 result.
"""

import importlib.metadata

import jax

# The version, from the installed package's metadata (pyproject.toml holds the one number).
# A source tree that was never installed has no metadata; it reports a local version.
try:
    VERSION: str = importlib.metadata.version("jaxsbw")
except importlib.metadata.PackageNotFoundError:
    VERSION = "0+unknown"

jax.config.update("jax_enable_x64", True)


def require_x64() -> None:
    if not jax.config.read("jax_enable_x64"):
        raise RuntimeError(
            "jaxsbw needs JAX's 64-bit mode (jax_enable_x64=True), which importing jaxsbw "
            "turns on; it has since been turned off. Call "
            "jax.config.update('jax_enable_x64', True) before using jaxsbw."
        )
