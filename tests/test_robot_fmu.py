"""Robot FMU: the slave class directly, then built FMUs run through fmpy."""
import os
import subprocess
import sys
import textwrap
import zipfile
from contextlib import contextmanager
from ctypes import byref

import numpy as np
import pytest
from fmpy import calloc, extract, free, read_model_description
from fmpy.fmi1 import FMICallException
from fmpy.fmi2 import (FMU2Slave, fmi2CallbackAllocateMemoryTYPE, fmi2CallbackFreeMemoryTYPE,
                       fmi2CallbackFunctions, fmi2CallbackLoggerTYPE)
from fmpy.logging import addLoggerProxy
from fmpy.validation import validate_fmu
from scipy.integrate import solve_ivp

from fmus import bundle
from fmus.base import SOURCE_HASH_FILE
from fmus.build import FMU_SCRIPTS, build_fmus, fmu_source_hash, is_stale, source_hash
from fmus.robot_fmu import Robot
from wmr import robot as dyn
from wmr.params import RobotParams

H = 0.05  #: communication step [s]
STATE = ["x", "y", "phi", "wR", "wL"]
X0 = {"x0": 0.3, "y0": -1.2, "phi0": 0.7, "wR0": 2.0, "wL0": -1.0}


def _torques(n_steps):
    """Piecewise-constant (tauR, tauL, dist_tauR, dist_tauL) per step [N.m]."""
    rng = np.random.default_rng(3)
    u = np.zeros((n_steps, 4))
    u[:, :2] = rng.uniform(-0.25, 0.25, (n_steps, 2))
    u[n_steps // 2:, 2:] = (0.05, -0.03)
    return u


def _reference(n_steps, u):
    """Tight DOP853 solution of eq. 34 at every communication point, shape (n+1, 5)."""
    p = RobotParams()
    xs = [np.array([X0[f"{s}0"] for s in STATE])]
    for k in range(n_steps):
        tau = u[k, :2] + u[k, 2:]
        sol = solve_ivp(lambda t, x: dyn.dynamics(x, tau, p), (k * H, (k + 1) * H), xs[-1],
                        method="DOP853", rtol=1e-12, atol=1e-12)
        xs.append(sol.y[:, -1])
    return np.array(xs)


# Direct (no build) -----------------------------------------------------------

def _slave(**values):
    slave = Robot(instance_name="r", resources=".")
    names = {v.name: vr for vr, v in slave.vars.items()}
    reals = {k: v for k, v in values.items() if k != "noise_seed"}
    slave.set_real([names[k] for k in reals], list(reals.values()))
    if "noise_seed" in values:
        slave.set_integer([names["noise_seed"]], [values["noise_seed"]])
    slave.exit_initialization_mode()
    return slave, names


def _get(slave, names, keys):
    return np.array(slave.get_real([names[k] for k in keys]))


def test_direct_step_is_wmr_step_with_disturbance_added():
    slave, names = _slave(**X0, tauR=0.1, tauL=-0.05, dist_tauR=0.02, dist_tauL=0.01)
    assert slave.do_step(0.0, H)
    x0 = np.array([X0[f"{s}0"] for s in STATE])
    expected = dyn.step(x0, np.array([0.12, -0.04]), H, RobotParams())
    np.testing.assert_array_equal(_get(slave, names, STATE), expected)
    v, omega = dyn.body_velocity(expected, RobotParams())
    np.testing.assert_array_equal(_get(slave, names, ["v", "omega"]), [v, omega])


def test_initial_outputs_written_at_setup():
    slave, names = _slave(**X0)
    np.testing.assert_array_equal(_get(slave, names, STATE), list(X0.values()))


def test_noise_free_measurement_is_bit_exact():
    slave, names = _slave(**X0, tauR=0.2)
    for k in range(3):
        np.testing.assert_array_equal(_get(slave, names, [f"{s}_meas" for s in STATE]),
                                      _get(slave, names, STATE))
        slave.do_step(k * H, H)


def test_noise_is_seeded_and_drawn_once_per_point():
    noise = dict(position_std=0.01, heading_std=0.02, wheel_speed_std=0.0, noise_seed=7)
    meas_names = [f"{s}_meas" for s in STATE]
    runs = []
    for _ in range(2):
        slave, names = _slave(**X0, **noise)
        samples = [_get(slave, names, meas_names) - _get(slave, names, STATE)]
        slave.do_step(0.0, H)
        samples.append(_get(slave, names, meas_names) - _get(slave, names, STATE))
        runs.append(np.array(samples))
    np.testing.assert_array_equal(runs[0], runs[1])
    first, second = runs[0]
    assert np.all(first[:3] != 0) and np.all(first[3:] == 0)
    assert not np.array_equal(first, second)
    # the same point read twice gives the same measurement
    np.testing.assert_array_equal(_get(slave, names, meas_names), _get(slave, names, meas_names))


def test_negative_noise_std_fails_setup():
    slave, _ = _slave(heading_std=-1.0)  # logged, not raised (pythonfmu: raising is fmi2Fatal)
    assert "setup failed" in slave.log_queue[-1].msg
    assert "standard deviations" in slave.log_queue[-1].msg
    assert slave.do_step(0.0, H) is False


# Built FMUs ------------------------------------------------------------------

def _callbacks(messages):
    """fmi2 callbacks whose logger appends (status, message) to ``messages``."""
    callbacks = fmi2CallbackFunctions()
    callbacks.logger = fmi2CallbackLoggerTYPE(
        lambda env, name, status, category, msg: messages.append((status, msg.decode())))
    callbacks.allocateMemory = fmi2CallbackAllocateMemoryTYPE(calloc)
    callbacks.freeMemory = fmi2CallbackFreeMemoryTYPE(free)
    addLoggerProxy(byref(callbacks))
    return callbacks


@contextmanager
def _initialised(fmu_path, unzip_dir, **start):
    """An initialised FMU2Slave with Real start values ``start``; freed on exit.

    Yields (fmu, name -> value reference, logged messages).
    """
    md = read_model_description(fmu_path)
    vr = {v.name: v.valueReference for v in md.modelVariables}
    messages = []
    fmu = FMU2Slave(guid=md.guid, unzipDirectory=extract(fmu_path, unzipdir=unzip_dir),
                    modelIdentifier=md.coSimulation.modelIdentifier, instanceName="robot1")
    fmu.instantiate(callbacks=_callbacks(messages), loggingOn=True)
    try:
        fmu.setupExperiment(startTime=0.0)
        fmu.enterInitializationMode()
        fmu.setReal([vr[k] for k in start], list(start.values()))
        fmu.exitInitializationMode()
        yield fmu, vr, messages
        fmu.terminate()
    finally:
        fmu.freeInstance()


@pytest.mark.integration
def test_every_script_is_built(built_fmus):
    assert set(built_fmus) == set(FMU_SCRIPTS) >= {"Robot"}


@pytest.mark.slow
@pytest.mark.integration
def test_built_fmus_validate(built_fmus):
    for name, path in built_fmus.items():
        assert validate_fmu(str(path)) == [], name


@pytest.mark.integration
def test_fmu_contents(built_fmus):
    with zipfile.ZipFile(built_fmus["Robot"]) as zf:
        files = zf.namelist()
        stored = zf.read(f"resources/{SOURCE_HASH_FILE}").decode().strip()
    # bytecode only as the checked hash-based pyc of each of its sources (tests/test_bytecode.py)
    cached = {f for f in files if "__pycache__" in f or f.endswith(".pyc")}
    assert cached == {bundle.pyc_path(f) for f in files if f.startswith("resources/") and f.endswith(".py")}
    package = f"resources/formation_Robot_{stored[:12]}/"
    bundled = {f[len(package):] for f in files if f.startswith(package) and f not in cached}
    # exactly the Robot script's import closure (no controllers, no builder)
    assert bundled == {"__init__.py", "fmus/__init__.py", "fmus/base.py", "fmus/host.py", "fmus/robot_fmu.py",
                       "wmr/__init__.py", "wmr/params.py", "wmr/config.py", "wmr/robot.py", "wmr/codegen.py"}
    assert not [f for f in files if f.startswith(("resources/wmr/", "resources/fmus/", "resources/controllers/"))]
    assert f"resources/formation_Robot_{stored[:12]}_entry.py" in files
    assert {"resources/requirements.txt", "documentation/index.html"} <= set(files)
    assert read_model_description(built_fmus["Robot"]).version == stored


@pytest.mark.integration
def test_robot_fmu_matches_tight_reference(built_fmus, tmp_path):
    n_steps = 60
    u = _torques(n_steps)
    inputs = ["tauR", "tauL", "dist_tauR", "dist_tauL"]
    states = []
    with _initialised(built_fmus["Robot"], tmp_path, **X0) as (fmu, vr, _):
        out = [vr[s] for s in STATE]
        states.append(fmu.getReal(out))
        for k in range(n_steps):
            fmu.setReal([vr[n] for n in inputs], list(u[k]))
            fmu.doStep(k * H, H)
            states.append(fmu.getReal(out))
        meas = fmu.getReal([vr[f"{s}_meas"] for s in STATE])
    error = np.abs(np.array(states) - _reference(n_steps, u)).max()
    assert error < 1e-8
    assert meas == states[-1]


@pytest.mark.integration
def test_negative_step_is_discarded_and_logged(built_fmus, tmp_path):
    with _initialised(built_fmus["Robot"], tmp_path) as (fmu, vr, messages):
        with pytest.raises(FMICallException) as info:
            fmu.doStep(0.0, -H)
        assert info.value.status == 2  # fmi2Discard
        assert any(status == 3 and "h=-0.05" in msg for status, msg in messages)
        fmu.doStep(0.0, H)  # the instance survives a discarded step


@pytest.mark.integration
def test_fmu_runs_from_its_own_bundled_sources(built_fmus, tmp_path):
    """Outside the repository, the FMU imports wmr and fmus from its resources."""
    script = textwrap.dedent(f"""
        import sys
        from fmpy import simulate_fmu
        result = simulate_fmu({str(built_fmus["Robot"])!r}, stop_time=0.5,
                              start_values={{"tauR": 0.1, "tauL": 0.05}})
        assert result["x"][-1] != 0.0
        assert not {{"wmr", "fmus", "controllers"}} & set(sys.modules)  # its own copy, under its own name
        own = [m for name, m in sys.modules.items() if name.startswith("formation_Robot_")]
        assert own and all("resources" in m.__file__ for m in own), own
        print("ok")
    """)
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    done = subprocess.run([sys.executable, "-c", script], cwd=tmp_path, env=env,
                          capture_output=True, text=True, timeout=120)
    assert done.stdout.strip() == "ok", done.stderr


@pytest.mark.integration
def test_non_finite_start_value_through_fmi_is_refused_and_logged(built_fmus, tmp_path):
    """The NaN is refused (logged, not stored; pythonfmu would make a raise fmi2Fatal), the
    initialisation fails and the first fmi2DoStep is discarded: fmpy stops the run there."""
    from fmpy import simulate_fmu
    messages = []
    result = simulate_fmu(str(built_fmus["Robot"]), stop_time=0.5, debug_logging=True,
                          start_values={"tauR": float("nan")},
                          logger=lambda env, name, status, cat, msg: messages.append((status, msg.decode())))
    assert len(result) == 2 and result["time"][-1] == 0.0  # discarded at the first step
    assert np.all(np.isfinite(result["x"]))
    assert all(status == 3 for status, _ in messages)  # fmi2Error
    assert "fmi2SetReal in instantiated mode: refused non-finite value(s) tauR=nan" in messages[0][1]
    assert "initialisation refused" in messages[1][1]
    assert "fmi2DoStep on an unusable instance" in messages[-1][1]


@pytest.mark.slow
@pytest.mark.integration
def test_staleness_and_incremental_builds(tmp_path):
    messages = []
    path = build_fmus(tmp_path, ["Robot"], progress=messages.append)["Robot"]
    assert not is_stale(path)
    assert fmu_source_hash(path) == source_hash()
    mtime = path.stat().st_mtime_ns
    build_fmus(tmp_path, ["Robot"], progress=messages.append)
    assert path.stat().st_mtime_ns == mtime
    # (the generated step's notice after the first: generated C, or why the float path runs)
    assert messages[0] == "building Robot.fmu" and messages[1].startswith("Robot.fmu: ")
    assert messages[2:] == ["Robot.fmu is up to date"]

    other = tmp_path / "other" / "Robot.fmu"
    other.parent.mkdir()
    with zipfile.ZipFile(path) as src, zipfile.ZipFile(other, "w") as dst:
        for item in src.infolist():
            data = src.read(item)
            if item.filename == f"resources/{SOURCE_HASH_FILE}":
                data = b"0" * 64 + b"\n"
            dst.writestr(item, data)
    assert is_stale(other)
    assert is_stale(tmp_path / "missing.fmu")
    assert build_fmus(other.parent, ["Robot"])["Robot"] == other
    assert not is_stale(other)

    messages.clear()
    build_fmus(tmp_path, ["Robot"], force=True, progress=messages.append)
    assert messages[0] == "building Robot.fmu"


def test_unknown_fmu_name_is_rejected(tmp_path):
    with pytest.raises(ValueError, match="unknown FMU"):
        build_fmus(tmp_path, ["NoSuchFmu"])
