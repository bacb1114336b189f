"""Progress output: periodic complete lines (no carriage return) when stderr is not a terminal."""
import io
import os
import subprocess
import sys
from pathlib import Path

import pytest

from orchestrator import progress
from orchestrator.progress import LineProgress, progress_bar

ROOT = Path(__file__).resolve().parents[1]


def test_line_progress_prints_whole_lines_with_counts_that_agree():
    out = io.StringIO()
    bar = LineProgress(4, unit="run", desc="sweep", interval=0.0, file=out)
    done = 0
    for ok in (True, True, False, True):
        done += 1
        bar.set_postfix_str(f"ok={done} failed=0")  # the sweep's order: counts, then update
        bar.update()
    bar.close()
    bar.close()  # once only
    lines = out.getvalue().splitlines()
    assert "\r" not in out.getvalue()
    assert lines[0].startswith("sweep: 1/4 runs (25 %)") and "about" in lines[0] and "ok=1" in lines[0]
    assert lines[-1].startswith("sweep: 4/4 runs (100 %)") and "ok=4" in lines[-1]
    assert len(lines) == 4  # three periodic lines before the end, and the final one
    for line in lines:  # ok never exceeds the runs done
        n = int(line.split(": ")[1].split("/")[0])
        assert int(line.split("ok=")[1].split()[0]) <= n


def test_line_progress_is_quiet_between_intervals_and_when_disabled():
    out = io.StringIO()
    bar = LineProgress(100, unit="step", desc="simulating", interval=3600.0, file=out)
    for _ in range(100):
        bar.update()
    bar.close()
    assert out.getvalue().count("\n") == 1 and "100/100 steps" in out.getvalue()
    silent = io.StringIO()
    quiet = LineProgress(3, unit="run", desc="x", disable=True, interval=0.0, file=silent)
    quiet.update(3)
    quiet.write("a line")
    quiet.close()
    assert silent.getvalue() == ""


def test_progress_bar_is_a_line_progress_without_a_terminal(monkeypatch):
    monkeypatch.setattr(sys, "stderr", io.StringIO())
    assert isinstance(progress_bar(3, unit="run", desc="study"), LineProgress)
    assert not progress.is_terminal(io.StringIO())


@pytest.mark.slow
@pytest.mark.integration
def test_a_run_logged_to_a_file_has_no_carriage_return(tmp_path, fmu_dir):
    log = tmp_path / "log.txt"
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    with open(log, "w") as f:
        code = subprocess.call([sys.executable, "-m", "orchestrator", "run", "--stop-time", "1", "--out",
                                str(tmp_path / "out"), "--fmu-dir", str(fmu_dir)], stdout=f, stderr=subprocess.STDOUT,
                               env=env)
    text = log.read_text()
    assert code == 0, text
    assert "\r" not in text
    assert "simulating: 20/20 steps (100 %)" in text and "controller:" in text
