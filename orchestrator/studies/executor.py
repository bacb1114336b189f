"""One executor for the runs of a study: a local process pool or a Dask cluster.

A study (``formation report``, ``formation sweep``) hands its runs over as :class:`Job`
entries; each is run, in a worker process, by :func:`run_job`: one pass of the run pipeline
(:func:`orchestrator.pipeline.run_scenario`) into the job's folder, with ``run.json``
written as it starts and as it ends (:mod:`orchestrator.studies.run_folder`).  A failing
run never raises: its failure is its result.  :func:`run_local` runs jobs on a pool of
``spawn``-ed processes (the report); :func:`orchestrator.studies.cluster.run_on_dask` on a
Dask cluster (the sweep).  Both start the dearest runs first (:func:`by_cost`, the
registry's relative cost per controller kind) and give every worker one BLAS thread
(:data:`SINGLE_THREAD_ENV`).

Signals (:mod:`orchestrator.signals`): a worker process only records SIGINT and SIGTERM; a
run it is simulating stops at its next step and ends as interrupted (``interrupted`` in its
result, ``error`` ``interrupted by SIGTERM at t = ... s`` in its files), and a job it is
handed afterwards is not started.  When the parent is interrupted, :func:`run_local` passes
the signal on to its workers, waits for them (at most :data:`STOP_GRACE_S`) and re-raises.
"""
from __future__ import annotations

import multiprocessing
import os
import signal
import socket
import threading
import time
import traceback
from concurrent.futures import ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterable, Sequence

from controllers import registry

from .. import signals
from ..pipeline import run_scenario
from ..planning import stop_time_for
from ..results.metrics import to_json_value
from ..scenario import Scenario
from .run_folder import FAILED, OK, RUNNING, fresh_folder, write_run_json

#: environment of every worker: one BLAS/OpenMP thread (the workers already fill the cores)
SINGLE_THREAD_ENV = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
#: one co-simulation at a time per process: pythonfmu FMUs share one interpreter and
#: sys.modules, and the planner's cache is per process (a worker with several threads
#: runs its tasks one after the other)
_RUN_LOCK = threading.Lock()
#: how long interrupted workers get to stop their runs and exit before they are killed [s]
STOP_GRACE_S = 10.0
#: error of a run whose worker process died
DIED = ("the worker process died during this run (crashed, killed, or could not start: a script "
        "that runs a study needs an `if __name__ == \"__main__\":` guard)")


@dataclass(frozen=True)
class Job:
    """One run of a study.

    Attributes
    ----------
    key : str
        Unique in the study: the report's run name, the sweep's run id.
    folder : Path
        The run's folder (absolute for a remote cluster).
    scenario : Scenario
        What to run (validated).
    info : dict
        What ``run.json`` says of the run besides how it went (JSON values).
    stop_time : float or None
        End of the run [s]; None: the scenario's (planned in the worker when automatic).
    """

    key: str
    folder: Path
    scenario: Scenario
    info: dict = field(default_factory=dict)
    stop_time: float | None = None

    @property
    def cost(self) -> float:
        """Relative wall time of the run (its controller kind's, :mod:`controllers.registry`)."""
        return registry.get(self.scenario.controller.kind).cost

    def task(self, fmus: dict | None = None, **extra) -> dict:
        """The payload of :func:`run_job` (picklable): the job, the FMUs and ``extra`` keys."""
        return {"folder": str(self.folder), "scenario": self.scenario, "info": dict(self.info),
                "stop_time": self.stop_time, "fmus": None if fmus is None else dict(fmus), **extra}


def by_cost(jobs: Iterable[Job]) -> list[Job]:
    """The jobs, dearest first (stable), so that the last worker is not left alone with a long run."""
    return sorted(jobs, key=lambda job: -job.cost)


def run_job(task: dict, resolve_fmus: Callable[[dict], dict] | None = None) -> dict:
    """Run one job in this process; never raises for a failing run.

    Parameters
    ----------
    task : dict
        :meth:`Job.task`: ``folder``, ``scenario``, ``info``, ``stop_time``, ``fmus`` (model
        name -> FMU path) and optionally ``attempt`` (a token the client uses to tell
        whether this submission started).
    resolve_fmus : callable, optional
        ``resolve_fmus(task) -> fmus`` when ``task["fmus"]`` is None (a Dask worker's cache).

    Returns
    -------
    dict
        ``status`` (``ok`` or ``failed``), ``error``, ``traceback``, ``metrics`` (the run's
        metrics, also of a run that stopped early; None if it never started simulating),
        ``stop_time`` [s], ``task_wall_s`` (whole task [s]), ``worker`` (``host:pid``),
        ``interrupted`` (the signal or stop request that ended or prevented the run, or None:
        an interrupted run is not a result).
    """
    folder = Path(task["folder"])
    with _RUN_LOCK:
        reason = signals.stop_reason()
        if reason:  # this process was told to stop: the job is not started, its folder is left alone
            return {"status": FAILED, "error": f"not started: interrupted by {reason}", "traceback": None,
                    "metrics": None, "stop_time": task["stop_time"], "task_wall_s": None,
                    "worker": f"{socket.gethostname()}:{os.getpid()}", "interrupted": reason}
        start = time.perf_counter()
        fresh_folder(folder)
        info = {**task["info"], "status": RUNNING, "error": None, "traceback": None,
                "attempt": task.get("attempt"), "host": socket.gethostname(), "pid": os.getpid(),
                "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "stop_time": task["stop_time"],
                "task_wall_s": None}
        write_run_json(folder, info)
        result = {"status": FAILED, "error": None, "traceback": None, "metrics": None, "stop_time": None,
                  "interrupted": None}
        try:
            scenario = task["scenario"]
            stop = task["stop_time"] if task["stop_time"] is not None else stop_time_for(scenario)
            info["stop_time"] = result["stop_time"] = stop
            write_run_json(folder, info)
            fmus = task["fmus"] if task["fmus"] is not None else resolve_fmus(task)
            outcome = run_scenario(scenario, fmus, folder, stop_time=stop, progress=False)
            result["metrics"] = to_json_value(outcome.metrics)
            result["interrupted"] = outcome.interrupted
            if outcome.completed:
                result["status"] = OK
            else:
                result["error"] = outcome.error or "the run stopped before its stop time"
        except Exception as exc:  # noqa: BLE001  (one failing run is a result, the study goes on)
            result["error"] = f"{type(exc).__name__}: {exc}"
            result["traceback"] = traceback.format_exc()
        result["task_wall_s"] = time.perf_counter() - start
        result["worker"] = f"{info['host']}:{info['pid']}"
        info.update(status=result["status"], error=result["error"], traceback=result["traceback"],
                    task_wall_s=result["task_wall_s"])
        write_run_json(folder, info)
    return result


def record_failure(job: Job, error: str) -> dict:
    """The result of a job that produced none (its worker died, its task could not be sent),
    also written into its ``run.json``."""
    result = {"status": FAILED, "error": error, "traceback": None, "metrics": None, "stop_time": job.stop_time,
              "task_wall_s": None, "worker": None}
    write_run_json(job.folder, {**job.info, **{k: v for k, v in result.items() if k != "metrics"}})
    return result


@contextmanager
def single_threaded_numerics():
    """Let every process started inside use one BLAS/OpenMP thread (:data:`SINGLE_THREAD_ENV`,
    unless the environment says otherwise)."""
    saved = {n: os.environ.get(n) for n in SINGLE_THREAD_ENV}
    for n, v in SINGLE_THREAD_ENV.items():
        os.environ.setdefault(n, v)
    try:
        yield
    finally:
        for n, v in saved.items():
            if v is None:
                os.environ.pop(n, None)
            else:
                os.environ[n] = v


def _pool(jobs: Sequence[Job], fmus: dict, workers: int, done: Callable) -> list[Job]:
    """Run ``jobs`` on a spawn-context pool; return the jobs whose worker died."""
    broken = []
    pool = ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn"),
                               initializer=signals.install)
    try:
        futures = {pool.submit(run_job, job.task(fmus)): job for job in jobs}
        for future in as_completed(futures):
            job = futures[future]
            try:
                result = future.result()
            except BrokenProcessPool:
                broken.append(job)
                continue
            except Exception as exc:  # noqa: BLE001  (e.g. arguments that could not be sent)
                result = record_failure(job, f"{type(exc).__name__}: {exc}")
            done(job, result)
    except BaseException as exc:  # Interrupted, KeyboardInterrupt, a failing callback: the workers stop first
        _stop_workers(pool, getattr(exc, "signum", signal.SIGTERM))
        raise
    pool.shutdown(wait=True)
    return broken


def _stop_workers(pool: ProcessPoolExecutor, signum: int) -> None:
    """Cancel the jobs not started, pass ``signum`` on to the workers (their runs stop at their
    next step, write their files and return), let them exit, kill those still alive after
    :data:`STOP_GRACE_S`."""
    processes = list((getattr(pool, "_processes", None) or {}).values())  # no public list of the workers
    for process in processes:
        try:
            os.kill(process.pid, signum)
        except (OSError, TypeError):
            pass
    pool.shutdown(wait=False, cancel_futures=True)
    deadline = time.monotonic() + STOP_GRACE_S
    for process in processes:
        process.join(max(0.0, deadline - time.monotonic()))
    for process in processes:
        if process.is_alive():
            process.kill()
            process.join()


def run_local(jobs: Sequence[Job], fmus: dict, *, workers: int | None = None,
              done: Callable[[Job, dict], None] = lambda job, result: None) -> None:
    """Run ``jobs`` on a pool of ``workers`` spawned processes (default: one per core, at most
    one per job), dearest first; ``done(job, result)`` as each one ends.

    A job whose worker process died is run again alone in a fresh process; if that dies
    too, it fails with :data:`DIED`.  The workers are started with ``spawn`` (no fork of a
    threaded parent): they import the parent's main module again, so a script calling this
    needs the ``if __name__ == "__main__":`` guard (the ``formation`` command has it).
    """
    jobs = by_cost(jobs)
    if not jobs:
        return
    workers = max(1, min(workers or os.cpu_count() or 1, len(jobs)))
    with single_threaded_numerics():
        for job in _pool(jobs, fmus, workers, done):  # a worker died and took the pool with it
            if _pool([job], fmus, 1, done):
                done(job, record_failure(job, DIED))
