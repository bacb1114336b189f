"""docs/scenario.md is generated from the schema's records, is current, and names every key of paper.toml."""
import os
import subprocess
import sys
import tomllib
from pathlib import Path

from orchestrator import cli
from orchestrator.scenario import BUILTIN_DIR, _TABLE_RECORDS, table_fields
from orchestrator.scenario_doc import scenario_reference

DOC = Path(__file__).resolve().parents[1] / "docs" / "scenario.md"


def test_docs_scenario_md_is_current():
    # in a fresh process: other tests register extra controller kinds (and their keys) in this one
    fresh = subprocess.run([sys.executable, "-m", "orchestrator.scenario_doc"], capture_output=True, text=True,
                           check=True, env=dict(os.environ, PYTHONPATH=str(DOC.parents[1])), cwd=DOC.parents[1])
    assert DOC.read_text(encoding="utf-8") == fresh.stdout, \
        "docs/scenario.md is stale: python -m orchestrator.scenario_doc --out docs/scenario.md"


def test_every_key_of_the_paper_scenario_and_of_the_schema_is_documented():
    text = scenario_reference()
    paper = tomllib.loads((BUILTIN_DIR / "paper.toml").read_text(encoding="utf-8"))
    for table, value in paper.items():
        header = f"## `[[{table}]]`" if isinstance(value, list) else f"## `[{table}]`"
        assert header in text, header
        section = text.split(header)[1].split("\n## ")[0]
        for entry in value if isinstance(value, list) else [value]:
            for key in entry:
                assert f"| `{key}` |" in section, f"{table}.{key}"
    for table, cls in _TABLE_RECORDS.items():
        for f in table_fields(cls):
            assert f"| `{f.name}` |" in text, f"{table}.{f.name}"


def test_units_and_ranges_come_from_the_definitions():
    text = scenario_reference()
    rows = {line.split("|")[1].strip(): [c.strip() for c in line.split("|")[2:-1]]
            for line in text.splitlines() if line.startswith("| `")}
    assert rows["`inertia`"][:4] == ["a number", "`0.0572`", "kg.m2", "> 0"]  # RobotParams metadata
    assert rows["`com_offset`"][3] == ">= 0"
    assert rows["`kp`"][2] == "1/s2"  # a controller setting's metadata
    assert rows["`xi`"][2] == "1/s"  # PlannerConfig's attribute docstring
    assert rows["`step_size`"][2] == "s" and "from 0.001 to 1" in rows["`step_size`"][4]  # numpydoc, constants
    assert rows["`step_size`"][3] == "[0.001, 1]" and rows["`seed`"][3] == "[0, 2147483647]"  # the checks' ranges
    assert rows["`laguerre_pole`"][3] == "[0, 1)" and rows["`xi`"][3] == "> 0" and rows["`kf`"][3] == ">= 0"
    assert rows["`stop_time`"][1] == "`automatic`" and rows["`name`"][1] == "`required`"


def test_the_schema_command_prints_the_reference(capsys):
    assert cli.main(["scenario", "doc"]) == 0
    assert capsys.readouterr().out == scenario_reference()
