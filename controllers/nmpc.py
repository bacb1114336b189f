"""Nonlinear MPC: multiple-shooting SQP on eq. 34, QPs solved by OSQP.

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
  free from the first linearisation); OSQP tolerances 1e-5 (absolute and
  relative), no polishing;
- run to convergence (``sqp_converge``): iterate until ``max|dz| < 1e-8`` or 50
  iterations, with tight OSQP tolerances (1e-7) and solution polishing (exact QP
  solutions once the active set is identified).

The QP is built once with its full sparsity pattern (``P`` and ``A`` in CSC,
explicit zeros kept); each iteration replaces ``q``, ``l``, ``u`` and the data of
``A`` (the Jacobians) and ``P`` (the terminal block), all entries, through
:mod:`controllers.qp` (the solver's state is then a function of the current
data, its rho and the warm start).  OSQP is warm-started with
``dz = 0`` and the previous duals shifted by one sample (zeros after a cold
start or a fallback).

Hidden state (:meth:`NonlinearMPC.get_state`, for FMU get/set state): the
torque being applied, the shifted previous solution (states, torques, duals),
the DARE cache (terminal weight, its linearisation point and rotation, the
last linearisation), the number of neighbours the QP was built for and OSQP's
rho.

Terminal cost (``terminal_cost``): ``P_f`` solves the discrete algebraic Riccati
equation (python-control ``control.dare``) of the RK4 map linearised at the
reference's last preview sample used by the horizon, with the weights Q and R
(the quasi-infinite-horizon cost of the paper's stability section: an LQR
cost-to-go, hence a local control Lyapunov function of the linearisation).
A DARE (~1 ms) is solved only when that linearisation point moved by more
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
speed limit one sample ahead, or the guard acted).

Failures never raise: if OSQP does not return "solved" or "solved
inaccurate", or the result is not finite, the controller applies the shifted
previous plan's next input, saturated to the limits (``status`` FALLBACK), and
restarts the warm start from that shifted plan.

Deviations from the paper (documented choices)
----------------------------------------------
- The paper does not give the NMPC's discretisation, solver or Ts: RK4 over
  Ts, multiple shooting, SQP / RTI with OSQP are this implementation's choices.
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
from dataclasses import dataclass, fields

import numpy as np
import scipy.sparse as spa

import control
import osqp

from wmr import robot
from wmr.config import ControllerConfig
from wmr.formation import tracking_error, wrap_angle
from wmr.params import RobotParams

from . import qp as qp_solver
from . import state as st
from .discretisation import NU, NX, RK4Map
from .interface import PREVIEW, ControllerInputs, ControllerOutputs, Status, check_common_arguments

#: run-to-convergence: stop when max |dz| is below this, or after CONVERGE_MAX_ITER iterations
CONVERGE_TOL = 1e-8
CONVERGE_MAX_ITER = 50
#: RK4 sub-steps per sample of the SQP prediction model
SQP_SUBSTEPS = 1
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

_OSQP_COMMON = dict(verbose=False, warm_starting=True, scaling=10, adaptive_rho=True,
                    adaptive_rho_interval=25, check_termination=5)
#: OSQP settings of the real-time iteration
RTI_SETTINGS = dict(_OSQP_COMMON, eps_abs=1e-5, eps_rel=1e-5, polishing=False, max_iter=4000)
#: OSQP settings when running the SQP to convergence
CONVERGE_SETTINGS = dict(_OSQP_COMMON, eps_abs=1e-7, eps_rel=1e-7, polishing=True,
                         polish_refine_iter=10, max_iter=20000)

_ACCEPTED = (osqp.SolverStatus.OSQP_SOLVED, osqp.SolverStatus.OSQP_SOLVED_INACCURATE)
_CFG = ControllerConfig()


@dataclass(frozen=True)
class NMPCTuning:
    """Weights and options of the NMPC (defaults: :class:`wmr.config.ControllerConfig`)."""

    q: tuple = _CFG.q  #: tracking weight Q = diag(q) on [x, y, phi, wR, wL]
    p: tuple = _CFG.p  #: formation weight P = diag(p) (the paper's L)
    r: tuple = _CFG.r  #: weight R = diag(r) on torque increments
    sqp_iterations: int = _CFG.sqp_iterations  #: SQP iterations per sample (1 = RTI)
    sqp_converge: bool = _CFG.sqp_converge  #: iterate to convergence instead
    terminal_cost: bool = _CFG.terminal_cost  #: DARE terminal cost
    wheel_speed_constraint: bool = _CFG.wheel_speed_constraint  #: |wR|, |wL| <= limit on predictions

    def __post_init__(self) -> None:
        for name, n in (("q", 5), ("p", 5), ("r", 2)):
            v = tuple(float(a) for a in getattr(self, name))
            if len(v) != n or not all(math.isfinite(a) and a >= 0 for a in v):
                raise ValueError(f"{name} must be {n} finite numbers >= 0, got {v!r}")
            object.__setattr__(self, name, v)
        if not all(a > 0 for a in self.r):
            raise ValueError(f"r must be > 0 (strictly convex QP in the torques), got {self.r!r}")
        if not 1 <= int(self.sqp_iterations) <= CONVERGE_MAX_ITER:
            raise ValueError(f"sqp_iterations must be 1..{CONVERGE_MAX_ITER}, got {self.sqp_iterations!r}")

    @classmethod
    def from_config(cls, cfg: ControllerConfig) -> "NMPCTuning":
        return cls(**{f.name: getattr(cfg, f.name) for f in fields(cls)})


class _QPLayout:
    """Sparsity pattern of the QP in ``dz = (dx_1..dx_N, du_0..du_{N-1})`` and where the
    changing values live in OSQP's CSC arrays."""

    def __init__(self, n: int, wheel: bool):
        self.n = n
        nx = NX * n
        self.nz = nx + NU * n
        ix = lambda k, i: NX * (k - 1) + i  # noqa: E731  (state x_k, k = 1..N)
        iu = lambda k, j: nx + NU * k + j  # noqa: E731  (input u_k, k = 0..N-1)
        rows, cols, const = [], [], []
        # dynamics rows 5k+i (x_{k+1}): +I on dx_{k+1}
        for k in range(n):
            for i in range(NX):
                rows.append(NX * k + i), cols.append(ix(k + 1, i)), const.append(1.0)
        # -A_k (k >= 1): X and Y columns are unit columns (constant), the rest dense
        for k in range(1, n):
            for i in range(2):
                rows.append(NX * k + i), cols.append(ix(k, i)), const.append(-1.0)
        n_const_a = len(rows)
        for k in range(1, n):  # order (k, i, c) = S[1:, :, 0:3].ravel()
            for i in range(NX):
                for c in range(3):
                    rows.append(NX * k + i), cols.append(ix(k, 2 + c)), const.append(0.0)
        for k in range(n):  # order (k, i, j) = S[:, :, 3:5].ravel()
            for i in range(NX):
                for j in range(NU):
                    rows.append(NX * k + i), cols.append(iu(k, j)), const.append(0.0)
        n_var_end = len(rows)
        # input bounds
        r0 = NX * n
        for k in range(n):
            for j in range(NU):
                rows.append(r0 + NU * k + j), cols.append(iu(k, j)), const.append(1.0)
        self.m = r0 + NU * n
        if wheel:
            for k in range(1, n + 1):
                for i in range(2):
                    rows.append(self.m + 2 * (k - 1) + i), cols.append(ix(k, 3 + i)), const.append(1.0)
            self.m += 2 * n
        self.wheel = wheel
        self.a_rows = np.array(rows)
        self.a_cols = np.array(cols)
        perm = _csc_positions(self.a_rows, self.a_cols, (self.m, self.nz))
        self.a_indptr, self.a_indices, pos = perm
        self.a_const = np.zeros(len(rows))
        self.a_const[pos] = const
        var_pos = pos[n_const_a:n_var_end]
        order = np.argsort(var_pos)
        self.a_var_idx = var_pos[order]  #: CSC positions of the Jacobian entries, sorted
        self.a_var_order = order  #: Jacobian value vector -> sorted CSC order
        # Hessian (upper triangle): x_1..x_{N-1} diagonal, x_N full 5x5, u tri-diagonal blocks
        prow, pcol = [], []
        for k in range(1, n):
            for i in range(NX):
                prow.append(ix(k, i)), pcol.append(ix(k, i))
        n_diag = len(prow)
        for i in range(NX):
            for c in range(i, NX):
                prow.append(ix(n, i)), pcol.append(ix(n, c))
        n_term_end = len(prow)
        for k in range(n):
            for j in range(NU):
                prow.append(iu(k, j)), pcol.append(iu(k, j))
        for k in range(n - 1):
            for j in range(NU):
                prow.append(iu(k, j)), pcol.append(iu(k + 1, j))
        self.p_rows, self.p_cols = np.array(prow), np.array(pcol)
        self.p_indptr, self.p_indices, ppos = _csc_positions(self.p_rows, self.p_cols, (self.nz, self.nz))
        self.p_pos = ppos  #: COO entry -> CSC position
        self.n_x_diag = n_diag
        tpos = ppos[n_diag:n_term_end]
        torder = np.argsort(tpos)
        self.p_term_idx = tpos[torder]
        self.p_term_order = torder
        self.term_iu = np.triu_indices(NX)

    def hessian_values(self, w_stage: np.ndarray, w_term: np.ndarray, r: np.ndarray) -> np.ndarray:
        """CSC data of P for stage weights ``w_stage`` (5,) (diagonal), terminal (5, 5) and R (2,)."""
        n = self.n
        vals = [np.tile(2.0 * w_stage, n - 1), 2.0 * w_term[self.term_iu]]
        ud = np.tile(4.0 * r, n)
        ud[-NU:] = 2.0 * r
        vals += [ud, np.tile(-2.0 * r, n - 1)]
        coo = np.concatenate(vals)
        data = np.empty_like(coo)
        data[self.p_pos] = coo
        return data


def _csc_positions(rows, cols, shape):
    """CSC structure (indptr, indices) of the pattern and the CSC position of each entry."""
    marker = np.arange(1, len(rows) + 1, dtype=float)
    m = spa.coo_matrix((marker, (rows, cols)), shape=shape).tocsc()
    m.sort_indices()
    if m.nnz != len(rows):
        raise AssertionError("duplicate entries in the QP pattern")
    pos = np.empty(len(rows), dtype=np.int64)
    pos[m.data.astype(np.int64) - 1] = np.arange(m.nnz)
    return m.indptr.copy(), m.indices.copy(), pos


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


class NonlinearMPC:
    """Multiple-shooting nonlinear MPC (SQP / real-time iteration on OSQP).

    Parameters
    ----------
    params : RobotParams
    step_size : float  sample time Ts [s]
    tuning : NMPCTuning
    formation_cost : bool  include the formation term over the neighbours' plans
    delay_steps : int  0 (Gauss-Seidel) or 1 (Jacobi: command applies one sample later)
    horizon : int  Np, 1..PREVIEW-1
    substeps : int  RK4 steps per sample of the prediction model
    """

    def __init__(self, params: RobotParams, step_size: float, tuning: NMPCTuning = NMPCTuning(),
                 formation_cost: bool = True, delay_steps: int = 1, horizon: int = 10,
                 substeps: int = SQP_SUBSTEPS):
        check_common_arguments(step_size, horizon, delay_steps)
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
        self.layout = _QPLayout(n, tuning.wheel_speed_constraint)
        #: reference rows used for x_0..x_N
        self.rows = np.clip(self.delay + np.arange(n + 1), 0, PREVIEW - 1)
        self._shift = np.minimum(np.arange(1, n + 1), n - 1)
        lay = self.layout
        dual_blocks = [np.arange(NX * n).reshape(n, NX), NX * n + np.arange(NU * n).reshape(n, NU)]
        if lay.wheel:
            dual_blocks.append((NX + NU) * n + np.arange(2 * n).reshape(n, 2))
        self._dual_shift = np.concatenate([b[self._shift].ravel() for b in dual_blocks])
        self._lim_u = np.full(NU * n, params.max_torque)
        self._lim_w = np.full(2 * n, params.max_wheel_speed)
        self.settings = CONVERGE_SETTINGS if tuning.sqp_converge else RTI_SETTINGS
        self.max_iter = CONVERGE_MAX_ITER if tuning.sqp_converge else int(tuning.sqp_iterations)
        self.solver: osqp.OSQP | None = None
        self._n_nb = -1  # neighbours the Hessian was built for
        self._rho: float | None = None  # rho for the next QP setup (a restored state)
        self.reset()

    # -- state -------------------------------------------------------------------------
    def reset(self) -> None:
        """Forget the previous solution (next step is a cold start)."""
        self.u_prev = np.zeros(NU)
        self.xbar: np.ndarray | None = None  # (N, 5) x_1..x_N
        self.ubar: np.ndarray | None = None  # (N, 2) u_0..u_{N-1}
        self.dual: np.ndarray | None = None
        self.terminal_weight: np.ndarray | None = None  #: current P_f (5, 5)
        self.terminal_linearisation = None  #: (A, B) of the last DARE
        self._term_key: np.ndarray | None = None
        self._term_base: np.ndarray | None = None
        self._term_turn = 0.0
        self.dare_count = 0  #: number of DARE solutions computed
        self._fresh_shift = False
        self._backup = None

    def get_state(self) -> dict:
        """Everything that affects the next outputs (module docstring), JSON-serialisable."""
        lin = self.terminal_linearisation
        rho = qp_solver.current_rho(self.solver) if self.solver is not None else self._rho
        return {
            "kind": "NonlinearMPC",
            "u_prev": st.dump(self.u_prev),
            "xbar": st.dump(self.xbar),
            "ubar": st.dump(self.ubar),
            "dual": st.dump(self.dual),
            "fresh_shift": bool(self._fresh_shift),
            "backup": None if self._backup is None else [st.dump(a) for a in self._backup],
            "terminal_weight": st.dump(self.terminal_weight),
            "terminal_linearisation": None if lin is None else [st.dump(a) for a in lin],
            "term_key": st.dump(self._term_key),
            "term_base": st.dump(self._term_base),
            "term_turn": float(self._term_turn),
            "dare_count": int(self.dare_count),
            "n_nb": int(self._n_nb),
            "rho": None if rho is None else float(rho),
        }

    def set_state(self, state: dict) -> None:
        """Restore a :meth:`get_state` result of a controller with the same parameters (the
        dict is neither mutated nor kept); OSQP is set up afresh, with the saved rho, at the
        next step."""
        keys = ["u_prev", "xbar", "ubar", "dual", "fresh_shift", "backup", "terminal_weight",
                "terminal_linearisation", "term_key", "term_base", "term_turn", "dare_count",
                "n_nb", "rho"]
        st.fields(state, "NonlinearMPC", keys)
        n, m = self.horizon, self.layout.m
        lin, backup = state["terminal_linearisation"], state["backup"]
        rho = state["rho"]
        if rho is not None and not (isinstance(rho, (int, float)) and math.isfinite(rho) and rho > 0):
            raise ValueError(f"rho must be a finite number > 0 or None, got {rho!r}")
        values = dict(
            u_prev=st.load(state["u_prev"], (NU,), "u_prev"),
            xbar=st.load(state["xbar"], (n, NX), "xbar"),
            ubar=st.load(state["ubar"], (n, NU), "ubar"),
            dual=st.load(state["dual"], (m,), "dual"),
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
            _n_nb=int(state["n_nb"]),
            _rho=None if rho is None else float(rho),
        )
        for name, value in values.items():
            setattr(self, name, value)
        self.solver = None

    # -- problem data --------------------------------------------------------------------
    def neighbour_errors(self, inp: ControllerInputs) -> np.ndarray:
        """Neighbours' predicted tracking errors at the times of x_1..x_N, shape (M, N, 5)."""
        nb_t0 = np.asarray(inp.nb_plan_t0, float)
        m, n = len(nb_t0), self.horizon
        if m == 0:
            return np.zeros((0, n, NX))
        tk = inp.t + (self.delay + np.arange(1, n + 1)) * self.ts
        r = np.rint((tk[None, :] - nb_t0[:, None]) / self.ts)
        r = np.clip(np.nan_to_num(r), 0, PREVIEW - 1).astype(np.intp)
        ej = np.asarray(inp.nb_plan, float)[np.arange(m)[:, None], r]
        none = nb_t0 < 0
        if np.any(none):
            now = tracking_error(np.asarray(inp.nb_state, float)[none], np.asarray(inp.nb_ref, float)[none])
            ej[none] = now[:, None, :]
        return ej

    def _terminal(self, row: np.ndarray) -> tuple[np.ndarray, bool]:
        """P_f for the reference row ``row`` (7,); returns (P_f, changed).

        A DARE is solved only when the linearisation point moved by more than
        :data:`TERMINAL_RELINEARISE`; in between, the last solution is rotated with the
        reference heading (exact for the dynamics, which are equivariant under rotations
        of the plane; only Q's x/y anisotropy is not rotated).
        """
        p = self.p
        xl = np.array(row[:NX], float)
        ul = np.array(row[NX:NX + NU], float)
        v, om = robot.body_velocity(xl, p)
        if not v >= REST_SPEED:
            xl[3], xl[4] = robot.wheel_speeds(REST_SPEED, om, p)
        key = np.array([xl[2], xl[3], xl[4], ul[0], ul[1]])
        if self._term_key is not None:
            dk = np.abs(key - self._term_key)
            turn = float(wrap_angle(key[0] - self._term_key[0]))
            tol = TERMINAL_RELINEARISE
            w_tol = tol[1] * max(abs(self._term_key[1]), abs(self._term_key[2]))
            if abs(turn) <= tol[0] and max(dk[1], dk[2]) <= w_tol and max(dk[3], dk[4]) <= tol[2]:
                if turn == self._term_turn:
                    return self.terminal_weight, False
                rot = np.eye(NX)
                c, s = math.cos(turn), math.sin(turn)
                rot[:2, :2] = ((c, -s), (s, c))
                self.terminal_weight = rot @ self._term_base @ rot.T
                self._term_turn = turn
                return self.terminal_weight, True
        _, a, b = self.map.linearise(xl, ul)
        try:
            pf, _, _ = control.dare(a, b, np.diag(self.qd), np.diag(self.rd))
            pf = 0.5 * (pf + pf.T)
            if not np.all(np.isfinite(pf)):
                raise ValueError("non-finite DARE solution")
        except Exception:  # noqa: BLE001  (not stabilisable / detectable): keep the previous weight
            pf = self.terminal_weight if self.terminal_weight is not None else np.diag(self.qd)
        self.dare_count += 1
        self._term_key = key
        self._term_base = pf
        self._term_turn = 0.0
        self.terminal_weight = pf
        self.terminal_linearisation = (a, b)
        return pf, True

    def _ensure_qp(self, n_nb: int) -> None:
        """Set up OSQP once, again if the number of neighbours changed (the duals are then
        dropped), or after :meth:`set_state` (with the saved rho)."""
        if self.solver is not None and n_nb == self._n_nb:
            return
        lay = self.layout
        if n_nb != self._n_nb:
            self.dual = None
        self._n_nb = n_nb
        self._w_stage = self.qd + n_nb * self.pd
        self._w_form = n_nb * np.diag(self.pd)
        self._a_data = lay.a_const.copy()
        pmat = spa.csc_matrix((self._hessian_data(self.terminal_weight), lay.p_indices, lay.p_indptr),
                              shape=(lay.nz, lay.nz))
        amat = spa.csc_matrix((self._a_data.copy(), lay.a_indices, lay.a_indptr), shape=(lay.m, lay.nz))
        self.solver = qp_solver.setup(pmat, None, amat, np.full(lay.m, -np.inf), np.full(lay.m, np.inf),
                                      self.settings, self._rho)
        self._rho = None

    def _hessian_data(self, pf: np.ndarray | None) -> np.ndarray:
        """CSC data of the QP's P for the terminal weight ``pf`` (None: Q)."""
        w_term = (pf if pf is not None and self.tuning.terminal_cost else np.diag(self.qd)) + self._w_form
        return self.layout.hessian_values(self._w_stage, w_term, self.rd)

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
            x = robot.step(x, self.u_prev, self.ts, self.p, substeps=PREDICTION_SUBSTEPS)
        return x

    def _compute(self, inp: ControllerInputs) -> ControllerOutputs:
        n, lay = self.horizon, self.layout
        ref = np.asarray(inp.ref, float)
        x0 = self._x0(inp)
        if not (np.all(np.isfinite(x0)) and np.all(np.isfinite(ref))):
            return self._fallback(inp, "non-finite state or reference")
        rr = ref[self.rows]
        xr = rr[1:, :NX]
        ej = self.neighbour_errors(inp) if self.formation_cost else np.zeros((0, n, NX))
        n_nb = len(ej)
        pf, pf_new = self._terminal(rr[-1]) if self.tuning.terminal_cost else (None, False)
        self._ensure_qp(n_nb)
        p_data = self._hessian_data(pf)
        a_data = self._a_data
        self._guess(x0)
        xbar, ubar = self.xbar, self.ubar
        self._backup = (xbar.copy(), ubar.copy())
        xs = np.empty((n, NX))
        xs[0] = x0
        lim_u, lim_w = self._lim_u, self._lim_w
        qx = 2.0 * self.qd
        qf = 2.0 * self.pd
        r2 = 2.0 * self.rd
        y = self.dual[self._dual_shift] if self.dual is not None else np.zeros(lay.m)
        e_star = self.terminal_target(ej)
        total_iter, it, step = 0, 0, math.inf
        status = None
        while it < self.max_iter:
            xs[1:] = xbar[:-1]
            f, s = self.map.linearise_compact(xs, ubar)
            if self._fresh_shift:
                xbar[-1] = f[-1]  # shifted guess: last state = F(previous x_N, previous u_{N-1})
                self._fresh_shift = False
            e = xbar - xr
            e[:, 2] = wrap_angle(e[:, 2])
            gx = qx * e
            if pf is not None:
                gx[-1] = 2.0 * (pf @ (e[-1] - e_star))
            if n_nb:
                dd = e[None] - ej
                dd[..., 2] = wrap_angle(dd[..., 2])
                gx += qf * dd.sum(axis=0)
            du = np.diff(np.vstack([self.u_prev, ubar]), axis=0)
            gdu = r2 * du
            gu = gdu.copy()
            gu[:-1] -= gdu[1:]
            q = np.concatenate([gx.ravel(), gu.ravel()])
            dyn = (f - xbar).ravel()
            uf = ubar.ravel()
            parts_l, parts_u = [dyn, -lim_u - uf], [dyn, lim_u - uf]
            if lay.wheel:
                wf = xbar[:, 3:5].ravel()
                parts_l.append(-lim_w - wf)
                parts_u.append(lim_w - wf)
            lo, hi = np.concatenate(parts_l), np.concatenate(parts_u)
            avals = -np.concatenate([s[1:, :, 0:3].ravel(), s[:, :, 3:5].ravel()])
            a_data[lay.a_var_idx] = avals[lay.a_var_order]
            qp_solver.update(self.solver, q, lo, hi, p_data, a_data)
            self.solver.warm_start(x=np.zeros(lay.nz), y=y)
            res = self.solver.solve(raise_error=False)
            status = res.info.status_val
            total_iter += int(res.info.iter)
            it += 1
            dz = res.x
            if status not in _ACCEPTED or not np.all(np.isfinite(dz)):
                return self._fallback(inp, f"OSQP: {res.info.status}", x0=x0, iterations=it,
                                      osqp_iterations=total_iter)
            y = res.y
            xbar += dz[:NX * n].reshape(n, NX)
            ubar += dz[NX * n:].reshape(n, NU)
            step = float(np.max(np.abs(dz)))
            if self.tuning.sqp_converge and step < CONVERGE_TOL:
                break
        self.dual = y.copy()
        tau, saturated, guarded = self._limit(x0, ubar[0].copy(), s[0])
        e_plan = self.errors(xbar, xr)
        plan = np.empty((PREVIEW, NX))
        plan[0] = tracking_error(x0, rr[0])
        plan[1:n + 1] = e_plan
        plan[n + 1:] = e_plan[-1]
        if not (np.all(np.isfinite(plan)) and np.all(np.isfinite(tau))):
            return self._fallback(inp, "non-finite solution", x0=x0)
        extra = {"osqp_iterations": total_iter, "qp_status": str(osqp.SolverStatus(status).name),
                 "step_norm": step, "terminal_updated": pf_new, "guard": guarded,
                 "x0": x0, "xbar": xbar.copy(), "ubar": ubar.copy()}
        self._backup = None
        self._prepare_next(tau)
        return ControllerOutputs(tau=tau, plan_t0=inp.t + self.delay * self.ts, plan=plan,
                                 status=Status.SATURATED if saturated else Status.OK,
                                 iterations=it, saturated=saturated, extra=extra)

    # -- helpers -----------------------------------------------------------------------------
    def _guess(self, x0: np.ndarray) -> None:
        """Initial iterate: the shifted previous solution, or a rollout of the held torque."""
        n = self.horizon
        if self.xbar is None or not (np.all(np.isfinite(self.xbar)) and np.all(np.isfinite(self.ubar))):
            self.ubar = np.tile(self.u_prev, (n, 1))
            xs = np.empty((n, NX))
            x = x0[None]
            for k in range(n):  # cold start only
                x = self.map.step(x, self.ubar[k:k + 1])
                xs[k] = x[0]
            self.xbar = xs
            self.dual = None
            self._fresh_shift = False
            return
        # keep the heading of the iterate on the same branch as the measured one
        turns = np.rint((self.xbar[0, 2] - x0[2]) / (2.0 * np.pi))
        if turns:
            self.xbar[:, 2] -= 2.0 * np.pi * turns

    def _prepare_next(self, tau: np.ndarray) -> None:
        """Store the command and shift the solution by one sample for the next step."""
        self.u_prev = np.asarray(tau, float).copy()
        self.xbar = self.xbar[self._shift]
        self.ubar = self.ubar[self._shift]
        self._fresh_shift = True

    def _limit(self, x0: np.ndarray, tau: np.ndarray, s0: np.ndarray):
        """Clip to the torque limits; keep the next wheel speeds within their limit on the
        nonlinear model (Newton corrections).  Returns (tau, saturated, guard_acted)."""
        p = self.p
        tmax, wmax = p.max_torque, p.max_wheel_speed
        tau = np.clip(tau, -tmax, tmax)
        guarded = False
        if self.layout.wheel and np.max(np.abs(self.xbar[0, 3:5])) > wmax - GUARD_MARGIN:
            bw = s0[3:5, 3:5]  # d w_1 / d u_0 (at the linearisation point: Newton-like)
            w_aim = wmax - WHEEL_GUARD_TOL
            for _ in range(6):
                w1 = robot.step(x0, tau, self.ts, p, substeps=PREDICTION_SUBSTEPS)[3:5]
                if np.max(np.abs(w1)) <= w_aim:
                    break
                guarded = True
                tau = _guard_correction(tau, w1, bw, w_aim - 0.1 * WHEEL_GUARD_TOL, tmax)
        at_torque = bool(np.any(np.abs(tau) >= tmax * (1.0 - SATURATION_TOL)))
        at_speed = bool(self.layout.wheel and np.any(np.abs(self.xbar[0, 3:5]) >= wmax - 1e-3))
        return tau, at_torque or at_speed or guarded, guarded

    def _fallback(self, inp: ControllerInputs, reason: str, x0: np.ndarray | None = None,
                  iterations: int = 0, osqp_iterations: int = 0) -> ControllerOutputs:
        """Apply the shifted previous plan's next input, saturated; never raises."""
        p, n = self.p, self.horizon
        tmax = p.max_torque
        try:
            if self._backup is not None:  # the failed SQP may have moved the iterate
                self.xbar, self.ubar = (a.copy() for a in self._backup)
            plan_ok = (self.xbar is not None and self.ubar is not None
                       and np.all(np.isfinite(self.xbar)) and np.all(np.isfinite(self.ubar)))
            u_next = self.ubar[0] if plan_ok else self.u_prev
            tau = np.clip(np.nan_to_num(np.asarray(u_next, float)), -tmax, tmax)
            ref = np.nan_to_num(np.asarray(inp.ref, float))
            plan = np.zeros((PREVIEW, NX))
            if x0 is None:
                x0 = self._x0(inp)
            if np.all(np.isfinite(x0)):
                plan[0] = tracking_error(x0, ref[self.rows[0]])
            if plan_ok:
                plan[1:n + 1] = self.errors(self.xbar, ref[self.rows[1:], :NX])
            plan[n + 1:] = plan[n]
            plan = np.nan_to_num(plan)
        except Exception:  # noqa: BLE001
            plan_ok = False
            tau = np.clip(np.nan_to_num(np.asarray(self.u_prev, float)), -tmax, tmax)
            plan = np.zeros((PREVIEW, NX))
        self.dual = None
        self._backup = None
        if plan_ok:
            self._prepare_next(tau)
        else:  # cold start next time
            self.u_prev = tau.copy()
            self.xbar = self.ubar = None
        saturated = bool(np.any(np.abs(tau) >= tmax * (1.0 - SATURATION_TOL)))
        return ControllerOutputs(tau=tau, plan_t0=inp.t + self.delay * self.ts, plan=plan,
                                 status=Status.FALLBACK, iterations=iterations, saturated=saturated,
                                 extra={"reason": reason, "osqp_iterations": osqp_iterations})
