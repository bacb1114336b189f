"""Physical sanity guards (docs/robustness.md, "Sanity guards").

The master checks every communication point before recording it: every output
finite, every robot inside the scenario's bounding box, no controller whose
solver keeps failing.  A tripped guard stops the run with one clear message
naming the instance, the time and the value; ``metrics.json`` says the run did
not complete and why; ``trajectories.csv`` keeps every row before, and no
garbage row.
"""
from __future__ import annotations

import json
import math
from pathlib import Path
from unittest import mock

import numpy as np
import pytest
from pythonfmu.builder import FmuBuilder

from fmus.build import MODEL_OPTIONS, REPO_ROOT
from orchestrator import cli
from orchestrator.cosim import master as master_module
from orchestrator.cosim.master import Bound, ComponentSpec, Connection, GuardError, Master, MasterError, Streak
from orchestrator.results.metrics import RunTable
from orchestrator.pipeline import guards_for
from orchestrator.scenario import BUILTIN_DIR, bounding_box, formation_radius, load_scenario

TESTS = Path(__file__).resolve().parent
MASTER_FMUS = {"counter": "mt_counter.py", "gain": "mt_gain.py", "discrete": "mt_discrete.py"}
H = 0.05


@pytest.fixture(scope="module")
def trivial(tmp_path_factory) -> dict[str, Path]:
    dest = tmp_path_factory.mktemp("guard_fmus")
    return {name: Path(FmuBuilder.build_FMU(TESTS / "master_fmus" / script, dest=dest))
            for name, script in MASTER_FMUS.items()}


def build_fault_fmu(script: str, dest: Path) -> Path:
    return Path(FmuBuilder.build_FMU(TESTS / "fault_fmus" / script, dest=dest,
                                     project_files=[REPO_ROOT / "wmr", REPO_ROOT / "controllers", REPO_ROOT / "fmus"],
                                     **MODEL_OPTIONS))


# --------------------------------------------------------------------------- the master's guards
@pytest.mark.integration
def test_a_bound_stops_the_run_before_the_value_is_recorded(trivial, monkeypatch):
    extracted = []
    real_extract = master_module.extract
    monkeypatch.setattr(master_module, "extract",
                        lambda p, unzipdir=None: extracted.append(real_extract(p, unzipdir=unzipdir)) or extracted[-1])
    master = Master([ComponentSpec("s", trivial["counter"])], [], 0.5, 10.0,
                    guards=[Bound("s", "y", -1.0, 5.0, "counter 's' ran away")])
    assert master.columns == ["time", "s.y"]  # a guarded output is recorded
    with pytest.raises(GuardError) as info:
        master.run()
    error = info.value
    assert isinstance(error, MasterError) and error.component == "s" and error.time == 3.0
    assert str(error) == ("run stopped at t=3 s by a sanity guard: counter 's' ran away: s.y = 6 is outside [-1, 5]")
    rec = error.result.recorder
    np.testing.assert_array_equal(rec.column("s.y"), np.arange(6.0))  # 0..5 recorded, 6 not
    assert error.result.steps == 5 and not error.result.completed
    assert extracted and not any(Path(d).exists() for d in extracted)  # freed and cleaned up normally


@pytest.mark.integration
def test_non_finite_outputs_are_never_recorded(trivial):
    components = [ComponentSpec("s", trivial["counter"]), ComponentSpec("g", trivial["gain"], {"k": 1e308})]
    connections = [Connection("s", "y", "g", "u")]
    with pytest.raises(GuardError, match=r"t=0\.3 s.*output g\.y is inf: not finite, so not recorded") as info:
        Master(components, connections, 0.1, 1.0, record=[("g", "y")]).run()  # g.y = 1e308 * 2 = inf at t = 0.3
    rec = info.value.result.recorder
    assert np.isfinite(rec.data).all() and rec.time[-1] == pytest.approx(0.2)
    unguarded = Master(components, connections, 0.1, 1.0, record=[("g", "y")], check_finite=False).run().recorder
    assert np.isinf(unguarded.column("g.y")[-1])  # the guard is what kept it out


@pytest.mark.integration
def test_a_streak_counts_consecutive_points_only(trivial):
    components = [ComponentSpec("a", trivial["discrete"]), ComponentSpec("g", trivial["gain"], {"k": 0.0})]
    # a.odd alternates 0, 1, 0, ...: never two 1s in a row; g.y stays 0
    alternating = Master(components, [], 0.5, 5.0, guards=[Streak("a", "odd", 1.0, 1, "a stuck")])
    assert alternating.run().completed
    with pytest.raises(GuardError, match=r"g stuck: g\.y = 0 at all of the last 4 communication points "
                                         r"\(t=0 s to 1\.5 s; at most 3 allowed\)") as info:
        Master(components, [], 0.5, 5.0, guards=[Streak("g", "y", 0.0, 3, "g stuck")]).run()
    assert info.value.time == 1.5 and info.value.result.steps == 2


@pytest.mark.integration
@pytest.mark.parametrize("guard, words", [
    (Bound("s", "nope", 0.0, 1.0), ["guard s.nope", "no variable"]),
    (Bound("x", "y", 0.0, 1.0), ["unknown component 'x'"]),
    (Bound("s", "y", 1.0, 0.0), ["low <= high"]),
    (Bound("s", "y", math.nan, 1.0), ["low <= high"]),
    (Streak("s", "y", 1.0, 0), ["max_steps >= 1"]),
    (Streak("s", "y", math.inf, 3), ["finite value"]),
    (("s", "y"), ["Bound or Streak"]),
])
def test_bad_guards_are_rejected_before_loading(trivial, guard, words):
    with pytest.raises(ValueError) as info:
        Master([ComponentSpec("s", trivial["counter"])], [], 0.5, 1.0, guards=[guard])
    for word in words:
        assert word in str(info.value)


# --------------------------------------------------------------------------- the scenario's box
def test_the_bounding_box_holds_the_scene_plus_the_margin(tmp_path):
    s = load_scenario("paper")
    x_min, x_max, y_min, y_max = bounding_box(s)
    grow = 50.0 + formation_radius(s)
    assert (x_min, x_max) == pytest.approx((-1.25 - 1.5 - grow, 1.6 + 1.5 + grow))
    assert (y_min, y_max) == pytest.approx((-2.702 - grow, 4.8 + grow))
    tight = load_scenario(_scenario(tmp_path, "bounding_box_margin = 1\nmax_fallback_time = 0.25"))
    assert bounding_box(tight)[3] == pytest.approx(4.8 + 1.0 + formation_radius(s))
    guards = guards_for(tight)
    assert [(g.component, g.variable) for g in guards[:2]] == [("robot1", "x"), ("robot1", "y")]
    assert [(g.component, g.max_steps) for g in guards if isinstance(g, Streak)] == \
        [("robot1_controller", 5), ("robot2_controller", 5), ("robot3_controller", 5)]


# --------------------------------------------------------------------------- whole runs
def _scenario(tmp_path: Path, simulation: str, extra: str = "") -> Path:
    text = (BUILTIN_DIR / "paper.toml").read_text().replace("[simulation]\n", f"[simulation]\n{simulation}\n", 1)
    f = tmp_path / "scenario.toml"
    f.write_text(text + extra)
    return f


def _failed_run(capsys, argv, fmus=None):
    """Run the CLI (with ``fmus`` instead of the built FMUs, if given); return the stderr line."""
    patch = mock.patch.object(cli, "build", return_value=fmus) if fmus else mock.patch.object(cli, "build", wraps=cli.build)
    with patch:
        code = cli.main(["run", "--quiet", *argv])
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert code == 1 and len(lines) == 1 and "Traceback" not in err, err
    assert lines[0].startswith("formation: run failed: run stopped at t=")
    return lines[0]


def _check_results(out: Path, line: str) -> RunTable:
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["completed"] is False
    assert metrics["error"] in line
    table = RunTable.from_csv(out / "trajectories.csv")
    assert np.isfinite(table.data).all() and np.isfinite(table.time).all()
    np.testing.assert_allclose(table.time, H * np.arange(len(table)), atol=1e-9)
    assert metrics["final_time"] == pytest.approx(table.time[-1])
    return table


@pytest.mark.slow
@pytest.mark.integration
def test_a_robot_leaving_the_bounding_box_stops_the_run(fmu_dir, tmp_path, capsys):
    """A huge disturbance torque on robot 1 drives it out of the (default, 50 m) box."""
    extra = '[[disturbances]]\nrobot = "robot1"\nstart = 1.0\nstop = 60.0\ntorque = [20.0, 20.0]\n'
    f = _scenario(tmp_path, "stop_time = 20.0", extra)
    out = tmp_path / "out"
    line = _failed_run(capsys, ["--scenario", str(f), "--out", str(out), "--fmu-dir", str(fmu_dir)])
    assert "robot 'robot1' left the bounding box" in line and "bounding_box_margin = 50 m" in line
    assert "robot1.x = " in line or "robot1.y = " in line
    table = _check_results(out, line)
    x_min, x_max, y_min, y_max = bounding_box(load_scenario(f))
    x, y = table.column("robot1.x"), table.column("robot1.y")
    assert ((x >= x_min) & (x <= x_max) & (y >= y_min) & (y <= y_max)).all()
    t_trip = float(line.split("run stopped at t=")[1].split(" s")[0])
    assert 1.0 < t_trip < 20.0 and table.time[-1] == pytest.approx(t_trip - H)
    assert max(abs(x[-1]), abs(y[-1])) > 40.0  # it was on its way out
    assert (out / "trajectory.png").is_file()


@pytest.mark.slow
@pytest.mark.integration
def test_a_non_finite_robot_state_stops_the_run(built_fmus, tmp_path, capsys):
    fmus = dict(built_fmus, Robot=build_fault_fmu("nan_robot_fmu.py", tmp_path / "fmus"))
    out = tmp_path / "out"
    line = _failed_run(capsys, ["--out", str(out), "--stop-time", "3"], fmus)
    assert line.startswith("formation: run failed: run stopped at t=1 s by a sanity guard: output robot1.x is nan")
    assert "(and 2 other outputs)" in line  # robot2.x and robot3.x
    table = _check_results(out, line)
    assert table.time[-1] == pytest.approx(0.95)
