"""Nonlinear MPC: exact discrete-map sensitivities, SQP against a generic NLP solver, DARE
terminal cost, hard limits in closed loop, fallback, plan exchange, FMU and the paper scenario."""
import json
import xml.etree.ElementTree as ET
import zipfile

import numpy as np
import pytest
from scipy.optimize import minimize

from controllers.discretisation import RK4Map, reference_linearise
from controllers.interface import NO_PLAN, PREVIEW, ControllerInputs, Status
from controllers.nmpc import CONVERGE_TOL, REST_SPEED, NMPCTuning, NonlinearMPC
from wmr import robot
from wmr.formation import tracking_error, wrap_angle
from wmr.params import RobotParams
from controller_cases import circle_reference as line_or_circle
from controller_cases import controller_inputs as inputs

P = RobotParams()
TS = 0.05


def closed_loop(ctrl, x0, ref_fn, steps):
    """Plant wmr.robot.step and the controller stepped as the Jacobi master does (delay 1)."""
    x, applied = np.array(x0, float), ctrl.u_prev.copy()
    xs, taus, status, errs = [], [], [], []
    for k in range(steps):
        t = k * TS
        out = ctrl.compute(inputs(t, x, ref_fn))
        if ctrl.delay == 0:
            applied = out.tau
        x = robot.step(x, applied, TS, P)
        if ctrl.delay == 1:
            applied = out.tau
        xs.append(x)
        taus.append(out.tau)
        status.append(out.status)
        errs.append(np.linalg.norm(x[:2] - ref_fn(np.array([t + TS]))[0, :2]))
    return np.array(xs), np.array(taus), np.array(status), np.array(errs)


def random_states(n, seed=0):
    rng = np.random.default_rng(seed)
    x = np.column_stack([rng.uniform(-3, 3, n), rng.uniform(-3, 3, n), rng.uniform(-4, 4, n),
                         rng.uniform(-12, 12, n), rng.uniform(-12, 12, n)])
    return x, rng.uniform(-0.25, 0.25, (n, 2))


# -- discrete map ------------------------------------------------------------------------------
def test_map_sensitivities_equal_casadi_ad_of_eq34():
    """The complex-step sensitivities of the RK4 map against CasADi's algorithmic
    differentiation of the same map written on :func:`wmr.robot.eq34` in symbols."""
    import casadi as ca

    x, u = random_states(30)
    xs, us = ca.SX.sym("x", 5), ca.SX.sym("u", 2)
    k = robot.model_parameters(P)
    xn = xs
    f = lambda z: ca.vertcat(*robot.eq34(ca.vertsplit(z), ca.vertsplit(us), k, ca))  # noqa: E731
    k1 = f(xn)
    k2 = f(xn + 0.5 * TS * k1)
    k3 = f(xn + 0.5 * TS * k2)
    k4 = f(xn + TS * k3)
    xn = xn + TS / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    jac = ca.Function("j", [xs, us], [xn, ca.jacobian(xn, ca.vertcat(xs, us))])
    fm, a, b = RK4Map(P, TS).linearise(x, u)
    for n in range(len(x)):
        fr, jr = (np.array(v) for v in jac(x[n], u[n]))
        np.testing.assert_allclose(fm[n], fr.ravel(), rtol=1e-13, atol=1e-13)
        np.testing.assert_allclose(np.hstack([a[n], b[n]]), jr, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("substeps", [1, 2, 3])
def test_discrete_map_jacobians_equal_finite_differences(substeps):
    fmap = RK4Map(P, TS, substeps)
    x, u = random_states(20, seed=substeps)
    f, a, b = fmap.linearise(x, u)
    # the map is the RK4 integration of eq. 34 (same as wmr.robot.rk4_step)
    ref = x.copy()
    for _ in range(substeps):
        ref = robot.rk4_step(ref, u, TS / substeps, P)
    np.testing.assert_allclose(f, ref, rtol=1e-14, atol=1e-13)
    np.testing.assert_allclose(fmap.step(x, u), ref, rtol=1e-14, atol=1e-13)
    # chain rule through the RK4 stages built directly on wmr.robot.jacobian
    _, a_ref, b_ref = reference_linearise(x, u, P, TS, substeps)
    np.testing.assert_allclose(a, a_ref, rtol=1e-12, atol=1e-13)
    np.testing.assert_allclose(b, b_ref, rtol=1e-12, atol=1e-13)
    for n in range(len(x)):
        z = np.concatenate([x[n], u[n]])
        jac_fd = np.empty((5, 7))
        for j in range(7):
            h = 1e-6 * max(1.0, abs(z[j]))
            zp, zm = z.copy(), z.copy()
            zp[j] += h
            zm[j] -= h
            jac_fd[:, j] = (fmap.step(zp[:5], zp[5:])[0] - fmap.step(zm[:5], zm[5:])[0]) / (2 * h)
        jac = np.hstack([a[n], b[n]])
        assert np.max(np.abs(jac - jac_fd)) <= 1e-6 * np.max(np.abs(jac_fd))


# -- SQP against a generic NLP solver ------------------------------------------------------------
def nlp_problem(ctrl: NonlinearMPC, inp: ControllerInputs):
    """The controller's optimal control problem written out independently, single shooting."""
    n = ctrl.horizon
    k0 = ctrl.delay
    x0 = np.asarray(inp.state, float)
    if k0:
        x0 = robot.step(x0, ctrl.u_prev, TS, P, substeps=4)
    rows = np.minimum(k0 + np.arange(n + 1), PREVIEW - 1)
    xr = np.asarray(inp.ref)[rows[1:], :5]
    # neighbours' plans aligned on the step times
    ej = []
    for j, t0 in enumerate(inp.nb_plan_t0):
        if t0 < 0:  # no plan yet: current error held
            ej.append(np.tile(tracking_error(inp.nb_state[j], inp.nb_ref[j]), (n, 1)))
            continue
        tk = inp.t + (k0 + np.arange(1, n + 1)) * TS
        r = np.clip(np.rint((tk - t0) / TS).astype(int), 0, PREVIEW - 1)
        ej.append(inp.nb_plan[j][r])
    ej = np.array(ej).reshape(-1, n, 5)
    q, pw, rw = np.array(ctrl.tuning.q), np.array(ctrl.tuning.p), np.array(ctrl.tuning.r)
    u_prev = ctrl.u_prev.copy()

    def simulate(useq):
        x, out = x0, []
        for k in range(n):
            x = robot.rk4_step(x, useq[k], TS, P)
            out.append(x)
        return np.array(out)

    def cost(flat, pf):
        useq = flat.reshape(n, 2)
        e = tracking_error(simulate(useq), xr)
        if pf is None:
            j = np.sum(q * e ** 2)
        else:
            e_star = pw * ej[:, -1].sum(axis=0) / (q + len(ej) * pw) if len(ej) else np.zeros(5)
            en = e[-1] - e_star
            j = np.sum(q * e[:-1] ** 2) + en @ pf @ en
        for k in range(len(ej)):
            d = e - ej[k]
            d[:, 2] = wrap_angle(d[:, 2])
            j += np.sum(pw * d ** 2)
        du = np.diff(np.vstack([u_prev, useq]), axis=0)
        return float(j + np.sum(rw * du ** 2))

    def wheel_margin(flat):
        w = simulate(flat.reshape(n, 2))[:, 3:5].ravel()
        return np.concatenate([P.max_wheel_speed - w, P.max_wheel_speed + w])

    return cost, wheel_margin, simulate, x0


def central_differences(fun, z, h=1e-7):
    """Jacobian (or gradient) of ``fun`` at ``z`` by central differences."""
    cols = []
    for j in range(len(z)):
        zp, zm = z.copy(), z.copy()
        zp[j] += h
        zm[j] -= h
        cols.append((np.asarray(fun(zp)) - np.asarray(fun(zm))) / (2 * h))
    return np.stack(cols, axis=-1)


@pytest.mark.parametrize("case", ["torque_limit", "wheel_limit"])
@pytest.mark.parametrize("delay", [0, 1])
def test_sqp_converged_matches_generic_nlp_solver(case, delay):
    n = 5
    if case == "torque_limit":  # well off a curved reference: the torque limits bind
        ref_fn = lambda t: line_or_circle(t, 0.3, 2.0)  # noqa: E731
        x = ref_fn(np.array([0.0]))[0, :5] + np.array([-0.6, 0.4, 0.5, 0.0, 0.0])
        u_prev = np.array([0.05, -0.05])
    else:  # behind a fast reference, wheels near their limit: the wheel-speed limit binds
        ref_fn = lambda t: line_or_circle(t, 0.58, np.inf)  # noqa: E731
        x = ref_fn(np.array([0.0]))[0, :5] + np.array([-0.3, 0.05, 0.0, 0.0, 0.0])
        x[3:5] = (11.9, 11.8)
        u_prev = np.array([0.02, 0.02])
    nb_plan = np.tile(np.array([0.05, -0.04, 0.02, 0.1, -0.1]), (2, PREVIEW, 1))
    nb_plan[0, :, 0] += 0.01 * np.arange(PREVIEW)
    t = 1.0  # the reference is a function of time: shift it so that the robot's offset is the same
    shifted = lambda s: ref_fn(s - t)  # noqa: E731
    # neighbour 1 published at the previous exchange; neighbour 2 has not published yet
    inp = inputs(t, x, shifted, nb_state=[[1.0, 1.0, 0.3, 6.0, 6.0], [0.0, 2.0, 0.2, 5.0, 5.5]],
                 nb_ref=[[1.0, 1.0, 0.3, 6.0, 6.0], [0.1, 2.05, 0.1, 5.0, 5.0]],
                 nb_t0=[t + TS * (delay - 1), NO_PLAN], nb_plan=nb_plan)
    ctrl = NonlinearMPC(P, TS, NMPCTuning(sqp_converge=True), delay_steps=delay, horizon=n)
    ctrl.u_prev = u_prev.copy()
    cost, wheel_margin, simulate, x0 = nlp_problem(ctrl, inp)
    out = ctrl.compute(inp)
    assert out.status in (Status.OK, Status.SATURATED)
    assert out.extra["step_norm"] < CONVERGE_TOL and out.iterations < 50
    np.testing.assert_allclose(out.extra["x0"], x0, atol=1e-12)
    u_sqp = out.extra["ubar"]
    # multiple shooting: the converged states satisfy the dynamics
    np.testing.assert_allclose(out.extra["xbar"], simulate(u_sqp), atol=1e-8)
    pf = ctrl.terminal_weight
    res = minimize(cost, np.tile(u_prev, n), args=(pf,), method="SLSQP",
                   jac=lambda z, pf: central_differences(lambda v: cost(v, pf), z),
                   bounds=[(-P.max_torque, P.max_torque)] * (2 * n),
                   constraints=[{"type": "ineq", "fun": wheel_margin,
                                 "jac": lambda z: central_differences(wheel_margin, z)}],
                   options={"ftol": 1e-12, "maxiter": 2000})
    # status 8 ("positive directional derivative"): SLSQP's line search stalls on the optimum when
    # a nonlinear constraint is active; its point is still checked below (feasibility and match)
    assert res.success or res.status == 8, res.message
    assert np.min(wheel_margin(res.x)) >= -1e-6
    j_sqp = cost(u_sqp.ravel(), pf)
    assert abs(j_sqp - res.fun) <= 1e-6 * abs(res.fun)
    np.testing.assert_allclose(u_sqp.ravel(), res.x, atol=1e-4)
    # the constraints matter in these cases
    if case == "torque_limit":
        assert np.max(np.abs(u_sqp)) >= P.max_torque - 1e-6
    else:
        assert np.max(np.abs(out.extra["xbar"][:, 3:5])) >= P.max_wheel_speed - 1e-6
    assert np.max(np.abs(u_sqp)) <= P.max_torque + 1e-7
    assert np.max(np.abs(out.extra["xbar"][:, 3:5])) <= P.max_wheel_speed + 1e-7


# -- terminal cost -------------------------------------------------------------------------------
def dare_residual(a, b, pf, q, r):
    k = np.linalg.solve(r + b.T @ pf @ b, b.T @ pf @ a)
    return q + a.T @ pf @ a - a.T @ pf @ b @ k - pf, a - b @ k


def test_terminal_weight_solves_the_dare_and_is_cached():
    ref_fn = lambda t: line_or_circle(t, 0.3, np.inf)  # noqa: E731  (straight line: linear-ish)
    ctrl = NonlinearMPC(P, TS, NMPCTuning(terminal_cost=True), delay_steps=1, horizon=10)
    x = ref_fn(np.array([0.0]))[0, :5] + np.array([0.02, -0.01, 0.01, 0.0, 0.0])
    ctrl.u_prev = ref_fn(np.array([0.0]))[0, 5:]
    ctrl.compute(inputs(0.0, x, ref_fn))
    pf = ctrl.terminal_weight
    a, b = ctrl.terminal_linearisation
    last = ref_fn(np.array([TS * (1 + 10)]))[0]  # the reference's last sample used by the horizon
    _, a_ref, b_ref = RK4Map(P, TS).linearise(last[:5], last[5:])
    np.testing.assert_allclose(a, a_ref, atol=1e-14)
    np.testing.assert_allclose(b, b_ref, atol=1e-14)
    q, r = np.diag(ctrl.tuning.q), np.diag(ctrl.tuning.r)
    res, acl = dare_residual(a, b, pf, q, r)
    assert np.max(np.abs(res)) <= 1e-9 * np.max(np.abs(pf))
    np.testing.assert_allclose(pf, pf.T, atol=1e-12 * np.max(np.abs(pf)))
    assert np.all(np.linalg.eigvalsh(pf) > 0)
    assert np.max(np.abs(np.linalg.eigvals(acl))) < 1.0  # stabilising solution
    # the reference moves straight on: same linearisation point, no new DARE
    count = ctrl.dare_count
    for k in range(1, 5):
        ctrl.compute(inputs(k * TS, x + np.array([0.3 * k * TS, 0, 0, 0, 0]), ref_fn))
    assert ctrl.dare_count == count
    # a turned reference is a new linearisation point
    turned = lambda t: line_or_circle(t, 0.3, np.inf, heading=1.0)  # noqa: E731
    ctrl.compute(inputs(0.3, x, turned))
    assert ctrl.dare_count == count + 1


def test_terminal_weight_at_rest_uses_the_rest_speed_linearisation():
    ref_fn = lambda t: line_or_circle(t, 0.0, np.inf, heading=0.7)  # noqa: E731
    ctrl = NonlinearMPC(P, TS, NMPCTuning(), delay_steps=0, horizon=10)
    x = ref_fn(np.array([0.0]))[0, :5]
    out = ctrl.compute(inputs(0.0, x, ref_fn))
    assert out.status in (Status.OK, Status.SATURATED)
    a, b = ctrl.terminal_linearisation
    moving = x.copy()
    moving[3], moving[4] = robot.wheel_speeds(REST_SPEED, 0.0, P)
    _, a_ref, b_ref = RK4Map(P, TS).linearise(moving, np.zeros(2))
    np.testing.assert_allclose(a, a_ref, atol=1e-14)
    res, acl = dare_residual(a, b, ctrl.terminal_weight, np.diag(ctrl.tuning.q), np.diag(ctrl.tuning.r))
    assert np.max(np.abs(res)) <= 1e-8 * np.max(np.abs(ctrl.terminal_weight))
    assert np.max(np.abs(np.linalg.eigvals(acl))) < 1.0
    np.testing.assert_allclose(out.tau, 0.0, atol=1e-6)  # on the reference at rest: nothing to do


# -- closed loop -----------------------------------------------------------------------------------
@pytest.mark.parametrize("tuning", [NMPCTuning(), NMPCTuning(terminal_cost=False), NMPCTuning(sqp_iterations=2)])
def test_stays_on_a_reference_it_starts_on(tuning):
    ref_fn = lambda t: line_or_circle(t, 0.3, 2.0)  # noqa: E731
    ctrl = NonlinearMPC(P, TS, tuning, delay_steps=1)
    ctrl.u_prev = ref_fn(np.array([0.0]))[0, 5:]  # already moving: the torque being applied
    _, taus, status, errs = closed_loop(ctrl, ref_fn(np.array([0.0]))[0, :5], ref_fn, 200)
    assert np.max(errs) < 1e-5
    assert np.all(status == Status.OK)
    np.testing.assert_allclose(taus, np.tile(ref_fn(np.array([0.0]))[0, 5:], (200, 1)), atol=1e-4)


@pytest.mark.parametrize("delay", [0, 1])
def test_converges_from_an_offset(delay):
    ref_fn = lambda t: line_or_circle(t, 0.3, 2.0)  # noqa: E731
    ctrl = NonlinearMPC(P, TS, NMPCTuning(), delay_steps=delay)
    x0 = ref_fn(np.array([0.0]))[0, :5] + np.array([0.3, -0.2, 0.3, 0.0, 0.0])
    _, _, status, errs = closed_loop(ctrl, x0, ref_fn, 300)
    assert errs[-1] < 1e-2 * errs[0]
    assert not np.any(status == Status.FALLBACK)


@pytest.mark.parametrize("delay", [0, 1])
def test_torque_and_wheel_speed_limits_hold_in_closed_loop(delay):
    """Start at rest, 2.5 m from a reference at 0.55 m/s (wheels at 11 rad/s): the robot must
    accelerate at the torque limit and then run at the wheel-speed limit to catch up."""
    ref_fn = lambda t: line_or_circle(t, 0.55, np.inf)  # noqa: E731
    ctrl = NonlinearMPC(P, TS, NMPCTuning(), delay_steps=delay)
    xs, taus, status, errs = closed_loop(ctrl, [-2.0, 1.5, 2.5, 0.0, 0.0], ref_fn, 300)
    assert np.max(np.abs(taus)) <= P.max_torque + 1e-6
    assert np.max(np.abs(xs[:, 3:5])) <= P.max_wheel_speed + 1e-6
    # both limits really bind, and it is reported
    assert np.max(np.abs(taus)) >= P.max_torque - 1e-6
    assert np.max(np.abs(xs[:, 3:5])) >= P.max_wheel_speed - 1e-3
    assert np.any(status == Status.SATURATED)
    assert errs[-1] < errs[0]


def test_without_the_wheel_speed_constraint_the_wheels_exceed_the_limit():
    ref_fn = lambda t: line_or_circle(t, 0.55, np.inf)  # noqa: E731
    ctrl = NonlinearMPC(P, TS, NMPCTuning(wheel_speed_constraint=False), delay_steps=1)
    xs, taus, _, _ = closed_loop(ctrl, [-2.0, 1.5, 2.5, 0.0, 0.0], ref_fn, 200)
    assert np.max(np.abs(xs[:, 3:5])) > P.max_wheel_speed + 0.1
    assert np.max(np.abs(taus)) <= P.max_torque + 1e-6


# -- failures -------------------------------------------------------------------------------------
def test_qp_failure_applies_the_shifted_previous_plan():
    ref_fn = lambda t: line_or_circle(t, 0.3, 2.0)  # noqa: E731
    ctrl = NonlinearMPC(P, TS, NMPCTuning(), delay_steps=1)
    x = ref_fn(np.array([0.0]))[0, :5] + np.array([0.2, 0.1, 0.0, 0.0, 0.0])
    first = ctrl.compute(inputs(0.0, x, ref_fn))
    plan_u = first.extra["ubar"].copy()

    working = ctrl._solve_qp

    def failed(*args):  # the QP solver reports the QP infeasible
        _, iterations, _ = working(*args)
        return None, iterations, "infeasible"

    ctrl._solve_qp = failed
    ctrl._free_minimiser = lambda res: None  # (the generated path's free minimiser is not taken either)
    out = ctrl.compute(inputs(TS, x, ref_fn))
    assert out.extra["reason"] == "QP: infeasible"
    assert out.status == Status.FALLBACK
    np.testing.assert_allclose(out.tau, np.clip(plan_u[1], -P.max_torque, P.max_torque))
    assert np.all(np.isfinite(out.plan)) and out.plan.shape == (PREVIEW, 5)
    out2 = ctrl.compute(inputs(2 * TS, x, ref_fn))  # still failing: the plan keeps shifting
    assert out2.status == Status.FALLBACK
    np.testing.assert_allclose(out2.tau, np.clip(plan_u[2], -P.max_torque, P.max_torque))
    ctrl._solve_qp = working  # solver back: normal operation resumes
    assert ctrl.compute(inputs(3 * TS, x, ref_fn)).status in (Status.OK, Status.SATURATED)


def test_non_finite_input_never_raises():
    ref_fn = lambda t: line_or_circle(t, 0.3, 2.0)  # noqa: E731
    ctrl = NonlinearMPC(P, TS, NMPCTuning(), delay_steps=1)
    out = ctrl.compute(inputs(0.0, [np.nan, 0, 0, 0, 0], ref_fn))
    assert out.status == Status.FALLBACK
    assert np.all(np.isfinite(out.tau)) and np.all(np.isfinite(out.plan))
    assert np.max(np.abs(out.tau)) <= P.max_torque
    x = ref_fn(np.array([0.0]))[0, :5]
    assert ctrl.compute(inputs(TS, x, ref_fn)).status in (Status.OK, Status.SATURATED)


# -- plan exchange ----------------------------------------------------------------------------------
def test_neighbour_plans_are_aligned_by_time():
    ctrl = NonlinearMPC(P, TS, NMPCTuning(), delay_steps=1, horizon=10)
    ref_fn = lambda t: line_or_circle(t, 0.3, 2.0)  # noqa: E731
    plans = np.zeros((3, PREVIEW, 5))
    plans[:, :, 0] = np.arange(PREVIEW)  # row index in the x column
    t = 1.0
    nb_state = np.array([[1.0, 2.0, 0.5, 1.0, 1.0]] * 3)
    nb_ref = nb_state - np.array([0.1, 0.2, 0.3, 0.4, 0.5])
    inp = inputs(t, np.zeros(5), ref_fn, nb_state=nb_state, nb_ref=nb_ref,
                 nb_t0=[t - TS + TS, 0.0, NO_PLAN], nb_plan=plans)
    ej = ctrl.neighbour_errors(inp)
    assert ej.shape == (3, 10, 5)
    # published at t - Ts with plan_t0 = t: x_k (time t + (1 + k) Ts, k = 1..10) is row k + 1
    np.testing.assert_allclose(ej[0, :, 0], np.arange(2, 12))
    # an old plan is clamped to its last row
    np.testing.assert_allclose(ej[1, :, 0], PREVIEW - 1)
    # no plan yet: the neighbour's current error held over the horizon
    np.testing.assert_allclose(ej[2], np.tile([0.1, 0.2, 0.3, 0.4, 0.5], (10, 1)))


def test_published_plan_is_the_predicted_tracking_error():
    ref_fn = lambda t: line_or_circle(t, 0.3, 2.0)  # noqa: E731
    ctrl = NonlinearMPC(P, TS, NMPCTuning(), delay_steps=1, horizon=10)
    x = ref_fn(np.array([0.0]))[0, :5] + np.array([0.1, 0, 0, 0, 0])
    out = ctrl.compute(inputs(0.0, x, ref_fn))
    assert out.plan.shape == (PREVIEW, 5)
    assert out.plan_t0 == pytest.approx(TS)
    ref = ref_fn(TS * np.arange(PREVIEW))
    np.testing.assert_allclose(out.plan[0], tracking_error(out.extra["x0"], ref[1]), atol=1e-12)
    np.testing.assert_allclose(out.plan[1:11], tracking_error(out.extra["xbar"], ref[2:12]), atol=1e-12)
    np.testing.assert_array_equal(out.plan[11:], np.repeat(out.plan[10:11], PREVIEW - 11, axis=0))
    assert abs(out.plan[10, 0]) < abs(out.plan[0, 0])
    assert out.iterations == 1 and out.extra["qp_iterations"] > 0


def test_formation_term_pulls_towards_the_neighbours_errors():
    """On its reference at rest, with a neighbour displaced +0.2 m in x: the formation term makes
    the robot move towards +x; without it the robot stays put."""
    ref_fn = lambda t: line_or_circle(t, 0.0, np.inf, heading=0.0)  # noqa: E731
    x = ref_fn(np.array([0.0]))[0, :5]
    nb_ref = np.array([[1.0, 0.0, 0.0, 0.0, 0.0]])
    nb_state = nb_ref + np.array([0.2, 0.0, 0.0, 0.0, 0.0])
    on = NonlinearMPC(P, TS, NMPCTuning(), formation_cost=True, delay_steps=0)
    off = NonlinearMPC(P, TS, NMPCTuning(), formation_cost=False, delay_steps=0)
    out_on = on.compute(inputs(0.0, x, ref_fn, nb_state, nb_ref))
    out_off = off.compute(inputs(0.0, x, ref_fn, nb_state, nb_ref))
    np.testing.assert_allclose(out_off.tau, 0.0, atol=1e-6)
    assert out_on.tau[0] > 1e-4 and out_on.tau[1] > 1e-4
    assert out_on.plan[10, 0] > 1e-3  # it plans to follow the neighbour's displacement


# -- FMU and the paper scenario ----------------------------------------------------------------------
@pytest.fixture(scope="module")
def nmpc_fmu(tmp_path_factory):
    from fmus.build import build_fmus

    return build_fmus(tmp_path_factory.mktemp("nmpc_fmu"), names=["NonlinearMPC"])["NonlinearMPC"]


@pytest.mark.integration
def test_fmu_declares_the_tuning_parameters(nmpc_fmu):
    with zipfile.ZipFile(nmpc_fmu) as zf:
        root = ET.fromstring(zf.read("modelDescription.xml"))
    variables = {v.get("name"): v for v in root.iter("ScalarVariable")}
    cfg = NMPCTuning()
    for name, n, start in (("q", 5, cfg.q), ("p", 5, cfg.p), ("r", 2, cfg.r)):
        for k in range(n):
            v = variables[f"{name}[{k + 1}]"]
            assert v.get("causality") == "parameter" and v.get("description")
            real = v.find("Real")
            assert real.get("unit") == "1" and float(real.get("start")) == start[k]
    assert variables["sqp_iterations"].find("Integer") is not None
    for name in ("sqp_converge", "terminal_cost", "wheel_speed_constraint"):
        assert variables[name].find("Boolean") is not None and variables[name].get("description")


@pytest.mark.integration
def test_fmu_steps_and_follows_its_parameters(nmpc_fmu):
    from fmpy import extract, read_model_description
    from fmpy.fmi2 import FMU2Slave

    md = read_model_description(nmpc_fmu)
    vr = {v.name: v.valueReference for v in md.modelVariables}
    unzipdir = extract(nmpc_fmu)
    fmu = FMU2Slave(guid=md.guid, unzipDirectory=unzipdir, modelIdentifier=md.coSimulation.modelIdentifier,
                    instanceName="nmpc")
    fmu.instantiate(loggingOn=True)
    try:
        fmu.setupExperiment(startTime=0.0)
        fmu.enterInitializationMode()
        fmu.setInteger([vr["delay_steps"], vr["sqp_iterations"]], [1, 2])
        fmu.setBoolean([vr["terminal_cost"]], [False])
        fmu.setReal([vr["q[1]"]], [200.0])
        ref = line_or_circle(TS * np.arange(PREVIEW), 0.3, 2.0)
        for s, col in zip(("x", "y", "phi", "wR", "wL", "tauR", "tauL"), ref.T):
            fmu.setReal([vr[f"ref_{s}[{k + 1}]"] for k in range(PREVIEW)], list(col))
        x0 = ref[0, :5] + np.array([0.1, 0, 0, 0, 0])
        fmu.setReal([vr[s] for s in ("x", "y", "phi", "wR", "wL")], list(x0))
        fmu.exitInitializationMode()
        fmu.doStep(currentCommunicationPoint=0.0, communicationStepSize=TS)  # raises on failure
        status, iters = fmu.getInteger([vr["status"], vr["iterations"]])
        tau = fmu.getReal([vr["tauR"], vr["tauL"]])
        plan_t0 = fmu.getReal([vr["plan_t0"]])[0]
        assert status in (Status.OK, Status.SATURATED) and iters == 2
        assert np.all(np.isfinite(tau)) and np.max(np.abs(tau)) <= P.max_torque
        assert plan_t0 == pytest.approx(TS)
    finally:
        fmu.terminate()
        fmu.freeInstance()
    # the same controller in-process gives the same torque
    ctrl = NonlinearMPC(P, TS, NMPCTuning(q=(200.0,) + NMPCTuning().q[1:], sqp_iterations=2,
                                          terminal_cost=False), delay_steps=1)
    out = ctrl.compute(inputs(0.0, x0, lambda t: line_or_circle(t, 0.3, 2.0)))
    np.testing.assert_allclose(tau, out.tau, atol=1e-9)


@pytest.fixture(scope="module")
def paper_runs(tmp_path_factory):
    from orchestrator.cli import main

    root = tmp_path_factory.mktemp("nmpc_paper")
    metrics = {}
    for name, extra in (("formation", []), ("no_formation", ["--no-formation-cost"])):
        out = root / name
        code = main(["run", "--controller", "nmpc", "--out", str(out), "--fmu-dir", str(root / "fmus"),
                     "--quiet"] + extra)
        assert code == 0
        metrics[name] = json.loads((out / "metrics.json").read_text())
    return metrics


@pytest.mark.slow
@pytest.mark.integration
@pytest.mark.parametrize("name", ["formation", "no_formation"])
def test_paper_scenario_reaches_the_goal_within_the_limits(paper_runs, name):
    m = paper_runs[name]
    assert m["completed"] and m["controller"] == "nmpc"
    assert m["goal_reached"] is True
    assert m["min_obstacle_clearance"] >= 0.0
    assert m["max_abs_torque"] <= 0.25
    assert m["max_abs_wheel_speed"] <= 12.0
    assert m["solver_failures"] == 0
    # NMPC drives the wheels onto their limit (11.99999989 rad/s): within it
    assert m["safe"] is m["collision_free"] is True and m["first_collision"] is None
    assert m["limits_respected"] == {"torque": True, "wheel_speed": True}


@pytest.mark.slow
@pytest.mark.integration
def test_paper_scenario_formation_term_reduces_the_formation_error(paper_runs):
    assert paper_runs["formation"]["formation_cost"] is True
    assert paper_runs["no_formation"]["formation_cost"] is False
    assert paper_runs["formation"]["formation_error_rms"] < paper_runs["no_formation"]["formation_error_rms"]


def test_condensed_sensitivities_equal_the_linearised_rollout():
    """[G | c] of the condensed QP: column j is the predicted state step of a unit step of
    torque j, the last column the steps with no torque change (the defects propagated)."""
    from controllers.nmpc import _CondensedQP

    rng = np.random.default_rng(0)
    n = 10
    s = rng.normal(size=(n, 5, 5)) * 0.3
    dyn = rng.normal(size=(n, 5))
    g = _CondensedQP(n, np.array([2000.0, 2000.0]), True).sensitivities(s, dyn)
    a = np.zeros((n, 5, 5))
    a[:, 0, 0] = a[:, 1, 1] = 1.0
    a[:, :, 2:] = s[:, :, :3]

    def rollout(du):
        dx, out = np.zeros(5), []
        for k in range(n):
            dx = a[k] @ dx + s[k, :, 3:] @ du[2 * k:2 * k + 2] + dyn[k]
            out.append(dx)
        return np.array(out)

    free = rollout(np.zeros(2 * n))
    np.testing.assert_allclose(g[:, :, 2 * n], free, atol=1e-12)
    for j in range(2 * n):
        np.testing.assert_allclose(g[:, :, j], rollout(np.eye(2 * n)[j]) - free, atol=1e-12)
