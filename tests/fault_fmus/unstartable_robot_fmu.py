"""A robot FMU whose set-up fails in a host that lacks a file: when the environment variable
CALIBRATION_FILE is set, its ``__init__`` reads that file first (test double of an FMU whose
``__init__`` needs something of the host's; unset, as at build time, it is the Robot)."""
import os
from pathlib import Path

from fmus.robot_fmu import Robot


class UnstartableRobot(Robot):
    """The Robot, after reading the file named by CALIBRATION_FILE (if set)."""

    description = "Test double: the Robot, after reading the file named by CALIBRATION_FILE"

    def __init__(self, **kwargs):
        if os.environ.get("CALIBRATION_FILE"):
            Path(os.environ["CALIBRATION_FILE"]).read_text()
        super().__init__(**kwargs)
