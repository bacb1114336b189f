"""formation sweep: sweep files, their expansion, runs on a Dask LocalCluster, failures, resume, determinism."""
import csv
import math
import os
import time
from pathlib import Path

import pytest

from orchestrator import cli
from orchestrator.results.metrics import LIMIT_RTOL
from orchestrator.scenario import ScenarioError, load_scenario
from orchestrator.studies.sweep.run import run_sweep
from orchestrator.studies.sweep.spec import load_sweep
from orchestrator.studies.sweep.results import WALL_CLOCK_COLUMNS, ResultsFile, read_results

REPO = Path(__file__).resolve().parent.parent
EXAMPLE = REPO / "examples" / "sweep_16.toml"
PAPER = load_scenario("paper")

# Short runs for the cluster: no obstacles (the planner then plans in ~0.1 s instead of ~4 s)
QUICK = """
base = "paper"
obstacles = []
[simulation]
stop_time = 2.0
[noise]
position_std = 0.01
heading_std = 0.01
wheel_speed_std = 0.1
seed = 3
"""


def write(tmp_path, text, name="sweep.toml"):
    path = tmp_path / name
    path.write_text(text)
    return path


def load_text(tmp_path, text, name="sweep.toml"):
    return load_sweep(write(tmp_path, text, name))


# =========================================================================== expansion
def test_cartesian_product_ids_and_values():
    sweep = load_sweep(EXAMPLE)
    assert sweep.mode == "axes" and sweep.parameters == ("controller", "formation_cost", "noise_seed")
    assert len(sweep.runs) == 16
    combos = {(r.params["controller"], r.params["formation_cost"], r.params["noise_seed"]) for r in sweep.runs}
    assert combos == {(k, f, n) for k in ("fl", "mpc", "laguerre", "nmpc") for f in (True, False) for n in (1, 2)}
    ids = [r.run_id for r in sweep.runs]
    assert len(set(ids)) == 16 and all(len(i) == 12 and int(i, 16) >= 0 for i in ids)
    for r in sweep.runs:
        s = r.scenario
        assert s.controller.kind == r.params["controller"]
        assert s.controller.formation_cost is r.params["formation_cost"]
        assert s.noise.seed == r.params["noise_seed"] and s.noise.position_std == 0.01
        # the example runs the whole paper run: the base's automatic stop time, its obstacles
        assert s.simulation == PAPER.simulation and s.obstacles == PAPER.obstacles
    again = load_sweep(EXAMPLE)  # stable ids and scenarios
    assert [r.run_id for r in again.runs] == ids and [r.scenario for r in again.runs] == [r.scenario for r in sweep.runs]
    assert again.fingerprint == sweep.fingerprint


def test_the_estimator_example_is_the_50_seed_study():
    """examples/sweep_estimator.toml: the four controllers x 50 noise seeds on the paper scenario,
    the study's noise and the estimator on, the default margin (its counts are in the README)."""
    sweep = load_sweep(REPO / "examples" / "sweep_estimator.toml")
    assert len(sweep.runs) == 200
    assert {(r.params["controller"], r.params["noise_seed"]) for r in sweep.runs} == \
        {(k, n) for k in ("fl", "mpc", "laguerre", "nmpc") for n in range(1, 51)}
    for r in sweep.runs:
        s = r.scenario
        assert s.estimator.kind == "ekf" and s.controller.margin_sigmas == 3.0
        assert (s.noise.position_std, s.noise.heading_std, s.noise.wheel_speed_std) == (0.01, 0.01, 0.1)
        assert (s.estimator.position_std, s.estimator.heading_std, s.estimator.wheel_speed_std) == (0.01, 0.01, 0.1)
        assert s.noise.seed == r.params["noise_seed"] and s.disturbances == PAPER.disturbances


def test_named_and_dotted_parameters_are_applied(tmp_path):
    sweep = load_text(tmp_path, """
base = "paper"
[axes]
disturbance_torque = [[0.05, -0.05]]
disturbance_interval = [[3.0, 4.5]]
disturbance_robot = ["robot2"]
step_size = [0.025]
"controller.kp" = [2.5, 6.0]
planner.cruise_speed = [0.2]
""")
    assert sweep.parameters == ("disturbance_torque", "disturbance_interval", "disturbance_robot", "step_size",
                                "controller.kp", "planner.cruise_speed")
    assert [r.scenario.controller.kp for r in sweep.runs] == [2.5, 6.0]
    s = sweep.runs[0].scenario
    (d,) = s.disturbances
    assert (d.robot, d.start, d.stop, d.torque) == ("robot2", 3.0, 4.5, (0.05, -0.05))
    assert s.simulation.step_size == 0.025 and s.planner.cruise_speed == 0.2


def test_disturbance_parameter_adds_one_when_the_base_has_none(tmp_path):
    sweep = load_text(tmp_path, 'base = "paper"\ndisturbances = []\n[axes]\ndisturbance_torque = [[0.2, 0.0]]\n')
    (d,) = sweep.runs[0].scenario.disturbances
    assert (d.robot, d.start, d.stop, d.torque) == ("robot1", 10.0, 12.0, (0.2, 0.0))


def test_perturbations_move_by_the_stated_amount_with_common_random_numbers(tmp_path):
    sweep = load_text(tmp_path, """
base = "paper"
seed = 11
[axes]
controller = ["fl", "mpc"]
initial_pose_perturbation = [0.0, 0.04, [0.08, 0.1]]
obstacle_jitter = [0.0, 0.03]
perturbation_seed = [0, 1]
""")
    assert len(sweep.runs) == 2 * 3 * 2 * 2
    for r in sweep.runs:
        assert r.scenario is not None, r.error
        distance, heading = r.params["initial_pose_perturbation"]
        for base, robot in zip(PAPER.robots, r.scenario.robots):
            dx, dy = robot.initial_pose[0] - base.initial_pose[0], robot.initial_pose[1] - base.initial_pose[1]
            assert math.hypot(dx, dy) == pytest.approx(distance, abs=1e-12)
            assert abs(robot.initial_pose[2] - base.initial_pose[2]) == pytest.approx(heading, abs=1e-12)
        for base, ob in zip(PAPER.obstacles, r.scenario.obstacles):
            assert math.dist(base.center, ob.center) == pytest.approx(r.params["obstacle_jitter"], abs=1e-12)
            assert ob.radius == base.radius

    def poses(controller, magnitude, seed):
        (run,) = [r for r in sweep.runs if r.params["controller"] == controller and r.params["obstacle_jitter"] == 0
                  and r.params["initial_pose_perturbation"] == magnitude and r.params["perturbation_seed"] == seed]
        return [rb.initial_pose for rb in run.scenario.robots]

    assert poses("fl", [0.04, 0.0], 0) == poses("mpc", [0.04, 0.0], 0)  # every controller meets the same starts
    assert poses("fl", [0.04, 0.0], 0) != poses("fl", [0.04, 0.0], 1)   # another draw
    assert load_text(tmp_path, (tmp_path / "sweep.toml").read_text().replace("seed = 11", "seed = 12")).runs[5] \
        .scenario != sweep.runs[5].scenario                                 # the sweep seed matters


def test_an_infeasible_perturbation_is_a_failed_run_not_a_bad_file(tmp_path):
    sweep = load_text(tmp_path, 'base = "paper"\n[axes]\ninitial_pose_perturbation = [0.0, 1.5]\n'
                                'perturbation_seed = [0, 1, 2, 3]\n')
    bad = [r for r in sweep.runs if r.scenario is None]
    assert bad and all(r.params["initial_pose_perturbation"] == [1.5, 0.0] for r in bad)
    assert all("perturbed scenario is invalid" in r.error and "initial_pose: expected" in r.error for r in bad)
    assert len(bad) < 4 and all(r.scenario is not None for r in sweep.runs if r.params["initial_pose_perturbation"]
                                == [0.0, 0.0])


MC = """
base = "paper"
[monte_carlo]
samples = {n}
seed = {seed}
controller = {{ distribution = "choice", values = ["fl", "nmpc"] }}
noise_seed = {{ distribution = "integers", low = 5, high = 9 }}
obstacle_jitter = {{ distribution = "uniform", low = 0.0, high = 0.05 }}
disturbance_torque = {{ distribution = "normal", mean = [0.1, -0.1], std = 0.01 }}
initial_pose_perturbation = {{ distribution = "constant", value = [0.02, 0.01] }}
"""


def test_monte_carlo_samples_are_reproducible_and_extendable(tmp_path):
    sweep = load_text(tmp_path, MC.format(n=40, seed=7))
    assert sweep.mode == "monte_carlo" and sweep.samples == 40 and len(sweep.runs) == 40
    assert sweep.parameters[0] == "sample" and [r.params["sample"] for r in sweep.runs] == list(range(40))
    controllers = {r.params["controller"] for r in sweep.runs}
    assert controllers == {"fl", "nmpc"}
    assert {r.params["noise_seed"] for r in sweep.runs} <= set(range(5, 10))
    assert all(0.0 <= r.params["obstacle_jitter"] < 0.05 for r in sweep.runs)
    torques = [r.params["disturbance_torque"] for r in sweep.runs]
    assert all(abs(t[0] - 0.1) < 0.06 and abs(t[1] + 0.1) < 0.06 for t in torques)
    assert len({tuple(t) for t in torques}) == 40
    for r in sweep.runs:
        assert r.scenario.controller.kind == r.params["controller"]
        assert r.scenario.disturbances[0].torque == tuple(r.params["disturbance_torque"])
        assert r.params["initial_pose_perturbation"] == [0.02, 0.01]
    same = load_text(tmp_path, MC.format(n=40, seed=7), "again.toml")
    assert [r.params for r in same.runs] == [r.params for r in sweep.runs]
    longer = load_text(tmp_path, MC.format(n=50, seed=7), "longer.toml")  # more samples: the first ones unchanged
    assert [r.run_id for r in longer.runs[:40]] == [r.run_id for r in sweep.runs]
    assert longer.fingerprint == sweep.fingerprint
    other = load_text(tmp_path, MC.format(n=40, seed=8), "other.toml")
    assert [r.params for r in other.runs] != [r.params for r in sweep.runs]


# =========================================================================== bad input
BASE = 'base = "paper"\n'


@pytest.mark.parametrize("text,key,needle", [
    ("[axes]\ncontroller = ['fl']\n", "base", "required key missing"),
    ("base = 3\n[axes]\ncontroller = ['fl']\n", "base", "built-in scenario name"),
    ("base = 'papr'\n[axes]\ncontroller = ['fl']\n", "base", "did you mean 'paper'"),
    ("base = 'missing.toml'\n[axes]\ncontroller = ['fl']\n", "base", "no file"),
    (BASE + "[axis]\ncontroller = ['fl']\n", "axis", "did you mean 'axes'"),
    (BASE, "axes", "required table missing"),
    (BASE + "[axes]\ncontroller = ['fl']\n[monte_carlo]\nsamples = 2\nseed = 1\n", "monte_carlo", "not both"),
    (BASE + "[axes]\n", "axes", "at least one parameter"),
    (BASE + "[axes]\ncontroler = ['fl']\n", "axes.controler", "did you mean 'controller'"),
    (BASE + "[axes]\ncontroller = 'fl'\n", "axes.controller", "non-empty list"),
    (BASE + "[axes]\ncontroller = []\n", "axes.controller", "non-empty list"),
    (BASE + "[axes]\ncontroller = ['pid']\n", "axes.controller[1]", "controller kind"),
    (BASE + "[axes]\ncontroller = ['fl', 'fl']\n", "axes.controller[2]", "not already in the list"),
    (BASE + "[axes]\nnoise_seed = [1, 'a']\n", "axes.noise_seed[2]", "an integer from 0"),
    (BASE + "[axes]\nnoise_seed = [1.5]\n", "axes.noise_seed[1]", "an integer"),
    (BASE + "[axes]\nnoise_seed = [-1]\n", "axes.noise_seed[1]", "an integer from 0"),
    (BASE + "[axes]\nformation_cost = [1]\n", "axes.formation_cost[1]", "true or false"),
    (BASE + "[axes]\ndisturbance_torque = [[nan, 0.1]]\n", "axes.disturbance_torque[1]", "finite"),
    (BASE + "[axes]\ndisturbance_torque = [0.1, 0.1]\n", "axes.disturbance_torque[1]", "2 finite numbers"),
    (BASE + "[axes]\ndisturbance_interval = [[12.0, 10.0]]\n", "axes.disturbance_interval[1]", "start < stop"),
    (BASE + "[axes]\ndisturbance_robot = ['robot9']\n", "axes.disturbance_robot[1]", "valid scenario"),
    (BASE + "[axes]\nstep_size = [inf]\n", "axes.step_size[1]", "finite"),
    (BASE + "[axes]\nobstacle_jitter = [-0.1]\n", "axes.obstacle_jitter[1]", ">= 0"),
    (BASE + "[axes]\ninitial_pose_perturbation = [[0.1]]\n", "axes.initial_pose_perturbation[1]", "distance"),
    (BASE + "[axes]\n'controller.kp' = [-1.0]\n", 'axes."controller.kp"[1]', "valid scenario"),
    (BASE + "[axes]\ncontroller.kp = ['x']\n", 'axes."controller.kp"[1]', "a finite number"),
    (BASE + "[axes]\n'controller.nope' = [1]\n", 'axes."controller.nope"', "a parameter"),
    (BASE + "[axes]\ncontroller = ['fl']\n'controller.kind' = ['mpc']\n", 'axes."controller.kind"',
     "same key as axes.controller"),
    (BASE + "[axes]\nstep_size = [0.05, 0.5]\n'simulation.stop_time' = [0.3, 1.0]\n", "axes",
     "every combination"),
    (BASE + "seed = -1\n[axes]\ncontroller = ['fl']\n", "seed", "an integer from 0"),
    (BASE + "seed = 1.5\n[axes]\ncontroller = ['fl']\n", "seed", "an integer from 0"),
    (BASE + "[simulation]\nstop_time = -1.0\n[axes]\ncontroller = ['fl']\n", "simulation.stop_time", "time"),
    (BASE + "[controller]\nkp2 = 3.0\n[axes]\ncontroller = ['fl']\n", "controller.kp2", "did you mean 'kp'"),
    (BASE + "[axes]\n" + "".join(f"'controller.{k}' = [{', '.join(str(1.0 + i) for i in range(12))}]\n"
                                 for k in ("kp", "kd", "kf", "kfd", "laguerre_pole")[:4])
     + "step_size = [0.01, 0.02, 0.03, 0.04, 0.05, 0.06]\n", "axes", "at most 100000 runs"),
    (BASE + "[monte_carlo]\nseed = 1\ncontroller = { distribution = 'choice', values = ['fl'] }\n",
     "monte_carlo.samples", "required key missing"),
    (BASE + "[monte_carlo]\nsamples = 0\nseed = 1\n", "monte_carlo.samples", "from 1 to"),
    (BASE + "[monte_carlo]\nsamples = 2.5\nseed = 1\n", "monte_carlo.samples", "an integer"),
    (BASE + "[monte_carlo]\nsamples = 2\n", "monte_carlo.seed", "required key missing"),
    (BASE + "[monte_carlo]\nsamples = 2\nseed = 'x'\n", "monte_carlo.seed", "an integer"),
    (BASE + "seed = 1\n[monte_carlo]\nsamples = 2\nseed = 1\nnoise_seed = { distribution = 'integers', low = 0, "
            "high = 3 }\n", "seed", "no top-level seed"),
    (BASE + "[monte_carlo]\nsamples = 2\nseed = 1\n", "monte_carlo", "at least one parameter"),
    (BASE + "[monte_carlo]\nsamples = 2\nseed = 1\ncontroller = 'fl'\n", "monte_carlo.controller",
     "distribution table"),
    (BASE + "[monte_carlo]\nsamples = 2\nseed = 1\ncontroller = { values = ['fl'] }\n",
     "monte_carlo.controller.distribution", "required key missing"),
    (BASE + "[monte_carlo]\nsamples = 2\nseed = 1\nobstacle_jitter = { distribution = 'gauss', mean = 0, std = 1 }\n",
     "monte_carlo.obstacle_jitter.distribution", "one of 'choice'"),
    (BASE + "[monte_carlo]\nsamples = 2\nseed = 1\ncontroller = { distribution = 'normal', mean = 0, std = 1 }\n",
     "monte_carlo.controller.distribution", "for a str parameter"),
    (BASE + "[monte_carlo]\nsamples = 2\nseed = 1\nobstacle_jitter = { distribution = 'integers', low = 0, "
            "high = 1 }\n", "monte_carlo.obstacle_jitter.distribution", "for a float parameter"),
    (BASE + "[monte_carlo]\nsamples = 2\nseed = 1\nobstacle_jitter = { distribution = 'normal', mean = 0.1 }\n",
     "monte_carlo.obstacle_jitter.std", "required key missing"),
    (BASE + "[monte_carlo]\nsamples = 2\nseed = 1\nobstacle_jitter = { distribution = 'normal', mean = 0.1, "
            "sd = 0.1 }\n", "monte_carlo.obstacle_jitter.sd", "did you mean 'std'"),
    (BASE + "[monte_carlo]\nsamples = 2\nseed = 1\nobstacle_jitter = { distribution = 'normal', mean = nan, "
            "std = 0.1 }\n", "monte_carlo.obstacle_jitter.mean", "finite"),
    (BASE + "[monte_carlo]\nsamples = 2\nseed = 1\nobstacle_jitter = { distribution = 'normal', mean = 0.1, "
            "std = -0.1 }\n", "monte_carlo.obstacle_jitter.std", ">= 0"),
    (BASE + "[monte_carlo]\nsamples = 2\nseed = 1\nobstacle_jitter = { distribution = 'uniform', low = 0.2, "
            "high = 0.1 }\n", "monte_carlo.obstacle_jitter.high", ">= low"),
    (BASE + "[monte_carlo]\nsamples = 2\nseed = 1\ndisturbance_torque = { distribution = 'uniform', "
            "low = [0.0, 0.0, 0.0], high = 0.1 }\n", "monte_carlo.disturbance_torque.low", "list of 2"),
    (BASE + "[monte_carlo]\nsamples = 2\nseed = 1\ncontroller = { distribution = 'choice', values = [] }\n",
     "monte_carlo.controller.values", "non-empty list"),
    (BASE + "[monte_carlo]\nsamples = 2\nseed = 1\ncontroller = { distribution = 'choice', values = ['fl', 'x'] }\n",
     "monte_carlo.controller.values[2]", "controller kind"),
    (BASE + "[monte_carlo]\nsamples = 2\nseed = 1\nnoise_seed = { distribution = 'integers', low = 5, high = 1 }\n",
     "monte_carlo.noise_seed.high", ">= low"),
    (BASE + "[monte_carlo]\nsamples = 2\nseed = 1\nnoise_seed = { distribution = 'integers', low = -5, high = 1 }\n",
     "monte_carlo.noise_seed.low", "an integer from 0"),
    (BASE + "[monte_carlo]\nsamples = 2\nseed = 1\nobstacle_jitter = { distribution = 'uniform', low = -0.1, "
            "high = 0.1 }\n", "monte_carlo.obstacle_jitter.low", ">= 0"),
    (BASE + "[monte_carlo]\nsamples = 2\nseed = 1\n'controller.horizon' = { distribution = 'integers', low = 5, "
            "high = 40 }\n", 'monte_carlo."controller.horizon".high', "valid scenario"),
    (BASE + "[monte_carlo]\nsamples = 2\nseed = 1\nperturbation_seed = { distribution = 'integers', low = 0, "
            "high = 1 }\n", "monte_carlo.perturbation_seed", "every sample draws"),
    (BASE + "[axes]\ncontroller = ['fl'\n", "end of document", "valid TOML (Unclosed array)"),
    (BASE + "[axes]\ncontroller == ['fl']\n", "line 3, column 13", "valid TOML (Invalid value)"),
    (BASE + "[axes]\ntest_fault = ['crash']\n", "axes.test_fault", "a parameter"),  # no test hooks
])
def test_bad_sweep_files_raise_one_line_errors(tmp_path, text, key, needle):
    path = write(tmp_path, text)
    with pytest.raises(ScenarioError) as info:
        load_sweep(path)
    message = str(info.value)
    assert "\n" not in message
    assert message.startswith(f"{path}: {key}: expected "), message
    assert needle in message, message


def test_missing_file_and_base_errors_name_their_file(tmp_path):
    with pytest.raises(ScenarioError, match=r"nowhere\.toml: <file>: expected a readable sweep file"):
        load_sweep(tmp_path / "nowhere.toml")
    bad_base = write(tmp_path, "[[robots]]\nname = 'a'\noffset = [0, 0]\ninitial_pose = [0, 0, 0]\n", "base.toml")
    with pytest.raises(ScenarioError) as info:
        load_sweep(write(tmp_path, "base = 'base.toml'\n[axes]\ncontroller = ['fl']\n"))
    assert str(info.value).startswith(f"{bad_base}: planner: expected")  # the base's own error names the base


def test_a_sampled_value_out_of_range_is_a_failed_run(tmp_path):
    sweep = load_text(tmp_path, BASE + "[monte_carlo]\nsamples = 30\nseed = 2\n"
                                       "obstacle_jitter = { distribution = 'normal', mean = 0.0, std = 0.01 }\n")
    bad = [r for r in sweep.runs if r.scenario is None]
    assert bad and all(r.params["obstacle_jitter"] < 0 for r in bad)
    assert all("monte_carlo.obstacle_jitter: sample" in r.error and ">= 0" in r.error for r in bad)


@pytest.mark.parametrize("argv,needle", [
    (["sweep"], "FILE"),
    (["sweep", "x.toml", "--workers", "0"], "--workers"),
    (["sweep", "x.toml", "--scheduler", "not an address"], "--scheduler"),
    (["sweep", "x.toml", "--workers", "2", "--scheduler", "tcp://127.0.0.1:8786"], "not allowed with"),
])
def test_cli_bad_arguments_exit_2(capsys, argv, needle):
    assert cli.main(argv) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and needle in err and "Traceback" not in err


def test_cli_bad_sweep_file_exits_2_with_one_line(tmp_path, capsys):
    path = write(tmp_path, BASE + "[axes]\nnoise_seed = [1, 'a']\n")
    out = tmp_path / "out"
    assert cli.main(["sweep", str(path), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.strip().splitlines() == [f"formation: {path}: axes.noise_seed[2]: expected an integer from 0 to "
                                        f"2147483647, got 'a'"]
    assert not out.exists()


@pytest.mark.slow
def test_cli_unreachable_scheduler_exits_2(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr("orchestrator.studies.cluster.CONNECT_TIMEOUT_S", 1.0)
    path = write(tmp_path, QUICK + "[axes]\nnoise_seed = [1]\n")
    code = cli.main(["sweep", str(path), "--scheduler", "tcp://127.0.0.1:9", "--out", str(tmp_path / "o"),
                     "--quiet"])
    err = capsys.readouterr().err
    assert code == 2 and len(err.strip().splitlines()) == 1 and "cannot connect" in err and "Traceback" not in err
    assert not (tmp_path / "o").exists()


def test_results_file_streams_rows_resumes_and_locks(tmp_path):
    sweep = load_text(tmp_path, QUICK + "[axes]\nnoise_seed = [1, 2, 3]\n")
    out = tmp_path / "out"
    out.mkdir()
    first, second, third = sweep.runs
    metrics = {"controller": "fl", "formation_error_rms": 0.125, "goal_reached": False, "limits": {"max_torque": 0.25},
               "robots": {"robot1": {"tracking_iae": {"x": 1.0, "y": 2.0, "phi": 0.1},
                                      "control_effort": {"tauR": 0.5, "tauL": 0.25}}}}
    with ResultsFile(out, sweep) as results:
        assert results.finished_ids() == set()
        results.append(first, {"status": "ok", "metrics": metrics, "task_wall_s": 1.5, "worker": "h:1"})
        header, rows = read_results(out / "results.csv")  # on disk while the file is still open
        assert len(rows) == 1 and rows[0]["formation_error_rms"] == "0.125" and rows[0]["controller"] == "fl"
        assert rows[0]["robots.robot1.tracking_iae.y"] == "2.0" and rows[0]["goal_reached"] == "false"
        assert "limits.max_torque" not in header and "noise_seed" in header and rows[0]["noise_seed"] == "1"
        results.append(second, {"status": "failed", "error": "boom\nsecond line", "metrics": None})
        with pytest.raises(cli.UsageError, match=r"another formation command is writing into this folder \(process "):
            ResultsFile(out, sweep).__enter__()
    with open(out / "results.csv", "a") as f:
        f.write(third.run_id + ",ok,,3")  # a row cut short by a killed client
    with ResultsFile(out, sweep) as results:
        assert results.finished_ids() == {first.run_id, second.run_id}
        assert results.finished_ids(retry_failed=True) == {first.run_id}
        assert results.current_rows()[second.run_id]["error"] == "boom second line"
        results.append(third, {"status": "ok", "metrics": metrics})
    _, rows = read_results(out / "results.csv")
    assert [r["run_id"] for r in rows] == [first.run_id, second.run_id, third.run_id]


def test_fmu_cache_is_keyed_by_content_and_pruned(tmp_path, monkeypatch):
    from orchestrator.studies import cluster as sw

    monkeypatch.setenv(sw.CACHE_ENV, str(tmp_path / "cache"))
    plugin = sw.FmuCachePlugin({"Robot": b"robot bytes", "Planner": b"planner"})
    assert sw.FmuCachePlugin({"Planner": b"planner", "Robot": b"robot bytes"}).key == plugin.key
    assert sw.FmuCachePlugin({"Robot": b"robot bytes!", "Planner": b"planner"}).key != plugin.key
    old = []
    for k in range(12):  # entries of earlier builds, unused for two hours
        entry = tmp_path / "cache" / f"old{k:02d}"
        entry.mkdir(parents=True)
        os.utime(entry, (time.time() - 7200 - k, time.time() - 7200 - k))
        old.append(entry)
    plugin.setup()
    paths = sw.cached_fmus(plugin.key, ["Robot", "Planner"])
    assert paths["Robot"].read_bytes() == b"robot bytes" and paths["Robot"].parent.name == plugin.key
    left = sorted(p.name for p in (tmp_path / "cache").iterdir())
    assert plugin.key in left and len(left) == sw.CACHE_KEEP_NEWEST  # the newest 7 old ones are kept
    assert [e.name for e in old[:7]] == [n for n in left if n != plugin.key]
    with pytest.raises(RuntimeError, match="not in this worker's cache"):
        sw.cached_fmus(plugin.key, ["NonlinearMPC"])


def test_noise_seed_without_noise_is_noted(tmp_path):
    sweep = load_text(tmp_path, BASE + "[axes]\nnoise_seed = [1, 2]\n")
    assert len(sweep.warnings) == 1 and "no measurement noise" in sweep.warnings[0]
    assert load_text(tmp_path, QUICK + "[axes]\nnoise_seed = [1, 2]\n", "noisy.toml").warnings == ()


# =========================================================================== on a cluster
@pytest.fixture(scope="module")
def client():
    from distributed import Client

    from orchestrator.studies.cluster import new_local_cluster

    cluster = new_local_cluster(2)
    c = Client(cluster)
    yield c
    c.close()
    cluster.close()


def rows_of(out):
    header, rows = read_results(Path(out) / "results.csv")
    return header, {r["run_id"]: r for r in rows}


def deterministic(header):
    return [c for c in header if c not in WALL_CLOCK_COLUMNS]


def test_results_rows_and_summary_carry_the_safety_verdicts(tmp_path):
    """A row per run says whether it was safe, its first collision (empty without one) and which
    limit it exceeded; summary.md counts the safe runs and lists the others."""
    from orchestrator.studies.sweep.results import write_summary

    sweep = load_text(tmp_path, QUICK + "[axes]\nnoise_seed = [1, 2]\n")
    out = tmp_path / "out"
    out.mkdir()
    fine = {"controller": "fl", "goal_reached": True, "safe": True, "collision_free": True, "first_collision": None,
            "limits_respected": {"torque": True, "wheel_speed": True}, "max_abs_wheel_speed": 11.9, "min_robot_gap": 0.4}
    hit = {"time": 4.35, "robot": "robot2", "with": "obstacles[1]"}
    bad = dict(fine, safe=False, collision_free=False, first_collision=hit, max_abs_wheel_speed=36.69,
               limits_respected={"torque": True, "wheel_speed": False}, min_robot_gap=-0.2)
    with ResultsFile(out, sweep) as results:
        results.append(sweep.runs[0], {"status": "ok", "metrics": fine})
        results.append(sweep.runs[1], {"status": "ok", "metrics": bad})
        rows = results.current_rows()
    header, _ = read_results(out / "results.csv")
    for column in ("safe", "collision_free", "first_collision.time", "first_collision.robot", "first_collision.with",
                   "min_robot_gap", "limits_respected.torque", "limits_respected.wheel_speed", "path_length"):
        assert column in header, column
    ok_row, bad_row = rows[sweep.runs[0].run_id], rows[sweep.runs[1].run_id]
    assert (ok_row["safe"], ok_row["first_collision.robot"], ok_row["first_collision.time"]) == ("true", "", "")
    assert (bad_row["safe"], bad_row["collision_free"], bad_row["limits_respected.wheel_speed"]) == \
        ("false", "false", "false")
    assert (bad_row["first_collision.time"], bad_row["first_collision.robot"], bad_row["first_collision.with"]) == \
        ("4.35", "robot2", "obstacles[1]")
    import matplotlib.figure

    drawn = []
    real_save = matplotlib.figure.Figure.savefig
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(matplotlib.figure.Figure, "savefig", lambda fig, *a, **k: (drawn.append(fig), real_save(fig, *a, **k)))
        write_summary(sweep, rows, out / "summary.png", out / "summary.md")
    panels = {ax.get_title(): ax for ax in drawn[0].axes}
    limits = {"max |wheel speed|": sweep.scenario.robot.max_wheel_speed, "max |torque|": sweep.scenario.robot.max_torque}
    for title, limit in limits.items():  # the limit is drawn: the 36.69 rad/s run is seen above it
        assert any(list(line.get_ydata()) == [limit, limit] for line in panels[title].get_lines()), title
    summary = (out / "summary.md").read_text()
    assert "| fl | 2 | 2 | 0 | 2 of 2 | 1 of 2 |" in summary
    assert "## Runs that were not safe" in summary
    assert f"| {sweep.runs[1].run_id} | noise_seed=2 | true | robot2 hit obstacles[1] at t = 4.35 s | wheel speed " \
           "36.69 rad/s |" in summary
    assert sweep.runs[0].run_id not in summary.split("## Runs that were not safe")[1]


DETERMINISM = QUICK + """
[axes]
controller = ["fl", "mpc"]
initial_pose_perturbation = [0.0, [0.05, 0.02]]
"""


@pytest.mark.slow
def test_sweep_on_two_workers_then_resume_and_extend(tmp_path, client, built_fmus):
    path = write(tmp_path, DETERMINISM)
    sweep = load_sweep(path)
    out = tmp_path / "out"
    result = run_sweep(sweep, out, client=client, fmus=built_fmus, progress=False)
    assert (result.executed, result.skipped, result.ok, result.failed) == (4, 0, 4, 0)
    header, rows = rows_of(out)
    # under measurement noise FL's wheel-speed guard (on the measured speeds) can let a true speed pass 12 rad/s
    unsafe = sum(row["safe"] == "false" for row in rows.values())
    assert result.unsafe == unsafe
    assert (f"NOT SAFE: {unsafe} of the 4 ok runs" if unsafe else "safe: all 4 ok runs") in "\n".join(result.summary)
    assert set(rows) == {r.run_id for r in sweep.runs}
    assert header[:5] == ["run_id", "status", "error", "controller", "initial_pose_perturbation"]
    for run in sweep.runs:
        row = rows[run.run_id]
        assert row["status"] == "ok" and row["error"] == ""
        assert row["controller"] == run.params["controller"]
        assert float(row["final_time"]) == pytest.approx(2.0)
        assert float(row["formation_error_rms"]) > 0 and float(row["max_abs_torque"]) <= 0.25 + 1e-9
        assert row["collision_free"] == "true" and row["first_collision.robot"] == ""
        within = float(row["max_abs_wheel_speed"]) <= 12.0 * (1 + LIMIT_RTOL)
        assert row["limits_respected.wheel_speed"] == ("true" if within else "false")
        assert row["limits_respected.torque"] == "true" and row["safe"] == row["limits_respected.wheel_speed"]
        # the perturbation reached the simulation: the recorded start is the perturbed initial pose
        with open(out / "runs" / run.run_id / "trajectories.csv") as f:
            first = next(csv.DictReader(f))
        for robot in run.scenario.robots:
            assert float(first[f"{robot.name}.x"]) == pytest.approx(robot.initial_pose[0], abs=1e-9)
            assert float(first[f"{robot.name}.y"]) == pytest.approx(robot.initial_pose[1], abs=1e-9)
    assert len({rows[r.run_id]["worker"] for r in sweep.runs}) == 2  # both workers took runs
    for name in ("summary.png", "summary.md"):
        assert (out / name).stat().st_size > 1000
    summary = (out / "summary.md").read_text()
    assert "| fl | 2 | 2 | 0 |" in summary and "| mpc | 2 | 2 | 0 |" in summary
    assert ("## Runs that were not safe" in summary) == (unsafe > 0)

    before = (out / "results.csv").read_bytes()
    stamps = {p: p.stat().st_mtime_ns for p in (out / "runs").glob("*/run.json")}
    again = run_sweep(load_sweep(path), out, client=client, fmus=built_fmus, progress=False)
    assert (again.executed, again.skipped, again.ok) == (0, 4, 4)
    assert (out / "results.csv").read_bytes() == before
    assert {p: p.stat().st_mtime_ns for p in (out / "runs").glob("*/run.json")} == stamps

    path.write_text(DETERMINISM.replace('["fl", "mpc"]', '["fl", "mpc", "laguerre"]'))
    extended = run_sweep(load_sweep(path), out, client=client, fmus=built_fmus, progress=False)
    assert (extended.executed, extended.skipped, extended.ok) == (2, 4, 6)
    assert (out / "results.csv").read_bytes().startswith(before)  # rows appended, none rewritten
    assert len(rows_of(out)[1]) == 6

    path.write_text(DETERMINISM.replace("stop_time = 2.0", "stop_time = 3.0"))  # another sweep: refused
    with pytest.raises(cli.UsageError, match="holds the results of another sweep"):
        run_sweep(load_sweep(path), out, client=client, fmus=built_fmus, progress=False)


@pytest.mark.slow
def test_same_seed_same_results_on_one_worker(tmp_path, client, built_fmus):
    """The sweep above, on a new 1-worker LocalCluster, twice: bit-identical metrics
    (wall-clock columns excluded), and equal to the 2-worker run."""
    path = write(tmp_path, DETERMINISM)
    two = tmp_path / "two"
    run_sweep(load_sweep(path), two, client=client, fmus=built_fmus, progress=False)
    one = tmp_path / "one"
    result = run_sweep(load_sweep(path), one, workers=1, fmus=built_fmus, progress=False)
    assert (result.workers, result.executed, result.ok) == (1, 4, 4)
    h1, rows1 = rows_of(one)
    h2, rows2 = rows_of(two)
    assert h1 == h2 and set(rows1) == set(rows2)
    columns = deterministic(h1)
    assert "formation_error_rms" in columns and "wall_time_s" not in columns
    for rid in rows1:
        assert [rows1[rid][c] for c in columns] == [rows2[rid][c] for c in columns]
    assert len({rows1[rid]["worker"] for rid in rows1}) == 1
    for rid in rows1:  # the trajectories too, bit for bit (solve times aside)
        t1 = [line.split(",") for line in (one / "runs" / rid / "trajectories.csv").read_text().splitlines()]
        t2 = [line.split(",") for line in (two / "runs" / rid / "trajectories.csv").read_text().splitlines()]
        keep = [k for k, name in enumerate(t1[0]) if not name.endswith(".solve_time")]
        assert [[row[k] for k in keep] for row in t1] == [[row[k] for k in keep] for row in t2]


@pytest.fixture(scope="module")
def crashing_fmus(built_fmus, tmp_path_factory):
    """The built FMUs with feedback linearisation replaced by tests/fault_fmus/crashing_controller_fmu.py
    (kp = 7 raises at the first sample, kp = 13 kills the worker process)."""
    from pythonfmu.builder import FmuBuilder

    from fmus.build import MODEL_OPTIONS

    fmu = FmuBuilder.build_FMU(REPO / "tests" / "fault_fmus" / "crashing_controller_fmu.py",
                               dest=tmp_path_factory.mktemp("crashing"),
                               project_files=[REPO / "wmr", REPO / "controllers", REPO / "fmus"], **MODEL_OPTIONS)
    return {**built_fmus, "FeedbackLinearization": Path(fmu)}


@pytest.mark.slow
def test_a_failing_and_a_crashing_run_are_recorded_and_the_others_finish(tmp_path, client, crashing_fmus):
    assert client.run_on_scheduler(lambda dask_scheduler: dask_scheduler.allowed_failures) == 0
    text = QUICK.replace("stop_time = 2.0", "stop_time = 1.0") + """
[axes]
"controller.kp" = [4.0, 7.0, 13.0]
noise_seed = [1, 2]
"""
    path = write(tmp_path, text)
    sweep = load_sweep(path)
    out = tmp_path / "out"
    result = run_sweep(sweep, out, client=client, fmus=crashing_fmus, progress=False)
    assert (result.executed, result.ok, result.failed) == (6, 2, 4)
    _, rows = rows_of(out)
    for run in sweep.runs:
        row = rows[run.run_id]
        kp = run.params["controller.kp"]
        if kp == 4.0:
            assert row["status"] == "ok" and float(row["final_time"]) == pytest.approx(1.0)
        elif kp == 7.0:
            assert row["status"] == "failed" and "injected controller fault (kp = 7)" in row["error"]
        else:
            assert row["status"] == "failed" and "KilledWorker" in row["error"]
            assert (out / "runs" / run.run_id / "run.json").is_file()
    assert "## Failed runs" in (out / "summary.md").read_text()
    client.wait_for_workers(2, timeout=60)  # the nanny restarted the crashed workers

    again = run_sweep(load_sweep(path), out, client=client, fmus=crashing_fmus, progress=False)
    assert (again.executed, again.skipped) == (0, 6)  # failed runs are not retried by default
    path.write_text(text.replace("[4.0, 7.0, 13.0]", "[4.0, 7.0]"))
    retried = run_sweep(load_sweep(path), out, client=client, fmus=crashing_fmus, progress=False, retry_failed=True)
    assert (retried.total, retried.executed, retried.skipped, retried.ok, retried.failed) == (4, 2, 2, 2, 2)
    _, rows = rows_of(out)
    assert len(rows) == 6  # the crash rows stay in results.csv; the summary covers the current runs


@pytest.mark.slow
def test_formation_sweep_command_on_a_local_cluster(tmp_path, capsys, fmu_dir):
    path = write(tmp_path, QUICK.replace("stop_time = 2.0", "stop_time = 0.5") + "[axes]\nformation_cost = [true]\n")
    out = tmp_path / "out"
    code = cli.main(["sweep", str(path), "--workers", "1", "--out", str(out), "--fmu-dir", str(fmu_dir), "--quiet"])
    captured = capsys.readouterr()
    assert code == 0, captured.err
    assert "1 ok, 0 failed" in captured.out
    assert len(read_results(out / "results.csv")[1]) == 1
