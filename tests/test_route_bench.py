"""The route benchmark's record and summary (a measurement script: nothing here times anything)."""
import json

import pytest

from orchestrator.bench import route_bench


def test_a_layouts_record_has_every_steps_fields():
    record = route_bench.evaluate(5, 3)
    assert record["seed"] == 5 and record["robots"] == 3 and 2 <= record["obstacles"] <= 6
    assert record["status"] == "planned" and record["reached_goal"]
    assert record["reference_length"] > 0 and record["plan_s"] > 0
    assert record["route_length"] <= record["path_length"] * 1.05
    assert record["path_length"] <= 1.3 * record["reference_length"]


def test_a_step_can_be_added():
    """A later step (e.g. a closed-loop simulation) sees the earlier steps' fields."""
    seen = {}

    def extra(s, record):
        seen.update(record)
        record["simulated"] = len(s.robots)

    record = route_bench.evaluate(5, 3, steps=route_bench.LAYOUT_STEPS + [extra])
    assert record["simulated"] == 3 and "path_length" in seen


def test_summary_counts_and_names_the_worst_seeds():
    records = [
        {"seed": 1, "status": "planned", "reached_goal": True, "path_length": 11.0, "reference_length": 10.0,
         "plan_s": 0.2},
        {"seed": 2, "status": "planned", "reached_goal": True, "path_length": 10.0, "reference_length": 10.0,
         "plan_s": 0.1},
        {"seed": 3, "status": "refused", "message": "no route", "reference_length": None, "plan_s": 0.05},
        {"seed": 4, "status": "refused", "message": "no route", "reference_length": 7.5, "plan_s": 0.05},
        {"seed": 5, "status": "failed", "message": "trapped", "reference_length": 9.0, "plan_s": 0.3},
    ]
    lines = route_bench.summary(records)
    text = "\n".join(lines)
    assert lines[0] == "plans that reached the goal: 2 of 5"
    assert "routes refused as impossible: 2 (an independent disc route existed for 1 of them)" in text
    assert "seed 4 refused although a disc route of 7.50 m exists" in text
    assert "other planning failures: 1" in text and "seed 5: trapped" in text
    assert "median 1.050, max 1.100; worst seeds: 1 (1.100), 2 (1.000)" in text
    assert "planning time [s]: median 0.100, max 0.300 (seeds 5 (0.300)" in text


def test_main_prints_the_summary_and_writes_json(tmp_path, capsys):
    out = tmp_path / "records.json"
    assert route_bench.main(["--seeds", "3,4", "--json", str(out)]) == 0
    text = capsys.readouterr().out
    assert "2 random layouts" in text and "plans that reached the goal: 2 of 2" in text
    assert [r["seed"] for r in json.loads(out.read_text())] == [3, 4]


def test_bad_options_exit_2(capsys):
    assert route_bench.main(["--seeds", "x-3"]) == 2
    assert "--seeds" in capsys.readouterr().err
    assert route_bench.main(["--robots", "9"]) == 2


@pytest.mark.parametrize("argv, option", [(["--json", "{f}/r.json"], "--json"), (["--json", "{d}"], "--json"),
                                          (["--simulate", "fl", "--out", "{f}/runs"], "--out"),
                                          (["--simulate", "fl", "--fmu-dir", "{f}"], "--fmu-dir")])
def test_bad_outputs_exit_2_before_anything_is_planned(tmp_path, capsys, argv, option):
    (tmp_path / "afile").write_text("x")
    (tmp_path / "adir").mkdir()
    argv = [a.format(f=tmp_path / "afile", d=tmp_path / "adir") for a in argv]
    assert route_bench.main(["--seeds", "3", *argv]) == 2
    out, err = capsys.readouterr()
    assert err.startswith(f"formation: {option} ") and len(err.strip().splitlines()) == 1 and out == "", err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["adir", "afile"]


@pytest.mark.slow
@pytest.mark.integration
def test_simulate_runs_every_planned_layout_in_closed_loop(built_fmus, tmp_path):
    """Two generated layouts through the run pipeline with fl: each run's safety verdicts land in its record."""
    records = [route_bench.evaluate(seed, 3) for seed in (3, 4)]
    route_bench.simulate(records, "fl", tmp_path, built_fmus, workers=2)
    for r in records:
        assert r["run_status"] == "ok" and r["goal_reached"] and r["collision_free"], r
        assert (tmp_path / f"seed_{r['seed']}" / "metrics.json").is_file()
        assert r["min_obstacle_clearance"] > 0 and r["min_robot_gap"] > 0
    text = "\n".join(route_bench.summary(records))
    assert "closed loop: 2 of 2 planned layouts ran to their stop time; goal reached in 2, collision-free in 2" in text
