"""The Estimator FMU and the block diagram with and without it.

Tiers: the slave class directly (it is the filter of controllers/estimation.py, bit for
bit); the built FMU through fmpy (validates, round-trips its state exactly, refuses another
step size); the diagram (an estimator per robot between its measurement and its controller,
none by default; the controller and robot FMUs are the same files either way); closed-loop
runs (noise-free: the estimate is the true state; noisy: the tightened controllers keep the
true wheel speeds within their limit over a noise-seed sweep).
"""
import dataclasses
import json

import numpy as np
import pytest
from fmpy.validation import validate_fmu

from controllers import registry
from controllers.estimation import EKFSettings, ExtendedKalmanFilter
from controllers.interface import STATE_SIGNALS, std_port
from fmi_driver import DISCARD, OK, Instance, SystemDriver
from fmus.estimator_fmu import Estimator
from orchestrator.cosim.system import build_system, controller_name, estimator_name
from orchestrator.pipeline import run_scenario
from orchestrator.scenario import EstimatorConfig, load_scenario
from wmr import robot
from wmr.params import RobotParams

H = 0.05
X0 = (0.3, -1.2, 0.7, 0.0, 0.0)
STD_NAMES = [std_port(s) for s in STATE_SIGNALS]


def _inputs(k: int, x: np.ndarray, rng) -> tuple[np.ndarray, np.ndarray]:
    """A measurement of ``x`` and torques at sample ``k``."""
    u = np.array([0.1 * np.cos(0.2 * k), 0.08 * np.sin(0.15 * k)])
    return x + rng.normal(0.0, [0.01, 0.01, 0.01, 0.1, 0.1]), u


def _drive(step, n: int, seed: int = 4):
    """Run ``step(y, u) -> (estimate, std)`` n samples along a plant trajectory; the outputs."""
    rng = np.random.default_rng(seed)
    x, out = np.array(X0), []
    for k in range(n):
        y, u = _inputs(k, x, rng)
        out.append(np.concatenate(step(y, u)))
        x = robot.step(x, u, H, RobotParams())
    return np.array(out)


# --------------------------------------------------------------------------- the slave class
def _slave(**values) -> tuple[Estimator, dict]:
    slave = Estimator(instance_name="e", resources=".")
    names = {v.name: vr for vr, v in slave.vars.items()}
    start = {f"{s}0": v for s, v in zip(STATE_SIGNALS, X0)}
    reals = {**start, **values}
    slave.set_real([names[k] for k in reals], list(reals.values()))
    slave.exit_initialization_mode()
    return slave, names


def test_slave_is_the_filter_bit_for_bit():
    slave, names = _slave(torque_std=0.01)
    meas = [names[f"{s}_meas"] for s in STATE_SIGNALS]
    outs = [names[s] for s in STATE_SIGNALS] + [names[n] for n in STD_NAMES]

    def slave_step(y, u):
        slave.set_real(meas + [names["tauR"], names["tauL"]], list(y) + list(u))
        assert slave.do_step(0.0, H)
        values = np.array(slave.get_real(outs))
        return values[:5], values[5:]

    f = ExtendedKalmanFilter(RobotParams(), H, EKFSettings(torque_std=0.01), X0)
    np.testing.assert_array_equal(_drive(slave_step, 30), _drive(f.step, 30))


def test_slave_starts_from_its_prior():
    slave, names = _slave(position_std=0.02)
    np.testing.assert_array_equal(slave.get_real([names[s] for s in STATE_SIGNALS]), X0)
    np.testing.assert_allclose(slave.get_real([names[n] for n in STD_NAMES]), [0.02, 0.02, 0.01, 0.1, 0.1])
    assert slave.get_real([names["nis"]]) == [0.0]


def test_every_variable_has_a_unit_and_the_filter_settings_are_parameters():
    slave, _ = _slave()
    root = slave.to_xml()
    reals = [v for v in root.find("ModelVariables") if v.find("Real") is not None]
    assert all(v.find("Real").get("unit") for v in reals)
    parameters = {v.get("name") for v in root.find("ModelVariables") if v.get("causality") == "parameter"}
    assert {f.name for f in dataclasses.fields(EKFSettings)} | {"step_size", "delay_steps", "x0"} <= parameters


# --------------------------------------------------------------------------- the built FMU
@pytest.mark.integration
def test_built_estimator_validates(built_fmus):
    assert validate_fmu(str(built_fmus["Estimator"])) == []


def _fmu_run(inst: Instance, k0: int, k1: int, rng_seed: int = 8) -> list:
    rng = np.random.default_rng(rng_seed + k0)
    rows = []
    names = [f"{s}_meas" for s in STATE_SIGNALS] + ["tauR", "tauL"]
    outputs = list(STATE_SIGNALS) + STD_NAMES + ["nis"]
    for k in range(k0, k1):
        y, u = _inputs(k, np.array(X0), rng)
        inst.fmu.setReal([inst.vr[n] for n in names], list(y) + list(u))
        inst.fmu.doStep(currentCommunicationPoint=k * H, communicationStepSize=H)
        rows.append(inst.reals(outputs))
    return rows


@pytest.mark.integration
def test_built_estimator_round_trips_its_state_exactly(built_fmus, tmp_path):
    fmu = built_fmus["Estimator"]
    parameters = {f"{s}0": v for s, v in zip(STATE_SIGNALS, X0)}
    est = Instance(fmu, tmp_path, "est")
    est.initialise(parameters)
    _fmu_run(est, 0, 12)
    state = est.fmu.getFMUstate()
    blob = est.fmu.serializeFMUstate(state)
    saved = json.loads(blob)
    assert saved["model"] == "Estimator" and saved["hidden"]["filter"]["kind"] == "ExtendedKalmanFilter"
    first = _fmu_run(est, 12, 30)
    est.fmu.setFMUstate(state)
    assert _fmu_run(est, 12, 30) == first
    assert est.fmu.serializeFMUstate(state) == blob
    fresh = Instance(fmu, tmp_path, "fresh")  # only instantiated
    fresh.fmu.setFMUstate(fresh.fmu.deSerializeFMUstate(blob))
    assert _fmu_run(fresh, 12, 30) == first
    other = Instance(fmu, tmp_path, "other")  # set up with other parameters
    other.initialise({"x0": 4.0, "torque_std": 0.2, "delay_steps": 0})
    other.fmu.setFMUstate(other.fmu.deSerializeFMUstate(blob))
    assert _fmu_run(other, 12, 30) == first
    for inst in (est, fresh, other):
        assert inst.errors() == []
        inst.free()


@pytest.mark.integration
def test_built_estimator_refuses_another_step_size(built_fmus, tmp_path):
    est = Instance(built_fmus["Estimator"], tmp_path, "est")
    est.initialise({})
    assert est.call("doStep", 0.0, 2 * H)[0] == DISCARD
    assert any("not this estimator's sampling time" in m for m in est.errors())
    assert est.call("doStep", 0.0, H)[0] == OK
    est.free()


# --------------------------------------------------------------------------- the diagram
def _with_estimator(s, **noise):
    n = dataclasses.replace(s.noise, position_std=0.01, heading_std=0.01, wheel_speed_std=0.1, seed=1)
    return dataclasses.replace(s, noise=dataclasses.replace(n, **noise), estimator=EstimatorConfig(kind="ekf"))


@pytest.mark.integration
def test_without_an_estimator_the_diagram_is_unchanged(built_fmus):
    s = load_scenario("paper")
    plain = build_system(s, built_fmus)
    assert not any(c.name.endswith("_estimator") for c in plain.components)
    assert not any(c.dst_var in STD_NAMES for c in plain.connections)  # the std inputs stay unconnected
    with_est = build_system(_with_estimator(s), built_fmus)
    models = {c.name: c.fmu for c in with_est.components}
    assert all(models[c.name] == c.fmu for c in plain.components)  # the same FMU files
    assert [c.name for c in with_est.components if c.name.endswith("_estimator")] == \
        [estimator_name(r.name) for r in s.robots]


@pytest.mark.integration
def test_estimator_sits_between_each_robot_and_the_controllers(built_fmus):
    s = _with_estimator(load_scenario("paper"))
    system = build_system(s, built_fmus)
    into = {(c.dst, c.dst_var): (c.src, c.src_var) for c in system.connections}
    for r in s.robots:
        est, ctrl = estimator_name(r.name), controller_name(r.name)
        for sig in STATE_SIGNALS:
            assert into[(est, f"{sig}_meas")] == (r.name, f"{sig}_meas")
            assert into[(ctrl, sig)] == (est, sig)
            assert into[(ctrl, std_port(sig))] == (est, std_port(sig))
        assert into[(est, "tauR")] == (ctrl, "tauR") and into[(r.name, "tauR")] == (ctrl, "tauR")
    assert into[(controller_name("robot1"), "nb1_wR")] == (estimator_name("robot2"), "wR")
    assert not any(src == r.name and dst.endswith("_controller") for (dst, _), (src, _) in into.items()
                   for r in s.robots)
    est = next(c for c in system.components if c.name == estimator_name("robot2"))
    assert (est.parameters["x0"], est.parameters["phi0"], est.parameters["wR0"]) == (-0.398, 0.799, 0.0)
    assert system.order[1:4] == tuple(estimator_name(r.name) for r in s.robots)


# --------------------------------------------------------------------------- closed loop
def _max_true_wheel_speed(table, s) -> float:
    return max(float(np.max(np.abs(table.column(f"{r.name}.{w}")))) for r in s.robots for w in ("wR", "wL"))


@pytest.mark.slow
@pytest.mark.integration
def test_noise_free_run_estimates_the_true_state_and_the_disturbance(built_fmus):
    """Exact measurements, the estimator on, the paper's disturbance on robot1 (0.1 / -0.1 N.m,
    10-12 s), which the estimator is not told: away from it (after the first second) the estimate
    is the true state to 1e-4; the estimated disturbance reaches the true one within 5 % in 0.5 s
    and falls back below 0.005 N.m within 0.5 s after it; meanwhile the pose estimate stays within
    2 mm and 0.02 rad (the wheel speeds lag the two torque steps by up to 1 rad/s for a sample)."""
    s = dataclasses.replace(load_scenario("paper"), estimator=EstimatorConfig(kind="ekf"))
    out = run_scenario(s.with_overrides(stop_time=16.0), built_fmus, None, progress=False)
    assert out.completed, out.error
    t = out.table.time
    (dist,) = s.disturbances
    calm = (t > 1.0) & ((t < dist.start) | (t > dist.stop + 2.0))
    for r in s.robots:
        est = estimator_name(r.name)
        err = np.array([out.table.column(f"{est}.{v}") - out.table.column(f"{r.name}.{v}") for v in STATE_SIGNALS])
        assert np.all(np.abs(err[:, calm]) < 1e-4), r.name
        acting = (t >= dist.start) & (t < dist.stop + 2.0)
        assert np.all(np.abs(err[:2, acting]) < 2e-3) and np.all(np.abs(err[2, acting]) < 0.02), r.name
        d = np.array([out.table.column(f"{est}.dist_{tau}") for tau in ("tauR", "tauL")])
        if r.name != dist.robot:
            assert np.all(np.abs(d) < 1e-3), r.name
            continue
        learnt = (t >= dist.start + 0.5) & (t < dist.stop)
        assert np.all(np.abs(d[:, learnt] - np.array(dist.torque)[:, None]) < 0.05 * 0.1)
        assert np.all(np.abs(d[:, t >= dist.stop + 0.5]) < 0.005)


@pytest.mark.slow
@pytest.mark.integration
@pytest.mark.parametrize("kind", registry.kind_names())
def test_tightened_controllers_keep_the_true_wheel_speeds_within_the_limit(built_fmus, kind):
    """Noise 1 cm / 0.01 rad / 0.1 rad/s, the estimator on, five noise seeds: over the start-up
    (the first 4 s, when the wheels reach their limit) no true wheel speed exceeds 12 rad/s and
    no torque 0.25 N.m.  (The 50-seed sweep of the whole run is examples/sweep_estimator.toml.)"""
    base = load_scenario("paper").with_overrides(controller_kind=kind, stop_time=4.0)
    for seed in (11, 12, 13, 14, 15):
        s = _with_estimator(base, seed=seed)
        out = run_scenario(s, built_fmus, None, progress=False)
        assert out.completed, out.error
        assert _max_true_wheel_speed(out.table, s) <= s.robot.max_wheel_speed
        assert out.metrics["limits_respected"] == {"torque": True, "wheel_speed": True}


@pytest.mark.slow
@pytest.mark.integration
@pytest.mark.parametrize("kind", registry.kind_names())
def test_without_an_estimator_the_margin_changes_no_result(built_fmus, kind):
    """The paper scenario (no [estimator]) through the FMUs, 3 s: margin_sigmas 0 and 5 give the
    same trajectories as the default, bit for bit (the controllers' *_std inputs are unconnected,
    0: the wheel-speed limit is the limit itself), so a scenario without an estimator runs as
    before the estimator existed; solve times aside (wall clock)."""
    base = load_scenario("paper").with_overrides(controller_kind=kind, stop_time=3.0)
    tables = []
    for margin in (base.controller.margin_sigmas, 0.0, 5.0):
        s = dataclasses.replace(base, controller=base.controller.with_values(margin_sigmas=margin))
        out = run_scenario(s, built_fmus, None, progress=False)
        assert out.completed, out.error
        tables.append(out.table)
    columns = [c for c in tables[0].columns if not c.endswith(".solve_time")]
    assert any(c.endswith("_controller.tauR") for c in columns)
    for other in tables[1:]:
        assert other.columns == tables[0].columns
        for c in columns:
            np.testing.assert_array_equal(other.column(c), tables[0].column(c), err_msg=c)


@pytest.mark.slow
@pytest.mark.integration
def test_gauss_seidel_stepping_with_estimators(built_fmus):
    """Gauss-Seidel (estimators step before the controllers, delay_steps 0): in the macro step from
    t_k an estimator predicts and corrects with the measurement at t_k, so its output recorded at
    t_k+1 is its estimate of x(t_k), which the controllers use in that step: against the true state
    at t_k, within 5 mm and 0.02 rad after the first second; the run keeps the limits."""
    base = load_scenario("paper")
    s = _with_estimator(dataclasses.replace(base, simulation=dataclasses.replace(base.simulation,
                                                                                 stepping="gauss-seidel")))
    out = run_scenario(s.with_overrides(controller_kind="fl", stop_time=6.0), built_fmus, None, progress=False)
    assert out.completed, out.error
    assert out.metrics["limits_respected"] == {"torque": True, "wheel_speed": True}
    late = out.table.time[:-1] > 1.0
    for r in s.robots:
        est = estimator_name(r.name)
        err = np.array([out.table.column(f"{est}.{v}")[1:] - out.table.column(f"{r.name}.{v}")[:-1]
                        for v in STATE_SIGNALS])
        assert np.all(np.abs(err[:2, late]) < 0.005) and np.all(np.abs(err[2, late]) < 0.02), r.name


@pytest.mark.slow
@pytest.mark.integration
def test_estimator_state_in_the_paper_system(built_fmus, tmp_path):
    """The whole system with estimators (noisy robots, NMPC) saved at 10.5 s and restored:
    every output of every instance, estimators included, is reproduced exactly."""
    system = build_system(_with_estimator(load_scenario("paper").with_overrides(controller_kind="nmpc")),
                          built_fmus)
    sim = SystemDriver(system, tmp_path)
    sim.read()
    sim.run(0, 210, H)
    states = sim.get_states()
    blobs = sim.serialize(states)
    first = sim.run(210, 230, H)
    sim.set_states(states)
    assert sim.run(210, 230, H) == first
    fresh = SystemDriver(system, tmp_path, suffix="_fresh", initialise=False)
    fresh.set_states(fresh.deserialize(blobs))
    assert fresh.run(210, 230, H) == first
    sim.free_states(states)
    assert sim.errors() == {} and fresh.errors() == {}
    sim.free()
    fresh.free()
