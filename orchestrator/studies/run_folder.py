"""One folder per run of a study: what ``run.json`` holds and the one status vocabulary.

Every run of ``formation report`` (``DIR/runs/<name>/``) and of ``formation sweep``
(``DIR/runs/<run_id>/``) gets a folder holding what :func:`orchestrator.pipeline.run_scenario`
writes (``trajectories.csv``, ``metrics.json``, ``trajectory.png``) and ``run.json``: what
the run is (its study's own keys: the report's ``run`` and ``description``, the sweep's
``run_id`` and ``params``) and how it went: ``status`` (:data:`STATUSES`), ``error``,
``traceback``, ``stop_time`` [s], ``attempt``, ``host``, ``pid``, ``started`` and
``task_wall_s`` (the whole task [s]).  It is written when the run starts (``running``) and
replaced, atomically, when it ends.
"""
from __future__ import annotations

import json
import os
import shutil
import time
from contextlib import contextmanager
from pathlib import Path

from ..errors import UsageError
from ..outputs import FolderLock

#: a run that reached its stop time, one that did not (or raised, or killed its worker), one
#: that has not ended (or whose process died without a word)
OK, FAILED, RUNNING = "ok", "failed", "running"
STATUSES = (OK, FAILED, RUNNING)


#: how long :func:`fresh_folder` waits for the process still writing into a folder [s]
OWNER_WAIT_S = 30.0


def fresh_folder(folder: Path) -> Path:
    """Create ``folder`` empty (nothing left of an earlier attempt).

    A folder that a live process still holds (its :class:`orchestrator.outputs.FolderLock`:
    the worker of a study whose client was killed, for the moment it outlives it) is waited
    for, at most :data:`OWNER_WAIT_S`, before it is emptied: two runs never write into one
    folder.
    """
    folder = Path(folder)
    remove_folder(folder)
    folder.mkdir(parents=True)
    return folder


def remove_folder(folder: Path) -> None:
    """Remove a run folder (if there), once no live process holds its lock (waiting at most
    :data:`OWNER_WAIT_S`, as :func:`fresh_folder`)."""
    folder = Path(folder)
    if folder.exists():
        with _unowned(folder):
            shutil.rmtree(folder)


@contextmanager
def _unowned(folder: Path):
    """Hold the lock of ``folder`` (waiting for its holder) for the duration of the block."""
    lock = FolderLock(folder, str(folder), "a study (emptying the folder)")
    deadline = time.monotonic() + OWNER_WAIT_S
    while True:
        try:
            lock.acquire()
            break
        except UsageError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.1)
    try:
        yield
    finally:
        lock.release()


def write_run_json(folder: Path, info: dict) -> None:
    """Write ``folder/run.json`` atomically (through a partial file)."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    partial = folder / ".run.json.partial"
    partial.write_text(json.dumps(info, indent=2, default=str) + "\n", encoding="utf-8")
    os.replace(partial, folder / "run.json")


def read_run_json(folder: Path) -> dict | None:
    """A run folder's ``run.json``, or None when absent or unreadable."""
    try:
        return json.loads((Path(folder) / "run.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
