"""Physical parameters of one differential-drive robot (paper, Tables 1 and 4)."""
from __future__ import annotations

from dataclasses import dataclass, fields

from .config import NON_NEGATIVE, POSITIVE, Range, check_range, described


def _param(default: float, unit: str, description: str, range_: Range = POSITIVE):
    """A parameter field: its default, its unit (an FMU unit such as ``kg.m2``), its meaning and its range."""
    return described(default, unit, description, range_)


@dataclass(frozen=True)
class RobotParams:
    """Parameters of one robot.  Defaults are the paper's Tables 1 and 4.

    Each field's unit, description and range are in its metadata (``unit``, ``description``, ``range``): the
    FMUs register their robot parameters from them (:meth:`fmus.base.FormationSlave.add_robot_parameters`).
    ``body_radius`` is not in the paper (used for collision metrics).
    """

    mass: float = _param(4.5, "kg", "Robot mass m")
    inertia: float = _param(0.0572, "kg.m2", "Robot yaw moment of inertia I about the centre of mass")
    half_track: float = _param(0.125, "m", "Half track b: distance from the longitudinal axis to each wheel")
    wheel_radius: float = _param(0.05, "m", "Radius r of each driven wheel")
    com_offset: float = _param(0.11, "m", "Distance d from the wheel-axle midpoint to the centre of mass",
                               NON_NEGATIVE)
    max_torque: float = _param(0.25, "N.m", "Wheel torque limit |tau| <= max_torque")
    max_wheel_speed: float = _param(12.0, "rad/s", "Wheel speed limit |w| <= max_wheel_speed")
    body_radius: float = _param(0.15, "m", "Radius of the disc around the centre of mass that the robot occupies")

    def __post_init__(self) -> None:
        for f in fields(self):
            check_range(self, f.name)

    # Derived constants of eq. 34 ------------------------------------------------
    @property
    def c(self) -> float:
        """c = 2 b (m d^2 + I) of eq. 34 [kg.m^3]."""
        return 2.0 * self.half_track * (self.mass * self.com_offset**2 + self.inertia)

    @property
    def c1(self) -> float:
        """c1 of eq. 34: wheel acceleration per N.m on the same wheel [rad/s^2/(N.m)]."""
        m, b, d, r, inertia = self.mass, self.half_track, self.com_offset, self.wheel_radius, self.inertia
        return (m * b**2 + m * d**2 + inertia) / (m * r**2 * (m * d**2 + inertia))

    @property
    def c2(self) -> float:
        """c2 of eq. 34: wheel acceleration per N.m on the other wheel [rad/s^2/(N.m)]."""
        m, b, d, r, inertia = self.mass, self.half_track, self.com_offset, self.wheel_radius, self.inertia
        return (-m * b**2 + m * d**2 + inertia) / (m * r**2 * (m * d**2 + inertia))


#: the fields of :class:`RobotParams` that limit the controllers rather than describe the plant
LIMIT_FIELDS = ("max_torque", "max_wheel_speed")


def parameter_names(*, limits: bool = True) -> tuple[str, ...]:
    """The names of the :class:`RobotParams` fields, in order; without :data:`LIMIT_FIELDS`
    unless ``limits`` (the plant needs its physics only)."""
    return tuple(f.name for f in fields(RobotParams) if limits or f.name not in LIMIT_FIELDS)
