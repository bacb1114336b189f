"""The virtual-centre planner: APF path with local-minimum escape, timing, references.

:func:`plan` is the one entry point used by the Planner FMU, the orchestrator
and the tests.  It builds the formation field (:mod:`wmr.apf`), integrates the
steered virtual centre for both senses of circulation (:mod:`wmr.path`),
rejects paths on which any robot's reference body would touch an obstacle,
keeps the shortest remaining one, and chooses the cruise speed so that every
robot's reference wheel speed stays within ``SPEED_FRACTION`` of its limit and
its feedforward torque within ``TORQUE_FRACTION`` of its limit.
"""
from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

from . import apf, path, virtual_structure as vs
from .config import PlannerConfig
from .params import RobotParams

SPEED_FRACTION = 0.8  #: reference wheel speeds stay below this fraction of the limit
TORQUE_FRACTION = 0.6  #: feedforward torques stay below this fraction of the limit
KAPPA_FRACTION = 0.8  #: turning radius >= formation radius / KAPPA_FRACTION
CHECK_DT = 0.02  #: time grid [s] for the clearance and limit checks
#: longest arrival time a plan may have [s] (a run is at most 200 000 steps; 10 000 s at Ts = 0.05 s)
MAX_ARRIVAL_TIME = 10_000.0


@dataclass(frozen=True)
class Plan:
    """Result of :func:`plan`.

    Attributes
    ----------
    trajectory : CentreTrajectory
    offsets : (N, 2) array  formation offsets [m]
    params : RobotParams
    min_clearance : float  smallest reference clearance body-to-obstacle over robots and time [m]
    candidates : dict  sense -> path length [m] or the reason the sense was rejected
    """

    trajectory: vs.CentreTrajectory
    offsets: np.ndarray
    params: RobotParams
    min_clearance: float
    candidates: dict

    @property
    def arrival_time(self) -> float:
        return self.trajectory.arrival_time

    def reference(self, robot: int, t) -> np.ndarray:
        """Reference (..., 7) of robot ``robot`` at times ``t``; see :func:`wmr.virtual_structure.robot_reference`."""
        return vs.robot_reference(self.trajectory, self.offsets[robot], self.params, t)

    def references(self, t) -> np.ndarray:
        """References (N, ..., 7) of every robot at times ``t``, row i equal to
        :meth:`reference` of robot i, from one evaluation of the time law and the path."""
        return vs.robot_references(self.trajectory, self.offsets, self.params, t)

    def preview(self, t) -> tuple[dict[str, np.ndarray], np.ndarray]:
        """(virtual-centre pose, as ``trajectory.pose(t)``, and :meth:`references`) at times
        ``t``, from one evaluation of the time law and the path."""
        c = self.trajectory.sample(np.asarray(t, float))
        return vs.centre_pose(c), vs.references(c, self.offsets, self.params)


def formation_radius(offsets) -> float:
    """R of eq. 55 [m]."""
    o = np.asarray(offsets, float).reshape(-1, 2)
    return float(np.max(np.hypot(o[:, 0], o[:, 1]))) if len(o) else 0.0


def build_field(cfg: PlannerConfig, centers, radii, p: RobotParams, extra=0.0) -> apf.Field:
    """Formation field; obstacle k's clearance disc is r_k + body_radius + margin + extra_k."""
    radii = np.asarray(radii, float).reshape(-1)
    return apf.Field.build(cfg.goal, centers, radii + p.body_radius + cfg.margin + extra, cfg.influence,
                           cfg.xi, cfg.eta, cfg.n, cfg.saturation_distance)


def reference_clearances(traj: vs.CentreTrajectory, offsets, p: RobotParams, centers, radii,
                         t: np.ndarray) -> np.ndarray:
    """Per obstacle, the smallest distance between a robot body on its reference and it [m]."""
    centers = np.asarray(centers, float).reshape(-1, 2)
    worst = np.full(len(centers), np.inf)
    for ref in vs.robot_references(traj, offsets, p, t):
        d = np.hypot(ref[:, 0, None] - centers[:, 0], ref[:, 1, None] - centers[:, 1])
        worst = np.minimum(worst, np.min(d - np.asarray(radii) - p.body_radius, axis=0))
    return worst


def _timing(geo: path.GeometricPath, offsets, p: RobotParams, cfg: PlannerConfig) -> path.TimeLaw:
    """Cruise speed such that every reference wheel speed and torque is within its fraction.

    Raises path.PlanningError when the arrival time would exceed :data:`MAX_ARRIVAL_TIME`
    (before sampling the references on a grid that long)."""
    speed = cfg.cruise_speed
    for _ in range(20):
        law = path.TimeLaw(geo.length, speed, cfg.ramp_time)
        if not law.duration <= MAX_ARRIVAL_TIME:
            raise path.PlanningError(
                f"the virtual centre would need {law.duration:.3g} s (more than {MAX_ARRIVAL_TIME:g} s) for "
                f"its {geo.length:.3g} m path at a cruise speed of {law.speed:.3g} m/s, the fastest that keeps "
                f"every reference within {SPEED_FRACTION:g} of the wheel-speed and {TORQUE_FRACTION:g} of the "
                "torque limits")
        traj = vs.CentreTrajectory(geo, law)
        t = np.arange(0.0, law.duration + CHECK_DT, CHECK_DT)
        ref = vs.robot_references(traj, offsets, p, t)
        w_max = float(np.max(np.abs(ref[..., 3:5])))
        tau_max = float(np.max(np.abs(ref[..., 5:7])))
        scale = min(SPEED_FRACTION * p.max_wheel_speed / max(w_max, 1e-12),
                    np.sqrt(TORQUE_FRACTION * p.max_torque / max(tau_max, 1e-12)))
        if scale >= 1.0:
            return law
        speed = law.speed * scale * 0.98
    return law


#: rounds of obstacle inflation when a robot's reference comes closer than the margin
INFLATION_ROUNDS = 6


def _plan_sense(cfg, centers, radii, offsets, p, sense, kappa_max, steering):
    """Plan for one sense of circulation.  Where a robot's reference body comes
    closer to obstacle k than ``cfg.margin`` (the structure swings its tail
    while turning away from an obstacle, which a field acting on translations
    does not see), obstacle k's clearance disc grows by the shortfall and the
    path is planned again, for at most INFLATION_ROUNDS rounds."""
    extra = np.zeros(len(centers))
    for _ in range(INFLATION_ROUNDS):
        fld = build_field(cfg, centers, radii, p, extra)

        force = apf.formation_force_function(offsets, fld, cfg.vortex, sense)
        geo = path.steer_path(force, cfg.start, cfg.goal, kappa_max, steering, sense)
        law = _timing(geo, offsets, p, cfg)
        traj = vs.CentreTrajectory(geo, law)
        t = np.arange(0.0, law.duration + CHECK_DT, CHECK_DT)
        clear = reference_clearances(traj, offsets, p, centers, radii, t)
        short = cfg.margin - clear
        if len(clear) == 0 or np.all(short <= 0.0):
            return traj, float(np.min(clear, initial=np.inf))
        extra = extra + np.where(short > 0.0, short + 0.05, 0.0)
    raise path.PlanningError(
        f"a robot's reference comes within {float(np.min(clear)):.3f} m of an obstacle "
        f"after {INFLATION_ROUNDS} rounds of inflation")


def plan(cfg: PlannerConfig, centers, radii, offsets, p: RobotParams,
         steering: path.SteeringParams = path.SteeringParams()) -> Plan:
    """Plan the virtual centre's trajectory and every robot's reference.

    Parameters
    ----------
    cfg : PlannerConfig
    centers : (K, 2) obstacle centres [m];  radii : (K,) obstacle radii [m]
    offsets : (N, 2) formation offsets (Table 2) [m]
    p : RobotParams

    Raises
    ------
    path.PlanningError
        If neither sense of circulation gives a path to the goal on which every
        robot's reference body keeps ``cfg.margin`` from every obstacle.
    """
    centers = np.asarray(centers, float).reshape(-1, 2)
    radii = np.asarray(radii, float).reshape(-1)
    offsets = np.asarray(offsets, float).reshape(-1, 2)
    kappa_max = KAPPA_FRACTION / max(formation_radius(offsets), p.body_radius)
    senses = (1, -1) if len(centers) and cfg.vortex > 0 else (1,)
    candidates: dict = {}
    best = None
    for sense in senses:
        try:
            traj, clearance = _plan_sense(cfg, centers, radii, offsets, p, sense, kappa_max, steering)
        except path.PlanningError as exc:
            candidates[sense] = str(exc)
            continue
        candidates[sense] = traj.path.length
        if best is None or traj.path.length < best[0].path.length:
            best = (traj, clearance)
    if best is None:
        reasons = "; ".join(f"{'counter-clockwise' if s > 0 else 'clockwise'}: {r}" for s, r in candidates.items())
        raise path.PlanningError(f"no collision-free path to the goal ({reasons})")
    return Plan(best[0], offsets, p, best[1], candidates)


@functools.lru_cache(maxsize=8)
def _plan_cached(cfg, centers, radii, offsets, p):
    return plan(cfg, np.array(centers), np.array(radii), np.array(offsets), p)


def plan_cached(cfg: PlannerConfig, centers, radii, offsets, p: RobotParams) -> Plan:
    """:func:`plan` with an in-process cache: the orchestrator (for the automatic stop
    time) and every Planner FMU instance in the same process share one computation."""
    key = lambda a, n: tuple(tuple(float(v) for v in row) for row in np.asarray(a, float).reshape(-1, n))
    return _plan_cached(cfg, key(centers, 2), tuple(float(r) for r in np.ravel(radii)), key(offsets, 2), p)
