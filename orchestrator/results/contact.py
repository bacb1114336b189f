"""Contact of points moving on straight chords with discs: the geometry of the safety verdicts.

A run is recorded at its communication points only.  Between two points
``t_k`` and ``t_k+1`` a robot's centre of mass is taken to move on the straight
chord joining its two recorded positions, at constant speed (docs/choices.md,
"Safety verdicts").  Two bodies touch when the distance of their centres is at
most the sum of their radii; with a chord for each body, the relative position
of the two centres moves on a chord too, so every contact question reduces to
one: where does a point moving from ``a`` to ``b`` come closest to the origin,
and when does it first enter the disc of radius ``R`` centred there?

Along ``p(s) = a + s (b - a)``, ``s`` in [0, 1]::

    closest:  s* = clip(-a.(b - a) / |b - a|^2, 0, 1),   distance = |p(s*)|
    entry:    smallest root of |p(s)|^2 = R^2 in [0, s*], or 0 if |a| <= R

This module is pure NumPy; :func:`orchestrator.metrics.compute_metrics` uses it.
"""
from __future__ import annotations

import numpy as np

__all__ = ["chord_approach", "chords"]


def chords(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The chords between consecutive samples of ``points``.

    Parameters
    ----------
    points : numpy.ndarray
        Shape (T, ..., 2), T >= 1: positions at the T communication points [m].

    Returns
    -------
    start, end : numpy.ndarray
        Shape (T - 1, ..., 2): the chord from sample k to sample k + 1 is
        ``start[k] -> end[k]``.  A single sample (T = 1) is one chord of zero
        length, shape (1, ..., 2), so that it is still checked.
    """
    points = np.asarray(points, dtype=float)
    if points.shape[0] == 1:
        return points, points
    return points[:-1], points[1:]


def chord_approach(start: np.ndarray, end: np.ndarray, radius) -> tuple[np.ndarray, np.ndarray]:
    """Closest approach to the origin, and first entry into a disc there, of points moving on chords.

    Parameters
    ----------
    start, end : numpy.ndarray
        Shape (..., 2): each chord's two ends, relative to the disc's centre [m].
    radius : float or numpy.ndarray
        Contact distance R, broadcastable to shape (...) [m] (e.g. obstacle
        radius plus body radius).

    Returns
    -------
    distance : numpy.ndarray
        Shape (...): min over s in [0, 1] of ``|start + s (end - start)|`` [m].
    entry : numpy.ndarray
        Shape (...): the smallest s in [0, 1] at which the distance is at most
        R (touching counts), NaN where the chord stays farther than R.  It is
        finite exactly where ``distance <= R``.
    """
    a = np.asarray(start, dtype=float)
    e = np.asarray(end, dtype=float) - a
    radius = np.asarray(radius, dtype=float)
    ee = np.einsum("...i,...i->...", e, e)
    ae = np.einsum("...i,...i->...", a, e)
    aa = np.einsum("...i,...i->...", a, a)
    moving = ee > 0.0
    with np.errstate(divide="ignore", invalid="ignore"):
        s_close = np.where(moving, np.clip(-ae / np.where(moving, ee, 1.0), 0.0, 1.0), 0.0)
    distance = np.linalg.norm(a + s_close[..., None] * e, axis=-1)
    entry = _entry(aa, ae, ee, radius, s_close)
    touches = distance <= radius
    return distance, np.where(touches, entry, np.nan)


def _entry(aa, ae, ee, radius, s_close):
    """Smallest root in [0, s_close] of ee s^2 + 2 ae s + (aa - R^2) = 0 (0 when already inside).

    Written as ``s = (aa - R^2) / (-ae + sqrt(ae^2 - ee (aa - R^2)))`` (no cancellation for
    ae < 0, the only case with a root in (0, 1]); where rounding leaves no real root although
    the closest point touches, the closest point itself is the entry.
    """
    c = aa - radius**2
    disc = ae**2 - ee * c
    with np.errstate(divide="ignore", invalid="ignore"):
        root = c / (-ae + np.sqrt(np.maximum(disc, 0.0)))
    root = np.where(np.isfinite(root) & (root >= 0.0) & (disc >= 0.0), np.minimum(root, s_close), s_close)
    return np.where(c <= 0.0, 0.0, root)
