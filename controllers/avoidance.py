"""Collision avoidance in the controllers: keep the robot's body clear of every obstacle and
neighbour (issue 17, item 3; switched by the ``avoidance`` setting, :class:`AvoidanceSettings`).

What a controller keeps clear of
--------------------------------
Every obstacle slot of its inputs (:attr:`ControllerInputs.obstacles`: centre, velocity and
radius, :data:`wmr.obstacles.STATE_SIGNALS`) predicted at constant velocity
(:func:`wmr.obstacles.predict`), and every neighbour at the position its last published plan
predicts (:func:`neighbour_positions`).  Each is a disc the robot's centre of mass C must stay
``reach`` away from: the obstacle's radius (or a neighbour's ``body_radius``) plus the robot's
``body_radius`` plus ``avoidance_margin`` (:func:`obstacle_discs`, :func:`neighbour_discs`).

The MPCs: softened half-planes along the predicted trajectory
--------------------------------------------------------------
At each predicted sample k with C predicted at ``p_k`` (the trajectory the optimiser
linearises about), the constraint ``|p - c_k| >= reach`` is linearised about ``p_k``:

    n_k' (p - p_k) >= reach - |p_k - c_k|,      n_k = (p_k - c_k) / |p_k - c_k|

(the distance's first-order expansion; the half-plane tangent to the disc grown by the gap,
so a prediction outside the disc keeps outside it to first order, one inside is pushed out).
:func:`select` keeps, per sample, the :data:`SLOTS_PER_SAMPLE` nearest discs whose gap
``|p_k - c_k| - reach`` is below :func:`reach_within` (what C can move within the horizon:
no farther disc can bind).  Each sample with rows has a slack ``s_k >= 0`` [m] added to all
its rows, priced ``w (s_k + s_k^2)`` (``avoidance_weight``): the L1 part is an exact penalty
(with w above the constraint's multiplier the slack stays zero whenever the hard constraints
are feasible), the quadratic part keeps the QP strictly convex; the QP is always feasible, and
the largest slack is the controller's ``avoidance_slack`` output (a violation predicted).
:func:`soften` appends the slacks to a dense QP in DAQP's form.

Cheap when nothing binds (issue 18): the MPCs may solve their QP without the rows first.  If
its solution keeps every row (:func:`satisfied`), it is the softened QP's solution too: the
softened QP's feasible set contains it with zero slacks and only adds cost.  Before any row is
formed, :func:`clear` tests the sufficient condition that no predicted sample moves by more
than its least gap (``|n' m| <= |m|``).

Feedback linearisation: a control barrier
-----------------------------------------
With ``h = |p - c| - reach`` (c moving at constant velocity) and ``p'' = a`` the command of
the linearised output, the exponential control barrier condition

    h'' + 2 l h' + l^2 h >= 0          (l = ``barrier_rate`` [1/s], a double root)

keeps ``h >= 0`` (h and h' decay at most like ``(1 + l t) exp(-l t)``).  It is linear in a
(:func:`barrier_rows`); the command is the acceleration closest to the nominal law's
satisfying every disc's condition (softened as above) and the torque limits
(:func:`closest_acceleration`).  When the nominal acceleration satisfies every condition it
is applied unchanged.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import daqp
import numpy as np

from wmr import obstacles as obstacle_motion
from wmr.params import RobotParams

#: most discs constrained at one predicted sample (the nearest first)
SLOTS_PER_SAMPLE = 4
#: DAQP's infinity
INFINITY = 1e30
#: a slack below this [m] is reported as 0 (an active row's slack is zero to rounding)
SLACK_TOL = 1e-9
#: below this distance [m] between a predicted position and a disc's centre the normal is taken
#: along +x (a centre exactly on the prediction has no direction)
MIN_DISTANCE = 1e-9


@dataclass(frozen=True)
class Discs:
    """Discs to keep clear of: ``centres`` (D, N, 2) [m] at the predicted samples' times,
    ``velocity`` (D, 2) [m/s] and ``reach`` (D,) [m] (least distance of C from each centre)."""

    centres: np.ndarray
    velocity: np.ndarray
    reach: np.ndarray

    @staticmethod
    def join(*parts: "Discs") -> "Discs":
        return Discs(np.concatenate([d.centres for d in parts]), np.concatenate([d.velocity for d in parts]),
                     np.concatenate([d.reach for d in parts]))

    def __len__(self) -> int:
        return len(self.reach)

    def now(self) -> list[tuple[float, float, float, float, float]]:
        """``(cx, cy, vx, vy, reach)`` of each disc at its first sample (:func:`barrier_rows`)."""
        return np.column_stack([self.centres[:, 0], self.velocity, self.reach]).tolist()


class KeptForObstacles:
    """A value built from the obstacle inputs (K, 5) and a count (of neighbours), kept while both
    stay the same: the controller FMU passes one read-only array while the obstacles are fixed
    (compared by identity), other callers new arrays (compared by their bytes).  ``build(states,
    count)`` makes the value."""

    __slots__ = ("_build", "_source", "_count", "_key", "value")

    def __init__(self, build):
        self._build = build
        self._source = self._count = self._key = self.value = None

    def get(self, obstacles, count: int = 0):
        if obstacles is not self._source or count != self._count:
            states = np.asarray(obstacles, float)
            key = (states.tobytes(), count)
            if key != self._key:
                self.value, self._key = self._build(states, count), key
            self._source, self._count = obstacles, count
        return self.value


def obstacle_discs(states: np.ndarray, dt: np.ndarray, p: RobotParams, margin: float) -> Discs:
    """The obstacles of ``states`` (K, 5) (x, y, vx, vy, r at the measurement) at ``dt`` (N,) [s]
    after it, at constant velocity; reach = radius + body_radius + margin."""
    states = np.asarray(states, float).reshape(-1, len(obstacle_motion.STATE_SIGNALS))
    centres = obstacle_motion.predict(states[:, 0:2], states[:, 2:4], dt)
    return Discs(centres, states[:, 2:4].copy(), states[:, 4] + p.body_radius + margin)


def neighbour_discs(positions: np.ndarray, velocity: np.ndarray, p: RobotParams, margin: float) -> Discs:
    """Neighbours predicted at ``positions`` (M, N, 2) [m] moving at ``velocity`` (M, 2) [m/s];
    reach = 2 body_radius + margin."""
    m = len(positions)
    return Discs(np.asarray(positions, float).reshape(m, -1, 2), np.asarray(velocity, float).reshape(m, 2),
                 np.full(m, neighbour_reach(p, margin)))


def neighbour_reach(p: RobotParams, margin: float) -> float:
    """Least distance [m] of C from a neighbour's C: two bodies and the margin, 2 body_radius + margin."""
    return 2.0 * p.body_radius + margin


def neighbour_positions(ref_rows: np.ndarray, ref_now: np.ndarray, nb_ref: np.ndarray,
                        nb_errors: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """Neighbours' predicted positions (M, N, 2) [m] from their published plans.

    A plan holds predicted tracking errors ``e_j,k``; the neighbour's reference at the
    predicted samples is not an input, so it is the robot's own reference ``ref_rows`` (N, >= 3)
    plus the current offset between the two references (``nb_ref`` (M, >= 2) minus ``ref_now``
    (>= 3)) turned with the own reference's heading since now: exact for a formation that
    translates, and for a virtual structure that turns as far as the own reference's heading
    follows the virtual centre's.  Position = that reference + ``e_j,k`` (``nb_errors`` (M, N, >= 2)).

    Computed as complex numbers x + iy (the rotation one complex product: the same floating-point
    operations as the rotation matrix's); written into ``out`` when given, a complex (M, N) array
    (then returned as its float view (M, N, 2))."""
    ref_rows = np.asarray(ref_rows, float)
    ref_now = np.asarray(ref_now, float)
    turn = ref_rows[:, 2] - ref_now[2]
    rot = np.cos(turn) + 1j * np.sin(turn)
    offset = as_complex(np.asarray(nb_ref, float)[:, 0:2] - ref_now[0:2])  # (M,)
    if out is None:
        out = np.empty((len(offset), len(turn)), complex)
    np.multiply.outer(offset, rot, out=out)
    out += as_complex(ref_rows[:, 0:2])[None]
    out += as_complex(np.asarray(nb_errors, float)[..., 0:2])
    return out.view(float).reshape(out.shape + (2,))


def as_complex(points: np.ndarray) -> np.ndarray:
    """Points (..., 2) [m] as complex numbers x + iy (...,): a view of a C-contiguous float array."""
    return np.ascontiguousarray(points, float).view(complex)[..., 0]


def reach_within(p: RobotParams, horizon_time: float) -> float:
    """Largest gap [m] a constraint is kept for: twice the distance C can drive at top speed
    (``wheel_radius * max_wheel_speed``) over ``horizon_time`` [s] (the optimiser's step moves
    the prediction by at most that), plus ``body_radius``."""
    return 2.0 * p.wheel_radius * p.max_wheel_speed * horizon_time + p.body_radius


@dataclass(frozen=True)
class Rows:
    """Linearised clearance constraints ``normal' (p_stage - point_stage) >= -gap``, one per row."""

    stage: np.ndarray  #: (m,) int, the predicted sample (0-based index into the points)
    disc: np.ndarray  #: (m,) int, the disc
    normal: np.ndarray  #: (m, 2) unit vector from the disc's centre to the predicted position
    gap: np.ndarray  #: (m,) [m] |point - centre| - reach at the linearisation point

    def __len__(self) -> int:
        return len(self.stage)


def gaps(points: np.ndarray, discs: Discs) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(diff, dist, gap)`` of the predicted positions ``points`` (N, 2) [m] from every disc:
    ``points - centres`` (D, N, 2), its length (D, N) and the gap ``dist - reach`` (D, N) [m]."""
    diff = np.asarray(points, float)[None] - discs.centres
    dist = np.hypot(diff[..., 0], diff[..., 1])
    return diff, dist, dist - discs.reach[:, None]


def select(points: np.ndarray, discs: Discs, within: float, per_sample: int = SLOTS_PER_SAMPLE) -> Rows:
    """The rows at the predicted positions ``points`` (N, 2) [m]: per sample the discs whose gap
    is below ``within`` [m], in disc order; where more than ``per_sample`` are, the
    ``per_sample`` with the smallest gap, nearest first (ties in disc order).  Vectorised over
    the samples (one sort only when a sample has more than ``per_sample`` candidates)."""
    if len(discs) == 0:
        return _no_rows()
    diff, dist, gap = gaps(points, discs)
    near = gap < within
    stage, disc = np.nonzero(near.T)  # sample-major, disc order within a sample
    if not len(stage):
        return _no_rows()
    counts = np.count_nonzero(near, axis=0)
    if counts.max() > per_sample:
        start = np.cumsum(counts) - counts
        rank = np.arange(len(stage)) - start[stage]  # position in disc order
        order = np.lexsort((gap[disc, stage], stage))  # stable: ties stay in disc order
        full = counts[stage[order]] > per_sample
        rank[order[full]] = (np.arange(len(stage)) - start[stage[order]])[full]  # position by gap
        keep = np.lexsort((rank, stage))
        keep = keep[rank[keep] < per_sample]
        stage, disc = stage[keep], disc[keep]
    d = dist[disc, stage]
    normal = diff[disc, stage]
    safe = d > MIN_DISTANCE
    if safe.all():
        normal /= d[:, None]
    else:
        normal[safe] /= d[safe, None]
        normal[~safe] = (1.0, 0.0)
    return Rows(stage, disc, normal, gap[disc, stage])


def satisfied(rows: Rows, moved: np.ndarray) -> bool:
    """Whether every row holds for the predicted positions moved by ``moved`` (N, 2) [m] from
    their linearisation points: ``normal' moved_stage >= -gap``."""
    n = rows.normal
    m = moved[rows.stage]
    return bool(np.all(n[:, 0] * m[:, 0] + n[:, 1] * m[:, 1] >= -rows.gap))


def clear(points: np.ndarray, moved: np.ndarray, discs: Discs) -> bool:
    """Whether the predicted positions ``points`` (N, 2) [m] moved by ``moved`` (N, 2) [m] keep
    every row :func:`select` can form for ``discs``: true when each sample moves by no more than
    its least gap, since ``|normal' m| <= |m|``.  A sufficient test, with no rows formed (on
    complex numbers: a few operations)."""
    gap = np.abs(as_complex(points) - as_complex(discs.centres)) - discs.reach[:, None]
    return bool(np.all(gap.min(axis=0) >= np.abs(as_complex(moved))))


def _no_rows() -> Rows:
    return Rows(np.zeros(0, int), np.zeros(0, int), np.zeros((0, 2)), np.zeros(0))


def constraint_rows(rows: Rows, jacobian: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The rows in the optimiser's variables ``z``: ``a z >= lower`` with ``a`` (m, nz) =
    ``normal' J_stage`` and ``lower = -gap``, for ``jacobian`` (N, 2, nz) the predicted
    positions' change per unit of ``z`` from the linearisation point (z measured from it)."""
    a = np.einsum("mi,miz->mz", rows.normal, jacobian[rows.stage])
    return a, -rows.gap


def soften(h: np.ndarray, f: np.ndarray, bound_lo: np.ndarray, bound_hi: np.ndarray, a: np.ndarray,
           lo: np.ndarray, hi: np.ndarray, avoid_a: np.ndarray, avoid_lo: np.ndarray, stage: np.ndarray,
           weight: float):
    """A dense QP (DAQP's form: ``min 1/2 z'hz + f'z``, ``bound_lo <= z[:nb] <= bound_hi``,
    ``lo <= a z <= hi``) with the clearance rows ``avoid_a z + s_stage >= avoid_lo`` added,
    one slack ``s >= 0`` per distinct stage priced ``weight (s + s^2)``, appended after z.

    Every variable must be simply bounded (``len(bound_lo) == len(z)``).  Returns
    ``(h, f, a, hi, lo, n_slack)`` of the QP in ``(z, s)``; DAQP's ``bupper``/``blower`` are the
    bounds followed by the rows'."""
    nz = h.shape[0]
    stages, slot = np.unique(stage, return_inverse=True)
    ns = len(stages)
    h2 = np.zeros((nz + ns, nz + ns))
    h2[:nz, :nz] = h
    h2[np.arange(nz, nz + ns), np.arange(nz, nz + ns)] = 2.0 * weight
    f2 = np.concatenate([f, np.full(ns, float(weight))])
    rows = np.zeros((a.shape[0] + len(avoid_a), nz + ns))
    rows[:a.shape[0], :nz] = a
    rows[a.shape[0]:, :nz] = avoid_a
    rows[a.shape[0] + np.arange(len(avoid_a)), nz + slot] = 1.0
    upper = np.concatenate([bound_hi, np.full(ns, INFINITY), hi, np.full(len(avoid_a), INFINITY)])
    lower = np.concatenate([bound_lo, np.zeros(ns), lo, avoid_lo])
    return h2, f2, rows, upper, lower, ns


def barrier_rows(position, velocity, discs, rate: float, within: float) -> list[tuple[float, float, float]]:
    """Control barrier conditions ``normal' a >= lower`` on C's acceleration ``a`` [m/s^2] for
    the discs whose gap is below ``within`` [m] (module docstring; C at ``position`` (2,) [m]
    moving at ``velocity`` (2,) [m/s]).  ``discs``: ``(cx, cy, vx, vy, reach)`` per disc, its
    centre now [m], velocity [m/s] and reach [m] (:meth:`Discs.now`).  Returns
    ``(nx, ny, lower)`` per condition.  On floats: a handful of discs, evaluated every sample."""
    px, py = float(position[0]), float(position[1])
    ux, uy = float(velocity[0]), float(velocity[1])
    out = []
    for cx, cy, vx, vy, reach in discs:
        rx, ry = px - cx, py - cy
        dist = math.hypot(rx, ry)
        gap = dist - reach
        if not gap < within:
            continue
        dist = max(dist, MIN_DISTANCE)
        nx, ny = rx / dist, ry / dist
        wx, wy = ux - vx, uy - vy  # relative velocity
        hdot = nx * wx + ny * wy
        curvature = (wx * wx + wy * wy - hdot * hdot) / dist  # h'' = n'a + (|w|^2 - (n'w)^2) / |rel|
        out.append((nx, ny, -2.0 * rate * hdot - rate * rate * gap - curvature))
    return out


def closest_acceleration(nominal: np.ndarray, normals: np.ndarray, lower: np.ndarray, drift: np.ndarray,
                         decoupling: np.ndarray, max_torque: float, weight: float):
    """The acceleration (2,) [m/s^2] of C closest to ``nominal`` with ``normals a + s >= lower``
    (slack s >= 0 priced ``weight (s + s^2)``) and the torques ``B^-1 (a - drift)`` within
    ``max_torque`` (``decoupling`` B (2, 2), ``drift`` (2,): ``p'' = drift + B tau``).

    Returns ``(a, slack)``, or ``(nominal, 0.0)`` when every condition holds at the nominal one
    or the QP fails (the caller's limiter still applies)."""
    nominal = np.asarray(nominal, float)
    if len(lower) == 0 or np.all(normals @ nominal >= lower):
        return nominal, 0.0
    b_inv = np.linalg.inv(decoupling)
    offset = b_inv @ drift
    # variables (s, ax, ay): the slack is the one simply bounded variable
    h = np.diag([2.0 * weight, 2.0, 2.0])
    f = np.array([weight, -2.0 * nominal[0], -2.0 * nominal[1]])
    a = np.zeros((2 + len(lower), 3))
    a[:2, 1:] = b_inv
    a[2:, 0] = 1.0
    a[2:, 1:] = normals
    hi = np.concatenate([[INFINITY], max_torque + offset, np.full(len(lower), INFINITY)])
    lo = np.concatenate([[0.0], -max_torque + offset, lower])
    x, _, flag, _ = daqp.solve(h, f, a, hi, lo, np.zeros(len(hi), dtype=np.intc))
    if flag not in (1, 2) or not np.all(np.isfinite(x)):
        return nominal, 0.0
    return np.asarray(x[1:], float), reported_slack(x[:1])


def reported_slack(slacks: np.ndarray) -> float:
    """The largest of ``slacks`` [m], 0 when below :data:`SLACK_TOL` (or none)."""
    top = float(np.max(slacks)) if len(slacks) else 0.0
    return top if top > SLACK_TOL else 0.0
