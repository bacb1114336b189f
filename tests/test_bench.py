"""``formation bench``: the trivial HoldTorque controller, the closed-loop cost, the master
overhead decomposition and the command itself (keys and consistency, never speed)."""
import json

import numpy as np
import pytest

from controllers.hold import HoldTorque
from controllers.interface import PREVIEW, Status
from orchestrator import cli
from orchestrator.bench import bench
from orchestrator.cosim.master import Master
from orchestrator.results.metrics import RunTable
from orchestrator.cosim.recorder import MemoryRecorder
from orchestrator.scenario import load_scenario
from tests.controller_cases import TS, circle_reference, controller_inputs
from wmr import robot
from wmr.params import RobotParams

P = RobotParams()
pytestmark = pytest.mark.integration


def test_hold_applies_its_torque_clipped_and_publishes_its_current_error():
    ref_fn = lambda t: circle_reference(t, 0.3, 2.0)  # noqa: E731
    x = ref_fn(np.array([0.0]))[0, :5] + np.array([0.1, -0.2, 0.05, 0.0, 0.0])
    out = HoldTorque(P, TS, (0.1, -0.05)).compute(controller_inputs(0.0, x, ref_fn))
    np.testing.assert_array_equal(out.tau, [0.1, -0.05])
    assert out.status == Status.OK and out.plan.shape == (PREVIEW, 5)
    np.testing.assert_allclose(out.plan, np.tile([0.1, -0.2, 0.05, 0.0, 0.0], (PREVIEW, 1)), atol=1e-12)
    big = HoldTorque(P, TS, (1.0, -3.0)).compute(controller_inputs(0.0, x, ref_fn))
    np.testing.assert_array_equal(big.tau, [P.max_torque, -P.max_torque])
    assert big.status == Status.SATURATED and big.saturated
    with pytest.raises(ValueError, match="tau"):
        HoldTorque(P, TS, (np.nan, 0.0))


def test_hold_system_integrates_the_plant_open_loop(built_fmus):
    """The paper system with HoldTorque controllers at (0.1, 0.05) N.m: every robot's
    trajectory through FMUs and the master equals eq. 34 integrated directly (the first
    step runs with the robots' initial zero torque under Jacobi)."""
    s = load_scenario("paper").with_overrides(stop_time=1.0)
    system = bench.hold_system(s, built_fmus)
    comps = tuple(type(c)(c.name, c.fmu, {**c.parameters, "hold_tauR": 0.1, "hold_tauL": 0.05})
                  if c.name.endswith("_controller") else c for c in system.components)
    record = [(r.name, v) for r in s.robots for v in ("x", "y", "phi", "wR", "wL")]
    master = Master(comps, system.connections, s.simulation.step_size, 1.0, record=record)
    rec = MemoryRecorder()
    master.run(rec)
    table = RunTable.from_recorder(rec)
    for r in s.robots:
        got = np.stack([table.column(f"{r.name}.{v}") for v in ("x", "y", "phi", "wR", "wL")], axis=1)
        x = np.array([*r.initial_pose, 0.0, 0.0])
        expected = [x]
        for k in range(len(got) - 1):
            tau = np.zeros(2) if k == 0 else np.array([0.1, 0.05])
            if r.name == "robot1":  # the paper's disturbance starts at 10 s: not in this second
                assert k * s.simulation.step_size < 10.0
            x = robot.step(x, tau, s.simulation.step_size, s.robot)
            expected.append(x)
        np.testing.assert_allclose(got, np.array(expected), atol=1e-9)
        assert got[-1, 3] > got[-1, 4] > 0.0  # more torque on the right wheel: turning left


def test_closed_loop_cost_sums_the_stage_cost_of_the_recorded_run():
    """Two robots, three samples, hand-computed: e'Qe over x_1..x_K plus du'R du over the
    applied torques (Jacobi: the torque recorded at t_k acts over [t_k, t_k+1])."""
    s = load_scenario("paper")
    q, r = np.array(s.controller.q), np.array(s.controller.r)
    cols, data = [], []
    rng = np.random.default_rng(3)
    states, refs, taus = {}, {}, {}
    for i, rb in enumerate(s.robots, start=1):
        states[i] = rng.normal(size=(3, 5))
        refs[i] = rng.normal(size=(3, 5))
        taus[i] = rng.normal(size=(3, 2)) * 0.1
        for j, v in enumerate(("x", "y", "phi", "wR", "wL")):
            cols += [f"{rb.name}.{v}", f"planner.r{i}_ref_{v}[1]"]
            data += [states[i][:, j], refs[i][:, j]]
        for j, v in enumerate(("tauR", "tauL")):
            cols.append(f"{rb.name}_controller.{v}")
            data.append(taus[i][:, j])
    table = RunTable(np.array([0.0, 0.05, 0.1]), list(cols), np.stack(data, axis=1))
    expected = 0.0
    for i in states:
        e = states[i][1:] - refs[i][1:]
        e[:, 2] = (e[:, 2] + np.pi) % (2 * np.pi) - np.pi
        applied = taus[i][:2]
        du = np.diff(np.vstack([np.zeros(2), applied]), axis=0)
        expected += np.sum(q * e ** 2) + np.sum(r * du ** 2)
    assert bench.closed_loop_cost(table, s) == pytest.approx(expected, rel=1e-12)


def test_scaling_scenarios_put_every_robot_on_its_slot():
    for n in bench.SCALING_ROBOTS:
        s = bench.scaling_scenario(n)
        assert len(s.robots) == n and not s.obstacles and s.controller.kind == "nmpc"
        offsets = np.array([r.offset for r in s.robots])
        np.testing.assert_allclose(np.hypot(offsets[:, 0], offsets[:, 1]), bench.SCALING_RADIUS, atol=1e-6)
        x0, y0, phi0 = s.planner.start
        for r in s.robots:
            ox, oy = r.offset
            np.testing.assert_allclose(r.initial_pose[:2], [x0 + np.cos(phi0) * ox - np.sin(phi0) * oy,
                                                            y0 + np.sin(phi0) * ox + np.cos(phi0) * oy], atol=1e-6)


@pytest.mark.slow
def test_bench_command_writes_every_key(fmu_dir, tmp_path, capsys):
    """A short bench (1 s simulated, 20 IPOPT samples): every key the issue asks for, and
    the numbers consistent with each other."""
    pytest.importorskip("casadi")
    pytest.importorskip("libcosimpy")
    out = tmp_path / "bench.json"
    assert cli.main(["bench", "--quiet", "--fmu-dir", str(fmu_dir), "--stop-time", "1",
                     "--ipopt-steps", "20", "--out", str(out)]) == 0
    r = json.loads(out.read_text())
    for kind in bench.KINDS:
        c = r["controllers"][kind]
        assert 0 < c["median_ms"] <= c["p95_ms"] and np.isfinite(c["closed_loop_cost"]) and c["closed_loop_cost"] > 0
        e = r["end_to_end"][kind]
        assert 0 < e["real_time_factor"] <= e["loop_real_time_factor"]
    v = r["nmpc_vs_ipopt"]
    assert v["speedup"] == pytest.approx(v["ipopt_median_ms"] / v["ours_median_ms"])
    assert abs(v["cost_rel_diff"]) < 0.05 and v["steps"] == 20
    m = r["master"]
    assert m["speedup_vs_libcosim"] == pytest.approx(m["libcosim_us_per_fmu_step"] / m["us_per_fmu_step"])
    assert 0 < m["us_per_fmu_step"] < m["ours_total_us_per_fmu_step"]
    assert m["ours_total_us_per_fmu_step"] == pytest.approx(
        m["us_per_fmu_step"] + m["do_step_us_per_fmu_step"] + m["transfer_us_per_fmu_step"])
    for n in bench.SCALING_ROBOTS:
        assert r["scaling"][str(n)]["real_time_factor"] > 0
    printed = capsys.readouterr().out
    assert "| master overhead per FMU and step [us] |" in printed and str(out) in printed


def test_bench_refuses_unknown_sections(capsys):
    assert cli.main(["bench", "--skip", "controllers,plots"]) == 2
    err = capsys.readouterr().err
    assert "unknown section" in err and "plots" in err and len(err.strip().splitlines()) == 1
