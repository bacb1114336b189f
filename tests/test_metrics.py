"""Metrics and plots on synthetic run tables with analytic answers (no FMUs)."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest

from orchestrator.results.metrics import RunTable, compute_metrics, summary_lines, to_json_value, write_metrics
from orchestrator.results.plots import plot_trajectory
from orchestrator.cosim.recorder import MemoryRecorder
from orchestrator.scenario import load_scenario, scenario_from_dict

H = 0.05  # s
T_END = 2.0  # s
REF_SIGNALS = ("x", "y", "phi", "wR", "wL", "tauR", "tauL")


def two_robot_scenario(obstacles=({"center": [0.0, 2.0], "radius": 0.5},), robots=2):
    """Robots at rest at (0, 0) and (1, 0); one obstacle at (0, 2), radius 0.5; goal (3, 0)."""
    specs = [{"name": "robot1", "offset": [0.0, 0.5], "initial_pose": [0.0, 0.0, 0.0]},
             {"name": "robot2", "offset": [0.0, -0.5], "initial_pose": [1.0, 0.0, 0.0]}][:robots]
    return scenario_from_dict({
        "simulation": {"step_size": H, "stop_time": T_END},
        "robot": {"body_radius": 0.15, "max_torque": 0.25, "max_wheel_speed": 12.0},
        "robots": specs,
        "planner": {"start": [0.5, 0.0, 0.0], "goal": [3.0, 0.0]},
        "obstacles": list(obstacles),
        "controller": {"kind": "fl", "formation_cost": True},
    }, "synthetic")


def make_table(scenario, t_end=T_END, h=H, **overrides):
    """A complete run table: robots at rest on their references, virtual centre at the goal.

    ``overrides`` maps column names (dots written as ``__``) to a constant or a (T,) array.
    """
    time = np.linspace(0.0, t_end, round(t_end / h) + 1)
    cols: dict[str, np.ndarray | float] = {"planner.vc_x": scenario.planner.goal[0],
                                           "planner.vc_y": scenario.planner.goal[1], "planner.vc_phi": 0.0}
    for i, spec in enumerate(scenario.robots, 1):
        x, y, phi = spec.initial_pose
        state = {"x": x, "y": y, "phi": phi, "wR": 0.0, "wL": 0.0, "v": 0.0, "omega": 0.0}
        cols.update({f"{spec.name}.{s}": value for s, value in state.items()})
        cols.update({f"{spec.name}_controller.{s}": value for s, value in
                     {"tauR": 0.0, "tauL": 0.0, "solve_time": 1e-3, "status": 0.0, "iterations": 1.0}.items()})
        cols.update({f"planner.r{i}_ref_{s}[1]": state.get(s, 0.0) for s in REF_SIGNALS})
    cols.update({name.replace("__", "."): value for name, value in overrides.items()})
    names = tuple(cols)
    data = np.stack([np.broadcast_to(np.asarray(cols[n], float), time.shape) for n in names], axis=-1)
    return RunTable(time=time, columns=names, data=data)


def metrics_of(table, scenario, **kwargs):
    kwargs.setdefault("wall_time_s", 1.0)
    return compute_metrics(table, scenario, **kwargs)


@pytest.fixture(scope="module")
def scenario():
    return two_robot_scenario()


# --------------------------------------------------------------------------- RunTable
def test_run_table_columns(scenario):
    table = make_table(scenario)
    assert table.has("robot1.x") and not table.has("robot9.x") and not table.has("time")
    assert table.data.shape == (len(table.time), len(table.columns)) == (41, len(table.columns))
    np.testing.assert_array_equal(table.column("robot2.x"), 1.0)
    np.testing.assert_array_equal(table.column("time"), table.time)
    with pytest.raises(KeyError, match="robot9.x"):
        table.column("robot9.x")
    with pytest.raises(ValueError, match="duplicate"):
        RunTable(time=[0.0], columns=("a", "a"), data=[[1.0, 2.0]])


def test_from_recorder_drops_the_time_column():
    rec = MemoryRecorder()
    rec.open(["time", "a.x", "a.y"])
    for k in range(3):
        rec.append(0.1 * k, np.array([k, -k], float))
    rec.close()
    table = RunTable.from_recorder(rec)
    assert table.columns == ("a.x", "a.y")
    np.testing.assert_allclose(table.time, [0.0, 0.1, 0.2])
    np.testing.assert_allclose(table.column("a.y"), [0.0, -1.0, -2.0])


def test_from_csv_drops_a_line_cut_short(tmp_path):
    path = tmp_path / "trajectories.csv"
    path.write_text("time,a.x,a.y\n0,1,2\n0.05,1.5,2.5\n0.1,2.123", encoding="utf-8")  # killed mid-write
    table = RunTable.from_csv(path)
    assert table.columns == ("a.x", "a.y")
    np.testing.assert_allclose(table.time, [0.0, 0.05])
    np.testing.assert_allclose(table.data, [[1.0, 2.0], [1.5, 2.5]])
    # cut inside the last number: right field count, but no final newline
    path.write_text("time,a.x,a.y\n0,1,2\n0.05,1.5,2.5\n0.1,2.1,3.1", encoding="utf-8")
    assert len(RunTable.from_csv(path)) == 2
    # a short last line that does end with a newline
    path.write_text("time,a.x,a.y\n0,1,2\n0.05,1.5\n", encoding="utf-8")
    assert len(RunTable.from_csv(path)) == 1
    # a complete file and a header-only file
    path.write_text("time,a.x,a.y\n0,1,2\n0.05,1.5,2.5\n", encoding="utf-8")
    assert len(RunTable.from_csv(path)) == 2
    path.write_text("time,a.x,a.y\n", encoding="utf-8")
    empty = RunTable.from_csv(path)
    assert empty.data.shape == (0, 2) and empty.columns == ("a.x", "a.y")


def test_from_csv_rejects_bad_files(tmp_path):
    path = tmp_path / "bad.csv"
    path.write_text("a.x,a.y\n1,2\n", encoding="utf-8")
    with pytest.raises(ValueError, match="time"):
        RunTable.from_csv(path)
    path.write_text("time,a.x\n0,1\n0.05\n0.1,3\n", encoding="utf-8")  # malformed row in the middle
    with pytest.raises(ValueError, match="malformed"):
        RunTable.from_csv(path)


def test_from_csv_reads_what_the_csv_recorder_writes(tmp_path, scenario):
    from orchestrator.cosim.recorder import CsvRecorder

    table = make_table(scenario, **{"robot1__x": np.linspace(0.0, 1.0, 41)})
    rec = CsvRecorder(tmp_path / "run.csv")
    rec.open(("time",) + table.columns)
    for t, row in zip(table.time, table.data):
        rec.append(t, row)
    rec.close()
    back = RunTable.from_csv(tmp_path / "run.csv")
    assert back.columns == table.columns
    np.testing.assert_array_equal(back.data, table.data)
    np.testing.assert_array_equal(back.time, table.time)


# --------------------------------------------------------------------------- geometry
def test_clearance_and_separation_of_robots_at_rest(scenario):
    m = metrics_of(make_table(scenario), scenario)
    # robot1 at (0, 0): 2 - 0.5 - 0.15; robot2 at (1, 0) is farther
    assert m["min_obstacle_clearance"] == pytest.approx(1.35)
    assert m["min_robot_separation"] == pytest.approx(1.0)
    assert m["formation_error_rms"] == 0.0 and m["formation_error_max"] == 0.0


def test_separation_and_clearance_take_the_minimum_over_time(scenario):
    x = np.full(41, 0.0)
    x[20] = 0.7  # robot1 comes within 0.3 m of robot2 at one instant
    y = np.zeros(41)
    y[30] = 1.2  # and within 0.8 - 0.5 - 0.15 = 0.15 m of the obstacle at another
    table = make_table(scenario, robot1__x=x, robot1__y=y, **{"planner.r1_ref_x[1]": x, "planner.r1_ref_y[1]": y})
    m = metrics_of(table, scenario)
    assert m["min_robot_separation"] == pytest.approx(0.3)
    assert m["min_obstacle_clearance"] == pytest.approx(0.15)


# --------------------------------------------------------------------------- torques, wheels, effort
def test_constant_torque_effort(scenario):
    tau = np.full(41, 0.1)
    tau[-1] = 5.0  # the last sample is never applied: left-rectangle rule
    m = metrics_of(make_table(scenario, robot1_controller__tauR=tau, robot1_controller__tauL=-0.1), scenario)
    assert m["robots"]["robot1"]["control_effort"] == pytest.approx({"tauR": 0.02, "tauL": 0.02})
    assert m["robots"]["robot2"]["control_effort"] == {"tauR": 0.0, "tauL": 0.0}
    assert m["max_abs_torque"] == pytest.approx(5.0)


def test_max_abs_wheel_speed(scenario):
    wl = np.zeros(41)
    wl[7] = -11.5
    m = metrics_of(make_table(scenario, robot2__wL=wl, robot1__wR=3.0), scenario)
    assert m["max_abs_wheel_speed"] == pytest.approx(11.5)


# --------------------------------------------------------------------------- tracking and formation
def test_constant_offset_from_the_reference(scenario):
    m = metrics_of(make_table(scenario, robot1__x=0.3, robot1__y=-0.4), scenario)
    r1 = m["robots"]["robot1"]
    assert r1["tracking_iae"] == pytest.approx({"x": 0.3 * T_END, "y": 0.4 * T_END, "phi": 0.0})
    assert r1["max_tracking_error"] == pytest.approx(0.5)
    assert m["robots"]["robot2"]["tracking_iae"] == pytest.approx({"x": 0.0, "y": 0.0, "phi": 0.0})
    assert m["formation_error_rms"] == pytest.approx(0.5)
    assert m["formation_error_max"] == pytest.approx(0.5)
    assert m["final_slot_error"] == pytest.approx(0.5)


def test_equal_offsets_keep_the_formation(scenario):
    m = metrics_of(make_table(scenario, robot1__x=0.3, robot1__y=-0.4, robot2__x=1.3, robot2__y=-0.4), scenario)
    assert m["formation_error_rms"] == pytest.approx(0.0, abs=1e-12)
    assert m["formation_error_max"] == pytest.approx(0.0, abs=1e-12)
    assert m["robots"]["robot2"]["tracking_iae"] == pytest.approx({"x": 0.3 * T_END, "y": 0.4 * T_END, "phi": 0.0})


def test_heading_error_is_wrapped(scenario):
    m = metrics_of(make_table(scenario, robot1__phi=2.0 * math.pi - 0.1), scenario)
    assert m["robots"]["robot1"]["tracking_iae"] == pytest.approx({"x": 0.0, "y": 0.0, "phi": 0.1 * T_END})


def disturbed(scenario, windows=((1.0, 1.5),)):
    """``scenario`` with a disturbance on robot1 over each (start, stop) of ``windows``."""
    return scenario_from_dict({
        "simulation": {"step_size": H, "stop_time": T_END},
        "robot": {"body_radius": 0.15, "max_torque": 0.25, "max_wheel_speed": 12.0},
        "robots": [{"name": r.name, "offset": list(r.offset), "initial_pose": list(r.initial_pose)}
                   for r in scenario.robots],
        "planner": {"start": [0.5, 0.0, 0.0], "goal": [3.0, 0.0]},
        "obstacles": [{"center": list(o.center), "radius": o.radius} for o in scenario.obstacles],
        "disturbances": [{"robot": "robot1", "start": a, "stop": b, "torque": [0.1, -0.1]} for a, b in windows],
    }, "synthetic")


def test_windowed_metrics_from_the_disturbance_on(scenario):
    s = disturbed(scenario, ((1.0, 1.5), (1.6, 1.8)))
    time = np.linspace(0.0, T_END, round(T_END / H) + 1)
    # robot1 0.3 m off in x before t = 1 s (the start-up transient), 0.1 m off after; torque 0.2 N.m after
    x = np.where(time < 1.0 - 1e-9, 0.3, 0.1)
    tau = np.where(time < 1.0 - 1e-9, 0.0, 0.2)
    m = metrics_of(make_table(s, robot1__x=x, robot1_controller__tauR=tau), s)
    late = m["from_disturbance"]
    assert late["start"] == 1.0 and late["stop"] == pytest.approx(T_END)
    assert late["formation_error_rms"] == pytest.approx(0.1) and late["formation_error_max"] == pytest.approx(0.1)
    assert m["formation_error_rms"] > 0.2  # the whole run is dominated by the first second
    r1 = late["robots"]["robot1"]
    assert r1["tracking_iae"] == pytest.approx({"x": 0.1 * (T_END - 1.0), "y": 0.0, "phi": 0.0})
    assert r1["control_effort"] == pytest.approx({"tauR": 0.04 * (T_END - 1.0), "tauL": 0.0})
    assert late["robots"]["robot2"]["tracking_iae"] == pytest.approx({"x": 0.0, "y": 0.0, "phi": 0.0})
    first, second = m["disturbance_windows"]
    assert (first["robot"], first["start"], first["stop"]) == ("robot1", 1.0, 1.5)
    assert first["robots"]["robot1"]["tracking_iae"]["x"] == pytest.approx(0.1 * 0.5)
    assert second["robots"]["robot1"]["control_effort"]["tauR"] == pytest.approx(0.04 * 0.2)
    # the whole-run figures are unchanged by the windows
    assert m["robots"]["robot1"]["tracking_iae"]["x"] == pytest.approx(
        np.trapezoid(np.abs(x), time))


def test_windows_without_a_disturbance_or_before_it_are_null(scenario):
    m = metrics_of(make_table(scenario, robot1__x=0.3), scenario)
    assert m["from_disturbance"]["start"] is None and m["from_disturbance"]["formation_error_rms"] is None
    assert m["disturbance_windows"] == []
    late = disturbed(scenario, ((5.0, 6.0),))  # after the end of the 2 s recording
    m = metrics_of(make_table(late), late)
    assert m["from_disturbance"]["start"] == 5.0 and m["from_disturbance"]["formation_error_rms"] is None
    assert m["disturbance_windows"][0]["robots"]["robot1"]["tracking_iae"]["x"] is None
    json.dumps(to_json_value(m), allow_nan=False)
    assert any("from the disturbance on" in line for line in summary_lines(metrics_of(
        make_table(disturbed(scenario)), disturbed(scenario))))


def test_one_robot_has_no_pairs():
    single = two_robot_scenario(robots=1)
    m = metrics_of(make_table(single, robot1__x=0.3), single)
    assert m["min_robot_separation"] is None
    assert m["formation_error_rms"] == 0.0 and m["formation_error_max"] == 0.0
    assert list(m["robots"]) == ["robot1"]


# --------------------------------------------------------------------------- controllers
def test_solver_failures_count_status_two(scenario):
    s1 = np.zeros(41)
    s1[[3, 9]] = 2.0
    s1[[4, 5]] = 1.0  # saturated is not a failure
    s2 = np.zeros(41)
    s2[0] = -1.0
    s2[20] = 2.0
    m = metrics_of(make_table(scenario, robot1_controller__status=s1, robot2_controller__status=s2), scenario)
    assert m["solver_failures"] == 3


def test_controller_step_times_ignore_the_first_sample(scenario):
    s1 = np.full(41, 2e-3)
    s1[0] = 10.0  # first step: set-up, ignored
    s2 = np.full(41, 4e-3)
    m = metrics_of(make_table(scenario, robot1_controller__solve_time=s1, robot2_controller__solve_time=s2),
                   scenario)
    assert m["controller_step_ms"]["median"] == pytest.approx(3.0)
    assert m["controller_step_ms"]["p95"] == pytest.approx(4.0)


def test_real_time_factor_and_run_fields(scenario):
    m = metrics_of(make_table(scenario), scenario, wall_time_s=0.5, completed=False, error="boom")
    assert m["real_time_factor"] == pytest.approx(4.0)
    assert m["wall_time_s"] == 0.5
    assert m["completed"] is False and m["error"] == "boom"
    assert m["stop_time"] == T_END and m["step_size"] == H and m["final_time"] == pytest.approx(T_END)
    assert m["controller"] == "fl" and m["formation_cost"] is True


# --------------------------------------------------------------------------- goal
def test_goal_reached_and_time_to_goal(scenario):
    time = np.linspace(0.0, T_END, 41)
    vc_x = np.where(time < 1.0 - 1e-9, 2.5, 3.0 + 0.03)  # within 0.05 m of the goal from t = 1 s
    r2x = np.where(time < 1.5 - 1e-9, 1.2, 1.08)  # robot2 in its slot (0.08 m off) from t = 1.5 s
    m = metrics_of(make_table(scenario, planner__vc_x=vc_x, robot2__x=r2x), scenario)
    assert m["goal_reached"] is True
    assert m["time_to_goal"] == pytest.approx(1.5)
    assert m["goal_error"] == pytest.approx(0.03)
    assert m["final_slot_error"] == pytest.approx(0.08)


def test_time_to_goal_is_the_last_arrival(scenario):
    time = np.linspace(0.0, T_END, 41)
    away = (time > 0.7) & (time < 1.2)  # at the goal, leaves it, comes back at t = 1.2 s
    m = metrics_of(make_table(scenario, planner__vc_x=np.where(away, 3.5, 3.0)), scenario)
    assert m["goal_reached"] is True
    assert m["time_to_goal"] == pytest.approx(1.2)
    m = metrics_of(make_table(scenario), scenario)
    assert m["time_to_goal"] == 0.0


def test_goal_not_reached(scenario):
    m = metrics_of(make_table(scenario, planner__vc_x=2.9), scenario)  # 0.1 m short
    assert m["goal_reached"] is False and m["time_to_goal"] is None
    assert m["goal_error"] == pytest.approx(0.1)
    slot_off = np.where(np.linspace(0.0, T_END, 41) > 1.9, 0.2, 0.0)  # robot1 leaves its slot at the end
    m = metrics_of(make_table(scenario, robot1__y=slot_off), scenario)
    assert m["goal_reached"] is False and m["time_to_goal"] is None
    assert m["final_slot_error"] == pytest.approx(0.2)


# --------------------------------------------------------------------------- output
def test_json_round_trip_without_obstacles(tmp_path):
    free = two_robot_scenario(obstacles=())
    m = metrics_of(make_table(free, robot1__x=0.3), free, wall_time_s=0.25)
    assert m["min_obstacle_clearance"] is None
    json.dumps(m, allow_nan=False)  # already plain Python
    path = write_metrics(m, tmp_path / "metrics.json")
    back = json.loads(path.read_text(encoding="utf-8"))
    assert back == to_json_value(m) == json.loads(json.dumps(m))
    assert back["min_obstacle_clearance"] is None
    assert back["robots"]["robot1"]["tracking_iae"] == pytest.approx({"x": 0.6, "y": 0.0, "phi": 0.0})


def test_write_metrics_turns_inf_and_nan_into_null(tmp_path):
    path = write_metrics({"a": float("inf"), "b": [np.float64("nan"), np.int64(3)], "c": np.bool_(True)},
                         tmp_path / "m.json")
    assert json.loads(path.read_text(encoding="utf-8")) == {"a": None, "b": [None, 3], "c": True}


def test_empty_run_still_has_metrics(scenario):
    table = RunTable(time=np.empty(0), columns=make_table(scenario).columns,
                     data=np.empty((0, len(make_table(scenario).columns))))
    m = metrics_of(table, scenario, wall_time_s=0.1, completed=False, error="failed at start")
    assert m["goal_reached"] is False and m["real_time_factor"] is None and m["final_time"] is None
    json.dumps(m, allow_nan=False)
    assert any("no recorded data" in line for line in summary_lines(m))


def test_run_that_failed_before_its_first_point(scenario):
    table = RunTable.from_recorder(MemoryRecorder())  # never opened
    assert len(table) == 0 and table.columns == ()
    m = metrics_of(table, scenario, wall_time_s=float("nan"), completed=False, error="instantiate failed",
                   stop_time=12.5)
    assert m["stop_time"] == 12.5 and m["wall_time_s"] is None and m["real_time_factor"] is None
    assert list(m["robots"]) == ["robot1", "robot2"] and m["solver_failures"] == 0
    json.dumps(m, allow_nan=False)


def test_missing_column_is_named(scenario):
    table = make_table(scenario)
    keep = [k for k, c in enumerate(table.columns) if c != "robot2_controller.tauL"]
    cut = RunTable(time=table.time, columns=tuple(table.columns[k] for k in keep), data=table.data[:, keep])
    with pytest.raises(KeyError, match="robot2_controller.tauL"):
        metrics_of(cut, scenario)


def test_summary_lines(scenario):
    tau = np.full(41, 0.25)
    m = metrics_of(make_table(scenario, robot1_controller__tauR=tau, robot1__x=0.3), scenario)
    lines = summary_lines(m)
    assert 10 <= len(lines) <= 16 and all(isinstance(line, str) and len(line) < 120 for line in lines)
    text = "\n".join(lines)
    for expected in ("goal reached", "clearance", f"{math.hypot(0.3, 2.0) - 0.65:.3f} m", "2 * body_radius = 0.300 m", "N.m", "at limit",
                     "rad/s", "formation error", "solver failures:       0", "real-time factor", "ms"):
        assert expected in text, expected
    m_json = json.loads(json.dumps(m))
    assert summary_lines(m_json) == lines


# --------------------------------------------------------------------------- plot
def paper_table(paper, n=201):
    """Every robot drives straight from its initial pose to goal + offset; references likewise."""
    time = np.linspace(0.0, 50.0, n)
    s = np.linspace(0.0, 1.0, n)
    start, goal = np.array(paper.planner.start[:2]), np.array(paper.planner.goal)
    vc = start + s[:, None] * (goal - start)
    cols = {"planner.vc_x": vc[:, 0], "planner.vc_y": vc[:, 1]}
    for i, spec in enumerate(paper.robots, 1):
        p0, p1 = np.array(spec.initial_pose[:2]), goal + np.array(spec.offset)
        path = p0 + s[:, None] * (p1 - p0) + 0.05 * np.sin(6.0 * s)[:, None]
        ref = vc + np.array(spec.offset)
        heading = np.arctan2(*(p1 - p0)[::-1])
        cols.update({f"{spec.name}.x": path[:, 0], f"{spec.name}.y": path[:, 1],
                     f"{spec.name}.phi": np.full(n, heading),
                     f"planner.r{i}_ref_x[1]": ref[:, 0], f"planner.r{i}_ref_y[1]": ref[:, 1]})
    names = tuple(cols)
    return RunTable(time=time, columns=names, data=np.stack([cols[c] for c in names], axis=-1))


def test_plot_trajectory_writes_a_png(tmp_path):
    paper = load_scenario("paper")
    out = plot_trajectory(paper_table(paper), paper, tmp_path / "trajectory.png", title="synthetic run")
    assert out == tmp_path / "trajectory.png"
    raw = out.read_bytes()
    assert raw[:8] == b"\x89PNG\r\n\x1a\n"
    assert len(raw) > 10_000


def test_plot_trajectory_of_an_empty_run(tmp_path):
    paper = load_scenario("paper")
    table = RunTable(time=np.empty(0), columns=("planner.vc_x", "planner.vc_y"), data=np.empty((0, 2)))
    out = plot_trajectory(table, paper, tmp_path / "empty.png")
    assert out.read_bytes()[:4] == b"\x89PNG"
