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
  with ``completed`` and ``error`` saying whether the run finished,
  ``error_log``, the full log of the failing instance, and ``warnings``, what the FMUs logged
  as warnings (:attr:`orchestrator.cosim.master.RunResult.warnings`).  It is first written
  when the run starts, with ``completed: false`` and an ``error`` saying the
  run is in progress or was killed, and replaced (atomically) at the end;
* ``trajectory.png`` -- paths, obstacles and virtual centre (paper Fig. 5).
* ``scenario.toml`` -- the scenario that was run, every key with its value in force (written
  when the run starts; ``formation animate`` reads the obstacles and bodies from it).

One run owns its folder (docs/robustness.md, "Output folders"): it holds an exclusive
lock on it for its whole life (:class:`orchestrator.outputs.FolderLock`; a second run into
it is refused naming the holder) and starts by removing the files of :data:`RUN_FILES`
that an earlier run left, so that no file of another run is ever left beside its own.
``metrics.json`` names the run (``run``: an id, when and where it started) and, once the
run has ended, the CSV beside it (``trajectories``: rows, last time, size, SHA-256).

The run is interruptible (:mod:`orchestrator.signals`): SIGINT or SIGTERM stop the master
at its next communication point; the run then ends as a failed one whose ``error`` says
``interrupted by SIGTERM at t = ... s`` (:attr:`Outcome.interrupted`), without its figure.
A write that fails for want of room (a full disk) stops it too, with the CSV cut back to
its last whole flush and an ``error`` that says where it stops.

The master runs with sanity guards (:func:`guards_for`, docs/robustness.md):
a non-finite output, a robot outside the scenario's bounding box or a
controller whose solver keeps failing stops the run, which then did not
complete and says why.
"""
from __future__ import annotations

import math
import os
import socket
import time as _time
import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np
from fmus.build import fmu_source_hash, source_hash

from . import signals
from .cosim.master import Bound, Master, MasterError, RunInterrupted, RunResult, Streak
from .cosim.recorder import CsvRecorder, MemoryRecorder, Recorder, TeeRecorder
from .cosim.ssp import SCENARIO_RESOURCE, SspSystem, check_ssp, mismatch, read_ssp, recorded_outputs, scenario_of
from .cosim.system import build_system, controller_name
from .errors import OutputError, describe_os_error, single_line
from .outputs import FolderLock, clear, make_temp_dir, remove_temp_dir, replacing
from .planning import plan_scenario, stop_time_for
from .progress import progress_bar
from .results.metrics import FALLBACK_STATUS, RunTable, compute_metrics, summary_lines, write_metrics
from .scenario import Scenario, ScenarioError, bounding_box, scenario_label, scenario_to_toml

#: the scenario a run ran, written into its folder when it starts (:func:`orchestrator.scenario.scenario_to_toml`)
SCENARIO_FILE = "scenario.toml"
#: ``error`` of the ``metrics.json`` written when a run starts (replaced when it ends)
IN_PROGRESS = "run in progress or killed"
#: the files a run writes into its folder (removed when a run starts there)
CSV_FILE, METRICS_FILE, FIGURE_FILE = "trajectories.csv", "metrics.json", "trajectory.png"
RUN_FILES = (CSV_FILE, METRICS_FILE, FIGURE_FILE, SCENARIO_FILE)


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
    interrupted : str or None
        The signal (``"SIGTERM"``) or stop request that ended the run early, or None.
    """

    completed: bool
    error: str | None
    metrics: dict
    summary: list[str]
    out_dir: Path | None
    table: RunTable | None = None
    result: RunResult | None = None
    interrupted: str | None = None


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


def new_run_record() -> dict:
    """What ``metrics.json`` says of the run that wrote it (``run``): a unique ``id``, when
    it ``started``, the ``pid`` and ``host`` of its process."""
    return {"id": uuid.uuid4().hex, "started": _time.strftime("%Y-%m-%dT%H:%M:%S%z"), "pid": os.getpid(),
            "host": socket.gethostname()}


class RunFolder:
    """The folder of one run, owned for the run's life (a context manager): locked
    (:class:`~orchestrator.outputs.FolderLock`), cleared of the :data:`RUN_FILES` of an earlier
    run, and given ``metrics.json`` saying the run has not completed (yet): what a killed run
    leaves.

    Parameters
    ----------
    out_dir : Path
        Created if needed.
    what : str
        The folder as the user named it, for errors (``"--out out"``).
    run : dict
        :func:`new_run_record`.
    """

    def __init__(self, out_dir: Path, what: str, run: dict):
        self.out_dir = Path(out_dir)
        self.run = run
        self.lock = FolderLock(self.out_dir, what, "formation run", {"run_id": run["id"]})
        self.what = what

    def __enter__(self) -> RunFolder:
        self.lock.acquire()
        try:
            clear(self.out_dir, RUN_FILES, self.what)
        except BaseException:
            self.lock.release()
            raise
        return self

    def __exit__(self, *exc) -> bool:
        self.lock.release()
        return False

    def write_started(self, s: Scenario | None, stop_time: float) -> None:
        """``scenario.toml`` (the scenario run, every key) and ``metrics.json`` with
        ``completed: false`` and an ``error`` saying the run is in progress or was killed
        (nothing for an SSP run without its scenario)."""
        if s is None:
            return
        error = (f"{IN_PROGRESS} (started {self.run['started']} by process {self.run['pid']}; trajectories.csv "
                 "holds what was simulated up to the last flush)")
        metrics = compute_metrics(RunTable(time=[], columns=(), data=[]), s, wall_time_s=math.nan, completed=False,
                                  error=error, stop_time=stop_time)
        metrics.update(error_log=[], warnings=[], run=self.run, trajectories=None)
        path = self.out_dir / SCENARIO_FILE
        try:
            with replacing(path) as partial:
                partial.write_text(scenario_to_toml(s), encoding="utf-8")
            path = self.out_dir / METRICS_FILE
            write_metrics(metrics, path)
        except OSError as exc:
            raise OutputError(f"formation: cannot write {single_line(path)} ({describe_os_error(exc)}); "
                              "nothing was run") from None


@dataclass
class _Simulated:
    """What :func:`_simulate` returns."""

    table: RunTable
    error: str | None
    wall: float
    log: list
    result: RunResult | None
    csv: CsvRecorder | None
    interrupted: str | None


def _simulate(master: Master, record: Sequence[tuple[str, str]], out_dir: Path | None,
              progress: bool) -> _Simulated:
    """Run ``master`` (signals deferred: :func:`orchestrator.signals.stop_reason` stops it),
    streaming the ``record`` columns to ``trajectories.csv`` (in memory only when ``out_dir``
    is None)."""
    keep = [f"{c}.{v}" for c, v in record]
    memory = MemoryRecorder()
    csv = None if out_dir is None else CsvRecorder(out_dir / CSV_FILE)
    sink = memory if csv is None else TeeRecorder(csv, memory)
    recorder = ColumnFilter(sink, keep)
    update, bar = (_progress_bar(master.n_steps, master.step_size) if progress else (None, None))
    error, log, result, interrupted = None, [], None, None
    try:
        result = master.run(recorder, progress=update, interrupt=signals.stop_reason)
        wall = result.wall_time_s
    except MasterError as exc:
        error, log, result = str(exc), list(exc.messages), exc.result
        wall = exc.result.wall_time_s if exc.result is not None else float("nan")
        if isinstance(exc, RunInterrupted):
            interrupted = exc.reason
    except OSError as exc:
        if csv is None or csv.failed is not exc:
            raise
        error, wall = _write_failure(exc, csv, memory), float("nan")
    finally:
        if bar is not None:
            bar.close()
    table = RunTable.from_recorder(memory)
    if csv is not None and csv.failed is not None:  # the CSV stops earlier: describe what it holds
        table = RunTable(time=table.time[:csv.rows_written], columns=table.columns,
                         data=table.data[:csv.rows_written])
    return _Simulated(table, error, wall, log, result, csv, interrupted)


def _write_failure(exc: OSError, csv: CsvRecorder, memory: MemoryRecorder) -> str:
    """The ``error`` of a run whose CSV could not be written (a full disk)."""
    reached = float(memory.time[-1]) if len(memory.time) else None
    stops = ("holds its header only" if csv.last_time_written is None
             else f"holds every row up to t = {csv.last_time_written:.10g} s")
    at = "" if reached is None else f" at t = {reached:.10g} s"
    return f"cannot write {single_line(csv.path)} ({describe_os_error(exc)}): the run stopped{at}; {CSV_FILE} {stops}"


def _results(sim: _Simulated, s: Scenario, out_dir: Path | None, *, stop_time: float,
             run: dict | None = None) -> tuple[dict, list[str], str | None]:
    """The metrics and the summary lines; with ``out_dir``, also ``metrics.json``.  The last
    item says why ``metrics.json`` could not be written (a full disk: the folder is then left
    without one), or is None."""
    metrics = compute_metrics(sim.table, s, wall_time_s=sim.wall, completed=sim.error is None, error=sim.error,
                              stop_time=stop_time)
    metrics["error_log"] = list(sim.log)
    metrics["warnings"] = [] if sim.result is None else list(sim.result.warnings)
    failure = None
    if out_dir is not None:
        metrics["run"] = run
        metrics["trajectories"] = _csv_record(sim.csv)
        path = out_dir / METRICS_FILE
        try:
            write_metrics(metrics, path)
        except OSError as exc:  # the one written at the start would say "in progress": not left to mislead
            path.unlink(missing_ok=True)
            failure = (f"{single_line(path)} could not be written ({describe_os_error(exc)}; the one written when "
                       "the run started is removed)")
    return metrics, summary_lines(metrics), failure


def _csv_record(csv: CsvRecorder | None) -> dict | None:
    """What ``metrics.json`` says of the CSV beside it: ``file``, ``rows``, ``last_time`` [s],
    ``bytes``, ``sha256`` (of the file as the run left it); ``file`` None when the run ended
    before it wrote one (before its first communication point)."""
    if csv is None:
        return None
    if not csv.opened:
        return {"file": None, "rows": 0, "last_time": None, "bytes": 0, "sha256": None}
    return {"file": CSV_FILE, "rows": csv.rows_written, "last_time": csv.last_time_written,
            "bytes": csv.bytes_written, "sha256": csv.sha256}


def _figure(table: RunTable, s: Scenario, out_dir: Path, title: str) -> str | None:
    """Draw ``trajectory.png`` (written under a partial name, renamed when whole); a note when
    it could not be written."""
    if len(table.time) <= 1:
        return None
    from .results.plots import plot_trajectory  # matplotlib takes ~0.4 s to import: only when drawing

    path = out_dir / FIGURE_FILE
    try:
        with replacing(path) as partial:
            plot_trajectory(table, s, partial, title=title)
    except signals.Interrupted as exc:
        raise signals.Interrupted(exc.signum, f"while drawing {single_line(path)} (the run had ended: "
                                              f"{CSV_FILE} and {METRICS_FILE} are whole)") from None
    except OSError as exc:
        return f"note: {single_line(path)} could not be written ({describe_os_error(exc)})"
    return None


def _run(master: Master, record: Sequence[tuple[str, str]], s: Scenario | None, out_dir: Path | None, *,
         progress: bool, stop_time: float, title: str,
         run: dict | None) -> tuple[_Simulated, dict, list[str], str | None]:
    """Simulate, then write ``metrics.json`` (both with signals deferred) and, unless the run
    was interrupted, ``trajectory.png``; without a scenario (an SSP without its own) only the
    CSV.  Returns the simulation, the metrics, the summary lines and the outcome's error
    (with what could not be written)."""
    with signals.deferred():
        sim = _simulate(master, record, out_dir, progress)
        metrics, lines, failure = (_results(sim, s, out_dir, stop_time=stop_time, run=run) if s is not None
                                   else ({}, [], None))
    error = sim.error if failure is None else "; ".join(filter(None, [sim.error, failure]))
    if sim.interrupted is None:  # a signal that came as the run ended: the command ends now
        signals.raise_if_received(f"as the run ended ({'its files are whole' if out_dir else 'in memory'})")
    if s is not None and out_dir is not None and sim.interrupted is None and failure is None:
        note = _figure(sim.table, s, out_dir, title)
        if note:
            lines.append(note)
    return sim, metrics, lines, error


def run_scenario(s: Scenario, fmus: dict[str, Path], out_dir: Path | None, *, stop_time: float | None = None,
                 progress: bool = True, guards: bool = True, what: str | None = None) -> Outcome:
    """Simulate scenario ``s`` with the built FMUs: plan -> system -> simulate -> metrics -> files.

    Parameters
    ----------
    s : Scenario
    fmus : dict
        FMU model name -> built FMU file (:func:`fmus.build.build_fmus`).
    out_dir : Path or None
        Where the three result files go (created, locked for the run, cleared of an earlier
        run's files: :class:`RunFolder`); None keeps the run in memory
        (:attr:`Outcome.table`), as the benchmark does.
    stop_time : float, optional
        End of the run on the step grid [s]; default :func:`orchestrator.planning.stop_time_for`
        (the scenario's, or the planned arrival plus the settle time; planned in this process).
    progress : bool
        A progress bar.
    guards : bool
        The sanity guards of :func:`guards_for` (the benchmark measures the master without them).
    what : str, optional
        ``out_dir`` as the user named it, for errors (default: the path).

    Raises
    ------
    ScenarioError
        When the automatic stop time cannot be planned (nothing was created).
    UsageError
        When another process is running into ``out_dir`` (naming it), or the folder cannot be
        created or cleared (nothing was run).
    OutputError
        When the first ``metrics.json`` cannot be written (a full disk; nothing was run).
    """
    stop = stop_time_for(s) if stop_time is None else stop_time
    system = build_system(s, fmus)
    master = Master(system.components, system.connections, s.simulation.step_size, stop,
                    stepping=s.simulation.stepping, order=system.order, record=system.record,
                    guards=guards_for(s) if guards else ())
    title = f"Scenario {scenario_label(s)}"
    if out_dir is None:
        sim, metrics, lines, error = _run(master, system.record, s, None, progress=progress, stop_time=stop,
                                          title=title, run=None)
        return Outcome(error is None, error, metrics, lines, None, sim.table, sim.result, sim.interrupted)
    out_dir = Path(out_dir)
    run = new_run_record()
    with RunFolder(out_dir, what or str(out_dir), run) as folder:
        folder.write_started(s, stop)
        sim, metrics, lines, error = _run(master, system.record, s, out_dir, progress=progress, stop_time=stop,
                                          title=title, run=run)
    lines.append(_results_line(out_dir))
    return Outcome(error is None, error, metrics, lines, out_dir, sim.table, sim.result, sim.interrupted)


def _results_line(out_dir: Path) -> str:
    """``results in out/: trajectories.csv, metrics.json, trajectory.png`` (the files written)."""
    written = [name for name in RUN_FILES if (out_dir / name).exists()]
    return f"results in {out_dir}/: {', '.join(written) or 'nothing'}"


def _stale_note(ssp: SspSystem) -> str | None:
    """A warning when the SSP's FMUs were built from other sources than this checkout's."""
    current = source_hash()
    stale = sorted({Path(c.fmu).name for c in ssp.components if fmu_source_hash(Path(c.fmu)) != current})
    if not stale:
        return None
    return (f"warning: {', '.join(stale)} in the SSP were built from other sources than the installed "
            "packages; in this process the FMUs import the installed wmr/controllers/fmus (one "
            "sys.modules), so the run may differ from other masters")


def run_ssp(ssp_path: Path, out_dir: Path, *, progress: bool = True, what: str | None = None) -> Outcome:
    """Simulate an SSP archive with our master (Jacobi, the SSD's step size and stop time).

    Writes ``trajectories.csv`` with the SSD's recorded outputs
    (:func:`orchestrator.cosim.ssp.recorded_outputs`), and, when the archive carries
    its scenario (``resources/scenario.toml``) and the SSD is that scenario's
    system, ``metrics.json`` and ``trajectory.png`` as :func:`run_scenario` does, into a
    :class:`RunFolder`.

    Raises
    ------
    ValueError
        If the archive, its SSD, its FMUs, its bindings, its step or stop time or its system
        is invalid (:func:`orchestrator.cosim.ssp.check_ssp`; nothing is created).  An invalid
        or mismatched embedded scenario only leaves the metrics out.
    UsageError, OutputError
        As :func:`run_scenario`.
    """
    ssp_path = Path(ssp_path)
    out_dir = Path(out_dir)
    tmp = make_temp_dir("ssp")
    try:
        ssp = read_ssp(ssp_path, tmp)
        check_ssp(ssp, ssp_path)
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
        run = new_run_record()
        with RunFolder(out_dir, what or str(out_dir), run) as folder:
            folder.write_started(scenario, ssp.stop_time)
            sim, metrics, lines, error = _run(master, record, scenario, out_dir, progress=progress,
                                              stop_time=ssp.stop_time, title=f"Scenario {ssp_path.name}", run=run)
    finally:
        remove_temp_dir(tmp)
    if scenario is not None:
        lines.append(_results_line(out_dir))
    else:
        steps = max(len(sim.table.time) - 1, 0)
        lines = [f"{'completed' if error is None else 'stopped after'} {steps} steps "
                 f"({steps * ssp.step_size:g} s simulated) in {sim.wall:.1f} s wall time",
                 f"results in {out_dir}/: {CSV_FILE}"]
    return Outcome(error is None, error, metrics, notes + lines, out_dir, sim.table, sim.result, sim.interrupted)
