"""Output folders and files: one owner at a time, nothing of another run left beside a new one,
never half a file (docs/robustness.md, "Output folders").

* :class:`FolderLock` -- an exclusive ``fcntl.flock`` on ``<folder>/.formation.lock``, held by a
  run, a report or a sweep for its whole life.  The kernel releases it when the process ends,
  however it ends, so a killed command never leaves a stale lock; the file itself stays (it
  says who held it last).  A second command into the folder is refused naming the holder.
* :func:`clear` -- remove the files a command writes (and their partial files) before it
  writes new ones, and nothing else.
* :func:`replacing` -- write a file under a partial name and rename it into place, or remove
  the partial file when the writing fails.
* :func:`check_dir`, :func:`check_file` -- refuse an output option before anything is created.
* :func:`make_temp_dir`, :func:`remove_temp_dir` -- temporary folders (extracted FMUs, an
  extracted SSP) that a killed process cannot remove itself: each holds a lock its process
  keeps while it lives, and the next process that makes one removes those whose owner is
  gone (:func:`purge_stale_temp_dirs`).
"""
from __future__ import annotations

import fcntl
import json
import os
import shutil
import socket
import tempfile
import time
from contextlib import contextmanager
from pathlib import Path
from typing import Iterable, Iterator

from .errors import UsageError, single_line

__all__ = ["LOCK_FILE", "FolderLock", "clear", "partial_path", "replacing", "check_dir", "check_file",
           "TEMP_PREFIX", "make_temp_dir", "remove_temp_dir", "purge_stale_temp_dirs"]

#: the lock file inside a locked folder
LOCK_FILE = ".formation.lock"
#: how long a refused command waits for the holder's details to appear in the lock file [s]
_HOLDER_WAIT_S = 0.5


def partial_path(path: Path) -> Path:
    """The partial file ``path`` is written under before it is renamed: ``.<stem>.partial<suffix>``
    (hidden, and with the suffix that tells its format, e.g. ``.trajectory.partial.png``)."""
    path = Path(path)
    return path.with_name(f".{path.stem}.partial{path.suffix}")


@contextmanager
def replacing(path: Path) -> Iterator[Path]:
    """Yield the partial path of ``path`` to write; rename it to ``path`` when the block ends
    normally, remove it when the block raises (anything, a signal too)."""
    partial = partial_path(path)
    try:
        yield partial
        os.replace(partial, path)
    except BaseException:
        partial.unlink(missing_ok=True)
        raise


def clear(folder: Path, names: Iterable[str], what: str) -> None:
    """Remove ``folder/<name>`` and its partial file for every name (files only; whatever else
    the folder holds is left alone).  ``what`` names the folder in errors (``"--out out"``)."""
    for name in names:
        for path in (Path(folder) / name, partial_path(Path(folder) / name)):
            try:
                path.unlink(missing_ok=True)
            except IsADirectoryError:
                raise UsageError(f"formation: {single_line(what)}: {single_line(path)} is a directory, "
                                 "expected none or the file of an earlier run") from None
            except OSError as exc:
                raise UsageError(f"formation: {single_line(what)}: cannot remove the earlier {path.name} "
                                 f"({exc.strerror or exc})") from None


class FolderLock:
    """An exclusive lock on ``folder`` (created) for the life of one command.

    Parameters
    ----------
    folder : Path
    what : str
        The folder as the user named it, e.g. ``"--out out"``.
    command : str
        What holds the lock, e.g. ``"formation run"`` (written into the lock file).
    details : dict, optional
        More to write into the lock file (a run id).
    wait : callable, optional
        When given, a held lock is waited for (``wait(holder)`` is called first, with the
        holder's description) instead of refused.

    Raises (on entering)
    ------
    UsageError
        When another process holds the lock (its pid, host, command and start are named)
        or the folder cannot be created.
    """

    def __init__(self, folder: Path, what: str, command: str, details: dict | None = None, wait=None):
        self.folder = Path(folder)
        self.what = what
        self.command = command
        self.details = dict(details or {})
        self.wait = wait
        self._fd: int | None = None

    def __enter__(self) -> FolderLock:
        self.acquire()
        return self

    def __exit__(self, *exc) -> bool:
        self.release()
        return False

    def acquire(self) -> None:
        try:
            self.folder.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise UsageError(f"formation: {single_line(self.what)}: expected a directory that can be created or "
                             f"written to ({exc.strerror or exc})") from None
        path = self.folder / LOCK_FILE
        try:
            fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
        except OSError as exc:
            raise UsageError(f"formation: {single_line(self.what)}: cannot create {LOCK_FILE} in it "
                             f"({exc.strerror or exc})") from None
        try:
            self._lock(fd)
        except BaseException:
            os.close(fd)
            raise
        info = {"pid": os.getpid(), "host": socket.gethostname(), "command": self.command,
                "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"), **self.details}
        try:
            os.ftruncate(fd, 0)
            os.pwrite(fd, (json.dumps(info) + "\n").encode("utf-8"), 0)
        except OSError:  # a full disk: the lock holds all the same, only its holder's details are missing
            pass
        self._fd = fd

    def _lock(self, fd: int) -> None:
        """Take the lock on ``fd``: refuse (or wait for) a holder; refuse a file system without locks."""
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = _holder(fd)
            if self.wait is None:
                raise UsageError(f"formation: {single_line(self.what)}: another formation command is writing "
                                 f"into this folder ({holder}); wait for it to end or choose another folder") from None
            self.wait(holder)
            fcntl.flock(fd, fcntl.LOCK_EX)
        except OSError as exc:  # ENOLCK, EOPNOTSUPP: a file system that cannot lock
            raise UsageError(f"formation: {single_line(self.what)}: cannot lock this folder ({exc.strerror or exc}: "
                             "its file system does not support locks); choose a folder on another one") from None

    def release(self) -> None:
        """Release the lock (closing the file; the kernel does the same when the process dies)."""
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None


def _holder(fd: int) -> str:
    """``"process 1234 on host, formation run since 2026-...``" from a held lock file (the holder
    writes it right after taking the lock: wait a little for it)."""
    deadline = time.monotonic() + _HOLDER_WAIT_S
    while True:
        try:
            info = json.loads(os.pread(fd, 4096, 0).decode("utf-8"))
            return (f"process {info['pid']} on {info['host']}, {info['command']}, since {info['started']}")
        except (OSError, ValueError, KeyError, TypeError):
            if time.monotonic() > deadline:
                return "a process that has not said which yet"
            time.sleep(0.02)


def _first_existing(path: Path) -> Path:
    path = Path(os.path.abspath(path))
    while not path.exists() and path != path.parent:
        path = path.parent
    return path


def check_dir(path: Path, option: str) -> None:
    """Raise UsageError naming ``option`` unless ``path`` is, or can be created as, a directory
    this process can write into; creates nothing."""
    path = Path(path)
    where = f"formation: {option} {single_line(path)}: expected a directory that can be created or written to"
    if path.exists() and not path.is_dir():
        raise UsageError(f"{where} (it is a file)")
    problem = _folder_problem(path)
    if problem:
        raise UsageError(f"{where} ({problem})")


def _folder_problem(path: Path) -> str | None:
    """Why a directory ``path`` cannot be created or written into, or None."""
    base = _first_existing(path)
    if not base.is_dir():
        return f"{single_line(base)} is a file"
    if not os.access(base, os.W_OK | os.X_OK):
        return f"permission denied in {single_line(base)}"
    return None


def check_file(path: Path, option: str, new_folder: bool = True) -> None:
    """Raise UsageError naming ``option`` unless ``path`` can be written as a file (not a
    directory; its folder exists, or can be created when ``new_folder``, and can be written
    into); creates nothing."""
    path = Path(path)
    where = f"formation: {option} {single_line(path)}: expected a file that can be written"
    if path.is_dir():
        raise UsageError(f"{where} (it is a directory)")
    folder = Path(os.path.abspath(path)).parent
    if not new_folder and not folder.is_dir():
        raise UsageError(f"{where} (no folder {single_line(path.parent)})")
    problem = _folder_problem(folder)
    if problem:
        raise UsageError(f"{where} ({problem})")


# --------------------------------------------------------------------------- temporary folders
#: prefix of every temporary folder of :func:`make_temp_dir` (in the system's temporary folder)
TEMP_PREFIX = "formation-tmp-"
#: the lock file inside it, held (``flock``) by its process for the folder's life
_OWNER_LOCK = ".owner.lock"
#: a folder without its lock file younger than this is being made, not abandoned [s]
_NEW_TEMP_S = 60.0
#: folder -> the descriptor holding its lock
_owned: dict[Path, int] = {}


def make_temp_dir(kind: str) -> Path:
    """A new temporary folder ``<tmp>/formation-tmp-<kind>-XXXX`` locked by this process until
    :func:`remove_temp_dir` (or the process's end, however it ends); first removes the folders
    of processes that are gone."""
    purge_stale_temp_dirs()
    path = Path(tempfile.mkdtemp(prefix=f"{TEMP_PREFIX}{kind}-"))
    try:
        fd = os.open(path / _OWNER_LOCK, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o600)
        fcntl.flock(fd, fcntl.LOCK_EX)
    except BaseException:
        shutil.rmtree(path, ignore_errors=True)
        raise
    _owned[path] = fd
    return path


def remove_temp_dir(path: Path) -> None:
    """Remove a folder of :func:`make_temp_dir` and release its lock."""
    path = Path(path)
    shutil.rmtree(path, ignore_errors=True)
    fd = _owned.pop(path, None)
    if fd is not None:
        os.close(fd)


def purge_stale_temp_dirs(root: Path | None = None) -> list[Path]:
    """Remove every ``formation-tmp-*`` folder in ``root`` (default: the system's temporary
    folder) whose lock no process holds any more (its process was killed); return them."""
    root = Path(root or tempfile.gettempdir())
    removed = []
    try:
        candidates = [p for p in root.iterdir() if p.name.startswith(TEMP_PREFIX) and p not in _owned]
    except OSError:
        return removed
    for path in candidates:
        if _abandoned(path):
            shutil.rmtree(path, ignore_errors=True)
            removed.append(path)
    return removed


def _abandoned(path: Path) -> bool:
    """Whether no live process holds the lock of temporary folder ``path``."""
    try:
        fd = os.open(path / _OWNER_LOCK, os.O_RDWR | os.O_CLOEXEC)
    except FileNotFoundError:  # being made (or its lock was never written): only an old one is abandoned
        try:
            return time.time() - path.stat().st_mtime > _NEW_TEMP_S
        except OSError:
            return False
    except OSError:
        return False
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        return True
    except OSError:
        return False
    finally:
        os.close(fd)
