"""Error types and the status codes a simulation reports."""


class SimulationError(RuntimeError):
    """A simulation failed: the solver hit its step limit, its step size collapsed, or the
    state became non-finite. Raised by [`jaxsbw.simulate`][] with `throw=True`."""


# Status codes carried by `Trajectory.status` (int32), so that one failed scenario in a
# vmapped batch is flagged rather than killing the batch.
STATUS_OK = 0
STATUS_MAX_STEPS = 1
STATUS_SOLVER_FAILED = 2
STATUS_NONFINITE = 3

STATUS_MESSAGES = {
    STATUS_OK: "ok",
    STATUS_MAX_STEPS: "the solver reached max_steps before t1 (raise max_steps, or the loop diverges)",
    STATUS_SOLVER_FAILED: "the solver failed (step size collapsed or an implicit solve did not converge)",
    STATUS_NONFINITE: "the state became non-finite (the loop diverged)",
}
