"""The Planner slave's outputs are the plan's preview, however many steps one evaluation serves.

The static plan's outputs are evaluated for several communication points at once
(:data:`fmus.planner_fmu.AHEAD`); every step's outputs must be exactly (bit for bit) those of
:meth:`wmr.planner.Plan.preview` evaluated at that step's output time alone, on the master's
grid ``t0 + k h`` and off it, for random grids, preview steps and formations.
"""
import numpy as np
import pytest

from controllers.interface import PREVIEW, REF_SIGNALS, planner_ref_array
from fmus.planner_fmu import AHEAD, Planner
from orchestrator.cosim import system
from orchestrator.scenario import load_scenario
from wmr import obstacles

PAPER = load_scenario("paper")


def _planner(preview_step: float, offsets=None, start_time: float = 0.0) -> tuple[Planner, dict]:
    par = dict(system._planner_component(PAPER, None).parameters)
    par["preview_step"] = preview_step
    if offsets is not None:
        par["n_robots"] = len(offsets)
        for i, (x, y) in enumerate(offsets, start=1):
            par[f"offset_x[{i}]"], par[f"offset_y[{i}]"] = x, y
    slave = Planner(instance_name="p", resources=".")
    names = {v.name: vr for vr, v in slave.vars.items()}
    ints = {k: v for k, v in par.items() if k in ("n_obstacles", "n_robots")}
    reals = {k: float(v) for k, v in par.items() if k not in ints}
    slave.set_real([names[k] for k in reals], list(reals.values()))
    slave.set_integer([names[k] for k in ints], list(ints.values()))
    slave.setup_experiment(start_time, None, None)
    slave.exit_initialization_mode()
    return slave, names


def _outputs(slave: Planner, names: dict, n: int) -> np.ndarray:
    vrs = [names[f"vc_{s}"] for s in ("x", "y", "phi", "v", "omega")] + [names["arrival_time"]]
    for i in range(n):
        for s in REF_SIGNALS:
            vrs += [names[f"{planner_ref_array(i, s)}[{k}]"] for k in range(1, PREVIEW + 1)]
    return np.array(slave.get_real(vrs))


def _expected(slave: Planner, t: float, preview_step: float) -> np.ndarray:
    """The outputs at ``t`` from one evaluation of the plan at that time alone."""
    plan = slave.plan
    pose, refs = plan.preview(t + preview_step * np.arange(PREVIEW))
    arrival = plan.arrival_time if np.isfinite(plan.arrival_time) else -1.0
    head = [pose[k][0] for k in ("x", "y", "phi", "v", "omega")] + [arrival]
    return np.concatenate([head, *(refs[i].T.ravel() for i in range(len(plan.offsets)))])


@pytest.mark.parametrize("seed", range(3))
def test_every_step_outputs_the_preview_at_its_time_bit_for_bit(seed):
    rng = np.random.default_rng(seed)
    h = float(rng.choice([0.05, 0.02, 0.1])) * float(rng.uniform(0.8, 1.2))
    preview_step = float(rng.uniform(0.02, 0.1))
    t0 = float(rng.choice([0.0, rng.uniform(-1.0, 3.0)]))
    offsets = [(0.0, 0.0), (-0.6, 0.5)] if seed == 2 else [r.offset for r in PAPER.robots]  # or another formation
    slave, names = _planner(preview_step, offsets, t0)
    n_steps = int(round(slave.plan.arrival_time / h)) + 2 * AHEAD + 5  # ramps, cruise and rest on the goal
    served = 0
    for k in range(n_steps):
        t = t0 + k * h
        before = slave._ahead
        assert slave.do_step(t, h)
        served += slave._ahead is before  # no new evaluation
        np.testing.assert_array_equal(_outputs(slave, names, len(offsets)), _expected(slave, t + h, preview_step))
    assert served > n_steps // 2  # most steps were served by an earlier evaluation


def test_steps_off_the_grid_are_evaluated_alone_and_stay_exact():
    slave, names = _planner(0.05)
    rng = np.random.default_rng(7)
    for t in np.sort(rng.uniform(0.0, 60.0, 40)):
        h = float(rng.uniform(0.01, 0.2))
        assert slave.do_step(float(t), h)
        np.testing.assert_array_equal(_outputs(slave, names, 3), _expected(slave, float(t) + h, 0.05))


def test_a_changed_plan_is_output_instead_of_the_static_rows():
    """Once a moving obstacle makes the online planner change the plan, the steps output its preview
    (not rows evaluated earlier from the static plan)."""
    slave, names = _planner(0.05)
    h = 0.05
    for k in range(40):
        assert slave.do_step(k * h, h)
    assert slave._ahead  # static rows evaluated ahead
    # an obstacle standing on the path a few metres ahead of the centre
    traj = slave.plan.trajectory
    ahead = traj.pose(np.array([12.0]))
    port = {s: names[obstacles.planner_port(0, s)] for s in ("x", "y", "vx", "vy", "r")}
    slave.set_real([port["x"], port["y"], port["vx"], port["vy"], port["r"]],
                   [float(ahead["x"][0]), float(ahead["y"][0]), 0.0, 0.0, 0.3])
    for k in range(40, 80):
        t = k * h
        assert slave.do_step(t, h)
        if slave.online.changed:
            break
    assert slave.online.changed
    pose, refs = slave.online.preview(t + h + 0.05 * np.arange(PREVIEW))
    got = _outputs(slave, names, 3)
    np.testing.assert_array_equal(got[:5], [pose[k][0] for k in ("x", "y", "phi", "v", "omega")])
    np.testing.assert_array_equal(got[6:], np.concatenate([refs[i].T.ravel() for i in range(3)]))
    static = _expected(slave, t + h, 0.05)
    assert not np.array_equal(got[6:], static[6:])  # the test would see the static rows


@pytest.mark.parametrize("radius", [-0.1, 0.3])
def test_any_nonzero_moving_radius_is_read_and_a_negative_one_discards_the_step(radius):
    """With every moving radius 0 the step skips reading the obstacles; any other radius (in any
    slot) reads them all: a negative one discards the step, NaN or a positive one do not."""
    slave, names = _planner(0.05)
    assert slave.do_step(0.0, 0.05)
    k = obstacles.MAX_MOVING - 1  # the last slot
    # far from the path: present, but no reason to replan
    slave.set_real([names[obstacles.planner_port(k, s)] for s in ("x", "y", "r")], [500.0, 500.0, radius])
    assert slave.do_step(0.05, 0.05) == (not radius < 0)
    if radius > 0:
        assert not slave.online.changed  # far away: the static plan stays
        np.testing.assert_array_equal(_outputs(slave, names, 3), _expected(slave, 0.1, 0.05))
