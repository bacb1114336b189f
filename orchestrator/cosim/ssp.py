"""SSP 1.0 export and import of the block diagram: ``SystemStructure.ssd`` plus the FMUs.

The archive runs unchanged in other FMI masters (libcosim, ecos) and in ours
(``formation run --system``).  What other tools need (NOTES section 4):
literal ``ssd:``/``ssc:``/``ssv:``/``osp:`` prefixes, a connector with an
``ssc:`` type child for every connected variable, a flat system, and parameter
bindings inline in one parameter set.

Archive layout (what :func:`write_ssp` writes and :func:`read_ssp` reads):

* ``SystemStructure.ssd`` -- components (``source="resources/<Model>.fmu"``),
  their connectors, connections, parameter bindings in the parameter set
  ``initial``, ``DefaultExperiment`` with the stop time and an
  ``osp:FixedStepAlgorithm`` annotation with the communication step;
* ``resources/<Model>.fmu`` -- every FMU file, once;
* ``resources/scenario.toml`` -- optional: the scenario file's text as given
  (for the built-in scenario, ``orchestrator/scenarios/paper.toml``);
* ``resources/scenario_overrides.toml`` -- optional: the settings applied on
  top of it (controller kind, formation term, step size, stop time), read with
  :meth:`orchestrator.scenario.Scenario.with_overrides`.

Besides the connected ports, the SSD declares every signal that ``formation
run`` records (true state, torques, solver diagnostics, virtual centre) as an
output connector without connection, so that every tool sees them under one
name and :func:`recorded_outputs` can rebuild the record list from the SSD.
"""
from __future__ import annotations

import math
import re
import zipfile
from dataclasses import dataclass, field, replace
from pathlib import Path, PurePosixPath
from typing import Mapping, Sequence
from xml.dom.minidom import parseString
from xml.etree.ElementTree import Element, ParseError, SubElement, fromstring, register_namespace, tostring

from fmpy import read_model_description

from .master import ComponentSpec, Connection
from .system import build_system
from ..outputs import replacing
from ..scenario import (GRID_TOLERANCE, MAX_STEP_SIZE, MAX_STEPS, MIN_STEP_SIZE, ScenarioError, grid_problem,
                        parse_toml, scenario_from_dict)

NS = {
    "ssd": "http://ssp-standard.org/SSP1/SystemStructureDescription",
    "ssc": "http://ssp-standard.org/SSP1/SystemStructureCommon",
    "ssv": "http://ssp-standard.org/SSP1/SystemStructureParameterValues",
    "osp": "http://opensimulationplatform.com/SSP/OSPAnnotations",
}
for _prefix, _uri in NS.items():
    register_namespace(_prefix, _uri)

PARAMETER_SET = "initial"  #: name of the one parameter set (ecos: --parameterSet initial)
SYSTEM_NAME = "formation"
SSD_FILE = "SystemStructure.ssd"
SCENARIO_RESOURCE = "resources/scenario.toml"
OVERRIDES_RESOURCE = "resources/scenario_overrides.toml"
OSP_ANNOTATION = "com.opensimulationplatform"
_TYPES = ("Real", "Integer", "Boolean", "String")
#: an array element ``name[k]`` (1-based, FMI 2 scalars for array-like ports)
_ELEMENT = re.compile(r"^(?P<base>.*)\[(?P<k>\d+)\]$")


def _q(tag: str) -> str:
    prefix, local = tag.split(":")
    return f"{{{NS[prefix]}}}{local}"


def _python_type(value) -> str:
    if isinstance(value, bool):
        return "Boolean"
    if isinstance(value, int):
        return "Integer"
    if isinstance(value, str):
        return "String"
    return "Real"


def _value_text(type_name: str, value) -> str:
    """The ``value`` attribute of an ``ssv:<type_name>`` element (exact for Real: repr of the double)."""
    if type_name == "Boolean":
        return "true" if value else "false"
    if type_name == "Real":
        v = float(value)
        if not math.isfinite(v):
            raise ValueError(f"parameter value {value!r} is not a finite number")
        return repr(v)
    if type_name == "Integer":
        return str(int(value))
    return str(value)


def _parse_value(type_name: str, text: str, where: str):
    try:
        if type_name == "Real":
            return float(text)
        if type_name == "Integer":
            return int(text)
        if type_name == "Boolean":
            if text not in ("true", "false", "1", "0"):
                raise ValueError(text)
            return text in ("true", "1")
        return text
    except ValueError:
        raise ValueError(f"{where}: {text!r} is not a valid {type_name}") from None


# --------------------------------------------------------------------------- writing
def system_structure(components: Sequence[ComponentSpec], connections: Sequence[Connection],
                     step_size: float, stop_time: float, sources: Mapping[str, str],
                     record: Sequence[tuple[str, str]] = ()) -> Element:
    """The ``ssd:SystemStructureDescription`` element.

    ``sources`` maps component -> archive path of its FMU; ``record`` lists
    further ``(component, output)`` pairs declared as output connectors
    without a connection (the signals ``formation run`` records).
    Parameter values are typed by the FMU variable they set.
    """
    root = Element(_q("ssd:SystemStructureDescription"), {"version": "1.0", "name": SYSTEM_NAME})
    system = SubElement(root, _q("ssd:System"), {"name": SYSTEM_NAME})
    elements = SubElement(system, _q("ssd:Elements"))
    used: dict[str, dict[str, str]] = {c.name: {} for c in components}
    types: dict[str, dict[str, str]] = {}
    models: dict[Path, dict[str, str]] = {}
    for c in components:
        path = Path(c.fmu).resolve()
        if path not in models:
            models[path] = {v.name: v.type for v in read_model_description(str(path)).modelVariables}
        types[c.name] = models[path]
    for con in connections:
        used[con.src][con.src_var] = "output"
        used[con.dst][con.dst_var] = "input"
    for comp_name, var in record:
        used[comp_name].setdefault(var, "output")
    for c in components:
        comp = SubElement(elements, _q("ssd:Component"), {"name": c.name, "source": sources[c.name]})
        conns = SubElement(comp, _q("ssd:Connectors"))
        for var, kind in used[c.name].items():
            if var not in types[c.name]:
                raise ValueError(f"connector {c.name}.{var}: {c.fmu} has no variable {var!r}")
            con_el = SubElement(conns, _q("ssd:Connector"), {"name": var, "kind": kind})
            SubElement(con_el, _q(f"ssc:{types[c.name][var]}"))
        if c.parameters:
            bindings = SubElement(comp, _q("ssd:ParameterBindings"))
            binding = SubElement(bindings, _q("ssd:ParameterBinding"))
            values = SubElement(binding, _q("ssd:ParameterValues"))
            pset = SubElement(values, _q("ssv:ParameterSet"), {"version": "1.0", "name": PARAMETER_SET})
            params = SubElement(pset, _q("ssv:Parameters"))
            for name, value in c.parameters.items():
                type_name = types[c.name].get(name, _python_type(value))
                if type_name not in _TYPES:
                    type_name = _python_type(value)
                p = SubElement(params, _q("ssv:Parameter"), {"name": name})
                SubElement(p, _q(f"ssv:{type_name}"), {"value": _value_text(type_name, value)})
    links = SubElement(system, _q("ssd:Connections"))
    for con in connections:
        SubElement(links, _q("ssd:Connection"), {"startElement": con.src, "startConnector": con.src_var,
                                                 "endElement": con.dst, "endConnector": con.dst_var})
    exp = SubElement(root, _q("ssd:DefaultExperiment"), {"startTime": "0.0", "stopTime": repr(float(stop_time))})
    ann = SubElement(SubElement(exp, _q("ssd:Annotations")), _q("ssc:Annotation"), {"type": OSP_ANNOTATION})
    algo = SubElement(ann, _q("osp:Algorithm"))
    SubElement(algo, _q("osp:FixedStepAlgorithm"), {"baseStepSize": repr(float(step_size))})
    return root


def write_ssp(path: Path, components: Sequence[ComponentSpec], connections: Sequence[Connection],
              step_size: float, stop_time: float, *, record: Sequence[tuple[str, str]] = (),
              resources: Mapping[str, str | bytes] | None = None) -> Path:
    """Write an SSP archive with the SSD and every FMU file under ``resources/``.

    ``record``: outputs declared as connectors besides the connected ones;
    ``resources``: further files, archive path -> content (e.g. the scenario).  The archive
    is written under a partial name and renamed when whole.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fmu_files: dict[str, Path] = {}
    for c in components:
        f = Path(c.fmu)
        other = fmu_files.setdefault(f.name, f)
        if other.resolve() != f.resolve():
            raise ValueError(f"two different FMU files named {f.name}: {other} and {f}")
    sources = {c.name: f"resources/{Path(c.fmu).name}" for c in components}
    root = system_structure(list(components), list(connections), step_size, stop_time, sources, record)
    xml = parseString(tostring(root, "utf-8")).toprettyxml(indent="  ", encoding="UTF-8")
    with replacing(path) as partial:  # written whole, then renamed: never half an archive
        with zipfile.ZipFile(partial, "w", zipfile.ZIP_DEFLATED) as z:
            z.writestr(SSD_FILE, xml)
            for name, f in sorted(fmu_files.items()):
                z.write(f, f"resources/{name}")
            for name, content in (resources or {}).items():
                z.writestr(name, content)
    return path


def _toml_value(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    return repr(value)


def check_exportable(scenario) -> None:
    """Raise :class:`orchestrator.scenario.ScenarioError` unless ``scenario`` can run as an SSP:
    libcosim and ecos step every FMU on the previous step's outputs (Jacobi), and the
    controllers' ``delay_steps`` is chosen for the scenario's stepping."""
    if scenario.simulation.stepping != "jacobi":
        raise ScenarioError(scenario.source, "simulation.stepping",
                            "'jacobi' for an SSP (libcosim and ecos step every FMU on the previous "
                            "step's outputs)", scenario.simulation.stepping)


def write_scenario_ssp(path: Path, scenario, fmus: Mapping[str, Path], stop_time: float,
                       scenario_text: str | None = None) -> Path:
    """Write the SSP of ``scenario`` (an :class:`orchestrator.scenario.Scenario`) with the built
    ``fmus`` (model name -> FMU file), its scenario file and the overrides that rebuild it.

    ``scenario_text`` defaults to the text of ``scenario.source``.  Only Jacobi
    scenarios can be exported (:func:`check_exportable`).
    """
    check_exportable(scenario)
    if scenario_text is None:
        scenario_text = Path(scenario.source).read_text(encoding="utf-8")
    system = build_system(scenario, dict(fmus))
    overrides = {"controller_kind": scenario.controller.kind,
                 "formation_cost": bool(scenario.controller.formation_cost),
                 "step_size": float(scenario.simulation.step_size), "stop_time": float(stop_time)}
    overrides_text = ("# `formation system` settings applied on top of scenario.toml "
                      "(orchestrator.scenario.Scenario.with_overrides)\n"
                      + "".join(f"{k} = {_toml_value(v)}\n" for k, v in overrides.items()))
    return write_ssp(path, system.components, system.connections, scenario.simulation.step_size, stop_time,
                     record=system.record,
                     resources={SCENARIO_RESOURCE: scenario_text, OVERRIDES_RESOURCE: overrides_text})


# --------------------------------------------------------------------------- reading
@dataclass(frozen=True)
class Connector:
    name: str
    kind: str  #: "input", "output", "parameter", ...
    type: str  #: "Real", "Integer", "Boolean", "String" (the ssc: child)


@dataclass(frozen=True)
class SspSystem:
    """What :func:`read_ssd` reads from a ``SystemStructure.ssd`` (and :func:`read_ssp` from an archive).

    ``components`` carry the parameters of the chosen parameter set and FMU
    paths resolved against the folder the archive was extracted to.
    """

    components: tuple[ComponentSpec, ...]
    connections: tuple[Connection, ...]
    connectors: Mapping[str, tuple[Connector, ...]]  #: component -> its declared connectors, in order
    sources: Mapping[str, str]  #: component -> archive path of its FMU
    step_size: float | None
    start_time: float
    stop_time: float | None
    scenario_text: str | None = None
    overrides: Mapping[str, object] = field(default_factory=dict)
    #: component -> parameter -> the ssv type it is bound as (``"Real"``, ``"Integer"``, ...)
    binding_types: Mapping[str, Mapping[str, str]] = field(default_factory=dict)


def _float_attr(el: Element | None, name: str, where: str) -> float | None:
    if el is None or el.get(name) is None:
        return None
    try:
        value = float(el.get(name))
    except ValueError:
        raise ValueError(f"{where}: {name}={el.get(name)!r} is not a number") from None
    if not math.isfinite(value):
        raise ValueError(f"{where}: {name}={el.get(name)!r} is not finite")
    return value


def _parameters(comp: Element, name: str, parameter_set: str | None, files: Mapping[str, bytes],
                types: dict | None = None) -> dict:
    """The parameter values bound to component ``name`` in ``parameter_set`` (None: every set);
    the ssv type of each binding goes into ``types``."""
    values: dict[str, object] = {}
    types = {} if types is None else types
    bindings = comp.find("ssd:ParameterBindings", NS)
    for binding in ([] if bindings is None else bindings.findall("ssd:ParameterBinding", NS)):
        where = f"component {name!r}: parameter binding"
        if binding.get("prefix") or binding.find("ssd:ParameterMapping", NS) is not None:
            raise ValueError(f"{where}: prefixes and parameter mappings are not supported")
        if binding.get("source"):
            src = binding.get("source")
            if src not in files:
                raise ValueError(f"{where}: source {src!r} is not in the archive")
            try:
                psets = [fromstring(files[src])]
            except ParseError as exc:
                raise ValueError(f"{where}: {src}: not well-formed XML ({exc})") from None
        else:
            holder = binding.find("ssd:ParameterValues", NS)
            psets = [] if holder is None else holder.findall("ssv:ParameterSet", NS)
        for pset in psets:
            if pset.tag != _q("ssv:ParameterSet"):
                raise ValueError(f"{where}: expected an ssv:ParameterSet, got {pset.tag}")
            if parameter_set is not None and pset.get("name") != parameter_set:
                continue
            for p in pset.findall("ssv:Parameters/ssv:Parameter", NS):
                pname = p.get("name")
                typed = [child for child in p if child.tag in {_q(f"ssv:{t}") for t in _TYPES}]
                if not pname or len(typed) != 1:
                    raise ValueError(f"{where}: parameter {pname!r} needs a name and one ssv type child")
                type_name = typed[0].tag.rsplit("}", 1)[1]
                values[pname] = _parse_value(type_name, typed[0].get("value", ""),
                                             f"parameter {name}.{pname}")
                types[pname] = type_name
    return values


def read_ssd(text: str | bytes, fmu_dir: Path | None = None, *, parameter_set: str | None = PARAMETER_SET,
             files: Mapping[str, bytes] | None = None) -> SspSystem:
    """Read a flat ``SystemStructure.ssd`` as written by :func:`write_ssp`.

    Parameters
    ----------
    text : str or bytes
        The SSD document.
    fmu_dir : Path, optional
        Folder the archive was extracted to; component FMU paths are
        ``fmu_dir / source`` (``source`` itself when None).
    parameter_set : str or None
        Only bindings of the parameter set of this name are applied (as ecos
        does with ``--parameterSet``); None applies every set.
    files : mapping, optional
        Archive path -> content, for bindings that name a ``.ssv`` file.

    Raises
    ------
    ValueError
        If the document is not an SSD, or uses what this reader does not
        support (nested systems, system connectors), naming the element.
    """
    try:
        root = fromstring(text)
    except ParseError as exc:
        raise ValueError(f"{SSD_FILE}: not well-formed XML ({exc})") from None
    if root.tag != _q("ssd:SystemStructureDescription"):
        raise ValueError(f"{SSD_FILE}: root element is {root.tag}, expected ssd:SystemStructureDescription")
    system = root.find("ssd:System", NS)
    if system is None:
        raise ValueError(f"{SSD_FILE}: no ssd:System")
    if system.find("ssd:Connectors", NS) is not None or system.find("ssd:Elements/ssd:System", NS) is not None:
        raise ValueError(f"{SSD_FILE}: only flat systems (no system connectors, no subsystems) are supported")
    base = Path(fmu_dir) if fmu_dir is not None else None
    components, connectors, sources, binding_types = [], {}, {}, {}
    for comp in system.findall("ssd:Elements/ssd:Component", NS):
        name, source = comp.get("name"), comp.get("source")
        if not name or not source:
            raise ValueError(f"{SSD_FILE}: every ssd:Component needs a name and a source")
        if name in connectors:
            raise ValueError(f"{SSD_FILE}: component name {name!r} is used twice")
        declared = []
        for c in comp.findall("ssd:Connectors/ssd:Connector", NS):
            typed = [child.tag.rsplit("}", 1)[1] for child in c if child.tag.startswith(f"{{{NS['ssc']}}}")]
            declared.append(Connector(c.get("name"), c.get("kind"), typed[0] if typed else ""))
        connectors[name] = tuple(declared)
        sources[name] = source
        fmu = base / PurePosixPath(source) if base is not None else Path(source)
        binding_types[name] = {}
        components.append(ComponentSpec(name, fmu, _parameters(comp, name, parameter_set, files or {},
                                                               binding_types[name])))
    connections = tuple(Connection(c.get("startElement"), c.get("startConnector"),
                                   c.get("endElement"), c.get("endConnector"))
                        for c in system.findall("ssd:Connections/ssd:Connection", NS))
    exp = root.find("ssd:DefaultExperiment", NS)
    algo = None if exp is None else exp.find(
        f"ssd:Annotations/ssc:Annotation[@type='{OSP_ANNOTATION}']/osp:Algorithm/osp:FixedStepAlgorithm", NS)
    return SspSystem(components=tuple(components), connections=connections, connectors=connectors,
                     sources=sources, step_size=_float_attr(algo, "baseStepSize", "osp:FixedStepAlgorithm"),
                     start_time=_float_attr(exp, "startTime", "ssd:DefaultExperiment") or 0.0,
                     stop_time=_float_attr(exp, "stopTime", "ssd:DefaultExperiment"), binding_types=binding_types)


def read_ssp(path: Path, extract_to: Path | None = None, *,
             parameter_set: str | None = PARAMETER_SET) -> SspSystem:
    """Read an SSP archive: its SSD (see :func:`read_ssd`) and the embedded scenario, if any.

    With ``extract_to`` the archive is extracted there and the components'
    FMU paths point into it; without, they are the archive paths.
    """
    path = Path(path)
    try:
        with zipfile.ZipFile(path) as z:
            names = set(z.namelist())
            if SSD_FILE not in names:
                raise ValueError(f"{path}: no {SSD_FILE} in the archive")
            files = {n: z.read(n) for n in names if n.endswith((".ssd", ".ssv", ".toml"))}
            if extract_to is not None:
                z.extractall(extract_to)
    except (zipfile.BadZipFile, OSError) as exc:
        raise ValueError(f"{path}: not a readable SSP archive ({exc})") from None
    try:
        ssp = read_ssd(files[SSD_FILE], extract_to, parameter_set=parameter_set, files=files)
    except ValueError as exc:
        raise ValueError(f"{path}: {exc}") from None
    text = files.get(SCENARIO_RESOURCE)
    overrides = {}
    try:
        if OVERRIDES_RESOURCE in files:
            overrides = parse_toml(files[OVERRIDES_RESOURCE].decode("utf-8"), f"{path}:{OVERRIDES_RESOURCE}")
        text = None if text is None else text.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ValueError(f"{path}: a resource is not UTF-8 text ({exc})") from None
    return replace(ssp, scenario_text=text, overrides=overrides)


def check_ssp(ssp: SspSystem, path: Path) -> None:
    """Raise ValueError (one line naming ``path`` and what is wrong) unless ``ssp``, read with
    :func:`read_ssp` into a folder, can be run by our master with the limits of a scenario:
    a step size from :data:`~orchestrator.scenario.MIN_STEP_SIZE` to
    :data:`~orchestrator.scenario.MAX_STEP_SIZE` and a stop time on its grid, at most
    :data:`~orchestrator.scenario.MAX_STEPS` steps after the start time; every component's FMU
    in the archive and readable (every member matching its CRC); every parameter bound with
    the type of the FMU variable it sets."""
    h, t0, t1 = ssp.step_size, ssp.start_time, ssp.stop_time
    if h is None:
        raise ValueError(f"{path}: the SSD gives no step size (osp:FixedStepAlgorithm baseStepSize)")
    if t1 is None:
        raise ValueError(f"{path}: the SSD gives no stop time (ssd:DefaultExperiment stopTime)")
    if not MIN_STEP_SIZE <= h <= MAX_STEP_SIZE:
        raise ValueError(f"{path}: osp:FixedStepAlgorithm baseStepSize: expected a step from {MIN_STEP_SIZE:g} s "
                         f"to {MAX_STEP_SIZE:g} s, got {h!r}")
    steps = (t1 - t0) / h
    if steps < 1 - GRID_TOLERANCE or steps > MAX_STEPS + GRID_TOLERANCE:
        raise ValueError(f"{path}: ssd:DefaultExperiment stopTime: expected a time from one step to {MAX_STEPS} "
                         f"steps of {h:g} s after startTime {t0:g} s, got {t1!r}")
    off_grid = grid_problem(t1, h, t0)
    if off_grid:
        raise ValueError(f"{path}: ssd:DefaultExperiment stopTime: expected {off_grid} after startTime {t0:g} s, "
                         f"got {t1!r}")
    variables: dict[Path, dict] = {}
    for c in ssp.components:
        where = f"{path}: component {c.name!r} ({ssp.sources[c.name]})"
        fmu = Path(c.fmu)
        if fmu not in variables:
            variables[fmu] = _fmu_variables(fmu, where)
        for name, bound in ssp.binding_types.get(c.name, {}).items():
            variable = variables[fmu].get(name)
            if variable is not None and variable.type != bound:
                raise ValueError(f"{where}: parameter {name!r} is a {variable.type} of {fmu.name}, bound as "
                                 f"ssv:{bound}; expected ssv:{variable.type}")


def _fmu_variables(fmu: Path, where: str) -> dict:
    """Name -> model variable of ``fmu``, or ValueError saying why it cannot be read."""
    if not fmu.is_file():
        raise ValueError(f"{where}: no such FMU in the archive")
    try:
        with zipfile.ZipFile(fmu) as archive:
            bad = archive.testzip()
    except (zipfile.BadZipFile, OSError, EOFError) as exc:
        raise ValueError(f"{where}: not a readable FMU ({exc})") from None
    if bad is not None:
        raise ValueError(f"{where}: the FMU is corrupted ({bad} does not match its CRC)")
    try:
        return {v.name: v for v in read_model_description(str(fmu)).modelVariables}
    except Exception as exc:  # noqa: BLE001  (fmpy's ValidationError, a bad XML, ...)
        raise ValueError(f"{where}: invalid FMU ({type(exc).__name__}: {exc})") from None


def is_prediction(variable: str) -> bool:
    """Whether an output is a prediction rather than a trajectory: a planner preview sample
    ``r<i>_ref_<s>[k]`` with k > 1, or a controller's plan (``plan_e<s>[k]``, ``plan_t0``)."""
    if variable.startswith("plan_"):
        return True
    m = _ELEMENT.match(variable)
    return m is not None and "_ref_" in m["base"] and int(m["k"]) > 1


def recorded_outputs(ssp: SspSystem) -> list[tuple[str, str]]:
    """The signals ``formation run`` records, from the SSD: every output connector that is
    not a prediction (:func:`is_prediction`); for an SSP of ``formation system`` this is
    exactly :attr:`orchestrator.cosim.system.System.record`."""
    return [(comp, c.name) for comp, cs in ssp.connectors.items() for c in cs
            if c.kind == "output" and not is_prediction(c.name)]


def scenario_of(ssp: SspSystem, source: str):
    """The :class:`orchestrator.scenario.Scenario` embedded in the SSP (with its overrides), or None.

    Raises :class:`orchestrator.scenario.ScenarioError` naming ``source`` when
    the embedded scenario is invalid.
    """
    if ssp.scenario_text is None:
        return None
    s = scenario_from_dict(parse_toml(ssp.scenario_text, source), source)
    known = ("controller_kind", "formation_cost", "stop_time", "step_size")
    unknown = sorted(set(ssp.overrides) - set(known))
    if unknown:
        raise ScenarioError(f"{source} ({OVERRIDES_RESOURCE})", unknown[0], f"one of {', '.join(known)}")
    return s.with_overrides(**{k: ssp.overrides[k] for k in known if k in ssp.overrides})


def mismatch(ssp: SspSystem, scenario) -> str | None:
    """Why the SSD is not the system of ``scenario`` (components, parameters, connections), or None."""
    models: dict[str, Path] = {}
    for path in dict.fromkeys(Path(c.fmu) for c in ssp.components):
        models.setdefault(read_model_description(str(path)).modelName, path)
    try:
        expected = build_system(scenario, models)
    except ValueError as exc:
        return str(exc)
    got = {c.name: c for c in ssp.components}
    want = {c.name: c for c in expected.components}
    if list(got) != list(want):
        return f"components {list(got)} differ from the scenario's {list(want)}"
    for name, c in want.items():
        if Path(got[name].fmu).resolve() != Path(c.fmu).resolve():
            return f"component {name!r} uses {Path(got[name].fmu).name}, the scenario needs {Path(c.fmu).name}"
        if dict(got[name].parameters) != dict(c.parameters):
            diff = sorted(k for k in set(c.parameters) | set(got[name].parameters)
                          if got[name].parameters.get(k) != c.parameters.get(k))
            return f"parameters of {name!r} differ from the scenario's: {', '.join(diff[:5])}"
    if set(ssp.connections) != set(expected.connections):
        return "the connections differ from the scenario's"
    if ssp.step_size is not None and abs(ssp.step_size - scenario.simulation.step_size) > 1e-12:
        return f"step size {ssp.step_size} s differs from the scenario's {scenario.simulation.step_size} s"
    return None
