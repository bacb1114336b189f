"""Generated C for the NMPC's hot path, from the one model :func:`wmr.robot.eq34`.

What is generated (CasADi SX, ``casadi.CodeGenerator``), one shared library per
:class:`Spec` (horizon N, RK4 sub-steps), every function taking its parameters
(robot, Ts, weights, limits) as inputs:

``qp``
    One SQP iteration's QP data of :class:`controllers.nmpc.NonlinearMPC`: the RK4
    map of eq. 34 and its exact sensitivities (algorithmic differentiation of the
    map) at every stage of the iterate, the defects, the cost gradient (tracking,
    terminal and formation terms, the formation term over :data:`SLOTS` neighbour
    slots with a 0/1 mask, headings wrapped as :func:`wmr.formation.wrap_angle`; the
    terminal block ``gt`` is 2 P_f or 2 Q, the other weights are fixed, the terminal
    centre ``e*`` of :meth:`controllers.nmpc.NonlinearMPC.terminal_target` when ``term`` = 1),
    and the QP condensed onto the 2N torque steps: Hessian, gradient, the predicted
    wheel-speed rows and all bounds, with ``[G | c]`` (``dx = G du + c``).  The
    condensing is the O(N^2) backward recursion (``Y_k = W_k Z_k + A_k' Y_{k+1}``,
    ``H_ij = B_i' Y_{i+1,j}``): the same Hessian as the NumPy path's ``G' W G``
    (:class:`controllers.nmpc._CondensedQP`) in fewer operations.  Also the QP's minimiser
    without bounds and rows (Cholesky of the Hessian) with its least margin to them, and for
    that minimiser the outputs of ``update`` and ``clear``: when no bound or row is active there,
    it is the QP's solution and one call does the whole iteration (no QP solver call).
``update``
    The step: ``x += G dz + c``, ``u += dz``, the largest step and the predicted
    tracking errors of x_0..x_N (the published plan).
``predict``
    :data:`Spec.prediction_substeps` RK4 steps of eq. 34 over Ts (delay compensation
    and the wheel-speed guard).
``stage``
    The RK4 map and its Jacobians A, B at one point (the terminal weight's DARE).
``newton``
    One Newton step on that DARE (the gain, and the Lyapunov equation by Smith's doubling).
``clear``
    The avoidance's sufficient test (:func:`controllers.avoidance.clear`) for the QP's solution
    without rows: the neighbours' predicted discs (:data:`SLOTS`) and up to
    :data:`OBSTACLE_SLOTS` obstacles' (their centres an input), as one margin.

The NumPy path (:mod:`controllers.discretisation` and :mod:`controllers.nmpc`)
computes the same numbers; ``tests/test_nmpc_codegen.py`` checks the two against
each other to 1e-12.  The library is named by :func:`spec_key`, a hash of the
sources it is generated from (this module, :mod:`wmr.codegen` and :mod:`wmr.robot`)
and of the spec, and so are its symbols: two builds never clash in one process.
The machinery (compiling, the cache, the ctypes binding) is :mod:`wmr.codegen`'s,
which also generates the plant's step for the Robot FMU.

Where it comes from: ``formation build`` (:mod:`fmus.build`) compiles it into the
NonlinearMPC FMU's resources, and the FMU loads it from there; in-process,
:func:`load` finds it in a cache folder (:func:`cache_dir`), generating and
compiling it there on first use.  Without CasADi or a C compiler (:func:`find_compiler`:
``$CC``, ``cc``, ``gcc``, ``clang``, else the ``ziglang`` package's ``zig cc``)
nothing is generated and the NMPC runs its NumPy path (:func:`load` says why).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from wmr import codegen, robot
# the machinery is wmr.codegen's; its names are this module's too (the NMPC's callers use them)
from wmr.codegen import (CACHE_ENV, CFLAGS, Call, CodegenUnavailable, cache_dir, cached_library,  # noqa: F401
                         compile_library, find_compiler, library_name)

from .interface import MAX_NEIGHBOURS

NX, NU = robot.NX, robot.NU
#: neighbour slots of the formation term (every slot the controller interface has)
SLOTS = MAX_NEIGHBOURS
#: SHA-256 of the sources the generated code depends on (this module, :mod:`wmr.codegen` and
#: :mod:`wmr.robot`, as in the repository), read once at import: the key names the code that
#: runs, even if the files change later
_SOURCE_DIGEST = codegen.source_digest(__name__, (__file__, codegen.__file__, robot.__file__))


@dataclass(frozen=True)
class Spec:
    """What one generated library is specialised to (everything else is an input)."""

    horizon: int  #: N
    substeps: int  #: RK4 steps per sample of the SQP's prediction model
    prediction_substeps: int  #: RK4 steps of ``predict``

    def prefix(self) -> str:
        """The library's name and its symbols' prefix (:func:`wmr.codegen.library_name`)."""
        return _prefix(self)

    def functions(self) -> list:
        return functions(self)


def spec_key(spec: Spec) -> str:
    """Hex SHA-256 of the generating sources (as imported), the spec, :data:`CFLAGS` and :data:`SLOTS`."""
    return codegen.library_key(f"{_SOURCE_DIGEST} {SLOTS}", spec)


def _prefix(spec: Spec) -> str:
    return f"formation_nmpc_{spec_key(spec)[:16]}"


# --------------------------------------------------------------------------- the functions
def qp_inputs(n: int) -> dict[str, tuple[int, ...]]:
    """Inputs of ``qp`` for horizon ``n``: name -> shape of the NumPy array (row-major).

    ``x0`` the initial state, ``xbar`` (x_1..x_N), ``ubar`` (u_0..u_{N-1}) the iterate,
    ``xr`` the reference of x_1..x_N, ``ej`` the neighbours' predicted errors per slot and
    ``mask`` 1 for a slot in use, ``gq`` = 2 q, ``gp`` = 2 p, ``r2`` = 2 r, ``gt`` the terminal
    block (2 P_f or 2 Q) before its rotation by ``turn`` = (cos, sin) of the angle the reference
    heading turned since (``T gt T'``, ``T = diag(rot(turn), 1, 1, 1)``, as
    :attr:`controllers.nmpc.NonlinearMPC.terminal_weight`), ``term`` 1 with the terminal cost, ``uprev`` the torque being
    applied, ``lim`` (max torque, max wheel speed), ``fresh`` 1 on a freshly shifted guess,
    ``par`` the :data:`wmr.robot.MODEL_PARAMETERS` and Ts, and the inputs of ``update`` and
    ``clear`` that are not ``qp``'s outputs (``r0``; ``now``, ``nbref``, ``obs``, ``reach``), for
    the free minimiser's outputs (:func:`qp_outputs`)."""
    return {"x0": (NX,), "xbar": (n, NX), "ubar": (n, NU), "xr": (n, NX), "ej": (SLOTS, n, NX),
            "mask": (SLOTS,), "gq": (NX,), "gt": (NX, NX), "turn": (2,),
            "term": (1,), "gp": (NX,), "r2": (NU,), "uprev": (NU,), "lim": (2,), "fresh": (1,),
            "par": (len(robot.MODEL_PARAMETERS) + 1,), "r0": (NX,),
            "now": (3,), "nbref": (SLOTS, 2), "obs": (OBSTACLE_SLOTS, n, 2), "reach": (SLOTS + OBSTACLE_SLOTS,)}


def qp_outputs(n: int) -> dict[str, tuple[int, ...]]:
    """Outputs of ``qp``: the condensed QP ``min 1/2 dz'h dz + f'dz``, ``lo <= (dz, a dz) <= hi``
    (torque bounds, then the wheel-speed rows ``a``), ``gc`` = [G | c] (``dx = G dz + c``,
    rows (k, state)), ``xb`` the iterate's states after the fresh shift, ``s0`` the first
    stage's sensitivities d x_1 / d(phi, wR, wL, tauR, tauL), ``free`` the minimiser without the
    bounds and rows and ``margin`` its least margin to them (:func:`_unconstrained`), and for
    that minimiser the outputs of ``update`` (``fxbar``, ``fubar``, ``feplan``, ``fstep``) and
    of ``clear`` (``fclear``): when it is the solution, one call does the whole iteration."""
    nu = NU * n
    return {"h": (nu, nu), "f": (nu,), "a": (2 * n, nu), "lo": (2 * nu,), "hi": (2 * nu,),
            "gc": (n * NX, nu + 1), "xb": (n, NX), "s0": (NX, NX), "free": (nu,), "margin": (1,),
            **{f"f{k}": v for k, v in update_outputs(n).items()}, "fclear": (1,)}


def update_inputs(n: int) -> dict[str, tuple[int, ...]]:
    """Inputs of ``update``: the QP's solution ``dz``, ``qp``'s ``gc`` and ``xb``, the iterate's
    torques, the references of x_1..x_N (``xr``) and of x_0 (``r0``), and x_0."""
    return {"dz": (NU * n,), "gc": (n * NX, NU * n + 1), "xb": (n, NX), "ubar": (n, NU), "xr": (n, NX),
            "x0": (NX,), "r0": (NX,)}


def update_outputs(n: int) -> dict[str, tuple[int, ...]]:
    """Outputs of ``update``: the new iterate, the predicted tracking errors of x_0..x_N
    (headings wrapped) and the step's largest component."""
    return {"xbar": (n, NX), "ubar": (n, NU), "eplan": (n + 1, NX), "step": (1,)}


#: fixed and moving obstacles the generated avoidance test (``clear``) takes; with more the
#: NumPy test runs (:meth:`controllers.nmpc.NonlinearMPC._solve_avoiding`)
OBSTACLE_SLOTS = 8
#: ``reach`` of an unused disc slot [m]: its gap is never the least
UNUSED_REACH = -1e30


def clear_inputs(n: int) -> dict[str, tuple[int, ...]]:
    """Inputs of ``clear``: ``qp``'s ``gc``, ``xb``, ``xr`` and ``ej``, the QP's solution ``dz``,
    the reference now (x, y, phi: ``now``), the neighbours' references (x, y per slot:
    ``nbref``), the obstacles' centres at x_1..x_N (``obs``) and every slot's reach (the
    :data:`SLOTS` neighbours, then the :data:`OBSTACLE_SLOTS` obstacles; :data:`UNUSED_REACH`
    for a slot not in use)."""
    return {"gc": (n * NX, NU * n + 1), "xb": (n, NX), "xr": (n, NX), "ej": (SLOTS, n, NX), "dz": (NU * n,),
            "now": (3,), "nbref": (SLOTS, 2), "obs": (OBSTACLE_SLOTS, n, 2), "reach": (SLOTS + OBSTACLE_SLOTS,)}


def clear_outputs(n: int) -> dict[str, tuple[int, ...]]:
    """Output of ``clear``: the least over the samples of (least gap to a disc - the step's
    length at C), >= 0 when :func:`controllers.avoidance.clear` holds."""
    return {"margin": (1,)}


def _clear_function(ca, spec: Spec, name: str):
    """``clear``: :func:`_clear_margin` of its inputs."""
    s = codegen.symbols(ca, clear_inputs(spec.horizon))
    margin = _clear_margin(ca, spec.horizon, s["gc"].T, s["xb"], s["dz"], s)
    return codegen.dense_function(ca, name, s, {"margin": margin}, clear_inputs(spec.horizon), clear_outputs(spec.horizon))


def _clear_margin(ca, n: int, gc, xb, dz, s: dict):
    """:func:`controllers.avoidance.clear`'s margin for the step ``dz`` from the iterate's states
    ``xb`` (5, N) with ``gc`` = [G | c] (5N, 2N + 1), for the neighbours' and obstacles' discs
    of the inputs ``s`` (``xr``, ``ej``, ``now``, ``nbref``, ``obs``, ``reach`` of
    :func:`clear_inputs`): the neighbours' centres as
    :func:`controllers.avoidance.neighbour_positions` (same order of operations; the distance as
    sqrt of the squares, so a borderline decision may differ by rounding: either branch then
    gives the same solution)."""
    nu = NU * n
    c = ca.reshape(gc[:, nu], NX, n)
    moved = ca.reshape(ca.mtimes(gc[:, :nu], dz), NX, n)
    now, reach = s["now"], s["reach"]
    margins = []
    for k in range(n):
        px, py = xb[0, k] + c[0, k], xb[1, k] + c[1, k]
        turn = s["xr"][2, k] - now[2]
        cs, sn = ca.cos(turn), ca.sin(turn)
        gaps = []
        for j in range(SLOTS):
            ox, oy = s["nbref"][0, j] - now[0], s["nbref"][1, j] - now[1]
            cx = ((ox * cs - oy * sn) + s["xr"][0, k]) + s["ej"][0, j * n + k]
            cy = ((ox * sn + oy * cs) + s["xr"][1, k]) + s["ej"][1, j * n + k]
            gaps.append(ca.sqrt((px - cx) ** 2 + (py - cy) ** 2) - reach[j])
        for o in range(OBSTACLE_SLOTS):
            cx, cy = s["obs"][0, o * n + k], s["obs"][1, o * n + k]
            gaps.append(ca.sqrt((px - cx) ** 2 + (py - cy) ** 2) - reach[SLOTS + o])
        margins.append(_least(ca, gaps) - ca.sqrt(moved[0, k] ** 2 + moved[1, k] ** 2))
    return _least(ca, margins)


def _least(ca, values: list):
    """The least of ``values`` (symbols), as ``fmin(..fmin(fmin(v0, v1), v2).., vn)``."""
    least = values[0]
    for v in values[1:]:
        least = ca.fmin(least, v)
    return least


_SMALL = {"predict": codegen.STEP_IO,
          "stage": (codegen.STEP_IO[0], {"f": (NX,), "a": (NX, NX), "b": (NX, NU)})}


def _wrap(ca, a):
    """``wmr.formation.wrap_angle``: NumPy's remainder(a + pi, 2 pi) - pi (fmod, sign of 2 pi)."""
    t = ca.fmod(a + math.pi, 2.0 * math.pi)
    return ca.if_else(t < 0, t + 2.0 * math.pi, t) - math.pi


def _stage_function(ca, substeps: int):
    x, u = ca.SX.sym("x", NX), ca.SX.sym("u", NU)
    par = ca.SX.sym("par", len(robot.MODEL_PARAMETERS) + 1)
    f = codegen.rk4(ca, x, u, par, substeps)
    return ca.Function("stage", [x, u, par], [f, ca.jacobian(f, x), ca.jacobian(f, u)])


def _qp_function(ca, spec: Spec, name: str):
    """The SX function ``qp`` (module docstring; the NumPy path is NonlinearMPC's SQP loop)."""
    n, nu = spec.horizon, NU * spec.horizon
    s = codegen.symbols(ca, qp_inputs(n))
    stage = _stage_function(ca, spec.substeps)
    xs = ca.horzcat(s["x0"], s["xbar"][:, :n - 1])
    fk, ak, bk = [], [], []
    for k in range(n):
        f, a, b = stage(xs[:, k], s["ubar"][:, k], s["par"])
        fk.append(f)
        ak.append(a)
        bk.append(b)
    # the shifted guess's last state is F(x_N, u_{N-1}) of the previous solution
    xb = ca.horzcat(s["xbar"][:, :n - 1], ca.if_else(s["fresh"], fk[-1], s["xbar"][:, n - 1]))
    e = xb - s["xr"]
    e = ca.vertcat(e[0:2, :], _wrap(ca, e[2, :]), e[3:5, :])
    # centre of the terminal cost (with term = 1): e* = (Q + M P)^-1 P sum_j e_j,N
    den = 0.5 * (s["gq"] + s["gp"] * ca.sum1(s["mask"]))
    last = 0
    for j in range(SLOTS):
        last = last + s["mask"][j] * s["ej"][:, j * n + n - 1]
    e_star = s["term"] * ca.if_else(den > 0, 0.5 * s["gp"] * last / den, 0)
    rot = ca.SX.eye(NX)  # T: the terminal block rotated with the reference heading
    rot[0, 0], rot[0, 1], rot[1, 0], rot[1, 1] = s["turn"][0], -s["turn"][1], s["turn"][1], s["turn"][0]
    gt = ca.mtimes(ca.mtimes(rot, s["gt"].T), rot.T)
    gx = []
    for k in range(n):
        g = s["gq"] * e[:, k] if k < n - 1 else ca.mtimes(gt, e[:, k] - e_star)
        form = 0
        for j in range(SLOTS):
            d = e[:, k] - s["ej"][:, j * n + k]
            form = form + s["mask"][j] * ca.vertcat(d[0:2], _wrap(ca, d[2]), d[3:5])
        gx.append(g + s["gp"] * form)
    du = ca.horzcat(s["ubar"][:, 0] - s["uprev"], s["ubar"][:, 1:] - s["ubar"][:, :-1]) * ca.repmat(s["r2"], 1, n)
    gu = ca.horzcat(du[:, :-1] - du[:, 1:], du[:, -1])
    # Hessian blocks: stage 2 (Q + M P) (diagonal), terminal gt + 2 M P (M neighbours in use)
    n_nb = ca.sum1(s["mask"])
    w = [ca.diag(s["gq"] + s["gp"] * n_nb)] * (n - 1) + [gt + ca.diag(s["gp"] * n_nb)]
    # forward: c_k and Z_{k,j} = d x_k / d du_j (state k = 1..N, list index k - 1)
    z = [[None] * n for _ in range(n)]
    c = [None] * n
    for k in range(n):
        dk = fk[k] - xb[:, k]
        c[k] = dk if k == 0 else ca.mtimes(ak[k], c[k - 1]) + dk
        for j in range(k):
            z[k][j] = ca.mtimes(ak[k], z[k - 1][j])
        z[k][k] = bk[k]
    # backward: Y_{k,j} = W_k Z_{k,j} + A_{k+1}' Y_{k+1,j};  H_kj = B_k' Y_{k,j},  f_k = B_k' y_k
    hb = [[None] * n for _ in range(n)]
    fl = [None] * n
    y, yj = None, [None] * n
    for k in range(n - 1, -1, -1):
        yk = ca.mtimes(w[k], c[k]) + gx[k]
        y = yk if k == n - 1 else yk + ca.mtimes(ak[k + 1].T, y)
        for j in range(k + 1):
            wz = ca.mtimes(w[k], z[k][j])
            yj[j] = wz if k == n - 1 else wz + ca.mtimes(ak[k + 1].T, yj[j])
        fl[k] = ca.mtimes(bk[k].T, y)
        for j in range(k + 1):
            hb[k][j] = ca.mtimes(bk[k].T, yj[j])
    h = ca.SX.zeros(nu, nu)
    for k in range(n):
        for j in range(k + 1):
            h[2 * k:2 * k + 2, 2 * j:2 * j + 2] = hb[k][j]
            if j < k:
                h[2 * j:2 * j + 2, 2 * k:2 * k + 2] = hb[k][j].T
    diff = ca.DM.eye(nu) - ca.DM(np.eye(nu, k=-NU))  # torque increments du_k - du_{k-1}
    h = h + ca.mtimes(diff.T, ca.mtimes(ca.diag(ca.repmat(s["r2"], n, 1)), diff))
    gc = ca.SX.zeros(n * NX, nu + 1)
    for k in range(n):
        for j in range(k + 1):
            gc[NX * k:NX * (k + 1), 2 * j:2 * j + 2] = z[k][j]
        gc[NX * k:NX * (k + 1), nu] = c[k]
    rows = ca.vertcat(*[gc[NX * k + 3:NX * k + 5, :nu] for k in range(n)])
    wf = ca.vertcat(*[xb[3:5, k] + c[k][3:5] for k in range(n)])
    uf = ca.vec(s["ubar"])
    lim_u, lim_w = s["lim"][0], s["lim"][1]
    grad = ca.vertcat(*fl) + ca.vec(gu)
    lo = ca.vertcat(-lim_u - uf, -lim_w - wf)
    hi = ca.vertcat(lim_u - uf, lim_w - wf)
    free, margin = _unconstrained(ca, h, grad, rows, lo, hi)
    outs = {"h": h.T, "f": grad, "a": rows.T, "lo": lo, "hi": hi,
            "gc": gc.T, "xb": xb, "s0": ca.horzcat(ak[0][:, 2:5], bk[0]).T, "free": free, "margin": margin}
    # the step and the avoidance test for the free minimiser, as update and clear compute them
    outs.update({f"f{k}": v for k, v in _step(ca, n, gc, xb, free, s).items()})
    outs["fclear"] = _clear_margin(ca, n, gc, xb, free, s)
    return codegen.dense_function(ca, name, s, outs, qp_inputs(n), qp_outputs(n))


def _unconstrained(ca, h, f, rows, lo, hi):
    """The minimiser ``-H^-1 f`` of the QP without its bounds and rows (CasADi's Cholesky
    factorisation of H, which is positive definite: every r > 0) and its least margin to them:
    the least of ``z - lo``, ``hi - z`` over the torque bounds and of ``a z - lo``, ``hi - a z``
    over the rows.  With a margin >= 0 it is the QP's solution (no constraint active; a NaN
    margin, from an H that is not numerically positive definite, is not >= 0)."""
    nu = h.size1()
    r = ca.chol(h)  # upper triangular, H = R'R
    z = -ca.solve(r, ca.solve(r.T, f))
    az = ca.mtimes(rows, z)
    gaps = ca.vertcat(z - lo[:nu], hi[:nu] - z, az - lo[nu:], hi[nu:] - az)
    return z, _least(ca, ca.vertsplit(gaps))


def _update_function(ca, spec: Spec, name: str):
    """``update``: :func:`_step` of its inputs."""
    n = spec.horizon
    s = codegen.symbols(ca, update_inputs(n))
    outs = _step(ca, n, s["gc"].T, s["xb"], s["dz"], s)  # gc: (5N, 2N + 1) from the row-major input
    return codegen.dense_function(ca, name, s, outs, update_inputs(n), update_outputs(n))


def _step(ca, n: int, gc, xb, dz, s: dict) -> dict:
    """The SQP step ``dz`` from the iterate's states ``xb`` (5, N) with ``gc`` = [G | c]
    (5N, 2N + 1) and the inputs ``s`` (``ubar``, ``xr``, ``x0``, ``r0``): the outputs of
    :func:`update_outputs`."""
    nu = NU * n
    dx = ca.reshape(ca.mtimes(gc[:, :nu], dz) + gc[:, nu], NX, n)
    xbar = xb + dx
    e = ca.horzcat(s["x0"], xbar) - ca.horzcat(s["r0"], s["xr"])  # x_0 and its reference first
    e = ca.vertcat(e[0:2, :], _wrap(ca, e[2, :]), e[3:5, :])
    step = ca.fmax(ca.mmax(ca.fabs(dx)), ca.mmax(ca.fabs(dz)))
    return {"xbar": xbar, "ubar": s["ubar"] + ca.reshape(dz, NU, n), "eplan": e, "step": step}


def _small_functions(ca, spec: Spec, prefix: str) -> list:
    predict = codegen.step_function(ca, f"{prefix}_predict", spec.prediction_substeps)
    ins, outs = _SMALL["stage"]
    s = codegen.symbols(ca, ins)
    f, a, b = _stage_function(ca, spec.substeps)(s["x"], s["u"], s["par"])
    stage = codegen.dense_function(ca, f"{prefix}_stage", s, {"f": f, "a": a.T, "b": b.T}, ins, outs)
    return [predict, stage, _newton_function(ca, f"{prefix}_newton")]


#: doublings of the Lyapunov series in ``newton``: its terms up to Acl^(2^16 - 1) (enough for a
#: spectral radius up to about 0.9995 at 1e-16; the paper's gains give at most 0.996)
NEWTON_DOUBLINGS = 16
#: ``newton``'s inputs and outputs (NumPy shapes)
NEWTON_IO = ({"p": (NX, NX), "a": (NX, NX), "b": (NX, NU), "q": (NX, NX), "r": (NU, NU)},
             {"p": (NX, NX), "acl": (NX, NX), "tail": (1,)})


def _newton_function(ca, name: str):
    """``newton``: one step of Newton's method on the DARE (Hewer's iteration, as
    :func:`controllers.nmpc.solve_dare`): the gain ``K = (R + B'PB)^-1 B'PA`` of ``p``, ``Acl = A - BK``
    and the solution of the Lyapunov equation ``P = Acl' P Acl + Q + K'RK`` as its series
    ``sum_j (Acl')^j (Q + K'RK) Acl^j`` summed by :data:`NEWTON_DOUBLINGS` doublings (Smith's
    method), symmetrised; ``tail`` the largest entry of ``Acl^(2^doublings)``, which bounds the
    series' remainder (the caller solves the equation otherwise when it is not small)."""
    ins, outs = NEWTON_IO
    s = codegen.symbols(ca, ins)
    p, a, b, q, r = (s[k].T for k in ("p", "a", "b", "q", "r"))  # (NumPy matrices arrive transposed)
    bp = ca.mtimes(b.T, p)
    k = ca.mtimes(ca.inv(r + ca.mtimes(bp, b)), ca.mtimes(bp, a))
    acl = a - ca.mtimes(b, k)
    x = q + ca.mtimes(ca.mtimes(k.T, r), k)
    m = acl.T
    for _ in range(NEWTON_DOUBLINGS):
        x = x + ca.mtimes(ca.mtimes(m, x), m.T)
        m = ca.mtimes(m, m)
    p_new = 0.5 * (x + x.T)
    return codegen.dense_function(ca, name, s, {"p": p_new.T, "acl": acl.T, "tail": ca.mmax(ca.fabs(m))}, ins, outs)


def functions(spec: Spec) -> list:
    """The CasADi Functions ``<prefix>_qp``, ``_update``, ``_predict``, ``_stage``, ``_newton``,
    ``_clear`` of ``spec``."""
    ca = codegen.casadi_module()
    prefix = _prefix(spec)
    return [_qp_function(ca, spec, f"{prefix}_qp"), _update_function(ca, spec, f"{prefix}_update")] \
        + _small_functions(ca, spec, prefix) + [_clear_function(ca, spec, f"{prefix}_clear")]


def c_source(spec: Spec) -> str:
    """The C source of the library of ``spec`` (CasADi's code generator)."""
    return codegen.c_source(spec)


# --------------------------------------------------------------------------- loading
class GeneratedNMPC:
    """The functions of one generated library (module docstring), bound through ctypes.

    The buffers are shared where one function's output is the next one's input:
    ``update`` reads ``qp``'s ``gc`` and ``xb`` outputs and its ``ubar`` and ``xr``
    inputs in place.  Nothing is kept between calls in C: the functions are pure.

    Parameters
    ----------
    path : Path  the library (:func:`library_name` of ``spec``)
    spec : Spec
    """

    def __init__(self, path: Path, spec: Spec):
        self.path = Path(path)
        self.spec = spec
        lib = codegen.open_library(self.path)
        prefix, n = _prefix(spec), spec.horizon
        try:
            self.qp = Call(lib, f"{prefix}_qp", qp_inputs(n), qp_outputs(n))
            self.update = Call(lib, f"{prefix}_update", update_inputs(n), update_outputs(n))
            self.predict = Call(lib, f"{prefix}_predict", *_SMALL["predict"])
            self.stage = Call(lib, f"{prefix}_stage", *_SMALL["stage"])
            self.newton = Call(lib, f"{prefix}_newton", *NEWTON_IO)
            self.clear = Call(lib, f"{prefix}_clear", clear_inputs(n), clear_outputs(n))
        except AttributeError as exc:
            raise CodegenUnavailable(f"{self.path.name}: {exc}") from None
        self._lib = lib
        for name in ("gc", "xb"):
            self.update.bind(name, self.qp.res[name])
        for name in ("ubar", "xr", "x0", "r0"):
            self.update.bind(name, self.qp.arg[name])
        self.stage.bind("par", self.qp.arg["par"])
        self.predict.bind("par", self.qp.arg["par"])
        for name in ("gc", "xb"):
            self.clear.bind(name, self.qp.res[name])
        for name in ("xr", "ej", "now", "nbref", "obs", "reach"):
            self.clear.bind(name, self.qp.arg[name])
        self.clear.bind("dz", self.update.arg["dz"])
        self.qp.arg["reach"][:] = UNUSED_REACH


def load(spec: Spec, library_dir: Path | None = None) -> tuple[GeneratedNMPC | None, str]:
    """The generated library of ``spec``: from ``library_dir`` (e.g. an FMU's resources; never
    compiled there), or with ``library_dir`` None from :func:`cache_dir`, generated and
    compiled on first use.  Returns ``(library, "")``, or ``(None, reason)`` when the NumPy
    path has to be used (:func:`wmr.codegen.load`)."""
    return codegen.load(GeneratedNMPC, spec, library_dir)
