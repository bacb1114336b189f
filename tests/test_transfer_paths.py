"""The fast transfer paths of FormationSlave (issue 18): set_real / get_real / get_integer /
get_boolean with cached references store and return exactly what the value-by-value path does,
and refuse exactly what it refuses (issue 14), for every size and layout of reference list."""
import math

import numpy as np
import pytest

from controllers.interface import DIAGNOSTICS
from fmus.base import SHORT_GET, SHORT_KEY, FormationSlave
from fmus.hold_fmu import HoldTorque

SIZES = (1, 2, 5, SHORT_GET, SHORT_GET + 1, SHORT_KEY, SHORT_KEY + 1, 63, 231, 252)
LAYOUTS = ("consecutive", "scattered", "shuffled", "reversed")


@pytest.fixture
def slave():
    s = HoldTorque(instance_name="c", resources=None)
    s.enter_initialization_mode()
    return s


def _real_vrs(s, causality):
    return [vr for vr, v in s.vars.items() if s._vr_to_index[vr] >= 0 and v.causality.name == causality]


def _pick(rng, pool, n, layout):
    if layout == "consecutive":
        start = int(rng.integers(0, len(pool) - n + 1))
        return [int(v) for v in pool[start:start + n]]
    chosen = sorted(int(v) for v in rng.choice(pool, n, replace=False))
    if layout == "shuffled":
        rng.shuffle(chosen)
    elif layout == "reversed":
        chosen.reverse()
    return chosen


def _fresh(vrs):
    """The list as pythonfmu passes it: new int objects each call."""
    return [int(str(v)) for v in vrs]


def _expected(s, vrs):
    return [float(s.r[s._vr_to_index[v]]) for v in vrs]


@pytest.mark.parametrize("layout", LAYOUTS)
@pytest.mark.parametrize("n", SIZES)
def test_set_and_get_real_equal_a_plain_buffer_on_random_inputs(slave, n, layout):
    rng = np.random.default_rng(1000 * n + LAYOUTS.index(layout))
    pool = _real_vrs(slave, "input")
    vrs = _pick(rng, pool, n, layout)
    index = np.array([slave._vr_to_index[v] for v in vrs])
    for _ in range(3):  # the first call fills the cache, the others take the fast path
        values = (rng.normal(size=n) * 10.0 ** rng.integers(-300, 300, size=n)).tolist()
        model = slave.r.copy()
        model[index] = values
        slave.set_real(_fresh(vrs), list(values))
        assert slave.r.tobytes() == model.tobytes()  # the values, bit for bit, and nothing else
        got = slave.get_real(_fresh(vrs))
        assert type(got) is list and all(type(v) is float for v in got)
        assert got == values == _expected(slave, vrs)
        others = _pick(rng, [v for v in slave.vars if slave._vr_to_index[v] >= 0], n, layout)
        assert slave.get_real(_fresh(others)) == _expected(slave, others)
    assert not slave._pending


def test_empty_lists_are_accepted_on_every_path(slave):
    """fmpy's setReal([], []) (no start values to set): nothing stored, nothing refused."""
    before = slave.r.tobytes()
    for _ in range(2):  # the value-by-value path, then the cached one
        slave.set_real([], [])
        assert slave.get_real([]) == [] and slave.get_integer([]) == [] and slave.get_boolean([]) == []
    assert slave.r.tobytes() == before and not slave._pending


@pytest.mark.parametrize("n", (1, 2, 5, 17, 231))
@pytest.mark.parametrize("layout", ("consecutive", "shuffled"))
@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf, "both"])
def test_non_finite_values_are_refused_on_the_fast_path_as_on_the_slow(slave, n, layout, bad):
    rng = np.random.default_rng(n)
    vrs = _pick(rng, _real_vrs(slave, "input"), n, layout)
    slave.set_real(_fresh(vrs), rng.normal(size=n).tolist())  # cached
    before = slave.r.tobytes()
    values = rng.normal(size=n).tolist()
    k = int(rng.integers(n))
    if bad == "both":  # inf + -inf: the sum is NaN
        values[k] = math.inf
        values[(k + 1) % n] = -math.inf if n > 1 else math.inf
    else:
        values[k] = bad
    slave.set_real(_fresh(vrs), values)
    assert slave.r.tobytes() == before  # nothing of the call stored
    fast_msg = slave._pending[-1]
    assert "fmi2SetReal" in fast_msg and "refused non-finite value(s)" in fast_msg
    assert f"{slave._names[slave._vr_to_index[vrs[k]]]}={values[k]!r}" in fast_msg
    # the same message as the value-by-value path gives
    other = HoldTorque(instance_name="c", resources=None)
    other.enter_initialization_mode()
    other._set_real_checked(vrs, values)
    assert other._pending == [fast_msg]


@pytest.mark.parametrize("n", (2, 5, 231))
def test_finite_values_whose_sum_overflows_are_stored(slave, n):
    vrs = _real_vrs(slave, "input")[:n]
    slave.set_real(vrs, [0.0] * n)
    values = [1.7e308] * n
    assert not math.isfinite(sum(values))
    slave.set_real(_fresh(vrs), values)
    assert slave.get_real(vrs) == values and not slave._pending


@pytest.mark.parametrize("n", (1, 5, 231))
def test_variables_not_settable_in_the_mode_are_refused_on_the_fast_path(slave, n):
    inputs = _real_vrs(slave, "input")[:n]
    slave.set_real(inputs, [0.5] * n)  # cached
    output = next(vr for vr in _real_vrs(slave, "output") if not slave._settable["initialisation"][vr])
    mixed = inputs[:n // 2] + [output] + inputs[n // 2 + 1:]
    before = slave.r.tobytes()
    slave.set_real(_fresh(mixed), [1.0] * n)
    slave.set_real(_fresh(mixed), [1.0] * n)  # cached too now: still refused
    assert slave.r.tobytes() == before
    name = slave.vars[output].name
    assert len(slave._pending) == 2
    assert all(f"refused to set {name} (output" in m and "not settable in initialisation mode" in m
               for m in slave._pending)
    slave.terminate()
    slave.set_real(_fresh(inputs), [2.0] * n)
    assert slave.get_real(inputs) == [0.5] * n  # nothing stored after fmi2Terminate
    assert "not settable in terminated mode" in slave._pending[-1]


@pytest.mark.parametrize("n", (3, SHORT_KEY + 4, 231))
def test_unknown_and_wrong_type_references_are_refused_in_lists_of_every_length(slave, n):
    good = _real_vrs(slave, "input")[:n - 1]
    integer = next(vr for vr, v in slave.vars.items() if v.name == "horizon")
    slave.set_real(good, [0.25] * len(good))
    slave.get_real(good)
    for bad in (len(slave.vars) + 5, -1, 2**40, integer):
        vrs = good[:n // 2] + [bad] + good[n // 2:]
        before = slave.r.tobytes()
        slave.set_real(_fresh(vrs), [1.0] * n)
        assert slave.r.tobytes() == before
        assert "fmi2SetReal" in slave._pending[-1]
        got = slave.get_real(_fresh(vrs))
        assert math.isnan(got[n // 2]) and got[:n // 2] + got[n // 2 + 1:] == [0.25] * (n - 1)
        assert "fmi2GetReal" in slave._pending[-1]
        want = "not Real variable(s): horizon" if bad == integer else "unknown value reference(s)"
        assert want in slave._pending[-1]


def test_ints_and_numpy_floats_are_stored_as_doubles_on_every_path(slave):
    vrs = _real_vrs(slave, "input")[:231]
    for values in ([k - 100 for k in range(231)], list(np.linspace(-1.0, 1.0, 231)), [True] * 231):
        slave.set_real(_fresh(vrs), values)
        assert slave.get_real(vrs) == [float(v) for v in values]
    assert not slave._pending


def test_integer_and_boolean_outputs_follow_their_values_and_refuse_bad_references(slave):
    vr = {v.name: k for k, v in slave.vars.items()}
    _, status, iterations, saturated = DIAGNOSTICS
    ints, bools = [vr[status], vr[iterations]], [vr[saturated]]
    assert slave.get_integer(_fresh(ints)) == [-1, 0] and slave.get_boolean(bools) == [False]
    slave.iv[status], slave.iv[iterations], slave.iv[saturated] = 2, 17, True
    assert slave.get_integer(_fresh(ints)) == [2, 17] and slave.get_boolean(_fresh(bools)) == [True]
    assert not slave._pending
    # a cached Integer list is not a Boolean one, and a bad reference is still refused
    assert slave.get_boolean(_fresh(ints)) == [False, False] and "fmi2GetBoolean" in slave._pending[-1]
    assert slave.get_integer(ints + [vr["tauR"]]) == [2, 17, 0]
    assert "not Integer variable(s): tauR" in slave._pending[-1]


class _Growing(FormationSlave):
    """A slave that registers more variables after its first transfers."""

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self.add_real_array("u", 20, "input", "m", "Input [m]")

    def setup(self):
        pass

    def step(self, t, h):
        pass


def test_registering_after_a_transfer_keeps_both_paths_on_the_current_buffer():
    s = _Growing(instance_name="g", resources=None)
    first = list(range(20))
    s.set_real(first, [1.0] * 20)
    s.set_real(first, [2.0] * 20)  # fast path: views of the current buffer
    s.add_real_array("w", 30, "input", "m", "More input [m]")  # reallocates the buffer
    more = list(range(20, 50))
    s.set_real(more, [3.0] * 30)
    s.set_real(more, [4.0] * 30)
    s.set_real(first, [5.0] * 20)
    assert s.get_real(first + more) == [5.0] * 20 + [4.0] * 30
    np.testing.assert_array_equal(s.r, [5.0] * 20 + [4.0] * 30)
    assert not s._pending


def _other_vrs(s, var_type):
    return [vr for vr, v in s.vars.items() if type(v).__name__ == var_type]


@pytest.mark.parametrize("var_type", ("Integer", "Boolean"))
@pytest.mark.parametrize("n", (0, 1, 2, 3, 7))
def test_cached_integer_and_boolean_reads_equal_the_value_by_value_path(slave, var_type, n):
    """The cached reader returns what the first (uncached) call returns, new values each time,
    with repeated references, and a new list (which the caller may keep)."""
    rng = np.random.default_rng(n)
    pool = _other_vrs(slave, var_type)
    vrs = [int(v) for v in rng.choice(pool, n)] if n else []  # with repeats
    get = slave.get_integer if var_type == "Integer" else slave.get_boolean
    for round_ in range(4):
        for vr in pool:
            name = slave.vars[vr].name
            slave.iv[name] = bool(rng.integers(2)) if var_type == "Boolean" else int(rng.integers(-9, 99))
        want = [slave.iv[slave.vars[v].name] for v in vrs]
        first, second = get(_fresh(vrs)), get(_fresh(vrs))
        assert first == second == want
        assert [type(v) for v in second] == [type(v) for v in want]
        assert type(second) is list and second is not first
        second.append(0)  # the caller's list: the next call is unaffected
    assert not slave._pending


def test_cached_reads_refuse_bad_references_and_follow_a_new_registration(slave):
    vr = {v.name: k for k, v in slave.vars.items()}
    _, status, iterations, saturated = DIAGNOSTICS
    ints = [vr[status], vr[iterations]]
    assert slave.get_integer(ints) == slave.get_integer(_fresh(ints)) == [-1, 0]  # cached now
    for bad, want in ((len(slave.vars) + 3, "unknown value reference(s)"), (vr[saturated], "not Integer"),
                      (vr["tauR"], "not Integer")):
        for _ in range(2):  # never cached: refused each time, with the same message
            assert slave.get_integer(_fresh(ints + [bad])) == [-1, 0, 0]
            assert "fmi2GetInteger" in slave._pending[-1] and want in slave._pending[-1]
        assert slave._pending[-1] == slave._pending[-2]
    assert slave.get_boolean(_fresh(ints)) == [False, False] and "not Boolean" in slave._pending[-1]
    slave._pending.clear()
    new = len(slave.vars)
    assert slave.get_integer([new]) == [0] and "unknown value reference(s) [%d]" % new in slave._pending[-1]
    slave._pending.clear()
    slave.add_integer("late", "output", "Registered after the first reads", start=5, initial="exact")
    assert slave.get_integer([new]) == slave.get_integer([new]) == [5]
    assert slave.get_integer(_fresh(ints)) == [-1, 0] and not slave._pending
