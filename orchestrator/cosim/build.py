"""The FMUs a co-simulation loads: where they are built by default, and building them with a
progress line per FMU (:func:`fmus.build.build_fmus` rebuilds only stale ones)."""
from __future__ import annotations

from pathlib import Path

from fmus.build import build_fmus

#: where ``formation`` builds the FMUs unless ``--fmu-dir`` says otherwise
DEFAULT_FMU_DIR = Path("build") / "fmus"


def build(out: Path, force: bool = False, quiet: bool = False) -> dict[str, Path]:
    """Build every FMU into ``out`` (only stale ones unless ``force``); model name -> FMU path.

    Prints one line per FMU unless ``quiet``.
    """
    return build_fmus(out, force=force, progress=None if quiet else (lambda msg: print(msg, flush=True)))
