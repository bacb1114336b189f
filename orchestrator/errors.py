"""Errors and exit statuses shared by every command (docs/robustness.md).

Exit status: 0 success, :data:`EXIT_FAILED` a run that failed while simulating
(results so far are kept on disk) or an internal error, :data:`EXIT_BAD_INPUT`
bad input (one line naming the file or option, the key and what was expected;
nothing created), :data:`EXIT_INTERRUPTED` interrupted (Ctrl-C).  Bad scenario
and sweep files raise :class:`orchestrator.scenario.ScenarioError`; bad options
raise :class:`UsageError`.
"""
from __future__ import annotations

import argparse

EXIT_FAILED = 1
EXIT_BAD_INPUT = 2
EXIT_INTERRUPTED = 130


class UsageError(Exception):
    """Bad command-line input; reported on one line with exit status 2."""


def one_line(text: object) -> str:
    """``text`` with every run of white space (newlines too) collapsed to one space."""
    return " ".join(str(text).split())


def shorten(text: object, limit: int) -> str:
    """:func:`one_line` of ``text`` (``"no message"`` when empty), cut to ``limit`` characters with ``...``."""
    text = one_line(text or "no message")
    return text if len(text) <= limit else text[: limit - 3] + "..."


class OneLineParser(argparse.ArgumentParser):
    """argparse with bad arguments reported on one line (:class:`UsageError`, exit status 2), like bad
    scenario files."""

    def error(self, message: str):
        raise UsageError(f"{self.prog}: {message} (see --help)")
