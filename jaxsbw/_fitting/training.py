"""Training of the road-feel network: Levenberg-Marquardt (optimistix) and Adam / SGD (optax).

The paper trains with MATLAB's `trainlm` (Levenberg-Marquardt back-propagation) on the mean
squared error, with `learngdm` (gradient descent with momentum) as the adaptation function
(docs/model.md section 6). Here `"lm"` is `optimistix.LevenbergMarquardt`, `"adam"` and `"sgd"`
(with momentum) full-batch optax through `optimistix.OptaxMinimiser`, all stepped by the
project's one optimiser driver (`jaxsbw/_fitting/optimise.py`), so that every iteration's loss is
recorded and training can stop early on a validation set.
"""

import io
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree
from jaxtyping import Array, Float, Int

from .._config import require_x64
from .._custom_types import History
from .._files import write_text
from .._network.mlp import RoadFeelMLP, fit_normalisation
from .._simulation.validation import RUNS_ITS_OWN_LOOP, check_int, refuse_tracers
from .optimise import TRAIN_METHODS, AbstractFitResult, make_solver
from .problem import ROUND_OFF_RMS, AbstractFitProblem, solve


class TrainHistory(AbstractFitResult):
    """Per-iteration record of one training run (an [`jaxsbw.AbstractFitResult`][]: `params` is
    the returned network, `losses` the `train_mse`).

    Fields (numpy arrays of length `n_iterations + 1`; entry 0 is the initial network):

    - `iteration`: 0, 1, 2, ...
    - `train_mse` (A^2): mean squared error on the training set, in amperes squared.
    - `val_mse` (A^2): the same on the validation set (NaN when none was given).
    - `train_normalised_mse`, `val_normalised_mse` (-): the same divided by the variance of
      that set's targets (the MSE of always answering their mean), so 1 is no skill and the
      figure does not depend on the size of the currents.
    - `wall_time` (s): time since the start of the (already compiled) loop.
    - `compile_time` (s): the time of the first, compiling call, kept out of `wall_time`.
    - `best_iteration`: the iteration whose network was returned (lowest validation MSE,
      or lowest training MSE without a validation set).
    - `method`; `stop_reason`, why the loop ended: `"max_steps"`, `"target"` (the training
      MSE reached `target_mse`), `"patience"`, `"converged"` (Levenberg-Marquardt's Cauchy
      termination, or a first-order step below `rtol`/`atol`), `"round-off"` (the step
      budget ran out with the RMS residual below 1e-12 of the targets' standard deviation:
      converged to the arithmetic's precision), `"solver failed"` or `"non-finite loss"`.
    """

    iteration: Int[np.ndarray, " iterations"]
    train_mse: History
    val_mse: History
    train_normalised_mse: History
    val_normalised_mse: History
    wall_time: History
    compile_time: float
    best_iteration: int
    method: str
    stop_reason: str
    model: RoadFeelMLP | None = None

    @property
    def params(self) -> RoadFeelMLP | None:
        """The network `train_mlp` returned (the best iterate)."""
        return self.model

    @property
    def losses(self) -> np.ndarray:
        return self.train_mse

    def csv_text(self) -> str:
        """`iteration, train_mse_A2, val_mse_A2, wall_time_s, train_normalised_mse,
        val_normalised_mse` as CSV text, one row per iteration (the normalised columns last, so
        the first four stay where they were). Concrete histories only."""
        refuse_tracers("TrainHistory.csv_text (and to_csv)", self,
                       "return the history from the jitted call and write it outside jit")
        data = np.column_stack([self.iteration, self.train_mse, self.val_mse, self.wall_time,
                                self.train_normalised_mse, self.val_normalised_mse])
        buf = io.StringIO()
        np.savetxt(
            buf,
            data,
            delimiter=",",
            header=f"method={self.method} compile_time_s={self.compile_time:.6g} "
            f"best_iteration={self.best_iteration} stop_reason={self.stop_reason}\n"
            "iteration,train_mse_A2,val_mse_A2,wall_time_s,train_normalised_mse,val_normalised_mse",
            fmt=["%d", "%.17g", "%.17g", "%.9g", "%.17g", "%.17g"],
        )
        return buf.getvalue()

    def to_csv(self, path) -> None:
        """Write `csv_text()` to `path` atomically."""

        write_text(path, self.csv_text())


def _check_data(name: str, inputs, targets, n_inputs: int | None):
    x = np.asarray(inputs)
    y = np.asarray(targets)
    if x.ndim != 2 or (n_inputs is not None and x.shape[1] != n_inputs) or x.shape[0] < 1:
        want = "(N, 3), (N, 4) or (N, 6)" if n_inputs is None else f"(N, {n_inputs})"
        raise ValueError(
            f"{name} inputs have shape {x.shape}; they must be {want}: "
            "(X2 [cm], delta_fw [rad], tau_e [N m]) per row, optionally followed by V [m/s] or by (a, b, c)"
        )
    if x.shape[1] not in (3, 4, 6):
        raise ValueError(f"{name} inputs have shape {x.shape}; they must be (N, 3), (N, 4) with the speed V or "
                         "(N, 6) with the scale factors")
    if y.ndim != 1:
        raise ValueError(f"{name} targets have shape {y.shape}; they must be (N,), the current in A")
    if y.shape[0] != x.shape[0]:
        raise ValueError(
            f"{name} inputs have {x.shape[0]} rows but targets have {y.shape[0]}; they must match"
        )
    for what, arr in (("inputs", x), ("targets", y)):
        if not np.issubdtype(arr.dtype, np.number) or np.issubdtype(arr.dtype, np.complexfloating):
            raise ValueError(f"{name} {what} have dtype {arr.dtype}; they must be real numbers")
        bad = ~np.isfinite(arr)
        if np.any(bad):
            raise ValueError(
                f"{name} {what} contain {int(bad.sum())} non-finite value(s) (first at index "
                f"{np.argwhere(bad)[0].tolist()}); all values must be finite"
            )
    return jnp.asarray(x, dtype=jnp.float64), jnp.asarray(y, dtype=jnp.float64)


def _mse(model: RoadFeelMLP, x, y):
    return jnp.mean((jax.vmap(model)(x) - y) ** 2)


def train_loss(weights, model: RoadFeelMLP, inputs, targets):
    """Training loss: mean squared error in the standardised output scale (dimensionless).

    `weights` is the flat vector of `(w1, b1, w2, b2, w_skip)` (as `jax.flatten_util.ravel_pytree`
    orders them). The MSE in A^2 is this times `model.out_std ** 2`. Exposed for the
    gradient test against finite differences.
    """
    r = _residuals(weights, (model, inputs, targets))
    return jnp.mean(r**2)


def _residuals(flat, args):
    model, x, y = args
    _, unravel = ravel_pytree(model.trainable())
    m = model.with_trainable(unravel(flat))
    z = (x - m.in_mean) / m.in_std
    # Standardised residuals: every problem has the same O(1) scale whatever the units.
    return jax.vmap(m.standardised)(z) - (y - m.out_mean) / m.out_std




class TrainingProblem(AbstractFitProblem):
    """The network's training on a data set: the standardised residuals of `model` with the
    flat trainable weights `y` on `(inputs, targets)`, times `residual_scale` (1 for
    Levenberg-Marquardt, which gets the residuals; `1 / sqrt(N)` for the first-order methods,
    whose step sizes are set for the mean square: a static constant, as it always was, so that
    the compiled residuals are the same program). `mse_per_loss` (A^2) turns the driver's loss
    (the sum of squares) into the training MSE; a leaf, so that a new data set's figure does
    not recompile the loop."""

    model: RoadFeelMLP
    inputs: Float[Array, "rows n_inputs"]
    targets: Float[Array, " rows"]
    residual_scale: float = eqx.field(static=True)
    mse_per_loss: Float[Array, ""]

    ENTRY_POINT = "jaxsbw.train_mlp"
    METHODS = TRAIN_METHODS

    def __call__(self, y, args):
        return self.residual_scale * _residuals(y, (self.model, self.inputs, self.targets))

    def reported_losses(self, losses):
        return losses * float(self.mse_per_loss)

    def loss_floor(self) -> float:
        # Residuals are standardised by the targets' spread: an RMS residual of 1e-12 of it is
        # some thousand times float64's epsilon, below what any further step can resolve
        # (a network that interpolates its data ends near 1e-15).
        return self.inputs.shape[0] * self.residual_scale**2 * ROUND_OFF_RMS**2


def train_mlp(
    inputs,
    targets,
    *,
    method: str = "lm",
    validation=None,
    hidden: int = 10,
    skip: bool = False,
    seed: int = 0,
    max_steps: int = 500,
    patience: int = 50,
    target_mse: float | None = None,
    learning_rate: float | None = None,
    momentum: float = 0.9,
    rtol: float = 1e-13,
    atol: float = 1e-13,
    model: RoadFeelMLP | None = None,
    callback=None,
) -> tuple[RoadFeelMLP, TrainHistory]:
    """Train a [`jaxsbw.RoadFeelMLP`][] on `(inputs, targets)` (docs/model.md section 6).

    The loss is the mean squared error of the standardised current; the model's input and
    output standardisation is fitted from the training set (so training is invariant to the
    units of the inputs, for example X2 in cm or in m) and kept fixed.

    **Arguments:**

    - `inputs`: `(N, 3)` rows `(X2 [cm], delta_fw [rad], tau_e [N m])`, `(N, 4)` with the speed
      `V` (m/s) appended (`make_dataset(..., with_speed=True)`, a network over speeds for
      `jaxsbw.SpeedRoadFeel`), or `(N, 6)` with the scale factors `(a, b, c)` appended
      ([`jaxsbw.add_scale_factors`][]).
    - `targets`: `(N,)` currents (A), for example Eq. (48)'s.
    - `method`: `"lm"` (Levenberg-Marquardt, `optimistix.LevenbergMarquardt`, the paper's
      `trainlm`), `"adam"` (`optax.adam`) or `"sgd"` (`optax.sgd` with momentum, the
      paper's `learngdm`). All are full-batch.
    - `validation`: `None` or an `(inputs, targets)` pair for early stopping: the network
      with the lowest validation MSE is returned, and training stops after `patience`
      iterations without improvement.
    - `hidden`: hidden width (default 10, Table 3).
    - `skip`: add the linear input-to-output term of [`jaxsbw.RoadFeelMLP`][] (not in the
      paper; it lets the network represent the linear Eq. (48) exactly).
    - `seed`: seed of the initial weights; the result is deterministic for a given seed.
      With `"lm"` and without the skip term, on more rows than weights whose targets an affine law explains
      (normalised misfit below `LINEAR_TOLERANCE` = 1e-6, Eq. (48) data for example), the
      network starts in tanh's linear regime: the random first layer scaled by 0.01 and the
      output layer fitted by least squares (normalised held-out MSE about 1e-19 after the
      default 500 steps, against 3e-11 to 8e-11 from the random start; `_linear_regime_start`).
    - `max_steps`: maximum number of iterations (LM steps, accepted or rejected, or
      optimiser updates).
    - `patience`: iterations without improvement of the monitored MSE before stopping.
    - `target_mse`: stop once the training MSE (A^2) is at or below this (MATLAB's `goal`).
    - `learning_rate`: optax step size (default 1e-2 for Adam, 1e-1 for SGD); unused by LM.
    - `momentum`: SGD momentum (default 0.9).
    - `rtol`, `atol`: LM's convergence tolerances (optimistix's Cauchy termination).
    - `model`: start from this model's weights and standardisation instead of a fresh one.
    - `callback`: called as `callback(iteration, train_mse, val_mse)` after each iteration
      (for progress printing).

    **Returns:** `(model, history)`: the best network and a [`jaxsbw.TrainHistory`][].

    **Raises:** `ValueError` for inputs not `(N, 3)` / `(N, 4)` / `(N, 6)`, targets not `(N,)`,
    mismatched `N`, non-finite data, an unknown method or a bad option.
    """
    refuse_tracers("train_mlp", locals(), RUNS_ITS_OWN_LOOP)
    require_x64()
    if learning_rate is not None and method == "lm":
        learning_rate = None  # unused by LM
    solver = make_solver(method, rtol=rtol, atol=atol, learning_rate=learning_rate, momentum=momentum,
                         allowed=TRAIN_METHODS)
    x, y = _check_data("training", inputs, targets, None if model is None else model.n_inputs)
    if validation is not None:
        if not (isinstance(validation, (tuple, list)) and len(validation) == 2):
            raise ValueError(
                f"validation={type(validation).__name__} is not allowed; give None or an (inputs, targets) pair"
            )
        xv, yv = _check_data("validation", validation[0], validation[1], x.shape[1])
    else:
        xv = yv = None
    hidden = check_int("hidden", hidden, 1)
    seed = check_int("seed", seed, 0)
    max_steps = check_int("max_steps", max_steps, 1)
    patience = check_int("patience", patience, 1)
    if target_mse is not None and not (math.isfinite(target_mse) and target_mse >= 0):
        raise ValueError(f"target_mse={target_mse!r} is not allowed; it must be None or a finite number >= 0")
    if model is None:
        model = RoadFeelMLP(
            x.shape[1], hidden, key=jax.random.PRNGKey(seed), skip=bool(skip), **fit_normalisation(x, y)
        )
        if not model.skip and method == "lm":
            # Not for Adam and SGD: their default steps (1e-2, 1e-1) are larger than the
            # start's first-layer weights and throw it away in the first update.
            model = _linear_regime_start(model, np.asarray(x), np.asarray(y))
    flat0, unravel = ravel_pytree(model.trainable())
    # The first-order methods minimise the mean squared standardised residual (their step
    # size is set for it); Levenberg-Marquardt gets the residuals themselves (its damping
    # and tolerances are set for those). `to_mse` turns the driver's loss into A^2.
    residual_scale = 1.0 if method == "lm" else 1.0 / math.sqrt(x.shape[0])
    to_mse = float(model.out_std) ** 2 / (x.shape[0] * residual_scale**2)
    problem = TrainingProblem(model, x, y, residual_scale, jnp.asarray(to_mse))
    progress = None if callback is None else (lambda it, loss, val: callback(it, loss * to_mse, val))
    run = solve(
        problem,
        solver,
        flat0,
        max_steps=max_steps,
        advice=lambda run: "raise max_steps if the MSE is still falling, or try method='lm' or another seed",
        validation=None if xv is None else _ValidationMSE(model, xv, yv),
        patience=patience,
        target_loss=None if target_mse is None else float(target_mse) / to_mse,
        # Forward-mode Jacobian: P = 51 JVPs rather than N VJPs.
        options=dict(jac="fwd") if method == "lm" else None,
        callback=progress,
    )
    train_mse = problem.reported_losses(run.loss)
    trained = model.with_trainable(unravel(run.y))
    history = TrainHistory(
        iteration=np.arange(run.n_iterations + 1),
        train_mse=train_mse,
        val_mse=run.validation_loss,
        train_normalised_mse=train_mse / _variance(y),
        val_normalised_mse=run.validation_loss / (np.nan if yv is None else _variance(yv)),
        wall_time=run.wall_time,
        compile_time=run.compile_time,
        best_iteration=run.best_iteration,
        method=method,
        stop_reason=run.stop_reason,
        model=trained,
    )
    return trained, history


# A plain tanh network (no skip term) can only approach a linear law: it gets closer the smaller
# its first-layer weights, where tanh(u) = u - u^3/3 + ..., with output weights to match, and
# Levenberg-Marquardt walks that valley slowly from a random start (Eq. (48) over the box of
# the paper's Table 2 inputs, 3,000 points: normalised held-out MSE 3e-11 to 8e-11 after 500
# steps, still 1.9e-12 after 2,000 for one seed). Starting there instead reaches 1e-19 in 50
# steps. Targets with a real nonlinearity train far worse from that start (a sine and a tanh
# term on the same box: 2e-3 against 5e-7 after 500 steps), so it is taken only where an
# affine fit explains the targets, and only where there are more targets than weights (with
# fewer the network interpolates them from the random start: the 17 rows of Table 2's wet
# column, linear to 5e-7, to an MSE of 1e-31 A^2 against 1e-16 from the linear-regime start).
# `experiments/train_mlp.py --defaults-only` measures the defaults.
LINEAR_START_SCALE = 0.01  # factor on the random first-layer weights and biases
LINEAR_TOLERANCE = 1e-6  # normalised MSE of the affine fit below which the targets count as linear


def _linear_regime_start(model: RoadFeelMLP, x, y) -> RoadFeelMLP:
    """`model` started in tanh's linear regime, if the targets are affine in the inputs: the
    first layer scaled by `LINEAR_START_SCALE`, the output layer the least-squares fit of the
    standardised targets on the hidden units. Otherwise `model` unchanged."""
    n_weights = sum(np.size(w) for w in model.trainable() if w is not None)
    if len(x) <= n_weights:
        return model
    z = (x - np.asarray(model.in_mean)) / np.asarray(model.in_std)
    target = (y - float(model.out_mean)) / float(model.out_std)
    ones = np.ones((len(z), 1))
    affine, *_ = np.linalg.lstsq(np.hstack([z, ones]), target, rcond=None)
    misfit = float(np.mean((np.hstack([z, ones]) @ affine - target) ** 2))
    if misfit > LINEAR_TOLERANCE * max(float(np.mean(target**2)), np.finfo(float).tiny):
        return model
    w1, b1 = LINEAR_START_SCALE * np.asarray(model.w1), LINEAR_START_SCALE * np.asarray(model.b1)
    hidden = np.hstack([np.tanh(z @ w1.T + b1), ones])
    out, *_ = np.linalg.lstsq(hidden, target, rcond=None)
    return model.with_trainable(
        (jnp.asarray(w1), jnp.asarray(b1), jnp.asarray(out[:-1]), jnp.asarray(out[-1]), model.w_skip)
    )


def _variance(targets) -> float:
    """The targets' variance (A^2), the MSE of predicting their mean; 1 A^2 for a constant target."""
    var = float(np.var(np.asarray(targets)))
    return var if var > 0 else 1.0


class _ValidationMSE(eqx.Module):
    """The validation MSE (A^2) of the network `model` with flat weights `flat`."""

    model: RoadFeelMLP
    inputs: Float[Array, "rows n_inputs"]
    targets: Float[Array, " rows"]

    def __call__(self, flat, args):
        _, unravel = ravel_pytree(self.model.trainable())
        return _mse(self.model.with_trainable(unravel(flat)), self.inputs, self.targets)


def mse(model, inputs, targets) -> float:
    """Mean squared error (A^2) of `model` on `inputs` `(N, n)` against `targets` `(N,)`."""
    refuse_tracers("mse", locals(),
                   "it reads NumPy results; inside jit use jnp.mean((jax.vmap(model)(inputs) - targets) ** 2)")
    x, y = _check_data("evaluation", inputs, targets, model.n_inputs)
    return float(eqx.filter_jit(_mse)(model, x, y))
