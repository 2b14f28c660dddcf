"""Error types and the status codes a simulation reports."""


class SimulationError(RuntimeError):
    """A simulation failed: the loop diverged (non-finite state, or one beyond physical bounds),
    its transition over a period could not be computed, or the adaptive solver hit its step
    limit or its step size collapsed. Raised by [`jaxsbw.simulate`][] with `throw=True`."""


# Status codes carried by `Trajectory.status` (int32), so that one failed scenario in a
# vmapped batch is flagged rather than killing the batch.
STATUS_OK = 0
STATUS_MAX_STEPS = 1
STATUS_SOLVER_FAILED = 2
STATUS_DIVERGED = 3
STATUS_NOT_DISCRETISED = 4
STATUS_NONFINITE_SIGNAL = 5

STATUS_MESSAGES = {
    STATUS_OK: "ok",
    STATUS_MAX_STEPS: (
        "the adaptive solver reached max_steps within one controller period (raise max_steps, or the loop "
        "diverges)"
    ),
    STATUS_SOLVER_FAILED: "the solver failed (step size collapsed or an implicit solve did not converge)",
    STATUS_DIVERGED: (
        "the loop diverged: the state became non-finite or left physical bounds "
        "(|delta_fw| > pi rad, |beta| > pi/2 rad or |x2| > 1 m)"
    ),
    STATUS_NOT_DISCRETISED: (
        "the loop's transition over one controller period could not be computed (the plant's matrix times "
        "ctrl_period is too large or not finite; a shorter ctrl_period helps)"
    ),
    STATUS_NONFINITE_SIGNAL: (
        "a recorded signal became non-finite (NaN or inf) while the state stayed within bounds "
        "(a road-feel network or tire model returned NaN?)"
    ),
}
