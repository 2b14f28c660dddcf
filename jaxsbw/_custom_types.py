"""Type aliases for the arrays the package passes around, defined once (as diffrax's
`_custom_types.py` does). Shapes read as jaxtyping's: `*batch` is zero or more batch axes."""

from typing import TypeAlias

import numpy as np
from jaxtyping import Array, ArrayLike, Float, Int, PyTree

# A numeric field of `Params`: one float64 value, or one per scenario of a batch.
ParamValue: TypeAlias = Float[Array, "*batch"]
# A recorded signal on the output grid: `(n,)` for one simulation, `(batch, n)` for a batch.
Signal: TypeAlias = Float[Array, "*batch n"]
# The 14 loop states at every output sample.
StateSignal: TypeAlias = Float[Array, "*batch n 14"]
# A simulation's status code (0 = success) and its step count, per scenario.
StatusCodes: TypeAlias = Int[Array, "*batch"]
# A sampled input on the controller's grid: one trace, or one per scenario.
InputTrace: TypeAlias = Float[ArrayLike, "*rows samples"]
# A loss (or MSE) per iteration of an optimiser, and the wall-clock time (s) at each.
History: TypeAlias = Float[np.ndarray, " iterations"]
# Any array-like of floats (a scalar, a vector, a batch), for fields converted on the way in.
FloatArray: TypeAlias = Float[Array, "..."]
# A pytree of arrays: an optimiser's iterate, a solver's state.
PyTreeOfArrays: TypeAlias = PyTree[Array]
