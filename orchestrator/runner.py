"""One run of a scenario: build the system, step it, write the results.

Writes into the output directory:

* ``trajectories.csv`` -- streamed while the run goes (flushed at least every
  simulated second), so a failed or killed run keeps everything so far;
* ``metrics.json`` -- the metrics of :func:`orchestrator.metrics.compute_metrics`,
  with ``completed`` and ``error`` saying whether the run finished;
* ``trajectory.png`` -- paths, obstacles and virtual centre (paper Fig. 5).

:func:`run_ssp` does the same for an SSP archive (``formation run --system``).
"""
from __future__ import annotations

import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from .master import Master, MasterError
from .metrics import RunTable, compute_metrics, summary_lines, write_metrics
from .plots import plot_trajectory
from .recorder import CsvRecorder, MemoryRecorder, Recorder, TeeRecorder
from .scenario import Scenario, ScenarioError, scenario_label
from .ssp import SCENARIO_RESOURCE, SspSystem, mismatch, read_ssp, recorded_outputs, scenario_of
from .system import build_system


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


def _simulate(master: Master, record: Sequence[tuple[str, str]], out_dir: Path, progress: bool):
    """Run ``master``, streaming the ``record`` columns to ``trajectories.csv``; return
    ``(table, error, wall time)``."""
    keep = [f"{c}.{v}" for c, v in record]
    memory = MemoryRecorder()
    csv = CsvRecorder(out_dir / "trajectories.csv")
    recorder = ColumnFilter(TeeRecorder(csv, memory), keep)
    update, bar = (_progress_bar(master.n_steps, master.step_size) if progress else (None, None))
    error = None
    try:
        result = master.run(recorder, progress=update)
        wall = result.wall_time_s
    except MasterError as exc:
        error = str(exc)
        wall = exc.result.wall_time_s if exc.result is not None else float("nan")
    finally:
        if bar is not None:
            bar.close()
    return RunTable.from_recorder(memory), error, wall


def _results(table: RunTable, s: Scenario, out_dir: Path, *, wall: float, error: str | None,
             stop_time: float, title: str) -> tuple[dict, list[str]]:
    """Write ``metrics.json`` and ``trajectory.png``; return the metrics and the summary lines."""
    metrics = compute_metrics(table, s, wall_time_s=wall, completed=error is None, error=error,
                              stop_time=stop_time)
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
                    stepping=s.simulation.stepping, order=system.order, record=system.record)
    table, error, wall = _simulate(master, system.record, out_dir, progress)
    metrics, lines = _results(table, s, out_dir, wall=wall, error=error, stop_time=stop_time,
                              title=f"Scenario {scenario_label(s)}")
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
        master = Master(ssp.components, ssp.connections, ssp.step_size, ssp.stop_time,
                        start_time=ssp.start_time, stepping="jacobi", record=record)
        out_dir.mkdir(parents=True, exist_ok=True)
        table, error, wall = _simulate(master, record, out_dir, progress)
    if scenario is not None:
        metrics, lines = _results(table, scenario, out_dir, wall=wall, error=error, stop_time=ssp.stop_time,
                                  title=f"Scenario {ssp_path.name}")
        lines.append(f"results in {out_dir}/: trajectories.csv, metrics.json, trajectory.png")
    else:
        metrics = {}
        steps = max(len(table.time) - 1, 0)
        lines = [f"{'completed' if error is None else 'stopped after'} {steps} steps "
                 f"({steps * ssp.step_size:g} s simulated) in {wall:.1f} s wall time",
                 f"results in {out_dir}/: trajectories.csv"]
    return Outcome(error is None, error, metrics, notes + lines, out_dir)
