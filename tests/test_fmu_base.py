"""FormationSlave exercised directly in Python (no FMU build)."""
import math

import numpy as np
import pytest
from pythonfmu.enums import Fmi2Status

from fmus.base import SOURCE_HASH_FILE, UNITS, FormationSlave
from fmus.robot_fmu import Robot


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


def test_default_experiment(robot):
    assert robot.to_xml().find("DefaultExperiment").attrib == {
        "startTime": "0.0", "stopTime": "60.0", "stepSize": "0.05"}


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


def test_get_real_of_non_real_raises_type_error(robot):
    with pytest.raises(TypeError, match="not of type Real"):
        robot.get_real([_vr(robot, "noise_seed")])
    with pytest.raises(TypeError):
        robot.set_real([_vr(robot, "noise_seed")], [1.0])
    with pytest.raises(KeyError):
        robot.get_real([len(robot.vars)])


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_set_real_rejects_non_finite(robot, bad):
    vrs = [_vr(robot, "tauR"), _vr(robot, "tauL")]
    robot.set_real(vrs, [0.1, 0.2])
    with pytest.raises(ValueError, match="tauL"):
        robot.set_real(vrs, [0.3, bad])
    assert robot.get_real(vrs) == [0.1, 0.2]  # nothing stored
    assert robot.log_queue[-1].status == Fmi2Status.error
    assert "tauL" in robot.log_queue[-1].msg


def test_other_types_live_in_iv():
    slave = _Demo(instance_name="d", resources=".")
    assert slave.iv == {"count": 0, "enabled": True, "label": "demo"}
    slave.set_integer([_vr(slave, "count")], [4])
    slave.set_boolean([_vr(slave, "enabled")], [False])
    slave.set_string([_vr(slave, "label")], ["x"])
    assert slave.get_integer([_vr(slave, "count")]) == [4]
    assert slave.iv == {"count": 4, "enabled": False, "label": "x"}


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


def test_setup_failure_is_logged_and_reraised(robot):
    robot.set_real([_vr(robot, "mass")], [-1.0])
    with pytest.raises(ValueError, match="mass"):
        robot.exit_initialization_mode()
    assert "setup failed" in robot.log_queue[-1].msg
    assert "Traceback" in robot.log_queue[-1].msg


def test_version_is_the_source_hash_from_resources(tmp_path, robot):
    assert robot.source_hash is None and "version" not in robot.to_xml().attrib
    (tmp_path / SOURCE_HASH_FILE).write_text("abc123\n")
    slave = Robot(instance_name="r", resources=str(tmp_path))
    assert slave.source_hash == "abc123"
    assert slave.to_xml().get("version") == "abc123"


def test_base_stays_abstract():
    with pytest.raises(TypeError):
        FormationSlave(instance_name="b")
