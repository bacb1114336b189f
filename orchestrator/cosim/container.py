"""The whole system as one FMU: a co-simulation container of an SSP's FMUs.

For tools that import one FMU, not an SSP: :func:`write_container_fmu` turns an archive of
:mod:`orchestrator.cosim.ssp` (which stays the open, editable description) into one FMI 2.0
co-simulation FMU whose C code, from fmu-manipulation-toolbox, steps the embedded FMUs:

* one embedded FMU per SSD component (several instances of one FMU file are embedded
  several times), every SSD connection a link, every parameter value of the parameter
  set ``initial`` a start value;
* as outputs, every signal ``formation run`` records (:func:`~orchestrator.cosim.ssp.recorded_outputs`),
  named ``<component>.<variable>`` as in ``trajectories.csv``;
* the SSD's step as the container's fixed step, all embedded FMUs stepping on the
  previous step's outputs (Jacobi, as our master and libcosim); its ``DefaultExperiment``
  with the SSD's start time, stop time and step, so that ``fmpy simulate paper.fmu``
  without options runs the scenario;
* the description says what the host needs (the embedded FMUs' ``requirements.txt``,
  merged into the container's ``resources/requirements.txt``).

The toolbox's own SSP import is not used: its version 2.0 drops every parameter binding.
Its container builder (2.0) names each link's buffer variable ``<instance>.<port>`` (a
local) and gives an output of the same name a second variable, which fmpy refuses
("occurs more than once"); so a recorded output that is also a link source is not added
as an output but its link variable is made one afterwards (:func:`_finish`).
"""
from __future__ import annotations

import contextlib
import logging
import os
import re
import tempfile
import zipfile
from dataclasses import dataclass
from pathlib import Path
from xml.etree import ElementTree

from fmus.describe import (DOCUMENTATION_FILE, REQUIREMENTS_FILE, Requirement, documentation_page, fmu_requirements,
                           host_sentence, merge, requirements_text)

from .ssp import SspSystem, read_ssp, recorded_outputs

#: the distribution that builds containers, and the versions whose naming :func:`_finish` knows
TOOLBOX = "fmu-manipulation-toolbox"
TOOLBOX_SPECIFIER = ">=2.0,<2.1"


class ContainerUnavailable(RuntimeError):
    """fmu-manipulation-toolbox is not installed."""


@dataclass(frozen=True)
class ContainerInfo:
    """What :func:`write_container_fmu` wrote."""

    path: Path
    instances: int
    links: int
    start_values: int
    outputs: int
    step_size: float
    stop_time: float


def write_container_fmu(ssp_path: Path, out: Path) -> ContainerInfo:
    """Write the container FMU of the SSP archive ``ssp_path`` to ``out`` (replaced atomically).

    Raises
    ------
    ContainerUnavailable
        Without fmu-manipulation-toolbox.
    ValueError
        If the SSD gives no step size or stop time, or the archive is not readable.
    """
    try:  # a dependency, imported here so that a broken install fails only this command, in one line
        from fmu_manipulation_toolbox.container import FMUContainer
    except ImportError:
        raise ContainerUnavailable(f"writing a container FMU needs the package {TOOLBOX} "
                                   f"(python -m pip install '{TOOLBOX}{TOOLBOX_SPECIFIER}')") from None
    out = Path(out)
    with tempfile.TemporaryDirectory(prefix="formation_container_") as tmp:
        ssp = read_ssp(ssp_path, Path(tmp) / "ssp")
        if ssp.step_size is None or ssp.stop_time is None:
            raise ValueError(f"{ssp_path}: the SSD gives no step size or no stop time")
        identifier = model_identifier(out.stem)
        container = FMUContainer(identifier, Path(tmp) / "ssp" / "resources", fmi_version=2)
        with _quiet_toolbox():
            linked = _assemble(container, ssp)
            container.start_time, container.stop_time = ssp.start_time, ssp.stop_time
            built = Path(tmp) / "out" / f"{identifier}.fmu"
            built.parent.mkdir()
            container.make_fmu(built, ssp.step_size)  # builds next to its argument, hence in tmp
        requirements = merge(fmu_requirements(f) for f in dict.fromkeys(Path(c.fmu) for c in ssp.components))
        partial = out.with_name(f".{out.name}.partial")
        try:
            outputs = _finish(built, partial, linked, ssp, requirements)
            os.replace(partial, out)
        finally:
            partial.unlink(missing_ok=True)
    return ContainerInfo(out, len(ssp.components), len(ssp.connections),
                         sum(len(c.parameters) for c in ssp.components), outputs, ssp.step_size, ssp.stop_time)


def model_identifier(stem: str) -> str:
    """``stem`` as a modelIdentifier (a C identifier: the container's library is named after it)."""
    name = re.sub(r"\W", "_", stem, flags=re.ASCII)
    return name if name and not name[0].isdigit() else f"_{name}"


def _start_text(value) -> str:
    """A parameter value as the toolbox's start value text (a Real exactly: repr of the double)."""
    if isinstance(value, bool):
        return "true" if value else "false"
    return repr(value) if isinstance(value, float) else str(value)


def _assemble(container, ssp: SspSystem) -> set[str]:
    """Instances, links, start values and outputs of ``ssp`` into ``container``; returns the
    names of the recorded outputs that are link sources (outputs after :func:`_finish`)."""
    for comp in ssp.components:
        container.get_fmu(Path(comp.fmu).name, comp.name)
    for link in ssp.connections:
        container.add_link(link.src, link.src_var, link.dst, link.dst_var)
    for comp in ssp.components:
        for name, value in comp.parameters.items():
            container.add_start_value(comp.name, name, _start_text(value))
    sources = {(link.src, link.src_var) for link in ssp.connections}
    linked = set()
    for comp, var in recorded_outputs(ssp):
        if (comp, var) in sources:
            linked.add(f"{comp}.{var}")
        else:
            container.add_output(comp, var, f"{comp}.{var}")
    return linked


@contextlib.contextmanager
def _quiet_toolbox():
    """The toolbox logs every unconnected port (the unused neighbour and obstacle slots) at
    error level: keep that off the terminal while the container is built."""
    log = logging.getLogger("fmu_manipulation_toolbox")
    saved = log.level, log.propagate, list(log.handlers)
    log.setLevel(logging.CRITICAL + 1)
    log.propagate, log.handlers[:] = False, [logging.NullHandler()]
    try:
        yield
    finally:
        log.setLevel(saved[0])
        log.propagate, log.handlers[:] = saved[1], saved[2]


def _finish(built: Path, out: Path, linked: set[str], ssp: SspSystem, requirements: list[Requirement]) -> int:
    """Copy the container ``built`` to ``out`` with its model description completed: the link
    variables ``linked`` made outputs, ``Outputs`` and ``InitialUnknowns`` listing the outputs
    (the latter those whose ``initial`` is not exact, as FMI 2.0 asks), the description saying
    what the container holds and what its host needs; with ``resources/requirements.txt`` and
    ``documentation/index.html`` as the component FMUs have them.  Returns the number of outputs."""
    with zipfile.ZipFile(built) as zin, zipfile.ZipFile(out, "w", zipfile.ZIP_DEFLATED) as zout:
        root = ElementTree.fromstring(zin.read("modelDescription.xml"))
        variables = list(root.find("ModelVariables"))
        promoted = [v for v in variables if v.get("name") in linked and v.get("causality") == "local"]
        if len(promoted) != len(linked):
            raise RuntimeError(f"{TOOLBOX}: {len(linked) - len(promoted)} link variable(s) named "
                               "'<instance>.<port>' not found (a version other than 2.0 names them otherwise)")
        for v in promoted:
            v.set("causality", "output")
        outputs = [k for k, v in enumerate(variables, start=1) if v.get("causality") == "output"]
        structure = root.find("ModelStructure")
        for tag, indices in (("Outputs", outputs),
                             ("InitialUnknowns", [k for k in outputs if variables[k - 1].get("initial") != "exact"])):
            node = structure.find(tag)
            if node is None:
                node = ElementTree.SubElement(structure, tag)
            node[:] = [ElementTree.Element("Unknown", index=str(k)) for k in indices]
        models = sorted({Path(c.fmu).stem for c in ssp.components})
        root.set("description", f"A formation system as one FMU: {len(ssp.components)} FMU instances "
                                f"({', '.join(models)}), their connections and parameters, stepped together every "
                                f"{ssp.step_size:g} s (Jacobi). {host_sentence([r.spec for r in requirements])}")
        for name in ("author", "license"):  # the toolbox's: the builder's login name, and "Proprietary"
            root.attrib.pop(name, None)
        description = ElementTree.tostring(root, encoding="UTF-8", xml_declaration=True)
        for item in zin.infolist():
            zout.writestr(item, description if item.filename == "modelDescription.xml" else zin.read(item))
        zout.writestr(f"resources/{REQUIREMENTS_FILE}", requirements_text(root.get("modelName"), requirements))
        zout.writestr(DOCUMENTATION_FILE, documentation_page(description, requirements))
    return len(outputs)
