"""Recorders that receive every communication point of a co-simulation run.

A recorder is opened once with the column names (``time`` first), receives one
row per communication point through :meth:`Recorder.append` and is closed once,
also when the run fails, so that everything recorded so far is kept.
"""

from __future__ import annotations

import hashlib
import os
from abc import ABC, abstractmethod
from pathlib import Path
from typing import Sequence

import numpy as np

__all__ = ["Recorder", "MemoryRecorder", "CsvRecorder", "TeeRecorder"]


class Recorder(ABC):
    """Interface of everything the master can record into.

    The ``values`` array passed to :meth:`append` is the master's live output
    buffer: a recorder must copy what it keeps and must not modify it.
    """

    @abstractmethod
    def open(self, columns: Sequence[str]) -> None:
        """Start a recording.

        Parameters
        ----------
        columns : sequence of str
            Column names, ``"time"`` first, then ``"<component>.<variable>"``.
        """

    @abstractmethod
    def append(self, time: float, values: np.ndarray) -> None:
        """Record one communication point.

        Parameters
        ----------
        time : float
            Communication time.
        values : numpy.ndarray
            1-D float array, one value per column after ``time``.
        """

    @abstractmethod
    def close(self) -> None:
        """Finish the recording; everything appended so far is kept."""


class MemoryRecorder(Recorder):
    """Keep all rows in a NumPy array that grows geometrically.

    Attributes
    ----------
    columns : list of str
        Column names, ``"time"`` first.
    """

    _INITIAL_ROWS = 1024

    def __init__(self) -> None:
        self.columns: list[str] = []
        self._rows = np.empty((0, 0))
        self._count = 0

    def open(self, columns: Sequence[str]) -> None:
        """Start a recording, discarding any earlier one (see `Recorder.open`)."""
        self.columns = list(columns)
        self._rows = np.empty((self._INITIAL_ROWS, len(self.columns)))
        self._count = 0

    def append(self, time: float, values: np.ndarray) -> None:
        """Copy one row into the array (see `Recorder.append`)."""
        if self._count == self._rows.shape[0]:
            self._rows = np.concatenate([self._rows, np.empty_like(self._rows)])
        row = self._rows[self._count]
        row[0] = time
        row[1:] = values
        self._count += 1

    def close(self) -> None:
        """Trim the spare capacity (see `Recorder.close`)."""
        self._rows = self._rows[: self._count].copy()

    @property
    def data(self) -> np.ndarray:
        """numpy.ndarray : Recorded rows, shape ``(n_points, len(columns))``, time first."""
        return self._rows[: self._count]

    @property
    def time(self) -> np.ndarray:
        """numpy.ndarray : Communication times."""
        return self.data[:, 0]

    def column(self, name: str) -> np.ndarray:
        """Return one recorded column.

        Parameters
        ----------
        name : str
            ``"time"`` or ``"<component>.<variable>"``.

        Returns
        -------
        numpy.ndarray
            The column's values at every communication point.

        Raises
        ------
        KeyError
            If nothing of that name was recorded.
        """
        try:
            index = self.columns.index(name)
        except ValueError:
            raise KeyError(f"no recorded column {name!r}; recorded: {self.columns}") from None
        return self.data[:, index]


class CsvRecorder(Recorder):
    """Stream rows to a CSV file while the run goes.

    Rows are buffered and written with ``'%.17g'`` (every float round-trips
    exactly); the file is flushed whenever ``flush_every_s`` of simulated time
    has passed since the last flush, and on :meth:`close`. After a crash of the
    process the file therefore holds every row up to at most ``flush_every_s``
    before it; after a failed run (the master closes its recorder) every row.
    The file reads back with ``numpy.loadtxt(path, delimiter=",", skiprows=1)``,
    and after a kill with :meth:`orchestrator.results.metrics.RunTable.from_csv`, which
    drops a last row cut short.

    A write that fails (a full disk: ENOSPC, or EFBIG at a file-size limit) raises its
    ``OSError`` from :meth:`append` or :meth:`close`, after cutting the file back to the
    end of the last flush that succeeded: the file then holds exactly :attr:`rows_written`
    whole rows, up to :attr:`last_time_written`, and nothing more is written.

    Parameters
    ----------
    path : str or pathlib.Path
        File to write; its parent directory must exist. An existing file is replaced.
    flush_every_s : float, optional
        Largest simulated time between two flushes, in s.

    Attributes
    ----------
    rows_written : int
        Rows on disk (after the header).
    last_time_written : float or None
        Time of the last row on disk [s].
    bytes_written : int
        Size of the file on disk [bytes].
    opened : bool
        Whether the file was created (:meth:`open` was called).
    """

    _MAX_BUFFERED_ROWS = 4096

    def __init__(self, path: str | Path, flush_every_s: float = 1.0) -> None:
        if not flush_every_s > 0.0:
            raise ValueError(f"flush_every_s must be > 0, got {flush_every_s!r}")
        self.path = Path(path)
        self.flush_every_s = float(flush_every_s)
        self._file = None
        self._buffer = np.empty((0, 0))
        self._count = 0
        self._row_format = ""
        self._last_flush_time = 0.0
        self._digest = hashlib.sha256()
        self.rows_written = 0
        self.last_time_written: float | None = None
        self.bytes_written = 0
        self.failed: OSError | None = None
        self.opened = False

    @property
    def sha256(self) -> str:
        """SHA-256 (hex) of the file's content on disk."""
        return self._digest.hexdigest()

    def open(self, columns: Sequence[str]) -> None:
        """Create the file and write the header line (see `Recorder.open`)."""
        self._file = self.path.open("wb", buffering=0)
        self.opened = True
        self._buffer = np.empty((self._MAX_BUFFERED_ROWS, len(columns)))
        self._count = 0
        self._row_format = ",".join(["%.17g"] * len(columns))
        self._last_flush_time = -np.inf
        self._write((",".join(columns) + "\n").encode("utf-8"))

    def append(self, time: float, values: np.ndarray) -> None:
        """Buffer one row, flushing when due (see `Recorder.append`)."""
        row = self._buffer[self._count]
        row[0] = time
        row[1:] = values
        self._count += 1
        if self._count == self._buffer.shape[0] or time - self._last_flush_time >= self.flush_every_s:
            self._flush()
            self._last_flush_time = time

    def close(self) -> None:
        """Write the buffered rows, flush and close the file (see `Recorder.close`); after a
        failed write only closes it."""
        if self._file is None:
            return
        try:
            if self.failed is None:
                self._flush()
        finally:
            self._file.close()
            self._file = None

    def _flush(self) -> None:
        """Write the buffered rows with one write call.

        One call (not one per row) leaves the file at a row boundary between
        flushes, so a process killed then leaves whole rows only; a kill during
        the call itself may still cut a row, which
        :meth:`orchestrator.results.metrics.RunTable.from_csv` drops.
        """
        if self._count:
            rows = self._buffer[: self._count]
            row_format = self._row_format
            text = "\n".join([row_format % tuple(row) for row in rows.tolist()]) + "\n"
            last = float(rows[-1, 0])
            self._count = 0
            self._write(text.encode("utf-8"), len(rows), last)

    def _write(self, data: bytes, rows: int = 0, last: float | None = None) -> None:
        """Write ``data`` whole, or cut the file back to its last good end and raise."""
        if self.failed is not None:
            raise self.failed
        view, done = memoryview(data), 0
        try:
            while done < len(data):
                done += self._file.write(view[done:])
        except OSError as exc:
            self.failed = exc
            os.ftruncate(self._file.fileno(), self.bytes_written)
            raise
        self._digest.update(data)
        self.bytes_written += len(data)
        self.rows_written += rows
        if last is not None:
            self.last_time_written = last


class TeeRecorder(Recorder):
    """Forward every call to several recorders, in the given order.

    Parameters
    ----------
    *recorders : Recorder
        The recorders to feed.
    """

    def __init__(self, *recorders: Recorder) -> None:
        self.recorders = recorders

    def open(self, columns: Sequence[str]) -> None:
        """Open every recorder (see `Recorder.open`)."""
        for recorder in self.recorders:
            recorder.open(columns)

    def append(self, time: float, values: np.ndarray) -> None:
        """Append the row to every recorder (see `Recorder.append`)."""
        for recorder in self.recorders:
            recorder.append(time, values)

    def close(self) -> None:
        """Close every recorder, even if one of them fails; re-raise the first failure."""
        failure = None
        for recorder in self.recorders:
            try:
                recorder.close()
            except Exception as exc:  # close the others before reporting
                failure = failure or exc
        if failure is not None:
            raise failure
