"""Linear MPC and Laguerre MPC: model, prediction matrices, closed form, Laguerre = MPC at a = 0,
limits, delay compensation, fallback, FMUs and (integration) the paper scenario end to end."""
import json

import numpy as np
import osqp
import pytest
import scipy.linalg

from controllers import linear_prediction as lp
from controllers.interface import NO_PLAN, PREVIEW, ControllerInputs, Status
from controllers.laguerre_mpc import LaguerreMPC
from controllers.linear_mpc import LinearMPC
from controllers.linear_prediction import MPCWeights
from wmr import robot
from wmr.formation import tracking_error
from wmr.params import RobotParams
from controller_cases import circle_reference
from controller_cases import controller_inputs as inputs

P = RobotParams()
TS = 0.05
#: solver settings for comparisons at 1e-6
TIGHT = dict(lp.OSQP_SETTINGS, eps_abs=1e-11, eps_rel=1e-11, max_iter=200000)
#: limits that never bind
HUGE = RobotParams(max_torque=1e6, max_wheel_speed=1e6)


def closed_loop(ctrl, x0, ref_fn, steps, delay, disturbance=None):
    """Plant (wmr.robot.step) and controller stepped as the master does
    (delay 1 = Jacobi, 0 = Gauss-Seidel).  Returns states after each step, outputs."""
    x, u_applied, xs, outs = np.array(x0, float), ctrl.u_prev.copy(), [], []
    for k in range(steps):
        t = k * TS
        out = ctrl.compute(inputs(t, x, ref_fn))
        outs.append(out)
        if delay == 0:
            u_applied = out.tau
        u = u_applied if disturbance is None else u_applied + disturbance(t)
        x = robot.step(x, u, TS, P)
        if delay == 1:
            u_applied = out.tau
        xs.append(x)
    return np.array(xs), outs


def neighbour_setup(ref_fn, t):
    """Two neighbours: one without a plan yet, one with a plan published one step ago."""
    rng = np.random.default_rng(3)
    nb_ref = np.array([ref_fn(np.array([t]))[0, :5] + [0.5, -0.3, 0.1, 0.0, 0.0],
                       ref_fn(np.array([t]))[0, :5] + [-0.4, 0.6, -0.2, 0.0, 0.0]])
    nb_state = nb_ref + rng.normal(0.0, [0.05, 0.05, 0.05, 0.5, 0.5], size=(2, 5))
    nb_plan = np.zeros((2, PREVIEW, 5))
    nb_plan[1] = rng.normal(0.0, [0.05, 0.05, 0.05, 0.3, 0.3], size=(PREVIEW, 5)).cumsum(axis=0) * 0.3
    return nb_state, nb_ref, np.array([NO_PLAN, t]), nb_plan


# --------------------------------------------------------------------------- model
def test_zoh_is_the_exact_discretisation():
    ref = circle_reference(np.linspace(0.0, 5.0, 7), v=0.5, rho=1.0)
    a, b = robot.jacobian(ref[:, :5], ref[:, 5:], P)
    ad, bd = lp.zoh(a, b, TS)
    for k in range(len(ref)):
        m = np.zeros((7, 7))
        m[:5, :5], m[:5, 5:] = a[k], b[k]
        e = scipy.linalg.expm(m * TS)
        np.testing.assert_allclose(ad[k], e[:5, :5], atol=1e-13)
        np.testing.assert_allclose(bd[k], e[:5, 5:], atol=1e-12)
    # the expm branch (taken when |A Ts| is not small) gives the same
    taylor_norm = lp.TAYLOR_NORM
    try:
        lp.TAYLOR_NORM = 0.0
        ad3, bd3 = lp.zoh(a, b, TS)
    finally:
        lp.TAYLOR_NORM = taylor_norm
    np.testing.assert_allclose(ad3, ad, atol=1e-13)
    np.testing.assert_allclose(bd3, bd, atol=1e-12)


def test_linearisation_matches_finite_differences_of_the_plant_step():
    """A_k, B_k equal the Jacobians of wmr.robot.step at the reference sample up to the
    frozen-Jacobian error O(Ts^2), and the continuous Jacobian is eq. 34's exactly."""
    rng = np.random.default_rng(0)
    for _ in range(5):
        x = np.array([rng.normal(), rng.normal(), rng.uniform(-3, 3), rng.uniform(-10, 10), rng.uniform(-10, 10)])
        u = rng.uniform(-0.25, 0.25, 2)
        ref = np.concatenate([x, u])[None]
        ad, bd = lp.linearise(ref, P, TS)
        h = 1e-6
        fd_a = np.column_stack([(robot.step(x + h * e, u, TS, P) - robot.step(x - h * e, u, TS, P)) / (2 * h)
                                for e in np.eye(5)])
        fd_b = np.column_stack([(robot.step(x, u + h * e, TS, P) - robot.step(x, u - h * e, TS, P)) / (2 * h)
                                for e in np.eye(2)])
        # ZOH of the frozen Jacobian vs the flow's Jacobian: equal to O(Ts^2 |A|^2)
        assert np.max(np.abs(ad[0] - fd_a)) < 2e-2 * max(1.0, np.max(np.abs(fd_a)))
        assert np.max(np.abs(bd[0] - fd_b)) < 2e-2 * np.max(np.abs(fd_b))
        # and against the continuous model: exact
        a, b = robot.jacobian(x, u, P)
        fd_c = np.column_stack([(robot.dynamics(x + h * e, u, P) - robot.dynamics(x - h * e, u, P)) / (2 * h)
                                for e in np.eye(5)])
        np.testing.assert_allclose(a, fd_c, atol=1e-6)
        # halving Ts shrinks the discrepancy ~4x (second order)
        ad_h, _ = lp.linearise(ref, P, TS / 2)
        fd_h = np.column_stack([(robot.step(x + h * e, u, TS / 2, P) - robot.step(x - h * e, u, TS / 2, P)) / (2 * h)
                                for e in np.eye(5)])
        r1, r2 = np.max(np.abs(ad[0] - fd_a)), np.max(np.abs(ad_h[0] - fd_h))
        assert r2 < 0.35 * r1 + 1e-9


def test_prediction_matrices_equal_stepping_the_augmented_ltv_model():
    ref_fn = lambda t: circle_reference(t, 0.4, 1.5)
    ctrl = LinearMPC(P, TS, control_horizon=4)
    ctrl.compute(inputs(0.0, ref_fn(np.array([0.0]))[0, :5] + [0.1, -0.1, 0.2, 1.0, -1.0], ref_fn))
    last = ctrl.last
    n = ctrl.np_
    rng = np.random.default_rng(1)
    xi0 = rng.normal(size=10)
    du = rng.normal(size=2 * n)
    xi, ys = xi0.copy(), []
    for j in range(n):
        xi = last.a[j] @ xi + last.b[j] @ du[2 * j:2 * j + 2]
        ys.append(lp.C_AUG @ xi)
    np.testing.assert_allclose(last.f @ xi0 + last.phi @ du, np.concatenate(ys), rtol=1e-12, atol=1e-12)
    # the augmented matrices are eq. 64's for A_k, B_k at reference samples 1..Np (delay 1)
    ad, bd = lp.linearise(ref_fn(TS * np.arange(1, n + 1)), P, TS)
    np.testing.assert_allclose(last.a[:, :5, :5], ad, atol=1e-14)
    np.testing.assert_allclose(last.a[:, 5:, :5], ad, atol=1e-14)
    np.testing.assert_allclose(last.a[:, 5:, 5:], np.broadcast_to(np.eye(5), (n, 5, 5)))
    np.testing.assert_allclose(last.b[:, 5:], bd, atol=1e-14)
    # Phi is block lower triangular with the pattern used for the QP
    assert np.all(last.phi[~lp.phi_pattern(n)] == 0.0)


def test_neighbour_plans_are_aligned_by_time():
    plan = np.arange(PREVIEW * 5, dtype=float).reshape(PREVIEW, 5)
    inp = ControllerInputs(t=1.0, state=np.zeros(5), ref=np.zeros((PREVIEW, 7)),
                           nb_state=np.array([[1.0, 2.0, 3.0, 4.0, 5.0], [0.0] * 5]),
                           nb_ref=np.array([[0.5, 1.0, 3.0 + 2 * np.pi, 4.0, 4.0], [0.0] * 5]),
                           nb_plan_t0=np.array([NO_PLAN, 0.95]), nb_plan=np.stack([plan * 0, plan]))
    times = 1.05 + TS * np.arange(1, 11)
    e = lp.neighbour_errors(inp, times, TS)
    np.testing.assert_allclose(e[0], np.tile([0.5, 1.0, 0.0, 0.0, 1.0], (10, 1)), atol=1e-12)
    np.testing.assert_array_equal(e[1], plan[3:13])  # row r at 0.95 + r Ts: 1.10 is row 3
    late = lp.neighbour_errors(inp, np.array([0.5, 3.0]), TS)[1]
    np.testing.assert_array_equal(late, plan[[0, PREVIEW - 1]])  # clamped


# --------------------------------------------------------------------------- the QP
def closed_form(ctrl, inp):
    """Delta-U* = -(Phi'(Q + m P)Phi + R)^-1 Phi'[Q (F xi - Rs) + P sum_j (F xi - E_j)], Rs = 0,
    from matrices built by stepping the model and neighbour errors indexed here."""
    last = ctrl.last
    n, nc = ctrl.np_, ctrl.nc
    f = np.zeros((5 * n, 10))
    phi = np.zeros((5 * n, 2 * nc))
    for col in range(10 + 2 * nc):
        xi = np.eye(10)[col] if col < 10 else np.zeros(10)
        for j in range(n):
            du = np.zeros(2)
            if col >= 10 and (col - 10) // 2 == j:
                du[(col - 10) % 2] = 1.0
            xi = last.a[j] @ xi + last.b[j] @ du
            (f if col < 10 else phi)[5 * j:5 * j + 5, col if col < 10 else col - 10] = xi[5:]
    q = np.tile(ctrl.weights.q, n)
    pw = np.tile(ctrl.weights.p, n)
    r = np.tile(ctrl.weights.r, nc)
    free = f @ last.xi0
    h = phi.T @ (q[:, None] * phi) + np.diag(r)
    g = phi.T @ (q * free)
    m = len(inp.nb_state)
    if m and ctrl.formation_cost:
        times = inp.t + ctrl.delay * TS + TS * np.arange(1, n + 1)
        for j in range(m):
            if inp.nb_plan_t0[j] < 0:
                ej = np.tile(tracking_error(inp.nb_state[j], inp.nb_ref[j]), n)
            else:
                rows = np.clip(np.rint((times - inp.nb_plan_t0[j]) / TS).astype(int), 0, PREVIEW - 1)
                ej = inp.nb_plan[j][rows].reshape(-1)
            h += phi.T @ (pw[:, None] * phi)
            g += phi.T @ (pw * (free - ej))
    return -np.linalg.solve(h, g)


@pytest.mark.parametrize("delay", [0, 1])
@pytest.mark.parametrize("formation", [True, False])
def test_unconstrained_mpc_equals_the_closed_form(delay, formation):
    ref_fn = lambda t: circle_reference(t, 0.3, 2.0, HUGE)
    ctrl = LinearMPC(HUGE, TS, horizon=10, control_horizon=4, formation_cost=formation, delay_steps=delay,
                     du_max=1e6, solver_settings=TIGHT)
    x = ref_fn(np.array([0.0]))[0, :5] + np.array([0.3, -0.2, 0.4, 2.0, -1.0])
    for k in range(4):  # a few steps, so that warm starts, u_prev and De are all exercised
        t = k * TS
        inp = inputs(t, x, ref_fn, *neighbour_setup(ref_fn, t))
        out = ctrl.compute(inp)
        du = closed_form(ctrl, inp)
        np.testing.assert_allclose(ctrl.last.du[:8], du, atol=1e-6)
        assert np.all(ctrl.last.du[8:] == 0.0)
        u_ref = ctrl.last.ref[0, 5:]
        np.testing.assert_allclose(out.tau, u_ref + ctrl.last.u_tilde_prev + du[:2], atol=1e-6)
        x = robot.step(x, out.tau, TS, HUGE)


@pytest.mark.parametrize("constrained", [False, True])
def test_laguerre_with_zero_pole_is_the_standard_mpc(constrained):
    params = P if constrained else HUGE
    if constrained:  # start at rest 3 m from a fast line: torque and wheel-speed limits bind
        ref_fn = far_reference
        x_m = x_l = np.zeros(5)
    else:
        ref_fn = lambda t: circle_reference(t, 0.45, 1.2, params)
        x_m = x_l = ref_fn(np.array([0.0]))[0, :5] + np.array([0.2, -0.1, 0.3, 1.0, 0.0])
    kw = dict(horizon=10, formation_cost=True, delay_steps=0, solver_settings=TIGHT)  # Gauss-Seidel loop
    mpc = LinearMPC(params, TS, control_horizon=3, **kw)
    lag = LaguerreMPC(params, TS, pole=0.0, terms=3, **kw)
    bound = 0
    for k in range(40):
        t = k * TS
        nb = neighbour_setup(ref_fn, t)
        om = mpc.compute(inputs(t, x_m, ref_fn, *nb))
        ol = lag.compute(inputs(t, x_l, ref_fn, *nb))
        np.testing.assert_allclose(ol.tau, om.tau, atol=1e-6)
        np.testing.assert_allclose(lag.last.du, mpc.last.du, atol=1e-6)
        np.testing.assert_allclose(ol.plan, om.plan, atol=1e-5)
        assert ol.status == om.status != Status.FALLBACK
        bound += om.status == Status.SATURATED
        x_m = robot.step(x_m, om.tau, TS, params)
        x_l = robot.step(x_l, ol.tau, TS, params)
    assert (bound > 0) == constrained


def test_laguerre_network():
    a, n = 0.6, 4
    al, l0 = lp.laguerre_network(a, n)
    lf = lp.laguerre_functions(a, n, 400)
    np.testing.assert_allclose(lf.T @ lf, np.eye(n), atol=1e-10)  # orthonormal (Wang, ch. 3)
    np.testing.assert_allclose(lf[1:], lf[:-1] @ al.T, atol=1e-14)
    # l_1(k) = sqrt(1 - a^2) a^k
    np.testing.assert_allclose(lf[:10, 0], np.sqrt(1 - a * a) * a ** np.arange(10), atol=1e-14)
    # the warm-start shift moves the increments one sample on
    ctrl = LaguerreMPC(P, TS, pole=a, terms=n)
    eta = np.random.default_rng(2).normal(size=2 * n)
    np.testing.assert_allclose((ctrl.s @ ctrl.shift(eta))[:-2], (ctrl.s @ eta)[2:], atol=1e-14)
    mpc = LinearMPC(P, TS, control_horizon=4)
    th = np.arange(8.0)
    np.testing.assert_array_equal((mpc.s @ mpc.shift(th))[:6], (mpc.s @ th)[2:8])


# --------------------------------------------------------------------------- closed loop
def far_reference(t, v=0.55, th=0.3):
    """A straight line at 0.55 m/s (wheel speeds 11 rad/s) starting 3 m away from the origin."""
    t = np.asarray(t, float)
    wr, wl = robot.wheel_speeds(v, 0.0, P)
    d = P.com_offset
    one = np.ones_like(t)
    return np.stack([3.0 + (v * t + d) * np.cos(th), 1.0 + (v * t + d) * np.sin(th), th * one,
                     wr * one, wl * one, 0 * one, 0 * one], axis=1)


@pytest.mark.slow
@pytest.mark.parametrize("delay", [0, 1])
@pytest.mark.parametrize("kind", ["mpc", "laguerre"])
def test_limits_bind_and_are_never_exceeded(kind, delay):
    ctrl = (LinearMPC(P, TS, formation_cost=False, delay_steps=delay) if kind == "mpc"
            else LaguerreMPC(P, TS, formation_cost=False, delay_steps=delay))
    xs, outs = closed_loop(ctrl, np.zeros(5), far_reference, 300, delay)
    taus = np.array([o.tau for o in outs])
    assert np.max(np.abs(taus)) <= P.max_torque + 1e-6
    assert np.max(np.abs(xs[:, 3:5])) <= P.max_wheel_speed + 1e-6
    # both limits do bind, and the binding is reported
    assert np.max(np.abs(taus)) >= P.max_torque - 1e-6
    assert np.max(np.abs(xs[:, 3:5])) >= 0.98 * P.max_wheel_speed
    status = np.array([int(o.status) for o in outs])
    assert np.count_nonzero(status == Status.SATURATED) > 100
    assert np.count_nonzero(status == Status.FALLBACK) == 0


def test_without_the_wheel_speed_constraint_the_speed_limit_is_not_enforced_by_the_qp():
    ctrl = LinearMPC(P, TS, formation_cost=False, wheel_speed_constraint=False)
    xs, outs = closed_loop(ctrl, np.zeros(5), far_reference, 300, 1)
    assert np.max(np.abs([o.tau for o in outs])) <= P.max_torque + 1e-6
    # the one-step nonlinear check on the applied command still holds the physical limit
    assert np.max(np.abs(xs[:, 3:5])) <= P.max_wheel_speed + 1e-6
    assert np.max(np.abs(xs[:, 3:5])) > 0.995 * P.max_wheel_speed


@pytest.mark.slow
@pytest.mark.parametrize("delay", [0, 1])
@pytest.mark.parametrize("kind", ["mpc", "laguerre"])
def test_tracks_a_circle_and_converges_from_an_offset(kind, delay):
    ref_fn = lambda t: circle_reference(t, 0.3, 2.0)
    make = lambda: (LinearMPC(P, TS, delay_steps=delay) if kind == "mpc" else LaguerreMPC(P, TS, delay_steps=delay))
    # started on the reference, already moving: stays on it
    ctrl = make()
    ctrl.u_prev = ref_fn(np.array([0.0]))[0, 5:]
    xs, outs = closed_loop(ctrl, ref_fn(np.array([0.0]))[0, :5], ref_fn, 200, delay)
    err = np.linalg.norm(xs[:, :2] - ref_fn(TS * np.arange(1, 201))[:, :2], axis=1)
    assert np.max(err) < 2e-3
    assert all(o.status == Status.OK for o in outs)
    # from an offset: converges
    ctrl = make()
    x0 = ref_fn(np.array([0.0]))[0, :5] + np.array([0.15, -0.1, 0.2, 0.0, 0.0])
    xs, outs = closed_loop(ctrl, x0, ref_fn, 600, delay)
    err = np.linalg.norm(xs[:, :2] - ref_fn(TS * np.arange(1, 601))[:, :2], axis=1)
    assert err[-1] < 0.1 * err[0]
    assert np.max(np.abs([o.tau for o in outs])) <= P.max_torque


@pytest.mark.slow
def test_delay_compensation_keeps_the_incremental_model_offset_free():
    """A constant torque disturbance: the velocity form (eq. 64) removes the tracking error;
    under Jacobi delay the one-step prediction carries the unexplained increment over."""
    ref_fn = lambda t: circle_reference(t, 0.3, np.inf)
    dist = lambda t: np.array([0.05, -0.05]) if t >= 1.0 else np.zeros(2)
    for delay in (0, 1):
        ctrl = LinearMPC(P, TS, delay_steps=delay)
        ctrl.u_prev = ref_fn(np.array([0.0]))[0, 5:]
        xs, _ = closed_loop(ctrl, ref_fn(np.array([0.0]))[0, :5], ref_fn, 600, delay, dist)
        err = np.linalg.norm(xs[:, :2] - ref_fn(TS * np.arange(1, 601))[:, :2], axis=1)
        assert err[-1] < 2e-3, (delay, err[-1])
        assert np.max(err) < 0.1


def test_plan_is_the_predicted_tracking_error():
    ref_fn = lambda t: circle_reference(t, 0.3, 2.0)
    ctrl = LaguerreMPC(P, TS, horizon=8)
    x = ref_fn(np.array([0.0]))[0, :5] + np.array([0.1, 0.05, 0.1, 0.5, -0.5])
    out = ctrl.compute(inputs(2.0, x, ref_fn))
    assert out.plan.shape == (PREVIEW, 5)
    assert out.plan_t0 == pytest.approx(2.0 + TS)
    np.testing.assert_allclose(out.plan[0], ctrl.last.xi0[5:])
    y = (ctrl.last.f @ ctrl.last.xi0 + ctrl.last.phi @ ctrl.last.du).reshape(8, 5)
    np.testing.assert_allclose(out.plan[1:9], y, atol=1e-12)
    np.testing.assert_array_equal(out.plan[9:], np.tile(y[-1], (PREVIEW - 9, 1)))
    assert out.iterations > 0


@pytest.mark.parametrize("kind", ["mpc", "laguerre"])
def test_longest_horizon_with_delay(kind):
    ref_fn = lambda t: circle_reference(t, 0.3, 2.0)
    ctrl = (LinearMPC(P, TS, horizon=PREVIEW - 1, control_horizon=PREVIEW - 1) if kind == "mpc"
            else LaguerreMPC(P, TS, horizon=PREVIEW - 1, pole=0.7, terms=6))
    x0 = ref_fn(np.array([0.0]))[0, :5] + np.array([0.1, -0.1, 0.1, 0.0, 0.0])
    xs, outs = closed_loop(ctrl, x0, ref_fn, 100, 1)
    assert all(o.status in (Status.OK, Status.SATURATED) for o in outs)
    assert outs[-1].plan.shape == (PREVIEW, 5)
    err = np.linalg.norm(xs[:, :2] - ref_fn(TS * np.arange(1, 101))[:, :2], axis=1)
    assert err[-1] < err[0]


def test_solver_failure_falls_back_on_the_shifted_plan_and_never_raises(monkeypatch):
    import controllers.linear_prediction as lp

    ref_fn = lambda t: circle_reference(t, 0.3, 2.0)
    ctrl = LinearMPC(P, TS, control_horizon=5)
    x = ref_fn(np.array([0.0]))[0, :5] + np.array([0.3, -0.2, 0.2, 0.0, 0.0])
    first = ctrl.compute(inputs(0.0, x, ref_fn))
    assert first.status != Status.FALLBACK
    planned = ctrl._u_plan.copy()
    # next sample: OSQP gets one iteration and cannot converge, and the active-set
    # solver that finishes stalled solves fails as well
    ctrl.qp.solver.update_settings(max_iter=1)
    monkeypatch.setattr(lp, "_active_set_solve", lambda *args: args[-1])
    x = robot.step(x, ctrl.u_prev, TS, P)
    out = ctrl.compute(inputs(TS, x, ref_fn))
    assert out.status == Status.FALLBACK
    np.testing.assert_allclose(out.tau, np.clip(planned[1], -P.max_torque, P.max_torque), atol=1e-12)
    np.testing.assert_array_equal(out.plan[:-1], first.plan[1:])
    out2 = ctrl.compute(inputs(2 * TS, robot.step(x, out.tau, TS, P), ref_fn))
    assert out2.status == Status.FALLBACK
    np.testing.assert_allclose(out2.tau, np.clip(planned[2], -P.max_torque, P.max_torque), atol=1e-12)
    # an impossible state (wheels far above their limit): infeasible, still an answer within limits
    ctrl = LaguerreMPC(P, TS)
    bad = np.array([0.0, 0.0, 0.3, 40.0, 40.0])
    out = ctrl.compute(inputs(0.0, bad, ref_fn))
    assert out.status == Status.FALLBACK
    assert np.all(np.abs(out.tau) <= P.max_torque) and np.all(np.isfinite(out.plan))


def test_invalid_arguments_are_refused():
    with pytest.raises(ValueError):
        LinearMPC(P, TS, horizon=10, control_horizon=11)
    with pytest.raises(ValueError):
        LaguerreMPC(P, TS, pole=1.0)
    with pytest.raises(ValueError):
        LaguerreMPC(P, TS, terms=0)
    with pytest.raises(ValueError):
        LinearMPC(P, TS, delay_steps=2)
    with pytest.raises(ValueError):
        MPCWeights(q=(1.0, 2.0))


# --------------------------------------------------------------------------- FMUs (in Python)
@pytest.mark.parametrize("kind", ["mpc", "laguerre"])
def test_fmu_parameters_and_one_step(kind):
    from controllers.registry import ControllerConfig
    if kind == "mpc":
        from fmus.mpc_fmu import LinearMPC as Slave
        extra = {"control_horizon": ControllerConfig().control_horizon}
    else:
        from fmus.laguerre_fmu import LaguerreMPC as Slave
        extra = {"laguerre_pole": ControllerConfig().laguerre_pole, "laguerre_terms": ControllerConfig().laguerre_terms}
    slave = Slave(instance_name="c", resources=".")
    xml = slave.to_xml()
    scalars = {sv.get("name"): sv for sv in xml.find("ModelVariables")}
    cfg = ControllerConfig()
    for name, values in (("q", cfg.q), ("p", cfg.p), ("r", cfg.r)):
        for k, v in enumerate(values, start=1):
            sv = scalars[f"{name}[{k}]"]
            assert sv.get("causality") == "parameter" and sv.get("description")
            assert sv.find("Real").get("unit") == "1"
            assert float(sv.find("Real").get("start")) == v
    assert scalars["wheel_speed_constraint"].find("Boolean") is not None
    for name, value in extra.items():
        sv = scalars[name]
        assert sv.get("causality") == "parameter" and sv.get("description")
        child = sv.find("Real") if isinstance(value, float) else sv.find("Integer")
        assert child is not None and float(child.get("start")) == value
        if isinstance(value, float):
            assert child.get("unit") == "1"
    for sv in scalars.values():
        assert sv.get("description")
        if sv.find("Real") is not None:
            assert sv.find("Real").get("unit")
    # one step in Python
    slave.iv["n_neighbours"] = 0
    slave.setup()
    assert type(slave.ctrl).__name__ == ("LinearMPC" if kind == "mpc" else "LaguerreMPC")
    ref = circle_reference(TS * np.arange(PREVIEW))
    slave.r[slave._ref] = ref.T
    slave.r[slave._state] = ref[0, :5] + [0.1, 0.0, 0.0, 0.0, 0.0]
    slave.step(0.0, TS)
    assert slave.iv["status"] in (Status.OK, Status.SATURATED)
    assert np.all(np.abs(slave.r[slave._tau]) <= P.max_torque)
    assert slave.r[slave._plan_t0] == pytest.approx(TS)


# --------------------------------------------------------------------------- paper scenario
def _run_paper(fmu_dir, out, kind, formation):
    from orchestrator import cli
    args = ["run", "--quiet", "--fmu-dir", str(fmu_dir), "--controller", kind, "--out", str(out)]
    if not formation:
        args.append("--no-formation-cost")
    assert cli.main(args) == 0
    return json.loads((out / "metrics.json").read_text())


@pytest.mark.slow
@pytest.mark.integration
@pytest.mark.parametrize("kind", ["mpc", "laguerre"])
def test_paper_scenario_end_to_end(kind, fmu_dir, tmp_path):
    with_f = _run_paper(fmu_dir, tmp_path / "with", kind, True)
    without = _run_paper(fmu_dir, tmp_path / "without", kind, False)
    for m in (with_f, without):
        assert m["completed"] and m["controller"] == kind
        assert m["goal_reached"] is True
        assert m["min_obstacle_clearance"] >= 0.0
        assert m["max_abs_torque"] <= 0.25
        assert m["max_abs_wheel_speed"] <= 12.0
        assert m["solver_failures"] == 0
        assert m["safe"] is m["collision_free"] is True and m["first_collision"] is None
        assert m["limits_respected"] == {"torque": True, "wheel_speed": True}
    assert with_f["formation_cost"] and not without["formation_cost"]
    assert with_f["formation_error_rms"] < without["formation_error_rms"]


def test_a_stalled_osqp_solve_is_finished_by_the_active_set_solver():
    """min (x1-2)^2 + (x2+1)^2 + x1 x2 s.t. x1 + x2 <= 0.5, |x| <= 1: with OSQP held to 3
    iterations it stalls; the result is DAQP's exact KKT point, with OSQP's sign convention
    for the multipliers (positive on an active upper bound)."""
    from controllers.linear_prediction import OSQP_SETTINGS, FixedPatternQP

    p = np.array([[2.0, 1.0], [1.0, 2.0]])
    q = np.array([-4.0, 2.0])
    a = np.array([[1.0, 1.0], [1.0, 0.0], [0.0, 1.0]])
    lo, hi = np.array([-np.inf, -1.0, -1.0]), np.array([0.5, 1.0, 1.0])
    qp = FixedPatternQP(np.ones((2, 2), bool), np.ones((3, 2), bool),
                        dict(OSQP_SETTINGS, max_iter=3, check_termination=1, adaptive_rho=False))
    res = qp.solve(p, q, a, lo, hi)
    assert res.info.status_val == osqp.SolverStatus.OSQP_SOLVED and res.info.iter > 3
    # KKT by hand: x1 = 1 (upper bound), x1 + x2 <= 0.5 inactive at x2 = -1 (lower bound)
    x = np.array(res.x)
    grad = p @ x + q
    np.testing.assert_allclose(x, [1.0, -1.0], atol=1e-9)
    y = np.array(res.y)
    np.testing.assert_allclose(grad + a.T @ y, 0.0, atol=1e-9)  # stationarity
    assert y[1] > 0 > y[2] and y[0] == pytest.approx(0.0, abs=1e-12)
