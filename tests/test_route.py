"""The disc route (wmr.route) and the planned path against an independent shortest route.

The reference (orchestrator.bench.route_reference: an occupancy grid, Dijkstra and line-of-sight
smoothing) shares no code with the tangent graph; hand-built layouts have analytic answers.
"""
import math

import numpy as np
import pytest

from orchestrator.bench import route_reference
from wmr import path, planner, route
from wmr.config import PlannerConfig
from wmr.params import RobotParams

P = RobotParams()
PAPER_OFFSETS = np.array([(0.104, 0.136), (-0.712, -0.656), (-0.88, 0.88)])  # Table 2
DISC = planner.disc_radius(PAPER_OFFSETS, P)
MARGIN = PlannerConfig().margin


def tangent_arc_tangent(start, goal, center, a, far_side=False) -> float:
    """Analytic length of the route round one circle: two tangents and the arc between their
    tangent points, on the side of the circle that faces the start-goal line (or the far side)."""
    s, g, c = (np.asarray(v, float) for v in (start, goal, center))
    d1, d2 = np.linalg.norm(s - c), np.linalg.norm(g - c)
    between = math.acos(np.dot(s - c, g - c) / (d1 * d2))
    arc = (2.0 * math.pi - between if far_side else between) - math.acos(a / d1) - math.acos(a / d2)
    return math.sqrt(d1 * d1 - a * a) + math.sqrt(d2 * d2 - a * a) + a * arc


def reference_length(start, goal, centers, a) -> float:
    found = route_reference.shortest_disc_route(start, goal, centers, a, h=0.02)
    assert found is not None
    return found[0]


def outside(points, centers, a, tol=1e-6) -> bool:
    d = np.linalg.norm(np.asarray(points)[:, None, :] - np.asarray(centers)[None], axis=-1)
    return bool(np.all(d >= np.asarray(a)[None] - tol))


def assert_g1(rt: route.Route) -> None:
    """Consecutive pieces meet at one point with one tangent."""
    for k in range(1, len(rt.pieces)):
        s = rt.starts[k]
        np.testing.assert_allclose(rt.point(s - 1e-9), rt.point(s + 1e-9), atol=1e-6)
        np.testing.assert_allclose(rt.tangent(s - 1e-9), rt.tangent(s + 1e-9), atol=1e-6)


@pytest.mark.parametrize("center,a", [((5.0, 0.0), 2.0), ((5.0, 0.6), 1.7), ((3.0, -0.4), 1.2)])
def test_one_circle_between_start_and_goal_is_tangent_arc_tangent(center, a):
    start, goal = (0.0, 0.0), (10.0, 0.0)
    rt = route.shortest_route(start, goal, [center], [a])
    exact = tangent_arc_tangent(start, goal, center, a)
    assert rt.length == pytest.approx(exact, abs=1e-9)
    assert [pc[0] for pc in rt.pieces] == ["line", "arc", "line"]
    assert rt.obstacles == (-1, 0, -1)
    assert outside(rt.sample(0.005), [center], [a])
    assert_g1(rt)
    ref = reference_length(start, goal, [center], [a])  # independent: 1 % above the exact length at most
    assert exact - 1e-6 <= ref <= 1.01 * exact


def test_a_gap_narrower_than_the_disc_is_gone_round():
    """Two obstacles 2.6 m apart on either side of the straight line: the formation's disc
    (diameter 2.79 m) does not pass; the route goes round the pair, as the reference does."""
    centers = np.array([(5.0, 1.8), (5.0, -1.8)])
    radii = np.array([0.5, 0.5])
    start, goal = (0.0, 0.0, 0.0), (10.0, 0.0)
    a = route.inflated_radii(centers, radii, DISC, MARGIN, start, goal)
    assert a[0] + a[1] > 3.6  # the grown circles overlap: one wall
    rt = route.shortest_route(start, goal, centers, a)
    pts = rt.sample(0.01)
    at_gap = pts[np.argmin(np.abs(pts[:, 0] - 5.0))]
    assert abs(at_gap[1]) >= 1.8 + a[0] - 1e-3  # beyond the wall, not through the gap
    assert outside(pts, centers, a)
    assert rt.length == pytest.approx(tangent_arc_tangent(start[:2], goal, centers[0], a[0], far_side=True), abs=1e-9)
    assert rt.length == pytest.approx(reference_length(start, goal, centers, a), rel=0.01)


def test_a_gap_the_disc_passes_only_without_its_margin_is_used():
    """A 2.85 m gap: wider than the disc (2.79 m), narrower than disc + margins (2.99 m). The
    margin shrinks to what the gap leaves and the route goes straight through it."""
    half = 0.5 + 2.85 / 2
    centers = np.array([(5.0, half), (5.0, -half)])
    radii = np.array([0.5, 0.5])
    a = route.inflated_radii(centers, radii, DISC, MARGIN, (0.0, 0.0), (10.0, 0.0))
    np.testing.assert_allclose(a, 0.5 + DISC + (2.85 - 2 * DISC) / 2 - route.ENDPOINT_CLEARANCE)
    rt = route.shortest_route((0.0, 0.0), (10.0, 0.0), centers, a)
    assert rt.length == pytest.approx(10.0, abs=1e-9)
    wide = route.inflated_radii(centers * [1, 2], radii, DISC, MARGIN, (0.0, 0.0), (10.0, 0.0))
    np.testing.assert_allclose(wide, 0.5 + DISC + MARGIN)  # where it fits, the whole margin


def test_overlapping_obstacles_form_one_wall():
    """Three overlapping obstacles across the line: the route goes round the whole wall (over
    its shorter end), never between them."""
    centers = np.array([(5.0, -0.6), (5.4, 1.5), (4.8, -2.7)])
    radii = np.array([1.2, 1.0, 1.1])
    start, goal = (0.0, 0.0), (10.0, 0.5)
    a = route.inflated_radii(centers, radii, DISC, MARGIN, start, goal)
    rt = route.shortest_route(start, goal, centers, a)
    assert outside(rt.sample(0.005), centers, a)
    assert set(rt.obstacles) - {-1} == {1}  # over the top of obstacle 2, the wall's shorter end
    assert rt.length == pytest.approx(reference_length(start, goal, centers, a), rel=0.01)
    assert_g1(rt)


def ring(center, radius, count, size):
    angles = np.linspace(0.0, 2.0 * np.pi, count, endpoint=False)
    return np.asarray(center) + radius * np.stack([np.cos(angles), np.sin(angles)], 1), np.full(count, size)


def test_an_enclosed_goal_is_refused_naming_the_wall():
    ring_c, ring_r = ring((6.0, 0.0), 3.0, 10, 1.0)
    centers = np.vstack([ring_c, [(-4.0, 3.0)]])  # obstacle 11 is no part of the wall
    radii = np.append(ring_r, 0.5)
    cfg = PlannerConfig(start=(0.0, 0.0, 0.0), goal=(6.0, 0.0))
    with pytest.raises(route.RouteBlocked) as info:
        planner.plan(cfg, centers, radii, PAPER_OFFSETS, P)
    assert info.value.goal_wall == tuple(range(10)) and info.value.start_wall == ()
    message = str(info.value)
    assert "the goal is enclosed by " + ", ".join(f"obstacles[{k}]" for k in range(1, 11)) in message
    assert "obstacles[11]" not in message
    assert route_reference.shortest_disc_route(
        cfg.start, cfg.goal, centers, route_reference.disc_circles(centers, radii, DISC, cfg.start, cfg.goal)) is None


def test_an_enclosed_start_is_refused_saying_the_formation_cannot_leave():
    ring_c, ring_r = ring((0.0, 0.0), 2.6, 8, 0.9)
    cfg = PlannerConfig(start=(0.0, 0.0, 0.0), goal=(8.0, 0.0))
    with pytest.raises(path.PlanningError, match=r"the start is enclosed by obstacles\[1\], .*obstacles\[8\] "
                                                 r"\(the formation cannot leave it\)"):
        planner.plan(cfg, ring_c, ring_r, PAPER_OFFSETS, P)


def test_a_start_inside_an_obstacle_is_refused():
    cfg = PlannerConfig(start=(0.0, 0.0, 0.0), goal=(8.0, 0.0))
    with pytest.raises(path.PlanningError, match=r"the start \(0, 0\) lies inside obstacles\[2\]"):
        planner.plan(cfg, [(4.0, 0.0), (0.2, 0.0)], [1.0, 0.5], PAPER_OFFSETS, P)


def test_an_endpoint_inside_a_grown_circle_shrinks_it_to_what_the_endpoint_leaves():
    """The paper's start lies 4 mm inside obstacle 1's circle grown by disc + margin, its goal
    inside obstacle 2's: those circles shrink to 1 mm short of the endpoint, the others not."""
    centers = np.array([(-1.25, 1.3), (0.5, 3.1), (1.6, 1.0)])
    radii = np.array([1.5, 1.0, 1.5])
    start, goal = (-0.2, -1.5), (2.2, 4.8)
    a = route.inflated_radii(centers, radii, DISC, MARGIN, start, goal)
    full = radii + DISC + MARGIN
    assert a[0] == pytest.approx(np.hypot(*(centers[0] - start)) - route.ENDPOINT_CLEARANCE)
    assert a[1] == pytest.approx(np.hypot(*(centers[1] - goal)) - route.ENDPOINT_CLEARANCE)
    assert full[0] - a[0] == pytest.approx(0.004 + route.ENDPOINT_CLEARANCE, abs=5e-4)
    assert a[2] == pytest.approx(full[2])


def test_a_heading_aware_route_leaves_along_the_start_heading():
    """With a StartTurn the route's first piece is tangent to the start heading, and the turn
    keeps every robot's body clear."""
    centers, radii = np.array([(6.0, 0.3)]), np.array([1.0])
    cfg = PlannerConfig(start=(0.0, 0.0, 0.6), goal=(12.0, 0.0))
    rt = planner.find_route(cfg, centers, radii, PAPER_OFFSETS, P, planner.start_turn_radius(PAPER_OFFSETS, P))
    np.testing.assert_allclose(rt.tangent(0.0), (math.cos(0.6), math.sin(0.6)), atol=1e-9)
    assert rt.pieces[0][0] == "arc" and rt.pieces[0][5] == -1.0  # turning right, towards the goal
    free = planner.find_route(cfg, centers, radii, PAPER_OFFSETS, P)
    assert free.length < rt.length < free.length + 1.0
    assert_g1(rt)


@pytest.mark.slow
def test_random_circles_agree_with_the_reference():
    """The tangent graph's length is the exact shortest: the grid reference is never shorter
    (beyond rounding) and at most 1.5 % longer; both agree on whether a route exists."""
    rng = np.random.default_rng(3)
    start, goal = np.array([0.0, 0.0]), np.array([10.0, 0.0])
    for _ in range(12):
        k = int(rng.integers(1, 7))
        centers = rng.uniform([1.5, -3.0], [8.5, 3.0], (k, 2))
        a = route_reference.disc_circles(centers, rng.uniform(0.2, 1.2, k), 0.8, start, goal)
        found = route_reference.shortest_disc_route(start, goal, centers, a, h=0.02)
        try:
            rt = route.shortest_route(start, goal, centers, a)
        except route.RouteBlocked:
            assert found is None
            continue
        assert found is not None
        assert rt.length - 1e-6 <= found[0] <= 1.015 * rt.length
        assert outside(rt.sample(0.01), centers, a)


# --------------------------------------------------------------------------- planned paths
def planned_against_reference(cfg, centers, radii, offsets=PAPER_OFFSETS):
    """Plan; check the centre path against the independent shortest disc route (bare disc) and
    every reference body against the margin; return the plan."""
    pl = planner.plan(cfg, centers, radii, offsets, P)
    circles = route_reference.disc_circles(centers, radii, planner.disc_radius(offsets, P), cfg.start, cfg.goal)
    shortest = reference_length(cfg.start, cfg.goal, centers, circles)
    geo = pl.trajectory.path
    assert geo.length <= 1.3 * shortest
    assert math.hypot(geo.x[-1] - cfg.goal[0], geo.y[-1] - cfg.goal[1]) <= 0.005
    t = np.arange(0.0, pl.arrival_time + 0.5, 0.01)
    clear = planner.reference_clearances(pl.trajectory, offsets, P, centers, radii, t)
    assert np.min(clear) >= cfg.margin - 1e-9
    return pl, shortest


def test_the_issues_layout_goes_through_the_3_m_gap():
    """Issue 12: one obstacle blocks the straight line, a gap of almost 3 m (2.9 m) lies on one
    side and a wall on the other.  The planner takes the gap (the disc, 2.79 m, passes with
    the margin shrunk) instead of a detour more than twice as long."""
    centers = np.array([(5.0, 0.0), (5.0, 1.2 + 2.9 + 1.0), (5.0, -2.4)])
    radii = np.array([1.2, 1.0, 1.5])
    cfg = PlannerConfig(start=(0.0, 0.5, 0.0), goal=(10.0, 0.5))
    pl, shortest = planned_against_reference(cfg, centers, radii)
    geo = pl.trajectory.path
    at_gap = np.argmin(np.abs(geo.x - 5.0))
    assert 1.2 < geo.y[at_gap] < 1.2 + 2.9
    assert pl.route.length == pytest.approx(shortest, rel=0.01)
    assert geo.length <= 1.1 * shortest


@pytest.mark.parametrize("layout", ["one", "pair", "wall", "five robots"])
def test_planned_path_is_near_shortest_and_clear(layout):
    """The planned centre path (not only the route) within 1.3 times the independent shortest
    disc route, every reference body keeping the margin from every obstacle."""
    offsets = PAPER_OFFSETS
    if layout == "one":
        centers, radii, cfg = [(5.0, 0.2)], [1.0], PlannerConfig(start=(0.0, 0.0, 0.2), goal=(10.0, 0.0))
    elif layout == "pair":
        centers, radii = [(4.0, 1.6), (7.0, -1.7)], [0.8, 1.0]
        cfg = PlannerConfig(start=(0.0, 0.0, 0.0), goal=(11.0, 0.5))
    elif layout == "wall":
        centers, radii = [(5.0, -0.6), (5.4, 1.5), (4.8, -2.7)], [1.2, 1.0, 1.1]
        cfg = PlannerConfig(start=(0.0, 0.0, 0.1), goal=(10.0, 0.5))
    else:  # examples/five_robots.toml
        offsets = np.array([(1.0, 0.0), (0.309, 0.951), (-0.809, 0.588), (-0.809, -0.588), (0.309, -0.951)])
        centers, radii = [(4.0, 0.5), (6.5, 4.0), (3.5, 4.5), (8.0, 1.0)], [0.8, 0.6, 1.0, 0.7]
        cfg = PlannerConfig(start=(0.0, 0.0, 0.0), goal=(9.0, 5.0))
    pl, shortest = planned_against_reference(cfg, np.array(centers), np.array(radii), offsets)
    assert pl.trajectory.path.length >= 0.97 * shortest  # a centre path cannot beat the disc by much


@pytest.mark.parametrize("seed", [3, 17, 42, 139])
def test_generated_layouts_are_planned_near_shortest(seed):
    from orchestrator.layouts import random_scenario
    from orchestrator.scenario import scenario_from_dict

    s = scenario_from_dict(random_scenario(seed), f"seed {seed}")
    cfg, centers, radii, offsets, _ = s.planner_arguments()
    planned_against_reference(cfg, centers, radii, offsets)


def test_paper_route_is_round_the_right_of_obstacle_3():
    """On the paper's layout the shortest disc route goes round the right of obstacle 3 and the
    path follows it closely (it was 15.9 m with the vortex planner, out to x = 6.3 m)."""
    centers = np.array([(-1.25, 1.3), (0.5, 3.1), (1.6, 1.0)])
    radii = np.array([1.5, 1.0, 1.5])
    pl, shortest = planned_against_reference(PlannerConfig(), centers, radii)
    assert pl.route.obstacles[pl.route.obstacles.index(2)] == 2 and np.max(pl.trajectory.path.x) < 5.0
    assert pl.trajectory.path.length < 1.05 * shortest < 15.9
