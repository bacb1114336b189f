"""FeedbackLinearization FMU: the paper's baseline controller behind the shared
controller interface (fmus/controller_base.py, controllers/interface.py); its gains are the
fields of :class:`controllers.feedback_linearization.FLGains` (kind ``fl``)."""
from __future__ import annotations

from fmus.controller_base import ControllerSlave


class FeedbackLinearization(ControllerSlave):
    """Input-output linearisation of the centre of mass, PD tracking, formation coupling."""

    kind = "fl"
    description = ("Feedback-linearisation controller (input-output linearisation of the centre "
                   "of mass, PD on the tracking error, formation coupling), torque- and "
                   "wheel-speed-limited")

    def __init__(self, **kwargs):  # pythonfmu 0.7.0 segfaults on the 2nd instance of a class without one
        super().__init__(**kwargs)
