"""LaguerreMPC FMU: the Laguerre-based MPC (controllers/laguerre_mpc.py) behind the
shared controller interface (fmus/controller_base.py, controllers/interface.py)."""
from __future__ import annotations

from controllers.laguerre_mpc import LaguerreMPC as LaguerreMPCAlgorithm
from controllers.linear_prediction import MPCWeights
from fmus.controller_base import ControllerSlave
from wmr.config import ControllerConfig

_CFG = ControllerConfig()


class LaguerreMPC(ControllerSlave):
    """MPC with torque increments parameterised by discrete Laguerre functions, OSQP."""

    description = ("Laguerre-based MPC (torque increments over the horizon as discrete Laguerre "
                   "functions; augmented incremental model about the reference, tracking and "
                   "formation cost, hard constraints on the predicted samples, OSQP)")

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self._q = self.add_real_array(
            "q", 5, "parameter", "1", "Tracking weight Q = diag(q) on the error [x, y, phi, wR, wL] (eq. 70) [1]", _CFG.q)
        self._p = self.add_real_array(
            "p", 5, "parameter", "1", "Formation weight P = diag(p) on e_i - e_j (eq. 70; the paper's L) [1]", _CFG.p)
        self._r = self.add_real_array(
            "r", 2, "parameter", "1", "Weight R = diag(r) on the torque increments [tauR, tauL] (eq. 70) [1]", _CFG.r)
        self.add_boolean("wheel_speed_constraint", "parameter",
                         "Constrain the predicted wheel speeds to |w| <= max_wheel_speed (eqs. 74, 76)",
                         start=_CFG.wheel_speed_constraint)
        self._pole = self.add_real("laguerre_pole", "parameter", "1",
                                   "Pole a of the discrete Laguerre functions, 0 <= a < 1 (a = 0: standard MPC) [1]",
                                   _CFG.laguerre_pole)
        self.add_integer("laguerre_terms", "parameter", "Number N of Laguerre functions per input (>= 1)",
                         start=_CFG.laguerre_terms)

    def make_controller(self, params, step_size, horizon, formation_cost, delay_steps):
        weights = MPCWeights(q=tuple(self.r[self._q]), p=tuple(self.r[self._p]), r=tuple(self.r[self._r]))
        return LaguerreMPCAlgorithm(params, step_size, weights, horizon=horizon,
                                    pole=float(self.r[self._pole]), terms=int(self.iv["laguerre_terms"]),
                                    formation_cost=formation_cost, delay_steps=delay_steps,
                                    wheel_speed_constraint=bool(self.iv["wheel_speed_constraint"]))
