"""Running a sweep on Dask: :func:`run_sweep` (``formation sweep``).

The client reads what ``DIR/results.csv`` already holds
(:class:`orchestrator.sweep_results.ResultsFile`), records the runs without a
valid scenario as failed, builds the FMUs once, starts a LocalCluster (or uses
an existing scheduler or client), registers the FMU plugin
(:class:`orchestrator.sweep_worker.FmuCachePlugin`) and submits one task per
run (:func:`orchestrator.sweep_worker.execute_run`), at most one per worker
thread at a time, appending a row as each one finishes.

Top-level imports are light: Dask, tqdm and NumPy are imported inside the
functions that need them.
"""
from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # pragma: no cover
    from .sweep import Sweep, SweepRun

__all__ = ["SweepResult", "run_sweep", "connect", "new_local_cluster", "CLUSTER_CONFIG", "CONNECT_TIMEOUT_S"]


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


#: rough relative cost per controller kind: the longest runs are submitted first
_COST = {"nmpc": 3, "laguerre": 2, "mpc": 2, "fl": 1}
#: how often a run killed with its worker while it had not started yet is submitted again
_INNOCENT_RETRIES = 3
#: environment of every LocalCluster worker: one BLAS/OpenMP thread (the workers fill the cores)
_WORKER_ENV = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
#: Dask settings of the LocalCluster's scheduler: a run that kills its worker fails at once
#: (KilledWorker) instead of being retried on other workers
CLUSTER_CONFIG = {"distributed.scheduler.allowed-failures": 0}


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
    from .sweep_results import ResultsFile, is_safe, write_summary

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
            results.append(run, {"status": "failed", "error": run.error, "metrics": None})
            result.invalid += 1
        runnable = [r for r in todo if r.scenario is not None]
        if runnable:
            runnable.sort(key=lambda r: -_COST.get(r.scenario.controller.kind, 2))
            if fmus is None:
                from fmus.build import build_fmus

                from .cli import DEFAULT_FMU_DIR

                fmus = build_fmus(Path(fmu_dir) if fmu_dir is not None else DEFAULT_FMU_DIR,
                                  progress=(lambda msg: print(msg, flush=True)) if progress else None)
            with _cluster(client, scheduler, workers, len(runnable)) as c:
                result.workers = len(c.nthreads())
                result.executed, result.not_run = _execute(c, runnable, fmus, out_dir, results, progress)
        rows = results.current_rows()
    result.ok = sum(1 for r in rows.values() if r.get("status") == "ok")
    result.failed = sum(1 for r in rows.values() if r.get("status") != "ok")
    result.unsafe = sum(1 for r in rows.values() if r.get("status") == "ok" and not is_safe(r))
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


class _cluster:
    """Context manager giving a connected ``distributed.Client``: the given one, one on an
    existing scheduler, or one on a new LocalCluster (closed on exit)."""

    def __init__(self, client, scheduler: str | None, workers: int | None, n_runs: int):
        self.given = client
        self.scheduler = scheduler
        self.workers = workers
        self.n_runs = n_runs
        self.cluster = None
        self.client = None

    def __enter__(self):
        from distributed import Client

        if self.given is not None:
            return self.given
        if self.scheduler is not None:
            self.client = connect(self.scheduler)
            return self.client
        n = max(1, min(self.workers or os.cpu_count() or 1, self.n_runs))
        self.cluster = new_local_cluster(n)
        self.client = Client(self.cluster)
        return self.client

    def __exit__(self, *exc):
        if self.client is not None:
            self.client.close()
        if self.cluster is not None:
            self.cluster.close()
        return False


#: how long ``--scheduler`` tries to connect before giving up [s]
CONNECT_TIMEOUT_S = 10.0


def connect(address: str, timeout: float | None = None):
    """A ``distributed.Client`` on the scheduler at ``address``; UsageError if it cannot connect
    within ``timeout`` [s] (default :data:`CONNECT_TIMEOUT_S`)."""
    from distributed import Client

    from .cli import UsageError

    timeout = CONNECT_TIMEOUT_S if timeout is None else timeout

    try:
        return Client(address, timeout=f"{timeout}s")
    except (OSError, TimeoutError, ValueError) as exc:
        raise UsageError(f"formation sweep: --scheduler {address}: cannot connect "
                         f"({' '.join(str(exc).split()) or type(exc).__name__})") from None


def new_local_cluster(n_workers: int):
    """A LocalCluster for sweeps: ``n_workers`` single-threaded worker processes with one
    BLAS thread each, no dashboard, quiet logs, and a scheduler that fails a task at the
    first worker it kills (:data:`CLUSTER_CONFIG`)."""
    import logging

    import dask
    from distributed import LocalCluster

    with dask.config.set(CLUSTER_CONFIG):
        # no dashboard; its HTTP server (health checks) on a free port, not on 8787 of another cluster
        return LocalCluster(n_workers=n_workers, threads_per_worker=1, processes=True, dashboard_address=":0",
                            scheduler_kwargs={"dashboard": False}, silence_logs=logging.CRITICAL,
                            env=dict(_WORKER_ENV))


def _execute(client, runs: list[SweepRun], fmus: dict, out_dir: Path, results, progress: bool) -> tuple[int, int]:
    """Submit ``runs`` (at most one per worker thread at a time), record every result as it
    arrives; return (runs recorded, runs not finished)."""
    import uuid
    from collections import deque

    from distributed import as_completed
    from distributed.scheduler import KilledWorker
    from tqdm import tqdm

    from .sweep_worker import FmuCachePlugin, execute_run, read_run_json

    plugin = FmuCachePlugin.from_paths(fmus)
    client.register_plugin(plugin)
    pending = deque(runs)
    in_flight: dict = {}
    attempts: dict[str, int] = {}
    queue = as_completed()
    bar = tqdm(total=len(runs), unit="run", desc="sweep", dynamic_ncols=True, disable=not progress)
    counts = {"ok": 0, "failed": 0}
    recorded = 0

    def capacity() -> int:
        try:
            return max(1, sum(client.nthreads().values()))
        except Exception:  # noqa: BLE001  (scheduler busy or gone: keep one run in flight)
            return 1

    def fill() -> None:
        room = capacity() - len(in_flight)
        while pending and room > 0:
            run = pending.popleft()
            token = uuid.uuid4().hex[:12]
            task = {"run_id": run.run_id, "params": run.params, "scenario": run.scenario,
                    "folder": str(out_dir / "runs" / run.run_id), "fmu_key": plugin.key,
                    "fmu_names": sorted(plugin.blobs), "fault": run.fault, "attempt": token}
            future = client.submit(execute_run, task, key=f"formation-run-{run.run_id}-{token}", pure=False)
            in_flight[future] = (run, token)
            queue.add(future)
            room -= 1

    fill()
    try:
        for future in queue:
            run, token = in_flight.pop(future)
            try:
                outcome = future.result()
            except KilledWorker:
                info = read_run_json(out_dir / "runs" / run.run_id)
                began = info is not None and info.get("attempt") == token
                if not began and attempts.get(run.run_id, 0) < _INNOCENT_RETRIES:
                    attempts[run.run_id] = attempts.get(run.run_id, 0) + 1
                    pending.appendleft(run)  # killed with another run's worker before it started
                    future.release()
                    fill()
                    continue
                outcome = _crashed(run, out_dir / "runs" / run.run_id, info if began else None)
            except Exception as exc:  # noqa: BLE001  (e.g. the task could not be sent or unpickled)
                outcome = {"status": "failed", "error": f"{type(exc).__name__}: {exc}", "metrics": None}
            future.release()
            results.append(run, outcome)
            recorded += 1
            counts["ok" if outcome["status"] == "ok" else "failed"] += 1
            if outcome["status"] != "ok" and progress:
                bar.write(f"  {run.run_id} {_describe(run.params)}: FAILED: {_short(outcome.get('error'))}")
            bar.set_postfix_str(f"ok={counts['ok']} failed={counts['failed']}")
            bar.update()
            fill()
    finally:
        bar.close()
        for future in list(in_flight):
            future.cancel()
    return recorded, len(runs) - recorded


def _crashed(run: SweepRun, folder: Path, info: dict | None) -> dict:
    """The row of a run that killed its worker: the error, and the metrics of what its
    ``trajectories.csv`` holds when the client can read it."""
    error = ("the worker process died during this run (dask KilledWorker: a crash in native code, "
             "os._exit or the process was killed)")
    outcome = {"status": "failed", "error": error, "metrics": None,
               "worker": None if info is None else f"{info.get('host')}:{info.get('pid')}"}
    csv_path = folder / "trajectories.csv"
    if run.scenario is not None and csv_path.is_file():
        try:
            from .metrics import RunTable, compute_metrics, to_json_value

            table = RunTable.from_csv(csv_path)
            stop = info.get("stop_time") if info else None
            outcome["metrics"] = to_json_value(compute_metrics(table, run.scenario, wall_time_s=float("nan"),
                                                               completed=False, error=error, stop_time=stop))
        except Exception:  # noqa: BLE001  (a CSV cut before its header: no metrics)
            pass
    return outcome


def _describe(params: dict) -> str:
    return ", ".join(f"{k}={json.dumps(v)}" for k, v in params.items())


def _short(text, limit: int = 160) -> str:
    text = " ".join(str(text or "").split())
    return text if len(text) <= limit else text[: limit - 3] + "..."


