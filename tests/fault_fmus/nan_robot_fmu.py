"""A Robot whose true ``x`` output turns NaN from t = 1 s on while fmi2DoStep still returns
fmi2OK (test double: a third-party FMU without FormationSlave's output check), for the
master's non-finite guard."""
import math

from fmus.robot_fmu import Robot


class NanRobot(Robot):
    """Robot whose ``x`` output is NaN at every communication point from t = 1 s on."""

    description = "Test double: a robot whose x output turns NaN from t = 1 s on (status stays OK)"

    def do_step(self, current_time, step_size):
        ok = super().do_step(current_time, step_size)
        if ok and current_time + step_size >= 1.0 - 1e-9:
            self.r[self._true[0]] = math.nan
        return ok
