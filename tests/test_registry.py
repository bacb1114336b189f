"""The controller registry: a kind registered only here (tests/extra_controller: its algorithm,
its FMU script and its registry entry, nothing else) is built, run through
``formation run --controller``, exported in an SSP, run again from it, and plotted."""
import json
import sys
import tomllib
from pathlib import Path

import pytest

from controllers import registry
from orchestrator import cli
from orchestrator.scenario import ScenarioError, load_scenario, scenario_from_dict

HERE = Path(__file__).resolve().parent


@pytest.fixture(scope="module")
def prop_kind():
    sys.path.insert(0, str(HERE / "extra_controller"))
    import proportional_controller

    yield proportional_controller.KIND


def test_the_paper_kinds_are_registered_with_their_fmus():
    assert registry.kind_names()[:4] == ("fl", "mpc", "laguerre", "nmpc")
    assert [registry.get(k).model for k in ("fl", "mpc", "laguerre", "nmpc")] == [
        "FeedbackLinearization", "LinearMPC", "LaguerreMPC", "NonlinearMPC"]


def test_a_kind_with_a_clashing_setting_is_refused(prop_kind):
    from dataclasses import replace

    with pytest.raises(ValueError, match="already registered"):
        registry.register(replace(prop_kind, label="other"))


def test_the_controller_table_takes_the_new_kinds_keys(prop_kind):
    s = load_scenario("paper").with_overrides(controller_kind="prop")
    assert s.controller.wheel_gain == 0.05 and s.controller.settings_for().wheel_gain == 0.05
    doc = tomllib.loads(Path(s.source).read_text())
    doc["controller"] = {"kind": "prop", "wheel_gain": -1.0}
    with pytest.raises(ScenarioError, match=r"paper.toml: controller\.wheel_gain: expected a finite number > 0, "
                                            r"got -1.0$"):
        scenario_from_dict(doc, s.source)


@pytest.mark.integration
@pytest.mark.slow
def test_a_fifth_controller_runs_exports_and_plots(prop_kind, tmp_path, capsys):
    fmu_dir, out = tmp_path / "fmus", tmp_path / "run"
    code = cli.main(["run", "--controller", "prop", "--stop-time", "3", "--out", str(out), "--fmu-dir", str(fmu_dir),
                     "--quiet"])
    captured = capsys.readouterr()
    assert code == 0, captured.err
    assert (fmu_dir / "ProportionalControl.fmu").is_file()
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["completed"] and metrics["controller"] == "prop"
    assert metrics["max_abs_torque"] <= 0.25 + 1e-12
    assert (out / "trajectory.png").stat().st_size > 10_000
    header = (out / "trajectories.csv").read_text().splitlines()[0].split(",")
    assert "robot1_controller.tauR" in header

    ssp = tmp_path / "prop.ssp"
    assert cli.main(["system", "--controller", "prop", "--stop-time", "3", "--fmu-dir", str(fmu_dir),
                     "--out", str(ssp), "--quiet"]) == 0
    again = tmp_path / "again"
    assert cli.main(["run", "--system", str(ssp), "--out", str(again), "--quiet"]) == 0
    capsys.readouterr()
    assert (again / "trajectory.png").is_file()
    first = (out / "trajectories.csv").read_text().splitlines()
    second = (again / "trajectories.csv").read_text().splitlines()
    keep = [k for k, name in enumerate(first[0].split(",")) if not name.endswith(".solve_time")]
    assert [[r.split(",")[k] for k in keep] for r in first] == [[r.split(",")[k] for k in keep] for r in second]
