"""Virtual structure (eq. 42): each robot's reference from the virtual centre.

Robot ``i`` keeps the offset ``o_i = (x_i, y_i)`` (Table 2) in the virtual
centre's frame.  Its *axle midpoint* A follows the slot
``p_Ai = p_vc + Rot(phi_vc) o_i``; its heading is the slot path's tangent, so
the reference respects the rolling constraint, and its centre of mass C (the
state of eq. 34) is ``p_Ai + d (cos theta_i, sin theta_i)``.  The whole
reference state and the feedforward torques then follow from the path by
differential flatness (the slot position is a flat output of the robot):

``v = |p_A'|``, ``omega = theta'``, wheel speeds from (v, omega), torques from
(v, omega, v', omega') with :func:`wmr.robot.torques_for`.

With complex numbers ``o = o_x + i o_y`` and ``w = 1 + i kappa o``, the slot's
derivative along the centre's arc length is ``e^{i phi} w``, so
``theta = phi + arg w``, ``|p_A,s| = |w|`` and their derivatives need only
``kappa, kappa', kappa''`` of the centre path.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import robot
from .params import RobotParams
from .path import GeometricPath, TimeLaw


@dataclass(frozen=True)
class CentreTrajectory:
    """The virtual centre's path with its timing."""

    path: GeometricPath
    law: TimeLaw

    @property
    def arrival_time(self) -> float:
        return self.law.duration

    def pose(self, t) -> dict[str, np.ndarray]:
        """Virtual-centre ``x, y, phi, v, omega`` at times ``t`` [s]."""
        s, sd, _ = self.law(t)
        g = self.path.sample(s)
        return {"x": g["x"], "y": g["y"], "phi": g["phi"], "v": sd, "omega": g["kappa"] * sd}


def slot_geometry(g: dict[str, np.ndarray], offset) -> dict[str, np.ndarray]:
    """Geometry of one slot along the centre path, per unit centre arc length.

    Returns position ``ax, ay`` of A [m], heading ``theta`` [rad], ``g`` = |p_A,s|,
    ``g_s``, ``theta_s`` [1/m], ``theta_ss`` [1/m^2].
    """
    o = complex(offset[0], offset[1])
    e = np.exp(1j * g["phi"])
    k, dk, ddk = g["kappa"], g["dkappa"], g["ddkappa"]
    w = 1.0 + 1j * k * o
    ws = 1j * dk * o
    wss = 1j * ddk * o
    pa = g["x"] + 1j * g["y"] + e * o
    r1 = ws / w
    return {
        "ax": pa.real, "ay": pa.imag,
        "theta": g["phi"] + np.angle(w),
        "g": np.abs(w),
        "g_s": (ws * np.conj(w)).real / np.abs(w),
        "theta_s": k + r1.imag,
        "theta_ss": dk + (wss / w - r1 * r1).imag,
    }


def robot_reference(traj: CentreTrajectory, offset, p: RobotParams, t) -> np.ndarray:
    """Reference of one robot at times ``t``: array (..., 7) with columns
    ``x, y, phi, wR, wL, tauR, tauL`` [m, m, rad, rad/s, rad/s, N.m, N.m]."""
    t = np.asarray(t, float)
    s, sd, sdd = traj.law(t)
    sg = slot_geometry(traj.path.sample(s), offset)
    v = sg["g"] * sd
    om = sg["theta_s"] * sd
    vdot = sg["g_s"] * sd * sd + sg["g"] * sdd
    omdot = sg["theta_ss"] * sd * sd + sg["theta_s"] * sdd
    wr, wl = robot.wheel_speeds(v, om, p)
    tr, tl = robot.torques_for(v, om, vdot, omdot, p)
    th = sg["theta"]
    d = p.com_offset
    return np.stack([sg["ax"] + d * np.cos(th), sg["ay"] + d * np.sin(th), th, wr, wl, tr, tl], axis=-1)

