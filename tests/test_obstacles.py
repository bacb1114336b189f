"""Moving obstacles: their motion (wmr.obstacles) against the analytic path, the Obstacle FMU (it
validates, outputs that motion with units, round-trips its state), the metrics' use of their
actual positions, and the scenario keys' errors."""
from __future__ import annotations

import dataclasses
import json
import tomllib
from pathlib import Path

import matplotlib.pyplot as plt

import numpy as np
import pytest
from fmpy import read_model_description
from fmpy.validation import validate_fmu
from matplotlib.patches import Circle

from fmi_driver import DISCARD, Instance
from orchestrator import cli, planning
from orchestrator.cosim import interop
from orchestrator.cosim.diagram import draw_diagram, scenario_diagram
from orchestrator.cosim.master import Master
from orchestrator.cosim.recorder import MemoryRecorder
from orchestrator.cosim.ssp import write_scenario_ssp
from orchestrator.cosim.system import build_system
from orchestrator.results.animation import _scene
from orchestrator.results.metrics import RunTable, compute_metrics, obstacle_tracks
from orchestrator.results.plots import plot_trajectory, time_marks
from orchestrator.scenario import (ScenarioError, load_scenario, obstacle_instance, scenario_from_dict,
                                   scenario_to_toml)
from wmr.config import ConfigError
from wmr.obstacles import STATE_SIGNALS, Obstacle, planner_port, predict

H = 0.05
EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


# --------------------------------------------------------------------------- motion against the analytic path
def test_constant_velocity_is_a_straight_line():
    o = Obstacle(center=(1.0, -2.0), radius=0.4, velocity=(0.3, -0.1))
    t = np.linspace(0.0, 40.0, 81)
    s = o.state(t)
    np.testing.assert_allclose(s[:, 0], 1.0 + 0.3 * t, rtol=0, atol=1e-12)
    np.testing.assert_allclose(s[:, 1], -2.0 - 0.1 * t, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(s[:, 2:], np.broadcast_to([0.3, -0.1], (81, 2)))
    assert o.kind == "velocity" and o.moving


def test_fixed_obstacle_stays():
    o = Obstacle(center=(4.0, 1.0), radius=1.0)
    s = o.state(np.array([0.0, 3.0, 100.0]))
    np.testing.assert_array_equal(s, [[4.0, 1.0, 0.0, 0.0]] * 3)
    assert o.kind == "fixed" and not o.moving


# a right-angled triangle: legs 3 m (east) and 4 m (north), hypotenuse 5 m back; perimeter 12 m
TRIANGLE = dict(center=(0.0, 0.0), radius=0.3, waypoints=((3.0, 0.0), (3.0, 4.0)), speed=0.5)


def _triangle_point(d: float, closed: bool) -> tuple[float, float, float, float]:
    """Position and velocity on the triangle after ``d`` metres, by hand."""
    if closed:
        d = d % 12.0
    elif d >= 7.0:
        return 3.0, 4.0, 0.0, 0.0
    if d < 3.0:
        return d, 0.0, 0.5, 0.0
    if d < 7.0:
        return 3.0, d - 3.0, 0.0, 0.5
    u = (d - 7.0) / 5.0
    return 3.0 - 3.0 * u, 4.0 - 4.0 * u, -0.3, -0.4


@pytest.mark.parametrize("closed", [False, True])
def test_waypoints_at_a_constant_speed(closed):
    o = Obstacle(**TRIANGLE, closed=closed)
    t = np.arange(0.0, 60.0, 0.37)
    expected = np.array([_triangle_point(0.5 * ti, closed) for ti in t])
    np.testing.assert_allclose(o.state(t), expected, rtol=0, atol=1e-12)
    assert o.final_position() == (None if closed else (3.0, 4.0))


def test_waypoint_motion_is_continuous_and_its_velocity_is_the_derivative():
    o = Obstacle(**TRIANGLE, closed=True)
    t = np.linspace(0.0, 50.0, 20001)
    s = o.state(t)
    dt = t[1] - t[0]
    step = np.hypot(*np.diff(s[:, :2], axis=0).T)
    assert np.max(step) <= 0.5 * dt + 1e-12  # never a jump: the speed is 0.5 m/s
    central = (s[2:, :2] - s[:-2, :2]) / (2 * dt)
    smooth = np.all(np.abs(s[2:, 2:] - s[:-2, 2:]) < 1e-12, axis=1)  # away from the corners
    np.testing.assert_allclose(central[smooth], s[1:-1, 2:][smooth], atol=1e-9)
    assert np.count_nonzero(~smooth) <= 2 * 3 * 50 / 24 + 4  # two samples per corner passed


def test_prediction_is_exact_for_a_constant_velocity():
    o = Obstacle(center=(-1.0, 2.0), radius=0.5, velocity=(0.2, 0.25))
    now = o.state(7.0)
    dt = np.linspace(0.0, 15.0, 31)
    p = predict(now[None, :2], now[None, 2:], dt)
    np.testing.assert_allclose(p[0], o.state(7.0 + dt)[:, :2], atol=1e-12)


@pytest.mark.parametrize("entry, key", [
    (dict(velocity=(0.0, 0.0)), "velocity"),
    (dict(velocity=(0.1, 0.0), waypoints=((1.0, 1.0),), speed=0.1), "velocity"),
    (dict(speed=0.2), "speed"),
    (dict(closed=True), "closed"),
    (dict(waypoints=((1.0, 1.0),)), "speed"),
    (dict(waypoints=((1.0, 1.0),), speed=0.0), "speed"),
    (dict(waypoints=((1.0, 1.0), (1.0, 1.0)), speed=0.1), r"waypoints\[2\]"),
    (dict(waypoints=((0.0, 0.0),), speed=0.1), r"waypoints\[1\]"),
    (dict(waypoints=((1.0, 0.0), (0.0, 0.0)), speed=0.1, closed=True), "closed"),
    (dict(waypoints=tuple((float(k), 0.0) for k in range(1, 18)), speed=0.1), "waypoints"),
])
def test_bad_motions_name_their_key(entry, key):
    with pytest.raises(ConfigError, match=key):
        Obstacle(center=(0.0, 0.0), radius=0.5, **entry)


# --------------------------------------------------------------------------- scenario keys
def _scenario(obstacles, **planner):
    return scenario_from_dict({
        "simulation": {"step_size": H},
        "robots": [{"name": "robot1", "offset": [0.0, 0.0], "initial_pose": [0.0, 0.0, 0.0]}],
        "planner": {"start": [0.0, 0.0, 0.0], "goal": [6.0, 0.0], **planner},
        "obstacles": obstacles,
    }, "moving.toml")


def test_scenario_reads_moving_obstacles():
    s = _scenario([{"center": [3.0, 2.0], "radius": 0.5},
                   {"center": [3.0, -4.0], "radius": 0.4, "velocity": [0.0, 0.2]},
                   {"center": [5.0, 3.0], "radius": 0.3, "waypoints": [[5.0, -3.0]], "speed": 0.1, "closed": True}])
    assert [k for k, _ in s.fixed_obstacles()] == [0]
    assert [k for k, _ in s.moving_obstacles()] == [1, 2]
    assert s.planner_arguments()[1].tolist() == [[3.0, 2.0]]  # the planner's parameters: the fixed ones
    assert obstacle_instance(1) == "obstacle2"


def test_an_open_path_may_not_end_on_the_goal():
    with pytest.raises(ScenarioError, match=r"obstacles\[1\]\.waypoints"):
        _scenario([{"center": [3.0, -4.0], "radius": 0.4, "waypoints": [[6.1, 0.0]], "speed": 0.2}])


def test_too_many_moving_obstacles():
    many = [{"center": [3.0, -4.0 - k], "radius": 0.1, "velocity": [0.0, 0.1]} for k in range(9)]
    with pytest.raises(ScenarioError, match=r"obstacles\[9\]: expected at most 8 moving"):
        _scenario(many)


# --------------------------------------------------------------------------- metrics use the actual positions
def _table(s, robot_xy, obstacle_xy=None):
    time = np.arange(0.0, 10.0 + H / 2, H)
    cols = {"planner.vc_x": 0.0, "planner.vc_y": 0.0, "planner.vc_phi": 0.0}
    spec = s.robots[0]
    for name, value in {"x": robot_xy[0], "y": robot_xy[1], "phi": 0.0, "wR": 0.0, "wL": 0.0}.items():
        cols[f"{spec.name}.{name}"] = value
    for name, value in {"tauR": 0.0, "tauL": 0.0, "solve_time": 1e-3, "status": 0.0, "iterations": 1.0}.items():
        cols[f"{spec.name}_controller.{name}"] = value
    for name in ("x", "y", "phi", "wR", "wL", "tauR", "tauL"):
        cols[f"planner.r1_ref_{name}[1]"] = cols.get(f"{spec.name}.{name}", 0.0)
    if obstacle_xy is not None:
        cols["obstacle1.x"], cols["obstacle1.y"] = obstacle_xy(time)
    names = tuple(cols)
    data = np.stack([np.broadcast_to(np.asarray(cols[n], float), time.shape) for n in names], axis=-1)
    return RunTable(time=time, columns=names, data=data)


def test_a_moving_obstacle_that_runs_into_a_robot_at_rest_is_a_collision():
    # starts 3 m south of the robot, 0.5 m/s north: the discs (0.5 + 0.15) touch at t = (3 - 0.65) / 0.5 = 4.7 s
    s = _scenario([{"center": [3.0, -3.0], "radius": 0.5, "velocity": [0.0, 0.5]}])
    table = _table(s, (3.0, 0.0), lambda t: (np.full_like(t, 3.0), -3.0 + 0.5 * t))
    m = compute_metrics(table, s, wall_time_s=1.0)
    assert not m["collision_free"] and not m["safe"]
    assert m["first_collision"]["time"] == pytest.approx(4.7, abs=H)
    assert m["min_obstacle_clearance"] < -0.5  # it drove right through
    # from its motion where the table lacks the columns: the same tracks
    bare = _table(s, (3.0, 0.0))
    np.testing.assert_allclose(obstacle_tracks(bare, s), obstacle_tracks(table, s), atol=1e-12)


def test_a_moving_obstacle_that_passes_by_is_no_collision():
    # passes 1 m east of the robot: clearance 1 - 0.5 - 0.15 = 0.35 m at its closest, t = 6 s
    s = _scenario([{"center": [4.0, -3.0], "radius": 0.5, "velocity": [0.0, 0.5]}])
    table = _table(s, (3.0, 0.0), lambda t: (np.full_like(t, 4.0), -3.0 + 0.5 * t))
    m = compute_metrics(table, s, wall_time_s=1.0)
    assert m["collision_free"] and m["first_collision"] is None
    assert m["min_obstacle_clearance"] == pytest.approx(0.35, abs=1e-9)


# --------------------------------------------------------------------------- the Obstacle FMU
TRIANGLE_PARAMETERS = {"x0": 0.0, "y0": 0.0, "radius": 0.3, "n_waypoints": 2, "waypoint_x[1]": 3.0,
                       "waypoint_y[1]": 0.0, "waypoint_x[2]": 3.0, "waypoint_y[2]": 4.0, "speed": 0.5,
                       "closed": True}
OUTPUTS = [name for name, _, _ in STATE_SIGNALS]


def _run(inst, k0, k1):
    rows = []
    for k in range(k0, k1):
        inst.fmu.doStep(currentCommunicationPoint=k * H, communicationStepSize=H)
        rows.append(inst.reals(OUTPUTS))
    return rows


@pytest.mark.integration
def test_obstacle_fmu_validates_and_declares_units(built_fmus):
    fmu = built_fmus["Obstacle"]
    assert validate_fmu(str(fmu)) == []
    units = {v.name: v.declaredType or v.unit for v in read_model_description(str(fmu)).modelVariables
             if v.causality == "output"}
    assert units == {name: unit for name, unit, _ in STATE_SIGNALS}
    # the Planner takes every one of them, for each moving obstacle it can see
    planner_inputs = {v.name for v in read_model_description(str(built_fmus["Planner"])).modelVariables
                      if v.causality == "input"}
    assert {planner_port(0, n) for n in OUTPUTS} <= planner_inputs


@pytest.mark.integration
@pytest.mark.parametrize("parameters, motion", [
    (TRIANGLE_PARAMETERS, Obstacle(**TRIANGLE, closed=True)),
    ({"x0": 1.0, "y0": -2.0, "radius": 0.4, "velocity_x": 0.3, "velocity_y": -0.1},
     Obstacle(center=(1.0, -2.0), radius=0.4, velocity=(0.3, -0.1))),
    ({"x0": 1.0, "y0": -2.0, "radius": 0.7}, Obstacle(center=(1.0, -2.0), radius=0.7)),
])
def test_obstacle_fmu_outputs_its_motion(built_fmus, tmp_path, parameters, motion):
    inst = Instance(built_fmus["Obstacle"], tmp_path, "obstacle")
    inst.initialise(parameters)
    assert inst.reals(OUTPUTS) == [*motion.state(0.0), motion.radius]
    rows = np.array(_run(inst, 0, 600))  # 30 s: the closed triangle's 24 s period and more
    t = H * np.arange(1, 601)
    np.testing.assert_allclose(rows[:, :4], motion.state(t), rtol=0, atol=1e-12)
    assert np.all(rows[:, 4] == motion.radius)
    assert inst.errors() == []
    inst.free()


@pytest.mark.integration
def test_obstacle_fmu_round_trips_its_state(built_fmus, tmp_path):
    inst = Instance(built_fmus["Obstacle"], tmp_path, "obstacle")
    inst.initialise(TRIANGLE_PARAMETERS)
    _run(inst, 0, 100)
    state = inst.fmu.getFMUstate()
    at_t1 = inst.reals(OUTPUTS)
    blob = inst.fmu.serializeFMUstate(state)
    first = _run(inst, 100, 200)
    inst.fmu.setFMUstate(state)
    assert inst.reals(OUTPUTS) == at_t1
    assert _run(inst, 100, 200) == first
    fresh = Instance(built_fmus["Obstacle"], tmp_path, "fresh_obstacle")
    fresh.fmu.setFMUstate(fresh.fmu.deSerializeFMUstate(blob))
    assert fresh.reals(OUTPUTS) == at_t1
    assert _run(fresh, 100, 200) == first
    for i in (inst, fresh):
        assert i.errors() == []
        i.free()


@pytest.mark.integration
def test_obstacle_fmu_refuses_a_bad_motion(built_fmus, tmp_path):
    inst = Instance(built_fmus["Obstacle"], tmp_path, "obstacle")
    inst.fmu.setupExperiment(startTime=0.0)
    inst.fmu.enterInitializationMode()
    inst.set({"x0": 0.0, "y0": 0.0, "radius": 0.5, "speed": 0.2})  # a speed with no waypoints
    inst.call("exitInitializationMode")  # the setup fails, logged; the instance is unusable
    assert any("setup failed" in message and "no speed without waypoints" in message for _, message in inst.messages)
    status, _ = inst.call("doStep", 0.0, H)
    assert status == DISCARD
    inst.free()




# --------------------------------------------------------------------------- figures
def test_time_marks_are_round_times_and_at_most_eight():
    time = np.arange(0.0, 62.6 + 1e-9, H)
    assert time[time_marks(time)].tolist() == pytest.approx([10.0, 20.0, 30.0, 40.0, 50.0, 60.0])
    assert time_marks(np.arange(0.0, 10.0 + 1e-9, H)).size == 5  # every 2 s
    assert time_marks(np.zeros(1)).size == 0


def test_the_figure_and_the_animation_show_the_moving_obstacle_where_it_is(tmp_path):
    s = _scenario([{"center": [3.0, 2.0], "radius": 0.3},
                   {"center": [4.0, -3.0], "radius": 0.5, "velocity": [0.0, 0.5]}])
    table = _table(s, (3.0, 0.0), lambda t: (np.full_like(t, 4.0), -3.0 + 0.5 * t))
    assert plot_trajectory(table, s, tmp_path / "run.png").stat().st_size > 0
    fig, update, moving = _scene(table, s)
    discs = [a for a in moving if isinstance(a, Circle) and a.radius == 0.5]
    assert len(discs) == 1
    for k in (0, 40, 200):
        update(k)
        assert discs[0].center == pytest.approx((4.0, -3.0 + 0.5 * table.time[k]))
    fixed = [p for p in fig.axes[0].patches if isinstance(p, Circle) and p.radius == 0.3]
    assert len(fixed) == 1 and fixed[0] not in moving  # the fixed one is drawn once, not per frame
    plt.close(fig)


@pytest.mark.parametrize("name", ["crossing.toml", "corridor.toml"])
def test_examples_read_back_from_the_written_scenario(name):
    s = load_scenario(str(EXAMPLES / name))
    back = scenario_from_dict(tomllib.loads(scenario_to_toml(s)), "written")
    assert dataclasses.replace(back, source=s.source) == s
    assert [o.kind for _, o in s.moving_obstacles()] == ["velocity"] * {"crossing.toml": 1, "corridor.toml": 2}[name]


# --------------------------------------------------------------------------- whole systems
CROSSING_STOP = 12.0  # s: the planner starts slowing the formation for the obstacle at 7.35 s


@pytest.mark.slow
@pytest.mark.integration
def test_the_crossing_obstacle_runs_in_libcosim_from_the_ssp_as_in_our_master(built_fmus, tmp_path):
    """The SSP holds the Obstacle FMU instance and its connections to the planner; libcosim's Jacobi master
    gives our master's results (robots and obstacle) to 1e-9, through the replanning."""
    s = load_scenario(str(EXAMPLES / "crossing.toml"))
    ssp = write_scenario_ssp(tmp_path / "crossing.ssp", s, built_fmus, CROSSING_STOP)
    system = build_system(s, built_fmus)
    assert {c.name: Path(c.fmu).stem for c in system.components}["obstacle3"] == "Obstacle"
    rec = MemoryRecorder()
    Master(system.components, system.connections, H, CROSSING_STOP, record=system.record).run(rec)
    ours = RunTable.from_recorder(rec)
    variables = [(r.name, v) for r in s.robots for v in ("x", "y", "phi", "wR", "wL")]
    variables += [("obstacle3", v) for v, _, _ in STATE_SIGNALS] + [("planner", "vc_x"), ("planner", "vc_v")]
    theirs = interop.run_libcosim(ssp, variables, H, CROSSING_STOP)
    rows = len(theirs)
    np.testing.assert_allclose(theirs.time, ours.time[:rows], atol=1e-9)
    for name in theirs.columns:
        if ours.has(name):
            assert np.max(np.abs(theirs.column(name)[1:] - ours.column(name)[1:rows])) <= 1e-9, name
    track = theirs.column("obstacle3.y")
    np.testing.assert_allclose(track[1:], -6.0 + 0.25 * theirs.time[1:], atol=1e-12)  # no values before its step
    slowed = theirs.column("planner.vc_v")[1:]
    plan = planning.plan_scenario(s)
    static = plan.trajectory.sample(theirs.time[1:])["sd"]
    assert np.min(slowed - static) < -0.02  # the planner has begun to slow the formation down


@pytest.mark.slow
@pytest.mark.integration
def test_the_crossing_run_with_fl_is_collision_free(fmu_dir, tmp_path):
    out = tmp_path / "run"
    assert cli.main(["run", "--scenario", str(EXAMPLES / "crossing.toml"), "--controller", "fl", "--out", str(out),
                     "--fmu-dir", str(fmu_dir), "--quiet"]) == 0
    m = json.loads((out / "metrics.json").read_text())
    assert m["collision_free"] and m["goal_reached"] and m["safe"]
    table = RunTable.from_csv(out / "trajectories.csv")
    s = load_scenario(out / "scenario.toml")
    np.testing.assert_allclose(np.stack([table.column("obstacle3.x"), table.column("obstacle3.y")], -1),
                               s.obstacles[2].state(table.time)[:, :2], atol=1e-12)  # recorded from its FMU
    bodies = np.stack([np.stack([table.column(f"{r.name}.x"), table.column(f"{r.name}.y")], -1) for r in s.robots])
    gap = np.hypot(*(bodies - obstacle_tracks(table, s)[None, :, 2]).transpose(2, 0, 1)) - 0.4 - s.robot.body_radius
    assert gap.min() > 0.1  # the robots themselves, at the obstacle's actual positions
    assert m["min_obstacle_clearance"] <= gap.min() + 1e-9


def test_the_diagram_shows_each_moving_obstacle_feeding_the_planner(tmp_path):
    d = scenario_diagram(load_scenario(str(EXAMPLES / "corridor.toml")))
    blocks = {b.name: b for b in d.blocks}
    planner = blocks["planner"]
    for name in ("obstacle25", "obstacle26"):
        assert blocks[name].model == "Obstacle" and blocks[name].column == planner.column
        assert blocks[name].row > max(b.row for b in d.blocks if b.model == "Robot")
        arrow = next(a for a in d.arrows if a.src == name)
        assert (arrow.dst, arrow.group, arrow.count) == ("planner", "obstacle states", len(STATE_SIGNALS))
    assert draw_diagram(d, tmp_path / "d.svg").read_text().count("obstacle states") >= 1


@pytest.mark.integration
def test_the_planner_fmu_replans_from_its_inputs_and_round_trips_that_state(built_fmus, tmp_path):
    """The Planner FMU of the crossing system, its obstacle inputs set as the Obstacle FMU outputs them: it slows
    down as the online planner does in-process, and a state saved after the change (10 s) restores exactly."""
    s = load_scenario(str(EXAMPLES / "crossing.toml"))
    spec = next(c for c in build_system(s, built_fmus).components if c.name == "planner")
    motion = s.obstacles[2]
    inputs = [planner_port(0, n) for n in OUTPUTS]

    def run(inst, k0, k1):
        rows = []
        for k in range(k0, k1):
            inst.fmu.setReal([inst.vr[n] for n in inputs], [*motion.state(k * H), motion.radius])
            inst.fmu.doStep(currentCommunicationPoint=k * H, communicationStepSize=H)
            rows.append(inst.reals(["vc_x", "vc_y", "vc_v", "arrival_time", "r1_ref_x[21]", "r3_ref_tauL[21]"]))
        return rows

    planner = Instance(spec.fmu, tmp_path, "planner")
    planner.initialise(dict(spec.parameters))
    before = run(planner, 0, 200)
    rp = planning.online_planner(s)
    at = planning.moving_states(s)
    for k in range(200):
        rp.step(k * H, at(k * H))
    pose, _ = rp.preview(np.array([200 * H]))
    assert before[-1][:3] == pytest.approx([pose["x"][0], pose["y"][0], pose["v"][0]], abs=1e-12)
    assert before[-1][3] > planning.plan_scenario(s).arrival_time + 1.0  # the formation is later: it slowed down
    state = planner.fmu.getFMUstate()
    blob = planner.fmu.serializeFMUstate(state)
    first = run(planner, 200, 280)
    planner.fmu.setFMUstate(state)
    assert run(planner, 200, 280) == first
    fresh = Instance(spec.fmu, tmp_path, "fresh_planner")
    fresh.fmu.setFMUstate(fresh.fmu.deSerializeFMUstate(blob))
    assert run(fresh, 200, 280) == first
    for inst in (planner, fresh):
        assert inst.errors() == []
        inst.free()
