"""Error types and the status codes a simulation reports."""

import enum


class SimulationError(RuntimeError):
    """A simulation failed: the loop diverged (non-finite state, or one beyond physical bounds),
    its transition over a period could not be computed, or the adaptive solver hit its step
    limit or its step size collapsed. Raised by [`jaxsbw.simulate`][] with `throw=True`."""


class Status(enum.IntEnum):
    """What a simulated scenario reports in `Trajectory.status` and `SweepResult.status` (int32
    arrays of these codes), so that one failed scenario in a vmapped batch is flagged rather
    than killing the batch. `Status(code).message` says what went wrong and what to try."""

    OK = 0
    MAX_STEPS = 1
    SOLVER_FAILED = 2
    DIVERGED = 3
    NOT_DISCRETISED = 4
    NONFINITE_SIGNAL = 5

    @property
    def message(self) -> str:
        return _MESSAGES[self]


_MESSAGES = {
    Status.OK: "ok",
    Status.MAX_STEPS: (
        "the adaptive solver reached max_steps within one controller period (raise max_steps, or the loop "
        "diverges)"
    ),
    Status.SOLVER_FAILED: "the solver failed (step size collapsed or an implicit solve did not converge)",
    Status.DIVERGED: (
        "the loop diverged: the state became non-finite or left physical bounds "
        "(|delta_fw| > pi rad, |beta| > pi/2 rad or |x2| > 1 m)"
    ),
    Status.NOT_DISCRETISED: (
        "the loop's transition over one controller period could not be computed (the plant's matrix times "
        "ctrl_period is too large or not finite; a shorter ctrl_period helps)"
    ),
    Status.NONFINITE_SIGNAL: (
        "a recorded signal became non-finite (NaN or inf) while the state stayed within bounds "
        "(a road-feel network or tire model returned NaN?)"
    ),
}
