"""Hold controller: a constant torque, no feedback (open-loop plant tests, the benchmark's
trivial controller).

It implements the shared controller interface like the real controllers, so a system
with it has the same ports, connections and data traffic: it applies the torque given at
construction (default zero) and publishes its current tracking error, held over the
preview, as its plan.  Its hidden state is empty.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from wmr.formation import tracking_error
from wmr.params import RobotParams

from . import state as st
from .interface import PREVIEW, ControllerInputs, ControllerOutputs, Status, check_common_arguments
from .settings import setting


@dataclass(frozen=True)
class HoldSettings:
    """The torques the hold controller applies."""

    hold_tauR: float = setting(0.0, "N.m", "Right wheel torque to apply")
    hold_tauL: float = setting(0.0, "N.m", "Left wheel torque to apply")


class HoldTorque:
    """Constant torque ``tau`` (2,) [N.m], clipped to the torque limit.

    Parameters
    ----------
    params : RobotParams
    step_size : float  sample time Ts [s]
    tau : (2,) torques [tauR, tauL] [N.m]
    delay_steps, horizon : int  accepted (and checked) for the shared interface; unused
    """

    def __init__(self, params: RobotParams, step_size: float, tau=(0.0, 0.0), delay_steps: int = 1,
                 horizon: int = 10):
        check_common_arguments(step_size, horizon, delay_steps)
        tau = np.asarray(tau, float)
        if tau.shape != (2,) or not np.all(np.isfinite(tau)):
            raise ValueError(f"tau must be 2 finite torques, got {tau.tolist()!r}")
        self.tau = np.clip(tau, -params.max_torque, params.max_torque)
        self.saturated = bool(np.any(np.abs(tau) >= params.max_torque))

    def get_state(self) -> dict:
        return {"kind": "HoldTorque"}

    def set_state(self, state: dict) -> None:
        st.fields(state, "HoldTorque", [])

    def compute(self, inp: ControllerInputs) -> ControllerOutputs:
        plan = np.repeat(tracking_error(inp.state, inp.ref[0])[None], PREVIEW, axis=0)
        return ControllerOutputs(tau=self.tau.copy(), plan_t0=inp.t, plan=plan,
                                 status=Status.SATURATED if self.saturated else Status.OK,
                                 saturated=self.saturated)


def hold_torque(params: RobotParams, step_size: float, settings: HoldSettings, *, horizon: int,
                formation_cost: bool, delay_steps: int, margin_sigmas: float = 0.0,
                resources: str | None = None) -> HoldTorque:
    """Factory of the HoldTorque FMU (neither the formation term nor the wheel-speed margin applies)."""
    return HoldTorque(params, step_size, (settings.hold_tauR, settings.hold_tauL), delay_steps, horizon)
