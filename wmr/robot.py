"""Dynamics of one differential-drive robot, eq. 34 of the paper.

State ``x = [X, Y, phi, wR, wL]``: position of the centre of mass C [m, m],
heading [rad], right and left wheel speeds [rad/s].  Input
``u = [tauR, tauL]``: wheel torques [N.m].  The centre of mass lies a
distance ``d = com_offset`` ahead of the wheel-axle midpoint A.

All functions accept a single state of shape ``(5,)`` or a batch of shape
``(..., 5)`` (inputs ``(..., 2)``), and return arrays of matching shape.
"""
from __future__ import annotations

import math

import numpy as np

from .params import RobotParams

NX = 5  #: number of states
NU = 2  #: number of inputs
STATE_NAMES = ("x", "y", "phi", "wR", "wL")
STATE_UNITS = ("m", "m", "rad", "rad/s", "rad/s")
INPUT_NAMES = ("tauR", "tauL")

#: largest RK4 sub-step [s]; keeps the integration error per 0.05 s
#: communication step below 1e-9 for every state the torque limits allow.
MAX_SUBSTEP = 0.0025


def body_velocity(x: np.ndarray, p: RobotParams) -> tuple[np.ndarray, np.ndarray]:
    """Linear speed v of A [m/s] and yaw rate omega [rad/s] from the wheel speeds."""
    x = np.asarray(x, dtype=float)
    r, b = p.wheel_radius, p.half_track
    wr, wl = x[..., 3], x[..., 4]
    return r * (wr + wl) / 2.0, r * (wr - wl) / (2.0 * b)


def wheel_speeds(v, omega, p: RobotParams) -> tuple[np.ndarray, np.ndarray]:
    """Wheel speeds (wR, wL) [rad/s] for a body velocity (v [m/s], omega [rad/s])."""
    r, b = p.wheel_radius, p.half_track
    return (np.asarray(v) + b * np.asarray(omega)) / r, (np.asarray(v) - b * np.asarray(omega)) / r


def _alpha_beta(p: RobotParams) -> tuple[float, float]:
    m, b, d, inertia = p.mass, p.half_track, p.com_offset, p.inertia
    return b * b * m - inertia - d * d * m, inertia + b * b * m + d * d * m


def dynamics(x: np.ndarray, u: np.ndarray, p: RobotParams) -> np.ndarray:
    """Right-hand side ``x' = f(x) + G u`` of eq. 34.

    Parameters
    ----------
    x : array (..., 5)
        State [m, m, rad, rad/s, rad/s].
    u : array (..., 2)
        Wheel torques [N.m] (include any disturbance torque here).
    p : RobotParams

    Returns
    -------
    xdot : array (..., 5)
        [m/s, m/s, rad/s, rad/s^2, rad/s^2].
    """
    x = np.asarray(x, dtype=float)
    u = np.asarray(u, dtype=float)
    d, c = p.com_offset, p.c
    alpha, beta = _alpha_beta(p)
    phi, wr, wl = x[..., 2], x[..., 3], x[..., 4]
    v, om = body_velocity(x, p)
    cphi, sphi = np.cos(phi), np.sin(phi)
    out = np.empty(np.broadcast_shapes(x.shape, u.shape[:-1] + (NX,)))
    out[..., 0] = v * cphi - d * om * sphi
    out[..., 1] = v * sphi + d * om * cphi
    out[..., 2] = om
    out[..., 3] = -(d / c) * om * (alpha * wr + beta * wl) + p.c1 * u[..., 0] + p.c2 * u[..., 1]
    out[..., 4] = (d / c) * om * (beta * wr + alpha * wl) + p.c2 * u[..., 0] + p.c1 * u[..., 1]
    return out


def input_matrix(p: RobotParams) -> np.ndarray:
    """G of eq. 34 (constant), shape (5, 2) [rad/s^2/(N.m)]."""
    g = np.zeros((NX, NU))
    g[3] = (p.c1, p.c2)
    g[4] = (p.c2, p.c1)
    return g


def jacobian(x: np.ndarray, u: np.ndarray, p: RobotParams) -> tuple[np.ndarray, np.ndarray]:
    """Exact Jacobians ``A = df/dx`` (..., 5, 5) and ``B = df/du`` (..., 5, 2) of eq. 34.

    Unlike the paper's eq. 38 this keeps sin(phi) and cos(phi) exact.
    """
    x = np.asarray(x, dtype=float)
    u = np.asarray(u, dtype=float)
    r, b, d, c = p.wheel_radius, p.half_track, p.com_offset, p.c
    alpha, beta = _alpha_beta(p)
    phi, wr, wl = x[..., 2], x[..., 3], x[..., 4]
    v, om = body_velocity(x, p)
    cphi, sphi = np.cos(phi), np.sin(phi)
    k = r / (2.0 * b)  # d omega / d wR = - d omega / d wL
    shape = np.broadcast_shapes(x.shape[:-1], u.shape[:-1])
    a = np.zeros(shape + (NX, NX))
    a[..., 0, 2] = -v * sphi - d * om * cphi
    a[..., 0, 3] = 0.5 * r * cphi - d * k * sphi
    a[..., 0, 4] = 0.5 * r * cphi + d * k * sphi
    a[..., 1, 2] = v * cphi - d * om * sphi
    a[..., 1, 3] = 0.5 * r * sphi + d * k * cphi
    a[..., 1, 4] = 0.5 * r * sphi - d * k * cphi
    a[..., 2, 3] = k
    a[..., 2, 4] = -k
    s4 = alpha * wr + beta * wl
    s5 = beta * wr + alpha * wl
    a[..., 3, 3] = -(d / c) * (k * s4 + om * alpha)
    a[..., 3, 4] = -(d / c) * (-k * s4 + om * beta)
    a[..., 4, 3] = (d / c) * (k * s5 + om * beta)
    a[..., 4, 4] = (d / c) * (-k * s5 + om * alpha)
    bm = np.broadcast_to(input_matrix(p), shape + (NX, NU)).copy()
    return a, bm


def rk4_step(x: np.ndarray, u: np.ndarray, h: float, p: RobotParams) -> np.ndarray:
    """One classical Runge-Kutta step of length ``h`` [s] with ``u`` held constant."""
    k1 = dynamics(x, u, p)
    k2 = dynamics(x + 0.5 * h * k1, u, p)
    k3 = dynamics(x + 0.5 * h * k2, u, p)
    k4 = dynamics(x + h * k3, u, p)
    return x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


def substeps_for(dt: float, max_substep: float = MAX_SUBSTEP) -> int:
    """Number of RK4 sub-steps used to integrate over ``dt``."""
    return max(1, int(math.ceil(dt / max_substep - 1e-9)))


def step(x: np.ndarray, u: np.ndarray, dt: float, p: RobotParams,
         substeps: int | None = None) -> np.ndarray:
    """Integrate eq. 34 over ``dt`` [s] with the torques ``u`` held (zero-order hold).

    Uses ``substeps`` RK4 sub-steps (default :func:`substeps_for`), which agrees
    with a tight adaptive reference to better than 1e-9 on 0.05 s steps.
    """
    if not dt > 0:
        raise ValueError(f"step size must be > 0, got {dt!r}")
    n = substeps_for(dt) if substeps is None else int(substeps)
    h = dt / n
    x = np.asarray(x, dtype=float)
    u = np.asarray(u, dtype=float)
    if x.shape == (NX,) and u.shape == (NU,):
        return np.array(_step_scalar(tuple(x.tolist()), float(u[0]), float(u[1]), h, n, p))
    for _ in range(n):
        x = rk4_step(x, u, h, p)
    return x


def _step_scalar(x, tr, tl, h, n, p):
    """Float-only RK4 for one robot: same formulas as :func:`dynamics`, ~10x faster."""
    r, b, d, c = p.wheel_radius, p.half_track, p.com_offset, p.c
    alpha, beta = _alpha_beta(p)
    k = d / c
    g4 = p.c1 * tr + p.c2 * tl
    g5 = p.c2 * tr + p.c1 * tl
    cos, sin = math.cos, math.sin

    def f(phi, wr, wl):
        v = r * (wr + wl) * 0.5
        om = r * (wr - wl) / (2.0 * b)
        cp, sp = cos(phi), sin(phi)
        return (v * cp - d * om * sp, v * sp + d * om * cp, om,
                -k * om * (alpha * wr + beta * wl) + g4,
                k * om * (beta * wr + alpha * wl) + g5)

    X, Y, phi, wr, wl = x
    for _ in range(n):
        a = f(phi, wr, wl)
        bb = f(phi + 0.5 * h * a[2], wr + 0.5 * h * a[3], wl + 0.5 * h * a[4])
        cc = f(phi + 0.5 * h * bb[2], wr + 0.5 * h * bb[3], wl + 0.5 * h * bb[4])
        dd = f(phi + h * cc[2], wr + h * cc[3], wl + h * cc[4])
        s = h / 6.0
        X += s * (a[0] + 2 * bb[0] + 2 * cc[0] + dd[0])
        Y += s * (a[1] + 2 * bb[1] + 2 * cc[1] + dd[1])
        phi += s * (a[2] + 2 * bb[2] + 2 * cc[2] + dd[2])
        wr += s * (a[3] + 2 * bb[3] + 2 * cc[3] + dd[3])
        wl += s * (a[4] + 2 * bb[4] + 2 * cc[4] + dd[4])
    return X, Y, phi, wr, wl


def point_a(x: np.ndarray, p: RobotParams) -> np.ndarray:
    """Position of the axle midpoint A, shape (..., 2) [m]."""
    x = np.asarray(x, dtype=float)
    d = p.com_offset
    return np.stack([x[..., 0] - d * np.cos(x[..., 2]), x[..., 1] - d * np.sin(x[..., 2])], axis=-1)


def kinetic_energy(x: np.ndarray, p: RobotParams) -> np.ndarray:
    """Kinetic energy 1/2 m |v_C|^2 + 1/2 I omega^2 [J] (eq. 19)."""
    xd = dynamics(x, np.zeros(np.shape(x)[:-1] + (NU,)), p)
    return 0.5 * p.mass * (xd[..., 0] ** 2 + xd[..., 1] ** 2) + 0.5 * p.inertia * xd[..., 2] ** 2


def torques_for(v, omega, vdot, omegadot, p: RobotParams) -> tuple[np.ndarray, np.ndarray]:
    """Wheel torques that produce body accelerations (vdot, omegadot) at (v, omega).

    Inverse of the Newton-Euler form of eq. 34:
    ``vdot = d omega^2 + (tauR + tauL)/(m r)``,
    ``omegadot = (b (tauR - tauL)/r - m d v omega) / (I + m d^2)``.
    """
    m, r, b, d, inertia = p.mass, p.wheel_radius, p.half_track, p.com_offset, p.inertia
    s = m * r * (np.asarray(vdot) - d * np.asarray(omega) ** 2)
    dif = r * ((inertia + m * d * d) * np.asarray(omegadot) + m * d * np.asarray(v) * np.asarray(omega)) / b
    return 0.5 * (s + dif), 0.5 * (s - dif)
