"""Collision avoidance in the controllers (controllers/avoidance.py): clearance kept from an
obstacle on the reference's path and between two robots whose slots swap, for every kind;
the NMPC's rows against finite differences, its two paths equal, the slack reported; with
avoidance off the obstacles are ignored bit for bit."""
import dataclasses
import math

import daqp
import numpy as np
import pytest

from controllers import avoidance, nmpc_codegen, registry
from controllers.nmpc import NMPCTuning, NonlinearMPC
from controllers.interface import NO_PLAN, PREVIEW
from wmr import robot
from controller_cases import P, TS, circle_reference
from controller_cases import controller_inputs as inputs

KINDS = ("nmpc", "mpc", "laguerre", "fl")
#: an obstacle of radius 0.3 m across a straight reference along y = 0 (slightly off it: a
#: disc centred on the line is a symmetric deadlock for any local method)
OBSTACLE = np.array([[1.2, 0.08, 0.0, 0.0, 0.3]])


def controller(kind: str, on: bool, delay: int = 1, **settings):
    entry = registry.get(kind)
    tuning = entry.settings(avoidance=on, **settings)
    return entry.factory(P, TS, tuning, horizon=10, formation_cost=True, delay_steps=delay, resources=None)


def line(t):
    return circle_reference(t, 0.3, np.inf, heading=0.0)


def clearance(x, obstacles, t=0.0):
    """Gap between the body (radius body_radius round C) and each obstacle's surface [m]."""
    centre = obstacles[:, 0:2] + obstacles[:, 2:4] * t
    return np.hypot(x[0] - centre[:, 0], x[1] - centre[:, 1]) - obstacles[:, 4] - P.body_radius


def with_obstacles(inp, obstacles, t):
    moved = obstacles.copy()
    moved[:, 0:2] += obstacles[:, 2:4] * t
    return dataclasses.replace(inp, obstacles=moved)


def drive(ctrl, x, ref_fn, steps, obstacles):
    """Closed loop under Jacobi stepping (the command applies one sample later); returns the
    states (steps + 1, 5), the commands and the reported slacks."""
    applied = np.zeros(2)
    states, taus, slacks = [x], [], []
    for k in range(steps):
        out = ctrl.compute(with_obstacles(inputs(k * TS, x, ref_fn), obstacles, k * TS))
        x = robot.step(x, applied, TS, P)
        applied = out.tau
        states.append(x)
        taus.append(out.tau)
        slacks.append(out.slack)
    return np.array(states), np.array(taus), np.array(slacks)


@pytest.mark.slow
@pytest.mark.parametrize("kind", KINDS)
def test_an_obstacle_on_the_reference_is_avoided_within_the_limits(kind):
    """The reference drives straight through the obstacle: with avoidance the body keeps clear of
    it and gets round it, without it the robot drives through."""
    x0 = line(np.array([0.0]))[0, :5]
    gaps = {}
    for on in (True, False):
        states, taus, _ = drive(controller(kind, on), x0, line, 260, OBSTACLE)
        gaps[on] = min(clearance(x, OBSTACLE)[0] for x in states)
        assert np.abs(taus).max() <= P.max_torque + 1e-12
        assert np.abs(states[:, 3:5]).max() <= P.max_wheel_speed + 1e-6
        if on:
            assert states[-1, 0] > 1.2 + 0.45, states[-1]  # past the obstacle
    assert gaps[True] > 0.0, gaps
    assert gaps[False] < -0.2, gaps


def rollout(ctrl, x0, u):
    xs, x = [], x0
    for k in range(len(u)):
        x = ctrl.map.step(x[None], u[k:k + 1])[0]
        xs.append(x)
    return np.array(xs)


def test_nmpc_avoidance_rows_agree_with_finite_differences_of_the_distance():
    """At a consistent iterate (the rollout of the torques), row k of each disc is the gradient of
    the predicted distance of x_k from its centre in the torques (central differences, 1e-7)."""
    ctrl = NonlinearMPC(P, TS, NMPCTuning(), delay_steps=0, codegen="off")
    rng = np.random.default_rng(5)
    x0 = np.array([0.0, 0.0, 0.4, 6.0, 7.0])
    u = rng.uniform(-0.2, 0.2, (10, 2))
    xbar = rollout(ctrl, x0, u)
    f, s = ctrl.map.linearise_compact(np.vstack([x0, xbar[:-1]]), u)
    gc = ctrl.qp.sensitivities(s, f - xbar)
    discs = avoidance.Discs(np.array([np.tile([0.9, 0.5], (10, 1)), xbar[:, 0:2] + [0.3, -0.35]]), np.zeros((2, 2)),
                            np.array([0.5, 0.35]))
    rows, a, lower = ctrl.avoidance_rows(gc, xbar, discs)
    assert len(rows) == 20  # every sample, both discs (within reach)
    eps = 1e-7
    for i in range(len(rows)):
        k, d = rows.stage[i], rows.disc[i]
        grad = np.empty(20)
        for j in range(20):
            du = np.zeros(20)
            du[j] = eps
            plus, minus = rollout(ctrl, x0, u + du.reshape(10, 2)), rollout(ctrl, x0, u - du.reshape(10, 2))
            dist = [math.dist(z[k, 0:2], discs.centres[d, k]) for z in (plus, minus)]
            grad[j] = (dist[0] - dist[1]) / (2 * eps)
        np.testing.assert_allclose(a[i], grad, rtol=0, atol=1e-6)
        gap = math.dist(xbar[k, 0:2], discs.centres[d, k]) - discs.reach[d]
        assert lower[i] == pytest.approx(-gap, abs=1e-12)


def neighbours(t, k):
    """Two neighbours close ahead, one with a plan, one without."""
    plan = np.tile(np.array([0.02, -0.03, 0.1, 0.0, 0.0]), (PREVIEW, 1))
    return dict(nb_state=[[0.9, 0.35, 0.0, 4.0, 4.0], [1.6, -0.3, 3.0, 2.0, 2.0]],
                nb_ref=[[0.9, 0.3, 0.0, 4.0, 4.0], [1.6, -0.3, 3.0, 2.0, 2.0]],
                nb_t0=[t, NO_PLAN], nb_plan=np.stack([plan, plan]))


@pytest.mark.skipif(nmpc_codegen.find_compiler() is None, reason="no C compiler here")
@pytest.mark.parametrize("delay", [0, 1])
def test_nmpc_generated_and_numpy_paths_equal_with_avoidance(delay):
    """An obstacle on the path and two neighbours close by (rows active, slack once the robot is
    started inside a grown disc): both paths give the same outputs to 1e-12."""
    gen = NonlinearMPC(P, TS, NMPCTuning(), delay_steps=delay, codegen="auto")
    num = NonlinearMPC(P, TS, NMPCTuning(), delay_steps=delay, codegen="off")
    assert gen.backend == "generated C", gen.backend_note
    x, applied = np.array([0.75, 0.0, 0.0, 0.0, 0.0]), np.zeros(2)  # inside the obstacle's grown disc
    rows, slacks = 0, []
    for k in range(80):
        inp = with_obstacles(inputs(k * TS, x, line, **neighbours(k * TS, k)), OBSTACLE, k * TS)
        a, b = gen.compute(inp), num.compute(inp)
        np.testing.assert_allclose(a.tau, b.tau, rtol=0, atol=1e-12)
        np.testing.assert_allclose(a.plan, b.plan, rtol=0, atol=1e-12)
        np.testing.assert_allclose(a.extra["xbar"], b.extra["xbar"], rtol=0, atol=1e-11)
        assert a.slack == pytest.approx(b.slack, abs=1e-12)
        assert (a.status, a.extra["avoidance_rows"]) == (b.status, b.extra["avoidance_rows"])
        rows += a.extra["avoidance_rows"]
        slacks.append(a.slack)
        x = robot.step(x, applied if delay else b.tau, TS, P)
        applied = b.tau
    assert rows > 0 and slacks[0] > 0.0


@pytest.mark.parametrize("kind", KINDS)
def test_a_violation_is_reported_as_slack(kind):
    """Started with its body inside the obstacle, every kind reports a slack > 0 (its QP or barrier
    stays feasible); far from every obstacle the slack is 0."""
    inside = np.array([1.2 - 0.35, 0.0, 0.0, 0.0, 0.0])
    far = np.array([-3.0, 0.0, 0.0, 0.0, 0.0])
    for x, expect in ((inside, True), (far, False)):
        ctrl = controller(kind, True)
        out = ctrl.compute(with_obstacles(inputs(0.0, x, line), OBSTACLE, 0.0))
        assert (out.slack > 0.0) is expect, (kind, out.slack)
        assert np.abs(out.tau).max() <= P.max_torque


@pytest.mark.parametrize("kind", KINDS)
def test_with_avoidance_off_obstacles_and_neighbours_change_nothing(kind):
    """avoidance = false: the outputs with an obstacle at the robot are those without it, bit for bit;
    nmpc and fl with avoidance on and nothing within reach give the avoidance-off outputs bit for bit."""
    x = np.array([0.9, 0.0, 0.0, 3.0, 3.0])
    far = np.array([[40.0, 40.0, 0.0, 0.0, 0.5]])
    runs = {}
    for name, on, obstacles in (("off", False, OBSTACLE), ("off-none", False, OBSTACLE[:0]), ("on-far", True, far)):
        ctrl = controller(kind, on)
        outs = [ctrl.compute(with_obstacles(inputs(k * TS, x, line), obstacles, k * TS)) for k in range(5)]
        runs[name] = np.concatenate([np.concatenate([o.tau, o.plan.ravel()]) for o in outs])
    assert np.array_equal(runs["off"], runs["off-none"])
    if kind in ("nmpc", "fl"):
        assert np.array_equal(runs["off"], runs["on-far"])


def swap(kind: str, on: bool, steps: int = 200):
    """Two robots at rest whose slots swap (each one's reference is the other's start, at rest):
    a Jacobi exchange of states, references and plans.  Returns the centre distance over time."""
    starts = [np.array([-0.8, 0.03, 0.0, 0.0, 0.0]), np.array([0.8, -0.03, math.pi, 0.0, 0.0])]
    refs = [np.concatenate([starts[1][:2], [0.0, 0.0, 0.0, 0.0, 0.0]]),
            np.concatenate([starts[0][:2], [math.pi, 0.0, 0.0, 0.0, 0.0]])]
    ctrls = [controller(kind, on) for _ in range(2)]
    xs, applied = [s.copy() for s in starts], [np.zeros(2), np.zeros(2)]
    last = [None, None]
    distance = []
    for k in range(steps):
        t = k * TS
        outs = []
        for i in (0, 1):
            j = 1 - i
            ref_fn = lambda tt, r=refs[i]: np.tile(r, (len(tt), 1))  # noqa: E731
            plan = last[j].plan if last[j] is not None else np.zeros((PREVIEW, 5))
            t0 = last[j].plan_t0 if last[j] is not None else NO_PLAN
            outs.append(ctrls[i].compute(inputs(t, xs[i], ref_fn, nb_state=[xs[j]], nb_ref=[refs[j][:5]],
                                                nb_t0=[t0], nb_plan=[plan])))
        for i in (0, 1):
            xs[i] = robot.step(xs[i], applied[i], TS, P)
            applied[i] = outs[i].tau
        last = outs
        distance.append(math.dist(xs[0][:2], xs[1][:2]))
    return np.array(distance), xs, refs


@pytest.mark.slow
@pytest.mark.parametrize("kind", KINDS)
def test_two_robots_whose_slots_swap_pass_each_other_without_contact(kind):
    """With avoidance the bodies never touch (centres >= 2 body_radius apart); without it they do."""
    d_on, _, _ = swap(kind, True)
    d_off, _, _ = swap(kind, False)
    assert d_on.min() > 2 * P.body_radius, d_on.min()
    assert d_off.min() < 2 * P.body_radius, d_off.min()


# -- the pieces that keep avoidance cheap (issue 18) ---------------------------------------------
def _select_by_definition(points, discs, within, per_sample):
    """:func:`avoidance.select` written out sample by sample (its docstring): the discs with a
    gap below ``within`` in disc order, the ``per_sample`` nearest (stable) where there are more."""
    out = []
    for k, p in enumerate(points):
        gaps = [(math.dist(p, discs.centres[d, k]) - discs.reach[d], d) for d in range(len(discs))]
        near = [(g, d) for g, d in gaps if g < within]
        if len(near) > per_sample:
            near = sorted(near, key=lambda gd: gd[0])[:per_sample]  # (sorted is stable)
        out += [(k, d, g) for g, d in near]
    return out


def test_select_keeps_the_discs_its_docstring_names_in_its_order():
    """Random layouts, with equal gaps (ties) and crowded samples: the same (sample, disc, gap)
    rows in the same order as the per-sample definition, unit normals from the centre."""
    rng = np.random.default_rng(18)
    crowded = 0
    for trial in range(400):
        d, n = int(rng.integers(1, 10)), int(rng.integers(1, 10))
        centres = rng.uniform(-1, 1, (d, n, 2))
        if trial % 4 == 0:  # ties: discs on the same centres
            centres[1::2] = centres[0]
        reach = np.full(d, 0.3) if trial % 3 == 0 else rng.uniform(0, 0.5, d)
        discs = avoidance.Discs(centres, np.zeros((d, 2)), reach)
        points = rng.uniform(-1, 1, (n, 2))
        within, per_sample = float(rng.uniform(0, 1.5)), int(rng.integers(1, 5))
        rows = avoidance.select(points, discs, within, per_sample)
        expected = _select_by_definition(points, discs, within, per_sample)
        assert [(int(k), int(j)) for k, j in zip(rows.stage, rows.disc)] == [(k, j) for k, j, _ in expected]
        np.testing.assert_allclose(rows.gap, [g for _, _, g in expected], rtol=0, atol=1e-14)
        if len(rows):
            away = points[rows.stage] - centres[rows.disc, rows.stage]
            np.testing.assert_allclose(rows.normal * np.hypot(*away.T)[:, None], away, rtol=0, atol=1e-14)
        crowded += any(np.bincount(rows.stage, minlength=n) == per_sample) if len(rows) else 0
    assert crowded > 50  # the sorting branch was taken


def test_clear_is_sufficient_for_every_row():
    """Whenever :func:`avoidance.clear` says a step keeps every row, every row :func:`select`
    forms holds for it; and a step into a disc is not called clear."""
    rng = np.random.default_rng(3)
    said_clear = 0
    for _ in range(2000):
        d, n = int(rng.integers(1, 6)), int(rng.integers(1, 8))
        discs = avoidance.Discs(rng.uniform(-1, 1, (d, n, 2)), np.zeros((d, 2)), rng.uniform(0.05, 0.4, d))
        points = rng.uniform(-1, 1, (n, 2))
        moved = rng.normal(0, 0.05, (n, 2))
        rows = avoidance.select(points, discs, 10.0, per_sample=d)
        if avoidance.clear(points, moved, discs):
            said_clear += 1
            assert avoidance.satisfied(rows, moved)
    assert said_clear > 200
    discs = avoidance.Discs(np.array([[[1.0, 0.0]]]), np.zeros((1, 2)), np.array([0.5]))
    assert not avoidance.clear(np.array([[0.0, 0.0]]), np.array([[0.6, 0.0]]), discs)
    assert avoidance.clear(np.array([[0.0, 0.0]]), np.array([[0.4, 0.0]]), discs)  # gap 0.5 m


def test_the_nmpc_solves_the_softened_qp_only_when_a_row_would_be_violated():
    """An obstacle beside the path that no row binds: the QP without rows gives the softened
    QP's solution (to DAQP's precision) with zero slack; one across the path: the softened QP
    acts (rows imposed, the plain solution would have violated one)."""
    ctrl = NonlinearMPC(P, TS, NMPCTuning(), delay_steps=0, codegen="off")
    x0 = np.array([0.0, 0.0, 0.0, 6.0, 6.0])
    u = np.tile([0.05, 0.05], (10, 1))
    xbar = rollout(ctrl, x0, u)
    f, s = ctrl.map.linearise_compact(np.vstack([x0, xbar[:-1]]), u)
    gc = ctrl.qp.sensitivities(s, f - xbar)
    g = gc[:, :, :ctrl.qp.nu]
    nu = ctrl.qp.nu
    h = g.reshape(-1, nu).T @ g.reshape(-1, nu) + np.eye(nu)
    lin = g.reshape(-1, nu).T @ gc[:, :, nu].ravel() - 0.1 * np.ones(nu)  # pushes the torques up
    lo, hi = np.full(nu, -1.0), np.full(nu, 1.0)
    for centre, binds in (([0.5, 0.8], False), ([0.6, 0.0], True)):
        discs = avoidance.Discs(np.tile(centre, (1, 10, 1)).astype(float), np.zeros((1, 2)), np.array([0.4]))
        ctrl._slack, ctrl._avoid_rows = 0.0, 0
        dz, _, status = ctrl._solve_avoiding(h, lin, ctrl.qp.no_rows, hi, lo, gc, xbar, discs)
        rows, a, lower = ctrl.avoidance_rows(gc, xbar, discs)
        assert len(rows) > 0
        h2, f2, a2, up, low, ns = avoidance.soften(h, lin, lo, hi, ctrl.qp.no_rows, lo[:0], hi[:0], a, lower,
                                                   rows.stage, ctrl.tuning.avoidance_weight)
        full, *_ = daqp.solve(h2, f2, a2, up, low, np.zeros(len(up), dtype=np.intc))
        np.testing.assert_allclose(dz, full[:nu], rtol=0, atol=1e-9)
        assert (ctrl._avoid_rows > 0) == binds, (centre, ctrl._avoid_rows)
        plain, *_ = daqp.solve(h, lin, ctrl.qp.no_rows, hi, lo, np.zeros(nu, dtype=np.intc))
        assert bool(np.all(a @ plain >= lower)) != binds


def test_fl_barrier_conditions_are_the_exponential_barrier_of_the_distance():
    """``n'a >= lower`` of :func:`barrier_rows` is h'' + 2 l h' + l^2 h >= 0 for the gap h along
    C's motion at constant acceleration a and the disc's at constant velocity: central
    differences of h(t) at t = 0 give the same left-hand side for random states."""
    rng = np.random.default_rng(11)
    rate, eps = 4.0, 1e-4
    for _ in range(200):
        p, v, a = rng.uniform(-1, 1, 2), rng.uniform(-0.5, 0.5, 2), rng.uniform(-2, 2, 2)
        c, w, reach = rng.uniform(-1, 1, 2), rng.uniform(-0.3, 0.3, 2), float(rng.uniform(0.1, 0.4))
        (nx, ny, lower), = avoidance.barrier_rows(p, v, [(c[0], c[1], w[0], w[1], reach)], rate, math.inf)

        def h(t):
            return math.dist(p + v * t + 0.5 * a * t * t, c + w * t) - reach

        hd = (h(eps) - h(-eps)) / (2 * eps)
        hdd = (h(eps) - 2 * h(0.0) + h(-eps)) / eps ** 2
        assert nx * a[0] + ny * a[1] - lower == pytest.approx(hdd + 2 * rate * hd + rate ** 2 * h(0.0), abs=2e-5)
    far = avoidance.barrier_rows([0.0, 0.0], [0.0, 0.0], [(3.0, 0.0, 0.0, 0.0, 0.5)], rate, within=1.0)
    assert far == []  # gap 2.5 m: not within 1 m


@pytest.mark.skipif(nmpc_codegen.find_compiler() is None, reason="no C compiler here")
def test_the_generated_clear_test_gives_the_margin_of_the_numpy_one():
    """After each sample of a closed loop with an obstacle and two neighbours, the library's
    ``clear`` margin equals min_k (least gap - step length) from the NumPy discs to 1e-12, for the
    QP's free minimiser both as ``qp`` computes it (``fclear``) and as ``clear`` does."""
    ctrl = NonlinearMPC(P, TS, NMPCTuning(), delay_steps=1, codegen="auto")
    assert ctrl.backend == "generated C", ctrl.backend_note
    x, applied = np.array([0.2, 0.0, 0.0, 2.0, 2.0]), np.zeros(2)
    margins = []
    for k in range(40):
        inp = with_obstacles(inputs(k * TS, x, line, **neighbours(k * TS, k)), OBSTACLE, k * TS)
        out = ctrl.compute(inp)
        gen = ctrl._gen
        rr = np.asarray(inp.ref, float)[ctrl.rows]
        discs = ctrl.discs(inp, rr, ctrl.neighbour_errors(inp))
        points, g_pos = ctrl._positions(gen.qp.res["gc"], gen.qp.res["xb"])
        free = gen.qp.res["free"]
        moved = g_pos @ free
        gap = np.abs(avoidance.as_complex(points) - avoidance.as_complex(discs.centres)) - discs.reach[:, None]
        expected = float(np.min(gap.min(axis=0) - np.abs(avoidance.as_complex(moved))))
        assert ctrl._write_clear_inputs(inp, True)
        assert ctrl._clear_generated(free) == (expected >= 0.0)  # qp's margin for its free minimiser
        assert float(gen.qp.res["fclear"][0]) == pytest.approx(expected, abs=1e-12)
        assert ctrl._clear_generated(free.copy()) == (expected >= 0.0)  # another step: clear runs
        assert float(gen.clear.res["margin"][0]) == pytest.approx(expected, abs=1e-12)
        margins.append(expected)
        x = robot.step(x, applied, TS, P)
        applied = out.tau
    assert min(margins) < 0.0 < max(margins)  # both branches met
