"""The online planner among moving obstacles (wmr.replan), stepped as the Planner FMU steps it: every
reference body keeps clear of every moving obstacle's actual position, the references it outputs are
those it previewed, it leaves the static plan bit for bit alone when nothing comes near, and its state
round-trips; the rate profile's quintics against their boundary conditions."""
from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from controllers.interface import PREVIEW
from orchestrator import planning
from orchestrator.scenario import load_scenario
from wmr import replan, virtual_structure as vs

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def _scenario(name):
    return load_scenario(str(EXAMPLES / name))


def replay(s, t_end=None, rp=None, stop=None):
    """Step the online planner as the Planner FMU does (it sees the obstacles as at the step's start) and
    return (times (T,), the references output at them (N, T, 7), the previews (T, N, PREVIEW, 7), rp)."""
    rp = planning.online_planner(s) if rp is None else rp
    at = planning.moving_states(s)
    h = s.simulation.step_size
    t_end = planning.stop_time_for(s) if t_end is None else t_end
    times, refs, previews = [], [], []
    for k in range(int(round(t_end / h))):
        t = k * h
        if stop is not None and stop(t, rp):
            break
        rp.step(t, at(t))
        grid = t + h + h * np.arange(PREVIEW)
        _, r = rp.preview(grid)
        times.append(t + h)
        refs.append(r[:, 0])
        previews.append(r)
    return np.array(times), np.stack(refs, axis=1), np.array(previews), rp


def clearance_to_moving(s, times, refs):
    """Smallest surface gap [m] between every robot's reference body and every moving obstacle at its actual
    position at those times."""
    worst = np.inf
    for _, o in s.moving_obstacles():
        track = o.state(times)[:, :2]
        gap = np.hypot(*(refs[..., :2] - track[None]).transpose(2, 0, 1)) - o.radius - s.robot.body_radius
        worst = min(worst, float(gap.min()))
    return worst


@pytest.fixture(scope="module")
def crossing():
    s = _scenario("crossing.toml")
    return (s,) + replay(s)


@pytest.mark.slow
def test_the_reference_keeps_clear_of_an_obstacle_crossing_the_path(crossing):
    s, times, refs, _, rp = crossing
    plan = planning.plan_scenario(s)
    static = vs.robot_references(plan.trajectory, plan.offsets, s.robot, times)
    assert clearance_to_moving(s, times, static) < -0.4  # the static plan drives into it
    gap = clearance_to_moving(s, times, refs)
    assert gap >= s.planner.moving_margin - 0.01  # a constant velocity is predicted exactly
    # the formation slowed down and let it pass: later, but it reaches the goal, on the static path
    arrival = rp.trajectory().arrival_time
    assert plan.arrival_time + 1.0 < arrival < plan.arrival_time + 30.0
    assert rp.path is plan.trajectory.path and not rp.detours
    end = rp.trajectory().sample(np.array([arrival + 1.0]))
    assert np.hypot(end["x"][0] - s.planner.goal[0], end["y"][0] - s.planner.goal[1]) < 0.05


@pytest.mark.slow
def test_what_is_output_is_what_was_previewed(crossing):
    """A change of plan takes effect after the preview already output: sample j of the preview output at one
    step is the reference output j steps later (the MPCs' previews stay true), and the references change
    continuously (no jump of pose, wheel speed or torque between steps)."""
    s, times, refs, previews, _ = crossing
    for j in (1, PREVIEW - 1):
        np.testing.assert_allclose(previews[:-j, :, j], previews[j:, :, 0], rtol=0, atol=1e-9)
    step = np.abs(np.diff(refs, axis=1))
    assert np.max(step[..., :2]) < 0.05 and np.max(step[..., 3:5]) < 1.0 and np.max(step[..., 5:7]) < 0.05


@pytest.mark.slow
def test_obstacles_coming_head_on_are_passed_by_a_detour():
    s = _scenario("corridor.toml")
    times, refs, _, rp = replay(s)
    assert len(rp.detours) >= 2  # one per obstacle: waiting cannot help against an obstacle that comes on
    assert clearance_to_moving(s, times, refs) >= s.planner.moving_margin - 0.05
    fixed = [o for _, o in s.fixed_obstacles()]
    centres, radii = np.array([o.center for o in fixed]), np.array([o.radius for o in fixed])
    gap = np.hypot(*(refs[:, :, None, :2] - centres).transpose(3, 0, 1, 2)) - radii - s.robot.body_radius
    assert gap.min() >= s.planner.margin - 1e-6  # and the walls with the static margin
    assert np.max(np.abs(refs[..., 3:5])) <= s.robot.max_wheel_speed and np.max(np.abs(refs[..., 5:7])) <= (
        s.robot.max_torque)


def test_an_obstacle_that_never_comes_near_leaves_the_static_plan_bit_for_bit():
    s = _scenario("crossing.toml")
    far = [o if not o.moving else type(o)(center=(6.0, -40.0), radius=0.4, velocity=(0.0, -0.25))
           for o in s.obstacles]
    s = dataclasses.replace(s, obstacles=tuple(far))
    plan = planning.plan_scenario(s)
    times, refs, previews, rp = replay(s, t_end=20.0)
    assert not rp.changed and rp.last == "keep"
    grid = times[:, None] + s.simulation.step_size * np.arange(PREVIEW)
    _, expected = plan.preview(grid.reshape(-1))
    assert np.array_equal(previews, expected.reshape(len(s.robots), len(times), PREVIEW, 7).transpose(1, 0, 2, 3))


@pytest.mark.slow
def test_the_state_round_trips_mid_run():
    s = _scenario("corridor.toml")
    _, _, _, rp = replay(s, t_end=30.0)  # past the first detour
    assert rp.detours
    state = rp.get_state()
    fresh = planning.online_planner(s)
    fresh.set_state(state)
    grid = 30.0 + np.arange(0.0, 20.0, 0.05)
    a, b = rp.preview(grid)[1], fresh.preview(grid)[1]
    assert np.array_equal(a, b)
    assert fresh.get_state() == state


@pytest.mark.parametrize("r0, dr0, ddr0, r1", [(1.0, 0.0, 0.0, 0.25), (0.5, -0.2, 0.05, 1.0), (0.0, 0.0, 0.0, 0.75)])
def test_a_rate_change_meets_its_boundary_conditions(r0, dr0, ddr0, r1):
    """From (r, r', r'') at the change to r1 at rest after RATE_TIME; tau is the integral of r."""
    warp = replan.RateProfile([replan.RatePiece(0.0, 0.0, 0.0, r0, 0.0, 0.0, r0)]).changed(3.0, r1)
    T = replan.RATE_TIME
    piece = warp.pieces[-1]
    assert piece.r0 == r0 and piece.dr0 == 0.0  # the first piece holds r0: continuous from there
    warp = replan.RateProfile([replan.RatePiece(3.0, T, 3.0 * r0, r0, dr0, ddr0, r1)])
    tau, r, dr, ddr = (np.asarray(v) for v in warp(np.array([3.0, 3.0 + T, 3.0 + T + 1.0])))
    assert r[0] == pytest.approx(r0) and dr[0] == pytest.approx(dr0) and ddr[0] == pytest.approx(ddr0)
    assert r[1] == pytest.approx(r1) and dr[1] == pytest.approx(0.0, abs=1e-12) and ddr[1] == pytest.approx(0.0, abs=1e-9)
    t = np.linspace(3.0, 3.0 + T, 2001)
    integral = 3.0 * r0 + np.concatenate([[0.0], np.cumsum(0.5 * (warp(t)[1][1:] + warp(t)[1][:-1]) * np.diff(t))])
    np.testing.assert_allclose(warp(t)[0], integral, atol=1e-6)
    np.testing.assert_allclose(tau[2] - tau[1], r1, atol=1e-12)  # then held
