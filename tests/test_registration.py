"""FormationSlave builds its variables in bulk (start-up of a controller instance): each one must be
what pythonfmu's own ``ScalarVariable(...)`` + ``register_variable(var, nested=False)`` make, with
the same XML, and its getter and setter must read and write the variable."""
from xml.etree.ElementTree import tostring

import pytest
from pythonfmu import Fmi2Slave
from pythonfmu.variables import Boolean, Integer, Real, String

from fmus.hold_fmu import HoldTorque
from fmus.nmpc_fmu import NonlinearMPC


class _Plain(Fmi2Slave):
    def do_step(self, current_time, step_size):
        return True


def _pythonfmu_twin(var):
    """The variable as pythonfmu registers it (getter and setter taken over)."""
    plain = _Plain(instance_name="p")
    for _ in range(var.value_reference):  # so that the value reference is the same
        plain.register_variable(Real(f"pad{len(plain.vars)}", getter=float, setter=print), nested=False)
    twin = type(var)(var.name, causality=var.causality, description=var.description, variability=var.variability,
                     initial=var.initial, getter=var.getter, setter=var.setter)
    plain.register_variable(twin, nested=False)
    return twin


@pytest.mark.parametrize("cls", [HoldTorque, NonlinearMPC])
def test_every_variable_equals_the_one_pythonfmu_registers(cls):
    slave = cls(instance_name="c", resources=None)
    types = set()
    for vr, var in slave.vars.items():
        if vr % 37 and type(var) is Real:  # every type, every causality, a sample of the many Reals
            continue
        types.add(type(var))
        twin = _pythonfmu_twin(var)
        assert type(twin) is type(var) and twin.value_reference == vr
        assert list(vars(twin)) == list(vars(var))
        assert {k: v for k, v in vars(twin).items()} == {k: v for k, v in vars(var).items()}
        assert tostring(twin.to_xml()) == tostring(var.to_xml())
    assert types == {Real, Integer, Boolean}


def test_getters_and_setters_read_and_write_the_variables():
    slave = HoldTorque(instance_name="c", resources=None)
    slave.enter_initialization_mode()
    for vr, var in slave.vars.items():
        value = var.getter()
        if isinstance(var, Real):
            assert value == slave.r[slave._vr_to_index[vr]]
            var.setter(value + 0.25)
            settable = slave._settable["initialisation"][vr]
            assert slave.get_real([vr]) == [value + 0.25 if settable else value]
            assert bool(slave._pending) != settable  # a setter goes through set_real's checks
            slave._pending.clear()
        else:
            assert value == slave.iv[var.name]
            new = (not value) if isinstance(var, Boolean) else value + "x" if isinstance(var, String) else value + 3
            var.setter(new)
            assert slave.iv[var.name] == new and type(slave.iv[var.name]) is type(value)
    assert isinstance(slave.vars[0], (Real, Integer, Boolean, String))


def test_a_name_registered_twice_or_without_description_is_refused():
    slave = HoldTorque(instance_name="c", resources=None)
    count = len(slave.vars)
    with pytest.raises(ValueError, match=r"tauR: already registered"):
        slave.add_real("tauR", "output", "N.m", "again [N.m]")
    with pytest.raises(ValueError, match=r"x\[1\]: every variable needs a description"):
        slave.add_real_array("x", 3, "input", "m", "")
    with pytest.raises(ValueError, match="start values must be finite"):
        slave.add_real_array("y", 2, "input", "m", "y [m]", start=float("nan"))
    with pytest.raises(ValueError, match="start values must be finite"):
        slave.add_real_array("y", 2, "input", "m", "y [m]", start=[0.0, float("inf")])
    assert len(slave.vars) == count
    sl = slave.add_real_array("y", 2, "input", "m", "y [m]", start=[1.0, 2.0])
    assert slave.r[sl].tolist() == [1.0, 2.0] and len(slave.vars) == count + 2


def test_variables_registered_after_a_read_of_vars_join_it_in_order():
    slave = HoldTorque(instance_name="c", resources=None)
    first = dict(slave.vars)
    assert all(slave.vars[vr] is var for vr, var in first.items())  # made once
    slave.add_real_array("extra", 3, "input", "m", "Extra input [m]", start=[1.0, 2.0, 3.0])
    slave.add_integer("extra_count", "parameter", "Extra count", start=4)
    n = len(first)
    assert list(slave.vars) == list(range(n + 4))
    assert [slave.vars[n + k].name for k in range(4)] == ["extra[1]", "extra[2]", "extra[3]", "extra_count"]
    assert [slave.vars[n + k].getter() for k in range(4)] == [1.0, 2.0, 3.0, 4]
    assert all(slave.vars[vr] is var for vr, var in first.items())
    assert slave.get_real([n, n + 2]) == [1.0, 3.0] and slave.get_integer([n + 3]) == [4]
