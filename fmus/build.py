"""Build the project's FMUs, and tell whether a built FMU is stale.

Every ``fmus/*_fmu.py`` script defines exactly one FMU class (a subclass of
:class:`fmus.base.FormationSlave`); the FMU is named after the class
(``Robot`` -> ``Robot.fmu``).  Script and class names are unique per FMU:
all pythonfmu FMUs loaded into one process share ``sys.modules`` (pythonfmu
issue 228).

The FMU bundles copies of the packages :data:`PACKAGES` (only their ``*.py``
files) and ``resources/source_hash.txt``, the :func:`source_hash` of exactly
those copies, also written as the modelDescription ``version``.  An FMU whose
stored hash differs from the current sources' is stale.

A controller kind registered with an FMU script outside ``fmus/``
(:attr:`controllers.registry.ControllerKind.fmu_script`) is built too, with its
``bundle`` files copied beside the packages (and covered by its hash).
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
from fmus.base import SOURCE_HASH_FILE

#: root of the repository (holds the packages below)
REPO_ROOT = Path(fmus.__file__).resolve().parent.parent
#: packages bundled into every FMU; the last one holds the FMU scripts
PACKAGES = ("wmr", "controllers", "fmus")
FMUS_DIR = REPO_ROOT / "fmus"
SCRIPT_GLOB = "*_fmu.py"
#: base class every FMU class derives from, by name
SLAVE_BASES = ("FormationSlave", "ControllerSlave")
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
        for name in names:
            target = out_dir / f"{name}.fmu"
            extra = _bundle(name)
            wanted = _extra_hash(digest, extra)
            if force or fmu_source_hash(target) != wanted:
                report(f"building {target.name}")
                script = scripts[name]
                staged = stage / PACKAGES[-1] / script.name if script.parent == FMUS_DIR else script
                _build_one(staged, stage, target, extra, wanted)
            else:
                report(f"{target.name} is up to date")
            built[name] = target
    return built


def _stage_sources(stage: Path) -> str:
    """Copy the ``*.py`` files of :data:`PACKAGES` and write their hash into ``stage``.

    Returns
    -------
    str
        The source hash of the staged copy.
    """
    for rel in source_files():
        (stage / rel).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(REPO_ROOT / rel, stage / rel)
    digest = source_hash(stage)
    (stage / SOURCE_HASH_FILE).write_text(digest + "\n", encoding="ascii")
    return digest


def _build_one(script: Path, stage: Path, target: Path, extra: Sequence[Path] = (),
               digest: str | None = None) -> None:
    """Build ``script`` from the staged sources (and ``extra`` files) into ``target``, replaced
    atomically; ``digest`` is the hash written into it (default: the staged sources').

    pythonfmu's builder imports the script as a top-level module with its
    directory on ``sys.path`` and leaves both behind; they are undone here so
    that a later in-process load of the FMU imports its own bundled copy.
    """
    partial = target.with_name(f".{target.stem}.{os.getpid()}.{uuid.uuid4().hex[:8]}.partial.fmu")  # one per builder
    saved_path = list(sys.path)
    had_module = script.stem in sys.modules
    hash_file = stage / SOURCE_HASH_FILE
    if extra:  # a hash of its own, in a folder of its own
        own = stage / f".{target.stem}"
        own.mkdir(exist_ok=True)
        hash_file = own / SOURCE_HASH_FILE
        hash_file.write_text(digest + "\n", encoding="ascii")
    project_files = [stage / p for p in PACKAGES] + [hash_file] + [Path(p) for p in extra]
    try:
        FmuBuilder.build_FMU(script, dest=partial, project_files=project_files, **MODEL_OPTIONS)
        os.replace(partial, target)
    finally:
        sys.path[:] = saved_path
        if not had_module:
            sys.modules.pop(script.stem, None)
        partial.unlink(missing_ok=True)
