"""Figures of the study report, one per figure of the paper's simulation results.

Every function draws one PNG from recorded runs (:class:`Trace`: a label, a
colour and the run's :class:`~orchestrator.results.metrics.RunTable`, or ``None`` for
a run that failed before recording anything or was not run) and the
:class:`~orchestrator.scenario.Scenario` (obstacles, robot names, limits,
``[[disturbances]]``, whose intervals are shaded on every time axis).  Time
plots use the recorded columns of docs/design.md:

==========================  =========================================  ===================
function                    what                                        paper
==========================  =========================================  ===================
:func:`plot_paths`          paths, obstacles, virtual centre, a panel   Figs. 5 and 9
                            per controller
:func:`plot_formation_errors`  ``|(p_i - p_j) - (p_di - p_dj)|`` per       Figs. 6 and 11
                            robot pair
:func:`plot_tracking_errors`  ``x - x_d``, ``y - y_d``, ``phi - phi_d``   Figs. 7 and 10
                            per robot
:func:`plot_torques`        one robot's wheel torques, limit drawn      Figs. 8 and 12
:func:`plot_wheel_speeds`   wheel speeds with and without the           Fig. 13
                            wheel-speed constraint
:func:`plot_wheel_speed_tracking`  actual against desired wheel speeds  Fig. 14
:func:`plot_estimated_wheel_speeds`  true and estimated wheel speeds     (noise study)
                            under noise, limit and tightened limit
:func:`plot_comparison`     bar chart: formation error, tracking IAE,   (Table 5)
                            control effort per controller
==========================  =========================================  ===================

The Agg backend is used: no display is needed.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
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
    "Trace", "kind_colour", "kind_style", "DPI", "shade_disturbances", "plot_paths", "plot_formation_errors",
    "plot_tracking_errors", "plot_torques", "plot_wheel_speeds", "plot_wheel_speed_tracking",
    "plot_estimated_wheel_speeds", "plot_comparison", "tracking_total", "effort_total",
]

#: resolution of the saved figures [dots per inch]
DPI = 110
#: line styles by the kind's place in the registry (MPC and Laguerre MPC often lie on top of each other)
_STYLES = ("-", "--", "-.", "-")


def kind_colour(kind: str) -> str:
    """One colour per controller kind, the same in every figure: matplotlib's cycle colour of
    the kind's place in :mod:`controllers.registry` (C7 for an unregistered one)."""
    names = registry.kind_names()
    return f"C{names.index(kind) % 10}" if kind in names else "C7"


def kind_style(kind: str) -> str:
    """One line style per controller kind (by its place in the registry)."""
    names = registry.kind_names()
    return _STYLES[names.index(kind) % len(_STYLES)] if kind in names else "-"
_LIMIT_STYLE = dict(color="#b2182b", linestyle=":", linewidth=1.2)
_DISTURBANCE_COLOUR = "#fdb863"
#: at most this many robot pairs get a panel of their own (more: one panel of the RMS over pairs)
MAX_PAIR_PANELS = 6


@dataclass(frozen=True)
class Trace:
    """One run as drawn in a figure.

    Attributes
    ----------
    label : str
        Legend / panel title, e.g. ``"NMPC"``.
    table : RunTable or None
        The recorded run; None (or a table without rows) draws "not run".
    colour : str
        Matplotlib colour of the run's lines.
    note : str
        One or two words on a missing or incomplete run (``"failed"``), shown in legends and titles.
    detail : str
        Why, in a sentence (shown in the panel of a run without data).
    linestyle : str
        Matplotlib line style of the run's lines in figures with a line per trace.
    """

    label: str
    table: RunTable | None
    colour: str = "C0"
    note: str = ""
    detail: str = ""
    linestyle: str = "-"

    @property
    def has_data(self) -> bool:
        return self.table is not None and len(self.table) > 1

    @property
    def legend(self) -> str:
        return f"{self.label} ({self.note})" if self.note else self.label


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
        fig.legend(list(handles.values()), list(labels), loc="lower center", ncol=min(ncol, len(handles)),
                   fontsize=8, frameon=False, bbox_to_anchor=(0.5, -0.01))
        fig.tight_layout(rect=(0, 0.06 if len(handles) <= ncol else 0.1, 1, 0.95))
    else:
        fig.tight_layout(rect=(0, 0, 1, 0.95))


# --------------------------------------------------------------------------- Figs. 5 and 9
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
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for ax, trace in zip(axes.flat, traces):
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
    fig.suptitle(title)
    _legend_below(fig, axes, ncol=5)
    return _save(fig, path)


# --------------------------------------------------------------------------- Figs. 6 and 11
def plot_formation_errors(traces: Sequence[Trace], scenario: Scenario, path: str | PathLike,
                          title: str) -> Path:
    """Formation error ``|(p_i - p_j) - (p_di - p_dj)|`` [m] of every robot pair against time, one line per trace.

    With more than :data:`MAX_PAIR_PANELS` pairs, one panel shows the RMS over the pairs.
    """
    names = [r.name for r in scenario.robots]
    pairs = [(i, j) for i in range(len(names)) for j in range(i + 1, len(names))]
    per_pair = 0 < len(pairs) <= MAX_PAIR_PANELS
    n_panels = len(pairs) if per_pair else 1
    fig, axes = _grid(n_panels, 1, (9.0, 2.4), sharex=True)
    for k, ax in enumerate(axes.flat[:n_panels]):
        shade_disturbances(ax, scenario)
        for trace in traces:
            if not trace.has_data:
                ax.plot([], [], color=trace.colour, label=f"{trace.label} ({trace.note or 'no data'})")
                continue
            pose, ref = _poses(trace.table, scenario)
            errors = pair_position_errors(pose[..., :2], ref[..., :2])
            if per_pair:
                values = errors[pairs[k]]
            elif errors:
                values = np.sqrt(np.mean(np.stack(list(errors.values()), -1) ** 2, axis=-1))
            else:
                values = np.zeros(len(trace.table))
            ax.plot(trace.table.time, values, color=trace.colour, linestyle=trace.linestyle, linewidth=1.2,
                    label=trace.legend)
        what = (f"{names[pairs[k][0]]} - {names[pairs[k][1]]}" if per_pair else "RMS over robot pairs")
        ax.set_ylabel("formation error [m]")
        ax.set_title(what, fontsize=9, loc="left")
        ax.grid(True, linewidth=0.5, alpha=0.6)
    axes.flat[n_panels - 1].set_xlabel("time [s]")
    fig.suptitle(title)
    _legend_below(fig, axes)
    return _save(fig, path)


# --------------------------------------------------------------------------- Figs. 7 and 10
def plot_tracking_errors(traces: Sequence[Trace], scenario: Scenario, path: str | PathLike, title: str) -> Path:
    """Tracking errors ``x - x_d`` [m], ``y - y_d`` [m], ``phi - phi_d`` [rad] (rows) of every robot (columns)."""
    names = [r.name for r in scenario.robots]
    rows = (("x - x_d [m]", 0), ("y - y_d [m]", 1), ("phi - phi_d [rad]", 2))
    fig, axes = plt.subplots(3, len(names), figsize=(4.2 * len(names), 7.5), squeeze=False, sharex=True)
    data = {}
    for trace in traces:
        if trace.has_data:
            pose, ref = _poses(trace.table, scenario)
            data[trace.label] = tracking_error(pose, ref)  # (T, N, 3)
    for n, name in enumerate(names):
        for r, (ylabel, k) in enumerate(rows):
            ax = axes[r, n]
            shade_disturbances(ax, scenario)
            for trace in traces:
                if trace.label in data:
                    ax.plot(trace.table.time, data[trace.label][:, n, k], color=trace.colour,
                            linestyle=trace.linestyle, linewidth=1.1, label=trace.legend)
                else:
                    ax.plot([], [], color=trace.colour, label=f"{trace.label} ({trace.note or 'no data'})")
            ax.grid(True, linewidth=0.5, alpha=0.6)
            if n == 0:
                ax.set_ylabel(ylabel)
            if r == 0:
                ax.set_title(f"({chr(ord('a') + n)}) errors of {name}", fontsize=10)
            if r == len(rows) - 1:
                ax.set_xlabel("time [s]")
    fig.suptitle(title)
    _legend_below(fig, axes)
    return _save(fig, path)


# --------------------------------------------------------------------------- Figs. 8 and 12
def plot_torques(traces: Sequence[Trace], scenario: Scenario, path: str | PathLike, title: str,
                 robot: int = 0) -> Path:
    """Commanded wheel torques tauR, tauL [N.m] of robot ``robot`` (0-based), a panel per trace, limits drawn."""
    name = scenario.robots[robot].name
    limit = scenario.robot.max_torque
    fig, axes = _grid(len(traces), 1, (9.0, 2.3), sharex=True, sharey=True)
    for ax, trace in zip(axes.flat, traces):
        shade_disturbances(ax, scenario)
        ax.axhline(limit, **_LIMIT_STYLE, label=f"limit +-{limit:g} N.m")
        ax.axhline(-limit, **_LIMIT_STYLE)
        if trace.has_data:
            t = trace.table.time
            ax.plot(t, _column(trace.table, f"{name}_controller.tauR"), color="C0", linewidth=1.0,
                    label="right wheel tauR")
            ax.plot(t, _column(trace.table, f"{name}_controller.tauL"), color="C1", linewidth=1.0,
                    label="left wheel tauL")
        else:
            _not_run(ax, trace)
        ax.set_ylim(-1.25 * limit, 1.25 * limit)
        ax.set_ylabel("torque [N.m]")
        ax.set_title(trace.legend, fontsize=9, loc="left")
        ax.grid(True, linewidth=0.5, alpha=0.6)
    axes.flat[len(traces) - 1].set_xlabel("time [s]")
    fig.suptitle(f"{title}: wheel torques of {name}")
    _legend_below(fig, axes)
    return _save(fig, path)


# --------------------------------------------------------------------------- Figs. 13 and 14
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
            ax.grid(True, linewidth=0.5, alpha=0.6)
            if c == 0:
                ax.set_ylabel(f"{name}\nwheel speed [rad/s]")
            if n == 0:
                ax.set_title(f"({chr(ord('a') + c)}) {trace.legend}", fontsize=10)
            if n == len(names) - 1:
                ax.set_xlabel("time [s]")
    fig.suptitle(title)
    _legend_below(fig, axes)
    return _save(fig, path)


def plot_wheel_speeds(constrained: Trace, unconstrained: Trace, scenario: Scenario, path: str | PathLike,
                      title: str) -> Path:
    """Wheel speeds wR, wL [rad/s] of every robot (rows), (a) with and (b) without the wheel-speed constraint."""
    return _wheel_panels([constrained, unconstrained], scenario, path, title, desired=False)


def plot_wheel_speed_tracking(unconstrained: Trace, constrained: Trace, scenario: Scenario,
                              path: str | PathLike, title: str) -> Path:
    """Actual (solid) and desired (dashed, the planner's reference) wheel speeds [rad/s] of every robot,
    (a) without and (b) with the wheel-speed constraint (the paper's order)."""
    return _wheel_panels([unconstrained, constrained], scenario, path, title, desired=True)


# --------------------------------------------------------------------------- the noise study
def plot_estimated_wheel_speeds(columns: Sequence[Trace], scenario: Scenario, path: str | PathLike, title: str,
                                margin_sigmas: float, until: float | None = None) -> Path:
    """True (solid) and estimated (dashed, ``<robot>_estimator.wR``, ``.wL``) wheel speeds [rad/s] of
    every robot (rows), a column per trace, with the limit and, where the run has an estimator, the
    tightened limit ``max_wheel_speed - margin_sigmas * max(wR_std, wL_std)`` the controller keeps the
    estimate within (controllers.interface.tightened_wheel_speed_limit); a run without an estimator
    shows its true wheel speeds only.  ``until`` [s] ends the time axis (default: the whole run)."""
    names = [r.name for r in scenario.robots]
    limit = scenario.robot.max_wheel_speed
    fig, axes = plt.subplots(len(names), len(columns), figsize=(4.2 * len(columns), 2.4 * len(names)),
                             squeeze=False, sharex=True, sharey=True)
    for c, trace in enumerate(columns):
        for n, name in enumerate(names):
            ax = axes[n, c]
            shade_disturbances(ax, scenario)
            ax.axhline(limit, **_LIMIT_STYLE, label=f"limit {limit:g} rad/s")
            if trace.has_data:
                t, table, est = trace.table.time, trace.table, f"{name}_estimator"
                for wheel, colour, side in (("wR", "C0", "right"), ("wL", "C1", "left")):
                    ax.plot(t, _column(table, f"{name}.{wheel}"), color=colour, linewidth=1.1,
                            label=f"{side} wheel {wheel}, true")
                    if table.has(f"{est}.{wheel}"):
                        ax.plot(t, _column(table, f"{est}.{wheel}"), color=colour, linestyle="--", linewidth=0.9,
                                alpha=0.85, label=f"{side} wheel {wheel}, estimated")
                if table.has(f"{est}.wR_std"):
                    std = np.maximum(_column(table, f"{est}.wR_std"), _column(table, f"{est}.wL_std"))
                    ax.plot(t, limit - margin_sigmas * std, color=_LIMIT_STYLE["color"], linewidth=0.8,
                            label=f"tightened limit (limit - {margin_sigmas:g} std)")
                peak = np.nanmax(np.abs(np.stack([_column(table, f"{name}.{w}") for w in ("wR", "wL")])))
                ax.text(0.99, 0.04, f"max |w| {peak:.3f} rad/s", transform=ax.transAxes, ha="right", fontsize=7)
            else:
                _not_run(ax, trace)
            ax.grid(True, linewidth=0.5, alpha=0.6)
            if until is not None:
                ax.set_xlim(0.0, until)
            if c == 0:
                ax.set_ylabel(f"{name}\nwheel speed [rad/s]")
            if n == 0:
                ax.set_title(trace.legend, fontsize=9)
            if n == len(names) - 1:
                ax.set_xlabel("time [s]")
    fig.suptitle(title)
    _legend_below(fig, axes, ncol=3)
    return _save(fig, path)


# --------------------------------------------------------------------------- comparison
def tracking_total(metrics: Mapping | None) -> float | None:
    """Sum over robots of the tracking IAE of x, y [m.s] and phi [rad.s] (Table 5's E1 + E2 + E3)."""
    if not metrics or not metrics.get("robots") or metrics.get("final_time") is None:
        return None
    return float(sum(sum(r["tracking_iae"]) for r in metrics["robots"].values()))


def effort_total(metrics: Mapping | None) -> float | None:
    """Sum over robots and wheels of the control effort [N^2.m^2.s] (Table 5's U1 + U2)."""
    if not metrics or not metrics.get("robots") or metrics.get("final_time") is None:
        return None
    return float(sum(sum(r["control_effort"]) for r in metrics["robots"].values()))


def plot_comparison(groups: Mapping[str, Mapping[str, Mapping | None]], path: str | PathLike,
                    title: str) -> Path:
    """Bar chart comparing the controllers: formation error RMS [m], tracking IAE, control effort.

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
    quantities = (
        ("formation error RMS [m]", lambda m: m.get("formation_error_rms") if m else None),
        ("tracking IAE, sum over robots\nof x, y [m.s] and phi [rad.s]", tracking_total),
        ("control effort, sum over robots\nand wheels [N^2.m^2.s]", effort_total),
    )
    labels = list(groups)
    variants = []
    for per in groups.values():
        variants += [v for v in per if v not in variants]
    fig, axes = plt.subplots(1, len(quantities), figsize=(5.0 * len(quantities), 4.6), squeeze=False)
    width = 0.8 / max(1, len(variants))
    x = np.arange(len(labels))
    hatches = ("", "//", "..", "xx")
    for ax, (ylabel, value_of) in zip(axes.flat, quantities):
        for v, variant in enumerate(variants):
            values = [value_of(groups[label].get(variant)) for label in labels]
            heights = [np.nan if val is None else val for val in values]
            pos = x - 0.4 + width * (v + 0.5)
            ax.bar(pos, heights, width, color=f"C{v}", hatch=hatches[v % len(hatches)], edgecolor="white",
                   label=variant)
            finite = [h for h in heights if np.isfinite(h)]
            top = max(finite) if finite else 1.0
            for p, val in zip(pos, values):
                text = "n/a" if val is None else f"{val:.3g}"
                ax.text(p, (0.0 if val is None else val) + 0.01 * top, text, ha="center", va="bottom",
                        fontsize=7, rotation=90)
        ax.set_xticks(x, labels)
        ax.set_xlim(-0.5 - 0.5 * max(0, 3 - len(labels)), len(labels) - 0.5 + 0.5 * max(0, 3 - len(labels)))
        ax.set_ylabel(ylabel)
        ax.margins(y=0.2)
        ax.grid(True, axis="y", linewidth=0.5, alpha=0.6)
    fig.suptitle(title)
    _legend_below(fig, axes)
    return _save(fig, path)
