"""Running a sweep: :func:`run_sweep` (``formation sweep``).

The client reads what ``DIR/results.csv`` already holds
(:class:`orchestrator.studies.sweep.results.ResultsFile`), records the runs without a
valid scenario as failed, builds the FMUs once, starts a LocalCluster (or uses
an existing scheduler or client) and runs the others on it through the studies'
executor (:func:`orchestrator.studies.cluster.run_on_dask`), appending a row as
each one finishes.
"""
from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

from ...cosim.build import DEFAULT_FMU_DIR, build
from ...errors import shorten
from ...progress import progress_bar
from ..executor import Job, by_cost
from ..run_folder import FAILED, OK
from .results import ResultsFile, is_safe, write_summary
from .spec import Sweep, SweepRun

__all__ = ["SweepResult", "run_sweep", "connect"]


@dataclass
class SweepResult:
    """What :func:`run_sweep` did.

    Attributes
    ----------
    out_dir : pathlib.Path
    results_csv, summary_png, summary_md : pathlib.Path
    total : int
        Runs of the sweep.
    skipped : int
        Runs already in ``results.csv`` (not run again).
    executed : int
        Runs simulated now (on the cluster).
    invalid : int
        Runs recorded as failed now without simulating (no valid scenario).
    not_run : int
        Runs neither recorded nor finished (interrupted, scheduler lost): a rerun runs them.
    ok, failed : int
        Over the current runs of the sweep, after this call.
    unsafe : int
        Of the ok runs, those that were not safe (a collision or a limit exceeded).
    wall_time_s : float
        Wall-clock time of the call [s].
    workers : int
        Worker processes that were available (0 when nothing needed running).
    summary : list of str
        Lines for the terminal.
    """

    out_dir: Path
    results_csv: Path
    summary_png: Path
    summary_md: Path
    total: int = 0
    skipped: int = 0
    executed: int = 0
    invalid: int = 0
    not_run: int = 0
    ok: int = 0
    failed: int = 0
    unsafe: int = 0
    wall_time_s: float = 0.0
    workers: int = 0
    summary: list[str] = field(default_factory=list)


def run_sweep(sweep: Sweep, out_dir: str | os.PathLike, *, workers: int | None = None,
              scheduler: str | None = None, client=None, fmus: dict | None = None,
              fmu_dir: str | os.PathLike | None = None, retry_failed: bool = False,
              progress: bool = True) -> SweepResult:
    """Run every run of ``sweep`` not yet in ``out_dir/results.csv`` on a Dask cluster.

    Parameters
    ----------
    sweep : Sweep
        From :func:`load_sweep`.
    out_dir : str or path-like
        Output directory: ``results.csv``, ``summary.png``, ``summary.md``,
        ``sweep.json`` and one folder ``runs/<run_id>/`` per run.  With a remote
        scheduler the workers write the run folders on their own machine at the
        same (absolute) path: use a shared file system to see them on the client.
    workers : int, optional
        Worker processes of the LocalCluster (default: the number of cores, at most
        one per run to do); not with ``scheduler`` or ``client``.
    scheduler : str, optional
        Address of an existing scheduler (``tcp://host:8786``); its workers must have
        this package installed (the same version) and run one thread each
        (``dask worker --nthreads 1``; runs in one process are serialised anyway).
    client : distributed.Client, optional
        A connected client to use as it is (tests share one LocalCluster).
    fmus : dict, optional
        Model name -> built FMU path; default: :func:`fmus.build.build_fmus` into
        ``fmu_dir`` (default ``build/fmus``), rebuilding stale FMUs.
    retry_failed : bool
        Also run again the runs recorded as failed (default: only runs without a row).
    progress : bool
        A tqdm bar over the runs, and a line per failed run.

    Returns
    -------
    SweepResult

    Notes
    -----
    A run that raises is recorded with ``status = failed`` and its error.  A run that
    kills its worker process ends as ``KilledWorker`` (the LocalCluster's scheduler
    allows no retries, :data:`CLUSTER_CONFIG`); its row says so, the nanny starts a
    new worker and the other runs go on.  At most one run per worker thread is
    submitted at a time, so that a crash takes down only the run that caused it; a run
    killed before it started is submitted again.
    """
    started = time.perf_counter()
    if sum(x is not None for x in (scheduler, client)) > 1 or (workers is not None and (scheduler or client)):
        raise ValueError("give at most one of workers, scheduler and client")
    out_dir = Path(out_dir).resolve()
    out_dir.mkdir(parents=True, exist_ok=True)
    result = SweepResult(out_dir, out_dir / "results.csv", out_dir / "summary.png", out_dir / "summary.md",
                         total=len(sweep.runs))
    with ResultsFile(out_dir, sweep) as results:
        done = results.finished_ids(retry_failed)
        todo = [r for r in sweep.runs if r.run_id not in done]
        result.skipped = len(sweep.runs) - len(todo)
        for run in (r for r in todo if r.scenario is None):
            results.append(run, {"status": FAILED, "error": run.error, "metrics": None})
            result.invalid += 1
        runnable = [r for r in todo if r.scenario is not None]
        if runnable:
            if fmus is None:
                fmus = build(Path(fmu_dir) if fmu_dir is not None else DEFAULT_FMU_DIR, quiet=not progress)
            from ..cluster import cluster, run_on_dask  # Dask takes ~1 s to import: only when a sweep runs

            with cluster(client, scheduler, workers, len(runnable)) as c:
                result.workers = len(c.nthreads())
                result.executed, result.not_run = _execute(c, runnable, out_dir, fmus, results, progress,
                                                           run_on_dask)
        rows = results.current_rows()
    result.ok = sum(1 for r in rows.values() if r.get("status") == OK)
    result.failed = sum(1 for r in rows.values() if r.get("status") != OK)
    result.unsafe = sum(1 for r in rows.values() if r.get("status") == OK and not is_safe(r))
    write_summary(sweep, rows, result.summary_png, result.summary_md)
    result.wall_time_s = time.perf_counter() - started
    result.summary = _summary_lines(sweep, result)
    return result


def _summary_lines(sweep: Sweep, r: SweepResult) -> list[str]:
    lines = [f"sweep {sweep.path.name}: {r.total} runs ({sweep.mode.replace('_', ' ')}), {r.skipped} already in "
             f"results.csv, {r.executed} run now"
             + (f" on {r.workers} worker{'s' if r.workers != 1 else ''}" if r.executed else "")
             + (f", {r.invalid} with no valid scenario" if r.invalid else "")]
    if r.not_run:
        lines.append(f"{r.not_run} runs did not finish (interrupted or scheduler lost): rerun the command to run them")
    lines.append(f"{r.ok} ok, {r.failed} failed (results.csv status); wall time {r.wall_time_s:.1f} s")
    if r.unsafe:
        lines.append(f"NOT SAFE: {r.unsafe} of the {r.ok} ok runs (a collision or a limit exceeded; "
                     "results.csv column safe, summary.md lists them)")
    elif r.ok:
        lines.append(f"safe: all {r.ok} ok runs (no collision, torques and wheel speeds within their limits)")
    lines.append(f"results in {r.out_dir}/: results.csv, summary.png, summary.md, runs/<run_id>/")
    return lines


def _execute(client, runs: list[SweepRun], out_dir: Path, fmus: dict, results, progress: bool,
             run_on_dask) -> tuple[int, int]:
    """Run ``runs`` on the cluster of ``client`` (dearest first), append every result to
    ``results`` as it arrives; return (runs recorded, runs not finished)."""
    by_id = {r.run_id: r for r in runs}
    jobs = by_cost(Job(r.run_id, out_dir / "runs" / r.run_id, r.scenario, {"run_id": r.run_id, "params": r.params})
                   for r in runs)
    bar = progress_bar(len(jobs), unit="run", desc="sweep", disable=not progress)
    counts = {OK: 0, FAILED: 0}

    def done(job: Job, outcome: dict) -> None:
        run = by_id[job.key]
        results.append(run, outcome)
        counts[OK if outcome["status"] == OK else FAILED] += 1
        if outcome["status"] != OK and progress:
            bar.write(f"  {run.run_id} {_describe(run.params)}: FAILED: {shorten(outcome.get('error'), 160)}")
        bar.set_postfix_str(f"ok={counts[OK]} failed={counts[FAILED]}", refresh=False)
        bar.update()  # the counts and the bar's n change together: ok + failed == n on every line

    try:
        return run_on_dask(client, jobs, fmus, done)
    finally:
        bar.close()


def connect(address: str, timeout: float | None = None):
    """A ``distributed.Client`` on the scheduler at ``address`` (:func:`orchestrator.studies.cluster.connect`)."""
    from ..cluster import connect as _connect  # Dask takes ~1 s to import: only when a scheduler is named

    return _connect(address, timeout)


def _describe(params: dict) -> str:
    return ", ".join(f"{k}={json.dumps(v)}" for k, v in params.items())
