"""One run of a scenario: build the system, step it, write the results.

Writes into the output directory:

* ``trajectories.csv`` -- streamed while the run goes (flushed at least every
  simulated second), so a failed or killed run keeps everything so far
  (:meth:`orchestrator.metrics.RunTable.from_csv` drops a line cut short by a kill);
* ``metrics.json`` -- the metrics of :func:`orchestrator.metrics.compute_metrics`,
  with ``completed`` and ``error`` saying whether the run finished, and
  ``error_log``, the full log of the failing instance.  It is first written
  when the run starts, with ``completed: false`` and an ``error`` saying the
  run is in progress or was killed, and replaced (atomically) at the end;
* ``trajectory.png`` -- paths, obstacles and virtual centre (paper Fig. 5).

The master runs with sanity guards (:func:`guards_for`, docs/robustness.md):
a non-finite output, a robot outside the scenario's bounding box or a
controller whose solver keeps failing stops the run, which then did not
complete and says why.

:func:`run_ssp` does the same for an SSP archive (``formation run --system``).
"""
from __future__ import annotations

import math
import os
import tempfile
import time as _time
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from .master import Bound, Master, MasterError, Streak
from .metrics import FALLBACK_STATUS, RunTable, compute_metrics, summary_lines, write_metrics
from .plots import plot_trajectory
from .recorder import CsvRecorder, MemoryRecorder, Recorder, TeeRecorder
from .scenario import Scenario, ScenarioError, bounding_box, scenario_label
from .ssp import SCENARIO_RESOURCE, SspSystem, mismatch, read_ssp, recorded_outputs, scenario_of
from .system import build_system, controller_name

#: ``error`` of the ``metrics.json`` written when a run starts (replaced when it ends)
IN_PROGRESS = "run in progress or killed"


class ColumnFilter(Recorder):
    """Pass only the named columns on to ``inner`` (the master records every connected
    output, including preview samples that are predictions rather than trajectories)."""

    def __init__(self, inner: Recorder, keep: Sequence[str]):
        self.inner = inner
        self.keep = set(keep)
        self.index = np.zeros(0, dtype=int)

    def open(self, columns: Sequence[str]) -> None:
        names = list(columns)[1:]
        self.index = np.array([i for i, c in enumerate(names) if c in self.keep], dtype=int)
        self.inner.open(["time"] + [names[i] for i in self.index])

    def append(self, time: float, values: np.ndarray) -> None:
        self.inner.append(time, values[self.index])

    def close(self) -> None:
        self.inner.close()


@dataclass
class Outcome:
    completed: bool
    error: str | None
    metrics: dict
    summary: list[str]
    out_dir: Path


def _progress_bar(n_steps: int, h: float):
    from tqdm import tqdm

    bar = tqdm(total=n_steps, unit="step", desc="simulating", dynamic_ncols=True,
               bar_format="{l_bar}{bar}| {n_fmt}/{total_fmt} steps [{elapsed}<{remaining}] {postfix}")

    def update(k: int, n: int) -> None:
        bar.update(k - bar.n)
        if k % 20 == 0 or k == n:
            bar.set_postfix_str(f"t={k * h:.1f} s")
        if k == n:
            bar.close()

    return update, bar


def guards_for(s: Scenario, names: Sequence[str] | None = None) -> list:
    """The sanity guards of a run of ``s``: every robot's ``x`` and ``y`` within
    :func:`orchestrator.scenario.bounding_box`, and no controller's ``status`` at
    2 (solver failure, fallback) for longer than ``simulation.max_fallback_time``.

    Parameters
    ----------
    s : Scenario
    names : sequence of str, optional
        The system's component names; guards on components not among them are
        left out (default: all).
    """
    x_min, x_max, y_min, y_max = bounding_box(s)
    box = (f"the bounding box x in [{x_min:.4g}, {x_max:.4g}] m, y in [{y_min:.4g}, {y_max:.4g}] m "
           f"(obstacles, start, goal and initial positions, plus the formation radius and "
           f"simulation.bounding_box_margin = {s.simulation.bounding_box_margin:g} m)")
    h = s.simulation.step_size
    limit = max(1, math.ceil(s.simulation.max_fallback_time / h - 1e-9))
    guards: list = []
    for spec in s.robots:
        what = f"robot {spec.name!r} left {box}"
        guards += [Bound(spec.name, "x", x_min, x_max, what), Bound(spec.name, "y", y_min, y_max, what)]
    for spec in s.robots:
        ctrl = controller_name(spec.name)
        guards.append(Streak(ctrl, "status", float(FALLBACK_STATUS), limit,
                             f"the solver of {ctrl!r} kept failing (status {FALLBACK_STATUS}, fallback) for longer "
                             f"than simulation.max_fallback_time = {s.simulation.max_fallback_time:g} s"))
    return guards if names is None else [g for g in guards if g.component in set(names)]


def _write_started(s: Scenario | None, out_dir: Path, stop_time: float) -> None:
    """``metrics.json`` saying the run has not completed (yet): what a killed run leaves."""
    if s is None:
        return
    started = _time.strftime("%Y-%m-%dT%H:%M:%S%z")
    error = (f"{IN_PROGRESS} (started {started} by process {os.getpid()}; trajectories.csv holds what was "
             "simulated up to the last flush)")
    metrics = compute_metrics(RunTable(time=[], columns=(), data=[]), s, wall_time_s=math.nan, completed=False,
                              error=error, stop_time=stop_time)
    metrics["error_log"] = []
    write_metrics(metrics, out_dir / "metrics.json")


def _simulate(master: Master, record: Sequence[tuple[str, str]], out_dir: Path, progress: bool):
    """Run ``master``, streaming the ``record`` columns to ``trajectories.csv``; return
    ``(table, error, wall time, log of the failing instance)``."""
    keep = [f"{c}.{v}" for c, v in record]
    memory = MemoryRecorder()
    csv = CsvRecorder(out_dir / "trajectories.csv")
    recorder = ColumnFilter(TeeRecorder(csv, memory), keep)
    update, bar = (_progress_bar(master.n_steps, master.step_size) if progress else (None, None))
    error, log = None, []
    try:
        result = master.run(recorder, progress=update)
        wall = result.wall_time_s
    except MasterError as exc:
        error, log = str(exc), list(exc.messages)
        wall = exc.result.wall_time_s if exc.result is not None else float("nan")
    finally:
        if bar is not None:
            bar.close()
    return RunTable.from_recorder(memory), error, wall, log


def _results(table: RunTable, s: Scenario, out_dir: Path, *, wall: float, error: str | None,
             stop_time: float, title: str, log: Sequence[str] = ()) -> tuple[dict, list[str]]:
    """Write ``metrics.json`` and ``trajectory.png``; return the metrics and the summary lines."""
    metrics = compute_metrics(table, s, wall_time_s=wall, completed=error is None, error=error,
                              stop_time=stop_time)
    metrics["error_log"] = list(log)
    write_metrics(metrics, out_dir / "metrics.json")
    if len(table.time) > 1:
        plot_trajectory(table, s, out_dir / "trajectory.png", title=title)
    return metrics, summary_lines(metrics)


def run_scenario(s: Scenario, fmus: dict[str, Path], out_dir: Path, *, stop_time: float,
                 progress: bool = True) -> Outcome:
    """Simulate scenario ``s`` with the built FMUs and write the three result files."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    system = build_system(s, fmus)
    master = Master(system.components, system.connections, s.simulation.step_size, stop_time,
                    stepping=s.simulation.stepping, order=system.order, record=system.record,
                    guards=guards_for(s))
    _write_started(s, out_dir, stop_time)
    table, error, wall, log = _simulate(master, system.record, out_dir, progress)
    metrics, lines = _results(table, s, out_dir, wall=wall, error=error, stop_time=stop_time,
                              title=f"Scenario {scenario_label(s)}", log=log)
    lines.append(f"results in {out_dir}/: trajectories.csv, metrics.json, trajectory.png")
    return Outcome(error is None, error, metrics, lines, out_dir)


def _stale_note(ssp: SspSystem) -> str | None:
    """A warning when the SSP's FMUs were built from other sources than this checkout's."""
    from fmus.build import fmu_source_hash, source_hash

    current = source_hash()
    stale = sorted({Path(c.fmu).name for c in ssp.components if fmu_source_hash(Path(c.fmu)) != current})
    if not stale:
        return None
    return (f"warning: {', '.join(stale)} in the SSP were built from other sources than the installed "
            "packages; in this process the FMUs import the installed wmr/controllers/fmus (one "
            "sys.modules), so the run may differ from other masters")


def run_ssp(ssp_path: Path, out_dir: Path, *, progress: bool = True) -> Outcome:
    """Simulate an SSP archive with our master (Jacobi, the SSD's step size and stop time).

    Writes ``trajectories.csv`` with the SSD's recorded outputs
    (:func:`orchestrator.ssp.recorded_outputs`), and, when the archive carries
    its scenario (``resources/scenario.toml``) and the SSD is that scenario's
    system, ``metrics.json`` and ``trajectory.png`` as :func:`run_scenario` does.

    Raises
    ------
    ValueError
        If the archive, its SSD or its system is invalid (nothing is run).  An
        invalid or mismatched embedded scenario only leaves the metrics out.
    """
    ssp_path = Path(ssp_path)
    out_dir = Path(out_dir)
    with tempfile.TemporaryDirectory(prefix="formation_ssp_") as tmp:
        ssp = read_ssp(ssp_path, Path(tmp))
        if ssp.step_size is None:
            raise ValueError(f"{ssp_path}: the SSD gives no step size (osp:FixedStepAlgorithm baseStepSize)")
        if ssp.stop_time is None:
            raise ValueError(f"{ssp_path}: the SSD gives no stop time (ssd:DefaultExperiment stopTime)")
        record = recorded_outputs(ssp)
        notes = []
        skipped = "metrics.json and trajectory.png not written"
        try:
            scenario = scenario_of(ssp, f"{ssp_path}:{SCENARIO_RESOURCE}")
            why = None if scenario is None else mismatch(ssp, scenario)
            if scenario is None:
                notes.append(f"{ssp_path} carries no {SCENARIO_RESOURCE}: {skipped}")
            elif why is not None:
                notes.append(f"the SSD is not the system of its {SCENARIO_RESOURCE} ({why}): {skipped}")
                scenario = None
            else:
                from .cli import _plan

                _plan(scenario)  # plan once in-process (the Planner FMU reuses it), as `formation run` does
        except ScenarioError as exc:
            notes.append(f"invalid embedded scenario ({exc}): {skipped}")
            scenario = None
        stale = _stale_note(ssp)
        if stale:
            notes.append(stale)
        guards = [] if scenario is None else guards_for(scenario, [c.name for c in ssp.components])
        master = Master(ssp.components, ssp.connections, ssp.step_size, ssp.stop_time,
                        start_time=ssp.start_time, stepping="jacobi", record=record, guards=guards)
        out_dir.mkdir(parents=True, exist_ok=True)
        _write_started(scenario, out_dir, ssp.stop_time)
        table, error, wall, log = _simulate(master, record, out_dir, progress)
    if scenario is not None:
        metrics, lines = _results(table, scenario, out_dir, wall=wall, error=error, stop_time=ssp.stop_time,
                                  title=f"Scenario {ssp_path.name}", log=log)
        lines.append(f"results in {out_dir}/: trajectories.csv, metrics.json, trajectory.png")
    else:
        metrics = {}
        steps = max(len(table.time) - 1, 0)
        lines = [f"{'completed' if error is None else 'stopped after'} {steps} steps "
                 f"({steps * ssp.step_size:g} s simulated) in {wall:.1f} s wall time",
                 f"results in {out_dir}/: trajectories.csv"]
    return Outcome(error is None, error, metrics, notes + lines, out_dir)
