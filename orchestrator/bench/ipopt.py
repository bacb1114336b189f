"""Our NMPC against an independent CasADi + IPOPT solution of the same optimal control problem.

Part of the benchmark (issue 6): the SQP / real-time-iteration NMPC of
:mod:`controllers.nmpc` and a second implementation of exactly the same
optimal control problem (OCP), written here with CasADi and solved to
convergence by IPOPT at every sample, both closing the loop on the same robot
from the same start along the same reference.  :func:`compare_nmpc_ipopt`
returns the time ratio and the closed-loop cost difference
(``nmpc_vs_ipopt.*`` of the benchmark's JSON); ``python -m orchestrator.bench.ipopt``
prints them for the whole paper run.

The optimal control problem (as :mod:`controllers.nmpc` states and implements it)
------------------------------------------------------------------------------
One robot, no neighbours (the formation term of eq. 70 is off).  State
``x = [X, Y, phi, wR, wL]`` [m, m, rad, rad/s, rad/s] (centre of mass C,
heading, wheel speeds), input ``u = [tauR, tauL]`` [N.m].  With
``N = horizon``, the measured state propagated one sample with the torque
being applied (``delay_steps = 1``, Jacobi stepping) as ``x_0``, and
``x_ref,k`` the reference row ``k + 1`` of the preview (the reference at the
time of ``x_k``)::

    min   sum_{k=1}^{N-1} e_k' Q e_k + e_N' P_f e_N + sum_{k=0}^{N-1} (u_k - u_{k-1})' R (u_k - u_{k-1})
    s.t.  x_{k+1} = F(x_k, u_k)        (one RK4 step of eq. 34 over Ts, torques held)
          |tauR_k|, |tauL_k| <= max_torque              k = 0..N-1
          |wR_k|, |wL_k| <= max_wheel_speed             k = 1..N   (hard, no slacks)

with ``e_k = x_k - x_ref,k`` (heading error wrapped), ``u_{-1}`` the torque
being applied, ``Q = diag(q)``, ``R = diag(r)`` and ``P_f`` the solution of
the discrete algebraic Riccati equation of ``F`` linearised at the reference's
row ``N + 1`` (state and feedforward torques; below 0.05 m/s the same pose
moving at 0.05 m/s), with ``Q`` and ``R``.  The NMPC re-solves that DARE only
when the linearisation point moved by more than ``TERMINAL_RELINEARISE`` and
rotates the last solution with the reference heading in between;
:class:`TerminalWeight` reproduces that rule (``cached``, the default, so that
both controllers solve the same problem at every sample) or solves a DARE at
every sample (``exact``).  The terminal centre ``e*`` is 0 without neighbours.

Independence: the model is this module's own symbolic eq. 34 in CasADi (its
numbers from :func:`wmr.robot.model_constants`; ``tests/test_bench_ipopt.py``
checks it against :func:`wmr.robot.dynamics` to 1e-12), the RK4 map, its
Jacobians (for the DARE) and the whole NLP are CasADi's; only the DARE solver
(python-control, as the NMPC) and the configuration constants (horizon,
sub-steps, the DARE re-linearisation rule) are shared.

IPOPT: multiple shooting (variables ``u_0, x_1, u_1, ..., u_{N-1}, x_N``),
exact Hessian, MUMPS, built once; per sample only the parameters
(``x_0``, references, ``u_{-1}``, ``P_f``), the initial guess and the
multipliers change.  Warm start: the previous primal solution shifted by one
sample (last input repeated, last state ``F(x_N, u_{N-1})``) with its
multipliers shifted likewise, IPOPT's warm-start initial point with small bound
pushes and ``mu_init`` = 1e-4 (cold start, IPOPT defaults, at the first sample
and after a failure).  Tolerances (:data:`IPOPT_OPTIONS`): ``tol`` 1e-8 (IPOPT's
scaled NLP error), ``constr_viol_tol`` 1e-8, ``acceptable_tol`` 1e-6,
``max_iter`` 200.

Closed loop (identical for both controllers, :func:`closed_loop`): robot 1 of
the paper scenario from its initial pose at rest, its reference from the
paper's plan (:func:`wmr.planner.plan_cached`, sampled as the Planner FMU
does), Jacobi timing as in the co-simulation (the torque computed from the
state at ``t_k`` is applied over ``[t_{k+1}, t_{k+2}]``; zero before), plant
:func:`wmr.robot.step` over Ts (its default sub-steps), no measurement noise,
and by default the paper scenario's disturbance on robot 1 (+0.1 / -0.1 N.m,
10 s to 12 s; ``disturbance=False`` leaves it out).  Our NMPC is called through
``compute(ControllerInputs)`` with the inputs built as the controller FMU
builds them; IPOPT through :class:`IpoptNMPC`, the same interface.
"""
from __future__ import annotations

import argparse
import ctypes
import json
import math
import os
import time
from dataclasses import dataclass, replace

import numpy as np

from controllers.interface import PREVIEW, ControllerInputs, ControllerOutputs, Status
from controllers.nmpc import NonlinearMPC
from wmr import robot
from wmr.formation import wrap_angle
from wmr.params import RobotParams

from ..planning import plan_scenario, steps_for, stop_time_for
from ..scenario import load_scenario

NX, NU = robot.NX, robot.NU

#: IPOPT options of the closed-loop benchmark (tolerances stated in the module docstring;
#: the adaptive barrier update needs ~2.3 iterations per warm-started sample against ~3.4
#: for the monotone one, at the same solutions)
IPOPT_OPTIONS = {"tol": 1e-8, "constr_viol_tol": 1e-8, "acceptable_tol": 1e-6, "max_iter": 200,
                 "mu_strategy": "adaptive"}
#: IPOPT options added from the second sample on (warm start from the shifted solution)
IPOPT_WARM = {"warm_start_init_point": "yes", "warm_start_bound_push": 1e-6,
              "warm_start_slack_bound_push": 1e-6, "warm_start_mult_bound_push": 1e-6,
              "mu_init": 1e-4}
#: IPOPT return statuses that count as solved
IPOPT_SOLVED = ("Solve_Succeeded", "Solved_To_Acceptable_Level")


def _casadi():
    """Import CasADi or explain how to get it."""
    try:
        import casadi
    except ImportError:  # pragma: no cover - depends on the environment
        raise ImportError("casadi is not installed: pip install '.[bench]'") from None
    return casadi


def _nmpc_constant(name: str, default):
    """A configuration constant of :mod:`controllers.nmpc` (its default if it was renamed)."""
    from controllers import nmpc
    return getattr(nmpc, name, default)


# --------------------------------------------------------------------------- BLAS threads
_OPENBLAS_SET = ("scipy_openblas_set_num_threads64_", "scipy_openblas_set_num_threads",
                 "openblas_set_num_threads64_", "openblas_set_num_threads")
_OPENBLAS_GET = ("scipy_openblas_get_num_threads64_", "scipy_openblas_get_num_threads",
                 "openblas_get_num_threads64_", "openblas_get_num_threads")


def _openblas_handles() -> list:
    """(set, get) functions of every OpenBLAS loaded in this process (NumPy's, SciPy's,
    CasADi's), found through /proc/self/maps (Linux; elsewhere none)."""
    try:
        with open("/proc/self/maps") as fh:
            paths = sorted({line.split()[-1] for line in fh if "openblas" in line.lower() and "/" in line})
    except OSError:
        return []
    out = []
    for path in paths:
        try:
            lib = ctypes.CDLL(path)
        except OSError:
            continue
        set_fn = next((getattr(lib, s) for s in _OPENBLAS_SET if hasattr(lib, s)), None)
        get_fn = next((getattr(lib, s) for s in _OPENBLAS_GET if hasattr(lib, s)), None)
        if set_fn is not None and get_fn is not None:
            set_fn.argtypes, get_fn.restype = [ctypes.c_int], ctypes.c_int
            out.append((set_fn, get_fn))
    return out


class blas_threads:
    """Context manager: every loaded OpenBLAS runs ``n`` threads inside, restored on exit.

    Both NMPCs are single-threaded algorithms on 5x5 to 70x70 matrices; on a busy 2-core
    machine OpenBLAS's worker threads make a 5x5 DARE (LAPACK QZ / Schur) take ~45 ms
    instead of ~0.8 ms, which would time the thread contention, not the solvers.
    ``n = None`` changes nothing.  Load the libraries first (import SciPy, build the
    CasADi solver): only OpenBLAS copies already in the process are found.
    """

    def __init__(self, n: int | None = 1):
        self.n = n
        self._saved = []

    def __enter__(self):
        if self.n is not None:
            for set_fn, get_fn in _openblas_handles():
                self._saved.append((set_fn, int(get_fn())))
                set_fn(int(self.n))
        return self

    def __exit__(self, *exc):
        for set_fn, old in self._saved:
            set_fn(old)
        self._saved = []
        return False


# --------------------------------------------------------------------------- model
def eq34_constants(params: RobotParams) -> dict:
    """The scalar constants of eq. 34, read from :func:`wmr.robot.model_constants`.

    Returns a dict with ``half_r`` = r/2 [m], ``k`` = r/(2b) [1], ``dk`` = d r/(2b) [m],
    ``da`` = d alpha / c and ``db`` = d beta / c [1] (alpha = b^2 m - I - d^2 m,
    beta = I + b^2 m + d^2 m, c = 2 b (m d^2 + I)), ``c1``, ``c2`` [rad/s^2/(N.m)].
    """
    mc = robot.model_constants(params)
    out = {"half_r": float(mc.tc[0].real), "dk": float(mc.tc[0].imag), "k": float(mc.kv[0]),
           "da": float(-mc.mh[0, 0]), "db": float(mc.mh[0, 1]),
           "c1": float(mc.g2_t[0, 0]), "c2": float(mc.g2_t[1, 0])}
    # the layout of ModelConstants this reading relies on (see wmr.robot.ModelConstants)
    checks = (mc.tc[1].real - out["half_r"], mc.tc[1].imag + out["dk"], mc.kv[1] + out["k"],
              mc.mh[1, 0] + out["db"], mc.mh[1, 1] - out["da"], mc.g2_t[1, 1] - out["c1"],
              mc.g2_t[0, 1] - out["c2"])
    if max(abs(float(c)) for c in checks) > 1e-15 * max(1.0, max(abs(v) for v in out.values())):
        raise AssertionError("wmr.robot.ModelConstants no longer has the layout eq34_constants reads")
    return out


def casadi_dynamics(params: RobotParams):
    """CasADi Function ``f(x[5], u[2]) -> xdot[5]``: eq. 34 written out symbolically.

    ``v = r (wR + wL) / 2``, ``omega = r (wR - wL) / (2 b)``;
    ``Xdot = v cos(phi) - d omega sin(phi)``, ``Ydot = v sin(phi) + d omega cos(phi)``,
    ``phidot = omega``, ``wRdot = -(d/c) omega (alpha wR + beta wL) + c1 tauR + c2 tauL``,
    ``wLdot = (d/c) omega (beta wR + alpha wL) + c2 tauR + c1 tauL``
    (units [m/s, m/s, rad/s, rad/s^2, rad/s^2]).
    """
    ca = _casadi()
    c = eq34_constants(params)
    x = ca.SX.sym("x", NX)
    u = ca.SX.sym("u", NU)
    phi, wr, wl = x[2], x[3], x[4]
    v = c["half_r"] * (wr + wl)
    om = c["k"] * (wr - wl)
    d_om = c["dk"] * (wr - wl)  # d * omega
    xdot = ca.vertcat(v * ca.cos(phi) - d_om * ca.sin(phi),
                      v * ca.sin(phi) + d_om * ca.cos(phi),
                      om,
                      -om * (c["da"] * wr + c["db"] * wl) + c["c1"] * u[0] + c["c2"] * u[1],
                      om * (c["db"] * wr + c["da"] * wl) + c["c2"] * u[0] + c["c1"] * u[1])
    return ca.Function("eq34", [x, u], [xdot], ["x", "u"], ["xdot"])


def casadi_rk4(params: RobotParams, h: float, substeps: int = 1):
    """CasADi Function ``F(x, u) -> x+``: ``substeps`` classical RK4 steps over ``h`` [s],
    torques held (the NMPC's prediction model for ``substeps`` = 1)."""
    ca = _casadi()
    f = casadi_dynamics(params)
    x = ca.SX.sym("x", NX)
    u = ca.SX.sym("u", NU)
    hs = float(h) / int(substeps)
    xs = x
    for _ in range(int(substeps)):
        k1 = f(xs, u)
        k2 = f(xs + 0.5 * hs * k1, u)
        k3 = f(xs + 0.5 * hs * k2, u)
        k4 = f(xs + hs * k3, u)
        xs = xs + (hs / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4)
    return ca.Function("rk4", [x, u], [xs], ["x", "u"], ["xnext"])


# --------------------------------------------------------------------------- terminal weight
class TerminalWeight:
    """``P_f`` (5, 5) of the NMPC's terminal cost, from CasADi's linearisation of the RK4 map.

    ``mode = "cached"`` follows the NMPC's rule (a DARE only when the linearisation point
    moved by more than ``TERMINAL_RELINEARISE``; in between the last solution rotated with
    the reference heading), ``"exact"`` solves a DARE at every call.

    Parameters
    ----------
    params : RobotParams
    ts : float  sample time [s]
    q, r : sequences  diagonals of Q (5) and R (2)
    substeps : int  RK4 steps per sample of the prediction model
    mode : {"cached", "exact"}
    """

    def __init__(self, params: RobotParams, ts: float, q, r, substeps: int = 1, mode: str = "cached"):
        if mode not in ("cached", "exact"):
            raise ValueError(f"mode must be 'cached' or 'exact', got {mode!r}")
        ca = _casadi()
        self.params = params
        self.q = np.diag(np.asarray(q, float))
        self.r = np.diag(np.asarray(r, float))
        self.mode = mode
        self.rest_speed = float(_nmpc_constant("REST_SPEED", 0.05))
        self.tol = tuple(_nmpc_constant("TERMINAL_RELINEARISE", (0.3, 0.1, 0.05)))
        f = casadi_rk4(params, ts, substeps)
        x = ca.SX.sym("x", NX)
        u = ca.SX.sym("u", NU)
        xn = f(x, u)
        self._lin = ca.Function("rk4_lin", [x, u], [ca.jacobian(xn, x), ca.jacobian(xn, u)])
        self.reset()

    def reset(self) -> None:
        """Forget the cache."""
        self.weight: np.ndarray | None = None
        self.dare_count = 0
        self._key = None
        self._base = None
        self._turn = 0.0

    def linearisation_point(self, row) -> tuple[np.ndarray, np.ndarray]:
        """State (5,) and torques (2,) of the linearisation for reference row ``row`` (7,):
        the reference, moving at the rest speed [m/s] when slower."""
        p = self.params
        xl = np.array(row[:NX], float)
        ul = np.array(row[NX:NX + NU], float)
        v = p.wheel_radius * (xl[3] + xl[4]) / 2.0
        om = p.wheel_radius * (xl[3] - xl[4]) / (2.0 * p.half_track)
        if not v >= self.rest_speed:
            xl[3] = (self.rest_speed + p.half_track * om) / p.wheel_radius
            xl[4] = (self.rest_speed - p.half_track * om) / p.wheel_radius
        return xl, ul

    def dare(self, xl, ul) -> np.ndarray:
        """Stabilising DARE solution for the RK4 map linearised at ``(xl, ul)`` (python-control)."""
        import control
        a, b = (np.array(m, float) for m in self._lin(xl, ul))
        pf, _, _ = control.dare(a, b, self.q, self.r)
        pf = 0.5 * (pf + pf.T)
        if not np.all(np.isfinite(pf)):
            raise ValueError("non-finite DARE solution")
        return pf

    def __call__(self, row) -> np.ndarray:
        """``P_f`` for the reference row ``row`` (7,) at the time of ``x_N``."""
        xl, ul = self.linearisation_point(row)
        key = np.array([xl[2], xl[3], xl[4], ul[0], ul[1]])
        if self.mode == "cached" and self._key is not None:
            dk = np.abs(key - self._key)
            turn = float(wrap_angle(key[0] - self._key[0]))
            w_tol = self.tol[1] * max(abs(self._key[1]), abs(self._key[2]))
            if abs(turn) <= self.tol[0] and max(dk[1], dk[2]) <= w_tol and max(dk[3], dk[4]) <= self.tol[2]:
                if turn != self._turn:
                    rot = np.eye(NX)
                    c, s = math.cos(turn), math.sin(turn)
                    rot[:2, :2] = ((c, -s), (s, c))
                    self.weight = rot @ self._base @ rot.T
                    self._turn = turn
                return self.weight
        try:
            pf = self.dare(xl, ul)
        except Exception:  # noqa: BLE001  (not stabilisable): keep the previous weight, as the NMPC
            pf = self.weight if self.weight is not None else self.q.copy()
        self.dare_count += 1
        self._key, self._base, self._turn, self.weight = key, pf, 0.0, pf
        return pf


# --------------------------------------------------------------------------- the NLP
@dataclass
class OCPSolution:
    """One IPOPT solution: ``u`` (N, 2) [N.m], ``x`` (N, 5) (x_1..x_N), ``cost`` (the
    objective), IPOPT's ``status`` string, ``success``, ``iterations``, the wall time of
    the solver call ``solve_time`` [s] and its process CPU time ``cpu_time`` [s]."""

    u: np.ndarray
    x: np.ndarray
    cost: float
    status: str
    success: bool
    iterations: int
    solve_time: float
    cpu_time: float


class IpoptOCP:
    """The NMPC's optimal control problem (module docstring) as one CasADi NLP for IPOPT.

    Built once; :meth:`solve` only sets the parameters, the initial guess and the
    multipliers.

    Parameters
    ----------
    params : RobotParams
    ts : float  sample time [s]
    q, r : sequences  diagonals of Q (5) and R (2)
    horizon : int  N
    wheel_speed_constraint : bool  bound the predicted wheel speeds
    substeps : int  RK4 steps per sample of the prediction model
    ipopt : dict  IPOPT options (default :data:`IPOPT_OPTIONS`)
    warm : dict  IPOPT options for warm-started solves (default :data:`IPOPT_WARM`)
    """

    def __init__(self, params: RobotParams, ts: float, q, r, horizon: int = 10,
                 wheel_speed_constraint: bool = True, substeps: int = 1,
                 ipopt: dict | None = None, warm: dict | None = None):
        ca = _casadi()
        n = self.horizon = int(horizon)
        self.params = params
        self.q = np.asarray(q, float)
        self.r = np.asarray(r, float)
        self.F = casadi_rk4(params, ts, substeps)
        # parameters: x0 (5), x_ref (N x 5, row-major), u_{-1} (2), P_f (5 x 5, column-major)
        x0 = ca.SX.sym("x0", NX)
        xr = ca.SX.sym("xr", NX, n)
        up = ca.SX.sym("u_prev", NU)
        pf = ca.SX.sym("pf", NX, NX)
        us = [ca.SX.sym(f"u{k}", NU) for k in range(n)]
        xs = [ca.SX.sym(f"x{k + 1}", NX) for k in range(n)]
        qm, rm = ca.diag(ca.DM(self.q)), ca.diag(ca.DM(self.r))
        cost = 0
        g = []
        x_prev, u_last = x0, up
        for k in range(n):
            du = us[k] - u_last
            cost += ca.mtimes([du.T, rm, du])
            e = xs[k] - xr[:, k]
            cost += ca.mtimes([e.T, pf if k == n - 1 else qm, e])
            g.append(self.F(x_prev, us[k]) - xs[k])
            x_prev, u_last = xs[k], us[k]
        w = ca.vertcat(*[ca.vertcat(us[k], xs[k]) for k in range(n)])
        par = ca.vertcat(x0, ca.vec(xr), up, ca.vec(pf))
        self.nw, self.np_ = w.shape[0], par.shape[0]
        self._cost_fn = ca.Function("cost", [w, par], [cost])
        opts = dict(IPOPT_OPTIONS if ipopt is None else ipopt)
        self._opts = {"print_time": False, "ipopt.print_level": 0, "ipopt.sb": "yes"}
        self._opts.update({f"ipopt.{k}": v for k, v in opts.items()})
        nlp = {"x": w, "p": par, "f": cost, "g": ca.vertcat(*g)}
        self.solver_cold = ca.nlpsol("ocp_cold", "ipopt", nlp, self._opts)
        warm_opts = dict(self._opts)
        warm_opts.update({f"ipopt.{k}": v for k, v in (IPOPT_WARM if warm is None else warm).items()})
        self.solver_warm = ca.nlpsol("ocp_warm", "ipopt", nlp, warm_opts)
        tmax, wmax = params.max_torque, params.max_wheel_speed
        lo = np.full((n, NU + NX), -np.inf)
        hi = np.full((n, NU + NX), np.inf)
        lo[:, :NU], hi[:, :NU] = -tmax, tmax
        if wheel_speed_constraint:
            lo[:, NU + 3:NU + 5], hi[:, NU + 3:NU + 5] = -wmax, wmax
        self.lbx, self.ubx = lo.ravel(), hi.ravel()
        self.lbg = self.ubg = np.zeros(NX * n)

    def pack(self, u: np.ndarray, x: np.ndarray) -> np.ndarray:
        """Decision vector from inputs (N, 2) and states x_1..x_N (N, 5)."""
        return np.hstack([u, x]).ravel()

    def unpack(self, w) -> tuple[np.ndarray, np.ndarray]:
        """Inputs (N, 2) and states (N, 5) from a decision vector."""
        z = np.asarray(w, float).reshape(self.horizon, NU + NX)
        return z[:, :NU].copy(), z[:, NU:].copy()

    def parameters(self, x0, xref, u_prev, pf) -> np.ndarray:
        """Parameter vector: ``x0`` (5,), references of x_1..x_N (N, 5), ``u_prev`` (2,), ``pf`` (5, 5)."""
        return np.concatenate([np.asarray(x0, float), np.asarray(xref, float).ravel(),
                               np.asarray(u_prev, float), np.asarray(pf, float).ravel(order="F")])

    def cost(self, u, x, x0, xref, u_prev, pf) -> float:
        """The NLP's objective at inputs ``u`` (N, 2) and states ``x`` (N, 5)."""
        return float(self._cost_fn(self.pack(u, x), self.parameters(x0, xref, u_prev, pf)))

    def rollout(self, x0, u) -> np.ndarray:
        """States x_1..x_N (N, 5) of the prediction model from ``x0`` under inputs ``u`` (N, 2)."""
        out, x = [], np.asarray(x0, float)
        for k in range(self.horizon):
            x = np.array(self.F(x, u[k]), float).ravel()
            out.append(x)
        return np.array(out)

    def solve(self, x0, xref, u_prev, pf, guess: tuple | None = None,
              multipliers: tuple | None = None) -> tuple[OCPSolution, tuple]:
        """Solve from ``x0`` (5,) along ``xref`` (N, 5) with ``u_{-1}`` = ``u_prev`` (2,)
        and terminal weight ``pf`` (5, 5).

        ``guess`` is ``(u, x)`` (default: ``u_prev`` held and its rollout); with
        ``multipliers`` ``(lam_x, lam_g)`` the warm-started solver is used.  Returns the
        solution and its multipliers ``(lam_x, lam_g)``.
        """
        if guess is None:
            u0 = np.tile(np.asarray(u_prev, float), (self.horizon, 1))
            guess = (u0, self.rollout(x0, u0))
        args = dict(x0=self.pack(*guess), p=self.parameters(x0, xref, u_prev, pf),
                    lbx=self.lbx, ubx=self.ubx, lbg=self.lbg, ubg=self.ubg)
        solver = self.solver_cold
        if multipliers is not None:
            args["lam_x0"], args["lam_g0"] = multipliers
            solver = self.solver_warm
        cpu = time.process_time()
        start = time.perf_counter()
        res = solver(**args)
        elapsed = time.perf_counter() - start
        cpu = time.process_time() - cpu
        stats = solver.stats()
        u, x = self.unpack(res["x"])
        status = str(stats.get("return_status", "unknown"))
        sol = OCPSolution(u=u, x=x, cost=float(res["f"]), status=status,
                          success=bool(stats.get("success", False)) or status in IPOPT_SOLVED,
                          iterations=int(stats.get("iter_count", -1)), solve_time=elapsed, cpu_time=cpu)
        return sol, (np.array(res["lam_x"], float).ravel(), np.array(res["lam_g"], float).ravel())


# --------------------------------------------------------------------------- the controller
class IpoptNMPC:
    """The NMPC's controller around :class:`IpoptOCP`, with ``compute(ControllerInputs)``.

    What it does per sample, as :class:`controllers.nmpc.NonlinearMPC`: ``x_0`` is the
    measured state propagated one sample with the torque being applied (RK4 with
    ``PREDICTION_SUBSTEPS`` sub-steps) when ``delay_steps = 1``; references of x_1..x_N are
    the preview rows ``delay + 1 .. delay + N`` with the heading put on the branch of
    ``x_0`` (the wrapped heading error, made smooth); ``P_f`` from :class:`TerminalWeight`;
    the command is the first input clipped to the torque limits.  IPOPT is warm-started from
    the previous solution and multipliers shifted by one sample; after a failed solve the
    returned iterate is applied if finite (else the shifted previous plan) and the next solve
    starts cold.  No formation term (neighbours are ignored).  The NMPC's wheel-speed guard
    (Newton corrections of the command on the nonlinear model, a safeguard against its QP's
    linearisation) is not reproduced: IPOPT's predictions are the nonlinear model itself.

    Parameters
    ----------
    params : RobotParams
    step_size : float  Ts [s]
    tuning : object with ``q``, ``r``, ``terminal_cost``, ``wheel_speed_constraint``
        (e.g. :class:`controllers.nmpc.NMPCTuning`)
    delay_steps : int  0 or 1
    horizon : int  N
    terminal : {"cached", "exact"}  see :class:`TerminalWeight`
    warm_start : bool  shift the previous solution and multipliers (else cold starts)
    ipopt : dict  IPOPT options (default :data:`IPOPT_OPTIONS`)
    """

    def __init__(self, params: RobotParams, step_size: float, tuning, delay_steps: int = 1,
                 horizon: int = 10, terminal: str = "cached", warm_start: bool = True,
                 ipopt: dict | None = None):
        self.p = params
        self.ts = float(step_size)
        self.delay = int(delay_steps)
        self.horizon = n = int(horizon)
        self.tuning = tuning
        substeps = int(_nmpc_constant("SQP_SUBSTEPS", 1))
        self.ocp = IpoptOCP(params, self.ts, tuning.q, tuning.r, n, bool(tuning.wheel_speed_constraint),
                            substeps, ipopt)
        self.terminal = TerminalWeight(params, self.ts, tuning.q, tuning.r, substeps, terminal)
        self.use_terminal = bool(tuning.terminal_cost)
        self.predict = casadi_rk4(params, self.ts, int(_nmpc_constant("PREDICTION_SUBSTEPS", 4)))
        self.rows = np.clip(self.delay + np.arange(n + 1), 0, PREVIEW - 1)
        self.warm_start = bool(warm_start)
        self.failures = 0
        self.reset()

    def reset(self) -> None:
        """Forget the previous solution and the torque being applied (next solve is cold)."""
        self.u_prev = np.zeros(NU)
        self._guess = None
        self._mult = None
        self.last: OCPSolution | None = None
        self.terminal.reset()

    def _x0(self, state) -> np.ndarray:
        x = np.asarray(state, float)
        if self.delay:
            x = np.array(self.predict(x, self.u_prev), float).ravel()
        return x

    def compute(self, inp: ControllerInputs) -> ControllerOutputs:
        """One sample; the wall and CPU times of the IPOPT call are in ``extra["solve_time"]``
        and ``extra["cpu_time"]`` [s]."""
        n, tmax = self.horizon, self.p.max_torque
        x0 = self._x0(inp.state)
        rr = np.asarray(inp.ref, float)[self.rows]
        xr = rr[1:, :NX].copy()
        # heading references on the branch of x_0: the wrapped error of the NMPC, made smooth
        xr[:, 2] = np.unwrap(xr[:, 2])
        xr[:, 2] -= 2.0 * np.pi * np.rint((xr[0, 2] - x0[2]) / (2.0 * np.pi))
        pf = self.terminal(rr[-1]) if self.use_terminal else np.diag(np.asarray(self.tuning.q, float))
        guess = self._guess
        if guess is not None:  # keep the guess on the branch of x_0
            turns = np.rint((guess[1][0, 2] - x0[2]) / (2.0 * np.pi))
            if turns:
                guess[1][:, 2] -= 2.0 * np.pi * turns
        mult = self._mult if self.warm_start else None
        sol, (lam_x, lam_g) = self.ocp.solve(x0, xr, self.u_prev, pf, guess if self.warm_start else None, mult)
        self.last = sol
        finite = np.all(np.isfinite(sol.u)) and np.all(np.isfinite(sol.x))
        if not sol.success:
            self.failures += 1
        if finite:
            u, x = sol.u, sol.x
        elif self._guess is not None:
            u, x = self._guess
        else:
            u = np.tile(self.u_prev, (n, 1))
            x = self.ocp.rollout(x0, u)
        tau = np.clip(u[0], -tmax, tmax)
        # shift by one sample for the next warm start
        shift = np.minimum(np.arange(1, n + 1), n - 1)
        u_next, x_next = u[shift].copy(), x[shift].copy()
        x_next[-1] = np.array(self.ocp.F(x[-1], u[-1]), float).ravel()
        self._guess = (u_next, x_next)
        if sol.success and finite:
            lx = lam_x.reshape(n, NU + NX)[shift].ravel()
            lg = lam_g.reshape(n, NX)[shift].ravel()
            self._mult = (lx, lg)
        else:
            self._mult = None
        self.u_prev = tau.copy()
        e = x - xr
        e[:, 2] = wrap_angle(e[:, 2])
        plan = np.empty((PREVIEW, NX))
        e0 = x0 - rr[0, :NX]
        e0[2] = wrap_angle(e0[2])
        plan[0], plan[1:n + 1], plan[n + 1:] = e0, e, e[-1]
        saturated = bool(np.any(np.abs(tau) >= tmax * (1.0 - 1e-4)))
        status = Status.FALLBACK if not sol.success else (Status.SATURATED if saturated else Status.OK)
        return ControllerOutputs(tau=tau, plan_t0=inp.t + self.delay * self.ts, plan=plan, status=status,
                                 iterations=sol.iterations, saturated=saturated,
                                 extra={"solve_time": sol.solve_time, "cpu_time": sol.cpu_time,
                                        "ipopt_status": sol.status,
                                        "cost": sol.cost, "x0": x0, "xbar": x, "ubar": u, "pf": pf})


# --------------------------------------------------------------------------- closed loop
@dataclass(frozen=True)
class Case:
    """What both controllers share: robot parameters, step, horizon, tuning, start and reference.

    Attributes
    ----------
    params : RobotParams
    ts : float  sample time [s]
    horizon : int
    tuning : controllers.nmpc.NMPCTuning  (the scenario's, formation term irrelevant)
    delay_steps : int  1 under Jacobi stepping, 0 under Gauss-Seidel
    x_init : (5,) array  initial state (pose of robot 1, at rest)
    plan : wmr.planner.Plan
    robot : int  0-based robot index in the plan
    disturbances : tuple of (start [s], stop [s], (tauR, tauL) [N.m])
    steps : int  the whole run (arrival + settle time)
    """

    params: RobotParams
    ts: float
    horizon: int
    tuning: object
    delay_steps: int
    x_init: np.ndarray
    plan: object
    robot: int
    disturbances: tuple
    steps: int

    def reference(self, t: float) -> np.ndarray:
        """Preview (PREVIEW, 7) at time ``t`` [s], as the Planner FMU writes it."""
        return self.plan.reference(self.robot, t + self.ts * np.arange(PREVIEW))

    def disturbance(self, t: float) -> np.ndarray:
        """Disturbance torque (2,) [N.m] over the step starting at ``t`` (Robot FMU's rule)."""
        d = np.zeros(NU)
        for start, stop, torque in self.disturbances:
            if start <= t + 1e-9 < stop:
                d += torque
        return d


def paper_case(robot_name: str = "robot1", disturbance: bool = True) -> Case:
    """The :class:`Case` of one robot of the paper scenario (NMPC tuning from its ``[controller]`` table)."""
    s = load_scenario("paper").with_overrides(controller_kind="nmpc", formation_cost=False)
    names = [r.name for r in s.robots]
    index = names.index(robot_name)
    plan = plan_scenario(s)
    h = s.simulation.step_size
    steps = steps_for(stop_time_for(s, plan), h)  # the stop time of the command line, on its grid
    dist = tuple((d.start, d.stop, np.array(d.torque, float)) for d in s.disturbances
                 if d.robot == robot_name) if disturbance else ()
    x_init = np.array(list(s.robots[index].initial_pose) + [0.0, 0.0])
    return Case(params=s.robot, ts=h, horizon=s.controller.horizon, tuning=s.controller.settings_for("nmpc"),
                delay_steps=1 if s.simulation.stepping == "jacobi" else 0, x_init=x_init, plan=plan,
                robot=index, disturbances=dist, steps=steps)


def inputs_for(t: float, state: np.ndarray, ref: np.ndarray) -> ControllerInputs:
    """ControllerInputs as the controller FMU builds them, for a robot without neighbours."""
    return ControllerInputs(t=t, state=np.array(state, float), ref=np.asarray(ref, float),
                            nb_state=np.zeros((0, NX)), nb_ref=np.zeros((0, NX)),
                            nb_plan_t0=np.zeros(0), nb_plan=np.zeros((0, PREVIEW, NX)))


def closed_loop_cost(states: np.ndarray, refs: np.ndarray, applied: np.ndarray, q, r) -> float:
    """Cost of a closed-loop run: ``sum_{k=1}^{K} e_k' Q e_k + sum_{k=0}^{K-1} du_k' R du_k``.

    ``states`` (K+1, 5) are x_0..x_K, ``refs`` (K+1, >= 5) the references at the same times,
    ``applied`` (K, 2) the commanded torques applied over each step [N.m] (without the
    disturbance), ``du_k = applied_k - applied_{k-1}`` with ``applied_{-1} = 0``
    (the robots start at rest with zero torque).  The NMPC's stage cost on the actual
    trajectory, the same function for every controller.
    """
    e = np.asarray(states, float)[1:] - np.asarray(refs, float)[1:, :NX]
    e[:, 2] = wrap_angle(e[:, 2])
    du = np.diff(np.vstack([np.zeros(NU), np.asarray(applied, float)]), axis=0)
    return float(np.sum(np.asarray(q, float) * e ** 2) + np.sum(np.asarray(r, float) * du ** 2))


def _summary(times: list) -> dict:
    t = np.asarray(times, float) * 1e3
    return {"median_ms": float(np.median(t)), "p95_ms": float(np.percentile(t, 95)),
            "mean_ms": float(np.mean(t)), "max_ms": float(np.max(t))}


class _Loop:
    """One controller's closed loop, stepped one sample at a time (so that several loops
    can be interleaved and share the machine's load)."""

    def __init__(self, name: str, controller, case: Case, solver_only: bool = False):
        self.name, self.ctrl, self.case = name, controller, case
        #: time the solver call reported in ``out.extra`` ("solve_time", "cpu_time") instead of compute
        self.solver_only = solver_only
        self.x = case.x_init.copy()
        self.applied = np.zeros(NU)  # Jacobi: the robot's torque input before the first command
        self.states, self.refs, self.taus = [self.x.copy()], [], []
        self.times, self.cpu, self.solver_times, self.solver_cpu = [], [], [], []
        self.status = []
        self.iterations = []

    def step(self, k: int) -> None:
        case = self.case
        t = k * case.ts
        ref = case.reference(t)
        inp = inputs_for(t, self.x, ref)
        cpu = time.process_time()
        start = time.perf_counter()
        out = self.ctrl.compute(inp)
        wall = time.perf_counter() - start
        cpu = time.process_time() - cpu
        self.times.append(wall)
        self.cpu.append(cpu)
        self.solver_times.append(out.extra.get("solve_time", wall) if self.solver_only else wall)
        self.solver_cpu.append(out.extra.get("cpu_time", cpu) if self.solver_only else cpu)
        self.status.append(int(out.status))
        self.iterations.append(int(out.iterations))
        self.refs.append(ref[0])
        tau = np.asarray(out.tau, float).copy()
        if case.delay_steps:  # computed from the state at t, applied over [t + Ts, t + 2 Ts]
            u, self.applied = self.applied, tau
        else:
            u = tau
        self.taus.append(u)
        self.x = robot.step(self.x, u + case.disturbance(t), case.ts, case.params)
        self.states.append(self.x.copy())

    def result(self) -> dict:
        case = self.case
        k = len(self.taus)
        refs = np.vstack([self.refs, case.reference(k * case.ts)[:1]])
        states = np.array(self.states)
        taus = np.array(self.taus)
        e = states[1:] - refs[1:, :NX]
        e[:, 2] = wrap_angle(e[:, 2])
        out = {"cost": closed_loop_cost(states, refs, taus, case.tuning.q, case.tuning.r),
               "max_position_error": float(np.max(np.hypot(e[:, 0], e[:, 1]))),
               "max_abs_torque": float(np.max(np.abs(taus))),
               "max_abs_wheel_speed": float(np.max(np.abs(states[:, 3:5]))),
               "fallbacks": int(np.sum(np.array(self.status) == int(Status.FALLBACK))),
               "mean_iterations": float(np.mean(self.iterations))}
        out.update({f"step_{a}": b for a, b in _summary(self.times).items()})
        out.update({f"solver_{a}": b for a, b in _summary(self.solver_times).items()})
        out.update({f"step_cpu_{a}": b for a, b in _summary(self.cpu).items()})
        out.update({f"solver_cpu_{a}": b for a, b in _summary(self.solver_cpu).items()})
        out["states"], out["torques"] = states, taus
        return out


def closed_loop(loops: dict, case: Case, steps: int) -> dict:
    """Run the controllers ``loops`` (name -> (controller, solver_only)) on ``case`` for
    ``steps`` samples, interleaved sample by sample; returns name -> result (cost, limits,
    wall and process-CPU times of ``compute`` as ``step_*`` and ``step_cpu_*`` [ms], and of
    the solver call alone as ``solver_*`` when ``solver_only``, else the same)."""
    runs = [_Loop(name, c, case, f) for name, (c, f) in loops.items()]
    for k in range(steps):
        for run in runs:
            run.step(k)
    return {run.name: run.result() for run in runs}


def compare_nmpc_ipopt(steps: int | None = None, *, robot_name: str = "robot1", disturbance: bool = True,
                       converged: bool = True, terminal: str = "cached", ipopt: dict | None = None,
                       blas: int | None = 1, trajectories: bool = False) -> dict:
    """Closed-loop comparison of our NMPC (the paper scenario's configuration: real-time
    iteration) with :class:`IpoptNMPC` (IPOPT to convergence) and, with ``converged``, our
    NMPC iterated to convergence (``sqp_converge``).

    Parameters
    ----------
    steps : int, optional  number of samples (default: the whole paper run)
    robot_name : str  the robot of the paper scenario
    disturbance : bool  apply the paper's disturbance on that robot
    converged : bool  add our NMPC run to convergence
    terminal : {"cached", "exact"}  IPOPT side's terminal weight (:class:`TerminalWeight`)
    ipopt : dict  IPOPT options (default :data:`IPOPT_OPTIONS`)
    blas : int or None  OpenBLAS threads during the runs (:class:`blas_threads`; None: as is)
    trajectories : bool  keep the closed-loop states (K+1, 5) and applied torques (K, 2) as
        arrays in ``runs`` (the result is then no longer JSON-serialisable as is)

    Returns
    -------
    dict with ``ours_median_ms``, ``ours_p95_ms`` (wall time of ``compute``),
    ``ipopt_median_ms``, ``ipopt_p95_ms`` (wall time of the IPOPT call only),
    ``ipopt_step_median_ms`` (IPOPT controller's whole ``compute``), ``speedup``
    (ipopt median / ours median), the same medians in process CPU time
    (``ours_cpu_median_ms``, ``ipopt_cpu_median_ms``, ``speedup_cpu``: insensitive to
    preemption on a shared machine), ``ours_cost``, ``ipopt_cost``, ``cost_rel_diff``
    ((ours - ipopt) / ipopt), ``ipopt_failures``, ``ours_fallbacks``, ``steps``, with
    ``converged``: ``converged_median_ms``, ``converged_p95_ms``, ``converged_cost``,
    ``converged_cost_rel_diff``, the machine's ``load_average`` (1 min, before and after)
    and ``cpu_count``, and ``runs`` (per-controller details).

    The controllers are stepped in turn at every sample (:func:`closed_loop`), so that a
    varying load from other processes affects them alike; compare ratios from one run.
    """
    case = paper_case(robot_name, disturbance)
    steps = case.steps if steps is None else int(steps)
    if steps < 1:
        raise ValueError(f"steps must be >= 1, got {steps!r}")
    common = dict(delay_steps=case.delay_steps, horizon=case.horizon)
    ours = NonlinearMPC(case.params, case.ts, case.tuning, formation_cost=False, **common)
    ipo = IpoptNMPC(case.params, case.ts, case.tuning, terminal=terminal, ipopt=ipopt, **common)
    loops = {"ours": (ours, False), "ipopt": (ipo, True)}
    if converged:
        conv = NonlinearMPC(case.params, case.ts, replace(case.tuning, sqp_converge=True),
                            formation_cost=False, **common)
        loops["converged"] = (conv, False)
    load_before = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    with blas_threads(blas):
        runs = closed_loop(loops, case, steps)
    load_after = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    o, i = runs["ours"], runs["ipopt"]
    result = {
        "ours_median_ms": o["step_median_ms"], "ours_p95_ms": o["step_p95_ms"],
        "ipopt_median_ms": i["solver_median_ms"], "ipopt_p95_ms": i["solver_p95_ms"],
        "ipopt_step_median_ms": i["step_median_ms"],
        "speedup": i["solver_median_ms"] / o["step_median_ms"],
        "ours_cpu_median_ms": o["step_cpu_median_ms"], "ipopt_cpu_median_ms": i["solver_cpu_median_ms"],
        "speedup_cpu": i["solver_cpu_median_ms"] / o["step_cpu_median_ms"],
        "ours_cost": o["cost"], "ipopt_cost": i["cost"],
        "cost_rel_diff": (o["cost"] - i["cost"]) / i["cost"],
        "ipopt_failures": int(ipo.failures), "ours_fallbacks": o["fallbacks"],
        "ipopt_mean_iterations": i["mean_iterations"], "steps": steps,
        "robot": robot_name, "disturbance": bool(disturbance), "terminal": terminal, "blas_threads": blas,
        "load_average": (load_before, load_after), "cpu_count": os.cpu_count(),
    }
    if converged:
        c = runs["converged"]
        result.update({"converged_median_ms": c["step_median_ms"], "converged_p95_ms": c["step_p95_ms"],
                       "converged_cost": c["cost"], "converged_cost_rel_diff": (c["cost"] - i["cost"]) / i["cost"],
                       "converged_mean_iterations": c["mean_iterations"]})
    if not trajectories:
        for r in runs.values():
            r.pop("states"), r.pop("torques")
    result["runs"] = runs
    return result


def main(argv=None) -> int:
    """``python -m orchestrator.bench.ipopt [--steps N] [--robot NAME] [--blas-threads N]
    [--no-disturbance] [--exact-terminal] [--no-converged] [--json]``: print the comparison."""
    ap = argparse.ArgumentParser(prog="python -m orchestrator.bench.ipopt", description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, help="samples (default: the whole paper run)")
    ap.add_argument("--robot", default="robot1", help="robot of the paper scenario (default robot1)")
    ap.add_argument("--blas-threads", type=int, default=1,
                    help="OpenBLAS threads during the runs (default 1; 0: leave as is)")
    ap.add_argument("--no-disturbance", action="store_true", help="leave the paper's disturbance out")
    ap.add_argument("--exact-terminal", action="store_true",
                    help="IPOPT side solves a DARE at every sample (default: the NMPC's cached rule)")
    ap.add_argument("--no-converged", action="store_true", help="skip our NMPC run to convergence")
    ap.add_argument("--json", action="store_true", help="print the result as JSON")
    args = ap.parse_args(argv)
    res = compare_nmpc_ipopt(args.steps, robot_name=args.robot, disturbance=not args.no_disturbance,
                             converged=not args.no_converged, terminal="exact" if args.exact_terminal else "cached",
                             blas=args.blas_threads or None)
    if args.json:
        print(json.dumps({"nmpc_vs_ipopt": res}, indent=2))
        return 0
    load = res["load_average"]
    print(f"NMPC vs CasADi + IPOPT: {res['steps']} steps of {res['robot']}, "
          f"disturbance {'on' if res['disturbance'] else 'off'}, terminal weight {res['terminal']}, "
          f"BLAS threads {res['blas_threads']}, load average {load[0]:.2f} -> {load[1]:.2f} "
          f"on {res['cpu_count']} cores")
    runs = res["runs"]
    print(f"{'controller':<26}{'median ms':>10}{'p95 ms':>9}{'CPU med':>9}{'CPU p95':>9}{'iters':>7}"
          f"{'cost':>12}{'rel. diff':>11}")
    rows = [("ours (RTI)", runs["ours"], "step", res["cost_rel_diff"])]
    if "converged" in runs:
        rows.append(("ours (SQP converged)", runs["converged"], "step", res["converged_cost_rel_diff"]))
    rows += [("CasADi + IPOPT (solver)", runs["ipopt"], "solver", 0.0),
             ("CasADi + IPOPT (step)", runs["ipopt"], "step", 0.0)]
    for name, r, kind, rel in rows:
        print(f"{name:<26}{r[kind + '_median_ms']:>10.3f}{r[kind + '_p95_ms']:>9.3f}"
              f"{r[kind + '_cpu_median_ms']:>9.3f}{r[kind + '_cpu_p95_ms']:>9.3f}{r['mean_iterations']:>7.2f}"
              f"{r['cost']:>12.4f}{rel:>+11.2%}")
    print(f"speedup (IPOPT solver median / ours median): {res['speedup']:.2f}x wall, {res['speedup_cpu']:.2f}x CPU; "
          f"IPOPT failures {res['ipopt_failures']}, our fallbacks {res['ours_fallbacks']}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
