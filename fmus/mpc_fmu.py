"""LinearMPC FMU: the paper's standard linear MPC (controllers/linear_mpc.py) behind
the shared controller interface (fmus/controller_base.py, controllers/interface.py)."""
from __future__ import annotations

from controllers.linear_mpc import LinearMPC as LinearMPCAlgorithm
from controllers.linear_prediction import MPCWeights
from fmus.controller_base import ControllerSlave
from wmr.config import ControllerConfig

_CFG = ControllerConfig()


class LinearMPC(ControllerSlave):
    """Standard MPC on the augmented incremental LTV model, OSQP."""

    description = ("Linear MPC (augmented incremental model about the reference, exact Jacobian, "
                   "ZOH along the preview, tracking and formation cost, hard torque, torque-increment "
                   "and wheel-speed constraints, OSQP)")

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self.add_mpc_weights(_CFG)
        self.add_integer("control_horizon", "parameter",
                         "Control horizon Nc (1..horizon): free torque increments, later ones zero",
                         start=_CFG.control_horizon)

    def make_controller(self, params, step_size, horizon, formation_cost, delay_steps):
        w = self.mpc_weights()
        weights = MPCWeights(q=w["q"], p=w["p"], r=w["r"])
        return LinearMPCAlgorithm(params, step_size, weights, horizon=horizon,
                                  control_horizon=int(self.iv["control_horizon"]),
                                  formation_cost=formation_cost, delay_steps=delay_steps,
                                  wheel_speed_constraint=w["wheel_speed_constraint"])
