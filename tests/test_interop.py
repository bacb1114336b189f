"""Cross-master agreement: the paper scenario exported as SSP runs in DNV's libcosim (libcosimpy)
and in ecos (ecospy's library and its ``ecos`` command-line tool) as in our Jacobi master.

Stop time 14 s (280 steps of 0.05 s) instead of the full 52.8 s: it covers the start-up
transient (robots converging from off-slot poses, torques at their limits) and the torque
disturbance on robot1 (10-12 s) with 2 s of recovery, and keeps this file at about a minute on
the 2-core machine; full runs of all four controllers in two masters would take over 3 minutes.

Compared: x, y, phi, wR, wL of robot1..3 at every communication point (libcosim has no values
before its first step, so from t = 0.05 s).  In-process masters must agree to 1e-9 (max abs);
the ecos tool writes its CSV with 6 decimals, so it is compared at 1e-5.

libcosimpy, ecospy and tbb (ecos's TBB runtime) come with the test extra: without the TBB
runtime the ecos tests fail with a message naming the library.
"""
from __future__ import annotations

import numpy as np
import pytest

from orchestrator.cosim import interop
from orchestrator.cosim.master import Master
from orchestrator.results.metrics import RunTable
from orchestrator.cosim.recorder import MemoryRecorder
from orchestrator.scenario import load_scenario
from orchestrator.cosim.ssp import write_scenario_ssp
from orchestrator.cosim.system import build_system

STOP = 14.0
STEP = 0.05
SIGNALS = ("x", "y", "phi", "wR", "wL")
CONTROLLERS = ("fl", "mpc", "laguerre", "nmpc")
IN_PROCESS_TOL = 1e-9
CSV_TOL = 1e-5  # the ecos tool prints 6 decimals

@pytest.fixture(scope="module")
def paper(built_fmus, tmp_path_factory):
    """kind -> (SSP path, variables, our master's RunTable), built and run once per kind."""
    cache = {}
    root = tmp_path_factory.mktemp("interop")

    def get(kind: str):
        if kind not in cache:
            s = load_scenario("paper").with_overrides(controller_kind=kind)
            ssp = write_scenario_ssp(root / f"paper_{kind}.ssp", s, built_fmus, STOP)
            system = build_system(s, built_fmus)
            rec = MemoryRecorder()
            Master(system.components, system.connections, STEP, STOP, record=system.record).run(rec)
            variables = [(r.name, v) for r in s.robots for v in SIGNALS]
            cache[kind] = (ssp, variables, RunTable.from_recorder(rec))
        return cache[kind]

    return get


def max_abs_difference(ours: RunTable, theirs: RunTable, first_row: int = 0,
                       rows: int = int(round(STOP / STEP)) + 1) -> tuple[float, str]:
    """Largest |ours - theirs| over the compared columns and rows ``first_row..rows-1`` (rows
    are the communication points t_k = k * STEP), and the column where it is."""
    assert len(ours) == int(round(STOP / STEP)) + 1 and len(theirs) == rows
    np.testing.assert_allclose(theirs.time, ours.time[:rows], atol=1e-9)
    worst, where = 0.0, ""
    for name in theirs.columns:
        d = np.abs(theirs.column(name)[first_row:] - ours.column(name)[first_row:rows])
        assert np.all(np.isfinite(d)), f"{name}: non-finite values"
        if d.max() >= worst:
            worst, where = float(d.max()), name
    return worst, where


@pytest.mark.slow
@pytest.mark.integration
@pytest.mark.parametrize("kind", CONTROLLERS)
def test_libcosim_matches_our_master(paper, kind):
    ssp, variables, ours = paper(kind)
    theirs = interop.run_libcosim(ssp, variables, STEP, STOP)
    worst, where = max_abs_difference(ours, theirs, first_row=1)
    print(f"libcosim {kind}: max abs difference {worst:.3g} ({where})")
    assert worst <= IN_PROCESS_TOL, f"{where} differs by {worst:.3g}"


@pytest.mark.slow
@pytest.mark.integration
@pytest.mark.parametrize("kind", ["nmpc"])
def test_ecos_matches_our_master(paper, kind):
    ssp, variables, ours = paper(kind)
    theirs = interop.run_ecos(ssp, variables, STEP, STOP)
    worst, where = max_abs_difference(ours, theirs)
    print(f"ecos (library) {kind}: max abs difference {worst:.3g} ({where})")
    assert worst <= IN_PROCESS_TOL, f"{where} differs by {worst:.3g}"


@pytest.mark.slow
@pytest.mark.integration
def test_ecos_command_line_tool_matches_our_master(paper, tmp_path):
    """``ecos simulate --path X.ssp --stepSize 0.05 --stopTime 14 --parameterSet initial``, a C++
    host: libpython preloaded, our interpreter first on PATH (interop.host_environment).

    The tool adds up the step (0.05 * 280 summed is 14.000000000000064 > 14), so for 14 s its
    CSV ends at t = 13.95 s; for the paper's 52.8 s (1056 steps summed: 52.79999999999914) it ends at the stop time."""
    ssp, variables, ours = paper("fl")
    theirs = interop.run_ecos_cli(ssp, variables, STEP, STOP, tmp_path)
    n = int(round(STOP / STEP))
    assert len(theirs) in (n, n + 1)
    worst, where = max_abs_difference(ours, theirs, rows=len(theirs))
    print(f"ecos (command line, 6 decimals) fl: max abs difference {worst:.3g} ({where})")
    assert worst <= CSV_TOL, f"{where} differs by {worst:.3g}"


def test_the_test_extra_brings_the_tbb_runtime():
    """A machine with only Python and pip gets ecos's TBB runtime from the PyPI package tbb."""
    assert (interop.pip_tbb_dir() / interop.TBB_LIBRARY).is_file()


def test_missing_libtbb_fails_naming_the_library(monkeypatch, tmp_path):
    monkeypatch.setattr(interop, "TBB_LIBRARY", "libtbb-not-installed.so.12")
    for call in (lambda: interop.run_ecos(tmp_path / "x.ssp", [], STEP, 1.0),
                 lambda: interop.run_ecos_cli(tmp_path / "x.ssp", [], STEP, 1.0, tmp_path)):
        with pytest.raises(RuntimeError, match=r"libtbb-not-installed\.so\.12.*pip install tbb.*apt-get install -y libtbb12"):
            call()


def test_host_environment_preloads_libpython_and_puts_this_python_first():
    env = interop.host_environment({"PATH": "/usr/bin", "LD_PRELOAD": "/x/libfoo.so"})
    assert env["LD_PRELOAD"].split() == [str(interop.libpython()), "/x/libfoo.so"]
    assert interop.libpython().is_file() and interop.libpython().name.startswith("libpython3")
    first = env["PATH"].split(":")[0]
    import sys
    from pathlib import Path
    assert first == str(Path(sys.executable).parent)
    assert "GLIBC_TUNABLES" not in env  # the FMUs guard the exit themselves
