"""Any mix of FMUs and FMU builds in one process runs each FMU's own code (fmus/bundle.py).

pythonfmu FMUs share one interpreter and one ``sys.modules``; before each FMU build bundled
its code under a name of its own, a second build of Robot with other code, loaded after the
first, ran the first one's code, and Robot then Planner through ``fmpy.simulate_fmu`` failed
with "No module named 'wmr.planner'" once fmpy had removed Robot's folder.
"""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from fmus.build import REPO_ROOT, fmu_source_hash, source_files
from wmr import robot
from wmr.params import RobotParams

pytestmark = pytest.mark.integration

H = 0.05
STEPS = 20
BIAS = 0.05  # N.m: what the other build's model adds to both wheel torques
X0 = {"wR0": 1.0, "wL0": -0.5}


def _run(script: str, cwd: Path, with_project: bool) -> dict:
    """Run ``script`` in a fresh Python (the repository on its path or not); its last stdout line as JSON."""
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    if with_project:
        env["PYTHONPATH"] = str(REPO_ROOT)
    done = subprocess.run([sys.executable, "-c", textwrap.dedent(script)], cwd=cwd, env=env, capture_output=True,
                          text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    return json.loads(done.stdout.strip().splitlines()[-1])


@pytest.fixture(scope="module")
def other_robot(tmp_path_factory) -> Path:
    """Robot.fmu built from a copy of the sources whose model adds :data:`BIAS` to the torques:
    ``eq34`` (what its generated step is generated from) and the float path's ``ScalarModel.step``
    (what it runs without a compiler), so the other build differs on either path."""
    src, out = tmp_path_factory.mktemp("other_src"), tmp_path_factory.mktemp("other_fmu")
    for rel in source_files():
        (src / rel).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(REPO_ROOT / rel, src / rel)
    shutil.copy2(REPO_ROOT / "pyproject.toml", src / "pyproject.toml")
    with open(src / "wmr" / "robot.py", "a", encoding="utf-8") as f:
        f.write(f"\n\n_exact_eq34 = eq34\n\n\ndef eq34(x, u, k, m):\n"
                f"    return _exact_eq34(x, (u[0] + {BIAS!r}, u[1] + {BIAS!r}), k, m)\n\n\n"
                f"_exact_scalar_step = ScalarModel.step\n"
                f"ScalarModel.step = lambda self, x, tr, tl, dt, n: _exact_scalar_step(self, x, tr + {BIAS!r}, "
                f"tl + {BIAS!r}, dt, n)\n")
    env = {**os.environ, "PYTHONPATH": str(src)}
    done = subprocess.run([sys.executable, "-c", f"from fmus.build import build_fmus; build_fmus({str(out)!r}, ['Robot'])"],
                          cwd=src, env=env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    return out / "Robot.fmu"


def _reference(bias: float) -> list[float]:
    """The robot's state after :data:`STEPS` steps from :data:`X0` with torques ``bias``."""
    x = np.array([0.0, 0.0, 0.0, X0["wR0"], X0["wL0"]])
    for _ in range(STEPS):
        x = robot.step(x, np.full(2, bias), H, RobotParams())
    return x.tolist()


SIMULATE = """
    import json, sys
    {prelude}
    from fmpy import simulate_fmu
    finals = []
    for path in {paths!r}:
        r = simulate_fmu(path, stop_time={stop!r}, step_size={step!r}, start_values={x0!r})
        finals.append([float(r[s][-1]) for s in ("x", "y", "phi", "wR", "wL")])
    print(json.dumps(finals))
"""


@pytest.mark.slow
def test_two_builds_of_robot_in_one_process_each_run_their_own_code(built_fmus, other_robot, tmp_path):
    """Any order; and the repository's own ``wmr.robot`` imported first changes nothing."""
    a, b = str(built_fmus["Robot"]), str(other_robot)
    assert fmu_source_hash(Path(a)) != fmu_source_hash(Path(b))
    order = [a, b, a, b, b, a]
    finals = _run(SIMULATE.format(prelude="import wmr.robot", paths=order, stop=STEPS * H, step=H, x0=X0),
                  tmp_path, with_project=True)
    want = {a: _reference(0.0), b: _reference(BIAS)}
    assert want[a] != want[b]
    for path, got in zip(order, finals):
        np.testing.assert_allclose(got, want[path], rtol=0, atol=1e-12, err_msg=path)


def test_robot_planner_and_controllers_one_after_another_in_one_process(built_fmus, tmp_path):
    """Without the project on ``sys.path``; fmpy removes each FMU's folder after its run."""
    names = ["Robot", "Planner", "NonlinearMPC", "LinearMPC", "Robot"]
    script = f"""
        import json, os, sys
        from fmpy import simulate_fmu
        out = {{}}
        for name in {names!r}:
            path = {{n: p for n, p in {dict((n, str(p)) for n, p in built_fmus.items())!r}.items()}}[name]
            r = simulate_fmu(path, stop_time=0.5, step_size=0.05)
            out[name] = {{k: float(r[k][-1]) for k in r.dtype.names if k in ("x", "vc_x", "tauR", "generated_code")}}
        first = next(m for n, m in sys.modules.items() if n.startswith("formation_Robot_") and n.count(".") == 0
                     and not n.endswith("_entry"))
        out["first_folder_exists"] = os.path.exists(os.path.dirname(first.__file__))
        out["shared"] = sorted({{"wmr", "controllers", "fmus"}} & set(sys.modules))
        print(json.dumps(out))
    """
    out = _run(script, tmp_path, with_project=False)
    assert out["first_folder_exists"] is False and out["shared"] == []
    assert out["Robot"]["x"] == 0.0  # at rest, no torque
    assert out["Planner"]["vc_x"] == pytest.approx(-0.2, abs=0.05)  # the paper's start, half a second on
    assert out["NonlinearMPC"]["generated_code"] == 1.0  # its own generated library, found in its resources
    assert np.isfinite(out["LinearMPC"]["tauR"])
