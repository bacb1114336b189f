"""Batch studies: ``formation sweep`` runs many co-simulations on a Dask cluster.

A sweep file (TOML, docs/sweep.md) names a base scenario, may override any of
its tables, and then gives either an ``[axes]`` table (every key a parameter,
every value a list; the runs are the Cartesian product) or a
``[monte_carlo]`` table (``samples``, ``seed`` and one distribution per
parameter)::

    base = "paper"                    # a built-in scenario name or a scenario file
    seed = 0                          # [axes] only: seed of the random perturbations
    [simulation]                      # any scenario table: merged into the base's
    stop_time = 10.0
    [axes]
    controller = ["fl", "mpc"]
    noise_seed = [1, 2, 3]
    initial_pose_perturbation = [0.0, 0.05]

:func:`load_sweep` reads and validates the file and expands it into its runs
(:class:`SweepRun`: a stable id derived from the parameters, the parameter
dict and the concrete, validated :class:`~orchestrator.scenario.Scenario`).
Every problem is a :class:`~orchestrator.scenario.ScenarioError` with a
one-line message ``file: dotted.key: expected ..., got ...``.

:func:`~orchestrator.studies.sweep.run.run_sweep` runs them on a Dask
``LocalCluster`` (one single-threaded worker process per core by default) or on
an existing scheduler, streams one row per finished run into
``DIR/results.csv``, skips runs already recorded there, and writes
``DIR/summary.png`` and ``DIR/summary.md`` (:mod:`orchestrator.studies.sweep.results`).
What runs on a worker is the studies' executor (:mod:`orchestrator.studies.executor`);
the speed-up with the number of workers is measured by :mod:`orchestrator.bench.sweep_bench`.
"""
from __future__ import annotations

import copy
import dataclasses
import difflib
import hashlib
import itertools
import json
import math
import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from controllers import registry

from ...scenario import (BUILTIN_DIR, MAX_SEED, Scenario, ScenarioError, builtin_scenarios, load_scenario, parse_toml,
                         scenario_from_dict, table_fields)

__all__ = [
    "Parameter", "SweepRun", "Sweep", "load_sweep", "sweep_from_text", "parameter_names", "DISTRIBUTIONS",
    "MAX_RUNS",
]

#: most runs one sweep file may expand to (Cartesian product or Monte Carlo samples)
MAX_RUNS = 100_000
#: Monte Carlo distributions and their keys (every key is required)
DISTRIBUTIONS: dict[str, tuple[str, ...]] = {
    "choice": ("values",),
    "constant": ("value",),
    "uniform": ("low", "high"),
    "normal": ("mean", "std"),
    "integers": ("low", "high"),
}
#: the distributions each kind of parameter accepts
_KIND_DISTRIBUTIONS = {
    "str": ("choice", "constant"),
    "bool": ("choice", "constant"),
    "int": ("choice", "constant", "integers"),
    "float": ("choice", "constant", "uniform", "normal"),
    "vector": ("choice", "constant", "uniform", "normal"),
}
#: the top-level keys of a sweep file besides the scenario tables
_SWEEP_KEYS = ("base", "seed", "axes", "monte_carlo")
#: the scenario's tables, in file order (every field of Scenario but its source)
_SCENARIO_TABLES = tuple(f.name for f in dataclasses.fields(Scenario) if f.name != "source")
#: tables that are arrays of tables ([[robots]]): an override replaces the base's array
_ARRAY_TABLES = ("robots", "obstacles", "disturbances")
#: the disturbance a disturbance_* parameter starts from when the scenario has none
#: (the paper's chosen disturbance, on the first robot)
DEFAULT_DISTURBANCE = {"start": 10.0, "stop": 12.0, "torque": [0.1, -0.1]}
#: the stream tags of the perturbation generators (numpy SeedSequence spawn keys)
_ROBOT_STREAM = "perturbation:robots"
_OBSTACLE_STREAM = "perturbation:obstacles"


# =========================================================================== parameters
class _Bad(Exception):
    """A value is not what a parameter accepts; ``expected`` says what is."""

    def __init__(self, expected: str):
        super().__init__(expected)
        self.expected = expected


def _is_number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _finite(value, expected: str) -> float:
    if not _is_number(value):
        raise _Bad(expected)
    try:
        number = float(value)
    except OverflowError:
        raise _Bad(expected) from None
    if not math.isfinite(number):
        raise _Bad(expected)
    return number


def _finite_list(value, n: int, expected: str) -> list[float]:
    if not isinstance(value, (list, tuple)) or len(value) != n:
        raise _Bad(expected)
    return [_finite(v, expected) for v in value]


def _integer(value, lo: int, hi: int, expected: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or not lo <= value <= hi:
        raise _Bad(expected)
    return int(value)


@dataclass(frozen=True)
class Parameter:
    """One sweep parameter (an ``[axes]`` key or a ``[monte_carlo]`` key).

    Attributes
    ----------
    name : str
        Its key in the sweep file, e.g. ``controller`` or ``controller.kp``.
    kind : str
        ``str``, ``bool``, ``int``, ``float`` or ``vector`` (a list of ``length`` numbers);
        decides the Monte Carlo distributions it accepts.
    length : int
        Number of components of a ``vector`` parameter.
    expected : str
        What one value looks like, with its unit (used in error messages and docs/sweep.md).
    check : callable
        ``check(value) -> canonical value``; raises ``_Bad`` for a value it does not accept.
    target : tuple of (str, str) or None
        The scenario table and key the value is written to (None: applied specially).
    random : bool
        Applied with the run's perturbation generator (a failure of the resulting
        scenario is a failed run, not a bad sweep file).
    """

    name: str
    kind: str
    expected: str
    check: Callable
    length: int = 0
    target: tuple[str, str] | None = None
    random: bool = False


def _kinds_expected() -> str:
    return "a controller kind: " + ", ".join(repr(k) for k in registry.kind_names())


def _check_kind(value):
    if not isinstance(value, str) or value not in registry.kind_names():
        raise _Bad(_kinds_expected())
    return value


def _check_bool(value):
    if not isinstance(value, bool):
        raise _Bad("true or false")
    return value


def _check_seed(value):
    return _integer(value, 0, MAX_SEED, f"an integer from 0 to {MAX_SEED}")


def _check_step(value):
    number = _finite(value, "a finite number > 0 [s]")
    if number <= 0:
        raise _Bad("a finite number > 0 [s]")
    return number


def _check_torque(value):
    return _finite_list(value, 2, "a list of 2 finite numbers [tauR, tauL] [N.m]")


def _check_interval(value):
    expected = "a list [start, stop] of 2 finite times with 0 <= start < stop [s]"
    start, stop = _finite_list(value, 2, expected)
    if not 0 <= start < stop:
        raise _Bad(expected)
    return [start, stop]


def _check_robot_name(value):
    if not isinstance(value, str) or not value:
        raise _Bad("the name of a robot of the scenario")
    return value


def _check_pose_perturbation(value):
    expected = ("a distance >= 0 [m], or a list [distance m, heading rad] of 2 finite numbers >= 0")
    if _is_number(value):
        pair = [_finite(value, expected), 0.0]
    else:
        pair = _finite_list(value, 2, expected)
    if min(pair) < 0:
        raise _Bad(expected)
    return pair


def _check_jitter(value):
    number = _finite(value, "a finite distance >= 0 [m]")
    if number < 0:
        raise _Bad("a finite distance >= 0 [m]")
    return number


#: the named parameters (docs/sweep.md lists them with their units)
NAMED_PARAMETERS: dict[str, Parameter] = {p.name: p for p in (
    Parameter("controller", "str", _kinds_expected(), _check_kind, target=("controller", "kind")),
    Parameter("formation_cost", "bool", "true or false", _check_bool, target=("controller", "formation_cost")),
    Parameter("disturbance_torque", "vector", "a list of 2 finite numbers [tauR, tauL] [N.m]", _check_torque, 2),
    Parameter("disturbance_interval", "vector", "a list [start, stop] of 2 finite times with 0 <= start < stop [s]",
              _check_interval, 2),
    Parameter("disturbance_robot", "str", "the name of a robot of the scenario", _check_robot_name),
    Parameter("noise_seed", "int", f"an integer from 0 to {MAX_SEED}", _check_seed, target=("noise", "seed")),
    Parameter("step_size", "float", "a finite number > 0 [s]", _check_step, target=("simulation", "step_size")),
    Parameter("initial_pose_perturbation", "vector",
              "a distance >= 0 [m], or a list [distance m, heading rad] of 2 finite numbers >= 0",
              _check_pose_perturbation, 2, random=True),
    Parameter("obstacle_jitter", "float", "a finite distance >= 0 [m]", _check_jitter, random=True),
    Parameter("perturbation_seed", "int", f"an integer from 0 to {MAX_SEED}", _check_seed),
)}
def _dotted_parameter(name: str, scenario: Scenario) -> Parameter | None:
    """The parameter ``table.field`` of a scenario record (``controller.kp``), or None if there is none."""
    table, _, key = name.partition(".")
    record = getattr(scenario, table, None) if table in _SCENARIO_TABLES else None
    if record is None or not dataclasses.is_dataclass(record) or "." in key:
        return None
    if key not in {f.name for f in table_fields(type(record))}:
        return None
    value = getattr(record, key)
    if isinstance(value, bool):
        kind, length, expected = "bool", 0, "true or false"
    elif isinstance(value, int):
        kind, length, expected = "int", 0, "an integer"
    elif isinstance(value, str):
        kind, length, expected = "str", 0, "a string"
    elif isinstance(value, tuple):
        kind, length, expected = "vector", len(value), f"a list of {len(value)} finite numbers"
    else:  # floats, and None for an automatic value (simulation.stop_time)
        kind, length, expected = "float", 0, "a finite number"

    def check(v, kind=kind, length=length, expected=expected):
        if kind == "float":
            return _finite(v, expected)
        if kind == "vector":
            return _finite_list(v, length, expected)
        if kind == "int":
            if isinstance(v, bool) or not isinstance(v, int):
                raise _Bad(expected)
            return v
        return _check_bool(v) if kind == "bool" else _check_str(v)

    return Parameter(name, kind, expected, check, length, target=(table, key))


def _check_str(value):
    if not isinstance(value, str):
        raise _Bad("a string")
    return value


def parameter_names(scenario: Scenario) -> tuple[str, ...]:
    """Every parameter name a sweep over ``scenario`` accepts: the named ones, then ``table.field``."""
    dotted = []
    for table in _SCENARIO_TABLES:
        record = getattr(scenario, table)
        if dataclasses.is_dataclass(record):
            dotted += [f"{table}.{f.name}" for f in table_fields(type(record))]
    return tuple(NAMED_PARAMETERS) + tuple(dotted)


def _parameter(name: str, scenario: Scenario, file: str, prefix: str) -> Parameter:
    if name in NAMED_PARAMETERS:
        return NAMED_PARAMETERS[name]
    found = _dotted_parameter(name, scenario)
    if found is not None:
        return found
    known = parameter_names(scenario)
    close = difflib.get_close_matches(name, known, n=1)
    hint = f" (did you mean {close[0]!r}?)" if close else ""
    raise ScenarioError(file, f"{prefix}.{_key(name)}",
                        f"a parameter: one of {', '.join(NAMED_PARAMETERS)} or a scenario key such as "
                        f"controller.kp (docs/sweep.md){hint}")


def _key(name) -> str:
    name = str(name)
    return name if re.fullmatch(r"[A-Za-z0-9_-]+", name) else json.dumps(name)


def _flatten_table(table: dict, is_leaf: Callable, prefix: str = "") -> dict:
    """``{"controller": {"kp": [...]}}`` (TOML's unquoted dotted keys) -> ``{"controller.kp": [...]}``;
    ``is_leaf(name, value)`` says which tables are values rather than namespaces."""
    flat = {}
    for name, value in table.items():
        full = f"{prefix}{name}"
        if isinstance(value, dict) and not is_leaf(full, value):
            flat.update(_flatten_table(value, is_leaf, full + "."))
        else:
            flat[full] = value
    return flat


# =========================================================================== the records
@dataclass(frozen=True, eq=False)
class SweepRun:
    """One run of a sweep.

    Attributes
    ----------
    run_id : str
        12 hex digits of the SHA-256 of the canonical JSON of ``params``: stable across
        processes, machines and Python versions (not Python's ``hash()``).
    params : dict
        Parameter name -> value, in the sweep file's order; Monte Carlo runs start with
        ``sample`` (0-based sample index).
    scenario : Scenario or None
        The run's validated scenario; None when the parameters (a perturbation, a
        sampled value) give no valid scenario: then ``error`` says why and the run
        is recorded as failed without being simulated.
    error : str or None
        Why there is no scenario.
    """

    run_id: str
    params: dict
    scenario: Scenario | None
    error: str | None = None


@dataclass(frozen=True, eq=False)
class Sweep:
    """A loaded, validated and expanded sweep file.

    Attributes
    ----------
    path : pathlib.Path
        The sweep file.
    base : str
        The ``base`` key as written.
    base_path : pathlib.Path
        The base scenario file it resolves to.
    scenario : Scenario
        The base scenario with the file's override tables (no parameter applied).
    mode : str
        ``axes`` (Cartesian product) or ``monte_carlo``.
    parameters : tuple of str
        The parameter names, in file order (Monte Carlo: ``sample`` first).
    seed : int
        Seed of the random draws (top-level ``seed`` for axes, ``monte_carlo.seed``).
    samples : int or None
        Monte Carlo sample count (None for axes).
    runs : tuple of SweepRun
        The runs, in product (or sample) order.
    fingerprint : str
        Hash of everything a run's result depends on besides its parameters (the merged
        scenario, the mode, the seed, the parameter names and the distributions):
        ``results.csv`` of a sweep with another fingerprint is not resumed.
    warnings : tuple of str
        Notes on a valid but probably unintended file (e.g. a noise seed swept without noise).
    """

    path: Path
    base: str
    base_path: Path
    scenario: Scenario
    mode: str
    parameters: tuple[str, ...]
    seed: int
    samples: int | None
    runs: tuple[SweepRun, ...]
    fingerprint: str
    warnings: tuple[str, ...] = ()


def _run_id(params: dict) -> str:
    text = json.dumps(params, sort_keys=True, separators=(",", ":"), allow_nan=False)
    return hashlib.sha256(text.encode("utf-8")).hexdigest()[:12]


def _stable_int(text: str) -> int:
    """A 32-bit integer from ``text`` (SHA-256), for SeedSequence spawn keys."""
    return int.from_bytes(hashlib.sha256(text.encode("utf-8")).digest()[:4], "little")


def _generator(seed: int, index: int, stream: str):
    """The NumPy generator of draw ``index`` of ``stream``: PCG64 seeded by
    ``SeedSequence(seed, spawn_key=(index, stable hash of stream))``."""
    return np.random.Generator(np.random.PCG64(np.random.SeedSequence(seed, spawn_key=(index, _stable_int(stream)))))


# =========================================================================== loading
def load_sweep(path: str | os.PathLike) -> Sweep:
    """Read, validate and expand a sweep file.

    Parameters
    ----------
    path : str or path-like
        The sweep TOML file (docs/sweep.md).

    Returns
    -------
    Sweep
        With every run expanded (:attr:`Sweep.runs`).

    Raises
    ------
    ScenarioError
        One line ``file: dotted.key: expected ..., got ...`` for an unreadable file, bad
        TOML, an unknown key or parameter (with a close match suggested), an empty list,
        a wrong type, NaN or infinity, both or neither of ``[axes]`` and ``[monte_carlo]``,
        an unknown distribution, a base scenario that does not exist, an override or a
        parameter value that makes the scenario invalid.  The base file's own errors
        name the base file.
    """
    path = Path(path)
    file = str(path)
    try:
        raw = path.read_bytes()
    except OSError as error:
        raise ScenarioError(file, "<file>", f"a readable sweep file ({error.strerror or error})") from None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as error:
        raise ScenarioError(file, "<file>", f"UTF-8 text (invalid byte at offset {error.start})") from None
    return sweep_from_text(text, path)


def sweep_from_text(text: str, path: str | os.PathLike) -> Sweep:
    """:func:`load_sweep` on the text of a sweep file; ``path`` names it in messages and
    anchors a relative ``base`` path."""
    path = Path(path)
    file = str(path)
    return _Loader(parse_toml(text, file), path).load()


class _Loader:
    """Turns the parsed document of a sweep file into a :class:`Sweep`."""

    def __init__(self, data: dict, path: Path):
        self.data = data
        self.path = path
        self.file = str(path)
        self.warnings: list[str] = []

    # ----------------------------------------------------------------- top level
    def load(self) -> Sweep:
        data = self.data
        for name in data:
            if name not in _SWEEP_KEYS and name not in _SCENARIO_TABLES:
                allowed = _SWEEP_KEYS + _SCENARIO_TABLES
                close = difflib.get_close_matches(str(name), allowed, n=1)
                raise ScenarioError(self.file, _key(name),
                                    "one of the keys base, seed, [axes], [monte_carlo] or a scenario table "
                                    + ", ".join(f"[{t}]" for t in _SCENARIO_TABLES)
                                    + (f" (did you mean {close[0]!r}?)" if close else ""))
        self.base_path = base_path = self._base_path()
        load_scenario(base_path)  # the base file's own errors name the base file
        self.base_dict = parse_toml(base_path.read_text(encoding="utf-8"), str(base_path))
        self.merged = self._merge(self.base_dict, {k: v for k, v in data.items() if k in _SCENARIO_TABLES})
        self.scenario = scenario_from_dict(copy.deepcopy(self.merged), self.file)
        has_axes, has_mc = "axes" in data, "monte_carlo" in data
        if has_axes and has_mc:
            raise ScenarioError(self.file, "monte_carlo", "either an [axes] table or a [monte_carlo] table, not both")
        if not has_axes and not has_mc:
            raise ScenarioError(self.file, "axes", "an [axes] table (Cartesian product) or a [monte_carlo] table "
                                                   "(required table missing)")
        if has_axes:
            seed = data.get("seed", 0)
            if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed <= MAX_SEED:
                raise ScenarioError(self.file, "seed", f"an integer from 0 to {MAX_SEED}", seed)
            return self._axes(seed)
        if "seed" in data:
            raise ScenarioError(self.file, "seed", "no top-level seed with [monte_carlo] (write it in "
                                                   "[monte_carlo] seed)")
        return self._monte_carlo()

    def _base_path(self) -> Path:
        if "base" not in self.data:
            raise ScenarioError(self.file, "base", self._base_expected() + " (required key missing)")
        base = self.data["base"]
        if not isinstance(base, str) or not base.strip():
            raise ScenarioError(self.file, "base", self._base_expected(), base)
        if base in builtin_scenarios():
            return BUILTIN_DIR / f"{base}.toml"
        candidate = Path(base)
        if not candidate.is_absolute():
            candidate = self.path.parent / candidate
        if not candidate.is_file():
            close = difflib.get_close_matches(base, builtin_scenarios(), n=1)
            hint = f"; did you mean {close[0]!r}?" if close else ""
            raise ScenarioError(self.file, "base", self._base_expected() + f" (no file {candidate}{hint})", base)
        return candidate

    @staticmethod
    def _base_expected() -> str:
        names = ", ".join(repr(n) for n in builtin_scenarios()) or "none"
        return f"a built-in scenario name ({names}) or a scenario file (relative to the sweep file)"

    @staticmethod
    def _merge(base: dict, overrides: dict) -> dict:
        """The base document with the override tables: a table is merged key by key, an
        array of tables ([[robots]], [[obstacles]], [[disturbances]]) replaces the base's."""
        merged = copy.deepcopy(base)
        for name, value in overrides.items():
            if isinstance(value, dict) and isinstance(merged.get(name), dict) and name not in _ARRAY_TABLES:
                merged[name] = {**merged[name], **copy.deepcopy(value)}
            else:
                merged[name] = copy.deepcopy(value)
        return merged

    # ----------------------------------------------------------------- parameters
    def _parameters(self, names, prefix: str) -> list[Parameter]:
        params = [_parameter(name, self.scenario, self.file, prefix) for name in names]
        targets: dict[tuple, str] = {}
        for p in params:
            if p.target is not None:
                if p.target in targets:
                    raise ScenarioError(self.file, f"{prefix}.{_key(p.name)}",
                                        f"a parameter not already given (it sets the same key as "
                                        f"{prefix}.{_key(targets[p.target])})")
                targets[p.target] = p.name
        return params

    def _check_value(self, p: Parameter, value, key: str):
        """Structural check of one value, then (for deterministic parameters) the scenario with
        only this value applied, through the scenario's own validation."""
        try:
            canonical = p.check(value)
        except _Bad as bad:
            raise ScenarioError(self.file, key, bad.expected, value) from None
        if not p.random and p.name != "perturbation_seed":
            try:
                _build_scenario(self.merged, {p.name: canonical}, [p], 0, 0, self.file)
            except ScenarioError as error:
                raise ScenarioError(self.file, key, f"a value giving a valid scenario ({error.key}: expected "
                                                    f"{error.expected})", value) from None
        return canonical

    def _fingerprint(self, mode: str, seed: int, params: list[Parameter], extra=None) -> str:
        payload = {"scenario": self.merged, "mode": mode, "seed": seed, "parameters": [p.name for p in params],
                   "distributions": extra}
        text = json.dumps(payload, sort_keys=True, separators=(",", ":"), default=str)
        return hashlib.sha256(text.encode("utf-8")).hexdigest()

    def _warn_noise(self, params: list[Parameter]) -> None:
        n = self.scenario.noise
        names = {p.name for p in params}
        if names & {"noise_seed", "noise.seed"} and not (names & {"noise.position_std", "noise.heading_std",
                                                                    "noise.wheel_speed_std"}) \
                and n.position_std == n.heading_std == n.wheel_speed_std == 0.0:
            self.warnings.append("the noise seed is swept but the scenario has no measurement noise "
                                 "([noise] position_std, heading_std, wheel_speed_std are 0): those runs are identical")

    # ----------------------------------------------------------------- axes
    def _axes(self, seed: int) -> Sweep:
        table = self.data["axes"]
        if not isinstance(table, dict):
            raise ScenarioError(self.file, "axes", "a table [axes] of parameter = [values]", table)
        axes = _flatten_table(table, is_leaf=lambda name, v: False)  # axis values are lists: a table is a namespace
        if not axes:
            raise ScenarioError(self.file, "axes", "at least one parameter = [values]", table)
        params = self._parameters(axes, "axes")
        values: list[list] = []
        for p in params:
            key = f"axes.{_key(p.name)}"
            given = axes[p.name]
            if not isinstance(given, list) or not given:
                raise ScenarioError(self.file, key, f"a non-empty list of values, each {p.expected}", given)
            canon = []
            for k, value in enumerate(given, 1):
                c = self._check_value(p, value, f"{key}[{k}]")
                if c in canon:
                    raise ScenarioError(self.file, f"{key}[{k}]", f"a value not already in the list (it equals "
                                                                  f"{key}[{canon.index(c) + 1}])", value)
                canon.append(c)
            values.append(canon)
        total = math.prod(len(v) for v in values)
        if total > MAX_RUNS:
            raise ScenarioError(self.file, "axes", f"at most {MAX_RUNS} runs in the Cartesian product", total)
        self._warn_noise(params)
        if "perturbation_seed" in axes and not any(p.random for p in params):
            self.warnings.append("perturbation_seed is swept but nothing is perturbed "
                                 "(no initial_pose_perturbation or obstacle_jitter): those runs are identical")
        runs = []
        for combo in itertools.product(*values):
            run_params = {p.name: v for p, v in zip(params, combo)}
            draw = int(run_params.get("perturbation_seed", 0))
            random = _perturbs(run_params)
            try:
                scenario = _build_scenario(self.merged, run_params, params, seed, draw, self.file)
                error = None
            except ScenarioError as exc:
                if not random:
                    raise ScenarioError(self.file, "axes", f"values whose every combination gives a valid scenario "
                                                           f"({exc.key}: expected {exc.expected}) - this one does "
                                                           f"not", run_params) from None
                scenario, error = None, f"the perturbed scenario is invalid: {exc}"
            runs.append(SweepRun(_run_id(run_params), run_params, scenario, error))
        return self._sweep("axes", params, [p.name for p in params], seed, None, runs,
                           self._fingerprint("axes", seed, params))

    # ----------------------------------------------------------------- Monte Carlo
    def _monte_carlo(self) -> Sweep:
        table = self.data["monte_carlo"]
        if not isinstance(table, dict):
            raise ScenarioError(self.file, "monte_carlo", "a table [monte_carlo] with samples, seed and "
                                                          "parameter = { distribution = ... }", table)
        if "samples" not in table:
            raise ScenarioError(self.file, "monte_carlo.samples", f"an integer from 1 to {MAX_RUNS} "
                                                                  "(required key missing)")
        samples = table["samples"]
        if isinstance(samples, bool) or not isinstance(samples, int) or not 1 <= samples <= MAX_RUNS:
            raise ScenarioError(self.file, "monte_carlo.samples", f"an integer from 1 to {MAX_RUNS}", samples)
        if "seed" not in table:
            raise ScenarioError(self.file, "monte_carlo.seed", f"an integer from 0 to {MAX_SEED} "
                                                               "(required key missing)")
        seed = table["seed"]
        if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed <= MAX_SEED:
            raise ScenarioError(self.file, "monte_carlo.seed", f"an integer from 0 to {MAX_SEED}", seed)
        specs = _flatten_table({k: v for k, v in table.items() if k not in ("samples", "seed")},
                               is_leaf=lambda name, v: "distribution" in v
                               or not all(isinstance(x, dict) for x in v.values()))
        if not specs:
            raise ScenarioError(self.file, "monte_carlo", "at least one parameter = { distribution = ... } "
                                                          "besides samples and seed")
        params = self._parameters(specs, "monte_carlo")
        for p in params:
            if p.name == "perturbation_seed":
                raise ScenarioError(self.file, "monte_carlo.perturbation_seed",
                                    "no perturbation_seed in [monte_carlo] (every sample draws its own "
                                    "perturbations)")
        dists = {p.name: self._distribution(p, specs[p.name]) for p in params}
        self._warn_noise(params)
        runs = []
        for i in range(samples):
            run_params: dict = {"sample": i}
            problem = None
            for p in params:
                value = _draw(dists[p.name], _generator(seed, i, p.name))
                try:
                    run_params[p.name] = p.check(value)
                except _Bad as bad:
                    run_params[p.name] = _plain(value)
                    problem = problem or (f"{self.file}: monte_carlo.{_key(p.name)}: sample {i} drew "
                                          f"{_plain(value)!r}, expected {bad.expected}")
            scenario = None
            if problem is None:
                try:
                    scenario = _build_scenario(self.merged, run_params, params, seed, i, self.file)
                except ScenarioError as exc:
                    problem = f"the sampled scenario is invalid: {exc}"
            runs.append(SweepRun(_run_id(run_params), run_params, scenario, problem))
        return self._sweep("monte_carlo", params, ["sample"] + [p.name for p in params], seed, samples, runs,
                           self._fingerprint("monte_carlo", seed, params, dists))

    def _distribution(self, p: Parameter, spec) -> dict:
        key = f"monte_carlo.{_key(p.name)}"
        if not isinstance(spec, dict):
            raise ScenarioError(self.file, key, "a distribution table { distribution = ..., ... }", spec)
        allowed = _KIND_DISTRIBUTIONS[p.kind]
        if "distribution" not in spec:
            raise ScenarioError(self.file, f"{key}.distribution", "one of " + ", ".join(repr(d) for d in allowed)
                                + " (required key missing)")
        name = spec["distribution"]
        if not isinstance(name, str) or name not in DISTRIBUTIONS:
            close = difflib.get_close_matches(str(name), DISTRIBUTIONS, n=1)
            raise ScenarioError(self.file, f"{key}.distribution", "one of " + ", ".join(repr(d) for d in DISTRIBUTIONS)
                                + (f" (did you mean {close[0]!r}?)" if close else ""), name)
        if name not in allowed:
            raise ScenarioError(self.file, f"{key}.distribution", f"one of {', '.join(repr(d) for d in allowed)} "
                                                                  f"for a {p.kind} parameter", name)
        keys = DISTRIBUTIONS[name]
        for k in spec:
            if k != "distribution" and k not in keys:
                close = difflib.get_close_matches(str(k), keys, n=1)
                raise ScenarioError(self.file, f"{key}.{_key(k)}", f"one of the keys distribution, {', '.join(keys)} "
                                    f"of a {name!r} distribution" + (f" (did you mean {close[0]!r}?)" if close else ""))
        for k in keys:
            if k not in spec:
                raise ScenarioError(self.file, f"{key}.{k}", f"the {k!r} of a {name!r} distribution "
                                                             "(required key missing)")
        dist: dict = {"distribution": name, "kind": p.kind, "length": p.length}
        if name == "choice":
            values = spec["values"]
            if not isinstance(values, list) or not values:
                raise ScenarioError(self.file, f"{key}.values", f"a non-empty list of values, each {p.expected}",
                                    values)
            dist["values"] = [self._check_value(p, v, f"{key}.values[{k}]") for k, v in enumerate(values, 1)]
        elif name == "constant":
            dist["value"] = self._check_value(p, spec["value"], f"{key}.value")
        elif name == "integers":
            lo, hi = spec["low"], spec["high"]
            for k, v in (("low", lo), ("high", hi)):
                if isinstance(v, bool) or not isinstance(v, int) or abs(v) > 2**53:
                    raise ScenarioError(self.file, f"{key}.{k}", "an integer", v)
            if lo > hi:
                raise ScenarioError(self.file, f"{key}.high", f"an integer >= low ({lo})", hi)
            for k, v in (("low", lo), ("high", hi)):  # both ends valid values: every draw is
                self._check_value(p, v, f"{key}.{k}")
            dist.update(low=lo, high=hi)
        else:
            a_name, b_name = keys
            n = p.length if p.kind == "vector" else 0
            a = self._numbers(spec[a_name], n, f"{key}.{a_name}")
            b = self._numbers(spec[b_name], n, f"{key}.{b_name}")
            if name == "uniform" and any(lo > hi for lo, hi in zip(a, b)):
                raise ScenarioError(self.file, f"{key}.high", f"numbers >= low ({_plain(spec['low'])})", spec["high"])
            if name == "uniform":  # both ends valid values (a draw between them may still fail, e.g. start > stop)
                for k, v in (("low", a), ("high", b)):
                    self._check_value(p, v if p.kind == "vector" else v[0], f"{key}.{k}")
            if name == "normal" and any(s < 0 for s in b):
                raise ScenarioError(self.file, f"{key}.std", "finite numbers >= 0", spec["std"])
            dist.update({a_name: a, b_name: b})
        return dist

    def _numbers(self, value, n: int, key: str) -> list[float]:
        """A finite number (broadcast to the ``n`` components of a vector parameter) or a list of ``n``."""
        expected = "a finite number" if n == 0 else f"a finite number or a list of {n} finite numbers"
        try:
            if _is_number(value):
                return [_finite(value, expected)] * max(n, 1)
            if n and isinstance(value, list):
                return _finite_list(value, n, expected)
        except _Bad:
            pass
        raise ScenarioError(self.file, key, expected, value)

    # ----------------------------------------------------------------- result
    def _sweep(self, mode, params, columns, seed, samples, runs, fingerprint) -> Sweep:
        ids = [r.run_id for r in runs]
        if len(set(ids)) != len(ids):  # pragma: no cover  (12 hex digits of SHA-256 of distinct parameters)
            raise RuntimeError("two runs of the sweep got the same id")
        return Sweep(path=self.path, base=self.data["base"], base_path=self.base_path, scenario=self.scenario,
                     mode=mode, parameters=tuple(columns), seed=seed, samples=samples, runs=tuple(runs),
                     fingerprint=fingerprint, warnings=tuple(self.warnings))


def _plain(value):
    """``value`` with NumPy numbers and tuples turned into plain floats and lists."""
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if hasattr(value, "item") and not isinstance(value, (str, bytes)):
        return value.item()
    return value


def _draw(dist: dict, rng):
    """One value of a Monte Carlo distribution, from ``rng`` (only ``random()`` and
    ``standard_normal()`` are used, whose streams NumPy keeps stable)."""
    name = dist["distribution"]
    if name == "constant":
        return copy.deepcopy(dist["value"])
    if name == "choice":
        values = dist["values"]
        return copy.deepcopy(values[min(int(rng.random() * len(values)), len(values) - 1)])
    if name == "integers":
        span = dist["high"] - dist["low"] + 1
        return dist["low"] + min(int(rng.random() * span), span - 1)
    n = len(dist["low"] if name == "uniform" else dist["mean"])
    if name == "uniform":
        u = rng.random(n)
        drawn = [lo + (hi - lo) * float(x) for lo, hi, x in zip(dist["low"], dist["high"], u)]
    else:
        z = rng.standard_normal(n)
        drawn = [m + s * float(x) for m, s, x in zip(dist["mean"], dist["std"], z)]
    return drawn if dist["kind"] == "vector" else drawn[0]


def _perturbs(params: dict) -> bool:
    pose = params.get("initial_pose_perturbation", [0.0, 0.0])
    return any(v > 0 for v in pose) or params.get("obstacle_jitter", 0.0) > 0


def _build_scenario(merged: dict, params: dict, parameters: list[Parameter], seed: int, draw: int,
                    file: str) -> Scenario:
    """The scenario of one run: the merged document with every parameter applied, validated
    by :func:`orchestrator.scenario.scenario_from_dict`.

    Perturbations (``initial_pose_perturbation``, ``obstacle_jitter``) take their random
    directions from :func:`_generator` ``(seed, draw, stream)``: they depend on the seed and
    the draw index only (``perturbation_seed`` for axes, the sample for Monte Carlo), not on
    the other parameters, so every controller of a sweep meets the same perturbed starts.
    """
    data = copy.deepcopy(merged)
    by_name = {p.name: p for p in parameters}
    for name, value in params.items():
        p = by_name.get(name)
        if p is None or p.random:
            continue
        if p.target is not None:
            table, key = p.target
            data[table] = dict(data.get(table, {}))
            data[table][key] = copy.deepcopy(value)
        elif name.startswith("disturbance_"):
            _set_disturbance(data, name, value)
    pose = params.get("initial_pose_perturbation")
    if pose is not None:
        distance, heading = pose
        robots = [dict(r) if isinstance(r, dict) else r for r in data.get("robots", [])]
        u = _generator(seed, draw, _ROBOT_STREAM).random((len(robots), 2))
        for robot, (a, s) in zip(robots, u):
            if isinstance(robot, dict) and isinstance(robot.get("initial_pose"), list) \
                    and len(robot["initial_pose"]) == 3 and all(_is_number(v) for v in robot["initial_pose"]):
                x, y, phi = (float(v) for v in robot["initial_pose"])
                angle = 2.0 * math.pi * float(a)
                robot["initial_pose"] = [x + distance * math.cos(angle), y + distance * math.sin(angle),
                                         phi + (heading if s < 0.5 else -heading)]
        data["robots"] = robots
    jitter = params.get("obstacle_jitter")
    if jitter is not None:
        obstacles = [dict(o) if isinstance(o, dict) else o for o in data.get("obstacles", [])]
        u = _generator(seed, draw, _OBSTACLE_STREAM).random(len(obstacles))
        for obstacle, a in zip(obstacles, np.atleast_1d(u)):
            if isinstance(obstacle, dict) and isinstance(obstacle.get("center"), list) \
                    and len(obstacle["center"]) == 2 and all(_is_number(v) for v in obstacle["center"]):
                cx, cy = (float(v) for v in obstacle["center"])
                angle = 2.0 * math.pi * float(a)
                obstacle["center"] = [cx + jitter * math.cos(angle), cy + jitter * math.sin(angle)]
        data["obstacles"] = obstacles
    return scenario_from_dict(data, file)


def _set_disturbance(data: dict, name: str, value) -> None:
    """Write a disturbance_* value into the first [[disturbances]] entry (made from
    :data:`DEFAULT_DISTURBANCE` on the first robot when the scenario has none)."""
    disturbances = list(data.get("disturbances") or [])
    if not disturbances:
        robots = data.get("robots") or [{}]
        disturbances = [{"robot": robots[0].get("name", "") if isinstance(robots[0], dict) else "",
                         **copy.deepcopy(DEFAULT_DISTURBANCE)}]
    first = dict(disturbances[0]) if isinstance(disturbances[0], dict) else {}
    if name == "disturbance_torque":
        first["torque"] = list(value)
    elif name == "disturbance_interval":
        first["start"], first["stop"] = value
    else:
        first["robot"] = value
    disturbances[0] = first
    data["disturbances"] = disturbances
