"""What an FMU says about itself: the Python packages its host needs, and its documentation page.

The package list is derived, never written by hand: the third-party modules of the FMU's
import closure (:func:`fmus.bundle.import_closure`), their distributions from the installed
packages' metadata, the version specifier from the project's own dependency list
(``pyproject.toml``, or the installed project's metadata), and the version built with.
An FMU that imports a package the project does not declare is a build error.

Build time only (the FMUs do not bundle this module); the container FMU of a whole system
(:mod:`orchestrator.cosim.container`) describes itself with it too: :func:`fmu_requirements`,
:func:`merge`, :func:`host_sentence`.
"""
from __future__ import annotations

import html
import importlib.metadata as metadata
import inspect
import re
import tomllib
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Mapping
from xml.etree import ElementTree

from fmus.host import DOCUMENTATION_FILE, PYTHON_FLOOR, REQUIREMENTS_FILE, host_sentence

#: the project's distribution name (its metadata holds the dependency list when installed)
DISTRIBUTION = "formation-fmu"
_NAME = re.compile(r"^\s*([A-Za-z0-9][A-Za-z0-9._-]*)")
#: an FMI scalar that is one element of an array-like port
_ELEMENT = re.compile(r"^(?P<base>.*)\[(?P<k>\d+)\]$")
_CAUSALITIES = (("parameter", "Parameters"), ("calculatedParameter", "Calculated parameters"),
                ("input", "Inputs"), ("output", "Outputs"))


def normalise(name: str) -> str:
    """A distribution name as packaging compares it (PEP 503)."""
    return re.sub(r"[-_.]+", "-", name).lower()


@dataclass(frozen=True)
class Requirement:
    """One Python package an FMU imports."""

    module: str  #: the name it is imported as (``sklearn``)
    distribution: str  #: the name pip installs (``scikit-learn``)
    specifier: str  #: the project's version specifier (``>=1.26``), may be empty
    built_with: str  #: the version the FMU was built with

    @property
    def spec(self) -> str:
        """``numpy>=1.26``."""
        return f"{self.distribution}{self.specifier}"

    def line(self) -> str:
        """Its line of ``requirements.txt``."""
        return f"{self.spec}  # built with {self.distribution} {self.built_with}; imported as {self.module}"

    @classmethod
    def parse(cls, line: str) -> Requirement:
        """The requirement of a :meth:`line`; ValueError for another line."""
        match = _LINE.match(line.strip())
        if match is None:
            raise ValueError(f"not a requirement line of an FMU of this component set: {line!r}")
        return cls(match["module"], match["dist"], match["spec"], match["version"])


_LINE = re.compile(r"^(?P<dist>[A-Za-z0-9][A-Za-z0-9._-]*)(?P<spec>[^#]*?)\s*# built with (?P=dist) "
                   r"(?P<version>\S+); imported as (?P<module>\w+)$")


def fmu_requirements(fmu: Path) -> list[Requirement]:
    """The requirements an FMU of this component set lists in its ``resources/requirements.txt``."""
    with zipfile.ZipFile(fmu) as zf:
        text = zf.read(f"resources/{REQUIREMENTS_FILE}").decode("utf-8")
    return [Requirement.parse(line) for line in text.splitlines() if line.strip() and not line.startswith("#")]


def merge(lists: Iterable[Iterable[Requirement]]) -> list[Requirement]:
    """One requirement per distribution (the first seen), sorted by module."""
    out: dict[str, Requirement] = {}
    for reqs in lists:
        for r in reqs:
            out.setdefault(normalise(r.distribution), r)
    return sorted(out.values(), key=lambda r: r.module)


def declared_dependencies(pyproject: Path | None) -> dict[str, tuple[str, str]]:
    """The project's main dependencies: normalised name -> (name, specifier), from
    ``pyproject`` when the file exists (a checkout), else from the installed project's metadata."""
    if pyproject is not None and Path(pyproject).is_file():
        with open(pyproject, "rb") as f:
            entries = tomllib.load(f)["project"]["dependencies"]
    else:
        try:
            entries = [r for r in metadata.requires(DISTRIBUTION) or [] if "extra ==" not in r]
        except metadata.PackageNotFoundError:
            raise ValueError(f"cannot tell which packages the FMUs may import: no {pyproject} and "
                             f"{DISTRIBUTION} is not installed") from None
    out = {}
    for entry in entries:
        requirement = entry.split(";")[0].strip()
        name = _NAME.match(requirement).group(1)
        out[normalise(name)] = (name, requirement[len(name):].strip())
    return out


def provided_modules(declared: Mapping[str, tuple[str, str]]) -> dict[str, str]:
    """Top-level module -> distribution, for the installed distributions of ``declared``
    (their ``top_level.txt``, else the first part of their files' paths)."""
    out: dict[str, str] = {}
    for name, _ in declared.values():
        try:
            dist = metadata.distribution(name)
        except metadata.PackageNotFoundError:
            continue
        top = dist.read_text("top_level.txt")
        modules = set(top.split()) if top else {
            f.parts[0] if len(f.parts) > 1 else inspect.getmodulename(f.name) for f in dist.files or ()
            if not f.parts[0].endswith((".dist-info", ".data")) and f.parts[0] != ".."}
        for module in modules - {None, "__pycache__"}:
            out.setdefault(module, dist.metadata["Name"])
    return out


def requirements(modules: Iterable[str], declared: Mapping[str, tuple[str, str]],
                 provided: Mapping[str, str] | None = None) -> list[Requirement]:
    """The :class:`Requirement` of every third-party top-level module in ``modules``, sorted.

    ``provided`` maps module -> distribution (default: :func:`provided_modules` of ``declared``).

    Raises
    ------
    ValueError
        For a module that no installed distribution of ``declared`` provides.
    """
    provided = provided_modules(declared) if provided is None else provided
    out = []
    for module in sorted(set(modules)):
        if module not in provided:
            raise ValueError(f"the FMU imports {module!r}, which no installed package of pyproject.toml's "
                             "[project] dependencies provides: declare the package that does")
        dist = provided[module]
        name, specifier = declared[normalise(dist)]
        out.append(Requirement(module, name, specifier, metadata.version(dist)))
    return out


def requirements_text(model: str, reqs: Iterable[Requirement]) -> str:
    """The FMU's ``resources/requirements.txt`` (pip reads it: ``pip install -r``)."""
    floor = ".".join(map(str, PYTHON_FLOOR))
    return (f"# The Python packages {model}.fmu imports: install them into the Python >= {floor} the host loads\n"
            f"# (python -m pip install -r {REQUIREMENTS_FILE})\n" + "".join(f"{r.line()}\n" for r in reqs))


def documentation_page(model_description: bytes, reqs: Iterable[Requirement]) -> str:
    """The FMU's ``documentation/index.html``: what it models, what its host needs, its
    variables (one table per causality, array elements ``x[1..n]`` in one row)."""
    root = ElementTree.fromstring(model_description)
    e = html.escape
    name = root.get("modelName")
    floor = ".".join(map(str, PYTHON_FLOOR))
    rows = "".join(f"<tr><td><code>{e(r.distribution)}</code></td><td><code>{e(r.specifier or 'any')}</code></td>"
                   f"<td>{e(r.built_with)}</td><td><code>{e(r.module)}</code></td></tr>" for r in reqs)
    units = {u.get("name") for u in root.iter("Unit")}
    sections = "".join(_variable_table(title, group) for title, group in _by_causality(root))
    experiment = root.find("DefaultExperiment")
    step = experiment.get("stepSize") if experiment is not None else None
    version = root.get("version")
    return f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>{e(name)}</title>
<style>body{{font-family:sans-serif;max-width:70em;margin:2em auto;line-height:1.4}}
table{{border-collapse:collapse}}td,th{{border:1px solid #bbb;padding:.2em .5em;text-align:left;vertical-align:top}}
code{{font-size:95%}}</style></head><body>
<h1>{e(name)}</h1>
<p>{e(root.get("description") or "")}</p>
<p>FMI {e(root.get("fmiVersion") or "")} co-simulation FMU of formation-fmu, built with {e(root.get("generationTool") or "")}
{f"from the sources {e(version)}" if version else ""}{f"; communication step {e(step)} s by default" if step else ""}.
Units used: {e(", ".join(sorted(units)) or "none")}.</p>
<h2>What the host needs</h2>
<p>This FMU runs Python code: the host process must have a Python {floor} or newer interpreter loaded.
Python hosts (fmpy, libcosimpy, ecospy) are one; a C or C++ host (the ecos command line, for example) must
preload that interpreter's shared library <code>libpython3.X.so</code> (<code>LD_PRELOAD</code>) and find it as the
first <code>python3</code> on <code>PATH</code>. That Python must be able to import:</p>
<table><tr><th>package</th><th>version</th><th>built with</th><th>imported as</th></tr>{rows}</table>
<p>The same list is <code>resources/{REQUIREMENTS_FILE}</code> inside this FMU: <code>python -m pip install -r
{REQUIREMENTS_FILE}</code>. When something is missing, the FMU says so in one line on standard error and through
the host's FMI logger (whatever <code>loggingOn</code> is), e.g. "{e(name)}.fmu needs the Python package 'numpy'
(pip install numpy) ...", and <code>fmi2DoStep</code> returns <code>fmi2Fatal</code>.</p>
<p>Every FMU of formation-fmu bundles its own Python code under <code>resources/</code>, in a package named after its
build, so that any mix of FMUs and builds runs in one process, each with its own code.</p>
<h2>Variables</h2>
{sections}
</body></html>
"""


def _by_causality(root) -> list[tuple[str, list]]:
    variables = list(root.find("ModelVariables"))
    out = []
    for causality, title in _CAUSALITIES:
        group = [v for v in variables if v.get("causality", "local") == causality]
        if group:
            out.append((title, group))
    return out


def _variable_table(title: str, variables: list) -> str:
    """One table: name, type, unit, start, description, with consecutive elements of an array merged."""
    e = html.escape
    rows, k = [], 0
    while k < len(variables):
        first = variables[k]
        typed = next(iter(first))
        key = _row_key(first)
        n = 1
        match = _ELEMENT.match(first.get("name"))
        if match is not None and match["k"] == "1":
            while k + n < len(variables) and _row_key(variables[k + n]) == key and \
                    variables[k + n].get("name") == f"{match['base']}[{n + 1}]":
                n += 1
        starts = {next(iter(v)).get("start") for v in variables[k:k + n]}
        start = starts.pop() if len(starts) == 1 else "per element"
        label = first.get("name") if n == 1 else f"{match['base']}[1..{n}]"
        rows.append(f"<tr><td><code>{e(label)}</code></td><td>{typed.tag}</td><td>{e(typed.get('unit', ''))}</td>"
                    f"<td>{e(start or '')}</td><td>{e(first.get('variability', ''))}</td>"
                    f"<td>{e(first.get('description', ''))}</td></tr>")
        k += n
    return (f"<h3>{e(title)} ({len(variables)})</h3><table><tr><th>name</th><th>type</th><th>unit</th>"
            f"<th>start</th><th>variability</th><th>description</th></tr>{''.join(rows)}</table>\n")


def _row_key(variable) -> tuple:
    typed = next(iter(variable))
    base = _ELEMENT.match(variable.get("name"))
    return (base["base"] if base else None, typed.tag, typed.get("unit"), variable.get("causality"),
            variable.get("variability"), variable.get("description"))

