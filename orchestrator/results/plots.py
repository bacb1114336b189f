"""Figures of one co-simulation run (matplotlib, Agg backend: no display needed).

:func:`plot_trajectory` draws the plane view of the paper's Figure 5: the
obstacles, the virtual-centre path from its start to the goal, every robot's
actual and reference paths and the robots' bodies at the start and the end.  A moving
obstacle is drawn as its recorded track (:func:`orchestrator.results.metrics.obstacle_tracks`),
its disc dashed at the start and outlined at every time mark (:func:`time_marks`), where the
virtual centre is marked too, both labelled with the time: who was where when.
"""
from __future__ import annotations

from os import PathLike
from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402  (the backend must be chosen first)
import numpy as np  # noqa: E402
from matplotlib.axes import Axes  # noqa: E402
from matplotlib.patches import Circle  # noqa: E402

from controllers import registry  # noqa: E402
from orchestrator.results.metrics import RunTable, obstacle_tracks  # noqa: E402
from orchestrator.scenario import Scenario  # noqa: E402

__all__ = ["plot_trajectory", "controller_label", "time_marks"]

#: figure size [in] and resolution [dots per inch] of the saved figures
FIGSIZE = (7.0, 7.0)
DPI = 120
_OBSTACLE_FACE = "#d9d9d9"
_OBSTACLE_EDGE = "#404040"
_MARGIN = 0.3  # blank border around the drawn items [m]
_TRACK = "#8c510a"  # a moving obstacle's track and time marks
#: spacings [s] the time marks may take; the first that gives at most MAX_MARKS marks over the run
MARK_STEPS = (1.0, 2.0, 5.0, 10.0, 20.0, 30.0, 60.0, 120.0, 300.0)
MAX_MARKS = 8


def controller_label(scenario: Scenario) -> str:
    """``"<controller name>, formation term on|off"`` for titles and legends."""
    kind = scenario.controller.kind
    name = registry.get(kind).title
    return f"{name} ({kind}), formation term {'on' if scenario.controller.formation_cost else 'off'}"


def _xy(table: RunTable, x: str, y: str) -> np.ndarray | None:
    """Columns ``x`` and ``y`` as a (T, 2) array, or None when either was not recorded."""
    if not (table.has(x) and table.has(y)):
        return None
    return np.stack([table.column(x), table.column(y)], axis=-1)


def _draw_obstacles(ax: Axes, scenario: Scenario, moving: bool = True) -> None:
    """Fixed obstacles as filled light-grey discs with a dark edge, labelled Obs1, Obs2, ...; a moving one
    (unless not ``moving``) as a dashed disc at its start, labelled so."""
    first = True
    for k, obstacle in enumerate(scenario.obstacles, 1):
        if obstacle.moving and not moving:
            continue
        ax.add_patch(Circle(obstacle.center, obstacle.radius, facecolor=_OBSTACLE_FACE,
                            edgecolor=_OBSTACLE_EDGE, linewidth=1.2, zorder=1,
                            linestyle="--" if obstacle.moving else "-", alpha=0.6 if obstacle.moving else 1.0,
                            label="obstacles" if first else None))
        first = False
        ax.annotate(f"Obs{k}", obstacle.center, ha="center", va="center", fontsize=10,
                    color=_OBSTACLE_EDGE, zorder=2)


def time_marks(time: np.ndarray) -> np.ndarray:
    """Indices of the samples at the time marks of a run recorded at ``time`` (T,) [s]: every multiple of
    the first :data:`MARK_STEPS` spacing that gives at most :data:`MAX_MARKS` marks after t = 0 (the nearest
    sample to each)."""
    if len(time) < 2:
        return np.zeros(0, int)
    span = float(time[-1] - time[0])
    step = next((s for s in MARK_STEPS if span / s <= MAX_MARKS), MARK_STEPS[-1])
    marks = np.arange(time[0] + step, time[-1] + 1e-9, step)
    return np.unique(np.clip(np.searchsorted(time, marks - 1e-9), 0, len(time) - 1))


def _draw_tracks(ax: Axes, table: RunTable, scenario: Scenario) -> None:
    """Every moving obstacle's recorded track, its disc outlined at each time mark, and the virtual centre
    marked at the same times; each mark labelled with its time [s]."""
    moving = [k for k, _ in scenario.moving_obstacles()]
    if not moving or len(table.time) < 2:
        return
    tracks = obstacle_tracks(table, scenario)  # (T, K, 2)
    marks = time_marks(table.time)
    for n, k in enumerate(moving):
        track, radius = tracks[:, k], scenario.obstacles[k].radius
        ax.plot(track[:, 0], track[:, 1], "-", color=_TRACK, linewidth=1.0, zorder=2,
                label="moving obstacle's track" if n == 0 else None)
        for j in marks:
            ax.add_patch(Circle(track[j], radius, facecolor="none", edgecolor=_TRACK, linewidth=0.8,
                                alpha=0.7, zorder=2))
            ax.annotate(f"{table.time[j]:g} s", track[j], ha="center", va="center", fontsize=6, color=_TRACK,
                        zorder=2)
    vc = _xy(table, "planner.vc_x", "planner.vc_y")
    if vc is None:
        return
    ax.plot(vc[marks, 0], vc[marks, 1], "o", color="black", markersize=3, zorder=6,
            label="time marks (virtual centre)")
    for j in marks:
        ax.annotate(f"{table.time[j]:g} s", vc[j], xytext=(3, 3), textcoords="offset points", fontsize=6,
                    color="black", zorder=6)


def _draw_virtual_centre(ax: Axes, table: RunTable, scenario: Scenario) -> None:
    """Dashed black path of the virtual centre, a square at its start and a star at the goal."""
    path = _xy(table, "planner.vc_x", "planner.vc_y")
    if path is not None and len(path):
        ax.plot(path[:, 0], path[:, 1], "--", color="black", linewidth=1.4, zorder=3, label="virtual centre")
    start, goal = scenario.planner.start, scenario.planner.goal
    ax.plot(start[0], start[1], "s", color="black", markersize=8, zorder=6, label="start")
    ax.plot(goal[0], goal[1], "*", color="black", markersize=15, zorder=6, label="goal")


def _draw_body(ax: Axes, pose, radius: float, colour, *, filled: bool) -> None:
    """A robot's disc of ``radius`` [m] at ``pose`` (x, y, phi), with a heading tick."""
    x, y, phi = pose
    face = colour if filled else "none"
    ax.add_patch(Circle((x, y), radius, facecolor=face, edgecolor=colour, alpha=0.35 if filled else 0.9,
                        linewidth=1.2, zorder=4))
    if np.isfinite(phi):
        ax.plot([x, x + radius * np.cos(phi)], [y, y + radius * np.sin(phi)], "-", color=colour,
                linewidth=1.2, zorder=5)


def _draw_robot(ax: Axes, table: RunTable, scenario: Scenario, index: int, colour) -> None:
    """Actual path (solid), reference path (dotted) and bodies at start and end of robot ``index`` (0-based)."""
    name = scenario.robots[index].name
    path = _xy(table, f"{name}.x", f"{name}.y")
    if path is not None and len(path):
        ax.plot(path[:, 0], path[:, 1], "-", color=colour, linewidth=1.6, zorder=4, label=name)
    ref = _xy(table, f"planner.r{index + 1}_ref_x[1]", f"planner.r{index + 1}_ref_y[1]")
    if ref is not None and len(ref):
        ax.plot(ref[:, 0], ref[:, 1], ":", color=colour, linewidth=1.0, zorder=3, label=f"{name} reference")
    if path is None or not len(path):
        return
    phi = table.column(f"{name}.phi") if table.has(f"{name}.phi") else np.full(len(path), np.nan)
    radius = scenario.robot.body_radius
    _draw_body(ax, (*path[0], phi[0]), radius, colour, filled=False)
    _draw_body(ax, (*path[-1], phi[-1]), radius, colour, filled=True)


def _limits(ax: Axes, table: RunTable, scenario: Scenario) -> None:
    """Fit the view to the obstacles, the planner's points and every recorded path, equal aspect."""
    corners = np.array([[-1.0, -1.0], [1.0, 1.0]])
    radius = scenario.robot.body_radius
    boxes = [np.array([scenario.planner.start[:2], scenario.planner.goal[:2]])]
    boxes += [np.asarray(o.center) + o.radius * corners for o in scenario.obstacles]
    if scenario.moving_obstacles() and len(table.time):
        tracks = obstacle_tracks(table, scenario)
        boxes += [tracks[:, k] + o.radius * c for k, o in scenario.moving_obstacles() for c in corners]
    boxes += [np.asarray(spec.initial_pose[:2]) + radius * corners for spec in scenario.robots]
    for spec in scenario.robots:
        path = _xy(table, f"{spec.name}.x", f"{spec.name}.y")
        if path is not None and len(path):
            boxes += [path - radius, path + radius]
    points = np.concatenate(boxes)
    points = points[np.all(np.isfinite(points), axis=1)]
    centre = 0.5 * (points.min(axis=0) + points.max(axis=0))
    half = 0.5 * np.max(points.max(axis=0) - points.min(axis=0)) + _MARGIN  # square view
    ax.set_xlim(centre[0] - half, centre[0] + half)
    ax.set_ylim(centre[1] - half, centre[1] + half)
    ax.set_aspect("equal", adjustable="box")


def plot_trajectory(table: RunTable, scenario: Scenario, path: str | PathLike, title: str | None = None) -> Path:
    """Draw the plane view of a run (the paper's Figure 5) and save it as an image.

    Parameters
    ----------
    table : RunTable
        The recorded run; columns that were not recorded are left out of the figure.
    scenario : Scenario
        The scenario that was run (obstacles, start, goal, robots, body radius).
    path : str or path-like
        Image file to write; the format follows its suffix (e.g. ``.png``).
    title : str, optional
        First title line; the second always names the controller and whether
        the formation term was on.

    Returns
    -------
    pathlib.Path
        The written file.
    """
    fig, ax = plt.subplots(figsize=FIGSIZE, dpi=DPI)
    try:
        _draw_obstacles(ax, scenario)
        _draw_tracks(ax, table, scenario)
        _draw_virtual_centre(ax, table, scenario)
        colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
        for index in range(len(scenario.robots)):
            _draw_robot(ax, table, scenario, index, colours[index % len(colours)])
        _limits(ax, table, scenario)
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m]")
        ax.grid(True, linewidth=0.5, alpha=0.6)
        label = controller_label(scenario)
        ax.set_title(f"{title}\n{label}" if title else label)
        ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.09), ncol=4, fontsize=8, frameon=False)
        path = Path(path)
        fig.savefig(path, dpi=DPI, bbox_inches="tight")
    finally:
        plt.close(fig)
    return path
