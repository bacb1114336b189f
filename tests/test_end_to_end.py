"""The paper's scenario and a larger one, end to end through real FMUs and the fmpy master."""
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from pythonfmu.builder import FmuBuilder

from fmus.build import REPO_ROOT
from orchestrator import cli
from orchestrator.results.metrics import RunTable
from orchestrator.pipeline import run_scenario
from orchestrator.scenario import load_scenario

pytestmark = pytest.mark.integration
TESTS = Path(__file__).resolve().parent
EXAMPLES = TESTS.parent / "examples"
METRIC_KEYS = {"controller", "formation_cost", "goal_reached", "goal_error", "time_to_goal",
               "min_obstacle_clearance", "min_robot_separation", "max_abs_torque", "max_abs_wheel_speed",
               "formation_error_rms", "formation_error_max", "solver_failures", "robots", "wall_time_s",
               "real_time_factor", "controller_step_ms"}


def run_cli(args, fmu_dir):
    return cli.main(["run", "--quiet", "--fmu-dir", str(fmu_dir)] + args)


@pytest.fixture(scope="module")
def paper_run(fmu_dir, tmp_path_factory):
    out = tmp_path_factory.mktemp("paper_fl")
    assert run_cli(["--out", str(out)], fmu_dir) == 0
    return out, json.loads((out / "metrics.json").read_text())


@pytest.mark.slow
def test_paper_scenario_reaches_the_goal_safely(paper_run):
    out, m = paper_run
    assert METRIC_KEYS <= set(m)
    assert m["completed"] and m["error"] is None
    assert m["goal_reached"] is True
    assert m["min_obstacle_clearance"] >= 0.0
    assert m["min_robot_separation"] >= 2 * 0.15
    assert m["max_abs_torque"] <= 0.25 + 1e-12
    assert m["max_abs_wheel_speed"] <= 12.0
    assert m["safe"] is m["collision_free"] is True and m["first_collision"] is None
    assert m["limits_respected"] == {"torque": True, "wheel_speed": True}
    assert m["min_robot_gap"] == pytest.approx(m["min_robot_separation"] - 0.3) and m["min_robot_gap"] > 0.0
    straight = np.hypot(2.2 - -0.2, 4.8 - -1.5)  # start to goal: the path goes round the obstacles
    assert straight < m["path_length"] < 3 * straight
    assert set(m["robots"]) == {"robot1", "robot2", "robot3"}
    for r in m["robots"].values():
        assert set(r["control_effort"]) == {"tauR", "tauL"} and set(r["tracking_iae"]) == {"x", "y", "phi"}


@pytest.mark.slow
def test_outputs_are_written_and_readable(paper_run):
    out, m = paper_run
    table = RunTable.from_csv(out / "trajectories.csv")
    assert table.time[0] == 0.0
    np.testing.assert_allclose(np.diff(table.time), 0.05, atol=1e-12)
    for col in ("robot1.x", "robot2.wL", "robot3_controller.tauR", "planner.vc_x", "planner.r2_ref_phi[1]"):
        assert table.has(col)
    png = (out / "trajectory.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 20_000


@pytest.mark.slow
def test_recorded_torques_drive_the_recorded_states(paper_run):
    """The CSV is a faithful record: replaying robot1's recorded torques (+ disturbance) through
    wmr.robot.step reproduces its recorded states (Jacobi: torque output at t_k acts over [t_k, t_k+1])."""
    from wmr import robot
    from wmr.params import RobotParams

    out, _ = paper_run
    t = RunTable.from_csv(out / "trajectories.csv")
    x = np.stack([t.column(f"robot1.{s}") for s in ("x", "y", "phi", "wR", "wL")], axis=1)
    u = np.stack([t.column("robot1_controller.tauR"), t.column("robot1_controller.tauL")], axis=1)
    p = RobotParams()
    for k in range(0, 400):
        dist = np.array([0.1, -0.1]) if 10.0 <= t.time[k] + 1e-9 < 12.0 else np.zeros(2)
        np.testing.assert_allclose(robot.step(x[k], u[k] + dist, 0.05, p), x[k + 1], atol=1e-12)


@pytest.mark.slow
def test_five_robots_four_obstacles(fmu_dir, tmp_path):
    s = load_scenario(EXAMPLES / "five_robots.toml")
    assert len(s.robots) == 5 and len(s.obstacles) == 4
    assert run_cli(["--scenario", str(EXAMPLES / "five_robots.toml"), "--out", str(tmp_path)], fmu_dir) == 0
    m = json.loads((tmp_path / "metrics.json").read_text())
    assert m["goal_reached"] is True
    assert m["min_obstacle_clearance"] >= 0.0
    assert m["min_robot_separation"] >= 2 * s.robot.body_radius
    assert m["max_abs_torque"] <= s.robot.max_torque + 1e-12


@pytest.mark.slow
def test_gauss_seidel_option_removes_the_loop_delay(fmu_dir, tmp_path):
    """Under Gauss-Seidel the torque computed at t_k acts over [t_k, t_k+1]; under Jacobi one step later."""
    outs = {}
    for mode in ("jacobi", "gauss-seidel"):
        d = tmp_path / mode
        assert run_cli(["--out", str(d), "--stop-time", "2", "--stepping", mode], fmu_dir) == 0
        outs[mode] = RunTable.from_csv(d / "trajectories.csv")
    from wmr import robot
    from wmr.params import RobotParams

    g = outs["gauss-seidel"]
    x = np.stack([g.column(f"robot2.{s}") for s in ("x", "y", "phi", "wR", "wL")], axis=1)
    u = np.stack([g.column("robot2_controller.tauR"), g.column("robot2_controller.tauL")], axis=1)
    np.testing.assert_allclose(robot.step(x[5], u[6], 0.05, RobotParams()), x[6], atol=1e-12)
    assert not np.allclose(outs["jacobi"].column("robot2.x"), g.column("robot2.x"))


def test_fmu_failing_mid_run_keeps_results_and_names_it(built_fmus, tmp_path):
    faulty = FmuBuilder.build_FMU(TESTS / "fault_fmus" / "faulty_controller_fmu.py",
                                  dest=tmp_path / "fmus",
                                  project_files=[REPO_ROOT / "wmr", REPO_ROOT / "controllers", REPO_ROOT / "fmus"])
    fmus = dict(built_fmus, FeedbackLinearization=Path(faulty))
    outcome = run_scenario(load_scenario("paper"), fmus, tmp_path / "out", stop_time=3.0, progress=False)
    assert not outcome.completed
    assert "robot1_controller" in outcome.error and "injected controller fault" in outcome.error
    assert "t=1.0" in outcome.error
    m = json.loads((tmp_path / "out" / "metrics.json").read_text())
    assert m["completed"] is False and "injected controller fault" in m["error"]
    table = RunTable.from_csv(tmp_path / "out" / "trajectories.csv")
    assert table.time[-1] == pytest.approx(1.0)  # every step up to the failure is on disk


def _ring_scenario(n, obstacles=""):
    robots = "".join(
        f"[[robots]]\nname = \"r{i}\"\noffset = [{np.cos(2 * np.pi * i / n):.4f}, {np.sin(2 * np.pi * i / n):.4f}]\n"
        f"initial_pose = [{np.cos(2 * np.pi * i / n):.4f}, {np.sin(2 * np.pi * i / n):.4f}, 0.0]\n"
        for i in range(n))
    return robots + "[planner]\nstart = [0.0, 0.0, 0.0]\ngoal = [3.0, 0.0]\n" + obstacles


@pytest.mark.slow
def test_eight_robots_use_every_neighbour_slot(fmu_dir, tmp_path):
    f = tmp_path / "eight.toml"
    f.write_text(_ring_scenario(8))
    assert run_cli(["--scenario", str(f), "--out", str(tmp_path / "out"), "--stop-time", "3"], fmu_dir) == 0
    table = RunTable.from_csv(tmp_path / "out" / "trajectories.csv")
    assert table.has("r7_controller.tauR") and table.has("planner.r8_ref_x[1]")


def test_one_robot_without_obstacles_reaches_the_goal(fmu_dir, tmp_path):
    f = tmp_path / "one.toml"
    f.write_text(_ring_scenario(1).replace("[1.0000, 0.0000]", "[0.0, 0.0]"))
    assert run_cli(["--scenario", str(f), "--out", str(tmp_path / "out")], fmu_dir) == 0
    m = json.loads((tmp_path / "out" / "metrics.json").read_text())
    assert m["goal_reached"] is True
    assert m["min_obstacle_clearance"] is None and m["min_robot_separation"] is None
    assert m["formation_error_rms"] == 0.0


def test_every_controller_is_served_by_the_same_plant_and_planner_files(built_fmus):
    """Swapping controllers changes only the controller FMU: robot and planner files are byte-identical."""
    import hashlib

    from controllers import registry
    from orchestrator.cosim.system import build_system

    digest = lambda p: hashlib.sha256(Path(p).read_bytes()).hexdigest()
    before = {n: digest(built_fmus[n]) for n in ("Robot", "Planner")}
    s = load_scenario("paper")
    for kind, model in ((k.name, k.model) for k in registry.kinds()):
        system = build_system(s.with_overrides(controller_kind=kind), built_fmus)
        files = {c.name: c.fmu for c in system.components}
        assert files["planner"] == built_fmus["Planner"] and files["robot1"] == built_fmus["Robot"]
        assert files["robot1_controller"] == built_fmus[model]
    assert {n: digest(built_fmus[n]) for n in ("Robot", "Planner")} == before


def test_an_fmu_warning_is_said_once_in_the_summary_and_metrics(built_fmus, tmp_path):
    """An NMPC whose horizon has no generated library in its FMU runs its NumPy path; each of the
    three instances logs that as a warning, and the run says it once, naming all three, in
    ``metrics.json`` and the summary; a run at the bundled horizon has no warning."""
    import tomllib
    from orchestrator.scenario import BUILTIN_DIR, scenario_from_dict

    doc = tomllib.loads((BUILTIN_DIR / "paper.toml").read_text())
    doc["controller"].update(kind="nmpc", horizon=3, control_horizon=3)
    outcome = run_scenario(scenario_from_dict(doc, "<paper, nmpc, horizon 3>"), built_fmus, tmp_path / "h3", stop_time=0.5, progress=False)
    assert outcome.completed
    m = json.loads((tmp_path / "h3" / "metrics.json").read_text())
    assert len(m["warnings"]) == 1
    names, text = m["warnings"][0].split(": ", 1)
    assert names == "robot1_controller, robot2_controller, robot3_controller"
    assert text.startswith("NMPC runs its NumPy path") and "robot1_controller" not in text
    shown = [line for line in outcome.summary if line.startswith("warning:")]
    assert len(shown) == 1 and m["warnings"][0] in shown[0]
    plain = run_scenario(load_scenario("paper").with_overrides(controller_kind="nmpc"), built_fmus,
                         tmp_path / "h10", stop_time=0.5, progress=False)
    assert json.loads((tmp_path / "h10" / "metrics.json").read_text())["warnings"] == []
    assert not any(line.startswith("warning:") for line in plain.summary)
