"""The bytecode an FMU carries (fmus.bundle.hash_pyc): valid checked hash-based pycs of its modules,
which Python imports instead of compiling, and never when the source differs."""
import importlib.util
import json
import marshal
import subprocess
import sys
import textwrap
import zipfile

import pytest

from fmus import bundle


def _read_pyc(data: bytes):
    """(flags, source hash, code) of a PEP 552 pyc; the magic number must be this Python's."""
    assert data[:4] == importlib.util.MAGIC_NUMBER
    return int.from_bytes(data[4:8], "little"), data[8:16], marshal.loads(data[16:])


def test_a_pyc_is_checked_hash_based_and_holds_the_compiled_source():
    source = b"import math\n\ndef f(x):\n    return math.hypot(x, 2.0) + 1\n"
    flags, digest, code = _read_pyc(bundle.hash_pyc(source, "pkg/mod.py"))
    assert flags == bundle.CHECKED_HASH_FLAGS == 0b11
    assert digest == importlib.util.source_hash(source)
    assert code == compile(source, "pkg/mod.py", "exec", dont_inherit=True)
    assert bundle.pyc_path("resources/pkg/mod.py") == (
        f"resources/pkg/__pycache__/mod.{sys.implementation.cache_tag}.pyc")
    assert bundle.pyc_path("top.py") == f"__pycache__/top.{sys.implementation.cache_tag}.pyc"


_PROBE = textwrap.dedent("""
    import importlib._bootstrap_external as be, json, sys
    compiled = []
    original = be.SourceLoader.source_to_code
    def counting(self, data, path, *args, **kwargs):
        compiled.append(path)
        return original(self, data, path, *args, **kwargs)
    be.SourceLoader.source_to_code = counting
    sys.path.insert(0, sys.argv[1])
    module = __import__(sys.argv[2], fromlist=["*"])
    print(json.dumps({"compiled": compiled, "value": getattr(module, "VALUE", None)}))
""")


def _import(folder, module: str) -> dict:
    """Import ``module`` from ``folder`` in a fresh interpreter that writes no bytecode: what it compiled."""
    out = subprocess.run([sys.executable, "-B", "-c", _PROBE, str(folder), module], check=True,
                         capture_output=True, text=True).stdout
    return json.loads(out)


def test_python_imports_the_pyc_and_compiles_a_changed_source(tmp_path):
    pkg = tmp_path / "pkg"
    pkg.mkdir()
    files = {"pkg/__init__.py": b"", "pkg/mod.py": b"VALUE = 1\n"}
    for rel, text in files.items():
        (tmp_path / rel).write_bytes(text)
        cached = tmp_path / bundle.pyc_path(rel)
        cached.parent.mkdir(exist_ok=True)
        cached.write_bytes(bundle.hash_pyc(text, rel))
    assert _import(tmp_path, "pkg.mod") == {"compiled": [], "value": 1}
    (pkg / "mod.py").write_bytes(b"VALUE = 2\n")  # same size, whatever its time: the hash tells
    got = _import(tmp_path, "pkg.mod")
    assert got["value"] == 2 and got["compiled"] == [str(pkg / "mod.py")]


@pytest.mark.integration
def test_a_built_fmu_carries_a_valid_pyc_of_every_module_and_imports_none_from_source(built_fmus, tmp_path):
    fmu = built_fmus["Robot"]
    with zipfile.ZipFile(fmu) as zf:
        names = set(zf.namelist())
        sources = sorted(n for n in names if n.startswith("resources/") and n.endswith(".py"))
        assert any("/wmr/robot.py" in n for n in sources)
        for name in sources:
            cached = bundle.pyc_path(name)
            assert cached in names, f"{fmu.name}: no bytecode for {name}"
            source = zf.read(name)
            flags, digest, code = _read_pyc(zf.read(cached))
            assert flags == 0b11 and digest == importlib.util.source_hash(source), name
            assert code == compile(source, name, "exec", dont_inherit=True), name
        zf.extractall(tmp_path)
    package = next(n.split("/")[1] for n in sources if n.endswith("/wmr/robot.py"))
    got = _import(tmp_path / "resources", f"{package}.fmus.robot_fmu")
    assert [p for p in got["compiled"] if str(tmp_path) in p] == []
    # the sources stay the FMU's code: without the pycs it imports the same modules, compiled
    for cached in (tmp_path / "resources").rglob("*.pyc"):
        cached.unlink()
    got = _import(tmp_path / "resources", f"{package}.fmus.robot_fmu")
    assert any(p.endswith("/wmr/robot.py") for p in got["compiled"])
