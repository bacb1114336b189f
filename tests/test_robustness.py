"""Nothing lost, nothing mixed (docs/robustness.md, "Output folders", "FMU folders", "Signals and
full disks", "Small things"): one owner per run folder, no file of another run beside a run's
files, FMUs checked against their digests, every user error exit 2 on one line in every
command, signals and full disks ending a run with its files saying why.

In-process tests here are quick; those that start ``formation`` processes and signal them are
marked ``slow``.  The soak test (many commands at once, killed at random) is in
tests/test_soak.py.
"""
from __future__ import annotations

import errno
import json
import os
import re
import resource
import shutil
import signal
import subprocess
import sys
import threading
import time
import zipfile
from pathlib import Path
from unittest import mock

import numpy as np
import pytest

from orchestrator import cli, signals
from orchestrator.cosim import build as build_module
from orchestrator.cosim.build import build, digest_path, file_sha256, integrity_problem
from orchestrator.cosim.master import ComponentSpec, Master
from orchestrator.cosim.recorder import CsvRecorder
from orchestrator.cosim.ssp import SCENARIO_RESOURCE, SSD_FILE
from orchestrator.outputs import (LOCK_FILE, TEMP_PREFIX, FolderLock, make_temp_dir, purge_stale_temp_dirs,
                                  remove_temp_dir)
from orchestrator.pipeline import IN_PROGRESS, RUN_FILES, RunFolder, new_run_record, run_scenario
from orchestrator.results.metrics import RunTable
from orchestrator.scenario import BUILTIN_DIR, ScenarioError, load_scenario
from orchestrator.studies.report.report import clear_outputs

REPO = Path(__file__).resolve().parent.parent
PAPER_TEXT = (BUILTIN_DIR / "paper.toml").read_text(encoding="utf-8")
H = 0.05


def env_for(tmp: Path | None = None) -> dict:
    """The environment of a ``formation`` subprocess: this checkout first, a private TMPDIR."""
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    if tmp is not None:
        env["TMPDIR"] = str(tmp)
    return env


def formation(*argv, **kwargs) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "orchestrator", *map(str, argv)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, **kwargs)


def one_line(err: str) -> str:
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err, err
    return lines[0]


def metrics_of(folder: Path) -> dict:
    return json.loads((folder / "metrics.json").read_text(encoding="utf-8"))


def flip_a_byte(fmu: Path, member_suffix: str = "_fmu.py", member_prefix: str = "") -> str:
    """Flip one byte in the middle of the compressed data of the FMU member whose name starts with
    ``member_prefix`` and ends in ``member_suffix`` (the zip directory stays readable: only the
    member's CRC tells); return the member's name."""
    with zipfile.ZipFile(fmu) as z:
        info = next(i for i in z.infolist() if i.filename.startswith(member_prefix)
                    and i.filename.endswith(member_suffix))
    data = bytearray(fmu.read_bytes())
    offset = info.header_offset + 30 + len(info.filename.encode()) + len(info.extra) + info.compress_size // 2
    data[offset] ^= 0xFF
    fmu.write_bytes(bytes(data))
    return info.filename


# =========================================================================== one run folder, one owner
@pytest.mark.integration
def test_a_second_command_into_a_locked_folder_is_refused_naming_the_holder(built_fmus, tmp_path, capsys):
    out = tmp_path / "out"
    out.mkdir()
    (out / "trajectories.csv").write_text("time\n0\n")
    with FolderLock(out, f"--out {out}", "formation run"), \
            mock.patch.object(cli, "build", return_value=built_fmus):
        code = cli.main(["run", "--quiet", "--stop-time", "1", "--out", str(out), "--fmu-dir", str(tmp_path / "f")])
    line = one_line(capsys.readouterr().err)
    assert code == 2
    assert line.startswith(f"formation: --out {out}: another formation command is writing into this folder "
                           f"(process {os.getpid()} on ")
    assert "formation run, since " in line
    assert (out / "trajectories.csv").read_text() == "time\n0\n"  # the holder's files are not touched


def _wait_until(condition, proc: subprocess.Popen, what: str, timeout: float = 180.0) -> None:
    """Poll ``condition()`` (an OSError, ValueError, KeyError or TypeError counts as not yet)
    while ``proc`` lives, every 20 ms, failing with ``what`` after ``timeout`` seconds."""
    deadline = time.monotonic() + timeout
    while True:
        try:
            if condition():
                return
        except (OSError, ValueError, KeyError, TypeError):
            pass
        assert proc.poll() is None, proc.communicate()
        assert time.monotonic() < deadline, what
        time.sleep(0.02)


def _wait_for_owner(out: Path, proc: subprocess.Popen) -> None:
    """Wait until ``out/metrics.json`` is the one ``proc`` wrote when its run started (it holds
    the folder's lock)."""
    _wait_until(lambda: metrics_of(out)["run"]["pid"] == proc.pid, proc, "the run did not start")


@pytest.mark.slow
@pytest.mark.integration
def test_two_runs_into_the_default_out_one_is_refused_and_a_killed_rerun_leaves_only_its_own_files(fmu_dir,
                                                                                                  tmp_path):
    """Case 1 of issue 14 as reported (two terminals in one folder, both with the default
    ``--out out``: both exited 0 and the CSV mixed the runs with 86 638 NUL bytes), held
    deterministic by stopping the first run (SIGSTOP) while the second starts; then case 2 (a
    rerun killed early left its in-progress metrics.json beside the old CSV and figure)."""
    out, env = tmp_path / "out", env_for(tmp_path / "tmp")
    (tmp_path / "tmp").mkdir()
    first = formation("run", "--quiet", "--stop-time", "5", "--fmu-dir", fmu_dir, cwd=tmp_path, env=env)
    try:
        _wait_for_owner(out, first)
        os.kill(first.pid, signal.SIGSTOP)
        second = subprocess.run([sys.executable, "-m", "orchestrator", "run", "--quiet", "--controller", "mpc",
                                 "--stop-time", "3", "--fmu-dir", str(fmu_dir)], cwd=tmp_path, env=env,
                                capture_output=True, text=True, timeout=300)
        os.kill(first.pid, signal.SIGCONT)
        _, err = first.communicate(timeout=300)
    finally:
        first.kill()
    assert second.returncode == 2 and one_line(second.stderr).startswith(
        f"formation: --out out: another formation command is writing into this folder (process {first.pid} on ")
    assert first.returncode == 0, err
    csv = out / "trajectories.csv"
    assert b"\0" not in csv.read_bytes()
    table, m = RunTable.from_csv(csv), metrics_of(out)
    assert len(table) == 101 and table.time[-1] == pytest.approx(5.0)  # the first run's rows only
    assert m["run"]["pid"] == first.pid and m["completed"] and m["stop_time"] == 5.0
    assert m["trajectories"]["sha256"] == file_sha256(csv) and m["trajectories"]["rows"] == 101
    old_csv = file_sha256(csv)

    rerun = formation("run", "--quiet", "--controller", "mpc", "--stop-time", "60", "--fmu-dir", fmu_dir,
                      cwd=tmp_path, env=env)
    try:
        _wait_for_owner(out, rerun)
        rerun.kill()
        rerun.wait(timeout=60)
    finally:
        rerun.kill()
    m = metrics_of(out)
    assert m["run"]["pid"] == rerun.pid and m["completed"] is False and m["error"].startswith(IN_PROGRESS)
    assert not (out / "trajectory.png").exists()  # the old figure is gone
    assert not csv.exists() or file_sha256(csv) != old_csv  # the old CSV is gone (or replaced by the rerun's)
    assert load_scenario(out / "scenario.toml").controller.kind == "mpc"  # the rerun's scenario


def test_the_lock_dies_with_its_process(tmp_path):
    """A killed command never leaves a stale lock: the kernel releases it."""
    holder = subprocess.Popen([sys.executable, "-c", "import sys, time\nfrom orchestrator.outputs import FolderLock\n"
                               f"FolderLock({str(tmp_path)!r}, 'x', 'test').acquire()\nprint('held', flush=True)\n"
                               "time.sleep(60)"], stdout=subprocess.PIPE, text=True, env=env_for())
    try:
        assert holder.stdout.readline().strip() == "held"
        with pytest.raises(cli.UsageError, match=f"process {holder.pid} on "):
            FolderLock(tmp_path, "x", "test").acquire()
        holder.kill()
        holder.wait()
        with FolderLock(tmp_path, "x", "test"):
            assert json.loads((tmp_path / LOCK_FILE).read_text())["pid"] == os.getpid()
    finally:
        holder.kill()


def test_a_folder_that_cannot_be_locked_is_refused(tmp_path):
    def no_locks(fd, operation):
        raise OSError(errno.ENOLCK, os.strerror(errno.ENOLCK))

    with mock.patch("orchestrator.outputs.fcntl.flock", no_locks), pytest.raises(cli.UsageError) as info:
        FolderLock(tmp_path, "--out x", "test").acquire()
    assert str(info.value) == ("formation: --out x: cannot lock this folder (No locks available: its file system does "
                               "not support locks); choose a folder on another one")


def test_a_run_starts_by_removing_an_earlier_runs_files_and_nothing_else(tmp_path):
    """What a rerun killed right after its start leaves: its own in-progress metrics.json and
    scenario.toml, and neither the old CSV nor the old figure; the user's own files stay."""
    out = tmp_path / "out"
    out.mkdir()
    for name in RUN_FILES:
        (out / name).write_text("of an earlier run\n")
    (out / ".metrics.partial.json").write_text("half")
    (out / "notes.txt").write_text("mine\n")
    (out / "old").mkdir()
    run = new_run_record()
    with RunFolder(out, "--out out", run) as folder:
        folder.write_started(load_scenario("paper"), 2.0)
        assert sorted(p.name for p in out.iterdir()) == [LOCK_FILE, "metrics.json", "notes.txt", "old", "scenario.toml"]
    assert load_scenario(out / "scenario.toml").robots == load_scenario("paper").robots
    m = metrics_of(out)
    assert m["completed"] is False and m["error"].startswith(IN_PROGRESS) and m["run"] == run
    assert m["trajectories"] is None
    assert (out / "notes.txt").read_text() == "mine\n"


@pytest.mark.integration
def test_metrics_json_names_the_run_and_the_csv_beside_it(built_fmus, tmp_path):
    out = tmp_path / "out"
    outcome = run_scenario(load_scenario("paper"), built_fmus, out, stop_time=1.0, progress=False)
    assert outcome.completed
    m = metrics_of(out)
    csv = out / "trajectories.csv"
    table = RunTable.from_csv(csv)
    assert m["trajectories"] == {"file": "trajectories.csv", "rows": len(table), "last_time": table.time[-1],
                                 "bytes": csv.stat().st_size, "sha256": file_sha256(csv)}
    assert m["trajectories"]["last_time"] == pytest.approx(m["final_time"]) == pytest.approx(1.0)
    assert m["run"]["pid"] == os.getpid() and len(m["run"]["id"]) == 32
    assert json.loads((out / LOCK_FILE).read_text())["run_id"] == m["run"]["id"]


def test_a_report_starts_by_removing_an_earlier_reports_files_and_nothing_else(tmp_path):
    for name in ("study.json", "claims.json", "report.md", "report.html", "choices.md", "mine.md"):
        (tmp_path / name).write_text("x")
    (tmp_path / "figures").mkdir()
    for name in ("fig05_paths_without_formation.png", "comparison.png", "system.svg", "run.gif", "my_plot.png"):
        (tmp_path / "figures" / name).write_text("x")
    for name, files in (("old_run", ("run.json", "metrics.json")), ("my_folder", ("data.csv",))):
        (tmp_path / "runs" / name).mkdir(parents=True)
        for f in files:
            (tmp_path / "runs" / name / f).write_text("x")
    clear_outputs(tmp_path)
    left = sorted(str(p.relative_to(tmp_path)) for p in tmp_path.rglob("*"))
    assert left == ["figures", "figures/my_plot.png", "mine.md", "runs", "runs/my_folder", "runs/my_folder/data.csv"]


# =========================================================================== FMU integrity
@pytest.fixture
def fmu_copy(built_fmus, tmp_path):
    """A copy of the session's FMU folder (with the digests), to break."""
    folder = tmp_path / "fmus"
    shutil.copytree(next(iter(built_fmus.values())).parent, folder)
    return folder


@pytest.mark.slow
@pytest.mark.integration
@pytest.mark.parametrize("damage", ["flipped byte", "cut short", "no digest", "garbage"])
def test_a_damaged_or_foreign_fmu_is_rebuilt(fmu_copy, damage, capsys):
    planner = fmu_copy / "Planner.fmu"
    if damage == "flipped byte":
        flip_a_byte(planner)
    elif damage == "cut short":
        planner.write_bytes(planner.read_bytes()[:100_000])
    elif damage == "no digest":
        digest_path(planner).unlink()
    else:
        planner.write_bytes(b"not an FMU")
    assert integrity_problem(planner) is not None
    untouched = {p.name: p.stat().st_mtime_ns for p in fmu_copy.glob("*.fmu") if p.name != "Planner.fmu"}
    paths = build(fmu_copy)
    out = capsys.readouterr().out
    assert "Planner.fmu: it" in out and "rebuilding it" in out and "building Planner.fmu" in out
    assert integrity_problem(paths["Planner"]) is None
    assert {name: (fmu_copy / name).stat().st_mtime_ns for name in untouched} == untouched  # the others kept
    assert not [p.name for p in fmu_copy.iterdir() if "partial" in p.name or p.name == build_module.BUILD_TEMP]


@pytest.mark.integration
def test_the_master_refuses_a_corrupted_fmu_naming_it(fmu_copy):
    planner = fmu_copy / "Planner.fmu"
    flip_a_byte(planner)
    with pytest.raises(ValueError) as info:
        Master([ComponentSpec("planner", planner)], [], H, 1.0)
    assert re.fullmatch(rf"component 'planner': {re.escape(str(planner))} is corrupted \(resources/\S+ does not match "
                        r"its CRC\); rebuild it: formation build --force", str(info.value)), str(info.value)
    planner.write_bytes(b"PK\x03\x04 cut")
    with pytest.raises(ValueError, match=r"component 'planner': .*Planner.fmu is not a readable FMU \("):
        Master([ComponentSpec("planner", planner)], [], H, 1.0)


#: where the NonlinearMPC FMU holds its generated library (fmus.build.ARTEFACTS)
NMPC_LIBRARY = "resources/formation_nmpc_"


@pytest.mark.slow
@pytest.mark.integration
def test_a_damaged_generated_nmpc_library_inside_its_fmu_is_found(fmu_copy, capsys):
    """The NMPC's compiled library is a member of NonlinearMPC.fmu like any other: the digest and
    the CRCs cover it (build rebuilds the FMU, the master refuses it naming the member)."""
    nmpc = fmu_copy / "NonlinearMPC.fmu"
    with zipfile.ZipFile(nmpc) as z:
        if not any(n.startswith(NMPC_LIBRARY) for n in z.namelist()):
            pytest.skip("the NonlinearMPC FMU was built without its generated library (no C compiler)")
    member = flip_a_byte(nmpc, ".so", NMPC_LIBRARY)
    assert integrity_problem(nmpc).startswith("its bytes differ from its NonlinearMPC.fmu.sha256")
    with pytest.raises(ValueError) as info:
        Master([ComponentSpec("nmpc", nmpc)], [], H, 1.0)
    assert str(info.value) == (f"component 'nmpc': {nmpc} is corrupted ({member} does not match its CRC); "
                               "rebuild it: formation build --force")
    paths = build(fmu_copy)
    assert "NonlinearMPC.fmu: its bytes differ" in capsys.readouterr().out
    assert integrity_problem(paths["NonlinearMPC"]) is None
    with zipfile.ZipFile(paths["NonlinearMPC"]) as z:
        assert z.testzip() is None and any(n.startswith(NMPC_LIBRARY) for n in z.namelist())


@pytest.mark.slow
@pytest.mark.integration
def test_system_rebuilds_a_damaged_fmu_before_packing_it_into_a_container(fmu_copy, tmp_path, capsys):
    """``formation system --out X.fmu`` embeds the FMUs of --fmu-dir: a damaged one is rebuilt
    first, never packed."""
    planner = fmu_copy / "Planner.fmu"
    flip_a_byte(planner)
    damaged = planner.read_bytes()
    container = tmp_path / "paper.fmu"
    assert cli.main(["system", "--stop-time", "1", "--fmu-dir", str(fmu_copy), "--out", str(container)]) == 0
    assert "Planner.fmu: its bytes differ" in capsys.readouterr().out
    assert integrity_problem(planner) is None and planner.read_bytes() != damaged
    with zipfile.ZipFile(container) as z, zipfile.ZipFile(planner) as rebuilt:
        assert z.testzip() is None
        folder = next(n.split("binaries/")[0] for n in z.namelist() if n.endswith("binaries/linux64/Planner.so"))
        for member in rebuilt.namelist():  # embedded unpacked, member by member, as rebuilt
            assert z.read(folder + member) == rebuilt.read(member), member
    assert sorted(p.name for p in tmp_path.iterdir() if p.name != "fmus") == ["paper.fmu"]  # no partial file


def test_a_damaged_entry_of_the_sweep_workers_fmu_cache_is_written_again(tmp_path, monkeypatch):
    from orchestrator.studies import cluster

    monkeypatch.setenv(cluster.CACHE_ENV, str(tmp_path / "cache"))
    plugin = cluster.FmuCachePlugin({"Robot": b"robot bytes"})
    plugin.setup()
    path = cluster.cached_fmus(plugin.key, ["Robot"])["Robot"]
    path.write_bytes(b"robot byteX")  # same size: the size check it had let this through
    plugin.setup()  # a worker (re)starting
    assert path.read_bytes() == b"robot bytes"


@pytest.mark.slow
@pytest.mark.integration
def test_two_first_runs_into_one_empty_fmu_folder_both_succeed(tmp_path):
    """They used to race on one partial file (one failed with FileNotFoundError 3 times in 3)."""
    fmus = tmp_path / "fmus"
    procs = [formation("run", "--quiet", "--stop-time", "0.5", "--out", tmp_path / f"out{k}", "--fmu-dir", fmus,
                       cwd=tmp_path, env=env_for(tmp_path)) for k in range(2)]
    results = [p.communicate(timeout=300) for p in procs]
    assert [p.returncode for p in procs] == [0, 0], results
    for fmu in fmus.glob("*.fmu"):
        assert integrity_problem(fmu) is None
    assert sorted(p.name for p in fmus.iterdir() if not p.name.endswith((".fmu", ".sha256"))) == [LOCK_FILE]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["fmus", "out0", "out1"]  # nothing left in TMPDIR


# =========================================================================== every user error: exit 2, one line
@pytest.fixture
def workdir(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "afile").write_text("a file\n")
    (tmp_path / "sweep.toml").write_text('base = "paper"\n[axes]\nnoise_seed = [1, 2]\n')
    (tmp_path / "some.ssp").write_text("not read: --out is checked first\n")
    (tmp_path / "adir.ssp").mkdir()
    (tmp_path / "adir.fmu").mkdir()
    (tmp_path / "adir.svg").mkdir()
    return tmp_path


BAD_OUT = {
    "build": (["build", "--out", "{bad}"], "--out"),
    "system": (["system", "--quiet", "--out", "{bad}/x.ssp", "--fmu-dir", "f"], "--out"),
    "system onto a folder": (["system", "--quiet", "--out", "adir.ssp", "--fmu-dir", "f"], "--out"),
    "system --out X.fmu": (["system", "--quiet", "--out", "{bad}/x.fmu", "--fmu-dir", "f"], "--out"),
    "system --out X.fmu onto a folder": (["system", "--quiet", "--out", "adir.fmu", "--fmu-dir", "f"], "--out"),
    "system --fmu-dir": (["system", "--quiet", "--out", "x.fmu", "--fmu-dir", "{bad}"], "--fmu-dir"),
    "system --diagram": (["system", "--quiet", "--diagram", "{bad}/d.svg"], "--diagram"),
    "system --diagram onto a folder": (["system", "--quiet", "--diagram", "adir.svg"], "--diagram"),
    "animate": (["animate", "run", "--out", "{bad}/run.gif"], "--out"),
    "scenario random": (["scenario", "random", "--seed", "1", "--out", "{bad}/s.toml"], "--out"),
    "scenario doc": (["scenario", "doc", "--out", "{bad}/scenario.md"], "--out"),
    "report": (["report", "--quiet", "--out", "{bad}", "--fmu-dir", "f"], "--out"),
    "report --fmu-dir": (["report", "--quiet", "--out", "r", "--fmu-dir", "{bad}"], "--fmu-dir"),
    "sweep": (["sweep", "sweep.toml", "--quiet", "--out", "{bad}", "--fmu-dir", "f"], "--out"),
    "sweep --fmu-dir": (["sweep", "sweep.toml", "--quiet", "--out", "s", "--fmu-dir", "{bad}"], "--fmu-dir"),
    "run --system": (["run", "--quiet", "--system", "some.ssp", "--out", "{bad}"], "--out"),
    "run --fmu-dir": (["run", "--quiet", "--stop-time", "1", "--out", "new_out", "--fmu-dir", "{bad}"], "--fmu-dir"),
    "bench": (["bench", "--quiet", "--out", "{bad}/b.json", "--fmu-dir", "f"], "--out"),
}


class Built(BaseException):
    """The command went past its checks to the FMU build (a BaseException: not caught as an error)."""


@pytest.mark.parametrize("case", sorted(BAD_OUT))
@pytest.mark.parametrize("bad", ["afile", "afile/sub"])
def test_a_bad_output_option_is_bad_input_in_every_command(workdir, capsys, case, bad):
    argv, option = BAD_OUT[case]
    argv = [a.replace("{bad}", bad) for a in argv]
    before = sorted(p.name for p in workdir.iterdir())
    with mock.patch.object(cli, "build", side_effect=Built):
        code = cli.main(argv)
    line = one_line(capsys.readouterr().err)
    assert code == 2, line
    assert line.startswith(f"formation: {option} ") and "expected a" in line, line
    assert sorted(p.name for p in workdir.iterdir()) == before  # nothing created (run: no new_out)


@pytest.mark.parametrize("case", ["build", "report", "run --system", "system"])
def test_a_read_only_output_folder_is_bad_input(workdir, capsys, case):
    """A folder this process may not write into (os.access says so; root may write anywhere,
    so the refusal is injected)."""
    (workdir / "ro").mkdir()
    argv = {"build": ["build", "--out", "ro/fmus"], "report": ["report", "--quiet", "--out", "ro/r", "--fmu-dir", "f"],
            "run --system": ["run", "--quiet", "--system", "some.ssp", "--out", "ro/o"],
            "system": ["system", "--quiet", "--out", "ro/x.ssp", "--fmu-dir", "f"]}[case]
    real_access = os.access
    with mock.patch.object(cli, "build", side_effect=Built), \
            mock.patch("orchestrator.outputs.os.access",
                       side_effect=lambda p, mode: False if Path(p).name == "ro" else real_access(p, mode)):
        code = cli.main(argv)
    line = one_line(capsys.readouterr().err)
    assert code == 2 and "--out ro/" in line and f"(permission denied in {workdir / 'ro'})" in line, line
    assert list((workdir / "ro").iterdir()) == []


def test_a_line_break_in_a_path_stays_on_one_line(workdir, capsys):
    with mock.patch.object(cli, "build", side_effect=Built):
        assert cli.main(["build", "--out", "afile/new\nline"]) == 2
    line = one_line(capsys.readouterr().err)
    assert line.startswith("formation: --out afile/new\\nline: expected a directory")


@pytest.fixture(scope="module")
def good_ssp(fmu_dir, tmp_path_factory):
    """The paper scenario's SSP (fl, 1 s), as ``formation system`` writes it."""
    path = tmp_path_factory.mktemp("ssp") / "paper.ssp"
    assert cli.main(["system", "--quiet", "--stop-time", "1", "--fmu-dir", str(fmu_dir), "--out", str(path)]) == 0
    return path


def rewritten(ssp: Path, dest: Path, drop=(), cut=(), ssd=lambda text: text) -> Path:
    """A copy of ``ssp`` with members dropped, cut to half, or its SSD edited (stored, not deflated: quick)."""
    with zipfile.ZipFile(ssp) as src, zipfile.ZipFile(dest, "w") as out:
        for name in src.namelist():
            if name in drop:
                continue
            data = src.read(name)
            if name in cut:
                data = data[: len(data) // 2]
            if name == SSD_FILE:
                data = ssd(data.decode("utf-8")).encode("utf-8")
            out.writestr(name, data)
    return dest


def _bind_mass_as_integer(text: str) -> str:
    import re

    new, n = re.subn(r'(<ssv:Parameter name="mass">\s*)<ssv:Real value="[^"]*"\s*/>', r'\1<ssv:Integer value="4"/>',
                     text, count=1)
    assert n == 1
    return new


def _attribute(name: str, value: str):
    import re

    return lambda text: re.sub(rf'{name}="[^"]*"', f'{name}="{value}"', text)


BAD_SSPS = {
    "no Robot.fmu": (dict(drop=("resources/Robot.fmu",)), "component 'robot1' (resources/Robot.fmu): no such FMU in "
                                                          "the archive"),
    "a truncated FMU": (dict(cut=("resources/Planner.fmu",)), "component 'planner' (resources/Planner.fmu): not a "
                                                              "readable FMU ("),
    "stopTime 1e12": (dict(ssd=_attribute("stopTime", "1e12")), "ssd:DefaultExperiment stopTime: expected a time from "
                                                               "one step to 200000 steps of 0.05 s"),
    "stopTime off the grid": (dict(ssd=_attribute("stopTime", "1.07")), "ssd:DefaultExperiment stopTime: expected a "
                              "whole number of steps of 0.05 s (nearest: 1.05 s or 1.1 s) after startTime 0 s"),
    "baseStepSize 1e-9": (dict(ssd=_attribute("baseStepSize", "1e-9")), "osp:FixedStepAlgorithm baseStepSize: "
                                                                       "expected a step from 0.001 s to 1 s"),
    "a Real bound as ssv:Integer": (dict(ssd=_bind_mass_as_integer), "component 'planner' (resources/Planner.fmu): "
                                    "parameter 'mass' is a Real of Planner.fmu, bound as ssv:Integer; expected ssv:Real"),
}


@pytest.mark.integration
@pytest.mark.parametrize("case", sorted(BAD_SSPS))
def test_a_broken_ssp_is_bad_input_naming_what_is_wrong(good_ssp, tmp_path, capsys, case):
    change, needle = BAD_SSPS[case]
    bad = rewritten(good_ssp, tmp_path / "bad.ssp", **change)
    assert cli.main(["run", "--quiet", "--system", str(bad), "--out", str(tmp_path / "out")]) == 2
    line = one_line(capsys.readouterr().err)
    assert line.startswith(f"formation: {bad}: ") and needle in line, line
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad.ssp"]


# =========================================================================== signals: the master stops
@pytest.mark.integration
def test_a_stop_request_ends_the_run_at_its_next_step_with_its_files_saying_so(built_fmus, tmp_path):
    """What SIGTERM does inside a run (docs: the handler only records it, the master asks after
    every step), driven here by a timer thread."""
    out = tmp_path / "out"
    s = load_scenario("paper")
    # long enough that the run is still stepping when the timer fires (FL runs 60 s of the paper
    # scenario in about 1.5 s now, start-up included)
    stop_time = 600.0
    stop = threading.Timer(1.5, signals.request_stop, args=("SIGTERM",))
    try:
        with signals.handled(signals.RECORD):
            stop.start()
            outcome = run_scenario(s, built_fmus, out, stop_time=stop_time, progress=False)
    finally:
        stop.cancel()
    assert outcome.interrupted == "SIGTERM" and not outcome.completed
    table = RunTable.from_csv(out / "trajectories.csv")
    m = metrics_of(out)
    assert outcome.error == m["error"] == f"interrupted by SIGTERM at t = {table.time[-1]:.10g} s"
    assert 0 < table.time[-1] < stop_time and m["completed"] is False
    assert m["trajectories"]["rows"] == len(table) and m["final_time"] == pytest.approx(table.time[-1])
    assert not (out / "trajectory.png").exists()  # an interrupted run ends at once, without its figure
    assert signals.stop_reason() is None  # handled() restores and clears on exit


def _deliver(sig: int) -> None:
    """Send ``sig`` to this process and let its handler run (it runs between bytecodes of the main thread)."""
    os.kill(os.getpid(), sig)
    for _ in range(100):
        time.sleep(0.001)


def test_the_signal_handlers_raise_outside_a_run_and_record_inside_one():
    with signals.handled():
        with pytest.raises(signals.Interrupted) as info:
            _deliver(signal.SIGTERM)
        assert info.value.exit_status == 143 and str(info.value) == "interrupted by SIGTERM"
        _deliver(signal.SIGINT)  # a second signal during the cleanup is ignored
        assert signals.stop_reason() == "SIGTERM"
    with signals.handled():
        with signals.deferred():
            _deliver(signal.SIGINT)  # inside a co-simulation: only recorded, the master asks
            assert signals.stop_reason() == "SIGINT"
        with pytest.raises(signals.Interrupted, match="interrupted by SIGINT as the run ended"):
            signals.raise_if_received("as the run ended")  # nothing acted on it: the command ends now
    with signals.handled(signals.RECORD):  # a study worker: never raised, its parent decides
        _deliver(signal.SIGTERM)
        signals.raise_if_received()
        assert signals.stop_reason() == "SIGTERM"
    assert signals.stop_reason() is None and signal.getsignal(signal.SIGTERM) == signal.SIG_DFL


def test_temporary_folders_of_dead_processes_are_removed_by_the_next_one(tmp_path, monkeypatch):
    monkeypatch.setattr("tempfile.tempdir", str(tmp_path))
    child = subprocess.run([sys.executable, "-c", "import os\nfrom orchestrator.outputs import make_temp_dir\n"
                            "print(make_temp_dir('Robot'), flush=True)\nos._exit(9)"],
                           capture_output=True, text=True, env=env_for(tmp_path))
    dead = Path(child.stdout.strip())
    assert dead.parent == tmp_path and dead.name.startswith(TEMP_PREFIX + "Robot-") and dead.is_dir()
    mine = make_temp_dir("Planner")
    assert not dead.exists() and mine.is_dir()  # making one removed the dead process's folder
    assert purge_stale_temp_dirs() == [] and mine.is_dir()  # a live process's folder is kept
    remove_temp_dir(mine)
    assert list(tmp_path.iterdir()) == []


# =========================================================================== full disks
class NoRoomAfter:
    """A file whose writes fail with ``code`` once ``limit`` bytes were written (the first
    failing write writes part of its data first, as a full disk does)."""

    def __init__(self, inner, limit: int, code: int = errno.ENOSPC):
        self.inner, self.limit, self.code = inner, limit, code

    def write(self, data) -> int:
        room = self.limit - self.inner.tell()
        if room >= len(data):
            return self.inner.write(data)
        if room > 0:
            self.inner.write(bytes(data[:room]))
        raise OSError(self.code, os.strerror(self.code))

    def __getattr__(self, name):
        return getattr(self.inner, name)


def _failing_csv(limit: int, code: int = errno.ENOSPC):
    real_open = CsvRecorder.open

    def open_(self, columns):
        real_open(self, columns)
        self._file = NoRoomAfter(self._file, limit, code)

    return mock.patch.object(CsvRecorder, "open", open_)


@pytest.mark.parametrize("code", [errno.ENOSPC, errno.EFBIG])
def test_a_failed_csv_write_leaves_whole_rows_only(tmp_path, code):
    path = tmp_path / "t.csv"
    with _failing_csv(2000, code):
        recorder = CsvRecorder(path, flush_every_s=0.1)
        recorder.open(["time", "a.x"])
        with pytest.raises(OSError) as info:
            for k in range(1000):
                recorder.append(k * H, np.array([np.pi * k]))
        recorder.close()  # closes only; no second failure
    assert info.value.errno == code
    table = RunTable.from_csv(path)
    assert path.stat().st_size == recorder.bytes_written <= 2000 and path.read_bytes().endswith(b"\n")
    assert len(table) == recorder.rows_written > 0 and table.time[-1] == recorder.last_time_written
    np.testing.assert_array_equal(table.data[:, 0], np.pi * np.arange(len(table)))
    assert file_sha256(path) == recorder.sha256


@pytest.mark.slow
@pytest.mark.integration
def test_a_full_disk_ends_the_run_saying_where_the_csv_stops(built_fmus, tmp_path, capsys):
    out = tmp_path / "out"
    with _failing_csv(200_000), mock.patch.object(cli, "build", return_value=built_fmus):
        code = cli.main(["run", "--quiet", "--stop-time", "20", "--out", str(out)])
    captured = capsys.readouterr()
    line = one_line(captured.err)
    table = RunTable.from_csv(out / "trajectories.csv")
    m = metrics_of(out)
    assert code == 1
    assert line == (f"formation: run failed: cannot write {out / 'trajectories.csv'} ([Errno 28] No space left on "
                    f"device: the disk is full): the run stopped at t = {m['error'].split('t = ')[1].split(' s')[0]} "
                    f"s; trajectories.csv holds every row up to t = {table.time[-1]:.10g} s")
    assert m["error"] == line.removeprefix("formation: run failed: ") and m["completed"] is False
    assert m["final_time"] == pytest.approx(table.time[-1]) and m["trajectories"]["rows"] == len(table)
    assert m["trajectories"]["bytes"] == (out / "trajectories.csv").stat().st_size <= 200_000


@pytest.mark.integration
def test_when_not_even_metrics_json_can_be_written_stderr_says_so(built_fmus, tmp_path, capsys):
    out = tmp_path / "out"
    calls = []

    def write_metrics(metrics, path):
        calls.append(path)
        if len(calls) > 1:  # the first (in progress) is written, the final one finds the disk full
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return original(metrics, path)

    from orchestrator import pipeline

    original = pipeline.write_metrics
    with _failing_csv(100_000), mock.patch.object(cli, "build", return_value=built_fmus), \
            mock.patch.object(pipeline, "write_metrics", write_metrics):
        code = cli.main(["run", "--quiet", "--stop-time", "20", "--out", str(out)])
    line = one_line(capsys.readouterr().err)
    assert code == 1 and "the disk is full): the run stopped at t = " in line
    assert line.endswith(f"; {out / 'metrics.json'} could not be written ([Errno 28] No space left on device: the "
                         "disk is full; the one written when the run started is removed)")
    assert sorted(p.name for p in out.iterdir()) == [LOCK_FILE, "scenario.toml", "trajectories.csv"]


@pytest.mark.slow
@pytest.mark.integration
def test_a_file_size_limit_ends_a_real_run_with_efbig(fmu_dir, tmp_path):
    """RLIMIT_FSIZE: the kernel refuses the write that would pass the limit (EFBIG; Python
    ignores SIGXFSZ).  512 kB: above every file of an extracted FMU (at most 381 kB), below a
    30 s CSV (about 29 kB per simulated second)."""
    def limit():
        resource.setrlimit(resource.RLIMIT_FSIZE, (512 * 1024, 512 * 1024))

    out = tmp_path / "out"
    done = subprocess.run([sys.executable, "-m", "orchestrator", "run", "--quiet", "--stop-time", "30", "--out",
                           str(out), "--fmu-dir", str(fmu_dir)], preexec_fn=limit, capture_output=True, text=True,
                          env=env_for(tmp_path), cwd=tmp_path, timeout=300)
    line = one_line(done.stderr)
    table = RunTable.from_csv(out / "trajectories.csv")
    assert done.returncode == 1
    assert "([Errno 27] File too large: the file-size limit is reached): the run stopped at t = " in line
    assert line.endswith(f"trajectories.csv holds every row up to t = {table.time[-1]:.10g} s")
    assert metrics_of(out)["trajectories"]["bytes"] == (out / "trajectories.csv").stat().st_size <= 512 * 1024
    assert [p.name for p in tmp_path.iterdir()] == ["out"]  # nothing left in TMPDIR


@pytest.mark.slow
@pytest.mark.integration
def test_a_real_full_disk(fmu_dir, tmp_path):
    """A 400 kB tmpfs as --out (needs root and mount; skipped elsewhere): ENOSPC, what a full file
    system gives."""
    disk = tmp_path / "disk"
    disk.mkdir()
    if os.geteuid() != 0 or subprocess.run(["mount", "-t", "tmpfs", "-o", "size=400k", "tmpfs", str(disk)],
                                           capture_output=True).returncode != 0:
        pytest.skip("no tmpfs: needs root and mount")
    try:
        out = disk / "out"
        done = subprocess.run([sys.executable, "-m", "orchestrator", "run", "--quiet", "--stop-time", "30", "--out",
                               str(out), "--fmu-dir", str(fmu_dir)], capture_output=True, text=True,
                              env=env_for(), cwd=tmp_path, timeout=300)
        line = one_line(done.stderr)
        assert done.returncode == 1 and "([Errno 28] No space left on device: the disk is full)" in line
        table = RunTable.from_csv(out / "trajectories.csv")
        assert line.startswith("formation: run failed: ") and f"up to t = {table.time[-1]:.10g} s" in line
        if (out / "metrics.json").exists():
            assert metrics_of(out)["error"] == line.removeprefix("formation: run failed: ")
        else:
            assert "metrics.json could not be written" in line
    finally:
        subprocess.run(["umount", str(disk)])


# =========================================================================== signals through real processes
def _wait_for_rows(csv: Path, rows: int, proc: subprocess.Popen) -> None:
    _wait_until(lambda: len(RunTable.from_csv(csv)) >= rows, proc, "the run did not get going")


def _start_long_run(fmu_dir, tmp_path):
    """A 60 s ``formation run`` started in the background with its own TMPDIR:
    (that temporary folder, the run's --out, the process)."""
    tmp = tmp_path / "tmp"
    tmp.mkdir()
    out = tmp_path / "out"
    proc = formation("run", "--quiet", "--stop-time", "60", "--out", out, "--fmu-dir", fmu_dir, env=env_for(tmp),
                     cwd=tmp_path)
    return tmp, out, proc


@pytest.mark.slow
@pytest.mark.integration
@pytest.mark.parametrize("sig, status, rows", [(signal.SIGTERM, 143, 61), (signal.SIGINT, 130, 21),
                                              (signal.SIGINT, 130, 101), (signal.SIGINT, 130, 201)])
def test_a_signal_ends_a_run_with_its_files_saying_so(fmu_dir, tmp_path, sig, status, rows):
    """SIGTERM and Ctrl-C at several moments: never blamed on an FMU (Ctrl-C used to end as
    "component 'planner' failed ... KeyboardInterrupt"), the metrics say when, no temporary
    folder is left (3 of 3.7 MB used to be)."""
    tmp, out, proc = _start_long_run(fmu_dir, tmp_path)
    try:
        _wait_for_rows(out / "trajectories.csv", rows, proc)
        assert [p.name for p in tmp.iterdir() if p.name.startswith(TEMP_PREFIX)]  # FMUs extracted there
        sent = time.monotonic()
        proc.send_signal(sig)
        _, err = proc.communicate(timeout=60)
        latency = time.monotonic() - sent
    finally:
        proc.kill()
    print(f"{signal.Signals(sig).name} at {rows} rows: the process ended {latency:.2f} s later")
    line = one_line(err)
    table = RunTable.from_csv(out / "trajectories.csv")
    m = metrics_of(out)
    name = signal.Signals(sig).name
    assert proc.returncode == status
    assert m["error"] == f"interrupted by {name} at t = {table.time[-1]:.10g} s" and m["completed"] is False
    assert line == f"formation: {m['error']}; what it did is in {out}/"
    assert m["trajectories"]["sha256"] == file_sha256(out / "trajectories.csv")
    assert list(tmp.iterdir()) == []
    assert latency < 30  # a hang detector, not a measurement (the print above says how long it took)


@pytest.mark.slow
@pytest.mark.integration
def test_ctrl_c_while_the_fmus_load_is_not_blamed_on_an_fmu(fmu_dir, tmp_path):
    """Ctrl-C while the master extracts and instantiates the FMUs used to end as "component
    'planner' failed ... KeyboardInterrupt" or "fmi2Instantiate failed"."""
    tmp, out, proc = _start_long_run(fmu_dir, tmp_path)
    try:
        deadline = time.monotonic() + 180
        while not any(p.name.startswith(TEMP_PREFIX) for p in tmp.iterdir()):  # the first FMU is being extracted
            assert proc.poll() is None and time.monotonic() < deadline, proc.communicate()
            time.sleep(0.005)
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=60)
    finally:
        proc.kill()
    line = one_line(err)
    assert proc.returncode == 130, err
    assert line.startswith("formation: interrupted by SIGINT"), line
    assert not any(word in line for word in ("component", "fmi2", "KeyboardInterrupt", "failed")), line
    m = metrics_of(out)
    assert m["completed"] is False and m["error"].startswith("interrupted by SIGINT at t = 0 s"), m["error"]
    assert list(tmp.iterdir()) == []


@pytest.mark.slow
def test_ctrl_c_during_the_imports_ends_quietly(tmp_path):
    proc = formation("build", "--out", tmp_path / "fmus", env=env_for(tmp_path), cwd=tmp_path)
    time.sleep(0.6)  # Python is up (~0.05 s), the command's imports take over a second
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130 and err.strip().startswith("formation: interrupted by SIGINT"), err
    assert "Traceback" not in err


# =========================================================================== signals: sweeps and reports
SWEEP = """base = "paper"
obstacles = []
[simulation]
stop_time = 6.0
[axes]
controller = ["fl", "mpc"]
noise_seed = [1, 2, 3]
[noise]
wheel_speed_std = 0.05
"""


def _rows(results: Path) -> list[dict]:
    from orchestrator.studies.sweep.results import read_results

    return read_results(results)[1]


@pytest.mark.slow
@pytest.mark.integration
@pytest.mark.parametrize("sig, status", [(signal.SIGTERM, 143), (signal.SIGINT, 130)])
def test_a_signal_ends_a_sweep_cleanly_and_a_rerun_finishes_it(fmu_dir, tmp_path, sig, status):
    """Workers stopped, no leaked-semaphore warning (SIGTERM used to print one), results.csv
    holds finished runs only, the runs in flight say they were interrupted, and a rerun
    runs every missing run once.  SIGINT goes to the whole process group, as Ctrl-C does."""
    tmp = tmp_path / "tmp"
    tmp.mkdir()
    (tmp_path / "s.toml").write_text(SWEEP)
    out = tmp_path / "sweep"
    argv = ("sweep", tmp_path / "s.toml", "--workers", "2", "--quiet", "--out", out, "--fmu-dir", fmu_dir)
    env = {**env_for(tmp), "FORMATION_FMU_CACHE": str(tmp_path / "cache")}
    proc = formation(*argv, env=env, cwd=tmp_path, start_new_session=True)
    try:
        deadline = time.monotonic() + 240
        while not _rows(out / "results.csv"):
            assert proc.poll() is None and time.monotonic() < deadline, proc.communicate()
            time.sleep(0.1)
        os.killpg(proc.pid, sig) if sig == signal.SIGINT else proc.send_signal(sig)
        _, err = proc.communicate(timeout=120)
    finally:
        proc.kill()
    assert proc.returncode == status, err
    assert "leaked semaphore" not in err and "Traceback" not in err, err
    assert err.strip().splitlines()[-1].startswith(f"formation sweep: interrupted by {signal.Signals(sig).name}; ")
    done = {r["run_id"]: r for r in _rows(out / "results.csv")}
    assert done and all(r["status"] == "ok" for r in done.values())
    for folder in (out / "runs").iterdir():
        m = metrics_of(folder) if (folder / "metrics.json").exists() else None
        if folder.name not in done and m is not None:  # in flight when the signal came (or just ended, unrecorded)
            assert m["completed"] or m["error"].startswith("interrupted by "), m["error"]
    assert sorted(p.name for p in tmp.iterdir() if not p.name.startswith("dask-")) == []
    rerun = subprocess.run([sys.executable, "-m", "orchestrator", *map(str, argv)], capture_output=True, text=True,
                           env=env, cwd=tmp_path, timeout=600)
    assert rerun.returncode == 0, rerun.stderr
    ids = [r["run_id"] for r in _rows(out / "results.csv")]
    assert len(ids) == len(set(ids)) == 6 and set(done) <= set(ids)


@pytest.mark.slow
@pytest.mark.integration
def test_sigterm_ends_a_report_cleanly(fmu_dir, tmp_path):
    tmp = tmp_path / "tmp"
    tmp.mkdir()
    out = tmp_path / "report"
    proc = formation("report", "--quiet", "--controllers", "fl,mpc", "--stop-time", "30", "--workers", "2", "--out", out,
                     "--fmu-dir", fmu_dir, env=env_for(tmp), cwd=tmp_path)
    try:
        deadline = time.monotonic() + 240
        while not any(len(RunTable.from_csv(c)) > 40 for c in out.glob("runs/*/trajectories.csv")
                      if c.stat().st_size > 5000):
            assert proc.poll() is None and time.monotonic() < deadline, proc.communicate()
            time.sleep(0.1)
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=120)
    finally:
        proc.kill()
    assert proc.returncode == 143 and "Traceback" not in err, err
    assert one_line(err).startswith("formation: interrupted by SIGTERM after ")
    assert not (out / "report.md").exists()
    stopped = [m for m in map(metrics_of, (p.parent for p in out.glob("runs/*/metrics.json"))) if not m["completed"]]
    assert stopped and all(m["error"].startswith("interrupted by SIGTERM at t = ") for m in stopped)
    assert list(tmp.iterdir()) == []


# =========================================================================== small things
def test_a_byte_order_mark_is_not_invalid_toml(tmp_path):
    f = tmp_path / "bom.toml"
    f.write_bytes(b"\xef\xbb\xbf" + PAPER_TEXT.encode("utf-8"))
    assert load_scenario(f).robots == load_scenario("paper").robots


@pytest.mark.parametrize("what", ["scenario", "sweep"])
def test_nesting_too_deep_for_the_parser_is_bad_input(tmp_path, capsys, what):
    f = tmp_path / "deep.toml"
    f.write_text("x = " + "[" * 100_000 + "]" * 100_000 + "\n")
    argv = (["run", "--scenario", str(f), "--out", str(tmp_path / "o")] if what == "scenario"
            else ["sweep", str(f), "--out", str(tmp_path / "o")])
    assert cli.main(argv) == 2
    assert one_line(capsys.readouterr().err) == (f"formation: {f}: <file>: expected valid TOML of a sensible depth "
                                                  "(arrays or inline tables are nested too deeply to parse)")


@pytest.mark.integration
def test_system_reads_a_piped_scenario_once(fmu_dir, tmp_path, capsys):
    """``formation system --scenario <(cat paper.toml)`` packed a 0-byte scenario (read twice)."""
    fifo = tmp_path / "scenario.fifo"
    os.mkfifo(fifo)
    writer = threading.Thread(target=lambda: fifo.write_text(PAPER_TEXT, encoding="utf-8"))
    writer.start()
    ssp = tmp_path / "piped.ssp"
    try:
        assert cli.main(["system", "--quiet", "--scenario", str(fifo), "--stop-time", "1", "--fmu-dir", str(fmu_dir),
                         "--out", str(ssp)]) == 0
    finally:
        writer.join(timeout=10)
    with zipfile.ZipFile(ssp) as z:
        assert z.read(SCENARIO_RESOURCE).decode("utf-8") == PAPER_TEXT


@pytest.mark.parametrize("argv, needle", [
    (["run", "--stop-time", "0.07"], "formation run: --stop-time 0.07: expected a whole number of steps of 0.05 s "
                                     "(nearest: 0.05 s or 0.1 s) (it sets simulation.stop_time of "),
    (["run", "--stop-time", "0.03"], "formation run: --stop-time 0.03: expected a time >= step_size (0.05 s)"),
    (["run", "--stop-time", "14", "--step-size", "0.03"],
     "formation run: --stop-time 14.0: expected a whole number of steps of 0.03 s (nearest: 13.98 s or 14.01 s)"),
    (["report", "--stop-time", "2.01"], "formation report: --stop-time 2.01: expected a whole number of steps of "
                                        "0.05 s (nearest: 2 s or 2.05 s)"),
    (["bench", "--stop-time", "1.01"], "formation bench: --stop-time 1.01: expected a whole number of steps of "
                                       "0.05 s (nearest: 1 s or 1.05 s)"),
])
def test_a_stop_time_off_the_step_grid_is_refused_with_the_nearest_valid_ones(tmp_path, capsys, argv, needle):
    """It used to be rounded up in silence (--stop-time 0.07 simulated 0.1 s)."""
    with mock.patch.object(cli, "build", side_effect=Built):
        assert cli.main([*argv, "--out", str(tmp_path / "o")]) == 2
    line = one_line(capsys.readouterr().err)
    assert line.startswith(needle), line
    assert list(tmp_path.iterdir()) == []


def test_a_scenario_stop_time_off_the_grid_names_its_key(tmp_path):
    f = tmp_path / "s.toml"
    f.write_text(PAPER_TEXT.replace("[simulation]\n", "[simulation]\nstop_time = 10.02\n", 1))
    with pytest.raises(ScenarioError) as info:
        load_scenario(f)
    assert str(info.value) == (f"{f}: simulation.stop_time: expected a whole number of steps of 0.05 s (nearest: "
                               "10 s or 10.05 s), got 10.02")


@pytest.mark.slow
def test_a_closed_stdout_ends_quietly_with_141(fmu_dir, tmp_path):
    """``formation build | head -0``: the reader is gone before the first line (it used to end
    with "internal error: BrokenPipeError")."""
    proc = formation("build", "--out", fmu_dir, env=env_for(tmp_path), cwd=tmp_path)
    proc.stdout.close()
    err = proc.stderr.read()
    proc.wait(timeout=120)
    assert proc.returncode == 141 and err == "", err
