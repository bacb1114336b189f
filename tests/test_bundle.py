"""What an FMU bundles (fmus/bundle.py) and what it says its host needs (fmus/describe.py),
without building FMUs: the import closure of each script, the import rewrite, the build-time
refusals, and the requirement lines derived from pyproject.toml and the packages' metadata."""
from __future__ import annotations

import ast
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from fmus import bundle, describe
from fmus.build import FMU_SCRIPTS, PACKAGES, REPO_ROOT, source_files
from fmus.host import PYTHON_FLOOR, host_sentence

SOURCES = bundle.Sources(REPO_ROOT, PACKAGES)
#: the third-party packages each FMU imports (every controller FMU imports the registry, which
#: imports every kind's algorithm: OSQP for the linear MPCs, DAQP for NMPC and for the linear
#: MPCs' stalled solves)
EXPECTED = {"Robot": {"numpy"}, "Obstacle": {"numpy"}, "Planner": {"numpy", "scipy"},
            **{name: {"numpy", "scipy", "osqp", "daqp"} for name in
               ("FeedbackLinearization", "HoldTorque", "LinearMPC", "LaguerreMPC", "NonlinearMPC")}}


def closure(name: str) -> bundle.Closure:
    return bundle.import_closure(f"fmus.{FMU_SCRIPTS[name].stem}", SOURCES)


@pytest.mark.parametrize("name", sorted(EXPECTED))
def test_the_static_trace_finds_each_fmus_packages(name):
    c = closure(name)
    assert set(c.third_party) == EXPECTED[name]
    assert "casadi" not in c.third_party  # build-time only: imported under `except ImportError`
    assert {"fmus.base", "fmus.host", f"fmus.{FMU_SCRIPTS[name].stem}"} <= set(c.modules)
    assert "fmus.build" not in c.modules and "fmus.bundle" not in c.modules


def test_the_static_trace_contains_what_importing_the_script_loads():
    """A dynamic trace (the modules present after importing every script) is a subset: the
    static one also sees imports inside functions (DAQP in the linear MPCs' stalled solves)."""
    script = textwrap.dedent(f"""
        import importlib, json, sys
        before = set(sys.modules)
        for stem in {sorted(s.stem for s in FMU_SCRIPTS.values())!r}:
            importlib.import_module("fmus." + stem)
        ours = sorted(m for m in set(sys.modules) - before if m.split(".")[0] in {PACKAGES!r})
        print(json.dumps(ours))
    """)
    done = subprocess.run([sys.executable, "-c", script], cwd=REPO_ROOT, capture_output=True, text=True,
                          timeout=120, env={**os.environ, "PYTHONPATH": str(REPO_ROOT)})
    loaded = set(ast.literal_eval(done.stdout.strip()))
    static = set().union(*(closure(name).modules for name in FMU_SCRIPTS))
    assert loaded and loaded <= static, loaded - static


def test_robot_bundles_only_its_closure():
    assert set(closure("Robot").modules) == {"fmus", "fmus.base", "fmus.host", "fmus.robot_fmu", "wmr",
                                             "wmr.params", "wmr.config", "wmr.robot", "wmr.codegen"}


def test_obstacle_bundles_only_its_motion():
    assert set(closure("Obstacle").modules) == {"fmus", "fmus.base", "fmus.host", "fmus.obstacle_fmu", "wmr",
                                                "wmr.params", "wmr.config", "wmr.obstacles"}


def test_every_source_file_rewrites_with_only_module_names_changed():
    for rel in source_files():
        text = (REPO_ROOT / rel).read_text(encoding="utf-8")
        out = bundle.prefix_imports(text, "formation_X_0123456789ab", SOURCES, str(rel))
        assert out.count("\n") == text.count("\n"), rel  # line numbers stay: tracebacks point right
        assert out.replace("formation_X_0123456789ab.", "").replace("from formation_X_0123456789ab ", "") == text


SAMPLE = '''"""Doc: from wmr import x is text, not an import."""
from __future__ import annotations
import numpy as np  # a comment
from wmr.params import RobotParams
from wmr import \\
    robot
import wmr.apf as apf, os
from . import state as st
s = "é"; from controllers.interface import PREVIEW
import helper
'''


def test_the_rewrite_inserts_the_package_and_nothing_else():
    src = bundle.Sources(REPO_ROOT, PACKAGES, {"helper": Path("helper.py")})
    out = bundle.prefix_imports(SAMPLE, "P", src, "sample.py")
    assert out == SAMPLE.replace("from wmr.params", "from P.wmr.params").replace("from wmr import \\", "from P.wmr import \\") \
        .replace("import wmr.apf", "import P.wmr.apf").replace("from controllers.", "from P.controllers.") \
        .replace("import helper", "from P import helper")


def test_import_without_as_of_a_project_submodule_is_refused():
    with pytest.raises(ValueError, match=r"x\.py:2: 'import wmr\.robot' binds a name"):
        bundle.prefix_imports("import os\nimport wmr.robot\n", "P", SOURCES, "x.py")


def test_a_project_import_inside_a_function_is_refused(tmp_path):
    (tmp_path / "lazy.py").write_text("def f():\n    from wmr import robot\n    return robot\n")
    src = bundle.Sources(REPO_ROOT, PACKAGES, {"lazy": tmp_path / "lazy.py"})
    with pytest.raises(ValueError, match=r"lazy\.py:2: imports wmr inside a function"):
        bundle.import_closure("lazy", src)


def test_optional_imports_are_not_requirements(tmp_path):
    (tmp_path / "opt.py").write_text("try:\n    import casadi\nexcept (ImportError, OSError):\n    casadi = None\n"
                                     "def f():\n    import daqp\n")
    c = bundle.import_closure("opt", bundle.Sources(REPO_ROOT, PACKAGES, {"opt": tmp_path / "opt.py"}))
    assert c.third_party == {"daqp"}


def test_requirements_come_from_pyproject_and_the_installed_versions():
    declared = describe.declared_dependencies(REPO_ROOT / "pyproject.toml")
    reqs = describe.requirements({"numpy", "daqp"}, declared)
    assert [r.module for r in reqs] == ["daqp", "numpy"]
    numpy = reqs[1]
    assert numpy.spec == "numpy" + declared["numpy"][1] and numpy.specifier.startswith(">=")
    import numpy as np
    assert numpy.built_with == np.__version__
    assert numpy.line() == f"{numpy.spec}  # built with numpy {np.__version__}; imported as numpy"
    text = describe.requirements_text("Robot", reqs)
    assert text.splitlines()[2:] == [r.line() for r in reqs]


def test_a_package_the_project_does_not_declare_is_a_build_error():
    declared = describe.declared_dependencies(REPO_ROOT / "pyproject.toml")
    for module in ("pytest", "no_such_module_here"):
        with pytest.raises(ValueError, match=rf"imports '{module}', which no installed package of pyproject.toml"):
            describe.requirements({module}, declared)


def test_the_host_sentence_names_the_floor_and_the_packages():
    text = host_sentence(["daqp>=0.6", "numpy>=1.26"])
    assert text == (f"Host: a Python >= {PYTHON_FLOOR[0]}.{PYTHON_FLOOR[1]} interpreter loaded in the host "
                    "process, with daqp>=0.6, numpy>=1.26 (resources/requirements.txt, documentation/index.html).")


def test_the_entry_script_is_valid_python_that_binds_the_model(tmp_path):
    text = bundle.entry_script("Robot", "0123456789abcdef", "fmus.robot_fmu", {"numpy": "numpy"})
    tree = ast.parse(text)
    assert bundle.entry_module("Robot", "0123456789abcdef") == "formation_Robot_0123456789ab_entry"
    assert "from formation_Robot_0123456789ab.fmus.robot_fmu import Robot" in text
    assert any(isinstance(n, ast.Assign) and n.targets[0].id == "Robot" for n in ast.walk(tree)
               if isinstance(n, ast.Assign) and isinstance(n.targets[0], ast.Name))
