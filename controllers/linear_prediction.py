"""Shared machinery of the two linear MPCs (``mpc`` and ``laguerre``): the paper's
augmented incremental model (eqs. 59-68) along the reference preview, its
prediction matrices, the constraint rows (eqs. 72-78), the formation term
(eqs. 56, 70) and a fixed-sparsity OSQP wrapper.

Error model
-----------
Robot i's tracking error ``e = x - x_ref`` (heading wrapped) and input deviation
``u~ = u - u_ref`` (``u_ref`` is the planner's feedforward torque) obey, to first
order about reference sample k,

    e(k+1) = A_k e(k) + B_k u~(k),

with ``A_k, B_k`` the exact zero-order-hold discretisation of the *exact*
Jacobian of eq. 34 (:func:`wmr.robot.jacobian`, not eq. 38's small-angle form)
at ``(x_ref(k), u_ref(k))``: ``[[A_k, B_k], [0, I]] = expm([[A, B], [0, 0]] Ts)``
(:func:`zoh`).  Deviation from the paper: eq. 58 uses Euler, ``I + Ts A`` and
``Ts B``; Euler's ``B_k`` has zero position rows, so a torque would not move the
robot within its first sample, and it is first-order accurate only.  The ZOH
series is summed to machine precision (a batched Taylor series, far faster than
``scipy.linalg.expm`` here; ``expm`` is used when ``|A Ts|`` is not small).

Augmented incremental model (eq. 64), LTV
-----------------------------------------
State ``xi(k) = [De(k); e(k)]`` (10), ``De(k) = e(k) - e(k-1)``, input
``Du(k) = u~(k) - u~(k-1)`` (the increment the paper's R weights), output
``y = e`` (C_m = I: Q and P weigh all five error components)::

    xi(k+1) = [[A_k, 0], [A_k, I]] xi(k) + [[B_k], [B_k]] Du(k),   y(k) = [0 I] xi(k)

For an LTI model this is exactly eq. 64.  Along a time-varying reference it
neglects ``(A_k - A_{k-1}) e(k-1)`` (the change of the Jacobian over one
sample times the error): the usual LTV velocity form.  Its merit is that the
measured increment ``De`` carries the robot's actual motion (including drift
the linearisation about the reference gets wrong, and constant disturbances:
the model has the integrators of eq. 64).  ``Y = F xi(0) + Phi DU`` (eqs.
66-68) is built by the recursion of :func:`prediction_matrices`; the free
response ``F xi(0)`` and ``Phi`` are exactly what stepping the model gives.

Both controllers parameterise the ``Np`` increments as ``DU = S theta``: the
standard MPC with ``S = [I; 0]`` (Nc free increments, later ones zero), the
Laguerre MPC with the discrete Laguerre functions (:func:`laguerre_parameterisation`).

Cost (eq. 70, with Rs = 0 in error coordinates)::

    J = sum_{k=1..Np} [ e_k' Q e_k + sum_j (e_k - e_j,k)' P (e_k - e_j,k) ] + sum_{k=0..Np-1} Du_k' R Du_k

``e_j,k`` is neighbour j's latest published plan of predicted tracking errors
sampled at the same time (row r of a plan is at ``plan_t0 + r Ts``; before a
neighbour has published, its current error is held; :func:`neighbour_errors`).
With Rs = 0 the unconstrained optimum is the paper's closed form
``DU* = -(Phi'(Q + m P)Phi + R)^-1 Phi'[Q F xi + P sum_j (F xi - E_j)]``.

Constraints, all hard (:func:`constraint_rows`): ``|Du| <= du_max`` (eq. 72;
the paper gives no value: ``du_max = max_torque`` per sample),
``|u_ref + u~| <= max_torque`` (eqs. 73, 76) on every sample of the horizon
and, optionally, ``|w_ref + e_w| <= guard_k * max_wheel_speed`` (eqs. 74, 76)
on every predicted sample.  ``guard_k`` (:func:`wheel_speed_guards`, 0.99 on
the first sample rising to 0.995 on the last) leaves room for the
linearisation error; the applied command is finally checked against the
nonlinear model one step ahead (:func:`limit_wheel_speeds`), so the plant's
wheel speeds stay within the limit even where the linear prediction is off.
On an estimated state ``max_wheel_speed`` in both is replaced, sample by
sample, by the limit tightened by ``margin_sigmas`` standard deviations of the
estimate (:func:`controllers.interface.tightened_wheel_speed_limit`).

Delay compensation (``delay_steps = 1``, Jacobi stepping): as in feedback
linearisation, the state is predicted one sample ahead with the command being
applied and the optimisation starts there, on reference rows shifted by one
(:meth:`IncrementalMPC.initial_state`).

OSQP: the sparse problem (P dense upper triangle, A with the structural
pattern of the parameterisation) is set up once; every sample only updates
``q, l, u, Px, Ax`` (all of them, through :mod:`controllers.qp`, which keeps the
solver's state a function of the current data, its rho and the warm start) and
warm-starts from the shifted previous primal and dual solution
(:class:`FixedPatternQP`).  eps 1e-5, polishing off, at most 10000
iterations.  Any status other than solved / solved-inaccurate (or an
exception) gives ``status = FALLBACK``: the previous plan's next input,
saturated, and the previous plan shifted; the run goes on.

Hidden state (:meth:`IncrementalMPC.get_state`, for FMU get/set state): the
torque being applied, the last one-step model prediction (the disturbance-offset
estimate of the delay compensation) or, without delay, the last measured error
and reference torque, the last plan and planned torques, the fallback counter,
the last :class:`Prediction`, and the QP's warm start and rho.

Outputs: the plan is the linear prediction ``Y`` of the optimum (row 0 the
error at the first optimised sample, rows beyond Np repeat row Np);
``saturated`` (status 1) means a limit binds on the applied sample: a torque at
its bound, the first predicted wheel speed at its bound, or the one-step check
changed the command.

Deviations from the paper, in one place: exact Jacobian instead of eq. 38;
ZOH instead of Euler (eq. 58); LTV along the preview instead of one model;
output matrix C_m = I; ``du_max = max_torque``; the wheel-speed guards; the
one-step nonlinear wheel-speed check; the delay compensation; merged
identical torque rows (:func:`row_groups`).  Weights, Np, the constraint set
and the cost are the paper's.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import daqp
import numpy as np
import osqp
import scipy.linalg
import scipy.sparse as sp

from wmr import robot
from wmr.formation import tracking_error, wrap_angle
from wmr.params import RobotParams

from . import avoidance
from . import qp as qp_solver
from . import state as st
from .discretisation import RK4Map
from .interface import (DEFAULT_MARGIN_SIGMAS, PREVIEW, ControllerInputs, ControllerOutputs, Status,
                        check_common_arguments, check_margin, tightened_wheel_speed_limit)
from .nmpc import _CondensedQP

NX = robot.NX  #: error states
NU = robot.NU  #: inputs
NA = 2 * NX  #: augmented states [De; e]
#: RK4 sub-steps of the one-step prediction (delay compensation) and the wheel-speed check
PREDICTION_SUBSTEPS = 4
#: predicted wheel speeds are held within this fraction of the limit (linearisation margin)
#: on the first predicted sample, rising to WHEEL_SPEED_GUARD_END on the last (:func:`wheel_speed_guards`)
WHEEL_SPEED_GUARD = 0.99
WHEEL_SPEED_GUARD_END = 0.995
#: the applied command keeps the nonlinear one-step wheel speed within this fraction
WHEEL_SPEED_CHECK = 1.0 - 1e-5
#: Taylor terms of the ZOH series; accurate to ~1e-16 for |A Ts| <= TAYLOR_NORM
TAYLOR_TERMS = 14
TAYLOR_NORM = 1.0
#: OSQP settings (polish off; warm-started)
OSQP_SETTINGS = dict(eps_abs=1e-5, eps_rel=1e-5, max_iter=10000, polishing=False, verbose=False,
                     warm_starting=True, adaptive_rho=True, check_termination=5)
#: OSQP statuses accepted as a solution
ACCEPTED = (osqp.SolverStatus.OSQP_SOLVED, osqp.SolverStatus.OSQP_SOLVED_INACCURATE)


# --------------------------------------------------------------------------- model
def zoh(a: np.ndarray, b: np.ndarray, ts: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact zero-order-hold discretisation of ``x' = a x + b u`` over ``ts``.

    Parameters
    ----------
    a : (..., n, n), b : (..., n, m)
    ts : float  sample time [s]

    Returns
    -------
    ad : (..., n, n) ``expm(a ts)``;  bd : (..., n, m) ``int_0^ts expm(a s) ds b``
    """
    a = np.asarray(a, float)
    b = np.asarray(b, float)
    at = a * ts
    n = a.shape[-1]
    eye = np.eye(n)
    if at.size and np.max(np.sum(np.abs(at), axis=-1)) > TAYLOR_NORM:
        m = a.shape[-1] + b.shape[-1]
        big = np.zeros(a.shape[:-2] + (m, m))
        big[..., :n, :n] = at
        big[..., :n, n:] = b * ts
        e = np.array([scipy.linalg.expm(mm) for mm in big.reshape(-1, m, m)]).reshape(big.shape)
        return e[..., :n, :n], e[..., :n, n:]
    # psi = sum_k (a ts)^k / (k+1)!  by Horner; ad = I + a ts psi, bd = ts psi b
    psi = np.broadcast_to(eye, at.shape).copy()
    for k in range(TAYLOR_TERMS, 0, -1):
        psi = eye + (at @ psi) / (k + 1)
    return eye + at @ psi, ts * (psi @ b)


def linearise(ref: np.ndarray, p: RobotParams, ts: float) -> tuple[np.ndarray, np.ndarray]:
    """ZOH-discretised exact Jacobians ``(A_k, B_k)`` of eq. 34 at reference rows ``ref`` (K, 7).

    Returns (K, 5, 5) and (K, 5, 2).
    """
    ref = np.asarray(ref, float)
    a, b = robot.jacobian(ref[:, :NX], ref[:, NX:NX + NU], p)
    return zoh(a, b, ts)


def augment(ad: np.ndarray, bd: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Augmented incremental matrices of eq. 64 with C_m = I: (K, 10, 10), (K, 10, 2)."""
    k = ad.shape[0]
    aa = np.zeros((k, NA, NA))
    aa[:, :NX, :NX] = ad
    aa[:, NX:, :NX] = ad
    aa[:, NX:, NX:] = np.eye(NX)
    ba = np.concatenate([bd, bd], axis=1)
    return aa, ba


#: output matrix of the augmented model: y = e
C_AUG = np.hstack([np.zeros((NX, NX)), np.eye(NX)])


def prediction_matrices(aa: np.ndarray, ba: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``Y = F xi(0) + Phi DU`` for ``Y = [y(1); ..; y(Np)]`` and ``DU = [Du(0); ..; Du(Np-1)]``.

    Parameters
    ----------
    aa, ba : (Np, 10, 10), (Np, 10, 2)  augmented model at samples 0..Np-1

    Returns
    -------
    F : (5 Np, 10);  Phi : (5 Np, 2 Np), block lower triangular (eq. 68 for LTV)
    """
    n = aa.shape[0]
    psi = np.eye(NA)
    gam = np.zeros((NA, NU * n))
    f = np.empty((NX * n, NA))
    phi = np.empty((NX * n, NU * n))
    for j in range(n):
        psi = aa[j] @ psi
        gam = aa[j] @ gam
        gam[:, NU * j:NU * j + NU] += ba[j]
        f[NX * j:NX * j + NX] = psi[NX:]
        phi[NX * j:NX * j + NX] = gam[NX:]
    return f, phi


def phi_pattern(n: int) -> np.ndarray:
    """Structural non-zeros of ``Phi`` (5 n, 2 n): y(j+1) depends on Du(0..j)."""
    blocks = np.tril(np.ones((n, n), bool))
    return np.kron(blocks, np.ones((NX, NU), bool))


# --------------------------------------------------------------------------- parameterisations
def mpc_parameterisation(n_p: int, n_c: int) -> np.ndarray:
    """``DU = S theta`` with ``theta`` the first Nc increments, later ones zero: (2 Np, 2 Nc)."""
    s = np.zeros((NU * n_p, NU * n_c))
    s[:NU * n_c] = np.eye(NU * n_c)
    return s


def laguerre_network(a: float, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Discrete Laguerre network (Wang 2009, ch. 3): ``L(k+1) = A_l L(k)``.

    Returns ``A_l`` (n, n) and ``L(0)`` (n,) with ``beta = 1 - a^2``::

        L(0) = sqrt(beta) [1, -a, a^2, ..., (-a)^(n-1)]
        A_l[i, i] = a,  A_l[i, j] = (-a)^(i-j-1) beta  for i > j
    """
    beta = 1.0 - a * a
    al = np.zeros((n, n))
    for i in range(n):
        al[i, i] = a
        for j in range(i):
            al[i, j] = (-a) ** (i - j - 1) * beta
    l0 = math.sqrt(beta) * np.array([(-a) ** i for i in range(n)])
    return al, l0


def laguerre_functions(a: float, n: int, n_p: int) -> np.ndarray:
    """``L(k)^T`` for k = 0..Np-1 as rows: (Np, n)."""
    al, l0 = laguerre_network(a, n)
    out = np.empty((n_p, n))
    lk = l0
    for k in range(n_p):
        out[k] = lk
        lk = al @ lk
    return out


def laguerre_parameterisation(a: float, n: int, n_p: int) -> np.ndarray:
    """``DU = S eta``: ``Du_m(k) = L(k)^T eta_m`` for each input m: (2 Np, 2 n).

    ``eta = [eta_R (n); eta_L (n)]``.  With ``a = 0``, ``L(k)`` is the k-th unit
    vector: ``S`` is the standard MPC's with Nc = n (up to the column order).
    """
    lf = laguerre_functions(a, n, n_p)
    s = np.zeros((NU * n_p, NU * n))
    for m in range(NU):
        s[m::NU, m * n:(m + 1) * n] = lf
    return s


# --------------------------------------------------------------------------- formation term
def neighbour_errors(inp: ControllerInputs, times: np.ndarray, ts: float) -> np.ndarray:
    """Neighbours' predicted tracking errors at ``times`` [s]: (M, len(times), 5).

    Row r of neighbour j's plan is at ``nb_plan_t0[j] + r ts``: sample ``times``
    by ``round((t - t0) / ts)`` clamped to the plan's rows.  Without a plan
    (``t0 < 0``) the neighbour's current error ``nb_state - nb_ref`` is held.
    """
    m = len(inp.nb_state)
    out = np.empty((m, len(times), NX))
    for j in range(m):
        t0 = float(inp.nb_plan_t0[j])
        if t0 < 0.0:
            out[j] = tracking_error(inp.nb_state[j], inp.nb_ref[j])
        else:
            rows = np.clip(np.rint((times - t0) / ts).astype(int), 0, PREVIEW - 1)
            out[j] = inp.nb_plan[j][rows]
    return out


# --------------------------------------------------------------------------- constraints
def cumulative_matrix(n: int) -> np.ndarray:
    """``u~(k) - u~(-1) = sum_{l <= k} Du(l)``: (2 n, 2 n) block lower triangular of I_2."""
    return np.kron(np.tril(np.ones((n, n))), np.eye(NU))


@dataclass
class ConstraintRows:
    """Row blocks of the QP's constraint matrix (in theta) and their bounds."""

    a: np.ndarray  #: (m, n_theta)
    lower: np.ndarray  #: (m,)
    upper: np.ndarray  #: (m,)
    kinds: tuple = ()  #: (kind, first row, n rows) with kind in du, u, w


def row_groups(m: np.ndarray) -> list[np.ndarray]:
    """Indices of identical rows of ``m``, grouped, in order of first appearance.

    The standard MPC holds its input after Nc samples: the torque rows of the
    samples Nc-1..Np-1 have the same coefficients and differ only in their
    bounds, so they are merged into one row with the tightest bounds (identical
    rows active together make a degenerate vertex, on which ADMM is slow).
    """
    groups: list[list[int]] = []
    reps: list[np.ndarray] = []
    for i, row in enumerate(m):
        for g, rep in zip(groups, reps):
            if np.array_equal(row, rep):
                g.append(i)
                break
        else:
            groups.append([i])
            reps.append(row)
    return [np.array(g) for g in groups]


def wheel_speed_guards(n_p: int) -> np.ndarray:
    """Fraction of the wheel-speed limit imposed on predicted samples 1..Np.

    :data:`WHEEL_SPEED_GUARD` on the first sample (the one the applied command
    reaches), rising linearly to :data:`WHEEL_SPEED_GUARD_END` on the last:
    when a robot cruises at its limit the rows of all samples would otherwise
    be active at once (a degenerate vertex, on which ADMM needs thousands of
    iterations).  Every applied command meets the first sample's bound.
    """
    if n_p == 1:
        return np.array([WHEEL_SPEED_GUARD])
    return WHEEL_SPEED_GUARD + (WHEEL_SPEED_GUARD_END - WHEEL_SPEED_GUARD) * np.arange(n_p) / (n_p - 1)


def constraint_rows(s_du: np.ndarray, t_s: np.ndarray, u_groups: list[np.ndarray],
                    phi_w_s: np.ndarray | None, du_max: float, u_ref: np.ndarray,
                    u_tilde_prev: np.ndarray, u_max: float, w_ref: np.ndarray | None,
                    free_w: np.ndarray | None, w_max: np.ndarray | float) -> ConstraintRows:
    """Stack the hard constraints of eqs. 72-78 in ``theta``.

    Parameters
    ----------
    s_du : (r, n)  increments constrained (rows of S)
    t_s : (2 Np, n)  ``T S``: input deviation minus ``u~(-1)`` per sample
    u_groups : list of index arrays into the rows of ``t_s`` (:func:`row_groups`)
    phi_w_s : (2 Np, n) or None  wheel-speed rows of ``Phi S`` (None: no wheel-speed rows)
    du_max, u_max : bounds [N.m];  w_max : (Np,) or float  wheel-speed bounds [rad/s]
    u_ref : (Np, 2) reference torques at samples 0..Np-1;  u_tilde_prev : (2,)
    w_ref, free_w : (Np, 2) reference wheel speeds and free-response wheel-speed errors at 1..Np
    """
    n_du = s_du.shape[0]
    off_u = (u_ref + u_tilde_prev).reshape(-1)
    lo_u = np.array([np.max(-u_max - off_u[g]) for g in u_groups])
    hi_u = np.array([np.min(u_max - off_u[g]) for g in u_groups])
    blocks = [s_du, t_s[[g[0] for g in u_groups]]]
    lo = [np.full(n_du, -du_max), lo_u]
    hi = [np.full(n_du, du_max), hi_u]
    kinds = [("du", 0, n_du), ("u", n_du, len(u_groups))]
    if phi_w_s is not None:
        off_w = (w_ref + free_w).reshape(-1)
        wm = np.repeat(np.broadcast_to(np.asarray(w_max, float), (w_ref.shape[0],)), NU)
        blocks.append(phi_w_s)
        lo.append(-wm - off_w)
        hi.append(wm - off_w)
        kinds.append(("w", n_du + len(u_groups), phi_w_s.shape[0]))
    return ConstraintRows(np.vstack(blocks), np.concatenate(lo), np.concatenate(hi), tuple(kinds))


def shift_duals(y: np.ndarray, kinds) -> np.ndarray:
    """Dual warm start one sample on: every row block holds NU rows per sample."""
    out = y.copy()
    for _, first, n in kinds:
        if n > NU:
            block = y[first:first + n]
            out[first:first + n - NU] = block[NU:]
            out[first + n - NU:first + n] = block[-NU:]
    return out


def limit_wheel_speeds(x0: np.ndarray, tau: np.ndarray, p: RobotParams, ts: float,
                       fraction: float = WHEEL_SPEED_CHECK, iterations: int = 3,
                       max_wheel_speed: float | None = None) -> tuple[np.ndarray, bool]:
    """Keep the nonlinear one-step wheel speeds from ``x0`` under ``tau`` within
    ``fraction * max_wheel_speed`` (Newton on the torque, then torque clipping);
    ``max_wheel_speed`` [rad/s] defaults to the robot's.

    Returns (tau, changed).
    """
    lim = fraction * (p.max_wheel_speed if max_wheel_speed is None else max_wheel_speed)
    g = ts * robot.input_matrix(p)[3:5]
    tau = np.clip(tau, -p.max_torque, p.max_torque)
    changed = False
    for _ in range(iterations):
        w1 = robot.step(x0, tau, ts, p, substeps=PREDICTION_SUBSTEPS)[3:5]
        if np.all(np.abs(w1) <= lim):
            break
        target = np.clip(w1, -lim * (1.0 - 1e-6), lim * (1.0 - 1e-6))
        tau = np.clip(tau + np.linalg.solve(g, target - w1), -p.max_torque, p.max_torque)
        changed = True
    return tau, changed


# --------------------------------------------------------------------------- OSQP
@dataclass
class _Info:
    status_val: int
    iter: int


@dataclass
class _Result:
    """The fields of an OSQP result the callers read."""

    x: np.ndarray
    y: np.ndarray
    info: _Info


def _active_set_solve(p_dense, q, a_dense, l, u, stalled):
    """The QP solved exactly by DAQP (dual active set) after OSQP reached its iteration
    limit, as an OSQP-like result (status solved, or OSQP's own result if DAQP fails too).

    ADMM can stall near a degenerate vertex, where several limits bind at once (seen
    with the wheel-speed rows at their limit: 10000 iterations with the dual residual
    at 0.6); an active-set method has no such trouble.  DAQP's multipliers have OSQP's
    sign convention (positive on an active upper bound), so they warm-start OSQP next.
    """
    import daqp

    h = np.triu(p_dense)
    h = h + np.triu(h, 1).T
    big = 1e30  # DAQP's infinity
    hi = np.minimum(np.asarray(u, float), big)
    lo = np.maximum(np.asarray(l, float), -big)
    x, _, flag, info = daqp.solve(h, np.asarray(q, float), np.ascontiguousarray(a_dense, float), hi, lo,
                                  np.zeros(len(hi), dtype=np.intc))
    if flag != 1 or not np.all(np.isfinite(x)):
        return stalled
    return _Result(np.asarray(x, float), np.asarray(info["lam"], float),
                   _Info(int(osqp.SolverStatus.OSQP_SOLVED), int(stalled.info.iter) + int(info["iterations"])))


class FixedPatternQP:
    """``min 1/2 x'Px + q'x  s.t.  l <= A x <= u`` with a fixed sparsity pattern.

    The OSQP problem is set up once (on the first :meth:`solve`) with the full
    patterns given here, explicit zeros included; later calls replace all the
    data (:func:`controllers.qp.update`) and warm-start.  A solve that reaches
    OSQP's iteration limit is finished by DAQP (:func:`_active_set_solve`).  Its
    state between solves is the warm start (:attr:`x`, :attr:`y`) and OSQP's rho
    (:meth:`get_state`).

    Parameters
    ----------
    p_mask : (n, n) bool  structural non-zeros of P (only the upper triangle is used)
    a_mask : (m, n) bool  structural non-zeros of A
    settings : dict  OSQP settings (default :data:`OSQP_SETTINGS`)
    """

    def __init__(self, p_mask: np.ndarray, a_mask: np.ndarray, settings: dict | None = None):
        self.n = p_mask.shape[0]
        self.m = a_mask.shape[0]
        self.settings = dict(OSQP_SETTINGS if settings is None else settings)
        self._p_rows, self._p_cols, self._p_ptr = _csc_pattern(np.triu(p_mask | np.eye(self.n, dtype=bool)))
        self._a_rows, self._a_cols, self._a_ptr = _csc_pattern(a_mask)
        self.solver: osqp.OSQP | None = None
        self.x: np.ndarray | None = None
        self.y: np.ndarray | None = None
        self._rho: float | None = None  #: rho for the next setup (a restored state)

    def solve(self, p_dense: np.ndarray, q: np.ndarray, a_dense: np.ndarray, l: np.ndarray,
              u: np.ndarray, x0: np.ndarray | None = None, y0: np.ndarray | None = None):
        """Solve with ``P``, ``A`` given dense (values outside the pattern are ignored),
        warm-started from ``x0``, ``y0`` (None: zeros).

        Returns the OSQP result (``x``, ``y``, ``info.status_val``, ``info.iter``).
        """
        px = np.ascontiguousarray(p_dense[self._p_rows, self._p_cols], dtype=float)
        ax = np.ascontiguousarray(a_dense[self._a_rows, self._a_cols], dtype=float)
        q = np.ascontiguousarray(q, dtype=float)
        l = np.ascontiguousarray(l, dtype=float)
        u = np.ascontiguousarray(u, dtype=float)
        if self.solver is None:
            pm = sp.csc_matrix((px, self._p_rows, self._p_ptr), shape=(self.n, self.n))
            am = sp.csc_matrix((ax, self._a_rows, self._a_ptr), shape=(self.m, self.n))
            self.solver = qp_solver.setup(pm, q, am, l, u, self.settings, self._rho)
            self._rho = None
        else:
            qp_solver.update(self.solver, q, l, u, px, ax)
        self.solver.warm_start(x=np.zeros(self.n) if x0 is None else np.ascontiguousarray(x0, float),
                               y=np.zeros(self.m) if y0 is None else np.ascontiguousarray(y0, float))
        res = self.solver.solve(raise_error=False)
        if res.info.status_val == osqp.SolverStatus.OSQP_MAX_ITER_REACHED:
            res = _active_set_solve(p_dense, q, a_dense, l, u, res)
        # keep the last finite iterate as the next warm start, even an unconverged one
        if np.all(np.isfinite(res.x)) and np.all(np.isfinite(res.y)):
            self.x, self.y = np.array(res.x), np.array(res.y)
        else:
            self.reset()
        return res

    def reset(self) -> None:
        """Forget the warm start (after an infeasible or failed problem): cold start next."""
        self.x = self.y = None
        if self.solver is not None:
            self.solver.warm_start(x=np.zeros(self.n), y=np.zeros(self.m))

    def get_state(self) -> dict:
        """Warm start and rho: with them a new solver continues bit for bit (:mod:`controllers.qp`)."""
        rho = qp_solver.current_rho(self.solver) if self.solver is not None else self._rho
        return {"kind": "FixedPatternQP", "x": st.dump(self.x), "y": st.dump(self.y),
                "rho": None if rho is None else float(rho)}

    def set_state(self, state: dict) -> None:
        """Restore a :meth:`get_state` result; the solver is set up afresh at the next solve."""
        st.fields(state, "FixedPatternQP", ["x", "y", "rho"])
        x = st.load(state["x"], (self.n,), "x")
        y = st.load(state["y"], (self.m,), "y")
        rho = state["rho"]
        if rho is not None and not (isinstance(rho, (int, float)) and math.isfinite(rho) and rho > 0):
            raise ValueError(f"rho must be a finite number > 0 or None, got {rho!r}")
        self.x, self.y = x, y
        self._rho = None if rho is None else float(rho)
        self.solver = None


def _csc_pattern(mask: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(row indices, column indices, indptr) of ``mask``'s true entries in CSC order."""
    cols, rows = np.nonzero(mask.T)  # column-major, rows sorted within each column
    ptr = np.concatenate([[0], np.cumsum(np.count_nonzero(mask, axis=0))])
    return rows.astype(np.int64), cols.astype(np.int64), ptr.astype(np.int64)


# --------------------------------------------------------------------------- the controller
@dataclass(frozen=True)
class MPCWeights:
    """Weights of eq. 70 (defaults: the paper's simulation section; P is the paper's L)."""

    q: tuple = (110.0, 140.0, 50.0, 0.05, 0.05)  #: Q = diag(q) on e = [x, y, phi, wR, wL]
    p: tuple = (20.0, 30.0, 8.0, 0.012, 0.012)  #: P = diag(p) on e_i - e_j
    r: tuple = (2000.0, 2000.0)  #: R = diag(r) on the torque increments [1/(N.m)^2]

    def __post_init__(self) -> None:
        for name, n in (("q", NX), ("p", NX), ("r", NU)):
            v = tuple(float(x) for x in getattr(self, name))
            if len(v) != n or not all(math.isfinite(x) and x >= 0 for x in v):
                raise ValueError(f"{name} must be {n} finite numbers >= 0, got {v!r}")
            object.__setattr__(self, name, v)


@dataclass
class Prediction:
    """The last step's problem and answer (for tests and diagnostics)."""

    xi0: np.ndarray = field(default_factory=lambda: np.zeros(NA))  #: [De; e] at the first sample
    a: np.ndarray | None = None  #: (Np, 10, 10) augmented A at samples 0..Np-1
    b: np.ndarray | None = None  #: (Np, 10, 2)
    f: np.ndarray | None = None  #: F (5 Np, 10)
    phi: np.ndarray | None = None  #: Phi (5 Np, 2 Np)
    s: np.ndarray | None = None  #: S (2 Np, n_theta)
    nb: np.ndarray | None = None  #: (M, Np, 5) neighbour errors used in the formation term
    u_tilde_prev: np.ndarray = field(default_factory=lambda: np.zeros(NU))
    ref: np.ndarray | None = None  #: (Np + 1, 7) reference rows of samples 0..Np
    theta: np.ndarray | None = None  #: solution
    du: np.ndarray | None = None  #: S theta (2 Np)
    status: int = 0  #: OSQP status value
    iterations: int = 0  #: OSQP iterations

    _ARRAYS = ("xi0", "a", "b", "f", "phi", "s", "nb", "u_tilde_prev", "ref", "theta", "du")

    def to_dict(self) -> dict:
        """JSON-serialisable copy."""
        out = {name: st.dump(getattr(self, name)) for name in self._ARRAYS}
        out.update(status=int(self.status), iterations=int(self.iterations))
        return out

    @classmethod
    def from_dict(cls, d: dict) -> "Prediction":
        """Inverse of :meth:`to_dict` (new arrays)."""
        missing = [n for n in cls._ARRAYS + ("status", "iterations") if n not in d]
        if missing:
            raise ValueError(f"Prediction state lacks {missing}")
        return cls(**{n: st.load(d[n], name=n) for n in cls._ARRAYS},
                   status=int(d["status"]), iterations=int(d["iterations"]))


class IncrementalMPC:
    """Linear MPC on the augmented incremental LTV model (module docstring).

    Subclasses choose the parameterisation ``S`` (:meth:`parameterisation`) and
    the warm-start shift (:meth:`shift`).

    Parameters
    ----------
    params : RobotParams
    step_size : float  sample time Ts [s]
    weights : MPCWeights
    horizon : int  Np (1..PREVIEW-1)
    formation_cost : bool  include the formation term of eq. 70
    delay_steps : int  0 (Gauss-Seidel) or 1 (Jacobi: the command applies one sample later)
    wheel_speed_constraint : bool  constrain the predicted wheel speeds
    du_max : float or None  bound on each increment [N.m] (default max_torque)
    solver_settings : dict or None  OSQP settings (default :data:`OSQP_SETTINGS`)
    margin_sigmas : float  wheel-speed limit margin in standard deviations of the state estimate
    avoid : AvoidanceSettings or None
        Keep clear of the obstacles and neighbours (:meth:`_avoidance_qp`; its margin and
        slack weight); None: no avoidance (the QP of the paper's eqs. 70-78 alone).
    """

    def __init__(self, params: RobotParams, step_size: float, weights: MPCWeights = MPCWeights(),
                 horizon: int = 10, formation_cost: bool = True, delay_steps: int = 1,
                 wheel_speed_constraint: bool = True, du_max: float | None = None,
                 solver_settings: dict | None = None, margin_sigmas: float = DEFAULT_MARGIN_SIGMAS,
                 avoid=None):
        check_common_arguments(step_size, horizon, delay_steps)
        check_margin(margin_sigmas)
        self.p = params
        self.margin = float(margin_sigmas)
        self.ts = float(step_size)
        self.weights = weights
        self.np_ = int(horizon)
        self.formation_cost = bool(formation_cost)
        self.delay = int(delay_steps)
        self.wheel_speed_constraint = bool(wheel_speed_constraint)
        self.du_max = float(params.max_torque if du_max is None else du_max)
        self.s = self.parameterisation()
        self.n_theta = self.s.shape[1]
        du_rows = np.flatnonzero(np.any(self.s != 0.0, axis=1))
        self.s_du = self.s[du_rows]
        self.t_s = cumulative_matrix(self.np_) @ self.s
        self._wheel_rows = np.concatenate([np.arange(NX * j + 3, NX * j + 5) for j in range(self.np_)])
        self._w_diag = np.tile(np.asarray(weights.q), self.np_)
        self._p_diag = np.tile(np.asarray(weights.p), self.np_)
        self._r_diag = np.tile(np.asarray(weights.r), self.np_)
        s_mask = self.s != 0.0
        self.u_groups = row_groups(self.t_s)
        self._guards = wheel_speed_guards(self.np_)
        self._w_lim = float(params.max_wheel_speed)  #: the wheel-speed limit of the current sample (tightened)
        self._w_max = self._guards * self._w_lim  #: its bounds on the predicted samples
        a_masks = [self.s_du != 0.0, self.t_s[[g[0] for g in self.u_groups]] != 0.0]
        if self.wheel_speed_constraint:
            phi_w_mask = phi_pattern(self.np_)[self._wheel_rows]
            a_masks.append((phi_w_mask.astype(int) @ s_mask.astype(int)) > 0)
        self.avoid = avoid
        if avoid is not None:  # the nonlinear prediction the clearance rows are linearised about
            self._map = RK4Map(params, self.ts, 1)
            self._scalar = robot.scalar_model(params)
            self._sensitivity = _CondensedQP(self.np_, np.zeros(NU), False)
        self.qp = FixedPatternQP(np.ones((self.n_theta, self.n_theta), bool), np.vstack(a_masks),
                                 solver_settings)
        self.u_prev = np.zeros(NU)  #: command being applied (the last output)
        self._x_model: np.ndarray | None = None  #: delay 1: last one-step model prediction
        self._e_last: np.ndarray | None = None  #: delay 0: error at the last measurement
        self._uref_last: np.ndarray | None = None  #: delay 0: reference torque at the last measurement
        self._u_plan: np.ndarray | None = None  #: absolute torques planned for samples 0..Np-1
        self._plan: np.ndarray | None = None  #: last published plan
        self._fallback_shift = 0
        self._theta: np.ndarray | None = None  #: with avoidance: the last solution (its warm start)
        self.last = Prediction()

    # -- hidden state (FMU get/set state) ----------------------------------------
    def get_state(self) -> dict:
        """Everything that affects the next outputs (module docstring), JSON-serialisable."""
        return {
            "kind": type(self).__name__,
            "u_prev": st.dump(self.u_prev),
            "x_model": st.dump(self._x_model),
            "e_last": st.dump(self._e_last),
            "uref_last": st.dump(self._uref_last),
            "u_plan": st.dump(self._u_plan),
            "plan": st.dump(self._plan),
            "fallback_shift": int(self._fallback_shift),
            "theta": st.dump(self._theta),
            "last": self.last.to_dict(),
            "qp": self.qp.get_state(),
        }

    def set_state(self, state: dict) -> None:
        """Restore a :meth:`get_state` result of a controller with the same parameters
        (the dict is neither mutated nor kept)."""
        st.fields(state, type(self).__name__, ["u_prev", "x_model", "e_last", "uref_last", "u_plan",
                                               "plan", "fallback_shift", "theta", "last", "qp"])
        values = dict(
            u_prev=st.load(state["u_prev"], (NU,), "u_prev"),
            _x_model=st.load(state["x_model"], (NX,), "x_model"),
            _e_last=st.load(state["e_last"], (NX,), "e_last"),
            _uref_last=st.load(state["uref_last"], (NU,), "uref_last"),
            _u_plan=st.load(state["u_plan"], (self.np_, NU), "u_plan"),
            _plan=st.load(state["plan"], (PREVIEW, NX), "plan"),
            _fallback_shift=int(state["fallback_shift"]),
            _theta=st.load(state["theta"], (self.n_theta,), "theta"),
            last=Prediction.from_dict(state["last"]),
        )
        self.qp.set_state(state["qp"])  # validates before it changes anything
        for name, value in values.items():
            setattr(self, name, value)

    # -- to be specialised ------------------------------------------------------
    def parameterisation(self) -> np.ndarray:
        """``S`` (2 Np, n_theta) with ``DU = S theta``."""
        raise NotImplementedError

    def shift(self, theta: np.ndarray) -> np.ndarray:
        """Warm start for the next sample: the previous solution moved one sample on."""
        raise NotImplementedError

    # -- one sampling instant -----------------------------------------------------
    def initial_state(self, inp: ControllerInputs) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """State at the first optimised sample, reference rows 0..Np from it, ``xi(0)``
        and ``u~(-1)``.

        With ``delay_steps = 1`` the state is predicted one sample ahead with the
        command already being applied (as in feedback linearisation) and the
        reference rows are shifted by one; ``De(0)`` is that predicted error
        minus the measured one.  The prediction is the incremental model's:
        ``x(n+1) = step(x(n), u(n)) + [x(n) - step(x(n-1), u(n-1))]``, i.e. the
        part of the last increment the model did not explain (a disturbance)
        is assumed to persist.  For a linear model this is exactly
        ``x(n) + A Dx(n) + B Du(n)`` of eq. 62, so the delay compensation keeps
        the offset-free property of eq. 64 (without it a constant torque
        disturbance leaves a tracking error ~8x larger in the paper scenario).
        With ``delay_steps = 0``, ``De(0)`` is the measured error minus the
        previous measurement's (zero at the first call).  Reference rows beyond
        the preview (Np = PREVIEW - 1 with a delay) repeat its last row.
        """
        x = np.asarray(inp.state, float)
        ref = np.asarray(inp.ref, float)
        k0 = self.delay
        rows = np.minimum(k0 + np.arange(self.np_ + 1), PREVIEW - 1)
        refh = ref[rows]
        if self.delay:
            x_model = robot.step(x, self.u_prev, self.ts, self.p, substeps=PREDICTION_SUBSTEPS)
            x0 = x_model.copy()
            if self._x_model is not None:  # the increment the model did not explain persists
                miss = x - self._x_model
                miss[2] = wrap_angle(miss[2])
                x0 += miss
            self._x_model = x_model
            e_back = tracking_error(x, ref[0])
            uref_back = ref[0, NX:NX + NU]
        else:
            x0 = x
            e_back = self._e_last
            uref_back = ref[0, NX:NX + NU] if self._uref_last is None else self._uref_last
        e0 = tracking_error(x0, refh[0])
        de0 = np.zeros(NX) if e_back is None else e0 - e_back
        de0[2] = wrap_angle(de0[2])
        if not self.delay:
            self._e_last, self._uref_last = e0.copy(), ref[0, NX:NX + NU].copy()
        return x0, refh, np.concatenate([de0, e0]), self.u_prev - uref_back

    def compute(self, inp: ControllerInputs) -> ControllerOutputs:
        """One sampling instant: torques, plan and diagnostics; never raises on a
        solver problem (status FALLBACK instead)."""
        t_first = inp.t + self.delay * self.ts
        w_lim = tightened_wheel_speed_limit(self.p.max_wheel_speed, inp.state_std, self.margin)
        if w_lim != self._w_lim:
            self._w_lim, self._w_max = w_lim, self._guards * w_lim
        x0, refh, xi0, u_tilde_prev = self.initial_state(inp)
        error = None
        try:
            out = self._solve(inp, x0, refh, xi0, u_tilde_prev, t_first)
        except Exception as exc:  # noqa: BLE001 -- the run must go on: fall back, report it
            out = None
            self.last.status = -1
            self.qp.reset()
            error = repr(exc)
        if out is None:
            out = self._fallback(x0, xi0, t_first)
            if error is not None:
                out.extra["error"] = error
        self.u_prev = out.tau.copy()
        return out

    def _solve(self, inp, x0, refh, xi0, u_tilde_prev, t_first):
        p, n = self.p, self.np_
        ad, bd = linearise(refh[:n], p, self.ts)
        aa, ba = augment(ad, bd)
        f, phi = prediction_matrices(aa, ba)
        free = f @ xi0
        phi_s = phi @ self.s
        # cost: tracking + formation (eq. 70)
        wdiag = self._w_diag.copy()
        lin = wdiag * free
        nb = None
        if self.formation_cost and len(inp.nb_state):
            times = t_first + self.ts * np.arange(1, n + 1)
            nb = neighbour_errors(inp, times, self.ts)
            wdiag = wdiag + len(nb) * self._p_diag
            lin = wdiag * free - self._p_diag * nb.sum(axis=0).reshape(-1)
        hess = phi_s.T @ (wdiag[:, None] * phi_s) + self.s.T @ (self._r_diag[:, None] * self.s)
        grad = phi_s.T @ lin
        # constraints (eqs. 72-78)
        w_rows = phi_s[self._wheel_rows] if self.wheel_speed_constraint else None
        cons = constraint_rows(self.s_du, self.t_s, self.u_groups, w_rows, self.du_max,
                               refh[:n, NX:NX + NU], u_tilde_prev, p.max_torque, refh[1:, 3:5],
                               free[self._wheel_rows].reshape(n, NU), self._w_max)
        if self.avoid is None:
            x_ws = None if self.qp.x is None else self.shift(self.qp.x)
            y_ws = None if self.qp.y is None else shift_duals(self.qp.y, cons.kinds)
            res = self.qp.solve(hess, grad, cons.a, cons.lower, cons.upper, x_ws, y_ws)
        else:
            x_ws = None if self._theta is None else self.shift(self._theta)
            res, n_rows = self._solve_avoiding(inp, x0, refh, free, phi_s, t_first, u_tilde_prev, hess, grad, cons,
                                               x_ws)
        self.last = Prediction(xi0=xi0, a=aa, b=ba, f=f, phi=phi, s=self.s, nb=nb,
                               u_tilde_prev=u_tilde_prev, ref=refh, status=int(res.info.status_val),
                               iterations=int(res.info.iter))
        if res.info.status_val not in ACCEPTED or not np.all(np.isfinite(res.x)):
            return None
        theta = np.array(res.x[:self.n_theta])
        self._theta = theta
        slack = 0.0 if self.avoid is None else avoidance.reported_slack(res.x[self.n_theta:])
        du = self.s @ theta
        self.last.theta, self.last.du = theta, du
        u_plan = refh[:n, NX:NX + NU] + u_tilde_prev + np.cumsum(du.reshape(n, NU), axis=0)
        tau_raw = u_plan[0]
        tau, changed = limit_wheel_speeds(x0, tau_raw, p, self.ts, max_wheel_speed=self._w_lim)
        y = (free + phi @ du).reshape(n, NX)
        plan = np.empty((PREVIEW, NX))
        plan[0] = xi0[NX:]
        plan[1:n + 1] = y
        plan[n + 1:] = y[-1]
        self._u_plan, self._plan, self._fallback_shift = u_plan, plan, 0
        # a limit binds on the applied sample: torque at its bound, or the first predicted
        # wheel speed at its bound, or the one-step wheel-speed check changed the command
        at_limit = np.any(np.abs(tau) >= p.max_torque * (1.0 - 1e-4))
        w_first = np.abs(refh[1, 3:5] + y[0, 3:5])
        wheel_bound = self.wheel_speed_constraint and np.any(w_first >= self._w_max[0] * (1.0 - 1e-4))
        saturated = bool(changed or at_limit or wheel_bound)
        return ControllerOutputs(tau=tau, plan_t0=t_first, plan=plan,
                                 status=Status.SATURATED if saturated else Status.OK,
                                 iterations=int(res.info.iter), saturated=saturated, slack=slack,
                                 extra={"osqp_status": int(res.info.status_val),
                                        "avoidance_rows": n_rows if self.avoid is not None else 0})

    # -- avoidance (controllers.avoidance) ----------------------------------------------
    def _solve_avoiding(self, inp, x0, refh, free, phi_s, t_first, u_tilde_prev, hess, grad, cons, x_ws):
        """The QP with the softened clearance rows (:mod:`controllers.avoidance`), solved by DAQP.

        The rows are linearised about the *nonlinear* prediction of the warm start (the previous
        solution shifted; none: the torques held) from ``x0`` (the RK4 map of eq. 34,
        :class:`controllers.discretisation.RK4Map`) with its exact sensitivities to theta:
        ``n_k' G_k T S (theta - theta_ws) >= -gap_k`` (``G_k`` = d p_k / d u, ``T S`` the torques'
        dependence on theta).  The linear model about the reference predicts the position badly
        when the robot is far from its reference (heading errors enter it linearly; a robot
        turning on the spot moves its centre of mass on a circle): its rows were imposed on the
        wrong place and a robot wedged between two obstacles spun into one.  The softened QP is solved exactly by DAQP (as
        the NMPC's): OSQP's ADMM needed thousands of iterations on it (the slack weight is four
        orders above the tracking weights).  Returns an OSQP-like result and the rows used."""
        n, nt = self.np_, self.n_theta
        av = self.avoid
        times = t_first + self.ts * np.arange(1, n + 1)
        parts = [avoidance.obstacle_discs(inp.obstacles, times - inp.t, self.p, av.avoidance_margin)]
        if len(inp.nb_state):
            nb = neighbour_errors(inp, times, self.ts)
            pos = avoidance.neighbour_positions(refh[1:], np.asarray(inp.ref, float)[0], inp.nb_ref, nb)
            parts.append(avoidance.neighbour_discs(pos, np.zeros((len(pos), 2)), self.p, av.avoidance_margin))
        discs = avoidance.Discs.join(*parts)
        theta_lin = np.zeros(nt) if x_ws is None else x_ws
        u_lin = refh[:n, NX:NX + NU] + u_tilde_prev + np.cumsum((self.s @ theta_lin).reshape(n, NU), axis=0)
        xs = [tuple(np.asarray(x0, float).tolist())]
        step = self._scalar.step
        for u0, u1 in u_lin.tolist():  # (floats: NumPy's overhead would dominate)
            xs.append(step(xs[-1], u0, u1, self.ts, 1))
        xs = np.array(xs)
        _, sens = self._map.linearise_compact(xs[:-1], u_lin)
        g = self._sensitivity.sensitivities(sens, np.zeros((n, NX)))[:, 0:2, :NU * n]  # d p_k / d u (N, 2, 2N)
        jac = g @ self.t_s  # d position / d theta (N, 2, n_theta)
        points = xs[1:, 0:2]
        rows = avoidance.select(points, discs, avoidance.reach_within(self.p, float(times[-1] - inp.t)))
        big = avoidance.INFINITY
        if len(rows):
            a_av, lo_av = avoidance.constraint_rows(rows, jac)
            lo_av = lo_av + a_av @ theta_lin
            h, f, a, hi, lo, _ = avoidance.soften(hess, grad, np.full(nt, -big), np.full(nt, big), cons.a,
                                                  cons.lower, cons.upper, a_av, lo_av, rows.stage,
                                                  av.avoidance_weight)
        else:
            h, f, a = hess, grad, cons.a
            hi = np.concatenate([np.full(nt, big), cons.upper])
            lo = np.concatenate([np.full(nt, -big), cons.lower])
        h = 0.5 * (h + h.T)
        z, _, flag, info = daqp.solve(h, f, np.ascontiguousarray(a), np.minimum(hi, big), np.maximum(lo, -big),
                                      np.zeros(len(hi), dtype=np.intc))
        status = osqp.SolverStatus.OSQP_SOLVED if flag == 1 else osqp.SolverStatus.OSQP_NON_CVX
        return _Result(np.asarray(z, float), np.zeros(0), _Info(int(status), int(info["iterations"]))), len(rows)

    def _fallback(self, x0, xi0, t_first) -> ControllerOutputs:
        """Solver failure: the previous plan's next input (saturated), its plan shifted."""
        p = self.p
        self._fallback_shift += 1
        k = self._fallback_shift
        if self._u_plan is not None:
            tau = self._u_plan[min(k, len(self._u_plan) - 1)]
        else:
            tau = self.u_prev
        tau = np.clip(np.nan_to_num(tau), -p.max_torque, p.max_torque)
        tau, _ = limit_wheel_speeds(x0, tau, p, self.ts, max_wheel_speed=self._w_lim)
        if self._plan is not None:
            rows = np.minimum(np.arange(PREVIEW) + k, PREVIEW - 1)
            plan = self._plan[rows]
        else:
            plan = np.tile(xi0[NX:], (PREVIEW, 1))
        return ControllerOutputs(tau=tau, plan_t0=t_first, plan=plan, status=Status.FALLBACK,
                                 iterations=self.last.iterations, saturated=True, extra={"osqp_status": self.last.status})
