"""An independent shortest disc route, to check the planner's (``wmr.route``) against.

Written apart from the planner on purpose (the planner never imports it): it
shares neither its method nor its code.  The problem is the one
``wmr.route`` solves: the centre of a disc of radius ``disc`` moves from the
start to the goal outside the obstacles grown by the disc (:func:`disc_circles`:
an obstacle whose grown circle holds an endpoint is grown only as far as
the endpoint leaves, less 1 mm).  The method:

1. an occupancy grid of the free plane (cell size ``h``, a cell is free when
   its centre is outside every grown circle) and Dijkstra's algorithm
   (``scipy.sparse.csgraph``) over its 16-neighbourhood (moves of (1, 0),
   (1, 1) and (2, 1) cells in every direction, a move allowed when both cells
   and its midpoint are free): the grid's shortest path, within 2.7 % of
   the Euclidean length of its homotopy class;
2. line-of-sight smoothing: the shortest polyline through the grid path's
   points (every point, at most :data:`MAX_POINTS`) whose segments meet no
   grown circle, tested exactly.

Its length is an upper bound on the shortest route of that homotopy class,
above it by about ``h`` per obstacle passed; whether a route exists is
decided on the grid (a gap narrower than about two cells is missed).
"""
from __future__ import annotations

import math

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra

#: an endpoint inside a grown circle shrinks it to leave the endpoint this far outside [m]
ENDPOINT_CLEARANCE = 1e-3
#: most grid-path points kept for the line-of-sight smoothing
MAX_POINTS = 500
_MOVES = ((1, 0), (0, 1), (1, 1), (1, -1), (2, 1), (1, 2), (2, -1), (1, -2))


def disc_circles(centers, radii, disc: float, start, goal) -> np.ndarray:
    """Radii [m] of the obstacles grown by ``disc``, each at most its distance to the start
    and to the goal less :data:`ENDPOINT_CLEARANCE`."""
    centers = np.asarray(centers, float).reshape(-1, 2)
    grown = np.asarray(radii, float).reshape(-1) + disc
    for point in (start, goal):
        d = np.sqrt(np.sum((centers - np.asarray(point, float)[:2]) ** 2, axis=1))
        grown = np.minimum(grown, d - ENDPOINT_CLEARANCE)
    return grown


def _free(points, centers, a) -> np.ndarray:
    """(...) True where ``points`` (..., 2) lie outside every circle."""
    ok = np.ones(points.shape[:-1], bool)
    for (cx, cy), r in zip(centers, a):
        ok &= (points[..., 0] - cx) ** 2 + (points[..., 1] - cy) ** 2 >= r * r
    return ok


def _visible(p, q, centers, a) -> np.ndarray:
    """(n,) True where the segment p[i]-q[i] stays outside every circle (exact)."""
    ok = np.ones(len(p), bool)
    d = q - p
    dd = np.maximum(np.sum(d * d, axis=1), 1e-300)
    for c, r in zip(centers, a):
        t = np.clip(np.sum((c - p) * d, axis=1) / dd, 0.0, 1.0)
        e = p + t[:, None] * d - c
        ok &= np.sum(e * e, axis=1) >= r * r * (1.0 - 1e-12)
    return ok


def grid_route(start, goal, centers, a, h: float = 0.025):
    """Points (N, 2) [m] of the grid's shortest path from ``start`` to ``goal``, or None.

    The grid's nodes are the cell centres of a lattice of spacing ``h`` that holds the start,
    the goal and every circle; start and goal are joined to their nearest free node.
    """
    centers = np.asarray(centers, float).reshape(-1, 2)
    a = np.asarray(a, float).reshape(-1)
    ends = np.array([start[:2], goal[:2]], float)
    lo = np.min(np.vstack([ends, centers - a[:, None]]), axis=0) - 3 * h
    hi = np.max(np.vstack([ends, centers + a[:, None]]), axis=0) + 3 * h
    nx, ny = (int(v) for v in np.ceil((hi - lo) / h) + 1)
    gx, gy = np.meshgrid(lo[0] + h * np.arange(nx), lo[1] + h * np.arange(ny), indexing="ij")
    nodes = np.stack([gx, gy], axis=-1)
    free = _free(nodes, centers, a)
    index = np.arange(nx * ny).reshape(nx, ny)
    rows, cols, weights = [], [], []
    for di, dj in _MOVES:
        i0, i1 = max(0, -di), nx - max(0, di)
        j0, j1 = max(0, -dj), ny - max(0, dj)
        src = (slice(i0, i1), slice(j0, j1))
        dst = (slice(i0 + di, i1 + di), slice(j0 + dj, j1 + dj))
        mid = 0.5 * (nodes[src] + nodes[dst])
        ok = free[src] & free[dst] & _free(mid, centers, a)
        rows.append(index[src][ok])
        cols.append(index[dst][ok])
        weights.append(np.full(int(ok.sum()), h * math.hypot(di, dj)))
    graph = coo_matrix((np.concatenate(weights), (np.concatenate(rows), np.concatenate(cols))),
                       shape=(nx * ny, nx * ny)).tocsr()
    flat_free = np.flatnonzero(free.ravel())
    flat_nodes = nodes.reshape(-1, 2)
    ids = []
    for end in ends:
        d = np.sum((flat_nodes[flat_free] - end) ** 2, axis=1)
        ids.append(int(flat_free[np.argmin(d)]))
    dist, pred = dijkstra(graph, directed=False, indices=ids[0], return_predecessors=True)
    if not np.isfinite(dist[ids[1]]):
        return None
    chain = [ids[1]]
    while chain[-1] != ids[0]:
        chain.append(int(pred[chain[-1]]))
    return np.vstack([ends[:1], flat_nodes[chain[::-1]], ends[1:]])


def smooth(points, centers, a) -> np.ndarray:
    """The shortest polyline through a subset of ``points`` (in order, first and last kept)
    whose segments meet no circle; consecutive points are always joined."""
    centers = np.asarray(centers, float).reshape(-1, 2)
    a = np.asarray(a, float).reshape(-1)
    pts = np.asarray(points, float)
    if len(pts) > MAX_POINTS:
        keep = np.unique(np.round(np.linspace(0, len(pts) - 1, MAX_POINTS)).astype(int))
        pts = pts[keep]
    n = len(pts)
    i, j = np.triu_indices(n, 1)
    ok = _visible(pts[i], pts[j], centers, a) | (j == i + 1)
    i, j = i[ok], j[ok]
    w = np.sqrt(np.sum((pts[j] - pts[i]) ** 2, axis=1))
    graph = coo_matrix((w + 1e-12, (i, j)), shape=(n, n)).tocsr()
    _, pred = dijkstra(graph, directed=True, indices=0, return_predecessors=True)
    chain = [n - 1]
    while chain[-1] != 0:
        chain.append(int(pred[chain[-1]]))
    return pts[chain[::-1]]


def shortest_disc_route(start, goal, centers, a, h: float = 0.025):
    """(length [m], points (N, 2)) of the reference route among the circles (centers, a),
    or None when the grid finds no route."""
    points = grid_route(start, goal, centers, a, h)
    if points is None:
        return None
    points = smooth(points, centers, a)
    return float(np.sum(np.sqrt(np.sum(np.diff(points, axis=0) ** 2, axis=1)))), points
