"""LaguerreMPC FMU: the Laguerre-based MPC (controllers/laguerre_mpc.py) behind the
shared controller interface (fmus/controller_base.py, controllers/interface.py); its tuning is
:class:`controllers.laguerre_mpc.LaguerreSettings` (kind ``laguerre``)."""
from __future__ import annotations

from fmus.controller_base import ControllerSlave


class LaguerreMPC(ControllerSlave):
    """MPC with torque increments parameterised by discrete Laguerre functions, OSQP."""

    kind = "laguerre"
    description = ("Laguerre-based MPC (torque increments over the horizon as discrete Laguerre "
                   "functions; augmented incremental model about the reference, tracking and "
                   "formation cost, hard constraints on the predicted samples, OSQP)")

    def __init__(self, **kwargs):  # pythonfmu 0.7.0 segfaults on the 2nd instance of a class without one
        super().__init__(**kwargs)
