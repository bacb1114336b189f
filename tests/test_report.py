"""``formation report``: a shortened study through the command line, its figures, report and claims.

The study here is the default study restricted to feedback linearisation (the
controller that exists for certain), with FL standing in for NMPC in the
wheel-speed-constraint pair (so that Figs. 13 and 14 are drawn too), 15 s of
simulated time, and one extra entry with an invalid controller setting that
raises inside its worker: it must be reported as failed while the others
complete.
"""
import contextlib
import io
import json
import shutil

import numpy as np
import pytest

from orchestrator import cli
from orchestrator.studies.report import report
from orchestrator.studies.report.report import (ACROSS_POSE, ACROSS_ROBOT, AVOIDANCE_FIGURE, FIGURES, NOT_REPRODUCED, NOT_RUN, REPRODUCED, STUDY_KINDS, StudyRun,
                                 build_report, choices_tables, claims_from_runs, default_study, load_runs)
from orchestrator.results.metrics import RunTable
from orchestrator.scenario import load_scenario
from orchestrator.studies import run_folder
from system_tools import require

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
STOP_TIME = 15.0
BAD = "fl_bad_horizon"
FL_RUNS = ("fl_formation", "fl_no_formation", "fl_noise", "fl_noise_ekf", "fl_no_wheel_constraint",
           "fl_across_avoidance", "fl_across_no_avoidance")


@pytest.fixture(scope="module")
def study(fmu_dir, tmp_path_factory):
    """Run the shortened study once through the CLI: (out dir, exit status, stdout)."""
    out = tmp_path_factory.mktemp("report")
    original = report.default_study

    def shortened(controllers, **kwargs):
        runs = original(controllers, constraint_kind="fl")
        # horizon = 0 is invalid: ControllerConfig raises when the worker applies it
        runs.append(StudyRun(BAD, "fl", role="extra", overrides=(("controller", "horizon", 0),)))
        return runs

    stdout = io.StringIO()
    with pytest.MonkeyPatch.context() as mp, contextlib.redirect_stdout(stdout):
        mp.setattr(report, "default_study", shortened)
        code = cli.main(["report", "--out", str(out), "--controllers", "fl", "--stop-time", str(STOP_TIME),
                         "--workers", "2", "--fmu-dir", str(fmu_dir), "--quiet"])
    return out, code, stdout.getvalue()


# --------------------------------------------------------------------------- fast checks
def test_default_study_covers_the_paper():
    runs = default_study()
    names = {r.name for r in runs}
    for kind in STUDY_KINDS:
        assert {f"{kind}_formation", f"{kind}_no_formation"} <= names
    assert {"nmpc_noise", "fl_noise", "nmpc_noise_ekf", "fl_noise_ekf", "nmpc_no_wheel_constraint"} <= names
    assert {f"{kind}_across{on}_avoidance" for kind in STUDY_KINDS for on in ("", "_no")} <= names
    assert len(runs) == 21 and len(names) == 21
    free = next(r for r in runs if r.name == "nmpc_no_wheel_constraint")
    assert free.apply(load_scenario("paper")).controller.wheel_speed_constraint is False
    noisy = next(r for r in runs if r.name == "fl_noise").apply(load_scenario("paper"))
    assert noisy.noise.position_std > 0 and noisy.controller.formation_cost and noisy.estimator.kind == "none"
    estimated = next(r for r in runs if r.name == "fl_noise_ekf").apply(load_scenario("paper"))
    assert estimated.noise == noisy.noise and estimated.estimator.kind == "ekf"
    n = estimated.noise  # the filter is told the sensors' noise
    assert (estimated.estimator.position_std, estimated.estimator.heading_std, estimated.estimator.wheel_speed_std) \
        == (n.position_std, n.heading_std, n.wheel_speed_std)
    assert [r.name for r in default_study(["fl"])] == ["fl_formation", "fl_no_formation", "fl_noise", "fl_noise_ekf",
                                                      "fl_across_avoidance", "fl_across_no_avoidance"]


def test_the_avoidance_runs_start_a_robot_across_an_obstacle_with_avoidance_on_and_off():
    paper = load_scenario("paper")
    on, off = (next(r for r in default_study(["mpc"]) if r.name == f"mpc_across{x}_avoidance").apply(paper)
               for x in ("", "_no"))
    for s, value in ((on, True), (off, False)):
        moved = next(r for r in s.robots if r.name == ACROSS_ROBOT)
        assert moved.initial_pose == ACROSS_POSE
        assert s.controller.settings_for().avoidance is value
        # the straight segment from the start to the slot goes through an obstacle
        start, slot = np.array(ACROSS_POSE[:2]), np.array(paper.planner.start[:2]) + np.array(moved.offset)
        t = np.linspace(0.0, 1.0, 201)[:, None]
        points = start + t * (slot - start)
        assert any(np.min(np.hypot(*(points - ob.center).T)) < ob.radius for ob in s.obstacles)
        others = [r for r in s.robots if r.name != ACROSS_ROBOT]
        assert others == [r for r in paper.robots if r.name != ACROSS_ROBOT]
    bad = StudyRun("x", "fl", overrides=(("robots", "robot9.initial_pose", ACROSS_POSE),))
    with pytest.raises(ValueError, match="robot9"):
        bad.apply(paper)


@pytest.mark.parametrize("argv,needle", [
    (["report", "--controllers", "fl,pid"], "--controllers"),
    (["report", "--workers", "0"], "--workers"),
    (["report", "--stop-time", "-3"], "--stop-time"),
])
def test_bad_report_arguments_exit_2(capsys, argv, needle):
    assert cli.main(argv) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and needle in err


def test_choices_are_parsed_with_pipes_inside_code():
    tables = choices_tables()
    assert tables, "docs/choices.md has tables"
    for section, header, rows in tables:
        assert header[:3] == ["what", "paper", "chosen"]
        assert all(len(row) == len(header) for row in rows), section
    cells = [c for _, _, rows in tables for row in rows for c in row]
    assert any("|grad U|" in c for c in cells)


# --------------------------------------------------------------------------- the study
@pytest.mark.slow
@pytest.mark.integration
def test_every_run_has_its_folder_and_the_bad_one_failed_alone(study):
    out, code, stdout = study
    assert code == cli.EXIT_FAILED  # one run failed; the report was still written
    assert "total wall time" in stdout
    for name in FL_RUNS:
        folder = out / "runs" / name
        for f in ("trajectories.csv", "metrics.json", "trajectory.png", "run.json"):
            assert (folder / f).is_file(), f"{name}/{f}"
        info = json.loads((folder / "run.json").read_text())
        metrics = json.loads((folder / "metrics.json").read_text())
        assert info["status"] == run_folder.OK and metrics["completed"]
        assert metrics["final_time"] == pytest.approx(STOP_TIME)
    bad = json.loads((out / "runs" / BAD / "run.json").read_text())
    assert bad["status"] == "failed" and "horizon" in bad["error"]
    records = {r.run.name: r for r in load_runs(out)}
    assert set(records) == set(FL_RUNS) | {BAD}
    assert [n for n, r in records.items() if not r.usable] == [BAD]


@pytest.mark.slow
@pytest.mark.integration
def test_every_figure_is_a_png(study):
    out, _, _ = study
    for stem in FIGURES:
        path = out / "figures" / f"{stem}.png"
        assert path.is_file(), stem
        data = path.read_bytes()
        assert data[:8] == PNG_SIGNATURE, stem
        assert len(data) > 10_000, f"{stem}: {len(data)} bytes"


@pytest.mark.slow
@pytest.mark.integration
def test_report_holds_table5_claims_and_figures(study):
    out, _, _ = study
    md = (out / "report.md").read_text()
    page = (out / "report.html").read_text()
    claims = json.loads((out / "claims.json").read_text())
    for text in (md, page):
        assert "Table 5 analogue" in text and "Claims of the paper" in text
        for column in ("U1 (right)", "U2 (left)", "E1 (e_x)", "E2 (e_y)", "E3 (e_phi)"):
            assert column in text
        for stem in FIGURES:
            assert f"figures/{stem}.png" in text
        assert BAD in text and "horizon" in text  # the failed run is reported
        assert "docs/choices.md" in text and "measurement noise" in text
        for claim in claims:
            assert claim["id"] in text and claim["verdict"] in text
    assert page.startswith("<!DOCTYPE html>") and page.count("<table>") >= 4
    assert [c["id"] for c in claims] == [f"a.{k}" for k in STUDY_KINDS] + ["b", "c", "d", "e"]
    # every run has its safety verdict in the runs table
    header = next(line for line in md.splitlines() if line.startswith("| run | what |"))
    assert "| goal reached | safe |" in header and "| min robot gap [m] |" in header
    for name in FL_RUNS:  # (FL's wheel-speed guard acts on the measured speeds: under noise it can let 12 pass)
        row = next(line for line in md.splitlines() if line.startswith(f"| `{name}` |"))
        run = json.loads((out / "runs" / name / "metrics.json").read_text())
        assert ("| yes |" in row) == run["safe"] and ("| **NO**: " in row) == (not run["safe"]), row
    # the Table 5 analogue holds the numbers of metrics.json
    m = json.loads((out / "runs" / "fl_formation" / "metrics.json").read_text())
    u1 = m["robots"]["robot1"]["control_effort"]["tauR"]
    e3 = m["robots"]["robot1"]["tracking_iae"]["phi"]
    assert f"| FL | robot1 | {u1:.4f} |" in md and f"{e3:.4f}" in md


@pytest.mark.slow
@pytest.mark.integration
def test_the_avoidance_section_compares_on_and_off_from_the_metrics(study):
    """FL started across an obstacle: with its barrier the body stays outside every obstacle, without it
    drives in; the section's rows hold the runs' clearances and its figure is drawn."""
    out, _, _ = study
    md = (out / "report.md").read_text()
    assert "## Collision avoidance in the controllers" in md and f"figures/{AVOIDANCE_FIGURE}.png" in md
    assert (out / "figures" / f"{AVOIDANCE_FIGURE}.png").read_bytes()[:8] == PNG_SIGNATURE
    clearance = {}
    for on, name in ((True, "fl_across_avoidance"), (False, "fl_across_no_avoidance")):
        m = json.loads((out / "runs" / name / "metrics.json").read_text())
        clearance[on] = m["min_obstacle_clearance"]
        assert f"| FL | {'on' if on else 'off'} | {clearance[on]:.3g} |" in md
    assert clearance[True] > 0.0 > clearance[False], clearance


@pytest.mark.slow
@pytest.mark.integration
def test_claims_follow_the_metrics(study, tmp_path):
    out, _, _ = study
    claims = {c.id: c for c in claims_from_runs(out)}
    assert {c["id"]: c["verdict"] for c in json.loads((out / "claims.json").read_text())} == \
        {k: c.verdict for k, c in claims.items()}
    on = json.loads((out / "runs" / "fl_formation" / "metrics.json").read_text())
    off = json.loads((out / "runs" / "fl_no_formation" / "metrics.json").read_text())
    late_on, late_off = on["from_disturbance"], off["from_disturbance"]
    expected = REPRODUCED if late_on["formation_error_rms"] < late_off["formation_error_rms"] else NOT_REPRODUCED
    assert claims["a.fl"].verdict == expected  # decided from the disturbance on
    assert f"decided from the disturbance's start (t = {late_on['start']:g} s) on" in claims["a.fl"].evidence
    assert f"{late_on['formation_error_rms']:.4g}" in claims["a.fl"].evidence
    assert f"{on['formation_error_rms']:.4g}" in claims["a.fl"].evidence  # the whole run is shown too
    for kind in ("mpc", "laguerre", "nmpc"):
        assert claims[f"a.{kind}"].verdict == NOT_RUN
    assert claims["c"].verdict == NOT_RUN and claims["d"].verdict == NOT_RUN
    assert claims["e"].verdict == REPRODUCED and "collision-free in 5 of 5 completed runs" in claims["e"].evidence
    assert "NOT SAFE" not in claims["a.fl"].evidence

    copy = tmp_path / "copy"
    shutil.copytree(out, copy)
    # the formation term now makes things worse, and one torque exceeds its limit
    worse = 10 * late_off["formation_error_rms"]
    edited = dict(on, from_disturbance=dict(late_on, formation_error_rms=worse), max_abs_torque=1.0)
    (copy / "runs" / "fl_formation" / "metrics.json").write_text(json.dumps(edited))
    changed = {c.id: c for c in claims_from_runs(copy)}
    assert changed["a.fl"].verdict == NOT_REPRODUCED
    assert f"{worse:.4g}" in changed["a.fl"].evidence
    assert changed["b"].verdict == NOT_REPRODUCED and "fl_formation" in changed["b"].evidence
    # and the regenerated report says so
    built = build_report(copy, load_scenario("paper"))
    assert {c.id: c.verdict for c in built["claims"]} == {k: c.verdict for k, c in changed.items()}
    row = next(line for line in built["markdown"].read_text().splitlines() if line.startswith("| a.fl |"))
    assert "**not reproduced**" in row

    # a run that collided: claim e is not reproduced, the claims it backs say so, the runs table too
    hit = {"time": 3.25, "robot": "robot2", "with": "obstacles[1]"}
    crashed = dict(off, safe=False, collision_free=False, first_collision=hit)
    (copy / "runs" / "fl_no_formation" / "metrics.json").write_text(json.dumps(crashed))
    changed = {c.id: c for c in claims_from_runs(copy)}
    assert changed["e"].verdict == NOT_REPRODUCED
    assert "COLLISION in fl_no_formation: robot2 hit obstacles[1] at t = 3.25 s" in changed["e"].evidence
    assert changed["a.fl"].evidence.endswith("; NOT SAFE: fl_no_formation (robot2 hit obstacles[1] at t = 3.25 s)")
    built = build_report(copy, load_scenario("paper"))
    row = next(line for line in built["markdown"].read_text().splitlines() if line.startswith("| `fl_no_formation` |"))
    assert "**NO**: robot2 hit obstacles[1] at t = 3.25 s" in row

    # a run without metrics backs no claim
    (copy / "runs" / "fl_no_formation" / "metrics.json").unlink()
    assert {c.id: c for c in claims_from_runs(copy)}["a.fl"].verdict == NOT_RUN


@pytest.mark.slow
@pytest.mark.integration
def test_claim_b_counts_the_estimated_noise_run_and_reports_the_raw_one(study, tmp_path):
    out, _, _ = study
    copy = tmp_path / "copy"
    shutil.copytree(out, copy)
    # claim b counts the noise run with the estimator, reports the one on raw measurements without counting it
    for name, verdict in (("fl_noise", REPRODUCED), ("fl_noise_ekf", NOT_REPRODUCED)):
        run = json.loads((out / "runs" / name / "metrics.json").read_text())
        exceeded = dict(run, max_abs_wheel_speed=12.5, limits_respected={"torque": True, "wheel_speed": False})
        (copy / "runs" / name / "metrics.json").write_text(json.dumps(exceeded))
        b = {c.id: c for c in claims_from_runs(copy)}["b"]
        assert b.verdict == verdict, b.evidence
        assert "on raw noisy measurements (no estimator, not counted): fl_noise" in b.evidence
        assert "fl_noise_ekf" in b.evidence
    assert "fl_noise 12.5 rad/s (EXCEEDED)" in b.evidence and "EXCEEDED in fl_noise_ekf: wheel speed 12.5" in b.evidence


@pytest.mark.slow
@pytest.mark.integration
def test_the_noise_study_table_compares_raw_and_estimated_runs(study):
    """The noise study's rows: FL on the raw measurements and with the estimator, the limit numbers of
    metrics.json, and the errors of what the controller acts on against the true state, recomputed
    from the trajectories: the measurement's are the sensors' noise (0.1 rad/s; 1 cm on x and y,
    sqrt(2) cm RMS in the plane); the estimate's positions are far better, its wheel speeds better
    away from the unknown disturbance (whose torque steps it lags by up to 1 rad/s for a sample or
    two, which the whole-run RMS includes)."""
    out, _, _ = study
    records = report.load_runs(out)
    names = ["robot1", "robot2", "robot3"]
    rows = report.noise_rows(records, names)
    assert [r[:2] for r in rows] == [["FL", "raw measurements"], ["FL", "state estimate (EKF)"]]
    md = (out / "report.md").read_text()
    assert "The noise study: raw measurements against the state estimator" in md
    (dist,) = load_scenario("paper").disturbances
    calm_rms = {}
    for row, name, seen in zip(rows, ("fl_noise", "fl_noise_ekf"), ("{n}.{v}_meas", "{n}_estimator.{v}")):
        m = json.loads((out / "runs" / name / "metrics.json").read_text())
        assert row[2] == f"{m['max_abs_wheel_speed']:.5g}"
        assert row[3] == ("yes" if m["limits_respected"]["wheel_speed"] else "**NO**")
        assert "| " + " | ".join(row) + " |" in md
        table = RunTable.from_csv(out / "runs" / name / "trajectories.csv")
        w = np.array([table.column(seen.format(n=n, v=v)) - table.column(f"{n}.{v}") for n in names for v in ("wR", "wL")])
        p = np.array([np.hypot(*(table.column(seen.format(n=n, v=c)) - table.column(f"{n}.{c}") for c in "xy"))
                      for n in names])
        assert row[7] == f"{np.sqrt(np.mean(w ** 2)):.3g} / {np.max(np.abs(w)):.3g}"
        assert row[8] == f"{1000 * np.sqrt(np.mean(p ** 2)):.3g}"
        calm = (table.time < dist.start) | (table.time > dist.stop + 1.0)
        calm_rms[name] = float(np.sqrt(np.mean(w[:, calm] ** 2))), 1000 * float(np.sqrt(np.mean(p ** 2)))
    assert 0.08 < calm_rms["fl_noise"][0] < 0.12 and 12.0 < calm_rms["fl_noise"][1] < 16.0  # the sensors' noise
    assert calm_rms["fl_noise_ekf"][0] < 0.85 * calm_rms["fl_noise"][0]
    assert calm_rms["fl_noise_ekf"][1] < 0.5 * calm_rms["fl_noise"][1]


# --------------------------------------------------------------------------- the page in a browser
def open_in_chromium(page, screenshot, user_data_dir):
    """Load ``page`` in headless Chromium (Debian's, driven by its chromedriver) and save a screenshot;
    return every image's (src, naturalWidth, complete)."""
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    chromium, chromedriver = require("chromium", "chromedriver")
    options = webdriver.ChromeOptions()
    options.binary_location = chromium
    for flag in ("--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync", "--no-first-run", "--window-size=1400,1000",
                 f"--user-data-dir={user_data_dir}"):
        options.add_argument(flag)
    driver = webdriver.Chrome(service=Service(chromedriver), options=options)
    try:
        driver.set_page_load_timeout(60)
        driver.get(page.resolve().as_uri())
        driver.execute_script("return Promise.all(Array.from(document.images).map(i => i.decode().catch(() => 0)))")
        assert driver.save_screenshot(str(screenshot))
        return driver.execute_script(
            "return Array.from(document.images).map(i => [i.getAttribute('src'), i.naturalWidth, i.complete])")
    finally:
        driver.quit()


@pytest.mark.slow
@pytest.mark.integration
def test_the_report_page_loads_every_image_in_a_browser(study, tmp_path):
    out, _, _ = study
    images = open_in_chromium(out / "report.html", tmp_path / "report.png", tmp_path / "chromium-profile")
    assert (tmp_path / "report.png").read_bytes()[:8] == PNG_SIGNATURE
    sources = [src for src, _, _ in images]
    for stem in FIGURES:
        assert f"figures/{stem}.png" in sources, stem
    assert "figures/system.svg" in sources and "figures/run.gif" in sources  # diagram and animation inline
    broken = [src for src, width, complete in images if not (complete and width > 0)]
    assert not broken, f"images that did not load: {broken}"
