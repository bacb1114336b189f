"""Scenario files: load a TOML scenario into validated, frozen records.

A scenario file has these tables (every key is optional with the paper's value
as default, except the ``[[robots]]`` entries and ``[planner] start / goal``)::

    [simulation]     step_size, stop_time (omit: automatic), settle_time, stepping,
                     bounding_box_margin, max_fallback_time
    [robot]          every field of wmr.params.RobotParams (shared by all robots)
    [[robots]]       name, offset = [x, y], initial_pose = [x, y, phi]   (1 to 8)
    [planner]        start = [x, y, phi], goal = [x, y], every field of PlannerConfig
    [[obstacles]]    center = [x, y], radius                             (0 to 32)
                     moving: + velocity = [vx, vy], or waypoints = [[x, y], ...], speed, closed
                     (at most wmr.obstacles.MAX_MOVING; the record is wmr.obstacles.Obstacle)
    [[disturbances]] robot, start, stop, torque = [tauR, tauL]
    [noise]          position_std, heading_std, wheel_speed_std, seed
    [controller]     kind, horizon, formation_cost, margin_sigmas and every controller kind's
                     settings (controllers.registry.ControllerConfig)
    [estimator]      kind ("none" or "ekf") and the filter's noise model
                     (controllers.estimation.EKFSettings)

The ``[robot]``, ``[planner]``, ``[controller]`` and ``[estimator]`` tables are read from the
fields of their dataclasses, so fields added to those records later are
accepted without touching this module.  Every problem is reported as a
:class:`ScenarioError` whose message is one line,
``file: dotted.key: expected ..., got ...``, with 1-based indices
(``robots[2].initial_pose``).
"""
from __future__ import annotations

import dataclasses
import difflib
import functools
import json
import math
import re
import tomllib
import types
import typing
from dataclasses import dataclass
from os import PathLike
from pathlib import Path

from controllers.estimation import KINDS as ESTIMATOR_KINDS
from controllers.estimation import NONE, EKFSettings
from controllers.registry import ControllerConfig
from controllers.settings import setting
from wmr.config import (NON_NEGATIVE, POSITIVE, ConfigError, PlannerConfig, Range, check_positive, check_range,
                         check_vector, range_of, ranged)
from wmr.obstacles import MAX_MOVING, Obstacle
from wmr.params import RobotParams

#: most robots a scenario may hold (size of the planner FMU's offset arrays)
MAX_ROBOTS = 8
#: most obstacles a scenario may hold (size of the planner FMU's obstacle arrays)
MAX_OBSTACLES = 32
#: co-simulation stepping modes (docs/design.md, "Stepping")
STEPPING_MODES = ("jacobi", "gauss-seidel")
#: robot names become FMU instance names
ROBOT_NAME_PATTERN = r"[A-Za-z][A-Za-z0-9_]*"
#: largest noise seed (FMI 2 Integer is a signed 32-bit integer)
MAX_SEED = 2**31 - 1
#: smallest and largest communication step [s]: below 1 ms a run of the paper's length takes
#: more than 70 000 steps; above 1 s the controllers, which sample at the step, cannot act on
#: wheels that reach their speed limit in 0.3 s at the torque limit
MIN_STEP_SIZE, MAX_STEP_SIZE = 1e-3, 1.0
#: most communication steps a run may take (the master keeps one row per step in memory)
MAX_STEPS = 200_000
#: a time within this many steps of a grid point counts as on it (rounding of t / h)
GRID_TOLERANCE = 1e-9
#: smallest distance between the virtual centre's start and its goal [m] (the metrics' goal tolerance)
MIN_GOAL_DISTANCE = 0.05
#: most [[disturbances]] one robot may have (the Robot FMU's scheduled windows, fmus/robot_fmu.py)
MAX_DISTURBANCES_PER_ROBOT = 4
#: folder of the built-in scenarios; ``load_scenario("paper")`` reads ``paper.toml`` there
BUILTIN_DIR = Path(__file__).resolve().parent / "scenarios"

_NO_VALUE = object()
_BARE_KEY = re.compile(r"[A-Za-z0-9_-]+")
_TOML_LOCATION = re.compile(r"^(?P<message>.*) \(at (?P<where>line \d+, column \d+|end of document)\)$", re.S)


# --------------------------------------------------------------------------- errors
class ScenarioError(ValueError):
    """A scenario file is unreadable or holds an invalid value.

    Parameters
    ----------
    file : str
        The scenario file (or the ``source`` given to :func:`scenario_from_dict`).
    key : str
        Dotted key of the offending value, e.g. ``robots[2].initial_pose``;
        ``<file>`` when the file itself cannot be read, ``line L, column C``
        for a TOML syntax error.
    expected : str
        What a valid value looks like.
    got : object, optional
        The offending value; left out of the message when not given.

    Notes
    -----
    ``str(e)`` is ``f"{file}: {key}: expected {expected}"`` followed by
    ``f", got {got!r}"`` when a value is given; control characters are
    escaped so that the message is always one line.
    """

    def __init__(self, file: str, key: str, expected: str, got: object = _NO_VALUE):
        self.file = str(file)
        self.key = str(key)
        self.expected = str(expected)
        self.has_value = got is not _NO_VALUE
        self.got = got if self.has_value else None
        message = f"{self.file}: {self.key}: expected {self.expected}"
        if self.has_value:
            message += f", got {got!r}"
        super().__init__(_one_line(message))

    def __reduce__(self):
        extra = (self.got,) if self.has_value else ()
        return (type(self), (self.file, self.key, self.expected) + extra)


def grid_problem(t: float, h: float, start: float = 0.0) -> str | None:
    """None when ``t - start`` [s] is a whole number of communication steps ``h`` [s] (up to
    :data:`GRID_TOLERANCE` steps), else what was expected, with the nearest grid times
    (a stop time off the grid is refused, never rounded: docs/robustness.md)."""
    steps = (t - start) / h
    if abs(steps - round(steps)) <= GRID_TOLERANCE:
        return None
    below, above = (start + k * h for k in (math.floor(steps), math.ceil(steps)))
    nearest = f"{above:.10g} s" if below <= start else f"{below:.10g} s or {above:.10g} s"
    return f"a whole number of steps of {h:g} s (nearest: {nearest})"


def _one_line(text: str) -> str:
    """Escape every character that could break ``text`` over several lines."""
    return "".join(c if c.isprintable() else c.encode("unicode_escape").decode("ascii") for c in text)


def _key_part(name: object) -> str:
    """Render one key of a dotted path, quoting it as TOML does when it is not a bare key."""
    name = str(name)
    return name if _BARE_KEY.fullmatch(name) else json.dumps(name)


def _reraise(error: ConfigError, file: str, prefix: str) -> ScenarioError:
    """Turn a record's :class:`ConfigError` into a :class:`ScenarioError` under ``prefix``."""
    return ScenarioError(file, f"{prefix}.{error.key}", error.expected, error.got)


# --------------------------------------------------------------------------- records
@dataclass(frozen=True)
class SimulationConfig:
    """The ``[simulation]`` table.

    Attributes
    ----------
    step_size : float
        Communication step Ts [s] (not in the paper; chosen), from
        :data:`MIN_STEP_SIZE` to :data:`MAX_STEP_SIZE`.
    stop_time : float or None
        End of the simulation [s]; ``None`` lets the orchestrator compute it
        from the planned path (arrival time + ``settle_time``).  At least one
        step and at most :data:`MAX_STEPS` steps.
    settle_time : float
        Time simulated after the virtual centre arrives when ``stop_time`` is automatic [s].
    stepping : str
        ``"jacobi"`` or ``"gauss-seidel"`` (docs/design.md, "Stepping").
    bounding_box_margin : float
        Sanity guard [m]: the run stops (not completed) when a robot's centre of
        mass leaves the box around the obstacles, the robots' initial positions
        and the virtual centre's start and goal, grown by this margin on every
        side (:func:`bounding_box`).
    max_fallback_time : float
        Sanity guard [s]: the run stops (not completed) when a controller's
        solver has failed (``status`` 2, fallback) at every sample for longer
        than this.
    """

    step_size: float = ranged(0.05, Range(MIN_STEP_SIZE, MAX_STEP_SIZE))
    stop_time: float | None = ranged(None, Range(rule=f">= step_size, at most {MAX_STEPS} steps"))
    settle_time: float = ranged(5.0, NON_NEGATIVE)
    stepping: str = ranged("jacobi", Range(rule=", ".join(STEPPING_MODES)))
    bounding_box_margin: float = ranged(50.0, POSITIVE)
    max_fallback_time: float = ranged(1.0, POSITIVE)

    def __post_init__(self) -> None:
        check_positive("step_size", self.step_size)
        steps = range_of(self, "step_size")
        if self.stop_time is not None and (not _is_number(self.stop_time) or not math.isfinite(self.stop_time)
                                           or self.stop_time < self.step_size):
            raise ConfigError("stop_time", f"a time >= step_size ({self.step_size:g} s), or no key for automatic",
                              self.stop_time)
        if not steps.contains(self.step_size):
            raise ConfigError("step_size", f"a step from {steps.low:g} s to {steps.high:g} s", self.step_size)
        budget = MAX_STEPS * self.step_size
        if self.stop_time is not None:
            if self.stop_time > budget:
                raise ConfigError("stop_time", f"a time of at most {MAX_STEPS} steps of {self.step_size:g} s "
                                               f"({budget:g} s)", self.stop_time)
            off_grid = grid_problem(self.stop_time, self.step_size)
            if off_grid:
                raise ConfigError("stop_time", off_grid, self.stop_time)
            object.__setattr__(self, "stop_time", float(self.stop_time))
        check_range(self, "settle_time")
        if self.settle_time > budget:
            raise ConfigError("settle_time", f"a time of at most {MAX_STEPS} steps of {self.step_size:g} s "
                                             f"({budget:g} s)", self.settle_time)
        if self.stepping not in STEPPING_MODES:
            raise ConfigError("stepping", _one_of(STEPPING_MODES), self.stepping)
        check_range(self, "bounding_box_margin")
        check_range(self, "max_fallback_time")
        for name in ("step_size", "settle_time", "bounding_box_margin", "max_fallback_time"):
            object.__setattr__(self, name, float(getattr(self, name)))


@dataclass(frozen=True)
class RobotSpec:
    """One ``[[robots]]`` entry.

    Attributes
    ----------
    name : str
        FMU instance name, matching ``[A-Za-z][A-Za-z0-9_]*``.
    offset : tuple of float
        Place ``(x_i, y_i)`` of the robot in the virtual structure [m] (Table 2).
    initial_pose : tuple of float
        Initial ``(x, y, phi)`` of the robot's centre of mass C [m, m, rad].
    """

    name: str = ranged(rng=Range(rule=f"matches {ROBOT_NAME_PATTERN}"))
    offset: tuple[float, float] = ranged(rng=Range(rule="slots 2 body_radius + planner.margin apart"))
    initial_pose: tuple[float, float, float] = ranged(rng=Range(rule="clear of the obstacles and the other robots"))

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not re.fullmatch(ROBOT_NAME_PATTERN, self.name):
            raise ConfigError("name", f"a name matching {ROBOT_NAME_PATTERN} (it becomes an FMU instance name)",
                              self.name)
        _set_vector(self, "offset", 2)
        _set_vector(self, "initial_pose", 3)


@dataclass(frozen=True)
class Disturbance:
    """One ``[[disturbances]]`` entry: a torque added to one robot's wheels.

    Attributes
    ----------
    robot : str
        Name of the disturbed robot.
    start, stop : float
        The torque acts for ``start <= t < stop`` [s].
    torque : tuple of float
        Added ``(tauR, tauL)`` [N.m].
    """

    robot: str = ranged(rng=Range(rule="a robot's name"))
    start: float = ranged(rng=NON_NEGATIVE)
    stop: float = ranged(rng=Range(rule="> start"))
    torque: tuple[float, float] = ranged(rng=Range())

    def __post_init__(self) -> None:
        if not isinstance(self.robot, str) or not self.robot:
            raise ConfigError("robot", "the name of a robot", self.robot)
        check_range(self, "start")
        if not _is_number(self.stop) or not math.isfinite(self.stop) or self.stop <= self.start:
            raise ConfigError("stop", f"a time > start ({self.start:g} s)", self.stop)
        _set_vector(self, "torque", 2)
        object.__setattr__(self, "start", float(self.start))
        object.__setattr__(self, "stop", float(self.stop))


@dataclass(frozen=True)
class NoiseConfig:
    """The ``[noise]`` table: seeded Gaussian measurement noise of the robot FMUs.

    Attributes
    ----------
    position_std : float
        Standard deviation on measured x and y [m].
    heading_std : float
        Standard deviation on measured phi [rad].
    wheel_speed_std : float
        Standard deviation on measured wheel speeds [rad/s].
    seed : int
        Seed of the noise generators, 0 to 2**31 - 1.
    """

    position_std: float = ranged(0.0, NON_NEGATIVE)
    heading_std: float = ranged(0.0, NON_NEGATIVE)
    wheel_speed_std: float = ranged(0.0, NON_NEGATIVE)
    seed: int = ranged(0, Range(0, MAX_SEED))

    def __post_init__(self) -> None:
        for name in ("position_std", "heading_std", "wheel_speed_std"):
            check_range(self, name)
            object.__setattr__(self, name, float(getattr(self, name)))
        seeds = range_of(self, "seed")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or not seeds.contains(self.seed):
            raise ConfigError("seed", f"an integer from {int(seeds.low)} to {int(seeds.high)}", self.seed)


@dataclass(frozen=True)
class EstimatorConfig(EKFSettings):
    """The ``[estimator]`` table: which state estimator stands between each robot's measured
    outputs and its controller, and its noise model.

    Attributes
    ----------
    kind : str
        ``"none"`` (the default: the controllers read the measurements, as in the paper) or
        ``"ekf"`` (an extended Kalman filter per robot, :mod:`controllers.estimation`; the
        controllers read its estimate and keep their wheel-speed limit ``margin_sigmas``
        of its standard deviations inside, ``[controller] margin_sigmas``).
    position_std, heading_std, wheel_speed_std, torque_std : float
        The filter's noise model (:class:`controllers.estimation.EKFSettings`) [m, rad,
        rad/s, N.m]; not used with ``kind = "none"``.
    """

    kind: str = setting(NONE, None, "State estimator between each robot's measurements and its controller")

    def __post_init__(self) -> None:
        if self.kind not in ESTIMATOR_KINDS:
            raise ConfigError("kind", _one_of(ESTIMATOR_KINDS), self.kind)
        super().__post_init__()

    def settings(self) -> EKFSettings:
        """The filter's settings (the fields of :class:`controllers.estimation.EKFSettings`)."""
        return EKFSettings(**{f.name: getattr(self, f.name) for f in dataclasses.fields(EKFSettings)})


@dataclass(frozen=True)
class Scenario:
    """A complete, validated scenario.

    Construction checks what involves several tables: the number of robots
    and obstacles, unique robot names, disturbances naming known robots, what
    the controller kind cannot do with its settings (``fl`` with a singular
    decoupling matrix, an MPC without position weight, more Laguerre functions
    than horizon samples, ``nmpc`` without torque weight), the clearance of the
    initial poses, slots whose bodies would overlap, and the planner's start
    and goal.
    Problems raise :class:`ScenarioError` naming ``source``.
    """

    simulation: SimulationConfig
    robot: RobotParams
    robots: tuple[RobotSpec, ...]
    planner: PlannerConfig
    obstacles: tuple[Obstacle, ...]
    disturbances: tuple[Disturbance, ...]
    noise: NoiseConfig
    controller: ControllerConfig
    estimator: EstimatorConfig
    source: str

    def __post_init__(self) -> None:
        for name in ("robots", "obstacles", "disturbances"):
            object.__setattr__(self, name, tuple(getattr(self, name)))
        _check_counts(self)
        _check_names(self)
        _check_disturbances(self)
        _check_controller(self)
        _check_obstacle_clearance(self)
        _check_robot_clearance(self)
        _check_slots(self)
        _check_planner_points(self)

    def planner_arguments(self) -> tuple:
        """``(cfg, centers (K, 2), radii (K,), offsets (N, 2), robot)``: the arguments of
        :func:`wmr.planner.plan` and ``plan_cached`` for this scenario, with its fixed obstacles
        (:meth:`fixed_obstacles`; the moving ones are the online planner's)."""
        import numpy as np

        fixed = [o for _, o in self.fixed_obstacles()]
        centers = np.array([o.center for o in fixed], float).reshape(-1, 2)
        radii = np.array([o.radius for o in fixed], float)
        offsets = np.array([r.offset for r in self.robots], float)
        return self.planner, centers, radii, offsets, self.robot

    def fixed_obstacles(self) -> tuple[tuple[int, Obstacle], ...]:
        """``(k, obstacle)`` of every fixed obstacle, k its 0-based place in :attr:`obstacles`."""
        return tuple((k, o) for k, o in enumerate(self.obstacles) if not o.moving)

    def moving_obstacles(self) -> tuple[tuple[int, Obstacle], ...]:
        """``(k, obstacle)`` of every moving obstacle, k its 0-based place in :attr:`obstacles`; each is an
        Obstacle FMU instance, :func:`obstacle_instance`."""
        return tuple((k, o) for k, o in enumerate(self.obstacles) if o.moving)

    def with_overrides(self, *, controller_kind: str | None = None, formation_cost: bool | None = None,
                       stop_time: float | None = None, step_size: float | None = None) -> Scenario:
        """Return a copy with some settings replaced (``None`` keeps the scenario's value).

        Parameters
        ----------
        controller_kind : str, optional
            Replaces ``controller.kind``.
        formation_cost : bool, optional
            Replaces ``controller.formation_cost``.
        stop_time : float, optional
            Replaces ``simulation.stop_time`` [s].
        step_size : float, optional
            Replaces ``simulation.step_size`` [s].

        Returns
        -------
        Scenario
            The new scenario, validated again.

        Raises
        ------
        ScenarioError
            If an override is invalid, e.g. ``controller.kind`` or a
            ``simulation.stop_time`` shorter than the step.
        """
        controller = _replace(self.controller, "controller", self.source,
                              kind=controller_kind, formation_cost=formation_cost)
        simulation = _replace(self.simulation, "simulation", self.source, stop_time=stop_time, step_size=step_size)
        return dataclasses.replace(self, controller=controller, simulation=simulation)


def obstacle_instance(k: int) -> str:
    """The FMU instance name of obstacle ``k`` (0-based place in ``[[obstacles]]``): ``obstacle<k+1>``."""
    return f"obstacle{k + 1}"


def formation_radius(s: Scenario) -> float:
    """Radius of the formation, eq. 55: the largest distance of a robot from the virtual centre.

    Parameters
    ----------
    s : Scenario

    Returns
    -------
    float
        ``max_i |(x_i, y_i)|`` over the robots' offsets [m].
    """
    return max(math.hypot(*spec.offset) for spec in s.robots)


def bounding_box(s: Scenario) -> tuple[float, float, float, float]:
    """The sanity guard's box: where every robot's centre of mass must stay.

    Parameters
    ----------
    s : Scenario

    Returns
    -------
    tuple of float
        ``(x_min, x_max, y_min, y_max)`` [m]: the smallest box holding every
        obstacle disc, every robot's initial position and the virtual centre's
        start and goal, grown by the formation radius plus
        ``s.simulation.bounding_box_margin`` on every side.
    """
    xs = [s.planner.start[0], s.planner.goal[0]] + [r.initial_pose[0] for r in s.robots]
    ys = [s.planner.start[1], s.planner.goal[1]] + [r.initial_pose[1] for r in s.robots]
    for o in s.obstacles:
        xs += [o.center[0] - o.radius, o.center[0] + o.radius]
        ys += [o.center[1] - o.radius, o.center[1] + o.radius]
    grow = formation_radius(s) + s.simulation.bounding_box_margin
    return min(xs) - grow, max(xs) + grow, min(ys) - grow, max(ys) + grow


def _replace(record, prefix: str, file: str, **changes):
    """``dataclasses.replace`` for the given non-None changes, reporting errors as ScenarioError."""
    changes = {name: value for name, value in changes.items() if value is not None}
    try:
        return dataclasses.replace(record, **changes)
    except ConfigError as error:
        raise _reraise(error, file, prefix) from error


# --------------------------------------------------------------------------- small checks
def _is_number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _one_of(options) -> str:
    return "one of " + ", ".join(repr(o) for o in options)


def _set_vector(record, name: str, n: int) -> None:
    """Check that ``record.name`` holds ``n`` finite numbers and store it as a tuple of floats."""
    value = getattr(record, name)
    check_vector(name, value, n)
    object.__setattr__(record, name, tuple(float(v) for v in value))


def _check_counts(s: Scenario) -> None:
    if not 1 <= len(s.robots) <= MAX_ROBOTS:
        raise ScenarioError(s.source, "robots", f"1 to {MAX_ROBOTS} [[robots]] tables", len(s.robots))
    if len(s.obstacles) > MAX_OBSTACLES:
        raise ScenarioError(s.source, "obstacles", f"at most {MAX_OBSTACLES} [[obstacles]] tables", len(s.obstacles))
    moving = s.moving_obstacles()
    if len(moving) > MAX_MOVING:
        k = moving[MAX_MOVING][0]
        raise ScenarioError(s.source, f"obstacles[{k + 1}]", f"at most {MAX_MOVING} moving obstacles (with velocity or "
                            f"waypoints; the Planner FMU has inputs for {MAX_MOVING}), this is number {MAX_MOVING + 1}")


def _check_names(s: Scenario) -> None:
    seen: dict[str, int] = {}
    instances = {obstacle_instance(k): k for k, _ in s.moving_obstacles()}
    for i, spec in enumerate(s.robots, 1):
        if spec.name in seen:
            raise ScenarioError(s.source, f"robots[{i}].name",
                                f"a name not already used (robots[{seen[spec.name]}] is {spec.name!r})", spec.name)
        if spec.name in instances:
            raise ScenarioError(s.source, f"robots[{i}].name", f"a name other than {spec.name!r}, the FMU instance of "
                                f"the moving obstacles[{instances[spec.name] + 1}]", spec.name)
        seen[spec.name] = i


def _check_disturbances(s: Scenario) -> None:
    names = [spec.name for spec in s.robots]
    count = dict.fromkeys(names, 0)
    for i, disturbance in enumerate(s.disturbances, 1):
        if disturbance.robot not in names:
            raise ScenarioError(s.source, f"disturbances[{i}].robot", "the name of a robot: " + _one_of(names),
                                disturbance.robot)
        count[disturbance.robot] += 1
        if count[disturbance.robot] > MAX_DISTURBANCES_PER_ROBOT:
            raise ScenarioError(s.source, f"disturbances[{i}].robot", f"at most {MAX_DISTURBANCES_PER_ROBOT} "
                                f"[[disturbances]] per robot (this is number {count[disturbance.robot]} for "
                                f"{disturbance.robot!r})", disturbance.robot)


def _check_controller(s: Scenario) -> None:
    """The selected kind's rules on the robot (its settings' ``check_robot``), refused here as bad
    input naming ``robot.<key>`` instead of a failed run."""
    settings = s.controller.settings_for()
    if hasattr(settings, "check_robot"):
        try:
            settings.check_robot(s.robot)
        except ConfigError as error:
            raise _reraise(error, s.source, "robot") from error


def _check_obstacle_clearance(s: Scenario) -> None:
    """No robot's initial disc (radius body_radius) may intersect an obstacle."""
    for i, spec in enumerate(s.robots, 1):
        for k, obstacle in enumerate(s.obstacles, 1):
            clearance = obstacle.radius + s.robot.body_radius
            distance = math.dist(spec.initial_pose[:2], obstacle.center)
            if distance < clearance:
                raise ScenarioError(
                    s.source, f"robots[{i}].initial_pose",
                    f"a position at least {clearance:g} m (radius + body_radius) from the centre "
                    f"{_point(obstacle.center)} of obstacles[{k}] (it is {distance:.3g} m)", spec.initial_pose)


def _check_robot_clearance(s: Scenario) -> None:
    """No two robots' initial discs may overlap."""
    clearance = 2.0 * s.robot.body_radius
    for j, second in enumerate(s.robots, 1):
        for i, first in enumerate(s.robots[: j - 1], 1):
            distance = math.dist(first.initial_pose[:2], second.initial_pose[:2])
            if distance < clearance:
                raise ScenarioError(
                    s.source, f"robots[{j}].initial_pose",
                    f"a position at least {clearance:g} m (2 * body_radius) from robots[{i}] ({first.name}) "
                    f"at {_point(first.initial_pose)} (it is {distance:.3g} m)", second.initial_pose)


def _check_slots(s: Scenario) -> None:
    """No two slots of the formation may hold overlapping bodies: offsets at least
    2 * body_radius + planner.margin apart (the margin every reference keeps from an obstacle)."""
    clearance = 2.0 * s.robot.body_radius + s.planner.margin
    for j, second in enumerate(s.robots, 1):
        for i, first in enumerate(s.robots[: j - 1], 1):
            distance = math.dist(first.offset, second.offset)
            if distance < clearance:
                raise ScenarioError(
                    s.source, f"robots[{j}].offset",
                    f"a slot at least {clearance:g} m (2 * body_radius + planner.margin) from the slot "
                    f"{_point(first.offset)} of robots[{i}] ({first.name}): the two bodies would overlap in the "
                    f"formation (it is {distance:.3g} m)", second.offset)


def _check_planner_points(s: Scenario) -> None:
    """The virtual centre's start and goal must lie outside every obstacle, and apart."""
    distance = math.dist(s.planner.start[:2], s.planner.goal)
    if distance < MIN_GOAL_DISTANCE:
        raise ScenarioError(s.source, "planner.goal", f"a goal at least {MIN_GOAL_DISTANCE:g} m from the start "
                                                      f"{_point(s.planner.start)} (it is {distance:.3g} m)",
                            s.planner.goal)
    for name in ("start", "goal"):
        point = getattr(s.planner, name)
        for k, obstacle in enumerate(s.obstacles, 1):
            if math.dist(point[:2], obstacle.center) < obstacle.radius:
                raise ScenarioError(
                    s.source, f"planner.{name}",
                    f"a point outside obstacles[{k}] (centre {_point(obstacle.center)}, radius {obstacle.radius:g} m)",
                    point)
    for k, obstacle in s.moving_obstacles():
        end = obstacle.final_position()
        if end is not None and math.dist(s.planner.goal, end) < obstacle.radius:
            raise ScenarioError(
                s.source, f"obstacles[{k + 1}].waypoints",
                f"a last waypoint at least radius {obstacle.radius:g} m from the goal {_point(s.planner.goal)} (an open "
                f"path stops there: the obstacle would sit on the goal; it is {math.dist(s.planner.goal, end):.3g} m)",
                [list(w) for w in obstacle.waypoints])


def _point(values) -> str:
    return "(" + ", ".join(f"{v:g}" for v in values[:2]) + ")"


# --------------------------------------------------------------------------- field-driven parsing
@dataclass(frozen=True)
class _Kind:
    """The TOML type a dataclass field accepts: ``float``, ``int``, ``bool``, ``str`` or ``vector``."""

    name: str
    length: int = 0

    def describe(self) -> str:
        return {
            "float": "a number",
            "int": "an integer",
            "bool": "true or false",
            "str": "a string",
            "vector": f"a list of {self.length} numbers",
            "points": f"a list of points, each a list of {self.length} numbers",
        }[self.name]


def _field_default(f: dataclasses.Field):
    return f.default if f.default is not dataclasses.MISSING else None


def _field_type(cls, f: dataclasses.Field):
    """The field's annotation with ``X | None`` reduced to ``X``; the default's type if unresolvable."""
    try:
        hint = typing.get_type_hints(cls)[f.name]
    except Exception:  # an annotation that cannot be evaluated: fall back on the default
        return type(_field_default(f))
    if typing.get_origin(hint) in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(hint) if a is not type(None)]
        hint = args[0] if len(args) == 1 else hint
    return hint


def _kind_of(cls, f: dataclasses.Field) -> _Kind:
    """Decide from a field's type and default which TOML values it accepts."""
    hint = _field_type(cls, f)
    if hint is tuple or typing.get_origin(hint) is tuple:
        args = typing.get_args(hint)
        default = _field_default(f)
        if len(args) == 2 and args[1] is Ellipsis and typing.get_origin(args[0]) is tuple:
            return _Kind("points", len(typing.get_args(args[0])))
        if args and Ellipsis not in args:
            return _Kind("vector", len(args))
        if isinstance(default, tuple):
            return _Kind("vector", len(default))
    for simple in (bool, int, float, str):
        if hint is simple:
            return _Kind(simple.__name__)
    raise TypeError(f"{cls.__name__}.{f.name}: field type {hint!r} cannot be read from a scenario file")


def table_fields(cls) -> tuple[dataclasses.Field, ...]:
    """The keys of the table read into the record class ``cls``: its init fields, or for
    :class:`~controllers.registry.ControllerConfig` its ``table_fields()`` (kind, the common
    keys and every controller kind's settings)."""
    if hasattr(cls, "table_fields"):
        return cls.table_fields()
    return tuple(f for f in dataclasses.fields(cls) if f.init)


def _field_kinds(cls) -> dict[str, tuple[_Kind, bool]]:
    """Map every key of ``cls``'s table to (its kind, whether the key is required)."""
    return _cached_field_kinds(cls, table_fields(cls))


@functools.cache
def _cached_field_kinds(cls, fields_: tuple) -> dict[str, tuple[_Kind, bool]]:
    kinds = {}
    for f in fields_:
        if f.init:
            required = f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING
            kinds[f.name] = (_kind_of(cls, f), required)
    return kinds


def _convert(kind: _Kind, value, file: str, key: str):
    """Check ``value`` against ``kind`` and return it in the record's type (ints become floats)."""
    if kind.name == "float":
        return _finite_float(value, file, key, kind.describe())
    if kind.name == "vector":
        return _vector(value, kind.length, file, key)
    if kind.name == "points":
        if not isinstance(value, (list, tuple)) or not value:
            raise ScenarioError(file, key, kind.describe(), value)
        return tuple(_vector(v, kind.length, file, f"{key}[{i}]") for i, v in enumerate(value, 1))
    expected_type = {"int": int, "bool": bool, "str": str}[kind.name]
    if not isinstance(value, expected_type) or (expected_type is int and isinstance(value, bool)):
        raise ScenarioError(file, key, kind.describe(), value)
    return value


def _finite_float(value, file: str, key: str, expected: str) -> float:
    if not _is_number(value):
        raise ScenarioError(file, key, expected, value)
    try:
        number = float(value)
    except OverflowError:
        number = math.inf
    if not math.isfinite(number):
        raise ScenarioError(file, key, "a finite number", value)
    return number


def _vector(value, n: int, file: str, key: str) -> tuple[float, ...]:
    if not isinstance(value, (list, tuple)) or len(value) != n or not all(_is_number(v) for v in value):
        raise ScenarioError(file, key, f"a list of {n} numbers", value)
    try:
        numbers = tuple(float(v) for v in value)
    except OverflowError:
        numbers = (math.inf,)
    if not all(math.isfinite(v) for v in numbers):
        raise ScenarioError(file, key, f"a list of {n} finite numbers", value)
    return numbers


def _parse_table(table, cls, prefix: str, file: str, required: tuple[str, ...] = ()):
    """Read one TOML table into the dataclass ``cls``, field by field.

    Parameters
    ----------
    table : object
        The TOML value; must be a table (dict).
    cls : type
        A frozen dataclass that validates itself and raises ConfigError.
    prefix : str
        Dotted key of the table, e.g. ``planner`` or ``robots[2]``.
    file : str
        File name for error messages.
    required : tuple of str
        Keys required on top of the fields without default.
    """
    if isinstance(table, list) and prefix in _TABLE_RECORDS:
        raise ScenarioError(file, prefix, f"one table: write [{prefix}], not [[{prefix}]]")
    if not isinstance(table, dict):
        raise ScenarioError(file, prefix, "a table", table)
    kinds = _field_kinds(cls)
    for name in table:
        if name not in kinds:
            raise _unknown_key(file, prefix, name, tuple(kinds))
    values = {}
    for name, (kind, needed) in kinds.items():
        if name in table:
            values[name] = _convert(kind, table[name], file, f"{prefix}.{name}")
        elif needed or name in required:
            raise ScenarioError(file, f"{prefix}.{name}", f"{kind.describe()} (required key missing)")
    try:
        return cls.from_values(**values) if hasattr(cls, "from_values") else cls(**values)
    except ConfigError as error:
        raise _reraise(error, file, prefix) from error


def _parse_array(data: dict, name: str, cls, file: str) -> tuple:
    """Read the array of tables ``[[name]]`` (absent = empty) into a tuple of ``cls``."""
    items = data.get(name, [])
    if isinstance(items, dict):
        raise ScenarioError(file, name, f"an array of tables: write [[{name}]], not [{name}]")
    if not isinstance(items, list):
        raise ScenarioError(file, name, f"an array of tables [[{name}]]", items)
    return tuple(_parse_table(item, cls, f"{name}[{i}]", file) for i, item in enumerate(items, 1))


def _unknown_key(file: str, prefix: str, name, allowed: tuple[str, ...], listing: str = "") -> ScenarioError:
    """Error for a key not in ``allowed``: list the allowed keys, suggest a close one or the right table."""
    expected = listing or "one of the keys " + ", ".join(allowed)
    close = difflib.get_close_matches(str(name), allowed, n=1)
    home = [table for table, cls in _TABLE_RECORDS.items() if str(name) in _field_kinds(cls) and table != prefix]
    if close:
        expected += f" (did you mean {close[0]!r}?)"
    elif home:
        expected += f" ({_key_part(name)} belongs in {_table_label(home[0])})"
    key = f"{prefix}.{_key_part(name)}" if prefix else _key_part(name)
    return ScenarioError(file, key, expected)


def _table_label(name: str) -> str:
    return f"[[{name}]]" if name in _ARRAYS else f"[{name}]"


#: the tables of a scenario file and the record each is read into
_TABLE_RECORDS = {
    "simulation": SimulationConfig,
    "robot": RobotParams,
    "robots": RobotSpec,
    "planner": PlannerConfig,
    "obstacles": Obstacle,
    "disturbances": Disturbance,
    "noise": NoiseConfig,
    "controller": ControllerConfig,
    "estimator": EstimatorConfig,
}
_ARRAYS = ("robots", "obstacles", "disturbances")


def _check_top_level(data, file: str) -> None:
    if not isinstance(data, dict):
        raise ScenarioError(file, "<file>", "a TOML document (a table of tables)", data)
    for name in data:
        if name not in _TABLE_RECORDS:
            raise _unknown_table(file, name)
    if "planner" not in data:
        raise ScenarioError(file, "planner", "a [planner] table with start and goal (required table missing)")


def _unknown_table(file: str, name) -> ScenarioError:
    listing = "one of the tables " + ", ".join(_table_label(t) for t in _TABLE_RECORDS)
    return _unknown_key(file, "", name, tuple(_TABLE_RECORDS), listing)


# --------------------------------------------------------------------------- public loaders
def scenario_from_dict(data: dict, source: str) -> Scenario:
    """Build a :class:`Scenario` from the parsed TOML document ``data``.

    Parameters
    ----------
    data : dict
        The document as :func:`tomllib.load` returns it.
    source : str
        Where ``data`` comes from; names the file in error messages and is
        stored as :attr:`Scenario.source`.

    Returns
    -------
    Scenario

    Raises
    ------
    ScenarioError
        For the first unknown table or key, wrong type, non-finite number,
        out-of-range value or inconsistent combination found.
    """
    file = str(source)
    _check_top_level(data, file)
    return Scenario(
        simulation=_parse_table(data.get("simulation", {}), SimulationConfig, "simulation", file),
        robot=_parse_table(data.get("robot", {}), RobotParams, "robot", file),
        robots=_parse_array(data, "robots", RobotSpec, file),
        planner=_parse_table(data["planner"], PlannerConfig, "planner", file, required=("start", "goal")),
        obstacles=_parse_array(data, "obstacles", Obstacle, file),
        disturbances=_parse_array(data, "disturbances", Disturbance, file),
        noise=_parse_table(data.get("noise", {}), NoiseConfig, "noise", file),
        controller=_parse_table(data.get("controller", {}), ControllerConfig, "controller", file),
        estimator=_parse_table(data.get("estimator", {}), EstimatorConfig, "estimator", file),
        source=file,
    )


def builtin_scenarios() -> tuple[str, ...]:
    """Names of the built-in scenarios (the ``*.toml`` files in :data:`BUILTIN_DIR`)."""
    return tuple(sorted(p.stem for p in BUILTIN_DIR.glob("*.toml")))


def load_scenario(spec: str | PathLike) -> Scenario:
    """Load a scenario file.

    Parameters
    ----------
    spec : str or path-like
        The name of a built-in scenario (``"paper"``: the paper's Tables 1-4,
        ``orchestrator/scenarios/paper.toml``) or the path of a TOML file.

    Returns
    -------
    Scenario

    Raises
    ------
    ScenarioError
        If the file cannot be read (key ``<file>``), is not valid TOML (key
        ``line L, column C``) or holds an invalid scenario.
    """
    return read_scenario(spec)[0]


def read_scenario(spec: str | PathLike) -> tuple[Scenario, str]:
    """:func:`load_scenario` and the file's text, read once (a pipe such as ``<(cat s.toml)``
    can be read only once)."""
    path = _resolve(spec)
    text = _read_text(path)
    return scenario_from_dict(parse_toml(text, str(path)), str(path)), text


def _resolve(spec: str | PathLike) -> Path:
    if isinstance(spec, str) and spec in builtin_scenarios():
        return BUILTIN_DIR / f"{spec}.toml"
    return Path(spec)


def _read_text(path: Path) -> str:
    """Read ``path`` as UTF-8, reporting every failure as a one-line ScenarioError."""
    file = str(path)
    try:
        raw = path.read_bytes()
    except OSError as error:
        builtins = ", ".join(builtin_scenarios()) or "none"
        raise ScenarioError(file, "<file>", f"a readable scenario file or a built-in scenario name "
                                            f"({builtins}); {error.strerror or error}") from error
    try:
        return raw.decode("utf-8")
    except UnicodeDecodeError as error:
        raise ScenarioError(file, "<file>", f"UTF-8 text (invalid byte at offset {error.start})") from error


def parse_toml(text: str, file: str) -> dict:
    """Parse TOML ``text`` (a leading UTF-8 byte-order mark is ignored), reporting every
    failure as a one-line ScenarioError naming ``file`` and the line and column."""
    try:
        return tomllib.loads(text.removeprefix("\ufeff"))
    except tomllib.TOMLDecodeError as error:
        key, message = _toml_location(error)
        raise ScenarioError(file, key, f"valid TOML ({message})") from error
    except RecursionError:
        raise ScenarioError(file, "<file>", "valid TOML of a sensible depth (arrays or inline tables are "
                                            "nested too deeply to parse)") from None


def _toml_location(error: tomllib.TOMLDecodeError) -> tuple[str, str]:
    """Split tomllib's ``"message (at line L, column C)"`` into (location, message)."""
    match = _TOML_LOCATION.match(str(error))
    if match is None:
        return "<file>", str(error)
    return match["where"], match["message"]


def scenario_label(s: Scenario) -> str:
    """Short name of a scenario for titles: the built-in name, or the file as given."""
    src = Path(s.source)
    try:
        if src.resolve().parent == BUILTIN_DIR:
            return src.stem
    except OSError:
        pass
    return s.source


# --------------------------------------------------------------------------- writing
def _toml_value(value) -> str:
    """One TOML value: bool, int, float (repr: reads back to the same double), str, or a list of them."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (int, float)):
        return repr(value)
    if isinstance(value, str):
        return json.dumps(value)
    if isinstance(value, (tuple, list)):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    raise TypeError(f"cannot write {value!r} to TOML")


def _toml_table(header: str, values: dict) -> list[str]:
    return [header] + [f"{_key_part(k)} = {_toml_value(v)}" for k, v in values.items() if v is not None] + [""]


def _record_values(record) -> dict:
    return {f.name: getattr(record, f.name) for f in table_fields(type(record)) if f.init}


def scenario_to_toml(s: Scenario) -> str:
    """The scenario as a complete TOML scenario file: every table and key with the value in force.

    :func:`scenario_from_dict` of the text gives back an equal scenario (``source`` aside):
    ``formation run`` writes it into the run folder (``scenario.toml``), so that what a run
    was is known without its original file.

    Parameters
    ----------
    s : Scenario

    Returns
    -------
    str
    """
    c = s.controller
    lines = [f"# The scenario of this run, every key with its value (from {s.source})", ""]
    lines += _toml_table("[simulation]", _record_values(s.simulation))
    lines += _toml_table("[robot]", _record_values(s.robot))
    for r in s.robots:
        lines += _toml_table("[[robots]]", _record_values(r))
    lines += _toml_table("[planner]", {f.name: getattr(s.planner, f.name) for f in dataclasses.fields(s.planner)})
    for o in s.obstacles:
        values = _record_values(o)
        if o.waypoints is None:
            del values["closed"]  # a key of waypoint paths only
        lines += _toml_table("[[obstacles]]", values)
    for d in s.disturbances:
        lines += _toml_table("[[disturbances]]", _record_values(d))
    lines += _toml_table("[noise]", _record_values(s.noise))
    lines += _toml_table("[controller]", {"kind": c.kind, "horizon": c.horizon, "formation_cost": c.formation_cost,
                                          "margin_sigmas": c.margin_sigmas, **dict(c.tuning)})
    lines += _toml_table("[estimator]", {"kind": s.estimator.kind, **_record_values(s.estimator.settings())})
    return "\n".join(lines)
