"""The road-feel network of Section 3 of the paper (docs/model.md section 6): a one-hidden-layer tanh MLP.

The network replaces Eq. (48), `I_E = a X2 + b delta_fw + c tau_e`, inside the loop. Its
input and output standardisation are fields of the model, fitted from the training data and
saved with it, so a trained model is a self-contained map from physical inputs to amperes.
"""


import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from .._config import require_x64
from .._model.params import Params, paper_params
from .._model.road_feel import ScaleFactors
from .._simulation.validation import check_int, is_traced, refuse_tracers

# Inputs of the 3-input network, in order, with their units (X2 in cm as the paper's tables).
INPUT_NAMES: tuple[str, ...] = ("x2_cm", "delta_fw", "tau_e")
INPUT_UNITS: tuple[str, ...] = ("cm", "rad", "N m")
# The extra inputs of the one-network-for-all-surfaces option: Table 1's scale factors.
SCALE_FACTOR_NAMES: tuple[str, ...] = ("a", "b", "c")


def _as_f64(x):
    return jnp.asarray(x, dtype=jnp.float64)


class RoadFeelMLP(eqx.Module):
    """One-hidden-layer tanh network for the road-feel current (docs/model.md section 6).

    $$I_E = \\mu_y + \\sigma_y \\left(w_2^\\top \\tanh(W_1 z + b_1) + b_2\\right),
    \\qquad z = (x - \\mu_x) / \\sigma_x$$

    with `x = (X2 [cm], delta_fw [rad], tau_e [N m])` (optionally followed by the surface's
    scale factors `(a, b, c)`, see [`jaxsbw.add_scale_factors`][]). It stands in for
    Eq. (48) in `jaxsbw.simulate(params, t1=..., road_feel=model)`; as a pytree it passes
    through `eqx.filter_jit`, so new weights do not recompile.

    Fields:

    - `w1` `(hidden, n_inputs)`, `b1` `(hidden,)`, `w2` `(hidden,)`, `b2` `()`: weights,
      acting on standardised quantities (dimensionless).
    - `in_mean`, `in_std` `(n_inputs,)`: input standardisation, in the inputs' units.
    - `out_mean`, `out_std` `()`: output standardisation (A).
    - `w_skip` `(n_inputs,)` (or `(0,)` without `skip`): optional linear term.
    - `n_inputs`, `hidden`, `skip` (static): 3 (or 6 with scale factors), the hidden
      width, and whether the linear term is present.
    """

    w1: Float[Array, "hidden n_inputs"]
    b1: Float[Array, " hidden"]
    w2: Float[Array, " hidden"]
    b2: Float[Array, ""]
    in_mean: Float[Array, " n_inputs"]
    in_std: Float[Array, " n_inputs"]
    out_mean: Float[Array, ""]
    out_std: Float[Array, ""]
    w_skip: Float[Array, " n_skip"]
    # The box of the training inputs, rows (min, max), in the inputs' units; None if unknown.
    input_box: Float[Array, "2 n_inputs"] | None
    n_inputs: int = eqx.field(static=True)
    hidden: int = eqx.field(static=True)
    skip: bool = eqx.field(static=True)

    def __init__(
        self,
        n_inputs: int = 3,
        hidden: int = 10,
        *,
        key,
        in_mean=None,
        in_std=None,
        out_mean=0.0,
        out_std=1.0,
        skip: bool = False,
        input_box=None,
    ):
        """**Arguments:**

        - `n_inputs`: 3 for `(X2, delta_fw, tau_e)`, or 6 with the scale factors `(a, b, c)`.
        - `hidden`: hidden width (the paper's Table 3: 10 tanh neurons).
        - `key`: a `jax.random` key for the initial weights.
        - `in_mean`, `in_std`: input standardisation `(n_inputs,)` (default 0 and 1).
        - `out_mean`, `out_std`: output standardisation in A (default 0 and 1).
        - `skip`: add a linear input-to-output term `w_skip . z` (not in the paper). Eq. (48)
          is linear, which a tanh layer only approximates; with the skip term the network
          represents it exactly, and the hidden layer fits what is not linear.
        - `input_box`: `(2, n_inputs)`, the smallest and largest training input of each
          column (their units), or `None`; `jaxsbw.Trajectory.warnings` reports a run that
          drives the network outside it. `fit_normalisation` gives it.

        **Raises:** `ValueError` for a non-positive size or a standardisation of the wrong
        shape or with a non-positive `std`.
        """
        require_x64()
        self.n_inputs = check_int("n_inputs", n_inputs, 1)
        self.hidden = check_int("hidden", hidden, 1)
        self.skip = bool(skip)
        # Without the skip term the field is an empty array, so the pytree and the
        # trainable weights have one structure per (n_inputs, hidden, skip).
        self.w_skip = jnp.zeros(self.n_inputs if self.skip else 0)
        k1, k2 = jax.random.split(key)
        # Uniform in +-1/sqrt(fan_in) (as eqx.nn.Linear): on standardised inputs this keeps
        # the tanh units near their linear range at the start, where Eq. (48)'s linear
        # target is easiest to reach.
        lim1 = 1.0 / np.sqrt(self.n_inputs)
        lim2 = 1.0 / np.sqrt(self.hidden)
        self.w1 = jax.random.uniform(k1, (self.hidden, self.n_inputs), minval=-lim1, maxval=lim1)
        self.b1 = jax.random.uniform(jax.random.fold_in(k1, 1), (self.hidden,), minval=-lim1, maxval=lim1)
        if self.skip:
            # Start as the linear model: the hidden layer then only picks up what the
            # linear term cannot fit, and does not add wiggles where there are no data.
            self.w2 = jnp.zeros(self.hidden)
        else:
            self.w2 = jax.random.uniform(k2, (self.hidden,), minval=-lim2, maxval=lim2)
        self.b2 = jnp.zeros((), dtype=jnp.float64)
        self.in_mean = jnp.zeros(self.n_inputs) if in_mean is None else _as_f64(in_mean)
        self.in_std = jnp.ones(self.n_inputs) if in_std is None else _as_f64(in_std)
        self.out_mean = _as_f64(out_mean)
        self.out_std = _as_f64(out_std)
        self.input_box = None if input_box is None else _as_f64(input_box)

    def __check_init__(self):
        if self.input_box is not None and jnp.shape(self.input_box) != (2, self.n_inputs):
            raise ValueError(f"input_box has shape {jnp.shape(self.input_box)}; it must have shape (2, {self.n_inputs})")
        for name, shape in (
            ("in_mean", (self.n_inputs,)),
            ("in_std", (self.n_inputs,)),
            ("out_mean", ()),
            ("out_std", ()),
        ):
            got = jnp.shape(getattr(self, name))
            if got != shape:
                raise ValueError(f"{name} has shape {got}; it must have shape {shape}")
        for name in ("in_std", "out_std"):
            value = getattr(self, name)
            if not isinstance(value, jax.core.Tracer) and not np.all(np.asarray(value) > 0):
                raise ValueError(f"{name}={np.asarray(value)!r} is not allowed; it must be > 0")

    def standardised(self, z):
        """The network on standardised input `z` `(n_inputs,)`, standardised output (scalar)."""
        out = self.w2 @ jnp.tanh(self.w1 @ z + self.b1) + self.b2
        return out + self.w_skip @ z if self.skip else out

    def __call__(self, x):
        """Road-feel current (A) for one input `x` `(n_inputs,)`: `(X2 [cm], delta_fw [rad],
        tau_e [N m])`, then `(a, b, c)` for a 6-input model. Returns a scalar; use
        `jax.vmap` for a batch."""
        if jnp.shape(x) != (self.n_inputs,):
            raise ValueError(
                f"RoadFeelMLP takes one input of shape ({self.n_inputs},), got {jnp.shape(x)}; "
                "batch with jax.vmap"
            )
        z = (x - self.in_mean) / self.in_std
        return self.out_mean + self.out_std * self.standardised(z)

    def trainable(self):
        """The weights `(w1, b1, w2, b2, w_skip)`; the standardisation stays fixed in training."""
        return (self.w1, self.b1, self.w2, self.b2, self.w_skip)

    def with_trainable(self, weights) -> "RoadFeelMLP":
        """A copy with the weights `(w1, b1, w2, b2, w_skip)` replaced."""
        return eqx.tree_at(lambda m: m.trainable(), self, tuple(weights))


def fit_normalisation(inputs, targets) -> dict:
    """Mean and standard deviation of the training inputs `(N, n)` and targets `(N,)`.

    A constant column (for example a single surface's scale factor) gets `std = 1`, so it
    maps to zero rather than to a division by zero.

    **Returns:** a dict with `in_mean`, `in_std`, `out_mean`, `out_std` and `input_box`
    (the inputs' smallest and largest values), the keyword arguments of [`jaxsbw.RoadFeelMLP`][].
    """
    refuse_tracers("fit_normalisation", (inputs, targets),
                   "compute it from the concrete training data, before jit (its statistics are Python numbers)")
    x = np.asarray(inputs, dtype=np.float64)
    y = np.asarray(targets, dtype=np.float64)
    in_std = x.std(axis=0)
    scale = np.maximum(np.abs(x).max(axis=0), 1.0)
    in_std = np.where(in_std > 1e-12 * scale, in_std, 1.0)
    out_std = float(y.std())
    out_std = out_std if out_std > 1e-12 * max(float(np.abs(y).max()), 1.0) else 1.0
    return dict(in_mean=x.mean(axis=0), in_std=in_std, out_mean=float(y.mean()), out_std=out_std,
                input_box=np.stack([x.min(axis=0), x.max(axis=0)]))


def add_scale_factors(inputs, surface_or_params):
    """Append a surface's scale factors `(a, b, c)` of Eq. (48) as three constant columns.

    Builds the 6-column inputs of the one-network-for-all-surfaces option
    (`RoadFeelMLP(n_inputs=6)`).

    **Arguments:**

    - `inputs`: `(N, 3)` array of `(X2 [cm], delta_fw [rad], tau_e [N m])`.
    - `surface_or_params`: a surface name (`"dry"`, `"wet"`, `"icy"`, Table 1's factors)
      or a [`jaxsbw.Params`][].

    **Returns:** an `(N, 6)` array.
    """
    factors = ScaleFactors.in_effect(surface_or_params) if isinstance(surface_or_params, Params) else None
    if is_traced((inputs, factors)):  # inside jit, vmap or grad: the same columns, as JAX arrays
        xp = jnp
        abc = factors.as_array() if factors is not None else jnp.asarray(scale_factors(surface_or_params))
    else:
        abc, xp = scale_factors(surface_or_params), np
    x = xp.asarray(inputs, dtype=np.float64)
    if x.ndim != 2 or x.shape[1] != 3:
        raise ValueError(f"inputs has shape {x.shape}; it must be (N, 3)")
    return xp.concatenate([x, xp.broadcast_to(abc, (x.shape[0], 3))], axis=1)


def scale_factors(surface_or_params) -> np.ndarray:
    """Eq. (48)'s `(a [A/cm], b [A/rad], c [A/(N m)])` of a surface name or a `Params` (at its
    speed `V`, where it holds a `jaxsbw.FactorSchedule`)."""

    if isinstance(surface_or_params, str):
        with jax.ensure_compile_time_eval():  # Table 1's numbers, concrete inside jit too
            p = paper_params(surface_or_params)
    else:
        p = surface_or_params
    if not isinstance(p, Params):
        raise ValueError(
            f"surface_or_params={surface_or_params!r} is not allowed; give a surface name or a jaxsbw.Params"
        )
    factors = ScaleFactors.in_effect(p)  # at the parameters' speed, where they hold a schedule
    refuse_tracers("scale_factors(params)", factors,
                   "use jaxsbw.ScaleFactors.in_effect(params).as_array() inside jit/vmap/grad")
    # From the concrete leaves: `as_array` stacks them, which inside `jit` is a traced array.
    return np.array([np.asarray(x, dtype=np.float64) for x in (factors.a, factors.b, factors.c)])


class SurfaceRoadFeel(eqx.Module):
    """A 6-input [`jaxsbw.RoadFeelMLP`][] bound to one surface's scale factors.

    Called on the `(3,)` input that `jaxsbw.simulate` passes, it appends `(a, b, c)`, so
    `simulate(params, t1=..., road_feel=SurfaceRoadFeel(model, scale_factors(params)))`
    runs the all-surfaces network in the loop.
    """

    model: RoadFeelMLP
    factors: Float[Array, "*batch 3"]

    def __init__(self, model: RoadFeelMLP, factors):
        if model.n_inputs != 6:
            raise ValueError(f"model has n_inputs={model.n_inputs}; SurfaceRoadFeel needs a 6-input model")
        self.model = model
        self.factors = _as_f64(factors)
        if self.factors.shape != (3,):
            raise ValueError(f"factors has shape {self.factors.shape}; it must be (3,) = (a, b, c)")

    def __call__(self, x):
        return self.model(jnp.concatenate([x, self.factors]))
