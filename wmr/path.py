"""Path and timing of the virtual centre.

The virtual centre is a unicycle (eq. 41).  Its heading is steered towards the
direction of the artificial force of eq. 53, ``-grad U_total`` (:mod:`wmr.apf`;
the planner moves the field's goal along a route, see :mod:`wmr.planner` and
docs/choices.md).  Geometry and timing are separate:

* **geometry** -- integrated in arc length ``s``: ``x' = cos phi``,
  ``y' = sin phi``, ``phi' = kappa`` where the curvature ``kappa`` follows the
  steering command ``kappa_cmd = clip(k_h * angle(F, phi), +-kappa_max)``
  through three first-order lags of length ``lag`` (so ``kappa`` is twice
  continuously differentiable: the robots' feedforward torques need
  ``kappa''``).  ``kappa_max`` keeps the turning radius larger than the
  formation, so every slot keeps moving forwards.
* **timing** -- a smooth rest-to-rest law ``s(t)``: the speed rises as a
  quintic smoothstep over ``ramp_time``, cruises, and falls the same way.
"""
from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np
from scipy.interpolate import CubicHermiteSpline



class PlanningError(RuntimeError):
    """The planner found no path to the goal; ``points`` (N, 2) holds the path tried and,
    when the path passed the goal, ``miss`` (2,) [m] where it passed it, relative to the goal."""

    def __init__(self, message: str, points: np.ndarray | None = None, miss=None):
        super().__init__(message)
        self.points = points
        self.miss = miss


@dataclass(frozen=True)
class SteeringParams:
    """Constants of the heading steering (not user tuning; see docs/choices.md)."""

    ds: float = 0.01  #: integration step in arc length [m]
    heading_gain: float = 4.0  #: k_h, curvature command per rad of heading error [1/m]
    lag: float = 0.05  #: length of each curvature lag [m]
    goal_tolerance: float = 0.005  #: integration stops this close to the goal [m]
    pass_tolerance: float = 0.02  #: or when it passes the goal (progress complete) this close [m]
    max_length_factor: float = 4.0  #: give up after this many route lengths (straight-line distances)
    stall_length: float = 12.0  #: give up when the progress has not grown over this arc [m]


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

    @property
    def length(self) -> float:
        return float(self.s[-1])

    #: quantities interpolated by :attr:`_spline`, in its column order
    _SPLINED = ("x", "y", "phi", "kappa", "dkappa")

    @functools.cached_property
    def _spline(self):
        """One vector-valued cubic Hermite interpolant of x, y, phi, kappa, dkappa that
        uses their known derivatives in s (cos phi, sin phi, kappa, dkappa,
        ddkappa), so that the interpolated values are mutually consistent to O(ds^3)."""
        values = np.stack([self.x, self.y, self.phi, self.kappa, self.dkappa], axis=-1)
        slopes = np.stack([np.cos(self.phi), np.sin(self.phi), self.kappa, self.dkappa, self.ddkappa], axis=-1)
        return CubicHermiteSpline(self.s, values, slopes)

    def sample(self, s) -> dict[str, np.ndarray]:
        """Every quantity at arc lengths ``s`` (clipped to the path)."""
        s = np.minimum(np.maximum(np.asarray(s, float), 0.0), self.length)  # np.clip, without its overhead
        v = self._spline(s)
        out = {k: v[..., i] for i, k in enumerate(self._SPLINED)}
        out["ddkappa"] = np.interp(s, self.s, self.ddkappa)
        return out

    def lags(self, j: int, lag: float) -> tuple[float, float, float]:
        """The curvature lags ``(kappa, lag 2, lag 3)`` of :func:`steer_path` at node ``j``, from
        ``kappa, dkappa, ddkappa`` there (``lag`` [m]: :attr:`SteeringParams.lag`): the state
        from which a path continued at that node keeps them all continuous."""
        k0 = float(self.kappa[j])
        k1 = k0 + lag * float(self.dkappa[j])
        return k0, k1, k1 + lag * (lag * float(self.ddkappa[j]) + float(self.dkappa[j]))

    def spliced(self, j: int, tail: GeometricPath) -> GeometricPath:
        """This path up to node ``j`` followed by ``tail``, a path that starts at node ``j``'s pose
        (its first node is replaced by node ``j``).  Arc lengths stay ``ds * index``: up to
        node ``j`` the result samples exactly as this path does."""
        if len(tail.s) < 2:
            raise ValueError("the tail of a spliced path needs at least two nodes")
        ds = float(self.s[1] - self.s[0]) if len(self.s) > 1 else float(tail.s[1] - tail.s[0])
        parts = {name: np.concatenate([getattr(self, name)[: j + 1], getattr(tail, name)[1:]])
                 for name in ("x", "y", "phi", "kappa", "dkappa", "ddkappa")}
        return GeometricPath(ds * np.arange(len(parts["x"])), **parts)


def steer_path(force, start, goal, kappa_max: float,
               sp: SteeringParams = SteeringParams(), progress=None,
               reference_length: float | None = None, lags=None,
               max_length: float | None = None) -> GeometricPath:
    """Integrate the steered unicycle from ``start = (x, y, phi)`` until it reaches ``goal``.

    ``force(x, y, phi) -> (Fx, Fy)`` (floats) is the artificial force whose
    direction the heading follows (see :func:`wmr.apf.formation_force_function`).
    The state ``(x, y, phi, kappa, lag 2, lag 3)`` is integrated by classical
    RK4 with step ``sp.ds`` in plain floats (one call of ``force`` per stage).

    ``progress(x, y) -> float`` [m], called once after every step, says how far the
    centre has come (the planner: arc length of its projection on the route; it may
    update the force's state); default: minus the distance to the goal.
    ``reference_length`` [m] is the length the path is expected to have (the
    planner: its route's; default: the straight-line distance).  The integration
    ends ``goal_tolerance`` from the goal, or once the progress reaches
    ``reference_length`` (the centre is level with the goal) ``pass_tolerance`` from it.

    ``lags = (kappa, lag 2, lag 3)`` starts the curvature lags there instead of at rest
    (a path continued from a point of another, :mod:`wmr.replan`); with ``max_length`` [m]
    the integration also stops, without error, after that much arc length (a piece of
    path, not yet to the goal).

    Raises
    ------
    PlanningError
        If the goal is not reached within ``max_length_factor`` times
        ``reference_length`` (at least 1 m), the progress has not grown by
        5 cm over ``stall_length`` of path (trapped or circling), or the centre
        passes the goal farther than ``pass_tolerance``.
    """
    lam, kh, ds = sp.lag, sp.heading_gain, sp.ds
    goal = np.asarray(goal, float)
    gx, gy = float(goal[0]), float(goal[1])
    kappa_max = float(kappa_max)
    pi, two_pi = math.pi, 2.0 * math.pi
    cos, sin, atan2 = math.cos, math.sin, math.atan2

    def deriv(x, y, phi, k0, k1, k2):
        fx, fy = force(x, y, phi)
        kcmd = kh * ((atan2(fy, fx) - phi + pi) % two_pi - pi)  # heading error wrapped to [-pi, pi)
        kcmd = kappa_max if kcmd > kappa_max else (-kappa_max if kcmd < -kappa_max else kcmd)
        return cos(phi), sin(phi), k0, (k1 - k0) / lam, (k2 - k1) / lam, (kcmd - k2) / lam

    z = (float(start[0]), float(start[1]), float(start[2])) + (
        (0.0, 0.0, 0.0) if lags is None else tuple(float(v) for v in lags))
    if reference_length is None:
        reference_length = float(np.hypot(*(np.asarray(start[:2], float) - goal)))
    if progress is None:
        def progress(x, y):
            return -math.hypot(x - gx, y - gy)
    n_max = int(sp.max_length_factor * max(reference_length, 1.0) / ds) + 1
    rows = [z]
    best, best_at = -math.inf, 0
    n_stall = int(sp.stall_length / ds)
    half, sixth = 0.5 * ds, ds / 6.0
    n_stop = n_max if max_length is None else min(n_max, int(max_length / ds))
    for k in range(n_max):
        if k == n_stop and max_length is not None:
            break
        miss = math.hypot(z[0] - gx, z[1] - gy)
        if miss <= sp.goal_tolerance:
            break
        done = progress(z[0], z[1])
        if done >= reference_length:  # level with the goal
            if miss <= sp.pass_tolerance:
                break
            raise PlanningError(f"virtual centre passed the goal {miss:.3f} m from it (at ({z[0]:.2f}, {z[1]:.2f}) m)",
                                np.array(rows)[:, :2], (z[0] - gx, z[1] - gy))
        if done > best + 0.05:
            best, best_at = done, k
        elif k - best_at > n_stall:
            raise PlanningError(
                f"virtual centre did not reach the goal (trapped near ({z[0]:.2f}, {z[1]:.2f}) m: no "
                f"progress over {sp.stall_length:.0f} m of path)", np.array(rows)[:, :2])
        x, y, phi, q0, q1, q2 = z
        a = deriv(*z)
        b = deriv(x + half * a[0], y + half * a[1], phi + half * a[2],
                  q0 + half * a[3], q1 + half * a[4], q2 + half * a[5])
        c = deriv(x + half * b[0], y + half * b[1], phi + half * b[2],
                  q0 + half * b[3], q1 + half * b[4], q2 + half * b[5])
        d = deriv(x + ds * c[0], y + ds * c[1], phi + ds * c[2],
                  q0 + ds * c[3], q1 + ds * c[4], q2 + ds * c[5])
        z = tuple([zi + sixth * (ai + 2.0 * bi + 2.0 * ci + di) for zi, ai, bi, ci, di in zip(z, a, b, c, d)])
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
    return GeometricPath(s, a[:, 0], a[:, 1], a[:, 2], k0, dk, ddk)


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
        if t.size:  # shortcuts, equal to the general expressions below
            lo = t.min()
            if lo >= total:  # at rest on the goal
                return np.full_like(t, self.length), np.zeros_like(t), np.zeros_like(t)
            if tr < lo and t.max() < total - tr:  # cruise only (most of a run): tau = 1, H = 1/2
                return np.asarray(0.5 * (v * tr) + v * (t - tr)), np.full_like(t, v), np.zeros_like(t)
        # both ramps at once: tau[0] rises over the first ramp, tau[1] falls over the last
        tau = np.empty((2,) + t.shape)
        np.divide(t, tr, out=tau[0, ...])
        np.divide(total - t, tr, out=tau[1, ...])
        np.minimum(np.maximum(tau, 0.0, out=tau), 1.0, out=tau)  # np.clip(tau, 0, 1)
        tau2 = tau * tau
        H = tau**4 * (2.5 - 3.0 * tau + tau2)  # integral of the smoothstep
        h = tau**3 * (10.0 - 15.0 * tau + 6.0 * tau * tau)  # quintic smoothstep
        dh = 30.0 * tau * tau * (1.0 - tau) ** 2
        vtr = v * tr
        s_up = vtr * H[0] + v * np.clip(t - tr, 0.0, None)
        s = np.where(t >= total, self.length,
                     np.where(t > total - tr, self.length - vtr * H[1], s_up))
        vh = v * h
        sd = np.where(t <= tr, vh[0], np.where(t >= total - tr, vh[1], v))
        sdd = np.where(t < tr, v / tr * dh[0], np.where(t > total - tr, -v / tr * dh[1], 0.0))
        if total < 2 * tr:  # no cruise: ramps meet in the middle
            raise AssertionError("unreachable: speed reduced in __post_init__")
        outside = (t <= 0.0) | (t >= total)
        return s, np.where(outside, 0.0, sd), np.where(outside, 0.0, sdd)
