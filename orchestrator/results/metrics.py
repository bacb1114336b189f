"""Metrics of one co-simulation run, computed from its recorded columns.

A run is read into a :class:`RunTable` (from the master's
:class:`~orchestrator.cosim.recorder.MemoryRecorder` or from ``trajectories.csv``)
and reduced by :func:`compute_metrics` to a plain, JSON-serialisable dict
whose keys are fixed (users parse ``metrics.json``).  The column names are
those of docs/design.md, "Instance names and recorded columns":

- robot ``<name>``: ``<name>.x``, ``.y``, ``.phi`` [m, m, rad], ``.wR``, ``.wL`` [rad/s];
- its controller ``<name>_controller``: ``.tauR``, ``.tauL`` [N.m],
  ``.solve_time`` [s], ``.status`` (2 = solver failure, fallback used);
- the planner ``planner``: ``vc_x``, ``vc_y`` [m] (virtual centre) and, for the
  1-based robot index i, ``r<i>_ref_x[1]``, ``r<i>_ref_y[1]`` [m],
  ``r<i>_ref_phi[1]`` [rad] (the robot's current reference);
- a moving obstacle ``obstacles[k]``: ``obstacle<k>.x``, ``.y`` [m], its recorded centre (from its
  motion, :meth:`wmr.obstacles.Obstacle.state`, where a table lacks them).
"""
from __future__ import annotations

import io
import json
import math
from dataclasses import dataclass, field
from os import PathLike
from pathlib import Path

import numpy as np

from controllers.interface import STATE_SIGNALS, TORQUES
from orchestrator.outputs import replacing
from orchestrator.results.contact import chord_approach, chords
from orchestrator.scenario import Scenario, obstacle_instance
from wmr.formation import pair_position_errors, tracking_error

__all__ = [
    "GOAL_TOLERANCE", "SLOT_TOLERANCE", "EFFORT_COMPONENTS", "TRACKING_COMPONENTS", "FALLBACK_STATUS", "LIMIT_RTOL", "FIRST_COLLISION_FIELDS", "RunTable",
    "compute_metrics", "within_limit", "write_metrics", "summary_lines", "safety_problems", "to_json_value",
]

#: the virtual centre counts as arrived within this distance of the goal [m]
GOAL_TOLERANCE = 0.05
#: a robot counts as in its slot within this distance of its reference [m]
SLOT_TOLERANCE = 0.10
#: controller ``status`` value of a solver failure (controllers.interface.Status.FALLBACK)
FALLBACK_STATUS = 2
#: a peak counts as within its limit up to this relative excess: a torque clipped to its limit, or a
#: wheel speed driven onto its limit, equals the limit up to rounding (docs/choices.md, "Safety verdicts")
LIMIT_RTOL = 1e-6
#: the keys of ``first_collision`` (when there is one)
FIRST_COLLISION_FIELDS = ("time", "robot", "with")


# --------------------------------------------------------------------------- run table
@dataclass(frozen=True, eq=False)
class RunTable:
    """The recorded columns of one run.

    Attributes
    ----------
    time : numpy.ndarray
        Communication times, shape (T,) [s].
    columns : tuple of str
        Names ``"<instance>.<variable>"`` of the data columns (``"time"`` excluded).
    data : numpy.ndarray
        Recorded values, shape (T, C) with ``C = len(columns)``.

    Notes
    -----
    The arrays are stored as read-only float copies.
    """

    time: np.ndarray
    columns: tuple[str, ...]
    data: np.ndarray
    _index: dict = field(init=False, repr=False)

    def __post_init__(self) -> None:
        time = np.array(self.time, dtype=float).reshape(-1)
        columns = tuple(str(c) for c in self.columns)
        data = np.array(self.data, dtype=float).reshape(time.size, len(columns))
        index = {name: k for k, name in enumerate(columns)}
        if len(index) != len(columns):
            duplicates = sorted({c for c in columns if columns.count(c) > 1})
            raise ValueError(f"duplicate column names: {duplicates}")
        if "time" in index:
            raise ValueError("'time' is held in RunTable.time, not among the columns")
        time.flags.writeable = False
        data.flags.writeable = False
        object.__setattr__(self, "time", time)
        object.__setattr__(self, "columns", columns)
        object.__setattr__(self, "data", data)
        object.__setattr__(self, "_index", index)

    def __len__(self) -> int:
        return self.time.size

    def has(self, name: str) -> bool:
        """Return whether a column named ``name`` was recorded."""
        return name in self._index

    def column(self, name: str) -> np.ndarray:
        """Return one column.

        Parameters
        ----------
        name : str
            ``"<instance>.<variable>"``; ``"time"`` returns :attr:`time`.

        Returns
        -------
        numpy.ndarray
            The column's values, shape (T,).

        Raises
        ------
        KeyError
            If no column of that name was recorded.
        """
        if name == "time":
            return self.time
        try:
            return self.data[:, self._index[name]]
        except KeyError:
            shown = ", ".join(self.columns[:12]) + (", ..." if len(self.columns) > 12 else "")
            raise KeyError(f"no recorded column {name!r} ({len(self.columns)} columns: {shown})") from None

    @classmethod
    def from_recorder(cls, rec) -> RunTable:
        """Copy the rows of a recorder that keeps them in memory.

        Parameters
        ----------
        rec : orchestrator.cosim.recorder.MemoryRecorder
            Anything with ``columns`` (list of str), ``data`` (T, C) and
            ``time`` (T,); when ``columns[0]`` is ``"time"`` the first data
            column is the time and is dropped from the columns.

        Returns
        -------
        RunTable
        """
        columns = list(rec.columns)
        if not columns:  # never opened: the run failed before its first point
            return cls(time=np.empty(0), columns=(), data=np.empty((0, 0)))
        data = np.asarray(rec.data, dtype=float)
        if columns and columns[0] == "time":
            return cls(time=data[:, 0], columns=tuple(columns[1:]), data=data[:, 1:])
        return cls(time=np.asarray(rec.time, dtype=float), columns=tuple(columns), data=data)

    @classmethod
    def from_csv(cls, path: str | PathLike) -> RunTable:
        """Read a ``trajectories.csv`` file, tolerating a truncated last line.

        Parameters
        ----------
        path : str or path-like
            CSV file with the header ``time,<col>,...`` and one row of numbers
            per communication point.

        Returns
        -------
        RunTable

        Raises
        ------
        ValueError
            If the header is missing or does not start with ``time``, or a
            row other than the last one is malformed.

        Notes
        -----
        A run killed while writing leaves a last line without its newline, or
        with too few fields: that line is dropped.  (A line cut inside its
        last number has the right number of fields but a wrong value, so a
        missing final newline alone is enough to drop it.)
        """
        text = Path(path).read_text(encoding="utf-8")
        lines = text.split("\n")
        # whatever follows the final newline is a line cut short by a killed run: it is dropped
        complete, last = lines[:-1], lines[-1]
        if not complete or complete[0].split(",")[0].strip() != "time":
            raise ValueError(f"{path}: expected a complete header line starting with 'time', "
                             f"got {lines[0][:80]!r}")
        header = [name.strip() for name in complete[0].split(",")]
        rows = [row for row in complete[1:] if row.strip()]
        if not last.strip() and rows and rows[-1].count(",") != len(header) - 1:
            rows = rows[:-1]  # a complete last line with too few fields: cut short as well
        values = _parse_rows(rows, len(header), path)
        return cls(time=values[:, 0], columns=tuple(header[1:]), data=values[:, 1:])


def _parse_rows(rows: list[str], width: int, path) -> np.ndarray:
    """Parse complete CSV rows into a (len(rows), width) float array."""
    if not rows:
        return np.empty((0, width))
    try:
        values = np.loadtxt(io.StringIO("\n".join(rows)), delimiter=",", ndmin=2)
    except ValueError as error:
        raise ValueError(f"{path}: malformed row: {error}") from error
    if values.shape[1] != width:
        raise ValueError(f"{path}: rows have {values.shape[1]} fields, the header {width}")
    return values


# --------------------------------------------------------------------------- gathering columns
@dataclass(frozen=True)
class _Signals:
    """The columns the metrics need, stacked per robot (N robots, T samples)."""

    names: tuple[str, ...]
    time: np.ndarray  # (T,) s
    pose: np.ndarray  # (T, N, 3) x m, y m, phi rad
    ref: np.ndarray  # (T, N, 3) reference x m, y m, phi rad
    wheel_speed: np.ndarray  # (T, N, 2) wR, wL rad/s
    torque: np.ndarray  # (T, N, 2) tauR, tauL N.m
    status: np.ndarray  # (T, N)
    solve_time: np.ndarray  # (T, N) s
    vc: np.ndarray  # (T, 2) m
    obstacles: np.ndarray  # (T, K, 2) m, every obstacle's centre (fixed ones constant)


def _stack(table: RunTable, names: list[list[str]]) -> np.ndarray:
    """Stack columns ``names[n][k]`` into a (T, N, K) array."""
    return np.stack([np.stack([table.column(c) for c in row], axis=-1) for row in names], axis=1)


def _gather(table: RunTable, scenario: Scenario) -> _Signals:
    """Collect every column the metrics use; KeyError names the first missing one."""
    names = tuple(spec.name for spec in scenario.robots)
    ctrl = [f"{name}_controller" for name in names]
    refs = [[f"planner.r{i}_ref_{s}[1]" for s in ("x", "y", "phi")] for i in range(1, len(names) + 1)]
    return _Signals(
        names=names,
        time=table.time,
        pose=_stack(table, [[f"{n}.{s}" for s in ("x", "y", "phi")] for n in names]),
        ref=_stack(table, refs),
        wheel_speed=_stack(table, [[f"{n}.wR", f"{n}.wL"] for n in names]),
        torque=_stack(table, [[f"{c}.tauR", f"{c}.tauL"] for c in ctrl]),
        status=_stack(table, [[f"{c}.status"] for c in ctrl])[..., 0],
        solve_time=_stack(table, [[f"{c}.solve_time"] for c in ctrl])[..., 0],
        vc=np.stack([table.column("planner.vc_x"), table.column("planner.vc_y")], axis=-1),
        obstacles=obstacle_tracks(table, scenario),
    )


def obstacle_tracks(table: RunTable, scenario: Scenario) -> np.ndarray:
    """Every obstacle's centre at the recorded times, shape (T, K, 2) [m]: a fixed one's ``center``, a moving
    one's recorded ``obstacle<k>.x``, ``.y`` (its motion at those times if the table lacks them)."""
    tracks = np.empty((len(table.time), len(scenario.obstacles), 2))
    for k, o in enumerate(scenario.obstacles):
        name = obstacle_instance(k)
        if not o.moving:
            tracks[:, k] = o.center
        elif table.has(f"{name}.x") and table.has(f"{name}.y"):
            tracks[:, k, 0], tracks[:, k, 1] = table.column(f"{name}.x"), table.column(f"{name}.y")
        else:
            tracks[:, k] = o.state(table.time)[:, :2]
    return tracks


# --------------------------------------------------------------------------- single metrics
def _float(value) -> float | None:
    """Plain float, or None for a missing, infinite or NaN value."""
    if value is None:
        return None
    value = float(value)
    return value if math.isfinite(value) else None


def _goal_condition(sig: _Signals, goal) -> np.ndarray:
    """Per sample: virtual centre within GOAL_TOLERANCE of ``goal`` and every robot in its slot.

    Returns
    -------
    numpy.ndarray of bool, shape (T,)
    """
    vc_ok = np.linalg.norm(sig.vc - np.asarray(goal, float)[:2], axis=-1) <= GOAL_TOLERANCE
    slot_ok = np.all(_slot_errors(sig) <= SLOT_TOLERANCE, axis=1)
    return vc_ok & slot_ok


def _slot_errors(sig: _Signals) -> np.ndarray:
    """Distance of every robot from its current reference, shape (T, N) [m]."""
    return np.linalg.norm(sig.pose[..., :2] - sig.ref[..., :2], axis=-1)


def _time_to_goal(time: np.ndarray, holds: np.ndarray) -> float | None:
    """Earliest time from which ``holds`` stays true until the end [s], or None."""
    if holds.size == 0 or not holds[-1]:
        return None
    failing = np.flatnonzero(~holds)
    first = failing[-1] + 1 if failing.size else 0
    return float(time[first])


def _earliest(time: np.ndarray, entry: np.ndarray):
    """The earliest contact of :func:`~orchestrator.results.contact.chord_approach` entries.

    Parameters
    ----------
    time : (T,) array [s]
    entry : (S, ...) array
        Entry parameter in [0, 1] on each chord (NaN: no contact), chords as
        :func:`~orchestrator.results.contact.chords` gives them.

    Returns
    -------
    tuple or None
        ``(time [s], index of the trailing axes)`` of the earliest contact, the
        first in index order among equal times; None without contact.
    """
    if not np.isfinite(entry).any():
        return None
    t0, dt = (time[:-1], np.diff(time)) if time.size > 1 else (time, np.zeros(1))
    shape = (-1,) + (1,) * (entry.ndim - 1)
    when = np.where(np.isfinite(entry), t0.reshape(shape) + entry * dt.reshape(shape), np.inf)
    index = np.unravel_index(np.argmin(when), when.shape)
    return float(when[index]), tuple(int(k) for k in index[1:])


def _obstacle_contacts(sig: _Signals, scenario: Scenario):
    """(min surface gap of robot bodies and obstacles along the chords [m], earliest contact) ;
    (None, None) without obstacles.  The contact is ``(time, (robot, obstacle))``, 0-based."""
    if not scenario.obstacles:
        return None, None
    reach = np.array([o.radius for o in scenario.obstacles]) + scenario.robot.body_radius  # (K,)
    start, end = chords(sig.pose[:, :, None, :2] - sig.obstacles[:, None])  # relative motion, (S, N, K, 2)
    distance, entry = chord_approach(start, end, reach)  # (S, N, K)
    return _float(np.min(distance - reach)), _earliest(sig.time, entry)


def _pair_contacts(sig: _Signals, body_radius: float):
    """(min centre distance of two robots along the chords [m], earliest contact); (None, None)
    for one robot.  The contact is ``(time, i, j)``, 0-based robot indices with i < j."""
    n = len(sig.names)
    if n < 2:
        return None, None
    i, j = np.triu_indices(n, k=1)
    start, end = chords(sig.pose[:, i, :2] - sig.pose[:, j, :2])  # relative motion, (S, pairs, 2)
    distance, entry = chord_approach(start, end, 2.0 * body_radius)
    hit = _earliest(sig.time, entry)
    return _float(np.min(distance)), None if hit is None else (hit[0], int(i[hit[1][0]]), int(j[hit[1][0]]))


def _collision_metrics(sig: _Signals, scenario: Scenario) -> dict:
    """``collision_free``, ``first_collision``, ``min_obstacle_clearance``, ``min_robot_separation``
    and ``min_robot_gap``, along the chords between samples (see :func:`compute_metrics`)."""
    body = scenario.robot.body_radius
    clearance, obstacle_hit = _obstacle_contacts(sig, scenario)
    separation, pair_hit = _pair_contacts(sig, body)
    events = []  # (time, obstacles before robots at equal times, robot, partner)
    if obstacle_hit is not None:
        when, (n, k) = obstacle_hit
        events.append((when, 0, sig.names[n], f"obstacles[{k + 1}]"))
    if pair_hit is not None:
        when, i, j = pair_hit
        events.append((when, 1, sig.names[i], sig.names[j]))
    first = min(events) if events else None
    return {
        "collision_free": first is None,
        "first_collision": None if first is None else dict(zip(FIRST_COLLISION_FIELDS, (first[0],) + first[2:])),
        "min_obstacle_clearance": clearance,
        "min_robot_separation": separation,
        "min_robot_gap": None if separation is None else _float(separation - 2.0 * body),
    }


def within_limit(peak, limit: float) -> bool:
    """Whether a peak value is within its limit up to :data:`LIMIT_RTOL` (False for NaN or None).

    The rule of ``limits_respected``; :mod:`orchestrator.report` applies it to the peaks too.
    """
    return peak is not None and bool(peak <= limit * (1.0 + LIMIT_RTOL))


def _limit_metrics(sig: _Signals, scenario: Scenario) -> dict:
    """Peak |commanded torque| and |true wheel speed|, and whether each is within its limit."""
    tau = float(np.max(np.abs(sig.torque)))
    speed = float(np.max(np.abs(sig.wheel_speed)))
    return {
        "max_abs_torque": _float(tau),
        "max_abs_wheel_speed": _float(speed),
        "limits_respected": {"torque": within_limit(tau, scenario.robot.max_torque),
                             "wheel_speed": within_limit(speed, scenario.robot.max_wheel_speed)},
    }


def _path_length(vc: np.ndarray) -> float:
    """Length of the polyline through the virtual centre's samples (T, 2) [m]."""
    return float(np.sum(np.linalg.norm(np.diff(vc, axis=0), axis=-1)))


def _formation_errors(sig: _Signals) -> tuple[float, float]:
    """RMS and max over time and pairs of |(p_i - p_j) - (p_di - p_dj)| [m]; (0, 0) for one robot."""
    pairs = pair_position_errors(sig.pose[..., :2], sig.ref[..., :2])
    if not pairs:
        return 0.0, 0.0
    errors = np.stack(list(pairs.values()), axis=-1)
    return float(np.sqrt(np.mean(errors**2))), float(np.max(errors))


#: names of the control-effort components (the controllers' torque outputs) and of the tracking-IAE components
EFFORT_COMPONENTS = TORQUES
TRACKING_COMPONENTS = STATE_SIGNALS[:3]


def _control_effort(time: np.ndarray, torque: np.ndarray) -> dict[str, float]:
    """``{tauR: sum tauR^2 h, tauL: sum tauL^2 h}`` with each sample held until the next one [N^2.m^2.s].

    Parameters
    ----------
    time : (T,) array [s]
    torque : (T, 2) array [N.m]
    """
    h = np.diff(time)
    return {name: float(np.sum(torque[:-1, k] ** 2 * h)) for k, name in enumerate(EFFORT_COMPONENTS)}


def _tracking_iae(time: np.ndarray, pose: np.ndarray, ref: np.ndarray) -> dict[str, float]:
    """``{x: int |e_x| dt, y: int |e_y| dt, phi: int |e_phi| dt}`` by the trapezoid rule [m.s, m.s, rad.s].

    Parameters
    ----------
    time : (T,) array [s]
    pose, ref : (T, 3) arrays of x [m], y [m], phi [rad]
    """
    e = np.abs(tracking_error(pose, ref))
    return {name: float(np.trapezoid(e[:, k], time)) for k, name in enumerate(TRACKING_COMPONENTS)}


def _robot_metrics(sig: _Signals, n: int) -> dict:
    """Per-robot metrics of robot ``n`` (0-based)."""
    position_error = np.linalg.norm(sig.pose[:, n, :2] - sig.ref[:, n, :2], axis=-1)
    return {
        "control_effort": _control_effort(sig.time, sig.torque[:, n]),
        "tracking_iae": _tracking_iae(sig.time, sig.pose[:, n], sig.ref[:, n]),
        "max_tracking_error": _float(np.max(position_error)),
    }


def _window_robot(time: np.ndarray, pose: np.ndarray, ref: np.ndarray, torque: np.ndarray) -> dict:
    """``tracking_iae`` and ``control_effort`` of one robot over the samples given, shapes (T,), (T, 3), (T, 3), (T, 2)."""
    return {"tracking_iae": _tracking_iae(time, pose, ref), "control_effort": _control_effort(time, torque)}


def _window_metrics(sig: _Signals | None, start: float | None, stop: float | None, names: tuple[str, ...]) -> dict:
    """The formation error and every robot's tracking IAE and control effort over ``start <= t <= stop``.

    ``stop`` None: to the last sample.  Values are None when there is no window (``start``
    None), no recording, or fewer than two samples in it (the run ended before the window).
    """
    empty = {"start": start, "stop": stop, "formation_error_rms": None, "formation_error_max": None,
             "robots": {name: {"tracking_iae": dict.fromkeys(TRACKING_COMPONENTS),
                               "control_effort": dict.fromkeys(EFFORT_COMPONENTS)} for name in names}}
    if sig is None or start is None:
        return empty
    keep = (sig.time >= start - 1e-9) & (sig.time <= (np.inf if stop is None else stop + 1e-9))
    if np.count_nonzero(keep) < 2:
        return empty
    window = _Signals(sig.names, sig.time[keep], sig.pose[keep], sig.ref[keep], sig.wheel_speed[keep],
                      sig.torque[keep], sig.status[keep], sig.solve_time[keep], sig.vc[keep], sig.obstacles[keep])
    rms, peak = _formation_errors(window)
    return {"start": start, "stop": float(window.time[-1]) if stop is None else stop,
            "formation_error_rms": rms, "formation_error_max": peak,
            "robots": {name: _window_robot(window.time, window.pose[:, n], window.ref[:, n], window.torque[:, n])
                       for n, name in enumerate(sig.names)}}


def _disturbance_metrics(sig: _Signals | None, scenario: Scenario) -> dict:
    """``from_disturbance`` (from the first disturbance's start to the end) and
    ``disturbance_windows`` (each ``[[disturbances]]`` entry's [start, stop]), see :func:`compute_metrics`."""
    names = tuple(spec.name for spec in scenario.robots)
    first = min((d.start for d in scenario.disturbances), default=None)
    windows = []
    for d in scenario.disturbances:
        windows.append({"robot": d.robot, **_window_metrics(sig, d.start, d.stop, names)})
    return {"from_disturbance": _window_metrics(sig, first, None, names), "disturbance_windows": windows}


def _step_times_ms(solve_time: np.ndarray) -> dict:
    """Median and 95th percentile of the solve times after each controller's first sample [ms]."""
    samples = solve_time[1:].reshape(-1) * 1000.0
    samples = samples[np.isfinite(samples)]
    if samples.size == 0:
        return {"median": None, "p95": None}
    return {"median": float(np.median(samples)), "p95": float(np.percentile(samples, 95))}


def _real_time_factor(time: np.ndarray, wall_time_s: float) -> float | None:
    """Simulated time divided by wall-clock time; None when either is unknown or zero."""
    if time.size == 0 or not wall_time_s > 0.0:
        return None
    return _float((time[-1] - time[0]) / wall_time_s)


# --------------------------------------------------------------------------- all metrics
def compute_metrics(table: RunTable, scenario: Scenario, *, wall_time_s: float, completed: bool = True,
                    error: str | None = None, stop_time: float | None = None) -> dict:
    """Reduce one run to its metrics.

    Parameters
    ----------
    table : RunTable
        The recorded run (column names of docs/design.md).
    scenario : Scenario
        The scenario that was run (robots, obstacles, goal, limits).
    wall_time_s : float
        Wall-clock duration of the run [s].
    completed : bool, optional
        Whether the run reached its stop time.
    error : str, optional
        Why the run stopped early.
    stop_time : float, optional
        The stop time the run was given [s], when the scenario's is automatic
        (``None``: ``scenario.simulation.stop_time``).

    Returns
    -------
    dict
        Plain Python values only (None where undefined), keys:

        - ``controller`` (str), ``formation_cost`` (bool);
        - ``goal_reached`` (bool): at the final time the virtual centre is within
          :data:`GOAL_TOLERANCE` of the goal and every robot within
          :data:`SLOT_TOLERANCE` of its current reference;
        - ``goal_error`` [m]: final virtual-centre distance to the goal;
        - ``final_slot_error`` [m]: max over robots of the final distance to the reference;
        - ``time_to_goal`` [s]: earliest time from which the goal condition
          holds until the end, None if it does not hold at the end;
        - ``safe`` (bool): ``collision_free`` and both ``limits_respected``
          (false when no row was recorded);
        - ``collision_free`` (bool, None if no row): no robot body (the disc of
          ``body_radius`` around its centre of mass C, the state's x, y) ever
          touches (distance of the centres at most the sum of the radii) an
          obstacle disc or another robot's body, at a communication point or
          between two: each centre moves on the straight chord between its
          consecutive samples (:mod:`orchestrator.results.contact`);
        - ``first_collision``: the earliest contact, ``{"time": t [s], "robot":
          name, "with": "obstacles[k]" (1-based, as in the scenario file) or the
          other robot's name}`` (of two robots, ``robot`` is the one listed
          first in the scenario), or None;
        - ``min_obstacle_clearance`` [m]: min over robots, obstacles and the chords
          of the surface gap |C - c| - r_obs - body_radius (<= 0: contact; None
          without obstacles);
        - ``min_robot_separation`` [m]: min over robot pairs and the chords of the
          centre distance |C_i - C_j| (None for one robot);
        - ``min_robot_gap`` [m]: the same as a surface gap, ``min_robot_separation``
          - 2 body_radius (<= 0: contact; None for one robot);
        - ``max_abs_torque`` [N.m]: peak |tauR|, |tauL| commanded by the controllers
          (the disturbance is not the actuator's);
        - ``max_abs_wheel_speed`` [rad/s]: peak true |wR|, |wL|;
        - ``limits_respected``: ``torque`` and ``wheel_speed`` (bool, None if no
          row): the peak is at most ``max_torque`` / ``max_wheel_speed`` times
          (1 + :data:`LIMIT_RTOL`);
        - ``path_length`` [m]: length of the virtual centre's recorded path
          (``planner.vc_x``, ``vc_y``; None if no row);
        - ``formation_error_rms``, ``formation_error_max`` [m]: over time and
          robot pairs of |(p_i - p_j) - (p_di - p_dj)| (0 for one robot);
        - ``solver_failures`` (int): controller samples with status 2, summed over controllers;
        - ``robots``: name -> ``control_effort`` ``{tauR, tauL}`` [N^2.m^2.s] (integral of
          the commanded torque squared, each sample held until the next), ``tracking_iae``
          ``{x, y, phi}`` [m.s, m.s, rad.s] (integral of |pose - reference| by the trapezoid
          rule), ``max_tracking_error`` [m] (peak distance from the reference), all over the whole run;
        - ``from_disturbance``: the same from the first ``[[disturbances]]`` entry's start to
          the end of the run, after the start-up transient: ``start`` [s] (None without a
          disturbance), ``stop`` [s] (the last sample), ``formation_error_rms``,
          ``formation_error_max`` [m], ``robots``: name -> ``tracking_iae`` ``{x, y, phi}``
          [m.s, m.s, rad.s] and ``control_effort`` ``{tauR, tauL}`` [N^2.m^2.s]; values None
          without a disturbance or when the run ended before it started;
        - ``disturbance_windows``: one entry per ``[[disturbances]]`` entry, in the scenario's
          order: ``robot`` (the disturbed one), ``start``, ``stop`` [s] (its interval) and the
          keys of ``from_disturbance`` over ``start <= t <= stop``;
        - ``wall_time_s`` [s], ``real_time_factor`` (simulated / wall time);
        - ``controller_step_ms``: ``median`` and ``p95`` of the controllers'
          solve times after their first sample [ms];
        - ``completed`` (bool), ``error`` (str or None);
        - ``stop_time`` [s] (the one given, else the scenario's; None if automatic),
          ``step_size`` [s], ``final_time`` [s] (last recorded time, None if no rows);
        - ``limits``: ``body_radius`` [m], ``max_torque`` [N.m],
          ``max_wheel_speed`` [rad/s] (for :func:`summary_lines`).

        Every position is the true state (``<robot>.x``, ``.y``), never the
        measured one.

    Raises
    ------
    KeyError
        If a column the metrics need was not recorded (a table without rows
        may lack columns: the run failed before its first point).
    """
    result = _header(scenario, wall_time_s, completed, error, stop_time)
    if len(table):
        result.update(_run_metrics(_gather(table, scenario), scenario))
    else:
        result.update(_empty_metrics(scenario))
    result["real_time_factor"] = _real_time_factor(table.time, wall_time_s)
    result["final_time"] = float(table.time[-1]) if len(table) else None
    return result


def _header(scenario: Scenario, wall_time_s: float, completed: bool, error: str | None,
            stop_time: float | None) -> dict:
    """The metrics that do not depend on the recording."""
    return {
        "controller": str(scenario.controller.kind),
        "formation_cost": bool(scenario.controller.formation_cost),
        "wall_time_s": _float(wall_time_s),
        "completed": bool(completed),
        "error": None if error is None else str(error),
        "stop_time": _float(scenario.simulation.stop_time if stop_time is None else stop_time),
        "step_size": float(scenario.simulation.step_size),
        "limits": {
            "body_radius": float(scenario.robot.body_radius),
            "max_torque": float(scenario.robot.max_torque),
            "max_wheel_speed": float(scenario.robot.max_wheel_speed),
        },
    }


def _run_metrics(sig: _Signals, scenario: Scenario) -> dict:
    """The metrics of a recording with at least one row."""
    goal = scenario.planner.goal
    holds = _goal_condition(sig, goal)
    rms, peak = _formation_errors(sig)
    collisions, limits = _collision_metrics(sig, scenario), _limit_metrics(sig, scenario)
    safe = collisions["collision_free"] and all(limits["limits_respected"].values())
    return {
        "goal_reached": bool(holds[-1]),
        "goal_error": _float(np.linalg.norm(sig.vc[-1] - np.asarray(goal, float)[:2])),
        "final_slot_error": _float(np.max(_slot_errors(sig)[-1])),
        "time_to_goal": _time_to_goal(sig.time, holds),
        "safe": safe,
        **collisions,
        **limits,
        "path_length": _path_length(sig.vc),
        "formation_error_rms": rms,
        "formation_error_max": peak,
        "solver_failures": int(np.count_nonzero(np.round(sig.status) == FALLBACK_STATUS)),
        "robots": {name: _robot_metrics(sig, n) for n, name in enumerate(sig.names)},
        **_disturbance_metrics(sig, scenario),
        "controller_step_ms": _step_times_ms(sig.solve_time),
    }


def _empty_metrics(scenario: Scenario) -> dict:
    """The metrics of a run that recorded no row (it failed before the first point)."""
    names = tuple(spec.name for spec in scenario.robots)
    return {
        "goal_reached": False, "goal_error": None, "final_slot_error": None, "time_to_goal": None,
        "safe": False, "collision_free": None, "first_collision": None,
        "min_obstacle_clearance": None, "min_robot_separation": None, "min_robot_gap": None,
        "max_abs_torque": None, "max_abs_wheel_speed": None,
        "limits_respected": {"torque": None, "wheel_speed": None}, "path_length": None,
        "formation_error_rms": None, "formation_error_max": None,
        "solver_failures": 0,
        "robots": {name: {"control_effort": dict.fromkeys(EFFORT_COMPONENTS, 0.0),
                          "tracking_iae": dict.fromkeys(TRACKING_COMPONENTS, 0.0),
                          "max_tracking_error": None} for name in names},
        **_disturbance_metrics(None, scenario),
        "controller_step_ms": {"median": None, "p95": None},
    }


# --------------------------------------------------------------------------- output
def to_json_value(value):
    """Convert ``value`` to plain JSON types: numpy scalars and arrays to Python, inf/NaN to None.

    Parameters
    ----------
    value : object
        Nested dicts, lists, tuples, numbers, strings, bools and None.

    Returns
    -------
    object
        The same structure made of dict, list, float, int, str, bool and None.
    """
    if isinstance(value, dict):
        return {str(k): to_json_value(v) for k, v in value.items()}
    if isinstance(value, (list, tuple, np.ndarray)):
        return [to_json_value(v) for v in value]
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        return _float(value)
    return value


def write_metrics(metrics: dict, path: str | PathLike) -> Path:
    """Write the metrics as JSON (indent 2), with inf and NaN written as null.

    The file is written under a temporary name and renamed, so that it is
    always either the old or the new file, whole, even if the process is killed.

    Parameters
    ----------
    metrics : dict
        As returned by :func:`compute_metrics`.
    path : str or path-like
        The file to write.

    Returns
    -------
    pathlib.Path
        The written file.
    """
    path = Path(path)
    text = json.dumps(to_json_value(metrics), indent=2, allow_nan=False) + "\n"
    with replacing(path) as partial:  # then renamed: a kill never leaves half a file
        partial.write_text(text, encoding="utf-8")
    return path


def _fmt(value, unit: str, digits: int = 3) -> str:
    """``"0.123 m"``, or ``"n/a"`` for None."""
    return "n/a" if value is None else f"{value:.{digits}f} {unit}"


def _against_limit(value, limit: float, unit: str, digits: int = 3) -> str:
    """Peak value, its limit and a verdict (within / at / EXCEEDS)."""
    if value is None:
        return "n/a"
    if not within_limit(value, limit):
        verdict = "EXCEEDS limit"
    elif value >= limit * (1.0 - LIMIT_RTOL):
        verdict = "at limit"
    else:
        verdict = f"{100.0 * value / limit:.0f} % of limit"
    return f"{value:.{digits}f} {unit} (limit {limit:.{digits}f} {unit}, {verdict})"


def _goal_line(m: dict) -> str:
    if m.get("goal_reached"):
        text = f"goal reached:          yes, from t = {_fmt(m.get('time_to_goal'), 's', 2)}"
    else:
        text = "goal reached:          NO"
    return (f"{text} (goal error {_fmt(m.get('goal_error'), 'm')}, needs <= {GOAL_TOLERANCE:g} m; "
            f"final slot error {_fmt(m.get('final_slot_error'), 'm')}, needs <= {SLOT_TOLERANCE:g} m)")


def _missing(m: dict, reason: str) -> str:
    """Why a metric is undefined: no recorded rows, or ``reason``."""
    return "n/a (no recorded data)" if m.get("final_time") is None else f"n/a ({reason})"


def _contact_verdict(gap) -> str:
    return "COLLISION" if gap <= 0.0 else "ok"


def _clearance_line(m: dict) -> str:
    value = m.get("min_obstacle_clearance")
    if value is None:
        return "obstacle clearance:    " + _missing(m, "no obstacles")
    return f"obstacle clearance:    min {value:.3f} m, body surface to obstacle surface ({_contact_verdict(value)})"


def _separation_line(m: dict) -> str:
    value, gap = m.get("min_robot_separation"), m.get("min_robot_gap")
    if value is None or gap is None:
        return "robot separation:      " + _missing(m, "one robot")
    contact = 2.0 * m["limits"]["body_radius"]
    return (f"robot separation:      min {value:.3f} m centre to centre (2 * body_radius = {contact:.3f} m), "
            f"gap {gap:.3f} m ({_contact_verdict(gap)})")


def safety_problems(m: dict) -> list[str]:
    """What made a run unsafe, in words: its first collision and every limit it exceeded.

    Parameters
    ----------
    m : dict
        As returned by :func:`compute_metrics` (or read back from its JSON).

    Returns
    -------
    list of str
        E.g. ``["robot2 hit obstacles[1] at t = 4.35 s", "wheel-speed limit exceeded
        (36.69 rad/s > 12 rad/s)"]``; empty for a safe run (and for one without rows:
        ``safe`` is false there, with nothing to name).
    """
    problems = []
    hit = m.get("first_collision")
    if hit:
        problems.append(f"{hit['robot']} hit {hit['with']} at t = {hit['time']:.2f} s")
    respected, limits = m.get("limits_respected") or {}, m["limits"]
    for key, peak, limit, what, unit in (("torque", "max_abs_torque", "max_torque", "torque", "N.m"),
                                         ("wheel_speed", "max_abs_wheel_speed", "max_wheel_speed", "wheel-speed",
                                          "rad/s")):
        if respected.get(key) is False:
            value = m.get(peak)
            shown = "n/a" if value is None else f"{value:.4g} {unit}"
            problems.append(f"{what} limit exceeded ({shown} > {limits[limit]:g} {unit})")
    return problems


def _verdict_line(m: dict) -> str:
    """The summary's first line: did the run work, and was it safe?"""
    if m.get("final_time") is None:
        return "NO RESULT: the run failed before its first communication point (nothing recorded to judge)"
    problems = "; ".join(safety_problems(m))
    fine = "no collision, torques and wheel speeds within their limits"
    if not m.get("completed"):
        judged = f"NOT SAFE before it stopped: {problems}" if problems else f"{fine} up to then"
        return f"RUN FAILED at t = {m['final_time']:.2f} s; {judged}"
    if m.get("goal_reached"):
        if problems:
            return f"REACHED THE GOAL BUT NOT SAFE: {problems}"
        return f"OK: reached the goal (from t = {_fmt(m.get('time_to_goal'), 's', 2)}), {fine}"
    return f"GOAL NOT REACHED AND NOT SAFE: {problems}" if problems else f"GOAL NOT REACHED ({fine})"


def _timing_line(m: dict) -> str:
    rtf = m.get("real_time_factor")
    rtf_text = "n/a" if rtf is None else f"{rtf:.2f}x"
    step = m.get("controller_step_ms") or {}
    return (f"real-time factor:      {rtf_text} (wall {_fmt(m.get('wall_time_s'), 's', 2)}; controller step "
            f"median {_fmt(step.get('median'), 'ms', 2)}, p95 {_fmt(step.get('p95'), 'ms', 2)})")


def _robot_line(name: str, r: dict) -> str:
    effort = ", ".join(f"{k} {v:.4f}" for k, v in r["control_effort"].items())
    return (f"  {name}: max tracking error {_fmt(r.get('max_tracking_error'), 'm')}, "
            f"effort {effort} N^2.m^2.s")


def _disturbance_line(m: dict) -> str | None:
    """The formation error from the first disturbance on, or None without one."""
    late = m.get("from_disturbance") or {}
    if late.get("start") is None:
        return None
    return (f"  from the disturbance on (t >= {late['start']:g} s): rms {_fmt(late.get('formation_error_rms'), 'm')}, "
            f"max {_fmt(late.get('formation_error_max'), 'm')}")


def summary_lines(metrics: dict) -> list[str]:
    """A one-screen human summary of :func:`compute_metrics`' result.

    Parameters
    ----------
    metrics : dict
        As returned by :func:`compute_metrics` (or read back from its JSON).

    Returns
    -------
    list of str
        About a dozen lines, units shown.  The first says plainly whether the
        run reached its goal and whether it was safe (``OK: ...``, ``REACHED
        THE GOAL BUT NOT SAFE: robot2 hit obstacles[1] at t = 4.35 s; wheel-speed
        limit exceeded (36.69 rad/s > 12 rad/s)``, ``GOAL NOT REACHED ...``,
        ``RUN FAILED at t = ...``, ``NO RESULT: ...``); then run status, a line per warning an FMU
        logged (``warnings``, which the run pipeline adds: e.g. that the NMPC runs its NumPy path), goal,
        obstacle clearance, robot separation and gap against 2 * body_radius,
        torque and wheel speed against their limits, formation error, solver
        failures, real-time factor and one line per robot.
    """
    m = metrics
    limits = m["limits"]
    formation = "on" if m.get("formation_cost") else "off"
    status = "completed" if m.get("completed") else f"FAILED: {m.get('error') or 'stopped early'}"
    lines = [
        _verdict_line(m),
        f"controller:            {m.get('controller')} (formation term {formation}); run {status}",
        *[f"warning:               {w}" for w in m.get("warnings") or []],
        f"simulated:             {_fmt(m.get('final_time'), 's', 2)} of {_fmt(m.get('stop_time'), 's', 2)}"
        f" at step {_fmt(m.get('step_size'), 's', 3)}; virtual centre's path {_fmt(m.get('path_length'), 'm', 2)}",
        _goal_line(m),
        _clearance_line(m),
        _separation_line(m),
        "max |torque|:          " + _against_limit(m.get("max_abs_torque"), limits["max_torque"], "N.m"),
        "max |wheel speed|:     " + _against_limit(m.get("max_abs_wheel_speed"), limits["max_wheel_speed"],
                                                   "rad/s", 2),
        f"formation error:       rms {_fmt(m.get('formation_error_rms'), 'm')}, "
        f"max {_fmt(m.get('formation_error_max'), 'm')}",
        *filter(None, [_disturbance_line(m)]),
        f"solver failures:       {m.get('solver_failures')}",
        _timing_line(m),
        "robots:",
    ]
    lines += [_robot_line(name, r) for name, r in (m.get("robots") or {}).items()]
    return lines
