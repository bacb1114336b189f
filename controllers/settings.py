"""Settings dataclasses of the controllers: how a tuning field declares its unit and meaning
once, and the weights shared by the MPCs.

Every controller kind has one frozen settings dataclass beside its algorithm (registered in
:mod:`controllers.registry`).  Each field is made with :func:`setting`, which puts its unit
and description into the field's metadata; from them the controller FMU registers its
parameters (:class:`fmus.controller_base.ControllerSlave`) and the scenario loader reads the
``[controller]`` table.  ``__post_init__`` checks each value and raises
:class:`wmr.config.ConfigError` naming the field; a settings class may also define
``check_horizon(horizon)`` (rules that involve the common prediction horizon) and
``check_selected(horizon)`` (rules that hold only when this kind is the one run) and
``check_robot(robot)`` (rules on the robot's parameters when this kind is the one run).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from wmr.config import DESCRIPTION, NON_NEGATIVE, POSITIVE, UNIT, ConfigError, Range, check_range, check_vector, \
    described, range_of

__all__ = ["UNIT", "DESCRIPTION", "POSITIVE", "NON_NEGATIVE", "Range", "setting", "check_integer", "check_bool",
           "integer", "weights", "gain", "finite", "AvoidanceSettings", "MPCSettings"]


def setting(default, unit: str | None, description: str, range_: Range | None = None):
    """A settings field with its default, its unit (an FMU unit such as ``"1/s2"``; None for
    integers and booleans), a one-line description (without the unit) and the range of its
    numbers (read by :func:`gain`, :func:`weights`, :func:`integer`)."""
    return described(default, unit, description, range_)


def check_integer(name: str, value, lo: int, hi: int) -> None:
    """ConfigError ``name: expected an integer from lo to hi`` unless ``value`` is one."""
    if isinstance(value, bool) or not isinstance(value, int) or not lo <= value <= hi:
        raise ConfigError(name, f"an integer from {lo} to {hi}", value)


def check_bool(name: str, value) -> None:
    """ConfigError ``name: expected true or false`` unless ``value`` is a bool."""
    if not isinstance(value, bool):
        raise ConfigError(name, "true or false", value)


def integer(record, name: str) -> None:
    """Check that ``record.name`` is an integer within the field's declared range."""
    rng = range_of(record, name)
    check_integer(name, getattr(record, name), int(rng.low), int(rng.high))


def weights(record, name: str, n: int) -> None:
    """Check that ``record.name`` is ``n`` finite numbers within the field's range; store it as a tuple of floats."""
    check_vector(name, getattr(record, name), n)
    check_range(record, name)
    object.__setattr__(record, name, tuple(float(v) for v in getattr(record, name)))


def gain(record, name: str) -> None:
    """Check that ``record.name`` is a finite number within the field's range (> 0 when it declares
    none); store it as a float."""
    check_range(record, name, POSITIVE)
    object.__setattr__(record, name, float(getattr(record, name)))


def finite(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


@dataclass(frozen=True, kw_only=True)
class AvoidanceSettings:
    """Collision avoidance in the controller, shared by every kind (:mod:`controllers.avoidance`):
    keep the robot's body clear of the obstacles and of the neighbours (docs/choices.md).
    Keyword-only: a kind's own settings keep their positions in its constructor."""

    avoidance: bool = setting(True, None, "Keep the predicted body clear of every obstacle and neighbour "
                                          "(softened constraints in the MPCs, a control barrier in fl)")
    avoidance_margin: float = setting(0.05, "m", "Clearance the avoidance keeps beyond body_radius (from an "
                                                 "obstacle's surface, or between two bodies)", NON_NEGATIVE)
    avoidance_weight: float = setting(1e5, "1", "Weight w of the avoidance slack s [m] in the cost, w (s + s^2) "
                                                "per sample (an exact L1 penalty, made strictly convex)",
                                      Range(0.0, low_open=True))

    def __post_init__(self) -> None:
        check_bool("avoidance", self.avoidance)
        gain(self, "avoidance_weight")
        gain(self, "avoidance_margin")


@dataclass(frozen=True)
class MPCSettings(AvoidanceSettings):
    """The weights of eq. 70 and the wheel-speed constraint, shared by every MPC kind
    (defaults: the paper's simulation section; P is the paper's L), and the avoidance."""

    q: tuple = setting((110.0, 140.0, 50.0, 0.05, 0.05), "1",
                       "Tracking weight Q = diag(q) on the error [x, y, phi, wR, wL] (eq. 70)", NON_NEGATIVE)
    p: tuple = setting((20.0, 30.0, 8.0, 0.012, 0.012), "1",
                       "Formation weight P = diag(p) on e_i - e_j (eq. 70; the paper's L)", NON_NEGATIVE)
    r: tuple = setting((2000.0, 2000.0), "1", "Weight R = diag(r) on the torque increments [tauR, tauL] (eq. 70)",
                       NON_NEGATIVE)
    wheel_speed_constraint: bool = setting(True, None, "Constrain the predicted wheel speeds to |w| <= "
                                                       "max_wheel_speed (eqs. 74, 76)")

    def __post_init__(self) -> None:
        super().__post_init__()
        for name, n in (("q", 5), ("p", 5), ("r", 2)):
            weights(self, name, n)
        check_bool("wheel_speed_constraint", self.wheel_speed_constraint)

    def check_selected(self, horizon: int) -> None:
        """An MPC needs a weight on the position error: q[1] (x) and q[2] (y) > 0."""
        if min(self.q[:2]) <= 0.0:
            raise ConfigError("q", "weights q[1] (x) and q[2] (y) > 0 for an MPC controller (without a weight on "
                                   "the position error nothing steers a robot to its slot)", self.q)
