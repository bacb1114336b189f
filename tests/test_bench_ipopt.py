"""The independent CasADi + IPOPT NMPC of the benchmark (orchestrator/bench_ipopt.py).

(a) its symbolic eq. 34 equals wmr.robot; (b) IPOPT and our NMPC run to convergence solve
the same optimal control problems (same first input, same optimal cost); (c) in a short
closed loop our real-time iteration's cost is within 1 % of IPOPT's.
"""
from dataclasses import replace

import numpy as np
import pytest

pytest.importorskip("casadi")

from controllers.discretisation import RK4Map  # noqa: E402
from controllers.nmpc import NonlinearMPC  # noqa: E402
from orchestrator.bench import ipopt as bench  # noqa: E402
from wmr import robot  # noqa: E402
from wmr.params import RobotParams  # noqa: E402

P = RobotParams()
#: tight IPOPT settings for the single-OCP comparison (no bound relaxation)
TIGHT = dict(tol=1e-12, constr_viol_tol=1e-12, compl_inf_tol=1e-12, dual_inf_tol=1e-10,
             acceptable_iter=0, max_iter=500, bound_relax_factor=0.0)


@pytest.fixture(scope="module")
def case():
    return bench.paper_case()


def random_states(rng, n):
    lo = np.array([-5.0, -5.0, -10.0, -15.0, -15.0])
    x = rng.uniform(lo, -lo, size=(n, 5))
    u = rng.uniform(-0.4, 0.4, size=(n, 2))
    return x, u


@pytest.mark.parametrize("params", [P, RobotParams(mass=3.0, inertia=0.09, half_track=0.2, wheel_radius=0.04,
                                                   com_offset=0.0), RobotParams(com_offset=0.3)])
def test_casadi_rhs_equals_wmr_dynamics(params):
    rng = np.random.default_rng(1)
    f = bench.casadi_dynamics(params)
    x, u = random_states(rng, 300)
    ours = np.array(f.map(len(x))(x.T, u.T)).T
    ref = robot.dynamics(x, u, params)
    np.testing.assert_allclose(ours, ref, rtol=1e-12, atol=1e-12)
    c = bench.eq34_constants(params)
    assert c["c1"] == pytest.approx(params.c1, rel=1e-14) and c["c2"] == pytest.approx(params.c2, rel=1e-14)


def test_casadi_rk4_map_and_jacobians_equal_the_nmpc_map():
    rng = np.random.default_rng(2)
    x, u = random_states(rng, 50)
    for substeps in (1, 4):
        f = bench.casadi_rk4(P, 0.05, substeps)
        ours = np.array(f.map(len(x))(x.T, u.T)).T
        np.testing.assert_allclose(ours, robot.step(x, u, 0.05, P, substeps=substeps), rtol=1e-12, atol=1e-12)
    tw = bench.TerminalWeight(P, 0.05, (110, 140, 50, 0.05, 0.05), (2000, 2000))
    m = RK4Map(P, 0.05)
    for k in range(5):
        a, b = (np.array(v) for v in tw._lin(x[k], u[k]))
        _, a_ref, b_ref = m.linearise(x[k], u[k])
        np.testing.assert_allclose(a, a_ref, rtol=1e-11, atol=1e-11)
        np.testing.assert_allclose(b, b_ref, rtol=1e-11, atol=1e-11)


def test_ipopt_and_converged_nmpc_solve_the_same_ocp(case):
    """Along the paper's start-up transient (torque and wheel-speed limits active), every
    OCP of our NMPC run to convergence is solved again by IPOPT to tight tolerance from
    the same x0, reference, previous torque and terminal weight."""
    tuning = replace(case.tuning, sqp_converge=True)
    ctrl = NonlinearMPC(case.params, case.ts, tuning, formation_cost=False, delay_steps=case.delay_steps,
                        horizon=case.horizon)
    ipo = bench.IpoptNMPC(case.params, case.ts, case.tuning, delay_steps=case.delay_steps,
                          horizon=case.horizon, ipopt=TIGHT, warm_start=False)
    own_pf = bench.TerminalWeight(case.params, case.ts, case.tuning.q, case.tuning.r)
    n, d = case.horizon, case.delay_steps
    x, applied = case.x_init.copy(), np.zeros(2)
    active_u = active_w = 0
    for k in range(12):
        t = k * case.ts
        ref = case.reference(t)
        u_prev = np.array(ctrl.u_prev, float)
        out = ctrl.compute(bench.inputs_for(t, x, ref))
        assert out.status in (0, 1), out.extra
        pf = np.array(ctrl.terminal_weight)
        # the same x0 (delay prediction) and the same terminal weight (DARE and its cache rule)
        ipo.u_prev = u_prev
        x0 = ipo._x0(x)
        np.testing.assert_allclose(x0, out.extra["x0"], rtol=0, atol=1e-12)
        np.testing.assert_allclose(own_pf(ref[d + n]), pf, rtol=1e-9, atol=1e-9 * np.max(np.abs(pf)))
        xr = ref[d + 1:d + n + 1, :5]
        sol, _ = ipo.ocp.solve(x0, xr, u_prev, pf)
        assert sol.success, sol.status
        u_ours, x_ours = out.extra["ubar"], out.extra["xbar"]
        np.testing.assert_allclose(u_ours, sol.u, rtol=0, atol=1e-6)
        j_ours = ipo.ocp.cost(u_ours, x_ours, x0, xr, u_prev, pf)
        assert abs(j_ours - sol.cost) <= 1e-7 * sol.cost
        active_u += int(np.any(np.abs(sol.u) >= case.params.max_torque - 1e-7))
        active_w += int(np.any(np.abs(sol.x[:, 3:5]) >= case.params.max_wheel_speed - 1e-7))
        u, applied = (applied, out.tau) if d else (out.tau, out.tau)
        x = robot.step(x, u, case.ts, case.params)
    assert active_u >= 1 and active_w >= 3  # the limits matter in these problems


def test_heading_branch_does_not_change_the_command(case):
    """The reference heading shifted by a full turn gives the same IPOPT command."""
    outs = []
    for turn in (0.0, 2.0 * np.pi, -4.0 * np.pi):
        ipo = bench.IpoptNMPC(case.params, case.ts, case.tuning, delay_steps=1, horizon=case.horizon)
        ref = case.reference(20.0).copy()
        state = ref[0, :5] + np.array([0.05, -0.03, 0.1, 0.5, -0.5])
        ref[:, 2] += turn
        outs.append(ipo.compute(bench.inputs_for(20.0, state, ref)).tau)
    np.testing.assert_allclose(outs[1], outs[0], atol=1e-9)
    np.testing.assert_allclose(outs[2], outs[0], atol=1e-9)


def test_short_closed_loop_costs_agree(case):
    res = bench.compare_nmpc_ipopt(60)
    assert res["steps"] == 60 and res["ipopt_failures"] == 0 and res["ours_fallbacks"] == 0
    assert abs(res["cost_rel_diff"]) < 0.01  # real-time iteration within 1 % of IPOPT
    assert abs(res["converged_cost_rel_diff"]) < 1e-6  # the converged SQP is the same controller
    for key in ("ours_median_ms", "ours_p95_ms", "ipopt_median_ms", "ipopt_p95_ms", "speedup", "ours_cost",
                "ipopt_cost"):
        assert np.isfinite(res[key]) and res[key] > 0, key
    assert res["speedup"] == pytest.approx(res["ipopt_median_ms"] / res["ours_median_ms"])


def test_closed_loop_cost_is_the_stage_cost_on_the_trajectory():
    q, r = (1.0, 2.0, 3.0, 4.0, 5.0), (10.0, 20.0)
    states = np.zeros((3, 5))
    states[1] = (0.1, 0, 0, 0, 0)
    states[2] = (0, 0, 2 * np.pi + 0.2, 0, 0)  # heading error wrapped to 0.2
    refs = np.zeros((3, 7))
    applied = np.array([[0.1, 0.0], [0.1, -0.2]])
    want = 1.0 * 0.01 + 3.0 * 0.04 + 10.0 * 0.01 + 20.0 * 0.04
    assert bench.closed_loop_cost(states, refs, applied, q, r) == pytest.approx(want, rel=1e-12)


def test_missing_casadi_is_explained(monkeypatch):
    import builtins

    real_import = builtins.__import__

    def fake(name, *args, **kwargs):
        if name == "casadi":
            raise ImportError("no casadi")
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", fake)
    with pytest.raises(ImportError, match=r"pip install '\.\[bench\]'"):
        bench.casadi_dynamics(P)
