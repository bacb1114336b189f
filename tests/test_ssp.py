"""SSP export and import: the SSD is well formed and self-consistent, parameter bindings round-trip
through our reader, and ``formation run --system`` reproduces ``formation run``."""
from __future__ import annotations

import json
import re
import zipfile
from pathlib import Path
from xml.etree.ElementTree import fromstring

import numpy as np
import pyssp_standard as pyssp
import pytest
from fmpy import read_model_description
from xmlschema import XMLSchemaValidationError

from orchestrator import cli
from orchestrator.cosim.master import ComponentSpec
from orchestrator.results.metrics import RunTable
from orchestrator.pipeline import run_ssp
from orchestrator.scenario import load_scenario
from orchestrator.cosim.ssp import (NS, OVERRIDES_RESOURCE, PARAMETER_SET, SCENARIO_RESOURCE, SSD_FILE, read_ssp,
                              recorded_outputs, write_scenario_ssp, write_ssp)
from orchestrator.cosim.system import build_system

pytestmark = pytest.mark.integration

CONTROLLERS = ("fl", "mpc", "laguerre", "nmpc")
SHORT = "1"  # s: stop time of the runs compared here
PY_TYPES = {"Real": float, "Integer": int, "Boolean": bool, "String": str}
#: wall-clock measurements, the only columns that differ between two runs of one system
WALL_CLOCK = re.compile(r"\.solve_time$")


def q(tag: str) -> str:
    prefix, local = tag.split(":")
    return f"{{{NS[prefix]}}}{local}"


@pytest.fixture(scope="module")
def paper_ssp(fmu_dir, tmp_path_factory):
    """The paper scenario (fl) as written by ``formation system --stop-time 1``."""
    path = tmp_path_factory.mktemp("ssp") / "paper.ssp"
    assert cli.main(["system", "--quiet", "--stop-time", SHORT, "--fmu-dir", str(fmu_dir), "--out", str(path)]) == 0
    return path


def ssd_root(path: Path):
    with zipfile.ZipFile(path) as z:
        return fromstring(z.read(SSD_FILE)), z.read(SSD_FILE).decode("utf-8"), set(z.namelist())


def test_ssd_is_well_formed(paper_ssp):
    root, text, names = ssd_root(paper_ssp)
    assert root.tag == q("ssd:SystemStructureDescription") and root.get("version") == "1.0"
    for prefix in ("ssd", "ssc", "ssv", "osp"):  # libcosim and ecos match these literal prefixes
        assert f'xmlns:{prefix}="{NS[prefix]}"' in text
    system = root.find("ssd:System", NS)
    assert system.find("ssd:Connectors", NS) is None  # flat: no system-level connectors
    components = system.findall("ssd:Elements/ssd:Component", NS)
    assert [c.get("name") for c in components][:4] == ["planner", "robot1", "robot2", "robot3"]
    for c in components:
        assert c.get("source") in names and c.get("source").startswith("resources/")
        psets = c.findall("ssd:ParameterBindings/ssd:ParameterBinding/ssd:ParameterValues/ssv:ParameterSet", NS)
        assert [p.get("name") for p in psets] == [PARAMETER_SET]
    exp = root.find("ssd:DefaultExperiment", NS)
    assert float(exp.get("startTime")) == 0.0 and float(exp.get("stopTime")) == float(SHORT)
    algo = exp.find("ssd:Annotations/ssc:Annotation/osp:Algorithm/osp:FixedStepAlgorithm", NS)
    assert float(algo.get("baseStepSize")) == 0.05
    assert {SCENARIO_RESOURCE, OVERRIDES_RESOURCE} <= names


def test_every_connection_endpoint_is_a_declared_typed_connector(paper_ssp, tmp_path):
    root, _, _ = ssd_root(paper_ssp)
    ssp = read_ssp(paper_ssp, tmp_path)
    fmu_types = {c.name: {v.name: v.type for v in read_model_description(str(c.fmu)).modelVariables}
                 for c in ssp.components}
    connectors = {}
    for comp in root.findall("ssd:System/ssd:Elements/ssd:Component", NS):
        for con in comp.findall("ssd:Connectors/ssd:Connector", NS):
            typed = [child.tag for child in con if child.tag.startswith(f"{{{NS['ssc']}}}")]
            assert len(typed) == 1, f"{comp.get('name')}.{con.get('name')}: needs one ssc: type child"
            connectors[(comp.get("name"), con.get("name"))] = (con.get("kind"), typed[0].rsplit("}", 1)[1])
    for (comp, var), (kind, type_name) in connectors.items():
        assert fmu_types[comp][var] == type_name, f"{comp}.{var}"
    links = root.findall("ssd:System/ssd:Connections/ssd:Connection", NS)
    assert len(links) == len(ssp.connections) > 0
    for link in links:
        start = connectors[(link.get("startElement"), link.get("startConnector"))]
        end = connectors[(link.get("endElement"), link.get("endConnector"))]
        assert start[0] == "output" and end[0] == "input" and start[1] == end[1]


def _extract_ssd(ssp: Path, folder: Path) -> Path:
    with zipfile.ZipFile(ssp) as z:
        path = folder / SSD_FILE
        path.write_bytes(z.read(SSD_FILE))
    return path


@pytest.mark.parametrize("kind", [k if k == "fl" else pytest.param(k, marks=pytest.mark.slow) for k in CONTROLLERS])
def test_every_ssd_we_write_passes_the_ssp_schema(built_fmus, tmp_path, kind):
    """pyssp-standard checks the SSD against the SSP 1.0 schemas (xmlschema); it does fail a
    document that breaks them (an unknown connector kind)."""
    s = load_scenario("paper").with_overrides(controller_kind=kind)
    ssd = _extract_ssd(write_scenario_ssp(tmp_path / f"{kind}.ssp", s, built_fmus, 1.0), tmp_path)
    pyssp.SSD(ssd, mode="r").__check_compliance__()
    broken = tmp_path / "broken.ssd"
    broken.write_text(ssd.read_text(encoding="utf-8").replace('kind="output"', 'kind="sideways"', 1), encoding="utf-8")
    with pytest.raises(XMLSchemaValidationError, match="sideways"):
        pyssp.SSD(broken, mode="r").__check_compliance__()


def test_an_independent_reader_reads_what_we_wrote(paper_ssp, tmp_path):
    """pyssp-standard's reader against ours: components, sources, connectors, connections, every
    parameter value (pyssp gives the value texts: a Real parses to exactly our double) and
    the experiment."""
    ours = read_ssp(paper_ssp)
    theirs = pyssp.SSD(_extract_ssd(paper_ssp, tmp_path), mode="r")
    assert [(e.name, e.source) for e in theirs.system.elements] == [(c.name, ours.sources[c.name])
                                                                   for c in ours.components]
    for element, comp in zip(theirs.system.elements, ours.components):
        assert [(k.name, k.kind, type(k.type_).__name__.removeprefix("Type")) for k in element.connectors] == [
            (k.name, k.kind, k.type) for k in ours.connectors[comp.name]]
        values = {}
        for binding in element.parameter_bindings or []:
            assert binding.ssv.name == PARAMETER_SET
            for p in binding.ssv.parameters:
                values[p["name"]] = (p["type_name"], p["type_value"].parameter["value"])
        assert values.keys() == comp.parameters.keys(), comp.name
        for name, value in comp.parameters.items():
            type_name, text = values[name]
            assert PY_TYPES[type_name] is type(value), f"{comp.name}.{name}"
            parsed = {"Real": float, "Integer": int, "Boolean": lambda v: v == "true", "String": str}[type_name](text)
            assert parsed == value, f"{comp.name}.{name}"
    assert [(c.start_element, c.start_connector, c.end_element, c.end_connector)
            for c in theirs.system.connections] == [(c.src, c.src_var, c.dst, c.dst_var) for c in ours.connections]
    assert (theirs.default_experiment.start_time, theirs.default_experiment.stop_time) == (
        ours.start_time, ours.stop_time)


@pytest.mark.slow
@pytest.mark.parametrize("kind", CONTROLLERS)
def test_parameter_bindings_round_trip(built_fmus, tmp_path, kind):
    s = load_scenario("paper").with_overrides(controller_kind=kind)
    system = build_system(s, built_fmus)
    path = write_scenario_ssp(tmp_path / f"{kind}.ssp", s, built_fmus, 3.0)
    back = read_ssp(path, tmp_path / "x")
    assert [c.name for c in back.components] == [c.name for c in system.components]
    for want, got in zip(system.components, back.components):
        assert Path(got.fmu).name == Path(want.fmu).name and Path(got.fmu).is_file()
        assert dict(got.parameters) == dict(want.parameters), want.name
        types = {v.name: v.type for v in read_model_description(str(got.fmu)).modelVariables}
        for name, value in got.parameters.items():  # typed as the FMU variable they set
            assert type(value) is PY_TYPES[types[name]], f"{want.name}.{name}"
    assert list(back.connections) == list(system.connections)
    assert (back.step_size, back.start_time, back.stop_time) == (0.05, 0.0, 3.0)
    assert set(recorded_outputs(back)) == set(system.record)
    assert back.overrides["controller_kind"] == kind
    assert back.scenario_text == Path(s.source).read_text(encoding="utf-8")


def trajectories(d: Path) -> RunTable:
    return RunTable.from_csv(d / "trajectories.csv")


@pytest.mark.slow
def test_run_system_reproduces_run(paper_ssp, fmu_dir, tmp_path):
    direct, via_ssp = tmp_path / "run", tmp_path / "system"
    assert cli.main(["run", "--quiet", "--stop-time", SHORT, "--fmu-dir", str(fmu_dir), "--out", str(direct)]) == 0
    assert cli.main(["run", "--quiet", "--system", str(paper_ssp), "--out", str(via_ssp)]) == 0
    a, b = trajectories(direct), trajectories(via_ssp)
    assert a.columns == b.columns and len(a) == len(b) == 21
    assert np.array_equal(a.time, b.time)
    for name in a.columns:
        if not WALL_CLOCK.search(name):
            assert np.array_equal(a.column(name), b.column(name)), name
    assert (via_ssp / "trajectory.png").is_file()
    ma, mb = (json.loads((d / "metrics.json").read_text()) for d in (direct, via_ssp))
    timing = {"wall_time_s", "real_time_factor", "controller_step_ms"}
    assert {k: v for k, v in ma.items() if k not in timing} == {k: v for k, v in mb.items() if k not in timing}
    assert mb["completed"] is True


@pytest.mark.slow
def test_csv_columns_are_the_ssd_recorded_connectors(paper_ssp, tmp_path):
    out = tmp_path / "out"
    assert cli.main(["run", "--quiet", "--system", str(paper_ssp), "--out", str(out)]) == 0
    header = (out / "trajectories.csv").read_text().split("\n", 1)[0].split(",")
    assert header[0] == "time"
    root, _, _ = ssd_root(paper_ssp)
    declared = {f"{c.get('name')}.{con.get('name')}"
                for c in root.findall("ssd:System/ssd:Elements/ssd:Component", NS)
                for con in c.findall("ssd:Connectors/ssd:Connector[@kind='output']", NS)}
    assert set(header[1:]) <= declared
    ssp = read_ssp(paper_ssp)
    assert set(header[1:]) == {f"{c}.{v}" for c, v in recorded_outputs(ssp)}
    assert not any(re.search(r"\[(?:[2-9]|\d\d+)\]$|\.plan_", h) for h in header)  # no predictions


@pytest.mark.slow
def test_ssp_without_matching_scenario_gives_trajectories_only(built_fmus, tmp_path):
    s = load_scenario("paper")
    system = build_system(s, built_fmus)
    bare = write_ssp(tmp_path / "bare.ssp", system.components, system.connections, 0.05, 0.5, record=system.record)
    outcome = run_ssp(bare, tmp_path / "bare", progress=False)
    assert outcome.completed and "no resources/scenario.toml" in outcome.summary[0]
    assert (tmp_path / "bare" / "trajectories.csv").is_file()
    assert not (tmp_path / "bare" / "metrics.json").exists()
    # the SSD edited after export: the embedded scenario no longer describes it
    robot1 = system.components[1]
    other = ComponentSpec(robot1.name, robot1.fmu, {**robot1.parameters, "x0": -0.5})
    text = Path(s.source).read_text(encoding="utf-8")
    edited = write_ssp(tmp_path / "edited.ssp", [system.components[0], other, *system.components[2:]],
                       system.connections, 0.05, 0.5, record=system.record, resources={SCENARIO_RESOURCE: text})
    outcome = run_ssp(edited, tmp_path / "edited", progress=False)
    assert outcome.completed and "parameters of 'robot1' differ" in outcome.summary[0]
    assert not (tmp_path / "edited" / "metrics.json").exists()
    assert len(trajectories(tmp_path / "edited")) == 11
    # an embedded scenario that does not load: the run goes on, without metrics
    broken = write_ssp(tmp_path / "broken.ssp", system.components, system.connections, 0.05, 0.5,
                       record=system.record, resources={SCENARIO_RESOURCE: text.replace("[planner]", "[plannr]")})
    outcome = run_ssp(broken, tmp_path / "broken", progress=False)
    assert outcome.completed and "invalid embedded scenario" in outcome.summary[0] and "plannr" in outcome.summary[0]
    assert not (tmp_path / "broken" / "metrics.json").exists()


@pytest.mark.parametrize("argv,needle", [
    (["--controller", "mpc"], "--controller"),
    (["--stop-time", "3"], "--stop-time"),
])
def test_run_system_rejects_scenario_options(paper_ssp, tmp_path, capsys, argv, needle):
    code = cli.main(["run", "--system", str(paper_ssp), "--out", str(tmp_path / "o")] + argv)
    err = capsys.readouterr().err
    assert code == 2 and len(err.strip().splitlines()) == 1 and needle in err and "--system" in err


def test_bad_ssp_and_gauss_seidel_scenario_exit_2(tmp_path, capsys, fmu_dir):
    junk = tmp_path / "junk.ssp"
    junk.write_text("not a zip")
    assert cli.main(["run", "--system", str(junk), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "junk.ssp" in err and "Traceback" not in err
    paper = Path(load_scenario("paper").source).read_text(encoding="utf-8")
    gs = tmp_path / "gs.toml"
    gs.write_text(paper.replace('# stepping = "jacobi"', 'stepping = "gauss-seidel"'), encoding="utf-8")
    assert load_scenario(gs).simulation.stepping == "gauss-seidel"
    code = cli.main(["system", "--quiet", "--scenario", str(gs), "--fmu-dir", str(fmu_dir),
                     "--out", str(tmp_path / "gs.ssp")])
    err = capsys.readouterr().err
    assert code == 2 and len(err.strip().splitlines()) == 1
    assert str(gs) in err and "simulation.stepping" in err and "jacobi" in err
    assert not (tmp_path / "gs.ssp").exists()
