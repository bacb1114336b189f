"""Feedback linearisation: exact tracking of a line and a circle, convergence, limits, coupling."""
import numpy as np
import pytest

from controllers.feedback_linearization import FeedbackLinearization, FLGains, output_terms
from controllers.interface import PREVIEW, Status
from wmr import robot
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
