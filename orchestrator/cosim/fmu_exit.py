"""A guard against pythonfmu 0.7.0's heap corruption at process exit, for FMUs without their own.

Our FMUs guard every host themselves (:func:`fmus.host.guard_exit`, registered at
instantiation).  Other pythonfmu 0.7.0 FMUs do not: FMUs of other projects, our FMUs built
before that guard, and the tests' own small FMUs (``tests/master_fmus``).  A Python process
that loads such FMUs is kept from crashing at exit by :func:`guard_pythonfmu_exit`; the
master calls it before it loads FMUs, and the other-master runs of
:mod:`orchestrator.cosim.interop` do the same.  With our FMUs it finds every library's state
already reset (resetting it again does nothing).
"""
from __future__ import annotations

import atexit
import ctypes
import os
import sys

_guard_registered = False


def _loaded_fmu_libraries() -> list[str]:
    """Paths of the FMU binaries (``.../binaries/linux64/*.so``) mapped into this process."""
    try:
        with open("/proc/self/maps", encoding="utf-8", errors="replace") as f:
            lines = f.read().splitlines()
    except OSError:
        return []
    paths: list[str] = []
    for line in lines:
        parts = line.split(None, 5)
        if len(parts) < 6:
            continue
        path = parts[5].removesuffix(" (deleted)")
        if "/binaries/linux64/" in path and path.endswith(".so") and path not in paths:
            paths.append(path)
    return paths


def _finalize_pythonfmu_libraries() -> None:
    for path in _loaded_fmu_libraries():
        try:  # RTLD_NOLOAD: only a library that is still loaded (matched by its load path)
            lib = ctypes.CDLL(path, mode=os.RTLD_NOLOAD | os.RTLD_LAZY)
        except OSError:
            continue
        finalize = getattr(lib, "finalizePythonInterpreter", None)
        if finalize is not None:
            finalize.restype = None
            finalize()


def guard_pythonfmu_exit() -> None:
    """Keep pythonfmu 0.7.0 FMU libraries from corrupting the heap when this process exits.

    The first pythonfmu FMU library a process loads can never be unloaded (glibc
    marks it NODELETE for a C++ "unique" symbol of ``<regex>``), so it is still
    loaded at exit.  There its static ``std::shared_ptr<PyState>`` is destroyed
    by the C++ exit handlers first, freeing the control block, and then its
    ``__attribute__((destructor)) finalizePythonInterpreter`` resets the same
    shared_ptr again, decrementing a counter inside the freed block.  When that
    block sits in a small-bin list the write corrupts it, and the process dies
    after its work is done with ``corrupted double-linked list`` (SIGABRT) or
    SIGSEGV; seen in 5 of 6 runs of NMPC in our master then ecos, and in most
    runs of the ``ecos`` command line tool.

    This registers (once) an :mod:`atexit` handler that calls
    ``finalizePythonInterpreter`` of every FMU library still loaded while
    Python is alive, which resets the shared_ptr in the right order; the later
    exit-time calls then find it empty.  (A C/C++ host has no such hook: there an
    FMU has to guard itself, as ours do.)
    """
    global _guard_registered
    if not _guard_registered and sys.platform.startswith("linux"):
        atexit.register(_finalize_pythonfmu_libraries)
        _guard_registered = True


