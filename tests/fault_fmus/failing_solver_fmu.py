"""A controller FMU whose solver fails at every sample from t = 1 s on (test double for the
master's repeated-solver-failure guard): feedback linearisation that reports ``status`` 2
(fallback) with its torques, as an MPC falls back on its previous plan."""
import dataclasses

from controllers.interface import Status
from fmus.fl_fmu import FeedbackLinearization


class FailingSolverController(FeedbackLinearization):
    """Feedback linearisation whose every step from t = 1 s on reports a solver failure."""

    description = "Test double: feedback linearisation reporting status 2 (solver failed) from t = 1 s on"

    def make_controller(self, params, step_size, horizon, formation_cost, delay_steps):
        algorithm = super().make_controller(params, step_size, horizon, formation_cost, delay_steps)
        compute = algorithm.compute

        def failing(inp):
            out = compute(inp)
            return dataclasses.replace(out, status=Status.FALLBACK) if inp.t >= 1.0 - 1e-9 else out

        algorithm.compute = failing
        return algorithm
