"""Command line: ``formation run``, ``system``, ``build``, ``report``, ``sweep``, ``bench``, ``scenario`` and ``animate``.

Exit status: 0 success, 1 a run that failed while simulating (results so far
are kept on disk) or results that could not be written (a full disk), 2 bad
input (one line naming the file or option, the key and what was expected; no
traceback; nothing created), 130 / 143 ended by SIGINT / SIGTERM (the run stops
at its next step and says so in its files), 141 standard output closed (``| head``).
Anything else that goes wrong is reported on one line as an internal error with
status 1 (``FORMATION_DEBUG=1`` shows the traceback).  See docs/robustness.md.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import re
import signal
import sys
import time
from dataclasses import replace
from pathlib import Path

from controllers.registry import kind_names as controller_kinds
from wmr.obstacles import MAX_MOVING

from . import scenario_doc, signals
from .bench import bench
from .cosim.build import DEFAULT_FMU_DIR, build
from .cosim.diagram import DIAGRAM_FORMATS, draw_diagram, scenario_diagram
from .cosim.container import ContainerUnavailable, write_container_fmu
from .cosim.ssp import check_exportable, write_scenario_ssp
from .errors import (EXIT_BAD_INPUT, EXIT_BROKEN_PIPE, EXIT_FAILED, EXIT_INTERRUPTED, OneLineParser, OutputError,
                     UsageError, describe_os_error, one_line, single_line)
from .layouts import MOVING_COUNT, random_text
from .outputs import check_dir, check_file, make_temp_dir, remove_temp_dir, replacing
from .pipeline import run_scenario, run_ssp
from .planning import plan_scenario, stop_time_for
from .scenario import BUILTIN_DIR, MAX_OBSTACLES, MAX_ROBOTS, ScenarioError, builtin_scenarios, read_scenario, scenario_label
from .studies.report.report import make_report
from .studies.report.study import STUDY_KINDS
from .studies.sweep.run import connect, run_sweep
from .studies.sweep.spec import load_sweep


def _positive(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not math.isfinite(value) or value <= 0:
        raise argparse.ArgumentTypeError(f"expected a finite number > 0, got {text!r}")
    return value


def parse_workers(text: str) -> int:
    """argparse type of ``--workers``: an integer >= 1."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer >= 1, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected an integer >= 1, got {text!r}")
    return value


def parse_controllers(text: str) -> tuple[str, ...]:
    """argparse type of ``--controllers``: ``"fl,mpc"`` -> ``("fl", "mpc")`` (kinds checked, order of the study)."""
    kinds = [k.strip() for k in str(text).split(",") if k.strip()]
    unknown = [k for k in kinds if k not in STUDY_KINDS]
    if not kinds or unknown:
        raise argparse.ArgumentTypeError(f"expected a comma-separated list of {', '.join(STUDY_KINDS)}, got {text!r}")
    return tuple(k for k in STUDY_KINDS if k in kinds)


_ADDRESS = re.compile(r"^(?:(?:tcp|tls|ws|wss|ucx)://)?(?:\[[0-9A-Fa-f:.]+\]|[A-Za-z0-9_.-]+):\d{1,5}$|^inproc://\S+$")


def _address(text: str) -> str:
    if not _ADDRESS.match(text):
        raise argparse.ArgumentTypeError(f"expected a scheduler address such as tcp://HOST:PORT, got {text!r}")
    return text


def _scenario_arguments(p: argparse.ArgumentParser) -> None:
    """The options that choose and adjust the scenario (``run`` and ``system``)."""
    p.add_argument("--scenario", help="'paper' (built-in, the default) or a scenario TOML file")
    p.add_argument("--controller", choices=controller_kinds(), help="controller kind (default: the scenario's)")
    p.add_argument("--no-formation-cost", action="store_true", help="switch the formation term off")
    p.add_argument("--stop-time", type=_positive, help="simulated time [s] (default: arrival + settle time)")
    p.add_argument("--step-size", type=_positive, help="communication step Ts [s] (default 0.05)")
    p.add_argument("--fmu-dir", type=Path, help=f"where FMUs are built (default: {DEFAULT_FMU_DIR})")


def _report_arguments(report: argparse.ArgumentParser) -> None:
    report.add_argument("--out", type=Path, default=Path("report"), help="output directory (default: report)")
    report.add_argument("--scenario", default="paper", help="'paper' (built-in) or a scenario TOML file")
    report.add_argument("--workers", type=parse_workers, help="worker processes (default: the number of cores)")
    report.add_argument("--stop-time", type=_positive, help="simulated time of every run [s] "
                                                            "(default: arrival + settle time)")
    report.add_argument("--controllers", type=parse_controllers, default=STUDY_KINDS,
                        help=f"comma-separated controller kinds (default: {','.join(STUDY_KINDS)})")
    report.add_argument("--fmu-dir", type=Path, default=DEFAULT_FMU_DIR, help="where FMUs are built")
    report.add_argument("--quiet", action="store_true", help="no progress bar")


def _sweep_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("file", type=Path, metavar="FILE", help="the sweep file (TOML, docs/sweep.md)")
    where = parser.add_mutually_exclusive_group()
    where.add_argument("--workers", type=parse_workers, metavar="N", help="worker processes of the local Dask cluster "
                                                        "(default: one per core)")
    where.add_argument("--scheduler", type=_address, metavar="tcp://HOST:PORT",
                       help="run on an existing Dask scheduler instead of a local cluster")
    parser.add_argument("--out", type=Path, metavar="DIR", help="output directory (default: sweeps/<FILE name without .toml>)")
    parser.add_argument("--fmu-dir", type=Path, metavar="DIR", help="where FMUs are built (default: build/fmus)")
    parser.add_argument("--retry-failed", action="store_true",
                        help="run again the runs recorded as failed in results.csv (default: skip them)")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


def _bench_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", type=Path, default=bench.DEFAULT_OUT, help=f"JSON file to write (default {bench.DEFAULT_OUT})")
    p.add_argument("--fmu-dir", type=Path, help="where FMUs are built (default build/fmus)")
    p.add_argument("--stop-time", type=float, help="simulated time of the paper runs [s] "
                                                   "(default: the whole run, arrival + settle time)")
    p.add_argument("--ipopt-steps", type=int, help="samples of the IPOPT comparison (default: the whole run)")
    p.add_argument("--skip", default="", help="comma-separated sections to leave out: "
                                              "controllers, ipopt, master, scaling")
    p.add_argument("--quiet", action="store_true", help="no progress lines")


def _count(lo: int, hi: int | None):
    """argparse type: an integer from ``lo`` to ``hi`` (no upper bound for None)."""
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
        if value < lo or (hi is not None and value > hi):
            span = f">= {lo}" if hi is None else f"from {lo} to {hi}"
            raise argparse.ArgumentTypeError(f"expected an integer {span}, got {text!r}")
        return value
    return parse


def _scenario_command_arguments(parser: argparse.ArgumentParser) -> None:
    """``formation scenario random|show`` and their options."""
    sub = parser.add_subparsers(dest="scenario_command", required=True, metavar="{random,show,doc}",
                                parser_class=OneLineParser)
    rand = sub.add_parser("random", help="a random obstacle layout as a scenario file (TOML)")
    rand.add_argument("--seed", type=_count(0, None), required=True, help="seed of the layout (integer >= 0)")
    rand.add_argument("--robots", type=_count(1, MAX_ROBOTS), default=3,
                      help=f"number of robots, 1 to {MAX_ROBOTS} (default 3: the paper's formation)")
    rand.add_argument("--obstacles", type=_count(0, MAX_OBSTACLES),
                      help=f"number of obstacles, 0 to {MAX_OBSTACLES} (default: 2 to 6, drawn)")
    rand.add_argument("--moving", type=_count(0, MAX_MOVING), nargs="?", const=None, default=0, metavar="N",
                      help=f"also N moving obstacles crossing the formation's path, 0 to {MAX_MOVING} (default 0; "
                           f"--moving alone: {MOVING_COUNT[0]} to {MOVING_COUNT[1]}, drawn)")
    rand.add_argument("--out", type=Path, metavar="FILE.toml", help="write here instead of stdout")
    show = sub.add_parser("show", help="print a built-in scenario file (TOML)")
    show.add_argument("name", help="built-in scenario: " + ", ".join(builtin_scenarios()))
    doc = sub.add_parser("doc", help="the scenario file reference: every key, type, unit, default, range "
                                     "(docs/scenario.md)")
    doc.add_argument("--out", type=Path, metavar="FILE", help="write it into FILE (default: print it)")


def _parser() -> argparse.ArgumentParser:
    ap = OneLineParser(prog="formation", description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="command", required=True, parser_class=OneLineParser)
    run = sub.add_parser("run", help="simulate a scenario (or an SSP file) as a co-simulation of FMUs")
    _scenario_arguments(run)
    run.add_argument("--system", type=Path, metavar="FILE.ssp",
                     help="run this SSP archive instead of a scenario (step size and stop time from its SSD; "
                          "no scenario options)")
    run.add_argument("--out", type=Path, default=Path("out"), help="output directory (default: out)")
    run.add_argument("--stepping", choices=("jacobi", "gauss-seidel"), help="master algorithm")
    run.add_argument("--quiet", action="store_true", help="no progress bar")
    system = sub.add_parser("system", help="write the scenario's system as an SSP 1.0 archive (for libcosim, ecos "
                                           "and `run --system`) or as one container FMU (for any FMI 2.0 tool)")
    _scenario_arguments(system)
    system.add_argument("--out", type=Path, metavar="FILE.ssp|FILE.fmu",
                        help="the file to write; its suffix chooses: .ssp an SSP archive, .fmu a co-simulation "
                             "container FMU of the whole system")
    system.add_argument("--diagram", type=Path, metavar="FILE.svg",
                        help="draw the system's block diagram (every instance and connection group) into this file "
                             "(.svg, .png or .pdf)")
    system.add_argument("--quiet", action="store_true", help="no build messages")
    build_cmd = sub.add_parser("build", help="build the FMUs (only stale ones unless --force)")
    build_cmd.add_argument("--out", type=Path, default=DEFAULT_FMU_DIR, help="destination (default build/fmus)")
    build_cmd.add_argument("--force", action="store_true", help="rebuild every FMU")
    _report_arguments(sub.add_parser("report", help="run the paper's study in parallel; write figures, "
                                                    "report.md and .html"))
    _bench_arguments(sub.add_parser("bench", help="measure solve times, master overhead and real-time factors; "
                                                  "print a table, write JSON"))
    _sweep_arguments(sub.add_parser("sweep", help="run a batch study (Cartesian axes or Monte Carlo) on a Dask "
                                                  "cluster"))
    _scenario_command_arguments(sub.add_parser("scenario", help="write scenario files: a random obstacle layout, "
                                                                "or a built-in scenario"))
    animate = sub.add_parser("animate", help="write an animation (GIF or MP4) of a run folder")
    animate.add_argument("run_dir", type=Path, metavar="RUN_DIR", help="a run folder (trajectories.csv, scenario.toml)")
    animate.add_argument("--out", type=Path, metavar="FILE", help="run.gif or run.mp4 (default: RUN_DIR/run.gif)")
    animate.add_argument("--fps", type=_positive, default=10.0, help="frames per second (default 10)")
    animate.add_argument("--speed", type=_positive, default=5.0,
                         help="simulated seconds per second of animation (default 5)")
    return ap


def cmd_build(args) -> int:
    check_dir(args.out, "--out")
    paths = build(args.out, args.force, what=f"--out {args.out}")
    for name, path in sorted(paths.items()):
        print(f"{name}: {path}")
    return 0


def _scenario(args):
    return _scenario_and_text(args)[0]


def _scenario_and_text(args):
    """The scenario of ``--scenario`` with the options applied, and the file's text (read once)."""
    s, text = read_scenario(getattr(args, "scenario", None) or "paper")
    overrides = {}
    if getattr(args, "controller", None):
        overrides["controller_kind"] = args.controller
    if getattr(args, "no_formation_cost", False):
        overrides["formation_cost"] = False
    if args.stop_time is not None:
        overrides["stop_time"] = args.stop_time
    if getattr(args, "step_size", None) is not None:
        overrides["step_size"] = args.step_size
    if overrides:
        try:
            s = s.with_overrides(**overrides)
        except ScenarioError as exc:  # name the option when its own value is refused
            option = {"simulation.step_size": "step_size", "simulation.stop_time": "stop_time"}.get(exc.key)
            if option is None or getattr(args, option, None) is None:
                raise
            raise UsageError(f"formation {args.command}: --{option.replace('_', '-')} {getattr(args, option)!r}: "
                             f"expected {exc.expected} (it sets {exc.key} of {exc.file})") from None
    if getattr(args, "stepping", None):
        s = replace(s, simulation=replace(s.simulation, stepping=args.stepping))
    return s, text


_SCENARIO_OPTIONS = (("scenario", "--scenario"), ("controller", "--controller"),
                     ("no_formation_cost", "--no-formation-cost"), ("stop_time", "--stop-time"),
                     ("step_size", "--step-size"), ("stepping", "--stepping"), ("fmu_dir", "--fmu-dir"))


def _run_system(args):
    given = [flag for name, flag in _SCENARIO_OPTIONS if getattr(args, name, None)]
    if given:
        raise UsageError(f"formation run: {', '.join(given)} cannot be combined with --system "
                         "(the SSP fixes the system, step size and stop time; see --help)")
    if not args.system.is_file():
        raise UsageError(f"formation run: --system {args.system}: no such file")
    check_dir(args.out, "--out")
    try:
        return run_ssp(args.system, args.out, progress=not args.quiet, what=f"--out {args.out}")
    except ValueError as exc:  # a bad archive, SSD, FMU, binding, step or stop time: nothing was run
        raise UsageError(f"formation: {one_line(exc)}") from None


def _exit_status(outcome) -> int:
    """Print the outcome's summary and its error; the exit status of the run."""
    for line in outcome.summary:
        print(line)
    if outcome.interrupted:
        where = f"; what it did is in {outcome.out_dir}/" if outcome.out_dir is not None else ""
        _error(f"formation: {outcome.error}{where}")
        signum = getattr(signal.Signals, outcome.interrupted, None)
        return 128 + int(signum) if signum is not None else EXIT_FAILED
    if not outcome.completed:
        _error(f"formation: run failed: {outcome.error}")
        return EXIT_FAILED
    return 0


def cmd_run(args) -> int:
    if args.system is not None:
        return _exit_status(_run_system(args))
    s = _scenario(args)
    stop = stop_time_for(s, plan_scenario(s))  # bad input found before anything is created
    fmu_dir = args.fmu_dir or DEFAULT_FMU_DIR
    check_dir(args.out, "--out")
    check_dir(fmu_dir, "--fmu-dir")
    fmus = build(fmu_dir, quiet=args.quiet)
    return _exit_status(run_scenario(s, fmus, args.out, stop_time=stop, progress=not args.quiet,
                                     what=f"--out {args.out}"))


#: what ``formation system --out`` writes, by suffix
SYSTEM_FORMATS = {".ssp": "an SSP archive", ".fmu": "a co-simulation container FMU of the whole system"}


def cmd_system(args) -> int:
    if args.out is None and args.diagram is None:
        raise UsageError("formation system: give --out FILE.ssp|FILE.fmu, --diagram FILE.svg or both (see --help)")
    if args.out is not None and args.out.suffix.lower() not in SYSTEM_FORMATS:
        raise UsageError(f"formation system: --out {args.out}: expected a file name ending in "
                         + " or ".join(f"{k} ({v})" for k, v in SYSTEM_FORMATS.items()))
    if args.diagram is not None and args.diagram.suffix.lower().lstrip(".") not in DIAGRAM_FORMATS:
        raise UsageError(f"formation system: --diagram {args.diagram}: expected a file name ending in "
                         + ", ".join(f".{f}" for f in DIAGRAM_FORMATS))
    s, text = _scenario_and_text(args)
    fmu_dir = args.fmu_dir or DEFAULT_FMU_DIR
    if args.out is not None:  # bad input found before anything is drawn, built or written
        check_exportable(s)
        stop = stop_time_for(s, plan_scenario(s))
        check_file(args.out, "--out")
        check_dir(fmu_dir, "--fmu-dir")
    if args.diagram is not None:
        check_file(args.diagram, "--diagram")
        _write_diagram(s, args.diagram)
    if args.out is None:
        return 0
    fmus = build(fmu_dir, quiet=args.quiet)
    what = (f"{len(s.robots)} robots, controller {s.controller.kind}, step {s.simulation.step_size:g} s, "
            f"stop time {stop:g} s")
    if args.out.suffix.lower() == ".ssp":
        path = _writing(args.out, lambda: write_scenario_ssp(args.out, s, fmus, stop, scenario_text=text))
        print(f"wrote {path}: {what}, parameter set 'initial'")
        return 0
    tmp = make_temp_dir("system")
    try:
        ssp = write_scenario_ssp(tmp / "system.ssp", s, fmus, stop, scenario_text=text)
        info = _writing(args.out, lambda: write_container_fmu(ssp, args.out))
    except ContainerUnavailable as exc:
        _error(f"formation system: {exc}")
        return EXIT_FAILED
    finally:
        remove_temp_dir(tmp)
    print(f"wrote {info.path}: {what}; {info.instances} FMU instances, {info.links} links, "
          f"{info.start_values} start values, {info.outputs} outputs")
    return 0


def _write_diagram(s, path: Path) -> None:
    """Draw the block diagram of scenario ``s`` into ``path`` (under a partial name, renamed when whole)."""
    diagram = scenario_diagram(s)

    def draw():
        path.parent.mkdir(parents=True, exist_ok=True)
        with replacing(path) as partial:
            draw_diagram(diagram, partial, title=f"Scenario {scenario_label(s)}: the system co-simulated")
        return path

    _writing(path, draw)
    groups = ", ".join(f"{g} ({n})" for g, n in diagram.groups().items())
    print(f"wrote {path}: {len(diagram.blocks)} blocks, {len(diagram.arrows)} arrows; connection groups {groups}")


def _writing(path: Path, write):
    """``write()``, with an OSError (a full disk) reported as an :class:`OutputError` naming ``path``."""
    try:
        return write()
    except OSError as exc:
        raise OutputError(f"formation: cannot write {single_line(path)} ({describe_os_error(exc)})") from None


def cmd_report(args) -> int:
    start = time.perf_counter()
    s = _scenario(args)
    stop = stop_time_for(s)  # bad input found before any run starts
    check_dir(args.out, "--out")
    check_dir(args.fmu_dir, "--fmu-dir")
    fmus = build(args.fmu_dir, quiet=args.quiet)
    result = make_report(s, args.out, fmus=fmus, controllers=args.controllers, workers=args.workers,
                         stop_time=stop, progress=not args.quiet)
    for line in result.summary:
        print(line)
    print(f"total wall time: {time.perf_counter() - start:.1f} s")
    if result.failed:
        _error(f"formation: {len(result.failed)} of {len(result.records)} runs failed (see {result.markdown})")
        return EXIT_FAILED
    return 0


def cmd_sweep(args) -> int:
    """``formation sweep``: 0 every run ok, 1 some run failed, 2 bad input (raised)."""
    sweep = load_sweep(args.file)
    out = args.out if args.out is not None else Path("sweeps") / args.file.stem
    check_dir(out, "--out")
    check_dir(args.fmu_dir or DEFAULT_FMU_DIR, "--fmu-dir")
    for note in sweep.warnings:
        _error(f"formation sweep: note: {note}")
    client = connect(args.scheduler) if args.scheduler else None  # a bad address fails before anything is written
    try:
        result = run_sweep(sweep, out, workers=args.workers, client=client, fmu_dir=args.fmu_dir,
                           retry_failed=args.retry_failed, progress=not args.quiet)
    except (KeyboardInterrupt, signals.Interrupted) as exc:
        _error(f"formation sweep: {exc if str(exc) else 'interrupted'}; the finished runs are in {out}/results.csv "
               "and a rerun goes on from there")
        return getattr(exc, "exit_status", EXIT_INTERRUPTED)
    finally:
        if client is not None:
            client.close()
    for line in result.summary:
        print(line)
    if result.failed or result.not_run:
        _error(f"formation: {result.failed} of {result.total} runs failed"
               + (f", {result.not_run} did not finish" if result.not_run else "")
               + f" (see {result.results_csv})")
        return EXIT_FAILED
    return 0


def cmd_bench(args) -> int:
    skip = bench.check_sections(args.skip, stop_time=args.stop_time, ipopt_steps=args.ipopt_steps)
    _scenario(args)  # a --stop-time the paper's scenario refuses (off its step grid) is bad input, found first
    say = (lambda msg: None) if args.quiet else (lambda msg: print(msg, file=sys.stderr, flush=True))
    check_file(args.out, "--out")
    check_dir(args.fmu_dir or DEFAULT_FMU_DIR, "--fmu-dir")
    fmus = build(args.fmu_dir or DEFAULT_FMU_DIR, quiet=args.quiet)
    result = bench.run_bench(fmus, stop_time=args.stop_time, ipopt_steps=args.ipopt_steps, skip=skip, say=say)
    _writing(args.out, lambda: _write_text(args.out, json.dumps(result, indent=2) + "\n"))
    for line in bench.table_lines(result):
        print(line)
    print(f"wrote {args.out}")
    return 0


def cmd_scenario(args) -> int:
    """``formation scenario show NAME`` prints a built-in scenario file; ``random`` writes a random layout
    (:func:`orchestrator.layouts.random_scenario`) to stdout or ``--out``; ``doc`` the scenario file
    reference (:mod:`orchestrator.scenario_doc`, docs/scenario.md)."""
    if args.scenario_command == "doc":
        if args.out is None:
            return scenario_doc.main([])
        check_file(args.out, "--out", new_folder=False)
        _writing(args.out, lambda: _write_text(args.out, scenario_doc.scenario_reference()))
        print(f"wrote {args.out}")
        return 0
    if args.scenario_command == "show":
        if args.name not in builtin_scenarios():
            raise UsageError(f"formation scenario show: unknown scenario {args.name!r} "
                             f"(built-in: {', '.join(builtin_scenarios())})")
        sys.stdout.write((BUILTIN_DIR / f"{args.name}.toml").read_text(encoding="utf-8"))
        return 0
    if args.out is not None:
        check_file(args.out, "--out", new_folder=False)
    text = random_text(args.seed, args.robots, args.obstacles, args.moving)
    if args.out is None:
        sys.stdout.write(text)
        return 0
    _writing(args.out, lambda: _write_text(args.out, text))
    print(f"wrote {args.out}", file=sys.stderr)
    return 0


def _write_text(path: Path, text: str) -> None:
    """Write ``text`` into ``path`` (its folder created) under a partial name, renamed when whole."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with replacing(path) as partial:
        partial.write_text(text, encoding="utf-8")


def cmd_animate(args) -> int:
    from .results.animation import AnimationInputError, animate_run  # matplotlib: only when drawing

    start = time.perf_counter()
    out = args.out if args.out is not None else args.run_dir / "run.gif"
    if args.out is not None or args.run_dir.is_dir():  # a missing run folder is animate_run's to name
        check_file(out, "--out" if args.out is not None else "--out (default RUN_DIR/run.gif)")
    try:
        path = _writing(out, lambda: animate_run(args.run_dir, args.out, fps=args.fps, speed=args.speed))
    except AnimationInputError as exc:
        raise UsageError(one_line(exc)) from None
    print(f"wrote {path} ({time.perf_counter() - start:.1f} s)")
    return 0


def _commands() -> dict:
    """Command name -> its function (looked up when called)."""
    return {"run": cmd_run, "system": cmd_system, "build": cmd_build, "report": cmd_report,
            "sweep": cmd_sweep, "bench": cmd_bench, "scenario": cmd_scenario, "animate": cmd_animate}


def main(argv=None) -> int:
    """Run one command; its exit status (module docstring).  SIGINT and SIGTERM are handled
    while it runs (:mod:`orchestrator.signals`); every error is one line on stderr."""
    with signals.handled():
        try:
            args = _parser().parse_args(argv)
            return _commands()[args.command](args)
        except (UsageError, OutputError) as exc:
            _error(exc)
            return EXIT_BAD_INPUT if isinstance(exc, UsageError) else EXIT_FAILED
        except ScenarioError as exc:
            _error(f"formation: {exc}")
            return EXIT_BAD_INPUT
        except signals.Interrupted as exc:
            _error(f"formation: {exc}")
            return exc.exit_status
        except KeyboardInterrupt:  # SIGINT where the handlers could not be installed (not the main thread)
            _error("formation: interrupted")
            return EXIT_INTERRUPTED
        except BrokenPipeError:  # the reader of stdout went away (`formation ... | head`): end quietly
            _drop_stdout()
            return EXIT_BROKEN_PIPE
        except Exception as exc:  # noqa: BLE001 -- never a traceback on the terminal (docs/robustness.md)
            if os.environ.get("FORMATION_DEBUG"):
                raise
            text = one_line(f"{type(exc).__name__}: {exc}")
            _error(f"formation: internal error: {text} (set FORMATION_DEBUG=1 to see the traceback)")
            return EXIT_FAILED


def _error(message: object) -> None:
    """Write ``message`` to stderr on one line (a line break in a path written as ``\\n``)."""
    try:
        print(single_line(message), file=sys.stderr)
    except OSError:  # stderr closed as well: the exit status says it
        pass


def _drop_stdout() -> None:
    """Point stdout at /dev/null, so that the interpreter's last flush at exit does not fail again."""
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        os.close(devnull)
    except (OSError, ValueError):
        pass


if __name__ == "__main__":
    sys.exit(main())
