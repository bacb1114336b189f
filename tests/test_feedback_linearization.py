"""Feedback linearisation: exact tracking of a line and a circle, convergence, limits, coupling."""
import numpy as np
import pytest

from controllers.feedback_linearization import (MAX_DECOUPLING_CONDITION, PREDICTION_SUBSTEPS, WHEEL_SPEED_GUARD,
                                                FeedbackLinearization, FLGains, decoupling_condition, output_terms,
                                                reference_output)
from controllers.interface import PREVIEW, Status
from wmr import robot
from wmr.formation import tracking_error
from wmr.params import RobotParams
from controller_cases import circle_reference
from controller_cases import controller_inputs as inputs

P = RobotParams()
TS = 0.05


def closed_loop(ctrl, x0, ref_fn, steps, delay):
    """Plant and controller stepped as the master does (delay 1 = Jacobi, 0 = Gauss-Seidel)."""
    x, u_applied, errs, taus = np.array(x0, float), ctrl.u_prev.copy(), [], []
    for k in range(steps):
        t = k * TS
        out = ctrl.compute(inputs(t, x, ref_fn))
        taus.append(out.tau)
        if delay == 0:
            u_applied = out.tau
        x = robot.step(x, u_applied, TS, P)
        if delay == 1:
            u_applied = out.tau
        errs.append(x[:2] - ref_fn(np.array([t + TS]))[0, :2])
    return np.array(errs), np.array(taus)


@pytest.mark.parametrize("delay", [0, 1])
@pytest.mark.parametrize("rho", [np.inf, 2.0])
def test_tracks_line_and_circle_exactly_when_unsaturated(rho, delay):
    ref_fn = lambda t: circle_reference(t, 0.3, rho)
    ctrl = FeedbackLinearization(P, TS, delay_steps=delay)
    x0 = ref_fn(np.array([0.0]))[0, :5]
    ctrl.u_prev = ref_fn(np.array([0.0]))[0, 5:]  # already moving: the torque being applied
    errs, taus = closed_loop(ctrl, x0, ref_fn, 400, delay)
    assert np.max(np.linalg.norm(errs, axis=1)) < 1e-9
    assert np.max(np.abs(taus)) < P.max_torque


def test_error_decays_like_the_linear_design():
    """From an offset start the position error of C converges (e'' + kd e' + kp e = 0)."""
    ref_fn = lambda t: circle_reference(t, 0.2, 3.0)
    ctrl = FeedbackLinearization(P, TS, FLGains(kp=4.0, kd=4.0), delay_steps=0)
    x0 = ref_fn(np.array([0.0]))[0, :5] + np.array([0.05, -0.04, 0.0, 0.0, 0.0])
    ctrl.u_prev = ref_fn(np.array([0.0]))[0, 5:]
    errs, _ = closed_loop(ctrl, x0, ref_fn, 300, 0)
    n = np.linalg.norm(errs, axis=1)
    assert n[-1] < 1e-4 * n[0] + 1e-9
    # critically damped (kp = kd^2/4): e(t) = e0 (1 + 2t) exp(-2t) for a pure double integrator
    t = TS * np.arange(1, 301)
    analytic = np.linalg.norm([0.05, -0.04]) * (1 + 2 * t) * np.exp(-2 * t)
    assert np.max(np.abs(n[:100] - analytic[:100])) < 0.01


def test_limits_hold_and_saturation_is_reported():
    ref_fn = lambda t: circle_reference(t, 0.5, np.inf)
    ctrl = FeedbackLinearization(P, TS, delay_steps=0)
    x = np.array([-2.0, 1.5, 2.5, 0.0, 0.0])
    out = ctrl.compute(inputs(0.0, x, ref_fn))
    assert out.saturated and out.status == Status.SATURATED
    assert np.max(np.abs(out.tau)) <= P.max_torque
    # run a while: never beyond torque or wheel-speed limits
    errs, taus = closed_loop(FeedbackLinearization(P, TS, delay_steps=1), x, ref_fn, 600, 1)
    assert np.max(np.abs(taus)) <= P.max_torque + 1e-12


def test_decoupling_matrix_is_invertible_iff_d_nonzero():
    x = np.array([0.0, 0.0, 0.7, 3.0, 1.0])
    _, _, b = output_terms(x, P)
    assert abs(np.linalg.det(b)) > 1e-3
    _, _, b0 = output_terms(x, RobotParams(com_offset=0.0))
    assert abs(np.linalg.det(b0)) < 1e-12


def test_the_decoupling_condition_is_that_of_the_models_matrix():
    rng = np.random.default_rng(3)
    for _ in range(20):
        p = RobotParams(mass=rng.uniform(1, 10), inertia=rng.uniform(0.01, 0.2), half_track=rng.uniform(0.05, 0.3),
                        wheel_radius=rng.uniform(0.02, 0.1), com_offset=10 ** rng.uniform(-4, 0))
        x = np.array([0.0, 0.0, rng.uniform(-3, 3), rng.uniform(-10, 10), rng.uniform(-10, 10)])
        assert decoupling_condition(p) == pytest.approx(np.linalg.cond(output_terms(x, p)[2]), rel=1e-9)
    assert decoupling_condition(RobotParams(com_offset=0.0)) == np.inf
    assert decoupling_condition(RobotParams(mass=1e300)) < 2.0  # no underflow for extreme masses
    assert decoupling_condition(RobotParams()) < 2.0 < 6e7 < MAX_DECOUPLING_CONDITION


def test_formation_coupling_pulls_towards_the_neighbours_error():
    """Robot on its reference, neighbour displaced +0.2 m in x: with the coupling the robot
    accelerates towards +x, without it it does not move off its reference."""
    ref_fn = lambda t: circle_reference(t, 0.0, np.inf)  # at rest
    x = ref_fn(np.array([0.0]))[0, :5]
    nb_ref = np.array([[1.0, 0.0, 0.0, 0.0, 0.0]])
    nb_state = nb_ref + np.array([0.2, 0.0, 0.0, 0.0, 0.0])
    on = FeedbackLinearization(P, TS, delay_steps=0).compute(inputs(0.0, x, ref_fn, nb_state, nb_ref))
    off = FeedbackLinearization(P, TS, formation_cost=False, delay_steps=0).compute(inputs(0.0, x, ref_fn, nb_state, nb_ref))
    np.testing.assert_allclose(off.tau, 0.0, atol=1e-12)
    acc = (robot.dynamics(x, on.tau, P))[3:5]  # both wheels forward (heading 0.3 rad ~ +x)
    assert acc[0] > 0 and acc[1] > 0


def test_plan_is_the_predicted_tracking_error():
    ref_fn = lambda t: circle_reference(t, 0.3, 2.0)
    ctrl = FeedbackLinearization(P, TS, delay_steps=1, horizon=10)
    x0 = ref_fn(np.array([0.0]))[0, :5] + np.array([0.1, 0, 0, 0, 0])
    out = ctrl.compute(inputs(0.0, x0, ref_fn))
    assert out.plan.shape == (PREVIEW, 5)
    assert out.plan_t0 == pytest.approx(TS)
    assert abs(out.plan[10, 0]) < abs(out.plan[0, 0])  # error shrinking along the plan
    np.testing.assert_array_equal(out.plan[11:], np.repeat(out.plan[10:11], PREVIEW - 11, axis=0))


class NumpyReference:
    """The controller written on NumPy arrays with robot.dynamics / robot.jacobian and
    np.linalg.solve (the original implementation): the float path must equal it."""

    def __init__(self, ctrl):
        self.c = ctrl

    def law(self, x, ref, coupling):
        g = self.c.gains
        pd_dot, pd_ddot = reference_output(ref[:5], ref[5:7], P)
        p_dot, a, b = output_terms(x, P)
        nu = pd_ddot - g.kd * (p_dot - pd_dot) - g.kp * (x[:2] - ref[:2]) + coupling
        return np.linalg.solve(b, nu - a)

    def limit(self, x, tau):
        g = robot.input_matrix(P)[3:5]
        drift = robot.dynamics(x, np.zeros(2), P)[3:5]
        acc = drift + g @ tau
        w_lim = WHEEL_SPEED_GUARD * P.max_wheel_speed
        acc_c = np.clip(acc, (-w_lim - x[3:5]) / TS, (w_lim - x[3:5]) / TS)
        out = np.linalg.solve(g, acc_c - drift) if np.any(acc_c != acc) else tau
        out_c = np.clip(out, -P.max_torque, P.max_torque)
        return out_c, bool(np.any(acc_c != acc) or np.any(out_c != out))

    def coupling(self, x, ref, inp):
        if not self.c.formation_cost or len(inp.nb_state) == 0:
            return np.zeros(2)
        g = self.c.gains
        velocity = lambda s: robot.dynamics(s, np.zeros((len(s), 2)), P)[:, :2]
        v_i = velocity(x[None])[0] - reference_output(ref[:5], ref[5:7], P)[0]
        e_j = inp.nb_state[:, :2] - inp.nb_ref[:, :2]
        v_j = velocity(inp.nb_state) - velocity(inp.nb_ref)
        return -np.sum(g.kf * (x[:2] - ref[:2] - e_j) + g.kfd * (v_i - v_j), axis=0)

    def compute(self, inp, u_prev):
        x, ref, k0 = np.asarray(inp.state, float), inp.ref, self.c.delay
        if k0:
            x = robot.step(x, u_prev, TS, P, substeps=PREDICTION_SUBSTEPS)
        tau, saturated = self.limit(x, self.law(x, ref[k0], self.coupling(x, ref[k0], inp)))
        plan, u = np.empty((PREVIEW, 5)), tau
        plan[0] = tracking_error(x, ref[k0])
        last = min(self.c.horizon, PREVIEW - 1 - k0)
        for k in range(1, last + 1):
            x = robot.step(x, u, TS, P, substeps=PREDICTION_SUBSTEPS)
            plan[k] = tracking_error(x, ref[k0 + k])
            u, _ = self.limit(x, self.law(x, ref[k0 + k], np.zeros(2)))
        plan[last + 1:] = plan[last]
        return tau, plan, saturated


@pytest.mark.slow
@pytest.mark.parametrize("delay", [0, 1])
def test_float_path_equals_the_numpy_formulation(delay):
    """Three robots on concentric circles, each the others' neighbour, started off their
    references (saturating), and random far-off states: same torques, plans and flags."""
    rng = np.random.default_rng(3 + delay)
    refs = [lambda t, rho=rho: circle_reference(t, 0.3, rho) for rho in (1.5, 2.0, 2.5)]
    ctrls = [FeedbackLinearization(P, TS, FLGains(avoidance=False), delay_steps=delay, horizon=h) for h in (10, 20, 3)]
    xs = [ref(np.array([0.0]))[0, :5] + np.array([0.3, -0.2, 0.6, 0.0, 0.0]) for ref in refs]
    u = [np.zeros(2)] * 3
    flags = set()
    for k in range(120):
        t = k * TS
        if k % 10 == 9:  # now and then a random far-off state with fast wheels
            xs[0] = xs[0] + rng.normal(size=5) * [0.2, 0.2, 0.5, 5.0, 5.0]
        nb = [[j for j in range(3) if j != i] for i in range(3)]
        outs = []
        for i, c in enumerate(ctrls):
            inp = inputs(t, xs[i], refs[i], np.array([xs[j] for j in nb[i]]),
                         np.array([refs[j](np.array([t]))[0, :5] for j in nb[i]]))
            tau, plan, saturated = NumpyReference(c).compute(inp, c.u_prev)
            out = c.compute(inp)
            np.testing.assert_allclose(out.tau, tau, rtol=0, atol=1e-12)
            np.testing.assert_allclose(out.plan, plan, rtol=0, atol=1e-12)
            assert out.saturated is saturated and out.status == (Status.SATURATED if saturated else Status.OK)
            flags.add(saturated)
            outs.append(out)
        for i in range(3):
            if delay == 0:
                u[i] = outs[i].tau
            xs[i] = robot.step(xs[i], u[i], TS, P)
            if delay == 1:
                u[i] = outs[i].tau
    assert flags == {True, False}


def test_array_methods_equal_the_numpy_formulation():
    rng = np.random.default_rng(11)
    ctrl = FeedbackLinearization(P, TS, FLGains(3.0, 5.0, 1.5, 0.5), delay_steps=0)
    reference = NumpyReference(ctrl)
    ref_fn = lambda t: circle_reference(t, 0.3, 2.0)
    for _ in range(50):
        x = ref_fn(np.array([0.0]))[0, :5] + rng.normal(size=5) * [0.3, 0.3, 0.5, 6.0, 6.0]
        ref, coupling = ref_fn(np.array([0.0]))[0], rng.normal(size=2)
        np.testing.assert_allclose(ctrl.law(x, ref, coupling), reference.law(x, ref, coupling), rtol=1e-12, atol=1e-12)
        tau = rng.uniform(-0.5, 0.5, 2)
        got, sat = ctrl.limit(x, tau)
        want, want_sat = reference.limit(x, tau)
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-13)
        assert sat is want_sat
        inp = inputs(0.0, x, ref_fn, rng.normal(size=(3, 5)), rng.normal(size=(3, 5)))
        np.testing.assert_allclose(ctrl.coupling(x, ref, inp), reference.coupling(x, ref, inp), rtol=1e-12, atol=1e-12)


def test_no_centre_of_mass_offset_is_refused_as_singular():
    """d = 0: the decoupling matrix is singular, as np.linalg.solve reported it."""
    p = RobotParams(com_offset=0.0)
    ctrl = FeedbackLinearization(p, TS, delay_steps=0)
    with pytest.raises(np.linalg.LinAlgError):
        ctrl.compute(inputs(0.0, np.array([0.0, 0.0, 0.3, 1.0, 1.0]), lambda t: circle_reference(t, 0.3, 2.0, p)))
