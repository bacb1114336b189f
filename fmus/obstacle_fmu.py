"""Obstacle FMU: one obstacle disc and its motion over time (see docs/design.md).

A thin adapter on :meth:`wmr.obstacles.Obstacle.state`: the parameters describe the motion (a fixed
position, a constant velocity, or waypoints driven through at a constant speed, closed or open) and
every communication point outputs the obstacle's centre, velocity and radius at that time
(:data:`wmr.obstacles.STATE_SIGNALS`), which the Planner FMU takes as its ``moving<k>_*`` inputs.

Hidden state (FMU get/set state): none.  The outputs are a function of the parameters and of the
time of the communication point.
"""
from __future__ import annotations

import numpy as np

from fmus.base import FormationSlave
from wmr.obstacles import MAX_WAYPOINTS, STATE_SIGNALS, Obstacle as Motion


class Obstacle(FormationSlave):
    """A moving (or fixed) circular obstacle: centre, velocity and radius over time."""

    description = ("Circular obstacle whose centre moves: fixed, at a constant velocity, or along waypoints at a "
                   "constant speed (closed or open path); outputs its centre, velocity and radius")

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self._center = [self.add_real(f"{c}0", "parameter", "m", f"Centre {c} at t = 0 [m]") for c in ("x", "y")]
        self._radius = self.add_real("radius", "parameter", "m", "Radius of the obstacle's disc [m]", 0.5)
        self._velocity = [self.add_real(f"velocity_{c}", "parameter", "m/s",
                                        f"Constant velocity {c} [m/s] (both 0 and no waypoints: fixed)")
                          for c in ("x", "y")]
        self.add_integer("n_waypoints", "parameter",
                         f"Number of waypoints in use (0..{MAX_WAYPOINTS}; 0: no waypoint path)")
        self._waypoints = [self.add_real_array(f"waypoint_{c}", MAX_WAYPOINTS, "parameter", "m",
                                               f"Waypoint {c} of the path driven from the centre [m]")
                           for c in ("x", "y")]
        self._speed = self.add_real("speed", "parameter", "m/s", "Speed along the waypoints [m/s]", 0.0)
        self.add_boolean("closed", "parameter", "Whether the waypoint path returns to the centre and repeats")
        self._out = [self.add_real(name, "output", unit, f"Obstacle {what} [{unit}]")
                     for name, unit, what in STATE_SIGNALS]
        self.motion: Motion | None = None
        self._start_time = 0.0

    def setup_experiment(self, start_time: float, stop_time=None, tolerance=None):
        self._start_time = float(start_time)

    def setup(self) -> None:
        """The motion from the parameters (checked by :class:`wmr.obstacles.Obstacle`); the outputs at the start."""
        k = int(self.iv["n_waypoints"])
        if not 0 <= k <= MAX_WAYPOINTS:
            raise ValueError(f"n_waypoints must be 0..{MAX_WAYPOINTS}, got {k}")
        velocity = tuple(float(self.r[i]) for i in self._velocity)
        points = np.stack([self.r[self._waypoints[0]][:k], self.r[self._waypoints[1]][:k]], axis=1)
        speed = float(self.r[self._speed])
        self.motion = Motion(center=tuple(float(self.r[i]) for i in self._center), radius=float(self.r[self._radius]),
                             velocity=velocity if any(velocity) else None,
                             waypoints=tuple(map(tuple, points.tolist())) if k else None,
                             speed=speed if k or speed else None, closed=bool(self.iv["closed"]))
        self._write(self._start_time)

    def step(self, t: float, h: float) -> None:
        self._write(t + h)

    def _write(self, t: float) -> None:
        self.r[self._out[:4]] = self.motion.state(t)
        self.r[self._out[4]] = self.motion.radius
