"""FormationSlave exercised directly in Python (no FMU build)."""
import math

import numpy as np
import pytest
from pythonfmu.enums import Fmi2Status

from fmus.base import SOURCE_HASH_FILE, UNITS, FormationSlave
from fmus.robot_fmu import Robot
from wmr.params import RobotParams


class _Demo(FormationSlave):
    """Small slave using every registration helper."""

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self.gain = self.add_real("gain", "parameter", "1/s", "Gain [1/s]", 2.0)
        self.twice = self.add_real("twice", "calculatedParameter", "1/s", "Twice the gain [1/s]")
        self.u = self.add_real_array("u", 3, "input", "m", "Input vector [m]", [1.0, 2.0, 3.0])
        self.y = self.add_real_array("y", 3, "output", "m/s", "gain * u [m/s]")
        self.held = self.add_real("held", "output", "s", "Output with an exact start [s]", 7.0,
                                  initial="exact")
        self.add_integer("count", "output", "Number of steps taken")
        self.add_boolean("enabled", "parameter", "Whether the output is computed", True)
        self.add_string("label", "parameter", "Free-text label", "demo")

    def setup(self):
        self.r[self.twice] = 2.0 * self.r[self.gain]

    def step(self, t, h):
        if self.iv["enabled"]:
            self.r[self.y] = self.r[self.gain] * self.r[self.u]
        self.iv["count"] += 1


@pytest.fixture
def robot():
    return Robot(instance_name="r", resources=".")


def _vr(slave, name):
    return next(vr for vr, v in slave.vars.items() if v.name == name)


def _scalars(xml):
    return list(xml.find("ModelVariables"))


def test_unit_definitions_follow_cosimulation(robot):
    xml = robot.to_xml()
    tags = [child.tag for child in xml]
    assert tags.index("UnitDefinitions") == tags.index("CoSimulation") + 1
    assert tags.index("UnitDefinitions") < tags.index("LogCategories")
    defined = {unit.get("name") for unit in xml.find("UnitDefinitions")}
    used = {sv.find("Real").get("unit") for sv in _scalars(xml) if sv.find("Real") is not None}
    assert defined == used <= UNITS.keys()


def test_base_unit_exponents(robot):
    definitions = robot.to_xml().find("UnitDefinitions")
    units = {u.get("name"): u.find("BaseUnit").attrib for u in definitions}
    assert units["N.m"] == {"kg": "1", "m": "2", "s": "-2"}
    assert units["rad/s"] == {"rad": "1", "s": "-1"}


@pytest.mark.parametrize("slave_type", [Robot, _Demo])
def test_every_real_has_a_unit_and_every_variable_a_description(slave_type):
    xml = slave_type(instance_name="s", resources=".").to_xml()
    for sv in _scalars(xml):
        assert sv.get("description"), sv.get("name")
        real = sv.find("Real")
        if real is not None:
            assert real.get("unit") in UNITS, sv.get("name")


@pytest.mark.parametrize("slave_type", [Robot, _Demo])
def test_initial_unknowns_are_the_non_exact_outputs_in_index_order(slave_type):
    xml = slave_type(instance_name="s", resources=".").to_xml()
    expected = [str(i + 1) for i, sv in enumerate(_scalars(xml))
                if sv.get("causality") == "calculatedParameter"
                or (sv.get("causality") == "output" and sv.get("initial") != "exact")]
    structure = xml.find("ModelStructure")
    assert [child.tag for child in structure] == ["Outputs", "InitialUnknowns"]
    assert [u.get("index") for u in structure.find("InitialUnknowns")] == expected


def test_demo_initial_unknowns_skip_exact_output():
    xml = _Demo(instance_name="d", resources=".").to_xml()
    names = [sv.get("name") for sv in _scalars(xml)]
    listed = [names[int(u.get("index")) - 1] for u in xml.find("ModelStructure/InitialUnknowns")]
    assert listed == ["twice", "y[1]", "y[2]", "y[3]", "count"]


def test_variable_defaults(robot):
    attrs = {sv.get("name"): sv.attrib for sv in _scalars(robot.to_xml())}
    assert attrs["mass"]["variability"] == "fixed" and attrs["mass"]["initial"] == "exact"
    assert attrs["tauR"]["variability"] == "continuous" and "initial" not in attrs["tauR"]
    assert attrs["x"]["initial"] == "calculated"
    assert attrs["noise_seed"]["variability"] == "fixed"


def test_start_values_round_trip_exactly():
    slave = _Demo(instance_name="d", resources=".")
    slave.r[slave.gain] = 0.1 + 0.2  # needs 17 significant digits
    real = next(sv for sv in _scalars(slave.to_xml()) if sv.get("name") == "gain").find("Real")
    assert float(real.get("start")) == 0.1 + 0.2


def test_default_experiment_claims_no_stop_time(robot):
    """A component has no run length of its own; the step is the paper's Ts."""
    assert robot.to_xml().find("DefaultExperiment").attrib == {"startTime": "0.0", "stepSize": "0.05"}


def test_array_names_and_slices():
    slave = _Demo(instance_name="d", resources=".")
    assert slave.u == slice(2, 5)
    assert [slave.vars[_vr(slave, f"u[{k}]")].name for k in (1, 2, 3)] == ["u[1]", "u[2]", "u[3]"]
    np.testing.assert_array_equal(slave.r[slave.u], [1.0, 2.0, 3.0])


def test_get_set_real_round_trip(robot):
    vrs = [_vr(robot, n) for n in ("tauL", "mass", "dist_tauR")]
    robot.set_real(vrs, [0.125, 5.0, -0.25])
    assert robot.get_real(vrs) == [0.125, 5.0, -0.25]
    assert robot.get_real(vrs[::-1]) == [-0.25, 5.0, 0.125]
    assert isinstance(robot.get_real(vrs), list)
    robot.set_real(vrs, [1.0, 2.0, 3.0])  # cached indices, new values
    assert robot.get_real(vrs) == [1.0, 2.0, 3.0]


def test_bad_value_references_are_logged_not_raised(robot):
    """pythonfmu turns any exception into fmi2Fatal: bad references give NaN / are refused."""
    seed, tau = _vr(robot, "noise_seed"), _vr(robot, "tauR")
    values = robot.get_real([tau, seed, len(robot.vars)])
    assert values[0] == 0.0 and math.isnan(values[1]) and math.isnan(values[2])
    msg = robot.log_queue[-1].msg
    assert robot.log_queue[-1].status == Fmi2Status.error
    assert "fmi2GetReal" in msg and "noise_seed" in msg and str(len(robot.vars)) in msg
    robot.set_real([tau, seed], [0.5, 1.0])
    assert robot.get_real([tau]) == [0.0]  # nothing of the call stored
    assert "not Real variable(s): noise_seed" in robot.log_queue[-1].msg
    assert robot.get_integer([tau]) == [0] and "fmi2GetInteger" in robot.log_queue[-1].msg


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_set_real_rejects_non_finite(robot, bad):
    vrs = [_vr(robot, "tauR"), _vr(robot, "tauL")]
    robot.set_real(vrs, [0.1, 0.2])
    robot.set_real(vrs, [0.3, bad])  # never raises
    assert robot.get_real(vrs) == [0.1, 0.2]  # nothing stored
    assert robot.log_queue[-1].status == Fmi2Status.error
    assert f"refused non-finite value(s) tauL={bad!r}" in robot.log_queue[-1].msg


def test_refusals_make_the_next_step_discard(robot):
    robot.exit_initialization_mode()
    tau = _vr(robot, "tauR")
    robot.set_real([tau], [math.nan])
    robot.set_real([_vr(robot, "mass")], [2.0])  # a fixed parameter, after initialisation
    robot.set_real([_vr(robot, "x")], [1.0])  # an output
    assert robot.do_step(0.0, 0.05) is False
    msg = robot.log_queue[-1].msg
    assert "not taken" in msg and "tauR=nan" in msg and "mass (parameter, fixed)" in msg
    assert "x (output, continuous)" in msg
    assert robot.get_real([_vr(robot, "mass"), _vr(robot, "x")]) == [RobotParams().mass, 0.0]
    assert robot.do_step(0.0, 0.05) is True  # reported once; the instance goes on


def test_calls_out_of_order_are_refused(robot):
    assert robot.do_step(0.0, 0.05) is False
    assert "before initialisation ended (instantiated mode)" in robot.log_queue[-1].msg
    robot.enter_initialization_mode()
    assert robot.do_step(0.0, 0.05) is False
    robot.exit_initialization_mode()
    robot.exit_initialization_mode()  # twice: refused, reported by the next step
    assert "fmi2ExitInitializationMode in step mode" in robot.log_queue[-1].msg
    assert robot.do_step(0.0, 0.05) is False
    assert robot.do_step(0.0, 0.05) is True
    robot.terminate()
    assert robot.do_step(0.05, 0.05) is False
    assert "after fmi2Terminate" in robot.log_queue[-1].msg


def test_other_types_live_in_iv():
    slave = _Demo(instance_name="d", resources=".")
    assert slave.iv == {"count": 0, "enabled": True, "label": "demo"}
    slave.set_boolean([_vr(slave, "enabled")], [False])
    slave.set_string([_vr(slave, "label")], ["x"])
    slave.set_integer([_vr(slave, "count")], [4])  # a calculated output: refused, logged
    assert "refused to set count (output, discrete)" in slave.log_queue[-1].msg
    assert slave.get_integer([_vr(slave, "count")]) == [0]
    assert slave.iv == {"count": 0, "enabled": False, "label": "x"}


def test_registration_checks():
    slave = _Demo(instance_name="d", resources=".")
    with pytest.raises(ValueError, match="unit"):
        slave.add_real("z", "output", "furlong", "Unknown unit")
    with pytest.raises(ValueError, match="description"):
        slave.add_real("z", "output", "m", "")
    with pytest.raises(ValueError, match="already registered"):
        slave.add_integer("count", "output", "Duplicate")


def test_do_step_runs_step_and_setup():
    slave = _Demo(instance_name="d", resources=".")
    slave.exit_initialization_mode()
    assert slave.r[slave.twice] == 4.0
    assert slave.do_step(0.0, 0.05)
    np.testing.assert_array_equal(slave.r[slave.y], [2.0, 4.0, 6.0])
    assert slave.iv["count"] == 1


@pytest.mark.parametrize("t, h", [(0.0, 0.0), (0.0, -0.05), (0.0, math.nan), (math.inf, 0.05)])
def test_do_step_rejects_bad_step(robot, t, h):
    robot.exit_initialization_mode()
    assert robot.do_step(t, h) is False
    assert robot.log_queue[-1].status == Fmi2Status.error


def test_do_step_turns_exception_into_discard_with_traceback(robot, monkeypatch):
    robot.exit_initialization_mode()

    def boom(t, h):
        raise ZeroDivisionError("kaboom")

    monkeypatch.setattr(robot, "step", boom)
    assert robot.do_step(0.0, 0.05) is False
    msg = robot.log_queue[-1].msg
    assert "Traceback" in msg and "ZeroDivisionError: kaboom" in msg


def test_do_step_discards_non_finite_outputs(monkeypatch):
    slave = _Demo(instance_name="d", resources=".")
    slave.exit_initialization_mode()
    monkeypatch.setattr(slave, "step", lambda t, h: slave.r.__setitem__(slave.y, math.nan))
    assert slave.do_step(0.0, 0.05) is False
    assert "y[1]" in slave.log_queue[-1].msg


def test_setup_failure_is_logged_and_every_step_discarded(robot):
    robot.set_real([_vr(robot, "mass")], [-1.0])
    robot.exit_initialization_mode()  # never raises (pythonfmu would make it fmi2Fatal)
    msg = robot.log_queue[-1].msg
    assert "setup failed" in msg and "Traceback" in msg and "mass" in msg
    for _ in range(2):
        assert robot.do_step(0.0, 0.05) is False
        assert "unusable instance: setup failed" in robot.log_queue[-1].msg


def test_refusal_during_initialisation_fails_it(robot):
    robot.enter_initialization_mode()
    robot.set_real([_vr(robot, "position_std")], [math.inf])
    robot.exit_initialization_mode()
    assert "initialisation refused because of earlier calls" in robot.log_queue[-1].msg
    assert robot.do_step(0.0, 0.05) is False
    assert "position_std=inf" in robot.log_queue[-1].msg


def test_version_is_the_source_hash_from_resources(tmp_path, robot):
    assert robot.source_hash is None and "version" not in robot.to_xml().attrib
    (tmp_path / SOURCE_HASH_FILE).write_text("abc123\n")
    slave = Robot(instance_name="r", resources=str(tmp_path))
    assert slave.source_hash == "abc123"
    assert slave.to_xml().get("version") == "abc123"


def test_base_stays_abstract():
    with pytest.raises(TypeError):
        FormationSlave(instance_name="b")


class _Scattered(_Demo):
    """_Demo with a second output block after an input: its outputs are not consecutive in r."""

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self.v = self.add_real_array("v", 2, "input", "m", "Second input [m]")
        self.z = self.add_real_array("z", 2, "output", "m", "Second output [m]")


@pytest.mark.parametrize("cls", [_Demo, _Scattered])
@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_do_step_discards_a_non_finite_value_in_any_output(monkeypatch, cls, bad):
    slave = cls(instance_name="d", resources=".")
    slave.exit_initialization_mode()
    assert slave.do_step(0.0, 0.05) is True  # the output check is made here
    outputs = slave._output_index.tolist()
    assert (cls is _Demo) == (outputs == list(range(outputs[0], outputs[-1] + 1)))
    for k in outputs + ["two"]:
        picked = [outputs[0], outputs[-1]] if k == "two" else [k]

        def step(t, h, picked=picked):
            slave.r[slave._output_index] = 1.7e308  # finite (their sum is not)
            slave.r[picked] = bad

        monkeypatch.setattr(slave, "step", step)
        assert slave.do_step(0.0, 0.05) is False
        names = [slave._names[i] for i in picked]
        assert slave.log_queue[-1].msg.endswith(f"gave non-finite outputs {names}")
        monkeypatch.setattr(slave, "step", lambda t, h: slave.r.__setitem__(slave._output_index, -1.7e308))
        assert slave.do_step(0.0, 0.05) is True


@pytest.mark.parametrize("t, h, want", [
    (0.0, 0.0, "invalid step t=0.0 s, h=0.0 s (need finite t and finite h > 0)"),
    (0.0, -0.05, "invalid step t=0.0 s, h=-0.05 s"),
    (0.0, math.inf, "invalid step t=0.0 s, h=inf s"),
    (0.0, math.nan, "invalid step t=0.0 s, h=nan s"),
    (math.nan, 0.05, "invalid step t=nan s, h=0.05 s"),
    (-math.inf, 0.05, "invalid step t=-inf s, h=0.05 s"),
    (0.0, 61.0, "step size h=61.0 s at t=0.0 s is larger than this FMU takes (60 s)"),
])
def test_do_step_refuses_bad_steps_with_their_reasons(robot, t, h, want):
    robot.exit_initialization_mode()
    before = robot.r.tobytes()
    assert robot.do_step(t, h) is False
    assert want in robot.log_queue[-1].msg and robot.r.tobytes() == before
    assert robot.do_step(0.0, 60.0) is True  # the largest step it takes


def test_span_of_and_buffer_slice_take_consecutive_indices_of_any_shape_only():
    from fmus.base import buffer_slice, span_of

    assert span_of(np.array([[3, 4, 5], [6, 7, 8]])) == slice(3, 9)  # (C order)
    assert span_of([4]) == slice(4, 5)
    for bad in ([], [3, 5], [5, 4], [[3, 4], [6, 7]]):
        assert span_of(bad) is None
    r = np.arange(10.0)
    assert np.shares_memory(r[buffer_slice([2, 3, 4])], r)
    with pytest.raises(ValueError, match=r"buffer indices \[2, 4\] are not consecutive"):
        buffer_slice([2, 4])
