"""Errors and exit statuses shared by every command (docs/robustness.md).

Exit status: 0 success, :data:`EXIT_FAILED` a run that failed while simulating
(results so far are kept on disk), results that could not be written
(:class:`OutputError`: a full disk) or an internal error, :data:`EXIT_BAD_INPUT`
bad input (one line naming the file or option, the key and what was expected;
nothing created), :data:`EXIT_INTERRUPTED` / :data:`EXIT_TERMINATED` ended by
SIGINT (Ctrl-C) / SIGTERM (128 + the signal's number), :data:`EXIT_BROKEN_PIPE`
the reader of standard output went away (``formation ... | head``; 128 + SIGPIPE,
as a tool killed by SIGPIPE).  Bad scenario and sweep files raise
:class:`orchestrator.scenario.ScenarioError`; bad options raise :class:`UsageError`.
"""
from __future__ import annotations

import argparse
import errno

EXIT_FAILED = 1
EXIT_BAD_INPUT = 2
EXIT_INTERRUPTED = 130
EXIT_BROKEN_PIPE = 141
EXIT_TERMINATED = 143

#: errno of a write refused for want of room: a full disk (ENOSPC, what a full file system
#: gives), a full quota (EDQUOT), a file-size limit (EFBIG, what ``RLIMIT_FSIZE`` gives)
NO_ROOM = {errno.ENOSPC: "the disk is full", errno.EDQUOT: "the disk quota is exceeded",
           errno.EFBIG: "the file-size limit is reached"}


class UsageError(Exception):
    """Bad command-line input; reported on one line with exit status 2."""


class OutputError(Exception):
    """Results that could not be written (a full disk, an I/O error); reported on one line with
    exit status 1."""


def one_line(text: object) -> str:
    """``text`` with every run of white space (newlines too) collapsed to one space."""
    return " ".join(str(text).split())


def single_line(text: object) -> str:
    """``text`` on one line with nothing lost: line breaks (in a path, say) written as ``\\n``
    and ``\\r``, trailing white space removed."""
    return str(text).rstrip().replace("\r", "\\r").replace("\n", "\\n")


def shorten(text: object, limit: int) -> str:
    """:func:`one_line` of ``text`` (``"no message"`` when empty), cut to ``limit`` characters with ``...``."""
    text = one_line(text or "no message")
    return text if len(text) <= limit else text[: limit - 3] + "..."


def no_room(exc: BaseException) -> str | None:
    """Why a write failed for want of room (:data:`NO_ROOM`), or None for any other error."""
    return NO_ROOM.get(getattr(exc, "errno", None)) if isinstance(exc, OSError) else None


def describe_os_error(exc: OSError) -> str:
    """``"[Errno 28] No space left on device: the disk is full"`` (the reason of :func:`no_room`
    when there is one)."""
    text = f"[Errno {exc.errno}] {exc.strerror}" if exc.errno is not None else str(exc)
    why = no_room(exc)
    return f"{text}: {why}" if why else text


class OneLineParser(argparse.ArgumentParser):
    """argparse with bad arguments reported on one line (:class:`UsageError`, exit status 2), like bad
    scenario files."""

    def error(self, message: str):
        raise UsageError(f"{self.prog}: {message} (see --help)")
