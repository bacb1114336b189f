"""A controller FMU that fails on request (test double for the studies' executor): feedback
linearisation that raises at its first sample when its gain kp is 7, and kills its whole
process (as a crash in native code would) when kp is 13; any other kp runs normally."""
import os

from fmus.fl_fmu import FeedbackLinearization

#: exit status of the process a kp = 13 run kills
CRASH_EXIT_STATUS = 70


class CrashingController(FeedbackLinearization):
    """Feedback linearisation that raises (kp = 7) or kills its process (kp = 13) at its first sample."""

    description = "Test double: feedback linearisation that raises (kp = 7) or kills its process (kp = 13)"

    def make_controller(self, params, step_size, horizon, formation_cost, delay_steps):
        algorithm = super().make_controller(params, step_size, horizon, formation_cost, delay_steps)
        compute, kp = algorithm.compute, self.settings_values().kp

        def faulty(inp):
            if kp == 13.0:
                os._exit(CRASH_EXIT_STATUS)
            if kp == 7.0:
                raise RuntimeError("injected controller fault (kp = 7)")
            return compute(inp)

        algorithm.compute = faulty
        return algorithm
