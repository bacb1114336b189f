"""NonlinearMPC FMU: the multiple-shooting nonlinear MPC (SQP / real-time iteration,
condensed QPs on DAQP, controllers/nmpc.py) behind the shared controller interface
(fmus/controller_base.py, controllers/interface.py); its tuning is
:class:`controllers.nmpc.NMPCTuning` (kind ``nmpc``).

The hot path runs as the generated C library the build put into the FMU's
resources (controllers/nmpc_codegen.py, fmus/build.py); without it (built without
CasADi or a C compiler, or a horizon it was not generated for) the NumPy path runs,
with the same results to rounding.  The output ``generated_code`` says which, and a
warning is logged at initialisation when it is the NumPy path."""
from __future__ import annotations

from pythonfmu.enums import Fmi2Status

from controllers.nmpc import GENERATED_BACKEND
from fmus.controller_base import ControllerSlave


class NonlinearMPC(ControllerSlave):
    """Nonlinear MPC on eq. 34 (RK4, multiple shooting, SQP with DAQP), formation term, limits."""

    kind = "nmpc"
    description = ("Nonlinear MPC: eq. 34 discretised by RK4, multiple shooting, SQP (real-time "
                   "iteration by default) with condensed QPs on DAQP; tracking, torque-increment and formation "
                   "costs, DARE terminal cost, torque and wheel-speed limits")

    def __init__(self, **kwargs):  # pythonfmu 0.7.0 segfaults on the 2nd instance of a class without one
        super().__init__(**kwargs)
        self.add_boolean("generated_code", "output",
                         "The hot path runs as the generated C library in the FMU's resources "
                         "(false: the NumPy path, same results to rounding)")

    def setup(self) -> None:
        super().setup()
        self.iv["generated_code"] = self.ctrl.backend == GENERATED_BACKEND
        if not self.iv["generated_code"]:
            self.log(f"{self.instance_name}: NMPC runs its NumPy path: {self.ctrl.backend_note}",
                     Fmi2Status.warning)
