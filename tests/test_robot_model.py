"""Robot dynamics (eq. 34): independent Newton-Euler form, exact Jacobian, integrator."""
import numpy as np
import pytest
from scipy.integrate import solve_ivp

from wmr import robot
from wmr.params import RobotParams

P = RobotParams()
RNG = np.random.default_rng(1)


def newton_euler(x, u, p: RobotParams):
    """Independent derivation (docs/NOTES section 1): body velocities v, w of A."""
    m, inertia, b, r, d = p.mass, p.inertia, p.half_track, p.wheel_radius, p.com_offset
    phi, wr, wl = x[2], x[3], x[4]
    v = r * (wr + wl) / 2
    w = r * (wr - wl) / (2 * b)
    vdot = d * w**2 + (u[0] + u[1]) / (m * r)
    wdot = (b * (u[0] - u[1]) / r - m * d * v * w) / (inertia + m * d * d)
    return np.array([v * np.cos(phi) - d * w * np.sin(phi), v * np.sin(phi) + d * w * np.cos(phi), w,
                     (vdot + b * wdot) / r, (vdot - b * wdot) / r])


def random_state():
    return np.r_[RNG.normal(size=2), RNG.uniform(-np.pi, np.pi), RNG.uniform(-12, 12, 2)]


def test_paper_constants():
    assert P.c == pytest.approx(0.0279125, rel=1e-12)
    assert P.c1 == pytest.approx(144.867, abs=1e-3)
    assert P.c2 == pytest.approx(32.910, abs=1e-3)


@pytest.mark.parametrize("seed", range(20))
def test_eq34_equals_newton_euler(seed):
    x, u = random_state(), RNG.uniform(-0.5, 0.5, 2)
    np.testing.assert_allclose(robot.dynamics(x, u, P), newton_euler(x, u, P), rtol=1e-12, atol=1e-12)


def paper_state_space(x, u, p: RobotParams):
    """Eq. 34 as the paper writes it, x' = f(x) + G u with c, c1, c2 (independent form)."""
    m, inertia, b, r, d = p.mass, p.inertia, p.half_track, p.wheel_radius, p.com_offset
    phi, wr, wl = x[2], x[3], x[4]
    alpha, beta = b * b * m - inertia - d * d * m, inertia + b * b * m + d * d * m
    om = r * (wr - wl) / (2 * b)
    return np.array([r / 2 * (wr + wl) * np.cos(phi) - d * om * np.sin(phi),
                     r / 2 * (wr + wl) * np.sin(phi) + d * om * np.cos(phi), om,
                     -(d / p.c) * om * (alpha * wr + beta * wl) + p.c1 * u[0] + p.c2 * u[1],
                     (d / p.c) * om * (beta * wr + alpha * wl) + p.c2 * u[0] + p.c1 * u[1]])


def test_the_one_definition_in_floats_arrays_and_symbols():
    """eq34 evaluated with math (floats), NumPy (a batch) and CasADi (symbols) gives the same
    numbers, equal to the paper's state-space form; dynamics is its NumPy evaluation."""
    import math

    import casadi as ca

    xs = np.array([random_state() for _ in range(8)])
    us = RNG.uniform(-0.5, 0.5, (8, 2))
    k = robot.model_parameters(P)
    batch = np.array(robot.eq34(xs.T, us.T, k, np)).T
    xsym, usym = ca.SX.sym("x", 5), ca.SX.sym("u", 2)
    fsym = ca.Function("f", [xsym, usym], [ca.vertcat(*robot.eq34(ca.vertsplit(xsym), ca.vertsplit(usym), k, ca))])
    for n in range(len(xs)):
        floats = robot.eq34(tuple(xs[n].tolist()), tuple(us[n].tolist()), k, math)
        assert all(type(v) is float for v in floats)
        np.testing.assert_array_equal(batch[n], floats)
        np.testing.assert_allclose(np.array(fsym(xs[n], us[n])).ravel(), floats, rtol=1e-15, atol=1e-15)
        np.testing.assert_allclose(floats, paper_state_space(xs[n], us[n], P), rtol=1e-12, atol=1e-12)
    np.testing.assert_array_equal(robot.dynamics(xs, us, P), batch)


def test_jacobian_equals_casadi_ad_of_the_one_definition():
    """The complex-step Jacobian of eq34 against CasADi's algorithmic differentiation of eq34."""
    import casadi as ca

    xsym, usym = ca.SX.sym("x", 5), ca.SX.sym("u", 2)
    f = ca.vertcat(*robot.eq34(ca.vertsplit(xsym), ca.vertsplit(usym), robot.model_parameters(P), ca))
    jac = ca.Function("j", [xsym, usym], [ca.jacobian(f, xsym), ca.jacobian(f, usym)])
    xs = np.array([random_state() for _ in range(10)])
    us = RNG.uniform(-0.5, 0.5, (10, 2))
    a, b = robot.jacobian(xs, us, P)
    for n in range(len(xs)):
        a_ad, b_ad = (np.array(v) for v in jac(xs[n], us[n]))
        np.testing.assert_allclose(a[n], a_ad, rtol=1e-13, atol=1e-13)
        np.testing.assert_allclose(b[n], b_ad, rtol=1e-13, atol=1e-13)
    np.testing.assert_allclose(b[0], robot.input_matrix(P), rtol=1e-14)


@pytest.mark.parametrize("seed", range(10))
def test_jacobian_matches_finite_differences(seed):
    x, u = random_state(), RNG.uniform(-0.5, 0.5, 2)
    a, b = robot.jacobian(x, u, P)
    eps = 1e-6
    fd_a = np.column_stack([(robot.dynamics(x + eps * e, u, P) - robot.dynamics(x - eps * e, u, P)) / (2 * eps)
                            for e in np.eye(5)])
    fd_b = np.column_stack([(robot.dynamics(x, u + eps * e, P) - robot.dynamics(x, u - eps * e, P)) / (2 * eps)
                            for e in np.eye(2)])
    np.testing.assert_allclose(a, fd_a, rtol=1e-7, atol=1e-7)
    np.testing.assert_allclose(b, fd_b, rtol=1e-7, atol=1e-7)


def test_jacobian_is_not_the_small_angle_form():
    """At phi = 2 rad the exact A differs from eq. 38's sin(phi)->phi form."""
    x = np.array([0.0, 0.0, 2.0, 5.0, 3.0])
    a, _ = robot.jacobian(x, np.zeros(2), P)
    r, b, d = P.wheel_radius, P.half_track, P.com_offset
    small_angle_a13 = -r / 2 * x[3] * (x[2] + d / b) - r / 2 * x[4] * (x[2] - d / b)
    assert abs(a[0, 2] - small_angle_a13) > 0.1


def test_batched_equals_single():
    xs = np.array([random_state() for _ in range(4)])
    us = RNG.uniform(-0.3, 0.3, (4, 2))
    batch = robot.dynamics(xs, us, P)
    for k in range(4):
        np.testing.assert_allclose(batch[k], robot.dynamics(xs[k], us[k], P), rtol=1e-14, atol=1e-14)
    np.testing.assert_allclose(robot.step(xs, us, 0.05, P), [robot.step(xs[k], us[k], 0.05, P) for k in range(4)],
                               rtol=0, atol=1e-14)


@pytest.mark.parametrize("seed", range(10))
def test_step_agrees_with_tight_adaptive_reference(seed):
    x0, u = random_state(), RNG.uniform(-0.25, 0.25, 2)
    ref = solve_ivp(lambda t, x: robot.dynamics(x, u, P), (0, 0.05), x0, method="DOP853",
                    rtol=1e-13, atol=1e-13).y[:, -1]
    assert np.max(np.abs(robot.step(x0, u, 0.05, P) - ref)) < 1e-8


def test_kinetic_energy_is_conserved_without_torque():
    """No friction and workless rolling constraints: 1/2 m |v_C|^2 + 1/2 I w^2 is constant."""
    x = np.array([0.0, 0.0, 0.3, 9.0, -4.0])
    e0 = robot.kinetic_energy(x, P)
    for _ in range(200):
        x = robot.step(x, np.zeros(2), 0.05, P)
    assert robot.kinetic_energy(x, P) == pytest.approx(e0, rel=1e-9)


def test_power_balance_with_torque():
    """dE/dt equals the power delivered by the wheel torques, tauR wR + tauL wL."""
    x, u = random_state(), np.array([0.2, -0.1])
    xd = robot.dynamics(x, u, P)
    eps = 1e-7
    de = (robot.kinetic_energy(x + eps * xd, P) - robot.kinetic_energy(x - eps * xd, P)) / (2 * eps)
    assert de == pytest.approx(u[0] * x[3] + u[1] * x[4], rel=1e-6)


def test_torques_for_inverts_the_dynamics():
    v, w, vd, wd = 0.3, 0.7, 0.2, -1.1
    tr, tl = robot.torques_for(v, w, vd, wd, P)
    wr, wl = robot.wheel_speeds(v, w, P)
    xd = robot.dynamics(np.array([0, 0, 0.4, wr, wl]), np.array([tr, tl]), P)
    r, b = P.wheel_radius, P.half_track
    assert r * (xd[3] + xd[4]) / 2 == pytest.approx(vd, rel=1e-12)
    assert r * (xd[3] - xd[4]) / (2 * b) == pytest.approx(wd, rel=1e-12)


def test_step_rejects_non_positive_step():
    with pytest.raises(ValueError, match="step size"):
        robot.step(np.zeros(5), np.zeros(2), 0.0, P)


@pytest.mark.parametrize("seed", range(20))
def test_scalar_model_equals_the_batched_model(seed):
    """ScalarModel (floats, body-velocity form) against dynamics and jacobian to 1e-12."""
    rng = np.random.default_rng(100 + seed)
    sm = robot.scalar_model(P)
    x = np.r_[rng.normal(size=2), rng.uniform(-np.pi, np.pi), rng.uniform(-12, 12, 2)]
    u = rng.uniform(-0.5, 0.5, 2)
    phi, wr, wl = x[2:].tolist()
    f = robot.dynamics(x, u, P)
    a, b = robot.jacobian(x, u, P)
    tol = dict(rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(sm.rhs(phi, wr, wl, *u.tolist()), f, **tol)
    np.testing.assert_allclose(sm.wheel_drift(wr, wl), robot.dynamics(x, np.zeros(2), P)[3:5], **tol)
    np.testing.assert_allclose(sm.c_velocity(phi, wr, wl), f[:2], **tol)
    # C's acceleration p'' = J_p x' (rows 0, 1 of A) and its torque sensitivity J_p B
    np.testing.assert_allclose(sm.c_motion(phi, wr, wl, *u.tolist()), np.r_[f[:2], a[:2] @ f], **tol)
    f0 = robot.dynamics(x, np.zeros(2), P)
    np.testing.assert_allclose(sm.c_output_terms(phi, wr, wl), np.r_[f0[:2], a[:2] @ f0, (a[:2] @ b).ravel()], **tol)
    assert all(type(v) is float for v in sm.c_motion(phi, wr, wl, *u.tolist()))


@pytest.mark.parametrize("dt, substeps", [(0.05, 4), (0.05, 20), (0.1, 1), (0.013, 3)])
def test_scalar_step_equals_step(dt, substeps):
    rng = np.random.default_rng(7)
    sm = robot.scalar_model(P)
    for _ in range(20):
        x = np.r_[rng.normal(size=2), rng.uniform(-np.pi, np.pi), rng.uniform(-12, 12, 2)]
        u = rng.uniform(-0.25, 0.25, 2)
        got = sm.step(tuple(x.tolist()), u[0], u[1], dt, substeps)
        np.testing.assert_allclose(got, robot.step(x, u, dt, P, substeps=substeps), rtol=1e-12, atol=1e-12)


def test_scalar_model_of_other_parameters_and_singular_decoupling():
    p = RobotParams(mass=3.0, inertia=0.1, half_track=0.2, wheel_radius=0.07, com_offset=0.05)
    sm = robot.scalar_model(p)
    assert robot.scalar_model(p) is sm  # cached
    x, u = np.array([0.3, -0.2, 1.1, 4.0, -2.0]), np.array([0.1, 0.05])
    np.testing.assert_allclose(sm.rhs(*x[2:].tolist(), *u.tolist()), robot.dynamics(x, u, p), rtol=1e-12, atol=1e-12)
    # d = 0: the C-point output has no relative degree 2 in both torques
    b = robot.scalar_model(RobotParams(com_offset=0.0)).c_output_terms(0.7, 3.0, 1.0)[4:]
    assert b[0] * b[3] - b[1] * b[2] == 0.0
