"""The FMUs a co-simulation loads: where they are built by default, building them with a
progress line per FMU (:func:`fmus.build.build_fmus` rebuilds only stale ones), and their
integrity (docs/robustness.md, "FMU folders").

Every FMU in a build folder has a digest beside it, ``<Model>.fmu.sha256`` (the
``sha256sum`` format: ``sha256sum -c`` checks it), written by the build that wrote the
FMU.  :func:`build` checks every FMU against its digest and every archive member against
its CRC before it trusts the FMU's recorded source hash: an FMU that was corrupted, cut
short, or copied in without its digest is rebuilt.  :func:`build` holds an exclusive lock
on the folder (:class:`orchestrator.outputs.FolderLock`, waiting for another build), so
that processes building into one folder at once all end with whole FMUs and digests that
match them, and builds with a temporary folder of its own inside it (:data:`BUILD_TEMP`).
"""
from __future__ import annotations

import hashlib
import shutil
import tempfile
import zipfile
from contextlib import contextmanager
from pathlib import Path
from typing import Callable

from fmus.build import build_fmus, fmu_scripts

from ..outputs import FolderLock, replacing

#: where ``formation`` builds the FMUs unless ``--fmu-dir`` says otherwise
DEFAULT_FMU_DIR = Path("build") / "fmus"
#: suffix of the digest file beside each FMU
DIGEST_SUFFIX = ".sha256"
#: the temporary folder of a build, inside the FMU folder
BUILD_TEMP = ".build-tmp"


def build(out: Path, force: bool = False, quiet: bool = False, what: str | None = None) -> dict[str, Path]:
    """Build every FMU into ``out`` (only stale ones unless ``force``); model name -> FMU path.

    FMUs that fail their integrity check (:func:`integrity_problem`) are rebuilt.  Prints
    one line per FMU unless ``quiet``.  ``what`` names the folder in errors (default
    ``--fmu-dir <out>``).
    """
    out = Path(out)
    say = (lambda msg: None) if quiet else (lambda msg: print(msg, flush=True))
    wait = (lambda holder: say(f"waiting for another build into {out} ({holder})"))
    with FolderLock(out, what or f"--fmu-dir {out}", "formation build", wait=wait), _private_temp(out):
        for name in fmu_scripts():
            _drop_if_untrusted(out / f"{name}.fmu", force, say)
        paths = build_fmus(out, force=force, progress=None if quiet else say)
        for path in paths.values():
            _record_digest(path)
    return paths


@contextmanager
def _private_temp(out: Path):
    """Make ``out/.build-tmp`` this process's temporary folder while it builds (under the
    folder's lock): whatever a killed build left there (its staged sources, pythonfmu's
    folders) is removed by the next build, and nothing of a build is left in the system's
    temporary folder."""
    folder = out / BUILD_TEMP
    shutil.rmtree(folder, ignore_errors=True)
    folder.mkdir()
    saved = tempfile.tempdir
    tempfile.tempdir = str(folder)
    try:
        yield
    finally:
        tempfile.tempdir = saved
        shutil.rmtree(folder, ignore_errors=True)


def digest_path(fmu: Path) -> Path:
    """The digest file of ``fmu``: ``<Model>.fmu.sha256``."""
    return Path(fmu).with_name(Path(fmu).name + DIGEST_SUFFIX)


def file_sha256(path: Path) -> str:
    """SHA-256 (hex) of a file's bytes."""
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            digest.update(chunk)
    return digest.hexdigest()


def recorded_digest(fmu: Path) -> str | None:
    """The digest recorded beside ``fmu``, or None (no digest file, or not one of ours)."""
    try:
        fields = digest_path(fmu).read_text(encoding="ascii").split()
    except (OSError, UnicodeDecodeError):
        return None
    return fields[0] if len(fields) == 2 and fields[1] == Path(fmu).name and len(fields[0]) == 64 else None


def integrity_problem(fmu: Path) -> str | None:
    """Why ``fmu`` cannot be trusted, or None: no digest beside it, its bytes differ from the
    digest, or an archive member does not match its CRC."""
    fmu = Path(fmu)
    recorded = recorded_digest(fmu)
    if recorded is None:
        return f"it has no {digest_path(fmu).name} beside it (not built here, or by an older version)"
    if file_sha256(fmu) != recorded:
        return f"its bytes differ from its {digest_path(fmu).name} (corrupted, cut short or replaced since it was built)"
    try:
        with zipfile.ZipFile(fmu) as archive:
            bad = archive.testzip()
    except (zipfile.BadZipFile, OSError, EOFError) as exc:
        return f"it is not a readable zip archive ({exc})"
    return None if bad is None else f"its member {bad} does not match its CRC"


def _drop_if_untrusted(fmu: Path, force: bool, say: Callable[[str], None]) -> None:
    """Remove ``fmu`` and its digest when it fails :func:`integrity_problem` (or ``force``), so
    that the build writes it again; a missing FMU loses its stray digest."""
    if not fmu.exists() or force:
        digest_path(fmu).unlink(missing_ok=True)
        return
    problem = integrity_problem(fmu)
    if problem is not None:
        say(f"{fmu.name}: {problem}: rebuilding it")
        fmu.unlink(missing_ok=True)
        digest_path(fmu).unlink(missing_ok=True)


def _record_digest(fmu: Path) -> None:
    """Write the digest of ``fmu`` beside it unless the recorded one is already right (under the
    build lock, after the integrity check: an FMU whose digest differs was just built)."""
    digest = file_sha256(fmu)
    if recorded_digest(fmu) == digest:
        return
    with replacing(digest_path(fmu)) as partial:
        partial.write_text(f"{digest}  {fmu.name}\n", encoding="ascii")
