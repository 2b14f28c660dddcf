"""Error types and the status codes a simulation reports."""


class SimulationError(RuntimeError):
    """A simulation failed: the solver hit its step limit, its step size collapsed, or the
    loop diverged (non-finite state, or one beyond physical bounds). Raised by [`jaxsbw.simulate`][] with `throw=True`."""


# Status codes carried by `Trajectory.status` (int32), so that one failed scenario in a
# vmapped batch is flagged rather than killing the batch.
STATUS_OK = 0
STATUS_MAX_STEPS = 1
STATUS_SOLVER_FAILED = 2
STATUS_DIVERGED = 3

STATUS_MESSAGES = {
    STATUS_OK: "ok",
    STATUS_MAX_STEPS: "the solver reached max_steps before t1 (raise max_steps, or the loop diverges)",
    STATUS_SOLVER_FAILED: "the solver failed (step size collapsed or an implicit solve did not converge)",
    STATUS_DIVERGED: (
        "the loop diverged: the state became non-finite or left physical bounds "
        "(|delta_fw| > pi rad, |beta| > pi/2 rad or |x2| > 1 m)"
    ),
}
