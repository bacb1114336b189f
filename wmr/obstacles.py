"""Obstacles and their motion: fixed, constant velocity, or along waypoints at a constant speed.

One :class:`Obstacle` record is the scenario file's ``[[obstacles]]`` entry and the motion the
Obstacle FMU (``fmus/obstacle_fmu.py``) outputs; :func:`predict` is what the planner
(:mod:`wmr.replan`) expects of an obstacle from its current position and velocity.  Motion kinds
(:attr:`Obstacle.kind`):

``fixed``
    ``center`` for ever (Table 3; these stay parameters of the Planner, as before);
``velocity``
    ``p(t) = center + velocity t``;
``waypoints``
    from ``center`` through ``waypoints`` in order at the constant ``speed``, along straight
    segments.  A ``closed`` path goes back to ``center`` and round again for ever; an open path
    stops at its last waypoint and stays there (velocity 0 from then on): an obstacle that
    vanished, or drove on beyond its last point, would surprise the user who wrote the points.
    At a waypoint the velocity turns at once (an obstacle is no robot: its speed stays, its
    direction jumps; the position is continuous).

Times are seconds from the start of the run (t = 0: the obstacle is at ``center``), positions in
metres.  Numbers only (NumPy); the FMI names of an obstacle's state, which the Obstacle FMU
outputs and the Planner FMU takes as inputs, are declared here too (:data:`STATE_SIGNALS`,
:data:`MAX_MOVING`), since every layer needs them.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .config import POSITIVE, ConfigError, Range, check_range, check_vector, ranged

#: most moving obstacles a scenario may hold: the Planner FMU's obstacle-state inputs
MAX_MOVING = 8
#: most waypoints of one obstacle: the Obstacle FMU's waypoint parameters
MAX_WAYPOINTS = 16
#: shortest segment of a waypoint path [m] (two equal consecutive points have no direction)
MIN_SEGMENT = 1e-3
#: an obstacle's state as the Obstacle FMU outputs it and the Planner takes it: (name, unit, meaning)
STATE_SIGNALS = (("x", "m", "centre x"), ("y", "m", "centre y"), ("vx", "m/s", "velocity x"),
                 ("vy", "m/s", "velocity y"), ("r", "m", "radius"))
#: the motion kinds (:attr:`Obstacle.kind`)
KINDS = ("fixed", "velocity", "waypoints")


def planner_port(k: int, signal: str) -> str:
    """The Planner FMU's input carrying ``signal`` (a name of :data:`STATE_SIGNALS`) of moving obstacle
    ``k`` (0-based among the moving ones): ``moving<k+1>_<signal>``."""
    return f"moving{k + 1}_{signal}"


@dataclass(frozen=True)
class Obstacle:
    """One ``[[obstacles]]`` entry: a disc, fixed (Table 3) or moving.

    Attributes
    ----------
    center : tuple of float
        Centre ``(x, y)`` [m], for a moving obstacle at t = 0.
    radius : float
        Radius [m], > 0.
    velocity : tuple of float or None
        Constant velocity ``(vx, vy)`` [m/s], not zero; leave out for a fixed obstacle.
    waypoints : tuple of tuple of float or None
        Points [m] the obstacle drives through from ``center`` at ``speed``, written
        ``[[x, y], ...]``: 1 to 16, consecutive points at least 1 mm apart; not with ``velocity``.
    speed : float or None
        Speed along the waypoints [m/s], > 0; required with ``waypoints``, only with them.
    closed : bool
        With ``waypoints``: after the last point drive back to ``center`` and round again; false
        (default): stop at the last point.
    """

    center: tuple[float, float]
    radius: float = ranged(rng=POSITIVE)
    velocity: tuple[float, float] | None = ranged(None, Range(rule="not [0, 0]; not with waypoints"), "none (fixed)")
    waypoints: tuple[tuple[float, float], ...] | None = ranged(
        None, Range(rule=f"1 to {MAX_WAYPOINTS} points, consecutive ones apart"), "none")
    speed: float | None = ranged(None, Range(0.0, low_open=True, rule="> 0; with waypoints only"), "none")
    closed: bool = False

    def __post_init__(self) -> None:
        check_vector("center", self.center, 2)
        object.__setattr__(self, "center", tuple(float(v) for v in self.center))
        check_range(self, "radius")
        object.__setattr__(self, "radius", float(self.radius))
        self._check_velocity()
        self._check_waypoints()

    def _check_velocity(self) -> None:
        if self.velocity is None:
            return
        check_vector("velocity", self.velocity, 2)
        if self.waypoints is not None:
            raise ConfigError("velocity", "no velocity with waypoints (an obstacle moves with a constant velocity "
                                          "or along waypoints at a speed, not both)", list(self.velocity))
        if self.velocity[0] == 0 and self.velocity[1] == 0:
            raise ConfigError("velocity", "a non-zero velocity (leave the key out for a fixed obstacle)",
                              list(self.velocity))
        object.__setattr__(self, "velocity", tuple(float(v) for v in self.velocity))

    def _check_waypoints(self) -> None:
        if self.waypoints is None:
            for name, unset in (("speed", self.speed is None), ("closed", not self.closed)):
                if not unset:
                    raise ConfigError(name, f"no {name} without waypoints (velocity = [vx, vy] gives a "
                                            "constant-velocity motion)", getattr(self, name))
            return
        points = self.waypoints
        if not isinstance(points, (list, tuple)) or not 1 <= len(points) <= MAX_WAYPOINTS:
            raise ConfigError("waypoints", f"a list of 1 to {MAX_WAYPOINTS} points [x, y]", points)
        for k, point in enumerate(points, 1):
            check_vector(f"waypoints[{k}]", point, 2)
        points = tuple(tuple(float(v) for v in point) for point in points)
        loop = (self.center,) + points + ((self.center,) if self.closed else ())
        for k, (a, b) in enumerate(zip(loop[:-1], loop[1:]), 1):
            if math.dist(a, b) >= MIN_SEGMENT:
                continue
            if k > len(points):  # the closing segment
                raise ConfigError("closed", f"a last waypoint at least {MIN_SEGMENT:g} m from the centre (a closed "
                                            "path drives back to it), or closed = false", self.closed)
            before = "the centre" if k == 1 else f"waypoints[{k - 1}]"
            raise ConfigError(f"waypoints[{k}]", f"a point at least {MIN_SEGMENT:g} m from {before}", list(b))
        object.__setattr__(self, "waypoints", points)
        if self.speed is None:
            raise ConfigError("speed", "a speed > 0 [m/s] along the waypoints (required with waypoints)")
        check_range(self, "speed")
        object.__setattr__(self, "speed", float(self.speed))
        if not isinstance(self.closed, bool):
            raise ConfigError("closed", "true or false", self.closed)

    @property
    def kind(self) -> str:
        """``"fixed"``, ``"velocity"`` or ``"waypoints"`` (:data:`KINDS`)."""
        return "velocity" if self.velocity is not None else "waypoints" if self.waypoints is not None else "fixed"

    @property
    def moving(self) -> bool:
        return self.kind != "fixed"

    def vertices(self) -> np.ndarray:
        """Corners (V, 2) [m] of the waypoint path: ``center``, the waypoints and, closed, ``center`` again."""
        points = [self.center] + list(self.waypoints or ())
        if self.closed:
            points.append(self.center)
        return np.array(points, float)

    def state(self, t) -> np.ndarray:
        """Position and velocity at times ``t`` [s]: array (..., 4), columns x, y [m], vx, vy [m/s].

        Before t = 0 a moving obstacle is taken to be at its start, moving as it starts."""
        t = np.asarray(t, float)
        out = np.empty(t.shape + (4,))
        if self.kind == "fixed":
            out[..., :2] = self.center
            out[..., 2:] = 0.0
        elif self.kind == "velocity":
            out[..., 0] = self.center[0] + self.velocity[0] * t
            out[..., 1] = self.center[1] + self.velocity[1] * t
            out[..., 2:] = self.velocity
        else:
            self._on_path(np.maximum(t, 0.0), out)
        return out

    def _on_path(self, t: np.ndarray, out: np.ndarray) -> None:
        """:meth:`state` of a waypoint path, written into ``out``."""
        corners = self.vertices()
        step = np.diff(corners, axis=0)
        length = np.hypot(step[:, 0], step[:, 1])
        start = np.concatenate([[0.0], np.cumsum(length)])  # arc length at each corner
        total = start[-1]
        d = self.speed * t
        d = np.mod(d, total) if self.closed else np.minimum(d, total)
        k = np.clip(np.searchsorted(start, d, side="right") - 1, 0, len(length) - 1)
        unit = step[k] / length[k, None]
        out[..., :2] = corners[k] + unit * (d - start[k])[..., None]
        out[..., 2:] = self.speed * unit
        if not self.closed:
            arrived = self.speed * t >= total
            out[arrived, :2] = corners[-1]
            out[arrived, 2:] = 0.0

    def final_position(self) -> tuple[float, float] | None:
        """Where an open waypoint path stops [m] (the obstacle stays there); None for any other motion."""
        return tuple(self.waypoints[-1]) if self.kind == "waypoints" and not self.closed else None


def predict(position, velocity, dt) -> np.ndarray:
    """Constant-velocity prediction: positions (K, M, 2) [m] of obstacles at ``position`` (K, 2) [m] moving
    with ``velocity`` (K, 2) [m/s], ``dt`` (M,) [s] from now.

    The planner predicts every moving obstacle so, from its current state alone (its inputs): exact for
    a constant-velocity obstacle and, for one on a waypoint path, until its next corner."""
    p = np.asarray(position, float).reshape(-1, 1, 2)
    v = np.asarray(velocity, float).reshape(-1, 1, 2)
    return p + v * np.asarray(dt, float).reshape(1, -1, 1)
