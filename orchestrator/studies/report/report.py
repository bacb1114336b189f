"""The study of the paper's simulation results: runs in parallel, figures, claims, report.

``formation report`` (:func:`make_report`) runs a list of :class:`StudyRun`
entries (default: :func:`~orchestrator.studies.report.study.default_study`) of one scenario in
parallel worker processes (the studies' executor, :mod:`orchestrator.studies.executor`), each
one pass of :func:`orchestrator.pipeline.run_scenario`, and writes::

    DIR/runs/<name>/   trajectories.csv, metrics.json, trajectory.png, scenario.toml, run.json (what was run, status)
    DIR/figures/       one PNG per figure of the paper (see orchestrator/studies/report/figures.py), the block
                       diagram (system.svg) and the animation of one run (run.gif)
    DIR/study.json     the study: scenario, stop time, runs in order, workers, wall times
    DIR/claims.json    the claims table (also in the report)
    DIR/report.md      the report (scenario, choices, Table 5 analogue, claims, figures, runs)
    DIR/report.html    the same content as HTML

The claims are computed from the run folders only (:func:`claims_from_runs`):
``run.json`` says what a run was, ``metrics.json`` holds its numbers.  A run
that fails (an exception in its worker, a failure while simulating, a worker
process that dies) is reported as failed; the other runs go on, and a claim
that needs it says "not run".
"""
from __future__ import annotations

import html
import json
import math
import os
import re
import shutil
import time
from dataclasses import asdict, dataclass, field
from datetime import datetime, timezone
from os import PathLike
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np
from markdown_it import MarkdownIt

from controllers import registry
from wmr.formation import pair_position_errors

from ... import signals
from ...errors import shorten
from ...cosim.diagram import draw_diagram, scenario_diagram
from ...outputs import FolderLock, clear
from ...planning import stop_time_for
from ...progress import progress_bar
from ...results.metrics import (EFFORT_COMPONENTS, LIMIT_RTOL, TRACKING_COMPONENTS, RunTable, safety_problems,
                                within_limit)
from ...scenario import Scenario, scenario_label
from ..executor import Job, record_failure, run_local
from ..run_folder import OK, RUNNING, fresh_folder, remove_folder
from .study import (ACROSS_POSE, ACROSS_ROBOT, CONSTRAINT_KIND, KIND_LABELS,  # noqa: F401
                    ROLE_AVOIDANCE, ROLE_NO_WHEEL_CONSTRAINT, ROLE_NOISE, ROLE_NOISE_ESTIMATED, ROLE_NOMINAL, ROLES,
                    STUDY_KINDS, STUDY_NOISE, RunRecord, StudyRun, _read_json, default_study, load_runs)

__all__ = [
    "STUDY_KINDS", "KIND_LABELS", "STUDY_NOISE", "ROLES", "StudyRun", "default_study", "RunRecord", "load_runs",
    "run_study", "Claim", "claims_from_records", "claims_from_runs", "table5_rows", "build_report", "make_report",
    "ReportResult", "FIGURES", "VERDICTS",
]

#: verdicts of a claim
REPRODUCED, NOT_REPRODUCED, NOT_RUN = "reproduced", "not reproduced", "not run"
VERDICTS = (REPRODUCED, NOT_REPRODUCED, NOT_RUN)
#: the figure files, in report order: file stem -> (paper figure, what the paper's figure shows, what ours shows).
#: Every time figure has the whole run and a zoom on the start-up and on the first disturbance
#: (orchestrator/studies/report/figures.py, time_windows); controllers keep one colour, line style and marker
FIGURES = {
    "fig05_paths_without_formation": (
        "Fig. 5", "the virtual centre's path, the robots' paths and the obstacles with MPC, disturbance on the "
                  "first robot, without formation control",
        "the same for every controller (a panel each): paths (solid), references (dotted), virtual centre (dashed), "
        "bodies at the start (open) and the end (filled)"),
    "fig06_formation_error_without_formation": (
        "Fig. 6", "the formation error between the robots without formation control (\"relatively large\")",
        "|(p_i - p_j) - (p_di - p_dj)| of each pair of robots, every controller, without the formation term"),
    "fig07_tracking_error_without_formation": (
        "Fig. 7", "the errors in X, Y and phi of robots 1-3 (panels a-c) without formation control",
        "x - x_d, y - y_d, phi - phi_d of every robot (rows (a)-(c)), every controller, without the formation term"),
    "fig08_torques_robot1_without_formation": (
        "Fig. 8", "the first robot's wheel torques without formation control, within their bounds",
        "tauR and tauL of the first robot, a row per controller, with the torque limit"),
    "fig09_paths_with_formation": (
        "Fig. 9", "the paths as in Fig. 5, with formation control",
        "the paths with the formation term (top; at this scale they look like Fig. 5's) and what the term changes: "
        "the distance between each robot's position with and without the term at the same time (bottom)"),
    "fig10_tracking_error_with_formation": (
        "Fig. 10", "the errors of robots 1-3 with formation control: the neighbours of the disturbed robot move off "
                   "their own references to keep the formation",
        "x - x_d, y - y_d, phi - phi_d of every robot, every controller, with the formation term"),
    "fig11_formation_error_with_formation": (
        "Fig. 11", "the formation error with formation control, \"reduced in comparison with case (a)\"",
        "the formation error of each pair with the formation term (bold) and without it (faded, Fig. 6's lines) on "
        "the same axes: the difference is the term's effect"),
    "fig12_torques_robot1_with_formation": (
        "Fig. 12", "the first robot's wheel torques with formation control",
        "tauR and tauL of the first robot with the formation term, a row per controller, with the torque limit"),
    "fig13_wheel_speeds_constraint": (
        "Fig. 13", "the wheel speeds of NMPC (a) with and (b) without the wheel-speed constraint",
        "wR and wL of every robot (rows), (a) with and (b) without the constraint, with the limit: without it the "
        "start-up drives wheels past the limit"),
    "fig14_wheel_speeds_actual_vs_desired": (
        "Fig. 14", "actual and desired wheel speeds of NMPC without and with the constraint (the text's order)",
        "actual (solid) and desired (dashed, the planner's) wheel speeds, in Fig. 13's order: (a) with and (b) "
        "without the constraint"),
    "fig_noise_wheel_speeds": (
        "Noise study", "announced (\"a comparison between the NMPC and feedback linearization in the presence of "
                       "noise\"), not shown",
        "under measurement noise, NMPC and FL on the raw measurements and with the state estimator: true (solid) "
        "wheel speeds of every robot and what the controller acts on (dashed: the measurement, or the estimate), the "
        "limit and the tightened limit the controller keeps the estimate within, over the start-up, where the wheels "
        "reach their limit, zoomed on it: on raw measurements the controller holds the measured speed at the limit "
        "and the true one passes it; on the estimate, 3 of its standard deviations keep the true one inside"),
    "comparison": (
        "Table 5", "the control effort U1, U2 and the tracking errors E1-E3 per robot (its header is garbled)",
        "bar charts, one quantity each (formation error RMS, tracking IAE of x + y, of phi, control effort summed "
        "over robots), over the whole run (top) and from the first disturbance's start on (bottom), where the start-up "
        "transient no longer dominates"),
}
#: docs/choices.md as the package ships it (a link to it in the source tree; the file itself in a wheel)
CHOICES_FILE = Path(__file__).resolve().parent / "choices.md"
#: the copy of it that a report writes beside report.md (so its link never points outside the report)
CHOICES_COPY = "choices.md"
#: the block diagram and the animation in ``figures/``, beside the figures of :data:`FIGURES`
DIAGRAM_FILE, ANIMATION_FILE = "system.svg", "run.gif"


# =========================================================================== claims
@dataclass(frozen=True)
class Claim:
    """One row of the claims table.

    Attributes
    ----------
    id : str
        ``a.fl``, ``b``, ``c``, ``d``, ...
    claim : str
        What the paper claims, as tested here.
    paper : str
        Where the paper says it.
    verdict : str
        ``reproduced``, ``not reproduced`` or ``not run``.
    evidence : str
        The numbers behind the verdict (or why it was not run).
    """

    id: str
    claim: str
    paper: str
    verdict: str
    evidence: str


def _g(value, digits: int = 4) -> str:
    return "n/a" if value is None else f"{value:.{digits}g}"


def _find(records: Sequence[RunRecord], role: str, kind: str, formation_cost: bool | None = None):
    for r in records:
        if r.run.role == role and r.run.kind == kind and (formation_cost is None
                                                          or r.run.formation_cost == formation_cost):
            return r
    return None


def _missing(records: Sequence[RunRecord], needed: dict[str, RunRecord | None]) -> str | None:
    """Why a claim cannot be decided: the first needed run that is absent or unusable, else None."""
    reasons = []
    for what, rec in needed.items():
        if rec is None:
            reasons.append(f"no {what} run in the study")
        elif not rec.usable:
            reasons.append(rec.why_not())
    return "; ".join(reasons) or None


def _tracking(m: dict) -> tuple[float, float, float]:
    """(total, position part [m.s], heading part [rad.s]) of the tracking IAE summed over robots."""
    pos = sum(r["tracking_iae"]["x"] + r["tracking_iae"]["y"] for r in m["robots"].values())
    head = sum(r["tracking_iae"]["phi"] for r in m["robots"].values())
    return pos + head, pos, head


def _decisive_rms(m: dict) -> tuple[float | None, str]:
    """The formation error RMS claim (a) is decided on [m], and which window it is.

    From the first disturbance's start on (``from_disturbance``): the paper's claim is about
    the response to the disturbance ("when the first robot has disturbance, the other two robot
    try to compensate"), and the whole-run RMS is dominated by the start-up transient from the
    off-slot initial poses.  Without a disturbance: the whole run.
    """
    late = m.get("from_disturbance") or {}
    if late.get("start") is not None and late.get("formation_error_rms") is not None:
        return late["formation_error_rms"], f"from the disturbance's start (t = {late['start']:g} s) on"
    return m.get("formation_error_rms"), "over the whole run (the scenario has no disturbance)"


def _claim_formation(records, kind: str) -> Claim:
    on, off = _find(records, ROLE_NOMINAL, kind, True), _find(records, ROLE_NOMINAL, kind, False)
    label = KIND_LABELS.get(kind, kind)
    base = dict(id=f"a.{kind}", claim=f"{label}: the formation term reduces the formation error from the "
                                      "disturbance on (from_disturbance.formation_error_rms with < without; "
                                      "whole run without a disturbance)",
                paper="Figs. 6 and 11: the formation error \"is reduced in comparison with case (a)\"; "
                      "the disturbed robot's neighbours \"try to compensate the formation error\"")
    why = _missing(records, {f"{kind} with formation term": on, f"{kind} without formation term": off})
    if why:
        return Claim(**base, verdict=NOT_RUN, evidence=why)
    (with_, window), (without, _) = _decisive_rms(on.metrics), _decisive_rms(off.metrics)
    if with_ is None or without is None:
        return Claim(**base, verdict=NOT_RUN, evidence=f"no formation error {window} in the metrics of "
                                                       f"{on.run.name} or {off.run.name}")
    change = (with_ - without) / without * 100.0 if without else float("nan")
    verdict = REPRODUCED if with_ < without else NOT_REPRODUCED
    evidence = (f"decided {window}: formation error RMS {_g(with_)} m with the term ({on.run.name}), "
                f"{_g(without)} m without ({off.run.name}): {change:+.1f} %")
    whole_on, whole_off = on.metrics["formation_error_rms"], off.metrics["formation_error_rms"]
    if (on.metrics.get("from_disturbance") or {}).get("start") is not None and whole_off:
        evidence += (f". Over the whole run, dominated by the start-up transient: {_g(whole_on)} m with, "
                     f"{_g(whole_off)} m without ({(whole_on - whole_off) / whole_off * 100.0:+.1f} %)")
    return Claim(**base, verdict=verdict, evidence=evidence + _unsafe_note(on, off))


def _no_completed_run(records: Sequence[RunRecord]) -> str:
    """Evidence of a claim over all runs when none completed."""
    return "no completed run" + ("; " + "; ".join(r.why_not() for r in records) if records else "")


def _not_counted(records: Sequence[RunRecord]) -> list[str]:
    """``["not counted (failed or incomplete): a, b"]`` for the runs a claim over all runs skipped, or []."""
    skipped = [r.run.name for r in records if not r.usable]
    return ["not counted (failed or incomplete): " + ", ".join(skipped)] if skipped else []


def _claim_limits(records) -> Claim:
    base = dict(id="b", claim="Torque and wheel-speed limits are respected (limits_respected) where the controller "
                              "acts on exact states or, under measurement noise, on the state estimator's estimate: "
                              "max_abs_torque <= max_torque in every such run, max_abs_wheel_speed <= max_wheel_speed "
                              "in those with the wheel-speed constraint (runs on raw noisy measurements are reported, "
                              "not counted)",
                paper="Fig. 8: torques \"bounded so that the constraints are satisfied\"; Fig. 13: \"the velocities "
                      "cannot exceed the limits\"")
    usable = [r for r in records if r.usable]
    counted = [r for r in usable if r.run.role != ROLE_NOISE]
    if not counted:
        return Claim(**base, verdict=NOT_RUN, evidence=_no_completed_run(records) if not usable else
                     "no completed run on exact or estimated states; " + _raw_noise_limits(usable))

    violations, torques, speeds, unconstrained = [], [], [], []
    for r in counted:
        m, lim = r.metrics, r.metrics["limits"]
        tau, w = m.get("max_abs_torque"), m.get("max_abs_wheel_speed")
        if tau is not None:
            torques.append((tau, r.run.name, lim["max_torque"]))
            if not within_limit(tau, lim["max_torque"]):
                violations.append(f"{r.run.name}: torque {_g(tau)} N.m > {_g(lim['max_torque'])} N.m")
        if w is None:
            continue
        if r.run.wheel_speed_constraint:
            speeds.append((w, r.run.name, lim["max_wheel_speed"]))
            if not within_limit(w, lim["max_wheel_speed"]):
                violations.append(f"{r.run.name}: wheel speed {_g(w)} rad/s > {_g(lim['max_wheel_speed'])} rad/s")
        else:
            unconstrained.append(f"{r.run.name} {_g(w)} rad/s")
    parts = []
    if torques:
        tau, name, lim = max(torques)
        parts.append(f"max |torque| {_g(tau)} N.m ({name}) over {len(torques)} runs, limit {_g(lim)} N.m")
    if speeds:
        w, name, lim = max(speeds)
        parts.append(f"max |wheel speed| {_g(w)} rad/s ({name}) over {len(speeds)} constrained runs, "
                     f"limit {_g(lim)} rad/s")
    estimated = [f"{r.run.name} {_g(r.metrics.get('max_abs_wheel_speed'))} rad/s" for r in counted
                 if r.run.role == ROLE_NOISE_ESTIMATED]
    if estimated:
        parts.append("under noise with the state estimator: " + ", ".join(estimated))
    if unconstrained:
        parts.append("without the constraint (not checked): " + ", ".join(unconstrained))
    raw = [r for r in usable if r.run.role == ROLE_NOISE]
    if raw:
        parts.append(_raw_noise_limits(raw))
    parts += _not_counted(records)
    if violations:
        parts.insert(0, "EXCEEDED in " + "; ".join(violations))
    return Claim(**base, verdict=NOT_REPRODUCED if violations else REPRODUCED, evidence="; ".join(parts))


def _raw_noise_limits(runs: Sequence[RunRecord]) -> str:
    """The limit verdicts of the noise runs on raw measurements, for claim b's evidence."""
    cells = []
    for r in runs:
        m = r.metrics
        w, tau = m.get("max_abs_wheel_speed"), m.get("max_abs_torque")
        ok = (m.get("limits_respected") or {}).get("wheel_speed")
        cells.append(f"{r.run.name} {_g(w)} rad/s ({'within' if ok else 'EXCEEDED'}), {_g(tau)} N.m")
    return "on raw noisy measurements (no estimator, not counted): " + ", ".join(cells)


def _claim_collisions(records) -> Claim:
    base = dict(id="e", claim="The robots avoid the obstacles and each other: collision_free in every run (no robot "
                              "body touches an obstacle or another robot, also between samples)",
                paper="\"trajectory tracking ... while maintaining a desired formation and avoiding obstacles\" "
                      "(introduction); Figs. 5, 9")
    usable = [r for r in records if r.usable]
    if not usable:
        return Claim(**base, verdict=NOT_RUN, evidence=_no_completed_run(records))
    hits = [f"{r.run.name}: {_collision_text(r.metrics)}" for r in usable if r.metrics.get("collision_free") is not True]
    parts = [f"collision-free in {len(usable) - len(hits)} of {len(usable)} completed runs"]
    for key, what in (("min_obstacle_clearance", "obstacle clearance"), ("min_robot_gap", "gap between robots")):
        values = [(r.metrics[key], r.run.name) for r in usable if r.metrics.get(key) is not None]
        if values:
            value, name = min(values)
            parts.append(f"smallest {what} {_g(value, 3)} m ({name})")
    parts += _not_counted(records)
    if hits:
        parts.insert(0, "COLLISION in " + "; ".join(hits))
    return Claim(**base, verdict=NOT_REPRODUCED if hits else REPRODUCED, evidence="; ".join(parts))


def _collision_text(m: dict) -> str:
    hit = m.get("first_collision")
    if not hit:
        return "not judged (no collision_free in its metrics.json)"
    return f"{hit['robot']} hit {hit['with']} at t = {hit['time']:.2f} s"


def _unsafe_note(*runs: RunRecord) -> str:
    """``"; NOT SAFE: <run> (what happened)"`` for the runs behind a claim that were not safe, else ``""``."""

    unsafe = [f"{r.run.name} ({'; '.join(safety_problems(r.metrics)) or 'safe is false'})"
              for r in runs if r is not None and r.metrics and r.metrics.get("safe") is not True]
    return "; NOT SAFE: " + ", ".join(unsafe) if unsafe else ""


def _claim_nmpc_best(records) -> Claim:
    base = dict(id="c", claim="NMPC tracks better than MPC and Laguerre MPC (sum over robots of the tracking IAE "
                              "E1 + E2 + E3, formation term on)",
                paper="\"nonlinear MPC results in better performance than the other two controllers\"; Table 5")
    runs = {k: _find(records, ROLE_NOMINAL, k, True) for k in ("nmpc", "mpc", "laguerre")}
    why = _missing(records, {f"{k} with formation term": r for k, r in runs.items()})
    if why:
        return Claim(**base, verdict=NOT_RUN, evidence=why)
    totals = {k: _tracking(r.metrics) for k, r in runs.items()}
    verdict = REPRODUCED if totals["nmpc"][0] < min(totals["mpc"][0], totals["laguerre"][0]) else NOT_REPRODUCED
    text = "; ".join(f"{KIND_LABELS[k]} {_g(t[0])} (x + y {_g(t[1])} m.s, phi {_g(t[2])} rad.s)"
                     for k, t in totals.items())
    return Claim(**base, verdict=verdict, evidence=f"tracking IAE: {text}" + _unsafe_note(*runs.values()))


def _claim_noise(records) -> Claim:
    base = dict(id="d", claim="Under measurement noise NMPC does better than feedback linearisation, both acting on "
                              "the state estimator's estimate: smaller tracking IAE (sum over robots of E1 + E2 + E3) "
                              "and smaller formation error RMS",
                paper="announced in the introduction (\"a comparison between the NMPC and feedback linearization "
                      "in the presence of noise\"); its results are not in the text: tested in the direction of the "
                      "conclusion (\"the nonlinear model predictive control gives better results\")")
    nmpc, fl = _find(records, ROLE_NOISE_ESTIMATED, "nmpc"), _find(records, ROLE_NOISE_ESTIMATED, "fl")
    why = _missing(records, {"nmpc noise with estimator": nmpc, "fl noise with estimator": fl})
    if why:
        return Claim(**base, verdict=NOT_RUN, evidence=why)
    tn, tf = _tracking(nmpc.metrics)[0], _tracking(fl.metrics)[0]
    fn, ff = nmpc.metrics["formation_error_rms"], fl.metrics["formation_error_rms"]
    better_t, better_f = tn < tf, fn < ff
    verdict = REPRODUCED if better_t and better_f else NOT_REPRODUCED
    text = (f"with noise {_noise_text(nmpc.run.noise)} and the {nmpc.run.estimator} estimator: "
            + _versus(nmpc.metrics, fl.metrics))
    raw_n, raw_f = _find(records, ROLE_NOISE, "nmpc"), _find(records, ROLE_NOISE, "fl")
    if raw_n and raw_f and raw_n.usable and raw_f.usable:
        text += "; on the raw measurements (no estimator): " + _versus(raw_n.metrics, raw_f.metrics)
    clean_n, clean_f = _find(records, ROLE_NOMINAL, "nmpc", True), _find(records, ROLE_NOMINAL, "fl", True)
    if clean_n and clean_f and clean_n.usable and clean_f.usable:
        text += "; without noise: " + _versus(clean_n.metrics, clean_f.metrics)
    return Claim(**base, verdict=verdict, evidence=text + _unsafe_note(nmpc, fl))


def _noise_text(noise) -> str:
    if noise is None:
        return "of the scenario"
    return (f"{noise.position_std:g} m / {noise.heading_std:g} rad / {noise.wheel_speed_std:g} rad/s "
            f"(seed {noise.seed})")


def _versus(nmpc: dict, fl: dict) -> str:
    """``tracking IAE NMPC a vs FL b (X better), formation error RMS ... (Y better)``."""
    tn, tf = _tracking(nmpc)[0], _tracking(fl)[0]
    fn, ff = nmpc["formation_error_rms"], fl["formation_error_rms"]
    return (f"tracking IAE NMPC {_g(tn)} vs FL {_g(tf)} ({'NMPC' if tn < tf else 'FL'} better), formation error "
            f"RMS NMPC {_g(fn)} m vs FL {_g(ff)} m ({'NMPC' if fn < ff else 'FL'} better)")


def claims_from_records(records: Sequence[RunRecord]) -> list[Claim]:
    """The claims table computed from run records (their ``metrics.json`` numbers).

    Rows: ``a.<kind>`` for every kind of :data:`STUDY_KINDS` (formation term reduces the
    formation error), ``b`` (limits), ``c`` (NMPC tracks best of the MPCs), ``d`` (NMPC
    against FL under noise), ``e`` (no collision).  A claim whose runs are missing or did not
    complete is "not run"; the evidence of a, c and d names the runs behind it that were not safe.
    The avoidance runs (a start the paper does not have, run without avoidance on purpose) back no
    claim: they have their own section.
    """
    records = [r for r in records if r.run.role != ROLE_AVOIDANCE]
    claims = [_claim_formation(records, kind) for kind in STUDY_KINDS]
    claims += [_claim_limits(records), _claim_nmpc_best(records), _claim_noise(records), _claim_collisions(records)]
    return claims


def claims_from_runs(directory: str | PathLike) -> list[Claim]:
    """The claims table computed from the run folders of a report directory (see :func:`load_runs`)."""
    return claims_from_records(load_runs(directory))


# =========================================================================== Table 5 analogue
TABLE5_HEADER = ["controller", "robot", "U1 (right) [N^2.m^2.s]", "U2 (left) [N^2.m^2.s]", "E1 (e_x) [m.s]",
                 "E2 (e_y) [m.s]", "E3 (e_phi) [rad.s]"]


def table5_rows(records: Sequence[RunRecord], robot_names: Sequence[str], formation_cost: bool,
                kinds: Sequence[str] = STUDY_KINDS) -> list[list[str]]:
    """Rows of the Table 5 analogue: control effort U1, U2 and tracking IAE E1-E3 per controller and robot.

    Taken from ``metrics.json``: ``robots.<name>.control_effort`` and ``robots.<name>.tracking_iae``
    of the nominal run of each kind with the formation term on (or off).
    """
    rows = []
    for kind in kinds:
        rec = _find(records, ROLE_NOMINAL, kind, formation_cost)
        label = KIND_LABELS.get(kind, kind)
        if rec is None:
            rows.append([label, "all"] + ["not run"] * 5)
            continue
        for name in robot_names:
            if not rec.usable or name not in rec.metrics.get("robots", {}):
                rows.append([label, name] + ["failed"] * 5)
            else:
                r = rec.metrics["robots"][name]
                values = ([r["control_effort"][k] for k in EFFORT_COMPONENTS]
                          + [r["tracking_iae"][k] for k in TRACKING_COMPONENTS])
                rows.append([label, name] + [f"{v:.4f}" for v in values])
    return rows


# =========================================================================== the noise study
NOISE_HEADER = ["controller", "acts on", "max true |wheel speed| [rad/s]", "wheel-speed limit kept",
                "max |torque| [N.m]", "tracking IAE [m.s + rad.s]", "formation RMS [m]",
                "what it acts on: wheel-speed error RMS / max [rad/s]", "position error RMS [mm]", "goal, safe"]


def noise_rows(records: Sequence[RunRecord], robot_names: Sequence[str], kinds: Sequence[str] = STUDY_KINDS
               ) -> list[list[str]]:
    """Rows of the noise study: per noise kind, its run on the raw measurements and its run with the
    state estimator.  The limit, tracking and formation numbers come from ``metrics.json``; the errors
    of what the controller acts on against the true state from ``trajectories.csv``: the measurement
    (``<robot>.wR_meas``) or the estimate (``<robot>_estimator.wR``) against ``<robot>.wR``."""
    rows = []
    for kind in kinds:
        for role, acts_on in ((ROLE_NOISE, "raw measurements"), (ROLE_NOISE_ESTIMATED, "state estimate (EKF)")):
            rec = _find(records, role, kind)
            if rec is None:
                continue
            label = KIND_LABELS.get(kind, kind)
            if not rec.usable:
                rows.append([label, acts_on] + ["failed"] * (len(NOISE_HEADER) - 2))
                continue
            m = rec.metrics
            kept = (m.get("limits_respected") or {}).get("wheel_speed")
            seen = "{n}_estimator.{v}" if role == ROLE_NOISE_ESTIMATED else "{n}.{v}_meas"
            rows.append([label, acts_on, _g(m.get("max_abs_wheel_speed"), 5), "yes" if kept else "**NO**",
                         _g(m.get("max_abs_torque")), _g(_tracking(m)[0]), _g(m.get("formation_error_rms")),
                         *_seen_errors(rec, robot_names, seen),
                         f"{'yes' if m.get('goal_reached') else 'no'}, {'yes' if m.get('safe') else 'no'}"])
    return rows


def _seen_errors(rec: RunRecord, robot_names: Sequence[str], seen: str) -> tuple[str, str]:
    """Table cells: the wheel-speed error RMS / max [rad/s] and the position error RMS [mm] (per robot,
    over x and y) of the signals ``seen`` (``"{n}_estimator.{v}"``: robot ``n``'s variable ``v``) against
    the true state, over every robot and sample; "n/a" when the trajectories cannot be read."""
    try:
        table = RunTable.from_csv(rec.folder / "trajectories.csv")

        def error(n, v):
            return table.column(seen.format(n=n, v=v)) - table.column(f"{n}.{v}")

        w = np.concatenate([error(n, v) for n in robot_names for v in ("wR", "wL")])
        p = np.concatenate([np.hypot(error(n, "x"), error(n, "y")) for n in robot_names])
    except (OSError, ValueError, KeyError):
        return "n/a", "n/a"
    return (f"{_g(float(np.sqrt(np.mean(w ** 2))), 3)} / {_g(float(np.max(np.abs(w))), 3)}",
            _g(1000.0 * float(np.sqrt(np.mean(p ** 2))), 3))


# =========================================================================== a small document model
@dataclass
class _Doc:
    """Blocks rendered to Markdown and to HTML with the same content."""

    blocks: list = field(default_factory=list)

    def h(self, level: int, text: str):
        self.blocks.append(("h", level, text))

    def p(self, text: str):
        self.blocks.append(("p", text))

    def bullets(self, items: Sequence[str]):
        self.blocks.append(("ul", list(items)))

    def table(self, header: Sequence[str], rows: Sequence[Sequence[str]]):
        self.blocks.append(("table", list(header), [list(r) for r in rows]))

    def image(self, src: str, caption: str):
        self.blocks.append(("img", src, caption))

    # -- Markdown
    def markdown(self) -> str:
        out = []
        for block in self.blocks:
            kind = block[0]
            if kind == "h":
                out.append("#" * block[1] + " " + block[2])
            elif kind == "p":
                out.append(block[1])
            elif kind == "ul":
                out.append("\n".join(f"- {item}" for item in block[1]))
            elif kind == "table":
                _, header, rows = block
                lines = ["| " + " | ".join(_md_cell(c) for c in header) + " |",
                         "|" + "|".join("---" for _ in header) + "|"]
                lines += ["| " + " | ".join(_md_cell(c) for c in row) + " |" for row in rows]
                out.append("\n".join(lines))
            elif kind == "img":
                out.append(f"![{_plain(block[2])}]({block[1]})\n\n{block[2]}")
        return "\n\n".join(out) + "\n"

    # -- HTML: the same Markdown rendered by markdown-it-py (CommonMark with GFM tables)
    def html(self, title: str) -> str:
        body = MarkdownIt("commonmark").enable("table").render(self.markdown())
        return (f"<!DOCTYPE html>\n<html lang=\"en\">\n<head>\n<meta charset=\"utf-8\">\n"
                f"<title>{html.escape(title)}</title>\n<style>{_CSS}</style>\n</head>\n<body>\n"
                + body + "\n</body>\n</html>\n")


_CSS = """
body { font-family: system-ui, sans-serif; max-width: 75em; margin: 2em auto; padding: 0 1em; line-height: 1.4; }
table { border-collapse: collapse; margin: 1em 0; font-size: 0.9em; display: block; overflow-x: auto; }
th, td { border: 1px solid #bbb; padding: 0.25em 0.5em; vertical-align: top; text-align: left; }
th { background: #eee; }
code { background: #f4f4f4; padding: 0 0.2em; }
figure { margin: 1.5em 0; }
figure img { max-width: 100%; border: 1px solid #ddd; }
img { max-width: 100%; height: auto; }
figcaption { font-size: 0.9em; color: #333; }
"""
def _plain(text: str) -> str:
    return re.sub(r"[`*]", "", re.sub(r"\[([^\]]+)\]\([^)]*\)", r"\1", text))


def _md_cell(text: str) -> str:
    """A table cell for GFM: pipes escaped (also inside code spans), no line breaks."""
    return " ".join(str(text).split()).replace("|", "\\|")


# =========================================================================== docs/choices.md
def _split_row(line: str) -> list[str]:
    """Cells of a Markdown table row; a ``|`` inside a code span does not split."""
    s = line.strip()
    s = s[1:] if s.startswith("|") else s
    s = s[:-1] if s.endswith("|") and not s.endswith("\\|") else s
    cells, cur, code = [], [], False
    for ch in s:
        if ch == "`":
            code = not code
        if ch == "|" and not code:
            cells.append("".join(cur).strip())
            cur = []
        else:
            cur.append(ch)
    cells.append("".join(cur).strip())
    return cells


def choices_tables(path: str | PathLike = CHOICES_FILE) -> list[tuple[str, list[str], list[list[str]]]]:
    """The tables of docs/choices.md: [(section heading, header, rows)]; [] if the file is missing."""
    try:
        lines = Path(path).read_text(encoding="utf-8").splitlines()
    except OSError:
        return []
    tables, section, header, rows = [], "", None, []

    def flush():
        nonlocal header, rows
        if header:
            tables.append((section, header, rows))
        header, rows = None, []

    for line in lines:
        if line.startswith("#"):
            flush()
            section = line.lstrip("#").strip()
        elif line.strip().startswith("|"):
            cells = _split_row(line)
            if header is None:
                header = cells
            elif all(re.fullmatch(r":?-+:?", c) for c in cells if c):
                continue
            else:
                rows.append(cells + [""] * (len(header) - len(cells)))
        else:
            flush()
    flush()
    return tables


# =========================================================================== the report
def _rel(target: Path, start: Path) -> str:
    try:
        return Path(os.path.relpath(target, start)).as_posix()
    except ValueError:  # another drive
        return target.as_posix()


def _vec(values) -> str:
    return "(" + ", ".join(f"{v:g}" for v in values) + ")"


def _scenario_section(doc: _Doc, s: Scenario, stop_time: float) -> None:
    sim, rp, pc, c = s.simulation, s.robot, s.planner, s.controller
    doc.h(2, "Scenario")
    auto = "automatic: arrival of the virtual centre + settle time" if sim.stop_time is None else "given"
    label = scenario_label(s)
    where = "built in; `formation scenario show " + label + "` prints it" if label != s.source else s.source
    doc.p(f"Scenario `{label}` ({where}): {len(s.robots)} robots, {len(s.obstacles)} obstacles, "
          f"virtual centre from {_vec(pc.start)} to the goal {_vec(pc.goal)}. Communication step "
          f"Ts = {sim.step_size:g} s, {sim.stepping} stepping, stop time {stop_time:g} s ({auto}), horizon "
          f"Np = {c.horizon}.")
    doc.table(["parameter", "value"], [
        ["mass m, inertia I", f"{rp.mass:g} kg, {rp.inertia:g} kg.m2"],
        ["half track b, wheel radius r, centre-of-mass offset d", f"{rp.half_track:g} m, {rp.wheel_radius:g} m, "
                                                                 f"{rp.com_offset:g} m"],
        ["limits (Table 4)", f"|tau| <= {rp.max_torque:g} N.m, |w| <= {rp.max_wheel_speed:g} rad/s"],
        ["body radius (clearance metrics)", f"{rp.body_radius:g} m"],
        ["Q = diag(q), tracking", _vec(c.q)], ["P = diag(p), formation (the paper's L)", _vec(c.p)],
        ["R = diag(r), torque increments", _vec(c.r)],
        ["FL gains kp, kd, kf, kfd", f"{c.kp:g} 1/s^2, {c.kd:g} 1/s, {c.kf:g} 1/s^2, {c.kfd:g} 1/s"],
        ["measurement noise of the scenario", f"{s.noise.position_std:g} m, {s.noise.heading_std:g} rad, "
                                              f"{s.noise.wheel_speed_std:g} rad/s"],
    ])
    doc.table(["robot", "slot offset [m] (Table 2)", "initial pose [m, m, rad]"],
              [[r.name, _vec(r.offset), _vec(r.initial_pose)] for r in s.robots])
    if s.obstacles:
        doc.table(["obstacle", "centre [m] (Table 3)", "radius [m]"],
                  [[f"Obs{k}", _vec(o.center), f"{o.radius:g}"] for k, o in enumerate(s.obstacles, 1)])
    if s.disturbances:
        doc.table(["disturbance on", "interval [s]", "added torque (tauR, tauL) [N.m]"],
                  [[d.robot, f"[{d.start:g}, {d.stop:g})", _vec(d.torque)] for d in s.disturbances])
    else:
        doc.p("The scenario has no disturbance.")


def _study_choices(doc: _Doc, out_dir: Path, records: Sequence[RunRecord]) -> None:

    doc.h(2, "Choices where the paper is silent")
    doc.p("Choices of this study:")
    n = next((r.run.noise for r in records if r.run.role == ROLE_NOISE and r.run.noise), None) or STUDY_NOISE
    free = next((r.run.kind for r in records if r.run.role == ROLE_NO_WHEEL_CONSTRAINT), CONSTRAINT_KIND)
    free = KIND_LABELS.get(free, free)
    margin = registry.common_setting("margin_sigmas").default
    doc.table(["what", "paper", "chosen", "why"], [
        ["runs", "each controller without and with formation control, disturbance on robot 1; NMPC with and "
                 "without the velocity constraint; NMPC against FL under noise",
         "every controller with and without the formation term, all with the scenario's disturbance; the noise "
         "and constraint runs with the formation term on", "the paper's two cases (a), (b) and its two studies"],
        ["measurement noise", "not given",
         f"position {n.position_std:g} m, heading {n.heading_std:g} rad, wheel speed {n.wheel_speed_std:g} rad/s, "
         f"seed {n.seed} (the same noise for FL and NMPC)", "about 1 cm and 0.6 degree on the pose, 1 % of the "
                                                            "wheel-speed limit: visible but far from the formation's size"],
        ["noise runs with a state estimator", "not given (the controllers act on the noisy measurements)",
         f"NMPC and FL under the same noise once on the raw measurements and once on the estimate of an extended "
         f"Kalman filter per robot (`[estimator] kind = \"ekf\"`, told the noise), the wheel-speed limit kept "
         f"`controller.margin_sigmas` (default {margin:g}) standard deviations of the estimate inside",
         "a controller acting on raw noise lets the true wheel speed pass its limit; claims b and d are decided "
         "on the estimator's runs (docs/choices.md, \"State estimator and constraint tightening\")"],
        ["control effort U1, U2 (Table 5)", "not defined", "integral of tauR^2 and tauL^2 over the run "
                                                            "[N^2.m^2.s] (`robots.<name>.control_effort`)",
         "the energy-like effort of each wheel"],
        ["tracking error E1-E3 (Table 5)", "not defined", "integral of |e_x|, |e_y| [m.s] and |e_phi| [rad.s], "
                                                          "e = pose - reference (`robots.<name>.tracking_iae`)",
         "IAE per component, as Table 5 lists x, y, theta"],
        ["Table 5 layout", "garbled header (\"Robot 1, Robot 3, Robot 3\", \"MPC\" three times)",
         "one row per controller and robot, with and without the formation term",
         "the paper's text says it compares the control effort U1, U2 and the tracking error E1-E3 per robot"],
        ["\"NMPC tracks better\" (claim c)", "no measure given", "sum over robots of E1 + E2 + E3, formation term on",
         "Table 5's errors, one number per controller"],
        ["limit check (claim b)", "\"bounded\"", f"peak <= limit x (1 + {LIMIT_RTOL:g}); wheel speeds checked only "
                                                 "in runs with the constraint on", "a clipped torque equals the limit "
                                                                                   "up to rounding"],
        ["collision check (claim e)", "\"avoiding obstacles\"", "no robot body (disc of body_radius round its "
         "centre of mass) touches an obstacle or another robot, at the samples or on the straight chords between "
         "them (`collision_free`)", "a robot passes between two samples too"],
        ["robot of Figs. 8, 12", "robot 1", "the scenario's first robot", ""],
        ["controller of Figs. 13, 14", "NMPC", f"{free} (`controller.wheel_speed_constraint` true / false)",
         "the paper's choice" if free == "NMPC" else "the paper uses NMPC"],
        ["stop time", "not stated", "the same for every run of the study", "comparable integrals"],
    ])
    choices = choices_tables()
    if not choices:
        doc.p("The project's choices (docs/choices.md) were not found when this report was written.")
        return
    shutil.copyfile(CHOICES_FILE, out_dir / CHOICES_COPY)
    doc.p(f"The project's choices, quoted from docs/choices.md (a copy: [{CHOICES_COPY}]({CHOICES_COPY})):")
    for section, header, rows in choices:
        if section:
            doc.h(3, section)
        doc.table(header, rows)


def _runs_section(doc: _Doc, records: Sequence[RunRecord], out_dir: Path) -> None:
    doc.h(2, "Runs")
    rows = []
    for r in records:
        m = r.metrics or {}
        link = _rel(r.folder, out_dir)
        files = " ".join(f"[{f}]({link}/{f})" for f in ("metrics.json", "trajectories.csv", "trajectory.png")
                         if (r.folder / f).exists())
        status = r.status if r.status != OK or m.get("completed") else "incomplete"
        rows.append([f"`{r.run.name}`", r.run.describe(), status, _g(r.wall_time_s, 3),
                     _g(m.get("final_time"), 4), {True: "yes", False: "no"}.get(m.get("goal_reached"), "n/a"),
                     _safe_cell(m), _g(m.get("formation_error_rms")), _g(m.get("max_abs_torque")),
                     _g(m.get("max_abs_wheel_speed")), _g(m.get("min_obstacle_clearance"), 3),
                     _g(m.get("min_robot_gap"), 3), str(m.get("solver_failures", "n/a")),
                     _g((m.get("controller_step_ms") or {}).get("median"), 3), files or "-"])
    doc.table(["run", "what", "status", "wall [s]", "simulated [s]", "goal reached", "safe", "formation RMS [m]",
               "max |torque| [N.m]", "max |wheel speed| [rad/s]", "min clearance [m]", "min robot gap [m]",
               "solver failures", "controller step median [ms]", "files"], rows)
    failed = [r for r in records if not r.usable]
    if failed:
        doc.p("**Failed runs** (the others went on):")
        doc.bullets([f"`{r.run.name}`: {shorten(r.error or r.why_not(), 400)}" for r in failed])


def _safe_cell(m: dict) -> str:
    """``yes``, or ``NO: robot2 hit obstacles[1] at t = 4.35 s; ...``, or ``n/a`` without metrics."""

    if "safe" not in m:
        return "n/a"
    return "yes" if m["safe"] else "**NO**: " + ("; ".join(safety_problems(m)) or "nothing recorded")


def _trace(rec: RunRecord | None, label: str, style: dict, tables: dict):
    from .figures import Trace  # matplotlib (~0.4 s to import): only when drawing

    if rec is None:
        return Trace(label, None, style, "not run", "not in the study")
    table = tables.get(rec.run.name)
    if rec.usable:
        return Trace(label, table, style)
    return Trace(label, table, style, "failed" if rec.status != RUNNING else "unfinished",
                 shorten(rec.error or rec.why_not(), 70))


def _load_tables(records: Sequence[RunRecord]) -> dict:
    tables = {}
    for r in records:
        csv = r.folder / "trajectories.csv"
        try:
            tables[r.run.name] = RunTable.from_csv(csv) if csv.exists() else None
        except (OSError, ValueError):
            tables[r.run.name] = None
    return tables


def make_figures(records: Sequence[RunRecord], scenario: Scenario, fig_dir: str | PathLike) -> dict[str, str | Path]:
    """Draw every figure of :data:`FIGURES` that the runs allow.

    Returns
    -------
    dict
        Figure stem -> written path, or -> the reason it was not drawn (str).
    """
    from . import figures as rf  # matplotlib (~0.4 s to import): only when drawing

    fig_dir = Path(fig_dir)
    for stem in FIGURES:  # no figure of an earlier study is left to look current
        (fig_dir / f"{stem}.png").unlink(missing_ok=True)
    tables = _load_tables(records)
    kinds = [k for k in STUDY_KINDS if any(r.run.kind == k and r.run.role == ROLE_NOMINAL for r in records)]
    out: dict[str, str | Path] = {}
    if not kinds:
        return {stem: "no nominal run in the study" for stem in FIGURES}
    traces = {fc: [_trace(_find(records, ROLE_NOMINAL, k, fc), KIND_LABELS.get(k, k), rf.kind_style(k), tables)
                   for k in kinds] for fc in (False, True)}
    case = {False: "(a) without formation term", True: "(b) with formation term"}
    no_data = "not drawn: no run of this figure recorded any data (see Runs)"

    def draw(stem, fc, plot, *args, **kwargs):
        drawn = any(tr.has_data for tr in traces[fc])
        out[stem] = plot(*args, fig_dir / f"{stem}.png", **kwargs) if drawn else no_data

    def args(fc):
        return traces[fc], scenario

    draw("fig05_paths_without_formation", False, rf.plot_paths, *args(False),
         title=f"Virtual centre, robots' paths and obstacles, {case[False]}")
    draw("fig06_formation_error_without_formation", False, rf.plot_formation_errors, *args(False),
         title=f"Formation error between the robots, {case[False]}")
    draw("fig07_tracking_error_without_formation", False, rf.plot_tracking_errors, *args(False),
         title=f"Tracking errors, {case[False]}")
    draw("fig08_torques_robot1_without_formation", False, rf.plot_torques, *args(False), title=case[False])
    draw("fig09_paths_with_formation", True, rf.plot_path_differences, traces[True], traces[False], scenario,
         title=f"Robots' paths {case[True]}, and how far the term moves each robot")
    draw("fig10_tracking_error_with_formation", True, rf.plot_tracking_errors, *args(True),
         title=f"Tracking errors, {case[True]}")
    draw("fig11_formation_error_with_formation", True, rf.plot_formation_errors, *args(True),
         title=f"Formation error between the robots, {case[True]} (faded: {case[False][4:]})",
         compare=traces[False], compare_label=" without the term")
    draw("fig12_torques_robot1_with_formation", True, rf.plot_torques, *args(True), title=case[True])
    free = next((r for r in records if r.run.role == ROLE_NO_WHEEL_CONSTRAINT), None)
    speeds, tracking = "fig13_wheel_speeds_constraint", "fig14_wheel_speeds_actual_vs_desired"
    if free is None:
        out[speeds] = out[tracking] = (f"not drawn: the study has no run without the wheel-speed constraint "
                                       f"(`{CONSTRAINT_KIND}_no_wheel_constraint`, needs the {CONSTRAINT_KIND} "
                                       f"controller)")
    else:
        label = KIND_LABELS.get(free.run.kind, free.run.kind)
        style = {"color": "C0"}
        on = _trace(_find(records, ROLE_NOMINAL, free.run.kind, True), f"{label} with wheel-speed constraint", style,
                    tables)
        off = _trace(free, f"{label} without wheel-speed constraint", style, tables)
        if not (on.has_data or off.has_data):
            out[speeds] = out[tracking] = no_data
        else:
            out[speeds] = rf.plot_wheel_speeds(on, off, scenario, fig_dir / f"{speeds}.png",
                                               f"Wheel speeds, {label}, formation term on")
            out[tracking] = rf.plot_wheel_speed_tracking(on, off, scenario, fig_dir / f"{tracking}.png",
                                                         f"Actual and desired wheel speeds, {label}, formation term on")
    out["fig_noise_wheel_speeds"] = _noise_wheel_speeds(records, scenario, tables, fig_dir, rf)
    out["comparison"] = rf.plot_comparison(_comparison_groups(records, kinds), fig_dir / "comparison.png",
                                           "Controllers compared (disturbance on, completed runs only)")
    return out


def _noise_wheel_speeds(records, scenario: Scenario, tables: dict, fig_dir: Path, rf) -> str | Path:
    """The noise study's wheel-speed figure: a column per noise run (raw, then with the estimator, per
    kind); the time axis ends 1 s after the last sample within 1 rad/s of the limit (at least 5 s)."""
    stem = "fig_noise_wheel_speeds"
    runs = [r for k in STUDY_KINDS for role in (ROLE_NOISE, ROLE_NOISE_ESTIMATED)
            if (r := _find(records, role, k)) is not None]
    if not runs:
        return "not drawn: the study has no noise run"
    columns = [_trace(r, f"{KIND_LABELS.get(r.run.kind, r.run.kind)}, "
                         + ("estimator" if r.run.role == ROLE_NOISE_ESTIMATED else "raw measurements"),
                      rf.kind_style(r.run.kind), tables) for r in runs]
    if not any(c.has_data for c in columns):
        return "not drawn: no noise run recorded any data (see Runs)"
    near = [c.table.time[np.any([np.abs(c.table.column(f"{rs.name}.{w}")) > scenario.robot.max_wheel_speed - 1.0
                                 for rs in scenario.robots for w in ("wR", "wL")], axis=0)]
            for c in columns if c.has_data]
    last = max((float(t[-1]) for t in near if len(t)), default=4.0)
    margin = next((r.run.apply(scenario).controller.margin_sigmas for r in runs if r.run.role == ROLE_NOISE_ESTIMATED),
                  scenario.controller.margin_sigmas)
    return rf.plot_estimated_wheel_speeds(columns, scenario, fig_dir / f"{stem}.png",
                                          "Wheel speeds under measurement noise, formation term on", margin,
                                          until=max(5.0, last + 1.0))


def _comparison_groups(records: Sequence[RunRecord], kinds: Sequence[str]) -> dict:
    """Controller label -> {variant -> metrics, or None for a run that failed}; a variant the study
    did not run for that controller is left out."""
    def metrics(rec):
        return rec.metrics if rec.usable else None

    groups = {}
    for k in kinds:
        variants = {"without formation term": _find(records, ROLE_NOMINAL, k, False),
                    "with formation term": _find(records, ROLE_NOMINAL, k, True),
                    "with formation term and noise": _find(records, ROLE_NOISE, k),
                    "with formation term, noise and estimator": _find(records, ROLE_NOISE_ESTIMATED, k)}
        groups[KIND_LABELS.get(k, k)] = {v: metrics(rec) for v, rec in variants.items() if rec is not None}
    return groups


#: two controllers whose formation errors differ everywhere by less than this share of their largest
#: formation error are said to coincide (their lines lie on top of each other at the figures' scale)
COINCIDE_SHARE = 0.02


def _coinciding_text(records: Sequence[RunRecord], scenario: Scenario) -> str:
    """A sentence naming the controllers whose lines lie on top of each other (formation term on), with the
    largest difference of their formation errors over pairs and time, or ``""``."""
    names = [r.name for r in scenario.robots]
    errors = {}
    for kind in STUDY_KINDS:
        rec = _find(records, ROLE_NOMINAL, kind, True)
        if rec is None or not rec.usable or len(names) < 2:
            continue
        try:
            table = RunTable.from_csv(rec.folder / "trajectories.csv")
            pose = np.stack([np.stack([table.column(f"{n}.{c}") for c in ("x", "y")], -1) for n in names], 1)
            ref = np.stack([np.stack([table.column(f"planner.r{i}_ref_{c}[1]") for c in ("x", "y")], -1)
                            for i in range(1, len(names) + 1)], 1)
        except (OSError, ValueError, KeyError):
            continue
        errors[kind] = np.stack(list(pair_position_errors(pose, ref).values()), -1)
    close = []
    kinds = list(errors)
    for i, a in enumerate(kinds):
        for b in kinds[i + 1:]:
            steps = min(len(errors[a]), len(errors[b]))
            gap = float(np.max(np.abs(errors[a][:steps] - errors[b][:steps])))
            peak = float(max(np.max(errors[a]), np.max(errors[b])))
            if gap < COINCIDE_SHARE * peak:
                close.append(f"{KIND_LABELS.get(a, a)} and {KIND_LABELS.get(b, b)} (at most {gap * 1000:.1f} mm apart, "
                             f"{100 * gap / peak:.1f} % of the largest error {peak:.3g} m)")
    if not close:
        return ""
    return (" Nearly coinciding, formation term on (largest difference of the formation errors over pairs and "
            "time): " + "; ".join(close) + ": their lines lie on top of each other, their markers show both.")


#: the controller whose run with the formation term the report animates (the first kind of the study without it)
ANIMATED_KIND = "nmpc"


def _animation_section(doc: _Doc, records: Sequence[RunRecord], out_dir: Path) -> None:
    """The animation of one run with the formation term (``figures/run.gif``)."""
    from ...results.animation import AnimationInputError, animate_run  # matplotlib: only when drawing

    runs = [r for r in records if r.run.role == ROLE_NOMINAL and r.run.formation_cost and r.usable]
    run = next((r for r in runs if r.run.kind == ANIMATED_KIND), runs[0] if runs else None)
    doc.h(2, "The formation moving")
    if run is None:
        doc.p("No completed run with the formation term to animate.")
        return
    try:
        gif = animate_run(run.folder, out_dir / "figures" / ANIMATION_FILE)
    except AnimationInputError as exc:
        doc.p(f"Not animated: {exc}")
        return
    doc.image(_rel(gif, out_dir), f"**Animation** of `{run.run.name}` ({run.run.describe()}): bodies (discs of "
              "body_radius with a heading tick), the paths so far, each robot's slot (cross) and the virtual "
              "centre's path, 5 simulated seconds per second. `formation animate RUN_DIR` draws any run.")


#: the figure of the avoidance runs (not a paper figure: issue 17's study)
AVOIDANCE_FIGURE = "avoidance_paths"


def _avoidance_run(records: Sequence[RunRecord], kind: str, on: bool) -> RunRecord | None:
    """The avoidance run of ``kind`` with ``[controller] avoidance`` = ``on``, or None."""
    for r in records:
        if r.run.role == ROLE_AVOIDANCE and r.run.kind == kind and (
                any(tuple(o[:2]) == ("controller", "avoidance") and o[2] is on for o in r.run.overrides)):
            return r
    return None


def _avoidance_row(kind: str, on: bool, rec: RunRecord | None) -> list[str]:
    head = [KIND_LABELS.get(kind, kind), "on" if on else "off"]
    if rec is None or not rec.usable:
        why = "not run" if rec is None else ("failed" if rec.status != RUNNING else "unfinished")
        return head + [why] + ["n/a"] * 5
    m = rec.metrics
    hit = m.get("first_collision")
    first = "none" if not hit else f"{hit['robot']} with {hit['with']} at {hit['time']:.2f} s"
    goal = m.get("time_to_goal")
    return head + [_g(m.get("min_obstacle_clearance"), 3), _g(m.get("min_robot_gap"), 3), first,
                   {True: "yes", False: "no"}.get(m.get("goal_reached"), "n/a") + (f" ({goal:.1f} s)" if goal else ""),
                   _g(m.get("formation_error_rms"))]


def _avoidance_section(doc: _Doc, records: Sequence[RunRecord], scenario: Scenario, out_dir: Path) -> None:
    """Issue 17's comparison: the robot started across an obstacle, every controller with its own collision
    avoidance on and off (a table from the runs' metrics and a figure of their paths)."""
    from . import figures as rf  # matplotlib (~0.4 s to import): only when drawing

    kinds = [k for k in STUDY_KINDS if any(r.run.role == ROLE_AVOIDANCE and r.run.kind == k for r in records)]
    doc.h(2, "Collision avoidance in the controllers")
    if not kinds:
        doc.p("The study has no avoidance run (`<kind>_across_avoidance`, `<kind>_across_no_avoidance`).")
        return
    doc.p(f"{ACROSS_ROBOT} starts at (x, y, phi) = {_vec(ACROSS_POSE)} (m, m, rad): across an obstacle from its "
          "slot, so the reference drives it through the obstacle. Each controller runs it with `[controller] "
          "avoidance = true` (the predicted body kept clear of every obstacle and neighbour: linearised clearance "
          "rows with a slack in the MPCs, a control barrier in FL; docs/choices.md) and `false` (the tracking "
          "controller alone). Clearance: the smallest distance between a robot's body and an obstacle's edge "
          "(negative: inside); robot gap: between two bodies.")
    doc.table(["controller", "avoidance", "min clearance [m]", "min robot gap [m]", "first contact", "goal reached",
               "formation RMS [m]"],
              [_avoidance_row(k, on, _avoidance_run(records, k, on)) for k in kinds for on in (True, False)])
    tables = _load_tables([r for r in records if r.run.role == ROLE_AVOIDANCE])
    traces = [_trace(_avoidance_run(records, k, on), f"{KIND_LABELS.get(k, k)}, avoidance {'on' if on else 'off'}",
                     rf.kind_style(k), tables) for k in kinds for on in (True, False)]
    path = out_dir / "figures" / f"{AVOIDANCE_FIGURE}.png"
    path.unlink(missing_ok=True)
    if not any(t.has_data for t in traces):
        doc.p("Not drawn: no avoidance run recorded any data (see Runs).")
        return
    picture = rf.plot_paths(traces, scenario, path, f"{ACROSS_ROBOT} started across an obstacle from its slot: "
                                                     "avoidance on (left) and off (right)")
    doc.image(_rel(picture, out_dir), f"**Avoidance on and off** (`{picture.name}`): the robots' paths (solid) and "
              "references (dotted), a row per controller.")


def _windows_text(scenario: Scenario, stop_time: float) -> str:
    """The zoom windows of the time figures, in words, from the scenario."""
    from .figures import time_windows  # matplotlib (~0.4 s to import): only when drawing

    end = stop_time if math.isfinite(stop_time) else (scenario.simulation.stop_time or 1.0)
    zooms = ", ".join(f"{w.label} ({w.start:g}-{w.stop:g} s)" for w in time_windows(scenario, end))
    return (f"The time figures show the whole run and zoom panels on {zooms}: the start-up runs to the first "
            "disturbance, the disturbance's zoom from half its duration before it to 2.5 durations after its end.")


def _claims_rows(claims: Sequence[Claim]):
    return [[c.id, c.claim, f"**{c.verdict}**", c.evidence, c.paper] for c in claims]


def build_report(out_dir: str | PathLike, scenario: Scenario, *, stop_time: float | None = None,
                 timing: dict | None = None) -> dict:
    """Figures, claims and report.md / report.html from the run folders of ``out_dir``.

    Parameters
    ----------
    out_dir : str or path-like
        Report directory with ``runs/`` (and ``study.json``).
    scenario : Scenario
        The base scenario of the study (obstacles, robots, limits, disturbances).
    stop_time : float, optional
        Simulated time of the runs [s] (for the summary; default from ``study.json``).
    timing : dict, optional
        ``runs_wall_s``, ``workers``: shown in the report.

    Returns
    -------
    dict
        ``markdown``, ``html``, ``claims_json`` (paths), ``claims`` (list of Claim),
        ``records`` (list of RunRecord), ``figures`` (stem -> path or reason).
    """
    out_dir = Path(out_dir)
    study = _read_json(out_dir / "study.json") or {}
    stop_time = stop_time if stop_time is not None else study.get("stop_time", float("nan"))
    timing = timing or study.get("timing") or {}
    records = load_runs(out_dir)
    claims = claims_from_records(records)
    figures = make_figures(records, scenario, out_dir / "figures")
    names = [r.name for r in scenario.robots]

    doc = _Doc()
    doc.h(1, "Formation control of differential-drive robots: the paper's simulation results, reproduced")
    usable = sum(r.usable for r in records)
    stamp = datetime.now(timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    wall = timing.get("runs_wall_s")
    doc.p(f"Sabawi et al., \"Constraints and Model Predictive control of wheeled mobile robot in the presence of "
          f"obstacles\": simulation results (Figs. 5-14, Table 5) as a co-simulation of FMUs. {len(records)} runs, "
          f"{usable} completed, {len(records) - usable} failed"
          + (f"; the runs took {wall:.1f} s wall time on {timing.get('workers')} worker processes" if wall else "")
          + f". Written {stamp}. Every number below is read from the runs' `metrics.json` files.")

    doc.h(2, "Claims of the paper")
    doc.p("Each verdict is computed from the metrics of the runs (`claims_from_runs` in `orchestrator/report.py`); "
          "a claim that does not reproduce is a finding, not an error.")
    doc.table(["claim", "what is tested", "verdict", "numbers", "paper"], _claims_rows(claims))

    doc.h(2, "Table 5 analogue: control effort and tracking error")
    doc.p("U1, U2: control effort of the right and left wheel, integral of tau^2 dt (`robots.<name>.control_effort`); "
          "E1, E2, E3: integral of |e_x|, |e_y|, |e_phi| dt (`robots.<name>.tracking_iae`); whole run, disturbance on.")
    for fc, what in ((True, "With the formation term (the paper's case b)"),
                     (False, "Without the formation term (case a)")):
        doc.h(3, what)
        doc.table(TABLE5_HEADER, table5_rows(records, names, fc))

    noise = noise_rows(records, names)
    if noise:
        doc.h(2, "The noise study: raw measurements against the state estimator")
        doc.p("NMPC and FL under the same measurement noise, formation term on, disturbance on: once acting on the "
              "raw measurements, once on the estimate of an extended Kalman filter per robot (`[estimator] kind = "
              "\"ekf\"`, told the noise), whose standard deviations tighten the wheel-speed limit by "
              "`controller.margin_sigmas` of them. The true wheel speeds are the robots' (`<robot>.wR`, `.wL`), not "
              "what the controllers see. Tracking IAE: sum over robots of E1 + E2 + E3, whole run.")
        doc.table(NOISE_HEADER, noise)

    doc.h(2, "The system")
    diagram = scenario_diagram(scenario)
    picture = draw_diagram(diagram, out_dir / "figures" / DIAGRAM_FILE,
                           title=f"Scenario {scenario_label(scenario)}, controller {scenario.controller.kind}")
    doc.image(_rel(picture, out_dir), f"**The block diagram** (`{picture.name}`; the paper's Simulink figure): every "
              f"FMU instance of a run as a block, every connection group as an arrow, drawn from the connection list "
              f"the master steps ({len(diagram.blocks)} blocks; "
              + ", ".join(f"{g}: {n}" for g, n in diagram.groups().items())
              + " scalar connections). `formation system --diagram FILE.svg` draws it for any scenario.")

    _animation_section(doc, records, out_dir)

    doc.h(2, "Figures")
    doc.p(_windows_text(scenario, stop_time) + " Shaded: the disturbance intervals of the scenario's "
          "`[[disturbances]]`. Each controller keeps its colour, line style and marker in every figure."
          + _coinciding_text(records, scenario))
    for stem, (paper_fig, paper_shows, ours) in FIGURES.items():
        result = figures.get(stem, "not drawn")
        caption = f"**{paper_fig} analogue** (`{stem}.png`). The paper's figure shows {paper_shows}. Ours: {ours}."
        if isinstance(result, Path):
            doc.image(_rel(result, out_dir), caption)
        else:
            doc.p(f"{caption} {result}")

    _avoidance_section(doc, records, scenario, out_dir)
    _runs_section(doc, records, out_dir)
    _scenario_section(doc, scenario, stop_time)
    _study_choices(doc, out_dir, records)

    md = out_dir / "report.md"
    md.write_text(doc.markdown(), encoding="utf-8")
    page = out_dir / "report.html"
    page.write_text(doc.html("Formation control: simulation results reproduced"), encoding="utf-8")
    claims_json = out_dir / "claims.json"
    claims_json.write_text(json.dumps([asdict(c) for c in claims], indent=2) + "\n", encoding="utf-8")
    return {"markdown": md, "html": page, "claims_json": claims_json, "claims": claims, "records": records,
            "figures": figures}


# =========================================================================== everything
@dataclass
class ReportResult:
    """What :func:`make_report` did."""

    out_dir: Path
    records: list[RunRecord]
    claims: list[Claim]
    figures: dict
    markdown: Path
    html: Path
    wall_time_s: float
    summary: list[str]

    @property
    def failed(self) -> list[RunRecord]:
        return [r for r in self.records if not r.usable]


def run_study(scenario: Scenario, runs: Sequence[StudyRun], out_dir: str | PathLike, *, fmus: dict,
              stop_time: float, workers: int | None = None, progress: bool = True) -> dict[str, dict]:
    """Run every study entry in parallel worker processes into ``out_dir/runs/<name>/``.

    Parameters
    ----------
    scenario : Scenario
        The base scenario; each run applies its settings to it (a run whose settings are
        invalid fails alone, without being run).
    runs : sequence of StudyRun
    out_dir : str or path-like
    fmus : dict
        FMU model name -> path of the built FMU (built once by the caller).
    stop_time : float
        Simulated time of every run [s].
    workers : int, optional
        Worker processes (default ``os.cpu_count()``), at most one per run.
    progress : bool
        A tqdm bar over finished runs, and one line per finished run.

    Returns
    -------
    dict
        Run name -> the executor's result (``status``, ``error``, ``task_wall_s``, ...).  A run
        whose worker process died is retried once alone in a fresh process
        (:func:`orchestrator.studies.executor.run_local`).
    """
    runs_dir = Path(out_dir) / "runs"
    results: dict[str, dict] = {}
    jobs = []
    bar = progress_bar(len(runs), unit="run", desc="study", disable=not progress)

    def done(job: Job, result: dict) -> None:
        results[job.key] = result
        if progress:
            wall = result.get("task_wall_s")
            what = "done" if result["status"] == OK else f"FAILED: {shorten(result.get('error'), 120)}"
            bar.write(f"  {job.key}: {what}" + (f" ({wall:.1f} s)" if wall else ""))
        bar.update()

    try:
        for run in runs:
            folder = fresh_folder(runs_dir / run.name)  # no stale files of an earlier attempt
            info = {"run": run.to_dict(), "description": run.describe(), **_scenario_facts(scenario)}
            try:
                jobs.append(Job(run.name, folder, run.apply(scenario), info, stop_time))
            except ValueError as exc:  # invalid settings of this run: it fails, the others go on
                job = Job(run.name, folder, scenario, info, stop_time)
                done(job, record_failure(job, f"{type(exc).__name__}: {exc}"))
        run_local(jobs, fmus, workers=workers, done=done)
    except signals.Interrupted as exc:
        raise signals.Interrupted(exc.signum, f"after {len(results)} of {len(runs)} runs (their folders are in "
                                              f"{runs_dir}/; no report written)") from None
    finally:
        bar.close()
    return results


def _scenario_facts(s: Scenario) -> dict:
    """What run.json records of a run's scenario beside its metrics (its robots and disturbances; the whole
    scenario is in the run folder's scenario.toml)."""
    return {"robots": [r.name for r in s.robots],
            "disturbances": [{"robot": d.robot, "start": d.start, "stop": d.stop, "torque": list(d.torque)}
                             for d in s.disturbances]}


def make_report(scenario: Scenario, out_dir: str | PathLike, *, fmus: dict,
                controllers: Iterable[str] = STUDY_KINDS, study: Sequence[StudyRun] | None = None,
                workers: int | None = None, stop_time: float | None = None, progress: bool = True) -> ReportResult:
    """Run the study in parallel and write the runs, figures, claims and report into ``out_dir``.

    Parameters
    ----------
    scenario : Scenario
        Base scenario (the paper's by default on the command line).
    out_dir : str or path-like
    fmus : dict
        FMU model name -> built FMU path (:func:`fmus.build.build_fmus`).
    controllers : iterable of str
        Kinds for :func:`default_study` (ignored when ``study`` is given).
    study : sequence of StudyRun, optional
        The runs; default ``default_study(controllers)``.
    workers : int, optional
        Worker processes (default ``os.cpu_count()``).
    stop_time : float, optional
        Simulated time of every run [s], on the step grid; default
        :func:`orchestrator.planning.stop_time_for` (the scenario's, else arrival + settle time).
    progress : bool
        Progress bar and a line per finished run.

    Returns
    -------
    ReportResult
    """
    start = time.perf_counter()
    out_dir = Path(out_dir)
    runs = list(study) if study is not None else default_study(controllers)
    duplicates = sorted({r.name for r in runs if sum(q.name == r.name for q in runs) > 1})
    if duplicates:
        raise ValueError(f"study run names must be unique: {duplicates}")
    stop = stop_time if stop_time is not None else stop_time_for(scenario)
    with FolderLock(out_dir, f"--out {out_dir}", "formation report"):  # one report at a time in a folder
        clear_outputs(out_dir)
        return _make_report(scenario, out_dir, runs, fmus=fmus, stop=stop, workers=workers, progress=progress,
                            start=start)


#: the files a report writes at the top of its folder (removed when a report starts there)
REPORT_FILES = ("study.json", "claims.json", "report.md", "report.html", CHOICES_COPY)


def clear_outputs(out_dir: Path) -> None:
    """Remove what an earlier report left in ``out_dir``: :data:`REPORT_FILES`, the figures of
    :data:`FIGURES`, the diagram and the animation, and the run folders (those holding a
    ``run.json``) in ``runs/``; whatever else the folder holds is left alone."""
    what = f"--out {out_dir}"
    clear(out_dir, REPORT_FILES, what)
    clear(out_dir / "figures", [f"{stem}.png" for stem in FIGURES] + [DIAGRAM_FILE, ANIMATION_FILE], what)
    for run_json in sorted((out_dir / "runs").glob("*/run.json")):
        remove_folder(run_json.parent)  # once a worker of a killed report has let go of it


def _make_report(scenario: Scenario, out_dir: Path, runs: list, *, fmus: dict, stop: float, workers: int | None,
                 progress: bool, start: float) -> ReportResult:
    """:func:`make_report` in its locked, cleared folder."""
    n_workers = max(1, min(workers or os.cpu_count() or 1, max(1, len(runs))))
    study_info = {"scenario": scenario.source, "scenario_label": scenario_label(scenario), "stop_time": stop,
                  "runs": [r.to_dict() for r in runs], "workers": n_workers,
                  "started": datetime.now(timezone.utc).isoformat(timespec="seconds")}
    (out_dir / "study.json").write_text(json.dumps(study_info, indent=2) + "\n", encoding="utf-8")
    run_study(scenario, runs, out_dir, fmus=fmus, stop_time=stop, workers=n_workers, progress=progress)
    runs_wall = time.perf_counter() - start
    study_info["timing"] = {"runs_wall_s": runs_wall, "workers": n_workers}
    (out_dir / "study.json").write_text(json.dumps(study_info, indent=2) + "\n", encoding="utf-8")
    built = build_report(out_dir, scenario, stop_time=stop, timing=study_info["timing"])
    wall = time.perf_counter() - start
    records = built["records"]
    summary = [f"study: {len(records)} runs of {stop:g} s simulated, {sum(r.usable for r in records)} completed, "
               f"runs took {runs_wall:.1f} s on {n_workers} workers"]
    summary += [f"  FAILED {r.run.name}: {shorten(r.error or r.why_not(), 160)}" for r in records if not r.usable]
    summary += [f"claim {c.id}: {c.verdict}" for c in built["claims"]]
    summary.append(f"report: {built['markdown']} and {built['html']}")
    return ReportResult(out_dir, records, built["claims"], built["figures"], built["markdown"], built["html"],
                        wall, summary)
