"""ProportionalControl FMU: the tests' fifth controller kind (proportional_controller.py)."""
import proportional_controller  # noqa: F401  (registers the kind "prop")

from fmus.controller_base import ControllerSlave


class ProportionalControl(ControllerSlave):
    """Proportional wheel-speed tracking behind the shared controller interface."""

    kind = "prop"
    description = "Test controller: proportional wheel-speed tracking plus the reference torque"

    def __init__(self, **kwargs):  # pythonfmu 0.7.0 segfaults on the 2nd instance of a class without one
        super().__init__(**kwargs)
