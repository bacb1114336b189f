"""Planner FMU: the virtual centre's path and every robot's reference (see docs/design.md).

A thin adapter on :func:`wmr.planner.plan_cached` and :class:`wmr.replan.ReactivePlanner`.  The
static plan (among the fixed obstacles, parameters) is computed once, at the end of
initialisation; each communication point then outputs the virtual centre's pose and, for
every robot, its reference (pose, wheel speeds, feedforward torques) now and ``PREVIEW - 1``
samples ahead, ``preview_step`` seconds apart.

Moving obstacles are inputs: ``moving<k>_x``, ``_y`` [m], ``_vx``, ``_vy`` [m/s], ``_r`` [m] for
k = 1..:data:`wmr.obstacles.MAX_MOVING` (from Obstacle FMUs); one whose radius is 0 (the default)
is not there.  While one is there, or the plan has changed, every step replans online
(:meth:`wmr.replan.ReactivePlanner.step`, changes after the preview already output); with none,
the outputs are the static plan's, as before.

The static plan's outputs are a function of the output time alone: they are evaluated for
:data:`AHEAD` communication points of the master's grid ``t0 + k h`` at once (one vectorised
evaluation at the distinct sample times of their previews, the same floats sample by sample),
and a step whose output time is one of them gathers its row; any other time (another grid, a
restored instance) is evaluated alone.

Hidden state (FMU get/set state): the online planner's (its rate profile and detours,
:meth:`wmr.replan.ReactivePlanner.get_state`).  The static plan is a function of the
parameters; a restored instance whose parameters differ from those it was set up with (e.g. a
fresh one) recomputes it in ``setup`` (``plan_cached``).
"""
from __future__ import annotations

import numpy as np

from controllers.interface import MAX_OBSTACLES, MAX_ROBOTS, PREVIEW, REF_SIGNALS, REF_UNITS, planner_ref_array
from fmus.base import FormationSlave, span_of
from wmr import obstacles
from wmr.config import PlannerConfig
from wmr.planner import plan_cached
from wmr.replan import Moving, ReactivePlanner

_PLANNER = PlannerConfig()
#: communication points whose static-plan outputs one evaluation computes (12.8 s at Ts = 0.05 s):
#: on the paper's plan one batch of 256 took ~0.7 ms, of 32 ~0.3 ms (~3 against ~10 us per step);
#: batches of 512 or 1056 were no cheaper per step over the whole paper run (larger tables)
AHEAD = 256

_GAINS = (
    ("xi", "1", "Attractive scaling xi (eq. 49)"),
    ("eta", "1", "Repulsive scaling eta (eq. 52)"),
    ("n", "1", "Exponent n of the goal-distance factor rho_g^n (eq. 52)"),
    ("saturation_distance", "m", "Distance d beyond which the attraction saturates (eq. 49)"),
    ("influence", "m", "Influence range rho_0 of each obstacle beyond its clearance disc"),
    ("margin", "m", "Clearance every robot's reference keeps from every obstacle"),
    ("lookahead", "m", "Distance of the APF's sub-goal ahead of the virtual centre along the route"),
    ("cruise_speed", "m/s", "Top speed of the virtual centre"),
    ("ramp_time", "s", "Duration of the smooth start and stop"),
    ("moving_margin", "m", "Clearance every robot's reference keeps from every moving obstacle's predicted position"),
    ("prediction_horizon", "s", "How far ahead every moving obstacle is predicted and checked against"),
)
_POSE = (("x", "m", "x position"), ("y", "m", "y position"), ("phi", "rad", "heading"))

class Planner(FormationSlave):
    """Virtual-centre planner (shortest disc route followed in the APF) and virtual-structure references."""

    description = ("Virtual-centre path: the shortest route of the formation's disc among the obstacles, "
                   "followed in the artificial potential field (eqs. 47-53); per-robot references by eq. 42 "
                   "and flatness")

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self._robot = self.add_robot_parameters()
        self._start = [self.add_real(f"start_{s}", "parameter", u, f"Virtual-centre start {d} [{u}]", v)
                       for (s, u, d), v in zip(_POSE, _PLANNER.start)]
        self._goal = [self.add_real(f"goal_{s}", "parameter", u, f"Virtual-centre goal {d} [{u}]", v)
                      for (s, u, d), v in zip(_POSE[:2], _PLANNER.goal)]
        self._gains = {n: self.add_real(n, "parameter", u, f"{d} [{u}]", getattr(_PLANNER, n))
                       for n, u, d in _GAINS}
        self.add_integer("n_obstacles", "parameter", "Number of obstacles in use (<= 32)")
        self._obs = [self.add_real_array(f"obs_{c}", MAX_OBSTACLES, "parameter", "m", f"Obstacle {d} [m]")
                     for c, d in (("x", "centre x"), ("y", "centre y"), ("r", "radius"))]
        self.add_integer("n_robots", "parameter", "Number of robots in the formation (1..8)", start=1)
        self._offsets = [self.add_real_array(f"offset_{c}", MAX_ROBOTS, "parameter", "m",
                                             f"Formation offset {c} of each robot in the virtual-centre frame [m]")
                         for c in ("x", "y")]
        self._preview_step = self.add_real("preview_step", "parameter", "s",
                                           "Time between reference preview samples [s]", 0.05)
        self._vc = [self.add_real(f"vc_{s}", "output", u, f"Virtual-centre {d} [{u}]") for s, u, d in _POSE]
        self._vc_v = self.add_real("vc_v", "output", "m/s", "Virtual-centre speed [m/s]")
        self._vc_omega = self.add_real("vc_omega", "output", "rad/s", "Virtual-centre yaw rate [rad/s]")
        self._arrival = self.add_real("arrival_time", "output", "s",
                                      "Time at which the virtual centre reaches the goal on the current plan [s] "
                                      "(-1 while it waits for a moving obstacle with no time to go on)")
        self._moving = np.array([[self.add_real(obstacles.planner_port(k, name), "input", unit,
                                                f"Moving obstacle {k + 1}: {what} [{unit}] (radius 0: none)")
                                  for name, unit, what in obstacles.STATE_SIGNALS]
                                 for k in range(obstacles.MAX_MOVING)])
        self._moving_radius = self._moving[:, 4].copy()
        self._ref = []  # per robot: (7, PREVIEW) buffer indices
        for i in range(MAX_ROBOTS):
            rows = []
            for s, u in zip(REF_SIGNALS, REF_UNITS):
                sl = self.add_real_array(planner_ref_array(i, s), PREVIEW, "output", u,
                                         f"Robot {i + 1} reference {s} [{u}], sample k+1 at t + k*preview_step")
                rows.append(np.arange(sl.start, sl.stop))
            self._ref.append(np.array(rows))
        self.plan = None
        self.online: ReactivePlanner | None = None
        self.n_robots = 0
        self._start_time = 0.0  # the master's grid t0 + k h (setup_experiment)
        # buffer indices (a slice where they are one) of the centre pose and the arrival time, and
        # of the references: robot, signal, sample (the order of _ref)
        self._head_out: slice | np.ndarray = slice(0)
        self._ref_out: slice | np.ndarray = slice(0)
        self._batch: _Batch | None = None  # the static plan's outputs at the output times of _ahead
        self._ahead: dict[float, int] = {}  # output time -> its row of _batch

    def setup_experiment(self, start_time: float, stop_time=None, tolerance=None) -> None:
        super().setup_experiment(start_time, stop_time, tolerance)
        self._start_time = float(start_time)

    def setup(self) -> None:
        """Validate the parameters and compute the plan."""
        p = self.robot_params(self._robot)
        cfg = PlannerConfig(start=tuple(float(self.r[i]) for i in self._start),
                            goal=tuple(float(self.r[i]) for i in self._goal),
                            **{n: float(self.r[i]) for n, i in self._gains.items()})
        k = int(self.iv["n_obstacles"])
        n = int(self.iv["n_robots"])
        if not 0 <= k <= MAX_OBSTACLES:
            raise ValueError(f"n_obstacles must be 0..{MAX_OBSTACLES}, got {k}")
        if not 1 <= n <= MAX_ROBOTS:
            raise ValueError(f"n_robots must be 1..{MAX_ROBOTS}, got {n}")
        ox, oy, orad = (self.r[sl][:k] for sl in self._obs)
        if (orad <= 0).any():
            raise ValueError(f"obstacle radii must be > 0, got {orad.tolist()}")
        if not self.r[self._preview_step] > 0:
            raise ValueError("preview_step must be > 0")
        offsets = np.stack([self.r[self._offsets[0]][:n], self.r[self._offsets[1]][:n]], axis=1)
        centers = np.stack([ox, oy], axis=1)
        self.plan = plan_cached(cfg, centers, orad, offsets, p)
        self.online = ReactivePlanner(self.plan, cfg, centers, orad, (PREVIEW - 1) * self.r[self._preview_step])
        self.n_robots = n
        self._head_out = _block([*self._vc, self._vc_v, self._vc_omega, self._arrival])
        self._ref_out = _block(np.concatenate([self._ref[i].ravel() for i in range(n)]))
        self._ahead = {}
        self._write(0.0)

    def get_hidden_state(self) -> dict:
        """The online planner's state (a new dict)."""
        return self.online.get_state()

    def set_hidden_state(self, state: dict) -> None:
        self.online.set_state(state)

    def step(self, t: float, h: float) -> None:
        """Replan for the moving obstacles present (their state at ``t``), then output at ``t + h``."""
        if np.count_nonzero(self.r[self._moving_radius]):  # one there (or a bad radius): read them all
            state = self.r[self._moving]  # (MAX_MOVING, 5): x, y, vx, vy, r
            if (state[:, 4] < 0).any():
                raise ValueError(f"moving obstacle radii must be >= 0, got {state[:, 4].tolist()}")
            present = state[state[:, 4] > 0]
            moving = Moving.of(present[:, :2], present[:, 2:4], present[:, 4])
        else:
            moving = _NO_MOVING
        self.online.step(t, moving)
        self._write(t + h, (t, h))

    def _write(self, t: float, step: tuple[float, float] | None = None) -> None:
        """Outputs at time ``t``: centre pose and every robot's reference preview
        (one evaluation of the plan for all robots and preview samples; sample 0 is at ``t``).

        After the step ``(t_k, h)`` (``t = t_k + h``) from a point of the grid ``t0 + k h``, the
        static plan's outputs for the next :data:`AHEAD` steps are evaluated with these
        (:meth:`_evaluate_static`)."""
        if self.online.changed:
            pose, refs = self.online.preview(self._preview_times([t]))
            # one output time: its samples are the preview's, in order
            self._put(*_Batch.of(_flat(pose), refs.reshape(len(refs), PREVIEW, -1),
                                 self.online.trajectory().arrival_time, np.arange(PREVIEW).reshape(1, PREVIEW),
                                 self.n_robots).row(0))
            return
        j = self._ahead.get(t)
        if j is None:
            j = self._evaluate_static(t, step)
        self._put(*self._batch.row(j))

    def _put(self, head: np.ndarray, refs: np.ndarray) -> None:
        self.r[self._head_out] = head
        self.r[self._ref_out] = refs

    def _preview_times(self, t):
        """Preview sample times: (..., PREVIEW) for output times ``t`` (...)."""
        return np.asarray(t, float)[..., None] + self.r[self._preview_step] * np.arange(PREVIEW)

    def _evaluate_static(self, t: float, step: tuple[float, float] | None) -> int:
        """Evaluate the static plan's outputs at time ``t`` and, when ``t`` ends the step ``(t_k, h)``
        from ``t_k = t0 + k h``, at the ends of the next steps of that grid too (:attr:`_batch`, its
        rows by output time in :attr:`_ahead`); the row of ``t``."""
        t0 = self._start_time
        times = np.array([t])
        if step is not None:
            tk, h = step
            k = round((tk - t0) / h)
            if t0 + k * h == tk and tk + h == t:
                # the output times of the steps from t0 + k h, t0 + (k + 1) h, ..., as the master computes them
                times = np.array([(t0 + j * h) + h for j in range(k, k + AHEAD)])
        # the plan at each distinct sample time once (the steps' previews overlap: a sample time
        # of one step's is mostly one of the next steps' too, the same float or nearly)
        distinct, at = np.unique(self._preview_times(times), return_inverse=True)
        pose, refs = self.plan.preview(distinct)
        self._batch = _Batch.of(pose, refs, self.plan.arrival_time, at.reshape(len(times), PREVIEW), self.n_robots)
        self._ahead = {time: j for j, time in enumerate(times.tolist())}
        return 0


class _Batch:
    """Output rows from a preview at U times."""

    def __init__(self, head: np.ndarray, table: np.ndarray, index: np.ndarray):
        self.head = head  #: (B, 6) centre pose and arrival time, in the order of Planner._head_out
        self.table = table  #: (N * U * 7,) the references at the U times: robot, time, signal
        self.index = index  #: (B, N * 7 * PREVIEW) a row's references in the table: robot, signal, sample

    @classmethod
    def of(cls, pose: dict, refs: np.ndarray, arrival: float, at: np.ndarray, n: int) -> _Batch:
        """From the preview's ``pose`` (U,) arrays and references ``refs`` (>= n, U, 7) of ``n``
        robots at U times: row b's preview sample k is that at time ``at[b, k]`` (B, PREVIEW)."""
        head = np.empty((at.shape[0], 6))
        now = at[:, 0]
        for c, name in enumerate(("x", "y", "phi", "v", "omega")):
            head[:, c] = pose[name][now]
        head[:, 5] = arrival if np.isfinite(arrival) else -1.0
        u, m = refs.shape[1], refs.shape[2]
        # a row's references are then one gather, in the order of the outputs (robot, signal, sample)
        signal = np.arange(n)[:, None] * (u * m) + np.arange(m)
        index = signal[None, :, :, None] + m * at[:, None, None, :]
        return cls(head, np.ascontiguousarray(refs[:n]).reshape(-1), index.reshape(at.shape[0], -1))

    def row(self, b: int) -> tuple[np.ndarray, np.ndarray]:
        """(head (6,), references (N * 7 * PREVIEW,)) of row ``b``."""
        return self.head[b], self.table.take(self.index[b])


def _block(indices) -> slice | np.ndarray:
    """Buffer ``indices`` as a slice where they are consecutive (a cheaper write), else as an array."""
    span = span_of(indices)
    return np.asarray(indices, np.intp) if span is None else span


def _flat(pose: dict) -> dict:
    """A preview's pose arrays as one axis (views)."""
    return {k: v.reshape(-1) for k, v in pose.items()}


#: no moving obstacle (the inputs' radii all 0)
_NO_MOVING = Moving.of(np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0))
