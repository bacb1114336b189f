"""Validated, frozen configuration records shared by the FMUs and the orchestrator, and their checks.

Each record checks its own values in ``__post_init__`` and raises
:class:`ConfigError` naming the offending field, so that a scenario parser can
report ``file: table.key: expected ...`` without knowing the rules.
"""
from __future__ import annotations

import math
from dataclasses import dataclass


class ConfigError(ValueError):
    """A configuration value is invalid.  ``key`` names the field."""

    def __init__(self, key: str, expected: str, got: object = None):
        self.key = key
        self.expected = expected
        self.got = got
        super().__init__(f"{key}: expected {expected}, got {got!r}")


def _finite(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


def check_positive(key: str, value, allow_zero: bool = False) -> None:
    if not _finite(value) or value < 0 or (value == 0 and not allow_zero):
        raise ConfigError(key, "a finite number " + (">= 0" if allow_zero else "> 0"), value)


def check_vector(key: str, value, n: int) -> None:
    if not isinstance(value, (tuple, list)) or len(value) != n or not all(_finite(v) for v in value):
        raise ConfigError(key, f"a list of {n} finite numbers", value)


@dataclass(frozen=True)
class PlannerConfig:
    """Virtual-centre planner: route of the formation's disc, APF of eqs. 47-53 and timing.

    Every field the paper leaves open has a documented default (docs/choices.md).
    """

    start: tuple = (-0.2, -1.5, 0.0)
    """Virtual-centre start pose [x m, y m, phi rad] (paper: [-0.2, -1.5, 0])."""
    goal: tuple = (2.2, 4.8)
    """Virtual-centre goal [x m, y m] (paper: [2.2, 4.8])."""
    xi: float = 1.0
    """Attractive scaling xi of eq. 49 [1/s]."""
    eta: float = 0.003
    """Repulsive scaling eta of eq. 52 [m^(4-n)/s] (a robot's repulsion equals the sub-goal's pull 0.12 m from contact)."""
    n: float = 2.0
    """Exponent n of the rho_g^n factor in eq. 52 (goal is the global minimum for n > 0)."""
    saturation_distance: float = 1.0
    """Distance d [m] beyond which the attraction of eq. 49 is saturated."""
    influence: float = 0.3
    """Influence range rho_0 [m] of each obstacle, measured from contact with a robot's body."""
    margin: float = 0.1
    """Extra clearance [m] added to formation radius + body radius when inflating obstacles."""
    lookahead: float = 1.0
    """Distance [m] along the route from the virtual centre's projection on it to the sub-goal the APF pulls towards."""
    cruise_speed: float = 0.25
    """Top speed of the virtual centre along the path [m/s] (reduced if a robot would exceed 80 % of its wheel-speed limit)."""
    ramp_time: float = 3.0
    """Duration of the smooth start and stop of the virtual centre [s]."""

    def __post_init__(self) -> None:
        check_vector("start", self.start, 3)
        check_vector("goal", self.goal, 2)
        for name in ("xi", "eta", "n", "saturation_distance", "influence", "lookahead", "cruise_speed", "ramp_time"):
            check_positive(name, getattr(self, name))
        check_positive("margin", self.margin, allow_zero=True)
        object.__setattr__(self, "start", tuple(float(v) for v in self.start))
        object.__setattr__(self, "goal", tuple(float(v) for v in self.goal))
