"""Command line: ``formation run``, ``system``, ``build``, ``report``, ``sweep`` and ``bench``.

Exit status: 0 success, 1 a run that failed while simulating (results so far
are kept on disk), 2 bad input (one line naming the file, the key and what was
expected; no traceback).  Anything else that goes wrong is reported on one line
as an internal error with status 1 (``FORMATION_DEBUG=1`` shows the traceback).
See docs/robustness.md.
"""
from __future__ import annotations

import argparse
import math
import os
import sys
import warnings
from pathlib import Path

from .scenario import ScenarioError, load_scenario

DEFAULT_FMU_DIR = Path("build") / "fmus"
EXIT_FAILED = 1
EXIT_BAD_INPUT = 2


class UsageError(Exception):
    """Bad command-line input; reported on one line with exit status 2."""


def _positive(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not math.isfinite(value) or value <= 0:
        raise argparse.ArgumentTypeError(f"expected a finite number > 0, got {text!r}")
    return value


class _Parser(argparse.ArgumentParser):
    """argparse with bad arguments reported on one line (exit status 2), like bad scenario files."""

    def error(self, message: str):
        raise UsageError(f"{self.prog}: {message} (see --help)")


def _scenario_arguments(p: argparse.ArgumentParser) -> None:
    """The options that choose and adjust the scenario (``run`` and ``system``)."""
    p.add_argument("--scenario", help="'paper' (built-in, the default) or a scenario TOML file")
    p.add_argument("--controller", choices=("fl", "mpc", "laguerre", "nmpc"),
                   help="controller kind (default: the scenario's)")
    p.add_argument("--no-formation-cost", action="store_true", help="switch the formation term off")
    p.add_argument("--stop-time", type=_positive, help="simulated time [s] (default: arrival + settle time)")
    p.add_argument("--step-size", type=_positive, help="communication step Ts [s] (default 0.05)")
    p.add_argument("--fmu-dir", type=Path, help=f"where FMUs are built (default: {DEFAULT_FMU_DIR})")


def _parser() -> argparse.ArgumentParser:
    ap = _Parser(prog="formation", description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="command", required=True, parser_class=_Parser)
    run = sub.add_parser("run", help="simulate a scenario (or an SSP file) as a co-simulation of FMUs")
    _scenario_arguments(run)
    run.add_argument("--system", type=Path, metavar="FILE.ssp",
                     help="run this SSP archive instead of a scenario (step size and stop time from its SSD; "
                          "no scenario options)")
    run.add_argument("--out", type=Path, default=Path("out"), help="output directory (default: out)")
    run.add_argument("--stepping", choices=("jacobi", "gauss-seidel"), help="master algorithm")
    run.add_argument("--quiet", action="store_true", help="no progress bar")
    system = sub.add_parser("system", help="write the scenario's system as an SSP 1.0 archive "
                                           "(for libcosim, ecos and `run --system`)")
    _scenario_arguments(system)
    system.add_argument("--out", type=Path, required=True, metavar="FILE.ssp", help="the SSP file to write")
    system.add_argument("--quiet", action="store_true", help="no build messages")
    build = sub.add_parser("build", help="build the FMUs (only stale ones unless --force)")
    build.add_argument("--out", type=Path, default=DEFAULT_FMU_DIR, help="destination (default build/fmus)")
    build.add_argument("--force", action="store_true", help="rebuild every FMU")
    from .report import STUDY_KINDS, parse_controllers, parse_workers
    report = sub.add_parser("report", help="run the paper's study in parallel; write figures, report.md and .html")
    report.add_argument("--out", type=Path, default=Path("report"), help="output directory (default: report)")
    report.add_argument("--scenario", default="paper", help="'paper' (built-in) or a scenario TOML file")
    report.add_argument("--workers", type=parse_workers, help="worker processes (default: the number of cores)")
    report.add_argument("--stop-time", type=_positive, help="simulated time of every run [s] "
                                                            "(default: arrival + settle time)")
    report.add_argument("--controllers", type=parse_controllers, default=STUDY_KINDS,
                        help=f"comma-separated controller kinds (default: {','.join(STUDY_KINDS)})")
    report.add_argument("--fmu-dir", type=Path, default=DEFAULT_FMU_DIR, help="where FMUs are built")
    report.add_argument("--quiet", action="store_true", help="no progress bar")
    for name, (module, help_text) in _PLUGIN_COMMANDS.items():
        _plugin(module).add_arguments(sub.add_parser(name, help=help_text))
    return ap


# Commands that live in their own module: each has ``add_arguments(parser)`` and
# ``command(args) -> int`` (raising UsageError or ScenarioError for bad input).
_PLUGIN_COMMANDS: dict[str, tuple[str, str]] = {
    "bench": ("bench", "measure solve times, master overhead and real-time factors; print a table, write JSON"),
    "sweep": ("sweep", "run a batch study (Cartesian axes or Monte Carlo) on a Dask cluster"),
    "scenario": ("scenario_cmd", "write scenario files: a random obstacle layout, or a built-in scenario"),
}


def _plugin(module: str):
    import importlib

    return importlib.import_module(f".{module}", __package__)


def _build(out: Path, force: bool = False, quiet: bool = False) -> dict:
    from fmus.build import build_fmus

    return build_fmus(out, force=force, progress=None if quiet else (lambda msg: print(msg, flush=True)))


def cmd_build(args) -> int:
    paths = _build(args.out, args.force)
    for name, path in sorted(paths.items()):
        print(f"{name}: {path}")
    return 0


def _scenario(args):
    s = load_scenario(args.scenario or "paper")
    overrides = {}
    if args.controller:
        overrides["controller_kind"] = args.controller
    if args.no_formation_cost:
        overrides["formation_cost"] = False
    if args.stop_time is not None:
        overrides["stop_time"] = args.stop_time
    if args.step_size is not None:
        overrides["step_size"] = args.step_size
    if overrides:
        try:
            s = s.with_overrides(**overrides)
        except ScenarioError as exc:  # name the option when its own value is refused
            option = {"simulation.step_size": "step_size", "simulation.stop_time": "stop_time"}.get(exc.key)
            if option is None or getattr(args, option) is None:
                raise
            raise UsageError(f"formation {args.command}: --{option.replace('_', '-')} {getattr(args, option)!r}: "
                             f"expected {exc.expected} (it sets {exc.key} of {exc.file})") from None
    if getattr(args, "stepping", None):
        from dataclasses import replace
        s = replace(s, simulation=replace(s.simulation, stepping=args.stepping))
    return s


def _plan(s):
    """Plan once (cached in-process, so the Planner FMU reuses it) for the automatic stop time.

    Every failure is bad input (ScenarioError): the plan depends on the scenario
    only.  A goal the virtual centre cannot reach at its top speed within
    :data:`~orchestrator.scenario.MAX_STEPS` steps is refused before planning.
    """
    import numpy as np

    from wmr.path import PlanningError
    from wmr.planner import plan_cached

    from .scenario import MAX_STEPS

    h = s.simulation.step_size
    distance = math.dist(s.planner.start[:2], s.planner.goal)
    if distance / s.planner.cruise_speed > MAX_STEPS * h:
        raise ScenarioError(s.source, "planner.goal", f"a goal the virtual centre can reach within {MAX_STEPS} steps "
                            f"of {h:g} s at its cruise_speed {s.planner.cruise_speed:g} m/s (it is {distance:.4g} m "
                            "from the start)", s.planner.goal)
    try:
        with warnings.catch_warnings(), np.errstate(all="ignore"):
            warnings.simplefilter("ignore", RuntimeWarning)  # overflow on extreme values: the result says it
            return plan_cached(*s.planner_arguments())
    except PlanningError as exc:
        raise ScenarioError(s.source, "planner", f"a reachable goal ({exc})") from None
    except Exception as exc:  # noqa: BLE001 -- extreme [robot] or [planner] values break the planner
        raise ScenarioError(s.source, "planner", "[robot] and [planner] values the planner can handle (planning "
                            f"failed with {type(exc).__name__}: {exc})") from None


def stop_time_for(s, plan) -> float:
    """The scenario's stop time, or the arrival time plus the settle time, on the step grid.

    Raises ScenarioError (key ``simulation.stop_time``) when the automatic stop
    time is more than :data:`~orchestrator.scenario.MAX_STEPS` steps.
    """
    from .scenario import MAX_STEPS

    h = s.simulation.step_size
    t = s.simulation.stop_time if s.simulation.stop_time is not None else plan.arrival_time + s.simulation.settle_time
    steps = math.ceil(t / h - 1e-9)
    if steps > MAX_STEPS:
        raise ScenarioError(s.source, "simulation.stop_time", f"a run of at most {MAX_STEPS} steps: the automatic stop "
                            f"time (arrival {plan.arrival_time:g} s + settle_time {s.simulation.settle_time:g} s) "
                            f"is {steps} steps of {h:g} s; set stop_time")
    return steps * h


def _writable_dir(path: Path, option: str) -> None:
    """Create the directory ``path`` (and its parents), or raise UsageError naming ``option``."""
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UsageError(f"formation: {option} {path}: expected a directory that can be created or written to "
                         f"({exc.strerror or exc})") from None
    if not os.access(path, os.W_OK | os.X_OK):
        raise UsageError(f"formation: {option} {path}: expected a directory that can be written to (permission denied)")


_SCENARIO_OPTIONS = (("scenario", "--scenario"), ("controller", "--controller"),
                     ("no_formation_cost", "--no-formation-cost"), ("stop_time", "--stop-time"),
                     ("step_size", "--step-size"), ("stepping", "--stepping"), ("fmu_dir", "--fmu-dir"))


def _run_system(args):
    from .runner import run_ssp

    given = [flag for name, flag in _SCENARIO_OPTIONS if getattr(args, name, None)]
    if given:
        raise UsageError(f"formation run: {', '.join(given)} cannot be combined with --system "
                         "(the SSP fixes the system, step size and stop time; see --help)")
    if not args.system.is_file():
        raise UsageError(f"formation run: --system {args.system}: no such file")
    try:
        return run_ssp(args.system, args.out, progress=not args.quiet)
    except ValueError as exc:  # a bad archive or SSD: nothing was run
        raise UsageError(f"formation: {' '.join(str(exc).split())}") from None


def cmd_run(args) -> int:
    from .runner import run_scenario

    if args.system is not None:
        outcome = _run_system(args)
    else:
        s = _scenario(args)
        plan = _plan(s)
        stop = stop_time_for(s, plan)
        fmu_dir = args.fmu_dir or DEFAULT_FMU_DIR
        _writable_dir(args.out, "--out")  # only now: bad input leaves nothing behind
        _writable_dir(fmu_dir, "--fmu-dir")
        fmus = _build(fmu_dir, quiet=args.quiet)
        outcome = run_scenario(s, fmus, args.out, stop_time=stop, progress=not args.quiet)
    for line in outcome.summary:
        print(line)
    if not outcome.completed:
        print(f"formation: run failed: {outcome.error}", file=sys.stderr)
        return EXIT_FAILED
    return 0


def cmd_system(args) -> int:
    from .ssp import check_exportable, write_scenario_ssp

    s = _scenario(args)
    check_exportable(s)
    stop = stop_time_for(s, _plan(s))
    fmus = _build(args.fmu_dir or DEFAULT_FMU_DIR, quiet=args.quiet)
    path = write_scenario_ssp(args.out, s, fmus, stop)
    print(f"wrote {path}: {len(s.robots)} robots, controller {s.controller.kind}, "
          f"step {s.simulation.step_size:g} s, stop time {stop:g} s, parameter set 'initial'")
    return 0


def cmd_report(args) -> int:
    import time

    from .report import make_report

    start = time.perf_counter()
    s = load_scenario(args.scenario)
    fmus = _build(args.fmu_dir, quiet=args.quiet)
    result = make_report(s, args.out, fmus=fmus, controllers=args.controllers, workers=args.workers,
                         stop_time=args.stop_time, progress=not args.quiet)
    for line in result.summary:
        print(line)
    print(f"total wall time: {time.perf_counter() - start:.1f} s")
    if result.failed:
        print(f"formation: {len(result.failed)} of {len(result.records)} runs failed (see {result.markdown})",
              file=sys.stderr)
        return EXIT_FAILED
    return 0


def main(argv=None) -> int:
    try:
        args = _parser().parse_args(argv)
        if args.command == "build":
            return cmd_build(args)
        if args.command == "report":
            return cmd_report(args)
        if args.command == "system":
            return cmd_system(args)
        if args.command in _PLUGIN_COMMANDS:
            return _plugin(_PLUGIN_COMMANDS[args.command][0]).command(args)
        return cmd_run(args)
    except UsageError as exc:
        print(exc, file=sys.stderr)
        return EXIT_BAD_INPUT
    except ScenarioError as exc:
        print(f"formation: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        print("formation: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:  # noqa: BLE001 -- never a traceback on the terminal (docs/robustness.md)
        if os.environ.get("FORMATION_DEBUG"):
            raise
        text = " ".join(f"{type(exc).__name__}: {exc}".split())
        print(f"formation: internal error: {text} (set FORMATION_DEBUG=1 to see the traceback)", file=sys.stderr)
        return EXIT_FAILED


if __name__ == "__main__":
    sys.exit(main())
