"""The runs of the paper's study (:class:`StudyRun`, :func:`default_study`) and what their
folders say about them (:class:`RunRecord`, :func:`load_runs`).

A study run's folder is written by the executor (:mod:`orchestrator.studies.executor`):
``run.json`` says what the run was (``run``, ``description``, the robots and disturbances the
claims need) and how it ended (``status``: :data:`~orchestrator.studies.run_folder.OK`,
``failed`` or ``running``), ``metrics.json`` holds its numbers.
"""
from __future__ import annotations

import json
import re
from dataclasses import asdict, dataclass, field, replace
from os import PathLike
from pathlib import Path
from typing import Iterable, Sequence

from controllers import estimation, registry

from ...errors import shorten
from ...scenario import NoiseConfig, Scenario
from ..run_folder import FAILED, OK, read_run_json

#: the controller kinds of the study, in the order of every table and figure (controllers.registry)
STUDY_KINDS: tuple[str, ...] = registry.kind_names()
#: short names in tables and legends
KIND_LABELS = {k.name: k.label for k in registry.kinds()}
#: measurement noise of the noise runs (the paper gives none): about 1 cm and 0.6 degree on the pose,
#: 1 % of the wheel-speed limit on the wheel speeds; one fixed seed, so FL and NMPC see the same noise
STUDY_NOISE = NoiseConfig(position_std=0.01, heading_std=0.01, wheel_speed_std=0.1, seed=1)
#: controller of the wheel-speed-constraint study (the paper's Figs. 13, 14 use NMPC)
CONSTRAINT_KIND = "nmpc"
#: controllers compared under measurement noise (the paper: NMPC against feedback linearisation)
NOISE_KINDS = ("nmpc", "fl")
#: the state estimator of the noise runs that have one (controllers.estimation)
STUDY_ESTIMATOR = "ekf"
#: what a run stands for in the study
ROLE_NOMINAL = "nominal"  # the scenario as given (disturbance on), formation term on or off
ROLE_NOISE = "noise"  # formation term on, with STUDY_NOISE, the controller on the raw measurements
ROLE_NOISE_ESTIMATED = "noise_estimated"  # the same with the state estimator between robot and controller
ROLE_NO_WHEEL_CONSTRAINT = "no_wheel_constraint"  # formation term on, wheel-speed constraint off
ROLE_AVOIDANCE = "avoidance"  # a robot started across an obstacle from its slot, avoidance on or off
ROLE_EXTRA = "extra"  # anything else: reported, used by no claim
ROLES = (ROLE_NOMINAL, ROLE_NOISE, ROLE_NOISE_ESTIMATED, ROLE_NO_WHEEL_CONSTRAINT, ROLE_AVOIDANCE, ROLE_EXTRA)
#: the avoidance runs' start: the paper's robot3 put above Obs1 (centre (-1.25, 1.3) m, radius 1.5 m),
#: heading south, so that the straight way to its slot crosses the obstacle (issue 17: without the
#: controllers' avoidance it drives through it)
ACROSS_ROBOT = "robot3"
ACROSS_POSE = (-1.25, 3.2, -1.57)


# =========================================================================== the study
@dataclass(frozen=True)
class StudyRun:
    """One run of the study.

    Attributes
    ----------
    name : str
        Folder name under ``runs/`` (letters, digits, ``_``, ``-``), unique in a study.
    kind : str
        Controller kind (``fl``, ``mpc``, ``laguerre``, ``nmpc``).
    formation_cost : bool
        Formation term on or off.
    noise : NoiseConfig or None
        Measurement noise replacing the scenario's ``[noise]``; None keeps the scenario's.
    wheel_speed_constraint : bool
        ``controller.wheel_speed_constraint`` (the MPCs' |w| <= max_wheel_speed; FL ignores it).
    estimator : str
        ``estimator.kind`` (``"none"``: the scenario's estimator; ``"ekf"``: an extended Kalman
        filter per robot, told the run's measurement noise).
    role : str
        One of :data:`ROLES`: which claims may use the run.
    overrides : tuple of (table, field, value)
        Further replacements, e.g. ``(("controller", "horizon", 5),)``; a robot's key is
        ``("robots", "<name>.<field>", value)``.  Applied (and validated) in the worker.
    """

    name: str
    kind: str
    formation_cost: bool = True
    noise: NoiseConfig | None = None
    wheel_speed_constraint: bool = True
    estimator: str = estimation.NONE
    role: str = ROLE_NOMINAL
    overrides: tuple = ()

    def __post_init__(self) -> None:
        if not re.fullmatch(r"[A-Za-z0-9_-]+", str(self.name)):
            raise ValueError(f"study run name {self.name!r}: expected letters, digits, '_' or '-'")
        if self.role not in ROLES:
            raise ValueError(f"study run {self.name}: role {self.role!r} is not one of {ROLES}")
        if self.estimator not in estimation.KINDS:
            raise ValueError(f"study run {self.name}: estimator {self.estimator!r} is not one of {estimation.KINDS}")
        object.__setattr__(self, "overrides", tuple(tuple(o) for o in self.overrides))

    def apply(self, base: Scenario) -> Scenario:
        """The scenario of this run: ``base`` with the run's settings (validated again)."""
        s = base.with_overrides(controller_kind=self.kind, formation_cost=self.formation_cost)
        s = replace(s, controller=s.controller.with_values(wheel_speed_constraint=self.wheel_speed_constraint))
        if self.noise is not None:
            s = replace(s, noise=self.noise)
        if self.estimator != estimation.NONE:
            told = {f: getattr(s.noise, f) for f in ("position_std", "heading_std", "wheel_speed_std")
                    if getattr(s.noise, f) > 0}  # the filter assumes the sensors' noise where there is any
            s = replace(s, estimator=replace(s.estimator, kind=self.estimator, **told))
        for table, name, value in self.overrides:
            if table == "robots":
                s = replace(s, robots=_robot_changed(s, name, value))
                continue
            record = getattr(s, table)
            changed = record.with_values(**{name: value}) if table == "controller" else replace(record, **{name: value})
            s = replace(s, **{table: changed})
        return s

    def describe(self) -> str:
        """One line: controller, formation term, noise, constraint, overrides."""
        parts = [KIND_LABELS.get(self.kind, self.kind), f"formation term {'on' if self.formation_cost else 'off'}"]
        if self.noise is not None:
            n = self.noise
            parts.append(f"noise {n.position_std:g} m, {n.heading_std:g} rad, {n.wheel_speed_std:g} rad/s "
                         f"(seed {n.seed})")
        if self.estimator != estimation.NONE:
            parts.append(f"state estimator {self.estimator}")
        if not self.wheel_speed_constraint:
            parts.append("no wheel-speed constraint")
        parts += [f"{t}.{f} = {v!r}" for t, f, v in self.overrides]
        return ", ".join(parts)

    def to_dict(self) -> dict:
        d = asdict(self)
        d["noise"] = None if self.noise is None else asdict(self.noise)
        d["overrides"] = [list(o) for o in self.overrides]
        return d

    @classmethod
    def from_dict(cls, d: dict) -> StudyRun:
        d = dict(d)
        if d.get("noise") is not None:
            d["noise"] = NoiseConfig(**d["noise"])
        d["overrides"] = tuple(tuple(o) for o in d.get("overrides", ()))
        return cls(**d)


def _robot_changed(s: Scenario, key: str, value) -> tuple:
    """The robots of ``s`` with ``key`` (``"<name>.<field>"``) set to ``value``."""
    robot, _, name = key.partition(".")
    if robot not in {r.name for r in s.robots}:
        raise ValueError(f"robots.{key}: the scenario has no robot {robot!r}")
    return tuple(replace(r, **{name: value}) if r.name == robot else r for r in s.robots)


def avoidance_runs(kind: str) -> list[StudyRun]:
    """The robot started across an obstacle from its slot (:data:`ACROSS_POSE`), with the controllers'
    ``[controller] avoidance`` on and off: ``<kind>_across_avoidance``, ``<kind>_across_no_avoidance``."""
    start = ("robots", f"{ACROSS_ROBOT}.initial_pose", ACROSS_POSE)
    return [StudyRun(f"{kind}_across{'' if on else '_no'}_avoidance", kind, role=ROLE_AVOIDANCE,
                     overrides=(start, ("controller", "avoidance", on))) for on in (True, False)]


def default_study(controllers: Iterable[str] = STUDY_KINDS, *, noise: NoiseConfig = STUDY_NOISE,
                  constraint_kind: str = CONSTRAINT_KIND, noise_kinds: Sequence[str] = NOISE_KINDS) -> list[StudyRun]:
    """The runs of the paper's simulation results for the given controllers.

    Every run keeps the scenario's ``[[disturbances]]`` (the paper's disturbance on robot 1).

    Parameters
    ----------
    controllers : iterable of str
        Controller kinds to include; runs of other kinds are left out.
    noise : NoiseConfig
        Measurement noise of the noise runs.
    constraint_kind : str
        Controller run again without the wheel-speed constraint (Figs. 13, 14).
    noise_kinds : sequence of str
        Controllers run again under ``noise`` (the paper: NMPC and FL), on the raw
        measurements and with the state estimator :data:`STUDY_ESTIMATOR`.

    Returns
    -------
    list of StudyRun
        For every kind: ``<kind>_formation`` and ``<kind>_no_formation``; for the
        noise kinds ``<kind>_noise`` and ``<kind>_noise_ekf``; for the constraint kind
        ``<kind>_no_wheel_constraint``; for every kind the two :func:`avoidance_runs`.
    """
    kinds = [k for k in STUDY_KINDS if k in set(controllers)]
    runs: list[StudyRun] = []
    for kind in kinds:
        runs.append(StudyRun(f"{kind}_formation", kind, formation_cost=True))
        runs.append(StudyRun(f"{kind}_no_formation", kind, formation_cost=False))
    for kind in noise_kinds:
        if kind in kinds:
            runs.append(StudyRun(f"{kind}_noise", kind, noise=noise, role=ROLE_NOISE))
            runs.append(StudyRun(f"{kind}_noise_{STUDY_ESTIMATOR}", kind, noise=noise, estimator=STUDY_ESTIMATOR,
                                 role=ROLE_NOISE_ESTIMATED))
    if constraint_kind in kinds:
        runs.append(StudyRun(f"{constraint_kind}_no_wheel_constraint", constraint_kind,
                             wheel_speed_constraint=False, role=ROLE_NO_WHEEL_CONSTRAINT))
    for kind in kinds:
        runs += avoidance_runs(kind)
    return runs


# =========================================================================== records of runs
@dataclass
class RunRecord:
    """A run of the study as found in its folder.

    Attributes
    ----------
    run : StudyRun
    status : str
        ``ok``, ``failed`` or ``running`` (a run that never finished; orchestrator.studies.run_folder).
    error : str or None
    wall_time_s : float or None
    metrics : dict or None
        ``metrics.json`` (None when the run failed before writing it).
    folder : Path
    """

    run: StudyRun
    status: str
    error: str | None
    wall_time_s: float | None
    metrics: dict | None
    folder: Path
    info: dict = field(default_factory=dict)

    @property
    def usable(self) -> bool:
        """Completed, with metrics that say so: the claims use only these."""
        return self.status == OK and bool(self.metrics) and bool(self.metrics.get("completed"))

    def why_not(self) -> str:
        """Why the run cannot back a claim, for the evidence column."""
        if self.status == OK and self.metrics is None:
            return f"{self.run.name} has no metrics.json"
        if self.status == OK and not (self.metrics or {}).get("completed"):
            return f"{self.run.name} did not complete (metrics.json)"
        return f"{self.run.name} {self.status}: {shorten(self.error, 200)}"


def _runs_dir(root: Path) -> Path:
    return root / "runs" if (root / "runs").is_dir() else root


def _read_json(path: Path) -> dict | None:
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None


def load_runs(directory: str | PathLike) -> list[RunRecord]:
    """Read the runs of a study from its folders.

    Parameters
    ----------
    directory : str or path-like
        The report directory (with ``runs/`` and ``study.json``) or its ``runs/`` folder.
        With ``study.json`` the runs it lists are read, in its order; without it every
        sub-folder holding a ``run.json``, sorted by name.

    Returns
    -------
    list of RunRecord
    """
    root = Path(directory)
    runs_dir = _runs_dir(root)
    study = _read_json(root / "study.json")
    if study and study.get("runs"):
        names = [r["name"] for r in study["runs"]]
        folders = [runs_dir / n for n in names]
    else:
        folders = sorted(p.parent for p in runs_dir.glob("*/run.json"))
        names = [p.name for p in folders]
    records = []
    for name, folder in zip(names, folders):
        info = read_run_json(folder)
        if info is None:
            entry = next((r for r in (study or {}).get("runs", []) if r["name"] == name), None)
            if entry is None:
                continue
            info = {"run": entry, "status": FAILED, "error": f"no run.json in {folder}"}
        records.append(RunRecord(run=StudyRun.from_dict(info["run"]), status=info.get("status", FAILED),
                                 error=info.get("error"), wall_time_s=info.get("task_wall_s"),
                                 metrics=_read_json(folder / "metrics.json"), folder=folder, info=info))
    return records
