"""Moving-obstacle benchmark: random layouts with obstacles crossing the formation's path, in closed loop,
with the controllers' collision avoidance on and off.

``python -m orchestrator.bench.moving_bench [--seeds 1-100] [--controller nmpc] [--moving N] [--workers N]
[--out DIR] [--fmu-dir DIR] [--json FILE]``

Every seed's scenario is :func:`orchestrator.layouts.random_scenario` with moving obstacles (``--moving``:
a count, default 1 to 3 drawn per seed; 0.1-0.3 m/s, each crossing the static plan's path when the
formation gets there), run with the controller kind given (default ``nmpc``) through the one run pipeline
on the study executor's pool (automatic stop time: the online planner's arrival plus the settle time),
once with ``[controller] avoidance = true`` and once with ``false``; the Planner replans online in both
(:mod:`wmr.replan`).  Each run's record holds the verdicts of its ``metrics.json`` (:data:`SIMULATED`).

Printed for each variant: runs that ran to their stop time; goal reached; free of robot-obstacle contact
(``min_obstacle_clearance >= 0``: the body never touched any obstacle's actual, moving, position); free of
robot-robot contact (``min_robot_gap >= 0``); both (``collision_free``); the smallest clearance; the median
goal time; and the seeds that failed.  Nothing is asserted: this is a measurement (the aim, issue 17: with
NMPC and avoidance, collision-free in at least 98 of 100 and the goal reached in at least 95).

The ``avoidance`` key belongs to the collision-aware controllers; where this build's ``[controller]`` table
has no such key (:func:`avoidance_available`), the controllers have no avoidance of their own: only the
``off`` variant is run, with the key left out, and the summary says so.
"""
from __future__ import annotations

import copy
import statistics
import sys
from pathlib import Path

from controllers.registry import ControllerConfig, kind_names

from ..cosim.build import DEFAULT_FMU_DIR, build
from ..errors import EXIT_BAD_INPUT, OneLineParser, UsageError
from ..layouts import MOVING_COUNT, MOVING_SPEED, random_scenario
from ..outputs import check_dir, check_file
from ..scenario import ScenarioError, scenario_from_dict
from ..studies.executor import Job, run_local
from ..studies.run_folder import OK
from .route_bench import _seeds, report

#: the ``[controller]`` key that switches the controllers' own collision avoidance
AVOIDANCE_KEY = "avoidance"
#: the variants run for every seed: (name, value of the avoidance key)
VARIANTS = (("avoidance on", True), ("avoidance off", False))
#: what each run's record copies from its metrics.json
SIMULATED = ("goal_reached", "time_to_goal", "collision_free", "first_collision", "min_obstacle_clearance",
             "min_robot_gap", "safe")
#: how many failing seeds a summary names
WORST = 10


def avoidance_available() -> bool:
    """Whether the ``[controller]`` table has the :data:`AVOIDANCE_KEY` key in this build."""
    return AVOIDANCE_KEY in {f.name for f in ControllerConfig.table_fields()}


def scenario_document(seed: int, controller: str, moving: int | None, avoidance: bool | None) -> dict:
    """The random scenario of ``seed`` with ``moving`` moving obstacles (None: 1 to 3, drawn), the controller
    kind, and ``[controller] avoidance`` set to ``avoidance`` (None: left out)."""
    doc = copy.deepcopy(random_scenario(seed, moving=moving))
    doc["controller"]["kind"] = controller
    if avoidance is not None:
        doc["controller"][AVOIDANCE_KEY] = avoidance
    return doc


def variants() -> tuple[tuple[str, bool | None], ...]:
    """:data:`VARIANTS` where the key exists, else only the controllers as they are (key left out)."""
    return VARIANTS if avoidance_available() else (("avoidance off", None),)


def jobs_for(seeds, controller: str, moving: int | None, out_dir: Path) -> tuple[list[Job], list[dict]]:
    """One job per seed and variant (``out_dir/<variant>/seed_<seed>``), and the records of the seeds whose
    scenario could not be made (``run_status`` ``bad scenario``)."""
    jobs, bad = [], []
    for name, value in variants():
        for seed in seeds:
            info = {"seed": seed, "variant": name}
            try:
                s = scenario_from_dict(scenario_document(seed, controller, moving, value), f"random layout, seed {seed}")
            except (ScenarioError, ValueError) as exc:
                bad.append({**info, "run_status": "bad scenario", "run_error": str(exc)})
                continue
            info["moving"] = len(s.moving_obstacles())
            jobs.append(Job(f"{name.replace(' ', '_')}_seed_{seed}", Path(out_dir) / name.replace(" ", "_") /
                            f"seed_{seed}", s, info=info))
    return jobs, bad


def simulate(jobs: list[Job], fmus: dict, workers: int | None = None, progress=None) -> list[dict]:
    """Run ``jobs`` on the study executor's pool; the record of each (``seed``, ``variant``, ``moving``,
    ``run_status``, ``run_error`` and :data:`SIMULATED`)."""
    records = []

    def done(job: Job, result: dict) -> None:
        metrics = result.get("metrics") or {}
        record = {**job.info, "run_status": result["status"], "run_error": result.get("error"),
                  **{key: metrics.get(key) for key in SIMULATED}}
        records.append(record)
        if progress is not None:
            progress(record)

    run_local(jobs, fmus, workers=workers, done=done)
    return sorted(records, key=lambda r: (r["variant"], r["seed"]))


def _free(value) -> bool:
    """A clearance or gap [m] that means no contact (None: nothing to touch)."""
    return value is None or value >= 0.0


def summary(records: list[dict]) -> list[str]:
    """The lines printed for ``records``: one block per variant."""
    lines = []
    if not avoidance_available():
        lines.append(f"the [controller] table of this build has no {AVOIDANCE_KEY!r} key (it comes with the "
                     "collision-aware controllers): only the controllers as they are, without avoidance of their own")
    for name in dict.fromkeys(r["variant"] for r in records):
        runs = [r for r in records if r["variant"] == name]
        ran = [r for r in runs if r["run_status"] == OK]
        goal = [r for r in ran if r["goal_reached"]]
        obstacle_free = [r for r in ran if _free(r["min_obstacle_clearance"])]
        robot_free = [r for r in ran if _free(r["min_robot_gap"])]
        both = [r for r in ran if r["collision_free"]]
        lines.append(f"{name}: {len(ran)} of {len(runs)} runs ran to their stop time; goal reached in {len(goal)}, "
                     f"free of robot-obstacle contact in {len(obstacle_free)}, of robot-robot contact in "
                     f"{len(robot_free)}, collision-free (both) in {len(both)}")
        clear = [r["min_obstacle_clearance"] for r in ran if r["min_obstacle_clearance"] is not None]
        times = [r["time_to_goal"] for r in goal if r["time_to_goal"] is not None]
        if clear:
            lines.append(f"  min obstacle clearance [m]: smallest {min(clear):.3f}, median {statistics.median(clear):.3f}"
                         + (f"; time to goal [s]: median {statistics.median(times):.1f}, max {max(times):.1f}"
                            if times else ""))
        failing = [r for r in runs if not (r["run_status"] == OK and r["goal_reached"] and r["collision_free"])]
        for r in failing[:WORST]:
            hit = r.get("first_collision")
            what = (f"{r['run_status']}" + (f" ({r['run_error']})" if r.get("run_error") else "")
                    if r["run_status"] != OK else
                    f"goal reached {r['goal_reached']}, first contact "
                    + ("none" if not hit else f"{hit['robot']} with {hit['with']} at {hit['time']:.2f} s"))
            lines.append(f"  seed {r['seed']} ({r.get('moving', '?')} moving): {what}")
        if len(failing) > WORST:
            lines.append(f"  ... and {len(failing) - WORST} more")
    return lines


def main(argv=None) -> int:
    ap = OneLineParser(prog="python -m orchestrator.bench.moving_bench", description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=_seeds, default=_seeds("1-100"), help="layout seeds (default 1-100)")
    ap.add_argument("--controller", choices=kind_names(), default="nmpc", metavar="KIND",
                    help=f"controller kind ({', '.join(kind_names())}; default nmpc)")
    ap.add_argument("--moving", type=int, choices=range(1, 9), metavar="{1..8}",
                    help=f"moving obstacles per layout (default: {MOVING_COUNT[0]} to {MOVING_COUNT[1]}, drawn)")
    ap.add_argument("--out", type=Path, default=Path("moving_bench"), metavar="DIR",
                    help="the runs' folders (default moving_bench/)")
    ap.add_argument("--workers", type=int, metavar="N", help="processes (default: one per core)")
    ap.add_argument("--fmu-dir", type=Path, default=DEFAULT_FMU_DIR, metavar="DIR",
                    help=f"where FMUs are built (default {DEFAULT_FMU_DIR})")
    ap.add_argument("--json", type=Path, metavar="FILE", help="also write every run's record here")
    try:
        args = ap.parse_args(argv)
        if args.json is not None:  # bad outputs refused before anything is built or run
            check_file(args.json, "--json")
        check_dir(args.out, "--out")
        check_dir(args.fmu_dir, "--fmu-dir")
    except UsageError as exc:
        print(exc, file=sys.stderr)
        return EXIT_BAD_INPUT
    count = f"{args.moving}" if args.moving else f"{MOVING_COUNT[0]}-{MOVING_COUNT[1]}"
    print(f"moving-obstacle benchmark: {len(args.seeds)} random layouts (seeds {args.seeds[0]}..{args.seeds[-1]}), "
          f"{count} moving obstacles at {MOVING_SPEED[0]:g}-{MOVING_SPEED[1]:g} m/s, controller {args.controller}, "
          + ", ".join(name for name, _ in variants()), flush=True)
    jobs, records = jobs_for(args.seeds, args.controller, args.moving, args.out)
    fmus = build(args.fmu_dir, quiet=True)
    counter = iter(range(1, len(jobs) + 1))
    records += simulate(jobs, fmus, workers=args.workers, progress=lambda r: print(
        f"  run {next(counter)} of {len(jobs)}: {r['variant']}, seed {r['seed']}: {r['run_status']}, goal reached "
        f"{r['goal_reached']}, collision-free {r['collision_free']}", flush=True))
    return report(summary(records), records, args.json)


if __name__ == "__main__":
    sys.exit(main())
