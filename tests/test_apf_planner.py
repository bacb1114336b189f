"""Potential field (eqs. 47-53), the planner on the paper's layout and the virtual-structure reference."""
import numpy as np
import pytest

from wmr import apf, path, planner, robot, virtual_structure as vs
from wmr.config import PlannerConfig
from wmr.params import RobotParams

P = RobotParams()
CENTERS = np.array([[-1.25, 1.3], [0.5, 3.1], [1.6, 1.0]])  # Table 3
RADII = np.array([1.5, 1.0, 1.5])
OFFSETS = np.array([(0.104, 0.136), (-0.712, -0.656), (-0.88, 0.88)])  # Table 2
R = planner.formation_radius(OFFSETS)


def paper_field(eta, clearance=0.0, rho0=None):
    """The paper's literal reading: rho_ob from the centre, rho_0 = R + r_obs (eq. 54)."""
    return apf.Field.build((2.2, 4.8), CENTERS, clearance, RADII + R if rho0 is None else rho0,
                           1.0, eta, 2.0, 1.0)


def fd_grad(fun, q, eps=1e-6):
    return np.array([(fun(q + eps * e) - fun(q - eps * e)) / (2 * eps) for e in np.eye(2)])


def test_formation_radius_eq55():
    assert R == pytest.approx(1.2445, abs=1e-4)


@pytest.mark.parametrize("q", [(0.3, -1.2), (3.5, 0.4), (2.0, 5.2), (-2.0, 3.0), (1.9, 4.7)])
def test_gradient_matches_finite_differences(q):
    f = paper_field(0.5)
    q = np.array(q)
    np.testing.assert_allclose(apf.gradient(q, f), fd_grad(lambda z: apf.potential(z, f), q), rtol=1e-6, atol=1e-8)


def test_saturated_attraction():
    f = paper_field(0.0)
    far = np.array([10.0, 10.0])
    assert np.linalg.norm(apf.attractive_gradient(far, f)) == pytest.approx(f.xi * f.saturation_distance)
    near = np.array([2.3, 4.8])
    np.testing.assert_allclose(apf.attractive_gradient(near, f), f.xi * (near - f.goal))


def test_goal_is_the_global_minimum_with_rho_g_factor():
    """The rho_g^n factor (eq. 52) makes the repulsion vanish at the goal even inside an influence zone."""
    f = paper_field(1.0, rho0=RADII + 3.0)
    assert apf.potential(f.goal, f) == 0.0
    np.testing.assert_allclose(apf.gradient(f.goal, f), 0.0, atol=1e-12)


@pytest.mark.parametrize("q,phi", [((4.8, 0.0), 1.5), ((4.3, 2.5), 2.0), ((1.0, -2.5), 0.2)])
def test_formation_force_matches_finite_differences(q, phi):
    fld = planner.build_field(PlannerConfig(), CENTERS, RADII, P)
    q = np.array(q)
    grad = fd_grad(lambda z: apf.formation_potential(z, phi, OFFSETS, fld), q)
    np.testing.assert_allclose(apf.formation_force(q, phi, OFFSETS, fld), -grad, rtol=1e-6, atol=1e-8)


def _fields():
    """Fields covering both readings, no obstacles, an obstacle whose influence covers the goal
    and a different n."""
    yield planner.build_field(PlannerConfig(), CENTERS, RADII, P)
    yield paper_field(0.5)
    yield apf.Field.build((2.2, 4.8), np.zeros((0, 2)), 0.0, 1.0, 1.0, 1.0, 2.0, 1.0)
    yield apf.Field.build((0.5, 0.5), [[0.0, 0.0], [3.0, 1.0]], [0.8, 0.5], [2.0, 0.7], 0.7, 1.3, 1.5, 0.6)


def test_scalar_formation_force_equals_the_vectorised_one():
    """The planner's float fast path computes formation_force, for any goal, to 1e-12 at random
    points, including points inside clearance discs (clamped rho_ob), beyond every influence and
    at the goal."""
    import dataclasses

    rng = np.random.default_rng(7)
    for fld in _fields():
        offsets = OFFSETS if len(fld.centers) != 2 else np.array([(0.3, 0.0), (-0.2, 0.4)])
        force = apf.formation_force_function(offsets, fld)
        points = np.vstack([rng.uniform([-5.0, -4.0], [6.0, 7.0], (400, 2)),
                            fld.centers + rng.uniform(-0.5, 0.5, fld.centers.shape), fld.goal[None]])
        for k, q in enumerate(points):
            phi = rng.uniform(-4.0, 4.0)
            goal = fld.goal if k % 3 == 0 else q + rng.uniform(-1.5, 1.5, 2)  # the sub-goal moves
            ref = apf.formation_force(q, phi, offsets, dataclasses.replace(fld, goal=np.asarray(goal, float)))
            got = np.array(force(float(q[0]), float(q[1]), phi, float(goal[0]), float(goal[1])))
            np.testing.assert_allclose(got, ref, rtol=0, atol=1e-12 * max(1.0, float(np.max(np.abs(ref)))))


def test_references_equal_per_robot_reference(paper_plan):
    """Plan.references (one time-law and path evaluation for all robots) and Plan.preview
    give exactly what Plan.reference and the trajectory's pose give robot by robot."""
    for t in (np.arange(-1.0, paper_plan.arrival_time + 2.0, 0.0137),  # every phase of the time law
              1.2 + 0.05 * np.arange(21), 30.0 + 0.05 * np.arange(21), paper_plan.arrival_time + 0.05 * np.arange(21),
              np.linspace(0.0, paper_plan.arrival_time, 42).reshape(6, 7), 12.3):
        refs = paper_plan.references(t)
        pose, prefs = paper_plan.preview(t)
        assert refs.shape == (3,) + np.shape(t) + (7,)
        np.testing.assert_array_equal(prefs, refs)
        for i in range(3):
            np.testing.assert_allclose(refs[i], paper_plan.reference(i, t), rtol=0, atol=1e-12)
        single = paper_plan.trajectory.pose(t)
        for k, v in single.items():
            np.testing.assert_allclose(pose[k], v, rtol=0, atol=1e-12)


def test_time_law_shortcuts_equal_the_general_expressions():
    """TimeLaw's cruise and at-rest shortcuts give what its general expressions give."""
    law = path.TimeLaw(10.0, 0.25, 3.0)
    for t0 in np.arange(-1.0, law.duration + 2.0, 0.05):
        t = t0 + 0.05 * np.arange(21)
        general = law(np.concatenate([t, [-1.0]]))  # the sample at -1 s forces the general branch
        for got, ref in zip(law(t), general):
            np.testing.assert_array_equal(got, ref[:-1])


def descend(f, start=(-0.2, -1.5), ds=0.01, n=4000):
    """Plain normalised gradient descent on the paper's field (no escape)."""
    q = np.array(start, float)
    for _ in range(n):
        g = apf.gradient(q, f)
        if np.linalg.norm(q - f.goal) < 0.02 or np.linalg.norm(g) < 1e-12:
            break
        q = q - ds * g / np.linalg.norm(g)
    return q


def test_plain_apf_is_trapped_or_crosses_an_obstacle_on_the_paper_layout():
    """NOTES section 3: strong repulsion stops below the junction of obstacles 1 and 3 ..."""
    stuck = descend(paper_field(5.0))
    assert np.linalg.norm(stuck - (2.2, 4.8)) > 5.0
    assert np.linalg.norm(stuck - (0.05, -1.0)) < 0.3
    # ... weak repulsion reaches the goal only by driving the centre through obstacle 2 or 3
    f = paper_field(0.05)
    q, inside = np.array([-0.2, -1.5]), False
    for _ in range(4000):
        g = apf.gradient(q, f)
        if np.linalg.norm(q - f.goal) < 0.02:
            break
        q = q - 0.01 * g / np.linalg.norm(g)
        inside |= bool(np.any(np.linalg.norm(CENTERS - q, axis=1) < RADII))
    assert inside


@pytest.fixture(scope="module")
def paper_plan():
    return planner.plan(PlannerConfig(), CENTERS, RADII, OFFSETS, P)


def test_paper_plan_reaches_the_goal_round_the_right_of_obstacle_3_with_every_robot_clear(paper_plan):
    """The route goes round the right of the wall of obstacles 1-3 (NOTES section 3: the shorter
    way), the path is much shorter than the 15.9 m of the earlier vortex planner, and every
    robot's reference body keeps the margin from every obstacle."""
    traj = paper_plan.trajectory
    end = traj.pose(traj.arrival_time + 1.0)
    assert np.hypot(end["x"] - 2.2, end["y"] - 4.8) < 0.01
    t = np.arange(0.0, traj.arrival_time + 1.0, 0.01)
    clear = planner.reference_clearances(traj, OFFSETS, P, CENTERS, RADII, t)
    assert np.min(clear) >= PlannerConfig().margin - 1e-9
    assert 2 in paper_plan.route.obstacles  # it goes round obstacle 3 (0-based 2) ...
    assert np.max(traj.path.x) > 1.6 + 1.5  # ... on its right
    assert traj.path.length < 0.8 * 15.9
    assert traj.path.length <= 1.05 * paper_plan.route.length


def test_reference_respects_the_limits_it_was_timed_for(paper_plan):
    t = np.arange(0.0, paper_plan.arrival_time + 1.0, 0.01)
    for i in range(3):
        ref = paper_plan.reference(i, t)
        assert np.max(np.abs(ref[:, 3:5])) <= planner.SPEED_FRACTION * P.max_wheel_speed + 1e-9
        assert np.max(np.abs(ref[:, 5:7])) <= planner.TORQUE_FRACTION * P.max_torque + 1e-9


def test_reference_is_dynamically_consistent(paper_plan):
    """Differential flatness: d/dt of the reference state equals eq. 34 at the reference torques."""
    t = np.arange(0.0, paper_plan.arrival_time, 0.005)
    for i in range(3):
        ref = paper_plan.reference(i, t)
        dnum = np.gradient(ref[:, :5], t, axis=0)
        dnum[:, 2] = np.gradient(np.unwrap(ref[:, 2]), t)
        dyn = robot.dynamics(ref[:, :5], ref[:, 5:], P)
        err = np.abs(dnum - dyn)[2:-2]
        assert np.max(err[:, :3]) < 2e-3  # velocities [m/s, rad/s]
        assert np.percentile(err[:, 3:], 99) < 0.05  # wheel accelerations [rad/s^2]


def test_reference_starts_and_ends_at_rest(paper_plan):
    for i in range(3):
        ref = paper_plan.reference(i, np.array([0.0, paper_plan.arrival_time + 0.5]))
        np.testing.assert_allclose(ref[:, 3:5], 0.0, atol=1e-12)


def test_slots_keep_the_formation_shape(paper_plan):
    """Eq. 42: axle midpoints stay at the offsets' mutual distances."""
    t = np.linspace(0.0, paper_plan.arrival_time, 50)
    pa = []
    for i in range(3):
        ref = paper_plan.reference(i, t)
        pa.append(ref[:, :2] - P.com_offset * np.stack([np.cos(ref[:, 2]), np.sin(ref[:, 2])], axis=1))
    for i in range(3):
        for j in range(i + 1, 3):
            d = np.linalg.norm(pa[i] - pa[j], axis=1)
            assert np.allclose(d, np.linalg.norm(OFFSETS[i] - OFFSETS[j]), atol=1e-9)


def test_time_law_is_rest_to_rest():
    law = path.TimeLaw(10.0, 0.25, 3.0)
    s, sd, sdd = law(np.array([0.0, law.ramp, law.duration / 2, law.duration, law.duration + 5]))
    assert s[0] == 0.0 and s[-1] == 10.0 and s[-2] == pytest.approx(10.0)
    assert sd[0] == 0.0 and sd[1] == pytest.approx(0.25) and sd[-1] == 0.0
    t = np.linspace(0, law.duration, 20001)
    s, sd, sdd = law(t)
    np.testing.assert_allclose(np.gradient(s, t)[1:-1], sd[1:-1], atol=1e-5)
    np.testing.assert_allclose(np.gradient(sd, t)[1:-1], sdd[1:-1], atol=1e-3)


def test_no_obstacles_straight_line():
    cfg = PlannerConfig(start=(0.0, 0.0, 0.0), goal=(5.0, 0.0))
    pl = planner.plan(cfg, np.zeros((0, 2)), np.zeros(0), [(0.0, 0.0)], P)
    assert pl.trajectory.path.length == pytest.approx(5.0, abs=0.02)
    ref = pl.reference(0, np.linspace(0, pl.arrival_time, 100))
    np.testing.assert_allclose(ref[:, 1], 0.0, atol=1e-9)


def test_unreachable_goal_raises_naming_the_ring():
    cfg = PlannerConfig(start=(0.0, 0.0, 0.0), goal=(5.0, 0.0))
    ring = np.array([[5 + 1.3 * np.cos(a), 1.3 * np.sin(a)] for a in np.linspace(0, 2 * np.pi, 12, endpoint=False)])
    with pytest.raises(path.PlanningError, match="the goal is enclosed by " + ", ".join(
            rf"obstacles\[{k}\]" for k in range(1, 13))):
        planner.plan(cfg, ring, np.full(12, 0.5), [(0.0, 0.0)], P)


@pytest.mark.parametrize("change", [{"robot": {"mass": 1e6}}, {"robot": {"max_torque": 1e-6}},
                                    {"robot": {"wheel_radius": 1e-6}}, {"planner": {"ramp_time": 1e6}},
                                    {"robot": {"inertia": 1e6}}])
def test_a_plan_slower_than_the_longest_run_is_refused_quickly(change):
    """Limits that force a crawl: a PlanningError naming the arrival time, before the timing
    law samples the whole arrival time (which used to take minutes or all the memory)."""
    import dataclasses

    from orchestrator.scenario import load_scenario
    from wmr.planner import MAX_ARRIVAL_TIME

    s = load_scenario("paper")
    robot = dataclasses.replace(s.robot, **change.get("robot", {}))
    cfg = dataclasses.replace(s.planner, **change.get("planner", {}))
    centers = np.array([o.center for o in s.obstacles])
    radii = np.array([o.radius for o in s.obstacles])
    offsets = np.array([r.offset for r in s.robots])
    with pytest.raises(path.PlanningError, match=f"more than {MAX_ARRIVAL_TIME:g} s"):
        planner.plan(cfg, centers, radii, offsets, robot)
