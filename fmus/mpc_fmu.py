"""LinearMPC FMU: the paper's standard linear MPC (controllers/linear_mpc.py) behind
the shared controller interface (fmus/controller_base.py, controllers/interface.py)."""
from __future__ import annotations

from controllers.linear_mpc import LinearMPC as LinearMPCAlgorithm
from controllers.linear_prediction import MPCWeights
from fmus.controller_base import ControllerSlave
from wmr.config import ControllerConfig

_CFG = ControllerConfig()
_Q_DESC = "Tracking weight Q = diag(q) on the error [x, y, phi, wR, wL] (eq. 70) [1]"
_P_DESC = "Formation weight P = diag(p) on e_i - e_j (eq. 70; the paper's L) [1]"
_R_DESC = "Weight R = diag(r) on the torque increments [tauR, tauL] (eq. 70) [1]"


class LinearMPC(ControllerSlave):
    """Standard MPC on the augmented incremental LTV model, OSQP."""

    description = ("Linear MPC (augmented incremental model about the reference, exact Jacobian, "
                   "ZOH along the preview, tracking and formation cost, hard torque, torque-increment "
                   "and wheel-speed constraints, OSQP)")

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self._q = self.add_real_array("q", 5, "parameter", "1", _Q_DESC, _CFG.q)
        self._p = self.add_real_array("p", 5, "parameter", "1", _P_DESC, _CFG.p)
        self._r = self.add_real_array("r", 2, "parameter", "1", _R_DESC, _CFG.r)
        self.add_boolean("wheel_speed_constraint", "parameter",
                         "Constrain the predicted wheel speeds to |w| <= max_wheel_speed (eqs. 74, 76)",
                         start=_CFG.wheel_speed_constraint)
        self.add_integer("control_horizon", "parameter",
                         "Control horizon Nc (1..horizon): free torque increments, later ones zero",
                         start=_CFG.control_horizon)

    def make_controller(self, params, step_size, horizon, formation_cost, delay_steps):
        weights = MPCWeights(q=tuple(self.r[self._q]), p=tuple(self.r[self._p]), r=tuple(self.r[self._r]))
        return LinearMPCAlgorithm(params, step_size, weights, horizon=horizon,
                                  control_horizon=int(self.iv["control_horizon"]),
                                  formation_cost=formation_cost, delay_steps=delay_steps,
                                  wheel_speed_constraint=bool(self.iv["wheel_speed_constraint"]))
