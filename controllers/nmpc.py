"""Nonlinear MPC: multiple-shooting SQP on eq. 34, condensed QPs solved by DAQP.

Formulation (one robot i; a distributed MPC, see "Coupling" below)
------------------------------------------------------------------
Prediction model: eq. 34 discretised by the RK4 map ``x_{k+1} = F(x_k, u_k)``
over Ts (:mod:`controllers.discretisation`, ``substeps`` RK4 steps per sample,
default 1; its exact Jacobians come from propagating the exact continuous
Jacobian of eq. 34 through the RK4 stages).

Decision variables (multiple shooting): the predicted states ``x_1..x_N`` and
the torques ``u_0..u_{N-1}`` (N = Np = ``horizon``); ``x_0`` is the (delay
compensated) measured state.  The optimal control problem is

    min  sum_{k=1}^{N-1} e_k' Q e_k  +  (e_N - e*)' Q_N (e_N - e*)  [Q_N = Q, e* = 0 without terminal cost]
       + sum_{k=1}^{N} sum_j (e_k - e_{j,k})' P (e_k - e_{j,k})          (formation, eq. 70)
       + sum_{k=0}^{N-1} (u_k - u_{k-1})' R (u_k - u_{k-1})              (torque increments)
    s.t. x_{k+1} = F(x_k, u_k),  |u_k| <= max_torque,  |wR_k|, |wL_k| <= max_wheel_speed

with ``e_k = x_k - x_ref,k`` (heading wrapped), ``u_{-1}`` the torque being
applied when the step is computed, ``e_{j,k}`` neighbour j's predicted tracking
error at the time of step k, and with the terminal cost on ``Q_N = P_f``
(below) centred on ``e* = (Q + M P)^-1 P sum_j e_{j,N}``, the minimiser of the
stage cost given the neighbours' last predicted errors (M neighbours; e* = 0
without neighbours or formation term).

SQP: each iteration linearises the dynamics at the current iterate (exact
Jacobians of F) and solves the QP in the step ``dz``; the cost is quadratic in
``(x, u)``, so its Hessian is exact and constant (Gauss-Newton = exact for the
cost; the dynamics' curvature is left out of the Hessian, which keeps the QP
convex and makes SQP converge linearly to the same KKT point).  Full steps.

- real-time iteration (default, ``sqp_iterations`` = 1): ``sqp_iterations`` QPs
  per sample, starting from the previous solution shifted by one sample (the
  new last state is ``F(x_N, u_{N-1})`` of the previous solution, obtained for
  free from the first linearisation);
- run to convergence (``sqp_converge``): iterate until ``max|dz| < 1e-8`` or 50
  iterations.

QP: the multiple-shooting QP in ``dz = (dx_1..dx_N, du_0..du_{N-1})`` is
condensed onto the 2N torque steps (``dx_{k+1} = G_k du + c_k`` from the
Jacobians and the defects of the iterate, :class:`_CondensedQP`): a dense,
strictly convex QP in 2N = 20 variables with the torque limits as simple bounds
and the 2N predicted wheel speeds as general rows.  DAQP (a dual active-set
solver written for embedded MPC) solves it exactly (to rounding) in ~10 us; it
keeps nothing between solves, so the QP needs no warm start and no solver
state.  The same QP in its sparse form on OSQP (ADMM, tolerance 1e-5, about
250 us with the history-free updates of :mod:`controllers.qp` that exact FMU
state restore needs) gave the same closed loop on the paper scenario to 7e-7 m
in position and 7e-5 rad/s in wheel speed (DAQP's solutions are the exact ones,
OSQP's within its tolerance); the linear MPCs,
whose QPs stay fixed in structure and are updated only, keep OSQP.

Two implementations of one SQP iteration: the generated C library of
:mod:`controllers.nmpc_codegen` (RK4 map and sensitivities, gradient, condensed QP
data, step, delay prediction and terminal linearisation, all from the one model
:func:`wmr.robot.eq34`; a different but equivalent condensing recursion) and the
NumPy path below (:meth:`NonlinearMPC._sqp_numpy`, the fallback where the library
cannot be had).  They give the same results to rounding (1e-12, tested);
:attr:`NonlinearMPC.backend` says which runs.

Hidden state (:meth:`NonlinearMPC.get_state`, for FMU get/set state): the
torque being applied, the shifted previous solution (states, torques), and
the DARE cache (terminal weight, its linearisation point and rotation, the
last linearisation).

Terminal cost (``terminal_cost``): ``P_f`` solves the discrete algebraic Riccati
equation (:func:`solve_dare`: Newton's method warm-started from the previous
P_f, SciPy's ``solve_discrete_are`` when there is none or Newton does not
converge) of the RK4 map linearised at the
reference's last preview sample used by the horizon, with the weights Q and R
(the quasi-infinite-horizon cost of the paper's stability section: an LQR
cost-to-go, hence a local control Lyapunov function of the linearisation).
A DARE (~0.1 ms warm-started, ~1 ms from scratch) is solved only when that linearisation point moved by more
than :data:`TERMINAL_RELINEARISE` (heading 0.3 rad, wheel speeds 10 %,
torques 0.05 N.m); in between, the last solution is rotated with the
reference heading, ``P_f = T P_f0 T'`` with T the rotation of the (x, y) block:
exact for the dynamics (eq. 34 is equivariant under rotations of the plane),
the only error being Q's x/y anisotropy (~1 % per 0.1 rad).  On the paper
scenario about 6 % of the samples solve a DARE (the start-up ramp and every
~2 s along the curves); at rest none.

Coupling (distributed MPC, Jacobi): robot i optimises only its own inputs; the
neighbours' predicted tracking errors ``e_{j,k}`` are the plans they published
at the previous exchange (row r of a plan is at ``nb_plan_t0 + r Ts``; step k
at time ``t_k`` uses row ``round((t_k - nb_plan_t0)/Ts)``, clamped to the plan;
before a neighbour has published (``nb_plan_t0 < 0``) its current error
``nb_state - nb_ref`` is held over the horizon).  Each robot then publishes its
own predicted tracking error (rows ``0..N`` at ``plan_t0 + r Ts``, later rows
repeat row N).  There is no iteration between robots within a sample.

Delay compensation (as :mod:`controllers.feedback_linearization`): with
``delay_steps = 1`` the command computed from the state at t applies over
[t+Ts, t+2Ts], so ``x_0`` is the measured state propagated one sample with the
torque already commanded (the previous output), and the reference rows are
shifted by one (row ``k + 1`` for step k).

Limits: the QP imposes the torque limits on every ``u_k`` and, with
``wheel_speed_constraint``, the wheel-speed limits on every predicted
``x_1..x_N`` (hard constraints; never softened: from any state within the
limits the torque limits can keep the wheels within theirs, ~2 rad/s margin
per sample).  Because the QP sees the linearised dynamics, the command is
finally checked on the nonlinear model: the torque is clipped to its limits,
and if the wheel speeds one sample after the command would exceed the limit
(minus :data:`WHEEL_GUARD_TOL` = 1e-7 rad/s, which covers the guard's and the
plant's integration differences) they are brought back by a few Newton
corrections of the torque within the torque box (wheel-speed guard, run only
when the QP's prediction is within 0.2 rad/s of the limit).  ``status`` is
SATURATED when the command is at a limit (torque at its bound, a wheel at its
speed limit one sample ahead, or the guard acted).  On an estimated state the
wheel-speed limit of the QP rows and of the guard is tightened, sample by
sample, by ``margin_sigmas`` standard deviations of the estimate
(:func:`controllers.interface.tightened_wheel_speed_limit`): on both paths it
is an input (the generated functions read it from ``lim``, the NumPy path from
its bound vector), so nothing is generated again.

Avoidance (``avoidance``, :mod:`controllers.avoidance`): each QP also keeps the predicted
positions of C clear of every obstacle (predicted at constant velocity) and neighbour (at
the positions of its published plan): at each predicted sample k, the nearest discs' clearance
``|p_k - c_k| >= reach`` linearised about the iterate's ``p_k = xb_k + c_k`` (rows ``n_k' G_k du
>= reach - |p_k - c_k|`` from the position rows of the condensed sensitivities G, computed by
one NumPy function, :meth:`NonlinearMPC.avoidance_rows`, for both paths), softened with one
slack per sample priced ``avoidance_weight (s + s^2)``; the QP then has 2N + (samples with
rows) variables.  The largest slack is the output's ``slack`` (``avoidance_slack``).  Without
a disc within reach the QP is the plain one.  The plain QP is solved first: when no sample's
step is longer than its least gap (:func:`controllers.avoidance.clear`), or its solution keeps
every row, it is the softened QP's solution too (zero slacks) and no rows are imposed; only
otherwise is the softened QP solved (:meth:`NonlinearMPC._solve_avoiding`).

Failures never raise: if DAQP does not return "optimal" (an infeasible QP,
cycling, its iteration limit), or the result is not finite, the controller applies the shifted
previous plan's next input, saturated to the limits (``status`` FALLBACK), and
restarts the warm start from that shifted plan.

Deviations from the paper (documented choices)
----------------------------------------------
- The paper does not give the NMPC's discretisation, solver or Ts: RK4 over
  Ts, multiple shooting, SQP / RTI with condensed QPs on DAQP are this implementation's choices.
- R weights torque *increments* (as in eq. 70 of the linear MPCs), including
  the first increment from the torque being applied; R on the torques
  themselves makes tracking sluggish (docs/NOTES).
- The paper's stage cost runs over the tracking error E_t; the formation term
  of eq. 70 is added over the same horizon using the neighbours' plans (a
  distributed, Jacobi-type scheme; the paper leaves the exchange open).
- Terminal cost: the paper states the assumption (F a local control Lyapunov
  function) without a construction.  P_f comes from the DARE with Q and R of
  the linearisation at the last reference sample; the DARE uses R on the
  torque deviation (u - u_ref), not on increments (an increment-based DARE
  would need the augmented state (x, u_{-1})).  It is centred on e* rather than
  on 0 so that the distributed formation term is not overridden by the (much
  heavier) terminal weight: the terminal cost approximates the cost-to-go of
  the continuation with the neighbours' errors frozen at their last predicted
  values, whose minimiser is e*.  At rest the linearisation of a nonholonomic
  robot is not stabilisable (the combination ``-sin(phi) X + cos(phi) Y - d phi``
  of the centre-of-mass position and heading is an uncontrollable integrator;
  Brockett), so no quadratic CLF exists there and the DARE has no stabilising
  solution: when the reference's speed is below :data:`REST_SPEED` the
  linearisation is taken at the same pose and yaw rate moving forward at
  REST_SPEED (P_f stays bounded and continuous as the reference stops).  If
  the DARE still fails, the previous P_f (or Q) is kept.  No terminal
  constraint set is imposed.
- The paper's stability section assumes exact optimisation; the real-time
  iteration performs ``sqp_iterations`` SQP iterations per sample.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import daqp
import numpy as np
import scipy.linalg

from wmr import robot
from wmr.config import ConfigError
from wmr.formation import tracking_error, wrap_angle
from wmr.params import RobotParams

from . import avoidance, nmpc_codegen
from . import state as st
from .discretisation import NU, NX, RK4Map
from .interface import (DEFAULT_MARGIN_SIGMAS, PREVIEW, ControllerInputs, ControllerOutputs, Status,
                        check_common_arguments, check_margin, tightened_wheel_speed_limit)
from .settings import MPCSettings, Range, check_bool, integer, setting

#: run-to-convergence: stop when max |dz| is below this, or after CONVERGE_MAX_ITER iterations
CONVERGE_TOL = 1e-8
CONVERGE_MAX_ITER = 50
#: RK4 sub-steps per sample of the SQP prediction model
SQP_SUBSTEPS = 1
#: :attr:`NonlinearMPC.backend` of the two implementations
GENERATED_BACKEND, NUMPY_BACKEND = "generated C", "numpy"
#: RK4 sub-steps of the one-sample delay prediction and of the wheel-speed guard
PREDICTION_SUBSTEPS = 4
#: below this reference speed [m/s] the terminal linearisation is taken at this speed
REST_SPEED = 0.05
#: solve a new DARE when, since the last one, the terminal linearisation point turned by more
#: than [0] rad, a wheel speed changed by more than [1] times the larger wheel speed, or a
#: torque by more than [2] N.m (P_f changes by a few per cent for such moves; in between it
#: is rotated with the heading)
TERMINAL_RELINEARISE = (0.3, 0.1, 0.05)
#: the wheel-speed guard runs when the QP's predicted next wheel speed is this close to the limit [rad/s]
GUARD_MARGIN = 0.2
#: the guard keeps the next wheel speeds this far inside their limit [rad/s] (covers the
#: difference between the guard's and the plant's integration)
WHEEL_GUARD_TOL = 1e-7
#: a command within this fraction of the torque limit counts as saturated
SATURATION_TOL = 1e-4

#: Newton (Hewer) steps of the warm-started DARE before falling back to the Schur method
DARE_NEWTON_STEPS = 8
#: the warm-started DARE stops when P changes by less than this, relative to max |P|
DARE_TOL = 1e-12
#: the generated Newton step is used when the largest entry of Acl^(2^doublings) is at most this
#: (the Lyapunov series' remainder relative to its sum is then below about its square)
NEWTON_TAIL = 1e-9
#: DAQP exit flags (https://darnstrom.github.io/daqp/parameters); only 1 is accepted
_DAQP_STATUS = {1: "optimal", 2: "soft optimal", -1: "infeasible", -2: "cycling", -3: "unbounded",
                -4: "iteration limit", -5: "non-convex", -6: "initial working set overdetermined"}


@dataclass(frozen=True)
class NMPCTuning(MPCSettings):
    """Weights and options of the NMPC: the ``nmpc`` kind's settings."""

    sqp_iterations: int = setting(1, None, "SQP iterations per sample (1 = real-time iteration)",
                                  Range(1, CONVERGE_MAX_ITER))
    sqp_converge: bool = setting(False, None, f"Iterate the SQP to convergence (step < 1e-8, at most "
                                              f"{CONVERGE_MAX_ITER} iterations) instead of sqp_iterations")
    terminal_cost: bool = setting(True, None, "Quasi-infinite-horizon terminal cost from the discrete Riccati "
                                              "equation")

    def __post_init__(self) -> None:
        super().__post_init__()
        integer(self, "sqp_iterations")
        for name in ("sqp_converge", "terminal_cost"):
            check_bool(name, getattr(self, name))

    def check_selected(self, horizon: int) -> None:
        """The MPC rules, and the QP must be strictly convex in the torques: every r > 0."""
        super().check_selected(horizon)
        if not all(a > 0 for a in self.r):
            raise ConfigError("r", "a list of 2 numbers > 0 for the nmpc controller (its QP must be strictly "
                                   "convex in the torques)", self.r)


def generated_spec(horizon: int, substeps: int = SQP_SUBSTEPS) -> nmpc_codegen.Spec:
    """What the generated library of an NMPC with this horizon and these RK4 sub-steps is
    specialised to (:mod:`controllers.nmpc_codegen`)."""
    return nmpc_codegen.Spec(int(horizon), int(substeps), PREDICTION_SUBSTEPS)


def _all_finite(a: np.ndarray) -> bool:
    """``np.isfinite(a).all()`` at a third of its cost (``.all()`` dispatches through Python)."""
    return np.count_nonzero(np.isfinite(a)) == a.size


def _wrap_in_place(a: np.ndarray) -> None:
    """``a = wrap_angle(a)`` (:func:`wmr.formation.wrap_angle`'s operations, in place)."""
    np.add(a, np.pi, out=a)
    np.remainder(a, 2.0 * np.pi, out=a)
    np.subtract(a, np.pi, out=a)


def _rotated(p: np.ndarray, turn: float, t: np.ndarray) -> np.ndarray:
    """``T p T'`` with ``T = diag(rot(turn), 1, 1, 1)`` (``t`` a (5, 5) identity workspace; ``p``
    itself for ``turn`` = 0)."""
    if turn == 0.0:
        return p
    c, s = math.cos(turn), math.sin(turn)
    t[0, 0] = t[1, 1] = c
    t[1, 0], t[0, 1] = s, -s
    return t @ p @ t.T


def solve_dare(a: np.ndarray, b: np.ndarray, q: np.ndarray, r: np.ndarray,
               guess: np.ndarray | None = None, newton=None) -> np.ndarray:
    """Stabilising solution P of ``P = A'PA - A'PB (R + B'PB)^-1 B'PA + Q``.

    From a ``guess`` whose gain stabilises ``A`` (the previous terminal weight: the
    linearisation point moved a little), Newton's method on the Riccati equation
    (Hewer's iteration: one discrete Lyapunov equation per step) converges
    quadratically, in 2-4 steps here; it stops when P changes by less than
    :data:`DARE_TOL` relative.  Without a guess, or if the guess's gain does not
    stabilise A or Newton does not converge in :data:`DARE_NEWTON_STEPS` steps,
    SciPy's ``solve_discrete_are`` (the generalised Schur method; what python-control's
    ``dare`` calls without slycot, without its 1.3 s import) solves it from scratch.  Raises
    when neither gives a finite solution.

    ``newton``: a faster Newton step, ``newton(p, a, b, q, r) -> (P, Acl)`` or None where it cannot
    give one (the generated library's, :meth:`NonlinearMPC._newton_generated`); else
    :func:`newton_step`.
    """
    if guess is not None and np.isfinite(guess).all():
        p = guess
        for i in range(DARE_NEWTON_STEPS):
            stepped = None if newton is None else newton(p, a, b, q, r)
            p_new, acl = newton_step(p, a, b, q, r) if stepped is None else stepped
            # the first gain must stabilise A; Newton's later gains then do (Hewer 1971)
            if i == 0 and not np.max(np.abs(np.linalg.eigvals(acl))) < 1.0:
                break
            done = np.max(np.abs(p_new - p)) <= DARE_TOL * np.max(np.abs(p_new))
            p = p_new
            if done:
                return p
    p = scipy.linalg.solve_discrete_are(a, b, q, r)
    p = 0.5 * (p + p.T)
    if not np.isfinite(p).all():
        raise ValueError("non-finite DARE solution")
    return p


def newton_step(p: np.ndarray, a: np.ndarray, b: np.ndarray, q: np.ndarray, r: np.ndarray):
    """One step of Newton's method on the DARE of :func:`solve_dare` from ``p``: the gain
    ``K = (R + B'PB)^-1 B'PA``, ``Acl = A - BK`` and the solution of the Lyapunov equation
    ``P = Acl' P Acl + Q + K'RK`` (vectorised, one linear system), symmetrised; returns (P, Acl)."""
    n = len(a)
    bp = b.T @ p
    k = np.linalg.solve(r + bp @ b, bp @ a)
    acl = a - b @ k
    # Lyapunov equation P = Acl' P Acl + Q + K'RK, row-major vec: (I - Acl' (x) Acl') vec P
    kron = (acl.T[:, None, :, None] * acl.T[None, :, None, :]).reshape(n * n, n * n)
    p_new = np.linalg.solve(np.eye(n * n) - kron, (q + k.T @ r @ k).ravel()).reshape(n, n)
    return 0.5 * (p_new + p_new.T), acl


class _CondensedQP:
    """The QP of one SQP iteration, condensed onto the torque steps ``du`` (2N,).

    The linearised dynamics ``dx_{k+1} = A_k dx_k + B_k du_k + d_k`` (``dx_0 = 0``,
    ``d_k = F(x_k, u_k) - x_{k+1}`` the defect of the iterate) give every state step
    as ``dx_{k+1} = G_k du + c_k``; the cost ``1/2 dz' P dz + g' dz`` of the
    multiple-shooting QP in ``dz = (dx, du)`` becomes

        1/2 du' (sum_k G_k' W_k G_k + P_uu) du + (sum_k G_k' (W_k c_k + g_x,k) + g_u)' du

    with ``W_k`` the state blocks of P (diagonal for k < N, the full terminal block
    at k = N) and ``P_uu`` the constant tri-diagonal Hessian of the torque
    increments.  The torque limits are simple bounds on ``du``; the wheel-speed
    limits are the rows ``G_k[3:5] du + c_k[3:5]`` of the predicted wheel speeds.
    Same QP, same solution as the sparse form, in 2N variables instead of 7N.
    """

    def __init__(self, n: int, r: np.ndarray, wheel: bool):
        self.n = n
        self.nu = NU * n
        diff = np.eye(self.nu) - np.eye(self.nu, k=-NU)  # increments du_k - du_{k-1} (du_{-1} = 0)
        #: Hessian of sum_k (u_k - u_{k-1})' R (u_k - u_{k-1}) in du (constant)
        self.p_uu = 2.0 * diff.T @ (np.tile(np.asarray(r, float), n)[:, None] * diff)
        self.wheel = wheel
        self.sense = np.zeros(self.nu * (2 if wheel else 1), dtype=np.intc)
        self.no_rows = np.zeros((0, self.nu))
        self._a = np.zeros((n, NX, NX))
        self._a[:, 0, 0] = self._a[:, 1, 1] = 1.0
        self._e = np.zeros((n, NX, self.nu + 1))
        self._bk = np.repeat(np.arange(n), NU)  # B_k's columns in e: (k, 2k + j)
        self._bc = NU * self._bk + np.tile(np.arange(NU), n)

    def sensitivities(self, s: np.ndarray, dyn: np.ndarray) -> np.ndarray:
        """``[G_k | c_k]`` (N, 5, 2N + 1) from the map's compact sensitivities ``s``
        (N, 5, 5) and the defects ``dyn`` (N, 5): row block k is ``dx_{k+1}``."""
        n, nu = self.n, self.nu
        a = self._a
        a[:, :, 2:5] = s[:, :, 0:3]  # A_k = [e_X, e_Y, S_k[:, 0:3]]
        e = self._e  # the terms without dx_k: [.. B_k (columns 2k, 2k+1) .. | d_k]
        e[self._bk, :, self._bc] = s[:, :, 3:5].transpose(0, 2, 1).reshape(n * NU, NX)
        e[:, :, nu] = dyn
        g = np.empty((n, NX, nu + 1))
        g[0] = e[0]
        for k in range(1, n):  # dx_{k+1} = A_k dx_k + B_k du_k + d_k
            np.matmul(a[k], g[k - 1], out=g[k])
            g[k] += e[k]
        return g


def _guard_correction(tau, w1, bw, w_aim, tmax):
    """Smallest torque change (within |tau| <= tmax) that brings the linearised next wheel
    speeds ``w1 + bw dtau`` within ``w_aim``, or the one that comes closest."""
    cands = []
    bad = np.abs(w1) > w_aim
    target = np.clip(w1, -w_aim, w_aim) - w1  # required change of the offending wheels
    rows = bw[bad]
    try:
        cands.append(np.linalg.lstsq(rows, target[bad], rcond=None)[0])
    except np.linalg.LinAlgError:
        pass
    for j in range(2):  # one torque at a bound, the other free
        for bound in (-tmax, tmax):
            d = np.zeros(2)
            d[j] = bound - tau[j]
            other = 1 - j
            col = rows[:, other]
            if float(col @ col) > 0.0:
                d[other] = float(col @ (target[bad] - rows[:, j] * d[j])) / float(col @ col)
            cands.append(d)
    cands += [np.array([a, b]) - tau for a in (-tmax, tmax) for b in (-tmax, tmax)]
    best, best_key = tau, (np.inf, np.inf)
    for d in cands:
        t_new = np.clip(tau + d, -tmax, tmax)
        w_lin = w1 + bw @ (t_new - tau)
        key = (round(float(np.max(np.maximum(np.abs(w_lin) - w_aim, 0.0))), 12), float(np.sum((t_new - tau) ** 2)))
        if key < best_key:
            best, best_key = t_new, key
    return best


class _Avoidance:
    """One sample's avoidance for :meth:`NonlinearMPC._solve_avoiding`: the discs, formed only
    when needed (:meth:`NonlinearMPC.discs`), and the generated library's test."""

    __slots__ = ("ctrl", "inp", "rr", "ej", "_discs", "ready")

    def __init__(self, ctrl: "NonlinearMPC", inp: ControllerInputs, rr: np.ndarray, ej: np.ndarray | None):
        self.ctrl, self.inp, self.rr, self.ej, self._discs = ctrl, inp, rr, ej, None
        #: the generated test's inputs are written for this sample (:meth:`NonlinearMPC._write_clear_inputs`)
        self.ready = False

    def discs(self) -> avoidance.Discs:
        if self._discs is None:
            self._discs = self.ctrl.discs(self.inp, self.rr, self.ej)
        return self._discs

    def nothing_near(self) -> bool:
        """No obstacle and no neighbour: nothing to keep clear of."""
        return len(self.inp.nb_state) == 0 and len(self.inp.obstacles) == 0

    def prepare_generated(self) -> None:
        """Write the library's test inputs for this sample, where the test applies (before ``qp``,
        which runs the test for its free minimiser too)."""
        self.ready = not self.nothing_near() and self.ctrl._write_clear_inputs(self.inp, self.ej is not None)

    def clear_generated(self, dz: np.ndarray) -> bool:
        """The library's ``clear`` for ``dz`` (False where it does not apply: the NumPy path, more
        obstacles than its slots, neighbours without the formation term's errors in its buffer)."""
        return self.ready and self.ctrl._clear_generated(dz)


class NonlinearMPC:
    """Multiple-shooting nonlinear MPC (SQP / real-time iteration, condensed QPs on DAQP).

    Parameters
    ----------
    params : RobotParams
    step_size : float  sample time Ts [s]
    tuning : NMPCTuning
    formation_cost : bool  include the formation term over the neighbours' plans
    delay_steps : int  0 (Gauss-Seidel) or 1 (Jacobi: command applies one sample later)
    horizon : int  Np, 1..PREVIEW-1
    substeps : int  RK4 steps per sample of the prediction model
    margin_sigmas : float  wheel-speed limit margin in standard deviations of the state estimate
    codegen : "auto", "off" or a folder
        Where the generated C library of the hot path comes from
        (:mod:`controllers.nmpc_codegen`): "auto" its cache (generated and compiled on
        first use), a folder (e.g. an FMU's resources: only loaded from there), "off" none.
        Without it the NumPy path runs; :attr:`backend` says which one runs and
        :attr:`backend_note` why not the generated one.  Both give the same results to
        rounding (1e-12).
    """

    def __init__(self, params: RobotParams, step_size: float, tuning: NMPCTuning = NMPCTuning(),
                 formation_cost: bool = True, delay_steps: int = 1, horizon: int = 10,
                 substeps: int = SQP_SUBSTEPS, codegen="auto", margin_sigmas: float = DEFAULT_MARGIN_SIGMAS):
        check_common_arguments(step_size, horizon, delay_steps)
        check_margin(margin_sigmas)
        tuning.check_selected(horizon)
        self.p = params
        self.ts = float(step_size)
        self.tuning = tuning
        self.formation_cost = bool(formation_cost)
        self.delay = int(delay_steps)
        self.horizon = n = int(horizon)
        self.map = RK4Map(params, self.ts, substeps)
        self.qd = np.array(tuning.q)
        self.pd = np.array(tuning.p)
        self.rd = np.array(tuning.r)
        self.qp = _CondensedQP(n, self.rd, tuning.wheel_speed_constraint)
        #: reference rows used for x_0..x_N
        self.rows = np.clip(self.delay + np.arange(n + 1), 0, PREVIEW - 1)
        self._shift = np.minimum(np.arange(1, n + 1), n - 1)
        #: rows of the predicted errors e_0..e_N that make the published plan (the last held)
        self._plan_rows = np.minimum(np.arange(PREVIEW), n)
        #: (delay + k) Ts for k = 1..N: times of x_1..x_N after the measurement [s]
        self._step_times = (self.delay + np.arange(1, n + 1)) * self.ts
        self.margin = float(margin_sigmas)
        self._lim_u = np.full(NU * n, params.max_torque)
        self._lim_w = np.full(2 * n, params.max_wheel_speed)  #: the wheel-speed bounds (tightened per sample)
        self._w_max = float(params.max_wheel_speed)  #: the wheel-speed limit of the current sample
        self._rotation = np.eye(NX)  # the terminal weight's rotation (workspace)
        self.max_iter = CONVERGE_MAX_ITER if tuning.sqp_converge else int(tuning.sqp_iterations)
        #: avoidance: rows are kept for discs whose gap is below this [m] (controllers.avoidance)
        self.avoid_within = avoidance.reach_within(params, float(self._step_times[-1]))
        #: the discs and their neighbours' centres, kept while the obstacle inputs and the number of
        #: neighbours stay (:meth:`discs`)
        self._discs = avoidance.KeptForObstacles(self._make_discs)
        #: whether the generated test's slots hold the obstacles, written when they change (:meth:`_write_clear_inputs`)
        self._clear_slots = avoidance.KeptForObstacles(self._write_clear_slots)
        self._gen = self._load_generated(codegen, substeps)
        self.reset()

    def _load_generated(self, codegen, substeps: int):
        """The bound generated library (sets :attr:`backend` and :attr:`backend_note`), or None."""
        self.backend, self.backend_note = NUMPY_BACKEND, "code generation off"
        if isinstance(codegen, str) and codegen in ("off", "auto"):
            if codegen == "off":
                return None
            codegen = None  # the in-process cache
        gen, note = nmpc_codegen.load(generated_spec(self.horizon, substeps), codegen)
        if gen is None:
            self.backend_note = note
            return None
        self.backend, self.backend_note = GENERATED_BACKEND, ""
        a = gen.qp.arg
        a["par"][:] = robot.model_parameters(self.p) + (self.ts,)
        a["lim"][:] = (self.p.max_torque, self.p.max_wheel_speed)
        a["r2"][:] = 2.0 * self.rd
        a["gq"][:] = 2.0 * self.qd
        a["gp"][:] = 2.0 * self.pd
        self._gt_q = np.diag(2.0 * self.qd)
        self._n_nb = 0
        self._written = False  # the P_f (or None) whose terminal block is in the buffer
        a["turn"][:] = (1.0, 0.0)
        self._turn_written = 0.0  # the turn whose cosine and sine are in the buffer
        return gen

    # -- state -------------------------------------------------------------------------
    def reset(self) -> None:
        """Forget the previous solution (next step is a cold start)."""
        self.u_prev = np.zeros(NU)
        self.xbar: np.ndarray | None = None  # (N, 5) x_1..x_N
        self.ubar: np.ndarray | None = None  # (N, 2) u_0..u_{N-1}
        self._tw: np.ndarray | None = None  # terminal_weight when computed
        self.terminal_linearisation = None  #: (A, B) of the last DARE
        self._term_key: np.ndarray | None = None
        self._term_base: np.ndarray | None = None
        self._term_turn = 0.0
        self.dare_count = 0  #: number of DARE solutions computed
        self._fresh_shift = False
        self._backup = None
        self._weights = None
        self._slack, self._avoid_rows = 0.0, 0

    def get_state(self) -> dict:
        """Everything that affects the next outputs (module docstring), JSON-serialisable."""
        lin = self.terminal_linearisation
        return {
            "kind": "NonlinearMPC",
            "u_prev": st.dump(self.u_prev),
            "xbar": st.dump(self.xbar),
            "ubar": st.dump(self.ubar),
            "fresh_shift": bool(self._fresh_shift),
            "backup": None if self._backup is None else [st.dump(a) for a in self._backup],
            "terminal_weight": st.dump(self.terminal_weight),
            "terminal_linearisation": None if lin is None else [st.dump(a) for a in lin],
            "term_key": st.dump(self._term_key),
            "term_base": st.dump(self._term_base),
            "term_turn": float(self._term_turn),
            "dare_count": int(self.dare_count),
        }

    def set_state(self, state: dict) -> None:
        """Restore a :meth:`get_state` result of a controller with the same parameters (the
        dict is neither mutated nor kept).  The QP solver keeps nothing between samples
        (an active-set solve of a fresh QP), so this is the whole state."""
        keys = ["u_prev", "xbar", "ubar", "fresh_shift", "backup", "terminal_weight",
                "terminal_linearisation", "term_key", "term_base", "term_turn", "dare_count"]
        st.fields(state, "NonlinearMPC", keys)
        n = self.horizon
        lin, backup = state["terminal_linearisation"], state["backup"]
        values = dict(
            u_prev=st.load(state["u_prev"], (NU,), "u_prev"),
            xbar=st.load(state["xbar"], (n, NX), "xbar"),
            ubar=st.load(state["ubar"], (n, NU), "ubar"),
            _fresh_shift=bool(state["fresh_shift"]),
            _backup=None if backup is None else (st.load(backup[0], (n, NX), "backup"),
                                                 st.load(backup[1], (n, NU), "backup")),
            terminal_weight=st.load(state["terminal_weight"], (NX, NX), "terminal_weight"),
            terminal_linearisation=None if lin is None else (st.load(lin[0], (NX, NX), "terminal A"),
                                                             st.load(lin[1], (NX, NU), "terminal B")),
            _term_key=st.load(state["term_key"], (5,), "term_key"),
            _term_base=st.load(state["term_base"], (NX, NX), "term_base"),
            _term_turn=float(state["term_turn"]),
            dare_count=int(state["dare_count"]),
        )
        for name, value in values.items():
            setattr(self, name, value)

    # -- problem data --------------------------------------------------------------------
    def neighbour_errors(self, inp: ControllerInputs, out: np.ndarray | None = None) -> np.ndarray:
        """Neighbours' predicted tracking errors at the times of x_1..x_N, shape (M, N, 5).

        Step k uses row ``round((t_1 - nb_plan_t0) / Ts) + k - 1`` of a neighbour's plan
        (t_1 the time of x_1), clamped to the plan: the row of ``round((t_k - nb_plan_t0) / Ts)``
        (the same unless ``t_1 - nb_plan_t0`` is an odd multiple of Ts / 2).  Written into
        ``out[:M]`` when given (an array of at least M such rows), else into a new array."""
        nb_t0 = np.asarray(inp.nb_plan_t0, float)
        m, n = len(nb_t0), self.horizon
        if m == 0:
            return np.zeros((0, n, NX))
        plans = np.asarray(inp.nb_plan, float)
        ej = np.empty((m, n, NX)) if out is None or len(out) < m else out[:m]
        t1 = inp.t + float(self._step_times[0])  # time of x_1
        for j, t0 in enumerate(nb_t0.tolist()):
            if t0 < 0:  # no plan yet: the current error held
                ej[j] = tracking_error(np.asarray(inp.nb_state[j], float), np.asarray(inp.nb_ref[j], float))
                continue
            o = (t1 - t0) / self.ts
            first = round(min(max(o, -PREVIEW), 2.0 * PREVIEW)) if o == o else 0  # NaN: row 0
            if 0 <= first and first + n <= PREVIEW:
                ej[j] = plans[j, first:first + n]
            else:
                ej[j] = plans[j, np.clip(np.arange(first, first + n), 0, PREVIEW - 1)]
        return ej

    @property
    def terminal_weight(self) -> np.ndarray | None:
        """The current P_f (5, 5): the last DARE solution rotated with the reference heading
        since, ``T P T'`` with ``T = diag(rot(turn), 1, 1, 1)`` (computed when read: the generated
        path rotates it in C)."""
        if self._tw is None and self._term_base is not None:
            self._tw = _rotated(self._term_base, self._term_turn, self._rotation)
        return self._tw

    @terminal_weight.setter
    def terminal_weight(self, value: np.ndarray | None) -> None:
        self._tw = value

    def _terminal(self, row: np.ndarray) -> bool:
        """Update P_f (:attr:`terminal_weight`) for the reference row ``row`` (7,); returns
        whether it changed.

        A DARE is solved only when the linearisation point moved by more than
        :data:`TERMINAL_RELINEARISE`; in between, the last solution is rotated with the
        reference heading (exact for the dynamics, which are equivariant under rotations
        of the plane; only Q's x/y anisotropy is not rotated).
        """
        p = self.p
        point = row[:NX + NU].tolist()
        wr, wl = point[3], point[4]
        v = p.wheel_radius * (wr + wl) / 2.0
        if not v >= REST_SPEED:
            om = p.wheel_radius * (wr - wl) / (2.0 * p.half_track)
            wr, wl = (float(w) for w in robot.wheel_speeds(REST_SPEED, om, p))
            point[3], point[4] = wr, wl
        key = (point[2], wr, wl, point[5], point[6])
        if self._term_key is not None:
            old = self._term_key.tolist()
            turn = (key[0] - old[0] + math.pi) % (2.0 * math.pi) - math.pi
            tol = TERMINAL_RELINEARISE
            w_tol = tol[1] * max(abs(old[1]), abs(old[2]))
            if (abs(turn) <= tol[0] and max(abs(key[1] - old[1]), abs(key[2] - old[2])) <= w_tol
                    and max(abs(key[3] - old[3]), abs(key[4] - old[4])) <= tol[2]):
                if turn == self._term_turn:
                    return False
                self._term_turn = turn
                self._tw = None  # (rotated when read)
                return True
        key = np.array(key)
        a, b = self._linearise(np.array(point[:NX]), np.array(point[NX:]))
        try:
            pf = solve_dare(a, b, np.diag(self.qd), np.diag(self.rd), self.terminal_weight,
                            None if self._gen is None else self._newton_generated)
        except Exception:  # noqa: BLE001  (not stabilisable / detectable): keep the previous weight
            pf = self.terminal_weight if self.terminal_weight is not None else np.diag(self.qd)
        self.dare_count += 1
        self._term_key = key
        self._term_base = pf
        self._term_turn = 0.0
        self.terminal_weight = pf
        self.terminal_linearisation = (a, b)
        return True

    def _state_weights(self, n_nb: int, pf: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
        """Hessian blocks of the cost in the predicted states: the stage diagonal (5,)
        for x_1..x_{N-1} and the terminal block (5, 5) for x_N (P_f, or Q without the
        terminal cost), both with the formation term of ``n_nb`` neighbours, times 2."""
        cached = self._weights
        if cached is not None and cached[0] == n_nb and cached[1] is pf:
            return cached[2], cached[3]
        w_stage = 2.0 * (self.qd + n_nb * self.pd)
        w_term = pf if pf is not None and self.tuning.terminal_cost else np.diag(self.qd)
        w_term = 2.0 * (w_term + n_nb * np.diag(self.pd))
        self._weights = (n_nb, pf, w_stage, w_term)  # (pf kept: its identity is the key)
        return w_stage, w_term

    def _solve_qp(self, h: np.ndarray, f: np.ndarray, a: np.ndarray, hi: np.ndarray,
                  lo: np.ndarray) -> tuple[np.ndarray | None, int, str]:
        """``min 1/2 x'Hx + f'x`` with simple bounds ``lo[:2N] <= x <= hi[:2N]`` and rows
        ``lo[2N:] <= a x <= hi[2N:]`` (DAQP, dual active set; exact up to rounding).
        Returns (x or None on failure, iterations, status text)."""
        x, _, flag, info = daqp.solve(h, f, a, hi, lo, self.qp.sense.copy())
        status = _DAQP_STATUS.get(int(flag), f"exit flag {int(flag)}")
        return (x if flag == 1 else None), int(info["iterations"]), status

    @staticmethod
    def _free_minimiser(res: dict):
        """The generated ``qp``'s minimiser without bounds and rows, as the plain QP's ``(solution,
        iterations, status)``, when no bound or row is active at it (then it is the QP's solution:
        H is positive definite); else None (DAQP solves the QP).  Its iterations are counted as 1,
        as DAQP counts the one iteration that finds such a QP's solution (both paths report alike)."""
        free = res["free"]
        return (free, 1, _DAQP_STATUS[1]) if res["margin"][0] >= 0.0 and _all_finite(free) else None

    # -- avoidance (controllers.avoidance) ----------------------------------------------------
    def discs(self, inp: ControllerInputs, rr: np.ndarray, ej: np.ndarray | None = None) -> avoidance.Discs:
        """The obstacles and neighbours to keep clear of at the times of x_1..x_N (reference rows
        ``rr`` (N + 1, 7) of x_0..x_N; ``ej`` the neighbours' predicted errors, computed when None).

        The discs are kept between samples while the obstacle inputs (fixed obstacles) and the
        number of neighbours stay the same; each sample rewrites the neighbours' centres in place
        (the result is valid until the next call)."""
        m = len(inp.nb_state)
        discs, neighbours = self._discs.get(inp.obstacles, m)
        if m:
            if ej is None:
                ej = self.neighbour_errors(inp)
            avoidance.neighbour_positions(rr[1:], np.asarray(inp.ref, float)[0], inp.nb_ref, ej, out=neighbours)
        return discs

    def _make_discs(self, obstacles: np.ndarray, m: int):
        """The discs of :meth:`discs` for the obstacles (K, 5) and ``m`` neighbours, and the
        neighbours' centres in them as complex numbers (written in place each sample)."""
        margin = self.tuning.avoidance_margin
        parts = [avoidance.obstacle_discs(obstacles, self._step_times, self.p, margin)]
        if m:
            parts.append(avoidance.neighbour_discs(np.zeros((m, self.horizon, 2)), np.zeros((m, 2)), self.p, margin))
        discs = avoidance.Discs.join(*parts)
        return discs, avoidance.as_complex(discs.centres)[len(obstacles):]

    def avoidance_rows(self, gc: np.ndarray, xb: np.ndarray, discs: avoidance.Discs):
        """The linearised clearance rows of one SQP iteration: ``(rows, a, lower)`` with
        ``a du >= lower`` (before the slacks), from ``gc`` = [G | c] ((N, 5, 2N + 1) or
        (5N, 2N + 1)) and the iterate's states ``xb`` (N, 5): C's positions at du = 0 are
        ``xb + c``, their sensitivities the position rows of G (:mod:`controllers.avoidance`)."""
        points, g_pos = self._positions(gc, xb)
        rows = avoidance.select(points, discs, self.avoid_within)
        a, lower = avoidance.constraint_rows(rows, g_pos)
        return rows, a, lower

    def _positions(self, gc: np.ndarray, xb: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """C's predicted positions (N, 2) at du = 0 and their sensitivities (N, 2, 2N) to du
        (:meth:`avoidance_rows`)."""
        n, nu = self.horizon, self.qp.nu
        g = np.asarray(gc).reshape(n, NX, nu + 1)
        return xb[:, 0:2] + g[:, 0:2, nu], g[:, 0:2, :nu]

    def _write_clear_inputs(self, inp: ControllerInputs, errors_written: bool) -> bool:
        """Write the inputs of the generated library's :func:`controllers.avoidance.clear` (the
        reference now, the neighbours' references; the obstacles' slots when they changed) for this
        sample; the QP's data and the neighbours' errors are in its buffers (``errors_written``: the
        formation term wrote them).  False where the test cannot say: the NumPy path, more
        obstacles than :data:`controllers.nmpc_codegen.OBSTACLE_SLOTS`, neighbours whose errors are
        not written."""
        gen = self._gen
        m = len(inp.nb_state)
        if gen is None or (m and not errors_written):
            return False
        if not self._clear_slots.get(inp.obstacles, m):
            return False
        c = gen.clear
        c.arg["now"][:] = np.asarray(inp.ref, float)[0, 0:3]
        if m:
            c.arg["nbref"][:m] = np.asarray(inp.nb_ref, float)[:, 0:2]
        return True

    def _clear_generated(self, dz: np.ndarray) -> bool:
        """The generated test for the step ``dz`` (its inputs written by :meth:`_write_clear_inputs`):
        for the QP's free minimiser ``qp`` ran it already."""
        gen = self._gen
        if dz is gen.qp.res["free"]:
            return float(gen.qp.res["fclear"][0]) >= 0.0
        gen.update.arg["dz"][:] = dz
        gen.clear()
        return float(gen.clear.res["margin"][0]) >= 0.0

    def _write_clear_slots(self, obstacles: np.ndarray, m: int) -> bool:
        """Write the reach of ``m`` neighbours and the obstacles' (K, 5) discs into the generated
        test's slots; False (nothing written) when there are more obstacles than its slots."""
        k = len(obstacles)
        if k > nmpc_codegen.OBSTACLE_SLOTS:
            return False
        c, margin = self._gen.clear, self.tuning.avoidance_margin
        fixed = avoidance.obstacle_discs(obstacles, self._step_times, self.p, margin)
        reach = c.arg["reach"]
        reach[:] = nmpc_codegen.UNUSED_REACH
        reach[:m] = avoidance.neighbour_reach(self.p, margin)
        reach[nmpc_codegen.SLOTS:nmpc_codegen.SLOTS + k] = fixed.reach
        c.arg["obs"][:] = 0.0
        c.arg["obs"][:k] = fixed.centres
        return True

    def _solve_avoiding(self, h, f, a, hi, lo, gc, xb, avoid, plain=None):
        """:meth:`_solve_qp` with the clearance rows of the discs of ``avoid`` (an
        :class:`controllers.avoidance.Discs`, or this sample's :class:`_Avoidance`) added, softened
        (:func:`controllers.avoidance.soften`); without discs (or rows) the plain QP.  Sets
        :attr:`_slack` [m], the largest slack, and :attr:`_avoid_rows` (the rows imposed).

        The QP without the rows is solved first: when its solution satisfies every row it is
        the softened QP's solution too (with zero slacks: the softened QP's feasible set holds
        it and adds only cost), so the rows are formed only when no sample's step is within its
        least gap (:func:`controllers.avoidance.clear`; on the generated path the library's
        ``clear``, before any disc is formed in Python) and the softened QP is solved only when
        a row would be violated.  ``plain``: the plain QP's ``(solution, iterations, status)`` when
        already known (the generated library's minimiser without bounds and rows, when none of
        them is active), else DAQP solves it."""
        dz, iters, status = self._solve_qp(h, f, a, hi, lo) if plain is None else plain
        if avoid is None or dz is None:
            return dz, iters, status
        if isinstance(avoid, avoidance.Discs):
            discs = avoid
        else:
            if avoid.nothing_near() or avoid.clear_generated(dz):
                return dz, iters, status
            discs = avoid.discs()
        if len(discs) == 0:
            return dz, iters, status
        points, g_pos = self._positions(gc, xb)
        moved = g_pos @ dz
        if avoidance.clear(points, moved, discs):
            return dz, iters, status
        rows = avoidance.select(points, discs, self.avoid_within)
        if not len(rows) or avoidance.satisfied(rows, moved):
            return dz, iters, status
        nu = self.qp.nu
        av_a, av_lo = avoidance.constraint_rows(rows, g_pos)
        h2, f2, a2, up, low, ns = avoidance.soften(h, f, lo[:nu], hi[:nu], a, lo[nu:], hi[nu:], av_a, av_lo,
                                                   rows.stage, self.tuning.avoidance_weight)
        x, _, flag, info = daqp.solve(h2, f2, a2, up, low, np.zeros(len(up), dtype=np.intc))
        status = _DAQP_STATUS.get(int(flag), f"exit flag {int(flag)}")
        iters += int(info["iterations"])
        self._avoid_rows = len(rows)
        if flag != 1:
            return None, iters, status
        self._slack = avoidance.reported_slack(x[nu:])
        return x[:nu], iters, status

    # -- cost ------------------------------------------------------------------------------
    def errors(self, xbar: np.ndarray, xr: np.ndarray) -> np.ndarray:
        e = xbar - xr
        e[:, 2] = wrap_angle(e[:, 2])
        return e

    def terminal_target(self, ej: np.ndarray) -> np.ndarray:
        """Centre ``e*`` (5,) of the terminal cost: the minimiser of the stage cost
        ``e'Qe + sum_j (e - e_j)'P(e - e_j)`` with the neighbours' last predicted errors
        (zero without neighbours)."""
        if len(ej) == 0:
            return np.zeros(NX)
        den = self.qd + len(ej) * self.pd
        return np.divide(self.pd * ej[:, -1].sum(axis=0), den, out=np.zeros(NX), where=den > 0)

    def cost(self, xbar, ubar, xr, ej, pf=None) -> float:
        """Value of the NLP cost for predicted states ``xbar`` (N, 5) and inputs ``ubar`` (N, 2)."""
        e = self.errors(xbar, xr)
        if pf is None:
            j = float(np.sum(self.qd * e ** 2))
        else:
            en = e[-1] - self.terminal_target(ej)
            j = float(np.sum(self.qd * e[:-1] ** 2) + en @ pf @ en)
        if ej is not None and len(ej):
            dd = e[None] - ej
            dd[..., 2] = wrap_angle(dd[..., 2])
            j += float(np.sum(self.pd * dd ** 2))
        du = np.diff(np.vstack([self.u_prev, ubar]), axis=0)
        return j + float(np.sum(self.rd * du ** 2))

    # -- one sampling instant ----------------------------------------------------------------
    def compute(self, inp: ControllerInputs) -> ControllerOutputs:
        """One sample: never raises (a failure gives a FALLBACK output)."""
        try:
            return self._compute(inp)
        except Exception as exc:  # noqa: BLE001 -- the run must go on
            return self._fallback(inp, f"{type(exc).__name__}: {exc}")

    def _x0(self, inp: ControllerInputs) -> np.ndarray:
        x = np.asarray(inp.state, float)
        if self.delay:
            x = self._predict(x, self.u_prev)
        return x

    def _predict(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """The state one sample after ``x`` under the torques ``u`` (PREDICTION_SUBSTEPS RK4 steps)."""
        if self._gen is None:
            return robot.step(x, u, self.ts, self.p, substeps=PREDICTION_SUBSTEPS)
        fn = self._gen.predict
        fn.arg["x"][:] = x
        fn.arg["u"][:] = u
        fn()
        return fn.res["x"].copy()

    def _linearise(self, x: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Jacobians A (5, 5) and B (5, 2) of the prediction model's RK4 map at ``(x, u)``."""
        if self._gen is None:
            _, a, b = self.map.linearise(x, u)
            return a, b
        fn = self._gen.stage
        fn.arg["x"][:] = x
        fn.arg["u"][:] = u
        fn()
        return fn.res["a"].copy(), fn.res["b"].copy()

    def _newton_generated(self, p, a, b, q, r):
        """:func:`newton_step` by the generated library (equal to about 1e-14), or None when its
        Lyapunov series has not converged (``tail``: the closed loop's spectral radius too close to 1)."""
        fn = self._gen.newton
        arg = fn.arg
        arg["p"][:], arg["a"][:], arg["b"][:], arg["q"][:], arg["r"][:] = p, a, b, q, r
        fn()
        if not float(fn.res["tail"][0]) <= NEWTON_TAIL:
            return None
        return fn.res["p"].copy(), fn.res["acl"].copy()

    def _set_wheel_limit(self, inp: ControllerInputs) -> None:
        """The wheel-speed limit of this sample, tightened by the estimate's uncertainty, into the
        bounds of both paths."""
        w_max = tightened_wheel_speed_limit(self.p.max_wheel_speed, inp.state_std, self.margin)
        if w_max != self._w_max:
            self._w_max = w_max
            self._lim_w[:] = w_max
            if self._gen is not None:
                self._gen.qp.arg["lim"][1] = w_max

    def _compute(self, inp: ControllerInputs) -> ControllerOutputs:
        n = self.horizon
        ref = np.asarray(inp.ref, float)
        self._set_wheel_limit(inp)
        x0 = self._x0(inp)
        if not (_all_finite(x0) and _all_finite(ref)):
            return self._fallback(inp, "non-finite state or reference")
        rr = ref[self.rows]
        buffer = None if self._gen is None else self._gen.qp.arg["ej"]
        ej = self.neighbour_errors(inp, buffer) if self.formation_cost else np.zeros((0, n, NX))
        avoid = _Avoidance(self, inp, rr, ej if self.formation_cost else None) if self.tuning.avoidance else None
        pf, pf_new = None, False
        if self.tuning.terminal_cost:  # the generated path takes P_f before its rotation, and the turn
            pf_new = self._terminal(rr[-1])
            pf = self.terminal_weight if self._gen is None else self._term_base
        self._guess(x0)
        self._backup = (self.xbar, self.ubar)  # the SQP works on copies: restored on failure
        sqp = self._sqp_numpy if self._gen is None else self._sqp_generated
        self._slack, self._avoid_rows = 0.0, 0
        it, total_iter, status, step, bw, e_plan = sqp(x0, rr, ej, pf, avoid)
        if e_plan is None:
            return self._fallback(inp, f"QP: {status}", x0=x0, iterations=it, qp_iterations=total_iter)
        xbar, ubar = self.xbar, self.ubar
        tau, saturated, guarded = self._limit(x0, ubar[0].copy(), bw)
        plan = e_plan[self._plan_rows]
        if not (_all_finite(plan) and _all_finite(tau)):
            return self._fallback(inp, "non-finite solution", x0=x0)
        extra = {"qp_iterations": total_iter, "qp_status": status,
                 "step_norm": step, "terminal_updated": pf_new, "guard": guarded,
                 "x0": x0, "xbar": xbar, "ubar": ubar,  # (replaced, never changed, by the shift)
                 "avoidance_rows": self._avoid_rows}
        self._backup = None
        self._prepare_next(tau)
        return ControllerOutputs(tau=tau, plan_t0=inp.t + self.delay * self.ts, plan=plan,
                                 status=Status.SATURATED if saturated else Status.OK,
                                 iterations=it, saturated=saturated, slack=self._slack, extra=extra)

    def _sqp_numpy(self, x0, rr, ej, pf, avoid=None):
        """The SQP iterations on the NumPy path (on copies of ``xbar``, ``ubar``, stored on
        success), for the reference rows ``rr`` (N + 1, 7) of x_0..x_N, keeping clear of
        the discs of ``avoid`` (:meth:`_solve_avoiding`; None: no avoidance).

        Returns ``(iterations, qp_iterations, qp_status, step, bw, e_plan)``: ``bw`` (2, 2)
        the first wheel speeds' sensitivity to the first torques, ``e_plan`` (N + 1, 5) the
        predicted tracking errors of x_0..x_N, None when a QP failed."""
        n, qp = self.horizon, self.qp
        xr = rr[1:, :NX]
        n_nb = len(ej)
        w_stage, w_term = self._state_weights(n_nb, pf)
        xbar, ubar = self.xbar.copy(), self.ubar.copy()
        xs = np.empty((n, NX))
        xs[0] = x0
        lim_u, lim_w = self._lim_u, self._lim_w
        qx = 2.0 * self.qd
        qf = 2.0 * self.pd
        r2 = 2.0 * self.rd
        e_star = self.terminal_target(ej)
        nu = qp.nu
        total_iter, it, step = 0, 0, math.inf
        status = ""
        while it < self.max_iter:
            xs[1:] = xbar[:-1]
            f, s = self.map.linearise_compact(xs, ubar)
            if self._fresh_shift:
                xbar[-1] = f[-1]  # shifted guess: last state = F(previous x_N, previous u_{N-1})
                self._fresh_shift = False
            # gradient of the cost in (dx_1..dx_N, du_0..du_{N-1})
            e = xbar - xr
            _wrap_in_place(e[:, 2])
            gx = qx * e
            if pf is not None:
                gx[-1] = 2.0 * (pf @ (e[-1] - e_star))
            if n_nb:
                dd = e[None] - ej
                _wrap_in_place(dd[..., 2])
                gx += qf * dd.sum(axis=0)
            gdu = np.empty((n, NU))
            gdu[0] = ubar[0] - self.u_prev
            np.subtract(ubar[1:], ubar[:-1], out=gdu[1:])
            gdu *= r2
            gu = gdu.copy()
            gu[:-1] -= gdu[1:]
            # condensed QP: dx = G du + c
            gc = qp.sensitivities(s, f - xbar)
            g, c = gc[:, :, :nu], gc[:, :, nu]
            wgc = w_stage[None, :, None] * gc
            wgc[-1] = w_term @ gc[-1]
            wgc[:, :, nu] += gx
            # [H | f] = G' [W G | W c + g_x] summed over the horizon, plus the torque terms
            hf = g.reshape(n * NX, nu).T @ wgc.reshape(n * NX, nu + 1)
            h = hf[:, :nu]
            h += qp.p_uu
            h = 0.5 * (h + h.T)
            lin = hf[:, nu] + gu.ravel()
            uf = ubar.ravel()
            if qp.wheel:
                rows = g[:, 3:5, :].reshape(2 * n, nu)
                wf = xbar[:, 3:5].ravel() + c[:, 3:5].ravel()
                lo = np.concatenate([-lim_u - uf, -lim_w - wf])
                hi = np.concatenate([lim_u - uf, lim_w - wf])
            else:
                rows, lo, hi = qp.no_rows, -lim_u - uf, lim_u - uf
            dz, iters, status = self._solve_avoiding(h, lin, rows, hi, lo, gc, xbar, avoid)
            total_iter += iters
            it += 1
            if dz is None or not _all_finite(dz):
                return it, total_iter, status, step, None, None
            dx = g @ dz + c
            xbar += dx
            ubar += dz.reshape(n, NU)
            step = max(float(np.abs(dx).max()), float(np.abs(dz).max()))
            if self.tuning.sqp_converge and step < CONVERGE_TOL:
                break
        self.xbar, self.ubar = xbar, ubar
        return it, total_iter, status, step, s[0][3:5, 3:5], tracking_error(np.vstack([x0, xbar]), rr)

    def _sqp_generated(self, x0, rr, ej, pf, avoid=None):
        """:meth:`_sqp_numpy` on the generated library (same numbers to rounding): the QP
        data and the step come from C; the QP is its free minimiser when no bound or row is active
        there (:meth:`_free_minimiser`), else solved by DAQP as there."""
        gen, nu = self._gen, self.qp.nu
        qp, up = gen.qp, gen.update
        a = qp.arg
        n_nb = len(ej)
        if n_nb != self._n_nb:  # unused slots: zero errors, zero weight
            a["mask"][:] = 0.0
            a["mask"][:n_nb] = 1.0
            a["ej"][n_nb:] = 0.0
            self._n_nb = n_nb
        if n_nb and ej.base is not a["ej"]:
            a["ej"][:n_nb] = ej
        if self._written is not pf:  # the terminal block (the other weights are fixed), before its rotation
            if pf is None:
                a["gt"][:] = self._gt_q
            else:
                np.multiply(pf, 2.0, out=a["gt"])
            a["term"][0] = 0.0 if pf is None else 1.0
            self._written = pf
        turn = 0.0 if pf is None else self._term_turn
        if turn != self._turn_written:
            a["turn"][:] = (math.cos(turn), math.sin(turn))
            self._turn_written = turn
        a["x0"][:] = x0
        a["xr"][:] = rr[1:, :NX]
        up.arg["r0"][:] = rr[0, :NX]
        a["uprev"][:] = self.u_prev
        a["xbar"][:] = self.xbar
        a["ubar"][:] = self.ubar
        a["fresh"][0] = 1.0 if self._fresh_shift else 0.0
        self._fresh_shift = False
        if avoid is not None:
            avoid.prepare_generated()
        r, o = qp.res, up.res
        total_iter, it, step = 0, 0, math.inf
        status = ""
        while it < self.max_iter:
            qp()
            plain = self._free_minimiser(r)
            if self.qp.wheel:
                dz, iters, status = self._solve_avoiding(r["h"], r["f"], r["a"], r["hi"], r["lo"], r["gc"], r["xb"],
                                                         avoid, plain)
            else:
                dz, iters, status = self._solve_avoiding(r["h"], r["f"], self.qp.no_rows, r["hi"][:nu], r["lo"][:nu],
                                                         r["gc"], r["xb"], avoid, plain)
            total_iter += iters
            it += 1
            if dz is None or not _all_finite(dz):
                return it, total_iter, status, step, None, None
            if dz is r["free"]:  # the free minimiser: qp computed its step
                xbar, ubar, eplan, step = r["fxbar"], r["fubar"], r["feplan"], float(r["fstep"][0])
            else:
                up.arg["dz"][:] = dz
                up()
                xbar, ubar, eplan, step = o["xbar"], o["ubar"], o["eplan"], float(o["step"][0])
            a["xbar"][:] = xbar
            a["ubar"][:] = ubar
            a["fresh"][0] = 0.0
            if self.tuning.sqp_converge and step < CONVERGE_TOL:
                break
        self.xbar = xbar.copy()
        self.ubar = ubar.copy()
        return it, total_iter, status, step, r["s0"][3:5, 3:5], eplan  # (views: read before the next sample)

    # -- helpers -----------------------------------------------------------------------------
    def _guess(self, x0: np.ndarray) -> None:
        """Initial iterate: the shifted previous solution, or a rollout of the held torque."""
        n = self.horizon
        if self.xbar is None or not math.isfinite(float(self.xbar.sum()) + float(self.ubar.sum())):
            self.ubar = np.tile(self.u_prev, (n, 1))
            xs = np.empty((n, NX))
            x = x0[None]
            for k in range(n):  # cold start only
                x = self.map.step(x, self.ubar[k:k + 1])
                xs[k] = x[0]
            self.xbar = xs
            self._fresh_shift = False
            return
        # keep the heading of the iterate on the same branch as the measured one
        turns = round((float(self.xbar[0, 2]) - float(x0[2])) / (2.0 * math.pi))
        if turns:
            self.xbar[:, 2] -= 2.0 * np.pi * turns

    def _prepare_next(self, tau: np.ndarray) -> None:
        """Store the command and shift the solution by one sample for the next step."""
        self.u_prev = np.asarray(tau, float).copy()
        self.xbar = self.xbar[self._shift]
        self.ubar = self.ubar[self._shift]
        self._fresh_shift = True

    def _limit(self, x0: np.ndarray, tau: np.ndarray, bw: np.ndarray):
        """Clip to the torque limits; keep the next wheel speeds within their limit on the
        nonlinear model (Newton corrections with ``bw`` (2, 2), the sensitivity of the first
        wheel speeds to the first torques).  Returns (tau, saturated, guard_acted)."""
        p = self.p
        tmax, wmax = p.max_torque, self._w_max
        tau = np.array([min(max(t, -tmax), tmax) for t in tau.tolist()])  # np.clip, without its dispatch
        guarded = False
        w_first = self.xbar[0, 3:5].tolist()
        w_pred = max(abs(w_first[0]), abs(w_first[1]))
        if self.qp.wheel and w_pred > wmax - GUARD_MARGIN:
            w_aim = wmax - WHEEL_GUARD_TOL
            for _ in range(6):
                w1 = self._predict(x0, tau)[3:5]
                if np.max(np.abs(w1)) <= w_aim:
                    break
                guarded = True
                tau = _guard_correction(tau, w1, bw, w_aim - 0.1 * WHEEL_GUARD_TOL, tmax)
        t = tau.tolist()
        at_torque = max(abs(t[0]), abs(t[1])) >= tmax * (1.0 - SATURATION_TOL)
        at_speed = self.qp.wheel and w_pred >= wmax - 1e-3
        return tau, bool(at_torque or at_speed or guarded), guarded

    def _fallback(self, inp: ControllerInputs, reason: str, x0: np.ndarray | None = None,
                  iterations: int = 0, qp_iterations: int = 0) -> ControllerOutputs:
        """Apply the shifted previous plan's next input, saturated; never raises."""
        p, n = self.p, self.horizon
        tmax = p.max_torque
        try:
            if self._backup is not None:  # the failed SQP may have moved the iterate
                self.xbar, self.ubar = (a.copy() for a in self._backup)
            plan_ok = (self.xbar is not None and self.ubar is not None
                       and np.isfinite(self.xbar).all() and np.isfinite(self.ubar).all())
            u_next = self.ubar[0] if plan_ok else self.u_prev
            tau = np.clip(np.nan_to_num(np.asarray(u_next, float)), -tmax, tmax)
            ref = np.nan_to_num(np.asarray(inp.ref, float))
            plan = np.zeros((PREVIEW, NX))
            if x0 is None:
                x0 = self._x0(inp)
            if np.isfinite(x0).all():
                plan[0] = tracking_error(x0, ref[self.rows[0]])
            if plan_ok:
                plan[1:n + 1] = self.errors(self.xbar, ref[self.rows[1:], :NX])
            plan[n + 1:] = plan[n]
            plan = np.nan_to_num(plan)
        except Exception:  # noqa: BLE001
            plan_ok = False
            tau = np.clip(np.nan_to_num(np.asarray(self.u_prev, float)), -tmax, tmax)
            plan = np.zeros((PREVIEW, NX))
        self._backup = None
        if plan_ok:
            self._prepare_next(tau)
        else:  # cold start next time
            self.u_prev = tau.copy()
            self.xbar = self.ubar = None
        saturated = bool(np.any(np.abs(tau) >= tmax * (1.0 - SATURATION_TOL)))
        return ControllerOutputs(tau=tau, plan_t0=inp.t + self.delay * self.ts, plan=plan,
                                 status=Status.FALLBACK, iterations=iterations, saturated=saturated,
                                 extra={"reason": reason, "qp_iterations": qp_iterations})


def nonlinear_mpc(params: RobotParams, step_size: float, settings: NMPCTuning, *, horizon: int,
                  formation_cost: bool, delay_steps: int, margin_sigmas: float = DEFAULT_MARGIN_SIGMAS,
                  resources: str | None = None) -> NonlinearMPC:
    """The ``nmpc`` kind's factory (:mod:`controllers.registry`): in an FMU (``resources`` its
    resources folder) the generated library bundled there, in-process the cached one."""
    codegen = "auto" if resources is None else Path(resources)
    return NonlinearMPC(params, step_size, settings, formation_cost, delay_steps, horizon, codegen=codegen,
                        margin_sigmas=margin_sigmas)
