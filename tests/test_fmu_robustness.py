"""Robust FMUs through fmpy: bad values, calls out of order, exceptions, bad FMU states.

pythonfmu 0.7.0 returns fmi2OK for every call except fmi2DoStep (fmi2Discard when
``do_step`` returns False) and makes any escaping Python exception fmi2Fatal
(see fmus/base.py).  So each refusal here is an fmi2Error-level log message
(with ``loggingOn``), nothing stored, and fmi2Discard from the next fmi2DoStep,
which does not advance the instance; the instance stays usable.  The one test
that reaches pythonfmu's fatal path runs in a process of its own.
"""
import json
import math
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
from pythonfmu.builder import FmuBuilder

from fmi_driver import DISCARD, ERROR, OK, Instance
from fmus.build import MODEL_OPTIONS, REPO_ROOT
from orchestrator.scenario import load_scenario
from orchestrator.cosim.system import build_system

pytestmark = pytest.mark.integration

H = 0.05
TESTS = Path(__file__).parent


@pytest.fixture
def robot(built_fmus, tmp_path):
    """An initialised Robot instance (logging on); freed afterwards."""
    inst = Instance(built_fmus["Robot"], tmp_path, "robot1")
    inst.initialise({"x0": 0.5, "tauR": 0.1})
    yield inst
    inst.free()


def _last_error(inst):
    errors = inst.errors()
    assert errors, inst.messages
    return errors[-1]


def _step(inst, t=0.0):
    return inst.call("doStep", t, H)[0]


def _assert_refused_then_discarded(inst, fragment, t=0.0):
    """The refusal was logged at fmi2Error; the next step is discarded (naming it), the one
    after it works."""
    status = [s for s, m in inst.messages if fragment in m]
    assert status and status[-1] == ERROR, inst.messages
    assert _step(inst, t) == DISCARD
    assert "not taken" in _last_error(inst) and fragment in _last_error(inst)
    assert _step(inst, t) == OK


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_input_is_refused_and_never_stored(robot, bad):
    before = robot.reals(["tauR", "x", "y"])
    assert robot.set({"tauR": bad}) == OK
    assert robot.reals(["tauR", "x", "y"]) == before
    _assert_refused_then_discarded(robot, f"refused non-finite value(s) tauR={bad!r}")
    assert all(math.isfinite(v) for v in robot.reals(["x", "y", "phi", "wR", "wL"]))


def test_non_finite_controller_inputs_refuse_the_whole_call(built_fmus, tmp_path):
    ctrl = Instance(built_fmus["LinearMPC"], tmp_path, "ctrl")
    ctrl.initialise({})
    vrs = [ctrl.vr[f"ref_x[{k}]"] for k in range(1, 22)]
    values = [0.1 * k for k in range(21)]
    values[7] = math.inf
    assert ctrl.call("setReal", vrs, values)[0] == OK
    assert ctrl.reals(["ref_x[1]", "ref_x[2]"]) == [0.0, 0.0]  # nothing of the call stored
    _assert_refused_then_discarded(ctrl, "ref_x[8]=inf")
    ctrl.free()


@pytest.mark.parametrize("name, value, what", [
    ("x", 1.0, "x (output, continuous)"),
    ("mass", 2.0, "mass (parameter, fixed)"),
    ("noise_seed", 5, "noise_seed (parameter, fixed)"),
])
def test_setting_an_output_or_a_fixed_parameter_after_initialisation(robot, name, value, what):
    before = robot.call("getInteger" if name == "noise_seed" else "getReal", [robot.vr[name]])[1]
    assert robot.set({name: value}) == OK
    assert robot.call("getInteger" if name == "noise_seed" else "getReal", [robot.vr[name]])[1] == before
    _assert_refused_then_discarded(robot, f"refused to set {what}: not settable in step mode")


def test_setting_a_fixed_boolean_parameter_of_a_controller_after_initialisation(built_fmus, tmp_path):
    ctrl = Instance(built_fmus["NonlinearMPC"], tmp_path, "ctrl")
    ctrl.initialise({"terminal_cost": False})
    assert ctrl.set({"terminal_cost": True}) == OK
    assert ctrl.fmu.getBoolean([ctrl.vr["terminal_cost"]]) == [False]
    _assert_refused_then_discarded(ctrl, "terminal_cost (parameter, fixed)")
    ctrl.free()


def test_wrong_type_and_unknown_value_references(robot):
    assert robot.call("setReal", [robot.vr["noise_seed"]], [1.0])[0] == OK
    _assert_refused_then_discarded(robot, "not Real variable(s): noise_seed")
    x = robot.reals(["x"])[0]
    status, values = robot.call("getReal", [robot.vr["x"], 99999])
    assert status == OK and values[0] == x and math.isnan(values[1])
    _assert_refused_then_discarded(robot, "unknown value reference(s) [99999]")
    status, values = robot.call("getInteger", [robot.vr["x"]])
    assert status == OK and values == [0]
    _assert_refused_then_discarded(robot, "not Integer variable(s): x")


def test_do_step_before_initialisation_and_after_terminate(built_fmus, tmp_path):
    inst = Instance(built_fmus["Robot"], tmp_path, "early")
    assert _step(inst) == DISCARD
    assert "fmi2DoStep called before initialisation ended (instantiated mode)" in _last_error(inst)
    inst.fmu.setupExperiment(startTime=0.0)
    inst.fmu.enterInitializationMode()
    assert _step(inst) == DISCARD
    assert "(initialisation mode)" in _last_error(inst)
    inst.fmu.exitInitializationMode()
    assert _step(inst) == OK
    inst.fmu.terminate()
    assert _step(inst, H) == DISCARD
    assert "after fmi2Terminate" in _last_error(inst)
    inst.fmu.freeInstance()


@pytest.mark.parametrize("h", [61.0, 1e300])
def test_a_step_too_long_for_the_robot_is_discarded(robot, h):
    """RK4 sub-steps of 2.5 ms: a huge step would integrate for ever (1e300 s: 4e302 sub-steps)."""
    before = robot.reals(["x", "y"])
    assert robot.call("doStep", 0.0, h)[0] == DISCARD
    assert f"step size h={h!r} s at t=0.0 s is larger than this FMU takes (60 s)" in _last_error(robot)
    assert robot.reals(["x", "y"]) == before
    assert robot.call("doStep", 0.0, 60.0)[0] == OK  # the largest it takes


def test_initialisation_calls_out_of_order(robot):
    assert robot.call("exitInitializationMode")[0] == OK
    assert "fmi2ExitInitializationMode in step mode: not in initialisation mode" in _last_error(robot)
    assert robot.call("enterInitializationMode")[0] == OK
    assert "fmi2EnterInitializationMode in step mode" in _last_error(robot)
    assert _step(robot) == DISCARD
    assert "fmi2ExitInitializationMode" in _last_error(robot)
    assert "fmi2EnterInitializationMode" in _last_error(robot)
    assert _step(robot) == OK  # ignored calls: the instance goes on in step mode


def test_setup_failure_is_logged_with_its_traceback_and_steps_are_discarded(built_fmus, tmp_path):
    inst = Instance(built_fmus["Robot"], tmp_path, "bad")
    inst.fmu.setupExperiment(startTime=0.0)
    inst.fmu.enterInitializationMode()
    assert inst.set({"heading_std": -1.0}) == OK
    assert inst.call("exitInitializationMode")[0] == OK  # pythonfmu cannot return fmi2Error
    msg = _last_error(inst)
    assert "setup failed" in msg and "Traceback" in msg and "standard deviations" in msg
    for k in range(2):  # stays unusable
        assert _step(inst, k * H) == DISCARD
        assert "fmi2DoStep on an unusable instance: setup failed" in _last_error(inst)
    assert inst.call("getReal", [inst.vr["x"]])[0] == OK
    assert inst.call("reset")[0] == OK  # a new Python instance: usable again
    inst.initialise({"heading_std": 0.01})
    assert _step(inst) == OK
    inst.free()  # terminate and free work (no fatal state)


def test_refused_parameter_during_initialisation_fails_it(built_fmus, tmp_path):
    inst = Instance(built_fmus["Planner"], tmp_path, "planner")
    inst.fmu.setupExperiment(startTime=0.0)
    inst.fmu.enterInitializationMode()
    assert inst.set({"goal_x": math.nan}) == OK
    inst.fmu.exitInitializationMode()
    assert "initialisation refused because of earlier calls" in _last_error(inst)
    assert _step(inst) == DISCARD and "goal_x=nan" in _last_error(inst)
    inst.free()


def test_exception_in_a_step_is_discarded_with_its_traceback(built_fmus, tmp_path):
    faulty = FmuBuilder.build_FMU(TESTS / "fault_fmus" / "faulty_controller_fmu.py", dest=tmp_path / "fmus",
                                  project_files=[REPO_ROOT / "wmr", REPO_ROOT / "controllers", REPO_ROOT / "fmus"],
                                  **MODEL_OPTIONS)
    inst = Instance(Path(faulty), tmp_path, "ctrl")
    inst.initialise({})
    assert _step(inst, 0.0) == OK
    assert _step(inst, 1.0) == DISCARD  # raises from t = 1 s on
    msg = _last_error(inst)
    assert "Traceback" in msg and "RuntimeError: injected controller fault" in msg
    assert inst.call("getFMUstate")[0] == OK  # still usable
    inst.free()


def test_foreign_malformed_and_garbage_states_are_refused(built_fmus, tmp_path, robot):
    system = build_system(load_scenario("paper"), built_fmus)
    spec = next(c for c in system.components if c.name == "planner")
    planner = Instance(spec.fmu, tmp_path, "planner")
    planner.initialise(dict(spec.parameters))
    planner_blob = planner.fmu.serializeFMUstate(planner.fmu.getFMUstate())
    own = json.loads(robot.fmu.serializeFMUstate(robot.fmu.getFMUstate()))
    before = robot.reals(["x", "tauR"])
    tampered = dict(own, source_hash="0" * 64)
    short = dict(own, r=own["r"][:-1])
    cases = [(planner_blob, "the state is one of 'Planner', this FMU is 'Robot'"),
             (b"\x00 not json", "not a serialised FMU state"),
             (b"[1, 2]", "not an object"),
             (json.dumps(tampered).encode(), "built from other sources"),
             (json.dumps(short).encode(), "r must be a list of")]
    for blob, fragment in cases:
        status, state = robot.call("deSerializeFMUstate", blob)
        assert status == OK
        assert robot.call("setFMUstate", state)[0] == OK
        assert robot.reals(["x", "tauR"]) == before  # nothing restored
        _assert_refused_then_discarded(robot, fragment)
        robot.fmu.setFMUstate(robot.fmu.deSerializeFMUstate(json.dumps(own).encode()))
    planner.free()


def test_an_exception_escaping_to_pythonfmu_is_fatal(built_fmus, tmp_path):
    """What the guards avoid: pythonfmu makes any exception fmi2Fatal and loses its text.  The
    instance is then in an undefined state (later calls may crash): a process of its own, left
    without terminating or freeing."""
    fmu = FmuBuilder.build_FMU(TESTS / "fault_fmus" / "raising_robot_fmu.py", dest=tmp_path / "fmus",
                               project_files=[REPO_ROOT / "wmr", REPO_ROOT / "controllers", REPO_ROOT / "fmus"],
                               **MODEL_OPTIONS)
    script = textwrap.dedent(f"""
        import os, sys
        sys.path.insert(0, {str(TESTS)!r})
        from fmi_driver import Instance
        inst = Instance({str(fmu)!r}, {str(tmp_path)!r}, "raising")
        inst.initialise({{}})
        status = inst.call("setReal", [inst.vr["tauR"]], [13.0])[0]
        print(status, [(s, m.splitlines()[0]) for s, m in inst.messages], flush=True)
        os._exit(0)
    """)
    done = subprocess.run([sys.executable, "-c", script], cwd=REPO_ROOT, capture_output=True, text=True,
                          timeout=120, env={**os.environ, "PYTHONPATH": str(REPO_ROOT)})
    status, messages = done.stdout.split(" ", 1)
    assert status == "4", done.stderr  # fmi2Fatal
    assert "(3, 'raising_robot: about to raise from set_real')" in messages
    assert "(4, 'Fatal py exception encountered: [setReal] PyObject_CallMethod')" in messages
    assert "unlucky value" not in messages  # the exception's text is lost
