"""A fifth controller kind registered only by the tests: proportional wheel-speed tracking.

tau = gain * (w_ref - w) + tau_ref, clipped to the torque limit; no formation term.  Its
settings dataclass, factory and registry entry live here, beside the algorithm; importing the
module registers the kind ``prop`` (also inside its FMU, which bundles this file)."""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from controllers import registry
from controllers.interface import PREVIEW, ControllerInputs, ControllerOutputs, Status, check_common_arguments
from controllers.settings import POSITIVE, gain, setting
from wmr.formation import tracking_error


@dataclass(frozen=True)
class PropSettings:
    """The ``prop`` kind's settings."""

    wheel_gain: float = setting(0.05, "1", "Torque per wheel-speed error [N.m per rad/s]", POSITIVE)

    def __post_init__(self) -> None:
        gain(self, "wheel_gain")


class Proportional:
    """The algorithm: stateless, one torque per wheel."""

    def __init__(self, params, step_size, settings: PropSettings, horizon, delay_steps):
        check_common_arguments(step_size, horizon, delay_steps)
        self.limit, self.k = params.max_torque, settings.wheel_gain

    def get_state(self) -> dict:
        return {"kind": "Proportional"}

    def set_state(self, state: dict) -> None:
        pass

    def compute(self, inp: ControllerInputs) -> ControllerOutputs:
        ref = inp.ref[0]
        tau = np.clip(self.k * (ref[3:5] - inp.state[3:5]) + ref[5:7], -self.limit, self.limit)
        plan = np.repeat(tracking_error(inp.state, ref)[None], PREVIEW, axis=0)
        return ControllerOutputs(tau=tau, plan_t0=inp.t, plan=plan, status=Status.OK)


def proportional(params, step_size, settings, *, horizon, formation_cost, delay_steps, margin_sigmas=0.0,
                 resources=None):
    return Proportional(params, step_size, settings, horizon, delay_steps)


HERE = Path(__file__).resolve().parent
KIND = registry.register(registry.ControllerKind(
    "prop", "P", "proportional wheel-speed control", "ProportionalControl", PropSettings, proportional, cost=0.5,
    fmu_script=HERE / "proportional_fmu.py", bundle=(HERE / "proportional_controller.py",)))
