"""The FMUs guard their host's exit themselves (fmus/host.py ``guard_exit``).

pythonfmu 0.7.0's library destroys its static ``shared_ptr<PyState>`` in a C++ exit handler and
then resets it again in its destructor function, writing into the freed block: ``fmpy
simulate`` ended with ``free(): corrupted unsorted chunks`` (status 134) in 15 of 20 runs of
Robot.fmu.  Whether a run dies depends on the heap's layout, so the check that decides is
valgrind's: no invalid access in ``finalizePythonInterpreter``.  It is required on Linux (where
the library and the bug are): a missing valgrind is installed with apt-get where this process
may (tests/system_tools.py), else the test fails naming how to install it.
"""
from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest
import pythonfmu

from fmus import host
from system_tools import require

pytestmark = [pytest.mark.integration,
              pytest.mark.skipif(not sys.platform.startswith("linux"), reason="the pythonfmu library of linux64")]

LIBRARY = Path(pythonfmu.__file__).parent / "resources" / "binaries" / "linux64" / "libpythonfmu-export.so"
FMPY = Path(sys.executable).parent / "fmpy"


def _env() -> dict:
    return {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "GLIBC_TUNABLES")}


def _stripped_copy(fmu: Path, dest: Path) -> Path:
    """``fmu`` with its linux64 library stripped of its symbol table (guard_exit then pins it)."""
    (strip,) = require("strip")
    with zipfile.ZipFile(fmu) as src, zipfile.ZipFile(dest, "w", zipfile.ZIP_DEFLATED) as out:
        for item in src.infolist():
            data = src.read(item)
            if item.filename == "binaries/linux64/Robot.so":
                lib = dest.with_suffix(".so")
                lib.write_bytes(data)
                subprocess.run([strip, "--strip-all", str(lib)], check=True)
                data = lib.read_bytes()
            out.writestr(item, data)
    return dest


def test_the_symbols_are_read_from_the_library(tmp_path):
    symbols = host._elf_symbols(str(LIBRARY), ("finalizePythonInterpreter", "__dso_handle"))
    assert set(symbols) == {"finalizePythonInterpreter", "__dso_handle"} and all(symbols.values())
    stripped = tmp_path / "lib.so"
    shutil.copy2(LIBRARY, stripped)
    (strip,) = require("strip")
    subprocess.run([strip, "--strip-all", str(stripped)], check=True)
    assert host._elf_symbols(str(stripped), ("__dso_handle",)) == {}


@pytest.mark.slow
@pytest.mark.parametrize("library", ["with symbols", "stripped"])
def test_no_invalid_access_at_exit_under_valgrind(built_fmus, tmp_path, library):
    (valgrind,) = require("valgrind")
    fmu = built_fmus["Robot"] if library == "with symbols" else _stripped_copy(built_fmus["Robot"], tmp_path / "Robot.fmu")
    done = subprocess.run([valgrind, "--error-limit=no", sys.executable, str(FMPY), "simulate", str(fmu),
                           "--stop-time", "1", "--output-file", "out.csv"], cwd=tmp_path, env=_env(),
                          capture_output=True, text=True, timeout=900)
    assert done.returncode == 0, done.stderr[-3000:]
    errors = re.split(r"==\d+== (?=Invalid |Conditional |Use of uninitialised)", done.stderr)[1:]
    ours = [e for e in errors if "finalizePythonInterpreter" in e or "Robot.so" in e]
    assert not ours, ours[0][:2000]
    assert (tmp_path / "out.csv").stat().st_size > 0


@pytest.mark.slow
def test_fmus_loaded_one_after_another_are_unloaded_and_the_process_exits_cleanly(built_fmus, tmp_path):
    """The handler goes with its library (registered under the library's ``__dso_handle``): fmpy
    unloads every library but the first (which glibc never unloads) and the exit is clean."""
    paths = [str(built_fmus[n]) for n in ("Robot", "Planner", "NonlinearMPC", "Robot", "HoldTorque")]
    script = (f"from fmpy import simulate_fmu\nfor p in {paths!r}:\n    simulate_fmu(p, stop_time=0.2)\n"
              "maps = open('/proc/self/maps').read().splitlines()\n"
              "print(len({l.split()[-1] for l in maps if '/binaries/linux64/' in l}))\n")
    for _ in range(3):
        done = subprocess.run([sys.executable, "-c", script], cwd=tmp_path, env=_env(), capture_output=True,
                              text=True, timeout=300)
        assert done.returncode == 0, done.stderr[-2000:]
        assert done.stdout.strip() == "1"
