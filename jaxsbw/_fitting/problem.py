"""The shape every fit through the simulation shares: one abstract problem.

A problem (`AbstractFitProblem`) is an `eqx.Module` holding what its residuals need; its
`__call__(y, args)` returns the residuals of the scaled unknowns `y`, which the optimiser
driver (`optimise.py`) minimises; `solve` runs the driver on it and warns unless it converged. The
concrete problems are final: the scale-factor fit (`scale_factors.py`), the feel tuning
(`feel.py`), the network feel tuning (`network_feel.py`), the identification
(`identification.py`) and the network's training on a data set (`training.py`, whose first-order
methods are optax's, stepped by the same driver through `optimistix.OptaxMinimiser`). Each
returns a result built on the driver's, an `AbstractFitResult` (`optimise.py`).
"""

import abc
import dataclasses

import equinox as eqx
from equinox import AbstractClassVar

from .optimise import Optimisation, optimise, warn_unless_converged

# The RMS relative residual at which a fit has reached round-off: some thousand times float64's
# epsilon, below what any further step through the simulation can resolve (a fit that meets its
# targets exactly ends near 1e-15, the engine's own rounding).
ROUND_OFF_RMS = 1e-12


def relative_loss_floor(groups: int) -> float:
    """The round-off floor (`AbstractFitProblem.loss_floor`) of a problem whose residuals are
    relative in `groups` groups, each group's sum of squares a relative mean squared error
    (one metric's relative error, one trace's error over its RMS and `sqrt(n)`): every group
    at an RMS relative error of `ROUND_OFF_RMS`."""
    return groups * ROUND_OFF_RMS**2


def at_round_off(run: Optimisation, floor: float | None) -> Optimisation:
    """`run` with a `"max_steps"` stop at or below the loss `floor` (its best iterate's) turned
    into `"round-off"`, which counts as converged."""
    if run.stop_reason == "max_steps" and floor is not None and run.loss[run.best_iteration] <= floor:
        return dataclasses.replace(run, stop_reason="round-off")
    return run


class AbstractFitProblem(eqx.Module):
    """A least-squares problem through the simulation, in scaled unknowns `y`.

    Subclasses hold the data their residuals need (a Module, so that the driver's compiled loop
    is cached across calls of one structure), name their entry point (`ENTRY_POINT`, for
    messages) and the methods it takes (`METHODS`, from `jaxsbw._fitting.optimise`); `solve`
    runs the driver on one.
    """

    ENTRY_POINT: AbstractClassVar[str]
    METHODS: AbstractClassVar[tuple[str, ...]]

    @abc.abstractmethod
    def __call__(self, y, args):
        """The residuals (dimensionless) at the scaled unknowns `y`; `args` is unused."""

    def reported_losses(self, losses):
        """The driver's losses as the entry point reports them (its warning): as they are,
        unless a problem states them in its own unit."""
        return losses

    def loss_floor(self) -> float | None:
        """The driver's loss below which this problem's residuals are round-off, or `None`
        where the problem knows no scale of its residuals. A run that spends its step budget
        at or below it has converged (stop reason `"round-off"`). The fits through the
        simulation have relative residuals and say so with `relative_loss_floor`."""
        return None


def solve(problem: AbstractFitProblem, solver, y0, *, max_steps: int, advice=None, **driver) -> Optimisation:
    """Minimise the sum of squared residuals of `problem` from `y0` with the optimistix `solver`
    (from `make_solver(method, ..., allowed=problem.METHODS)`) by the optimiser driver; warn
    (`ConvergenceWarning`, at the caller of the entry point) unless it converged, with
    `advice(run)` (a string or `None`) as what to try. `driver`: the driver's other options
    (`validation`, `patience`, `target_loss`, `options`, `callback`; `optimise`). A function,
    not a method: equinox wraps a Module's methods in one more frame, which the warning's
    `stacklevel` counts."""
    run = at_round_off(optimise(problem, solver, y0, max_steps=max_steps, **driver), problem.loss_floor())
    if not run.converged:
        warn_unless_converged(problem.ENTRY_POINT, run.stop_reason, problem.reported_losses(run.loss),
                              None if advice is None else advice(run), stacklevel=4)
    return run
