"""RK4 discretisation of eq. 34 over one sample, with its exact sensitivities.

The discrete map ``x+ = F(x, u)`` integrates the continuous dynamics of
:mod:`wmr.robot` (eq. 34) over ``h = Ts`` with ``substeps`` classical RK4
steps, the input held constant (zero-order hold).  Its Jacobians
``A = dF/dx`` and ``B = dF/du`` are *exact* for this map (not a finite
difference and not the continuous-time Jacobian times Ts): the chain rule is
propagated through every RK4 stage,

    x_s = x + a_s h K_{s-1},           dx_s = S + a_s h dK_{s-1}
    K_s = f(x_s, u),                   dK_s = Jx(x_s) dx_s + [0 | G]
    x+  = x + h/6 (K1 + 2K2 + 2K3 + K4),  S+ = S + h/6 (dK1 + 2dK2 + 2dK3 + dK4)

with ``Jx`` the exact continuous Jacobian of eq. 34 (the same formulas as
:func:`wmr.robot.jacobian`) and ``G`` its constant input matrix.

Everything is batched over the leading axis (all horizon stages at once); the
model evaluation :func:`rhs_and_jacobian` is a fused re-implementation of
:func:`wmr.robot.dynamics` and :func:`wmr.robot.jacobian` that shares the
trigonometric and wheel-speed terms and needs ~25 NumPy calls per stage instead
of ~60 (tests check that it agrees with :mod:`wmr.robot` to rounding).

Structure used to keep it cheap: eq. 34 does not depend on the position
(X, Y), so ``dF/dX = e_X`` and ``dF/dY = e_Y`` exactly; only the sensitivities
with respect to ``z = (phi, wR, wL, tauR, tauL)`` are propagated
(:meth:`RK4Map.linearise_compact` returns them as ``S = dF/dz``, shape (N, 5, 5)).
"""
from __future__ import annotations

import numpy as np

from wmr import robot
from wmr.robot import ModelConstants, rhs_and_jacobian  # noqa: F401 (re-exported)
from wmr.params import RobotParams

NX, NU = robot.NX, robot.NU


#: RK4 stage coefficients: x_s = x + A_S[s] h K_{s-1}; weights of the stages
_RK4_A = (0.0, 0.5, 0.5, 1.0)
_RK4_W = (1.0, 2.0, 2.0, 1.0)


class RK4Map:
    """The discrete map ``F(x, u)`` over ``h`` seconds (``substeps`` RK4 steps).

    Parameters
    ----------
    params : RobotParams
    h : float  sample time [s]
    substeps : int  RK4 steps per sample (>= 1)
    """

    def __init__(self, params: RobotParams, h: float, substeps: int = 1):
        if not h > 0:
            raise ValueError(f"h must be > 0, got {h!r}")
        if int(substeps) < 1:
            raise ValueError(f"substeps must be >= 1, got {substeps!r}")
        self.params = params
        self.h = float(h)
        self.substeps = int(substeps)
        self.mc = ModelConstants(params)

    def step(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """``F(x, u)`` for (N, 5) states and (N, 2) inputs (no sensitivities)."""
        x = np.array(x, dtype=float, ndmin=2)
        u = np.array(u, dtype=float, ndmin=2)
        hs = self.h / self.substeps
        ug = u @ self.mc.g2_t
        for _ in range(self.substeps):
            acc = np.zeros_like(x)
            k = None
            for a, wgt in zip(_RK4_A, _RK4_W):
                xs = x if k is None else x + (a * hs) * k
                k = self._rhs(xs, ug)
                acc += wgt * k
            x = x + (hs / 6.0) * acc
        return x

    def _rhs(self, x, ug):
        mc = self.mc
        n = x.shape[0]
        w = x[:, 3:5]
        v01 = np.exp(1j * x[:, 2]) * (w @ mc.tc)
        om = w @ mc.kv
        f = np.empty((n, NX))
        f[:, 0:2] = v01.view(np.float64).reshape(n, 2)
        f[:, 2] = om
        f[:, 3:5] = om[:, None] * (w @ mc.mh) + ug
        return f

    def linearise_compact(self, x: np.ndarray, u: np.ndarray):
        """``F(x, u)`` (N, 5) and ``S = dF/dz`` (N, 5, 5), ``z = (phi, wR, wL, tauR, tauL)``.

        ``dF/dX = e_X`` and ``dF/dY = e_Y`` exactly (eq. 34 does not depend on the
        position), so ``A = [e_X, e_Y, S[:, :, 0:3]]`` and ``B = S[:, :, 3:5]``.
        """
        mc = self.mc
        n = x.shape[0]
        hs = self.h / self.substeps
        s = np.zeros((n, NX, 5))
        s[:, 2:5, 0:3] = np.eye(3)
        for _ in range(self.substeps):
            acc_k = np.zeros((n, NX))
            acc_dk = np.zeros((n, NX, 5))
            k = dk = None
            for a, wgt in zip(_RK4_A, _RK4_W):
                if k is None:
                    xs, ss = x, s
                else:
                    xs = x + (a * hs) * k
                    ss = s + (a * hs) * dk
                k, j3 = rhs_and_jacobian(xs, u, mc)
                dk = j3 @ ss[:, 2:5, :] + mc.gz
                acc_k += wgt * k
                acc_dk += wgt * dk
            x = x + (hs / 6.0) * acc_k
            s = s + (hs / 6.0) * acc_dk
        return x, s

    def linearise(self, x: np.ndarray, u: np.ndarray):
        """``F`` (N, 5), ``A = dF/dx`` (N, 5, 5) and ``B = dF/du`` (N, 5, 2) of the map.

        Accepts a single (5,), (2,) pair too (then returns unbatched arrays).
        """
        single = np.ndim(x) == 1
        x = np.array(x, dtype=float, ndmin=2)
        u = np.array(u, dtype=float, ndmin=2)
        f, s = self.linearise_compact(x, u)
        a = np.zeros((x.shape[0], NX, NX))
        a[:, 0, 0] = a[:, 1, 1] = 1.0
        a[:, :, 2:5] = s[:, :, 0:3]
        b = s[:, :, 3:5].copy()
        if single:
            return f[0], a[0], b[0]
        return f, a, b


def reference_linearise(x, u, p: RobotParams, h: float, substeps: int = 1):
    """Slow reference: the same chain rule through RK4 built directly on
    :func:`wmr.robot.dynamics` and :func:`wmr.robot.jacobian` (for tests)."""
    x = np.asarray(x, float)
    u = np.asarray(u, float)
    hs = h / substeps
    a_tot = np.broadcast_to(np.eye(NX), x.shape[:-1] + (NX, NX)).copy()
    b_tot = np.zeros(x.shape[:-1] + (NX, NU))
    g = robot.input_matrix(p)
    for _ in range(substeps):
        ks, da, db = [], [], []
        for a in _RK4_A:
            if ks:
                xs = x + a * hs * ks[-1]
                sa = a_tot + a * hs * da[-1]
                sb = b_tot + a * hs * db[-1]
            else:
                xs, sa, sb = x, a_tot, b_tot
            jx, _ = robot.jacobian(xs, u, p)
            ks.append(robot.dynamics(xs, u, p))
            da.append(jx @ sa)
            db.append(jx @ sb + g)
        x = x + hs / 6.0 * sum(w * k for w, k in zip(_RK4_W, ks))
        a_tot = a_tot + hs / 6.0 * sum(w * k for w, k in zip(_RK4_W, da))
        b_tot = b_tot + hs / 6.0 * sum(w * k for w, k in zip(_RK4_W, db))
    return x, a_tot, b_tot
