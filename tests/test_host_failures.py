"""An FMU in a host that lacks what it needs says so in one line and does not crash the host
(fmus/host.py): on stderr and through the FMI logger (also with loggingOn off), naming the
missing package and the FMU; fmi2Instantiate succeeds, every fmi2DoStep returns fmi2Fatal.

A host without DAQP is made in two equivalent ways: ``sys.modules['daqp'] = None`` in a
Python host (``import daqp`` then raises ModuleNotFoundError naming it), and, for command-line
hosts, a folder first on PYTHONPATH whose ``daqp`` raises that same error.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
from pythonfmu.builder import FmuBuilder

from fmus import host
from fmus.build import MODEL_OPTIONS, REPO_ROOT
from orchestrator import cli
from orchestrator.cosim import interop

pytestmark = pytest.mark.integration

TESTS = Path(__file__).resolve().parent
LINE = "NonlinearMPC.fmu needs the Python package 'daqp' (pip install daqp), which the host's Python"


def _clean_env(**extra) -> dict:
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "GLIBC_TUNABLES")}
    env.update(extra)
    return env


@pytest.fixture(scope="module")
def no_daqp(tmp_path_factory) -> Path:
    """A folder whose ``daqp`` package raises ModuleNotFoundError('No module named daqp')."""
    folder = tmp_path_factory.mktemp("no_daqp")
    (folder / "daqp").mkdir()
    (folder / "daqp" / "__init__.py").write_text(
        'raise ModuleNotFoundError("No module named \'daqp\'", name="daqp")\n')
    return folder


def _python(script: str, cwd: Path, **env) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", textwrap.dedent(script)], cwd=cwd, env=_clean_env(**env),
                          capture_output=True, text=True, timeout=300)


def test_fmpy_simulate_fmu_gets_the_line_and_a_fatal_status(built_fmus, tmp_path):
    script = f"""
        import json, sys
        sys.modules["daqp"] = None
        from fmpy import simulate_fmu
        from fmpy.fmi1 import FMICallException
        messages = []
        log = lambda env, name, status, category, message: messages.append([status, message.decode()])
        try:
            simulate_fmu({str(built_fmus["NonlinearMPC"])!r}, stop_time=1.0, logger=log)  # debug logging off
            status = None
        except FMICallException as exc:
            status = exc.status
        print(json.dumps({{"status": status, "messages": messages}}))
    """
    done = _python(script, tmp_path)
    out = json.loads(done.stdout.strip().splitlines()[-1])
    assert out["status"] == 4  # fmi2Fatal from fmi2DoStep, not "Failed to instantiate model"
    assert [status for status, _ in out["messages"]] == [3]  # fmi2Error, once
    assert out["messages"][0][1].startswith(LINE)
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(LINE), done.stderr


def test_the_fmpy_command_line_prints_the_line(built_fmus, tmp_path, no_daqp):
    fmpy = Path(sys.executable).parent / "fmpy"
    done = subprocess.run([sys.executable, str(fmpy), "simulate", str(built_fmus["NonlinearMPC"]), "--stop-time", "1"],
                          cwd=tmp_path, env=_clean_env(PYTHONPATH=str(no_daqp)), capture_output=True, text=True,
                          timeout=300)
    assert done.returncode == 1  # fmpy's own error exit, not a crash
    assert done.stderr.startswith(LINE)
    assert "Failed to instantiate" not in done.stderr and "fmi2DoStep failed with status 4" in done.stderr


def test_many_fatal_steps_and_frees_do_not_crash(built_fmus, tmp_path):
    script = f"""
        import sys
        sys.modules["daqp"] = None
        from fmpy import extract, read_model_description
        from fmpy.fmi1 import FMICallException
        from fmpy.fmi2 import FMU2Slave
        path = {str(built_fmus["NonlinearMPC"])!r}
        md, folder = read_model_description(path), extract(path)
        vr = [v.valueReference for v in md.modelVariables if v.name == "tauR"]
        fatal = 0
        for k in range(20):
            fmu = FMU2Slave(guid=md.guid, unzipDirectory=folder, modelIdentifier="NonlinearMPC", instanceName=f"i{{k}}")
            fmu.instantiate()
            fmu.setupExperiment(startTime=0.0)
            fmu.enterInitializationMode()
            fmu.exitInitializationMode()
            for n in range(50):
                try:
                    fmu.doStep(currentCommunicationPoint=n * 0.05, communicationStepSize=0.05)
                except FMICallException as exc:
                    fatal += exc.status == 4
            assert fmu.getReal(vr)[0] != fmu.getReal(vr)[0]  # NaN: no stale value
            fmu.terminate()
            fmu.freeInstance()
        print(fatal)
    """
    done = _python(script, tmp_path)
    assert done.returncode == 0, done.stderr[-2000:]
    *logged, fatal = done.stdout.strip().splitlines()
    assert fatal == "1000"
    assert len(logged) == 20 and all(line.startswith(f"[ERROR] {LINE}") for line in logged)  # once per instance
    assert done.stderr.count("needs the Python package 'daqp'") == 1  # stderr once per FMU build and process


@pytest.mark.slow
def test_the_ecos_command_line_prints_the_line_and_does_not_crash(built_fmus, fmu_dir, tmp_path, no_daqp):
    """ecos ignores FMI statuses: the line and a clean exit are what its user gets."""
    ssp = tmp_path / "nmpc.ssp"
    assert cli.main(["system", "--quiet", "--controller", "nmpc", "--stop-time", "1", "--fmu-dir", str(fmu_dir),
                     "--out", str(ssp)]) == 0
    interop.require_libtbb()
    env = interop.host_environment(_clean_env(PYTHONPATH=str(no_daqp)))
    done = subprocess.run(interop.ecos_cli_command(ssp, 0.05, 1.0), cwd=tmp_path, env=env, capture_output=True,
                          text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]  # was: 139, no text
    assert [line for line in done.stderr.splitlines() if "needs the Python package" in line] == [
        line for line in done.stderr.splitlines() if line.startswith(LINE)] != []


def test_a_set_up_failure_in_init_is_one_line_too(tmp_path):
    fmu = Path(FmuBuilder.build_FMU(TESTS / "fault_fmus" / "unstartable_robot_fmu.py", dest=tmp_path / "fmus",
                                    project_files=[REPO_ROOT / p for p in ("wmr", "controllers", "fmus")],
                                    **MODEL_OPTIONS))
    script = f"""
        from fmpy import simulate_fmu
        from fmpy.fmi1 import FMICallException
        try:
            simulate_fmu({str(fmu)!r}, stop_time=0.5)
        except FMICallException as exc:
            print(exc.status)
    """
    done = _python(script, tmp_path, CALIBRATION_FILE=str(tmp_path / "calibration.json"))
    assert done.stdout.strip().splitlines()[-1] == "4"
    first = done.stderr.splitlines()[0]
    assert first.startswith("UnstartableRobot.fmu could not start in the host's Python") and \
        first.endswith("FileNotFoundError: [Errno 2] No such file or directory: "
                       f"'{tmp_path / 'calibration.json'}'"), done.stderr


def test_the_message_for_too_old_a_python_and_for_several_missing_packages(monkeypatch):
    monkeypatch.setitem(host._fmu, "modules", {"daqp": "daqp", "sklearn": "scikit-learn"})
    several = host.explain("X", host.MissingPackages(["daqp", "sklearn"]))
    assert several.startswith("X.fmu needs the Python packages 'daqp', 'scikit-learn' (pip install daqp "
                              "scikit-learn), which the host's Python")
    monkeypatch.setattr(sys, "version_info", (3, 8, 18, "final", 0))
    assert host.explain("X", SyntaxError("bad")).startswith("X.fmu needs Python >= 3.10; the host runs Python")


def test_the_builder_still_fails_loudly():
    """Only pythonfmu's C side (which passes ``logger``) gets a stand-in; the builder gets the error."""
    stand_in = host.unavailable_slave(ImportError("no", name="numpy"), "Robot")
    with pytest.raises(RuntimeError, match="Robot.fmu needs the Python module 'numpy'"):
        stand_in(instance_name="dummyInstance", resources=".")
