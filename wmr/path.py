"""Path and timing of the virtual centre.

The virtual centre is a unicycle (eq. 41).  Its heading is steered towards the
direction of the artificial force of eq. 53, ``-grad U_total`` plus a
tangential (vortex) field that leaves the local minima of the plain field
(see :mod:`wmr.apf` and docs/choices.md).  Geometry and timing are separate:

* **geometry** -- integrated in arc length ``s``: ``x' = cos phi``,
  ``y' = sin phi``, ``phi' = kappa`` where the curvature ``kappa`` follows the
  steering command ``kappa_cmd = clip(k_h * angle(F, phi), +-kappa_max)``
  through three first-order lags of length ``lag`` (so ``kappa`` is twice
  continuously differentiable: the robots' feedforward torques need
  ``kappa''``).  ``kappa_max`` keeps the turning radius larger than the
  formation, so every slot keeps moving forwards.
* **timing** -- a smooth rest-to-rest law ``s(t)``: the speed rises as a
  quintic smoothstep over ``ramp_time``, cruises, and falls the same way.

Both senses of circulation (all obstacles clockwise / all counter-clockwise)
are integrated; the shorter path that reaches the goal is kept.
"""
from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np
from scipy.interpolate import CubicHermiteSpline



class PlanningError(RuntimeError):
    """The planner found no path to the goal; ``points`` (N, 2) holds the path tried."""

    def __init__(self, message: str, points: np.ndarray | None = None):
        super().__init__(message)
        self.points = points


@dataclass(frozen=True)
class SteeringParams:
    """Constants of the heading steering (not user tuning; see docs/choices.md)."""

    ds: float = 0.01  #: integration step in arc length [m]
    heading_gain: float = 4.0  #: k_h, curvature command per rad of heading error [1/m]
    lag: float = 0.05  #: length of each curvature lag [m]
    goal_tolerance: float = 0.005  #: integration stops this close to the goal [m]
    max_length_factor: float = 4.0  #: give up after this many straight-line distances
    stall_length: float = 12.0  #: give up when the goal distance has not improved over this arc [m]


@dataclass(frozen=True)
class GeometricPath:
    """Virtual-centre path sampled every ``ds`` metres of arc length.

    Arrays of shape (N,): ``s`` [m], ``x``, ``y`` [m], ``phi`` [rad],
    ``kappa`` [1/m], ``dkappa`` [1/m^2], ``ddkappa`` [1/m^3] (derivatives in s).
    """

    s: np.ndarray
    x: np.ndarray
    y: np.ndarray
    phi: np.ndarray
    kappa: np.ndarray
    dkappa: np.ndarray
    ddkappa: np.ndarray
    sense: int

    @property
    def length(self) -> float:
        return float(self.s[-1])

    @functools.cached_property
    def _splines(self):
        """Cubic Hermite interpolants that use the known derivatives in s, so that
        the interpolated x, y, phi, kappa are mutually consistent to O(ds^3)."""
        h = CubicHermiteSpline
        return {"x": h(self.s, self.x, np.cos(self.phi)), "y": h(self.s, self.y, np.sin(self.phi)),
                "phi": h(self.s, self.phi, self.kappa), "kappa": h(self.s, self.kappa, self.dkappa),
                "dkappa": h(self.s, self.dkappa, self.ddkappa)}

    def sample(self, s) -> dict[str, np.ndarray]:
        """Every quantity at arc lengths ``s`` (clipped to the path)."""
        s = np.clip(np.asarray(s, float), 0.0, self.length)
        out = {k: sp(s) for k, sp in self._splines.items()}
        out["ddkappa"] = np.interp(s, self.s, self.ddkappa)
        return out


def _wrap(a):
    return (a + np.pi) % (2.0 * np.pi) - np.pi


def steer_path(force, start, goal, kappa_max: float,
               sp: SteeringParams = SteeringParams(), sense: int = 0) -> GeometricPath:
    """Integrate the steered unicycle from ``start = (x, y, phi)`` until it reaches ``goal``.

    ``force(q, phi) -> F`` (2,) is the artificial force whose direction the
    heading follows (see :func:`wmr.apf.formation_force`).

    Raises
    ------
    PlanningError
        If the goal is not reached within ``max_length_factor`` times the
        straight-line distance (trapped or circling).
    """
    lam, kh, ds = sp.lag, sp.heading_gain, sp.ds
    goal = np.asarray(goal, float)

    def deriv(z):
        x, y, phi, k0, k1, k2 = z
        f = force(np.array([x, y]), phi)
        kcmd = float(np.clip(kh * _wrap(math.atan2(f[1], f[0]) - phi), -kappa_max, kappa_max))
        return np.array([math.cos(phi), math.sin(phi), k0, (k1 - k0) / lam, (k2 - k1) / lam,
                         (kcmd - k2) / lam])

    z = np.array([start[0], start[1], start[2], 0.0, 0.0, 0.0], float)
    dist0 = float(np.hypot(*(np.asarray(start[:2], float) - goal)))
    n_max = int(sp.max_length_factor * max(dist0, 1.0) / ds) + 1
    rows = [z]
    best, best_at = math.inf, 0
    n_stall = int(sp.stall_length / ds)
    for k in range(n_max):
        dist = math.hypot(z[0] - goal[0], z[1] - goal[1])
        if dist <= sp.goal_tolerance:
            break
        if dist < best - 0.05:
            best, best_at = dist, k
        elif k - best_at > n_stall:
            raise PlanningError(
                f"virtual centre did not reach the goal (trapped near ({z[0]:.2f}, {z[1]:.2f}) m: no "
                f"progress over {sp.stall_length:.0f} m of path)", np.array(rows)[:, :2])
        k1 = deriv(z)
        k2 = deriv(z + 0.5 * ds * k1)
        k3 = deriv(z + 0.5 * ds * k2)
        k4 = deriv(z + ds * k3)
        z = z + (ds / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4)
        rows.append(z)
    else:
        raise PlanningError(
            f"virtual centre did not reach the goal (trapped near ({z[0]:.2f}, {z[1]:.2f}) m "
            f"after {n_max * ds:.1f} m of path)", np.array(rows)[:, :2])
    a = np.array(rows)
    k0, k1, k2 = a[:, 3], a[:, 4], a[:, 5]
    dk = (k1 - k0) / lam
    ddk = ((k2 - k1) / lam - dk) / lam
    s = ds * np.arange(len(a))
    return GeometricPath(s, a[:, 0], a[:, 1], a[:, 2], k0, dk, ddk, int(sense))


@dataclass(frozen=True)
class TimeLaw:
    """Rest-to-rest arc-length law ``s(t)`` with quintic-smoothstep ramps.

    ``speed`` [m/s] is the cruise speed, ``ramp`` [s] the duration of each ramp,
    ``length`` [m] the path length.
    """

    length: float
    speed: float
    ramp: float

    def __post_init__(self) -> None:
        if self.length < self.speed * self.ramp:  # too short to reach cruise speed
            object.__setattr__(self, "speed", self.length / self.ramp)

    @property
    def duration(self) -> float:
        """Arrival time [s]."""
        return self.length / self.speed + self.ramp if self.length > 0 else 0.0

    def __call__(self, t) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(s [m], sdot [m/s], sddot [m/s^2]) at times ``t`` [s]."""
        t = np.asarray(t, float)
        v, tr, total = self.speed, self.ramp, self.duration
        if total == 0.0:
            z = np.zeros_like(t)
            return z, z, z
        tau_up = np.clip(t / tr, 0.0, 1.0)
        tau_dn = np.clip((total - t) / tr, 0.0, 1.0)
        H = lambda x: x**4 * (2.5 - 3.0 * x + x * x)  # integral of smoothstep
        h = lambda x: x**3 * (10.0 - 15.0 * x + 6.0 * x * x)
        dh = lambda x: 30.0 * x * x * (1.0 - x) ** 2
        s_up = v * tr * H(tau_up) + v * np.clip(t - tr, 0.0, None)
        s = np.where(t >= total, self.length,
                     np.where(t > total - tr, self.length - v * tr * H(tau_dn), s_up))
        sd = np.where(t <= tr, v * h(tau_up), np.where(t >= total - tr, v * h(tau_dn), v))
        sdd = np.where(t < tr, v / tr * dh(tau_up), np.where(t > total - tr, -v / tr * dh(tau_dn), 0.0))
        if total < 2 * tr:  # no cruise: ramps meet in the middle
            raise AssertionError("unreachable: speed reduced in __post_init__")
        outside = (t <= 0.0) | (t >= total)
        return s, np.where(outside, 0.0, sd), np.where(outside, 0.0, sdd)
