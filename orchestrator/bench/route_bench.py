"""Route benchmark: the planner on random layouts, against an independent shortest route.

``python -m orchestrator.bench.route_bench [--seeds 1-200] [--robots 3] [--json FILE] [--simulate KIND]``

For every seed, :func:`orchestrator.layouts.random_scenario` draws a layout (2 to 6
obstacles) and the layout goes through :data:`LAYOUT_STEPS`, each of which adds
fields to the layout's record:

``reference``
    the shortest route of the formation's enclosing disc
    (:func:`wmr.planner.disc_radius`: R of eq. 55 + body_radius for the paper's
    formation; no margin) from :mod:`orchestrator.bench.route_reference`, computed
    apart from the planner: ``reference_length`` [m], or None when it finds none;
``plan``
    :func:`wmr.planner.plan` (no cache), timed: ``status`` (``planned``; ``refused``
    for a PlanningError that says no route exists, :class:`wmr.route.RouteBlocked`;
    ``failed`` for any other PlanningError), ``plan_s``, ``path_length``,
    ``route_length``, ``reached_goal`` (the path ends within 1 cm of the goal),
    ``min_clearance`` and ``message``.

With ``--simulate KIND`` every planned layout is then run in closed loop
(:func:`simulate`: the whole run with that controller, through the one run pipeline on the
study executor's pool) and its record gains ``run_status`` and the safety verdicts of its
``metrics.json`` (:data:`SIMULATED`).  The summary printed: plans that reached the goal, routes refused
(and for how many of them the reference found a route), other failures, the planned
path's length over the reference's (median, max, the worst seeds), the closed-loop counts
(with ``--simulate``) and the planning time (median, max).  Nothing is asserted: this is a measurement (docs/choices.md states the
goals: every layout with a disc route planned, ratio at most 1.3, median at most 1.15).
"""
from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
import time
from pathlib import Path

from wmr import planner
from wmr.path import PlanningError
from wmr.route import RouteBlocked

from controllers.registry import kind_names

from ..cosim.build import DEFAULT_FMU_DIR, build
from ..errors import EXIT_BAD_INPUT, OneLineParser, UsageError
from ..layouts import OBSTACLE_COUNT, random_scenario
from ..outputs import check_dir, check_file, replacing
from ..scenario import scenario_from_dict
from ..studies.executor import Job, run_local
from ..studies.run_folder import OK
from . import route_reference

#: how close to the goal a path must end [m]
GOAL_TOLERANCE = 0.01
#: how many of the worst cases the summary names
WORST = 5


def reference_step(s, record: dict) -> None:
    """The independent shortest disc route (``reference_length`` [m] or None)."""
    _, centers, radii, offsets, robot = s.planner_arguments()
    disc = planner.disc_radius(offsets, robot)  # the problem's disc; the method is the reference's own
    circles = route_reference.disc_circles(centers, radii, disc, s.planner.start, s.planner.goal)
    found = route_reference.shortest_disc_route(s.planner.start, s.planner.goal, centers, circles)
    record["reference_length"] = None if found is None else found[0]


def plan_step(s, record: dict) -> None:
    """Plan (uncached) and time it; fields ``status``, ``plan_s``, ``path_length``, ... ."""
    start = time.perf_counter()
    try:
        plan = planner.plan(*s.planner_arguments())
    except RouteBlocked as exc:
        record.update(status="refused", message=str(exc))
    except PlanningError as exc:
        record.update(status="failed", message=str(exc))
    else:
        geo = plan.trajectory.path
        end = math.hypot(geo.x[-1] - s.planner.goal[0], geo.y[-1] - s.planner.goal[1])
        record.update(status="planned", path_length=geo.length, route_length=plan.route.length,
                      reached_goal=end <= GOAL_TOLERANCE, min_clearance=plan.min_clearance)
    record["plan_s"] = time.perf_counter() - start


#: what is done with every layout, in order: ``step(scenario, record)``
LAYOUT_STEPS = [reference_step, plan_step]


def layout(seed: int, robots: int):
    """The scenario of random layout ``seed`` with ``robots`` robots."""
    return scenario_from_dict(random_scenario(seed, robots), f"random layout, seed {seed}")


def evaluate(seed: int, robots: int, steps=None) -> dict:
    """The record of one layout after every step of ``steps`` (default :data:`LAYOUT_STEPS`)."""
    s = layout(seed, robots)
    record = {"seed": seed, "robots": robots, "obstacles": len(s.obstacles)}
    for step in LAYOUT_STEPS if steps is None else steps:
        step(s, record)
    return record


#: what the closed-loop step copies from each run's metrics.json into the layout's record
SIMULATED = ("goal_reached", "collision_free", "safe", "min_obstacle_clearance", "min_robot_gap")


def simulate(records: list[dict], controller: str, out_dir: Path, fmus: dict, workers: int | None = None,
             progress=None) -> None:
    """The closed loop of every planned layout: the whole run (automatic stop time) with ``controller``
    through the one run pipeline, on the study executor's process pool, each run in
    ``out_dir/seed_<seed>/``.  Adds ``run_status`` (``ok``/``failed``), ``run_error`` and the
    :data:`SIMULATED` metrics to each planned record."""
    planned = {r["seed"]: r for r in records if r["status"] == "planned"}
    jobs = [Job(f"seed_{seed}", Path(out_dir) / f"seed_{seed}",
                layout(seed, r["robots"]).with_overrides(controller_kind=controller), info={"seed": seed})
            for seed, r in planned.items()]

    def done(job: Job, result: dict) -> None:
        record = planned[job.info["seed"]]
        metrics = result.get("metrics") or {}
        record.update(run_status=result["status"], run_error=result.get("error"),
                      **{key: metrics.get(key) for key in SIMULATED})
        if progress is not None:
            progress(record)

    run_local(jobs, fmus, workers=workers, done=done)


def summary(records: list[dict]) -> list[str]:
    """The lines printed for ``records``."""
    planned = [r for r in records if r["status"] == "planned"]
    reached = [r for r in planned if r["reached_goal"]]
    refused = [r for r in records if r["status"] == "refused"]
    failed = [r for r in records if r["status"] == "failed"]
    lines = [f"plans that reached the goal: {len(reached)} of {len(records)}",
             f"routes refused as impossible: {len(refused)} (an independent disc route existed for "
             f"{sum(r['reference_length'] is not None for r in refused)} of them)",
             f"other planning failures: {len(failed)}"]
    lines += [f"  seed {r['seed']}: {r['message']}" for r in failed]
    lines += [f"  seed {r['seed']} refused although a disc route of {r['reference_length']:.2f} m exists: "
              f"{r['message']}" for r in refused if r["reference_length"] is not None]
    lines += [f"  seed {r['seed']} planned although the reference found no disc route"
              for r in planned if r["reference_length"] is None]
    ratios = sorted(((r["path_length"] / r["reference_length"], r["seed"]) for r in planned
                     if r["reference_length"]), reverse=True)
    if ratios:
        worst = ", ".join(f"{seed} ({ratio:.3f})" for ratio, seed in ratios[:WORST])
        lines.append(f"path length / shortest disc route: median {statistics.median(r for r, _ in ratios):.3f}, "
                     f"max {ratios[0][0]:.3f}; worst seeds: {worst}")
    lines += _closed_loop_lines(records)
    times = sorted(((r["plan_s"], r["seed"]) for r in records), reverse=True)
    lines.append(f"planning time [s]: median {statistics.median(t for t, _ in times):.3f}, max {times[0][0]:.3f} "
                 "(seeds " + ", ".join(f"{seed} ({t:.3f})" for t, seed in times[:WORST]) + ")")
    return lines


def _closed_loop_lines(records: list[dict]) -> list[str]:
    """The closed-loop counts of :func:`simulate` (nothing when it did not run)."""
    runs = [r for r in records if "run_status" in r]
    if not runs:
        return []
    bad = [r for r in runs if not (r["run_status"] == OK and r["goal_reached"] and r["collision_free"])]
    lines = [f"closed loop: {sum(r['run_status'] == OK for r in runs)} of {len(runs)} planned layouts ran to their "
             f"stop time; goal reached in {sum(bool(r['goal_reached']) for r in runs)}, collision-free in "
             f"{sum(bool(r['collision_free']) for r in runs)}, safe (also within the limits) in "
             f"{sum(bool(r['safe']) for r in runs)}"]
    lines += [f"  seed {r['seed']}: {r['run_status']}, goal reached {r['goal_reached']}, collision-free "
              f"{r['collision_free']}" + (f" ({r['run_error']})" if r["run_error"] else "") for r in bad]
    return lines


def _seeds(text: str) -> list[int]:
    """``"1-200"`` or ``"5"`` or ``"1,4,9"`` -> the seeds."""
    seeds = []
    try:
        for part in text.split(","):
            lo, _, hi = part.partition("-")
            seeds += list(range(int(lo), int(hi or lo) + 1))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected seeds like 1-200 or 3,7,9, got {text!r}") from None
    if not seeds or min(seeds) < 0:
        raise argparse.ArgumentTypeError(f"expected seeds >= 0 like 1-200 or 3,7,9, got {text!r}")
    return seeds


def main(argv=None) -> int:
    ap = OneLineParser(prog="python -m orchestrator.bench.route_bench", description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=_seeds, default=_seeds("1-200"), help="layout seeds (default 1-200)")
    ap.add_argument("--robots", type=int, default=3, choices=range(1, 9), metavar="{1..8}",
                    help="robots in the formation (default 3: the paper's)")
    ap.add_argument("--json", type=Path, metavar="FILE", help="also write every layout's record here")
    ap.add_argument("--simulate", choices=kind_names(), metavar="KIND",
                    help="also run every planned layout in closed loop with this controller kind "
                         f"({', '.join(kind_names())}) and count goal reached and collision-free")
    ap.add_argument("--out", type=Path, default=Path("route_bench"), metavar="DIR",
                    help="with --simulate: the runs' folders (default route_bench/)")
    ap.add_argument("--workers", type=int, metavar="N", help="with --simulate: processes (default: one per core)")
    ap.add_argument("--fmu-dir", type=Path, default=DEFAULT_FMU_DIR, metavar="DIR",
                    help=f"with --simulate: where FMUs are built (default {DEFAULT_FMU_DIR})")
    try:
        args = ap.parse_args(argv)
        if args.json is not None:  # bad outputs refused before the layouts are planned
            check_file(args.json, "--json")
        if args.simulate:
            check_dir(args.out, "--out")
            check_dir(args.fmu_dir, "--fmu-dir")
    except UsageError as exc:
        print(exc, file=sys.stderr)
        return EXIT_BAD_INPUT
    print(f"route benchmark: {len(args.seeds)} random layouts (seeds {args.seeds[0]}..{args.seeds[-1]}), "
          f"{args.robots} robots, {OBSTACLE_COUNT[0]}-{OBSTACLE_COUNT[1]} obstacles", flush=True)
    records = [evaluate(seed, args.robots) for seed in args.seeds]
    if args.simulate:
        fmus = build(args.fmu_dir, quiet=True)
        count = iter(range(1, len(records) + 1))
        simulate(records, args.simulate, args.out, fmus, workers=args.workers,
                 progress=lambda r: print(f"  run {next(count)}: seed {r['seed']} {r['run_status']}, goal reached "
                                          f"{r['goal_reached']}, collision-free {r['collision_free']}", flush=True))
    return report(summary(records), records, args.json)


def report(lines: list[str], records: list[dict], path: Path | None) -> int:
    """Print ``lines``, write ``records`` as JSON to ``path`` (if given); exit status 0."""
    for line in lines:
        print(line)
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        with replacing(path) as partial:
            partial.write_text(json.dumps(records, indent=1), encoding="utf-8")
    return 0


if __name__ == "__main__":
    sys.exit(main())
