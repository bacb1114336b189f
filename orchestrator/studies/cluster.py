"""What runs on a Dask worker for ``formation sweep``: the FMU cache and one co-simulation.

The client builds the FMUs once and registers a :class:`FmuCachePlugin`
holding their bytes; the scheduler hands it to every worker that joins, also
to a worker the nanny starts again after a crash and to workers on other
machines.  Its ``setup`` writes the FMUs into a local cache folder named by
the SHA-256 of their contents (:func:`cache_dir`), so workers of one host share
one copy and a rebuilt FMU never mixes with an old one.

:func:`execute_run` is the task: one run of a sweep into its folder
``DIR/runs/<run_id>/`` (``trajectories.csv``, ``metrics.json``,
``trajectory.png`` from :func:`orchestrator.runner.run_scenario`, and
``run.json``: parameters, status, error, worker, attempt).  It never raises
for a failing run: the failure is its result.

This module imports ``distributed`` at the top; :mod:`orchestrator.sweep`
imports it only when a sweep runs.
"""
from __future__ import annotations

import hashlib
import json
import os
import shutil
import socket
import tempfile
import threading
import time
import traceback
from pathlib import Path

from distributed.diagnostics.plugin import WorkerPlugin

__all__ = ["CACHE_ENV", "FmuCachePlugin", "cache_dir", "install_fmus", "cached_fmus", "execute_run",
           "read_run_json"]

#: environment variable naming the FMU cache root on a worker (default: <tmp>/formation-fmu-cache)
CACHE_ENV = "FORMATION_FMU_CACHE"
#: exit status of a run made to crash its worker (test-only ``test_fault = "crash"``)
CRASH_EXIT_STATUS = 70
#: one co-simulation at a time per process: pythonfmu FMUs share one interpreter and
#: sys.modules, and the planner's cache is per process (a worker with several threads
#: runs its tasks one after the other)
_RUN_LOCK = threading.Lock()


def cache_dir(key: str) -> Path:
    """The folder holding the FMUs whose content hash is ``key``."""
    root = os.environ.get(CACHE_ENV) or os.path.join(tempfile.gettempdir(), "formation-fmu-cache")
    return Path(root) / key


def install_fmus(blobs: dict[str, bytes], key: str) -> dict[str, Path]:
    """Write the FMUs ``name -> bytes`` into :func:`cache_dir` ``(key)`` unless already there,
    then prune the cache (:func:`prune_cache`).

    Every file is written under a temporary name and renamed, so workers of one host that
    start together never see half a file.
    """
    folder = cache_dir(key)
    folder.mkdir(parents=True, exist_ok=True)
    paths = {}
    for name, data in blobs.items():
        path = folder / f"{name}.fmu"
        if not path.is_file() or path.stat().st_size != len(data):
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

    def __init__(self, blobs: dict[str, bytes]):
        self.blobs = dict(blobs)
        digest = hashlib.sha256()
        for name in sorted(self.blobs):
            digest.update(name.encode("utf-8") + b"\0" + hashlib.sha256(self.blobs[name]).digest())
        self.key = digest.hexdigest()
        self.name = f"formation-fmus-{self.key[:16]}"

    @classmethod
    def from_paths(cls, fmus: dict[str, Path]) -> FmuCachePlugin:
        """The plugin for built FMUs ``name -> path``."""
        return cls({name: Path(path).read_bytes() for name, path in fmus.items()})

    def setup(self, worker=None) -> None:
        install_fmus(self.blobs, self.key)


def read_run_json(folder: Path) -> dict | None:
    """A run folder's ``run.json``, or None when absent or unreadable."""
    try:
        return json.loads((Path(folder) / "run.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None


def _write_run_json(folder: Path, info: dict) -> None:
    partial = folder / ".run.json.partial"
    partial.write_text(json.dumps(info, indent=2, default=str) + "\n", encoding="utf-8")
    os.replace(partial, folder / "run.json")


def _stop_time(s) -> float:
    """The scenario's stop time on its step grid, planning the path (cached in this process,
    so the Planner FMU reuses it) when it is automatic (arrival + settle time)."""
    from wmr.path import PlanningError
    from wmr.planner import plan_cached

    from .cli import stop_time_for

    if s.simulation.stop_time is not None:
        return stop_time_for(s, None)
    try:
        plan = plan_cached(*s.planner_arguments())
    except PlanningError as exc:
        raise RuntimeError(f"planner: no reachable goal ({exc})") from None
    return stop_time_for(s, plan)


def execute_run(task: dict) -> dict:
    """Run one sweep run; never raises for a failing run.

    Parameters
    ----------
    task : dict
        ``run_id``, ``params``, ``scenario`` (a validated Scenario), ``folder`` (absolute
        path of the run folder), ``fmu_key`` and ``fmu_names`` (the FMU cache entry),
        ``fault`` (test-only: ``none``, ``raise`` or ``crash``), ``attempt`` (a token the
        client uses to tell whether this submission started).

    Returns
    -------
    dict
        ``status`` (``ok`` or ``failed``), ``error``, ``traceback``, ``metrics`` (the
        run's metrics, also of a run that stopped early; None if it never started
        simulating), ``task_wall_s`` (whole task [s]), ``worker`` (``host:pid``),
        ``stop_time`` [s].
    """
    from .metrics import to_json_value
    from .runner import run_scenario

    folder = Path(task["folder"])
    with _RUN_LOCK:
        start = time.perf_counter()
        if folder.exists():
            shutil.rmtree(folder)  # nothing left of an earlier attempt
        folder.mkdir(parents=True)
        info = {"run_id": task["run_id"], "params": task["params"], "status": "running", "error": None,
                "attempt": task["attempt"], "host": socket.gethostname(), "pid": os.getpid(),
                "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "stop_time": None}
        _write_run_json(folder, info)
        result = {"status": "failed", "error": None, "traceback": None, "metrics": None, "stop_time": None}
        try:
            if task.get("fault") == "crash":  # test-only: die like a segfault would, no cleanup
                os._exit(CRASH_EXIT_STATUS)
            if task.get("fault") == "raise":  # test-only
                raise RuntimeError("test fault: this run was made to fail (test_fault = 'raise')")
            scenario = task["scenario"]
            stop = _stop_time(scenario)
            info["stop_time"] = result["stop_time"] = stop
            _write_run_json(folder, info)
            fmus = cached_fmus(task["fmu_key"], task["fmu_names"])
            outcome = run_scenario(scenario, fmus, folder, stop_time=stop, progress=False)
            result["metrics"] = to_json_value(outcome.metrics)
            if outcome.completed:
                result["status"] = "ok"
            else:
                result["error"] = outcome.error or "the run stopped before its stop time"
        except Exception as exc:  # noqa: BLE001  (one failing run is a result, the sweep goes on)
            result["error"] = f"{type(exc).__name__}: {exc}"
            result["traceback"] = traceback.format_exc()
        result["task_wall_s"] = time.perf_counter() - start
        result["worker"] = f"{info['host']}:{info['pid']}"
        info.update(status=result["status"], error=result["error"], traceback=result["traceback"],
                    task_wall_s=result["task_wall_s"])
        _write_run_json(folder, info)
    return result
