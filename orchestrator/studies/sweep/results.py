"""The results of a sweep: ``results.csv`` (streamed, resumable) and the summary.

``DIR/results.csv`` has one row per finished run, appended and flushed as the
run finishes, with the columns (:func:`result_columns`):

* ``run_id``, ``status`` (``ok`` or ``failed``), ``error`` (empty when ok);
* one column per parameter of the sweep (Monte Carlo: ``sample`` first), the
  value as written in the sweep file (lists as JSON);
* every metric of :func:`orchestrator.results.metrics.compute_metrics`, nested keys
  joined with dots and list items numbered, e.g. ``robots.robot1.tracking_iae.x``,
  ``from_disturbance.formation_error_rms``, ``disturbance_windows[1].robots.robot1.control_effort.tauR``
  or ``controller_step_ms.p95``; the safety
  verdicts as ``safe``, ``collision_free``, ``first_collision.time``,
  ``first_collision.robot``, ``first_collision.with`` (empty without a
  collision), ``min_robot_gap``, ``limits_respected.torque``,
  ``limits_respected.wheel_speed``; a metric that
  is also a parameter (``controller``, ``formation_cost``) appears once; the
  constant ``limits.*`` and the ``completed`` / ``error`` keys are left out;
* ``task_wall_s`` (the whole task on its worker [s]) and ``worker`` (``host:pid``).

Cells: empty for None, ``true`` / ``false``, integers as such, floats as
``repr`` (the shortest text that reads back to the same double), so a rerun's
file can be compared bit for bit.  :data:`WALL_CLOCK_COLUMNS` are the columns
that measure wall-clock time and differ between identical runs.

A rerun reads the file back: a run id with a row whose status is ``ok`` (and,
without ``--retry-failed``, any row) is not run again; the last row of a run
id is its result.  ``DIR/sweep.json`` records the sweep's fingerprint
(:attr:`orchestrator.studies.sweep.spec.Sweep.fingerprint`): a directory holding another
sweep's results is refused rather than mixed.
"""
from __future__ import annotations

import csv
import fcntl
import json
import math
import os
from pathlib import Path

import numpy as np

from controllers import registry
from fmus.build import source_hash

from ...errors import UsageError
from ...results.metrics import FIRST_COLLISION_FIELDS, RunTable, compute_metrics
from .spec import Sweep, SweepRun

__all__ = ["FIXED_COLUMNS", "TAIL_COLUMNS", "WALL_CLOCK_COLUMNS", "SUMMARY_METRICS", "flatten_metrics",
           "result_columns", "encode_cell", "read_results", "ResultsFile", "write_summary", "metric_value",
           "is_safe"]

FIXED_COLUMNS = ("run_id", "status", "error")
TAIL_COLUMNS = ("task_wall_s", "worker")
#: columns measuring wall-clock time or naming the worker: they differ between identical runs
WALL_CLOCK_COLUMNS = ("wall_time_s", "real_time_factor", "controller_step_ms.median", "controller_step_ms.p95",
                      "task_wall_s", "worker")
#: metric keys left out of results.csv (constant per sweep, or given by status / error)
_DROPPED = ("completed", "error")
_DROPPED_PREFIXES = ("limits.",)
#: metrics that are a record or None: None becomes the record's fields, empty (same columns in every row)
_RECORDS = ("first_collision",)


# =========================================================================== columns and cells
def flatten_metrics(metrics: dict, prefix: str = "") -> dict:
    """Nested metrics -> ``{"a.b.c": value}`` (``robots.robot1.tracking_iae.x``); list items
    become ``[1]``, ``[2]``, ... (``disturbance_windows[1].formation_error_rms``); a record
    metric that is None (``first_collision``) becomes its fields, each None."""
    flat: dict = {}
    for name, value in metrics.items():
        key = f"{prefix}{name}"
        if value is None and not prefix and name in _RECORDS:
            value = dict.fromkeys(FIRST_COLLISION_FIELDS)
        if isinstance(value, (list, tuple)):
            value = {f"[{k}]": v for k, v in enumerate(value, 1)}
            flat.update({k.replace(".[", "["): v for k, v in flatten_metrics(value, key + ".").items()})
        elif isinstance(value, dict):
            flat.update(flatten_metrics(value, key + "."))
        else:
            flat[key] = value
    return flat


def _template_metrics(scenario) -> dict:
    """The metric keys of a run of ``scenario`` (those of a run that recorded nothing)."""
    empty = RunTable(time=np.empty(0), columns=(), data=np.empty((0, 0)))
    return flatten_metrics(compute_metrics(empty, scenario, wall_time_s=0.0, completed=False))


def _keep_metric(key: str, params) -> bool:
    return key not in _DROPPED and not key.startswith(_DROPPED_PREFIXES) and key not in params


def result_columns(sweep: Sweep) -> list[str]:
    """The header of the sweep's ``results.csv``."""
    params = list(sweep.parameters)
    metrics = [k for k in _template_metrics(sweep.scenario) if _keep_metric(k, params)]
    return list(FIXED_COLUMNS) + params + metrics + list(TAIL_COLUMNS)


def encode_cell(value) -> str:
    """One CSV cell: '' for None, true/false, int, float repr, JSON for lists, str otherwise."""
    if value is None:
        return ""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        return repr(value)
    if isinstance(value, (list, tuple, dict)):
        return json.dumps(value)
    return " ".join(str(value).split()) if isinstance(value, str) and "\n" in value else str(value)


def read_results(path: Path) -> tuple[list[str], list[dict]]:
    """The header and rows of a ``results.csv`` (a last line cut short by a killed client is dropped)."""
    try:
        text = Path(path).read_text(encoding="utf-8")
    except FileNotFoundError:
        return [], []
    lines = list(csv.reader(text.splitlines(keepends=True)))
    if not lines:
        return [], []
    header, rows = lines[0], []
    for k, cells in enumerate(lines[1:], 1):
        if len(cells) != len(header):
            continue  # a line cut short
        if k == len(lines) - 1 and not text.endswith("\n"):
            continue  # the last line without its newline: cut inside its last cell
        rows.append(dict(zip(header, cells)))
    return header, rows


# =========================================================================== the results file
class ResultsFile:
    """``DIR/results.csv`` of one sweep, opened for appending (a context manager).

    Entering takes an exclusive lock on ``DIR/.sweep.lock`` (a second ``formation
    sweep`` into the same directory is refused), checks ``DIR/sweep.json`` against the
    sweep's fingerprint, reads the rows already there and rewrites the file when its
    header is not the current one (rows kept, new columns empty) or its last line was cut
    short (dropped).
    """

    def __init__(self, out_dir: Path, sweep: Sweep):
        self.out_dir = Path(out_dir)
        self.sweep = sweep
        self.path = self.out_dir / "results.csv"
        self.columns = result_columns(sweep)
        self.rows: list[dict] = []
        self._file = None
        self._lock = None

    def __enter__(self) -> ResultsFile:
        self._take_lock()
        try:
            self._check_fingerprint()
            header, rows = read_results(self.path)
            self.rows = rows
            cut = self.path.is_file() and not self.path.read_bytes().endswith(b"\n")
            if header and (header != self.columns or cut):  # new columns, or a last line cut by a killed client
                self._rewrite(rows)
            new = not self.path.is_file() or self.path.stat().st_size == 0
            self._file = open(self.path, "a", encoding="utf-8", newline="")
            self._writer = csv.writer(self._file, lineterminator="\n")
            if new:
                self._writer.writerow(self.columns)
                self._file.flush()
        except BaseException:
            self._release()
            raise
        return self

    def __exit__(self, *exc) -> bool:
        if self._file is not None:
            self._file.close()
            self._file = None
        self._release()
        return False

    # ----------------------------------------------------------------- lock, fingerprint
    def _take_lock(self) -> None:
        self._lock = open(self.out_dir / ".sweep.lock", "a+", encoding="utf-8")
        try:
            fcntl.flock(self._lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            self._lock.close()
            self._lock = None
            raise UsageError(f"formation sweep: {self.out_dir}: another sweep is writing into this directory") from None

    def _release(self) -> None:
        if self._lock is not None:
            self._lock.close()
            self._lock = None

    def _check_fingerprint(self) -> None:
        record = self.out_dir / "sweep.json"
        try:
            known = json.loads(record.read_text(encoding="utf-8"))
        except FileNotFoundError:
            known = None
        except (OSError, ValueError):
            known = {}
        if known is None and self.path.is_file():
            raise UsageError(f"formation sweep: {self.out_dir}: holds a results.csv but no sweep.json "
                             "(not a sweep's output directory?); use another --out")
        if known is not None and known.get("fingerprint") != self.sweep.fingerprint:
            raise UsageError(f"formation sweep: {self.out_dir}: holds the results of another sweep "
                             f"({known.get('file', '?')}; its base scenario, overrides, seed, parameters or "
                             "distributions differ); use another --out or delete that directory")

        info = {"file": str(self.sweep.path), "fingerprint": self.sweep.fingerprint, "mode": self.sweep.mode,
                "base": self.sweep.base, "base_path": str(self.sweep.base_path), "seed": self.sweep.seed,
                "samples": self.sweep.samples, "parameters": list(self.sweep.parameters),
                "runs": len(self.sweep.runs), "source_hash": source_hash()}
        partial = self.out_dir / ".sweep.json.partial"
        partial.write_text(json.dumps(info, indent=2) + "\n", encoding="utf-8")
        os.replace(partial, record)

    def _rewrite(self, rows: list[dict]) -> None:
        partial = self.out_dir / ".results.csv.partial"
        with open(partial, "w", encoding="utf-8", newline="") as f:
            writer = csv.writer(f, lineterminator="\n")
            writer.writerow(self.columns)
            for row in rows:
                writer.writerow([row.get(c, "") for c in self.columns])
        os.replace(partial, self.path)

    # ----------------------------------------------------------------- rows
    def finished_ids(self, retry_failed: bool = False) -> set[str]:
        """Run ids not to run again: with a row (``retry_failed``: with an ``ok`` last row)."""
        last = self._last_rows()
        return {rid for rid, row in last.items() if not retry_failed or row.get("status") == "ok"}

    def _last_rows(self) -> dict[str, dict]:
        last: dict[str, dict] = {}
        for row in self.rows:
            last[row["run_id"]] = row
        return last

    def current_rows(self) -> dict[str, dict]:
        """run id -> last row, for the runs of the current sweep, in the sweep's order."""
        last = self._last_rows()
        return {r.run_id: last[r.run_id] for r in self.sweep.runs if r.run_id in last}

    def append(self, run: SweepRun, outcome: dict) -> dict:
        """Write the row of ``run`` from a task ``outcome`` and flush it; return the row (as text cells)."""
        values = {"run_id": run.run_id, "status": outcome.get("status", "failed"),
                  "error": outcome.get("error") or ""}
        values.update(run.params)
        metrics = outcome.get("metrics")
        if metrics:
            for key, value in flatten_metrics(metrics).items():
                if _keep_metric(key, run.params):
                    values[key] = value
        else:  # no metrics: the controller columns from the scenario (the base one if the run has none)
            c = (run.scenario or self.sweep.scenario).controller
            values.setdefault("controller", run.params.get("controller.kind", c.kind))
            values.setdefault("formation_cost", run.params.get("controller.formation_cost", c.formation_cost))
        for key in TAIL_COLUMNS:
            values[key] = outcome.get(key)
        row = {c: encode_cell(values.get(c)) for c in self.columns}
        self._writer.writerow([row[c] for c in self.columns])
        self._file.flush()
        self.rows.append(row)
        return row


# =========================================================================== summary
def _number(cell) -> float | None:
    try:
        value = float(cell)
    except (TypeError, ValueError):
        return None
    return value if math.isfinite(value) else None


def _sum_of(row: dict, suffixes: tuple[str, ...]) -> float | None:
    total, found = 0.0, False
    for key, cell in row.items():
        if key.startswith("robots.") and key.endswith(suffixes):
            value = _number(cell)
            if value is None:
                return None
            total += value
            found = True
    return total if found else None


#: the metrics of summary.png and summary.md: (key, label, unit, how to read it from a row)
SUMMARY_METRICS = (
    ("formation_error_rms", "formation error RMS", "m", lambda r: _number(r.get("formation_error_rms"))),
    ("formation_error_rms_from_disturbance", "formation error RMS from the disturbance on", "m",
     lambda r: _number(r.get("from_disturbance.formation_error_rms"))),
    ("tracking_iae_position", "tracking IAE, x + y, sum over robots", "m.s",
     lambda r: _sum_of(r, (".tracking_iae.x", ".tracking_iae.y"))),
    ("control_effort", "control effort, sum over robots and wheels", "N^2.m^2.s",
     lambda r: _sum_of(r, (".control_effort.tauR", ".control_effort.tauL"))),
    ("min_obstacle_clearance", "min obstacle clearance", "m", lambda r: _number(r.get("min_obstacle_clearance"))),
    ("max_abs_torque", "max |torque|", "N.m", lambda r: _number(r.get("max_abs_torque"))),
    ("max_abs_wheel_speed", "max |wheel speed|", "rad/s", lambda r: _number(r.get("max_abs_wheel_speed"))),
)


def metric_value(row: dict, key: str) -> float | None:
    """The value of the summary metric ``key`` (a :data:`SUMMARY_METRICS` key) in a results row."""
    for name, _, _, read in SUMMARY_METRICS:
        if name == key:
            return read(row)
    raise KeyError(key)


#: the summary metrics that have a limit: the RobotParams field drawn as a line in summary.png
_LIMIT_OF = {"max_abs_torque": "max_torque", "max_abs_wheel_speed": "max_wheel_speed"}
#: point colours in summary.png by the formation_cost cell, when it is a swept parameter
_TERM_COLOURS = {"true": "tab:blue", "false": "tab:orange"}


def _groups(rows: dict[str, dict]) -> dict[str, list[dict]]:
    """Rows by controller kind, in the order fl, mpc, laguerre, nmpc (then any other)."""

    groups: dict[str, list[dict]] = {}
    for row in rows.values():
        groups.setdefault(row.get("controller") or "?", []).append(row)
    kinds = registry.kind_names()
    order = [k for k in kinds if k in groups] + sorted(k for k in groups if k not in kinds)
    return {k: groups[k] for k in order}


def _stats(values: list[float]) -> dict:
    if not values:
        return {"n": 0}
    q25, median, q75 = np.percentile(values, [25, 50, 75])
    return {"n": len(values), "median": float(median), "q25": float(q25), "q75": float(q75),
            "iqr": float(q75 - q25), "min": float(min(values)), "max": float(max(values))}


def _g(value, digits: int = 4) -> str:
    return "" if value is None else f"{value:.{digits}g}"


def is_safe(row: dict) -> bool:
    """Whether a results row says its run was safe (``safe`` is ``true``)."""
    return row.get("safe") == "true"


def _collision_text(row: dict) -> str:
    """``robot2 hit obstacles[1] at t = 4.35 s`` from a results row, or ``none``."""
    if not row.get("first_collision.robot"):
        return "none"
    when = _number(row.get("first_collision.time"))
    at = "" if when is None else f" at t = {when:.2f} s"
    return f"{row['first_collision.robot']} hit {row.get('first_collision.with', '?')}{at}"


def _limits_text(row: dict) -> str:
    """The limits a results row says were exceeded, with the peaks (``wheel speed 36.69 rad/s``), or ``none``."""
    exceeded = [f"{what} {_g(_number(row.get(peak)))} {unit}"
                for key, what, peak, unit in (("torque", "torque", "max_abs_torque", "N.m"),
                                              ("wheel_speed", "wheel speed", "max_abs_wheel_speed", "rad/s"))
                if row.get(f"limits_respected.{key}") == "false"]
    return ", ".join(exceeded) or "none"


def _parameters(sweep: Sweep, row: dict) -> str:
    return ", ".join(f"{p}={row.get(p, '')}" for p in sweep.parameters)


def write_summary(sweep: Sweep, rows: dict[str, dict], png: Path, md: Path) -> None:
    """Write ``summary.png`` (box plots of :data:`SUMMARY_METRICS` per controller, ok runs)
    and ``summary.md`` (the table behind it, the counts with the goals reached and the
    safe runs, the runs that were not safe and the failed runs).

    Parameters
    ----------
    sweep : Sweep
    rows : dict
        run id -> row (text cells) of the runs of the sweep, as ``ResultsFile.current_rows``.
    png, md : pathlib.Path
    """
    groups = _groups(rows)
    ok = {k: [r for r in g if r.get("status") == "ok"] for k, g in groups.items()}
    values = {key: {k: [v for v in (read(r) for r in ok[k]) if v is not None] for k in groups}
              for key, _, _, read in SUMMARY_METRICS}
    _plot(sweep, groups, ok, values, png)
    md.write_text(_markdown(sweep, rows, groups, ok, values, png), encoding="utf-8")


def _plot(sweep: Sweep, groups, ok, values, png: Path) -> None:
    import matplotlib  # ~0.4 s to import: only when the summary is drawn

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    kinds = list(groups)
    split = "formation_cost" in sweep.parameters  # colour the points by the formation term
    fig, axes = plt.subplots(2, 4, figsize=(17, 7.5), constrained_layout=True)
    for ax in axes.ravel()[len(SUMMARY_METRICS):]:
        ax.set_visible(False)
    for ax, (key, label, unit, read) in zip(axes.ravel(), SUMMARY_METRICS):
        if key in _LIMIT_OF:  # the limit of the base scenario (a swept robot.* limit is in results.csv)
            limit = getattr(sweep.scenario.robot, _LIMIT_OF[key])
            ax.axhline(limit, color="#b2182b", linestyle=":", linewidth=1.3, label=f"limit {limit:g} {unit}")
            ax.legend(loc="best", fontsize=8, frameon=False)
        data = [values[key][k] for k in kinds]
        positions = [i + 1 for i, d in enumerate(data) if d]
        if positions:
            ax.boxplot([d for d in data if d], positions=positions, widths=0.5, showfliers=False,
                       medianprops={"color": "tab:red", "linewidth": 1.5})
            for pos, kind in zip(positions, [k for k, d in zip(kinds, data) if d]):
                points = [(read(r), r.get("formation_cost")) for r in ok[kind] if read(r) is not None]
                offsets = np.linspace(-0.15, 0.15, len(points)) if len(points) > 1 else np.zeros(1)
                for (value, term), dx in zip(points, offsets):
                    ax.plot(pos + dx, value, "o", color=_TERM_COLOURS.get(term, "tab:blue") if split else "tab:blue",
                            alpha=0.6, markersize=3.5)
        else:
            ax.text(0.5, 0.5, "no successful runs", transform=ax.transAxes, ha="center", va="center")
        ax.set_xticks(range(1, len(kinds) + 1))
        ax.set_xticklabels([f"{k}\n(n={len(values[key][k])})" for k in kinds])
        ax.set_xlim(0.4, len(kinds) + 0.6)
        ax.set_title(label, fontsize=10)
        ax.set_ylabel(f"[{unit}]")
        ax.grid(True, axis="y", alpha=0.3)
    if split:
        from matplotlib.lines import Line2D

        handles = [Line2D([], [], marker="o", linestyle="", color=_TERM_COLOURS[t], label=f"formation term {name}")
                   for t, name in (("true", "on"), ("false", "off"))]
        fig.legend(handles=handles, loc="outside lower center", ncols=2, fontsize=9)
    n_ok = sum(len(g) for g in ok.values())
    n_all = sum(len(g) for g in groups.values())
    fig.suptitle(f"Sweep {sweep.path.name}: {n_ok} of {n_all} recorded runs ok "
                 f"({len(sweep.runs)} in the sweep), per controller", fontsize=12)
    fig.savefig(png, dpi=110)
    plt.close(fig)


def _markdown(sweep: Sweep, rows, groups, ok, values, png: Path) -> str:
    n_ok = sum(len(g) for g in ok.values())
    failed = [r for r in rows.values() if r.get("status") != "ok"]
    out = [f"# Sweep summary: {sweep.path.name}", "",
           f"- sweep file: `{sweep.path}`; base scenario `{sweep.base}` (`{sweep.base_path}`)",
           f"- {sweep.mode.replace('_', ' ')}: {len(sweep.runs)} runs"
           + (f" ({sweep.samples} samples, seed {sweep.seed})" if sweep.samples else f", seed {sweep.seed}")
           + "; parameters " + ", ".join(f"`{p}`" for p in sweep.parameters),
           f"- recorded: {len(rows)} of {len(sweep.runs)}; ok {n_ok}, failed {len(failed)}", "",
           f"![summary]({png.name})", "", "## Runs per controller", "",
           "| controller | recorded | ok | failed | goal reached | safe (no collision, limits respected) |",
           "|---|---|---|---|---|---|"]
    for kind, group in groups.items():
        reached = sum(1 for r in ok[kind] if r.get("goal_reached") == "true")
        safe = sum(1 for r in ok[kind] if is_safe(r))
        out.append(f"| {kind} | {len(group)} | {len(ok[kind])} | {len(group) - len(ok[kind])} | "
                   f"{reached} of {len(ok[kind])} | {safe} of {len(ok[kind])} |")
    unsafe = [r for g in ok.values() for r in g if not is_safe(r)]
    if unsafe:
        out += ["", "## Runs that were not safe", "",
                "Completed runs with a collision or a limit exceeded (`safe` false in results.csv).", "",
                "| run_id | parameters | goal reached | first collision | limits exceeded |", "|---|---|---|---|---|"]
        for row in unsafe:
            out.append(f"| {row['run_id']} | {_parameters(sweep, row)} | {row.get('goal_reached', '')} | "
                       f"{_collision_text(row)} | {_limits_text(row)} |")
    out += ["", "## Metrics of the ok runs", "",
            "Median, quartiles (q25, q75), interquartile range, min and max over the ok runs of each controller.",
            "", "| metric | controller | n | median | q25 | q75 | IQR | min | max |",
            "|---|---|---|---|---|---|---|---|---|"]
    for key, label, unit, _ in SUMMARY_METRICS:
        for kind in groups:
            s = _stats(values[key][kind])
            out.append(f"| {label} [{unit}] | {kind} | {s['n']} | {_g(s.get('median'))} | {_g(s.get('q25'))} | "
                       f"{_g(s.get('q75'))} | {_g(s.get('iqr'))} | {_g(s.get('min'))} | {_g(s.get('max'))} |")
    if failed:
        out += ["", "## Failed runs", "", "| run_id | parameters | error |", "|---|---|---|"]
        for row in failed:
            params = _parameters(sweep, row)
            error = " ".join(row.get("error", "").split()).replace("|", "\\|")
            out.append(f"| {row['run_id']} | {params} | {error[:300]} |")
    out.append("")
    return "\n".join(out)
