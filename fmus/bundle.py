"""An FMU's own copy of the code it runs, under a package name of its own.

All pythonfmu FMUs in one process share one interpreter and one ``sys.modules``
(pythonfmu issue 228), and pythonfmu imports an FMU's script by its module name: two
FMUs that bundle a ``wmr`` share the first one loaded (the second then misses
``wmr.planner``, or a second build of Robot runs the first build's code).  Folders cannot
separate them, names can: each FMU build bundles exactly its import closure
(:func:`import_closure`) as the package ``formation_<Model>_<hash12>``
(:func:`package_name`), with every absolute import of a project module rewritten to
import from that package (:func:`prefix_imports`), and an entry script of a name as unique
(:func:`entry_script`), which pythonfmu loads.  The model in the name keeps two FMUs of one
build apart too: a host may delete one FMU's folder while another still runs.

Rules for bundled code (refused at build time, naming file and line): no import of a project
module inside a function (a second load of the FMU reuses the modules of the first, whose
folder may be gone by then), and no ``import wmr.x`` without ``as`` (it binds the name
``wmr``, which the bundle does not have).

Bytecode (:func:`hash_pyc`): an FMU also carries, next to every ``.py`` file of its resources,
the file the building Python would cache it in (``__pycache__/<name>.<cache tag>.pyc``), as a
*checked hash-based* pyc (PEP 552): it holds a hash of the source it was compiled from, and the
importing Python compares it with the source it finds, whatever the extracted files' times.
So a host extracting the FMU into a fresh folder runs it without compiling its modules; another
Python version looks for another cache tag (and checks another magic number) and compiles the
sources, which stay the FMU's code; a pyc whose source differs is never used.
"""
from __future__ import annotations

import ast
import functools
import importlib.util
import marshal
import re
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator, Mapping

#: top-level modules that are neither a requirement nor ours: the standard library, and
#: pythonfmu, which its builder puts into every FMU
NOT_REQUIREMENTS = frozenset(sys.stdlib_module_names) | {"__future__", "pythonfmu"}
_OPTIONAL = frozenset({"ImportError", "ModuleNotFoundError"})
_FROM = re.compile(r"from(?:\s|\\\n)+")


@dataclass(frozen=True)
class Sources:
    """Where the project's modules are: ``packages`` under ``root``, and top-level ``modules``
    outside them (a controller kind's bundled algorithm and its FMU script), name -> file."""

    root: Path
    packages: tuple[str, ...]
    modules: Mapping[str, Path] = field(default_factory=dict)

    def ours(self, dotted: str) -> bool:
        """Whether ``dotted`` names a module of the project (one of these packages or modules)."""
        top = dotted.split(".")[0]
        return top in self.packages or top in self.modules

    def locate(self, dotted: str) -> Path | None:
        """The file of module ``dotted`` (a package's ``__init__.py``), or None."""
        if dotted in self.modules:
            return Path(self.modules[dotted])
        if dotted.split(".")[0] not in self.packages:
            return None
        base = self.root.joinpath(*dotted.split("."))
        for candidate in (base.with_suffix(".py"), base / "__init__.py"):
            if candidate.is_file():
                return candidate
        return None

    def relative(self, dotted: str) -> Path:
        """Where module ``dotted`` goes inside the bundle package."""
        path = self.locate(dotted)
        return Path(f"{dotted}.py") if dotted in self.modules else path.relative_to(self.root)


@dataclass(frozen=True)
class Closure:
    """What a script needs: the project modules (dotted name -> file) and the third-party
    top-level modules it imports (optional ones, guarded by ``except ImportError``, left out)."""

    modules: dict[str, Path]
    third_party: frozenset[str]


@dataclass(frozen=True)
class _Import:
    node: ast.stmt
    module: str  #: absolute, relative imports resolved
    names: tuple[str, ...]  #: the names of ``from module import names`` (empty for ``import``)
    lazy: bool  #: inside a function
    optional: bool  #: inside a ``try`` whose handlers catch ImportError


class _Imports(ast.NodeVisitor):
    """Every import of a module's syntax tree with its context."""

    def __init__(self, package: str):
        self.package = package  # the package relative imports start from
        self.found: list[_Import] = []
        self._functions = 0
        self._optional = 0

    def _function(self, node) -> None:
        self._functions += 1
        self.generic_visit(node)
        self._functions -= 1

    visit_FunctionDef = visit_AsyncFunctionDef = visit_Lambda = _function

    def visit_Try(self, node) -> None:
        catches = any(_catches_import_error(h.type) for h in node.handlers)
        self._optional += catches
        for statement in node.body:
            self.visit(statement)
        self._optional -= catches
        for part in node.handlers + node.orelse + node.finalbody:
            self.visit(part)

    visit_TryStar = visit_Try

    def _add(self, node, module: str, names: tuple[str, ...]) -> None:
        self.found.append(_Import(node, module, names, self._functions > 0, self._optional > 0))

    def visit_Import(self, node: ast.Import) -> None:
        for alias in node.names:
            self._add(node, alias.name, ())

    def visit_ImportFrom(self, node: ast.ImportFrom) -> None:
        module = node.module or ""
        if node.level:
            parts = self.package.split(".") if self.package else []
            base = parts[: len(parts) - node.level + 1]
            module = ".".join(base + ([node.module] if node.module else []))
        self._add(node, module, tuple(a.name for a in node.names))


def _catches_import_error(handler: ast.expr | None) -> bool:
    names = handler.elts if isinstance(handler, ast.Tuple) else [handler]
    return any(isinstance(n, ast.Name) and n.id in _OPTIONAL for n in names)


def _package_of(dotted: str, path: Path) -> str:
    """The package that relative imports in module ``dotted`` (file ``path``) start from."""
    return dotted if path.name == "__init__.py" else dotted.rpartition(".")[0]


def module_imports(path: Path, dotted: str) -> tuple[_Import, ...]:
    """The imports of the module ``dotted`` in ``path`` (parsed once per file version)."""
    stat = path.stat()
    return _module_imports(str(path), dotted, stat.st_mtime_ns, stat.st_size)


@functools.lru_cache(maxsize=512)
def _module_imports(path: str, dotted: str, _mtime: int, _size: int) -> tuple[_Import, ...]:
    visitor = _Imports(_package_of(dotted, Path(path)))
    visitor.visit(ast.parse(Path(path).read_text(encoding="utf-8"), filename=path))
    return tuple(visitor.found)


def import_closure(script: str, sources: Sources) -> Closure:
    """The project modules module ``script`` imports, transitively (itself included: every
    package on the way, ``from package import submodule`` followed), and the third-party
    top-level modules they import.

    Raises
    ------
    ValueError
        ``file:line`` of a project import inside a function, or of one that names no file.
    """
    modules: dict[str, Path] = {}
    third: set[str] = set()
    todo = [script]
    while todo:
        dotted = todo.pop()
        if dotted in modules:
            continue
        path = sources.locate(dotted)
        if path is None:
            raise ValueError(f"module {dotted} is not among the FMU's sources")
        modules[dotted] = path
        for imp in module_imports(path, dotted):
            where = f"{path}:{imp.node.lineno}"
            if not sources.ours(imp.module):
                top = imp.module.split(".")[0]
                if top not in NOT_REQUIREMENTS and not imp.optional:
                    third.add(top)
                continue
            if imp.lazy:
                raise ValueError(f"{where}: imports {imp.module} inside a function; an FMU's bundled code "
                                 "imports its own modules at the top (a second load of the FMU reuses "
                                 "the first one's modules, whose folder may be gone)")
            todo += _needed(imp, sources, where)
    return Closure(modules, frozenset(third))


def _needed(imp: _Import, sources: Sources, where: str) -> list[str]:
    """The project modules an import loads: every package on the way, and submodules named
    by ``from package import name``."""
    parts = imp.module.split(".")
    needed = [".".join(parts[:k]) for k in range(1, len(parts) + 1)]
    missing = [m for m in needed if sources.locate(m) is None]
    if missing:
        raise ValueError(f"{where}: imports {imp.module}, which is not among the FMU's sources")
    return needed + [f"{imp.module}.{name}" for name in imp.names if sources.locate(f"{imp.module}.{name}")]


# --------------------------------------------------------------------------- the rewrite
def prefix_imports(source: str, package: str, sources: Sources, where: str = "<source>") -> str:
    """``source`` with every absolute import of a project module importing from ``package``.

    ``from wmr.x import y`` -> ``from P.wmr.x import y``; ``import wmr.x as y`` ->
    ``import P.wmr.x as y``; ``import mod`` of a top-level module -> ``from P import mod``.
    Only text is inserted: comments, layout and line numbers stay.  The result is parsed
    again and must be the original syntax tree with exactly these changes.

    Raises
    ------
    ValueError
        ``where:line`` of an ``import wmr.x`` without ``as``.
    """
    tree = ast.parse(source, filename=where)
    lines = source.splitlines(keepends=True)
    starts = [0]
    for line in lines:
        starts.append(starts[-1] + len(line))

    def position(lineno: int, col: int) -> int:  # col is a UTF-8 byte offset
        return starts[lineno - 1] + len(lines[lineno - 1].encode("utf-8")[:col].decode("utf-8"))

    inserts = []
    for node, kind in _project_imports(tree, sources, where):
        if kind == "from":
            inserts.append((_FROM.match(source, position(node.lineno, node.col_offset)).end(), f"{package}."))
        elif kind == "import-top":
            inserts.append((position(node.lineno, node.col_offset), f"from {package} "))
        else:
            inserts += [(position(a.lineno, a.col_offset), f"{package}.") for a in node.names if sources.ours(a.name)]
    out = source
    for pos, text in sorted(inserts, reverse=True):
        out = out[:pos] + text + out[pos:]
    expected = _prefixed_tree(tree, package, sources, where)
    if ast.dump(ast.parse(out)) != ast.dump(expected):
        raise AssertionError(f"{where}: the import rewrite changed more than module names")
    return out


def _project_imports(tree: ast.AST, sources: Sources, where: str) -> Iterator[tuple[ast.stmt, str]]:
    """Every absolute import of a project module, with how it is rewritten: ``from``
    (``from P.m import``), ``import-top`` (``import m`` -> ``from P import m``) or ``import-as``."""
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.level == 0 and sources.ours(node.module):
            yield node, "from"
        elif isinstance(node, ast.Import) and any(sources.ours(a.name) for a in node.names):
            if all(sources.ours(a.name) and "." not in a.name for a in node.names):
                yield node, "import-top"
                continue
            bare = [a.name for a in node.names if sources.ours(a.name) and a.asname is None]
            if bare:
                raise ValueError(f"{where}:{node.lineno}: 'import {bare[0]}' binds a name the bundle does not "
                                 f"have; write 'from ... import ...' or 'import {bare[0]} as NAME'")
            yield node, "import-as"


def _prefixed_tree(tree: ast.AST, package: str, sources: Sources, where: str) -> ast.AST:
    """What :func:`prefix_imports` must give, as a syntax tree (``tree`` is changed)."""
    plan = list(_project_imports(tree, sources, where))
    for node, kind in plan:
        if kind == "from":
            node.module = f"{package}.{node.module}"
        elif kind == "import-as":
            for alias in node.names:
                if sources.ours(alias.name):
                    alias.name = f"{package}.{alias.name}"
    return _TopImports(package, {id(node) for node, kind in plan if kind == "import-top"}).visit(tree)


class _TopImports(ast.NodeTransformer):
    """``import m`` of project top-level modules (the statements ``ids``) -> ``from P import m``."""

    def __init__(self, package: str, ids: set[int]):
        self.package, self.ids = package, ids

    def visit_Import(self, node: ast.Import):
        return ast.ImportFrom(module=self.package, names=node.names, level=0) if id(node) in self.ids else node


# --------------------------------------------------------------------------- names and entry
def package_name(model: str, digest: str) -> str:
    """``formation_<model>_<digest[:12]>``: the bundle package of one FMU build."""
    return f"formation_{model}_{digest[:12]}"


def entry_module(model: str, digest: str) -> str:
    """The module name of the FMU's entry script (the one pythonfmu loads)."""
    return f"{package_name(model, digest)}_entry"


def entry_script(model: str, digest: str, slave_module: str, modules: Mapping[str, str]) -> str:
    """The text of the FMU's entry script.

    Parameters
    ----------
    model : str
        The slave class (and model) name.
    digest : str
        The FMU's source hash.
    slave_module : str
        The module inside the bundle package that defines the class (``fmus.robot_fmu``).
    modules : mapping
        Third-party module -> distribution, every Python package the FMU imports.
    """
    package = package_name(model, digest)
    return f'''"""{model}.fmu's entry point: its slave class from its own copy of the sources (package {package})."""
import ctypes as _ctypes

# pythonfmu 0.7.0 runs this file again at every fmi2Instantiate, then releases a reference of
# this module's dict that it only borrowed (PyModule_GetDict): give that reference back
_ctypes.pythonapi.Py_IncRef(_ctypes.py_object(globals()))

from {package}.fmus import host as _host  # noqa: E402  (standard library only)

_host.configure({model!r}, {dict(sorted(modules.items()))!r})
try:
    _host.require()
    from {package}.{slave_module} import {model}
except Exception as _exc:  # noqa: BLE001 -- a missing package, too old a Python ...: said, not crashed
    {model} = _host.unavailable_slave(_exc)
'''


# --------------------------------------------------------------------------- bytecode
#: PEP 552 flags of a pyc validated against its source's hash (bit 0: hash-based, bit 1: checked)
CHECKED_HASH_FLAGS = 0b11


def pyc_path(source: str) -> str | None:
    """Where this Python looks for the bytecode of the module file ``source`` (a POSIX path
    relative to a folder on ``sys.path``), relative likewise; None if it caches none."""
    if sys.implementation.cache_tag is None:
        return None
    folder, _, name = source.rpartition("/")
    cached = f"__pycache__/{name[:-3]}.{sys.implementation.cache_tag}.pyc"
    return f"{folder}/{cached}" if folder else cached


def hash_pyc(source: bytes, filename: str) -> bytes:
    """The checked hash-based pyc of ``source`` as this Python's import system would compile it
    (``compile(source, filename, "exec", dont_inherit=True)``, no optimisation: the file name
    :func:`pyc_path` gives is the one read without ``-O``)."""
    code = compile(source, filename, "exec", dont_inherit=True, optimize=0)
    return (importlib.util.MAGIC_NUMBER + CHECKED_HASH_FLAGS.to_bytes(4, "little")
            + importlib.util.source_hash(source) + marshal.dumps(code))
