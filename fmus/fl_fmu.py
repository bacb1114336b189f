"""FeedbackLinearization FMU: the paper's baseline controller behind the shared
controller interface (fmus/controller_base.py, controllers/interface.py)."""
from __future__ import annotations

from controllers.feedback_linearization import FeedbackLinearization as FLAlgorithm
from controllers.feedback_linearization import FLGains
from fmus.controller_base import ControllerSlave

_GAINS = FLGains()


class FeedbackLinearization(ControllerSlave):
    """Input-output linearisation of the centre of mass, PD tracking, formation coupling."""

    description = ("Feedback-linearisation controller (input-output linearisation of the centre "
                   "of mass, PD on the tracking error, formation coupling), torque- and "
                   "wheel-speed-limited")

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self._gains = {
            "kp": self.add_real("kp", "parameter", "1/s2", "Proportional gain on the position error of C [1/s2]", _GAINS.kp),
            "kd": self.add_real("kd", "parameter", "1/s", "Derivative gain on the velocity error of C [1/s]", _GAINS.kd),
            "kf": self.add_real("kf", "parameter", "1/s2", "Formation coupling gain on neighbour position errors [1/s2]", _GAINS.kf),
            "kfd": self.add_real("kfd", "parameter", "1/s", "Formation coupling gain on neighbour velocity errors [1/s]", _GAINS.kfd),
        }

    def make_controller(self, params, step_size, horizon, formation_cost, delay_steps):
        gains = FLGains(**{n: float(self.r[i]) for n, i in self._gains.items()})
        return FLAlgorithm(params, step_size, gains, formation_cost, delay_steps, horizon)
