"""The virtual-centre planner: a shortest disc route, an APF that follows it, timing, references.

:func:`plan` is the one entry point used by the Planner FMU, the orchestrator
and the tests.  It chooses the way globally and shapes the motion locally:

1. the shortest route of the formation's enclosing disc (radius R of eq. 55 +
   body_radius, grown by the margin where it fits) among the obstacles
   (:mod:`wmr.route`), or a PlanningError naming the obstacles that close the way;
2. the steered virtual centre (:mod:`wmr.path`) in the APF of eqs. 47-53
   (:mod:`wmr.apf`) whose goal is a sub-goal running along that route ahead of
   the centre, the repulsion acting on every robot's slot (:class:`RouteGuide`);
3. the check that every robot's reference body keeps the margin from every
   obstacle (obstacles it comes too close to are grown and the path planned
   again), and the cruise speed such that every robot's reference wheel speed
   stays within ``SPEED_FRACTION`` of its limit and its feedforward torque
   within ``TORQUE_FRACTION`` of its limit.

The route is a pure function of a start pose and obstacle circles and takes
milliseconds, and :class:`RouteGuide` takes its field as an argument: a reactive
planner can find the route again from the centre's current pose and build the
field on the obstacles' predicted positions.
"""
from __future__ import annotations

import dataclasses
import functools
from dataclasses import dataclass

import numpy as np

from . import apf, path, route, virtual_structure as vs
from .config import PlannerConfig
from .params import RobotParams

SPEED_FRACTION = 0.8  #: reference wheel speeds stay below this fraction of the limit
TORQUE_FRACTION = 0.6  #: feedforward torques stay below this fraction of the limit
KAPPA_FRACTION = 0.8  #: turning radius >= formation radius / KAPPA_FRACTION
#: the route's start turn has this fraction of the path's largest curvature (room to follow it)
START_TURN_FRACTION = 0.8
#: a path or start-heading route longer than this many shortest routes (leaving the start in
#: any direction) makes the planner try the other start model (:func:`plan`)
FREE_START_FACTOR = 1.15
CHECK_DT = 0.02  #: time grid [s] for the clearance and limit checks
#: longest arrival time a plan may have [s] (a run is at most 200 000 steps; 10 000 s at Ts = 0.05 s)
MAX_ARRIVAL_TIME = 10_000.0


@dataclass(frozen=True)
class Plan:
    """Result of :func:`plan`.

    Attributes
    ----------
    trajectory : CentreTrajectory
    offsets : (N, 2) array  formation offsets [m]
    params : RobotParams
    min_clearance : float  smallest reference clearance body-to-obstacle over robots and time [m]
    candidates : dict  the start models tried (:data:`START_MODELS`): ``"start heading"`` and,
        if needed, ``"free start"``, each -> its path length [m] or why it failed
    route : wmr.route.Route  the disc route the virtual centre followed
    field : wmr.apf.Field  the field it followed the route in (obstacles grown as the plan's last round grew them)
    aim : (2,) tuple  where the sub-goal homed on at the end, relative to the goal [m] (:func:`steer_to_goal`)
    steering : wmr.path.SteeringParams
    """

    trajectory: vs.CentreTrajectory
    offsets: np.ndarray
    params: RobotParams
    min_clearance: float
    candidates: dict
    route: route.Route
    field: apf.Field | None = None
    aim: tuple = (0.0, 0.0)
    steering: path.SteeringParams = path.SteeringParams()

    @property
    def arrival_time(self) -> float:
        return self.trajectory.arrival_time

    def reference(self, robot: int, t) -> np.ndarray:
        """Reference (..., 7) of robot ``robot`` at times ``t``; see :func:`wmr.virtual_structure.robot_reference`."""
        return vs.robot_reference(self.trajectory, self.offsets[robot], self.params, t)

    def references(self, t) -> np.ndarray:
        """References (N, ..., 7) of every robot at times ``t``, row i equal to
        :meth:`reference` of robot i, from one evaluation of the time law and the path."""
        return vs.robot_references(self.trajectory, self.offsets, self.params, t)

    def preview(self, t) -> tuple[dict[str, np.ndarray], np.ndarray]:
        """(virtual-centre pose, as ``trajectory.pose(t)``, and :meth:`references`) at times
        ``t``, from one evaluation of the time law and the path."""
        c = self.trajectory.sample(np.asarray(t, float))
        return vs.centre_pose(c), vs.references(c, self.offsets, self.params)


def formation_radius(offsets) -> float:
    """R of eq. 55 [m]."""
    o = np.asarray(offsets, float).reshape(-1, 2)
    return float(np.max(np.hypot(o[:, 0], o[:, 1]))) if len(o) else 0.0


def build_field(cfg: PlannerConfig, centers, radii, p: RobotParams, extra=0.0) -> apf.Field:
    """Formation field; obstacle k's clearance disc is r_k + body_radius + extra_k: rho_ob is the
    free distance between a robot's body and the obstacle (see docs/choices.md)."""
    radii = np.asarray(radii, float).reshape(-1)
    return apf.Field.build(cfg.goal, centers, radii + p.body_radius + extra,
                           cfg.influence, cfg.xi, cfg.eta, cfg.n, cfg.saturation_distance)


def reference_clearances(traj: vs.CentreTrajectory, offsets, p: RobotParams, centers, radii,
                         t: np.ndarray) -> np.ndarray:
    """Per obstacle, the smallest distance between a robot body on its reference and it [m]."""
    centers = np.asarray(centers, float).reshape(-1, 2)
    worst = np.full(len(centers), np.inf)
    for ref in vs.robot_references(traj, offsets, p, t):
        d = np.hypot(ref[:, 0, None] - centers[:, 0], ref[:, 1, None] - centers[:, 1])
        worst = np.minimum(worst, np.min(d - np.asarray(radii) - p.body_radius, axis=0))
    return worst


def _timing(geo: path.GeometricPath, offsets, p: RobotParams, cfg: PlannerConfig) -> path.TimeLaw:
    """Cruise speed such that every reference wheel speed and torque is within its fraction.

    Raises path.PlanningError when the arrival time would exceed :data:`MAX_ARRIVAL_TIME`
    (before sampling the references on a grid that long)."""
    speed = cfg.cruise_speed
    for _ in range(20):
        law = path.TimeLaw(geo.length, speed, cfg.ramp_time)
        if not law.duration <= MAX_ARRIVAL_TIME:
            raise path.PlanningError(
                f"the virtual centre would need {law.duration:.3g} s (more than {MAX_ARRIVAL_TIME:g} s) for "
                f"its {geo.length:.3g} m path at a cruise speed of {law.speed:.3g} m/s, the fastest that keeps "
                f"every reference within {SPEED_FRACTION:g} of the wheel-speed and {TORQUE_FRACTION:g} of the "
                "torque limits")
        traj = vs.CentreTrajectory(geo, law)
        t = np.arange(0.0, law.duration + CHECK_DT, CHECK_DT)
        ref = vs.robot_references(traj, offsets, p, t)
        w_max = float(np.max(np.abs(ref[..., 3:5])))
        tau_max = float(np.max(np.abs(ref[..., 5:7])))
        scale = min(SPEED_FRACTION * p.max_wheel_speed / max(w_max, 1e-12),
                    np.sqrt(TORQUE_FRACTION * p.max_torque / max(tau_max, 1e-12)))
        if scale >= 1.0:
            return law
        speed = law.speed * scale * 0.98
    return law


#: rounds of obstacle inflation when a robot's reference comes closer than the margin
INFLATION_ROUNDS = 6


class RouteGuide:
    """The APF of eqs. 47-53 (:mod:`wmr.apf`) with its goal on the route.

    The field's goal is a sub-goal ``lookahead`` metres ahead of the virtual
    centre's projection on the route, along the route's tangent ``lead``
    metres further on: eq. 49 then pulls the centre along the route and back
    onto it (a centre ``e`` metres beside the route heads ``atan(e /
    lookahead)`` towards it, never backwards, so it does not circle however far
    off it starts).  ``lead = 1 / heading_gain`` (:class:`wmr.path.SteeringParams`)
    is the heading error that makes the steering turn at the curvature of an arc
    of the route, over that curvature: taking the tangent that far ahead, the
    centre runs on the route's arcs as on its lines, without offset (the
    curvature lags delay only the changes of curvature, by a few centimetres).  Eq. 52 pushes every robot's slot away from the obstacles,
    and the rho_g^n factor, taken to the sub-goal, keeps the repulsion in
    proportion to the pull.  From two ``lookahead`` before the goal to one, the
    sub-goal slides onto the goal itself, so that the centre ends on it (it
    homes in on a point as on a line, and is on the line by then); ``aim``
    [m] moves that last point (:func:`steer_to_goal` corrects the aim where
    a repulsion near the goal deflects the homing).  The
    projection is searched forward from the piece of the last accepted step
    (:meth:`progress`; ``piece`` is the first), so it moves along the route.

    ``shift(sigma) -> l`` [m] moves the sub-goal ``l`` metres to the left of the route (right for
    l < 0), sigma being the arc length of the sub-goal's own point on the route: a lateral
    detour of the path that rejoins it where ``shift`` returns to 0 (:mod:`wmr.replan`).
    """

    def __init__(self, rt: route.Route, offsets, fld: apf.Field, lookahead: float,
                 steering: path.SteeringParams = path.SteeringParams(), aim=(0.0, 0.0), shift=None,
                 piece: int = 0):
        self.route = rt
        self.lookahead = float(lookahead)
        self.lead = 1.0 / steering.heading_gain
        self.piece = int(piece)
        self.shift = shift
        self._field = apf.formation_force_function(offsets, fld)
        gx, gy = rt.point(rt.length)
        self._goal = (gx + float(aim[0]), gy + float(aim[1]))

    def sub_goal(self, x: float, y: float) -> tuple[float, float]:
        """The field's goal (x, y) [m] for the centre at (x, y)."""
        rt, ell = self.route, self.lookahead
        sigma, j, px, py = rt.project(x, y, self.piece)
        ux, uy = rt.tangent(sigma + self.lead, j)
        w = min(max((sigma + 2.0 * ell - rt.length) / ell, 0.0), 1.0)
        if self.shift is not None:
            lateral = self.shift(sigma + ell)
            px, py = px - lateral * uy, py + lateral * ux
        return ((1.0 - w) * (px + ell * ux) + w * self._goal[0],
                (1.0 - w) * (py + ell * uy) + w * self._goal[1])

    def force(self, x: float, y: float, phi: float) -> tuple[float, float]:
        """The force of eq. 53 on the centre at (x, y) with heading ``phi``."""
        return self._field(x, y, phi, *self.sub_goal(x, y))

    def progress(self, x: float, y: float) -> float:
        """Arc length [m] of the centre's projection on the route; advances the search."""
        sigma, self.piece, _, _ = self.route.project(x, y, self.piece)
        return sigma


def max_curvature(offsets, p: RobotParams) -> float:
    """The virtual centre's largest path curvature [1/m]: turning radius >= formation radius / KAPPA_FRACTION."""
    return KAPPA_FRACTION / max(formation_radius(offsets), p.body_radius)


def start_turn_radius(offsets, p: RobotParams) -> float:
    """Radius [m] of the turn on which a heading-aware route leaves the start: the path's
    smallest turning radius over :data:`START_TURN_FRACTION`."""
    return max(formation_radius(offsets), p.body_radius) / (START_TURN_FRACTION * KAPPA_FRACTION)


def disc_radius(offsets, p: RobotParams) -> float:
    """Radius [m] of the disc round the virtual centre that holds every robot's body whatever
    the formation's heading: R of eq. 55, or the farthest reference centre of mass (``com_offset``
    ahead of its slot) while the formation goes straight if that is farther (a lone robot on the
    centre), plus body_radius.  For the paper's formation, R + body_radius."""
    o = np.asarray(offsets, float).reshape(-1, 2)
    reach = float(np.max(np.hypot(o[:, 0] + p.com_offset, o[:, 1]))) if len(o) else 0.0
    return max(formation_radius(o), reach) + p.body_radius


def find_route(cfg: PlannerConfig, centers, radii, offsets, p: RobotParams, turn_radius: float | None = None,
               extra=0.0) -> route.Route:
    """The shortest route of the formation's disc (:func:`disc_radius`) from the start to the goal.

    Obstacle k is grown by the disc, by ``cfg.margin`` where that fits and by ``extra_k``
    (:func:`wmr.route.inflated_radii`: the margin never closes a gap the bare disc passes;
    no growth swallows the start or the goal) or, if no route exists so (grown circles
    closing a hole, or the extra growth closing a gap), by the bare disc.  With
    ``turn_radius`` [m] the route leaves the start along its heading, turning on an arc of
    that radius as long as every robot's reference body keeps the margin (and extra) from
    every obstacle (:class:`wmr.route.StartTurn`); without, it leaves the start in any
    direction.

    Raises
    ------
    route.RouteBlocked
        If even the bare disc has no route; the message names the obstacles that enclose
        the start (the formation cannot leave it) or the goal, 1-based as ``obstacles[k]``.
    """
    disc = disc_radius(offsets, p)
    for margin, grow in ((cfg.margin, np.broadcast_to(np.asarray(extra, float), radii.shape)), (0.0, 0.0)):
        a = route.inflated_radii(centers, radii, disc, margin, cfg.start, cfg.goal, grow)
        turn = None if turn_radius is None else route.StartTurn(turn_radius, offsets, p.com_offset, centers,
                                                               radii + p.body_radius + margin + grow)
        try:
            return route.shortest_route(cfg.start, cfg.goal, centers, a, turn)
        except route.RouteBlocked as exc:
            blocked = exc
    what = "leaving the start along its heading " if turn_radius is not None else ""
    reach = disc - p.body_radius
    held = f"R {reach:.3g} m of eq. 55" if reach == formation_radius(offsets) else f"{reach:.3g} m to the farthest centre of mass"
    raise route.RouteBlocked(
        f"no route {what}for the formation's enclosing disc (radius {disc:.3g} m = {held} + body_radius "
        f"{p.body_radius:g} m) from the start {_point(cfg.start)} to the goal {_point(cfg.goal)}: {blocked}",
        blocked.start_wall, blocked.goal_wall)


def _point(v) -> str:
    return "(" + ", ".join(f"{float(c):g}" for c in v[:2]) + ")"


def _check_endpoints(cfg: PlannerConfig, centers, radii) -> None:
    """The start and the goal must lie outside every obstacle."""
    for name in ("start", "goal"):
        d = np.hypot(*(centers - np.asarray(getattr(cfg, name)[:2])).T)
        inside = np.flatnonzero(d <= radii)
        if len(inside):
            raise path.PlanningError(f"the {name} {_point(getattr(cfg, name))} lies inside obstacles[{inside[0] + 1}]")


#: most integrations of the path by :func:`steer_to_goal`
AIM_ROUNDS = 4


def steer_to_goal(cfg: PlannerConfig, rt: route.Route, offsets, fld: apf.Field, kappa_max: float,
                  steering: path.SteeringParams, restart=None, aim=(0.0, 0.0)) -> tuple[path.GeometricPath, tuple]:
    """The steered path along ``rt`` in the field ``fld`` (:class:`RouteGuide`), ending on the goal,
    and the aim (2,) [m] it homed on (relative to the goal).

    Where a slot's repulsion near the goal deflects the homing, so that the centre passes
    the goal farther than ``steering.goal_tolerance``, the point the sub-goal homes on is
    moved by minus the miss and the path integrated again (a shooting on the end point), at
    most :data:`AIM_ROUNDS` times from ``aim``; a path that passes within
    ``steering.pass_tolerance`` is kept if no round does better.

    ``restart = (pose (3,), lags (3,), piece, shift)`` continues a path instead of starting
    at ``cfg.start``: from that pose and curvature-lag state, the route's projection searched
    from ``piece``, the sub-goal shifted by ``shift`` (:class:`RouteGuide`; :mod:`wmr.replan`).

    Raises
    ------
    path.PlanningError
        As :func:`wmr.path.steer_path`, from the last round.
    """
    pose, lags, piece, shift = (cfg.start, None, 0, None) if restart is None else restart
    aim, best, best_aim, error = np.asarray(aim, float), None, None, None
    for _ in range(AIM_ROUNDS):
        guide = RouteGuide(rt, offsets, fld, cfg.lookahead, steering, aim, shift, piece)
        try:
            geo = path.steer_path(guide.force, pose, cfg.goal, kappa_max, steering, guide.progress, rt.length, lags)
        except path.PlanningError as exc:
            if exc.miss is None:
                raise
            error, miss = exc, np.asarray(exc.miss)
        else:
            miss = np.array([geo.x[-1] - cfg.goal[0], geo.y[-1] - cfg.goal[1]])
            if best is None or np.hypot(*miss) < np.hypot(best.x[-1] - cfg.goal[0], best.y[-1] - cfg.goal[1]):
                best, best_aim = geo, (float(aim[0]), float(aim[1]))
            if np.hypot(*miss) <= steering.goal_tolerance:
                break
        aim = aim - miss
    if best is None:
        raise error
    return best, best_aim


def _follow(cfg: PlannerConfig, centers, radii, offsets, p: RobotParams, steering: path.SteeringParams,
            turn_radius: float | None) -> Plan:
    """Plan along the route of :func:`find_route` (start model ``turn_radius``), growing the
    obstacles a robot's reference comes too close to, for at most INFLATION_ROUNDS rounds."""
    kappa_max = max_curvature(offsets, p)
    extra = np.zeros(len(centers))
    for _ in range(INFLATION_ROUNDS):
        rt = find_route(cfg, centers, radii, offsets, p, turn_radius, extra)
        fld = build_field(cfg, centers, radii, p, extra)
        geo, aim = steer_to_goal(cfg, rt, offsets, fld, kappa_max, steering)
        law = _timing(geo, offsets, p, cfg)
        traj = vs.CentreTrajectory(geo, law)
        t = np.arange(0.0, law.duration + CHECK_DT, CHECK_DT)
        clear = reference_clearances(traj, offsets, p, centers, radii, t)
        short = cfg.margin - clear
        if len(clear) == 0 or np.all(short <= 0.0):
            return Plan(traj, offsets, p, float(np.min(clear, initial=np.inf)), {}, rt, fld, aim, steering)
        extra = extra + np.where(short > 0.0, short + 0.05, 0.0)
    worst = int(np.argmin(clear))
    raise path.PlanningError(
        f"a robot's reference comes within {float(clear[worst]):.3f} m of obstacles[{worst + 1}] (less than the "
        f"margin {cfg.margin:g} m) after {INFLATION_ROUNDS} rounds of inflation")


#: start models of :func:`plan`: name -> whether the route leaves along the start heading
START_MODELS = {"start heading": True, "free start": False}


def plan(cfg: PlannerConfig, centers, radii, offsets, p: RobotParams,
         steering: path.SteeringParams = path.SteeringParams()) -> Plan:
    """Plan the virtual centre's trajectory and every robot's reference.

    The route (:func:`find_route`) decides the way round the obstacles; the
    virtual centre, starting with the heading ``cfg.start[2]``, follows it in
    the APF (:class:`RouteGuide`) with the curvature lags and bound of
    :func:`wmr.path.steer_path`.  Where a robot's reference body comes closer
    to obstacle k than ``cfg.margin`` (the structure swings its tail while
    turning, which a field acting on translations does not see), obstacle k's
    margin grows by the shortfall plus 5 cm, in the route and in the field, and
    the path is planned again, for at most INFLATION_ROUNDS rounds.

    Two routes are tried (:data:`START_MODELS`): the one that leaves the start
    along its heading (the centre can follow it from the first metre) and the
    one that leaves it in any direction (the shortest; the centre turns onto it
    as it can).  The first is tried first unless it is longer than
    :data:`FREE_START_FACTOR` times the second; the other is tried too when the
    first fails or its path is longer than that; the shorter path wins.

    Parameters
    ----------
    cfg : PlannerConfig
    centers : (K, 2) obstacle centres [m];  radii : (K,) obstacle radii [m]
    offsets : (N, 2) formation offsets (Table 2) [m]
    p : RobotParams
    steering : path.SteeringParams

    Raises
    ------
    path.PlanningError
        If the start or goal lies inside an obstacle; if no route exists for the
        formation's disc (:class:`wmr.route.RouteBlocked`, naming the obstacles that
        enclose the start or the goal); if on neither route the centre reaches the goal
        with every robot's reference keeping ``cfg.margin`` from every obstacle.
    """
    centers = np.asarray(centers, float).reshape(-1, 2)
    radii = np.asarray(radii, float).reshape(-1)
    offsets = np.asarray(offsets, float).reshape(-1, 2)
    _check_endpoints(cfg, centers, radii)
    shortest = find_route(cfg, centers, radii, offsets, p)  # raises RouteBlocked: no route at all
    turn_radius = start_turn_radius(offsets, p)
    try:
        heading_first = find_route(cfg, centers, radii, offsets, p, turn_radius).length <= FREE_START_FACTOR * shortest.length
    except route.RouteBlocked:
        heading_first = False
    candidates: dict = {}
    best = None
    for name in sorted(START_MODELS, key=lambda m: START_MODELS[m] != heading_first):
        try:
            result = _follow(cfg, centers, radii, offsets, p, steering, turn_radius if START_MODELS[name] else None)
        except path.PlanningError as exc:
            candidates[name] = str(exc)
            continue
        candidates[name] = result.trajectory.path.length
        if best is None or result.trajectory.path.length < best.trajectory.path.length:
            best = result
        if best.trajectory.path.length <= FREE_START_FACTOR * shortest.length:
            break
    if best is None:
        raise path.PlanningError("; ".join(f"{name}: {reason}" for name, reason in candidates.items()))
    return dataclasses.replace(best, candidates=candidates)


@functools.lru_cache(maxsize=8)
def _plan_cached(cfg, centers, radii, offsets, p):
    return plan(cfg, np.array(centers), np.array(radii), np.array(offsets), p)


def plan_cached(cfg: PlannerConfig, centers, radii, offsets, p: RobotParams) -> Plan:
    """:func:`plan` with an in-process cache: the orchestrator's calls (the automatic stop time,
    the run) share one computation, and so do the Planner FMU instances of one build in one process
    (an FMU bundles its own copy of this module, with its own cache: it plans once more)."""
    key = lambda a, n: tuple(tuple(float(v) for v in row) for row in np.asarray(a, float).reshape(-1, n))
    return _plan_cached(cfg, key(centers, 2), tuple(float(r) for r in np.ravel(radii)), key(offsets, 2), p)
