"""Shared fixtures."""
import orchestrator  # noqa: F401  (first: one BLAS thread per process, before NumPy is imported)
import pytest

from fmus.build import build_fmus


@pytest.fixture(scope="session")
def built_fmus(tmp_path_factory):
    """Every FMU of the repository, built once per session: name -> Path."""
    return build_fmus(tmp_path_factory.mktemp("fmus"))


@pytest.fixture(scope="session")
def fmu_dir(built_fmus):
    """The folder of :func:`built_fmus` (for ``--fmu-dir``)."""
    return next(iter(built_fmus.values())).parent
