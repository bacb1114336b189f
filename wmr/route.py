"""Shortest route of the formation's enclosing disc among circular obstacles.

Whatever its heading, the virtual structure (eq. 42) fits in a disc of radius
``R + body_radius`` (R of eq. 55) round the virtual centre.  A route of that
disc among obstacle discs is a route of its centre among the obstacles grown
by the disc: circles of radius ``a_k`` (:func:`inflated_radii` adds the
planner's margin where it fits).  The shortest route of a point among circles
is a taut string: straight segments tangent to the circles joined by arcs
along them.  It is found exactly on the tangent (visibility) graph:

* **nodes**: the start, the goal and the tangent points of the segments below;
* **segments**: start-goal; from the start and from the goal, the two
  tangents to each circle; between two circles, the two outer bitangents and,
  when the circles are apart, the two inner ones; a segment is kept when no
  other circle's interior meets it;
* **arcs**: along each circle, between angularly consecutive nodes, kept when
  no other circle covers any part of them (circles that overlap form one wall);

and searched with Dijkstra's algorithm (``scipy.sparse.csgraph``).  Lengths
are exact.  With K circles there are at most ``2K(K-1) + 4K + 1`` segments,
each checked against the K circles with NumPy: about a millisecond for a few
obstacles, tens of milliseconds for 32.

When the goal cannot be reached, :class:`RouteBlocked` names the obstacles
whose grown circles enclose the start or the goal: the free plane outside
finitely many discs has one unbounded part, and a bounded part is enclosed
by a chain of mutually overlapping circles (one cluster), so each cluster is
tested alone for enclosing the start or the goal.

The module is pure geometry of static circles: a reactive planner can call
:func:`shortest_route` again from the virtual centre's current position with
the obstacles' predicted circles.  Positions in metres, angles in radians.
"""
from __future__ import annotations

import bisect
import math
from dataclasses import dataclass

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components, dijkstra

from .path import PlanningError

#: an endpoint stays this far outside every grown circle, and a gap between two
#: grown circles counts as open when it is at least twice this wide [m]
ENDPOINT_CLEARANCE = 1e-3
#: geometric tolerance of the tangency and coverage tests [m]
TOL = 1e-9

TWO_PI = 2.0 * math.pi


class RouteBlocked(PlanningError):
    """No route from the start to the goal.

    Attributes
    ----------
    start_wall, goal_wall : tuple of int
        0-based indices of the obstacles whose grown circles enclose the start
        (the formation cannot leave it) or the goal; empty when not enclosed.
    """

    def __init__(self, message: str, start_wall: tuple = (), goal_wall: tuple = ()):
        super().__init__(message)
        self.start_wall = tuple(start_wall)
        self.goal_wall = tuple(goal_wall)


# --------------------------------------------------------------------------- the route
@dataclass(frozen=True)
class Route:
    """A route made of straight and circular pieces, joined with a common tangent.

    Attributes
    ----------
    pieces : tuple of tuple
        ``("line", x0, y0, ux, uy, length)``: from (x0, y0) along the unit vector (ux, uy);
        ``("arc", cx, cy, a, theta0, sign, length)``: round the centre (cx, cy) at radius a,
        from the angle theta0, counter-clockwise for sign = +1, clockwise for -1.
    starts : tuple of float
        Arc length [m] at which each piece begins.
    length : float
        Total length [m].
    obstacles : tuple of int
        For each piece, the 0-based index of the obstacle it goes round (-1 for a line and
        for the start turn).
    """

    pieces: tuple
    starts: tuple
    length: float
    obstacles: tuple

    @classmethod
    def from_pieces(cls, pieces, obstacles) -> "Route":
        starts, total = [], 0.0
        for piece in pieces:
            starts.append(total)
            total += piece[-1]
        return cls(tuple(pieces), tuple(starts), total, tuple(obstacles))

    def point(self, sigma: float) -> tuple[float, float]:
        """Point (x, y) [m] at arc length ``sigma`` (clipped to the route)."""
        sigma = min(max(sigma, 0.0), self.length)
        j = max(bisect.bisect_right(self.starts, sigma) - 1, 0)
        return _piece_point(self.pieces[j], sigma - self.starts[j])

    def tangent(self, sigma: float, j: int = 0) -> tuple[float, float]:
        """Unit tangent (ux, uy) at arc length ``sigma`` (clipped to the route); the piece is
        searched forward from piece ``j``, which must begin at or before ``sigma``."""
        sigma = min(max(sigma, 0.0), self.length)
        starts, last = self.starts, len(self.starts) - 1
        while j < last and starts[j + 1] <= sigma:
            j += 1
        piece = self.pieces[j]
        if piece[0] == "line":
            return piece[3], piece[4]
        _, _, _, a, theta0, sign, _ = piece
        th = theta0 + sign * (sigma - self.starts[j]) / a
        return -sign * math.sin(th), sign * math.cos(th)

    def project(self, x: float, y: float, j: int, window: int = 2) -> tuple[float, int, float, float]:
        """The route's point nearest to (x, y) among pieces j .. j + window - 1.

        Returns (its arc length sigma [m], the index of its piece, its x, y [m]).
        Searching forward from the piece of the previous projection keeps the
        projection moving along the route where the route passes near itself.
        """
        best = (math.inf, 0.0, j, x, y)
        for k in range(j, min(j + window, len(self.pieces))):
            d2, t, px, py = _piece_project(self.pieces[k], x, y)
            if d2 < best[0]:
                best = (d2, t, k, px, py)
        return self.starts[best[2]] + best[1], best[2], best[3], best[4]

    def sample(self, ds: float = 0.01) -> np.ndarray:
        """Points (N, 2) [m] every ``ds`` metres of arc length, both ends included."""
        n = max(int(math.ceil(self.length / ds)), 1)
        return np.array([self.point(s) for s in np.linspace(0.0, self.length, n + 1)])


def _piece_point(piece, t: float) -> tuple[float, float]:
    if piece[0] == "line":
        _, x0, y0, ux, uy, _ = piece
        return x0 + t * ux, y0 + t * uy
    _, cx, cy, a, theta0, sign, _ = piece
    th = theta0 + sign * t / a
    return cx + a * math.cos(th), cy + a * math.sin(th)


def _piece_project(piece, x: float, y: float) -> tuple[float, float, float, float]:
    """(squared distance, arc length along the piece, x, y) of the piece's point nearest to (x, y)."""
    length = piece[-1]
    if piece[0] == "line":
        _, x0, y0, ux, uy, _ = piece
        t = min(max((x - x0) * ux + (y - y0) * uy, 0.0), length)
    else:
        _, cx, cy, a, theta0, sign, _ = piece
        half = 0.5 * length / a
        rel = sign * (math.atan2(y - cy, x - cx) - theta0) - half  # angle from the arc's middle
        rel = (rel + math.pi) % TWO_PI - math.pi + half
        t = min(max(rel * a, 0.0), length)
    px, py = _piece_point(piece, t)
    return (x - px) ** 2 + (y - py) ** 2, t, px, py


# --------------------------------------------------------------------------- the disc's circles
def inflated_radii(centers, radii, disc: float, margin, start, goal, extra=0.0) -> np.ndarray:
    """Radii ``a_k`` of the obstacles grown by the disc, by ``margin`` where it fits and by ``extra``.

    ``a_k = r_k + disc + m_k + extra_k`` with ``m_k = min(margin, g/2 - ENDPOINT_CLEARANCE)`` over
    every neighbour j whose gap ``g = |c_k - c_j| - (r_k + disc) - (r_j + disc)`` the bare disc
    passes (``g >= 2 ENDPOINT_CLEARANCE``): the margin never closes a gap the disc fits through,
    it shrinks to what the gap leaves.  ``extra`` (the planner's growth where a robot came too
    close, which the disc does not see) is added whether it fits or not.  Then, so that the
    route can begin and end, ``a_k`` is at most the distance from c_k to the start and to the
    goal, less ``ENDPOINT_CLEARANCE`` (an endpoint inside a grown circle shrinks that circle to
    what the endpoint leaves).

    Parameters
    ----------
    centers : (K, 2) obstacle centres [m];  radii : (K,) obstacle radii [m]
    disc : float  radius of the formation's enclosing disc, R + body_radius [m]
    margin : float  clearance wanted beyond the disc where it fits (the planner's margin) [m]
    start, goal : (2,) the route's endpoints [m]
    extra : float or (K,)  further growth [m]

    Returns
    -------
    (K,) array [m]
    """
    centers = np.asarray(centers, float).reshape(-1, 2)
    base = np.asarray(radii, float).reshape(-1) + disc
    m = np.full(base.shape, float(margin))
    if len(base) > 1:
        dist = np.hypot(*(centers[:, None, :] - centers[None, :, :]).transpose(2, 0, 1))
        gap = dist - base[:, None] - base[None, :]
        np.fill_diagonal(gap, -np.inf)
        cap = np.where(gap >= 2.0 * ENDPOINT_CLEARANCE, 0.5 * gap - ENDPOINT_CLEARANCE, np.inf)
        m = np.minimum(m, np.min(cap, axis=1))
    a = base + m + np.broadcast_to(np.asarray(extra, float), base.shape)
    for point in (start, goal):
        d = np.hypot(*(centers - np.asarray(point, float)[:2]).T)
        a = np.minimum(a, d - ENDPOINT_CLEARANCE)
    return a


# --------------------------------------------------------------------------- the graph
def _segment_clear(p, q, centers, a, skip_p, skip_q, leave_p: bool = False) -> np.ndarray:
    """(E,) True where segment p-q (E, 2) meets no circle's interior except the circles
    skip_p, skip_q (E,) it is tangent to (-1: none).  With ``leave_p``, a circle that holds
    p counts only as far as p leaves it (the segment must not come nearer its centre)."""
    d = q - p
    dd = np.maximum(np.sum(d * d, axis=1), 1e-300)
    rel = centers[None, :, :] - p[:, None, :]  # (E, K, 2)
    t = np.clip(np.einsum("ekc,ec->ek", rel, d) / dd[:, None], 0.0, 1.0)
    near = p[:, None, :] + t[..., None] * d[:, None, :]
    dist = np.hypot(near[..., 0] - centers[None, :, 0], near[..., 1] - centers[None, :, 1])
    a = a[None, :]
    if leave_p:
        a = np.minimum(a, np.hypot(*(p[:, None, :] - centers[None, :, :]).transpose(2, 0, 1)))
    hit = dist < a - TOL
    k = np.arange(a.shape[1])[None, :]
    hit &= (k != skip_p[:, None]) & (k != skip_q[:, None])
    return ~np.any(hit, axis=1)


class _Graph:
    """Nodes (positions, circle, angle) and edges of the tangent graph of one problem."""

    def __init__(self, start, goal, centers, a):
        self.centers, self.a = centers, a
        self.xy = [np.asarray(start, float)[None, :2], np.asarray(goal, float)[None, :2]]
        self.circle = [np.array([-1, -1])]
        self.theta = [np.zeros(2)]
        self.count = 2
        self.edges_u, self.edges_v, self.edges_w, self.edges_kind = [], [], [], []
        self.turns: dict[int, tuple] = {}  # node on a start-turn circle -> its arc piece from the start

    def add_nodes(self, circle, theta) -> np.ndarray:
        circle = np.asarray(circle, int)
        theta = np.mod(theta, TWO_PI)
        self.xy.append(self.centers[circle] + self.a[circle, None] * np.stack([np.cos(theta), np.sin(theta)], -1))
        self.circle.append(circle)
        self.theta.append(theta)
        ids = np.arange(self.count, self.count + len(circle))
        self.count += len(circle)
        return ids

    def add_points(self, xy) -> np.ndarray:
        """Nodes at ``xy`` (n, 2) on no obstacle circle (the start turn's tangent points)."""
        xy = np.asarray(xy, float).reshape(-1, 2)
        self.xy.append(xy)
        self.circle.append(np.full(len(xy), -2))
        self.theta.append(np.zeros(len(xy)))
        ids = np.arange(self.count, self.count + len(xy))
        self.count += len(xy)
        return ids

    def add_edges(self, u, v, w, kind: int):
        self.edges_u.append(np.asarray(u, int))
        self.edges_v.append(np.asarray(v, int))
        self.edges_w.append(np.asarray(w, float))
        self.edges_kind.append(np.full(len(self.edges_u[-1]), kind))

    def positions(self):
        return np.concatenate(self.xy), np.concatenate(self.circle), np.concatenate(self.theta)

    def add_segments(self, u, v, leave_u: bool = False):
        """Segments u-v (kind 0) that :func:`_segment_clear` keeps."""
        xy, circle, _ = self.positions()
        u, v = np.asarray(u, int), np.asarray(v, int)
        keep = _segment_clear(xy[u], xy[v], self.centers, self.a, circle[u], circle[v], leave_u)
        u, v = u[keep], v[keep]
        self.add_edges(u, v, np.hypot(*(xy[v] - xy[u]).T), 0)  # 0: segment

    def add_arcs(self):
        _, circle, theta = self.positions()
        cover = _covered_intervals(self.centers, self.a)
        for i in range(len(self.a)):
            ids = np.flatnonzero(circle == i)
            if len(ids) < 2 or cover[i] is None:
                continue
            ids = ids[np.argsort(theta[ids], kind="stable")]
            u, v = ids, np.roll(ids, -1)
            sweep = np.mod(theta[v] - theta[u], TWO_PI)
            ok = _arc_free(theta[u], sweep, cover[i])
            self.add_edges(u[ok], v[ok], self.a[i] * sweep[ok], 1)  # 1: counter-clockwise arc u -> v

    def shortest(self):
        """(length, node sequence from start to goal, kinds dict) or (inf, None, None)."""
        u, v = np.concatenate(self.edges_u), np.concatenate(self.edges_v)
        w, kind = np.concatenate(self.edges_w), np.concatenate(self.edges_kind)
        # one edge per node pair, the shortest (two arcs may join the same two nodes)
        lo, hi = np.minimum(u, v), np.maximum(u, v)
        order = np.lexsort((w, hi, lo))
        lo, hi, w, kind, u = lo[order], hi[order], w[order], kind[order], u[order]
        first = np.ones(len(lo), bool)
        first[1:] = (lo[1:] != lo[:-1]) | (hi[1:] != hi[:-1])
        lo, hi, w, kind, u = lo[first], hi[first], w[first], kind[first], u[first]
        graph = coo_matrix((w + 1e-12, (lo, hi)), shape=(self.count, self.count)).tocsr()
        dist, pred = dijkstra(graph, directed=False, indices=0, return_predecessors=True)
        if not np.isfinite(dist[1]):
            return math.inf, None, None
        seq = [1]
        while seq[-1] != 0:
            seq.append(int(pred[seq[-1]]))
        edges = {(int(a), int(b)): (int(k), int(s)) for a, b, k, s in zip(lo, hi, kind, u)}
        return float(dist[1]), seq[::-1], edges

    def reachable(self) -> bool:
        u, v = np.concatenate(self.edges_u), np.concatenate(self.edges_v)
        graph = coo_matrix((np.ones(len(u)), (u, v)), shape=(self.count, self.count))
        _, labels = connected_components(graph, directed=False)
        return bool(labels[0] == labels[1])


def _cover(center, radius: float, centers, a, skip: int = -1):
    """Parts of the circle (center, radius) that the circles (centers, a) cover, except circle
    ``skip``: None if one covers it whole, else (centre angles, half-widths) [rad]."""
    d = np.hypot(*(centers - center).T)
    if 0 <= skip < len(d):
        d[skip] = np.inf
    if np.any(d + radius <= a + TOL):
        return None
    m = (d < radius + a) & (d + a > radius)
    cos_g = (radius ** 2 + d[m] ** 2 - a[m] ** 2) / (2.0 * radius * d[m])
    alpha = np.arctan2(centers[m, 1] - center[1], centers[m, 0] - center[0])
    return alpha, np.arccos(np.clip(cos_g, -1.0, 1.0))


def _covered_intervals(centers, a):
    """Per circle i, :func:`_cover` of it by the others."""
    return [_cover(centers[i], a[i], centers, a, skip=i) for i in range(len(a))]


def _arc_free(theta0, sweep, cover) -> np.ndarray:
    """(E,) True where the counter-clockwise arc [theta0, theta0 + sweep] meets no covered interval."""
    alpha, gamma = cover
    if len(alpha) == 0:
        return np.ones(len(theta0), bool)
    lo = alpha[None, :] - gamma[None, :]
    start_in_arc = np.mod(lo - theta0[:, None], TWO_PI) < sweep[:, None] - TOL
    arc_in_cover = np.mod(theta0[:, None] - lo, TWO_PI) < 2.0 * gamma[None, :] - TOL
    return ~np.any(start_in_arc | arc_in_cover, axis=1)


def _tangents_from_point(g: _Graph, node: int, point):
    """Add the two tangents from ``point`` (graph node ``node``) to each circle."""
    d = np.hypot(*(point - g.centers).T)
    ok = d > g.a + TOL
    circles, c, a, d = np.flatnonzero(ok), g.centers[ok], g.a[ok], d[ok]
    alpha = np.arctan2(point[1] - c[:, 1], point[0] - c[:, 0])
    beta = np.arccos(a / d)
    ids = g.add_nodes(np.concatenate([circles, circles]), np.concatenate([alpha + beta, alpha - beta]))
    g.add_segments(np.full(len(ids), node), ids)


def _bitangents(g: _Graph):
    """Add the outer and inner bitangents of every pair of circles."""
    i, j = np.triu_indices(len(g.a), 1)
    diff = g.centers[j] - g.centers[i]
    d = np.hypot(diff[:, 0], diff[:, 1])
    alpha = np.arctan2(diff[:, 1], diff[:, 0])
    ai, aj = g.a[i], g.a[j]
    for inner in (False, True):
        cos_b = (ai + aj) / np.maximum(d, 1e-300) if inner else (ai - aj) / np.maximum(d, 1e-300)
        ok = (d > ai + aj + TOL) if inner else (d > np.abs(ai - aj) + TOL)
        for side in (1.0, -1.0):
            th = alpha[ok] + side * np.arccos(cos_b[ok])
            ui = g.add_nodes(i[ok], th)
            vj = g.add_nodes(j[ok], th + (math.pi if inner else 0.0))
            g.add_segments(ui, vj)


@dataclass(frozen=True)
class StartTurn:
    """How a heading-aware route leaves the start: on an arc of ``radius`` turning left or
    right (possibly of zero length), then tangentially.

    The arc is not checked with the enclosing disc but with the formation itself: during a
    steady turn every robot's reference body (centre of mass ``com_offset`` ahead of its
    slot ``offsets[i]``, eq. 42) circles the turn's centre, and the turn may last as long as
    every body keeps out of every circle (``centers``, ``clearance``) (obstacle radius +
    body radius + margin); a body that starts inside one shrinks it to what it leaves.

    Attributes
    ----------
    radius : float  of the virtual centre's turn [m]
    offsets : (N, 2) slots [m];  com_offset : float  d of Table 1 [m]
    centers : (K, 2) obstacle centres [m];  clearance : (K,) radii the bodies' centres keep out of [m]
    """

    radius: float
    offsets: np.ndarray
    com_offset: float
    centers: np.ndarray
    clearance: np.ndarray

    def longest(self, pose, sign: float) -> float:
        """The largest turn [rad] from ``pose = (x, y, phi)``, left (sign +1) or right (-1)."""
        x, y, h = (float(v) for v in pose[:3])
        o = np.array([x, y]) + sign * self.radius * np.array([-math.sin(h), math.cos(h)])
        c, s = math.cos(h), math.sin(h)
        slots = np.array([x, y]) + np.asarray(self.offsets, float).reshape(-1, 2) @ np.array([[c, s], [-s, c]])
        rel = slots - o
        tangent = sign * np.stack([-rel[:, 1], rel[:, 0]], -1) / np.hypot(rel[:, 0], rel[:, 1])[:, None]
        bodies = slots + self.com_offset * tangent
        best = math.inf
        for body in bodies:
            r = math.hypot(*(body - o))
            b = np.minimum(self.clearance, np.hypot(*(self.centers - body).T) - ENDPOINT_CLEARANCE)
            cover = _cover(o, r, self.centers, b)
            if cover is None or len(cover[0]) == 0:
                continue
            alpha, gamma = cover
            phi = math.atan2(body[1] - o[1], body[0] - o[0])
            first = np.mod(alpha - gamma - phi, TWO_PI) if sign > 0 else np.mod(phi - alpha - gamma, TWO_PI)
            best = min(best, float(np.min(first)))
        return best


def _start_turns(g: _Graph, pose, turn: StartTurn, goal) -> None:
    """Leave the start (node 0) as :class:`StartTurn` says.

    For each side the tangent points T (to the goal, or bitangent to a circle) are those whose
    tangent leaves in the sense of the turn and that the turn reaches within
    :meth:`StartTurn.longest`; the edge start -> T (kind 2) is the arc, and
    :attr:`_Graph.turns` records it as a route piece.  Where the turn has brought the disc
    into a grown circle (the bodies are clear, :class:`StartTurn`), the tangent from T may
    go on as long as it does not come nearer that circle's centre: near the start an
    obstacle's growth shrinks to what the start leaves, as for the start itself."""
    start, heading, rho = pose[:2], float(pose[2]), turn.radius
    for sign in (1.0, -1.0):
        o = start + sign * rho * np.array([-math.sin(heading), math.cos(heading)])
        th_s = heading - sign * 0.5 * math.pi
        ends, targets = [], []
        d = math.hypot(*(goal - o))
        if d > rho + TOL:
            alpha, beta = math.atan2(goal[1] - o[1], goal[0] - o[0]), math.acos(rho / d)
            ends += [alpha + beta, alpha - beta]
            targets += [1, 1]
        diff = g.centers - o
        dist = np.hypot(diff[:, 0], diff[:, 1])
        alpha = np.arctan2(diff[:, 1], diff[:, 0])
        for inner in (False, True):
            cos_b = ((rho + g.a) if inner else (rho - g.a)) / np.maximum(dist, 1e-300)
            ok = np.flatnonzero((dist > rho + g.a + TOL) if inner else (dist > np.abs(rho - g.a) + TOL))
            for side in (1.0, -1.0):
                th = alpha[ok] + side * np.arccos(cos_b[ok])
                ends += th.tolist()
                targets += g.add_nodes(ok, th + (math.pi if inner else 0.0)).tolist()
        if not ends:
            continue
        th = np.array(ends)
        tx = o + rho * np.stack([np.cos(th), np.sin(th)], -1)
        xy, _, _ = g.positions()
        leave = np.sum((xy[targets] - tx) * (sign * np.stack([-np.sin(th), np.cos(th)], -1)), axis=1) > 0.0
        sweep = np.mod(sign * (th - th_s), TWO_PI)
        sweep = np.where(sweep > TWO_PI - 1e-9, 0.0, sweep)  # leaving straight ahead
        free = leave & (sweep <= turn.longest(pose, sign))
        if not np.any(free):
            continue
        ids = g.add_points(tx[free])
        g.add_edges(np.zeros(len(ids), int), ids, rho * sweep[free], 2)  # 2: the start turn
        g.add_segments(ids, np.array(targets)[free], leave_u=True)
        for node, angle in zip(ids, sweep[free]):
            g.turns[int(node)] = ("arc", float(o[0]), float(o[1]), rho, th_s, sign, rho * float(angle))


def _build(start, goal, centers, a, turn: StartTurn | None = None) -> _Graph:
    """The tangent graph of the circles (centers, a), none of which contains another, from
    ``start`` (x, y) or, with a ``turn``, from the pose ``start`` (x, y, phi)."""
    g = _Graph(start[:2], goal, centers, a)
    if turn is None:
        g.add_segments([0], [1])
        _tangents_from_point(g, 0, start[:2])
    else:
        _start_turns(g, start, turn, goal)
    _tangents_from_point(g, 1, goal)
    _bitangents(g)
    g.add_arcs()
    return g


def _relevant(centers, a) -> np.ndarray:
    """Indices of the circles not contained in another one (the later of two equal circles
    counts as contained)."""
    keep = []
    for i in range(len(a)):
        d = np.hypot(*(centers - centers[i]).T)
        inside = (d + a[i] <= a + TOL) & (np.arange(len(a)) != i)
        inside &= (a > a[i] + TOL) | (np.arange(len(a)) < i)
        if not np.any(inside):
            keep.append(i)
    return np.array(keep, int)


def shortest_route(start, goal, centers, a, turn: StartTurn | None = None) -> Route:
    """The shortest route of a point from ``start`` to ``goal`` outside the circles (c_k, a_k).

    Parameters
    ----------
    start : (2,) or (3,) [m, m, rad];  goal : (2,) [m]; both outside every circle
    centers : (K, 2) circle centres [m];  a : (K,) radii [m] (e.g. :func:`inflated_radii`)
    turn : StartTurn, optional
        With a start heading ``start[2]``: the route leaves the start along that heading,
        first on an arc turning left or right (possibly of zero length), then tangentially
        (a heading-aware start; the rest of the route has no curvature bound).  Without:
        the route leaves the start in any direction.

    Returns
    -------
    Route

    Raises
    ------
    RouteBlocked
        If no route exists; ``start_wall`` / ``goal_wall`` name the circles that enclose the
        start or the goal.
    """
    centers = np.asarray(centers, float).reshape(-1, 2)
    a = np.asarray(a, float).reshape(-1)
    pose = np.asarray(start, float)
    start, goal = pose[:2], np.asarray(goal, float)[:2]
    keep = _relevant(centers, a)
    g = _build(pose if turn is not None else start, goal, centers[keep], a[keep], turn)
    length, seq, edges = g.shortest()
    if seq is None:
        raise _blocked(start, goal, centers[keep], a[keep], keep)
    return _route_from_nodes(g, seq, edges, keep)


def _route_from_nodes(g: _Graph, seq, edges, index) -> Route:
    """The route through the nodes ``seq``; ``index`` maps the graph's circles to obstacles."""
    xy, circle, theta = g.positions()
    pieces, obstacles = [], []
    for p, q in zip(seq[:-1], seq[1:]):
        kind, u = edges[(min(p, q), max(p, q))]
        if kind == 2:  # the start turn
            if g.turns[q][-1] > TOL:
                pieces.append(g.turns[q])
                obstacles.append(-1)
            continue
        if kind == 0:
            d = xy[q] - xy[p]
            length = float(math.hypot(d[0], d[1]))
            if length <= TOL:
                continue
            ux, uy = float(d[0] / length), float(d[1] / length)
            if pieces and pieces[-1][0] == "line":  # a zero arc between two segments on one line
                prev = pieces.pop()
                obstacles.pop()
                pieces.append(("line", prev[1], prev[2], ux, uy, prev[5] + length))
            else:
                pieces.append(("line", float(xy[p, 0]), float(xy[p, 1]), ux, uy, length))
            obstacles.append(-1)
            continue
        k = int(circle[p])
        sweep = float(np.mod(theta[q] - theta[p], TWO_PI)) if u == p else float(np.mod(theta[p] - theta[q], TWO_PI))
        if g.a[k] * sweep <= TOL:
            continue
        sign = 1.0 if u == p else -1.0
        if pieces and pieces[-1][0] == "arc" and obstacles[-1] == index[k] and pieces[-1][5] == sign:
            prev = pieces.pop()  # the same arc, through a node of another tangent
            pieces.append(prev[:6] + (prev[6] + float(g.a[k] * sweep),))
            continue
        cx, cy = (float(v) for v in g.centers[k])
        pieces.append(("arc", cx, cy, float(g.a[k]), float(theta[p]), sign, float(g.a[k] * sweep)))
        obstacles.append(int(index[k]))
    return Route.from_pieces(pieces, obstacles)


def _clusters(centers, a) -> list[np.ndarray]:
    """Indices of the circles grouped into chains of overlapping circles."""
    d = np.hypot(*(centers[:, None, :] - centers[None, :, :]).transpose(2, 0, 1))
    _, labels = connected_components(coo_matrix(d < a[:, None] + a[None, :]), directed=False)
    return [np.flatnonzero(labels == k) for k in range(labels.max() + 1)] if len(a) else []


def _blocked(start, goal, centers, a, index) -> RouteBlocked:
    """The error for a goal that cannot be reached: which clusters of the circles (centers, a),
    obstacles ``index``, enclose the start or the goal."""
    lo = np.min(np.vstack([centers - a[:, None], start[None], goal[None]]), axis=0)
    far = lo - 1.0  # outside every circle
    walls = {"start": (), "goal": ()}
    for cluster in _clusters(centers, a):
        for name, point in (("start", start), ("goal", goal)):
            if not walls[name] and not _build(point, far, centers[cluster], a[cluster]).reachable():
                walls[name] = tuple(sorted(int(index[k]) for k in cluster))
    why = {"start": " (the formation cannot leave it)", "goal": ""}
    parts = [f"the {name} is enclosed by " + ", ".join(f"obstacles[{k + 1}]" for k in wall) + why[name]
             for name, wall in walls.items() if wall]
    if not parts:  # not expected: the plane outside the circles has one unbounded part
        parts = [", ".join(f"obstacles[{k + 1}]" for k in index) + " close the way"]
    return RouteBlocked("; ".join(parts), walls["start"], walls["goal"])
