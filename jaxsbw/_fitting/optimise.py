"""One optimiser driver for every fit and training in jaxsbw.

[`jaxsbw.fit_scale_factors`][], [`jaxsbw.identify_parameter`][], [`jaxsbw.tune_feel`][],
[`jaxsbw.tune_network_feel`][], [`jaxsbw.train_mlp`][] and `experiments/end_to_end.py` all
minimise a sum of squared residuals that goes through the simulation (or through the network).
`optimise` runs any optimistix solver on such a problem: least-squares solvers
(`optimistix.GaussNewton`, `optimistix.LevenbergMarquardt`) get the residuals, minimisers
(`optimistix.BFGS`, `optimistix.OptaxMinimiser` around Adam or SGD) get their sum of squares.
The solver's own `init` / `step` / `terminate` are driven from a `jax.lax.while_loop` here,
rather than by `optimistix.minimise`, so that the loop can keep the best iterate, a loss per
iteration, a validation loss for early stopping, progress callbacks and one set of stop reasons.

Every loss is read off the solver's own evaluation. An optimistix `step(fn, y, ...)` returns
the auxiliary output of `fn` at its input `y` (the convention `optimistix.BestSoFarMinimiser`
relies on), so the driver passes `fn`'s output as that auxiliary output and learns the loss of
the current iterate from the step that moves away from it: no extra simulation per iteration.
The one iterate that no step has evaluated, the last, is evaluated once after the loop.
"""

import abc
import itertools
import math
import time
import warnings
from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax
import optimistix as optx
from equinox import AbstractVar
from jax.flatten_util import ravel_pytree
from jaxtyping import Array, Float, Int

from .._custom_types import History, PyTreeOfArrays
from .._simulation.validation import check_int

# Why a loop ended; `Optimisation.stop_reason` is one of these (the first is internal).
STOP_REASONS: tuple[str, ...] = (
    "running",
    "max_steps",  # the step budget is spent
    "target",  # the loss reached `target_loss`
    "patience",  # the monitored loss has not improved for `patience` iterations
    "converged",  # the solver's own termination test (optimistix's Cauchy criterion)
    "solver failed",  # the solver reported a failure (for example a singular linear solve)
    "non-finite loss",
    "stationary",  # the loss stopped falling at a first-order stationary point (`Stationarity`)
    "round-off",  # the step budget ran out with the loss at the problem's round-off floor
)
# "round-off" is decided after the loop, by `at_round_off` (problem.py; `solve` and the schedule's
# tuning call it), so it has no code here.
_RUNNING, _MAX_STEPS, _TARGET, _PATIENCE, _CONVERGED, _FAILED, _NONFINITE, _STATIONARY = range(len(STOP_REASONS) - 1)

# The stop reasons of a finished fit: the solver's own termination test, the target loss,
# early stopping (the monitored loss stopped improving, by design for a training with a
# validation set), the driver's stationarity test, or a loss at round-off (the budget ran out
# where no step can lower the loss by more than the arithmetic's error; `solve` decides it from
# the problem's `loss_floor`). Every other reason leaves a result that
# is not a solution.
CONVERGED_REASONS: tuple[str, ...] = ("converged", "target", "patience", "stationary", "round-off")

_ADVICE = {
    "max_steps": "raise max_steps if the loss is still falling; if it oscillates, take smaller or controlled "
    "steps (method='lm', a trust region, or a lower learning_rate) or start elsewhere",
    "solver failed": "try another method (method='lm' or 'bfgs') or a different start",
    "non-finite loss": "take smaller steps (method='lm' or a lower learning_rate) or start elsewhere; the "
    "simulation may have left its physical bounds",
}


class ConvergenceWarning(UserWarning):
    """A fit, tuning, identification or training stopped without converging (its result's
    `converged` is `False`); the message names the entry point, the stop reason, the last two
    losses and what to try."""


def is_converged(stop_reason: str) -> bool:
    """Whether a run that stopped for `stop_reason` (one of `STOP_REASONS`) converged."""
    return stop_reason in CONVERGED_REASONS


def convergence_message(entry_point: str, stop_reason: str, losses, advice: str | None = None) -> str:
    """One line: the entry point, why it stopped, the last two losses and what to try."""
    losses = np.asarray(losses, dtype=np.float64).ravel()
    last = ", ".join(f"{v:.6g}" for v in losses[-2:]) if losses.size else "none"
    hint = advice or _ADVICE.get(stop_reason, "try another method or a different start")
    return (f"{entry_point} did not converge: it stopped on {stop_reason!r} after {max(losses.size - 1, 0)} "
            f"iterations, last two losses {last}; {hint}")


def warn_unless_converged(entry_point: str, stop_reason: str, losses, advice: str | None = None,
                          stacklevel: int = 3) -> bool:
    """Issue a [`jaxsbw.ConvergenceWarning`][] unless `stop_reason` counts as converged;
    return whether it does."""
    if is_converged(stop_reason):
        return True
    warnings.warn(convergence_message(entry_point, stop_reason, losses, advice), ConvergenceWarning,
                  stacklevel=stacklevel)
    return False


# The method names `make_solver` knows, and the ones each kind of problem takes: the fits
# through the simulation (scale factors, feel, network feel, identification) and the network's
# training on a data set.
METHODS: tuple[str, ...] = ("gauss_newton", "lm", "bfgs", "adam", "sgd")
FIT_METHODS: tuple[str, ...] = ("gauss_newton", "lm", "bfgs", "adam")
TRAIN_METHODS: tuple[str, ...] = ("lm", "adam", "sgd")


class _Backtracking(optx.BacktrackingArmijo):
    """Backtracking on the loss alone: a step passes if it does not raise the loss beyond
    rounding (1e-13 relative), else the next try halves it. Unlike `optimistix.BacktrackingArmijo`
    it needs no gradient (whose `J^T r` through a simulation would compile a transposed pass),
    and a step within rounding passes: at the answer the Gauss-Newton step is zero to rounding,
    and a strict test would reject it, and every halving of it, for ever, so that the solver's
    termination test (run on accepted steps only) never fired.

    After a step passes, the next try is twice that step (at most the full step), not the full
    step: where the loss has kinks (a bound that binds) the full Gauss-Newton step crosses them
    every time, and starting each search from it again cost 4 to 10 rejected simulations per
    accepted step (docs/tuning.md). Where the full step passes, it stays the full step."""

    def step(self, first_step, y, y_eval, f_info, f_eval_info, state):
        f_now = f_info.as_min()
        change = f_eval_info.as_min() - f_now
        accept = first_step | (change <= 1e-13 * jnp.abs(f_now))
        grown = jnp.minimum(self.step_init, 2.0 * state.step_size)
        step_size = jnp.where(accept, jnp.where(first_step, self.step_init, grown),
                              self.decrease_factor * state.step_size)
        return step_size, accept, optx.RESULTS.successful, type(state)(step_size=step_size)


class DampedGaussNewton(optx.AbstractGaussNewton):
    """Gauss-Newton with step control: the Newton (normal-equations) descent of
    `optimistix.GaussNewton`, but with a backtracking search in place of its fixed unit step
    (halve the step until the loss does not rise), so that no step raises the loss. Undamped Gauss-Newton on a loss with a kink (a peak
    over samples, a one-sided band) can alternate between two iterates for ever; this one
    cannot (docs/tuning.md). A rejected step repeats the previous iterate in the driver's record.
    """

    rtol: float
    atol: float
    norm: Callable = optx.max_norm
    descent: optx.NewtonDescent = optx.NewtonDescent()
    search: optx.BacktrackingArmijo = _Backtracking(decrease_factor=0.5)
    verbose: Callable = eqx.field(static=True, default=lambda **kwargs: None)


def make_solver(
    method: str,
    *,
    rtol: float,
    atol: float,
    learning_rate: float | None = None,
    momentum: float = 0.9,
    allowed: tuple[str, ...] = METHODS,
):
    """The optimistix solver a method name stands for (one of `allowed`, the methods the
    caller takes).

    - `"gauss_newton"`: Gauss-Newton steps with a backtracking line search
      (`DampedGaussNewton`): the full step where it does not raise the loss, which on a problem
      linear in `y` is the exact answer in one step, and a halved one until it does otherwise;
      `"lm"`: `optimistix.LevenbergMarquardt` (least squares, forward-mode Jacobian).
    - `"bfgs"`: `optimistix.BFGS` on the sum of squares.
    - `"adam"`: `optax.adam(learning_rate)` (default 1e-2), `"sgd"`: `optax.sgd(learning_rate,
      momentum=momentum)` (default 1e-1, momentum 0.9), each through `optimistix.OptaxMinimiser`.

    `rtol`, `atol` are optimistix's Cauchy termination tolerances (on the step in `y` and the
    change of the loss).

    **Raises:** `ValueError` for an unknown method or a learning rate that is not a finite
    number > 0.
    """
    if method not in allowed:
        raise ValueError(f"method={method!r} is not allowed; choose one of {allowed}")
    if method == "gauss_newton":
        return DampedGaussNewton(rtol=rtol, atol=atol)
    if method == "lm":
        return optx.LevenbergMarquardt(rtol=rtol, atol=atol)
    if method == "bfgs":
        return optx.BFGS(rtol=rtol, atol=atol)
    if learning_rate is None:
        learning_rate = 1e-2 if method == "adam" else 1e-1
    if not (isinstance(learning_rate, (int, float)) and math.isfinite(learning_rate) and learning_rate > 0):
        raise ValueError(f"learning_rate={learning_rate!r} is not allowed; it must be a finite number > 0")
    optim = optax.adam(learning_rate) if method == "adam" else optax.sgd(learning_rate, momentum=momentum)
    return optx.OptaxMinimiser(optim, rtol=rtol, atol=atol)


class Stationarity(eqx.Module):
    """The driver's first-order stationarity test for least-squares problems, beside the
    solver's own (optimistix's Cauchy test, which asks successive iterates and every residual to
    agree to `rtol`, and which a minimum on a kink, where a bound's penalty switches on, does
    not pass: the iterates keep moving by halved steps while the loss no longer changes).

    The run stops as `"stationary"` (converged) when both hold at the best iterate `y`:

    - **the loss has stopped falling**: over the last `window` iterations the best loss fell
      by less than `loss_rtol` of itself;
    - **the Gauss-Newton model predicts no further descent**: with `r` the residuals and `J`
      their Jacobian at `y` (forward mode, one column per unknown, evaluated only when the loss
      has stopped falling, every `window // 2` iterations), the relative reduction that the
      full Gauss-Newton step promises, `||J d||^2 / ||r||^2` with `d` the least-squares
      solution of `J d = -r`, is below `decrement_rtol`. It is `||P r||^2 / ||r||^2`, `P` the
      projection onto the columns of `J` (the squared cosine of the angle between the residuals
      and what the unknowns can change, Bates and Watts' relative offset squared): zero exactly
      where the gradient `2 J^T r` of the loss vanishes, and invariant to any linear scaling of
      the unknowns. Only the residuals that are active at `y` enter `J` (a penalty `relu(x)`
      below its bound has a zero row), so at a kink it measures the side the iterate is on.

    A loss that alternates between two iterates (undamped Gauss-Newton on a peak that jumps)
    stops falling too, but its model still promises descent: the test does not fire there.
    """

    window: int = eqx.field(static=True, default=10)
    loss_rtol: float = eqx.field(static=True, default=1e-9)
    decrement_rtol: float = eqx.field(static=True, default=1e-9)

    def __check_init__(self):
        check_int("Stationarity.window", self.window, 2)
        for name in ("loss_rtol", "decrement_rtol"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
                raise ValueError(f"Stationarity.{name}={value!r} is not allowed; it must be a finite number >= 0")


def gauss_newton_decrement(residuals, y):
    """`||J d||^2 / ||r||^2` at `y` for `residuals(y) -> r` (see `Stationarity`): the relative
    reduction of the sum of squares that the full Gauss-Newton step `d` promises, in [0, 1]."""
    flat, unravel = ravel_pytree(y)
    r, jvp = jax.linearize(lambda z: jnp.ravel(residuals(unravel(z))), flat)
    return _decrement(r, jax.vmap(jvp, out_axes=1)(jnp.eye(flat.size, dtype=flat.dtype)))


def _decrement(r, jac):
    """`gauss_newton_decrement` from the residuals `(m,)` and their Jacobian `(m, n)`."""
    d = jnp.linalg.lstsq(jac, -r)[0]
    rr = jnp.sum(r**2)
    return jnp.where(rr > 0, jnp.sum((jac @ d) ** 2) / jnp.where(rr > 0, rr, 1.0), 0.0)


class AbstractFitResult(eqx.Module):
    """What every fit, tuning, identification and training returns.

    - `params` (property): what was fitted (its type is the entry point's: `ScaleFactors`
      per surface, a parameter value, a network).
    - `losses` (property): the loss at the start and at each iterate (the entry point's unit).
    - `stop_reason`: why the run stopped, one of `jaxsbw.STOP_REASONS`.
    - `converged` (property): whether `stop_reason` is one of `CONVERGED_REASONS`; a run that
      did not converge issues a `jaxsbw.ConvergenceWarning`.
    """

    stop_reason: AbstractVar[str]

    @property
    @abc.abstractmethod
    def params(self):
        """What was fitted."""

    @property
    @abc.abstractmethod
    def losses(self) -> np.ndarray:
        """The loss at the start and at each iterate."""

    @property
    def converged(self) -> bool:
        """Whether `stop_reason` is one of `CONVERGED_REASONS`."""
        return is_converged(self.stop_reason)


class Optimisation(AbstractFitResult):
    """The outcome of `optimise`.

    Fields (arrays of length `n_iterations + 1`; entry 0 is `y0`):

    - `y`: the best iterate (lowest validation loss, or lowest loss without a validation).
    - `loss`: the sum of squared residuals (or the scalar objective) at each iterate, in the
      square of the residuals' unit.
    - `validation_loss`: the `validation` function at each iterate (NaN without one).
    - `wall_time` (s): time from the start of the compiled loop to the step that produced
      each iterate.
    - `compile_time` (s): tracing and compilation, before the loop starts.
    - `best_iteration`, `stop_reason` (one of `STOP_REASONS`); `converged` (property): whether
      the stop reason is one of `CONVERGED_REASONS`.
    - `params`, `losses` (properties, [`jaxsbw.AbstractFitResult`][]): `y` and `loss`.
    """

    y: PyTreeOfArrays
    loss: History
    validation_loss: History
    wall_time: History
    compile_time: float
    best_iteration: int
    stop_reason: str

    @property
    def n_iterations(self) -> int:
        return len(self.loss) - 1

    @property
    def params(self):
        """The best iterate, `y`."""
        return self.y

    @property
    def losses(self) -> np.ndarray:
        return self.loss


class _SumOfSquares(eqx.Module):
    """A minimiser's objective: the sum of squares of `fn`'s residuals (a scalar `fn` as it is),
    with that objective also as the auxiliary output, for the driver's record."""

    fn: Callable

    def __call__(self, y, args):
        out = self.fn(y, args)
        loss = jnp.sum(out**2) if jnp.ndim(out) else out
        return loss, loss


class _Residuals(eqx.Module):
    """A least-squares solver's residuals, with their sum of squares as the auxiliary output."""

    fn: Callable

    def __call__(self, y, args):
        out = self.fn(y, args)
        return out, jnp.sum(out**2)


class _LoopState(eqx.Module):
    """The while loop's state: the solver's own (its array leaves), the current iterate, the
    best one so far and the record. `history` rows: loss, validation loss."""

    iteration: Int[Array, ""]  # the number of steps taken; the loss of `y` is not yet known
    y: PyTreeOfArrays
    solver_state: PyTreeOfArrays
    best_y: PyTreeOfArrays
    best_monitor: Float[Array, ""]
    best_iteration: Int[Array, ""]
    history: Float[Array, "2 steps"]  # (2, max_steps + 1)
    reason: Int[Array, ""]


def optimise(
    fn: Callable,
    solver,
    y0,
    args: object = None,
    *,
    max_steps: int,
    validation: Callable | None = None,
    patience: int | None = None,
    target_loss: float | None = None,
    options: dict | None = None,
    callback: Callable | None = None,
    stationarity: "Stationarity | None | str" = "default",
) -> Optimisation:
    """Minimise the sum of squares of `fn(y, args)` (or `fn` itself if it returns a scalar)
    from `y0` with an optimistix `solver`, in one jit-compiled loop.

    **Arguments:**

    - `fn`: `fn(y, args) -> residuals` (an array, any unit) or a scalar objective. An
      `eqx.Module` (or another pytree) keeps the compiled loop's cache across calls.
    - `solver`: an `optimistix.AbstractLeastSquaresSolver` (it gets the residuals; a scalar
      `fn` is refused) or an `optimistix.AbstractMinimiser` (it gets the sum of squares);
      `make_solver` builds the ones jaxsbw names.
    - `y0`: the starting point (an array or pytree of arrays).
    - `max_steps`: the most solver steps (each is one iterate; a rejected trust-region step
      repeats the previous iterate).
    - `validation`: `validation(y, args) -> scalar`, recorded at every iterate; with it the
      best iterate and `patience` follow the validation loss instead of the loss.
    - `patience`: stop after this many iterations without improvement (default: never).
    - `target_loss`: stop once the loss is at or below this (default: never).
    - `options`: passed to the solver (for example `{"jac": "fwd"}`).
    - `callback`: called on the host as `callback(iteration, loss, validation_loss)` for every
      iterate after the first (progress printing).
    - `stationarity`: a `Stationarity` test (the stop reason `"stationary"`, converged), `None`
      for none; `"default"`: `Stationarity()` for a least-squares solver without a `validation`
      (early stopping decides there), none for a minimiser (a `Stationarity` given to one on
      residuals linearises them anew when the loss stalls).

    **Returns:** an `Optimisation`.

    **Raises:** `ValueError` for a solver that is not an optimistix least-squares solver or
    minimiser, or a bad option.
    """
    max_steps = check_int("max_steps", max_steps, 1)
    patience = max_steps + 1 if patience is None else check_int("patience", patience, 1)
    if target_loss is not None and not (math.isfinite(target_loss) and target_loss >= 0):
        raise ValueError(f"target_loss={target_loss!r} is not allowed; it must be None or a finite number >= 0")
    out_struct = jax.eval_shape(fn, y0, args)
    if isinstance(solver, optx.AbstractMinimiser):
        wrapped = _SumOfSquares(fn)
    elif isinstance(solver, optx.AbstractLeastSquaresSolver):
        if out_struct.shape == ():
            raise ValueError(
                f"solver={type(solver).__name__} is a least-squares solver and needs residuals; fn returns a scalar"
            )
        wrapped = _Residuals(fn)
    else:
        raise ValueError(
            f"solver={type(solver).__name__} is not allowed; give an optimistix least-squares solver or minimiser"
        )
    if isinstance(stationarity, str) and stationarity == "default":
        # A least-squares solver holds the Jacobian the test reads; a minimiser would need a new
        # linearisation compiled into its loop. With a validation set early stopping decides.
        least_squares = isinstance(solver, optx.AbstractLeastSquaresSolver)
        stationarity = Stationarity() if least_squares and validation is None else None
    if not (stationarity is None or isinstance(stationarity, Stationarity)):
        raise ValueError(f"stationarity={stationarity!r} is not allowed; give a Stationarity, None or 'default'")
    if stationarity is not None and out_struct.shape == ():
        raise ValueError("stationarity= needs residuals (its test is the Gauss-Newton model's); fn returns a scalar")
    clock: list[float] = []
    run_id = next(_RUN_IDS)
    _ACTIVE_RUNS[run_id] = (clock, callback)
    start = time.perf_counter()
    try:
        # optax mixes Python floats with int32 step counts (Adam's bias correction), which
        # fails under a caller's `jax_numpy_dtype_promotion="strict"`.
        with jax.numpy_dtype_promotion("standard"):
            state = jax.block_until_ready(
                _run(
                    wrapped,
                    solver,
                    y0,
                    args,
                    options or {},
                    validation,
                    max_steps,
                    jnp.asarray(patience),
                    # No target: -inf, which no loss (a scalar objective may be negative) reaches.
                    jnp.asarray(-jnp.inf if target_loss is None else float(target_loss)),
                    jnp.asarray(run_id),
                    stationarity,
                )
            )
    finally:
        del _ACTIVE_RUNS[run_id]
    n = int(state.iteration) + 1
    history = np.asarray(state.history[:, :n])
    # Clock entries: the loop's start, then one per step; an iterate is timed by its step.
    times = np.asarray(clock[:n], dtype=np.float64)
    return Optimisation(
        y=state.best_y,
        loss=history[0],
        validation_loss=history[1],
        wall_time=times - times[0],
        compile_time=float(times[0] - start),
        best_iteration=int(state.best_iteration),
        stop_reason=STOP_REASONS[int(state.reason)],
    )


# Host-side records of the runs in progress, by id: the compiled loop takes the id as a traced
# argument, so that one compilation serves every call of the same problem structure.
_ACTIVE_RUNS: dict[int, tuple[list, Callable | None]] = {}
_RUN_IDS = itertools.count()


def _tick(run_id, iteration, loss, val, timed):
    clock, callback = _ACTIVE_RUNS[int(run_id)]
    if bool(timed):
        clock.append(time.perf_counter())
    if callback is not None and int(iteration) > 0 and np.isfinite(loss):
        callback(int(iteration), float(loss), float(val))


@eqx.filter_jit
def _run(fn, solver, y0, args, options, validation, max_steps, patience, target, run_id, stationarity):
    f_struct, aux_struct = jax.eval_shape(fn, y0, args)
    tags = frozenset()
    solver_state = solver.init(fn, y0, args, options, f_struct, aux_struct, tags)
    dynamic, static = eqx.partition(solver_state, eqx.is_array)
    has_val = validation is not None
    nan = jnp.full((), jnp.nan)

    def val_at(y):
        return validation(y, args) if has_val else nan

    jax.debug.callback(_tick, run_id, 0, nan, nan, True, ordered=True)
    state0 = _LoopState(
        iteration=jnp.array(0),
        y=y0,
        solver_state=dynamic,
        best_y=y0,
        best_monitor=jnp.array(jnp.inf),
        best_iteration=jnp.array(0),
        history=jnp.full((2, max_steps + 1), jnp.nan),
        reason=jnp.array(_RUNNING),
    )

    def record(state, k, y, loss, val):
        """Enter iterate `k`'s losses; keep `y` if it is the best so far (NaN never is)."""
        monitor = val if has_val else loss
        better = monitor < state.best_monitor
        return eqx.tree_at(
            lambda s: (s.history, s.best_y, s.best_monitor, s.best_iteration),
            state,
            (
                state.history.at[:, k].set(jnp.stack([loss, val])),
                _where(better, y, state.best_y),
                jnp.where(better, monitor, state.best_monitor),
                jnp.where(better, k, state.best_iteration),
            ),
        )

    def body(state):
        k = state.iteration
        new_y, solver_state, loss = solver.step(fn, state.y, args, options, eqx.combine(state.solver_state, static), tags)
        # As optimistix's own loop: `terminate` sees the pre-step iterate and the new state.
        done, result = solver.terminate(fn, state.y, args, options, solver_state, tags)
        val = val_at(state.y)
        state = record(state, k, state.y, loss, val)
        jax.debug.callback(_tick, run_id, k, loss, val, True, ordered=True)
        stationary = _stationary(fn, args, stationarity, state, solver_state, k) if stationarity is not None else False
        reason = jnp.select(
            [
                ~jnp.isfinite(loss),
                loss <= target,
                k - state.best_iteration >= patience,
                done & (result != optx.RESULTS.successful),
                done,
                stationary,
                k + 1 >= max_steps,
            ],
            [_NONFINITE, _TARGET, _PATIENCE, _FAILED, _CONVERGED, _STATIONARY, _MAX_STEPS],
            _RUNNING,
        )
        # A stop decided by the loss of `y` leaves `y` the last iterate (the step beyond it
        # is dropped); otherwise the new iterate is, and its loss is still to be evaluated.
        advance = ~_stopped_by_loss(reason)
        return eqx.tree_at(
            lambda s: (s.iteration, s.y, s.solver_state, s.reason),
            state,
            (jnp.where(advance, k + 1, k), _where(advance, new_y, state.y), eqx.filter(solver_state, eqx.is_array),
             reason),
        )

    state = jax.lax.while_loop(lambda s: s.reason == _RUNNING, body, state0)
    evaluated = _stopped_by_loss(state.reason)
    last_loss = fn(state.y, args)[1]
    last_val = val_at(state.y)
    jax.debug.callback(_tick, run_id, jnp.where(evaluated, 0, state.iteration), last_loss, last_val, False,
                       ordered=True)
    final = record(state, state.iteration, state.y, last_loss, last_val)
    return jax.tree.map(lambda a, b: jnp.where(evaluated, a, b), state, final)


def _stationary(fn, args, test: Stationarity, state: _LoopState, solver_state, k):
    """`Stationarity`'s test at iterate `k` (whose loss is recorded): the best loss has fallen
    by less than `loss_rtol` over the last `window` iterations, and the Gauss-Newton decrement
    is below `decrement_rtol` (computed only then, every `window // 2` iterations)."""
    losses = state.history[0]
    steps = jnp.arange(losses.shape[0])
    best_now = jnp.min(jnp.where(steps <= k, losses, jnp.inf))
    best_before = jnp.min(jnp.where(steps <= k - test.window, losses, jnp.inf))
    stalled = (k >= test.window) & (k % max(test.window // 2, 1) == 0) & jnp.isfinite(best_now)
    stalled = stalled & (best_before - best_now <= test.loss_rtol * jnp.abs(best_now))
    info = getattr(solver_state, "f_info", None)
    if isinstance(info, optx.FunctionInfo.ResidualJac):
        # A Gauss-Newton-type solver (Gauss-Newton, Levenberg-Marquardt) holds the residuals and
        # their linearisation at its last accepted iterate, the next one the loop moves to (its
        # accepted steps do not raise the loss; the loop evaluates and records it on stopping,
        # as on the solver's own test): the test materialises that Jacobian, no new linearisation.
        def decrement(info):
            r = ravel_pytree(info.residual)[0]
            return _decrement(r, info.jac.as_matrix().reshape(r.size, -1))

        operand = info
    else:
        # A minimiser's objective wraps the residuals (`_SumOfSquares.fn`): linearise those.
        def decrement(y):
            return gauss_newton_decrement(lambda z: fn.fn(z, args), y)

        operand = state.best_y
    dynamic, static = eqx.partition(operand, eqx.is_array)
    value = jax.lax.cond(stalled, lambda d: decrement(eqx.combine(d, static)), lambda _: jnp.array(jnp.inf), dynamic)
    return stalled & (value <= test.decrement_rtol)


def _stopped_by_loss(reason):
    return (reason == _NONFINITE) | (reason == _TARGET) | (reason == _PATIENCE)


def _where(pred, new, old):
    return jax.tree.map(lambda a, b: jnp.where(pred, a, b), new, old)
