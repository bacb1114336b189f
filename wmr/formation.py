"""Formation and tracking errors between robots (eqs. 56 and 70).

With ``e_i = x_i - x_di`` robot i's tracking error (state minus its
virtual-structure reference, heading wrapped to (-pi, pi]), the formation error
between robots i and j is ``E_f,ij = (x_i - x_j) - (x_di - x_dj) = e_i - e_j``:
zero when the two robots are displaced from their slots in the same way, i.e.
the formation's shape is kept even if both are off their references.
"""
from __future__ import annotations

import itertools

import numpy as np


def wrap_angle(a):
    """Wrap angles [rad] to [-pi, pi)."""
    return (np.asarray(a, float) + np.pi) % (2.0 * np.pi) - np.pi


def tracking_error(state, ref) -> np.ndarray:
    """``e = x - x_d`` for states (..., 5) (extra reference columns are ignored)."""
    state = np.asarray(state, float)
    ref = np.asarray(ref, float)[..., : state.shape[-1]]
    e = state - ref
    e[..., 2] = wrap_angle(e[..., 2])
    return e


def pair_position_errors(pos, ref_pos) -> dict[tuple[int, int], np.ndarray]:
    """Norm of the relative-position error for every robot pair.

    Parameters
    ----------
    pos, ref_pos : (T, N, 2) arrays
        Actual and reference positions of the N robots [m].

    Returns
    -------
    dict mapping (i, j), i < j, to (T,) arrays
        ``|(p_i - p_j) - (p_di - p_dj)|`` [m].
    """
    pos = np.asarray(pos, float)
    ref_pos = np.asarray(ref_pos, float)
    e = pos - ref_pos
    return {(i, j): np.linalg.norm(e[:, i] - e[:, j], axis=-1)
            for i, j in itertools.combinations(range(pos.shape[1]), 2)}
