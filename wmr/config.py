"""Validated, frozen configuration records shared by the FMUs and the orchestrator, and their checks.

Each record checks its own values in ``__post_init__`` and raises
:class:`ConfigError` naming the offending field, so that a scenario parser can
report ``file: table.key: expected ...`` without knowing the rules.
"""
from __future__ import annotations

import math
from dataclasses import MISSING as _MISSING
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


# --------------------------------------------------------------------------- declared ranges
#: the metadata keys of a documented field: its unit, its meaning and its range (a :class:`Range`)
UNIT, DESCRIPTION, RANGE = "unit", "description", "range"
#: the metadata key that says what a field's default of None means (docs/scenario.md's default column)
ABSENT = "absent"


@dataclass(frozen=True)
class Range:
    """The numbers a field accepts (for a list field: each of its numbers), declared once in the
    field's metadata (``range``): the record's check reads it, ``docs/scenario.md`` prints it.

    Attributes
    ----------
    low, high : float or None
        The bounds (None: unbounded).
    low_open, high_open : bool
        Whether the bound itself is excluded.
    rule : str
        A rule that involves other fields (``"> start"``), checked by the record's own code;
        it replaces the bounds in the text.
    """

    low: float | None = None
    high: float | None = None
    low_open: bool = False
    high_open: bool = False
    rule: str = ""

    def __str__(self) -> str:
        if self.rule:
            return self.rule
        low, high = _number_text(self.low), _number_text(self.high)
        if self.low is not None and self.high is not None:
            return f"{'(' if self.low_open else '['}{low}, {high}{')' if self.high_open else ']'}"
        if self.low is not None:
            return f"{'>' if self.low_open else '>='} {low}"
        if self.high is not None:
            return f"{'<' if self.high_open else '<='} {high}"
        return "any"

    def contains(self, value) -> bool:
        """Whether the finite number ``value`` lies within the bounds."""
        if not _finite(value):
            return False
        if self.low is not None and (value < self.low or (self.low_open and value == self.low)):
            return False
        return not (self.high is not None and (value > self.high or (self.high_open and value == self.high)))


def _number_text(value) -> str:
    """``2147483647`` for a whole number, ``0.001`` otherwise (``:g``)."""
    if value is None:
        return ""
    return str(int(value)) if float(value).is_integer() else f"{value:g}"


#: the two ranges most fields have
POSITIVE, NON_NEGATIVE = Range(0.0, low_open=True), Range(0.0)


def described(default, unit: str | None, description: str, range_: Range | None = None):
    """A dataclass field with its default and, in its metadata, its unit (an FMU unit such as
    ``kg.m2``; None for integers, booleans and strings), its one-line meaning and its range."""
    from dataclasses import field  # (the module's dataclass import is the decorator only)

    return field(default=default, metadata={UNIT: unit, DESCRIPTION: description, RANGE: range_})


def ranged(default=_MISSING, rng: Range | None = None, absent: str | None = None):
    """A dataclass field with its default and only its range in its metadata (for records whose
    fields are documented by docstrings); ``absent`` says what a default of None means ("fixed"),
    where it is not "automatic"."""
    from dataclasses import field

    return field(default=default, metadata={RANGE: rng} if absent is None else {RANGE: rng, ABSENT: absent})


def range_of(record, name: str) -> Range | None:
    """The :class:`Range` declared on field ``name`` of a dataclass (instance or class), or None."""
    from dataclasses import fields

    return next((f.metadata.get(RANGE) for f in fields(record) if f.name == name), None)


def check_range(record, name: str, default: Range | None = None) -> None:
    """ConfigError ``name: expected a finite number <range>`` unless the field's value (every number of a
    list) lies within its declared range (``default`` when it declares none; ``> 0`` and ``>= 0`` read as
    :func:`check_positive` says them)."""
    rng = range_of(record, name) or default
    value = getattr(record, name)
    values = value if isinstance(value, (tuple, list)) else (value,)
    if rng is not None and not all(rng.contains(v) for v in values):
        if isinstance(value, (tuple, list)):
            raise ConfigError(name, f"a list of {len(values)} numbers {rng}", value)
        raise ConfigError(name, f"a finite number {rng}" if rng.high is None else f"a number in {rng}", value)


def check_vector(key: str, value, n: int) -> None:
    if not isinstance(value, (tuple, list)) or len(value) != n or not all(_finite(v) for v in value):
        raise ConfigError(key, f"a list of {n} finite numbers", value)


@dataclass(frozen=True)
class PlannerConfig:
    """Virtual-centre planner: route of the formation's disc, APF of eqs. 47-53 and timing.

    Every field the paper leaves open has a documented default (docs/choices.md).
    """

    start: tuple = ranged((-0.2, -1.5, 0.0), Range(rule="outside every obstacle"))
    """Virtual-centre start pose [x m, y m, phi rad] (paper: [-0.2, -1.5, 0])."""
    goal: tuple = ranged((2.2, 4.8), Range(rule="outside every obstacle, 0.05 m or more from start"))
    """Virtual-centre goal [x m, y m] (paper: [2.2, 4.8])."""
    xi: float = ranged(1.0, POSITIVE)
    """Attractive scaling xi of eq. 49 [1/s]."""
    eta: float = ranged(0.003, POSITIVE)
    """Repulsive scaling eta of eq. 52 [m^(4-n)/s] (a robot's repulsion equals the sub-goal's pull 0.12 m from contact)."""
    n: float = ranged(2.0, POSITIVE)
    """Exponent n of the rho_g^n factor in eq. 52 (goal is the global minimum for n > 0)."""
    saturation_distance: float = ranged(1.0, POSITIVE)
    """Distance d [m] beyond which the attraction of eq. 49 is saturated."""
    influence: float = ranged(0.3, POSITIVE)
    """Influence range rho_0 [m] of each obstacle, measured from contact with a robot's body."""
    margin: float = ranged(0.1, NON_NEGATIVE)
    """Extra clearance [m] added to formation radius + body radius when inflating obstacles."""
    lookahead: float = ranged(1.0, POSITIVE)
    """Distance [m] along the route from the virtual centre's projection on it to the sub-goal the APF pulls towards."""
    cruise_speed: float = ranged(0.25, POSITIVE)
    """Top speed of the virtual centre along the path [m/s] (reduced if a robot would exceed 80 % of its wheel-speed limit)."""
    ramp_time: float = ranged(3.0, POSITIVE)
    """Duration of the smooth start and stop of the virtual centre [s]."""
    moving_margin: float = ranged(0.3, NON_NEGATIVE)
    """Clearance [m] every robot's reference keeps from every moving obstacle's predicted position (more than margin: it also covers the prediction's error and the robots' tracking error)."""
    prediction_horizon: float = ranged(15.0, Range(1.0, 60.0))
    """How far ahead [s] the planner predicts every moving obstacle (at constant velocity) and checks every robot's reference against it."""

    def __post_init__(self) -> None:
        check_vector("start", self.start, 3)
        check_vector("goal", self.goal, 2)
        for name in ("xi", "eta", "n", "saturation_distance", "influence", "margin", "lookahead", "cruise_speed",
                     "ramp_time", "moving_margin", "prediction_horizon"):
            check_range(self, name)
        object.__setattr__(self, "start", tuple(float(v) for v in self.start))
        object.__setattr__(self, "goal", tuple(float(v) for v in self.goal))
