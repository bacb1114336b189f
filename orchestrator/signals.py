"""SIGINT and SIGTERM end a command cleanly (docs/robustness.md, "Signals and full disks").

The command line installs the handlers with :func:`handled` (:data:`RAISE` mode): outside a
:func:`deferred` section the first signal raises :class:`Interrupted` at once, so that the
code running unwinds (temporary folders removed, partial files deleted) and the command
exits with 128 + the signal's number (130 for SIGINT, 143 for SIGTERM).  Inside a deferred
section -- a co-simulation, where the FMUs' Python code runs in this interpreter and an
exception raised there would be taken for the FMU's own failure (pythonfmu turns it into
fmi2Fatal) -- the signal is only recorded: the master asks :func:`stop_reason` after every
communication step and stops there, and the run ends as any failed run does, with its files
saying why.

Study workers install them in :data:`RECORD` mode (:func:`install`): a signal is only
recorded, their parent decides when they end.  :func:`request_stop` asks the runs of this
process to stop from another thread (a Dask worker that is closing).

Only the first signal is acted on; later ones are ignored, so that a second Ctrl-C does
not cut the cleanup short (SIGKILL still does).  The state is per process and sticky: once
a stop was asked for, every later run of the process stops at once.
"""
from __future__ import annotations

import signal
import threading
from contextlib import contextmanager

__all__ = ["HANDLED", "RAISE", "RECORD", "Interrupted", "handled", "install", "deferred", "stop_reason",
           "request_stop", "received_signal", "raise_if_received"]

#: the signals handled
HANDLED = (signal.SIGINT, signal.SIGTERM)
#: modes of :func:`install`: raise Interrupted outside deferred sections, or only record
RAISE, RECORD = "raise", "record"

_lock = threading.RLock()  # re-entrant: the handler runs in the main thread, which may hold it
_state = {"mode": RECORD, "deferring": 0, "signal": None, "reason": None, "raised": False}


class Interrupted(BaseException):
    """A signal ended the command (a BaseException, as KeyboardInterrupt: ``except Exception``
    does not swallow it).

    Parameters
    ----------
    signum : int
        The signal's number.
    detail : str
        What was going on, e.g. ``"while drawing trajectory.png"``.
    """

    def __init__(self, signum: int, detail: str = ""):
        self.signum = int(signum)
        self.detail = detail
        self.name = signal.Signals(self.signum).name
        super().__init__(f"interrupted by {self.name}" + (f" {detail}" if detail else ""))

    @property
    def exit_status(self) -> int:
        """128 + the signal's number: 130 for SIGINT, 143 for SIGTERM."""
        return 128 + self.signum

    def __reduce__(self):
        return type(self), (self.signum, self.detail)


def _handler(signum, frame) -> None:
    with _lock:
        first = _state["signal"] is None
        if first:
            _state["signal"] = signum
        act = first and _state["mode"] == RAISE and not _state["deferring"] and not _state["raised"]
        if act:
            _state["raised"] = True
    if act:
        raise Interrupted(signum)


def install(mode: str = RECORD) -> None:
    """Handle SIGINT and SIGTERM in this process from now on (main thread only; elsewhere a
    no-op), in ``mode`` :data:`RAISE` or :data:`RECORD`; the recorded state is cleared.

    The ``initializer`` of the report's worker processes (:data:`RECORD`)."""
    if threading.current_thread() is not threading.main_thread():
        return
    _reset(mode)
    for signum in HANDLED:
        signal.signal(signum, _handler)


@contextmanager
def handled(mode: str = RAISE):
    """Install the handlers (:func:`install`) for the duration of the block, then restore the
    previous ones (and clear the state): what the command line runs every command in."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = {signum: signal.getsignal(signum) for signum in HANDLED}
    install(mode)
    try:
        yield
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)
        _reset(RECORD)


def _reset(mode: str) -> None:
    with _lock:
        _state.update(mode=mode, deferring=0, signal=None, reason=None, raised=False)


@contextmanager
def deferred():
    """Inside the block a signal is recorded only (:func:`stop_reason` says it), never raised."""
    with _lock:
        _state["deferring"] += 1
    try:
        yield
    finally:
        with _lock:
            _state["deferring"] -= 1


def raise_if_received(detail: str = "") -> None:
    """Raise :class:`Interrupted` (with ``detail``) when, in :data:`RAISE` mode, a signal was
    recorded inside a deferred section and nothing acted on it yet (it came as a run ended)."""
    with _lock:
        signum = _state["signal"]
        act = signum is not None and _state["mode"] == RAISE and not _state["raised"]
        if act:
            _state["raised"] = True
    if act:
        raise Interrupted(signum, detail)


def received_signal() -> int | None:
    """The number of the first signal this process received since :func:`install`, or None."""
    return _state["signal"]


def stop_reason() -> str | None:
    """Why the runs of this process must stop (``"SIGTERM"``, or what :func:`request_stop` said),
    or None.  Cheap: the master calls it after every communication step."""
    signum = _state["signal"]
    if signum is not None:
        return signal.Signals(signum).name
    return _state["reason"]


def request_stop(reason: str) -> None:
    """Ask the runs of this process to stop at their next communication step (from any thread)."""
    with _lock:
        if _state["reason"] is None:
            _state["reason"] = str(reason)
