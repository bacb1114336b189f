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
        self.add_mpc_weights(_CFG)
        self._pole = self.add_real("laguerre_pole", "parameter", "1",
                                   "Pole a of the discrete Laguerre functions, 0 <= a < 1 (a = 0: standard MPC) [1]",
                                   _CFG.laguerre_pole)
        self.add_integer("laguerre_terms", "parameter", "Number N of Laguerre functions per input (>= 1)",
                         start=_CFG.laguerre_terms)

    def make_controller(self, params, step_size, horizon, formation_cost, delay_steps):
        w = self.mpc_weights()
        weights = MPCWeights(q=w["q"], p=w["p"], r=w["r"])
        return LaguerreMPCAlgorithm(params, step_size, weights, horizon=horizon,
                                    pole=float(self.r[self._pole]), terms=int(self.iv["laguerre_terms"]),
                                    formation_cost=formation_cost, delay_steps=delay_steps,
                                    wheel_speed_constraint=w["wheel_speed_constraint"])
