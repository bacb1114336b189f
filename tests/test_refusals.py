"""Well-typed scenarios that cannot be a formation are refused when the Scenario is built:
exit status 2, one line naming the file and the key, nothing created (no output folder, no FMU build).

Each case used to run: to the end with robots sitting on each other, or into a crash
(docs/robustness.md).
"""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from orchestrator.scenario import ScenarioError, scenario_from_dict
from test_fuzz_inputs import FILE, PAPER, assert_bad_input, changed, mutated, to_toml

REPO = Path(__file__).resolve().parent.parent


def same_slot_for_everyone() -> dict:
    doc = mutated(("robots", 0, "offset"), [0.5, 0.0])
    for robot in doc["robots"]:
        robot["offset"] = [0.5, 0.0]
    return doc


# --------------------------------------------------------------------------- slots
def test_robots_given_one_slot_are_refused():
    line = assert_bad_input(to_toml(same_slot_for_everyone()), "robots[2].offset")
    assert "0.4 m (2 * body_radius + planner.margin)" in line and "robots[1] (robot1)" in line
    assert "(it is 0 m)" in line


def test_slots_closer_than_two_bodies_and_the_margin_are_refused():
    # robot2's slot 0.35 m from robot1's (0.104, 0.136): bodies 0.3 m across, margin 0.1 m
    near = mutated(("robots", 1, "offset"), [0.104 + 0.35, 0.136])
    assert "(it is 0.35 m)" in assert_bad_input(to_toml(near), "robots[2].offset")
    wider = changed(near, ("planner", "margin"), 0.0)  # without the margin they fit
    assert len(scenario_from_dict(wider, FILE).robots) == 3
    # and a margin that the paper's slots (1.14 m apart at the closest) cannot hold
    line = assert_bad_input(to_toml(mutated(("planner", "margin"), 0.9)), "robots[2].offset")
    assert "1.2 m" in line


def test_a_body_radius_that_does_not_fit_the_slots_or_the_initial_poses_is_refused():
    spread = mutated(("robot", "body_radius"), 0.55)  # slots 1.14 m apart < 2 * 0.55 + 0.1
    for k, pose in enumerate([[-3.0, -4.0, 0.0], [0.0, -5.0, 0.0], [3.0, -4.0, 0.0]]):
        spread["robots"][k]["initial_pose"] = pose
    assert "1.2 m" in assert_bad_input(to_toml(spread), "robots[2].offset")
    # at the paper's initial poses (robot1 and robot3 0.735 m apart) the bodies already overlap
    assert_bad_input(to_toml(mutated(("robot", "body_radius"), 0.55)), "robots[3].initial_pose")


@pytest.mark.slow
def test_the_slot_check_through_a_real_process_creates_nothing(tmp_path):
    """The issue's first case, three robots at offset [0.5, 0.0], as `python -m orchestrator.cli run`."""
    scenario = tmp_path / "same.toml"
    scenario.write_text(to_toml(same_slot_for_everyone()), encoding="utf-8")
    env = dict(os.environ, PYTHONPATH=str(REPO))
    done = subprocess.run([sys.executable, "-m", "orchestrator.cli", "run", "--scenario", str(scenario), "--out",
                           str(tmp_path / "out"), "--fmu-dir", str(tmp_path / "fmus")],
                          capture_output=True, text=True, env=env, cwd=tmp_path, timeout=120)
    assert done.returncode == 2 and done.stdout == ""
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and f"{scenario}: robots[2].offset: expected a slot" in lines[0]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["same.toml"]


# --------------------------------------------------------------------------- controllers
@pytest.mark.parametrize("d", [0.0, 1e-9, 5e-324])
def test_feedback_linearisation_without_a_centre_of_mass_offset_is_refused(d):
    """d = 0 made the fl controller's first step fail with 'Singular matrix'; 1e-9 m is singular
    to half the working precision."""
    line = assert_bad_input(to_toml(mutated(("robot", "com_offset"), d)), "robot.com_offset")
    assert "fl controller" in line and "singular at d = 0" in line


def test_the_other_controllers_take_a_centre_of_mass_on_the_axle():
    doc = changed(mutated(("robot", "com_offset"), 0.0), ("controller", "kind"), "nmpc")
    assert scenario_from_dict(doc, FILE).robot.com_offset == 0.0
    with pytest.raises(ScenarioError, match="robot.com_offset"):  # switching to fl on the command line
        scenario_from_dict(doc, FILE).with_overrides(controller_kind="fl")
    assert_bad_input(to_toml(doc), "robot.com_offset", extra=("--controller", "fl"))


@pytest.mark.parametrize("kind", ["mpc", "laguerre", "nmpc"])
def test_an_mpc_without_a_weight_on_the_position_error_is_refused(kind):
    """q = 0 on x and y: NMPC's robots never moved, the linear MPC's drove into an obstacle."""
    doc = changed(mutated(("controller", "kind"), kind), ("controller", "q"), [0.0, 0.0, 50.0, 0.05, 0.05])
    assert "q[1] (x) and q[2] (y) > 0" in assert_bad_input(to_toml(doc), "controller.q")
    assert_bad_input(to_toml(changed(doc, ("controller", "q"), [110.0, 0.0, 50.0, 0.05, 0.05])), "controller.q")


def test_more_laguerre_functions_than_horizon_samples_are_refused():
    """20 functions over 2 samples: the solver failed at every sample and the guard stopped the run."""
    doc = changed(changed(mutated(("controller", "kind"), "laguerre"), ("controller", "horizon"), 2),
                  ("controller", "laguerre_terms"), 20)
    doc["controller"]["control_horizon"] = 2
    assert "at most horizon = 2 Laguerre functions" in assert_bad_input(to_toml(doc), "controller.laguerre_terms")
    doc["controller"]["laguerre_terms"] = 2
    assert scenario_from_dict(doc, FILE).controller.laguerre_terms == 2
    # the same settings are fine for another kind (the key is only read by laguerre)
    doc["controller"].update(kind="mpc", laguerre_terms=20)
    assert scenario_from_dict(doc, FILE).controller.kind == "mpc"


def test_the_paper_scenario_is_accepted_by_every_check():
    for kind in ("fl", "mpc", "laguerre", "nmpc"):
        assert scenario_from_dict(changed(PAPER, ("controller", "kind"), kind), FILE).controller.kind == kind
