"""Analytic references and controller inputs shared by the controller tests."""
import numpy as np

from controllers.interface import NO_PLAN, PREVIEW, ControllerInputs
from wmr import robot
from wmr.params import RobotParams

P = RobotParams()
TS = 0.05


def circle_reference(t, v=0.3, rho=2.0, p=P, heading=0.3):
    """Reference (len(t), 7) for the axle midpoint A on a circle of radius rho (inf: a line)
    at speed v, starting at ``heading``: exact steady turning, so the torques are constant."""
    t = np.asarray(t, float)
    w = 0.0 if np.isinf(rho) else v / rho
    th = heading + w * t
    if np.isinf(rho):
        ax, ay = v * t * np.cos(heading), v * t * np.sin(heading)
    else:
        ax, ay = rho * np.sin(th), -rho * np.cos(th)
    wr, wl = robot.wheel_speeds(v, w, p)
    tr, tl = robot.torques_for(v, w, 0.0, 0.0, p)
    d = p.com_offset
    one = np.ones_like(t)
    return np.stack([ax + d * np.cos(th), ay + d * np.sin(th), th, wr * one, wl * one, tr * one, tl * one], axis=1)


def controller_inputs(t, x, ref_fn, nb_state=None, nb_ref=None, nb_t0=None, nb_plan=None, ts=TS):
    """ControllerInputs at time t with the reference preview sampled from ``ref_fn``."""
    m = 0 if nb_state is None else len(nb_state)
    return ControllerInputs(
        t=t, state=np.asarray(x, float), ref=ref_fn(t + ts * np.arange(PREVIEW)),
        nb_state=np.zeros((0, 5)) if nb_state is None else np.asarray(nb_state, float),
        nb_ref=np.zeros((0, 5)) if nb_ref is None else np.asarray(nb_ref, float),
        nb_plan_t0=np.full(m, NO_PLAN) if nb_t0 is None else np.asarray(nb_t0, float),
        nb_plan=np.zeros((m, PREVIEW, 5)) if nb_plan is None else np.asarray(nb_plan, float))
