"""Scenario files: the paper scenario, defaults, and one-line errors naming file and key."""
from __future__ import annotations

import dataclasses
import math
import pickle
import re
from pathlib import Path

import pytest

from orchestrator import scenario as scenario_module
from orchestrator.scenario import (
    BUILTIN_DIR,
    Disturbance,
    EstimatorConfig,
    NoiseConfig,
    Obstacle,
    RobotSpec,
    Scenario,
    ScenarioError,
    SimulationConfig,
    formation_radius,
    load_scenario,
    scenario_from_dict,
)
from controllers.registry import ControllerConfig
from wmr.config import PlannerConfig
from wmr.params import RobotParams

ROBOT_A = """
[[robots]]
name = "a"
offset = [0.5, 0.0]
initial_pose = [0.0, 0.0, 0.0]
"""
ROBOT_B = """
[[robots]]
name = "b"
offset = [-0.5, 0.0]
initial_pose = [0.0, 1.0, 0.0]
"""
PLANNER = """
[planner]
start = [0.0, 0.5, 0.0]
goal = [5.0, 5.0]
"""
MINIMAL = ROBOT_A + PLANNER


def write(tmp_path: Path, text: str, name: str = "bad.toml") -> Path:
    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    return path


def error_of(path, key: str | None = None) -> ScenarioError:
    """Load ``path``, expect a ScenarioError, check its one-line form and return it."""
    with pytest.raises(ScenarioError) as info:
        load_scenario(path)
    error = info.value
    message = str(error)
    assert len(message.splitlines()) == 1, message
    assert message.startswith(f"{path}: {error.key}: expected {error.expected}")
    if key is not None:
        assert error.key == key, message
    return error


def robots(n: int, spacing: float = 1.0) -> str:
    return "".join(
        f'[[robots]]\nname = "r{i}"\noffset = [0.0, {0.5 * i}]\ninitial_pose = [{i * spacing}, -3.0, 0.0]\n'
        for i in range(1, n + 1))


def obstacles(n: int) -> str:
    return "".join(f"[[obstacles]]\ncenter = [{10.0 + i}, 10.0]\nradius = 0.1\n" for i in range(n))


def table(name: str, body: str) -> str:
    return f"\n[{name}]\n{body}\n"


# --------------------------------------------------------------------------- the paper scenario
def test_paper_scenario_has_the_papers_numbers():
    s = load_scenario("paper")
    assert s.robot == RobotParams(mass=4.5, inertia=0.0572, half_track=0.125, wheel_radius=0.05,
                                  com_offset=0.11, max_torque=0.25, max_wheel_speed=12.0, body_radius=0.15)
    assert [r.name for r in s.robots] == ["robot1", "robot2", "robot3"]
    assert [r.offset for r in s.robots] == [(0.104, 0.136), (-0.712, -0.656), (-0.88, 0.88)]
    assert [r.initial_pose for r in s.robots] == [(-0.75, -1.3975, 0.327), (-0.398, -2.702, 0.799),
                                                  (-1.485, -1.397, 0.718)]
    assert s.planner.start == (-0.2, -1.5, 0.0)
    assert s.planner.goal == (2.2, 4.8)
    assert s.obstacles == (Obstacle((-1.25, 1.3), 1.5), Obstacle((0.5, 3.1), 1.0), Obstacle((1.6, 1.0), 1.5))
    assert s.disturbances == (Disturbance("robot1", 10.0, 12.0, (0.1, -0.1)),)
    assert s.noise == NoiseConfig()
    assert s.simulation == SimulationConfig(step_size=0.05, stop_time=None)
    c = s.controller
    assert (c.kind, c.horizon, c.formation_cost) == ("fl", 10, True)
    assert c.q == (110.0, 140.0, 50.0, 0.05, 0.05)
    assert c.p == (20.0, 30.0, 8.0, 0.012, 0.012)
    assert c.r == (2000.0, 2000.0)
    assert Path(s.source) == BUILTIN_DIR / "paper.toml"


def test_paper_file_leaves_unpublished_gains_to_the_dataclasses():
    s = load_scenario("paper")
    defaults = PlannerConfig()
    for name in ("xi", "eta", "n", "saturation_distance", "influence", "margin", "lookahead", "cruise_speed",
                 "ramp_time"):
        assert getattr(s.planner, name) == getattr(defaults, name)
    text = (BUILTIN_DIR / "paper.toml").read_text()
    assert not re.search(r"^\s*(xi|eta|kp|kd|kf|kfd|stop_time)\s*=", text, re.M)


def test_paper_loads_from_a_path_too():
    assert load_scenario(BUILTIN_DIR / "paper.toml") == load_scenario("paper")


def test_formation_radius_is_the_largest_offset():
    assert formation_radius(load_scenario("paper")) == pytest.approx(math.hypot(0.88, 0.88))


# --------------------------------------------------------------------------- defaults and types
def test_minimal_file_loads_with_defaults(tmp_path):
    s = load_scenario(write(tmp_path, MINIMAL, "minimal.toml"))
    assert s.simulation == SimulationConfig()
    assert s.simulation.stop_time is None
    assert s.robot == RobotParams()
    assert s.robots == (RobotSpec("a", (0.5, 0.0), (0.0, 0.0, 0.0)),)
    assert s.planner == PlannerConfig(start=(0.0, 0.5, 0.0), goal=(5.0, 5.0))
    assert s.obstacles == () and s.disturbances == ()
    assert s.noise == NoiseConfig(0.0, 0.0, 0.0, 0)
    assert s.controller == ControllerConfig()
    assert s.source == str(tmp_path / "minimal.toml")


def test_integers_are_accepted_for_float_fields(tmp_path):
    text = MINIMAL + table("robot", "mass = 5") + table("simulation", "stop_time = 30\nstep_size = 1")
    s = load_scenario(write(tmp_path, text))
    assert s.robot.mass == 5.0 and isinstance(s.robot.mass, float)
    assert s.simulation.stop_time == 30.0 and isinstance(s.simulation.stop_time, float)
    assert s.robots[0].initial_pose == (0.0, 0.0, 0.0)
    assert all(isinstance(v, float) for v in s.robots[0].initial_pose)


def test_every_key_can_be_set(tmp_path):
    text = MINIMAL + obstacles(2) + """
[simulation]
step_size = 0.02
stop_time = 40.0
settle_time = 0
stepping = "gauss-seidel"

[noise]
position_std = 0.01
heading_std = 0.02
wheel_speed_std = 0.1
seed = 42

[controller]
kind = "nmpc"
horizon = 20
formation_cost = false
margin_sigmas = 2
kp = 3.0

[estimator]
kind = "ekf"
position_std = 0.02
torque_std = 0.01

[[disturbances]]
robot = "a"
start = 0
stop = 1.5
torque = [0.1, 0]
"""
    s = load_scenario(write(tmp_path, text))
    assert s.simulation == SimulationConfig(0.02, 40.0, 0.0, "gauss-seidel")
    assert s.noise == NoiseConfig(0.01, 0.02, 0.1, 42)
    assert (s.controller.kind, s.controller.horizon, s.controller.formation_cost, s.controller.kp) == \
        ("nmpc", 20, False, 3.0)
    assert s.controller.margin_sigmas == 2.0
    assert s.estimator == EstimatorConfig(kind="ekf", position_std=0.02, torque_std=0.01)
    assert s.disturbances == (Disturbance("a", 0.0, 1.5, (0.1, 0.0)),)
    assert len(s.obstacles) == 2


def test_limits_are_inclusive(tmp_path):
    text = robots(8) + obstacles(32) + PLANNER.replace("[0.0, 0.5, 0.0]", "[0.0, -5.0, 0.0]")
    s = load_scenario(write(tmp_path, text))
    assert len(s.robots) == 8 and len(s.obstacles) == 32


def test_touching_discs_are_allowed(tmp_path):
    # exactly 2 * body_radius apart, and exactly radius + body_radius from an obstacle
    text = ROBOT_A + ROBOT_B.replace("[0.0, 1.0, 0.0]", "[0.5, 0.0, 0.0]") + PLANNER \
        + "[[obstacles]]\ncenter = [-2.0, 0.0]\nradius = 1.75\n" + table("robot", "body_radius = 0.25")
    assert len(load_scenario(write(tmp_path, text)).robots) == 2


def test_fields_added_to_the_records_are_accepted(monkeypatch, tmp_path):
    @dataclasses.dataclass(frozen=True)
    class LaterPlanner(PlannerConfig):
        new_gain: float = 0.5
        new_count: int = 3

    monkeypatch.setitem(scenario_module._TABLE_RECORDS, "planner", LaterPlanner)
    monkeypatch.setattr(scenario_module, "PlannerConfig", LaterPlanner)
    s = load_scenario(write(tmp_path, MINIMAL.replace("goal =", "new_gain = 2\nnew_count = 7\ngoal =")))
    assert (s.planner.new_gain, s.planner.new_count) == (2.0, 7)
    error = error_of(write(tmp_path, MINIMAL.replace("goal =", "new_count = 7.0\ngoal =")), "planner.new_count")
    assert error.expected == "an integer"


def test_scenario_from_dict_names_the_source():
    data = {"robots": [{"name": "a", "offset": [0, 0], "initial_pose": [0, 0, 0]}],
            "planner": {"start": [0, 1, 0], "goal": [1, 1]}, "robot": {"mass": -1}}
    with pytest.raises(ScenarioError) as info:
        scenario_from_dict(data, "my-source")
    assert str(info.value) == "my-source: robot.mass: expected a finite number > 0, got -1.0"
    data["robot"] = {}
    assert scenario_from_dict(data, "my-source").source == "my-source"


def test_records_are_frozen():
    s = load_scenario("paper")
    with pytest.raises(dataclasses.FrozenInstanceError):
        s.robots = ()  # type: ignore[misc]
    with pytest.raises(dataclasses.FrozenInstanceError):
        s.simulation.step_size = 1.0  # type: ignore[misc]


# --------------------------------------------------------------------------- overrides
def test_with_overrides_replaces_and_keeps():
    s = load_scenario("paper")
    t = s.with_overrides(controller_kind="mpc", formation_cost=False, stop_time=20.0, step_size=0.1)
    assert (t.controller.kind, t.controller.formation_cost) == ("mpc", False)
    assert (t.simulation.stop_time, t.simulation.step_size) == (20.0, 0.1)
    assert t.controller.q == s.controller.q and t.robots == s.robots
    assert s.controller.kind == "fl" and s.simulation.stop_time is None
    assert s.with_overrides() == s


@pytest.mark.parametrize("overrides, key", [
    ({"controller_kind": "pid"}, "controller.kind"),
    ({"formation_cost": 1}, "controller.formation_cost"),
    ({"stop_time": 0.01}, "simulation.stop_time"),
    ({"stop_time": math.nan}, "simulation.stop_time"),
    ({"step_size": -0.1}, "simulation.step_size"),
    ({"step_size": 2.0, "stop_time": 1.0}, "simulation.stop_time"),
])
def test_with_overrides_is_validated(overrides, key):
    s = load_scenario("paper")
    with pytest.raises(ScenarioError) as info:
        s.with_overrides(**overrides)
    assert info.value.key == key
    assert str(info.value).startswith(f"{s.source}: {key}: expected ")


# --------------------------------------------------------------------------- the error type
def test_scenario_error_format():
    assert str(ScenarioError("f.toml", "a.b", "x", 3)) == "f.toml: a.b: expected x, got 3"
    assert str(ScenarioError("f.toml", "a.b", "x")) == "f.toml: a.b: expected x"
    assert str(ScenarioError("f.toml", "a.b", "x", "s")) == "f.toml: a.b: expected x, got 's'"
    assert isinstance(ScenarioError("f", "k", "x"), ValueError)
    error = ScenarioError("f.toml", "a\nb", "x\ny", "v")
    assert "\n" not in str(error)
    copy = pickle.loads(pickle.dumps(ScenarioError("f.toml", "a.b", "x", [1])))
    assert (copy.file, copy.key, copy.expected, copy.got, str(copy)) == ("f.toml", "a.b", "x", [1],
                                                                        "f.toml: a.b: expected x, got [1]")


# --------------------------------------------------------------------------- unreadable files
def test_missing_file(tmp_path):
    error = error_of(tmp_path / "nowhere.toml", "<file>")
    assert "nowhere.toml" in str(error)
    assert "paper" in error.expected  # the built-in names are offered


def test_missing_builtin_name_is_a_missing_file(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    error_of("papper", "<file>")


def test_directory_is_not_a_file(tmp_path):
    error_of(tmp_path, "<file>")


def test_not_utf8(tmp_path):
    path = tmp_path / "binary.toml"
    path.write_bytes(b"\xff\xfe[robots]\n")
    error_of(path, "<file>")


@pytest.mark.parametrize("text, location", [
    ("[[robots]\n", "line 1, column 9"),
    ("[planner]\ngoal = \n", "line 2, column 8"),
    ("[planner]\ngoal = [1, 2]\ngoal = [3, 4]\n", "line 3, column 14"),
    ('[planner]\ngoal = "open\n', "line 2, column 13"),
])
def test_invalid_toml_reports_the_location(tmp_path, text, location):
    error = error_of(write(tmp_path, text), location)
    assert error.expected.startswith("valid TOML (")


# --------------------------------------------------------------------------- the table of bad inputs
BAD = [
    # unknown tables and keys (typos)
    (MINIMAL + table("simulaton", "step_size = 0.1"), "simulaton"),
    (MINIMAL + "[[robot]]\nmass = 4.5\n", "robot"),
    ("step_size = 0.1\n" + MINIMAL, "step_size"),
    (MINIMAL + table("simulation", "stepsize = 0.1"), "simulation.stepsize"),
    (MINIMAL.replace("goal =", "etaa = 0.1\ngoal ="), "planner.etaa"),
    (MINIMAL.replace("goal =", "horizon = 5\ngoal ="), "planner.horizon"),
    (MINIMAL + "[planner.gains]\nxi = 1.0\n", "planner.gains"),
    (MINIMAL.replace('name = "a"', 'name = "a"\ncolour = "red"'), "robots[1].colour"),
    (MINIMAL + table("robot", "masss = 4.5"), "robot.masss"),
    (MINIMAL + table("noise", "sed = 1"), "noise.sed"),
    (MINIMAL + table("controller", "kindd = 'fl'"), "controller.kindd"),
    (MINIMAL + table("estimator", "torque = 0.1"), "estimator.torque"),
    (MINIMAL + "[[obstacles]]\ncentre = [3.0, 3.0]\nradius = 1.0\n", "obstacles[1].centre"),
    (MINIMAL + '[[disturbances]]\nrobot = "a"\nstart = 1\nstop = 2\ntorque = [0, 0]\nsize = 1\n',
     "disturbances[1].size"),
    # wrong types
    (MINIMAL + table("simulation", 'step_size = "0.05"'), "simulation.step_size"),
    (MINIMAL + table("simulation", "stepping = 1"), "simulation.stepping"),
    (MINIMAL + table("robot", "mass = true"), "robot.mass"),
    (MINIMAL + table("robot", "mass = [4.5]"), "robot.mass"),
    (MINIMAL + table("controller", "horizon = 10.0"), "controller.horizon"),
    (MINIMAL + table("controller", "horizon = true"), "controller.horizon"),
    (MINIMAL + table("controller", "formation_cost = 1"), "controller.formation_cost"),
    (MINIMAL + table("controller", 'formation_cost = "yes"'), "controller.formation_cost"),
    (MINIMAL + table("controller", "kind = 1"), "controller.kind"),
    (MINIMAL + table("controller", "q = [1, 2, 3]"), "controller.q"),
    (MINIMAL + table("noise", "seed = 1.5"), "noise.seed"),
    (MINIMAL + table("noise", "seed = false"), "noise.seed"),
    ("simulation = 3\n" + MINIMAL, "simulation"),
    (MINIMAL.replace('name = "a"', "name = 7"), "robots[1].name"),
    (MINIMAL.replace("[0.0, 0.0, 0.0]", "[0.0, 0.0]"), "robots[1].initial_pose"),
    (MINIMAL.replace("[0.0, 0.0, 0.0]", "[0.0, 0.0, true]"), "robots[1].initial_pose"),
    (MINIMAL.replace("[0.0, 0.0, 0.0]", '"origin"'), "robots[1].initial_pose"),
    (MINIMAL.replace("offset = [0.5, 0.0]", "offset = [0.5, 0.0, 0.0]"), "robots[1].offset"),
    (MINIMAL.replace("[0.0, 0.5, 0.0]", "[0.0, 0.5]"), "planner.start"),
    (MINIMAL.replace("[5.0, 5.0]", "5.0"), "planner.goal"),
    (MINIMAL + "[[obstacles]]\ncenter = [3.0, 3.0]\nradius = '1'\n", "obstacles[1].radius"),
    (MINIMAL + '[[disturbances]]\nrobot = 1\nstart = 1\nstop = 2\ntorque = [0, 0]\n', "disturbances[1].robot"),
    # NaN and infinities
    (MINIMAL.replace("goal =", "eta = nan\ngoal ="), "planner.eta"),
    (MINIMAL.replace("[5.0, 5.0]", "[nan, 5.0]"), "planner.goal"),
    (MINIMAL + table("robot", "mass = inf"), "robot.mass"),
    (MINIMAL + table("noise", "position_std = -inf"), "noise.position_std"),
    (MINIMAL + table("simulation", "stop_time = inf"), "simulation.stop_time"),
    (MINIMAL.replace("[0.0, 0.0, 0.0]", "[0.0, 0.0, -nan]"), "robots[1].initial_pose"),
    (MINIMAL + table("controller", "r = [inf, 1.0]"), "controller.r"),
    (MINIMAL + '[[disturbances]]\nrobot = "a"\nstart = 1\nstop = 2\ntorque = [nan, 0]\n',
     "disturbances[1].torque"),
    # out of range
    (MINIMAL + table("robot", "mass = 0"), "robot.mass"),
    (MINIMAL + table("robot", "inertia = -0.1"), "robot.inertia"),
    (MINIMAL + table("robot", "wheel_radius = 0.0"), "robot.wheel_radius"),
    (MINIMAL + table("robot", "body_radius = 0"), "robot.body_radius"),
    (MINIMAL + table("robot", "max_torque = -0.25"), "robot.max_torque"),
    (MINIMAL + table("noise", "heading_std = -0.01"), "noise.heading_std"),
    (MINIMAL + table("noise", "wheel_speed_std = -1"), "noise.wheel_speed_std"),
    (MINIMAL + table("noise", "seed = -1"), "noise.seed"),
    (MINIMAL + table("noise", "seed = 4294967296"), "noise.seed"),
    (MINIMAL + table("controller", "horizon = 0"), "controller.horizon"),
    (MINIMAL + table("controller", "horizon = 21"), "controller.horizon"),
    (MINIMAL + table("controller", 'kind = "pid"'), "controller.kind"),
    (MINIMAL + table("controller", "q = [1, 1, 1, 1, -1]"), "controller.q"),
    (MINIMAL + table("controller", "kp = 0"), "controller.kp"),
    (MINIMAL + table("controller", "margin_sigmas = -1"), "controller.margin_sigmas"),
    (MINIMAL + table("controller", "margin_sigmas = nan"), "controller.margin_sigmas"),
    (MINIMAL + table("estimator", 'kind = "kalman"'), "estimator.kind"),
    (MINIMAL + table("estimator", "kind = true"), "estimator.kind"),
    (MINIMAL + table("estimator", "torque_std = 0"), "estimator.torque_std"),
    (MINIMAL + table("estimator", "wheel_speed_std = -0.1"), "estimator.wheel_speed_std"),
    (MINIMAL + "[[estimator]]\nkind = 'ekf'\n", "estimator"),
    (MINIMAL + table("simulation", "step_size = 0"), "simulation.step_size"),
    (MINIMAL + table("simulation", "step_size = -0.05"), "simulation.step_size"),
    (MINIMAL + table("simulation", "stop_time = 0.01"), "simulation.stop_time"),
    (MINIMAL + table("simulation", "step_size = 0.5\nstop_time = 0.25"), "simulation.stop_time"),
    (MINIMAL + table("simulation", "settle_time = -1"), "simulation.settle_time"),
    (MINIMAL + table("simulation", 'stepping = "euler"'), "simulation.stepping"),
    (MINIMAL.replace("goal =", "cruise_speed = 0\ngoal ="), "planner.cruise_speed"),
    (MINIMAL.replace("goal =", "margin = -0.1\ngoal ="), "planner.margin"),
    (MINIMAL + "[[obstacles]]\ncenter = [3.0, 3.0]\nradius = 0\n", "obstacles[1].radius"),
    (MINIMAL + "[[obstacles]]\ncenter = [3.0, 3.0]\nradius = 1\n[[obstacles]]\ncenter = [3.0, -3.0]\nradius = -1\n",
     "obstacles[2].radius"),
    # required tables and keys
    (PLANNER, "robots"),
    ("robots = []\n" + PLANNER, "robots"),
    (PLANNER + "[robots]\nname = 'a'\n", "robots"),
    (ROBOT_A, "planner"),
    (ROBOT_A + "[planner]\nstart = [0.0, 0.5, 0.0]\n", "planner.goal"),
    (ROBOT_A + "[planner]\ngoal = [5.0, 5.0]\n", "planner.start"),
    (MINIMAL.replace('name = "a"\n', ""), "robots[1].name"),
    (MINIMAL.replace("offset = [0.5, 0.0]\n", ""), "robots[1].offset"),
    (MINIMAL.replace("initial_pose = [0.0, 0.0, 0.0]\n", ""), "robots[1].initial_pose"),
    (MINIMAL + "[[obstacles]]\nradius = 1.0\n", "obstacles[1].center"),
    (MINIMAL + '[[disturbances]]\nrobot = "a"\nstart = 1\nstop = 2\n', "disturbances[1].torque"),
    # counts and names
    (robots(9) + PLANNER, "robots"),
    (MINIMAL + obstacles(33), "obstacles"),
    (ROBOT_A + ROBOT_B.replace('"b"', '"a"') + PLANNER, "robots[2].name"),
    (MINIMAL.replace('name = "a"', 'name = ""'), "robots[1].name"),
    (MINIMAL.replace('name = "a"', 'name = "1st"'), "robots[1].name"),
    (MINIMAL.replace('name = "a"', 'name = "robot-1"'), "robots[1].name"),
    (MINIMAL.replace('name = "a"', 'name = "_a"'), "robots[1].name"),
    (MINIMAL.replace('name = "a"', 'name = "a b"'), "robots[1].name"),
    # disturbances
    (MINIMAL + '[[disturbances]]\nrobot = "z"\nstart = 1\nstop = 2\ntorque = [0, 0]\n', "disturbances[1].robot"),
    (MINIMAL + '[[disturbances]]\nrobot = "a"\nstart = 2\nstop = 1\ntorque = [0, 0]\n', "disturbances[1].stop"),
    (MINIMAL + '[[disturbances]]\nrobot = "a"\nstart = 2\nstop = 2\ntorque = [0, 0]\n', "disturbances[1].stop"),
    (MINIMAL + '[[disturbances]]\nrobot = "a"\nstart = -1\nstop = 2\ntorque = [0, 0]\n', "disturbances[1].start"),
    (MINIMAL + '[[disturbances]]\nrobot = "a"\nstart = 1\nstop = 2\ntorque = [0.1]\n', "disturbances[1].torque"),
    (MINIMAL + '[[disturbances]]\nrobot = "a"\nstart = 1\nstop = 2\ntorque = [0, 0]\n'
     '[[disturbances]]\nrobot = "a"\nstart = 3\nstop = 2\ntorque = [0, 0]\n', "disturbances[2].stop"),
    # geometry
    (MINIMAL + "[[obstacles]]\ncenter = [0.5, 0.0]\nradius = 1.0\n", "robots[1].initial_pose"),
    (MINIMAL + "[[obstacles]]\ncenter = [1.1, 0.0]\nradius = 1.0\n", "robots[1].initial_pose"),
    (ROBOT_A + ROBOT_B + PLANNER + "[[obstacles]]\ncenter = [0.0, 2.1]\nradius = 1.0\n", "robots[2].initial_pose"),
    (MINIMAL + "[[obstacles]]\ncenter = [5.0, 4.5]\nradius = 1.0\n", "planner.goal"),
    (MINIMAL + "[[obstacles]]\ncenter = [3.0, 3.0]\nradius = 1\n[[obstacles]]\ncenter = [-1.0, 0.0]\nradius = 0.9\n",
     "robots[1].initial_pose"),
    (ROBOT_A.replace("[0.0, 0.0, 0.0]", "[0.0, -2.0, 0.0]") + PLANNER
     + "[[obstacles]]\ncenter = [0.0, 1.0]\nradius = 0.6\n", "planner.start"),
    (ROBOT_A + ROBOT_B.replace("[0.0, 1.0, 0.0]", "[0.2, 0.2, 1.0]") + PLANNER, "robots[2].initial_pose"),
    (ROBOT_A + ROBOT_B + PLANNER + table("robot", "body_radius = 0.6"), "robots[2].initial_pose"),
]


@pytest.mark.parametrize("text, key", BAD, ids=[f"{i:02d}-{key}" for i, (_, key) in enumerate(BAD, 1)])
def test_bad_input_names_file_and_key(tmp_path, text, key):
    path = write(tmp_path, text, "scenario-under-test.toml")
    error = error_of(path, key)
    assert "scenario-under-test.toml" in str(error)
    assert f": {key}: expected " in str(error)


def test_unknown_key_lists_the_allowed_keys_and_a_suggestion(tmp_path):
    error = error_of(write(tmp_path, MINIMAL + table("simulation", "stepsize = 0.1")), "simulation.stepsize")
    for allowed in ("step_size", "stop_time", "settle_time", "stepping"):
        assert allowed in error.expected
    assert "did you mean 'step_size'" in error.expected


def test_key_in_the_wrong_table_says_where_it_belongs(tmp_path):
    error = error_of(write(tmp_path, MINIMAL.replace("goal =", "horizon = 5\ngoal =")), "planner.horizon")
    assert "[controller]" in error.expected


def test_unknown_table_lists_the_tables(tmp_path):
    error = error_of(write(tmp_path, MINIMAL + table("sensors", "x = 1")), "sensors")
    assert "[[robots]]" in error.expected and "[simulation]" in error.expected


def test_odd_key_is_quoted_and_stays_on_one_line(tmp_path):
    error = error_of(write(tmp_path, MINIMAL + table("simulation", '"step\\nsize" = 0.1')))
    assert error.key == 'simulation."step\\nsize"'


def test_values_are_reported(tmp_path):
    error = error_of(write(tmp_path, MINIMAL + table("controller", "horizon = 21")), "controller.horizon")
    assert str(error).endswith(", got 21")
    error = error_of(write(tmp_path, MINIMAL + "[[obstacles]]\ncenter = [0.5, 0.0]\nradius = 1.0\n"))
    assert "obstacles[1]" in error.expected
    assert str(error).endswith(", got (0.0, 0.0, 0.0)")


def test_direct_construction_is_validated():
    s = load_scenario("paper")
    with pytest.raises(ScenarioError, match=r"^x\.toml: robots: expected 1 to 8"):
        Scenario(**{**{f.name: getattr(s, f.name) for f in dataclasses.fields(s)}, "robots": (), "source": "x.toml"})
    with pytest.raises(ScenarioError, match=r"^x\.toml: disturbances\[1\]\.robot: "):
        dataclasses.replace(s, disturbances=(Disturbance("ghost", 0.0, 1.0, (0.0, 0.0)),), source="x.toml")
