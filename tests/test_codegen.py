"""The plant's generated step (wmr/codegen.py, the Robot FMU's hot path): equal to the float
path of wmr.robot.step to rounding, named by what it is generated from, and optional: the Robot
FMU without it integrates on the float path to the same numbers."""
import zipfile

import numpy as np
import pytest

from fmus.robot_fmu import PLANT_SPEC
from wmr import codegen, robot
from wmr.params import RobotParams

needs_compiler = pytest.mark.skipif(codegen.find_compiler() is None, reason="no C compiler here")


@needs_compiler
def test_generated_step_equals_the_float_rk4_to_rounding():
    """Random states, torques, robots and time steps with the spec's sub-step count: the C step
    and wmr.robot.step agree to 1e-12 (they integrate in other coordinates: rounding only)."""
    plant, why = codegen.load_plant(PLANT_SPEC)
    assert plant is not None, why
    rng = np.random.default_rng(34)
    worst = 0.0
    for _ in range(300):
        p = RobotParams(mass=float(rng.uniform(1, 20)), inertia=float(rng.uniform(0.05, 2)),
                        com_offset=float(rng.uniform(0.01, 0.2)))
        h = float(rng.uniform(0.95, 1.0)) * 0.05  # PLANT_SPEC's sub-step count
        assert robot.substeps_for(h) == PLANT_SPEC.substeps
        x = np.r_[rng.uniform(-5, 5, 2), rng.uniform(-4, 4), rng.uniform(-12, 12, 2)]
        u = rng.uniform(-p.max_torque, p.max_torque, 2)
        got = plant.step(x, u, robot.model_parameters(p) + (h,))
        want = robot.step(x, u, h, p)
        worst = max(worst, float(np.abs(got - want).max()))
    assert worst < 1e-12, worst


@needs_compiler
def test_generated_velocity_is_body_velocity_of_the_new_state_bit_for_bit():
    """The plant's second output, (v, omega), is wmr.robot.body_velocity of its new state: the same
    operations on the same floats, so the same floats (the Robot FMU outputs it as it did the NumPy one)."""
    plant, why = codegen.load_plant(PLANT_SPEC)
    assert plant is not None, why
    rng = np.random.default_rng(35)
    for _ in range(500):
        p = RobotParams(wheel_radius=float(rng.uniform(0.02, 0.2)), half_track=float(rng.uniform(0.05, 0.5)))
        x = np.r_[rng.uniform(-5, 5, 2), rng.uniform(-4, 4), rng.uniform(-12, 12, 2)]
        new = plant.step(x, rng.uniform(-0.25, 0.25, 2), robot.model_parameters(p) + (0.05,))
        v, omega = robot.body_velocity(new, p)
        np.testing.assert_array_equal(plant.call.res["vel"], [v, omega])


@needs_compiler
def test_robot_slave_with_the_library_outputs_the_generated_step_bit_for_bit():
    """The Robot slave on the generated step (its outputs written by the C function into the
    variable buffer): true state, (v, omega) and noisy measurement equal to the library's step on
    the summed torques, body_velocity and the seeded noise; a restored state continues the same."""
    from fmus.robot_fmu import Robot

    lib = codegen.cached_library(PLANT_SPEC)
    slave = Robot(instance_name="r", resources=str(lib.parent))
    names = {v.name: vr for vr, v in slave.vars.items()}

    def vrs(*keys):
        return [names[k] for k in keys]

    start = {"x0": 0.3, "y0": -1.2, "phi0": 0.7, "wR0": 2.0, "wL0": -1.0, "position_std": 0.01,
             "heading_std": 0.02, "wheel_speed_std": 0.1, "dist_start[1]": 0.5, "dist_stop[1]": 1.0,
             "dist_amp_tauR[1]": 0.05, "dist_amp_tauL[1]": -0.02}
    slave.set_real(vrs(*start), list(start.values()))
    slave.set_integer(vrs("noise_seed", "n_disturbances"), [11, 1])
    slave.exit_initialization_mode()
    assert slave._plant is not None, slave.plant_note
    p, plant = RobotParams(), codegen.load_plant(PLANT_SPEC)[0]
    std = np.array([0.01, 0.01, 0.02, 0.1, 0.1])
    rng = np.random.default_rng(11)
    rng.normal(0.0, std)  # the initial measurement's draw
    x = np.array([0.3, -1.2, 0.7, 2.0, -1.0])
    u = np.random.default_rng(5).uniform(-0.25, 0.25, (60, 4))
    for k in range(60):
        t = k * 0.05
        if k == 30:
            states = {"fmu": slave._get_fmu_state(), "x": x.copy(), "rng": rng.bit_generator.state}
        slave.set_real(vrs("tauR", "tauL", "dist_tauR", "dist_tauL"), list(u[k]))
        assert slave.do_step(t, 0.05)
        sched = (0.05, -0.02) if 0.5 <= t + 1e-9 < 1.0 else (0.0, 0.0)
        x = plant.step(x, (u[k, 0] + u[k, 2] + sched[0], u[k, 1] + u[k, 3] + sched[1]), robot.model_parameters(p) + (0.05,))
        want = np.r_[x, robot.body_velocity(x, p), x + rng.normal(0.0, std)]
        got = slave.get_real(vrs("x", "y", "phi", "wR", "wL", "v", "omega", *(f"{s}_meas" for s in ("x", "y", "phi", "wR", "wL"))))
        np.testing.assert_array_equal(got, want)
    final = got
    slave._set_fmu_state(states["fmu"])  # back to t = 1.5 s: the same steps again
    for k in range(30, 60):
        slave.set_real(vrs("tauR", "tauL", "dist_tauR", "dist_tauL"), list(u[k]))
        assert slave.do_step(k * 0.05, 0.05)
    np.testing.assert_array_equal(slave.get_real(vrs("x", "y", "phi", "wR", "wL", "v", "omega", *(f"{s}_meas" for s in ("x", "y", "phi", "wR", "wL")))), final)


def test_the_library_is_named_by_its_sources_and_spec():
    a, b = codegen.PlantSpec(20), codegen.PlantSpec(21)
    assert codegen.library_name(a) != codegen.library_name(b)
    assert codegen.library_name(a).startswith("formation_plant_")
    assert codegen.library_name(a) == codegen.library_name(codegen.PlantSpec(20))


def test_a_missing_library_says_why(tmp_path):
    plant, why = codegen.load_plant(PLANT_SPEC, tmp_path)
    assert plant is None and codegen.library_name(PLANT_SPEC) in why


@needs_compiler
@pytest.mark.integration
def test_robot_fmu_with_and_without_its_generated_step(built_fmus, tmp_path):
    """The built Robot FMU carries the library and steps with it; the same FMU with the library
    removed runs the float path: both equal to 1e-12 over a minute of random torques."""
    from fmpy import simulate_fmu

    src = built_fmus["Robot"]
    name = f"resources/{codegen.library_name(PLANT_SPEC)}"
    with zipfile.ZipFile(src) as zf:
        assert name in zf.namelist()
        stripped = tmp_path / "Robot.fmu"
        with zipfile.ZipFile(stripped, "w") as out:
            for item in zf.infolist():
                if item.filename != name:
                    out.writestr(item, zf.read(item.filename))
    rng = np.random.default_rng(2)
    t = np.arange(0.0, 60.0, 0.05)
    signals = np.zeros(len(t), dtype=[("time", float), ("tauR", float), ("tauL", float)])
    signals["time"], signals["tauR"], signals["tauL"] = t, rng.uniform(-0.3, 0.3, len(t)), rng.uniform(-0.3, 0.3, len(t))
    runs = [simulate_fmu(f, stop_time=60.0, output_interval=0.05, input=signals, output=["x", "y", "phi", "wR", "wL"])
            for f in (src, stripped)]
    for v in ("x", "y", "phi", "wR", "wL"):
        np.testing.assert_allclose(runs[0][v], runs[1][v], rtol=0, atol=1e-12)
    assert np.ptp(runs[0]["x"]) > 0.1  # it moved
