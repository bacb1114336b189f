"""Soak: 40 ``formation`` commands (runs, sweeps, reports) started at once into overlapping
output folders and FMU folders (one of them empty at the start), a third of them killed at a
random moment with SIGTERM or SIGKILL; then every folder left is checked (docs/robustness.md,
"Soak test"):

* every ``trajectories.csv`` reads back (:meth:`RunTable.from_csv`);
* every run folder a signalled command leaves is checked as soon as it ends (when no process
  writes into it: the test holds its lock while it looks), and every folder again at the end;
* every ``metrics.json`` describes the CSV beside it: it names the run that holds the folder's
  lock file last, and a run that ended says the CSV's rows, last time, size and SHA-256; a run
  killed with SIGKILL says it is in progress, and its CSV lies on the step grid up to its stop
  time; a ``formation run`` folder's metrics name the controller and stop time of the command
  whose process wrote them;
* no command failed in another way than the ones expected (0; 2 refused, naming the holder of
  the folder; 143 SIGTERM; -9 SIGKILL), and none printed a traceback or an internal error;
* once a last run and the sweeps' reruns are done: no temporary folder is left in the private
  TMPDIR (a killed process's ones are removed by the next run), every FMU matches its digest,
  and every sweep holds each of its runs exactly once.

Seeded (``SOAK_SEED``, default 14): the same commands, targets and kill times each time.  It
prints its counts (commands started by kind, signalled, ended by their signal, refused, run
folders checked by what they held, times) and, when ``SOAK_RECORD`` names a file, appends them
to it as one JSON line.  About 3-5 minutes on 2 cores.
"""
from __future__ import annotations

import fcntl
import hashlib
import json
import os
import random
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest

from orchestrator.cosim.build import integrity_problem
from orchestrator.outputs import LOCK_FILE
from orchestrator.pipeline import IN_PROGRESS
from orchestrator.results.metrics import RunTable
from orchestrator.studies.sweep.results import read_results
from orchestrator.studies.sweep.spec import load_sweep

pytestmark = [pytest.mark.slow, pytest.mark.integration]

REPO = Path(__file__).resolve().parent.parent
H = 0.05
N_OUTS = 8  #: --out folders of the runs (32 runs: 4 per folder on average)
AT_ONCE = 8  #: commands running at the same time (2 cores)
SWEEP = """base = "paper"
obstacles = []
[simulation]
stop_time = 1.0
[axes]
controller = ["fl", "mpc"]
noise_seed = [1, 2]
[noise]
wheel_speed_std = 0.05
"""


#: how many commands of each kind the soak starts (40 in all)
KINDS = {"run": 32, "sweep": 5, "report": 3}
#: how long a run's signal waits for its run to start [s]: a first build of the FMUs takes
#: 30-60 s at a load of 15-20 (with 20 s every run signalled was still waiting for a build)
START_WAIT_S = 180.0
#: what a checked run folder held (:func:`_check_folder`)
STATES = ("completed", "interrupted", "killed", "empty")


@dataclass
class Command:
    kind: str  #: run, sweep or report
    argv: list
    target: Path
    kill: int | None = None  #: signal sent, or None
    delay: float = 0.0  #: after how long [s]
    settings: dict = field(default_factory=dict)
    started: float = 0.0
    simulating: float | None = None  #: when its run was seen simulating
    proc: subprocess.Popen | None = None
    status: int | None = None
    err: str = ""


def _commands(root: Path, rng: random.Random) -> list[Command]:
    fmu_dirs = [root / "fmus_empty", root / "fmus_shared"]
    outs = [root / f"out{k}" for k in range(N_OUTS)]
    sweeps = [root / f"sweep{k}" for k in range(2)]
    reports = [root / f"report{k}" for k in range(2)]
    kinds = [kind for kind, n in KINDS.items() for _ in range(n)]
    rng.shuffle(kinds)
    commands = []
    for kind in kinds:
        fmus = rng.choice(fmu_dirs)
        if kind == "run":
            target, controller, stop = rng.choice(outs), rng.choice(["fl", "mpc"]), rng.choice([1.0, 2.0, 3.0])
            argv = ["run", "--quiet", "--controller", controller, "--stop-time", stop, "--out", target,
                    "--fmu-dir", fmus]
            settings = {"controller": controller, "stop_time": stop}
        elif kind == "sweep":
            target = rng.choice(sweeps)
            argv = ["sweep", root / "soak_sweep.toml", "--workers", "1", "--quiet", "--out", target, "--fmu-dir", fmus]
            settings = {}
        else:
            target = rng.choice(reports)
            argv = ["report", "--quiet", "--controllers", "fl", "--stop-time", "1", "--workers", "2", "--out", target,
                    "--fmu-dir", fmus]
            settings = {}
        roll = rng.random()
        kill = signal.SIGTERM if roll < 0.17 else signal.SIGKILL if roll < 0.34 else None
        # a run is signalled that long after its simulation started (or at once, if it never starts), a
        # study that long after its process started
        delay = rng.uniform(0.0, 1.5) if kind == "run" else rng.uniform(2.0, 12.0)
        commands.append(Command(kind, [str(a) for a in argv], target, kill, delay, settings))
    return commands


def _env(root: Path) -> dict:
    return {**os.environ, "PYTHONPATH": str(REPO), "TMPDIR": str(root / "tmp"),
            "FORMATION_FMU_CACHE": str(root / "fmu_cache"), "DASK_TEMPORARY_DIRECTORY": str(root / "dask")}


def _start(command: Command, root: Path) -> None:
    command.proc = subprocess.Popen([sys.executable, "-m", "orchestrator", *command.argv], cwd=root, env=_env(root),
                                    stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    command.started = time.monotonic()


def _drive(commands: list[Command], root: Path) -> list[str]:
    """Run the commands, at most AT_ONCE at a time, sending each its signal when due; return what
    the folders a signalled command left held, checked as it ended (:func:`_check_left`)."""
    waiting, running, states = list(commands), [], []
    try:
        while waiting or running:
            while waiting and len(running) < AT_ONCE:
                command = waiting.pop(0)
                _start(command, root)
                running.append(command)
            time.sleep(0.05)
            for command in list(running):
                if command.kill is not None and command.proc.poll() is None and _due(command):
                    command.proc.send_signal(command.kill)
                    command.delay = float("inf")  # sent once
                if command.proc.poll() is not None:
                    command.status = command.proc.returncode
                    command.err = command.proc.stderr.read()
                    running.remove(command)
                    if command.kill is not None:
                        states += _check_left(command, commands)
    finally:  # a failed check: no command is left running
        for command in running:
            command.proc.kill()
            command.proc.wait()
    return states


def _check_left(command: Command, commands: list[Command]) -> list[str]:
    """Check the run folders ``command`` (just ended) wrote into that no process writes into
    now: the test takes each one's lock (without writing into the lock file) while it looks; a
    folder whose lock is held (another command took it over, a study worker still ending) is
    left to the final check."""
    folders = [command.target] if command.kind == "run" else sorted((command.target / "runs").glob("*"))
    by_pid = {c.proc.pid: c for c in commands if c.proc is not None}
    states = []
    for folder in folders:
        try:
            fd = os.open(folder / LOCK_FILE, os.O_RDWR | os.O_CLOEXEC)
        except OSError:  # never locked: nothing was run there
            continue
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            continue
        try:
            states.append(_check_folder(folder, by_pid))
        finally:
            os.close(fd)
    return states


def _due(command: Command) -> bool:
    """Whether the command's signal is due: ``delay`` after its run started simulating (its
    ``metrics.json`` names its process), after :data:`START_WAIT_S` if it never does (refused,
    or still waiting for a build); a study's ``delay``
    after its start."""
    now = time.monotonic()
    if command.kind != "run":
        return now - command.started >= command.delay
    if command.simulating is None:
        try:
            pid = json.loads((command.target / "metrics.json").read_text(encoding="utf-8"))["run"]["pid"]
        except (OSError, ValueError, KeyError, TypeError):
            pid = None
        if pid == command.proc.pid:
            command.simulating = now
        elif now - command.started < START_WAIT_S:
            return False
        else:
            command.simulating = now
    return now - command.simulating >= command.delay


def _run_folders(root: Path) -> list[Path]:
    folders = [root / f"out{k}" for k in range(N_OUTS)]
    for pattern in ("sweep*/runs/*", "report*/runs/*"):
        folders += sorted(root.glob(pattern))
    return [f for f in folders if f.is_dir()]


def _check_folder(folder: Path, by_pid: dict[int, Command]) -> str:
    """Check one run folder; return what it held: "empty", "completed", "interrupted" or "killed"."""
    csv, metrics_file = folder / "trajectories.csv", folder / "metrics.json"
    if not metrics_file.exists():
        assert not csv.exists(), f"{folder}: a CSV without metrics.json"
        return "empty"
    m = json.loads(metrics_file.read_text(encoding="utf-8"))
    lock = json.loads((folder / LOCK_FILE).read_text(encoding="utf-8"))
    assert m["run"]["id"] == lock["run_id"], f"{folder}: metrics.json of another run than the folder's last owner"
    table = RunTable.from_csv(csv) if csv.exists() else None
    owner = by_pid.get(m["run"]["pid"])
    if owner is not None and owner.kind == "run":  # a formation run: its own controller and stop time
        assert (m["controller"], m["stop_time"]) == (owner.settings["controller"], owner.settings["stop_time"]), folder
    if m["trajectories"] is None:  # written when the run started: killed (SIGKILL) since
        assert m["completed"] is False and m["error"].startswith(IN_PROGRESS), folder
        assert not (folder / "trajectory.png").exists(), f"{folder}: a figure beside an unfinished run"
        if table is not None and len(table):
            np.testing.assert_allclose(table.time, H * np.arange(len(table)), atol=1e-9)
            assert table.time[-1] <= m["stop_time"] + 1e-9
        return "killed"
    record = m["trajectories"]
    if record["file"] is None:  # ended before its first communication point
        assert table is None and record["rows"] == 0 and m["error"].startswith("interrupted by SIG"), folder
        return "interrupted"
    assert table is not None, f"{folder}: metrics.json describes a CSV that is not there"
    assert record["sha256"] == hashlib.sha256(csv.read_bytes()).hexdigest(), f"{folder}: metrics of another CSV"
    assert record["rows"] == len(table) and record["bytes"] == csv.stat().st_size, folder
    if len(table):
        assert record["last_time"] == table.time[-1] and m["final_time"] == pytest.approx(table.time[-1]), folder
    if m["completed"]:
        assert len(table) == round(m["stop_time"] / H) + 1, folder
        return "completed"
    assert m["error"].startswith("interrupted by SIG"), f"{folder}: {m['error']}"
    return "interrupted"


def _expected_status(command: Command) -> bool:
    refused = command.status == 2 and "another formation command is writing into this folder (process " in command.err
    if command.kill is None:
        return command.status == 0 or refused
    return command.status in (0, 128 + command.kill, -command.kill) or refused


def test_soak(tmp_path):
    root = tmp_path
    (root / "tmp").mkdir()
    (root / "soak_sweep.toml").write_text(SWEEP)
    build_start = time.monotonic()
    subprocess.run([sys.executable, "-m", "orchestrator", "build", "--out", str(root / "fmus_shared")], cwd=root,
                   env=_env(root), check=True, capture_output=True)
    build_s = time.monotonic() - build_start
    seed = int(os.environ.get("SOAK_SEED", "14"))
    rng = random.Random(seed)
    commands = _commands(root, rng)
    assert len(commands) == 40
    started = time.monotonic()
    early = _drive(commands, root)
    chaos_s = time.monotonic() - started

    for command in commands:
        assert "Traceback" not in command.err and "internal error" not in command.err, (command.argv, command.err)
        assert _expected_status(command), (command.argv, command.kill, command.status, command.err)
    by_pid = {c.proc.pid: c for c in commands}
    states = [_check_folder(folder, by_pid) for folder in _run_folders(root)]

    # a last run (it removes the temporary folders of killed processes) and every sweep resumed
    final = subprocess.run([sys.executable, "-m", "orchestrator", "run", "--quiet", "--stop-time", "1", "--out",
                            str(root / "out0"), "--fmu-dir", str(root / "fmus_empty")], cwd=root, env=_env(root),
                           capture_output=True, text=True)
    assert final.returncode == 0, final.stderr
    expected_ids = {r.run_id for r in load_sweep(root / "soak_sweep.toml").runs}
    for sweep_dir in sorted(root.glob("sweep*")):
        resumed = subprocess.run([sys.executable, "-m", "orchestrator", "sweep", str(root / "soak_sweep.toml"),
                                  "--workers", "1", "--quiet", "--out", str(sweep_dir), "--fmu-dir",
                                  str(root / "fmus_shared")], cwd=root, env=_env(root), capture_output=True, text=True)
        assert resumed.returncode == 0, resumed.stderr
        ids = [row["run_id"] for row in read_results(sweep_dir / "results.csv")[1]]
        assert sorted(ids) == sorted(expected_ids), f"{sweep_dir}: {ids}"  # every run exactly once
    assert sorted(p.name for p in (root / "tmp").iterdir()) == [], "temporary folders left"
    for fmu_dir in (root / "fmus_empty", root / "fmus_shared"):
        fmus = sorted(fmu_dir.glob("*.fmu"))
        assert fmus and all(integrity_problem(f) is None for f in fmus), fmu_dir
    assert not list((root / "dask").glob("*/worker-*")), "Dask worker folders left"

    counts = {
        "seed": seed, "started": len(commands), **{f"{k}s": sum(c.kind == k for c in commands) for k in KINDS},
        "sigterm_sent": sum(c.kill == signal.SIGTERM for c in commands),
        "sigkill_sent": sum(c.kill == signal.SIGKILL for c in commands),
        "ended_by_sigterm": sum(c.status == 128 + signal.SIGTERM for c in commands),
        "ended_by_sigkill": sum(c.status == -signal.SIGKILL for c in commands),
        "refused": sum(c.status == 2 for c in commands), "exit_0": sum(c.status == 0 for c in commands),
        "folders_checked": len(states), **{state: states.count(state) for state in STATES},
        "checked_as_left": len(early), **{f"{state}_as_left": early.count(state) for state in STATES},
        "sweeps_resumed": len(list(root.glob("sweep*"))), "build_s": round(build_s, 1), "chaos_s": round(chaos_s, 1),
        "total_s": round(time.monotonic() - started, 1)}
    print(f"\nsoak: {counts['started']} commands started ({counts['runs']} runs, {counts['sweeps']} sweeps, "
          f"{counts['reports']} reports) in {counts['chaos_s']:.0f} s; signalled {counts['sigterm_sent']} SIGTERM, "
          f"{counts['sigkill_sent']} SIGKILL (ended by them: {counts['ended_by_sigterm']} + "
          f"{counts['ended_by_sigkill']}); refused (folder held): {counts['refused']}; run folders checked: "
          f"{counts['folders_checked']} at the end (" + ", ".join(f"{counts[s]} {s}" for s in STATES) + "), "
          f"{counts['checked_as_left']} as a signalled command left them ("
          + ", ".join(f"{counts[s + '_as_left']} {s}" for s in STATES) + "); "
          f"sweeps resumed: {counts['sweeps_resumed']}; {counts['total_s']:.0f} s after a {counts['build_s']:.0f} s build")
    if os.environ.get("SOAK_RECORD"):
        with open(os.environ["SOAK_RECORD"], "a", encoding="utf-8") as f:
            f.write(json.dumps(counts) + "\n")
