"""The block diagram: drawn from the master's connection list (or an SSD's), every instance a block."""
import pytest

from controllers.interface import REF_SIGNALS, STATE_SIGNALS, nb_plan_rows, preview_used
from orchestrator import cli
from orchestrator.cosim.diagram import GROUPS, diagram_of, scenario_diagram
from orchestrator.cosim.ssp import read_ssp
from orchestrator.scenario import load_scenario


def test_the_paper_system_has_seven_blocks_and_every_connection_group():
    paper = load_scenario("paper")
    d = scenario_diagram(paper)
    names = {b.name for b in d.blocks}
    assert names == {"planner", "robot1", "robot2", "robot3", "robot1_controller", "robot2_controller",
                     "robot3_controller"}
    n, s = 3, len(STATE_SIGNALS)
    used = preview_used(paper.controller.horizon)  # only the preview samples the controllers read
    plan_rows = len(nb_plan_rows(paper.controller.horizon, min_age=1))  # Jacobi: plans one sample old
    assert paper.simulation.stepping == "jacobi" and plan_rows == used - 2
    assert d.groups() == {  # every scalar connection counted once, in its group
        "references + preview": n * len(REF_SIGNALS) * used,
        "neighbour references": n * (n - 1) * s,
        "measured state": n * s,
        "neighbour states": n * (n - 1) * s,
        "torques": 2 * n,
        "plans": n * (n - 1) * (1 + s * plan_rows),  # plan_t0 and the predicted errors
    }
    rows = {b.name: b.row for b in d.blocks}
    columns = {b.name: b.column for b in d.blocks}
    for i in (1, 2, 3):  # each controller in its robot's row, between planner and robots
        assert rows[f"robot{i}_controller"] == rows[f"robot{i}"]
        assert columns["planner"] < columns[f"robot{i}_controller"] < columns[f"robot{i}"]
    arrows = {(a.src, a.dst, a.group) for a in d.arrows}
    assert ("robot1_controller", "robot1", "torques") in arrows and ("robot1", "robot1_controller",
                                                                     "measured state") in arrows
    assert ("robot2", "robot1_controller", "neighbour states") in arrows
    assert ("robot3_controller", "robot1_controller", "plans") in arrows
    assert not any(a.group == GROUPS[-1] for a in d.arrows)  # nothing unclassified


def test_the_diagram_command_writes_an_svg_with_every_block(tmp_path, capsys):
    path = tmp_path / "paper.svg"
    assert cli.main(["system", "--diagram", str(path)]) == 0
    assert "7 blocks" in capsys.readouterr().out
    svg = path.read_text()
    for name in ("planner", "robot3", "robot2_controller", "FeedbackLinearization", "neighbour states", "plans",
                 "torques", "measured state", "references + preview"):
        assert name in svg, name
    assert not (tmp_path / "paper.ssp").exists()


@pytest.mark.parametrize("argv,needle", [
    (["system"], "--out FILE.ssp|FILE.fmu, --diagram FILE.svg"),
    (["system", "--diagram", "x.txt"], "--diagram x.txt"),
])
def test_bad_diagram_arguments_exit_2(tmp_path, capsys, argv, needle):
    assert cli.main(argv) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and needle in err


@pytest.mark.integration
def test_an_ssp_gives_the_same_diagram_as_its_scenario(tmp_path, fmu_dir):
    ssp_file = tmp_path / "nmpc.ssp"
    assert cli.main(["system", "--quiet", "--controller", "nmpc", "--stop-time", "1", "--fmu-dir", str(fmu_dir),
                     "--out", str(ssp_file)]) == 0
    ssp = read_ssp(ssp_file, tmp_path / "x")
    from_ssd = diagram_of(ssp.components, ssp.connections)
    from_scenario = scenario_diagram(load_scenario("paper").with_overrides(controller_kind="nmpc"))
    assert set(from_ssd.blocks) == set(from_scenario.blocks)
    assert set(from_ssd.arrows) == set(from_scenario.arrows)
