"""Artificial potential field, eqs. 47-53 of the paper, applied to the virtual structure.

Attraction of the virtual centre ``q`` (eq. 49, saturated beyond
``saturation_distance`` d)::

    U_att = 1/2 xi rho_g^2                  rho_g <= d
          = d xi rho_g - 1/2 xi d^2          rho_g >  d,       rho_g = |q - q_goal|

Repulsion of obstacle k with the goal-distance factor of eq. 52::

    U_rep = 1/2 eta (1/rho_ob - 1/rho_0)^2 rho_g^n     rho_ob <= rho_0, else 0

``rho_ob = |p - c_k| - a_k`` is the distance from a point ``p`` to the
obstacle's *clearance disc* of radius ``a_k``.  Two readings are supported:

* the paper's literal one, ``p = q`` and ``a_k = 0`` (distance to the centre)
  with ``rho_0 = R + r_obs`` (eq. 54);
* the one the planner uses (docs/choices.md): the field acts on every robot's
  slot ``p_i = q + Rot(phi) o_i`` with ``a_k = r_obs + body_radius``, so
  ``rho_ob`` is the free distance between robot i's body and the obstacle
  and ``rho_0`` an influence range beyond contact.  ``rho_g`` is always the virtual
  centre's distance to the field's goal, so the whole field vanishes at the goal.
  The planner (:mod:`wmr.planner`) moves that goal: it is a sub-goal that runs
  along the shortest route of the formation's disc (:mod:`wmr.route`) ahead of
  the centre, and the final goal once the sub-goal reaches it.

Positions are in metres; points may be shape (2,) or (..., 2).

The NumPy functions are the definition.  :func:`formation_force_function`
is the same force evaluated in plain floats at one point, for the planner's
arc-length ODE (tens of thousands of evaluations per plan, where NumPy's
per-call overhead on 2-vectors dominates); ``tests/test_apf_planner.py``
checks that it equals :func:`formation_force` to 1e-12 at random points.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

#: rho_ob is clamped to this [m] so that a point inside a clearance disc still
#: gets a finite, outward repulsion.
MIN_RHO = 1e-3


@dataclass(frozen=True)
class Field:
    """Potential-field parameters.

    Attributes
    ----------
    goal : (2,) array  goal of the virtual centre [m]
    centers : (K, 2) array  obstacle centres [m]
    clearance : (K,) array  radius a_k of each clearance disc [m]
    rho0 : (K,) array  influence distance rho_0, measured from the clearance disc [m]
    xi, eta, n, saturation_distance : eqs. 49 and 52
    """

    goal: np.ndarray
    centers: np.ndarray
    clearance: np.ndarray
    rho0: np.ndarray
    xi: float
    eta: float
    n: float
    saturation_distance: float

    @classmethod
    def build(cls, goal, centers, clearance, rho0, xi, eta, n, saturation_distance) -> "Field":
        centers = np.asarray(centers, dtype=float).reshape(-1, 2)
        k = len(centers)
        return cls(np.asarray(goal, dtype=float).reshape(2),
                   centers,
                   np.broadcast_to(np.asarray(clearance, float), (k,)).copy(),
                   np.broadcast_to(np.asarray(rho0, float), (k,)).copy(),
                   float(xi), float(eta), float(n), float(saturation_distance))


def goal_distance(q, f: Field):
    """(q - goal, rho_g)."""
    diff = np.asarray(q, float) - f.goal
    return diff, np.sqrt(np.sum(diff * diff, axis=-1))


def attractive_potential(q, f: Field) -> np.ndarray:
    """U_att of eq. 49."""
    _, rho_g = goal_distance(q, f)
    d = f.saturation_distance
    return np.where(rho_g <= d, 0.5 * f.xi * rho_g**2, d * f.xi * rho_g - 0.5 * f.xi * d * d)


def attractive_gradient(q, f: Field) -> np.ndarray:
    """grad U_att (minus the force of eq. 50 / 49)."""
    diff, rho_g = goal_distance(q, f)
    d = f.saturation_distance
    scale = np.where(rho_g <= d, f.xi, d * f.xi / np.maximum(rho_g, 1e-300))
    return scale[..., None] * diff


def _obstacle_terms(p, f: Field):
    """Per obstacle: offset p - c (K, ..., 2), centre distance (K, ...), rho_ob (K, ...)."""
    p = np.asarray(p, float)
    diff = p[None, ...] - f.centers.reshape((-1,) + (1,) * (p.ndim - 1) + (2,))
    dist = np.sqrt(np.sum(diff * diff, axis=-1))
    a = f.clearance.reshape((-1,) + (1,) * (p.ndim - 1))
    return diff, dist, dist - a


def _weights(p, f: Field):
    diff, dist, rho = _obstacle_terms(p, f)
    rho0 = f.rho0.reshape((-1,) + (1,) * (np.ndim(p) - 1))
    rho_c = np.maximum(rho, MIN_RHO)
    w = np.where(rho <= rho0, 1.0 / rho_c - 1.0 / rho0, 0.0)
    return diff, dist, rho_c, w


def repulsive_potential(p, f: Field, q=None) -> np.ndarray:
    """Sum over obstacles of U_rep (eq. 52) at point ``p``, goal factor from ``q`` (default p)."""
    p = np.asarray(p, float)
    if len(f.centers) == 0:
        return np.zeros(p.shape[:-1])
    _, rho_g = goal_distance(p if q is None else q, f)
    _, _, _, w = _weights(p, f)
    return np.sum(0.5 * f.eta * w * w, axis=0) * rho_g**f.n


def repulsive_gradients(p, f: Field, q=None) -> np.ndarray:
    """Gradient of each obstacle's U_rep under a common translation of ``p`` and ``q``.

    With ``q = None`` (q = p) this is the ordinary gradient, minus the force of
    eq. 52.  Shape (K, ..., 2).
    """
    p = np.asarray(p, float)
    diff_g, rho_g = goal_distance(p if q is None else q, f)
    diff, dist, rho_c, w = _weights(p, f)
    drho = diff / np.maximum(dist, 1e-300)[..., None]
    safe_rg = np.maximum(rho_g, 1e-300)
    drho_g = diff_g / safe_rg[..., None]
    term1 = (-f.eta * w / rho_c**2 * rho_g**f.n)[..., None] * drho
    term2 = (0.5 * f.n * f.eta * w * w * safe_rg ** (f.n - 1.0))[..., None] * drho_g[None]
    return term1 + term2


def potential(q, f: Field) -> np.ndarray:
    """U_total = U_att + U_rep of the virtual centre alone (eq. 44)."""
    return attractive_potential(q, f) + repulsive_potential(q, f)


def gradient(q, f: Field) -> np.ndarray:
    """grad U_total of the virtual centre alone (eq. 52 with eq. 49)."""
    g = attractive_gradient(q, f)
    if len(f.centers):
        g = g + np.sum(repulsive_gradients(q, f), axis=0)
    return g


def slot_points(q, phi: float, offsets) -> np.ndarray:
    """Slot positions ``q + Rot(phi) o_i`` (eq. 42), shape (N, 2)."""
    c, s = np.cos(phi), np.sin(phi)
    o = np.asarray(offsets, float).reshape(-1, 2)
    return np.asarray(q, float) + np.stack([c * o[:, 0] - s * o[:, 1], s * o[:, 0] + c * o[:, 1]], axis=-1)


def formation_potential(q, phi: float, offsets, f: Field) -> float:
    """U_att(q) + sum over slots i of U_rep(p_i; q): the field of the virtual structure."""
    pts = slot_points(q, phi, offsets)
    if len(f.centers) == 0:
        return float(attractive_potential(q, f))
    return float(attractive_potential(q, f) + np.sum(repulsive_potential(pts, f, q=np.asarray(q, float))))


def formation_force(q, phi: float, offsets, f: Field) -> np.ndarray:
    """Force on the virtual centre, shape (2,): ``-grad`` of :func:`formation_potential`
    under a translation of the structure (heading ``phi`` and the goal ``f.goal`` held)."""
    q = np.asarray(q, float)
    force = -attractive_gradient(q, f)
    if len(f.centers):
        pts = slot_points(q, phi, offsets)
        force = force - np.sum(repulsive_gradients(pts, f, q=q), axis=(0, 1))  # (K, N, 2) summed
    return force


def formation_force_function(offsets, f: Field):
    """:func:`formation_force` at one point in plain floats, for any goal:
    returns ``force(x, y, phi, gx, gy) -> (Fx, Fy)``, the force of the field ``f``
    with its goal moved to ``(gx, gy)`` (the planner's sub-goal on the route).

    The operations of :func:`attractive_gradient` and :func:`repulsive_gradients`,
    in the same order, on Python floats with the constants bound once; terms that
    are exactly zero (a slot beyond an obstacle's influence, or the centre too far
    from it for any slot to be within) are skipped.  The result equals
    :func:`formation_force` of ``dataclasses.replace(f, goal=(gx, gy))`` to rounding.
    """
    xi, eta, n, d = f.xi, f.eta, f.n, f.saturation_distance
    slots = tuple((float(ox), float(oy)) for ox, oy in np.asarray(offsets, float).reshape(-1, 2))
    # a slot is within |o_i| <= reach of the centre: obstacles whose influence
    # the centre is farther than reach from act on no slot (1e-6 m allows for rounding)
    reach = max((math.hypot(ox, oy) for ox, oy in slots), default=0.0)
    obstacles = tuple((cx, cy, a, rho0, 1.0 / rho0, (a + rho0 + reach + 1e-6) ** 2)
                      for cx, cy, a, rho0 in zip(f.centers[:, 0].tolist(), f.centers[:, 1].tolist(),
                                                 f.clearance.tolist(), f.rho0.tolist()))
    d_xi, neg_eta, half_n_eta, n1 = d * xi, -eta, 0.5 * n * eta, n - 1.0
    sqrt, cos, sin = math.sqrt, math.cos, math.sin

    def force(x, y, phi, gx0, gy0):
        # attraction, eq. 49: -grad U_att
        gx, gy = x - gx0, y - gy0
        rho_g = sqrt(gx * gx + gy * gy)
        scale = xi if rho_g <= d else d_xi / (rho_g if rho_g > 1e-300 else 1e-300)
        fx, fy = -(scale * gx), -(scale * gy)
        if not obstacles:
            return fx, fy
        # repulsion of every obstacle on every slot, eq. 52 (repulsive_gradients)
        pts = None
        for cx, cy, a, rho0, inv_rho0, far2 in obstacles:
            ex, ey = x - cx, y - cy
            if ex * ex + ey * ey > far2:
                continue  # no slot within the influence: zero terms
            if pts is None:
                c, s = cos(phi), sin(phi)
                pts = [(x + (c * ox - s * oy), y + (s * ox + c * oy)) for ox, oy in slots]
                pow_g = rho_g ** n
                safe_rg = rho_g if rho_g > 1e-300 else 1e-300
                dgx, dgy = gx / safe_rg, gy / safe_rg
                pow_g1 = safe_rg ** n1
            for px, py in pts:
                dx, dy = px - cx, py - cy
                dist = sqrt(dx * dx + dy * dy)
                rho = dist - a
                if rho > rho0:
                    continue  # outside the influence: zero term
                rho_c = rho if rho > MIN_RHO else MIN_RHO
                w = 1.0 / rho_c - inv_rho0
                sd = dist if dist > 1e-300 else 1e-300
                t1 = neg_eta * w / (rho_c * rho_c) * pow_g
                t2 = half_n_eta * w * w * pow_g1
                fx -= t1 * (dx / sd) + t2 * dgx
                fy -= t1 * (dy / sd) + t2 * dgy
        return fx, fy

    return force
