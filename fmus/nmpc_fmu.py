"""NonlinearMPC FMU: the multiple-shooting nonlinear MPC (SQP / real-time iteration,
condensed QPs on DAQP, controllers/nmpc.py) behind the shared controller interface
(fmus/controller_base.py, controllers/interface.py); its tuning is
:class:`controllers.nmpc.NMPCTuning` (kind ``nmpc``)."""
from __future__ import annotations

from fmus.controller_base import ControllerSlave


class NonlinearMPC(ControllerSlave):
    """Nonlinear MPC on eq. 34 (RK4, multiple shooting, SQP with DAQP), formation term, limits."""

    kind = "nmpc"
    description = ("Nonlinear MPC: eq. 34 discretised by RK4, multiple shooting, SQP (real-time "
                   "iteration by default) with condensed QPs on DAQP; tracking, torque-increment and formation "
                   "costs, DARE terminal cost, torque and wheel-speed limits")

    def __init__(self, **kwargs):  # pythonfmu 0.7.0 segfaults on the 2nd instance of a class without one
        super().__init__(**kwargs)
