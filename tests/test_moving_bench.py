"""The moving-obstacle benchmark's pieces (orchestrator.bench.moving_bench): its scenarios, variants and
counts; the closed-loop runs themselves are its own business (a measurement, nothing asserted)."""
import pytest

from orchestrator.bench import moving_bench as mb
from orchestrator.layouts import random_scenario
from orchestrator.scenario import ScenarioError, scenario_from_dict


def test_scenarios_carry_the_kind_and_the_moving_obstacles(tmp_path):
    jobs, bad = mb.jobs_for([3, 4], "mpc", None, tmp_path)
    assert not bad and len(jobs) == 2 * len(mb.variants())
    for job in jobs:
        assert job.scenario.controller.kind == "mpc"
        assert 1 <= job.info["moving"] == len(job.scenario.moving_obstacles()) <= 3
        assert job.folder.parent.parent == tmp_path
    doc = mb.scenario_document(3, "fl", 2, None)
    assert doc["obstacles"] == random_scenario(3, moving=2)["obstacles"] and mb.AVOIDANCE_KEY not in doc["controller"]


def test_the_avoidance_key_is_passed_only_where_the_build_has_it():
    doc = mb.scenario_document(3, "fl", 1, True)
    assert doc["controller"][mb.AVOIDANCE_KEY] is True
    if mb.avoidance_available():
        assert [v for _, v in mb.variants()] == [True, False]
        assert scenario_from_dict(doc, "x").controller.avoidance is True
    else:  # the loader would refuse the key: the controllers run as they are, and the summary says so
        assert mb.variants() == (("avoidance off", None),)
        with pytest.raises(ScenarioError, match="avoidance"):
            scenario_from_dict(doc, "x")
        assert "no 'avoidance' key" in mb.summary([])[0]


def _record(seed, variant="avoidance off", **values):
    base = {"seed": seed, "variant": variant, "moving": 2, "run_status": "ok", "run_error": None, "goal_reached": True,
            "time_to_goal": 50.0, "collision_free": True, "first_collision": None, "min_obstacle_clearance": 0.3,
            "min_robot_gap": 0.8, "safe": True}
    return {**base, **values}


def test_the_summary_counts_each_kind_of_contact_apart():
    records = [_record(1), _record(2, min_obstacle_clearance=-0.01, collision_free=False,
                                   first_collision={"time": 12.5, "robot": "robot2", "with": "obstacles[5]"}),
               _record(3, min_robot_gap=-0.02, collision_free=False,
                       first_collision={"time": 3.0, "robot": "robot1", "with": "robot3"}),
               _record(4, goal_reached=False, time_to_goal=None), _record(5, run_status="failed", run_error="boom")]
    lines = [line for line in mb.summary(records) if not line.startswith("the [controller]")]
    assert lines[0] == ("avoidance off: 4 of 5 runs ran to their stop time; goal reached in 3, free of robot-obstacle "
                        "contact in 3, of robot-robot contact in 3, collision-free (both) in 2")
    assert lines[1] == "  min obstacle clearance [m]: smallest -0.010, median 0.300; time to goal [s]: median 50.0, max 50.0"
    assert "  seed 2 (2 moving): goal reached True, first contact robot2 with obstacles[5] at 12.50 s" in lines
    assert "  seed 5 (2 moving): failed (boom)" in lines and len(lines) == 2 + 4


def test_bad_arguments_exit_2(capsys):
    assert mb.main(["--seeds", "x"]) == 2
    assert "--seeds" in capsys.readouterr().err
