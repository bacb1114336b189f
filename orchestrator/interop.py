"""Run an SSP archive in other FMI masters: DNV's libcosim (libcosimpy) and ecos (ecospy).

Both are optional (``pip install '.[interop]'``, and ecos needs Debian's
``libtbb12``); they load the same pythonfmu FMUs in this process.  Results come
back as a :class:`orchestrator.metrics.RunTable` whose columns are named
``<component>.<variable>`` exactly as in the SSD, so that they compare by name
with ``trajectories.csv`` from our master.  Row k is the communication point
``t_k = k * step_size``; libcosim exposes no values before its first step, so
its row 0 is NaN.
"""
from __future__ import annotations

import tempfile
import zipfile
from pathlib import Path
from typing import Sequence

import numpy as np

from .metrics import RunTable
from .ssp import PARAMETER_SET


def n_steps(step_size: float, stop_time: float) -> int:
    """Whole number of communication steps from 0 to ``stop_time``."""
    n = int(round(stop_time / step_size))
    if n < 1 or abs(n * step_size - stop_time) > 1e-9 * max(1.0, stop_time):
        raise ValueError(f"stop_time {stop_time} s is not a whole number of steps of {step_size} s")
    return n


def _table(step_size: float, variables, data) -> RunTable:
    return RunTable(step_size * np.arange(len(data)), tuple(f"{c}.{v}" for c, v in variables), data)


def run_libcosim(ssp: Path, variables: Sequence[tuple[str, str]], step_size: float,
                 stop_time: float) -> RunTable:
    """Simulate ``ssp`` with libcosim's fixed-step (Jacobi) algorithm, recording ``variables``
    (Real outputs) at every communication point."""
    from libcosimpy.CosimExecution import CosimExecution
    from libcosimpy.CosimLogging import CosimLogLevel, log_output_level
    from libcosimpy.CosimObserver import CosimObserver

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
        for k in range(1, n + 1):
            ex.step()
            for comp, vrs in groups.items():
                data[k, columns[comp]] = observer.last_real_values(index[comp], vrs)
        ex.stop()
        del ex, observer
    return _table(step_size, variables, data)


def run_ecos(ssp: Path, variables: Sequence[tuple[str, str]], step_size: float, stop_time: float,
             parameter_set: str = PARAMETER_SET) -> RunTable:
    """Simulate ``ssp`` with ecos (through ecospy's library, double precision), recording
    ``variables`` at every communication point including t0."""
    from ecospy import EcosSimulation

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
