"""A controller FMU that fails mid-run (test double for the master's failure handling)."""
from fmus.fl_fmu import FeedbackLinearization


class FaultyController(FeedbackLinearization):
    """Feedback linearisation whose algorithm raises from t = 1 s on (same ports and parameters)."""

    description = "Test double: feedback linearisation that raises from t = 1 s on"

    def make_controller(self, params, step_size, horizon, formation_cost, delay_steps):
        algorithm = super().make_controller(params, step_size, horizon, formation_cost, delay_steps)
        compute = algorithm.compute

        def failing(inp):
            if inp.t >= 1.0:
                raise RuntimeError("injected controller fault")
            return compute(inp)

        algorithm.compute = failing
        return algorithm
