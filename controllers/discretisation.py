"""RK4 discretisation of eq. 34 over one sample, with its exact sensitivities.

The discrete map ``x+ = F(x, u)`` integrates the continuous dynamics of
:func:`wmr.robot.eq34` over ``h = Ts`` with ``substeps`` classical RK4
steps, the input held constant (zero-order hold).  Its Jacobians
``A = dF/dx`` and ``B = dF/du`` are *exact* for this map (not a finite
difference and not the continuous-time Jacobian times Ts): the complex-step
derivative of the map itself, ``dF/dz_j = Im F(z + i h e_j) / h`` with
``h`` = :data:`wmr.robot.COMPLEX_STEP`, one RK4 integration of :func:`wmr.robot.eq34`
in complex arithmetic for all directions at once.  No difference is taken, so the
derivative is exact to rounding, and nothing of eq. 34 is written here.
:func:`reference_linearise` (tests) reaches the same Jacobians by the chain rule
through the RK4 stages instead.

Everything is batched over the leading axis (all horizon stages at once).

Structure used to keep it cheap: eq. 34 does not depend on the position
(X, Y), so ``dF/dX = e_X`` and ``dF/dY = e_Y`` exactly; only the sensitivities
with respect to ``z = (phi, wR, wL, tauR, tauL)`` are propagated
(:meth:`RK4Map.linearise_compact` returns them as ``S = dF/dz``, shape (N, 5, 5)).
This is the NumPy path of the NMPC; :mod:`controllers.nmpc_codegen` generates
the same map and sensitivities as C.
"""
from __future__ import annotations

import numpy as np

from wmr import robot
from wmr.params import RobotParams

NX, NU = robot.NX, robot.NU


#: RK4 stage coefficients: x_s = x + A_S[s] h K_{s-1}; weights of the stages
_RK4_A = (0.0, 0.5, 0.5, 1.0)
_RK4_W = (1.0, 2.0, 2.0, 1.0)
#: the directions z = (phi, wR, wL, tauR, tauL) of the compact sensitivities
_Z_STATES = (2, 3, 4)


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
        self.k = robot.model_parameters(params)

    def _integrate(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """``substeps`` RK4 steps of :func:`wmr.robot.eq34` on component-first arrays
        ``x`` (5, ...) and ``u`` (2, ...) (real or complex); returns (5, ...)."""
        hs = self.h / self.substeps
        k = self.k
        for _ in range(self.substeps):
            acc = None
            ks = None
            for a, wgt in zip(_RK4_A, _RK4_W):
                xs = x if ks is None else x + (a * hs) * ks
                ks = np.array(robot.eq34(xs, u, k, np))
                acc = ks if acc is None else acc + wgt * ks
            x = x + (hs / 6.0) * acc
        return x

    def step(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """``F(x, u)`` for (N, 5) states and (N, 2) inputs (no sensitivities)."""
        x = np.array(x, dtype=float, ndmin=2)
        u = np.array(u, dtype=float, ndmin=2)
        return self._integrate(x.T, u.T).T

    def linearise_compact(self, x: np.ndarray, u: np.ndarray):
        """``F(x, u)`` (N, 5) and ``S = dF/dz`` (N, 5, 5), ``z = (phi, wR, wL, tauR, tauL)``.

        ``dF/dX = e_X`` and ``dF/dY = e_Y`` exactly (eq. 34 does not depend on the
        position), so ``A = [e_X, e_Y, S[:, :, 0:3]]`` and ``B = S[:, :, 3:5]``.
        """
        n = x.shape[0]
        nz = len(_Z_STATES) + NU
        xc = np.empty((NX, nz, n), dtype=complex)  # (component, direction, sample)
        xc[:] = x.T[:, None, :]
        uc = np.empty((NU, nz, n), dtype=complex)
        uc[:] = u.T[:, None, :]
        for j, i in enumerate(_Z_STATES):
            xc[i, j] += 1j * robot.COMPLEX_STEP
        for j in range(NU):
            uc[j, len(_Z_STATES) + j] += 1j * robot.COMPLEX_STEP
        f = self._integrate(xc, uc)
        return f[:, 0].real.T.copy(), (f.imag / robot.COMPLEX_STEP).transpose(2, 0, 1)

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
