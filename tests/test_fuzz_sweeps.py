"""Fuzzed sweep files through ``formation sweep FILE --out DIR`` (docs/robustness.md, "Bad input").

As tests/test_fuzz_inputs.py does for scenario files: a valid Cartesian sweep
and a valid Monte Carlo sweep (both on the paper's scenario) with one thing
broken; for each: exit status 2, one line on stderr naming the file and the
dotted key, no traceback, nothing on stdout and nothing written (not even the
``--out`` directory).  Only bad files: nothing is simulated (the run itself is
replaced by a sentinel that fails the test if a bad file gets that far).
"""
from __future__ import annotations

import contextlib
import copy
import io
import math
import tempfile
from pathlib import Path
from unittest import mock

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from orchestrator import cli
from orchestrator.studies.sweep import spec as sweep_module
from orchestrator.scenario import MAX_SEED, MAX_STEP_SIZE
from orchestrator.studies.sweep.spec import MAX_RUNS
from test_fuzz_inputs import PAPER, _files, _inside, _text, changed, to_toml

FILE = "fuzzed-sweep.toml"
FUZZ = settings(derandomize=True, database=None, deadline=None, max_examples=20,
                suppress_health_check=[HealthCheck.too_slow])

AXES = {"base": "paper", "seed": 0, "simulation": {"stop_time": 5.0},
        "axes": {"controller": ["fl", "mpc"], "noise_seed": [1, 2], "step_size": [0.05, 0.1],
                 "initial_pose_perturbation": [0.0, 0.05], "obstacle_jitter": [0.0, 0.02],
                 "controller.kp": [2.0, 4.0]}}
MONTE_CARLO = {"base": "paper", "simulation": {"stop_time": 5.0},
               "monte_carlo": {"samples": 4, "seed": 1,
                               "step_size": {"distribution": "choice", "values": [0.05, 0.1]},
                               "controller.kp": {"distribution": "uniform", "low": 2.0, "high": 4.0},
                               "noise_seed": {"distribution": "integers", "low": 0, "high": 9},
                               "obstacle_jitter": {"distribution": "normal", "mean": 0.0, "std": 0.01}}}
#: the float-valued axes of AXES (one number per value)
FLOAT_AXES = ("step_size", "obstacle_jitter", "controller.kp")


class Accepted(BaseException):
    """The sweep file was accepted: ``formation sweep`` went on to run it."""


def run_sweep_cli(text: str | bytes) -> tuple[int | None, str, str]:
    """``formation sweep FILE --out out`` in a fresh directory, the run replaced by
    :class:`Accepted`; (exit status or None if accepted, stdout, stderr)."""
    with tempfile.TemporaryDirectory(prefix="fuzz_sweep_") as tmp:
        root = Path(tmp)
        (root / FILE).write_bytes(text.encode("utf-8") if isinstance(text, str) else text)
        out, err = io.StringIO(), io.StringIO()
        with contextlib.chdir(root), contextlib.redirect_stdout(out), contextlib.redirect_stderr(err), \
                mock.patch.object(cli, "run_sweep", side_effect=Accepted), \
                mock.patch.object(cli, "connect", side_effect=Accepted):
            try:
                code = cli.main(["sweep", FILE, "--out", "out", "--fmu-dir", "fmus", "--quiet"])
            except Accepted:
                return None, out.getvalue(), err.getvalue()
        assert _files(root) == {FILE}, f"written besides the sweep file: {_files(root) - {FILE}}"
    return code, out.getvalue(), err.getvalue()


def assert_bad_sweep(doc_or_text, key: str) -> str:
    text = doc_or_text if isinstance(doc_or_text, (str, bytes)) else to_toml(doc_or_text)
    code, out, err = run_sweep_cli(text)
    lines = err.strip().splitlines()
    assert code is not None, "the sweep file was accepted: formation sweep went on to run it"
    assert code == 2 and len(lines) == 1 and "Traceback" not in err and out == "", (code, err)
    assert lines[0].startswith(f"formation: {FILE}: "), lines[0]
    assert f": {key}: expected " in lines[0], (key, lines[0])
    return lines[0]


def quoted(name: str) -> str:
    return f'"{name}"' if "." in name else name


def test_the_two_valid_sweeps_are_accepted():
    for doc in (AXES, MONTE_CARLO):
        code, _, err = run_sweep_cli(to_toml(doc))
        assert code is None, err


# --------------------------------------------------------------------------- the classes of bad input
@FUZZ
@given(st.sampled_from([(AXES, ("base",), "base"), (AXES, ("axes",), "axes"), (MONTE_CARLO, ("base",), "base"),
                        (MONTE_CARLO, ("monte_carlo", "samples"), "monte_carlo.samples"),
                        (MONTE_CARLO, ("monte_carlo", "seed"), "monte_carlo.seed"),
                        (MONTE_CARLO, ("monte_carlo", "controller.kp", "high"), 'monte_carlo."controller.kp".high'),
                        (MONTE_CARLO, ("monte_carlo", "step_size", "values"), "monte_carlo.step_size.values"),
                        (MONTE_CARLO, ("monte_carlo", "obstacle_jitter", "distribution"),
                         "monte_carlo.obstacle_jitter.distribution")]))
def test_missing_keys(case):
    doc, path, key = case
    assert_bad_sweep(changed(doc, path, delete=True), key)


_wrong_scalars = st.one_of(_text, st.booleans(), st.floats(allow_nan=False, allow_infinity=False),
                           st.dictionaries(st.just("a"), st.integers(), min_size=1, max_size=1))


@FUZZ
@given(st.data())
def test_wrong_types(data):
    where = data.draw(st.sampled_from(["axis value", "axis list", "base", "seed", "samples", "distribution"]))
    if where == "axis value":
        name = data.draw(st.sampled_from(sorted(AXES["axes"])))
        bad = data.draw(st.one_of(_text.filter(lambda t: t not in ("fl", "mpc", "laguerre", "nmpc")),
                                  st.booleans(), st.dictionaries(st.just("a"), st.integers(), min_size=1,
                                                                 max_size=1)))
        if name == "controller":
            bad = data.draw(st.one_of(st.integers(), st.booleans(), st.floats(allow_nan=False)))
        doc, key = changed(AXES, ("axes", name, 1), bad), f"axes.{quoted(name)}[2]"
    elif where == "axis list":
        name = data.draw(st.sampled_from(sorted(AXES["axes"])))
        doc, key = changed(AXES, ("axes", name), data.draw(st.one_of(st.integers(), _text, st.booleans()))), \
            f"axes.{quoted(name)}"
    elif where == "base":
        doc, key = changed(AXES, ("base",), data.draw(st.one_of(st.integers(), st.booleans(), st.just(""),
                                                                 st.lists(st.integers(), max_size=2)))), "base"
    elif where == "seed":
        doc, key = changed(AXES, ("seed",), data.draw(st.one_of(_text, st.booleans(), st.floats()))), "seed"
    elif where == "samples":
        doc, key = changed(MONTE_CARLO, ("monte_carlo", "samples"), data.draw(st.one_of(_text, st.booleans(),
                                                                                         st.floats()))), \
            "monte_carlo.samples"
    else:
        doc, key = changed(MONTE_CARLO, ("monte_carlo", "obstacle_jitter"), data.draw(_wrong_scalars)), \
            "monte_carlo.obstacle_jitter"
    assert_bad_sweep(doc, key)


@FUZZ
@given(st.data())
def test_nan_and_infinities(data):
    bad = data.draw(st.sampled_from([math.nan, math.inf, -math.inf]))
    if data.draw(st.booleans()):
        name = data.draw(st.sampled_from(FLOAT_AXES))
        k = data.draw(st.integers(0, 1))
        doc, key = changed(AXES, ("axes", name, k), bad), f"axes.{quoted(name)}[{k + 1}]"
    else:
        name, field = data.draw(st.sampled_from([("controller.kp", "low"), ("controller.kp", "high"),
                                                 ("obstacle_jitter", "mean"), ("obstacle_jitter", "std")]))
        doc, key = changed(MONTE_CARLO, ("monte_carlo", name, field), bad), f"monte_carlo.{quoted(name)}.{field}"
    assert_bad_sweep(doc, key)


@FUZZ
@given(st.data())
def test_zero_and_negative_sizes(data):
    negative = st.floats(max_value=-1e-300, min_value=-1e300, allow_nan=False)
    where = data.draw(st.sampled_from(["step_size", "controller.kp", "noise_seed", "initial_pose_perturbation",
                                       "obstacle_jitter", "samples", "std", "seed"]))
    if where in ("step_size", "controller.kp"):
        doc = changed(AXES, ("axes", where, 0), data.draw(st.one_of(st.just(0.0), negative)))
        key = f"axes.{quoted(where)}[1]"
    elif where == "noise_seed":
        doc, key = changed(AXES, ("axes", where, 0), data.draw(st.integers(max_value=-1))), "axes.noise_seed[1]"
    elif where in ("initial_pose_perturbation", "obstacle_jitter"):
        doc, key = changed(AXES, ("axes", where, 1), data.draw(negative)), f"axes.{where}[2]"
    elif where == "samples":
        doc, key = changed(MONTE_CARLO, ("monte_carlo", "samples"), data.draw(st.integers(max_value=0))), \
            "monte_carlo.samples"
    elif where == "std":
        doc, key = changed(MONTE_CARLO, ("monte_carlo", "obstacle_jitter", "std"), data.draw(negative)), \
            "monte_carlo.obstacle_jitter.std"
    else:
        doc, key = changed(AXES, ("seed",), data.draw(st.one_of(st.integers(max_value=-1),
                                                                 st.integers(min_value=MAX_SEED + 1)))), "seed"
    assert_bad_sweep(doc, key)


@FUZZ
@given(st.sampled_from(sorted(AXES["axes"]) + ["<axes>", "<robots>", "<values>"]))
def test_empty_lists_and_tables(what):
    if what == "<axes>":
        doc, key = changed(AXES, ("axes",), {}), "axes"
    elif what == "<robots>":
        doc, key = changed(AXES, ("robots",), []), "robots"
    elif what == "<values>":
        doc, key = changed(MONTE_CARLO, ("monte_carlo", "step_size", "values"), []), "monte_carlo.step_size.values"
    else:
        doc, key = changed(AXES, ("axes", what), []), f"axes.{quoted(what)}"
    assert_bad_sweep(doc, key)


@FUZZ
@given(st.data())
def test_duplicates(data):
    what = data.draw(st.sampled_from(["axis value", "robot name", "parameter"]))
    if what == "axis value":
        name = data.draw(st.sampled_from(sorted(AXES["axes"])))
        doc = changed(AXES, ("axes", name), AXES["axes"][name] + [AXES["axes"][name][0]])
        key = f"axes.{quoted(name)}[3]"
    elif what == "robot name":
        robots = copy.deepcopy(PAPER["robots"])
        j = data.draw(st.integers(1, len(robots) - 1))
        robots[j]["name"] = robots[data.draw(st.integers(0, j - 1))]["name"]
        doc, key = changed(AXES, ("robots",), robots), f"robots[{j + 1}].name"
        doc.pop("disturbances", None)
    else:  # two parameters setting one key
        doc = changed(AXES, ("axes", "controller.kind"), ["fl"])
        key = 'axes."controller.kind"'
    assert_bad_sweep(doc, key)


@FUZZ
@given(st.data())
def test_robots_and_goals_inside_obstacles(data):
    obstacles = PAPER["obstacles"]
    k = data.draw(st.integers(0, len(obstacles) - 1))
    body = 0.15
    if data.draw(st.booleans()):
        robots = copy.deepcopy(PAPER["robots"])
        i = data.draw(st.integers(0, len(robots) - 1))
        robots[i]["initial_pose"] = _inside(obstacles[k]["center"], obstacles[k]["radius"] + body, data) + [0.0]
        doc, key = changed(AXES, ("robots",), robots), f"robots[{i + 1}].initial_pose"
    else:
        goal = _inside(obstacles[k]["center"], obstacles[k]["radius"], data)
        doc, key = changed(AXES, ("planner", "goal"), goal), "planner.goal"
    assert_bad_sweep(doc, key)


@FUZZ
@given(st.data())
def test_huge_step_sizes_and_stop_times_shorter_than_one_step(data):
    huge = st.floats(min_value=MAX_STEP_SIZE, max_value=1e300, exclude_min=True)
    what = data.draw(st.sampled_from(["axis", "choice", "override", "stop override", "stop axis"]))
    if what == "axis":
        doc, key = changed(AXES, ("axes", "step_size", 1), data.draw(huge)), "axes.step_size[2]"
    elif what == "choice":
        doc, key = changed(MONTE_CARLO, ("monte_carlo", "step_size", "values", 0), data.draw(huge)), \
            "monte_carlo.step_size.values[1]"
    elif what == "override":
        doc, key = changed(AXES, ("simulation", "step_size"), data.draw(huge)), "simulation.step_size"
        doc["axes"].pop("step_size")
        doc["simulation"].pop("stop_time")  # else a stop time shorter than the step is named first
    elif what == "stop override":
        doc = changed(AXES, ("simulation", "stop_time"), data.draw(st.floats(1e-300, 0.05, exclude_max=True)))
        key = "simulation.stop_time"
    else:
        doc = changed(AXES, ("axes", "simulation.stop_time"), [data.draw(st.floats(1e-300, 0.05, exclude_max=True))])
        key = 'axes."simulation.stop_time"[1]'
    line = assert_bad_sweep(doc, key)
    assert "step" in line


def test_too_many_runs():
    assert_bad_sweep(changed(MONTE_CARLO, ("monte_carlo", "samples"), MAX_RUNS + 1), "monte_carlo.samples")
    axes = {"controller.kp": [1.0 + k for k in range(400)], "controller.kd": [1.0 + k for k in range(300)]}
    assert_bad_sweep(changed(AXES, ("axes",), axes), "axes")


@FUZZ
@given(st.sampled_from(["top", "axis", "distribution", "table"]),
       st.from_regex(r"[a-z][a-z_]{2,10}", fullmatch=True))
def test_unknown_keys_and_parameters(where, name):
    if where == "top":
        known = {"base", "seed", "axes", "monte_carlo"} | set(PAPER)
        if name in known:
            return
        doc, key = changed(AXES, (name,), 1), name
    elif where == "axis":
        if name in sweep_module.parameter_names(sweep_module.load_scenario("paper")):
            return
        doc, key = changed(AXES, ("axes", name), [1]), f"axes.{name}"
    elif where == "distribution":
        if name in ("distribution", "low", "high"):
            return
        doc, key = changed(MONTE_CARLO, ("monte_carlo", "controller.kp", name), 1), f'monte_carlo."controller.kp".{name}'
    else:
        if name in ("step_size", "stop_time", "settle_time", "stepping", "bounding_box_margin", "max_fallback_time"):
            return
        doc, key = changed(AXES, ("simulation", name), 1.0), f"simulation.{name}"
    assert_bad_sweep(doc, key)


@FUZZ
@given(st.one_of(st.binary(max_size=200), st.sampled_from(["base = 'paper'\nbase = 'paper'\n", "[axes\n", "\xff"])))
def test_unreadable_files(raw):
    code, out, err = run_sweep_cli(raw)
    lines = err.strip().splitlines()
    assert code == 2 and len(lines) == 1 and "Traceback" not in err and out == ""
    assert lines[0].startswith(f"formation: {FILE}: ")
