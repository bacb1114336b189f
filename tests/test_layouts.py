"""Random layouts (orchestrator.layouts) and ``formation scenario``."""
import math
import tomllib

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from orchestrator import cli, layouts
from orchestrator.scenario import BUILTIN_DIR, MAX_OBSTACLES, MAX_ROBOTS, load_scenario, scenario_from_dict
from orchestrator.layouts import random_text
from wmr import planner
from wmr.config import PlannerConfig


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), robots=st.integers(1, MAX_ROBOTS),
       obstacles=st.one_of(st.none(), st.integers(0, MAX_OBSTACLES)))
def test_every_random_scenario_loads(seed, robots, obstacles):
    """Whatever the seed and counts, the document is a valid scenario (through its TOML text too),
    with the counts asked for and the robots near their slots."""
    doc = layouts.random_scenario(seed, robots, obstacles)
    s = scenario_from_dict(tomllib.loads(random_text(seed, robots, obstacles)), "random")
    assert s == scenario_from_dict(doc, "random")
    assert len(s.robots) == robots
    if obstacles is None:
        assert layouts.OBSTACLE_COUNT[0] <= len(s.obstacles) <= layouts.OBSTACLE_COUNT[1]
    else:
        assert len(s.obstacles) == obstacles
    x, y, h = s.planner.start
    for spec in s.robots:
        c, sn = math.cos(h), math.sin(h)
        ox, oy = spec.offset
        slot = (x + c * ox - sn * oy + s.robot.com_offset * c, y + sn * ox + c * oy + s.robot.com_offset * sn)
        assert 0.0 < math.dist(slot, spec.initial_pose[:2]) <= layouts.POSE_SCATTER + 1e-3


@pytest.mark.parametrize("seed", range(30))
def test_layout_geometry(seed):
    """Start and goal 6-10 m apart, the start heading within 0.4 rad of the goal's direction,
    the first obstacle on the straight line, every grown obstacle clear of the start turns
    and of the goal; the paper's robots and formation."""
    s = scenario_from_dict(layouts.random_scenario(seed), "x")
    (x, y, h), goal = s.planner.start, s.planner.goal
    assert layouts.DISTANCE[0] - 0.01 <= math.dist((x, y), goal) <= layouts.DISTANCE[1] + 0.01
    direction = math.atan2(goal[1] - y, goal[0] - x)
    assert abs((h - direction + math.pi) % (2 * math.pi) - math.pi) <= layouts.HEADING_SPREAD + 0.002
    first = s.obstacles[0]
    u = np.subtract(goal, (x, y)) / math.dist((x, y), goal)
    rel = np.subtract(first.center, (x, y))
    assert abs(u[0] * rel[1] - u[1] * rel[0]) <= 0.6 * first.radius + 1e-3  # distance from the line
    paper = load_scenario("paper")
    assert s.robot == paper.robot and [r.offset for r in s.robots] == [r.offset for r in paper.robots]
    offsets = np.array([r.offset for r in s.robots])
    grow = planner.disc_radius(offsets, s.robot) + PlannerConfig().margin
    rho = planner.start_turn_radius(offsets, s.robot)
    for o in s.obstacles:
        for side in (1, -1):
            turn = (x - side * rho * math.sin(h), y + side * rho * math.cos(h))
            assert math.dist(o.center, turn) >= o.radius + grow + rho - 2e-3
        assert math.dist(o.center, goal) >= o.radius + grow + layouts.GOAL_ROOM - 2e-3


def test_other_robot_counts_take_a_regular_polygon():
    for n in (1, 2, 5, 8):
        offsets = layouts.formation_offsets(n)
        np.testing.assert_allclose(np.hypot(offsets[:, 0], offsets[:, 1]), 0.0 if n == 1 else layouts.POLYGON_RADIUS)
        if n > 1:
            np.testing.assert_allclose(offsets[0], (layouts.POLYGON_RADIUS, 0.0))


def test_same_seed_same_layout_other_seed_other_layout():
    assert layouts.random_scenario(7) == layouts.random_scenario(7)
    assert layouts.random_scenario(7) != layouts.random_scenario(8)


@pytest.mark.parametrize("kwargs,key", [({"seed": -1}, "seed"), ({"seed": 1.5}, "seed"), ({"seed": 1, "robots": 0}, "robots"),
                                        ({"seed": 1, "robots": 9}, "robots"), ({"seed": 1, "obstacles": 33}, "obstacles"),
                                        ({"seed": True}, "seed")])
def test_bad_arguments_are_refused(kwargs, key):
    with pytest.raises(ValueError, match=f"^{key}: expected an integer"):
        layouts.random_scenario(**kwargs)


# --------------------------------------------------------------------------- the command
def run(argv, capsys):
    code = cli.main(argv)
    out, err = capsys.readouterr()
    return code, out, err


def test_scenario_random_prints_a_scenario_that_loads(capsys):
    code, out, err = run(["scenario", "random", "--seed", "5", "--robots", "4", "--obstacles", "3"], capsys)
    assert code == 0 and err == ""
    s = scenario_from_dict(tomllib.loads(out), "stdout")
    assert len(s.robots) == 4 and len(s.obstacles) == 3
    assert s == scenario_from_dict(layouts.random_scenario(5, 4, 3), "stdout")


def test_scenario_random_writes_the_file_that_formation_run_reads(tmp_path, capsys):
    f = tmp_path / "layout.toml"
    code, out, _ = run(["scenario", "random", "--seed", "11", "--out", str(f)], capsys)
    assert code == 0 and out == ""
    assert load_scenario(f) == scenario_from_dict(layouts.random_scenario(11), str(f))


def test_scenario_show_prints_the_builtin(capsys):
    code, out, _ = run(["scenario", "show", "paper"], capsys)
    assert code == 0
    assert out == (BUILTIN_DIR / "paper.toml").read_text()
    assert scenario_from_dict(tomllib.loads(out), "x") == scenario_from_dict(
        tomllib.loads((BUILTIN_DIR / "paper.toml").read_text()), "x")


@pytest.mark.parametrize("argv,needle", [
    (["scenario", "random"], "--seed"),
    (["scenario", "random", "--seed", "-3"], "--seed"),
    (["scenario", "random", "--seed", "x"], "--seed"),
    (["scenario", "random", "--seed", "1", "--robots", "9"], "--robots"),
    (["scenario", "random", "--seed", "1", "--obstacles", "40"], "--obstacles"),
    (["scenario", "show", "moon"], "built-in: paper"),
    (["scenario"], "random,show"),
    (["scenario", "fly"], "invalid choice"),
])
def test_bad_options_exit_2_with_one_line(capsys, argv, needle):
    code, out, err = run(argv, capsys)
    assert code == 2 and out == ""
    assert len(err.strip().splitlines()) == 1 and needle in err


def test_an_unwritable_out_exits_2_and_writes_nothing(tmp_path, capsys):
    f = tmp_path / "missing" / "x.toml"
    code, _, err = run(["scenario", "random", "--seed", "1", "--out", str(f)], capsys)
    assert code == 2 and "--out" in err and len(err.strip().splitlines()) == 1
    assert not f.parent.exists()


# --------------------------------------------------------------------------- moving obstacles
@pytest.mark.parametrize("seed", range(12))
def test_moving_obstacles_cross_the_path_and_leave_the_layout_as_it_was(seed):
    """1 to 3 moving obstacles, up to 0.3 m/s, each through a point of the static plan's path that the
    virtual centre passes within CROSS_OFFSET s of the obstacle; the fixed layout is the seed's static one."""
    static = layouts.random_scenario(seed)
    doc = layouts.random_scenario(seed, moving=None)
    fixed = len(static["obstacles"])
    assert doc["obstacles"][:fixed] == static["obstacles"] and {**doc, "obstacles": None} == {**static, "obstacles": None}
    s = scenario_from_dict(doc, "random")
    moving = [o for _, o in s.moving_obstacles()]
    assert layouts.MOVING_COUNT[0] <= len(moving) <= layouts.MOVING_COUNT[1] and len(s.obstacles) == fixed + len(moving)
    plan = planner.plan_cached(*s.planner_arguments())
    t = np.arange(0.0, plan.arrival_time, 0.05)
    c = plan.trajectory.sample(t)
    centre = np.stack([c["x"], c["y"]], axis=-1)
    for o in moving:
        assert 0.1 - 1e-3 <= math.hypot(*o.velocity) <= 0.3 + 1e-3
        assert layouts.MOVING_RADIUS[0] <= o.radius <= layouts.MOVING_RADIUS[1]
        v = np.asarray(o.velocity)
        rel = centre - np.asarray(o.center)
        along = rel @ v / (v @ v)  # when the obstacle is nearest each point of the path
        miss = np.hypot(*(rel - along[:, None] * v).T)
        on_line = miss <= 0.02 + 0.05 * plan.trajectory.law.speed  # its line crosses the path here (samples 0.05 s apart)
        assert np.any(on_line)
        # at one of these crossings it is there when the centre is
        assert np.min(np.abs(along - t)[on_line]) <= layouts.CROSS_OFFSET + 0.5
    assert layouts.random_scenario(seed, moving=2)["obstacles"][fixed:] != []
    assert len(layouts.random_scenario(seed, moving=2)["obstacles"]) == fixed + 2


def test_moving_count_is_checked_and_the_cli_writes_it(capsys):
    with pytest.raises(ValueError, match="moving"):
        layouts.random_scenario(1, moving=9)
    assert cli.main(["scenario", "random", "--seed", "3", "--moving", "2"]) == 0
    out = capsys.readouterr().out
    assert out.startswith("# Random layout: formation scenario random --seed 3 --robots 3 --moving 2\n")
    assert len(scenario_from_dict(tomllib.loads(out), "x").moving_obstacles()) == 2
