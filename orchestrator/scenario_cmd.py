"""``formation scenario``: write scenario files.

``formation scenario random --seed N [--robots K] [--obstacles M] [--out FILE.toml]``
    a random layout (:func:`orchestrator.layouts.random_scenario`) as TOML, on
    stdout or into FILE;
``formation scenario show NAME``
    a built-in scenario's file (e.g. ``paper``) as it is.

Bad options exit with status 2 and one line (``UsageError``); nothing is written then.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from .scenario import MAX_OBSTACLES, MAX_ROBOTS, BUILTIN_DIR, builtin_scenarios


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


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The sub-commands ``random`` and ``show`` and their options."""
    sub = parser.add_subparsers(dest="scenario_command", required=True, metavar="{random,show}")
    rand = sub.add_parser("random", help="a random obstacle layout as a scenario file (TOML)")
    rand.add_argument("--seed", type=_count(0, None), required=True, help="seed of the layout (integer >= 0)")
    rand.add_argument("--robots", type=_count(1, MAX_ROBOTS), default=3,
                      help=f"number of robots, 1 to {MAX_ROBOTS} (default 3: the paper's formation)")
    rand.add_argument("--obstacles", type=_count(0, MAX_OBSTACLES),
                      help=f"number of obstacles, 0 to {MAX_OBSTACLES} (default: 2 to 6, drawn)")
    rand.add_argument("--out", type=Path, metavar="FILE.toml", help="write here instead of stdout")
    show = sub.add_parser("show", help="print a built-in scenario file (TOML)")
    show.add_argument("name", help="built-in scenario: " + ", ".join(builtin_scenarios()))


def random_text(seed: int, robots: int, obstacles: int | None) -> str:
    """The TOML text of :func:`~orchestrator.layouts.random_scenario`, with a header naming it."""
    import tomli_w

    from .layouts import random_scenario

    options = f"--seed {seed} --robots {robots}" + ("" if obstacles is None else f" --obstacles {obstacles}")
    header = f"# Random layout: formation scenario random {options}\n\n"
    return header + tomli_w.dumps(random_scenario(seed, robots, obstacles))


def command(args) -> int:
    from .cli import UsageError

    if args.scenario_command == "show":
        if args.name not in builtin_scenarios():
            raise UsageError(f"formation scenario show: unknown scenario {args.name!r} "
                             f"(built-in: {', '.join(builtin_scenarios())})")
        sys.stdout.write((BUILTIN_DIR / f"{args.name}.toml").read_text(encoding="utf-8"))
        return 0
    text = random_text(args.seed, args.robots, args.obstacles)
    if args.out is None:
        sys.stdout.write(text)
        return 0
    try:
        args.out.write_text(text, encoding="utf-8")
    except OSError as exc:
        raise UsageError(f"formation scenario random: --out {args.out}: expected a file that can be written "
                         f"({exc.strerror or exc})") from None
    print(f"wrote {args.out}", file=sys.stderr)
    return 0
