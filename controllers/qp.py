"""OSQP set up and updated so that its state depends on the current problem data only.

Why: OSQP (1.x) equilibrates the problem when it is set up and again at every
matrix update.  ``osqp_update_data_mat`` unscales all the data, overwrites the
given entries of P and A and rescales from scratch; the cost scaling uses
``|q|_inf``, and the q it sees there (like every entry of P or A that was not
overwritten) has just been scaled and unscaled with the *previous* scaling.
The scaling after an update - and every iterate after it - therefore depends in
its last bits on the whole history of updates, and a solver rebuilt from saved
data does not reproduce the original's next solution bit for bit (measured on
the linear MPC: it never did).

How: every update writes *all* entries of P and A, and goes through a scaling
computed with ``q = 0``::

    update(q=0); update(Px, Ax)      # scaling S0 of (P, A) alone: no history
    update(q);   update(Px, Ax)      # rescale: sees S0^-1 S0 q, a function of q
    update(q, l, u)                  # the data, scaled with the final scaling

The final scaling is OSQP's own (q included, within rounding of q), and the
solver's state after :func:`setup` or :func:`update` is a function of
``(P, q, A, l, u)``, the settings and rho alone (the constraint classification
behind rho's vector follows from l and u); the next solve is then fixed by the
warm start passed to it.  A controller's OSQP state is thus its rho
(:func:`current_rho`) and its warm-start vectors: restoring them into a freshly
set-up solver gives bit-identical solutions (tests/test_fmu_state.py).  The
price is one more factorisation per update (~45 us on the linear MPC's QP).

Callers must warm-start every solve explicitly (zeros for a cold start):
without ``y`` OSQP would keep the dual iterate of the previous solve, which is
not part of the saved state.
"""
from __future__ import annotations

import numpy as np
import osqp
import scipy.sparse as sp


def setup(p: sp.csc_matrix, q: np.ndarray | None, a: sp.csc_matrix, l: np.ndarray, u: np.ndarray,
          settings: dict, rho: float | None = None) -> osqp.OSQP:
    """A new OSQP solver for ``min 1/2 x'Px + q'x, l <= Ax <= u`` (P upper triangular).

    Parameters
    ----------
    p, a : CSC matrices with the full sparsity patterns later updates will use
    q : (n,) or None (zero)
    l, u : (m,)
    settings : OSQP settings
    rho : float or None
        ADMM step size to continue with (a restored state), else the settings' rho.
    """
    n = p.shape[0]
    l = np.ascontiguousarray(l, float)
    u = np.ascontiguousarray(u, float)
    solver = osqp.OSQP()
    solver.setup(p, np.zeros(n), a, l, u, **settings)
    if q is not None:
        _rescale(solver, np.ascontiguousarray(q, float), l, u, np.array(p.data, float),
                 np.array(a.data, float))
    if rho is not None:
        solver.update_settings(rho=float(rho))
    return solver


def update(solver: osqp.OSQP, q: np.ndarray, l: np.ndarray, u: np.ndarray, px: np.ndarray,
           ax: np.ndarray) -> None:
    """Replace all problem data: ``px``, ``ax`` are the complete CSC data arrays of P and A."""
    solver.update(q=np.zeros(len(q)))
    solver.update(Px=px, Ax=ax)
    _rescale(solver, q, l, u, px, ax)


def _rescale(solver: osqp.OSQP, q, l, u, px, ax) -> None:
    """From a scaling computed with q = 0: write q, rescale with it, write q, l, u.

    The q the second matrix update unscales is ``S0^-1 S0 q`` with ``S0`` the
    (history-free) q = 0 scaling: a function of the current data, within
    rounding of q, so the final scaling is OSQP's own (q included).
    """
    solver.update(q=q)
    solver.update(Px=px, Ax=ax)
    solver.update(q=q, l=l, u=u)


def current_rho(solver: osqp.OSQP) -> float:
    """The ADMM step size the solver uses now (adaptive rho changes it while solving).

    OSQP's Python interface keeps only the rho it was set up with; the live value
    is in the settings of the C solver (``get_settings``).
    """
    try:
        return float(solver._solver.get_settings().rho)
    except AttributeError as exc:  # pragma: no cover -- an OSQP version without it
        raise RuntimeError(f"this OSQP version ({osqp.__version__}) does not expose the solver's "
                           "current rho; FMU state cannot be saved exactly") from exc
