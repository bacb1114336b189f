"""Run an SSP archive in other FMI masters: DNV's libcosim (libcosimpy) and ecos (ecospy).

Both are installed with the test extra (``pip install '.[test]'``, also
``'.[interop]'``); ecos needs Intel TBB's runtime (the PyPI package ``tbb``, or Debian's ``libtbb12``).  :func:`run_libcosim` and
:func:`run_ecos` load the same pythonfmu FMUs in this process;
:func:`run_ecos_cli` runs the ``ecos`` command-line tool that ships in ecospy
(a C++ host: libpython preloaded, our interpreter first on ``PATH``).  Results
come back as a :class:`orchestrator.results.metrics.RunTable` whose columns are named
``<component>.<variable>`` exactly as in the SSD, so that they compare by name
with ``trajectories.csv`` from our master.  Row k is the communication point
``t_k = k * step_size``; libcosim exposes no values before its first step, so
its row 0 is NaN.

Our FMUs carry what a host needs to know (their ``resources/requirements.txt``) and
guard the host's exit themselves; :func:`guard_pythonfmu_exit` covers pythonfmu FMUs
that do not (:mod:`orchestrator.cosim.fmu_exit`).
"""
from __future__ import annotations

import csv
import ctypes
import importlib.util
import os
import stat
import subprocess
import sys
import sysconfig
import tempfile
import time
import zipfile
from pathlib import Path
from typing import Sequence

import numpy as np

from .fmu_exit import guard_pythonfmu_exit
from ..results.metrics import RunTable
from .ssp import PARAMETER_SET

#: the TBB runtime ecos is linked against: the PyPI package ``tbb`` (in the test extra)
#: installs it under ``<sys.prefix>/lib``; Debian's ``libtbb12`` puts it on the system path
TBB_LIBRARY = "libtbb.so.12"
TBB_PACKAGE = "libtbb12"
TBB_PYPI = "tbb"


def n_steps(step_size: float, stop_time: float) -> int:
    """Whole number of communication steps from 0 to ``stop_time``."""
    n = int(round(stop_time / step_size))
    if n < 1 or abs(n * step_size - stop_time) > 1e-9 * max(1.0, stop_time):
        raise ValueError(f"stop_time {stop_time} s is not a whole number of steps of {step_size} s")
    return n


def _table(step_size: float, variables, data) -> RunTable:
    return RunTable(step_size * np.arange(len(data)), tuple(f"{c}.{v}" for c, v in variables), data)


# --------------------------------------------------------------------------- libcosim
def run_libcosim(ssp: Path, variables: Sequence[tuple[str, str]], step_size: float,
                 stop_time: float, step_times: list | None = None) -> RunTable:
    """Simulate ``ssp`` with libcosim's fixed-step (Jacobi) algorithm, recording ``variables``
    (Real outputs) at every communication point; the wall time [s] of each step (libcosim's
    step and the reading of the recorded values) is appended to ``step_times`` if given."""
    from libcosimpy.CosimExecution import CosimExecution
    from libcosimpy.CosimLogging import CosimLogLevel, log_output_level
    from libcosimpy.CosimObserver import CosimObserver

    guard_pythonfmu_exit()
    log_output_level(CosimLogLevel.ERROR)
    n = n_steps(step_size, stop_time)
    with tempfile.TemporaryDirectory(prefix="libcosim_") as tmp:
        with zipfile.ZipFile(ssp) as z:
            z.extractall(tmp)
        ex = CosimExecution.from_ssp_file(tmp, step_size=int(round(step_size * 1e9)))
        observer = CosimObserver.create_last_value()
        ex.add_observer(observer)
        index = {i.name.decode(): i.index for i in ex.slave_infos()}
        refs = {name: {v.name.decode(): v.reference for v in ex.slave_variables(i)}
                for name, i in index.items()}
        groups: dict[str, list[int]] = {}
        columns: dict[str, list[int]] = {}
        for col, (comp, var) in enumerate(variables):
            groups.setdefault(comp, []).append(refs[comp][var])
            columns.setdefault(comp, []).append(col)
        data = np.full((n + 1, len(variables)), np.nan)
        clock = time.perf_counter
        for k in range(1, n + 1):
            began = clock()
            ex.step()
            for comp, vrs in groups.items():
                data[k, columns[comp]] = observer.last_real_values(index[comp], vrs)
            if step_times is not None:
                step_times.append(clock() - began)
        ex.stop()
        del ex, observer
    return _table(step_size, variables, data)


# --------------------------------------------------------------------------- ecos
def pip_tbb_dir() -> Path:
    """Where the PyPI package ``tbb`` puts its libraries (``<sys.prefix>/lib``)."""
    return Path(sys.prefix) / "lib"


def require_libtbb() -> None:
    """Load ecos's TBB runtime, from the system or from the PyPI package ``tbb``, or raise
    RuntimeError naming the missing library and how to install it."""
    try:
        ctypes.CDLL(TBB_LIBRARY)
        return
    except OSError as exc:
        system_error = exc
    candidate = pip_tbb_dir() / TBB_LIBRARY
    if candidate.is_file():
        ctypes.CDLL(str(candidate), mode=ctypes.RTLD_GLOBAL)  # later loads find it by soname
        return
    raise RuntimeError(
        f"ecos needs Intel TBB's runtime {TBB_LIBRARY}, which cannot be loaded ({system_error}); "
        f"install the PyPI package {TBB_PYPI} (pip install {TBB_PYPI}, part of the test extra) "
        f"or Debian's {TBB_PACKAGE}: apt-get install -y {TBB_PACKAGE}") from None


def run_ecos(ssp: Path, variables: Sequence[tuple[str, str]], step_size: float, stop_time: float,
             parameter_set: str = PARAMETER_SET) -> RunTable:
    """Simulate ``ssp`` with ecos (through ecospy's library, double precision), recording
    ``variables`` at every communication point including t0."""
    require_libtbb()
    from ecospy import EcosSimulation

    guard_pythonfmu_exit()
    n = n_steps(step_size, stop_time)
    names = [f"{c}::{v}" for c, v in variables]
    data = np.empty((n + 1, len(variables)))
    sim = EcosSimulation(step_size=step_size, ssp_path=str(ssp))
    try:
        sim.init(parameter_set=parameter_set)
        data[0] = [sim.get_real(name) for name in names]
        for k in range(1, n + 1):
            sim.step()
            data[k] = [sim.get_real(name) for name in names]
        sim.terminate()
    finally:
        sim.free()
    return _table(step_size, variables, data)


def ecos_executable() -> Path:
    """The ``ecos`` command-line tool shipped in ecospy (found without loading ecospy's library)."""
    spec = importlib.util.find_spec("ecospy")
    if spec is None or not spec.submodule_search_locations:
        raise RuntimeError("ecospy is not installed (python -m pip install '.[test]')")
    exe = Path(list(spec.submodule_search_locations)[0]) / "binaries" / ("ecos.exe" if os.name == "nt" else "ecos")
    if not exe.is_file():
        raise RuntimeError(f"ecospy ships no ecos executable at {exe}")
    if not os.access(exe, os.X_OK):  # pip installs ecospy's binaries without the executable bit
        try:
            exe.chmod(exe.stat().st_mode | stat.S_IXUSR | stat.S_IXGRP | stat.S_IXOTH)
        except OSError as exc:
            raise RuntimeError(f"{exe} is not executable and cannot be made so ({exc}): chmod +x it") from None
    return exe


def libpython() -> Path:
    """This interpreter's shared ``libpython3.X.so``, which C/C++ hosts of pythonfmu FMUs must preload."""
    libdir, name = sysconfig.get_config_var("LIBDIR"), sysconfig.get_config_var("LDLIBRARY")
    path = Path(libdir or "") / (name or "")
    if not name or (not name.endswith(".so") and ".so." not in name) or not path.is_file():
        raise RuntimeError(f"this Python ({sys.executable}) has no shared libpython (LIBDIR={libdir!r}, "
                           f"LDLIBRARY={name!r}); C/C++ hosts of pythonfmu FMUs need one (--enable-shared)")
    return path


def host_environment(base: dict | None = None) -> dict[str, str]:
    """Environment for a C/C++ host (ecos) of our pythonfmu FMUs.

    * ``LD_PRELOAD``: this interpreter's libpython (the FMU binaries do not link it);
    * ``PATH``: this interpreter's folder first: the embedded Python takes its
      prefix, hence its standard library and site-packages (the packages of the
      FMUs' ``requirements.txt``), from the first ``python3`` on PATH;
    * ``LD_LIBRARY_PATH``: ``<sys.prefix>/lib`` first, where the PyPI package
      ``tbb`` puts the TBB runtime ecos needs.

    Nothing else: the FMUs bundle their own code and guard the process exit themselves.
    """
    env = dict(os.environ if base is None else base)
    preload = [str(libpython())] + [p for p in env.get("LD_PRELOAD", "").split() if p]
    env["LD_PRELOAD"] = " ".join(dict.fromkeys(preload))
    env["PATH"] = os.pathsep.join([str(Path(sys.executable).parent)] + [p for p in env.get("PATH", "").split(os.pathsep) if p])
    env["LD_LIBRARY_PATH"] = os.pathsep.join(
        [str(pip_tbb_dir())] + [p for p in env.get("LD_LIBRARY_PATH", "").split(os.pathsep) if p])
    return env


def ecos_cli_command(ssp: Path, step_size: float, stop_time: float,
                     parameter_set: str = PARAMETER_SET) -> list[str]:
    """``ecos simulate --path X.ssp --stepSize H --stopTime T --parameterSet NAME``."""
    return [str(ecos_executable()), "simulate", "--path", str(Path(ssp).resolve()), "--stepSize", repr(step_size),
            "--stopTime", repr(float(stop_time)), "--parameterSet", parameter_set]


def read_ecos_csv(path: Path, variables: Sequence[tuple[str, str]] | None = None) -> RunTable:
    """Read the CSV the ``ecos`` tool writes: header ``iterations, time, <comp>::<var>[TYPE], ...``,
    values with 6 decimals.  Columns become ``<comp>.<var>``; ``variables`` selects some."""
    with open(path, newline="", encoding="utf-8") as f:
        rows = list(csv.reader(f, skipinitialspace=True))
    if len(rows) < 2 or [h.strip() for h in rows[0][:2]] != ["iterations", "time"]:
        raise ValueError(f"{path}: not an ecos CSV (header {rows[0][:3] if rows else None})")
    names = {}
    for k, head in enumerate(rows[0][2:], start=2):
        head = head.strip()
        base = head.rsplit("[", 1)[0] if head.endswith("]") else head
        comp, _, var = base.partition("::")
        names[(comp, var)] = k
    wanted = list(variables) if variables is not None else list(names)
    missing = [f"{c}::{v}" for c, v in wanted if (c, v) not in names]
    if missing:
        raise ValueError(f"{path}: no column for {', '.join(missing[:5])}")
    body = [r for r in rows[1:] if r]
    time = np.array([float(r[1]) for r in body])
    data = np.array([[float(r[names[key]]) for key in wanted] for r in body]).reshape(len(body), len(wanted))
    return RunTable(time, tuple(f"{c}.{v}" for c, v in wanted), data)


def run_ecos_cli(ssp: Path, variables: Sequence[tuple[str, str]], step_size: float, stop_time: float,
                 work_dir: Path, parameter_set: str = PARAMETER_SET, timeout: float | None = 600) -> RunTable:
    """Run the ``ecos`` command-line tool on ``ssp`` in ``work_dir`` and read its CSV
    (``<work_dir>/<ssp stem>.csv``, 6 decimals).  Its log goes to ``<work_dir>/ecos.log``."""
    require_libtbb()
    n_steps(step_size, stop_time)
    work_dir = Path(work_dir)
    work_dir.mkdir(parents=True, exist_ok=True)
    out = work_dir / f"{Path(ssp).stem}.csv"
    out.unlink(missing_ok=True)
    cmd = ecos_cli_command(ssp, step_size, stop_time, parameter_set)
    log = work_dir / "ecos.log"
    with open(log, "w", encoding="utf-8") as f:
        proc = subprocess.run(cmd, cwd=work_dir, env=host_environment(), stdout=f, stderr=subprocess.STDOUT,
                              timeout=timeout)
    tail = log.read_text(encoding="utf-8", errors="replace").strip().splitlines()[-5:]
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} exited with status {proc.returncode}: " + " | ".join(tail))
    if not out.is_file():
        raise RuntimeError(f"{' '.join(cmd)} wrote no {out.name}: " + " | ".join(tail))
    return read_ecos_csv(out, variables)
