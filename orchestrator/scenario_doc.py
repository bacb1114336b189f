"""The scenario file reference (``docs/scenario.md``), generated from the schema's own records.

Every table of a scenario file is read into a record (:data:`orchestrator.scenario._TABLE_RECORDS`);
:func:`scenario_reference` lists each table's keys with what those records say of them:

- the TOML type, from the field's annotation and default (what the loader accepts);
- the default (the field's default; "required" without one);
- the range: the :class:`wmr.config.Range` in the field's metadata, the one its record's check reads
  ("-": any value of the type);
- the unit and the meaning: the field's metadata (``unit``, ``description``:
  :class:`wmr.params.RobotParams`, the controllers' settings made with
  :func:`controllers.settings.setting`), else its attribute docstring (``PlannerConfig``),
  else its entry in the class docstring's ``Attributes`` section, whose ``[unit]`` is the unit.

``python -m orchestrator.scenario_doc`` (or ``formation scenario doc``) prints it; ``--out FILE``
writes it; ``tests/test_scenario_doc.py`` checks that docs/scenario.md is current.
"""
from __future__ import annotations

import argparse
import ast
import dataclasses
import functools
import inspect
import re
import sys
import textwrap
from pathlib import Path

from wmr.config import ABSENT
from wmr.obstacles import MAX_MOVING

from .scenario import _ARRAYS, _TABLE_RECORDS, MAX_OBSTACLES, MAX_ROBOTS, _kind_of, table_fields

__all__ = ["scenario_reference", "field_doc", "main"]

_UNIT = re.compile(r"\[([^\]]+)\]")
#: what each table is (the loader's rules on the whole table)
_TABLES = {
    "simulation": "The co-simulation: communication step, stop time, stepping, sanity guards.",
    "robot": "The robots' physical parameters and limits (paper Tables 1 and 4), shared by every robot.",
    "robots": f"One table per robot, 1 to {MAX_ROBOTS} (required).",
    "planner": "The virtual centre's planner: start and goal (required), the artificial potential field and timing.",
    "obstacles": (f"Discs, 0 to {MAX_OBSTACLES}: fixed (paper Table 3; `center`, `radius` alone) or moving, at most "
                  f"{MAX_MOVING} (with `velocity`, or `waypoints` and `speed`; each an Obstacle FMU in the system)."),
    "disturbances": "Torques added to one robot's wheels over [start, stop); at most 4 per robot.",
    "noise": "Seeded Gaussian measurement noise of the robot FMUs.",
    "controller": "The controller kind, the common settings and every kind's tuning keys (one flat table).",
    "estimator": "The state estimator between each robot's measured outputs and its controllers (`kind = \"none\"`: "
                 "none, the controllers read the measurements) and the noise model it assumes.",
}


@functools.cache
def _attribute_docstrings(cls) -> dict[str, str]:
    """``name -> docstring`` of the string literals written right after each field (PlannerConfig's style)."""
    try:
        tree = ast.parse(textwrap.dedent(inspect.getsource(cls)))
    except (OSError, TypeError, SyntaxError):
        return {}
    body = tree.body[0].body if tree.body and isinstance(tree.body[0], ast.ClassDef) else []
    docs = {}
    for node, after in zip(body, body[1:]):
        if (isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name) and isinstance(after, ast.Expr)
                and isinstance(after.value, ast.Constant) and isinstance(after.value.value, str)):
            docs[node.target.id] = " ".join(after.value.value.split())
    return docs


@functools.cache
def _numpydoc_attributes(cls) -> dict[str, str]:
    """``name -> description`` from the ``Attributes`` section of the class docstring."""
    lines = (inspect.getdoc(cls) or "").splitlines()
    try:
        start = next(i for i, line in enumerate(lines) if line.strip() == "Attributes") + 2
    except StopIteration:
        return {}
    docs: dict[str, list[str]] = {}
    names: list[str] = []
    for line in lines[start:]:
        if not line.strip():
            continue
        if not line.startswith(" "):
            if ":" not in line:  # the next section's heading
                break
            names = [n.strip() for n in line.split(":")[0].split(",")]
            for n in names:
                docs[n] = []
        else:
            for n in names:
                docs[n].append(line.strip())
    return {k: " ".join(v) for k, v in docs.items() if v}


def field_doc(cls, f: dataclasses.Field, owner=None) -> dict:
    """What the records say of one key: ``type``, ``default``, ``unit``, ``range``, ``description``.

    Parameters
    ----------
    cls : type
        The record class whose table holds the key (for its type).
    f : dataclasses.Field
    owner : type, optional
        The class that declares the field (default ``cls``; the controllers' settings classes
        declare the ``[controller]`` table's tuning keys).
    """
    owner = owner or cls
    meta = dict(f.metadata)
    text = meta.get("description") or ""
    for source in (_attribute_docstrings, _numpydoc_attributes):
        if not text:
            for klass in getattr(owner, "__mro__", (owner,)):
                text = source(klass).get(f.name, "") if dataclasses.is_dataclass(klass) else ""
                if text:
                    break
    text = _resolve(text, owner)
    unit = meta.get("unit")
    if unit is None and _kind_of(owner, f).name != "str":
        match = _UNIT.search(text)
        unit = match.group(1) if match else ""
    if f.default is not dataclasses.MISSING:
        default = meta.get(ABSENT, "automatic") if f.default is None else _value(f.default)
    elif f.default_factory is not dataclasses.MISSING:
        default = _value(f.default_factory())
    else:
        default = "required"
    return {"type": _kind_of(owner, f).describe(), "default": default, "unit": unit or "-",
            "range": "-" if meta.get("range") is None else str(meta["range"]), "description": text}


def _resolve(text: str, owner) -> str:
    """Docstring markup made plain: ``:data:`NAME``` becomes the constant's value, roles and backquotes go."""
    module = sys.modules.get(getattr(owner, "__module__", ""), None)

    def constant(match):
        value = getattr(module, match.group(1), None)
        return f"{value:g}" if isinstance(value, float) else str(value) if value is not None else match.group(1)

    text = re.sub(r":data:`~?([\w.]+)`", constant, text)
    text = re.sub(r":\w+:`~?([^`]+)`", r"\1", text)
    return text.replace("``", "`")


def _value(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, tuple):
        return "[" + ", ".join(_value(v) for v in value) + "]"
    if isinstance(value, str):
        return f'"{value}"'
    return f"{value:g}" if isinstance(value, float) else str(value)


def _owner(cls, f: dataclasses.Field):
    """The dataclass that declares ``f`` among the [controller] table's sources (for its docs and type)."""
    from controllers import registry

    if not hasattr(cls, "table_fields"):
        return cls
    for kind in registry.kinds():
        if any(g is f for g in kind.tuning()):
            return kind.settings
    return registry._Common


def _cell(text: str) -> str:
    return " ".join(str(text).split()).replace("|", "\\|")


def scenario_reference() -> str:
    """The whole reference as Markdown (what docs/scenario.md holds)."""
    out = ["# Scenario files: every key", "",
           "<!-- generated by `python -m orchestrator.scenario_doc --out docs/scenario.md`; do not edit -->", "",
           "A scenario is a TOML file of the tables below. Every key is optional and takes its default, except "
           "the `[[robots]]` entries and `[planner] start` and `goal`. The built-in `paper` scenario is "
           "`orchestrator/scenarios/paper.toml`. Each row is generated from the record the table is read into: "
           "type, default, unit and meaning come from the field's definition (metadata or docstring); the loader "
           "checks every value and names the key of the first bad one (`file: table.key: expected ...`).", ""]
    for table, cls in _TABLE_RECORDS.items():
        header = f"[[{table}]]" if table in _ARRAYS else f"[{table}]"
        out += [f"## `{header}`", "", _TABLES.get(table, ""), "",
                f"Read into `{cls.__module__}.{cls.__qualname__}`.", "",
                "| key | type | default | unit | range | meaning |", "|---|---|---|---|---|---|"]
        for f in table_fields(cls):
            if not f.init:
                continue
            d = field_doc(cls, f, _owner(cls, f))
            out.append(f"| `{f.name}` | {d['type']} | `{d['default']}` | {_cell(d['unit'])} | {_cell(d['range'])} | "
                       f"{_cell(d['description'])} |")
        out.append("")
    return "\n".join(out)


def main(argv=None) -> int:
    """``python -m orchestrator.scenario_doc [--out FILE]``: print or write the reference."""
    ap = argparse.ArgumentParser(prog="python -m orchestrator.scenario_doc", description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, help="write it into this file (default: print it)")
    args = ap.parse_args(argv)
    text = scenario_reference()
    if args.out is None:
        sys.stdout.write(text)
    else:
        args.out.write_text(text, encoding="utf-8")
        print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
