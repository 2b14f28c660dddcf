"""Type aliases for the arrays the package passes around, defined once (as diffrax's
`_custom_types.py` does). Shapes read as jaxtyping's: `*batch` is zero or more batch axes."""

from typing import TypeAlias

from jaxtyping import Array, ArrayLike, Bool, Float, Int

# A Python number or a 0-d array: a time, a tolerance, a target value.
RealScalarLike: TypeAlias = float | int | Float[ArrayLike, ""]
# A numeric field of `Params`: one float64 value, or one per scenario of a batch.
ParamValue: TypeAlias = Float[Array, "*batch"]
# A recorded signal on the output grid: `(n,)` for one simulation, `(batch, n)` for a batch.
Signal: TypeAlias = Float[Array, "*batch n"]
# The 14 loop states at every output sample.
StateSignal: TypeAlias = Float[Array, "*batch n 14"]
# A simulation's status code (0 = success) and its step count, per scenario.
Status: TypeAlias = Int[Array, "*batch"]
# A sampled input on the controller's grid: one trace, or one per scenario.
InputTrace: TypeAlias = Float[ArrayLike, "*rows samples"]
# Frequencies (Hz) and the complex gains at them.
Frequencies: TypeAlias = Float[ArrayLike, " *freqs"]
Gains: TypeAlias = Array  # complex128, `(*batch, *freqs)`
# Which scenarios succeeded.
Mask: TypeAlias = Bool[Array, "*batch"]
# The road-feel network's weights and normalisation.
Matrix: TypeAlias = Float[Array, "rows cols"]
Vector: TypeAlias = Float[Array, " size"]
