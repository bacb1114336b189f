"""HoldTorque FMU: a constant torque behind the shared controller interface
(controllers/hold.py): open-loop tests of the robot plant, and the trivial controller
with which ``formation bench`` measures the masters' own overhead.  Not a scenario's
controller kind: it gives its settings (:class:`controllers.hold.HoldSettings`) and factory itself."""
from __future__ import annotations

from controllers.hold import HoldSettings, hold_torque
from fmus.controller_base import ControllerSlave


class HoldTorque(ControllerSlave):
    """Applies the torques hold_tauR, hold_tauL (clipped to max_torque); no feedback."""

    settings = HoldSettings
    factory = staticmethod(hold_torque)
    description = ("Hold controller: constant wheel torques (no feedback), on the shared "
                   "controller interface; publishes its current tracking error as its plan")

    def __init__(self, **kwargs):  # pythonfmu 0.7.0 segfaults on the 2nd instance of a class without one
        super().__init__(**kwargs)
