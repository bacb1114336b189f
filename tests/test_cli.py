"""Command line: bad input gives exit status 2 and one line naming file, key and expectation."""
import pytest

from orchestrator import cli

GOOD = """
[[robots]]
name = "a"
offset = [0.0, 0.0]
initial_pose = [0.0, 0.0, 0.0]
[planner]
start = [0.0, 0.0, 0.0]
goal = [3.0, 0.0]
"""


def run(argv, capsys):
    code = cli.main(argv)
    err = capsys.readouterr().err
    return code, err


@pytest.mark.parametrize("text,key", [
    (GOOD.replace('name = "a"', ""), "robots[1].name"),                      # missing key
    (GOOD.replace("goal =", "gaol ="), "planner.gaol"),                         # mistyped key
    (GOOD + "[robot]\nmass = -4.5\n", "robot.mass"),                           # out of range
    (GOOD + "[robot]\nmass = \"heavy\"\n", "robot.mass"),                      # wrong type
    (GOOD + "[controller]\nkind = \"pid\"\n", "controller.kind"),              # unknown controller
    (GOOD + "[[obstacles]]\ncenter = [0.1, 0.0]\nradius = 0.5\n", "robots[1].initial_pose"),  # inside an obstacle
    (GOOD + "[simulation]\nstep_size = nan\n", "simulation.step_size"),
    (GOOD + "vortex = 2.0\n", "planner.vortex"),                            # removed key (docs/choices.md)
])
def test_bad_scenario_exits_2_with_one_line(tmp_path, capsys, text, key):
    f = tmp_path / "bad.toml"
    f.write_text(text)
    code, err = run(["run", "--scenario", str(f), "--out", str(tmp_path / "out")], capsys)
    assert code == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err
    assert str(f) in lines[0] and key in lines[0]
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("argv,needle", [
    (["run", "--controller", "pid"], "--controller"),
    (["run", "--stop-time", "-1"], "--stop-time"),
    (["run", "--step-size", "inf"], "--step-size"),
    (["fly"], "invalid choice"),
])
def test_bad_arguments_exit_2_with_one_line(capsys, argv, needle):
    code, err = run(argv, capsys)
    assert code == 2
    assert len(err.strip().splitlines()) == 1 and needle in err


def test_unreachable_goal_is_reported_as_bad_input(tmp_path, capsys):
    ring = "".join(f"[[obstacles]]\ncenter = [{3 + 1.3 * c:.3f}, {1.3 * s:.3f}]\nradius = 0.5\n"
                   for c, s in [(1, 0), (0, 1), (-1, 0), (0, -1), (0.7071, 0.7071), (-0.7071, 0.7071),
                                (-0.7071, -0.7071), (0.7071, -0.7071)])
    f = tmp_path / "trap.toml"
    f.write_text(GOOD + ring)
    code, err = run(["run", "--scenario", str(f), "--out", str(tmp_path / "out")], capsys)
    assert code == 2 and "planner" in err and len(err.strip().splitlines()) == 1
    assert "the goal is enclosed by " + ", ".join(f"obstacles[{k}]" for k in range(1, 9)) in err


def test_an_unexpected_error_is_one_line_not_a_traceback(monkeypatch, capsys):
    """Whatever goes wrong outside bad input and failed runs: one line, status 1; the
    traceback only with FORMATION_DEBUG=1."""
    def broken(args):
        raise RuntimeError("disk on fire\nsecond line")

    monkeypatch.setattr(cli, "cmd_build", broken)
    monkeypatch.delenv("FORMATION_DEBUG", raising=False)
    code, err = run(["build"], capsys)
    assert code == 1 and "Traceback" not in err
    assert err.strip().splitlines() == [
        "formation: internal error: RuntimeError: disk on fire second line (set FORMATION_DEBUG=1 to see the traceback)"]
    monkeypatch.setenv("FORMATION_DEBUG", "1")
    with pytest.raises(RuntimeError, match="disk on fire"):
        cli.main(["build"])
