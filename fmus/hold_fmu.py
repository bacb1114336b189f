"""HoldTorque FMU: a constant torque behind the shared controller interface
(controllers/hold.py): open-loop tests of the robot plant, and the trivial controller
with which ``formation bench`` measures the masters' own overhead."""
from __future__ import annotations

from controllers.hold import HoldTorque as HoldAlgorithm
from fmus.controller_base import ControllerSlave


class HoldTorque(ControllerSlave):
    """Applies the torques hold_tauR, hold_tauL (clipped to max_torque); no feedback."""

    description = ("Hold controller: constant wheel torques (no feedback), on the shared "
                   "controller interface; publishes its current tracking error as its plan")

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self._hold = (self.add_real("hold_tauR", "parameter", "N.m", "Right wheel torque to apply [N.m]", 0.0),
                      self.add_real("hold_tauL", "parameter", "N.m", "Left wheel torque to apply [N.m]", 0.0))

    def make_controller(self, params, step_size, horizon, formation_cost, delay_steps):
        return HoldAlgorithm(params, step_size, tuple(float(self.r[i]) for i in self._hold),
                             delay_steps, horizon)
