"""Progress output of long commands: a tqdm bar on a terminal, periodic one-line updates elsewhere.

:func:`progress_bar` is what ``formation run``, ``report`` and ``sweep`` show while they
work.  On a terminal it is a tqdm bar (on stderr); when stderr is not a terminal (a log
file, a pipe, CI) a bar would write a carriage return per update into the log, so it
becomes a :class:`LineProgress`: one plain line every :data:`LINE_INTERVAL` seconds of
wall time and one at the end, each complete with a newline, e.g.::

    simulating: 420/1428 steps (29 %), 3.1 s elapsed, about 7.5 s left; t=21.0 s

Both have the part of tqdm's interface the commands use: ``n``, ``update``,
``set_postfix_str``, ``write`` (a line of its own, to stdout) and ``close``.
"""
from __future__ import annotations

import sys
import time

from tqdm import tqdm

__all__ = ["LINE_INTERVAL", "LineProgress", "progress_bar", "is_terminal"]

#: seconds of wall time between two lines of a :class:`LineProgress`
LINE_INTERVAL = 10.0


def is_terminal(stream) -> bool:
    """Whether ``stream`` is an interactive terminal (False for files, pipes and closed streams)."""
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError):
        return False


class LineProgress:
    """Progress as periodic complete lines on ``file`` (default stderr); no carriage return ever.

    Parameters
    ----------
    total : int
        Number of items (steps, runs).
    unit : str
        Their name in the lines (``"step"``, ``"run"``).
    desc : str
        What is being done (``"simulating"``).
    disable : bool
        Print nothing at all.
    interval : float
        Wall time between two lines [s].
    file : text stream, optional
    """

    def __init__(self, total: int, unit: str = "it", desc: str = "", disable: bool = False,
                 interval: float = LINE_INTERVAL, file=None):
        self.total, self.unit, self.desc, self.disable = int(total), unit, desc, disable
        self.interval = interval
        self.file = file
        self.n = 0
        self.postfix = ""
        self._start = time.perf_counter()
        self._last = self._start
        self._closed = False

    def _elapsed(self) -> float:
        return time.perf_counter() - self._start

    def line(self) -> str:
        """The current progress line."""
        elapsed = self._elapsed()
        share = f" ({100.0 * self.n / self.total:.0f} %)" if self.total else ""
        text = f"{self.desc}: {self.n}/{self.total} {self.unit}s{share}, {elapsed:.1f} s elapsed"
        if 0 < self.n < self.total:
            text += f", about {elapsed * (self.total - self.n) / self.n:.1f} s left"
        return text + (f"; {self.postfix}" if self.postfix else "")

    def _emit(self) -> None:
        if not self.disable:
            print(self.line(), file=self.file or sys.stderr, flush=True)
        self._last = time.perf_counter()

    def update(self, n: int = 1) -> None:
        """Count ``n`` more items done; print a line when :attr:`interval` has passed."""
        self.n += n
        if time.perf_counter() - self._last >= self.interval and self.n < self.total:
            self._emit()

    def set_postfix_str(self, text: str = "", refresh: bool = True) -> None:
        """Text shown after the counts (e.g. ``ok=3 failed=0``)."""
        self.postfix = text

    def write(self, text: str) -> None:
        """A line of its own on stdout (a finished run, a failure)."""
        if not self.disable:
            print(text, flush=True)

    def close(self) -> None:
        """The final line (once)."""
        if not self._closed and self.total:
            self._emit()
        self._closed = True


def progress_bar(total: int, *, unit: str, desc: str, disable: bool = False, **tqdm_options):
    """A tqdm bar on stderr when stderr is a terminal, else a :class:`LineProgress`.

    Parameters
    ----------
    total : int
    unit, desc : str
    disable : bool
        Show nothing.
    **tqdm_options
        Further options of the tqdm bar (e.g. ``bar_format``); ignored by the line form.
    """
    if disable or not is_terminal(sys.stderr):
        return LineProgress(total, unit=unit, desc=desc, disable=disable)
    return tqdm(total=total, unit=unit, desc=desc, dynamic_ncols=True, **tqdm_options)
