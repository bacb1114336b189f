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
