"""Build the project's FMUs, and tell whether a built FMU is stale.

Every ``fmus/*_fmu.py`` script defines exactly one FMU class (a subclass of
:class:`fmus.base.FormationSlave`); the FMU is named after the class
(``Robot`` -> ``Robot.fmu``).

What an FMU bundles (:mod:`fmus.bundle`): exactly the project modules its script
imports (the import closure through :data:`PACKAGES`), as the package
``resources/formation_<Model>_<hash12>/`` with their imports of project modules
rewritten to import from it, and the entry script
``resources/formation_<Model>_<hash12>_entry.py`` that pythonfmu loads: all pythonfmu
FMUs of a process share one ``sys.modules``, so each FMU build runs its own code under
names of its own (pythonfmu issue 228).  Besides: ``resources/source_hash.txt``, the
:func:`source_hash` of the sources it was built from, also written as the
modelDescription ``version`` (an FMU whose stored hash differs from the current
sources' is stale); ``resources/requirements.txt``, the Python packages it imports
(:mod:`fmus.describe`: derived from the closure, the packages' metadata and
``pyproject.toml``), also said in one sentence of the model description; and
``documentation/index.html``; and, for every ``.py`` file of ``resources/``, its
bytecode as this Python caches it, checked against the source's hash at import
(:func:`fmus.bundle.hash_pyc`: an optimisation, derived from the bundled sources,
so the source hash covers it).

A controller kind registered with an FMU script outside ``fmus/``
(:attr:`controllers.registry.ControllerKind.fmu_script`) is built too; its
``bundle`` files (its algorithm module) join the closure as top-level modules of the
package (other files go to ``resources/``), and its hash covers them.

Generated artefacts (:data:`ARTEFACTS`): the NonlinearMPC FMU also bundles the
compiled library of its hot path (:mod:`controllers.nmpc_codegen`, for
:data:`NMPC_HORIZONS`), which the FMU loads from its resources.  Where it cannot
be made (no CasADi, no C compiler) the FMU is built without it and runs the NumPy
path; the build says so in one line, and the FMU's ``generated_code`` output.
The library is derived from the bundled sources, so the source hash covers it.
"""
from __future__ import annotations

import ast
import hashlib
import os
import shutil
import sys
import tempfile
import uuid
import zipfile
from pathlib import Path
from typing import Callable, Iterable, Sequence

from pythonfmu.builder import FmuBuilder

import fmus
from controllers import registry
from fmus import bundle, describe
from fmus.base import SOURCE_HASH_FILE
from fmus.host import DOCUMENTATION_FILE, REQUIREMENTS_FILE

#: root of the repository (holds the packages below)
REPO_ROOT = Path(fmus.__file__).resolve().parent.parent
#: the project's packages, whose modules an FMU bundles as far as its script imports them;
#: the last one holds the FMU scripts
PACKAGES = ("wmr", "controllers", "fmus")
FMUS_DIR = REPO_ROOT / "fmus"
SCRIPT_GLOB = "*_fmu.py"
#: base class every FMU class derives from, by name
SLAVE_BASES = ("FormationSlave", "ControllerSlave")
#: NMPC horizons whose generated library the NonlinearMPC FMU bundles (the default Np)
NMPC_HORIZONS = (registry.ControllerConfig().horizon,)
#: pythonfmu model options (``FMI2_MODEL_OPTIONS`` names) every FMU is built with:
#: fmi2Get/SetFMUstate and fmi2(De)SerializeFMUstate (fmus.base.FormationSlave)
MODEL_OPTIONS = {"canGetAndSetFMUstate": True, "canSerializeFMUstate": True}


def source_files(root: Path = REPO_ROOT) -> list[Path]:
    """All ``*.py`` files of :data:`PACKAGES` under ``root``, relative, sorted.

    ``__pycache__`` directories are skipped.
    """
    files = []
    for package in PACKAGES:
        files += [p.relative_to(root) for p in (root / package).rglob("*.py")
                  if "__pycache__" not in p.parts]
    return sorted(files, key=lambda p: p.as_posix())


def source_hash(root: Path = REPO_ROOT) -> str:
    """SHA-256 (hex) over the relative path and content of every :func:`source_files` file."""
    digest = hashlib.sha256()
    for rel in source_files(root):
        data = (root / rel).read_bytes()
        digest.update(f"{rel.as_posix()}\0{len(data)}\0".encode())
        digest.update(data)
    return digest.hexdigest()


def fmu_class_name(script: Path) -> str:
    """Name of the one top-level class of ``script`` that derives from :data:`SLAVE_BASES`.

    Read from the syntax tree, without importing the script.
    """
    tree = ast.parse(script.read_text(encoding="utf-8"), filename=str(script))
    names = [node.name for node in tree.body if isinstance(node, ast.ClassDef)
             and any(isinstance(b, ast.Name) and b.id in SLAVE_BASES for b in node.bases)]
    if len(names) != 1:
        raise ValueError(f"{script}: expected exactly one class deriving from one of {SLAVE_BASES}, "
                         f"found {names}")
    return names[0]


def discover_scripts(directory: Path = FMUS_DIR) -> dict[str, Path]:
    """Map FMU (class) name -> script for every ``*_fmu.py`` in ``directory``.

    Raises
    ------
    ValueError
        If two scripts define classes of the same name.
    """
    scripts: dict[str, Path] = {}
    for script in sorted(directory.glob(SCRIPT_GLOB)):
        name = fmu_class_name(script)
        if name in scripts:
            raise ValueError(f"FMU class {name} defined in both {scripts[name]} and {script}")
        scripts[name] = script
    return scripts


#: FMU name -> script, for every FMU script of the repository
FMU_SCRIPTS: dict[str, Path] = discover_scripts()


def fmu_scripts() -> dict[str, Path]:
    """FMU name -> script: :data:`FMU_SCRIPTS` and the FMU scripts of controller kinds registered
    from outside ``fmus/``."""
    scripts = dict(FMU_SCRIPTS)
    for kind in registry.kinds():
        if kind.fmu_script is not None:
            scripts[kind.model] = Path(kind.fmu_script)
    return scripts


def _bundle(name: str) -> tuple[Path, ...]:
    """Extra files of FMU ``name`` (a registered kind's ``bundle``)."""
    kind = registry.by_model(name)
    return tuple(Path(p) for p in kind.bundle) if kind is not None and kind.fmu_script is not None else ()


def _extra_hash(digest: str, extra: Sequence[Path]) -> str:
    """The source hash of an FMU with extra bundled files: ``digest`` and every file's name and content."""
    if not extra:
        return digest
    h = hashlib.sha256(digest.encode())
    for path in extra:
        data = Path(path).read_bytes()
        h.update(f"{Path(path).name}\0{len(data)}\0".encode())
        h.update(data)
    return h.hexdigest()


def _nmpc_libraries(folder: Path) -> tuple[list[Path], str]:
    """The NMPC's generated libraries for :data:`NMPC_HORIZONS`, copied into ``folder``
    (from the in-process cache, compiled there if needed); returns (files, notice)."""
    from controllers.nmpc import generated_spec
    from controllers.nmpc_codegen import CodegenUnavailable, cached_library

    files = []
    try:
        for horizon in NMPC_HORIZONS:
            files.append(Path(shutil.copy2(cached_library(generated_spec(horizon)), folder)))
    except CodegenUnavailable as exc:
        return [], f"no generated code ({exc}): its NMPC runs the NumPy path"
    return files, f"hot path as generated C for horizon {', '.join(map(str, NMPC_HORIZONS))}"


def _plant_library(folder: Path) -> tuple[list[Path], str]:
    """The Robot's generated step (:data:`fmus.robot_fmu.PLANT_SPEC`) copied into ``folder``."""
    from fmus.robot_fmu import PLANT_SPEC
    from wmr.codegen import CodegenUnavailable, cached_library

    try:
        return [Path(shutil.copy2(cached_library(PLANT_SPEC), folder))], \
            f"step as generated C ({PLANT_SPEC.substeps} RK4 sub-steps)"
    except CodegenUnavailable as exc:
        return [], f"no generated code ({exc}): the float path integrates"


#: generated artefacts bundled into an FMU's ``resources/``, by FMU name: a function that
#: writes them into a folder and returns (their paths, a one-line notice for the build)
ARTEFACTS: dict[str, Callable[[Path], tuple[list[Path], str]]] = {"NonlinearMPC": _nmpc_libraries,
                                                                  "Robot": _plant_library}


def fmu_source_hash(fmu_path: Path) -> str | None:
    """The source hash stored in an FMU, or None (no file, not a zip, no hash)."""
    try:
        with zipfile.ZipFile(fmu_path) as zf:
            return zf.read(f"resources/{SOURCE_HASH_FILE}").decode("ascii").strip()
    except (FileNotFoundError, IsADirectoryError, KeyError, zipfile.BadZipFile):
        return None


def is_stale(fmu_path: Path) -> bool:
    """Whether ``fmu_path`` is missing or was built from other sources than the current ones."""
    return fmu_source_hash(fmu_path) != source_hash()


def build_fmus(out_dir: Path, names: Iterable[str] | None = None, force: bool = False,
               progress: Callable[[str], None] | None = None) -> dict[str, Path]:
    """Build the FMUs ``names`` (default: all of :func:`fmu_scripts`) into ``out_dir``.

    Parameters
    ----------
    out_dir : Path
        Destination directory (created if needed); FMU ``N`` goes to ``out_dir/N.fmu``.
    names : iterable of str, optional
        FMU names, keys of :func:`fmu_scripts`.
    force : bool
        Rebuild even the FMUs that are up to date.
    progress : callable, optional
        Called with one message per FMU ("building Robot.fmu", "Robot.fmu is up to date").

    Returns
    -------
    dict[str, Path]
        FMU name -> path of the (rebuilt or up-to-date) FMU.

    Raises
    ------
    ValueError
        For an unknown name, or bundled code that breaks the rules of :mod:`fmus.bundle`, or
        that imports a package ``pyproject.toml`` does not declare.
    """
    scripts = fmu_scripts()
    names = list(scripts) if names is None else list(names)
    unknown = sorted(set(names) - scripts.keys())
    if unknown:
        raise ValueError(f"unknown FMU(s) {unknown}; known: {sorted(scripts)}")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    report = progress or (lambda msg: None)
    built = {}
    with tempfile.TemporaryDirectory(prefix="formation_fmus_") as tmp:
        stage = Path(tmp)
        digest = _stage_sources(stage)
        staging = None
        for name in names:
            target = out_dir / f"{name}.fmu"
            extra = _bundle(name)
            wanted = _extra_hash(digest, extra)
            if force or fmu_source_hash(target) != wanted:
                report(f"building {target.name}")
                artefacts = []
                if name in ARTEFACTS:
                    folder = Path(tmp) / "artefacts" / name
                    folder.mkdir(parents=True)
                    artefacts, notice = ARTEFACTS[name](folder)
                    report(f"{target.name}: {notice}")
                staging = staging or _Staging()
                script = scripts[name]
                staged = stage / PACKAGES[-1] / script.name if script.parent == FMUS_DIR else script
                _build_one(staged, stage, target, tuple(extra) + tuple(artefacts), wanted, staging)
            else:
                report(f"{target.name} is up to date")
            built[name] = target
    return built


def _stage_sources(stage: Path) -> str:
    """Copy the ``*.py`` files of :data:`PACKAGES` into ``stage``.

    Returns
    -------
    str
        The source hash of the staged copy.
    """
    for rel in source_files():
        (stage / rel).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(REPO_ROOT / rel, stage / rel)
    return source_hash(stage)


#: the bundle package's name while a source is rewritten once for every FMU of a build
_PLACEHOLDER = "formation_bundle_placeholder"


class _Staging:
    """What every FMU of one build shares: the project's declared dependencies and the modules
    they provide, and each source file rewritten once (under :data:`_PLACEHOLDER`)."""

    def __init__(self):
        self.declared = describe.declared_dependencies(REPO_ROOT / "pyproject.toml")
        self.provided = describe.provided_modules(self.declared)
        self._rewritten: dict[tuple[Path, tuple], str] = {}

    def rewritten(self, path: Path, sources: bundle.Sources) -> str:
        """``path``'s text with its project imports under :data:`_PLACEHOLDER`."""
        key = (path, tuple(sorted(sources.modules)))
        if key not in self._rewritten:
            text = path.read_text(encoding="utf-8")
            if _PLACEHOLDER in text:
                raise ValueError(f"{path}: uses the name {_PLACEHOLDER}, which the FMU builder reserves")
            self._rewritten[key] = bundle.prefix_imports(text, _PLACEHOLDER, sources, str(path))
        return self._rewritten[key]


def _sources_for(script: Path, stage: Path, extra: Sequence[Path]) -> tuple[bundle.Sources, str]:
    """The project modules an FMU may bundle (the staged packages, its bundled ``*.py``
    files, its script when it lies outside them) and the script's module name."""
    inside = script.parent == stage / PACKAGES[-1]
    modules = {Path(p).stem: Path(p) for p in extra if Path(p).suffix == ".py"}
    if not inside:
        modules[script.stem] = script
    dotted = f"{PACKAGES[-1]}.{script.stem}" if inside else script.stem
    return bundle.Sources(stage, PACKAGES, modules), dotted


def _stage_fmu(script: Path, stage: Path, folder: Path, extra: Sequence[Path], digest: str,
               staging: _Staging) -> tuple[Path, list[describe.Requirement]]:
    """Write FMU ``folder``: the bundle package (the closure of ``script``, rewritten), the
    requirements, the source hash and the entry script; returns the entry script and the
    requirements."""
    name = fmu_class_name(script)
    sources, dotted = _sources_for(script, stage, extra)
    closure = bundle.import_closure(dotted, sources)
    package = bundle.package_name(name, digest)
    for module, path in closure.modules.items():
        target = folder / package / sources.relative(module)
        target.parent.mkdir(parents=True, exist_ok=True)
        target.write_text(staging.rewritten(path, sources).replace(_PLACEHOLDER, package), encoding="utf-8")
    (folder / package / "__init__.py").write_text(
        f'"""{name}.fmu\'s own copy of the formation-fmu sources it runs (source hash {digest[:12]}...)."""\n',
        encoding="utf-8")
    reqs = describe.requirements(closure.third_party, staging.declared, staging.provided)
    (folder / REQUIREMENTS_FILE).write_text(describe.requirements_text(name, reqs), encoding="utf-8")
    (folder / SOURCE_HASH_FILE).write_text(digest + "\n", encoding="ascii")
    entry = folder / f"{bundle.entry_module(name, digest)}.py"
    entry.write_text(bundle.entry_script(name, digest, dotted, {r.module: r.distribution for r in reqs}),
                     encoding="utf-8")
    return entry, reqs


def _add_bytecode(zf: zipfile.ZipFile) -> None:
    """Write the checked hash-based pyc of every ``resources/**.py`` file of the archive ``zf``
    (open for appending) where this Python looks for it (:func:`fmus.bundle.pyc_path`)."""
    names = set(zf.namelist())
    for name in sorted(names):
        if not (name.startswith("resources/") and name.endswith(".py")):
            continue
        cached = bundle.pyc_path(name)
        if cached is not None and cached not in names:
            zf.writestr(cached, bundle.hash_pyc(zf.read(name), name))


def _build_one(script: Path, stage: Path, target: Path, extra: Sequence[Path] = (),
               digest: str | None = None, staging: _Staging | None = None) -> None:
    """Build ``script`` from the staged sources (and ``extra`` files: a kind's bundle, generated artefacts, put at the top of
    ``resources/``) into ``target``, replaced
    atomically; ``digest`` is the hash written into it (default: the staged sources').

    pythonfmu's builder imports the entry script and the bundle package with their
    directory on ``sys.path`` and leaves both behind; they are undone here (modules this
    process had loaded before, e.g. from an FMU of the same build, are kept).
    """
    partial = target.with_name(f".{target.stem}.{os.getpid()}.{uuid.uuid4().hex[:8]}.partial.fmu")  # one per builder
    digest = digest or source_hash(stage)
    folder = stage / f".{target.stem}"
    folder.mkdir(exist_ok=True)
    entry, reqs = _stage_fmu(script, stage, folder, extra, digest, staging or _Staging())
    package = bundle.package_name(fmu_class_name(script), digest)

    def loaded() -> set[str]:  # the modules of this FMU build in sys.modules
        return {m for m in sys.modules if m in (entry.stem, package) or m.startswith(package + ".")}

    saved_path, before = list(sys.path), loaded()
    project_files = [folder / package, folder / REQUIREMENTS_FILE, folder / SOURCE_HASH_FILE] + [
        Path(p) for p in extra if Path(p).suffix != ".py"]
    try:
        FmuBuilder.build_FMU(entry, dest=partial, project_files=project_files, **MODEL_OPTIONS)
        with zipfile.ZipFile(partial, "a", zipfile.ZIP_DEFLATED) as zf:
            zf.writestr(DOCUMENTATION_FILE, describe.documentation_page(zf.read("modelDescription.xml"), reqs))
            _add_bytecode(zf)
        os.replace(partial, target)
    finally:
        sys.path[:] = saved_path
        for module in loaded() - before:
            del sys.modules[module]
        partial.unlink(missing_ok=True)
