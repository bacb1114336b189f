"""Figures of the study report, one per figure of the paper's simulation results.

Every function draws one PNG from recorded runs (:class:`Trace`: a label, a
line style and the run's :class:`~orchestrator.results.metrics.RunTable`, or ``None`` for
a run that failed before recording anything or was not run) and the
:class:`~orchestrator.scenario.Scenario` (obstacles, robot names, limits,
``[[disturbances]]``, whose intervals are shaded on every time axis).  Time
plots use the recorded columns of docs/design.md:

=================================  ====================================  ===================
function                           what                                  paper
=================================  ====================================  ===================
:func:`plot_paths`                 paths, obstacles, virtual centre, a   Fig. 5
                                   panel per controller
:func:`plot_path_differences`      the paths with the formation term     Fig. 9
                                   and |p with - p without| against time
:func:`plot_formation_errors`      ``|(p_i - p_j) - (p_di - p_dj)|`` per  Figs. 6 and 11
                                   robot pair (11: without, faded)
:func:`plot_tracking_errors`       ``x - x_d``, ``y - y_d``,             Figs. 7 and 10
                                   ``phi - phi_d`` per robot
:func:`plot_torques`               one robot's wheel torques, limits     Figs. 8 and 12
:func:`plot_wheel_speeds`          wheel speeds (a) with and (b) without Fig. 13
                                   the wheel-speed constraint
:func:`plot_wheel_speed_tracking`  actual against desired wheel speeds,  Fig. 14
                                   in the same order
:func:`plot_estimated_wheel_speeds`  true and estimated wheel speeds     (noise study)
                                   under noise, limit and tightened limit
:func:`plot_comparison`            bar charts, one quantity each, whole  (Table 5)
                                   run and from the disturbance on
=================================  ====================================  ===================

Every time figure has a row per quantity with the whole run and zoom panels
(:func:`time_windows`: the start-up, and the first disturbance with its
recovery) whose y range fits what they show.  A controller keeps one colour,
line style and marker (:func:`kind_style`) in every figure.

The Agg backend is used: no display is needed.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from os import PathLike
from pathlib import Path
from typing import Mapping, Sequence

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402  (the backend must be chosen first)
import numpy as np  # noqa: E402
from matplotlib.axes import Axes  # noqa: E402

from controllers import registry  # noqa: E402
from orchestrator.results.metrics import RunTable  # noqa: E402
from orchestrator.results.plots import (_draw_obstacles, _draw_robot, _draw_virtual_centre,  # noqa: E402
                                _limits)
from orchestrator.scenario import Scenario  # noqa: E402
from wmr.formation import pair_position_errors, tracking_error  # noqa: E402

__all__ = [
    "Trace", "kind_style", "DPI", "TimeWindow", "time_windows", "shade_disturbances", "plot_paths",
    "plot_path_differences", "plot_formation_errors", "plot_tracking_errors", "plot_torques", "plot_wheel_speeds",
    "plot_wheel_speed_tracking", "plot_estimated_wheel_speeds", "plot_comparison", "COMPARISON_QUANTITIES",
]

#: resolution of the saved figures [dots per inch]
DPI = 110
#: line style and marker of a controller kind, by its place in the registry; the colour is matplotlib's
#: cycle colour of that place.  MPC and Laguerre MPC often lie on top of each other: the markers (set
#: apart along the line by the kind's place) keep both visible
_KIND_LINES = (("-", "o"), ("--", "s"), ("-.", "^"), (":", "D"), ("-", "v"), ("--", "P"))
#: markers every this fraction of the axes' diagonal (matplotlib's float ``markevery``)
_MARK_SPACING = 0.12


def kind_style(kind: str) -> dict:
    """Matplotlib line keywords of a controller kind, the same in every figure: colour, line style
    and marker by the kind's place in :mod:`controllers.registry` (grey, solid, no marker for an
    unregistered one)."""
    names = registry.kind_names()
    if kind not in names:
        return {"color": "C7", "linestyle": "-"}
    k = names.index(kind)
    linestyle, marker = _KIND_LINES[k % len(_KIND_LINES)]
    offset = (k % len(_KIND_LINES)) * _MARK_SPACING / len(_KIND_LINES)
    return {"color": f"C{k % 10}", "linestyle": linestyle, "marker": marker, "markersize": 4.5,
            "markevery": (offset, _MARK_SPACING), "markerfacecolor": "white"}


_LIMIT_STYLE = dict(color="#b2182b", linestyle=":", linewidth=1.2)
_DISTURBANCE_COLOUR = "#fdb863"
#: at most this many robot pairs get a panel of their own (more: one panel of the RMS over pairs)
MAX_PAIR_PANELS = 6
#: the zoom on a disturbance starts this share of its duration before it and ends this share after
#: its end (the recovery takes longer than the push)
_BEFORE, _AFTER = 0.5, 2.5
#: without a disturbance the start-up zoom covers this share of the run
_STARTUP_SHARE = 0.25
#: the comparison's variant drawn faded (without the formation term) in figures with the term
_FADED = dict(alpha=0.45, linewidth=0.9, marker=None)


@dataclass(frozen=True)
class Trace:
    """One run as drawn in a figure.

    Attributes
    ----------
    label : str
        Legend / panel title, e.g. ``"NMPC"``.
    table : RunTable or None
        The recorded run; None (or a table without rows) draws "not run".
    style : mapping
        Matplotlib line keywords of the run's lines (:func:`kind_style` of its controller).
    note : str
        One or two words on a missing or incomplete run (``"failed"``), shown in legends and titles.
    detail : str
        Why, in a sentence (shown in the panel of a run without data).
    """

    label: str
    table: RunTable | None
    style: Mapping = field(default_factory=lambda: {"color": "C0"})
    note: str = ""
    detail: str = ""

    @property
    def has_data(self) -> bool:
        return self.table is not None and len(self.table) > 1

    @property
    def legend(self) -> str:
        return f"{self.label} ({self.note})" if self.note else self.label

    @property
    def colour(self) -> str:
        return self.style.get("color", "C0")


@dataclass(frozen=True)
class TimeWindow:
    """A stretch of the time axis that a zoom panel shows: ``label``, ``start`` and ``stop`` [s]."""

    label: str
    start: float
    stop: float


def time_windows(scenario: Scenario, t_end: float) -> list[TimeWindow]:
    """The zoom panels of the time figures, from the scenario's ``[[disturbances]]``.

    The start-up: from 0 to the first disturbance's start (without a disturbance, the first
    :data:`_STARTUP_SHARE` of the run), where the robots converge from their off-slot initial
    poses.  The first disturbance: from half its duration before its start to 2.5 durations
    after its end (the recovery), clipped to the run.

    Parameters
    ----------
    scenario : Scenario
    t_end : float
        Last recorded time [s].

    Returns
    -------
    list of TimeWindow
        The start-up, then the disturbance (when the scenario has one that starts before ``t_end``).
    """
    if not scenario.disturbances:
        return [TimeWindow("start-up", 0.0, _STARTUP_SHARE * t_end)]
    d = min(scenario.disturbances, key=lambda d: d.start)
    span = d.stop - d.start
    windows = [TimeWindow("start-up", 0.0, min(d.start, t_end))] if d.start > 0 else []
    if d.start < t_end:
        windows.append(TimeWindow(f"disturbance on {d.robot}", max(0.0, d.start - _BEFORE * span),
                                  min(t_end, d.stop + _AFTER * span)))
    return windows


def _t_end(traces: Sequence[Trace], scenario: Scenario) -> float:
    ends = [float(t.table.time[-1]) for t in traces if t.has_data]
    return max(ends) if ends else (scenario.simulation.stop_time or 1.0)


# --------------------------------------------------------------------------- helpers
def shade_disturbances(ax: Axes, scenario: Scenario, *, label: bool = True) -> None:
    """Shade every ``[[disturbances]]`` interval [start, stop) on a time axis."""
    for k, d in enumerate(scenario.disturbances):
        text = f"disturbance on {d.robot}" if label and k == 0 else None
        if label and k > 0 and d.robot != scenario.disturbances[0].robot:
            text = f"disturbance on {d.robot}"
        ax.axvspan(d.start, d.stop, color=_DISTURBANCE_COLOUR, alpha=0.35, linewidth=0, zorder=0, label=text)


def _not_run(ax: Axes, trace: Trace) -> None:
    ax.text(0.5, 0.5, f"{trace.label}: no data" + (f"\n{trace.detail or trace.note}" if trace.detail or trace.note
                                                   else ""),
            ha="center", va="center", transform=ax.transAxes, fontsize=8, color="#555555", zorder=10,
            bbox=dict(facecolor="white", edgecolor="#bbbbbb", alpha=0.9))


def _save(fig, path: str | PathLike) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        fig.savefig(path, dpi=DPI, bbox_inches="tight")
    finally:
        plt.close(fig)
    return path


def _grid(n: int, ncols: int, panel: tuple[float, float], *, sharex=False, sharey=False):
    ncols = max(1, min(ncols, n))
    nrows = max(1, math.ceil(n / ncols))
    fig, axes = plt.subplots(nrows, ncols, figsize=(panel[0] * ncols, panel[1] * nrows), squeeze=False,
                             sharex=sharex, sharey=sharey)
    for ax in axes.flat[n:]:
        ax.set_visible(False)
    return fig, axes


def _time_grid(n_rows: int, windows: Sequence[TimeWindow], row_height: float):
    """A figure of ``n_rows`` rows, each the whole run (wide) and a zoom panel per window.

    Returns
    -------
    (figure, axes of shape (n_rows, 1 + len(windows)))
    """
    ratios = [2.2] + [1.0] * len(windows)
    fig, axes = plt.subplots(n_rows, len(ratios), figsize=(6.2 + 3.4 * len(windows), row_height * n_rows + 0.8),
                             squeeze=False, gridspec_kw={"width_ratios": ratios})
    for c in range(1, len(ratios)):
        for r in range(n_rows):
            axes[r, c].sharex(axes[0, c])
    for r in range(n_rows):
        axes[r, 0].sharex(axes[0, 0])
    return fig, axes


def _finish_time_grid(axes, windows: Sequence[TimeWindow], *, fit_y: bool = True) -> None:
    """Column titles, zoom limits (y fitted to what is drawn in each window) and time labels."""
    axes[0, 0].set_title("whole run", fontsize=9)
    for c, w in enumerate(windows, 1):
        axes[0, c].set_title(f"zoom: {w.label}, {w.start:g}-{w.stop:g} s", fontsize=9)
        for ax in axes[:, c]:
            ax.set_xlim(w.start, w.stop)
            if fit_y:
                _fit_y(ax, w.start, w.stop)
    for ax in axes[-1]:
        ax.set_xlabel("time [s]")
    for ax in axes.flat:
        ax.grid(True, linewidth=0.5, alpha=0.6)
        ax.tick_params(labelsize=8)


def _fit_y(ax: Axes, t0: float, t1: float) -> None:
    """Set the y range of ``ax`` to the data of its lines within ``t0 <= t <= t1`` (8 % margin)."""
    lo, hi = np.inf, -np.inf
    for line in ax.get_lines():
        x, y = (np.asarray(v, float) for v in line.get_data())
        if x.size < 3:  # axhline and legend stand-ins
            continue
        keep = (x >= t0) & (x <= t1) & np.isfinite(y)
        if keep.any():
            lo, hi = min(lo, y[keep].min()), max(hi, y[keep].max())
    if np.isfinite(lo) and np.isfinite(hi):
        pad = 0.08 * (hi - lo) if hi > lo else max(abs(hi), 1e-3) * 0.1
        ax.set_ylim(lo - pad, hi + pad)


def _column(table: RunTable, name: str) -> np.ndarray:
    return table.column(name) if table.has(name) else np.full(len(table), np.nan)


def _poses(table: RunTable, scenario: Scenario) -> tuple[np.ndarray, np.ndarray]:
    """Actual and reference poses, each (T, N, 3) [m, m, rad]."""
    names = [r.name for r in scenario.robots]
    pose = np.stack([np.stack([_column(table, f"{n}.{s}") for s in ("x", "y", "phi")], -1) for n in names], 1)
    ref = np.stack([np.stack([_column(table, f"planner.r{i}_ref_{s}[1]") for s in ("x", "y", "phi")], -1)
                    for i in range(1, len(names) + 1)], 1)
    return pose, ref


def _legend_below(fig, axes, ncol: int = 6) -> None:
    """One legend for the figure under its panels, from the labelled lines of every panel."""
    handles, labels = {}, {}
    for ax in np.ravel(axes):
        for h, lab in zip(*ax.get_legend_handles_labels()):
            if lab not in labels:
                labels[lab] = lab
                handles[lab] = h
    if handles:
        rows = math.ceil(len(handles) / ncol)
        fig.legend(list(handles.values()), list(labels), loc="lower center", ncol=min(ncol, len(handles)),
                   fontsize=8, frameon=False, bbox_to_anchor=(0.5, 0.0))
        height = fig.get_size_inches()[1]
        fig.tight_layout(rect=(0, min(0.3, (0.3 + 0.22 * rows) / height), 1, 1 - min(0.1, 0.45 / height)))
    else:
        fig.tight_layout(rect=(0, 0, 1, 0.95))


def _line(ax: Axes, trace: Trace, t, values, *, faded: bool = False, suffix: str = "") -> None:
    """One line of ``trace`` (or its legend stand-in when it has no data)."""
    style = {**trace.style, "linewidth": 1.3, **(_FADED if faded else {})}
    label = trace.legend + suffix
    if t is None:
        ax.plot([], [], **{**style, "marker": None}, label=f"{trace.label}{suffix} ({trace.note or 'no data'})")
    else:
        ax.plot(t, values, label=label, **style)


# --------------------------------------------------------------------------- Figs. 5 and 9
def _plane(ax: Axes, trace: Trace, scenario: Scenario) -> None:
    """The plane view of one run: obstacles, virtual centre, robots' paths and references."""
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    table = trace.table if trace.has_data else RunTable(np.empty(0), (), np.empty((0, 0)))
    _draw_obstacles(ax, scenario)
    _draw_virtual_centre(ax, table, scenario)
    for index in range(len(scenario.robots)):
        _draw_robot(ax, table, scenario, index, colours[index % len(colours)])
    _limits(ax, table, scenario)
    if not trace.has_data:
        _not_run(ax, trace)
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.grid(True, linewidth=0.5, alpha=0.6)
    ax.set_title(trace.legend, fontsize=10)


def plot_paths(traces: Sequence[Trace], scenario: Scenario, path: str | PathLike, title: str) -> Path:
    """Paths of the robots and their references, the virtual centre and the obstacles, a panel per trace.

    Parameters
    ----------
    traces : sequence of Trace
        One panel each (2 columns).
    scenario : Scenario
    path : str or path-like
        PNG file to write.
    title : str
        Figure title.

    Returns
    -------
    pathlib.Path
    """
    fig, axes = _grid(len(traces), 2, (5.2, 5.4))
    for ax, trace in zip(axes.flat, traces):
        _plane(ax, trace, scenario)
    fig.suptitle(title)
    _legend_below(fig, axes, ncol=5)
    return _save(fig, path)


def plot_path_differences(with_term: Sequence[Trace], without_term: Sequence[Trace], scenario: Scenario,
                          path: str | PathLike, title: str) -> Path:
    """What the formation term changes in the paths: |p_i with - p_i without| [m] against time.

    The plane views with and without the term look alike at the scale of the obstacles (the
    change is centimetres), so each controller gets a panel of the distance, at the same time,
    between each robot's position with the term and without it, the reference path being the
    same in both runs; and the plane view of its run with the term.

    Parameters
    ----------
    with_term, without_term : sequence of Trace
        The same controllers in the same order.
    scenario : Scenario
    path : str or path-like
    title : str
    """
    n = len(with_term)
    names = [r.name for r in scenario.robots]
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    ncols = min(n, 4)
    fig = plt.figure(figsize=(4.1 * ncols, 4.3 + 2.6 * math.ceil(n / ncols)))
    grid = fig.add_gridspec(2 * math.ceil(n / ncols), ncols, height_ratios=[1.6, 1.0] * math.ceil(n / ncols))
    axes = []
    for k, (on, off) in enumerate(zip(with_term, without_term)):
        r, c = 2 * (k // ncols), k % ncols
        plane, diff = fig.add_subplot(grid[r, c]), fig.add_subplot(grid[r + 1, c])
        axes += [plane, diff]
        _plane(plane, on, scenario)
        plane.set_title(f"{on.legend}: paths with the term", fontsize=9)
        shade_disturbances(diff, scenario)
        if on.has_data and off.has_data:
            steps = min(len(on.table), len(off.table))
            p_on, _ = _poses(on.table, scenario)
            p_off, _ = _poses(off.table, scenario)
            gap = np.linalg.norm(p_on[:steps, :, :2] - p_off[:steps, :, :2], axis=-1)
            for i, name in enumerate(names):
                diff.plot(on.table.time[:steps], gap[:, i], color=colours[i % len(colours)], linewidth=1.2,
                          label=f"{name}: with - without the term")
        else:
            _not_run(diff, on if not on.has_data else off)
        diff.set_ylabel("|p with - p without| [m]", fontsize=8)
        diff.set_xlabel("time [s]")
        diff.grid(True, linewidth=0.5, alpha=0.6)
        diff.tick_params(labelsize=8)
    fig.suptitle(title)
    _legend_below(fig, np.array(axes), ncol=5)
    return _save(fig, path)


# --------------------------------------------------------------------------- Figs. 6 and 11
def plot_formation_errors(traces: Sequence[Trace], scenario: Scenario, path: str | PathLike, title: str, *,
                          compare: Sequence[Trace] = (), compare_label: str = "") -> Path:
    """Formation error ``|(p_i - p_j) - (p_di - p_dj)|`` [m] of every robot pair against time, one line per
    trace; each row the whole run and a zoom on the start-up and on the first disturbance.

    Parameters
    ----------
    traces : sequence of Trace
    scenario : Scenario
    path : str or path-like
    title : str
    compare : sequence of Trace, optional
        Drawn faded in the same styles, e.g. the runs without the formation term beside those with it.
    compare_label : str
        Appended to their legend entries (``" without the term"``).

    With more than :data:`MAX_PAIR_PANELS` pairs, one row shows the RMS over the pairs.
    """
    names = [r.name for r in scenario.robots]
    pairs = [(i, j) for i in range(len(names)) for j in range(i + 1, len(names))]
    per_pair = 0 < len(pairs) <= MAX_PAIR_PANELS
    n_rows = len(pairs) if per_pair else 1
    windows = time_windows(scenario, _t_end(list(traces) + list(compare), scenario))
    fig, axes = _time_grid(n_rows, windows, 2.3)

    def errors_of(trace):
        pose, ref = _poses(trace.table, scenario)
        errors = pair_position_errors(pose[..., :2], ref[..., :2])
        if per_pair:
            return [errors[p] for p in pairs]
        if errors:
            return [np.sqrt(np.mean(np.stack(list(errors.values()), -1) ** 2, axis=-1))]
        return [np.zeros(len(trace.table))]

    for group, faded in ((compare, True), (traces, False)):
        for trace in group:
            values = errors_of(trace) if trace.has_data else [None] * n_rows
            for k in range(n_rows):
                for ax in axes[k]:
                    _line(ax, trace, trace.table.time if trace.has_data else None, values[k], faded=faded,
                          suffix=compare_label if faded else "")
    for k in range(n_rows):
        for ax in axes[k]:
            shade_disturbances(ax, scenario)
        what = f"{names[pairs[k][0]]} - {names[pairs[k][1]]}" if per_pair else "RMS over robot pairs"
        axes[k, 0].set_ylabel(f"{what}\nformation error [m]", fontsize=9)
    _finish_time_grid(axes, windows)
    fig.suptitle(title)
    _legend_below(fig, axes)
    return _save(fig, path)


# --------------------------------------------------------------------------- Figs. 7 and 10
def plot_tracking_errors(traces: Sequence[Trace], scenario: Scenario, path: str | PathLike, title: str) -> Path:
    """Tracking errors ``x - x_d`` [m], ``y - y_d`` [m], ``phi - phi_d`` [rad] of every robot (a row each),
    the whole run and a zoom on the start-up and on the first disturbance."""
    names = [r.name for r in scenario.robots]
    components = (("x - x_d [m]", 0), ("y - y_d [m]", 1), ("phi - phi_d [rad]", 2))
    windows = time_windows(scenario, _t_end(traces, scenario))
    fig, axes = _time_grid(len(names) * len(components), windows, 1.55)
    data = {}
    for trace in traces:
        if trace.has_data:
            pose, ref = _poses(trace.table, scenario)
            data[trace.label] = tracking_error(pose, ref)  # (T, N, 3)
    for n, name in enumerate(names):
        for r, (ylabel, k) in enumerate(components):
            row = axes[n * len(components) + r]
            for ax in row:
                shade_disturbances(ax, scenario)
                for trace in traces:
                    values = data[trace.label][:, n, k] if trace.label in data else None
                    _line(ax, trace, trace.table.time if trace.label in data else None, values)
            row[0].set_ylabel(f"({chr(ord('a') + n)}) {name}\n{ylabel}", fontsize=8)
    _finish_time_grid(axes, windows)
    fig.suptitle(title)
    _legend_below(fig, axes)
    return _save(fig, path)


# --------------------------------------------------------------------------- Figs. 8 and 12
def plot_torques(traces: Sequence[Trace], scenario: Scenario, path: str | PathLike, title: str,
                 robot: int = 0) -> Path:
    """Commanded wheel torques tauR, tauL [N.m] of robot ``robot`` (0-based), a row per trace (the whole
    run and a zoom on the start-up and on the first disturbance), limits drawn."""
    name = scenario.robots[robot].name
    limit = scenario.robot.max_torque
    windows = time_windows(scenario, _t_end(traces, scenario))
    fig, axes = _time_grid(len(traces), windows, 2.1)
    for row, trace in zip(axes, traces):
        for ax in row:
            shade_disturbances(ax, scenario)
            ax.axhline(limit, **_LIMIT_STYLE, label=f"limit +-{limit:g} N.m")
            ax.axhline(-limit, **_LIMIT_STYLE)
            if trace.has_data:
                t = trace.table.time
                ax.plot(t, _column(trace.table, f"{name}_controller.tauR"), color="C0", linewidth=1.0,
                        label="right wheel tauR")
                ax.plot(t, _column(trace.table, f"{name}_controller.tauL"), color="C1", linewidth=1.0,
                        linestyle="--", label="left wheel tauL")
            else:
                _not_run(ax, trace)
            ax.set_ylim(-1.25 * limit, 1.25 * limit)
        row[0].set_ylabel(f"{trace.legend}\ntorque [N.m]", fontsize=9)
    _finish_time_grid(axes, windows, fit_y=False)
    fig.suptitle(f"{title}: wheel torques of {name}")
    _legend_below(fig, axes)
    return _save(fig, path)


# --------------------------------------------------------------------------- Figs. 13 and 14
def _label_wheel_panel(ax, n: int, c: int, names: Sequence[str], trace: Trace, fontsize: float) -> None:
    """Grid and labels of the wheel-speed panel of robot ``names[n]`` (row) and ``trace`` (column ``c``):
    the robot on the first column, ``(a)``, ``(b)``, ... and the trace's legend on the first row, the
    time axis on the last."""
    ax.grid(True, linewidth=0.5, alpha=0.6)
    if c == 0:
        ax.set_ylabel(f"{names[n]}\nwheel speed [rad/s]")
    if n == 0:
        ax.set_title(f"({chr(ord('a') + c)}) {trace.legend}", fontsize=fontsize)
    if n == len(names) - 1:
        ax.set_xlabel("time [s]")


def _wheel_panels(columns: Sequence[Trace], scenario: Scenario, path, title: str, *, desired: bool) -> Path:
    names = [r.name for r in scenario.robots]
    limit = scenario.robot.max_wheel_speed
    fig, axes = plt.subplots(len(names), len(columns), figsize=(6.0 * len(columns), 2.5 * len(names)),
                             squeeze=False, sharex=True, sharey=True)
    for c, trace in enumerate(columns):
        for n, name in enumerate(names):
            ax = axes[n, c]
            shade_disturbances(ax, scenario)
            ax.axhline(limit, **_LIMIT_STYLE, label=f"limit +-{limit:g} rad/s")
            ax.axhline(-limit, **_LIMIT_STYLE)
            if trace.has_data:
                t = trace.table.time
                for wheel, colour, side in (("wR", "C0", "right"), ("wL", "C1", "left")):
                    ax.plot(t, _column(trace.table, f"{name}.{wheel}"), color=colour, linewidth=1.1,
                            label=f"{side} wheel {wheel}" + (" actual" if desired else ""))
                    if desired:
                        ax.plot(t, _column(trace.table, f"planner.r{n + 1}_ref_{wheel}[1]"), color=colour,
                                linestyle="--", linewidth=1.0, alpha=0.8, label=f"{side} wheel {wheel} desired")
            else:
                _not_run(ax, trace)
            _label_wheel_panel(ax, n, c, names, trace, fontsize=10)
    fig.suptitle(title)
    _legend_below(fig, axes)
    return _save(fig, path)


def plot_wheel_speeds(constrained: Trace, unconstrained: Trace, scenario: Scenario, path: str | PathLike,
                      title: str) -> Path:
    """Wheel speeds wR, wL [rad/s] of every robot (rows), (a) with and (b) without the wheel-speed constraint."""
    return _wheel_panels([constrained, unconstrained], scenario, path, title, desired=False)


def plot_wheel_speed_tracking(constrained: Trace, unconstrained: Trace, scenario: Scenario,
                              path: str | PathLike, title: str) -> Path:
    """Actual (solid) and desired (dashed, the planner's reference) wheel speeds [rad/s] of every robot,
    (a) with and (b) without the wheel-speed constraint (the order of Fig. 13)."""
    return _wheel_panels([constrained, unconstrained], scenario, path, title, desired=True)


# --------------------------------------------------------------------------- the noise study
def plot_estimated_wheel_speeds(columns: Sequence[Trace], scenario: Scenario, path: str | PathLike, title: str,
                                margin_sigmas: float, until: float | None = None, zoom: float = 2.5) -> Path:
    """True (solid) wheel speeds [rad/s] of every robot (rows), a column per trace, and what the
    controller acts on (dashed): the estimate ``<robot>_estimator.wR``, ``.wL`` where the run has an
    estimator, else the measurement ``<robot>.wR_meas``, ``.wL_meas``; the limit and, with an
    estimator, the tightened limit ``max_wheel_speed - margin_sigmas * max(wR_std, wL_std)`` the
    controller keeps the estimate within (:func:`controllers.interface.tightened_wheel_speed_limit`).
    Each panel zooms on the limit on the side of its largest true |w| (``zoom`` [rad/s] inside it,
    0.6 rad/s beyond) and states that largest |w|.  ``until`` [s] ends the time axis (default: the
    whole run)."""
    from controllers.interface import tightened_wheel_speed_limit

    names = [r.name for r in scenario.robots]
    limit = scenario.robot.max_wheel_speed
    fig, axes = plt.subplots(len(names), len(columns), figsize=(4.2 * len(columns), 2.4 * len(names)),
                             squeeze=False, sharex=True)
    for c, trace in enumerate(columns):
        for n, name in enumerate(names):
            ax = axes[n, c]
            shade_disturbances(ax, scenario)
            if trace.has_data:
                side = _true_and_seen(ax, trace.table, name, limit, margin_sigmas, tightened_wheel_speed_limit)
                ax.axhline(side * limit, **_LIMIT_STYLE, label=f"limit +-{limit:g} rad/s")
                low, high = sorted((side * (limit - zoom), side * (limit + 0.6)))
                ax.set_ylim(low, high)
            else:
                _not_run(ax, trace)
            if until is not None:
                ax.set_xlim(0.0, until)
            _label_wheel_panel(ax, n, c, names, trace, fontsize=9)
    fig.suptitle(title)
    _legend_below(fig, axes, ncol=3)
    return _save(fig, path)


def _true_and_seen(ax: Axes, table: RunTable, name: str, limit: float, margin_sigmas: float, tightened) -> float:
    """One robot's panel of :func:`plot_estimated_wheel_speeds`; returns the sign of its largest true |w|."""
    t, est = table.time, f"{name}_estimator"
    estimated = table.has(f"{est}.wR")
    for wheel, colour, side in (("wR", "C0", "right"), ("wL", "C1", "left")):
        ax.plot(t, _column(table, f"{name}.{wheel}"), color=colour, linewidth=1.1, label=f"{side} wheel {wheel}, true")
        seen = f"{est}.{wheel}" if estimated else f"{name}.{wheel}_meas"
        if table.has(seen):
            ax.plot(t, _column(table, seen), color=colour, linestyle="--", linewidth=0.8, alpha=0.85,
                    label=f"{side} wheel {wheel}, " + ("estimated" if estimated else "measured"))
    true = np.stack([_column(table, f"{name}.{w}") for w in ("wR", "wL")])
    sign = 1.0 if np.nanmax(true) >= -np.nanmin(true) else -1.0
    if table.has(f"{est}.wR_std"):
        zero = np.zeros_like(t)
        std = np.stack([zero, zero, zero, _column(table, f"{est}.wR_std"), _column(table, f"{est}.wL_std")], axis=1)
        bound = np.array([tightened(limit, row, margin_sigmas) for row in std])
        ax.plot(t, sign * bound, color=_LIMIT_STYLE["color"], linewidth=0.8,
                label=f"tightened limit (limit - {margin_sigmas:g} std)")
    ax.text(0.99, 0.04, f"max true |w| {float(np.nanmax(np.abs(true))):.3f} rad/s", transform=ax.transAxes,
            ha="right", fontsize=7)
    return sign


# --------------------------------------------------------------------------- comparison
def _robots_sum(metrics: Mapping | None, window: str | None, key: str, components: Sequence[str]) -> float | None:
    """Sum over robots of ``key`` (``tracking_iae``, ``control_effort``) components, whole run or a window."""
    if not metrics or metrics.get("final_time") is None:
        return None
    robots = (metrics.get(window) or {}).get("robots") if window else metrics.get("robots")
    try:
        return float(sum(r[key][c] for r in robots.values() for c in components))
    except (AttributeError, KeyError, TypeError):
        return None


def _rms(metrics: Mapping | None, window: str | None) -> float | None:
    if not metrics:
        return None
    return (metrics.get(window) or {}).get("formation_error_rms") if window else metrics.get("formation_error_rms")


#: the comparison's panels, one quantity each: (label with unit, value of a metrics dict in a window)
COMPARISON_QUANTITIES = (
    ("formation error RMS [m]", lambda m, w: _rms(m, w)),
    ("tracking IAE of x + y,\nsum over robots [m.s]", lambda m, w: _robots_sum(m, w, "tracking_iae", ("x", "y"))),
    ("tracking IAE of phi,\nsum over robots [rad.s]", lambda m, w: _robots_sum(m, w, "tracking_iae", ("phi",))),
    ("control effort, sum over robots\nand wheels [N^2.m^2.s]",
     lambda m, w: _robots_sum(m, w, "control_effort", ("tauR", "tauL"))),
)


def plot_comparison(groups: Mapping[str, Mapping[str, Mapping | None]], path: str | PathLike,
                    title: str) -> Path:
    """Bar charts comparing the controllers, one quantity per chart (:data:`COMPARISON_QUANTITIES`),
    over the whole run (first row) and from the first disturbance's start on (second row).

    Parameters
    ----------
    groups : mapping
        Controller label -> {variant label -> metrics dict (``metrics.json``) or None}; every
        controller should use the same variant labels (bars of one colour each).
    path : str or path-like
    title : str

    Returns
    -------
    pathlib.Path
    """
    labels = list(groups)
    variants = []
    for per in groups.values():
        variants += [v for v in per if v not in variants]
    windows = (("whole run", None), ("from the disturbance on", "from_disturbance"))
    fig, axes = plt.subplots(len(windows), len(COMPARISON_QUANTITIES),
                             figsize=(4.3 * len(COMPARISON_QUANTITIES), 3.9 * len(windows)), squeeze=False)
    width = 0.8 / max(1, len(variants))
    x = np.arange(len(labels))
    hatches = ("", "//", "..", "xx")
    for row, (when, window) in zip(axes, windows):
        for ax, (ylabel, value_of) in zip(row, COMPARISON_QUANTITIES):
            for v, variant in enumerate(variants):
                values = [value_of(groups[label].get(variant), window) if variant in groups[label] else "absent"
                          for label in labels]
                heights = [np.nan if not isinstance(val, float) else val for val in values]
                pos = x - 0.4 + width * (v + 0.5)
                ax.bar(pos, heights, width, color=f"C{v}", hatch=hatches[v % len(hatches)], edgecolor="white",
                       label=variant)
                finite = [h for h in heights if np.isfinite(h)]
                top = max(finite) if finite else 1.0
                for p, val in zip(pos, values):
                    text = f"{val:.3g}" if isinstance(val, float) else ("not run" if val == "absent" else "n/a")
                    ax.text(p, (val if isinstance(val, float) else 0.0) + 0.01 * top, text, ha="center",
                            va="bottom", fontsize=7, rotation=90)
            ax.set_xticks(x, labels, fontsize=8)
            ax.set_xlim(-0.5 - 0.5 * max(0, 3 - len(labels)), len(labels) - 0.5 + 0.5 * max(0, 3 - len(labels)))
            ax.set_ylabel(ylabel, fontsize=8)
            ax.set_title(when, fontsize=9)
            ax.margins(y=0.25)
            ax.grid(True, axis="y", linewidth=0.5, alpha=0.6)
    fig.suptitle(title)
    _legend_below(fig, axes)
    return _save(fig, path)
