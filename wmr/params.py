"""Physical parameters of one differential-drive robot (paper, Tables 1 and 4)."""
from __future__ import annotations

from dataclasses import dataclass, fields

from .config import check_positive


@dataclass(frozen=True)
class RobotParams:
    """Parameters of one robot.  Defaults are the paper's Tables 1 and 4.

    Attributes
    ----------
    mass : float
        Total mass m [kg].
    inertia : float
        Yaw moment of inertia I about the centre of mass [kg.m^2].
    half_track : float
        Distance b from the longitudinal axis to each wheel [m].
    wheel_radius : float
        Radius r of each driven wheel [m].
    com_offset : float
        Distance d from the wheel-axle midpoint A to the centre of mass C [m].
    max_torque : float
        Bound on each wheel torque, |tau| <= max_torque [N.m].
    max_wheel_speed : float
        Bound on each wheel speed, |w| <= max_wheel_speed [rad/s].
    body_radius : float
        Radius of the disc, centred on C, that the robot occupies [m]
        (not in the paper; used for collision metrics).
    """

    mass: float = 4.5
    inertia: float = 0.0572
    half_track: float = 0.125
    wheel_radius: float = 0.05
    com_offset: float = 0.11
    max_torque: float = 0.25
    max_wheel_speed: float = 12.0
    body_radius: float = 0.15

    def __post_init__(self) -> None:
        for f in fields(self):
            check_positive(f.name, getattr(self, f.name), allow_zero=f.name == "com_offset")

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

    @property
    def max_speed(self) -> float:
        """Top linear speed r * max_wheel_speed [m/s]."""
        return self.wheel_radius * self.max_wheel_speed

    def as_dict(self) -> dict[str, float]:
        return {f.name: float(getattr(self, f.name)) for f in fields(self)}
