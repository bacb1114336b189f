"""The one run pipeline: plan -> system -> simulate -> metrics -> files.

:func:`run_scenario` runs one scenario (``formation run``, every run of
``formation report`` and ``formation sweep``, and ``formation bench``'s runs,
which keep everything in memory); :func:`run_ssp` runs an SSP archive
(``formation run --system``).  Both go only down through the layers: planning
(:mod:`orchestrator.planning`), the block diagram and the master
(:mod:`orchestrator.cosim`), metrics and figures (:mod:`orchestrator.results`).

Writes into the output directory:

* ``trajectories.csv`` -- streamed while the run goes (flushed at least every
  simulated second), so a failed or killed run keeps everything so far
  (:meth:`orchestrator.results.metrics.RunTable.from_csv` drops a line cut short by a kill);
* ``metrics.json`` -- the metrics of :func:`orchestrator.results.metrics.compute_metrics`,
  with ``completed`` and ``error`` saying whether the run finished, and
  ``error_log``, the full log of the failing instance.  It is first written
  when the run starts, with ``completed: false`` and an ``error`` saying the
  run is in progress or was killed, and replaced (atomically) at the end;
* ``trajectory.png`` -- paths, obstacles and virtual centre (paper Fig. 5).
* ``scenario.toml`` -- the scenario that was run, every key with its value in force (written
  when the run starts; ``formation animate`` reads the obstacles and bodies from it).

The master runs with sanity guards (:func:`guards_for`, docs/robustness.md):
a non-finite output, a robot outside the scenario's bounding box or a
controller whose solver keeps failing stops the run, which then did not
complete and says why.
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
from fmus.build import fmu_source_hash, source_hash

from .cosim.master import Bound, Master, MasterError, RunResult, Streak
from .cosim.recorder import CsvRecorder, MemoryRecorder, Recorder, TeeRecorder
from .cosim.ssp import SCENARIO_RESOURCE, SspSystem, mismatch, read_ssp, recorded_outputs, scenario_of
from .cosim.system import build_system, controller_name
from .planning import plan_scenario, stop_time_for
from .progress import progress_bar
from .results.metrics import FALLBACK_STATUS, RunTable, compute_metrics, summary_lines, write_metrics
from .scenario import Scenario, ScenarioError, bounding_box, scenario_label, scenario_to_toml

#: the scenario a run ran, written into its folder when it starts (:func:`orchestrator.scenario.scenario_to_toml`)
SCENARIO_FILE = "scenario.toml"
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
    """What one run of the pipeline did.

    Attributes
    ----------
    completed : bool
        The run reached its stop time.
    error : str or None
        Why it did not.
    metrics : dict
        :func:`~orchestrator.results.metrics.compute_metrics` of the run (empty for an
        SSP run without its scenario).
    summary : list of str
        Lines for the terminal.
    out_dir : Path or None
        Where the files are (None: kept in memory only).
    table : RunTable or None
        The recorded trajectories.
    result : RunResult or None
        The master's result (step count, wall times); None when a failure left none.
    """

    completed: bool
    error: str | None
    metrics: dict
    summary: list[str]
    out_dir: Path | None
    table: RunTable | None = None
    result: RunResult | None = None


def _progress_bar(n_steps: int, h: float):
    bar = progress_bar(n_steps, unit="step", desc="simulating",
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
    """``scenario.toml`` (the scenario run, every key) and ``metrics.json`` saying the run has not
    completed (yet): what a killed run leaves."""
    if s is None:
        return
    (out_dir / SCENARIO_FILE).write_text(scenario_to_toml(s), encoding="utf-8")
    started = _time.strftime("%Y-%m-%dT%H:%M:%S%z")
    error = (f"{IN_PROGRESS} (started {started} by process {os.getpid()}; trajectories.csv holds what was "
             "simulated up to the last flush)")
    metrics = compute_metrics(RunTable(time=[], columns=(), data=[]), s, wall_time_s=math.nan, completed=False,
                              error=error, stop_time=stop_time)
    metrics["error_log"] = []
    write_metrics(metrics, out_dir / "metrics.json")


def _simulate(master: Master, record: Sequence[tuple[str, str]], out_dir: Path | None, progress: bool):
    """Run ``master``, streaming the ``record`` columns to ``trajectories.csv`` (in memory only
    when ``out_dir`` is None); return ``(table, error, wall time, log of the failing instance,
    master result or None)``."""
    keep = [f"{c}.{v}" for c, v in record]
    memory = MemoryRecorder()
    sink = memory if out_dir is None else TeeRecorder(CsvRecorder(out_dir / "trajectories.csv"), memory)
    recorder = ColumnFilter(sink, keep)
    update, bar = (_progress_bar(master.n_steps, master.step_size) if progress else (None, None))
    error, log, result = None, [], None
    try:
        result = master.run(recorder, progress=update)
        wall = result.wall_time_s
    except MasterError as exc:
        error, log, result = str(exc), list(exc.messages), exc.result
        wall = exc.result.wall_time_s if exc.result is not None else float("nan")
    finally:
        if bar is not None:
            bar.close()
    return RunTable.from_recorder(memory), error, wall, log, result


def _results(table: RunTable, s: Scenario, out_dir: Path | None, *, wall: float, error: str | None,
             stop_time: float, title: str, log: Sequence[str] = ()) -> tuple[dict, list[str]]:
    """The metrics and the summary lines; with ``out_dir``, also ``metrics.json`` and ``trajectory.png``."""
    metrics = compute_metrics(table, s, wall_time_s=wall, completed=error is None, error=error,
                              stop_time=stop_time)
    metrics["error_log"] = list(log)
    if out_dir is not None:
        write_metrics(metrics, out_dir / "metrics.json")
        if len(table.time) > 1:
            from .results.plots import plot_trajectory  # matplotlib takes ~0.4 s to import: only when drawing

            plot_trajectory(table, s, out_dir / "trajectory.png", title=title)
    return metrics, summary_lines(metrics)


def run_scenario(s: Scenario, fmus: dict[str, Path], out_dir: Path | None, *, stop_time: float | None = None,
                 progress: bool = True, guards: bool = True) -> Outcome:
    """Simulate scenario ``s`` with the built FMUs: plan -> system -> simulate -> metrics -> files.

    Parameters
    ----------
    s : Scenario
    fmus : dict
        FMU model name -> built FMU file (:func:`fmus.build.build_fmus`).
    out_dir : Path or None
        Where the three result files go (created); None keeps the run in memory
        (:attr:`Outcome.table`), as the benchmark does.
    stop_time : float, optional
        End of the run on the step grid [s]; default :func:`orchestrator.planning.stop_time_for`
        (the scenario's, or the planned arrival plus the settle time; planned in this process).
    progress : bool
        A progress bar.
    guards : bool
        The sanity guards of :func:`guards_for` (the benchmark measures the master without them).

    Raises
    ------
    ScenarioError
        When the automatic stop time cannot be planned (nothing was created).
    """
    stop = stop_time_for(s) if stop_time is None else stop_time
    system = build_system(s, fmus)
    master = Master(system.components, system.connections, s.simulation.step_size, stop,
                    stepping=s.simulation.stepping, order=system.order, record=system.record,
                    guards=guards_for(s) if guards else ())
    if out_dir is not None:
        out_dir = Path(out_dir)
        out_dir.mkdir(parents=True, exist_ok=True)
        _write_started(s, out_dir, stop)
    table, error, wall, log, result = _simulate(master, system.record, out_dir, progress)
    metrics, lines = _results(table, s, out_dir, wall=wall, error=error, stop_time=stop,
                              title=f"Scenario {scenario_label(s)}", log=log)
    if out_dir is not None:
        lines.append(f"results in {out_dir}/: trajectories.csv, metrics.json, trajectory.png, {SCENARIO_FILE}")
    return Outcome(error is None, error, metrics, lines, out_dir, table, result)


def _stale_note(ssp: SspSystem) -> str | None:
    """A warning when the SSP's FMUs were built from other sources than this checkout's."""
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
    (:func:`orchestrator.cosim.ssp.recorded_outputs`), and, when the archive carries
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
                plan_scenario(scenario)  # plan once in-process (the Planner FMU reuses it), as `formation run` does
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
        table, error, wall, log, result = _simulate(master, record, out_dir, progress)
    if scenario is not None:
        metrics, lines = _results(table, scenario, out_dir, wall=wall, error=error, stop_time=ssp.stop_time,
                                  title=f"Scenario {ssp_path.name}", log=log)
        lines.append(f"results in {out_dir}/: trajectories.csv, metrics.json, trajectory.png, {SCENARIO_FILE}")
    else:
        metrics = {}
        steps = max(len(table.time) - 1, 0)
        lines = [f"{'completed' if error is None else 'stopped after'} {steps} steps "
                 f"({steps * ssp.step_size:g} s simulated) in {wall:.1f} s wall time",
                 f"results in {out_dir}/: trajectories.csv"]
    return Outcome(error is None, error, metrics, notes + lines, out_dir, table, result)
