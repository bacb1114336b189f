"""Laguerre-based MPC (controller kind ``laguerre``), after Liuping Wang, *Model
Predictive Control System Design and Implementation Using MATLAB* (2009), ch. 3.

The torque increments over the whole prediction horizon are parameterised by
N discrete Laguerre functions per input with pole ``a`` (0 <= a < 1)::

    L(k+1) = A_l L(k),  L(0) = sqrt(1 - a^2) [1, -a, a^2, ..., (-a)^(N-1)]
    Du_m(k) = L(k)^T eta_m,   k = 0..Np-1,  m in {tauR, tauL}

so ``2 N`` decision variables describe an increment sequence that decays
geometrically instead of stopping after Nc samples.  With ``a = 0``, ``L(k)``
is the k-th unit vector and the controller is the standard MPC with
``Nc = N`` (same problem, same answer).

Model, cost and constraints are those of the standard MPC
(:mod:`controllers.linear_prediction`): the augmented incremental LTV model,
eq. 70's tracking and formation cost and hard constraints on the increments,
the torques and the predicted wheel speeds, imposed on every sample of the
horizon (Wang, section 3.6, constraints on the predicted samples), solved
with OSQP in ``eta``.

Deviations: the increment weight is ``sum_k Du(k)' R Du(k)`` over the horizon,
i.e. ``eta' (S' R S) eta``; Wang uses ``eta' R_L eta`` with ``R_L = r I``, the same
thing for an infinite horizon (the Laguerre functions are orthonormal) -- the
truncated form keeps the problem identical to the standard MPC at a = 0.  The
warm start shifts the solution exactly: ``Du(k+1) = L(k)^T A_l^T eta``.  The rest as in
:mod:`controllers.linear_mpc`.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from wmr.config import ConfigError
from wmr.params import RobotParams

from .interface import DEFAULT_MARGIN_SIGMAS
from .linear_prediction import NU, IncrementalMPC, MPCWeights, laguerre_network, laguerre_parameterisation
from .settings import MPCSettings, Range, gain, integer, setting


@dataclass(frozen=True)
class LaguerreSettings(MPCSettings):
    """The ``laguerre`` kind's settings: the MPC weights and the Laguerre network."""

    laguerre_pole: float = setting(0.5, "1", "Pole a of the discrete Laguerre functions (a = 0: standard MPC)",
                                   Range(0.0, 1.0, high_open=True))
    laguerre_terms: int = setting(3, None, "Number N of Laguerre functions per input (at most horizon)", Range(1, 20))

    def __post_init__(self) -> None:
        super().__post_init__()
        integer(self, "laguerre_terms")
        gain(self, "laguerre_pole")

    def check_selected(self, horizon: int) -> None:
        """The MPC rules, and at most ``horizon`` Laguerre functions (over the horizon's samples more
        are linearly dependent: the QP is not strictly convex and its solver can fail)."""
        super().check_selected(horizon)
        if self.laguerre_terms > horizon:
            raise ConfigError("laguerre_terms", f"at most horizon = {horizon} Laguerre functions for the laguerre "
                                                "controller (over the horizon's samples more are linearly dependent: "
                                                "the QP is not strictly convex and its solver can fail)",
                              self.laguerre_terms)


class LaguerreMPC(IncrementalMPC):
    """Laguerre MPC.  Parameters are those of
    :class:`~controllers.linear_prediction.IncrementalMPC` plus ``pole`` (a, 0 <= a < 1)
    and ``terms`` (N, Laguerre functions per input, >= 1)."""

    def __init__(self, params: RobotParams, step_size: float, weights: MPCWeights = MPCWeights(),
                 horizon: int = 10, pole: float = 0.5, terms: int = 3, formation_cost: bool = True,
                 delay_steps: int = 1, wheel_speed_constraint: bool = True,
                 du_max: float | None = None, solver_settings: dict | None = None,
                 margin_sigmas: float = DEFAULT_MARGIN_SIGMAS, avoid=None):
        if not (np.isfinite(pole) and 0.0 <= float(pole) < 1.0):
            raise ValueError(f"pole must be in [0, 1), got {pole!r}")
        if int(terms) < 1:
            raise ValueError(f"terms must be >= 1, got {terms!r}")
        self.pole = float(pole)
        self.terms = int(terms)
        self._np_init = int(horizon)
        self.a_l, _ = laguerre_network(self.pole, self.terms)
        super().__init__(params, step_size, weights, horizon, formation_cost, delay_steps,
                         wheel_speed_constraint, du_max, solver_settings, margin_sigmas, avoid)

    def parameterisation(self) -> np.ndarray:
        return laguerre_parameterisation(self.pole, self.terms, self._np_init)

    def shift(self, theta: np.ndarray) -> np.ndarray:
        """``eta -> A_l^T eta`` per input: the increments one sample on."""
        eta = theta.reshape(NU, self.terms)
        return (eta @ self.a_l).reshape(-1)


def laguerre_mpc(params: RobotParams, step_size: float, settings: LaguerreSettings, *, horizon: int,
                 formation_cost: bool, delay_steps: int, margin_sigmas: float = DEFAULT_MARGIN_SIGMAS,
                 resources: str | None = None) -> LaguerreMPC:
    """The ``laguerre`` kind's factory (:mod:`controllers.registry`)."""
    return LaguerreMPC(params, step_size, MPCWeights(settings.q, settings.p, settings.r), horizon=horizon,
                       pole=settings.laguerre_pole, terms=settings.laguerre_terms, formation_cost=formation_cost,
                       delay_steps=delay_steps, wheel_speed_constraint=settings.wheel_speed_constraint,
                       margin_sigmas=margin_sigmas,
                       avoid=settings if settings.avoidance else None)
