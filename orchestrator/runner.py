"""One run of a scenario: build the system, step it, write the results.

Writes into the output directory:

* ``trajectories.csv`` -- streamed while the run goes (flushed at least every
  simulated second), so a failed or killed run keeps everything so far;
* ``metrics.json`` -- the metrics of :func:`orchestrator.metrics.compute_metrics`,
  with ``completed`` and ``error`` saying whether the run finished;
* ``trajectory.png`` -- paths, obstacles and virtual centre (paper Fig. 5).
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from .master import Master, MasterError
from .metrics import RunTable, compute_metrics, summary_lines, write_metrics
from .plots import plot_trajectory
from .recorder import CsvRecorder, MemoryRecorder, Recorder, TeeRecorder
from .scenario import Scenario, scenario_label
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


def run_scenario(s: Scenario, fmus: dict[str, Path], out_dir: Path, *, stop_time: float,
                 progress: bool = True) -> Outcome:
    """Simulate scenario ``s`` with the built FMUs and write the three result files."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    system = build_system(s, fmus)
    master = Master(system.components, system.connections, s.simulation.step_size, stop_time,
                    stepping=s.simulation.stepping, order=system.order, record=system.record)
    keep = [f"{c}.{v}" for c, v in system.record]
    memory = MemoryRecorder()
    csv = CsvRecorder(out_dir / "trajectories.csv")
    recorder = ColumnFilter(TeeRecorder(csv, memory), keep)
    update, bar = (_progress_bar(master.n_steps, s.simulation.step_size) if progress else (None, None))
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
    table = RunTable.from_recorder(memory)
    metrics = compute_metrics(table, s, wall_time_s=wall, completed=error is None, error=error,
                              stop_time=stop_time)
    write_metrics(metrics, out_dir / "metrics.json")
    if len(table.time) > 1:
        plot_trajectory(table, s, out_dir / "trajectory.png", title=f"Scenario {scenario_label(s)}")
    lines = summary_lines(metrics)
    lines.append(f"results in {out_dir}/: trajectories.csv, metrics.json, trajectory.png")
    return Outcome(error is None, error, metrics, lines, out_dir)
