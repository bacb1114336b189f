"""SSP 1.0 export of the block diagram: ``SystemStructure.ssd`` plus the FMUs.

The archive runs unchanged in other FMI masters (libcosim, ecos) and in ours.
What other tools need (NOTES section 4): literal ``ssd:``/``ssc:``/``ssv:``/``osp:``
prefixes, a connector with an ``ssc:`` type child for every connected variable,
a flat system, and parameter bindings inline in one parameter set.
"""
from __future__ import annotations

import zipfile
from pathlib import Path
from xml.etree.ElementTree import Element, SubElement, register_namespace, tostring
from xml.dom.minidom import parseString

from fmpy import read_model_description

from .master import ComponentSpec, Connection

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


def _q(tag: str) -> str:
    prefix, local = tag.split(":")
    return f"{{{NS[prefix]}}}{local}"


def _type_tag(value) -> str:
    if isinstance(value, bool):
        return "Boolean"
    if isinstance(value, int):
        return "Integer"
    if isinstance(value, str):
        return "String"
    return "Real"


def _value_text(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return repr(value)
    return str(value)


def system_structure(components: list[ComponentSpec], connections: list[Connection],
                     step_size: float, stop_time: float, sources: dict[str, str]) -> Element:
    """The ``ssd:SystemStructureDescription`` element; ``sources`` maps component -> archive path."""
    root = Element(_q("ssd:SystemStructureDescription"), {"version": "1.0", "name": SYSTEM_NAME})
    system = SubElement(root, _q("ssd:System"), {"name": SYSTEM_NAME})
    elements = SubElement(system, _q("ssd:Elements"))
    used: dict[str, dict[str, str]] = {c.name: {} for c in components}
    types: dict[str, dict[str, str]] = {}
    for c in components:
        md = read_model_description(str(c.fmu))
        types[c.name] = {v.name: (v.type, v.causality) for v in md.modelVariables}
    for con in connections:
        used[con.src][con.src_var] = "output"
        used[con.dst][con.dst_var] = "input"
    for c in components:
        comp = SubElement(elements, _q("ssd:Component"), {"name": c.name, "source": sources[c.name]})
        conns = SubElement(comp, _q("ssd:Connectors"))
        for var, kind in used[c.name].items():
            con_el = SubElement(conns, _q("ssd:Connector"), {"name": var, "kind": kind})
            SubElement(con_el, _q(f"ssc:{types[c.name][var][0]}"))
        if c.parameters:
            bindings = SubElement(comp, _q("ssd:ParameterBindings"))
            binding = SubElement(bindings, _q("ssd:ParameterBinding"))
            values = SubElement(binding, _q("ssd:ParameterValues"))
            pset = SubElement(values, _q("ssv:ParameterSet"), {"version": "1.0", "name": PARAMETER_SET})
            params = SubElement(pset, _q("ssv:Parameters"))
            for name, value in c.parameters.items():
                p = SubElement(params, _q("ssv:Parameter"), {"name": name})
                SubElement(p, _q(f"ssv:{_type_tag(value)}"), {"value": _value_text(value)})
    links = SubElement(system, _q("ssd:Connections"))
    for con in connections:
        SubElement(links, _q("ssd:Connection"), {"startElement": con.src, "startConnector": con.src_var,
                                                 "endElement": con.dst, "endConnector": con.dst_var})
    exp = SubElement(root, _q("ssd:DefaultExperiment"), {"startTime": "0.0", "stopTime": repr(float(stop_time))})
    ann = SubElement(SubElement(exp, _q("ssd:Annotations")), _q("ssc:Annotation"),
                     {"type": "com.opensimulationplatform"})
    algo = SubElement(ann, _q("osp:Algorithm"))
    SubElement(algo, _q("osp:FixedStepAlgorithm"), {"baseStepSize": repr(float(step_size))})
    return root


def write_ssp(path: Path, components: list[ComponentSpec], connections: list[Connection],
              step_size: float, stop_time: float) -> Path:
    """Write an SSP archive with the SSD and every FMU file under ``resources/``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fmu_files = sorted({Path(c.fmu) for c in components})
    sources = {c.name: f"resources/{Path(c.fmu).name}" for c in components}
    root = system_structure(list(components), list(connections), step_size, stop_time, sources)
    xml = parseString(tostring(root, "utf-8")).toprettyxml(indent="  ", encoding="UTF-8")
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as z:
        z.writestr("SystemStructure.ssd", xml)
        for f in fmu_files:
            z.write(f, f"resources/{f.name}")
    return path
