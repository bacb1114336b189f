"""Feedback-linearisation controller (the paper's baseline).

Input-output linearisation of the centre of mass C (d != 0): with
``p = (X, Y)`` the position of C, eq. 34 gives ``p'' = a(x) + B(x) tau`` with
``B = J_p(x) G`` invertible whenever ``d != 0`` (``J_p`` is the Jacobian of
``p'`` with respect to the wheel speeds).  The control law

    tau = B^-1 ( p_d'' + kd (p_d' - p') + kp (p_d - p) + f_form - a(x) )

makes the tracking error obey ``e'' + kd e' + kp e = f_form``.  The formation
coupling (switched by ``formation_cost``) pulls robot i's error towards its
neighbours' errors::

    f_form = - sum_j [ kf (e_i - e_j) + kfd (e_i' - e_j') ]

so a disturbed robot drags its neighbours with it and the formation's shape is
kept (the FL analogue of the formation cost of eq. 70).  The heading is the
zero dynamics, stable for forward motion because C lies ahead of the axle.

Avoidance (``avoidance``, :mod:`controllers.avoidance`): a control barrier on C's
acceleration ``p''``: for every obstacle (at constant velocity) and neighbour (at its
measured position and velocity), ``h'' + 2 l h' + l^2 h >= 0`` with ``h`` the gap between
C and the disc grown by ``body_radius + avoidance_margin`` and ``l = barrier_rate``.  When
the law's acceleration violates a condition, the acceleration closest to it that meets
them all (softened, slack reported) within the torque limits replaces it; otherwise the
law is applied unchanged.  The published plan is the nominal law's.

The command is then limited: wheel accelerations are clipped so that the wheel
speeds stay within ``max_wheel_speed`` one step ahead, and torques are clipped
to ``max_torque``.  On an estimated state the wheel-speed limit is tightened by
``margin_sigmas`` standard deviations of the estimate, sample by sample
(:func:`controllers.interface.tightened_wheel_speed_limit`).  Under Jacobi
stepping (``delay_steps = 1``) the state is first predicted one step ahead with
the torque already being applied.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from wmr import robot
from wmr.config import ConfigError
from wmr.formation import tracking_error
from wmr.params import RobotParams

from . import avoidance
from . import state as st
from .interface import (DEFAULT_MARGIN_SIGMAS, PREVIEW, ControllerInputs, ControllerOutputs, Status,
                        check_common_arguments, check_margin, tightened_wheel_speed_limit)
from .settings import NON_NEGATIVE, POSITIVE, AvoidanceSettings, gain, setting

#: RK4 sub-steps per sample used for the one-step prediction and the published plan
PREDICTION_SUBSTEPS = 4
#: the wheel-speed guard aims this fraction of the limit: the one-step prediction is
#: linear in the wheel acceleration, the plant's drift is not
WHEEL_SPEED_GUARD = 0.99
#: largest condition number of the decoupling matrix B for which the law is usable: 1/sqrt(eps),
#: 6.7e7; beyond it the solve for the torques loses more than half of their digits (B is singular
#: at d = 0 and its condition number grows as 0.1 m / d with the paper's robot, d < 1.5e-9 m here)
MAX_DECOUPLING_CONDITION = 1.0 / math.sqrt(np.finfo(float).eps)


@dataclass(frozen=True)
class FLGains(AvoidanceSettings):
    """Gains of the feedback-linearisation law (see module docstring): the ``fl`` kind's settings."""

    kp: float = setting(4.0, "1/s2", "Proportional gain on the position error of C", POSITIVE)
    kd: float = setting(4.0, "1/s", "Derivative gain on the velocity error of C", POSITIVE)
    kf: float = setting(2.0, "1/s2", "Formation coupling gain on neighbour position errors", NON_NEGATIVE)
    kfd: float = setting(2.0, "1/s", "Formation coupling gain on neighbour velocity errors", NON_NEGATIVE)
    barrier_rate: float = setting(4.0, "1/s", "Rate l of the avoidance's control barrier h'' + 2 l h' + l^2 h >= 0",
                                  POSITIVE)

    def __post_init__(self) -> None:
        super().__post_init__()
        for name in ("kp", "kd", "kf", "kfd", "barrier_rate"):
            gain(self, name)

    def check_robot(self, p: RobotParams) -> None:
        """Feedback linearisation of the centre of mass needs com_offset d != 0: its decoupling
        matrix is singular at d = 0 (:func:`decoupling_condition`)."""
        condition = decoupling_condition(p)
        if condition > MAX_DECOUPLING_CONDITION:
            raise ConfigError("com_offset", "a centre-of-mass offset d the fl controller can use (its decoupling "
                              f"matrix is singular at d = 0; here its condition number is {condition:.3g}, at most "
                              f"{MAX_DECOUPLING_CONDITION:.3g} allowed): a larger d, or another [controller] kind",
                              p.com_offset)


def output_terms(x: np.ndarray, p: RobotParams) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Velocity ``p'`` (2,) of C, drift ``a(x)`` (2,) and decoupling matrix ``B(x)`` (2, 2)
    such that ``p'' = a + B tau``."""
    zero = np.zeros(2)
    xdot = robot.dynamics(x, zero, p)
    a_mat, _ = robot.jacobian(x, zero, p)
    jp = a_mat[:2]  # d p' / d x (p' depends on phi, wR, wL)
    return xdot[:2], jp @ xdot, jp[:, 3:5] @ robot.input_matrix(p)[3:5]


def decoupling_condition(p: RobotParams) -> float:
    """Condition number of the decoupling matrix ``B`` of :func:`output_terms` (inf at d = 0).

    From eq. 34, ``B = (r/2) Rot(phi) diag(c1 + c2, (d/b) (c1 - c2)) [[1, 1], [1, -1]]``: its
    singular values are in the ratio ``rho = (c1 + c2) / ((d/b) (c1 - c2)) = (m d^2 + I) / (m b d)``,
    whatever the state, so the condition number is ``max(rho, 1/rho)``.  Written in this closed
    form so that extreme masses do not underflow; ``tests/test_feedback_linearization.py``
    checks it against ``np.linalg.cond`` of :func:`output_terms`' ``B``.
    """
    m, inertia, b, d = p.mass, p.inertia, p.half_track, p.com_offset
    with np.errstate(divide="ignore", over="ignore", invalid="ignore"):
        den = m * b * d  # (Python floats: an underflow to 0 raises, whatever np.errstate says)
        rho = (m * d * d + inertia) / den if den > 0.0 else math.inf
    if not math.isfinite(rho) or rho == 0.0:
        return math.inf
    return max(rho, 1.0 / rho)


def reference_output(ref_state: np.ndarray, ref_tau: np.ndarray, p: RobotParams):
    """Desired velocity (2,) and acceleration (2,) of C implied by a reference state and torque."""
    xdot = robot.dynamics(ref_state, ref_tau, p)
    a_mat, _ = robot.jacobian(ref_state, ref_tau, p)
    return xdot[:2], a_mat[:2] @ xdot


class FeedbackLinearization:
    """Feedback-linearisation tracking controller with formation coupling.

    Parameters
    ----------
    params : RobotParams
    step_size : float  sample time Ts [s]
    gains : FLGains
    formation_cost : bool  include the formation coupling
    delay_steps : int  0 (Gauss-Seidel) or 1 (Jacobi: command applies one step later)
    horizon : int  length of the published plan (samples), <= PREVIEW - 1
    margin_sigmas : float  wheel-speed limit margin in standard deviations of the state estimate

    One robot's law, limit and prediction run on Python floats through
    :class:`wmr.robot.ScalarModel` (NumPy's overhead on 2-vectors would dominate);
    they equal :func:`output_terms` / :func:`reference_output` and ``np.linalg.solve``
    up to rounding (``tests/test_feedback_linearization.py``).
    """

    def __init__(self, params: RobotParams, step_size: float, gains: FLGains = FLGains(),
                 formation_cost: bool = True, delay_steps: int = 1, horizon: int = 10,
                 margin_sigmas: float = DEFAULT_MARGIN_SIGMAS):
        check_common_arguments(step_size, horizon, delay_steps)
        check_margin(margin_sigmas)
        self.p = params
        self.ts = float(step_size)
        self.gains = gains
        self.formation_cost = bool(formation_cost)
        self.delay = int(delay_steps)
        self.horizon = int(horizon)
        self.margin = float(margin_sigmas)
        self.u_prev = np.zeros(2)
        # constants of the float path
        self._model = robot.scalar_model(params)
        g = robot.input_matrix(params)[3:5]  # wheel rows of G
        (g11, g12), (g21, g22) = g.tolist()
        det = g11 * g22 - g12 * g21
        self._g = (g11, g12, g21, g22)
        self._g_inv = (g22 / det, -g12 / det, -g21 / det, g11 / det)
        self._w_lim = WHEEL_SPEED_GUARD * params.max_wheel_speed  #: of the last sample (tightened)
        self._tau_max = float(params.max_torque)
        #: the obstacles' discs when the command applies, kept while the obstacle inputs stay (:meth:`discs`)
        self._obstacle_discs = avoidance.KeptForObstacles(
            lambda states, _: avoidance.obstacle_discs(states, np.array([self.delay * self.ts]), self.p,
                                                       self.gains.avoidance_margin).now())

    # -- hidden state (FMU get/set state) ----------------------------------------
    def get_state(self) -> dict:
        """Everything that affects the next output: the torque being applied."""
        return {"kind": "FeedbackLinearization", "u_prev": st.dump(self.u_prev)}

    def set_state(self, state: dict) -> None:
        """Restore a :meth:`get_state` result (not mutated, not kept)."""
        st.fields(state, "FeedbackLinearization", ["u_prev"])
        self.u_prev = st.load(state["u_prev"], (2,), "u_prev")

    # -- the control law on floats ------------------------------------------------
    def _law(self, x, ref, cx: float, cy: float) -> tuple[float, float]:
        """:meth:`law` for floats: state ``x`` (5), reference row ``ref`` (7), coupling (cx, cy)."""
        m, g = self._model, self.gains
        X, Y, phi, wr, wl = x
        rvx, rvy, rax, ray = m.c_motion(ref[2], ref[3], ref[4], ref[5], ref[6])
        vx, vy, ax, ay, b11, b12, b21, b22 = m.c_output_terms(phi, wr, wl)
        kp, kd = g.kp, g.kd
        qx = rax - kd * (vx - rvx) - kp * (X - ref[0]) + cx - ax
        qy = ray - kd * (vy - rvy) - kp * (Y - ref[1]) + cy - ay
        det = b11 * b22 - b12 * b21
        if det == 0.0:
            raise np.linalg.LinAlgError("Singular matrix")
        return (b22 * qx - b12 * qy) / det, (b11 * qy - b21 * qx) / det

    def _limit(self, wr: float, wl: float, t0: float, t1: float) -> tuple[float, float, bool]:
        """:meth:`limit` for floats: wheel speeds (wr, wl), torques (t0, t1)."""
        d0, d1 = self._model.wheel_drift(wr, wl)
        g11, g12, g21, g22 = self._g
        a0 = d0 + (g11 * t0 + g12 * t1)
        a1 = d1 + (g21 * t0 + g22 * t1)
        w_lim, ts = self._w_lim, self.ts
        lo, hi = (-w_lim - wr) / ts, (w_lim - wr) / ts
        c0 = lo if a0 < lo else (hi if a0 > hi else a0)
        lo, hi = (-w_lim - wl) / ts, (w_lim - wl) / ts
        c1 = lo if a1 < lo else (hi if a1 > hi else a1)
        clipped = c0 != a0 or c1 != a1
        if clipped:
            i11, i12, i21, i22 = self._g_inv
            e0, e1 = c0 - d0, c1 - d1
            t0, t1 = i11 * e0 + i12 * e1, i21 * e0 + i22 * e1
        tm = self._tau_max
        o0 = -tm if t0 < -tm else (tm if t0 > tm else t0)
        o1 = -tm if t1 < -tm else (tm if t1 > tm else t1)
        return o0, o1, clipped or o0 != t0 or o1 != t1

    def _coupling(self, x, v_own: tuple[float, float], ref, nb_state, nb_ref) -> tuple[float, float]:
        """:meth:`coupling` for floats; ``v_own`` is C's velocity at ``x``, the rows are lists."""
        if not self.formation_cost or len(nb_state) == 0:
            return 0.0, 0.0
        m, g = self._model, self.gains
        kf, kfd = g.kf, g.kfd
        rvx, rvy = m.c_velocity(ref[2], ref[3], ref[4])
        ex, ey = x[0] - ref[0], x[1] - ref[1]
        vx, vy = v_own[0] - rvx, v_own[1] - rvy
        sx = sy = None  # summed from the first term, as np.sum (signed zeros included)
        for s, r in zip(nb_state, nb_ref):
            nvx, nvy = m.c_velocity(s[2], s[3], s[4])
            nrx, nry = m.c_velocity(r[2], r[3], r[4])
            tx = kf * (ex - (s[0] - r[0])) + kfd * (vx - (nvx - nrx))
            ty = kf * (ey - (s[1] - r[1])) + kfd * (vy - (nvy - nry))
            if sx is None:
                sx, sy = tx, ty
            else:
                sx, sy = sx + tx, sy + ty
        return -sx, -sy

    def _predict(self, x, ref: np.ndarray, rows, tau: tuple[float, float], k0: int) -> np.ndarray:
        """:meth:`predict` with ``x`` 5 floats and ``rows`` the reference ``ref`` as lists."""
        step, law, limit, ts = self._model.step, self._law, self._limit, self.ts
        last = min(self.horizon, PREVIEW - 1 - k0)
        states = [x]
        t0, t1 = tau
        for k in range(1, last + 1):
            x = step(x, t0, t1, ts, PREDICTION_SUBSTEPS)
            states.append(x)
            if k < last:  # the torque after the last sample is not needed
                t0, t1, _ = limit(x[3], x[4], *law(x, rows[k0 + k], 0.0, 0.0))
        plan = np.empty((PREVIEW, 5))
        plan[: last + 1] = tracking_error(states, ref[k0: k0 + last + 1])
        plan[last + 1:] = plan[last]
        return plan

    # -- the control law (array interface) ----------------------------------------
    def law(self, x: np.ndarray, ref: np.ndarray, coupling: np.ndarray) -> np.ndarray:
        """Unlimited torque (2,) for state ``x`` and reference row ``ref`` (7,),
        with ``coupling`` (2,) the formation term f_form [m/s^2]."""
        c = np.asarray(coupling, float).tolist()
        return np.array(self._law(np.asarray(x, float).tolist(), np.asarray(ref, float).tolist(), c[0], c[1]))

    def limit(self, x: np.ndarray, tau: np.ndarray) -> tuple[np.ndarray, bool]:
        """Clip wheel accelerations so the wheel speeds stay within their limit one
        step ahead (the last sample's, tightened by its estimate's uncertainty), then
        torques to their limit.  Returns (tau, saturated)."""
        x = np.asarray(x, float)
        t0, t1 = np.asarray(tau, float).tolist()
        o0, o1, saturated = self._limit(float(x[3]), float(x[4]), t0, t1)
        return np.array([o0, o1]), bool(saturated)

    def coupling(self, x: np.ndarray, ref: np.ndarray, inp: ControllerInputs) -> np.ndarray:
        """Formation term f_form (2,) from the neighbours' current states and references."""
        x = np.asarray(x, float).tolist()
        v_own = self._model.c_velocity(x[2], x[3], x[4])
        nb_state = np.asarray(inp.nb_state, float).tolist()
        nb_ref = np.asarray(inp.nb_ref, float).tolist()
        return np.array(self._coupling(x, v_own, np.asarray(ref, float).tolist(), nb_state, nb_ref))

    def predict(self, x: np.ndarray, ref: np.ndarray, tau0: np.ndarray, k0: int) -> np.ndarray:
        """Predicted tracking error (PREVIEW, 5) of the closed loop (no neighbours),
        row k at time t + (k0 + k) Ts; rows beyond the horizon repeat the last one."""
        ref = np.asarray(ref, float)
        return self._predict(tuple(np.asarray(x, float).tolist()), ref, ref.tolist(),
                             tuple(np.asarray(tau0, float).tolist()), k0)

    # -- one sampling instant ----------------------------------------------------
    def compute(self, inp: ControllerInputs) -> ControllerOutputs:
        self._w_lim = WHEEL_SPEED_GUARD * tightened_wheel_speed_limit(self.p.max_wheel_speed, inp.state_std,
                                                                      self.margin)
        x = tuple(np.asarray(inp.state, float).tolist())
        ref_arr = np.asarray(inp.ref, float)
        rows = ref_arr.tolist()
        if self.delay:
            u = self.u_prev
            x = self._model.step(x, float(u[0]), float(u[1]), self.ts, PREDICTION_SUBSTEPS)
        k0 = self.delay
        ref = rows[k0]
        if self.formation_cost and len(inp.nb_state):
            v_own = self._model.c_velocity(x[2], x[3], x[4])
            cx, cy = self._coupling(x, v_own, ref, np.asarray(inp.nb_state, float).tolist(),
                                    np.asarray(inp.nb_ref, float).tolist())
        else:
            cx = cy = 0.0
        t0, t1 = self._law(x, ref, cx, cy)
        slack = 0.0
        if self.gains.avoidance:
            (t0, t1), slack = self.avoid(np.array(x), (t0, t1), inp)
        t0, t1, saturated = self._limit(x[3], x[4], t0, t1)
        saturated = bool(saturated)
        plan = self._predict(x, ref_arr, rows, (t0, t1), k0)
        tau = np.array([t0, t1])
        self.u_prev = tau
        return ControllerOutputs(tau=tau, plan_t0=inp.t + k0 * self.ts, plan=plan,
                                 status=Status.SATURATED if saturated else Status.OK,
                                 iterations=0, saturated=saturated, slack=slack)

    def discs(self, inp: ControllerInputs) -> list[tuple[float, float, float, float, float]]:
        """The obstacles and neighbours at the time the command applies (``delay_steps``
        samples after the measurement; moved at their velocities), one sample each, as
        :func:`controllers.avoidance.barrier_rows` takes them.  The obstacles' part is kept
        while the obstacle inputs do not change (fixed obstacles)."""
        g, p, dt = self.gains, self.p, self.delay * self.ts
        out = list(self._obstacle_discs.get(inp.obstacles))
        if len(inp.nb_state):  # each at its C-velocity for dt (floats: a few neighbours every sample)
            reach = avoidance.neighbour_reach(p, g.avoidance_margin)
            for x, y, phi, wr, wl in np.asarray(inp.nb_state, float).tolist():
                vx, vy = self._model.c_velocity(phi, wr, wl)
                out.append((x + dt * vx, y + dt * vy, vx, vy, reach))
        return out

    def avoid(self, x: np.ndarray, tau: tuple[float, float], inp: ControllerInputs):
        """The law's torques ``tau`` with the control barrier applied (module docstring), at the
        (delay-compensated) state ``x`` (5,).  Returns ``((tauR, tauL), slack)``: ``tau`` itself
        when every barrier condition holds (checked on floats before any QP is set up)."""
        g = self.gains
        vx, vy, ax, ay, b11, b12, b21, b22 = self._model.c_output_terms(float(x[2]), float(x[3]), float(x[4]))
        rows = avoidance.barrier_rows(x[0:2], (vx, vy), self.discs(inp), g.barrier_rate, math.inf)
        t0, t1 = tau
        nx, ny = ax + (b11 * t0 + b12 * t1), ay + (b21 * t0 + b22 * t1)  # the nominal acceleration
        if all(rx * nx + ry * ny >= lower for rx, ry, lower in rows):
            return tau, 0.0
        drift, b = np.array([ax, ay]), np.array([[b11, b12], [b21, b22]])
        conditions = np.array(rows).reshape(-1, 3)
        nominal = np.array([nx, ny])
        accel, slack = avoidance.closest_acceleration(nominal, conditions[:, 0:2], conditions[:, 2], drift, b,
                                                      self._tau_max, g.avoidance_weight)
        if accel is nominal:
            return tau, 0.0
        t0, t1 = np.linalg.solve(b, accel - drift).tolist()
        return (t0, t1), slack


def feedback_linearization(params: RobotParams, step_size: float, settings: FLGains, *, horizon: int,
                           formation_cost: bool, delay_steps: int, margin_sigmas: float = DEFAULT_MARGIN_SIGMAS,
                           resources: str | None = None) -> FeedbackLinearization:
    """The ``fl`` kind's factory (:mod:`controllers.registry`)."""
    return FeedbackLinearization(params, step_size, settings, formation_cost, delay_steps, horizon, margin_sigmas)
