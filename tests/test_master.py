"""Fixed-step co-simulation master: coupling, time grid, recording, failures, validation, cost."""
from __future__ import annotations

import pickle
import re
from pathlib import Path

import numpy as np
import pytest
from pythonfmu.builder import FmuBuilder

from orchestrator.cosim import master as master_module
from orchestrator.cosim.master import ComponentSpec, Connection, Master, MasterError, RunResult
from orchestrator.cosim.recorder import CsvRecorder, MemoryRecorder, TeeRecorder

FMU_SCRIPTS = Path(__file__).parent / "master_fmus"
SCRIPTS = {
    "counter": "mt_counter.py",
    "gain": "mt_gain.py",
    "integrator": "mt_integrator.py",
    "fail": "mt_fail.py",
    "raise": "mt_raise.py",
    "discrete": "mt_discrete.py",
}


@pytest.fixture(scope="module")
def fmus(tmp_path_factory) -> dict[str, Path]:
    """The test FMUs of ``tests/master_fmus``, built once per module: short name -> FMU file."""
    dest = tmp_path_factory.mktemp("master_fmus")
    return {name: Path(FmuBuilder.build_FMU(FMU_SCRIPTS / script, dest=dest))
            for name, script in SCRIPTS.items()}


def chain(fmus, gain: float = 3.0) -> tuple[list[ComponentSpec], list[Connection]]:
    """Counter ``s`` (s_k = k) -> gain ``g`` -> integrator ``i``."""
    components = [ComponentSpec("s", fmus["counter"]),
                  ComponentSpec("g", fmus["gain"], {"k": gain}),
                  ComponentSpec("i", fmus["integrator"])]
    connections = [Connection("s", "y", "g", "u"), Connection("g", "y", "i", "u")]
    return components, connections


def run_chain(fmus, h: float, stop: float, **kwargs) -> MemoryRecorder:
    """Run the chain, recording the integrator too; return the recording."""
    components, connections = chain(fmus)
    result = Master(components, connections, h, stop, record=[("i", "y")], **kwargs).run()
    assert result.completed and result.steps == round(stop / h)
    return result.recorder


# ---------------------------------------------------------------------------
# coupling
# ---------------------------------------------------------------------------


@pytest.mark.integration
def test_jacobi_chain_delays_one_step_per_link(fmus):
    h, g = 0.1, 3.0
    rec = run_chain(fmus, h, 3.0)
    k = np.arange(31)
    gain_out = g * np.maximum(k - 1, 0)                          # g_{k+1} = g * s_k, s_k = k
    integral = np.where(k >= 2, h * g * (k - 1) * (k - 2) / 2, 0.0)  # i_{k+1} = i_k + h * g_k
    np.testing.assert_allclose(rec.column("s.y"), k, rtol=0, atol=1e-15)
    np.testing.assert_allclose(rec.column("g.y"), gain_out, rtol=1e-15, atol=1e-15)
    np.testing.assert_allclose(rec.column("i.y"), integral, rtol=1e-15, atol=1e-15)


@pytest.mark.integration
def test_gauss_seidel_chain_has_no_delay(fmus):
    h, g = 0.1, 3.0
    rec = run_chain(fmus, h, 3.0, stepping="gauss-seidel")
    k = np.arange(31)
    np.testing.assert_allclose(rec.column("g.y"), g * k, rtol=1e-15, atol=1e-15)
    np.testing.assert_allclose(rec.column("i.y"), h * g * k * (k + 1) / 2, rtol=1e-15, atol=1e-15)


@pytest.mark.integration
def test_gauss_seidel_against_the_flow_equals_jacobi(fmus):
    jacobi = run_chain(fmus, 0.125, 2.0)
    backwards = run_chain(fmus, 0.125, 2.0, stepping="gauss-seidel", order=["i", "g", "s"])
    assert backwards.columns == jacobi.columns
    np.testing.assert_array_equal(backwards.data, jacobi.data)


@pytest.mark.integration
def test_integer_and_boolean_connections(fmus):
    components = [ComponentSpec("a", fmus["discrete"]), ComponentSpec("b", fmus["discrete"])]
    connections = [Connection("a", "count", "b", "n_in"), Connection("a", "odd", "b", "b_in")]
    master = Master(components, connections, 0.5, 5.0, record=[("b", "echo")])
    assert master.columns == ["time", "a.count", "a.odd", "b.echo"]
    rec = master.run().recorder
    k = np.arange(11)
    np.testing.assert_array_equal(rec.column("a.count"), k)
    np.testing.assert_array_equal(rec.column("a.odd"), k % 2)
    echo = np.where(k >= 1, (k - 1) + 0.5 * ((k - 1) % 2), 0)   # echo_{k+1} = count_k + odd_k / 2
    np.testing.assert_array_equal(rec.column("b.echo"), echo)


# ---------------------------------------------------------------------------
# time grid, recording, progress
# ---------------------------------------------------------------------------


@pytest.mark.integration
def test_time_column_is_exactly_t0_plus_k_h(fmus):
    h, t0, n = 0.1, 0.3, 200
    master = Master([ComponentSpec("s", fmus["counter"])], [], h, t0 + n * h, start_time=t0,
                    record=[("s", "y")])
    rec = master.run().recorder
    expected = t0 + np.arange(n + 1) * h
    np.testing.assert_array_equal(rec.time, expected)
    accumulated = np.concatenate([[t0], t0 + np.cumsum(np.full(n, h))])
    assert not np.array_equal(accumulated, expected)  # the check above would catch a summed clock


@pytest.mark.integration
def test_every_communication_point_is_recorded_and_progress_reported(fmus):
    components, connections = chain(fmus)
    calls = []
    master = Master(components, connections, 0.25, 2.0)
    result = master.run(progress=lambda k, n: calls.append((k, n)))
    assert isinstance(result, RunResult)
    assert result.recorder.columns == master.columns == ["time", "s.y", "g.y"]
    assert result.recorder.data.shape == (9, 3)
    assert calls == [(k, 8) for k in range(1, 9)]
    assert result.step_wall_times.shape == (8,) and np.all(result.step_wall_times > 0)
    assert result.wall_time_s >= result.step_wall_times.sum()


@pytest.mark.integration
def test_csv_recorder_round_trips_every_float(fmus, tmp_path):
    components, connections = chain(fmus, gain=1.0 / 3.0)
    csv_path = tmp_path / "run.csv"
    memory = MemoryRecorder()
    master = Master(components, connections, 0.1, 3.0, record=[("i", "y")])
    master.run(TeeRecorder(memory, CsvRecorder(csv_path)))
    assert csv_path.read_text().splitlines()[0] == "time,s.y,g.y,i.y"
    np.testing.assert_array_equal(np.loadtxt(csv_path, delimiter=",", skiprows=1), memory.data)


def test_csv_recorder_flushes_every_simulated_interval(tmp_path):
    path = tmp_path / "stream.csv"
    recorder = CsvRecorder(path, flush_every_s=1.0)
    recorder.open(["time", "x"])
    for k in range(6):                                   # t = 0, 0.5, ..., 2.5
        recorder.append(0.5 * k, np.array([float(k)]))
    on_disk = np.loadtxt(path, delimiter=",", skiprows=1)
    np.testing.assert_array_equal(on_disk[:, 0], [0.0, 0.5, 1.0, 1.5, 2.0])  # flushed at 0, 1, 2
    recorder.close()
    assert np.loadtxt(path, delimiter=",", skiprows=1).shape == (6, 2)


def test_memory_recorder_grows_and_names_missing_columns():
    recorder = MemoryRecorder()
    recorder.open(["time", "a.y"])
    for k in range(3000):
        recorder.append(float(k), np.array([2.0 * k]))
    recorder.close()
    np.testing.assert_array_equal(recorder.column("a.y"), 2.0 * recorder.time)
    with pytest.raises(KeyError, match="a.z"):
        recorder.column("a.z")


# ---------------------------------------------------------------------------
# several instances of one FMU file
# ---------------------------------------------------------------------------


def record_extractions(monkeypatch) -> list[str]:
    """Make the master's ``extract`` note every directory it creates; return that list."""
    extracted: list[str] = []
    real_extract = master_module.extract

    def noting_extract(path, unzipdir=None):
        extracted.append(str(real_extract(path, unzipdir=unzipdir)))
        return extracted[-1]

    monkeypatch.setattr(master_module, "extract", noting_extract)
    return extracted


@pytest.mark.integration
def test_instances_of_one_fmu_file_are_independent(fmus, monkeypatch):
    extracted = record_extractions(monkeypatch)
    components = [ComponentSpec("c1", fmus["counter"], {"increment": 1.0}),
                  ComponentSpec("c2", fmus["counter"], {"increment": -2.0}),
                  ComponentSpec("g1", fmus["gain"], {"k": 10.0}),
                  ComponentSpec("g2", fmus["gain"], {"k": 100.0})]
    connections = [Connection("c1", "y", "g1", "u"), Connection("c2", "y", "g2", "u")]
    rec = Master(components, connections, 0.5, 5.0, stepping="gauss-seidel",
                 record=[("g1", "y"), ("g2", "y")]).run().recorder
    k = np.arange(11)
    np.testing.assert_array_equal(rec.column("c1.y"), k)
    np.testing.assert_array_equal(rec.column("c2.y"), -2.0 * k)
    np.testing.assert_array_equal(rec.column("g1.y"), 10.0 * k)
    np.testing.assert_array_equal(rec.column("g2.y"), -200.0 * k)
    assert len(extracted) == 2                            # one extraction per FMU file
    assert not any(Path(d).exists() for d in extracted)   # removed after the run


# ---------------------------------------------------------------------------
# failures
# ---------------------------------------------------------------------------


def failing_system(fmus, fail_time: float, kind: str = "fail"):
    """The chain plus a component ``bad`` that fails once ``t >= fail_time``."""
    components, connections = chain(fmus)
    return components + [ComponentSpec("bad", fmus[kind], {"fail_time": fail_time})], connections


@pytest.mark.integration
def test_failing_fmu_raises_master_error_and_keeps_rows_on_disk(fmus, tmp_path):
    components, connections = failing_system(fmus, fail_time=0.5)
    csv_path = tmp_path / "partial.csv"
    master = Master(components, connections, 0.1, 2.0, record=[("bad", "t")])
    with pytest.raises(MasterError) as info:
        master.run(CsvRecorder(csv_path, flush_every_s=100.0))
    error = info.value
    assert error.component == "bad"
    assert error.time == 0.5
    assert any("mt_fail: refusing to step at t=0.5" in m for m in error.messages)
    text = str(error)
    assert "\n" not in text
    assert "'bad'" in text and "t=0.5" in text and "refusing to step" in text and "DISCARD" in text
    assert error.result.steps == 5 and not error.result.completed
    rows = np.loadtxt(csv_path, delimiter=",", skiprows=1)
    np.testing.assert_array_equal(rows[:, 0], np.arange(6) * 0.1)
    np.testing.assert_array_equal(rows[:, master.columns.index("bad.t")], np.arange(6) * 0.1)


@pytest.mark.integration
def test_fmu_exception_is_reported_with_its_traceback(fmus):
    components, connections = failing_system(fmus, fail_time=0.3, kind="raise")
    with pytest.raises(MasterError, match=r"'bad' failed at t=0\.3.*FATAL.*mt_raise: exploded") as info:
        Master(components, connections, 0.1, 1.0, stepping="gauss-seidel").run()
    assert info.value.result.steps == 3
    assert info.value.messages[-1].startswith("[master] not terminated or freed")  # FMI 2.0 after fatal


@pytest.mark.integration
def test_everything_is_freed_after_a_failure(fmus, monkeypatch):
    extracted = record_extractions(monkeypatch)
    for kind in ("fail", "raise"):
        components, connections = failing_system(fmus, fail_time=0.2, kind=kind)
        with pytest.raises(MasterError):
            Master(components, connections, 0.1, 1.0).run()
    assert extracted and not any(Path(d).exists() for d in extracted)
    rec = run_chain(fmus, 0.1, 1.0)                      # same FMU files, same process
    np.testing.assert_array_equal(rec.column("s.y"), np.arange(11))


def test_master_error_pickles():
    error = MasterError("bad", 0.5, ["[ERROR] line one\nline two"], "fmi2DoStep returned DISCARD")
    clone = pickle.loads(pickle.dumps(error))
    assert (clone.component, clone.time, clone.messages, str(clone)) == \
        (error.component, error.time, error.messages, str(error))
    assert "line one line two" in str(error)


# ---------------------------------------------------------------------------
# validation
# ---------------------------------------------------------------------------


BAD_CONNECTIONS = [
    (Connection("nope", "y", "g", "u"), ["nope"]),
    (Connection("s", "y", "g", "nope"), ["g", "nope"]),
    (Connection("s", "nope", "g", "u"), ["s", "nope"]),
    (Connection("g", "u", "i", "u"), ["g.u", "output", "input"]),       # source is an input
    (Connection("s", "y", "g", "y"), ["g.y", "input", "output"]),       # destination is an output
    (Connection("s", "y", "g", "k"), ["g.k", "input", "parameter"]),    # destination is a parameter
    (Connection("d", "count", "g", "u"), ["d.count", "Integer", "g.u", "Real"]),
    (Connection("s", "y", "i", "u"), ["i.u", "already driven", "g.y"]),  # i.u driven twice
]


@pytest.mark.integration
@pytest.mark.parametrize(("bad", "words"), BAD_CONNECTIONS, ids=lambda v: str(v)[:40])
def test_bad_connections_are_named(fmus, bad, words):
    components, connections = chain(fmus)
    components.append(ComponentSpec("d", fmus["discrete"]))
    with pytest.raises(ValueError) as info:
        Master(components, connections + [bad], 0.1, 1.0)
    for word in words:
        assert word in str(info.value)


BAD_PARAMETERS = [
    ({"gain": 2.0}, ["g.gain", "no variable"]),
    ({"k": "two"}, ["g.k", "Real", "'two'"]),
    ({"k": True}, ["g.k", "Real"]),
    ({"y": 1.0}, ["g.y", "not a settable parameter"]),
]


@pytest.mark.integration
@pytest.mark.parametrize(("parameters", "words"), BAD_PARAMETERS, ids=lambda v: str(v)[:30])
def test_bad_parameters_are_named(fmus, parameters, words):
    components, connections = chain(fmus)
    components[1] = ComponentSpec("g", fmus["gain"], parameters)
    with pytest.raises(ValueError) as info:
        Master(components, connections, 0.1, 1.0)
    for word in words:
        assert word in str(info.value)


BAD_SETTINGS = [
    (dict(step_size=0.0), "step_size must be > 0"),
    (dict(step_size=-0.1), "step_size must be > 0"),
    (dict(stop_time=0.05), "at least start_time + step_size"),
    (dict(stop_time=1.0, start_time=1.0), "at least start_time + step_size"),
    (dict(stop_time=1.05), "not a whole number of steps"),
    (dict(stepping="newton"), "stepping must be one of"),
    (dict(stepping="gauss-seidel", order=["s", "g"]), "permutation"),
    (dict(order=["s", "g", "i", "i"]), "permutation"),
    (dict(record=[("i", "u")]), "record i.u: must be an output"),
    (dict(record=[("x", "y")]), "unknown component 'x'"),
]


@pytest.mark.integration
@pytest.mark.parametrize(("settings", "message"), BAD_SETTINGS, ids=lambda v: str(v)[:30])
def test_bad_settings_are_rejected(fmus, settings, message):
    components, connections = chain(fmus)
    kwargs = dict(step_size=0.1, stop_time=1.0) | settings
    with pytest.raises(ValueError, match=re.escape(message)):
        Master(components, connections, **kwargs)


@pytest.mark.integration
def test_bad_components_are_rejected(fmus, tmp_path):
    with pytest.raises(ValueError, match="'s' is used twice"):
        Master([ComponentSpec("s", fmus["counter"])] * 2, [], 0.1, 1.0)
    with pytest.raises(ValueError, match="component 'm': FMU file not found"):
        Master([ComponentSpec("m", tmp_path / "missing.fmu")], [], 0.1, 1.0)


# ---------------------------------------------------------------------------
# cost
# ---------------------------------------------------------------------------


@pytest.mark.integration
def test_per_step_cost_of_five_trivial_fmus(fmus):
    components = [ComponentSpec("s", fmus["counter"])] + [
        ComponentSpec(f"g{i}", fmus["gain"], {"k": 0.5}) for i in range(1, 5)]
    names = [c.name for c in components]
    connections = [Connection(a, "y", b, "u") for a, b in zip(names, names[1:])]
    for stepping in ("jacobi", "gauss-seidel"):
        medians = [np.median(Master(components, connections, 0.01, 20.0, stepping=stepping)
                             .run().step_wall_times) / len(components) * 1e6 for _ in range(3)]
        print(f"\n{stepping}: {min(medians):.2f} us per FMU per step (5 FMUs, 2000 steps, median step)")
        assert min(medians) < 100.0


def test_parameters_are_set_in_one_call_per_type_in_their_order():
    calls = master_module._parameter_calls([("Real", 4, 1.5), ("Integer", 2, 3), ("Real", 1, -2.0),
                                            ("Enumeration", 7, 1), ("Boolean", 9, True), ("String", 3, "s")])
    assert calls == {"Real": ([4, 1], [1.5, -2.0]), "Integer": ([2, 7], [3, 1]), "Boolean": ([9], [True]),
                     "String": ([3], ["s"])}
    assert master_module._parameter_calls([]) == {}


def test_run_warnings_are_the_warning_messages_once_each_naming_their_instances():
    """Only ``[WARNING]`` messages count; one line per distinct text, naming every instance that
    logged it in order; an instance's own ``<name>: `` prefix is dropped; a traceback is cut."""
    from types import SimpleNamespace

    from orchestrator.cosim.master import _warnings

    tb = "late: Traceback (most recent call last):\n  File \"x.py\", line 1, in f\nValueError: bad"
    slaves = [SimpleNamespace(name="a", messages=["[WARNING] a: slow path", "[OK] a: fine", "[ERROR] a: worse",
                                                  "[WARNING] a: slow path"]),
              SimpleNamespace(name="b", messages=["[WARNING] b: slow path", "[WARNING] other: kept whole"]),
              SimpleNamespace(name="c", messages=[f"[WARNING] {tb}"])]
    assert _warnings(slaves) == ("a, b: slow path", "b: other: kept whole",
                                 "c: late: ValueError: bad [traceback in the full log]")
    assert _warnings([]) == ()
