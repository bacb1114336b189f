"""Dynamics of one differential-drive robot, eq. 34 of the paper.

State ``x = [X, Y, phi, wR, wL]``: position of the centre of mass C [m, m],
heading [rad], right and left wheel speeds [rad/s].  Input
``u = [tauR, tauL]``: wheel torques [N.m].  The centre of mass lies a
distance ``d = com_offset`` ahead of the wheel-axle midpoint A.

The model is written once, :func:`eq34`, as a function of the state, the
input and the parameters over a math namespace (``math`` for floats, ``numpy``
for arrays, ``casadi`` for symbols).  Every other evaluation is derived from
it: :func:`dynamics` evaluates it on NumPy arrays, :func:`jacobian`
differentiates it by the complex step (exact to rounding), :mod:`controllers`
discretise it and :mod:`controllers.nmpc_codegen` generates C from it.
:class:`ScalarModel` keeps a few fused float forms for speed, tested equal to
:func:`eq34` to 1e-12 (``tests/test_robot_model.py``).

The NumPy functions accept a single state of shape ``(5,)`` or a batch of
shape ``(..., 5)`` (inputs ``(..., 2)``), and return arrays of matching shape.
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
#: the physical parameters eq. 34 depends on, in the order :func:`eq34` takes them
MODEL_PARAMETERS = ("mass", "inertia", "half_track", "wheel_radius", "com_offset")

#: largest RK4 sub-step [s]; keeps the integration error per 0.05 s
#: communication step below 1e-9 for every state the torque limits allow.
MAX_SUBSTEP = 0.0025
#: imaginary step of the complex-step derivative (:func:`jacobian`): far below rounding
COMPLEX_STEP = 1e-30


def eq34(x, u, k, m=math) -> tuple:
    """Right-hand side ``x'`` of eq. 34: the one definition of the robot model.

    Written in the body velocities of the axle midpoint A,
    ``v = r (wR + wL) / 2`` and ``omega = r (wR - wL) / (2 b)``, where eq. 34 is
    the Newton-Euler form (docs/NOTES: equal to the paper's state-space form)::

        v'     = d omega^2 + (tauR + tauL) / (m r)
        omega' = (b (tauR - tauL) / r - m d v omega) / (I + m d^2)
        X' + i Y' = exp(i phi) (v + i d omega),   phi' = omega,
        wR' = (v' + b omega') / r,   wL' = (v' - b omega') / r

    Only ``+ - * /`` and ``m.sin``, ``m.cos`` are used, so any arithmetic with
    such a namespace evaluates it: floats (``math``), NumPy arrays of any one
    broadcastable shape (``numpy``, complex too), CasADi symbols (``casadi``).

    Parameters
    ----------
    x : sequence of 5  ``(X, Y, phi, wR, wL)`` [m, m, rad, rad/s, rad/s] (X, Y do not enter)
    u : sequence of 2  ``(tauR, tauL)`` [N.m]
    k : sequence of 5  ``(mass, inertia, half_track, wheel_radius, com_offset)``
        [kg, kg.m^2, m, m, m] (:data:`MODEL_PARAMETERS`, :func:`model_parameters`)
    m : namespace with ``sin`` and ``cos`` for the numbers in x, u and k

    Returns
    -------
    tuple of 5  ``(X', Y', phi', wR', wL')`` [m/s, m/s, rad/s, rad/s^2, rad/s^2]
    """
    _, _, phi, wr, wl = x
    tr, tl = u
    mass, inertia, b, r, d = k
    v = 0.5 * r * (wr + wl)
    om = r * (wr - wl) / (2.0 * b)
    vd = d * om * om + (tr + tl) / (mass * r)
    omd = (b * (tr - tl) / r - mass * d * v * om) / (inertia + mass * d * d)
    c, s = m.cos(phi), m.sin(phi)
    q = d * om
    return v * c - q * s, v * s + q * c, om, (vd + b * omd) / r, (vd - b * omd) / r


def model_parameters(p: RobotParams) -> tuple[float, ...]:
    """The argument ``k`` of :func:`eq34` for ``p`` (floats, :data:`MODEL_PARAMETERS`)."""
    return tuple(float(getattr(p, name)) for name in MODEL_PARAMETERS)


def body_velocity(x: np.ndarray, p: RobotParams) -> tuple[np.ndarray, np.ndarray]:
    """Linear speed v of A [m/s] and yaw rate omega [rad/s] from the wheel speeds."""
    x = np.asarray(x, dtype=float)
    return wheel_body_velocity(x[..., 3], x[..., 4], p.wheel_radius, p.half_track)


def wheel_body_velocity(wr, wl, r, b) -> tuple:
    """:func:`body_velocity` from the wheel speeds ``wr``, ``wl`` [rad/s], the wheel radius ``r``
    and the half track ``b`` [m]: ``+ - * /`` only, so floats, arrays or CasADi symbols
    (the generated plant's, :mod:`wmr.codegen`)."""
    return r * (wr + wl) / 2.0, r * (wr - wl) / (2.0 * b)


def wheel_speeds(v, omega, p: RobotParams) -> tuple[np.ndarray, np.ndarray]:
    """Wheel speeds (wR, wL) [rad/s] for a body velocity (v [m/s], omega [rad/s])."""
    r, b = p.wheel_radius, p.half_track
    return (np.asarray(v) + b * np.asarray(omega)) / r, (np.asarray(v) - b * np.asarray(omega)) / r


def _alpha_beta(p: RobotParams) -> tuple[float, float]:
    m, b, d, inertia = p.mass, p.half_track, p.com_offset, p.inertia
    return b * b * m - inertia - d * d * m, inertia + b * b * m + d * d * m


class ModelConstants:
    """The constants of eq. 34 in the paper's wheel-speed form (``x' = f(x) + G u``), as
    matrices: what the independent IPOPT reference (``orchestrator/bench_ipopt.py``) reads
    its numbers from.  Get one with :func:`model_constants`."""

    def __init__(self, p: RobotParams):
        r, b, d, c = p.wheel_radius, p.half_track, p.com_offset, p.c
        alpha, beta = _alpha_beta(p)
        k = r / (2.0 * b)
        self.params = p
        #: omega = W @ kv
        self.kv = np.array([k, -k])
        #: complex velocity of C per wheel speed: xdot + i ydot = exp(i phi) (W @ tc)
        self.tc = np.array([0.5 * r + 1j * d * k, 0.5 * r - 1j * d * k])
        #: wheel accelerations at zero torque: omega * (W @ mh),
        #: mh = (d/c) [[-alpha, beta], [-beta, alpha]]
        self.mh = (d / c) * np.array([[-alpha, beta], [-beta, alpha]])
        #: wheel accelerations per torque (rows wR, wL of G)
        self.g2_t = input_matrix(p)[3:5].T.copy()


@functools.lru_cache(maxsize=32)
def model_constants(p: RobotParams) -> ModelConstants:
    """:class:`ModelConstants` of ``p`` (cached: RobotParams is frozen)."""
    return ModelConstants(p)


def dynamics(x: np.ndarray, u: np.ndarray, p: RobotParams) -> np.ndarray:
    """Right-hand side ``x' = f(x) + G u`` of eq. 34 (:func:`eq34` on NumPy arrays).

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
    shape = np.broadcast_shapes(x.shape[:-1], u.shape[:-1])
    f = eq34(np.moveaxis(x, -1, 0), np.moveaxis(u, -1, 0), model_parameters(p), np)
    return np.stack([np.broadcast_to(c, shape) for c in f], axis=-1)


def input_matrix(p: RobotParams) -> np.ndarray:
    """G of eq. 34 (constant), shape (5, 2) [rad/s^2/(N.m)]."""
    g = np.zeros((NX, NU))
    g[3] = (p.c1, p.c2)
    g[4] = (p.c2, p.c1)
    return g


def jacobian(x: np.ndarray, u: np.ndarray, p: RobotParams) -> tuple[np.ndarray, np.ndarray]:
    """Exact Jacobians ``A = df/dx`` (..., 5, 5) and ``B = df/du`` (..., 5, 2) of eq. 34.

    The complex-step derivative of :func:`eq34` (``Im f(z + i h e_j) / h`` with
    h = :data:`COMPLEX_STEP`: no difference is taken, so it is exact to rounding).
    Unlike the paper's eq. 38 this keeps sin(phi) and cos(phi) exact.  The
    dynamics do not depend on the position, so columns 0 and 1 of A are zero.
    """
    x = np.asarray(x, dtype=float)
    u = np.asarray(u, dtype=float)
    shape = np.broadcast_shapes(x.shape[:-1], u.shape[:-1])
    n = NX + NU
    z = np.empty((n, n) + shape, dtype=complex)  # (direction, variable, ...)
    z[:, :NX] = np.moveaxis(np.broadcast_to(x, shape + (NX,)), -1, 0)
    z[:, NX:] = np.moveaxis(np.broadcast_to(u, shape + (NU,)), -1, 0)
    z[np.arange(n), np.arange(n)] += 1j * COMPLEX_STEP
    f = eq34(z[:, :NX].swapaxes(0, 1), z[:, NX:].swapaxes(0, 1), model_parameters(p), np)
    jac = np.moveaxis(np.stack([np.broadcast_to(c, (n,) + shape) for c in f]).imag / COMPLEX_STEP, (0, 1), (-2, -1))
    return jac[..., :NX].copy(), jac[..., NX:].copy()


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
    own prediction and of the robot FMU, where NumPy's per-call overhead on 5-vectors
    would dominate.

    :meth:`rhs` is :func:`eq34` on floats.  The other methods are fused float forms of
    it in the body velocities of the axle midpoint A, ``v = r (wR + wL) / 2`` and
    ``omega = r (wR - wL) / (2 b)`` (:func:`body_velocity`; see :func:`eq34`):
    :meth:`step` integrates ``(v, omega)`` instead of the wheel speeds (a linear
    change of coordinates, so RK4 in them is RK4 of eq. 34 up to rounding), the C-point
    methods are eq. 34 differentiated once by hand.  Every method agrees with
    :func:`eq34`, :func:`dynamics`, :func:`jacobian` and :func:`step` to 1e-12
    (``tests/test_robot_model.py``).  Get one with :func:`scalar_model`.

    The point C (the state's ``X, Y``) is the output a feedback-linearising
    controller tracks: :meth:`c_motion` gives its velocity and acceleration,
    :meth:`c_output_terms` the acceleration's drift and its torque sensitivity.
    """

    __slots__ = ("params", "k", "r", "b", "d", "kv", "kw", "mr", "rj", "kappa", "one_m_dkappa", "_step_k")

    def __init__(self, p: RobotParams):
        m, r, b, d, inertia = p.mass, p.wheel_radius, p.half_track, p.com_offset, p.inertia
        j = inertia + m * d * d
        self.params = p
        self.k = model_parameters(p)
        self.r, self.b, self.d = r, b, d
        self.kv = 0.5 * r  #: v per (wR + wL)
        self.kw = r / (2.0 * b)  #: omega per (wR - wL)
        self.mr = m * r  #: v' per (tauR + tauL) is 1 / mr
        self.rj = r * j / b  #: omega' per (tauR - tauL) is 1 / rj
        self.kappa = m * d / j  #: omega' = ... - kappa v omega
        self.one_m_dkappa = 1.0 - d * self.kappa  #: I / (I + m d^2)
        self._step_k = (self.kv, self.kw, self.mr, self.rj, d, self.kappa, b, r)

    def rhs(self, phi: float, wr: float, wl: float, tr: float, tl: float) -> tuple:
        """``x'`` of eq. 34 (5 floats: :func:`eq34` on floats); X and Y do not enter."""
        return eq34((0.0, 0.0, phi, wr, wl), (tr, tl), self.k)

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
