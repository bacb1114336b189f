"""Shared fixtures."""
import orchestrator  # noqa: F401  (first: one BLAS thread per process, before NumPy is imported)
import pytest

from orchestrator.cosim.build import build


@pytest.fixture(scope="session")
def built_fmus(tmp_path_factory):
    """Every FMU of the repository, built once per session as ``formation build`` does (with
    their digests, so that ``--fmu-dir`` finds them up to date): name -> Path."""
    return build(tmp_path_factory.mktemp("fmus"), quiet=True)


@pytest.fixture(scope="session")
def fmu_dir(built_fmus):
    """The folder of :func:`built_fmus` (for ``--fmu-dir``)."""
    return next(iter(built_fmus.values())).parent
