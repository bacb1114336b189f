"""FMU state through fmpy: fmi2Get/SetFMUstate and fmi2(De)SerializeFMUstate.

For the Robot (noise on), the Planner and each controller inside the paper
scenario's system: run to t1, save the state (and serialise it), run to t2
recording every output, restore, run to t2 again: identical outputs (exact
equality), and again after deserialising into fresh instances that were only
instantiated.  The one output left out is a controller's ``solve_time``
(wall-clock time of the computation).
"""
import dataclasses
import json

import numpy as np
import pytest
from fmpy import read_model_description

from fmi_driver import DISCARD, OK, Instance, SystemDriver
from orchestrator.scenario import load_scenario
from controllers import registry
from orchestrator.cosim.system import build_system

pytestmark = pytest.mark.integration

H = 0.05
ROBOT_PARAMETERS = {"x0": 0.3, "y0": -1.2, "phi0": 0.7, "wR0": 2.0, "wL0": -1.0, "position_std": 0.01,
                    "heading_std": 0.02, "wheel_speed_std": 0.1, "noise_seed": 11, "n_disturbances": 1,
                    "dist_start[1]": 0.2, "dist_stop[1]": 0.6, "dist_amp_tauR[1]": 0.05,
                    "dist_amp_tauL[1]": -0.05}
ROBOT_OUTPUTS = ["x", "y", "phi", "wR", "wL", "v", "omega", "x_meas", "y_meas", "phi_meas", "wR_meas",
                 "wL_meas"]


def _torques(k):
    return [0.1 * np.sin(0.3 * k), 0.08 * np.cos(0.2 * k)]


def _run_robot(inst, k0, k1):
    rows = []
    for k in range(k0, k1):
        inst.fmu.setReal([inst.vr["tauR"], inst.vr["tauL"]], _torques(k))
        inst.fmu.doStep(currentCommunicationPoint=k * H, communicationStepSize=H)
        rows.append(inst.reals(ROBOT_OUTPUTS))
    return rows


def test_every_fmu_declares_state_support(built_fmus):
    for name, path in built_fmus.items():
        cs = read_model_description(str(path)).coSimulation
        assert cs.canGetAndSetFMUstate and cs.canSerializeFMUstate, name


def test_robot_with_noise(built_fmus, tmp_path):
    fmu = built_fmus["Robot"]
    robot = Instance(fmu, tmp_path, "robot")
    robot.initialise(ROBOT_PARAMETERS)
    _run_robot(robot, 0, 7)  # into the disturbance window
    state = robot.fmu.getFMUstate()
    at_t1 = robot.reals(ROBOT_OUTPUTS)
    blob = robot.fmu.serializeFMUstate(state)
    saved = json.loads(blob)
    assert saved["model"] == "Robot" and saved["hidden"]["rng"]["bit_generator"] == "PCG64"
    first = _run_robot(robot, 7, 20)
    noise = np.array(first)[:, 7:] - np.array(first)[:, :5]
    assert np.all(noise[:, :3] != 0.0)  # the noise is on
    for _ in range(2):  # the state object is neither consumed nor changed by a restore
        robot.fmu.setFMUstate(state)
        assert robot.reals(ROBOT_OUTPUTS) == at_t1
        assert _run_robot(robot, 7, 20) == first
    assert robot.fmu.serializeFMUstate(state) == blob
    # a fresh instance, only instantiated
    fresh = Instance(fmu, tmp_path, "fresh")
    fresh.fmu.setFMUstate(fresh.fmu.deSerializeFMUstate(blob))
    assert _run_robot(fresh, 7, 20) == first
    # an instance initialised with other parameters (other seed, start, no disturbance)
    other = Instance(fmu, tmp_path, "other")
    other.initialise({"x0": 5.0, "noise_seed": 99, "position_std": 0.5})
    _run_robot(other, 0, 3)
    other.fmu.setFMUstate(other.fmu.deSerializeFMUstate(blob))
    assert _run_robot(other, 7, 20) == first
    for inst in (robot, fresh, other):
        assert inst.errors() == []
        inst.free()


def test_planner(built_fmus, tmp_path):
    system = build_system(load_scenario("paper"), built_fmus)
    spec = next(c for c in system.components if c.name == "planner")
    planner = Instance(spec.fmu, tmp_path, "planner")
    planner.initialise(dict(spec.parameters))
    names = [v.name for v in planner.md.modelVariables if v.causality == "output"]

    def run(inst, k0, k1):
        rows = []
        for k in range(k0, k1):
            inst.fmu.doStep(currentCommunicationPoint=k * H, communicationStepSize=H)
            rows.append(inst.reals(names))
        return rows

    run(planner, 0, 40)
    state = planner.fmu.getFMUstate()
    at_t1 = planner.reals(names)
    blob = planner.fmu.serializeFMUstate(state)
    first = run(planner, 40, 60)
    planner.fmu.setFMUstate(state)
    assert planner.reals(names) == at_t1  # the outputs are part of the state
    assert run(planner, 40, 60) == first
    fresh = Instance(spec.fmu, tmp_path, "fresh_planner")
    fresh.fmu.setFMUstate(fresh.fmu.deSerializeFMUstate(blob))
    assert run(fresh, 40, 60) == first
    for inst in (planner, fresh):
        assert inst.errors() == []
        inst.free()


def _paper(kind):
    s = load_scenario("paper").with_overrides(controller_kind=kind)
    return dataclasses.replace(s, noise=dataclasses.replace(s.noise, position_std=0.002, heading_std=0.005,
                                                            wheel_speed_std=0.05, seed=3))


@pytest.mark.slow
@pytest.mark.parametrize("kind", registry.kind_names())
def test_controllers_in_the_paper_system(kind, built_fmus, tmp_path):
    """The whole system (planner, three noisy robots, three controllers) is saved at t1 =
    10.5 s, during the disturbance on robot 1, and restored: every output of every instance
    from t1 to t2 = 11.5 s is reproduced exactly."""
    system = build_system(_paper(kind), built_fmus)
    k1, k2 = 210, 230
    sim = SystemDriver(system, tmp_path)
    sim.read()
    sim.run(0, k1, H)
    states = sim.get_states()
    blobs = sim.serialize(states)
    first = sim.run(k1, k2, H)
    ctrl = json.loads(blobs["robot1_controller"])
    assert ctrl["hidden"]["controller"]["kind"] == registry.get(kind).model
    assert ctrl["iv"]["status"] in (0, 1)  # running normally (not a fallback)
    sim.set_states(states)
    assert sim.run(k1, k2, H) == first
    assert sim.serialize(states) == blobs  # the restored states were neither changed nor kept
    # into fresh instances that were only instantiated
    fresh = SystemDriver(system, tmp_path, suffix="_fresh", initialise=False)
    fresh.set_states(fresh.deserialize(blobs))
    assert fresh.run(k1, k2, H) == first
    sim.free_states(states)
    assert sim.errors() == {} and fresh.errors() == {}
    sim.free()
    fresh.free()


def test_restored_state_with_pending_refusal_is_clean(built_fmus, tmp_path):
    """A restore forgets refused calls made since (their discard would otherwise follow)."""
    robot = Instance(built_fmus["Robot"], tmp_path, "robot")
    robot.initialise(ROBOT_PARAMETERS)
    state = robot.fmu.getFMUstate()
    assert robot.set({"tauR": float("nan")}) == OK  # refused, logged
    robot.fmu.setFMUstate(state)
    assert robot.call("doStep", 0.0, H)[0] == OK
    assert robot.set({"tauR": float("inf")}) == OK
    assert robot.call("doStep", H, H)[0] == DISCARD
    robot.free()
