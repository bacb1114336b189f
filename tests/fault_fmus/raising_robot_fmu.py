"""A Robot whose ``set_real`` raises past FormationSlave's guards (test double: what pythonfmu
0.7.0 does with an escaping exception, fmi2Fatal)."""
from pythonfmu.enums import Fmi2Status

from fmus.robot_fmu import Robot


class RaisingRobot(Robot):
    """Robot whose ``set_real`` raises when a value is 13.0 (after logging that it will)."""

    description = "Test double: a robot whose set_real raises an exception for the value 13"

    def set_real(self, vrs, values):
        if 13.0 in list(values):
            self.log("raising_robot: about to raise from set_real", Fmi2Status.error)
            raise RuntimeError("raising_robot: unlucky value")
        super().set_real(vrs, values)
