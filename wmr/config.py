"""Validated, frozen configuration records shared by the FMUs and the orchestrator.

Each record checks its own values in ``__post_init__`` and raises
:class:`ConfigError` naming the offending field, so that a scenario parser can
report ``file: table.key: expected ...`` without knowing the rules.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, fields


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


CONTROLLER_KINDS = ("fl", "mpc", "laguerre", "nmpc")


@dataclass(frozen=True)
class ControllerConfig:
    """Controller choice and tuning (the ``[controller]`` table)."""

    kind: str = "fl"
    """One of ``fl``, ``mpc``, ``laguerre``, ``nmpc``."""
    horizon: int = 10
    """Prediction horizon Np (paper, simulation section: Np = 10); at most 20."""
    formation_cost: bool = True
    """Add the formation term (eqs. 56, 70) / formation coupling."""
    q: tuple = (110.0, 140.0, 50.0, 0.05, 0.05)
    """Tracking weight Q = diag(q) on [x, y, phi, wR, wL] (paper)."""
    p: tuple = (20.0, 30.0, 8.0, 0.012, 0.012)
    """Formation weight P = diag(p) (the paper's L)."""
    r: tuple = (2000.0, 2000.0)
    """Weight R = diag(r) on torque increments (paper)."""
    kp: float = 4.0
    """Feedback linearisation: proportional gain on the position error of C [1/s^2]."""
    kd: float = 4.0
    """Feedback linearisation: derivative gain on the velocity error of C [1/s]."""
    kf: float = 2.0
    """Feedback linearisation: gain of the formation coupling on neighbour position errors [1/s^2]."""
    kfd: float = 2.0
    """Feedback linearisation: gain of the formation coupling on neighbour velocity errors [1/s]."""
    control_horizon: int = 5
    """Linear MPC: number of free torque increments Nc (1..horizon); later increments are zero."""
    laguerre_pole: float = 0.5
    """Laguerre MPC: pole a of the discrete Laguerre functions (0 <= a < 1; a = 0 gives standard MPC)."""
    laguerre_terms: int = 3
    """Laguerre MPC: number N of Laguerre functions per input."""
    sqp_iterations: int = 1
    """NMPC: SQP iterations per step (1 = real-time iteration)."""
    sqp_converge: bool = False
    """NMPC: iterate the SQP to convergence (up to 50 iterations) instead of sqp_iterations."""
    terminal_cost: bool = True
    """NMPC: quasi-infinite-horizon terminal cost from the discrete Riccati equation."""
    wheel_speed_constraint: bool = True
    """MPCs: impose |wR|, |wL| <= max_wheel_speed on the predictions (Table 4)."""

    def __post_init__(self) -> None:
        if self.kind not in CONTROLLER_KINDS:
            raise ConfigError("kind", "one of " + ", ".join(CONTROLLER_KINDS), self.kind)
        if isinstance(self.horizon, bool) or not isinstance(self.horizon, int) or not 1 <= self.horizon <= 20:
            raise ConfigError("horizon", "an integer from 1 to 20", self.horizon)
        if not isinstance(self.formation_cost, bool):
            raise ConfigError("formation_cost", "true or false", self.formation_cost)
        for name, n in (("q", 5), ("p", 5), ("r", 2)):
            value = getattr(self, name)
            check_vector(name, value, n)
            if any(v < 0 for v in value):
                raise ConfigError(name, f"a list of {n} numbers >= 0", value)
            object.__setattr__(self, name, tuple(float(v) for v in value))
        for name in ("kp", "kd"):
            check_positive(name, getattr(self, name))
        for name in ("kf", "kfd"):
            check_positive(name, getattr(self, name), allow_zero=True)
        for name, lo, hi in (("control_horizon", 1, self.horizon), ("laguerre_terms", 1, 20),
                             ("sqp_iterations", 1, 50)):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or not lo <= value <= hi:
                raise ConfigError(name, f"an integer from {lo} to {hi}", value)
        if not (_finite(self.laguerre_pole) and 0.0 <= self.laguerre_pole < 1.0):
            raise ConfigError("laguerre_pole", "a number in [0, 1)", self.laguerre_pole)
        for name in ("sqp_converge", "terminal_cost", "wheel_speed_constraint"):
            if not isinstance(getattr(self, name), bool):
                raise ConfigError(name, "true or false", getattr(self, name))


def field_names(cls) -> tuple[str, ...]:
    return tuple(f.name for f in fields(cls))
