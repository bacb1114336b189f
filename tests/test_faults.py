"""Faults during a run (docs/robustness.md, "Faults during a run").

A controller that raises mid-run, a solver that fails at every sample, and a
``formation run`` process killed with SIGKILL: afterwards ``trajectories.csv``
reads back (every complete row; a row cut by the kill is dropped by
:meth:`RunTable.from_csv`), and ``metrics.json`` says the run did not complete
and why.  (tests/test_end_to_end.py checks the raising controller through
``run_scenario``; here it goes through the command line.)
"""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from unittest import mock

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pythonfmu.builder import FmuBuilder

from fmus.build import MODEL_OPTIONS, REPO_ROOT
from orchestrator import cli
from orchestrator.results.metrics import RunTable, summary_lines
from orchestrator.cosim.recorder import CsvRecorder
from orchestrator.pipeline import IN_PROGRESS
from orchestrator.scenario import BUILTIN_DIR

TESTS = Path(__file__).resolve().parent
H = 0.05


def build_fault_fmu(script: str, dest: Path) -> Path:
    return Path(FmuBuilder.build_FMU(TESTS / "fault_fmus" / script, dest=dest,
                                     project_files=[REPO_ROOT / "wmr", REPO_ROOT / "controllers", REPO_ROOT / "fmus"],
                                     **MODEL_OPTIONS))


def run_with(fmus: dict, argv: list[str], capsys) -> tuple[int, str]:
    """``formation run --quiet`` in-process with ``fmus`` instead of the built FMUs."""
    with mock.patch.object(cli, "build", return_value=fmus):
        code = cli.main(["run", "--quiet", *argv])
    return code, capsys.readouterr().err


def metrics_of(out: Path) -> dict:
    return json.loads((out / "metrics.json").read_text(encoding="utf-8"))


# --------------------------------------------------------------------------- a controller raising mid-run
@pytest.mark.integration
def test_a_controller_raising_mid_run_fails_the_run_on_one_line(built_fmus, tmp_path, capsys):
    fmus = dict(built_fmus, FeedbackLinearization=build_fault_fmu("faulty_controller_fmu.py", tmp_path / "fmus"))
    out = tmp_path / "out"
    code, err = run_with(fmus, ["--out", str(out), "--stop-time", "3"], capsys)
    lines = err.strip().splitlines()
    assert code == 1 and len(lines) == 1 and "Traceback" not in err, err
    assert lines[0].startswith("formation: run failed: component 'robot1_controller' failed at t=1.0: "
                               "fmi2DoStep returned DISCARD")
    assert "RuntimeError: injected controller fault [traceback in the full log]" in lines[0]
    m = metrics_of(out)
    assert m["completed"] is False and m["error"] in lines[0]
    assert any("Traceback (most recent call last)" in msg and "injected controller fault" in msg
               for msg in m["error_log"])  # the whole log is kept in metrics.json
    table = RunTable.from_csv(out / "trajectories.csv")
    np.testing.assert_allclose(table.time, H * np.arange(21), atol=1e-9)  # t = 0 .. 1.0


# --------------------------------------------------------------------------- a solver failing at every sample
@pytest.mark.integration
def test_a_solver_failing_at_every_sample_stops_the_run(built_fmus, tmp_path, capsys):
    fmus = dict(built_fmus, FeedbackLinearization=build_fault_fmu("failing_solver_fmu.py", tmp_path / "fmus"))
    f = tmp_path / "patient.toml"
    f.write_text((BUILTIN_DIR / "paper.toml").read_text().replace("[simulation]\n",
                                                                   "[simulation]\nmax_fallback_time = 0.5\n", 1))
    out = tmp_path / "out"
    code, err = run_with(fmus, ["--scenario", str(f), "--out", str(out), "--stop-time", "5"], capsys)
    lines = err.strip().splitlines()
    assert code == 1 and len(lines) == 1 and "Traceback" not in err, err
    # status 2 from the step at t = 1 s on, seen at t = 1.05 s; the 11th such point is one too many
    assert lines[0] == ("formation: run failed: run stopped at t=1.55 s by a sanity guard: the solver of "
                        "'robot1_controller' kept failing (status 2, fallback) for longer than "
                        "simulation.max_fallback_time = 0.5 s: robot1_controller.status = 2 at all of the last 11 "
                        "communication points (t=1.05 s to 1.55 s; at most 10 allowed)")
    m = metrics_of(out)
    assert m["completed"] is False and m["error"] == lines[0].removeprefix("formation: run failed: ")
    assert m["solver_failures"] == 3 * 10  # every controller, every recorded failing sample
    table = RunTable.from_csv(out / "trajectories.csv")
    assert table.time[-1] == pytest.approx(1.5)
    assert (table.column("robot1_controller.status")[-10:] == 2).all()


def test_the_streak_limit_follows_the_scenario(tmp_path):
    from orchestrator.pipeline import guards_for
    from orchestrator.scenario import load_scenario

    s = load_scenario("paper")
    assert {g.max_steps for g in guards_for(s) if g.variable == "status"} == {20}  # 1 s at 0.05 s


# --------------------------------------------------------------------------- SIGKILL mid-run
def _complete_rows(path: Path) -> int:
    try:
        return len(RunTable.from_csv(path))
    except (OSError, ValueError):
        return 0


@pytest.mark.slow
@pytest.mark.integration
def test_a_run_killed_with_sigkill_leaves_readable_results(fmu_dir, tmp_path):
    out = tmp_path / "out"
    proc = subprocess.Popen([sys.executable, "-m", "orchestrator.cli", "run", "--quiet", "--out", str(out),
                             "--fmu-dir", str(fmu_dir), "--stop-time", "60"], cwd=tmp_path,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            env={**os.environ, "PYTHONPATH": str(REPO_ROOT)})
    try:
        deadline = time.monotonic() + 120
        while _complete_rows(out / "trajectories.csv") < 61:  # 3 s simulated, 3 flushes
            assert proc.poll() is None, proc.stderr.read().decode()
            assert time.monotonic() < deadline, "the run did not get to t = 3 s"
            time.sleep(0.02)
        running = metrics_of(out)  # written when the run started
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == -signal.SIGKILL
    m = metrics_of(out)
    assert m == running
    assert m["completed"] is False and m["error"].startswith(IN_PROGRESS + " (started ")
    assert f"process {proc.pid}" in m["error"]
    assert any("FAILED: " + IN_PROGRESS in line for line in summary_lines(m))  # what tools show
    table = RunTable.from_csv(out / "trajectories.csv")
    assert len(table) >= 61 and np.isfinite(table.data).all()
    np.testing.assert_allclose(table.time, H * np.arange(len(table)), atol=1e-9)
    assert not (out / "trajectory.png").exists()


def test_the_in_progress_metrics_have_every_key_of_a_finished_run(tmp_path):
    """Readers of metrics.json find the same keys in a killed run's file (values None)."""
    from orchestrator.results.metrics import compute_metrics
    from orchestrator.pipeline import RunFolder, new_run_record
    from orchestrator.scenario import load_scenario

    s = load_scenario("paper")
    with RunFolder(tmp_path, str(tmp_path), new_run_record()) as folder:
        folder.write_started(s, 71.4)
    stub = metrics_of(tmp_path)
    rows = 3
    columns = [f"{r}.{v}" for r in ("robot1", "robot2", "robot3") for v in ("x", "y", "phi", "wR", "wL")]
    columns += [f"{r}_controller.{v}" for r in ("robot1", "robot2", "robot3")
                for v in ("tauR", "tauL", "status", "solve_time")]
    columns += ["planner.vc_x", "planner.vc_y"] + [f"planner.r{i}_ref_{v}[1]" for i in (1, 2, 3) for v in ("x", "y", "phi")]
    table = RunTable(time=np.arange(rows) * H, columns=tuple(columns), data=np.zeros((rows, len(columns))))
    full = compute_metrics(table, s, wall_time_s=1.0, stop_time=71.4)
    assert set(stub) == set(full) | {"error_log", "warnings", "run", "trajectories"}  # what the pipeline adds
    assert set(stub["robots"]) == set(full["robots"])


# --------------------------------------------------------------------------- a CSV cut anywhere
def _csv_text(tmp_path: Path) -> tuple[str, np.ndarray]:
    rows = np.column_stack([np.arange(12) * H, np.sin(np.arange(12)) * 1e3, np.arange(12) ** 3 / 7.0])
    path = tmp_path / "full.csv"
    recorder = CsvRecorder(path)
    recorder.open(["time", "a.x", "b.y"])
    for row in rows:
        recorder.append(row[0], row[1:])
    recorder.close()
    return path.read_text(), rows


@settings(derandomize=True, database=None, deadline=None, max_examples=60,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.data())
def test_a_csv_cut_anywhere_reads_back_its_complete_rows(tmp_path, data):
    """What a kill during a write leaves: the file cut at any byte.  Every complete line
    (ending in a newline) reads back exactly; the cut one is dropped."""
    text, rows = _csv_text(tmp_path)
    header = text.index("\n") + 1
    cut = data.draw(st.integers(header, len(text)))
    path = tmp_path / "cut.csv"
    path.write_text(text[:cut])
    table = RunTable.from_csv(path)
    complete = text[:cut].count("\n") - 1
    assert table.columns == ("a.x", "b.y")
    np.testing.assert_array_equal(np.column_stack([table.time, table.data]), rows[:complete])


def test_a_csv_cut_inside_its_header_is_refused_on_one_line(tmp_path):
    text, _ = _csv_text(tmp_path)
    path = tmp_path / "cut.csv"
    path.write_text(text[:5])
    with pytest.raises(ValueError, match="expected a complete header line") as info:
        RunTable.from_csv(path)
    assert "\n" not in str(info.value)
