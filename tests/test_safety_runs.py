"""The issue's unsafe runs through real FMUs: each ends with its verdict in metrics.json and a plain
first summary line (the refused ones are in tests/test_refusals.py).

The CSV each run writes is read back and checked against the verdict: the verdict is the
recording's, computed from the true states and the commanded torques.
"""
from __future__ import annotations

import json

import numpy as np
import pytest

from orchestrator import cli
from orchestrator.results.metrics import RunTable
from test_fuzz_inputs import changed, mutated, to_toml

pytestmark = pytest.mark.integration


def run(doc: dict, tmp_path, fmu_dir, capsys, *extra: str) -> tuple[dict, list[str], RunTable]:
    scenario = tmp_path / "scenario.toml"
    scenario.write_text(to_toml(doc), encoding="utf-8")
    out = tmp_path / "out"
    code = cli.main(["run", "--quiet", "--scenario", str(scenario), "--out", str(out), "--fmu-dir", str(fmu_dir),
                     *extra])
    lines = capsys.readouterr().out.splitlines()
    assert code == 0, lines  # the run completes: an unsafe run is a result, not a failure
    return json.loads((out / "metrics.json").read_text()), lines, RunTable.from_csv(out / "trajectories.csv")


def wheel_speeds(table: RunTable) -> np.ndarray:
    return np.stack([table.column(f"robot{i}.w{s}") for i in (1, 2, 3) for s in "RL"], axis=-1)


@pytest.mark.slow
def test_a_robot_starting_across_an_obstacle_from_its_slot_reaches_the_goal_but_not_safely(tmp_path, fmu_dir, capsys):
    """robot3 starts at (-1.25, 3.2), beyond obstacles[1] (centre (-1.25, 1.3), radius 1.5) from its slot:
    without the controllers' avoidance it drives through the obstacle, then the formation reaches the goal."""
    doc = changed(mutated(("robots", 2, "initial_pose"), [-1.25, 3.2, -1.57]), ("controller", "avoidance"), False)
    m, lines, table = run(doc, tmp_path, fmu_dir, capsys)
    assert m["completed"] and m["goal_reached"] is True
    assert m["collision_free"] is False and m["safe"] is False
    assert m["first_collision"]["robot"] == "robot3" and m["first_collision"]["with"] == "obstacles[1]"
    assert m["limits_respected"] == {"torque": True, "wheel_speed": True}
    assert lines[0].startswith("REACHED THE GOAL BUT NOT SAFE: robot3 hit obstacles[1] at t = ")
    # the contact time is where robot3's centre comes within 1.5 + 0.15 m of the obstacle's centre
    distance = np.hypot(table.column("robot3.x") + 1.25, table.column("robot3.y") - 1.3)
    k = int(np.argmax(distance <= 1.65))
    assert table.time[k - 1] < m["first_collision"]["time"] <= table.time[k]
    assert m["min_obstacle_clearance"] == pytest.approx(distance.min() - 1.65, abs=0.01)


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["nmpc", "mpc", "laguerre", "fl"])
def test_with_avoidance_the_robot_started_across_an_obstacle_keeps_clear_of_it(tmp_path, fmu_dir, capsys, kind):
    """The same start with [controller] avoidance = true: robot3's body never touches an obstacle
    (its controller holds it at the obstacle's edge; its slot lies beyond), and the slack it reports
    is recorded."""
    doc = changed(changed(mutated(("robots", 2, "initial_pose"), [-1.25, 3.2, -1.57]), ("controller", "avoidance"),
                          True), ("controller", "kind"), kind)
    m, lines, table = run(doc, tmp_path, fmu_dir, capsys)
    assert m["completed"] and m["min_obstacle_clearance"] > 0.0, lines[:6]
    assert m["limits_respected"]["torque"] is True
    slack = table.column("robot3_controller.avoidance_slack")
    assert np.all(slack >= 0.0) and np.isfinite(slack).all()


@pytest.mark.slow
def test_a_large_disturbance_breaks_the_wheel_speed_limit_and_the_formation(tmp_path, fmu_dir, capsys):
    """[5, -5] N.m on robot1 from 10 s to 12 s: 20 times the torque limit, which the controller cannot counter."""
    doc = changed(mutated(("disturbances", 0, "torque"), [5.0, -5.0]), ("simulation", "stop_time"), 13.0)
    m, lines, table = run(doc, tmp_path, fmu_dir, capsys)
    assert m["limits_respected"] == {"torque": True, "wheel_speed": False}  # the disturbance is not the actuator's
    assert m["max_abs_wheel_speed"] == pytest.approx(np.abs(wheel_speeds(table)).max()) and m["max_abs_wheel_speed"] > 100
    assert m["max_abs_torque"] <= 0.25 * (1 + 1e-6)
    assert m["safe"] is False and m["collision_free"] is False and m["first_collision"]["time"] >= 10.0
    assert lines[0].startswith("GOAL NOT REACHED AND NOT SAFE: ") and "wheel-speed limit exceeded (" in lines[0]


@pytest.mark.slow
def test_a_one_second_step_breaks_the_wheel_speed_limit(tmp_path, fmu_dir, capsys):
    """The controllers sample once a second while the wheels reach 12 rad/s in 0.3 s."""
    m, lines, table = run(mutated(("simulation", "stop_time"), 4.0), tmp_path, fmu_dir, capsys, "--step-size", "1.0")
    assert m["step_size"] == 1.0 and m["limits_respected"]["wheel_speed"] is False
    assert m["max_abs_wheel_speed"] == pytest.approx(np.abs(wheel_speeds(table)).max()) and m["max_abs_wheel_speed"] > 12.1
    assert m["safe"] is False
    assert "NOT SAFE" in lines[0] and "wheel-speed limit exceeded" in lines[0] and "> 12 rad/s)" in lines[0]
