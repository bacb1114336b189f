"""Random scenarios: obstacle layouts nobody tuned the planner for.

:func:`random_scenario` returns a scenario document (a dict, as
:func:`tomllib.loads` would return it) that
:func:`orchestrator.scenario.scenario_from_dict` accepts, reproducibly from a
seed (NumPy's ``default_rng``):

* **start and goal** :data:`DISTANCE` metres apart (uniform), in a uniformly
  random direction from the start, which is within 2 m of the origin; the
  start heading points at the goal to within :data:`HEADING_SPREAD`;
* **obstacles**: 2 to 6 (uniform) unless a count is given; radii uniform in
  :data:`RADIUS`; the first one's centre within 0.6 of its radius of the
  straight line from start to goal (it blocks it), the others anywhere in the
  band from 15 % to 85 % of the way and up to :data:`LATERAL` metres aside;
  they overlap or not as chance gives.  Every obstacle grown by the
  formation's disc (R of eq. 55 + body radius + the planner's margin) keeps
  clear of the two circles on which the formation can leave the start,
  turning left or right (:func:`wmr.planner.start_turn_radius`, tangent to
  the start heading): the virtual structure turns with a bounded curvature
  (every slot keeps moving forwards), so it needs that room to turn towards
  its way.  Each grown obstacle also stays :data:`GOAL_ROOM` clear of the goal,
  so that the formation can stop there;
* **robots**: the paper's (Table 1, the ``[robot]`` table of the built-in
  ``paper`` scenario); three robots take the paper's formation (Table 2),
  other counts (1 to 8) a regular polygon of radius :data:`POLYGON_RADIUS`
  with its first robot straight ahead of the centre (one robot: on the
  centre); each robot starts at rest near its slot (position within
  :data:`POSE_SCATTER` m, heading within 0.3 rad), clear of the obstacles and
  of the other robots by :data:`POSE_ROOM`;
* the paper's other settings: step 0.05 s, automatic stop time, the ``fl``
  controller, no disturbance, no noise;
* **moving obstacles** (``moving``: a count, or None for 1 to 3 drawn; default 0, the
  layouts above unchanged), drawn after everything else from a generator of their own
  (seeded by ``[seed, MOTION_STREAM]``), so that the static layout of a seed stays what it
  is: each crosses the static plan's path (:func:`wmr.planner.plan` among the fixed
  obstacles) at a place the virtual centre passes at a time ``t_c`` in :data:`CROSS_SPAN`
  of its arrival, at an angle to the path's heading there within :data:`CROSS_ANGLE` of
  a right angle, from either side, at a constant speed in :data:`MOVING_SPEED`, with a
  radius in :data:`MOVING_RADIUS`; it reaches the crossing point :data:`CROSS_OFFSET`
  seconds (uniform) before or after the centre does, so that it meets the formation there
  unless the planner acts.  Its line keeps the formation's disc and :data:`MOVING_ROOM`
  clear of the goal for ever, and of the start over the first :data:`START_WINDOW`
  seconds (the formation can neither dodge while it parks nor before it moves).

Numbers are rounded to the millimetre (and milliradian) so that the written
TOML reads well; the clearances above hold after rounding.
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import tomli_w

from wmr import planner
from wmr.config import PlannerConfig
from wmr.obstacles import MAX_MOVING

from .scenario import MAX_OBSTACLES, MAX_ROBOTS, load_scenario, scenario_from_dict

#: start-goal distance range [m]
DISTANCE = (6.0, 10.0)
#: largest angle between the start heading and the direction of the goal [rad]
HEADING_SPREAD = 0.4
#: obstacle radius range [m]
RADIUS = (0.3, 1.6)
#: largest distance of an obstacle centre from the start-goal line [m]
LATERAL = 3.0
#: extra room [m] between an obstacle and the formation's disc at the goal
GOAL_ROOM = 0.05
#: radius [m] of the regular formations used for robot counts other than 3
POLYGON_RADIUS = 1.0
#: largest distance of a robot's initial position from its slot [m]
POSE_SCATTER = 0.25
#: least room [m] between a robot's initial body and an obstacle or another robot's body
POSE_ROOM = 0.02
#: default obstacle count range (inclusive)
OBSTACLE_COUNT = (2, 6)
#: default moving obstacle count range (inclusive), with ``moving=None``
MOVING_COUNT = (1, 3)
#: the moving obstacles' generator is seeded with [seed, MOTION_STREAM] (apart from the layout's)
MOTION_STREAM = 17
#: speed range [m/s] of a moving obstacle
MOVING_SPEED = (0.1, 0.3)
#: radius range [m] of a moving obstacle
MOVING_RADIUS = (0.2, 0.5)
#: when the virtual centre passes the crossing point, as fractions of its static arrival time
CROSS_SPAN = (0.25, 0.75)
#: largest angle [rad] between a crossing and the perpendicular to the path
CROSS_ANGLE = math.pi / 4
#: the obstacle reaches the crossing point up to this many seconds [s] before or after the centre
CROSS_OFFSET = 4.0
#: room [m] a moving obstacle's line leaves the formation's disc at the goal
MOVING_ROOM = 0.5
#: seconds [s] from the start during which a moving obstacle keeps away from the formation's start disc
START_WINDOW = 10.0


def formation_offsets(robots: int) -> np.ndarray:
    """Slots (robots, 2) [m] in the virtual-centre frame: the paper's Table 2 for three
    robots, else a regular polygon of radius :data:`POLYGON_RADIUS` (first robot ahead)."""
    if robots == 3:
        return np.array([spec.offset for spec in load_scenario("paper").robots])
    if robots == 1:
        return np.zeros((1, 2))
    angle = 2.0 * math.pi * np.arange(robots) / robots
    return POLYGON_RADIUS * np.stack([np.cos(angle), np.sin(angle)], axis=1)


def random_scenario(seed: int, robots: int = 3, obstacles: int | None = None, moving: int | None = 0) -> dict:
    """A random scenario document; see the module docstring for what is drawn.

    Parameters
    ----------
    seed : int  >= 0, the NumPy generator's seed
    robots : int  1 to 8
    obstacles : int, optional  0 to 32 fixed obstacles (default: 2 to 6, drawn)
    moving : int or None  moving obstacles crossing the path, 0 to 8 (default 0; None: 1 to 3, drawn)

    Returns
    -------
    dict
        Tables ``simulation``, ``robot``, ``robots``, ``planner``, ``obstacles``, ``controller``.

    Raises
    ------
    ValueError
        For a seed, robot count or obstacle count out of range.
    """
    _check_count("seed", seed, 0, None)
    _check_count("robots", robots, 1, MAX_ROBOTS)
    if obstacles is not None:
        _check_count("obstacles", obstacles, 0, MAX_OBSTACLES)
    if moving is not None:
        _check_count("moving", moving, 0, MAX_MOVING)
    rng = np.random.default_rng(seed)
    paper = load_scenario("paper")
    offsets = formation_offsets(robots)
    disc = planner.disc_radius(offsets, paper.robot) + PlannerConfig().margin
    start, goal, heading = _endpoints(rng)
    rho = planner.start_turn_radius(offsets, paper.robot)
    normal = np.array([-math.sin(heading), math.cos(heading)])
    turns = (start + rho * normal, start - rho * normal)
    count = int(rng.integers(OBSTACLE_COUNT[0], OBSTACLE_COUNT[1] + 1)) if obstacles is None else obstacles
    circles = [_obstacle(rng, start, goal, disc, turns, rho, blocking=k == 0) for k in range(count)]
    poses = _initial_poses(rng, start, heading, offsets, circles, paper.robot)
    doc = {
        "simulation": {"step_size": paper.simulation.step_size},
        "robot": {k: float(v) for k, v in dataclasses.asdict(paper.robot).items()},
        "robots": [{"name": f"robot{i + 1}", "offset": _mm(o), "initial_pose": _mm(pose)}
                   for i, (o, pose) in enumerate(zip(offsets, poses))],
        "planner": {"start": _mm([*start, heading]), "goal": _mm(goal)},
        "obstacles": [{"center": list(c), "radius": r} for c, r in circles],
        "controller": {"kind": paper.controller.kind},
    }
    if moving != 0:
        doc["obstacles"] += _moving_obstacles(np.random.default_rng([seed, MOTION_STREAM]), moving, doc, disc)
    return doc


def _moving_obstacles(rng, count: int | None, doc: dict, disc: float) -> list[dict]:
    """``count`` (None: :data:`MOVING_COUNT`, drawn) ``[[obstacles]]`` entries crossing the static plan's path
    (see the module docstring); ``disc`` [m] is the formation's disc with the planner's margin."""
    s = scenario_from_dict(doc, "random layout")
    plan = planner.plan_cached(*s.planner_arguments())
    traj, arrival = plan.trajectory, plan.arrival_time
    start, goal = np.asarray(s.planner.start[:2]), np.asarray(s.planner.goal)
    count = int(rng.integers(MOVING_COUNT[0], MOVING_COUNT[1] + 1)) if count is None else count
    out = []
    while len(out) < count:
        t_c = float(rng.uniform(*CROSS_SPAN)) * arrival
        c = traj.sample(np.array([t_c]))
        point, heading = np.array([c["x"][0], c["y"][0]]), float(c["phi"][0])
        angle = heading + float(rng.choice([-1.0, 1.0])) * (0.5 * math.pi + float(rng.uniform(-CROSS_ANGLE,
                                                                                              CROSS_ANGLE)))
        speed = round(float(rng.uniform(*MOVING_SPEED)), 3)
        radius = round(float(rng.uniform(*MOVING_RADIUS)), 3)
        velocity = np.round(speed * np.array([math.cos(angle), math.sin(angle)]), 4)
        arrive = max(t_c + float(rng.uniform(-CROSS_OFFSET, CROSS_OFFSET)), 0.0)
        center = np.round(point - velocity * arrive, 3)
        if _line_keeps_clear(center, velocity, goal, radius + disc + MOVING_ROOM, math.inf) and _line_keeps_clear(
                center, velocity, start, radius + disc, START_WINDOW):
            out.append({"center": [float(v) for v in center], "radius": radius,
                        "velocity": [float(v) for v in velocity]})
    return out


def _line_keeps_clear(center, velocity, point, room: float, until: float) -> bool:
    """Whether ``center + velocity t`` keeps ``room`` [m] from ``point`` for every t in [0, until] [s]."""
    rel = np.asarray(point, float) - center
    t = min(max(float(rel @ velocity) / float(velocity @ velocity), 0.0), until)
    return float(np.hypot(*(rel - velocity * t))) >= room


def _check_count(name: str, value, lo: int, hi: int | None) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < lo or (hi is not None and value > hi):
        span = f"an integer >= {lo}" if hi is None else f"an integer from {lo} to {hi}"
        raise ValueError(f"{name}: expected {span}, got {value!r}")


def _mm(values) -> list[float]:
    return [round(float(v), 3) for v in values]


def _endpoints(rng) -> tuple[np.ndarray, np.ndarray, float]:
    start = np.round(rng.uniform(-2.0, 2.0, 2), 3)
    direction = rng.uniform(-math.pi, math.pi)
    goal = np.round(start + rng.uniform(*DISTANCE) * np.array([math.cos(direction), math.sin(direction)]), 3)
    heading = math.atan2(goal[1] - start[1], goal[0] - start[0]) + rng.uniform(-HEADING_SPREAD, HEADING_SPREAD)
    return start, goal, round((heading + math.pi) % (2.0 * math.pi) - math.pi, 3)


def _obstacle(rng, start, goal, disc: float, turns, rho: float, blocking: bool) -> tuple[list[float], float]:
    """One obstacle (centre, radius) whose circle grown by ``disc`` keeps clear of the circles
    of radius ``rho`` round the points ``turns`` and :data:`GOAL_ROOM` clear of the goal."""
    along = goal - start
    length = float(np.hypot(*along))
    unit, normal = along / length, np.array([-along[1], along[0]]) / length
    while True:  # a radius that fits between the endpoints, then a place
        radius = round(float(rng.uniform(*RADIUS)), 3)
        for _ in range(100):
            side = rng.uniform(-0.6, 0.6) * radius if blocking else rng.uniform(-LATERAL, LATERAL)
            center = np.round(start + rng.uniform(0.15, 0.85) * length * unit + side * normal, 3)
            if (min(np.hypot(*(center - o)) for o in turns) >= radius + disc + rho
                    and np.hypot(*(center - goal)) >= radius + disc + GOAL_ROOM):
                return [float(center[0]), float(center[1])], radius


def _initial_poses(rng, start, heading: float, offsets, circles, p) -> list[list[float]]:
    """Each robot's initial centre-of-mass pose near its slot, clear of obstacles and robots."""
    c, s = math.cos(heading), math.sin(heading)
    axle = start + offsets @ np.array([[c, s], [-s, c]])  # eq. 42 at the start
    slots = axle + p.com_offset * np.array([c, s])
    poses: list[list[float]] = []
    for slot in slots:
        for _ in range(1000):
            radius, angle = POSE_SCATTER * math.sqrt(rng.uniform(0.04, 1.0)), rng.uniform(-math.pi, math.pi)
            xy = np.round(slot + radius * np.array([math.cos(angle), math.sin(angle)]), 3)
            if _clear(xy, circles, poses, p.body_radius):
                break
        else:  # not expected: the slots themselves are clear by the planner's margin
            raise RuntimeError(f"no clear initial pose near the slot {slot.tolist()}")
        poses.append([float(xy[0]), float(xy[1]), round(heading + float(rng.uniform(-0.3, 0.3)), 3)])
    return poses


def _clear(xy, circles, poses, body: float) -> bool:
    far_from_obstacles = all(math.dist(xy, c) >= r + body + POSE_ROOM for c, r in circles)
    return far_from_obstacles and all(math.dist(xy, q[:2]) >= 2.0 * body + POSE_ROOM for q in poses)


def random_text(seed: int, robots: int, obstacles: int | None, moving: int | None = 0) -> str:
    """The TOML text of :func:`random_scenario`, with a header naming the command that writes it."""
    options = f"--seed {seed} --robots {robots}" + ("" if obstacles is None else f" --obstacles {obstacles}")
    options += "" if moving == 0 else " --moving" + ("" if moving is None else f" {moving}")
    header = f"# Random layout: formation scenario random {options}\n\n"
    return header + tomli_w.dumps(random_scenario(seed, robots, obstacles, moving))
