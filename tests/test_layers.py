"""The layers of docs/design.md, as import-linter contracts in pyproject.toml: a later change
cannot quietly make a lower layer import a higher one, make the orchestrator import an FMU
adapter, or close an import cycle."""
from pathlib import Path

import pytest

importlinter = pytest.importorskip("importlinter")

REPO = Path(__file__).resolve().parent.parent


def test_the_import_contracts_hold(monkeypatch, capsys):
    from importlinter.cli import lint_imports

    monkeypatch.chdir(REPO)
    code = lint_imports(config_filename=str(REPO / "pyproject.toml"), no_cache=True)
    report = capsys.readouterr().out
    assert code == 0, report
    assert "0 broken" in report and report.count("KEPT") == 5


def test_no_module_imports_the_command_line():
    sources = [p for p in (REPO / "orchestrator").rglob("*.py") if p.name not in ("cli.py", "__main__.py")]
    offenders = [str(p.relative_to(REPO)) for p in sources
                 if "from .cli" in p.read_text() or "orchestrator.cli" in p.read_text() or "from ..cli" in p.read_text()]
    assert not offenders
