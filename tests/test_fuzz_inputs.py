"""Fuzzed scenario files through the command line (docs/robustness.md, "Bad input").

Every example is the paper's scenario (``orchestrator/scenarios/paper.toml``)
with one thing broken, written back as TOML and run with ``formation run`` in a
fresh temporary working directory.  For each: exit status 2, exactly one line
on stderr that names the file and the dotted key, no traceback, nothing on
stdout, and nothing written anywhere (the ``--out`` and ``--fmu-dir``
directories are not even created).

Most examples call :func:`orchestrator.cli.main` in-process (milliseconds
each), with the FMU build replaced by a sentinel so that a file the loader
wrongly accepted fails the test at once instead of simulating; a handful run
``python -m orchestrator.cli`` in a subprocess to show that no traceback
reaches the terminal.  Hypothesis runs derandomised without a database, with
a bounded number of examples per class (reproducible in CI).
"""
from __future__ import annotations

import contextlib
import copy
import datetime
import io
import math
import os
import subprocess
import sys
import tempfile
import tomllib
from pathlib import Path
from unittest import mock

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from orchestrator import cli
from orchestrator import scenario as scenario_module
from orchestrator.scenario import (BUILTIN_DIR, MAX_OBSTACLES, MAX_ROBOTS, MAX_STEP_SIZE, MAX_STEPS,
                                   MIN_STEP_SIZE, load_scenario)

REPO = Path(__file__).resolve().parent.parent
PAPER = tomllib.loads((BUILTIN_DIR / "paper.toml").read_text(encoding="utf-8"))
PAPER_SCENARIO = load_scenario("paper")
BODY = PAPER_SCENARIO.robot.body_radius
FILE = "fuzzed.toml"

FUZZ = settings(derandomize=True, database=None, deadline=None, max_examples=25,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])


# --------------------------------------------------------------------------- TOML writing
def _string(text: str) -> str:
    """A TOML basic string (every control character escaped)."""
    out = []
    for c in text:
        if c in '"\\':
            out.append("\\" + c)
        elif ord(c) < 0x20 or ord(c) == 0x7F:
            out.append(f"\\u{ord(c):04x}")
        else:
            out.append(c)
    return '"' + "".join(out) + '"'


def _key(name: str) -> str:
    return name if name and all(c.isascii() and (c.isalnum() or c in "_-") for c in name) else _string(name)


def _value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        return _string(v)
    if isinstance(v, (datetime.datetime, datetime.date, datetime.time)):
        return v.isoformat()
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{_key(k)} = {_value(x)}" for k, x in v.items()) + "}"
    raise TypeError(f"cannot write {v!r} as TOML")


def to_toml(doc: dict) -> str:
    """Write a document as tomllib reads it back: top-level values first, then [tables]
    and [[arrays of tables]] (nested tables inline)."""
    lines = []
    tables = {k: v for k, v in doc.items()
              if isinstance(v, dict) or (isinstance(v, list) and v and all(isinstance(x, dict) for x in v))}
    for k, v in doc.items():
        if k not in tables:
            lines.append(f"{_key(k)} = {_value(v)}")
    for k, v in tables.items():
        for item in ([v] if isinstance(v, dict) else v):
            lines.append(f"\n[{_key(k)}]" if isinstance(v, dict) else f"\n[[{_key(k)}]]")
            lines += [f"{_key(name)} = {_value(x)}" for name, x in item.items()]
    return "\n".join(lines) + "\n"


def test_the_writer_round_trips_the_paper_scenario():
    assert tomllib.loads(to_toml(PAPER)) == PAPER
    odd = {"a": [1.5, "x\n\u007f", True, {"b": math.inf}], "t": {"n": math.nan}}
    back = tomllib.loads(to_toml(odd))
    assert back["a"][:3] == [1.5, "x\n\u007f", True] and back["a"][3] == {"b": math.inf}
    assert math.isnan(back["t"]["n"])


# --------------------------------------------------------------------------- running the CLI
def _files(root: Path) -> set[str]:
    return {str(p.relative_to(root)) for p in root.rglob("*")}


class Accepted(BaseException):
    """The loader accepted the file: ``formation run`` went on to build the FMUs (a
    BaseException, so that the command line's own error handling does not catch it)."""


def run_bad(text: str | bytes, extra: tuple[str, ...] = ()) -> tuple[int | None, str, str]:
    """``formation run`` on ``text`` in a fresh directory, the FMU build replaced by
    :class:`Accepted`; return (exit status, stdout, stderr), the status None if accepted.
    Unless accepted, assert that nothing was written in that directory."""
    with tempfile.TemporaryDirectory(prefix="fuzz_") as tmp:
        root = Path(tmp)
        data = text.encode("utf-8") if isinstance(text, str) else text
        (root / FILE).write_bytes(data)
        out, err = io.StringIO(), io.StringIO()
        with contextlib.chdir(root), contextlib.redirect_stdout(out), contextlib.redirect_stderr(err), \
                mock.patch.object(cli, "build", side_effect=Accepted):
            try:
                code = cli.main(["run", "--quiet", "--scenario", FILE, "--out", "out", "--fmu-dir", "fmus", *extra])
            except Accepted:
                return None, out.getvalue(), err.getvalue()
        assert _files(root) == {FILE}, f"written besides the scenario: {_files(root) - {FILE}}"
    return code, out.getvalue(), err.getvalue()


def assert_bad_input(text: str | bytes, key: str, extra: tuple[str, ...] = ()) -> str:
    """Exit status 2, one line naming the file and ``key``, no traceback; return the line."""
    code, out, err = run_bad(text, extra)
    lines = err.strip().splitlines()
    assert code is not None, "the loader accepted the file: formation run went on to build the FMUs"
    assert code == 2, (code, err)
    assert len(lines) == 1, err
    assert "Traceback" not in err and out == ""
    assert lines[0].startswith(f"formation: {FILE}: "), lines[0]
    assert f": {key}: expected " in lines[0], (key, lines[0])
    return lines[0]


def mutated(path: tuple, value=None, delete: bool = False) -> dict:
    """A copy of the paper document with ``path`` (table, [index,] key) set or deleted."""
    return changed(PAPER, path, value, delete)


def changed(doc: dict, path: tuple, value=None, delete: bool = False) -> dict:
    """A copy of ``doc`` with ``path`` (table, [index,] key) set or deleted."""
    doc = copy.deepcopy(doc)
    node = doc
    for part in path[:-1]:
        node = node.setdefault(part, {}) if isinstance(part, str) else node[part]
    if delete:
        del node[path[-1]]
    else:
        node[path[-1]] = value
    return doc


def dotted(path: tuple) -> str:
    """``("robots", 1, "name")`` -> ``robots[2].name`` (the loader's 1-based keys)."""
    out = ""
    for part in path:
        out += f"[{part + 1}]" if isinstance(part, int) else (f".{part}" if out else part)
    return out


# --------------------------------------------------------------------------- what each key accepts
def _fields(table: str) -> dict:
    """name -> (kind, length) of a table's keys, from the records the loader reads them into."""
    return {name: (kind.name, kind.length)
            for name, (kind, _) in scenario_module._field_kinds(scenario_module._TABLE_RECORDS[table]).items()}


def _leaf_paths() -> list[tuple[tuple, str, int]]:
    """(path, kind, vector length) of every key of every table the paper document has."""
    leaves = []
    for table, body in PAPER.items():
        items = [(table, i) for i in range(len(body))] if isinstance(body, list) else [(table,)]
        for prefix in items:
            for name, (kind, n) in _fields(table).items():
                leaves.append((prefix + (name,), kind, n))
    return leaves


LEAVES = _leaf_paths()
#: keys that must be > 0 (zero and negative are bad); their vectors none
POSITIVE = {("simulation", "step_size"), ("simulation", "bounding_box_margin"), ("simulation", "max_fallback_time"),
            ("simulation", "stop_time"), *(("robot", f) for f in ("mass", "inertia", "half_track", "wheel_radius",
                                                                  "max_torque", "max_wheel_speed", "body_radius")),
            *(("planner", f) for f in ("xi", "eta", "n", "saturation_distance", "influence", "lookahead",
                                       "cruise_speed", "ramp_time")),
            ("controller", "kp"), ("controller", "kd"), ("obstacles", "radius")}
#: keys that must be >= 0 (negative is bad)
NON_NEGATIVE = {("simulation", "settle_time"), ("robot", "com_offset"), ("planner", "margin"),
                ("noise", "position_std"), ("noise", "heading_std"), ("noise", "wheel_speed_std"),
                ("controller", "kf"), ("controller", "kfd"), ("disturbances", "start")}


def _generic(path: tuple) -> tuple[str, str]:
    return path[0], path[-1]


_finite = st.floats(allow_nan=False, allow_infinity=False, min_value=-1e6, max_value=1e6)
_dates = st.datetimes(min_value=datetime.datetime(1970, 1, 1), max_value=datetime.datetime(2100, 1, 1))
_text = st.text(st.characters(blacklist_categories=("Cs",)), max_size=8)


def wrong_type(kind: str, n: int):
    """A TOML value that a key of this kind does not accept."""
    table = st.dictionaries(st.sampled_from(["a", "b"]), st.integers(), min_size=1, max_size=2)
    strings, bools, dates = _text, st.booleans(), _dates
    if kind == "float":
        return st.one_of(strings, bools, dates, table, st.lists(_finite, max_size=3))
    if kind == "int":
        return st.one_of(strings, bools, dates, table, _finite, st.lists(st.integers(), max_size=2))
    if kind == "bool":
        return st.one_of(strings, st.integers(), _finite, dates, table)
    if kind == "str":
        return st.one_of(st.integers(), _finite, bools, dates, table, st.lists(strings, max_size=2))
    if kind == "points":  # a list of 1 or more points of n numbers
        point = st.lists(_finite, min_size=n, max_size=n)
        bad_point = st.one_of(_finite, strings, bools, st.lists(_finite, max_size=6).filter(lambda v: len(v) != n))
        return st.one_of(_finite, strings, bools, dates, table, st.just([]),
                         st.tuples(st.lists(point, max_size=2), bad_point).map(lambda a: a[0] + [a[1]]))
    assert kind == "vector"
    bad_length = st.lists(_finite, max_size=6).filter(lambda v: len(v) != n)
    bad_element = st.lists(st.one_of(strings, bools), min_size=n, max_size=n)
    return st.one_of(_finite, strings, bools, dates, table, bad_length, bad_element)


# --------------------------------------------------------------------------- the classes of bad input
@FUZZ
@given(st.data())
def test_missing_required_keys(data):
    required = [("robots", i, name) for i in range(len(PAPER["robots"])) for name in ("name", "offset", "initial_pose")]
    required += [("planner", "start"), ("planner", "goal"), ("obstacles", 0, "center"), ("obstacles", 2, "radius"),
                 *(("disturbances", 0, name) for name in ("robot", "start", "stop", "torque"))]
    path = data.draw(st.sampled_from(required + [("planner",), ("robots",)]))
    assert_bad_input(to_toml(mutated(path, delete=True)), dotted(path))


@FUZZ
@given(st.data())
def test_wrong_types(data):
    path, kind, n = data.draw(st.sampled_from(LEAVES))
    value = data.draw(wrong_type(kind, n))
    key = dotted(path)
    if kind == "points" and isinstance(value, list) and value:  # the bad point is the last: named by its place
        key = f"{key}[{len(value)}]"
    assert_bad_input(to_toml(mutated(path, value)), key)


@FUZZ
@given(st.sampled_from([t for t in PAPER if isinstance(PAPER[t], dict)] + ["robots", "obstacles"]),
       st.one_of(st.integers(), _text, st.booleans(), st.lists(st.integers(), min_size=1, max_size=2)))
def test_tables_of_the_wrong_type(table, value):
    entry = table in ("robots", "obstacles") and isinstance(value, list) and value
    assert_bad_input(to_toml(mutated((table,), value)), f"{table}[1]" if entry else table)


@FUZZ
@given(st.data())
def test_nan_and_infinities(data):
    path, kind, n = data.draw(st.sampled_from([leaf for leaf in LEAVES if leaf[1] in ("float", "vector")]))
    bad = data.draw(st.sampled_from([math.nan, math.inf, -math.inf]))
    if kind == "vector":
        value = list(data.draw(st.lists(_finite, min_size=n, max_size=n)))
        value[data.draw(st.integers(0, n - 1))] = bad
    else:
        value = bad
    assert_bad_input(to_toml(mutated(path, value)), dotted(path))


@FUZZ
@given(st.data())
def test_zero_and_negative_sizes(data):
    positive = [leaf for leaf in LEAVES if _generic(leaf[0]) in POSITIVE]
    non_negative = [leaf for leaf in LEAVES if _generic(leaf[0]) in NON_NEGATIVE]
    path, _, _ = data.draw(st.sampled_from(positive + non_negative))
    if _generic(path) in POSITIVE:
        value = data.draw(st.one_of(st.just(0), st.just(0.0), st.just(-0.0), st.integers(max_value=-1),
                                    st.floats(max_value=0.0, allow_nan=False, allow_infinity=False, min_value=-1e300)))
    else:
        value = data.draw(st.one_of(st.integers(max_value=-1),
                                    st.floats(max_value=-1e-300, allow_nan=False, min_value=-1e300)))
    assert_bad_input(to_toml(mutated(path, value)), dotted(path))


def _robot(i: int, name: str, x: float) -> dict:
    return {"name": name, "offset": [0.0, 0.0], "initial_pose": [x, -3.0, 0.0]}


@FUZZ
@given(st.sampled_from(["empty", "too many robots", "too many obstacles"]), st.integers(1, 4))
def test_empty_and_too_long_lists(what, extra):
    if what == "empty":
        doc, key = mutated(("robots",), []), "robots"
        doc.pop("disturbances")
    elif what == "too many robots":
        doc, key = mutated(("robots",), [_robot(i, f"r{i}", 0.5 * i) for i in range(MAX_ROBOTS + extra)]), "robots"
        doc.pop("disturbances")
    else:
        far = [{"center": [50.0 + 2 * i, 50.0], "radius": 0.5} for i in range(MAX_OBSTACLES + extra)]
        doc, key = mutated(("obstacles",), far), "obstacles"
    assert_bad_input(to_toml(doc), key)


@FUZZ
@given(st.data())
def test_duplicate_robot_names(data):
    n = len(PAPER["robots"])
    j = data.draw(st.integers(1, n - 1))
    i = data.draw(st.integers(0, j - 1))
    doc = mutated(("robots", j, "name"), PAPER["robots"][i]["name"])
    line = assert_bad_input(to_toml(doc), f"robots[{j + 1}].name")
    assert f"robots[{i + 1}]" in line


def _inside(center, radius: float, data) -> list[float]:
    """A point strictly inside the disc (at most 99 % of the radius from its centre)."""
    r = data.draw(st.floats(0.0, 0.99)) * radius
    a = data.draw(st.floats(0.0, 2 * math.pi))
    return [center[0] + r * math.cos(a), center[1] + r * math.sin(a)]


@FUZZ
@given(st.data())
def test_robots_inside_obstacles(data):
    obstacles = PAPER["obstacles"]
    i = data.draw(st.integers(0, len(PAPER["robots"]) - 1))
    k = data.draw(st.integers(0, len(obstacles) - 1))
    if data.draw(st.booleans()):  # move the robot into the obstacle (its disc overlapping)
        xy = _inside(obstacles[k]["center"], obstacles[k]["radius"] + BODY, data)
        doc = mutated(("robots", i, "initial_pose"), xy + [data.draw(st.floats(-3.0, 3.0))])
        first = i
    else:  # move the obstacle onto the robot: the first robot it then covers is named
        pose = PAPER["robots"][i]["initial_pose"]
        doc = mutated(("obstacles", k, "center"), _inside(pose, obstacles[k]["radius"] + BODY, data))
        first = min(j for j, r in enumerate(doc["robots"]) for o in doc["obstacles"]
                    if math.dist(r["initial_pose"][:2], o["center"]) < o["radius"] + BODY)
    assert_bad_input(to_toml(doc), f"robots[{first + 1}].initial_pose")


@FUZZ
@given(st.data())
def test_goal_or_start_inside_an_obstacle(data):
    obstacles = PAPER["obstacles"]
    k = data.draw(st.integers(0, len(obstacles) - 1))
    xy = _inside(obstacles[k]["center"], obstacles[k]["radius"], data)
    which = data.draw(st.sampled_from(["goal", "start"]))
    point = xy if which == "goal" else xy + [0.0]
    line = assert_bad_input(to_toml(mutated(("planner", which), point)), f"planner.{which}")
    assert "obstacles[" in line


def test_goal_on_the_start():
    doc = mutated(("planner", "goal"), PAPER["planner"]["start"][:2])
    assert "from the start" in assert_bad_input(to_toml(doc), "planner.goal")


@FUZZ
@given(st.one_of(st.floats(min_value=MAX_STEP_SIZE, max_value=1e300, exclude_min=True),
                 st.integers(min_value=2, max_value=10**30),
                 st.floats(min_value=5e-324, max_value=MIN_STEP_SIZE, exclude_max=True)))
def test_huge_and_tiny_step_sizes(step):
    assert_bad_input(to_toml(mutated(("simulation", "step_size"), step)), "simulation.step_size")


@FUZZ
@given(st.data())
def test_stop_time_shorter_than_one_step_or_too_many_steps(data):
    step = data.draw(st.floats(MIN_STEP_SIZE, MAX_STEP_SIZE))
    if data.draw(st.booleans()):
        stop = data.draw(st.floats(min_value=1e-300, max_value=step, exclude_max=True))
    else:
        stop = data.draw(st.floats(min_value=MAX_STEPS * step * 1.001, max_value=1e300))
    doc = mutated(("simulation", "step_size"), step)
    doc["simulation"]["stop_time"] = stop
    assert_bad_input(to_toml(doc), "simulation.stop_time")


def test_settle_time_or_a_far_goal_giving_too_many_steps():
    assert_bad_input(to_toml(mutated(("simulation", "settle_time"), 1e9)), "simulation.settle_time")
    assert_bad_input(to_toml(mutated(("planner", "goal"), [1e6, 0.0])), "planner.goal")


@FUZZ
@given(st.data())
def test_unknown_keys(data):
    path, _, _ = data.draw(st.sampled_from(LEAVES))
    prefix = path[:-1]
    known = set(_fields(path[0]))
    name = data.draw(st.from_regex(r"[a-z][a-z_]{0,12}", fullmatch=True).filter(lambda k: k not in known))
    assert_bad_input(to_toml(mutated(prefix + (name,), 1.0)), dotted(prefix + (name,)))


@FUZZ
@given(st.one_of(st.binary(max_size=200), _text.map(lambda t: "[planner\n" + t),
                 st.sampled_from(["x = 1\nx = 2\n", "[robot]\nmass = \n", "\xff\xfe", "[[robots]]\nname = 'a\n"])))
def test_unreadable_files(raw):
    code, out, err = run_bad(raw)
    lines = err.strip().splitlines()
    assert code == 2 and len(lines) == 1 and "Traceback" not in err and out == ""
    assert lines[0].startswith(f"formation: {FILE}: ")


@FUZZ
@given(st.integers(0, len(PAPER["robots"]) - 1), st.integers(1, 4))
def test_more_disturbances_on_one_robot_than_its_fmu_takes(i, extra):
    from fmus.robot_fmu import MAX_DISTURBANCES

    assert scenario_module.MAX_DISTURBANCES_PER_ROBOT == MAX_DISTURBANCES
    name = PAPER["robots"][i]["name"]
    windows = [{"robot": name, "start": 1.0 + k, "stop": 1.5 + k, "torque": [0.01, 0.0]}
               for k in range(MAX_DISTURBANCES + extra)]
    assert_bad_input(to_toml(mutated(("disturbances",), windows)), f"disturbances[{MAX_DISTURBANCES + 1}].robot")


@FUZZ
@given(st.sampled_from([[0.0, 1.0], [2000.0, 0], [0, 0]]), st.booleans())
def test_an_nmpc_without_a_torque_weight(r, from_the_command_line):
    """The NMPC's QP needs r > 0 (its FMU refuses r = 0 in its setup, a failed run): bad input."""
    doc = mutated(("controller", "r"), r)
    if from_the_command_line:
        assert_bad_input(to_toml(doc), "controller.r", ("--controller", "nmpc"))
    else:
        doc["controller"]["kind"] = "nmpc"
        assert_bad_input(to_toml(doc), "controller.r")


# --------------------------------------------------------------------------- values from the command line
@FUZZ
@given(st.data())
def test_command_line_step_and_stop_time(data):
    """A --step-size or --stop-time the scenario refuses: one line naming the option and the key."""
    if data.draw(st.booleans()):
        value = data.draw(st.floats(min_value=MAX_STEP_SIZE, max_value=1e300, exclude_min=True))
        option, key = "--step-size", "simulation.step_size"
    else:
        value = data.draw(st.floats(min_value=1e-300, max_value=0.05, exclude_max=True))
        option, key = "--stop-time", "simulation.stop_time"
    code, out, err = run_bad(to_toml(PAPER), (option, repr(value)))
    lines = err.strip().splitlines()
    assert code == 2 and len(lines) == 1 and "Traceback" not in err and out == "", err
    assert lines[0].startswith(f"formation run: {option} {value!r}: expected ")
    assert f"(it sets {key} of {FILE})" in lines[0]


@pytest.mark.parametrize("value", ["nan", "inf", "-1", "0", "abc", "1e999"])
def test_command_line_non_numbers(value):
    code, out, err = run_bad(to_toml(PAPER), ("--stop-time", value))
    assert code == 2 and len(err.strip().splitlines()) == 1 and "--stop-time" in err and "Traceback" not in err


# --------------------------------------------------------------------------- extreme values anywhere
#: the keys the planner reads (most of the work, and most of the ways to break it, is there)
PLANNED = [leaf for leaf in LEAVES if leaf[0][0] in ("robot", "planner")]
_EXTREMES = st.sampled_from([1e300, -1e300, 1e-300, 5e-324, 0.0, -0.0, 10**20, -(10**20), "", [], {}])


@settings(FUZZ, max_examples=15)
@given(st.data())
def test_extreme_values_never_end_in_a_traceback(data):
    """Any extreme value at any key: either bad input (status 2, one line naming the file) or
    accepted (the run would go on to build the FMUs); never an internal error.  Values the
    planner cannot handle (e.g. robot.mass = 1e300) are bad input naming ``planner``."""
    path, _, _ = data.draw(st.sampled_from(PLANNED if data.draw(st.booleans()) else LEAVES))
    code, out, err = run_bad(to_toml(mutated(path, data.draw(_EXTREMES))))
    if code is None:
        return  # accepted
    lines = err.strip().splitlines()
    assert code == 2 and len(lines) == 1 and "Traceback" not in err, err
    assert lines[0].startswith(f"formation: {FILE}: ")


@pytest.mark.parametrize("path, value, reason", [
    (("robot", "mass"), 1e300, "more than 10000 s"),  # the limits force a crawl: refused before timing it
    (("planner", "influence"), 1e300, "planning failed with"),
    (("robot", "wheel_radius"), 1e-300, "more than 10000 s")])
def test_values_the_planner_cannot_handle_are_bad_input(path, value, reason):
    line = assert_bad_input(to_toml(mutated(path, value)), "planner")
    assert reason in line


# --------------------------------------------------------------------------- other commands and options
def test_system_and_report_reject_the_same_file(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text(to_toml(mutated(("robot", "mass"), "heavy")))
    for argv in (["system", "--scenario", str(bad), "--out", str(tmp_path / "x.ssp"), "--fmu-dir", str(tmp_path / "f")],
                 ["report", "--scenario", str(bad), "--out", str(tmp_path / "r"), "--fmu-dir", str(tmp_path / "f")]):
        assert cli.main(argv) == 2
        err = capsys.readouterr().err
        assert len(err.strip().splitlines()) == 1 and f"{bad}: robot.mass: expected" in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad.toml"]


@pytest.mark.parametrize("option", ["--out", "--fmu-dir"])
def test_an_output_directory_that_is_a_file(tmp_path, capsys, option):
    (tmp_path / "taken").write_text("not a directory\n")
    argv = ["run", "--quiet", "--out", str(tmp_path / "out"), "--fmu-dir", str(tmp_path / "fmus")]
    argv[argv.index(option) + 1] = str(tmp_path / "taken" / "sub")
    with mock.patch.object(cli, "build", side_effect=Accepted):
        assert cli.main(argv) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and f"{option} {tmp_path / 'taken' / 'sub'}" in err
    assert "Traceback" not in err


# --------------------------------------------------------------------------- the real terminal
SUBPROCESS_CASES = [
    (mutated(("robot", "mass"), "heavy"), "robot.mass"),
    (mutated(("planner", "goal"), [math.nan, 4.8]), "planner.goal"),
    (mutated(("robots", 1, "initial_pose"), [-1.25, 1.3, 0.0]), "robots[2].initial_pose"),
    (mutated(("simulation", "step_size"), 1e9), "simulation.step_size"),
    (mutated(("robot", "mass"), 1e300), "planner"),
]


@pytest.mark.slow
@pytest.mark.parametrize("doc, key", SUBPROCESS_CASES, ids=[k for _, k in SUBPROCESS_CASES])
def test_no_traceback_reaches_the_terminal(tmp_path, doc, key):
    (tmp_path / FILE).write_text(to_toml(doc), encoding="utf-8")
    done = subprocess.run([sys.executable, "-m", "orchestrator.cli", "run", "--scenario", FILE, "--out", "out",
                           "--fmu-dir", "fmus"], cwd=tmp_path, capture_output=True, text=True, timeout=120,
                          env={**os.environ, "PYTHONPATH": str(REPO)})
    lines = done.stderr.strip().splitlines()
    assert done.returncode == 2 and len(lines) == 1 and "Traceback" not in done.stderr, done.stderr
    assert lines[0].startswith(f"formation: {FILE}: ") and f": {key}: expected " in lines[0]
    assert done.stdout == ""
    assert sorted(p.name for p in tmp_path.iterdir()) == [FILE]
