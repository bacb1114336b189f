"""Online replanning among moving obstacles: the static plan's path, a time law that changes online,
and local detours.

The static plan (:func:`wmr.planner.plan`, fixed obstacles only) chooses the route and the path.
Moving obstacles are left to :class:`ReactivePlanner`, which the Planner FMU calls at every
communication step with every moving obstacle's position and velocity (its inputs).  The policy
is a *path-velocity decomposition* (Kant and Zucker, 1986) with a *lateral detour* where the
velocity alone cannot help:

1. **prediction**: every moving obstacle keeps its current velocity (:func:`wmr.obstacles.predict`)
   over ``prediction_horizon`` seconds; exact for constant-velocity obstacles, and redone at every
   step, so a turning obstacle is followed as it turns;
2. **check**: a plan is *free* when, at every :data:`CHECK_STEP` of the horizon, every robot's
   reference body keeps ``moving_margin`` from every predicted obstacle (a plan that ends at rest
   also as long as each obstacle's predicted ray would come: waiting where an obstacle will come
   is no way out);
3. **the time law** ``s(t) = S(tau(t))``: ``S`` is the static rest-to-rest law of the path
   (:class:`wmr.path.TimeLaw`) and ``tau`` a warped time whose rate ``r = dtau/dt`` lies in [0, 1]
   (:class:`RateProfile`): r = 1 is the static plan, r < 1 slows the formation along the same
   path, r = 0 waits.  The rate changes only by quintic transitions of :data:`RATE_TIME` from the
   rate, its derivative and its second derivative at the change to a new level at rest, so the
   centre's speed ``S' r``, acceleration ``S'' r^2 + S' r'`` and jerk stay continuous and bounded,
   as the robots' feedforward torques need;
4. **choice**: the current plan is kept while it is free and at its full rate; otherwise the
   candidates, each changing the plan only from the commit time on, are tried in order and the
   first free one is taken: rate 1 (back to the static plan's speed), then the lower
   :data:`RATE_LEVELS` (slow down, wait) and the two lateral detours (:class:`Detour`: pass the
   obstacle on its left or its right), the detours first when the obstacle comes head-on (its
   velocity within 45 degrees of against the path: waiting for it cannot work).  When none is
   free, the one that keeps the most clearance is taken (the controllers are left the rest);
5. **commit**: at time t the Planner has output the references up to ``t + commit`` (its preview);
   every change begins after that time, continuous with it, so that the references it outputs
   next are those it has shown (the MPCs' previews stay true).

A detour moves the APF's sub-goal (:class:`wmr.planner.RouteGuide`) sideways by a smooth profile
that returns to 0 (:class:`Shift`), and the path is steered again from a node of the current path
beyond the committed stretch, with the curvature lags continued there
(:meth:`wmr.path.GeometricPath.lags`): the path stays twice continuously curved, follows the same
route round the fixed obstacles and rejoins it; its every reference body is checked against the
fixed obstacles with ``margin``.

The planner is pure (NumPy) and its state is :meth:`ReactivePlanner.get_state`: the rate profile's
pieces and the detours taken, from which the path is rebuilt exactly.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from . import obstacles, path, virtual_structure as vs
from .config import PlannerConfig
from .planner import Plan, RouteGuide, max_curvature, steer_to_goal

#: duration [s] of every change of the rate (a quintic from the current rate to the new level)
RATE_TIME = 2.0
#: the rates a change may aim at, fastest first (1: the static plan's speed, 0: wait)
RATE_LEVELS = (1.0, 0.75, 0.5, 0.25, 0.0)
#: time step [s] of the check of the references against the predicted obstacles
CHECK_STEP = 0.1
#: an obstacle comes head-on when its velocity is within this angle of against the path [rad]
HEAD_ON_ANGLE = math.pi / 4
#: a detour's lateral shift is reached (and left) over this many metres of route per metre of shift ...
DETOUR_RAMP_PER_METRE = 1.5
#: ... and never over less than this [m]
DETOUR_MIN_RAMP = 1.5
#: extra lateral room [m] a detour leaves beyond moving_margin (the path converges on its shifted sub-goal)
DETOUR_PAD = 0.15
#: sampling of a detour's path [m] for the check against the fixed obstacles
DETOUR_CHECK_DS = 0.05
#: a detour's references stay within this fraction of the wheel-speed and torque limits over the horizon
#: (the static plan keeps SPEED_FRACTION and TORQUE_FRACTION over its whole path)
DETOUR_LIMIT_FRACTION = 0.9
#: after a step that found no free detour, none is tried again for this long [s] (steering one costs milliseconds)
DETOUR_RETRY = 0.5
#: when no plan is free, another is taken instead of the current one only if it keeps this much more clearance [m]
HYSTERESIS = 0.01
#: a rate outside [0, 1] by more than this counts as outside (rounding of the quintics)
RATE_TOL = 1e-9


# --------------------------------------------------------------------------- the time warp
def _quintic(r0: float, dr0: float, ddr0: float, r1: float, duration: float) -> np.ndarray:
    """Coefficients c (6,) of ``r(x) = sum c_i x^i``, x = u / duration in [0, 1], with r, dr/du, d2r/du2 equal to
    (r0, dr0, ddr0) at x = 0 and (r1, 0, 0) at x = 1."""
    T = duration
    a1, a2 = dr0 * T, 0.5 * ddr0 * T * T
    d = r1 - r0 - a1 - a2  # what x^3..x^5 must add to the value, slope and curvature at x = 1
    e = -(a1 + 2.0 * a2)
    f = -2.0 * a2
    return np.array([r0, a1, a2, 10.0 * d - 4.0 * e + 0.5 * f, -15.0 * d + 7.0 * e - f, 6.0 * d - 3.0 * e + 0.5 * f])


@dataclass(frozen=True)
class RatePiece:
    """From ``t0`` [s] the rate moves by a quintic from (r0, dr0 [1/s], ddr0 [1/s^2]) to ``r1`` over
    ``duration`` [s] (0: it is r1 already) and then stays at r1; ``tau0`` [s] is the warped time at t0."""

    t0: float
    duration: float
    tau0: float
    r0: float
    dr0: float
    ddr0: float
    r1: float

    def as_list(self) -> list[float]:
        return [self.t0, self.duration, self.tau0, self.r0, self.dr0, self.ddr0, self.r1]


#: the initial profile's one piece: r = 1 from t = 0 with tau = t
_NOMINAL_PIECE = RatePiece(0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 1.0)


class RateProfile:
    """The rate ``r(t) = dtau/dt`` in [0, 1], one :class:`RatePiece` after another (each until the next begins).

    :meth:`__call__` gives tau [s], r, r' [1/s] and r'' [1/s^2] at times t; the initial profile
    (:meth:`nominal`) is r = 1 from t = 0 with tau = t exactly.
    """

    def __init__(self, pieces):
        self.pieces = tuple(pieces)
        p = np.array([q.as_list() for q in self.pieces], float).reshape(-1, 7)
        self._t0, self._T, self._tau0, self._r1 = p[:, 0], p[:, 1], p[:, 2], p[:, 6]
        self._c = np.array([_quintic(q.r0, q.dr0, q.ddr0, q.r1, q.duration) for q in self.pieces]).reshape(-1, 6)
        k = np.arange(6)
        self._end_integral = self._T * np.sum(self._c / (k + 1.0), axis=1)  # integral of r over the transition

    @classmethod
    def nominal(cls) -> RateProfile:
        return cls([_NOMINAL_PIECE])

    @property
    def final_rate(self) -> float:
        return float(self._r1[-1])

    @property
    def is_nominal(self) -> bool:
        return len(self.pieces) == 1 and (self.pieces[0] is _NOMINAL_PIECE or self.pieces[0] == _NOMINAL_PIECE)

    def __call__(self, t) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        t = np.asarray(t, float)
        i = np.maximum(np.searchsorted(self._t0, t, side="right") - 1, 0)
        T, c, u = self._T[i], self._c[i], t - self._t0[i]
        inside = u < T
        if not inside.any():  # every time at a held rate (the same values as the general expressions below)
            r1 = self._r1[i]
            zero = np.zeros_like(t)
            return self._tau0[i] + (self._end_integral[i] + r1 * (u - T)), r1, zero, zero
        with np.errstate(divide="ignore", invalid="ignore"):
            x = np.where(inside, u / np.where(T > 0.0, T, 1.0), 1.0)
        powers = x[..., None] ** np.arange(7)  # x^0 .. x^6
        k = np.arange(6)
        r_in = np.sum(c * powers[..., :6], axis=-1)
        safe_T = np.where(T > 0.0, T, 1.0)
        dr_in = np.sum(c[..., 1:] * k[1:] * powers[..., :5], axis=-1) / safe_T
        ddr_in = np.sum(c[..., 2:] * (k[2:] * (k[2:] - 1.0)) * powers[..., :4], axis=-1) / (safe_T * safe_T)
        integral_in = T * np.sum(c * powers[..., 1:] / (k + 1.0), axis=-1)
        r1 = self._r1[i]
        tau = self._tau0[i] + np.where(inside, integral_in, self._end_integral[i] + r1 * (u - T))
        return (tau, np.where(inside, r_in, r1), np.where(inside, dr_in, 0.0), np.where(inside, ddr_in, 0.0))

    def changed(self, t: float, r1: float, duration: float = RATE_TIME) -> RateProfile:
        """This profile up to ``t`` [s], then a transition to ``r1`` over ``duration`` [s], continuous in
        the rate and its first two derivatives (pieces that begin at or after t are dropped)."""
        tau, r, dr, ddr = (float(v) for v in self(t))
        kept = [q for q in self.pieces if q.t0 < t]
        return RateProfile(kept + [RatePiece(float(t), float(duration), tau, r, dr, ddr, float(r1))])

    def since(self, t: float) -> RateProfile:
        """The same profile for times >= ``t`` [s] (the pieces that ended before are dropped)."""
        keep = max(int(np.searchsorted(self._t0, t, side="right")) - 1, 0)
        return self if keep == 0 else RateProfile(self.pieces[keep:])

    def within_bounds(self, piece: RatePiece, samples: int = 41) -> bool:
        """Whether the rate of ``piece`` (one of :attr:`pieces`) stays within [0, 1] over its transition."""
        if piece.duration <= 0.0:
            return -RATE_TOL <= piece.r1 <= 1.0 + RATE_TOL
        x = np.linspace(0.0, 1.0, samples)
        r = np.polyval(_quintic(piece.r0, piece.dr0, piece.ddr0, piece.r1, piece.duration)[::-1], x)
        return bool(np.all(r >= -RATE_TOL) and np.all(r <= 1.0 + RATE_TOL))

    def time_of(self, tau: float) -> float:
        """The earliest time [s] at which the warped time reaches ``tau`` [s] (inf if it never does)."""
        last = self.pieces[-1]
        end = last.t0 + last.duration
        tau_end = float(self(end)[0])
        if tau_end < tau:
            return math.inf if last.r1 <= 0.0 else end + (tau - tau_end) / last.r1
        start = self.pieces[0].t0
        grid = np.linspace(start, end, max(int((end - start) / 0.01), 2) + 1)
        reached = np.flatnonzero(self(grid)[0] >= tau)
        return float(grid[reached[0]])


@dataclass(frozen=True)
class OnlineTrajectory:
    """The virtual centre's trajectory ``s(t) = law(tau(t))`` along ``path``: :meth:`sample` as
    :meth:`wmr.virtual_structure.CentreTrajectory.sample` (so :func:`wmr.virtual_structure.references`
    takes it), with ``sd = S' r`` and ``sdd = S'' r^2 + S' r'``."""

    path: path.GeometricPath
    law: path.TimeLaw
    warp: RateProfile

    def sample(self, t) -> dict[str, np.ndarray]:
        tau, r, dr, _ = self.warp(np.asarray(t, float))
        s, sd, sdd = self.law(tau)
        return {**self.path.sample(s), "s": s, "sd": sd * r, "sdd": sdd * r * r + sd * dr}

    @property
    def arrival_time(self) -> float:
        """When the centre reaches the goal on this plan [s] (inf while it plans to wait for ever)."""
        return self.warp.time_of(self.law.duration)


# --------------------------------------------------------------------------- detours
def smoothstep(x):
    """The quintic smoothstep 10x^3 - 15x^4 + 6x^5 on [0, 1] (0 below, 1 above): flat to second order at both ends."""
    x = min(max(x, 0.0), 1.0)
    return x * x * x * (10.0 - 15.0 * x + 6.0 * x * x)


@dataclass(frozen=True)
class Shift:
    """A lateral shift of the sub-goal along the route's arc length sigma [m] (left of the route positive):
    ``before`` until ``sigma0``, to ``amplitude`` over ``ramp`` metres, held over ``hold`` metres, back to
    0 over ``ramp_back`` metres (quintic smoothsteps: the sub-goal moves smoothly)."""

    sigma0: float
    before: float
    amplitude: float
    ramp: float
    hold: float
    ramp_back: float

    @property
    def end(self) -> float:
        """Arc length [m] from which the shift is 0 again."""
        return self.sigma0 + self.ramp + self.hold + self.ramp_back

    def __call__(self, sigma: float) -> float:
        u = sigma - self.sigma0
        if u <= 0.0:
            return self.before
        if u < self.ramp:
            return self.before + (self.amplitude - self.before) * smoothstep(u / self.ramp)
        u -= self.ramp
        if u < self.hold:
            return self.amplitude
        return self.amplitude * (1.0 - smoothstep((u - self.hold) / self.ramp_back))


@dataclass(frozen=True)
class Detour:
    """One detour taken: the path is steered again from its node ``node`` with the sub-goal shifted by
    ``shift``, homing on ``aim`` (relative to the goal) at the end."""

    node: int
    shift: Shift
    aim: tuple[float, float]

    def as_list(self) -> list:
        s = self.shift
        return [self.node, s.sigma0, s.before, s.amplitude, s.ramp, s.hold, s.ramp_back, *self.aim]

    @classmethod
    def from_list(cls, v) -> Detour:
        return cls(int(v[0]), Shift(*(float(x) for x in v[1:7])), (float(v[7]), float(v[8])))


@dataclass(frozen=True)
class Moving:
    """The moving obstacles the planner sees at one step (its inputs): ``position`` (K, 2) [m],
    ``velocity`` (K, 2) [m/s], ``radius`` (K,) [m]."""

    position: np.ndarray
    velocity: np.ndarray
    radius: np.ndarray

    @classmethod
    def of(cls, position, velocity, radius) -> Moving:
        return cls(np.asarray(position, float).reshape(-1, 2), np.asarray(velocity, float).reshape(-1, 2),
                   np.asarray(radius, float).reshape(-1))

    def __len__(self) -> int:
        return len(self.radius)


@dataclass(frozen=True)
class _Candidate:
    """A plan the planner may adopt, and what its check found."""

    name: str
    warp: RateProfile
    path: path.GeometricPath
    law: path.TimeLaw
    detour: Detour | None = None
    clearance: float = math.inf  #: smallest margin left over the horizon [m] (negative: conflict)
    conflict: tuple | None = None  #: (obstacle index, check sample index) of the first conflict

    @property
    def free(self) -> bool:
        return self.clearance >= 0.0


class ReactivePlanner:
    """The virtual centre's trajectory among moving obstacles (see the module docstring).

    Parameters
    ----------
    plan : wmr.planner.Plan
        The static plan among the fixed obstacles.
    cfg : PlannerConfig
    centers, radii : (K, 2), (K,) arrays
        The fixed obstacles [m] (the plan's), for the check of a detour's path.
    commit : float
        How far ahead of the current time the references have been output [s] (the preview's
        length): nothing before ``t + commit`` changes.
    """

    def __init__(self, plan: Plan, cfg: PlannerConfig, centers, radii, commit: float):
        self.plan = plan
        self.cfg = cfg
        self.centers = np.asarray(centers, float).reshape(-1, 2)
        self.radii = np.asarray(radii, float).reshape(-1)
        self.commit = float(commit)
        self.kappa_max = max_curvature(plan.offsets, plan.params)
        o = np.asarray(plan.offsets, float)
        body = plan.params.body_radius
        self._lateral = (float(np.min(o[:, 1])) - body, float(np.max(o[:, 1])) + body)  # right, left extent [m]
        self._reach = float(np.max(np.hypot(o[:, 0], o[:, 1]))) + body
        n = int(math.ceil(cfg.prediction_horizon / CHECK_STEP - 1e-9))
        self._grid = CHECK_STEP * np.arange(n + 1)  # check times after the commit time [s]
        self.reset()

    # ------------------------------------------------------------------ state
    def reset(self) -> None:
        """Back to the static plan."""
        self.path = self.plan.trajectory.path
        self.law = self.plan.trajectory.law
        self.warp = RateProfile.nominal()
        self.detours: tuple[Detour, ...] = ()
        self.retry_at = -math.inf  # no detour is tried before this time [s]
        self.last = "static plan"
        self._places: tuple = (None, None)  # (path, route piece of each of its nodes)

    @property
    def changed(self) -> bool:
        """Whether the plan differs from the static one (until it does, the Planner outputs the static plan)."""
        return bool(self.detours) or not self.warp.is_nominal

    def trajectory(self) -> OnlineTrajectory:
        return OnlineTrajectory(self.path, self.law, self.warp)

    def preview(self, t) -> tuple[dict[str, np.ndarray], np.ndarray]:
        """(virtual-centre pose, references (N, ..., 7)) at times ``t``, as :meth:`wmr.planner.Plan.preview`."""
        c = self.trajectory().sample(np.asarray(t, float))
        return vs.centre_pose(c), vs.references(c, self.plan.offsets, self.plan.params)

    def get_state(self) -> dict:
        """A new JSON-serialisable dict: the rate pieces and the detours (the path follows from them)."""
        return {"warp": [p.as_list() for p in self.warp.pieces], "detours": [d.as_list() for d in self.detours],
                "retry_at": self.retry_at if math.isfinite(self.retry_at) else None}

    def set_state(self, state: dict) -> None:
        """Restore :meth:`get_state`: the path is steered again detour by detour (the same floats)."""
        pieces = [RatePiece(*(float(v) for v in p)) for p in state["warp"]]
        detours = [Detour.from_list(d) for d in state["detours"]]
        if not pieces:
            raise ValueError("a rate profile needs at least one piece")
        self.reset()
        for d in detours:
            tail = self._steer(d, self.path)
            if tail is None:
                raise ValueError(f"the detour {d.as_list()} cannot be steered again")
            self.path = self.path.spliced(d.node, tail)
            self.detours += (d,)
        self.law = self._law(self.path)
        self.warp = RateProfile(pieces)
        self.retry_at = -math.inf if state["retry_at"] is None else float(state["retry_at"])
        self.last = "restored"

    def _law(self, p: path.GeometricPath) -> path.TimeLaw:
        """The static plan's rest-to-rest law (its cruise speed and ramps) on path ``p``."""
        law = self.plan.trajectory.law
        return path.TimeLaw(p.length, law.speed, law.ramp)

    # ------------------------------------------------------------------ the step
    def update(self, t: float, moving: Moving) -> str:
        """Replan at time ``t`` [s] for the moving obstacles ``moving`` (their state at t); returns what was done.

        Changes take effect from ``t + commit`` on; see the module docstring for the policy."""
        t_fix = t + self.commit
        self.warp = self.warp.since(t)
        tau_fix = float(self.warp(t_fix)[0])
        if tau_fix >= self.law.duration:
            self.last = "arrived"
            return self.last
        times = t_fix + self._grid
        predicted = obstacles.predict(moving.position, moving.velocity, times - t)  # (K, M, 2)
        check = lambda c: self._checked(c, times, predicted, moving)  # noqa: E731
        keep = check(_Candidate("keep", self.warp, self.path, self.law))
        if keep.free and keep.warp.final_rate == 1.0:
            self.last = "keep"
            return self.last
        nominal = keep if keep.warp.final_rate == 1.0 else self._rate(keep, t_fix, 1.0, check)
        tried = [c for c in (keep, nominal) if c is not None]
        if nominal is not None and nominal.free:
            return self._adopt(nominal, t)
        conflicted = nominal if nominal is not None else keep
        rates = lambda: self._rates(keep, t_fix, check)  # noqa: E731
        detours = lambda: self._detours(conflicted, t, tau_fix, times, predicted, moving, check)  # noqa: E731
        head_on = conflicted.conflict is not None and self._head_on(conflicted, moving, times)
        for group in ((detours, rates) if head_on else (rates, detours)):
            for candidate in group():
                if candidate.free and candidate.detour is not None:
                    candidate = self._complete(candidate, tau_fix)  # steered to the goal, or None
                    if candidate is None:
                        continue
                if candidate.free:
                    return self._adopt(candidate, t)
                tried.append(candidate)
        best = max(tried, key=lambda c: c.clearance)  # the first of equals: keep, then the order above
        if best.clearance < keep.clearance + HYSTERESIS:
            best = keep
        elif best.detour is not None:
            best = self._complete(best, tau_fix) or keep
        return self._adopt(best, t, free=False)

    def _adopt(self, c: _Candidate, t: float, free: bool = True) -> str:
        self.warp, self.path, self.law = c.warp.since(t), c.path, c.law
        if c.detour is not None:
            self.detours += (c.detour,)
            self.retry_at = -math.inf
        self.last = c.name if free else f"{c.name} (least conflict: margin {c.clearance:.3f} m short)"
        return self.last

    # ------------------------------------------------------------------ checks
    def _checked(self, c: _Candidate, times, predicted, moving: Moving) -> _Candidate:
        """``c`` with its clearance over the horizon (and, if it ends at rest, along every obstacle's ray)."""
        if len(moving) == 0:
            return c
        ref = vs.reference_positions(OnlineTrajectory(c.path, c.law, c.warp).sample(times), self.plan.offsets,
                                     self.plan.params)  # (N, M, 2)
        reach = moving.radius + self.plan.params.body_radius + self.cfg.moving_margin  # (K,)
        diff = ref[:, None] - predicted[None]  # (N, K, M, 2)
        worst = np.min(np.hypot(diff[..., 0], diff[..., 1]), axis=0) - reach[:, None]  # (K, M)
        clearance = float(np.min(worst))
        conflict = None
        if clearance < 0.0:
            m = int(np.argmax(np.any(worst < 0.0, axis=0)))
            conflict = (int(np.argmin(worst[:, m])), m)
        if c.warp.final_rate == 0.0:
            clearance = min(clearance, self._waiting_clearance(ref[:, -1], predicted[:, -1], moving, reach))
        return replace(c, clearance=clearance, conflict=conflict)

    @staticmethod
    def _waiting_clearance(bodies, start, moving: Moving, reach) -> float:
        """Smallest margin [m] between bodies (N, 2) at rest and every obstacle's predicted ray from ``start`` (K, 2)."""
        rel = bodies[:, None, :] - start[None]  # (N, K, 2)
        v = moving.velocity[None]
        vv = np.sum(v * v, axis=-1)
        along = np.maximum(np.sum(rel * v, axis=-1), 0.0) / np.where(vv > 0.0, vv, 1.0)
        closest = rel - along[..., None] * v
        return float(np.min(np.hypot(closest[..., 0], closest[..., 1]) - reach[None]))

    def _head_on(self, c: _Candidate, moving: Moving, times) -> bool:
        """Whether the obstacle of ``c``'s first conflict moves within :data:`HEAD_ON_ANGLE` of against the path there."""
        k, m = c.conflict
        v = moving.velocity[k]
        speed = math.hypot(*v)
        if speed == 0.0:
            return False
        phi = float(OnlineTrajectory(c.path, c.law, c.warp).sample(times[m])["phi"])
        return -(v[0] * math.cos(phi) + v[1] * math.sin(phi)) >= math.cos(HEAD_ON_ANGLE) * speed

    # ------------------------------------------------------------------ rate candidates
    def _rate(self, keep: _Candidate, t_fix: float, r1: float, check) -> _Candidate | None:
        warp = keep.warp.changed(t_fix, r1)
        if not warp.within_bounds(warp.pieces[-1]):
            return None
        return check(replace(keep, name=f"rate {r1:g}", warp=warp))

    def _rates(self, keep: _Candidate, t_fix: float, check):
        """The lower :data:`RATE_LEVELS`, fastest first, with ``keep`` at its place (before a new change to its rate)."""
        kept = False
        for r1 in RATE_LEVELS[1:]:
            if not kept and keep.warp.final_rate >= r1:
                kept = True
                yield keep
                if keep.warp.final_rate == r1:
                    continue
            candidate = self._rate(keep, t_fix, r1, check)
            if candidate is not None:
                yield candidate
        if not kept:
            yield keep

    # ------------------------------------------------------------------ detours
    def _detours(self, c: _Candidate, t: float, tau_fix: float, times, predicted, moving: Moving, check):
        """Free detours on either side of the obstacle of ``c``'s first conflict (the smaller shift first), at
        ``c``'s rate, each steered to the goal; nothing when there is no room for one, or when one was tried
        less than :data:`DETOUR_RETRY` ago and none was free."""
        if c.conflict is None or t < self.retry_at:
            return
        self.retry_at = t + DETOUR_RETRY  # cleared when a detour is taken
        start = self._detour_start(tau_fix)
        if start is None:
            return
        node, sigma_node = start
        rt, ell = self.plan.route, self.cfg.lookahead
        k, m = c.conflict
        q = predicted[k, m]
        sigma_q, j, px, py = rt.project(float(q[0]), float(q[1]), 0, len(rt.pieces))
        ux, uy = rt.tangent(sigma_q, j)
        e_q = (q[0] - px) * -uy + (q[1] - py) * ux  # the obstacle's place left of the route [m]
        room = moving.radius[k] + self.cfg.moving_margin + DETOUR_PAD
        sigma0 = sigma_node + ell
        before = self.detours[-1].shift(sigma0) if self.detours else 0.0
        hold_end = self._passed(sigma_node, moving, k) + ell
        aim = self.detours[-1].aim if self.detours else self.plan.aim
        ahead = float(self.law(tau_fix)[0]) + self.law.speed * self.cfg.prediction_horizon + 1.0
        for amplitude in sorted((e_q + room - self._lateral[0], e_q - room - self._lateral[1]), key=abs):
            ramp = max(DETOUR_MIN_RAMP, DETOUR_RAMP_PER_METRE * abs(amplitude - before))
            back = max(DETOUR_MIN_RAMP, DETOUR_RAMP_PER_METRE * abs(amplitude))
            shift = Shift(float(sigma0), float(before), float(amplitude), float(ramp),
                          float(max(hold_end - sigma0 - ramp, 0.0)), float(back))
            if shift.end > rt.length - 2.0 * ell:
                continue  # the shift must be over before the sub-goal slides onto the goal
            detour = Detour(node, shift, aim)
            piece = self._steer(detour, self.path, ahead - float(self.path.s[node]))
            if piece is None:
                continue
            side = "left" if amplitude > before else "right"
            candidate = check(_Candidate(f"detour {side} to {amplitude:+.2f} m", c.warp,
                                         self.path.spliced(node, piece), self.law, detour))
            if self._fits(candidate, node, times):
                yield candidate

    def _detour_start(self, tau_fix: float) -> tuple[int, float] | None:
        """(node, route arc length [m] of it) of the first path node beyond the committed stretch, or None
        when the committed stretch reaches into the final ramp (no detour there)."""
        p, law = self.path, self.law
        if tau_fix >= law.duration - law.ramp:
            return None
        node = int(math.ceil(float(law(tau_fix)[0]) / float(p.s[1] - p.s[0]))) + 2
        if node >= len(p.s) - 2:
            return None
        return node, self._route_place(p, node)[0]

    def _route_place(self, p: path.GeometricPath, node: int) -> tuple[float, int]:
        """(route arc length [m], route piece) of the projection of node ``node`` of path ``p``, searched node by
        node along the path from its start, as the guide that steered it did."""
        rt = self.plan.route
        if self._places[0] is not p:  # once per path: the projection of every node, as the guide found it
            pieces, piece = np.zeros(len(p.x), int), 0
            for i, (x, y) in enumerate(zip(p.x.tolist(), p.y.tolist())):
                piece = pieces[i] = rt.project(x, y, piece)[1]
            self._places = (p, pieces)
        before = int(self._places[1][node - 1]) if node > 0 else 0
        sigma, piece, _, _ = rt.project(float(p.x[node]), float(p.y[node]), before)
        return sigma, piece

    def _passed(self, sigma_node: float, moving: Moving, k: int) -> float:
        """Route arc length [m] at which the centre, at the static plan's speed, has left obstacle k behind by the
        formation's reach, the obstacle moving as predicted along the route."""
        rt = self.plan.route
        q, v = moving.position[k], moving.velocity[k]
        sigma_o, j, _, _ = rt.project(float(q[0]), float(q[1]), 0, len(rt.pieces))
        ux, uy = rt.tangent(sigma_o, j)
        towards = -(v[0] * ux + v[1] * uy)  # its speed along the route, towards the formation [m/s]
        speed = self.law.speed
        distance = sigma_o - sigma_node + self._reach + moving.radius[k] + self.cfg.moving_margin
        return sigma_node + speed * max(distance, 0.0) / max(speed + towards, 0.25 * speed)

    def _steer(self, d: Detour, base: path.GeometricPath, length: float | None = None,
               ) -> path.GeometricPath | None:
        """The path steered from node ``d.node`` of ``base`` with ``d``'s shift, homing on ``d.aim``: ``length`` [m] of
        it, or to the goal; None when the steering fails."""
        steering, plan, j = self.plan.steering, self.plan, d.node
        pose = (float(base.x[j]), float(base.y[j]), float(base.phi[j]))
        guide = RouteGuide(plan.route, plan.offsets, plan.field, self.cfg.lookahead, steering, d.aim, d.shift,
                           self._route_place(base, j)[1])
        cap = None if length is None else max(length, 2.0 * steering.ds)
        try:
            return path.steer_path(guide.force, pose, self.cfg.goal, self.kappa_max, steering, guide.progress,
                                   plan.route.length, base.lags(j, steering.lag), max_length=cap)
        except path.PlanningError:
            return None

    def _fits(self, c: _Candidate, node: int, times=None) -> bool:
        """Whether the new part of ``c``'s path keeps every reference body ``margin`` from the fixed obstacles, and
        (given the check ``times``) its references within :data:`DETOUR_LIMIT_FRACTION` of the wheel-speed and torque
        limits over them."""
        p, params = c.path, self.plan.params
        if len(self.centers):
            s = np.arange(float(p.s[node]), p.length, DETOUR_CHECK_DS)
            zero = np.zeros_like(s)
            ref = vs.reference_positions({**p.sample(s), "s": s, "sd": zero, "sdd": zero}, self.plan.offsets, params)
            diff = ref[:, :, None] - self.centers[None, None]  # (N, S, K, 2)
            if np.min(np.hypot(diff[..., 0], diff[..., 1]) - self.radii - params.body_radius) < self.cfg.margin:
                return False
        if times is None:
            return True
        ref = vs.references(OnlineTrajectory(p, c.law, c.warp).sample(times), self.plan.offsets, params)
        return bool(np.max(np.abs(ref[..., 3:5])) <= DETOUR_LIMIT_FRACTION * params.max_wheel_speed
                    and np.max(np.abs(ref[..., 5:7])) <= DETOUR_LIMIT_FRACTION * params.max_torque)

    def _complete(self, c: _Candidate, tau_fix: float) -> _Candidate | None:
        """The detour of ``c`` steered to the goal (the homing corrected as the static plan's is, if needed) with its
        time law, or None when it does not reach the goal, comes too near a fixed obstacle or changes the committed
        stretch's time law."""
        d = c.detour
        tail = self._steer(d, self.path)
        if tail is None:
            try:
                tail, aim = steer_to_goal(self.cfg, self.plan.route, self.plan.offsets, self.plan.field, self.kappa_max,
                                          self.plan.steering, self._restart_of(d, self.path), d.aim)
            except path.PlanningError:
                return None
            d = replace(d, aim=aim)
        full = self.path.spliced(d.node, tail)
        law = self._law(full)
        if tau_fix >= law.duration - law.ramp or not self._fits(replace(c, path=full, law=law), d.node):
            return None
        return replace(c, path=full, law=law, detour=d)

    def _restart_of(self, d: Detour, base: path.GeometricPath) -> tuple:
        """The ``restart`` argument of :func:`wmr.planner.steer_to_goal` for detour ``d`` of path ``base``."""
        j = d.node
        return ((float(base.x[j]), float(base.y[j]), float(base.phi[j])), base.lags(j, self.plan.steering.lag),
                self._route_place(base, j)[1], d.shift)

    def step(self, t: float, moving: Moving) -> str:
        """What the Planner FMU does at its step from ``t`` [s]: :meth:`update` while a moving obstacle is present
        or the plan has changed, nothing otherwise (the static plan, untouched)."""
        if len(moving) or self.changed:
            return self.update(t, moving)
        return self.last


def rollout(rp: ReactivePlanner, moving_at, h: float, t_max: float, log=None) -> float:
    """Run ``rp`` as the Planner FMU runs in a co-simulation with the Obstacle FMUs, and return the arrival time [s].

    At every step ``t = k h`` the planner sees the obstacles as the Obstacle FMUs output them at that
    communication point (``moving_at(time)`` -> :class:`Moving`, at time 0 and then at ``t_prev + h``, the
    time the Obstacle FMU's step computed them for); stops once the committed stretch reaches the goal (the
    arrival is then fixed) or at ``t_max`` [s] (returns inf).  ``log(t, what)`` receives every decision.
    """
    seen = 0.0
    k = 0
    while True:
        t = k * h
        if t >= t_max:
            return math.inf
        what = rp.step(t, moving_at(seen))
        if log is not None:
            log(t, what)
        if float(rp.warp(t + rp.commit)[0]) >= rp.law.duration:
            return rp.trajectory().arrival_time
        seen = t + h
        k += 1
