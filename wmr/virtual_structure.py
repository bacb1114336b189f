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

    def sample(self, t) -> dict[str, np.ndarray]:
        """Arc length ``s`` with ``sd``, ``sdd`` (its first two time derivatives) and the
        path quantities of :meth:`GeometricPath.sample` at times ``t`` [s]: one
        evaluation of the time law and one of the path."""
        s, sd, sdd = self.law(t)
        return {**self.path.sample(s), "s": s, "sd": sd, "sdd": sdd}

    def pose(self, t) -> dict[str, np.ndarray]:
        """Virtual-centre ``x, y, phi, v, omega`` at times ``t`` [s]."""
        return centre_pose(self.sample(t))


def centre_pose(c: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Virtual-centre ``x, y, phi, v, omega`` from :meth:`CentreTrajectory.sample`."""
    sd = c["sd"]
    return {"x": c["x"], "y": c["y"], "phi": c["phi"], "v": sd, "omega": c["kappa"] * sd}


def slot_geometry(g: dict[str, np.ndarray], offset) -> dict[str, np.ndarray]:
    """Geometry of slots along the centre path, per unit centre arc length.

    ``offset`` is one offset (2,) or several (N, 2); the results have the
    shape of ``g``'s arrays, with a leading axis of length N for several.
    Returns position ``ax, ay`` of A [m], heading ``theta`` [rad], ``g`` = |p_A,s|,
    ``g_s``, ``theta_s`` [1/m], ``theta_ss`` [1/m^2].
    """
    off = np.asarray(offset, float)
    o = (off[..., 0] + 1j * off[..., 1]).reshape(off.shape[:-1] + (1,) * np.ndim(g["phi"]))
    e = np.exp(1j * g["phi"])
    k, dk, ddk = g["kappa"], g["dkappa"], g["ddkappa"]
    w = 1.0 + 1j * k * o
    ws = 1j * dk * o
    wss = 1j * ddk * o
    pa = g["x"] + 1j * g["y"] + e * o
    r1 = ws / w
    aw = np.abs(w)
    return {
        "ax": pa.real, "ay": pa.imag,
        "theta": g["phi"] + np.arctan2(w.imag, w.real),  # np.angle(w)
        "g": aw,
        "g_s": (ws * np.conj(w)).real / aw,
        "theta_s": k + r1.imag,
        "theta_ss": dk + (wss / w - r1 * r1).imag,
    }


def references(c: dict[str, np.ndarray], offsets, p: RobotParams) -> np.ndarray:
    """References from a centre sample :meth:`CentreTrajectory.sample`: for one
    offset (2,) an array (..., 7), for offsets (N, 2) an array (N, ..., 7); columns
    ``x, y, phi, wR, wL, tauR, tauL`` [m, m, rad, rad/s, rad/s, N.m, N.m]."""
    sd, sdd = c["sd"], c["sdd"]
    sg = slot_geometry(c, offsets)
    v = sg["g"] * sd
    om = sg["theta_s"] * sd
    vdot = sg["g_s"] * sd * sd + sg["g"] * sdd
    omdot = sg["theta_ss"] * sd * sd + sg["theta_s"] * sdd
    wr, wl = robot.wheel_speeds(v, om, p)
    tr, tl = robot.torques_for(v, om, vdot, omdot, p)
    th = sg["theta"]
    out = np.empty(th.shape + (7,))
    out[..., 0], out[..., 1] = _com(sg, p)
    out[..., 2] = th
    out[..., 3], out[..., 4], out[..., 5], out[..., 6] = wr, wl, tr, tl
    return out


def _com(sg: dict[str, np.ndarray], p: RobotParams) -> tuple[np.ndarray, np.ndarray]:
    """The reference centre of mass (x, y) [m] from :func:`slot_geometry`: ``com_offset`` ahead of the slot."""
    th, d = sg["theta"], p.com_offset
    return sg["ax"] + d * np.cos(th), sg["ay"] + d * np.sin(th)


def reference_positions(c: dict[str, np.ndarray], offsets, p: RobotParams) -> np.ndarray:
    """The first two columns of :func:`references` (the centres of mass x, y [m]), alone: (N, ..., 2) for
    offsets (N, 2); what a clearance check needs, without the wheel speeds and torques."""
    x, y = _com(slot_geometry(c, offsets), p)
    return np.stack([x, y], axis=-1)


def robot_references(traj: CentreTrajectory, offsets, p: RobotParams, t) -> np.ndarray:
    """References of robots with offsets (N, 2) at times ``t``: array (N, ..., 7), row i
    equal to :func:`robot_reference` of offset i, from one time-law and one path evaluation."""
    return references(traj.sample(np.asarray(t, float)), np.asarray(offsets, float).reshape(-1, 2), p)


def robot_reference(traj: CentreTrajectory, offset, p: RobotParams, t) -> np.ndarray:
    """Reference of one robot at times ``t``: array (..., 7) with columns
    ``x, y, phi, wR, wL, tauR, tauL`` [m, m, rad, rad/s, rad/s, N.m, N.m]."""
    return references(traj.sample(np.asarray(t, float)), np.asarray(offset, float).reshape(2), p)
