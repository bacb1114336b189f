"""Dynamics of one differential-drive robot, eq. 34 of the paper.

State ``x = [X, Y, phi, wR, wL]``: position of the centre of mass C [m, m],
heading [rad], right and left wheel speeds [rad/s].  Input
``u = [tauR, tauL]``: wheel torques [N.m].  The centre of mass lies a
distance ``d = com_offset`` ahead of the wheel-axle midpoint A.

All functions accept a single state of shape ``(5,)`` or a batch of shape
``(..., 5)`` (inputs ``(..., 2)``), and return arrays of matching shape.
"""
from __future__ import annotations

import functools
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


class ModelConstants:
    """Constant matrices of eq. 34 arranged for :func:`rhs_and_jacobian` (see :func:`model_constants`)."""

    def __init__(self, p: RobotParams):
        r, b, d, c = p.wheel_radius, p.half_track, p.com_offset, p.c
        alpha, beta = _alpha_beta(p)
        k = r / (2.0 * b)
        self.params = p
        #: omega = W @ kv
        self.kv = np.array([k, -k])
        #: complex velocity of C per wheel speed: xdot + i ydot = exp(i phi) (W @ tc)
        self.tc = np.array([0.5 * r + 1j * d * k, 0.5 * r - 1j * d * k])
        #: H = W @ mh = [-(d/c) (alpha wR + beta wL), (d/c) (beta wR + alpha wL)]
        self.mh = (d / c) * np.array([[-alpha, beta], [-beta, alpha]])
        self.mh_t = self.mh.T.copy()
        #: wheel accelerations per torque (rows wR, wL of G)
        self.g2_t = input_matrix(p)[3:5].T.copy()
        #: d xdot / d u for z = (phi, wR, wL, tauR, tauL): G in the u columns
        gz = np.zeros((NX, 5))
        gz[3:5, 3:5] = input_matrix(p)[3:5]
        self.gz = gz


def rhs_and_jacobian(x: np.ndarray, u: np.ndarray, mc: ModelConstants, jacobian: bool = True):
    """Eq. 34 right-hand side and its Jacobian w.r.t. (phi, wR, wL), batched.

    The one vectorised implementation of eq. 34: :func:`dynamics` and
    :func:`jacobian` are views of it, and the NMPC's RK4 sensitivities use it
    directly (the trigonometric and wheel-speed terms are shared).

    Parameters
    ----------
    x : (N, 5) array  states [m, m, rad, rad/s, rad/s]
    u : (N, 2) array  torques [N.m]
    mc : ModelConstants

    Returns
    -------
    f : (N, 5) array  ``x'`` (equal to :func:`wmr.robot.dynamics`)
    j3 : (N, 5, 3) array or None  ``d x' / d(phi, wR, wL)`` (columns 2..4 of
        :func:`jacobian`; its columns 0, 1 are zero); None if ``jacobian`` is false
    """
    n = x.shape[0]
    w = x[:, 3:5]
    e = np.exp(1j * x[:, 2])
    ew = e[:, None] * mc.tc  # (N, 2): d(xdot + i ydot)/d(wR, wL)
    v01 = e * (w @ mc.tc)  # xdot + i ydot
    om = w @ mc.kv
    h = w @ mc.mh
    f = np.empty((n, NX))
    f[:, 0:2] = v01.view(np.float64).reshape(n, 2)
    f[:, 2] = om
    f[:, 3:5] = om[:, None] * h + u @ mc.g2_t
    if not jacobian:
        return f, None
    j3 = np.zeros((n, NX, 3))
    j3[:, 0:2, 0] = (1j * v01).view(np.float64).reshape(n, 2)  # (-ydot, xdot)
    j3[:, 0:2, 1:3] = ew.view(np.float64).reshape(n, 2, 2).transpose(0, 2, 1)
    j3[:, 2, 1:3] = mc.kv
    j3[:, 3:5, 1:3] = h[:, :, None] * mc.kv + om[:, None, None] * mc.mh_t
    return f, j3


@functools.lru_cache(maxsize=32)
def model_constants(p: RobotParams) -> ModelConstants:
    """:class:`ModelConstants` of ``p`` (cached: RobotParams is frozen)."""
    return ModelConstants(p)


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
    x, u, shape = _flatten(x, u)
    f, _ = rhs_and_jacobian(x, u, model_constants(p), jacobian=False)
    return f.reshape(shape + (NX,))


def _flatten(x, u):
    x = np.asarray(x, dtype=float)
    u = np.asarray(u, dtype=float)
    shape = np.broadcast_shapes(x.shape[:-1], u.shape[:-1])
    return (np.broadcast_to(x, shape + (NX,)).reshape(-1, NX),
            np.broadcast_to(u, shape + (NU,)).reshape(-1, NU), shape)


def input_matrix(p: RobotParams) -> np.ndarray:
    """G of eq. 34 (constant), shape (5, 2) [rad/s^2/(N.m)]."""
    g = np.zeros((NX, NU))
    g[3] = (p.c1, p.c2)
    g[4] = (p.c2, p.c1)
    return g


def jacobian(x: np.ndarray, u: np.ndarray, p: RobotParams) -> tuple[np.ndarray, np.ndarray]:
    """Exact Jacobians ``A = df/dx`` (..., 5, 5) and ``B = df/du`` (..., 5, 2) of eq. 34.

    Unlike the paper's eq. 38 this keeps sin(phi) and cos(phi) exact.  The
    dynamics do not depend on the position, so columns 0 and 1 of A are zero.
    """
    x, u, shape = _flatten(x, u)
    _, j3 = rhs_and_jacobian(x, u, model_constants(p))
    a = np.zeros((len(x), NX, NX))
    a[:, :, 2:5] = j3
    bm = np.broadcast_to(input_matrix(p), shape + (NX, NU)).copy()
    return a.reshape(shape + (NX, NX)), bm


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
    if x.shape == (NX,) and u.shape == (NU,):  # one robot: the float path (same RK4 to rounding)
        return np.array(scalar_model(p).step(tuple(x.tolist()), float(u[0]), float(u[1]), dt, n))
    for _ in range(n):
        x = rk4_step(x, u, h, p)
    return x


class ScalarModel:
    """Eq. 34 for ONE robot in Python floats (no NumPy): the fast path of a controller's
    own prediction, where NumPy's per-call overhead on 5-vectors would dominate.

    Written in the body velocities of the axle midpoint A, ``v = r (wR + wL) / 2``
    and ``omega = r (wR - wL) / (2 b)`` (:func:`body_velocity`), in which eq. 34
    is the Newton-Euler form that :func:`torques_for` inverts::

        v'     = d omega^2 + (tauR + tauL) / (m r)
        omega' = (b (tauR - tauL) / r - m d v omega) / (I + m d^2)
        X' + i Y' = exp(i phi) (v + i d omega),   phi' = omega

    ``(v, omega)`` is a linear change of the wheel speeds, so RK4 in these
    coordinates is RK4 of eq. 34 up to rounding.  Every method agrees with
    :func:`dynamics`, :func:`jacobian` and :func:`step` to 1e-12
    (``tests/test_robot_model.py``).  Get one with :func:`scalar_model`.

    The point C (the state's ``X, Y``) is the output a feedback-linearising
    controller tracks: :meth:`c_motion` gives its velocity and acceleration,
    :meth:`c_output_terms` the acceleration's drift and its torque sensitivity.
    """

    __slots__ = ("params", "r", "b", "d", "kv", "kw", "mr", "rj", "kappa", "one_m_dkappa", "_step_k")

    def __init__(self, p: RobotParams):
        m, r, b, d, inertia = p.mass, p.wheel_radius, p.half_track, p.com_offset, p.inertia
        j = inertia + m * d * d
        self.params = p
        self.r, self.b, self.d = r, b, d
        self.kv = 0.5 * r  #: v per (wR + wL)
        self.kw = r / (2.0 * b)  #: omega per (wR - wL)
        self.mr = m * r  #: v' per (tauR + tauL) is 1 / mr
        self.rj = r * j / b  #: omega' per (tauR - tauL) is 1 / rj
        self.kappa = m * d / j  #: omega' = ... - kappa v omega
        self.one_m_dkappa = 1.0 - d * self.kappa  #: I / (I + m d^2)
        self._step_k = (self.kv, self.kw, self.mr, self.rj, d, self.kappa, b, r)

    def rhs(self, phi: float, wr: float, wl: float, tr: float, tl: float) -> tuple:
        """``x'`` of eq. 34 (5 floats, as :func:`dynamics`); X and Y do not enter."""
        b, r, d = self.b, self.r, self.d
        v = self.kv * (wr + wl)
        om = self.kw * (wr - wl)
        vd = d * om * om + (tr + tl) / self.mr
        omd = (tr - tl) / self.rj - self.kappa * v * om
        c, s = math.cos(phi), math.sin(phi)
        q = d * om
        return v * c - q * s, v * s + q * c, om, (vd + b * omd) / r, (vd - b * omd) / r

    def wheel_drift(self, wr: float, wl: float) -> tuple[float, float]:
        """Wheel accelerations (wR', wL') at zero torque [rad/s^2] (rows 3, 4 of :func:`dynamics`)."""
        v = self.kv * (wr + wl)
        om = self.kw * (wr - wl)
        vd = self.d * om * om
        bomd = -self.b * self.kappa * v * om
        return (vd + bomd) / self.r, (vd - bomd) / self.r

    def step(self, x, tr: float, tl: float, dt: float, substeps: int) -> tuple:
        """:func:`step` for one state ``x`` (5 floats): ``substeps`` RK4 sub-steps over
        ``dt`` [s] with the torques held; returns 5 floats."""
        kv, kw, mr, rj, d, kappa, b, r = self._step_k
        cos, sin = math.cos, math.sin
        X, Y, phi, wr, wl = x
        n = int(substeps)
        h = dt / n
        hh = 0.5 * h
        s6 = h / 6.0
        gv = (tr + tl) / mr
        go = (tr - tl) / rj
        v = kv * (wr + wl)
        om = kw * (wr - wl)
        for _ in range(n):
            # stages k1..k4 of (v, omega); phi's stages are the omegas; C's velocity per stage
            v1 = d * om * om + gv
            o1 = go - kappa * v * om
            c, s = cos(phi), sin(phi)
            q = d * om
            x1, y1 = v * c - q * s, v * s + q * c
            va, oa = v + hh * v1, om + hh * o1
            v2 = d * oa * oa + gv
            o2 = go - kappa * va * oa
            p = phi + hh * om
            c, s = cos(p), sin(p)
            q = d * oa
            x2, y2 = va * c - q * s, va * s + q * c
            vb, ob = v + hh * v2, om + hh * o2
            v3 = d * ob * ob + gv
            o3 = go - kappa * vb * ob
            p = phi + hh * oa
            c, s = cos(p), sin(p)
            q = d * ob
            x3, y3 = vb * c - q * s, vb * s + q * c
            vc, oc = v + h * v3, om + h * o3
            v4 = d * oc * oc + gv
            o4 = go - kappa * vc * oc
            p = phi + h * ob
            c, s = cos(p), sin(p)
            q = d * oc
            x4, y4 = vc * c - q * s, vc * s + q * c
            X += s6 * (x1 + 2.0 * (x2 + x3) + x4)
            Y += s6 * (y1 + 2.0 * (y2 + y3) + y4)
            phi += s6 * (om + 2.0 * (oa + ob) + oc)
            v += s6 * (v1 + 2.0 * (v2 + v3) + v4)
            om += s6 * (o1 + 2.0 * (o2 + o3) + o4)
        bo = b * om
        return X, Y, phi, (v + bo) / r, (v - bo) / r

    def c_velocity(self, phi: float, wr: float, wl: float) -> tuple[float, float]:
        """Velocity (X', Y') of C [m/s] (rows 0, 1 of :func:`dynamics`)."""
        v = self.kv * (wr + wl)
        q = self.d * self.kw * (wr - wl)
        c, s = math.cos(phi), math.sin(phi)
        return v * c - q * s, v * s + q * c

    def c_motion(self, phi: float, wr: float, wl: float, tr: float, tl: float) -> tuple:
        """Velocity (X', Y') [m/s] and acceleration (X'', Y'') [m/s^2] of C under the torques
        (tauR, tauL): ``p'' = J_p(x) x'`` with ``J_p`` rows 0, 1 of :func:`jacobian`.

        With ``z = X + i Y``: ``z'' = exp(i phi) [(tauR + tauL)/(m r)
        + i (v omega I/(I + m d^2) + d b (tauR - tauL)/(r (I + m d^2)))]``
        (the ``d omega^2`` terms cancel)."""
        d = self.d
        v = self.kv * (wr + wl)
        om = self.kw * (wr - wl)
        c, s = math.cos(phi), math.sin(phi)
        q = d * om
        pa = (tr + tl) / self.mr
        qa = self.one_m_dkappa * v * om + d * (tr - tl) / self.rj
        return v * c - q * s, v * s + q * c, pa * c - qa * s, pa * s + qa * c

    def c_output_terms(self, phi: float, wr: float, wl: float) -> tuple:
        """Velocity ``p' = (X', Y')`` of C, drift ``a = (aX, aY)`` and torque sensitivity
        ``B = (B11, B12, B21, B22)`` (row-major) such that ``p'' = a + B (tauR, tauL)``:
        :meth:`c_motion` at zero torque, and rows 0, 1 of :func:`jacobian`'s A, wheel
        columns, times G's wheel rows.  ``det B = -2 d / (m r rj)`` vanishes iff d = 0.
        Returns the 8 floats ``(X', Y', aX, aY, B11, B12, B21, B22)``."""
        d = self.d
        v = self.kv * (wr + wl)
        om = self.kw * (wr - wl)
        c, s = math.cos(phi), math.sin(phi)
        q = d * om
        qa = self.one_m_dkappa * v * om
        pb = 1.0 / self.mr
        qb = d / self.rj
        return (v * c - q * s, v * s + q * c, -qa * s, qa * c,
                pb * c - qb * s, pb * c + qb * s, pb * s + qb * c, pb * s - qb * c)


@functools.lru_cache(maxsize=32)
def scalar_model(p: RobotParams) -> ScalarModel:
    """:class:`ScalarModel` of ``p`` (cached: RobotParams is frozen)."""
    return ScalarModel(p)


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
