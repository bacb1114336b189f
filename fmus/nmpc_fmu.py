"""NonlinearMPC FMU: the multiple-shooting nonlinear MPC (SQP / real-time iteration,
condensed QPs on DAQP, controllers/nmpc.py) behind the shared controller interface
(fmus/controller_base.py, controllers/interface.py).

The hot path runs as the generated C library the build put into the FMU's
resources (controllers/nmpc_codegen.py, fmus/build.py); without it (built without
CasADi or a C compiler, or a horizon it was not generated for) the NumPy path runs,
with the same results to rounding.  The output ``generated_code`` says which, and a
warning is logged at initialisation when it is the NumPy path."""
from __future__ import annotations

from pathlib import Path

from pythonfmu.enums import Fmi2Status

from controllers.nmpc import CONVERGE_MAX_ITER, NMPCTuning
from controllers.nmpc import NonlinearMPC as NMPCAlgorithm
from fmus.controller_base import ControllerSlave

_TUNING = NMPCTuning()


class NonlinearMPC(ControllerSlave):
    """Nonlinear MPC on eq. 34 (RK4, multiple shooting, SQP with DAQP), formation term, limits."""

    description = ("Nonlinear MPC: eq. 34 discretised by RK4, multiple shooting, SQP (real-time "
                   "iteration by default) with condensed QPs on DAQP; tracking, torque-increment and formation "
                   "costs, DARE terminal cost, torque and wheel-speed limits")

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self.add_mpc_weights(_TUNING)
        self.add_integer("sqp_iterations", "parameter",
                         f"SQP iterations per sample (1 = real-time iteration; 1..{CONVERGE_MAX_ITER})",
                         start=_TUNING.sqp_iterations)
        self.add_boolean("sqp_converge", "parameter",
                         f"Iterate the SQP to convergence (step < 1e-8, at most {CONVERGE_MAX_ITER} "
                         "iterations) instead of sqp_iterations", start=_TUNING.sqp_converge)
        self.add_boolean("terminal_cost", "parameter",
                         "Quasi-infinite-horizon terminal cost from the discrete Riccati equation",
                         start=_TUNING.terminal_cost)
        self.add_boolean("generated_code", "output",
                         "The hot path runs as the generated C library in the FMU's resources "
                         "(false: the NumPy path, same results to rounding)")

    def setup(self) -> None:
        super().setup()
        self.iv["generated_code"] = self.ctrl.backend == "generated C"
        if not self.iv["generated_code"]:
            self.log(f"{self.instance_name}: NMPC runs its NumPy path: {self.ctrl.backend_note}",
                     Fmi2Status.warning)

    def make_controller(self, params, step_size, horizon, formation_cost, delay_steps):
        tuning = NMPCTuning(**self.mpc_weights(),
                            sqp_iterations=int(self.iv["sqp_iterations"]),
                            sqp_converge=bool(self.iv["sqp_converge"]),
                            terminal_cost=bool(self.iv["terminal_cost"]))
        codegen = "auto" if self.resources is None else Path(self.resources)  # an FMU: its own library
        return NMPCAlgorithm(params, step_size, tuning, formation_cost, delay_steps, horizon, codegen=codegen)
