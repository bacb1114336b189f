"""Dask for the studies' executor: the FMU cache on every worker and the submission loop.

The client registers a :class:`FmuCachePlugin` holding the FMUs' bytes; the scheduler
hands it to every worker that joins, also to a worker the nanny starts again after a crash
and to workers on other machines.  Its ``setup`` writes the FMUs into a local cache folder
named by the SHA-256 of their contents (:func:`cache_dir`), so workers of one host share
one copy and a rebuilt FMU never mixes with an old one.

:func:`run_on_dask` submits the jobs (:func:`orchestrator.studies.executor.run_job`, the FMUs
from the cache), at most one per worker thread at a time, so that a crash takes down only
the run that caused it; a run killed with another run's worker before it started is
submitted again.  :func:`new_local_cluster` and :func:`connect` give the cluster.

This module imports ``distributed`` at the top; the studies import it only when they run
on Dask.
"""
from __future__ import annotations

import hashlib
import logging
import os
import shutil
import signal
import tempfile
import threading
import time
import uuid
from collections import deque
from pathlib import Path
from typing import Callable, Sequence

import dask
from distributed import Client, LocalCluster, as_completed
from distributed.diagnostics.plugin import WorkerPlugin
from distributed.scheduler import KilledWorker

from .. import signals
from ..errors import UsageError, one_line
from ..results.metrics import RunTable, compute_metrics, to_json_value
from .executor import SINGLE_THREAD_ENV, Job, run_job
from .run_folder import FAILED, read_run_json

__all__ = ["CACHE_ENV", "FmuCachePlugin", "cache_dir", "install_fmus", "cached_fmus", "run_on_dask",
           "new_local_cluster", "connect", "cluster", "CLUSTER_CONFIG", "CONNECT_TIMEOUT_S"]

#: environment variable naming the FMU cache root on a worker (default: <tmp>/formation-fmu-cache)
CACHE_ENV = "FORMATION_FMU_CACHE"
#: how often a run killed with its worker while it had not started yet is submitted again
INNOCENT_RETRIES = 3
#: Dask settings of the LocalCluster's scheduler: a run that kills its worker fails at once
#: (KilledWorker) instead of being retried on other workers
CLUSTER_CONFIG = {"distributed.scheduler.allowed-failures": 0}
#: how long ``--scheduler`` tries to connect before giving up [s]
CONNECT_TIMEOUT_S = 10.0
#: error of a run that killed its worker
KILLED = ("the worker process died during this run (dask KilledWorker: a crash in native code, "
          "os._exit or the process was killed)")


def cache_dir(key: str) -> Path:
    """The folder holding the FMUs whose content hash is ``key``."""
    root = os.environ.get(CACHE_ENV) or os.path.join(tempfile.gettempdir(), "formation-fmu-cache")
    return Path(root) / key


def install_fmus(blobs: dict[str, bytes], key: str) -> dict[str, Path]:
    """Write the FMUs ``name -> bytes`` into :func:`cache_dir` ``(key)`` unless already there,
    then prune the cache (:func:`prune_cache`).

    Every file is written under a temporary name and renamed, so workers of one host that
    start together never see half a file; a file already there is kept only when its bytes
    are the FMU's (a cache entry corrupted on disk is written again).
    """
    folder = cache_dir(key)
    folder.mkdir(parents=True, exist_ok=True)
    paths = {}
    for name, data in blobs.items():
        path = folder / f"{name}.fmu"
        if not path.is_file() or path.read_bytes() != data:
            partial = folder / f".{name}.{os.getpid()}.{threading.get_ident()}.partial"
            partial.write_bytes(data)
            os.replace(partial, path)
        paths[name] = path
    os.utime(folder)
    prune_cache(folder.parent, keep=folder.name)
    return paths


#: cache entries kept whatever their age, and the idle time after which older ones are removed [s]
CACHE_KEEP_NEWEST = 8
CACHE_IDLE_S = 3600.0


def prune_cache(root: Path, keep: str) -> None:
    """Remove FMU cache entries beyond the :data:`CACHE_KEEP_NEWEST` most recently used that
    no task has used for :data:`CACHE_IDLE_S` (every rebuild of the FMUs makes a new entry of
    about 7 MB; an entry in use is touched by every task)."""
    try:
        entries = sorted((p for p in root.iterdir() if p.is_dir() and p.name != keep),
                         key=lambda p: p.stat().st_mtime, reverse=True)
    except OSError:
        return
    now = time.time()
    for entry in entries[CACHE_KEEP_NEWEST - 1:]:
        try:
            if now - entry.stat().st_mtime > CACHE_IDLE_S:
                shutil.rmtree(entry, ignore_errors=True)
        except OSError:
            pass


def cached_fmus(key: str, names) -> dict[str, Path]:
    """The cached FMU paths ``name -> path`` (marking the entry as used); RuntimeError when
    one is missing."""
    folder = cache_dir(key)
    paths = {name: folder / f"{name}.fmu" for name in names}
    missing = [name for name, path in paths.items() if not path.is_file()]
    if missing:
        raise RuntimeError(f"FMUs {', '.join(missing)} are not in this worker's cache {folder} "
                           "(the FMU plugin did not run on this worker)")
    os.utime(folder)
    return paths


class FmuCachePlugin(WorkerPlugin):
    """A worker plugin that puts the sweep's FMUs into every worker's local cache.

    Parameters
    ----------
    blobs : dict
        FMU model name -> the FMU file's bytes.
    """

    idempotent = True

    def __init__(self, blobs: dict[str, bytes], own_workers: bool = False):
        self.blobs = dict(blobs)
        self.own_workers = own_workers
        digest = hashlib.sha256()
        for name in sorted(self.blobs):
            digest.update(name.encode("utf-8") + b"\0" + hashlib.sha256(self.blobs[name]).digest())
        self.key = digest.hexdigest()
        self.name = f"formation-fmus-{self.key[:16]}"

    @classmethod
    def from_paths(cls, fmus: dict[str, Path], own_workers: bool = False) -> FmuCachePlugin:
        """The plugin for built FMUs ``name -> path``; ``own_workers``: the workers of a
        LocalCluster this process started (they then ignore SIGINT: a Ctrl-C reaches every
        process of the terminal, and the client stops them)."""
        return cls({name: Path(path).read_bytes() for name, path in fmus.items()}, own_workers)

    def setup(self, worker=None) -> None:
        install_fmus(self.blobs, self.key)
        if self.own_workers:
            try:
                signal.signal(signal.SIGINT, signal.SIG_IGN)
            except ValueError:  # not the worker's main thread: leave its handlers alone
                pass

    def teardown(self, worker=None) -> None:
        """The worker is closing: a run it is simulating stops at its next step, writes its files
        and returns (as interrupted), so that the worker can close within its timeout."""
        signals.request_stop("the closing of its Dask worker")


class cluster:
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


def connect(address: str, timeout: float | None = None):
    """A ``distributed.Client`` on the scheduler at ``address``; UsageError if it cannot connect
    within ``timeout`` [s] (default :data:`CONNECT_TIMEOUT_S`)."""
    timeout = CONNECT_TIMEOUT_S if timeout is None else timeout

    try:
        return Client(address, timeout=f"{timeout}s")
    except (OSError, TimeoutError, ValueError) as exc:
        raise UsageError(f"formation sweep: --scheduler {address}: cannot connect "
                         f"({one_line(exc) or type(exc).__name__})") from None


def new_local_cluster(n_workers: int):
    """A LocalCluster for sweeps: ``n_workers`` single-threaded worker processes with one
    BLAS thread each, no dashboard, quiet logs, and a scheduler that fails a task at the
    first worker it kills (:data:`CLUSTER_CONFIG`)."""
    with dask.config.set(CLUSTER_CONFIG):
        # no dashboard; its HTTP server (health checks) on a free port, not on 8787 of another cluster
        return LocalCluster(n_workers=n_workers, threads_per_worker=1, processes=True, dashboard_address=":0",
                            scheduler_kwargs={"dashboard": False}, silence_logs=logging.CRITICAL,
                            env=dict(SINGLE_THREAD_ENV))


def _cached_task_fmus(task: dict) -> dict[str, Path]:
    return cached_fmus(task["fmu_key"], task["fmu_names"])


def _run_cached(task: dict) -> dict:
    """The Dask task: :func:`~orchestrator.studies.executor.run_job` with the FMUs of this worker's cache."""
    return run_job(task, _cached_task_fmus)


def run_on_dask(client, jobs: Sequence[Job], fmus: dict, done: Callable[[Job, dict], None],
                own_workers: bool = False) -> tuple[int, int]:
    """Submit ``jobs`` (dearest first is the caller's order; at most one per worker thread at a
    time) and call ``done(job, result)`` as each one ends; return (jobs ended, jobs not ended).

    A job whose worker dies ends as failed with :data:`KILLED` (and the metrics of what its
    ``trajectories.csv`` holds); one killed with another run's worker before it started is
    submitted again, up to :data:`INNOCENT_RETRIES` times.  A job that was interrupted (its
    worker was closed or stopped) has not ended: ``done`` is not called for it.  When this
    call is interrupted (a signal: :class:`orchestrator.signals.Interrupted`) with
    ``own_workers`` (a LocalCluster of this process), the runs in flight are told to stop
    at their next step, saying which signal, before the exception goes on.
    """
    plugin = FmuCachePlugin.from_paths(fmus, own_workers)
    client.register_plugin(plugin)
    pending = deque(jobs)
    in_flight: dict = {}
    attempts: dict[str, int] = {}
    queue = as_completed()
    ended = 0

    def capacity() -> int:
        try:
            return max(1, sum(client.nthreads().values()))
        except Exception:  # noqa: BLE001  (scheduler busy or gone: keep one run in flight)
            return 1

    def fill() -> None:
        room = capacity() - len(in_flight)
        while pending and room > 0:
            job = pending.popleft()
            token = uuid.uuid4().hex[:12]
            task = job.task(None, fmu_key=plugin.key, fmu_names=sorted(plugin.blobs), attempt=token)
            future = client.submit(_run_cached, task, key=f"formation-run-{job.key}-{token}", pure=False)
            in_flight[future] = (job, token)
            queue.add(future)
            room -= 1

    fill()
    try:
        for future in queue:
            job, token = in_flight.pop(future)
            try:
                outcome = future.result()
            except KilledWorker:
                info = read_run_json(job.folder)
                began = info is not None and info.get("attempt") == token
                if not began and attempts.get(job.key, 0) < INNOCENT_RETRIES:
                    attempts[job.key] = attempts.get(job.key, 0) + 1
                    pending.appendleft(job)  # killed with another run's worker before it started
                    future.release()
                    fill()
                    continue
                outcome = _crashed(job, info if began else None)
            except Exception as exc:  # noqa: BLE001  (e.g. the task could not be sent or unpickled)
                outcome = {"status": FAILED, "error": f"{type(exc).__name__}: {exc}", "metrics": None}
            future.release()
            if outcome.get("interrupted"):  # not a result: a rerun runs it
                fill()
                continue
            ended += 1
            done(job, outcome)
            fill()
    except signals.Interrupted as exc:
        if own_workers and in_flight:
            _stop_runs(client, exc.name)
        raise
    finally:
        for future in list(in_flight):
            future.cancel()
    return ended, len(jobs) - ended


def _stop_runs(client, reason: str) -> None:
    """Tell the runs on the cluster's workers to stop at their next step (they write their files
    saying ``interrupted by <reason>``); a worker that does not answer is left to the cluster's
    closing."""
    try:
        client.run(signals.request_stop, reason, wait=True, on_error="ignore")
    except Exception:  # noqa: BLE001  (scheduler busy or gone: closing the cluster stops the runs too)
        pass


def _crashed(job: Job, info: dict | None) -> dict:
    """The result of a job that killed its worker: the error, and the metrics of what its
    ``trajectories.csv`` holds when the client can read it."""
    outcome = {"status": FAILED, "error": KILLED, "metrics": None,
               "worker": None if info is None else f"{info.get('host')}:{info.get('pid')}"}
    csv_path = Path(job.folder) / "trajectories.csv"
    if csv_path.is_file():
        try:
            table = RunTable.from_csv(csv_path)
            stop = info.get("stop_time") if info else None
            outcome["metrics"] = to_json_value(compute_metrics(table, job.scenario, wall_time_s=float("nan"),
                                                               completed=False, error=KILLED, stop_time=stop))
        except Exception:  # noqa: BLE001  (a CSV cut before its header: no metrics)
            pass
    return outcome
