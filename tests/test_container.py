"""The whole formation as one FMU (orchestrator/cosim/container.py, ``formation system --out X.fmu``):
a tool that imports one FMU runs the complete system, as ``formation run --system`` does."""
from __future__ import annotations

import csv
import os
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest
from fmpy import read_model_description
from fmpy.validation import validate_fmu

from orchestrator import cli
from orchestrator.cosim.ssp import read_ssp, recorded_outputs
from orchestrator.results.metrics import RunTable

pytestmark = pytest.mark.integration

STOP = "14"


@pytest.fixture(scope="module")
def paper(fmu_dir, tmp_path_factory) -> tuple[Path, Path]:
    """The paper scenario (fl) for 14 s as an SSP and as a container FMU, both from ``formation system``."""
    root = tmp_path_factory.mktemp("container")
    for suffix in ("ssp", "fmu"):
        assert cli.main(["system", "--quiet", "--stop-time", STOP, "--fmu-dir", str(fmu_dir),
                         "--out", str(root / f"paper.{suffix}")]) == 0
    return root / "paper.ssp", root / "paper.fmu"


def _read_fmpy_csv(path: Path) -> dict[str, np.ndarray]:
    """fmpy's CSV (Booleans written as True/False), column name -> values."""
    with open(path, newline="", encoding="utf-8") as f:
        rows = list(csv.reader(f))
    number = {"True": 1.0, "False": 0.0}
    data = np.array([[number.get(v, None) if v in number else float(v) for v in row] for row in rows[1:]])
    return {name: data[:, k] for k, name in enumerate(rows[0])}


@pytest.mark.slow
def test_the_container_is_valid_and_describes_the_system(paper):
    ssp, fmu = paper
    assert validate_fmu(str(fmu)) == []
    md = read_model_description(str(fmu))
    system = read_ssp(ssp)
    experiment = md.defaultExperiment
    assert tuple(map(float, (experiment.startTime, experiment.stopTime, experiment.stepSize))) == (
        0.0, float(STOP), system.step_size)
    outputs = [v.name for v in md.modelVariables if v.causality == "output"]
    assert sorted(outputs) == sorted(f"{c}.{v}" for c, v in recorded_outputs(system))
    assert len(set(v.name for v in md.modelVariables)) == len(md.modelVariables)
    assert "Host: a Python >= 3.10 interpreter" in md.description and "numpy>=" in md.description
    with zipfile.ZipFile(fmu) as zf:
        names = set(zf.namelist())
        assert {"resources/requirements.txt", "documentation/index.html"} <= names
        assert sum(n.endswith(".fmu/modelDescription.xml") or n.endswith("/modelDescription.xml") for n in names) >= 7


@pytest.mark.slow
def test_fmpy_simulate_of_the_container_equals_run_system(paper, tmp_path):
    """``fmpy simulate paper.fmu`` with no option (the DefaultExperiment) against our master
    on the SSP: every recorded signal but the wall-clock solve times, at every point, to 1e-12."""
    ssp, fmu = paper
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "GLIBC_TUNABLES")}
    fmpy = Path(sys.executable).parent / "fmpy"
    done = subprocess.run([sys.executable, str(fmpy), "simulate", str(fmu), "--output-file", "paper.csv"],
                          cwd=tmp_path, env=env, capture_output=True, text=True, timeout=900)
    assert done.returncode == 0, done.stderr[-2000:]  # and no crash at exit
    theirs = _read_fmpy_csv(tmp_path / "paper.csv")
    assert cli.main(["run", "--system", str(ssp), "--out", str(tmp_path / "ours"), "--quiet"]) == 0
    ours = RunTable.from_csv(tmp_path / "ours" / "trajectories.csv")
    compared = [c for c in ours.columns if not c.endswith(".solve_time")]
    assert len(ours) == len(theirs["time"]) == int(STOP) * 20 + 1 and len(compared) >= 70
    np.testing.assert_array_equal(theirs["time"], ours.time)
    worst = max(float(np.abs(theirs[c] - ours.column(c)).max()) for c in compared)
    assert worst <= 1e-12, worst


def test_system_refuses_an_unknown_suffix(tmp_path, capsys, fmu_dir):
    out = tmp_path / "paper.zip"
    assert cli.main(["system", "--quiet", "--fmu-dir", str(fmu_dir), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"formation system: --out {out}: expected a file name ending in .ssp (an SSP archive) or .fmu "
                   "(a co-simulation container FMU of the whole system)"]
    assert not out.exists()


def test_a_missing_toolbox_is_one_line_naming_it(tmp_path, capsys, fmu_dir, monkeypatch):
    monkeypatch.setitem(sys.modules, "fmu_manipulation_toolbox.container", None)
    out = tmp_path / "paper.fmu"
    assert cli.main(["system", "--quiet", "--stop-time", "1", "--fmu-dir", str(fmu_dir), "--out", str(out)]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "needs the package fmu-manipulation-toolbox (python -m pip install " in err[0], err
    assert not out.exists()
