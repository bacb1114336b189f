"""Standard (traditional) linear MPC of the paper (eqs. 56-78), controller kind ``mpc``.

The augmented incremental model of eqs. 59-68 about each robot's reference,
with the exact Jacobian of eq. 34 discretised by zero-order hold along the
reference preview (LTV), the tracking and formation cost of eq. 70 and the hard
constraints of eqs. 72-78, solved by OSQP: see :mod:`controllers.linear_prediction`.

Decision variables: the first ``Nc = control_horizon`` torque increments
``Du(0..Nc-1)``; later increments are zero (the input is held), the cost and the
constraints run over the whole prediction horizon Np.

Deviations from the paper (documented in :mod:`controllers.linear_prediction`):
exact Jacobian instead of eq. 38, ZOH instead of Euler (eq. 58), LTV along the
preview instead of one frozen model, ``|Du| <= max_torque`` per sample (eq. 72
gives no value), predicted wheel speeds held within 99-99.5 % of their limit, a
one-step nonlinear check of the applied command's wheel speeds, and a
one-step delay compensation under Jacobi stepping.  Fallback on solver
failure: the previous plan's next input, saturated (``status = 2``).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from wmr.config import ConfigError
from wmr.params import RobotParams

from .interface import DEFAULT_MARGIN_SIGMAS
from .linear_prediction import NU, IncrementalMPC, MPCWeights, mpc_parameterisation
from .settings import MPCSettings, Range, setting


@dataclass(frozen=True)
class LinearMPCSettings(MPCSettings):
    """The ``mpc`` kind's settings: the MPC weights and the control horizon."""

    control_horizon: int = setting(5, None, "Control horizon Nc: free torque increments, later ones zero",
                                   Range(rule="1 to horizon"))

    def check_horizon(self, horizon: int) -> None:
        """Nc must lie in 1..Np."""
        value = self.control_horizon
        if isinstance(value, bool) or not isinstance(value, int) or not 1 <= value <= horizon:
            raise ConfigError("control_horizon", f"an integer from 1 to {horizon}", value)


class LinearMPC(IncrementalMPC):
    """Standard MPC: ``DU = [Du(0); ..; Du(Nc-1); 0; ..]``.

    Parameters are those of :class:`~controllers.linear_prediction.IncrementalMPC`
    plus ``control_horizon`` (Nc, 1..horizon).
    """

    def __init__(self, params: RobotParams, step_size: float, weights: MPCWeights = MPCWeights(),
                 horizon: int = 10, control_horizon: int = 5, formation_cost: bool = True,
                 delay_steps: int = 1, wheel_speed_constraint: bool = True,
                 du_max: float | None = None, solver_settings: dict | None = None,
                 margin_sigmas: float = DEFAULT_MARGIN_SIGMAS, avoid=None):
        if not 1 <= int(control_horizon) <= int(horizon):
            raise ValueError(f"control_horizon must be 1..horizon ({horizon}), got {control_horizon!r}")
        self.nc = int(control_horizon)
        self._np_init = int(horizon)
        super().__init__(params, step_size, weights, horizon, formation_cost, delay_steps,
                         wheel_speed_constraint, du_max, solver_settings, margin_sigmas, avoid)

    def parameterisation(self) -> np.ndarray:
        return mpc_parameterisation(self._np_init, self.nc)

    def shift(self, theta: np.ndarray) -> np.ndarray:
        """``[Du(1); ..; Du(Nc-1); 0]``."""
        out = np.zeros_like(theta)
        out[:-NU] = theta[NU:]
        return out


def linear_mpc(params: RobotParams, step_size: float, settings: LinearMPCSettings, *, horizon: int,
               formation_cost: bool, delay_steps: int, margin_sigmas: float = DEFAULT_MARGIN_SIGMAS,
               resources: str | None = None) -> LinearMPC:
    """The ``mpc`` kind's factory (:mod:`controllers.registry`)."""
    return LinearMPC(params, step_size, MPCWeights(settings.q, settings.p, settings.r), horizon=horizon,
                     control_horizon=settings.control_horizon, formation_cost=formation_cost,
                     delay_steps=delay_steps, wheel_speed_constraint=settings.wheel_speed_constraint,
                     margin_sigmas=margin_sigmas,
                     avoid=settings if settings.avoidance else None)
