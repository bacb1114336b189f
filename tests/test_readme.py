"""The README's fmpy example (section "Robot and HoldTorque in fmpy") runs as printed, with
nothing but fmpy, and gives what the robot model says."""
from __future__ import annotations

import ast
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from fmus.build import REPO_ROOT
from wmr import robot
from wmr.params import RobotParams

pytestmark = pytest.mark.integration


def readme_example() -> str:
    text = (REPO_ROOT / "README.md").read_text(encoding="utf-8")
    section = text[text.index("### Robot and HoldTorque in fmpy"):]
    return re.search(r"```python\n(.*?)```", section, re.S).group(1)


def test_the_example_is_short():
    code = [line for line in readme_example().splitlines() if line.strip()]
    assert len(code) <= 14


def test_the_fmpy_example_runs_robot_and_hold_torque(built_fmus, tmp_path):
    (tmp_path / "build").mkdir()
    (tmp_path / "build" / "fmus").symlink_to(Path(built_fmus["Robot"]).parent, target_is_directory=True)
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    done = subprocess.run([sys.executable, "-c", readme_example()], cwd=tmp_path, env=env, capture_output=True,
                          text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    got = ast.literal_eval(done.stdout.strip().splitlines()[-1])
    # Jacobi: the hold controller's torques reach the robot one step late (its first output is its start, 0)
    x = np.zeros(robot.NX)
    for k in range(40):
        x = robot.step(x, np.array([0.02, 0.01]) if k else np.zeros(2), 0.05, RobotParams())
    np.testing.assert_allclose(got, x, rtol=0, atol=1e-12)


def _first_commands() -> list[str]:
    text = (REPO_ROOT / "README.md").read_text(encoding="utf-8")
    block = re.search(r"```sh\n(.*?)```", text, re.S).group(1)
    return [line.split("#")[0].strip() for line in block.splitlines() if line.strip()]


def test_the_readme_starts_with_the_main_job_and_the_tests_that_ci_runs():
    """Two commands open the README: install and run the paper's study (its figures), install and
    run the tests; ``.ci/run`` runs exactly the second."""
    main_job, tests = _first_commands()
    assert main_job.startswith("python -m pip install . && formation report")
    ci = (REPO_ROOT / ".ci" / "run").read_text(encoding="utf-8").strip().splitlines()[-1]
    assert ci == tests
