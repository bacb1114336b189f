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

The command is then limited: wheel accelerations are clipped so that the wheel
speeds stay within ``max_wheel_speed`` one step ahead, and torques are clipped
to ``max_torque``.  Under Jacobi stepping (``delay_steps = 1``) the state is
first predicted one step ahead with the torque already being applied.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from wmr import robot
from wmr.formation import tracking_error
from wmr.params import RobotParams

from . import state as st
from .interface import PREVIEW, ControllerInputs, ControllerOutputs, Status, check_common_arguments

#: RK4 sub-steps per sample used for the one-step prediction and the published plan
PREDICTION_SUBSTEPS = 4
#: the wheel-speed guard aims this fraction of the limit: the one-step prediction is
#: linear in the wheel acceleration, the plant's drift is not
WHEEL_SPEED_GUARD = 0.99


@dataclass(frozen=True)
class FLGains:
    """Gains of the feedback-linearisation law (see module docstring)."""

    kp: float = 4.0  #: [1/s^2]
    kd: float = 4.0  #: [1/s]
    kf: float = 2.0  #: [1/s^2]
    kfd: float = 2.0  #: [1/s]


def output_terms(x: np.ndarray, p: RobotParams) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Velocity ``p'`` (2,) of C, drift ``a(x)`` (2,) and decoupling matrix ``B(x)`` (2, 2)
    such that ``p'' = a + B tau``."""
    zero = np.zeros(2)
    xdot = robot.dynamics(x, zero, p)
    a_mat, _ = robot.jacobian(x, zero, p)
    jp = a_mat[:2]  # d p' / d x (p' depends on phi, wR, wL)
    return xdot[:2], jp @ xdot, jp[:, 3:5] @ robot.input_matrix(p)[3:5]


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
    """

    def __init__(self, params: RobotParams, step_size: float, gains: FLGains = FLGains(),
                 formation_cost: bool = True, delay_steps: int = 1, horizon: int = 10):
        check_common_arguments(step_size, horizon, delay_steps)
        self.p = params
        self.ts = float(step_size)
        self.gains = gains
        self.formation_cost = bool(formation_cost)
        self.delay = int(delay_steps)
        self.horizon = int(horizon)
        self.u_prev = np.zeros(2)

    # -- hidden state (FMU get/set state) ----------------------------------------
    def get_state(self) -> dict:
        """Everything that affects the next output: the torque being applied."""
        return {"kind": "FeedbackLinearization", "u_prev": st.dump(self.u_prev)}

    def set_state(self, state: dict) -> None:
        """Restore a :meth:`get_state` result (not mutated, not kept)."""
        st.fields(state, "FeedbackLinearization", ["u_prev"])
        self.u_prev = st.load(state["u_prev"], (2,), "u_prev")

    # -- the control law -------------------------------------------------------
    def law(self, x: np.ndarray, ref: np.ndarray, coupling: np.ndarray) -> np.ndarray:
        """Unlimited torque (2,) for state ``x`` and reference row ``ref`` (7,),
        with ``coupling`` (2,) the formation term f_form [m/s^2]."""
        g = self.gains
        pd_dot, pd_ddot = reference_output(ref[:5], ref[5:7], self.p)
        p_dot, a, b = output_terms(x, self.p)
        e = x[:2] - ref[:2]
        nu = pd_ddot - g.kd * (p_dot - pd_dot) - g.kp * e + coupling
        return np.linalg.solve(b, nu - a)

    def limit(self, x: np.ndarray, tau: np.ndarray) -> tuple[np.ndarray, bool]:
        """Clip wheel accelerations so the wheel speeds stay within their limit one
        step ahead, then torques to their limit.  Returns (tau, saturated)."""
        p = self.p
        g = robot.input_matrix(p)[3:5]
        drift = robot.dynamics(x, np.zeros(2), p)[3:5]
        acc = drift + g @ tau
        w = x[3:5]
        w_lim = WHEEL_SPEED_GUARD * p.max_wheel_speed
        lo = (-w_lim - w) / self.ts
        hi = (w_lim - w) / self.ts
        acc_c = np.clip(acc, np.minimum(lo, hi), np.maximum(lo, hi))
        out = np.linalg.solve(g, acc_c - drift) if np.any(acc_c != acc) else tau
        out_c = np.clip(out, -p.max_torque, p.max_torque)
        return out_c, bool(np.any(acc_c != acc) or np.any(out_c != out))

    def coupling(self, x: np.ndarray, ref: np.ndarray, inp: ControllerInputs) -> np.ndarray:
        """Formation term f_form (2,) from the neighbours' current states and references."""
        if not self.formation_cost or len(inp.nb_state) == 0:
            return np.zeros(2)
        g = self.gains
        e_i = x[:2] - ref[:2]
        v_i = robot.dynamics(x, np.zeros(2), self.p)[:2] - reference_output(ref[:5], ref[5:7], self.p)[0]
        nb_v = robot.dynamics(inp.nb_state, np.zeros((len(inp.nb_state), 2)), self.p)[:, :2]
        nb_ref_v = robot.dynamics(inp.nb_ref, np.zeros((len(inp.nb_ref), 2)), self.p)[:, :2]
        e_j = inp.nb_state[:, :2] - inp.nb_ref[:, :2]
        v_j = nb_v - nb_ref_v
        return -np.sum(g.kf * (e_i - e_j) + g.kfd * (v_i - v_j), axis=0)

    # -- one sampling instant ----------------------------------------------------
    def compute(self, inp: ControllerInputs) -> ControllerOutputs:
        x = np.asarray(inp.state, float)
        ref = np.asarray(inp.ref, float)
        if self.delay:
            x = robot.step(x, self.u_prev, self.ts, self.p, substeps=PREDICTION_SUBSTEPS)
        k0 = self.delay
        tau = self.law(x, ref[k0], self.coupling(x, ref[k0], inp))
        tau, saturated = self.limit(x, tau)
        plan = self.predict(x, ref, tau, k0)
        self.u_prev = tau
        return ControllerOutputs(tau=tau, plan_t0=inp.t + k0 * self.ts, plan=plan,
                                 status=Status.SATURATED if saturated else Status.OK,
                                 iterations=0, saturated=saturated)

    def predict(self, x: np.ndarray, ref: np.ndarray, tau0: np.ndarray, k0: int) -> np.ndarray:
        """Predicted tracking error (PREVIEW, 5) of the closed loop (no neighbours),
        row k at time t + (k0 + k) Ts; rows beyond the horizon repeat the last one."""
        plan = np.empty((PREVIEW, 5))
        plan[0] = tracking_error(x, ref[k0])
        tau = tau0
        last = min(self.horizon, PREVIEW - 1 - k0)
        for k in range(1, last + 1):
            x = robot.step(x, tau, self.ts, self.p, substeps=PREDICTION_SUBSTEPS)
            plan[k] = tracking_error(x, ref[k0 + k])
            tau, _ = self.limit(x, self.law(x, ref[k0 + k], np.zeros(2)))
        plan[last + 1:] = plan[last]
        return plan
