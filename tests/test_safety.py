"""Safety verdicts: contact along the chords between samples, limits, path length, the summary's first line.

Hand-built run tables with known answers (no FMUs); the runs through real FMUs are in
tests/test_safety_runs.py.
"""
from __future__ import annotations

import json

import numpy as np
import pytest

from orchestrator.results.contact import chord_approach, chords
from orchestrator.results.metrics import LIMIT_RTOL, RunTable, compute_metrics, summary_lines
from orchestrator.cosim.recorder import MemoryRecorder
from test_metrics import H, T_END, make_table, metrics_of, two_robot_scenario

N = round(T_END / H) + 1  # samples of make_table


@pytest.fixture(scope="module")
def scenario():
    """robot1 at (0, 0), robot2 at (1, 0), obstacle (0, 2) radius 0.5, body_radius 0.15."""
    return two_robot_scenario()


def steps(before, after, k: int) -> np.ndarray:
    """A column equal to ``before`` up to sample k and ``after`` from sample k + 1 on."""
    return np.where(np.arange(N) <= k, before, after).astype(float)


# --------------------------------------------------------------------------- chord geometry
def test_a_chord_through_the_centre_comes_closest_at_its_middle():
    distance, entry = chord_approach(np.array([-1.0, 0.0]), np.array([1.0, 0.0]), 0.5)
    assert distance == pytest.approx(0.0, abs=1e-15)
    assert entry == pytest.approx(0.25)  # |(-1 + 2 s, 0)| = 0.5 at s = 0.25


def test_a_chord_that_passes_by_or_stops_short_has_no_entry():
    distance, entry = chord_approach(np.array([[-1.0, 0.6], [-2.0, 0.0]]), np.array([[1.0, 0.6], [-1.0, 0.0]]), 0.5)
    np.testing.assert_allclose(distance, [0.6, 1.0])  # passes 0.6 m by; stops 1 m short
    assert np.isnan(entry).all()


def test_a_chord_that_starts_inside_enters_at_once_and_a_point_at_rest_is_checked():
    distance, entry = chord_approach(np.array([[0.1, 0.0], [0.3, 0.4]]), np.array([[3.0, 0.0], [0.3, 0.4]]), 0.5)
    np.testing.assert_allclose(distance, [0.1, 0.5])
    np.testing.assert_array_equal(entry, [0.0, 0.0])  # the point at rest touches: distance 0.5 = R


def test_chords_of_one_sample_are_the_sample_itself():
    points = np.array([[[1.0, 2.0]]])
    start, end = chords(points)
    np.testing.assert_array_equal(start, points)
    np.testing.assert_array_equal(end, points)
    start, end = chords(np.arange(8.0).reshape(4, 1, 2))
    assert start.shape == end.shape == (3, 1, 2)


@pytest.mark.slow
def test_chord_approach_agrees_with_dense_sampling():
    """Random chords and radii: distance and entry agree with those of 20001 points on each chord."""
    rng = np.random.default_rng(7)
    a, b = rng.uniform(-2, 2, (400, 2)), rng.uniform(-2, 2, (400, 2))
    radius = rng.uniform(0.1, 1.5, 400)
    distance, entry = chord_approach(a, b, radius)
    s = np.linspace(0.0, 1.0, 20001)
    dense = np.linalg.norm(a[:, None] + s[None, :, None] * (b - a)[:, None], axis=-1)  # (400, S)
    spacing = np.linalg.norm(b - a, axis=-1) / (s.size - 1)  # between two dense points [m]
    assert np.all(distance <= dense.min(axis=1) + 1e-12)  # the exact minimum is below every sample ...
    assert np.all(dense.min(axis=1) - distance <= spacing)  # ... and within one spacing of the nearest
    inside = dense <= radius[:, None]
    hits = inside.any(axis=1)
    assert 50 < hits.sum() < 350  # both cases are exercised
    np.testing.assert_array_equal(np.isfinite(entry), distance <= radius)
    first = s[np.argmax(inside, axis=1)]
    np.testing.assert_allclose(entry[hits], first[hits], atol=2.0 / s.size)


# --------------------------------------------------------------------------- collisions in a run
def test_robots_at_rest_far_apart_are_collision_free(scenario):
    m = metrics_of(make_table(scenario), scenario)
    assert m["collision_free"] is True and m["first_collision"] is None and m["safe"] is True
    assert m["min_robot_separation"] == pytest.approx(1.0)
    assert m["min_robot_gap"] == pytest.approx(1.0 - 0.3)
    assert m["min_obstacle_clearance"] == pytest.approx(2.0 - 0.5 - 0.15)


def test_a_thin_obstacle_crossed_between_two_samples_is_a_collision(scenario):
    """robot1 jumps from (-1, 2) to (1, 2) between t = 0.50 s and 0.55 s, through the obstacle at (0, 2):
    both samples are 0.35 m clear of it, the chord goes through its centre."""
    x = steps(-1.0, 1.0, 10)
    table = make_table(scenario, robot1__x=x, robot1__y=2.0)
    samples = np.hypot(x, 0.0) - 0.5 - 0.15
    assert samples.min() == pytest.approx(0.35)  # what a check at the samples alone would say
    m = metrics_of(table, scenario)
    assert m["collision_free"] is False and m["safe"] is False
    assert m["min_obstacle_clearance"] == pytest.approx(-0.65)
    # |(-1 + 2 s, 0)| = 0.65 at s = 0.175 of the step from t = 0.50 s
    assert m["first_collision"] == {"time": pytest.approx(0.5 + 0.175 * H), "robot": "robot1", "with": "obstacles[1]"}


def test_two_robots_whose_paths_cross_between_samples_collide(scenario):
    """Between t = 1.00 s and 1.05 s robot1 goes (0, 0) -> (1, 1) and robot2 (1, 0) -> (0, 1): 1 m apart at
    both samples, at the same point (0.5, 0.5) half-way."""
    cols = dict(robot1__x=steps(0.0, 1.0, 20), robot1__y=steps(0.0, 1.0, 20),
                robot2__x=steps(1.0, 0.0, 20), robot2__y=steps(0.0, 1.0, 20))
    m = metrics_of(make_table(scenario, **cols), scenario)
    assert m["collision_free"] is False
    assert m["min_robot_separation"] == pytest.approx(0.0, abs=1e-12)
    assert m["min_robot_gap"] == pytest.approx(-0.3)
    # relative position (-1, 0) -> (1, 0): 2 * body_radius = 0.3 m apart at s = 0.35
    assert m["first_collision"] == {"time": pytest.approx(1.0 + 0.35 * H), "robot": "robot1", "with": "robot2"}
    assert m["min_obstacle_clearance"] == pytest.approx(1.0 - 0.65)  # robot1 at (1, 1), robot2 at (0, 1)


def test_the_first_collision_is_the_earliest_and_names_its_partner(scenario):
    """robot2 runs into the obstacle at t = 1.5 s; robot1 and robot2 touched before, at t = 1.0 s."""
    x2, y2 = steps(1.0, 0.0, 29), steps(0.0, 1.7, 29)  # robot2 to (0, 1.7), inside the obstacle, at t = 1.5 s
    x1 = steps(0.0, 0.8, 19)  # robot1 to (0.8, 0), 0.2 m from robot2, at t = 1.0 s
    m = metrics_of(make_table(scenario, robot1__x=x1, robot2__x=x2, robot2__y=y2), scenario)
    assert m["first_collision"]["with"] == "robot2" and m["first_collision"]["robot"] == "robot1"
    # robot1 (0, 0) -> (0.8, 0) towards robot2 at (1, 0): 0.3 m apart at s = 0.7/0.8
    assert m["first_collision"]["time"] == pytest.approx(0.95 + 0.875 * H)
    assert m["min_obstacle_clearance"] == pytest.approx(0.3 - 0.65)  # robot2 at (0, 1.7)
    later = metrics_of(make_table(scenario, robot2__x=x2, robot2__y=y2), scenario)  # robot1 stays at (0, 0)
    # robot2 (1, 0) -> (0, 1.7): enters the 0.65 m disc round (0, 2) between t = 1.45 s and 1.50 s
    hit = later["first_collision"]
    assert hit["robot"] == "robot2" and hit["with"] == "obstacles[1]" and 1.45 < hit["time"] < 1.5
    s = (hit["time"] - 1.45) / H
    assert np.hypot(1.0 - s, 1.7 * s - 2.0) == pytest.approx(0.65)


def test_touching_counts_as_a_collision():
    """Distances exactly representable: obstacle radius 0.5, body 0.25, centre 0.75 m away."""
    s = two_robot_scenario(robots=1)
    from dataclasses import replace

    s = replace(s, robot=replace(s.robot, body_radius=0.25))
    touch = metrics_of(make_table(s, robot1__y=1.25), s)
    assert touch["min_obstacle_clearance"] == 0.0 and touch["collision_free"] is False
    assert touch["first_collision"] == {"time": 0.0, "robot": "robot1", "with": "obstacles[1]"}
    near = metrics_of(make_table(s, robot1__y=1.2490234375), s)  # 2**-10 m clear
    assert near["min_obstacle_clearance"] == pytest.approx(2**-10) and near["collision_free"] is True


def test_a_single_robot_without_obstacles_is_collision_free():
    s = two_robot_scenario(obstacles=(), robots=1)
    m = metrics_of(make_table(s, robot1__x=np.linspace(0.0, 5.0, N)), s)
    assert m["collision_free"] is True and m["safe"] is True
    assert m["min_obstacle_clearance"] is None and m["min_robot_separation"] is None and m["min_robot_gap"] is None


def test_a_table_of_one_row_is_checked(scenario):
    full = make_table(scenario, robot1__x=0.9)  # 0.1 m from robot2: overlapping
    one = RunTable(time=full.time[:1], columns=full.columns, data=full.data[:1])
    m = metrics_of(one, scenario)
    assert m["collision_free"] is False and m["first_collision"]["time"] == 0.0
    assert m["min_robot_gap"] == pytest.approx(0.1 - 0.3) and m["path_length"] == 0.0


def test_the_measured_state_is_not_used(scenario):
    """Columns ``<robot>.x_meas`` (noisy) are ignored: only the true state decides."""
    table = make_table(scenario, robot1__x_meas=0.95, robot1__y_meas=0.0)
    assert metrics_of(table, scenario)["collision_free"] is True


# --------------------------------------------------------------------------- limits
@pytest.mark.parametrize("excess, respected", [(0.0, True), (0.5 * LIMIT_RTOL, True), (10 * LIMIT_RTOL, False)])
def test_torque_limit_with_its_tolerance(scenario, excess, respected):
    tau = np.zeros(N)
    tau[5] = -0.25 * (1.0 + excess)
    m = metrics_of(make_table(scenario, robot2_controller__tauL=tau), scenario)
    assert m["limits_respected"] == {"torque": respected, "wheel_speed": True}
    assert m["safe"] is respected and m["collision_free"] is True


@pytest.mark.parametrize("peak, respected", [(12.0, True), (11.999999890923858, True), (12.0 + 1e-6, True),
                                             (12.0001, False), (36.7, False)])
def test_wheel_speed_limit_with_its_tolerance(scenario, peak, respected):
    """12.000 rad/s exactly (NMPC drives the wheels onto the limit) is within it; 12.0001 is not."""
    w = np.zeros(N)
    w[7] = peak
    m = metrics_of(make_table(scenario, robot1__wR=w), scenario)
    assert m["limits_respected"] == {"torque": True, "wheel_speed": respected}
    assert m["max_abs_wheel_speed"] == pytest.approx(peak)


# --------------------------------------------------------------------------- path length
def test_path_length_of_the_virtual_centre(scenario):
    angle = np.linspace(0.0, np.pi, N)  # half a circle of radius 2: 40 chords
    table = make_table(scenario, planner__vc_x=2.0 * np.cos(angle), planner__vc_y=2.0 * np.sin(angle))
    assert metrics_of(table, scenario)["path_length"] == pytest.approx(40 * 2 * 2.0 * np.sin(np.pi / 80))
    back_and_forth = np.where(np.arange(N) % 2 == 0, 0.0, 0.5)  # 40 moves of 0.5 m
    table = make_table(scenario, planner__vc_x=back_and_forth)
    assert metrics_of(table, scenario)["path_length"] == pytest.approx(20.0)


# --------------------------------------------------------------------------- no rows
def test_a_run_without_rows_cannot_be_mistaken_for_safe(scenario):
    m = metrics_of(RunTable.from_recorder(MemoryRecorder()), scenario, wall_time_s=float("nan"), completed=False,
                   error="instantiate failed")
    assert m["safe"] is False
    assert m["collision_free"] is None and m["first_collision"] is None
    assert m["limits_respected"] == {"torque": None, "wheel_speed": None}
    assert m["min_robot_gap"] is None and m["path_length"] is None
    json.dumps(m, allow_nan=False)
    assert summary_lines(m)[0].startswith("NO RESULT")


# --------------------------------------------------------------------------- the summary's first line
def test_first_line_of_a_safe_run_that_reached_its_goal(scenario):
    line = summary_lines(metrics_of(make_table(scenario), scenario))[0]
    assert line == ("OK: reached the goal (from t = 0.00 s), no collision, torques and wheel speeds within "
                    "their limits")


def test_first_line_of_a_run_that_reached_its_goal_but_was_not_safe(scenario):
    w = np.zeros(N)
    w[3] = 36.7
    x = steps(-1.0, 1.0, 10)
    cols = {"robot1__x": x, "robot1__y": 2.0, "robot1__wL": w, "planner.r1_ref_x[1]": x, "planner.r1_ref_y[1]": 2.0}
    m = metrics_of(make_table(scenario, **cols), scenario)
    assert m["goal_reached"] is True
    lines = summary_lines(m)
    assert lines[0] == ("REACHED THE GOAL BUT NOT SAFE: robot1 hit obstacles[1] at t = 0.51 s; wheel-speed limit "
                        "exceeded (36.7 rad/s > 12 rad/s)")
    assert "COLLISION" in "\n".join(lines) and "EXCEEDS" in "\n".join(lines)
    assert summary_lines(json.loads(json.dumps(m))) == lines  # the same from metrics.json


def test_first_line_when_the_goal_is_not_reached_or_the_run_failed(scenario):
    far = metrics_of(make_table(scenario, planner__vc_x=2.0), scenario)
    assert summary_lines(far)[0] == "GOAL NOT REACHED (no collision, torques and wheel speeds within their limits)"
    tau = np.full(N, 0.3)
    bad = metrics_of(make_table(scenario, planner__vc_x=2.0, robot1_controller__tauR=tau), scenario)
    assert summary_lines(bad)[0] == "GOAL NOT REACHED AND NOT SAFE: torque limit exceeded (0.3 N.m > 0.25 N.m)"
    stopped = metrics_of(make_table(scenario, robot1__x=0.9), scenario, completed=False, error="guard")
    assert summary_lines(stopped)[0] == ("RUN FAILED at t = 2.00 s; NOT SAFE before it stopped: robot1 hit robot2 "
                                         "at t = 0.00 s")


def test_the_goal_line_states_the_tolerance_as_a_requirement(scenario):
    """A goal not reached reads as one: the error beside what it needs, never 'error <= tolerance'."""
    m = dict(metrics_of(make_table(scenario), scenario), goal_reached=False, goal_error=6.768)
    line = next(s for s in summary_lines(m) if s.startswith("goal reached:"))
    assert "NO (goal error 6.768 m, needs <= 0.05 m;" in line
