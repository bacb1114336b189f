"""``formation animate``: the scenario a run folder keeps, the frames, and bad input."""
import dataclasses
import tomllib

import numpy as np
import pytest
from PIL import Image

from orchestrator import cli
from orchestrator.results.animation import frame_indices
from orchestrator.scenario import EstimatorConfig, load_scenario, scenario_from_dict, scenario_to_toml


@pytest.mark.parametrize("name", ["paper", "five_robots", "estimator"])
def test_the_written_scenario_reads_back_equal(name):
    s = load_scenario("examples/five_robots.toml") if name == "five_robots" else load_scenario("paper")
    s = s.with_overrides(controller_kind="nmpc", formation_cost=False, stop_time=12.5)
    if name == "estimator":  # every key of [estimator] and margin_sigmas away from their defaults
        s = dataclasses.replace(s, controller=s.controller.with_values(margin_sigmas=2.5),
                                estimator=EstimatorConfig(kind="ekf", position_std=0.02, heading_std=0.03,
                                                          wheel_speed_std=0.2, torque_std=0.01, disturbance_std=0.0,
                                                          disturbance_time=4.0))
    back = scenario_from_dict(tomllib.loads(scenario_to_toml(s)), "written")
    assert dataclasses.replace(back, source=s.source) == s


def test_frames_are_spaced_by_speed_over_fps_and_end_on_the_last_sample():
    time = np.round(np.arange(0.0, 10.0 + 1e-9, 0.05), 10)
    index = frame_indices(time, fps=10.0, speed=5.0)  # a frame every 0.5 s
    assert list(time[index[:4]]) == [0.0, 0.5, 1.0, 1.5] and index[-1] == time.size - 1
    assert len(index) == 21
    assert len(frame_indices(time, fps=10.0, speed=0.1)) == time.size  # never more frames than samples


@pytest.fixture(scope="module")
def short_run(fmu_dir, tmp_path_factory):
    out = tmp_path_factory.mktemp("anim") / "run"
    assert cli.main(["run", "--stop-time", "3", "--out", str(out), "--fmu-dir", str(fmu_dir), "--quiet"]) == 0
    return out


@pytest.mark.slow
@pytest.mark.integration
def test_a_run_folder_keeps_its_scenario_and_animates(short_run, capsys):
    scenario = load_scenario(short_run / "scenario.toml")
    assert dataclasses.replace(scenario, source="x") == dataclasses.replace(
        load_scenario("paper").with_overrides(stop_time=3.0), source="x")
    assert cli.main(["animate", str(short_run), "--fps", "10", "--speed", "2"]) == 0
    assert "run.gif" in capsys.readouterr().out
    gif = Image.open(short_run / "run.gif")
    assert gif.n_frames == 16  # 3 s at 0.2 s per frame, and the last sample
    gif.seek(gif.n_frames - 1)
    first = np.asarray(Image.open(short_run / "run.gif").convert("RGB"))
    last = np.asarray(gif.convert("RGB"))
    assert first.shape == (480, 480, 3) and np.any(first != last)  # the robots moved
    mp4 = short_run / "run.mp4"
    assert cli.main(["animate", str(short_run), "--out", str(mp4)]) == 0
    assert mp4.read_bytes()[4:8] == b"ftyp"


@pytest.mark.parametrize("case,needle", [
    ("missing", "no such run folder"),
    ("no_scenario", "no scenario.toml"),
    ("suffix", "expected a file name ending in .gif or .mp4"),
])
def test_bad_run_folders_exit_2_with_one_line(tmp_path, capsys, case, needle):
    folder = tmp_path / "run"
    if case != "missing":
        folder.mkdir()
        (folder / "trajectories.csv").write_text("time,a.x\n0.0,1.0\n")
    argv = ["animate", str(folder)] + (["--out", str(tmp_path / "run.avi")] if case == "suffix" else [])
    assert cli.main(argv) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and needle in err
    assert not list(tmp_path.glob("*.gif")) and not list(tmp_path.glob("run/*.gif"))
