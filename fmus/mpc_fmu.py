"""LinearMPC FMU: the paper's standard linear MPC (controllers/linear_mpc.py) behind
the shared controller interface (fmus/controller_base.py, controllers/interface.py); its tuning
is :class:`controllers.linear_mpc.LinearMPCSettings` (kind ``mpc``)."""
from __future__ import annotations

from fmus.controller_base import ControllerSlave


class LinearMPC(ControllerSlave):
    """Standard MPC on the augmented incremental LTV model, OSQP."""

    kind = "mpc"
    description = ("Linear MPC (augmented incremental model about the reference, exact Jacobian, "
                   "ZOH along the preview, tracking and formation cost, hard torque, torque-increment "
                   "and wheel-speed constraints, OSQP)")

    def __init__(self, **kwargs):  # pythonfmu 0.7.0 segfaults on the 2nd instance of a class without one
        super().__init__(**kwargs)
