"""Speed-up of ``formation sweep`` with the number of workers.

``python -m orchestrator.bench.sweep_bench [FILE] [--workers 1,2] [--repeat N] [--wait-idle S] [--out DIR]``
runs the same sweep (default ``examples/sweep_16.toml``) from scratch on a new LocalCluster for
every worker count, back to back (``--repeat`` alternates them N times), and prints for each: the
wall time of the whole call (cluster start to cluster closed, what a user waits), the sum of the
runs' task times, how busy the cores were just before it started, how much CPU time other
processes took while it ran (the machine's busy time less this process tree's: a busy machine
makes the numbers meaningless; ``--wait-idle S`` waits up to S seconds for idle cores before each
measurement), and the speed-up over the first worker count.  It also checks that every repetition
gave the same metrics (wall-clock columns excluded).  Results go to ``DIR/bench.json`` (default
``sweeps/bench``).
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import time
from pathlib import Path

from ..cosim.build import DEFAULT_FMU_DIR, build
from ..studies.sweep.results import WALL_CLOCK_COLUMNS, read_results
from ..studies.sweep.run import run_sweep
from ..studies.sweep.spec import load_sweep

DEFAULT_FILE = Path(__file__).resolve().parents[2] / "examples" / "sweep_16.toml"


def _cpu_sample() -> tuple[int, int]:
    """(all jiffies, idle jiffies) summed over the cores, from /proc/stat."""
    with open("/proc/stat", encoding="ascii") as f:
        values = [int(v) for v in f.readline().split()[1:]]
    return sum(values), values[3] + values[4]


def cpu_busy(seconds: float = 2.0) -> float:
    """Fraction of all cores' time spent busy over the next ``seconds`` [0..1] (/proc/stat)."""
    total0, idle0 = _cpu_sample()
    time.sleep(seconds)
    total1, idle1 = _cpu_sample()
    return 1.0 - (idle1 - idle0) / max(total1 - total0, 1)


def wait_idle(limit_s: float, threshold: float = 0.1) -> float:
    """Wait until the cores are less than ``threshold`` busy for three 2-s samples in a row,
    at most ``limit_s`` [s]; return the last sample."""
    deadline = time.monotonic() + limit_s
    quiet, busy = 0, cpu_busy()
    while time.monotonic() < deadline:
        quiet = quiet + 1 if busy < threshold else 0
        if quiet >= 3:
            break
        busy = cpu_busy()
    return busy


def _busy_core_seconds() -> float:
    total, idle = _cpu_sample()
    return (total - idle) / os.sysconf("SC_CLK_TCK")


def _own_cpu_seconds() -> float:
    """CPU time of this process and its reaped children (the cluster's workers) [s]."""
    me, children = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return me.ru_utime + me.ru_stime + children.ru_utime + children.ru_stime


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m orchestrator.bench.sweep_bench", description=__doc__.splitlines()[0])
    ap.add_argument("file", nargs="?", type=Path, default=DEFAULT_FILE)
    ap.add_argument("--workers", default="1,2", help="comma-separated worker counts (default 1,2)")
    ap.add_argument("--repeat", type=int, default=1, help="alternate the worker counts this many times")
    ap.add_argument("--out", type=Path, default=Path("sweeps") / "bench")
    ap.add_argument("--fmu-dir", type=Path, default=DEFAULT_FMU_DIR)
    ap.add_argument("--wait-idle", type=float, default=0.0, metavar="S",
                    help="before each measurement wait (at most S seconds) until the cores are idle")
    args = ap.parse_args(argv)
    counts = [int(w) for w in args.workers.split(",")]
    fmus = build(args.fmu_dir, quiet=True)
    sweep = load_sweep(args.file)
    records = []
    reference = None
    for rep in range(args.repeat):
        for n in counts:
            out = args.out / f"w{n}_r{rep}"
            if out.exists():
                shutil.rmtree(out)
            busy = wait_idle(args.wait_idle) if args.wait_idle else cpu_busy()
            load = os.getloadavg()[0]
            machine0, own0 = _busy_core_seconds(), _own_cpu_seconds()
            result = run_sweep(sweep, out, workers=n, fmus=fmus, progress=False)
            others = max(0.0, (_busy_core_seconds() - machine0) - (_own_cpu_seconds() - own0))
            header, rows = read_results(out / "results.csv")
            task_sum = sum(float(r["task_wall_s"]) for r in rows if r.get("task_wall_s"))
            keep = [c for c in header if c not in WALL_CLOCK_COLUMNS]
            metrics = {r["run_id"]: [r[c] for c in keep] for r in rows}
            reference = reference or metrics
            record = {"workers": n, "repeat": rep, "wall_s": result.wall_time_s, "task_sum_s": task_sum,
                      "ok": result.ok, "failed": result.failed, "busy_before": busy, "loadavg_before": load,
                      "other_processes_cpu_s": others,
                      "identical_metrics": metrics == reference}
            records.append(record)
            print(f"workers {n} (repeat {rep}): wall {result.wall_time_s:.1f} s, sum of task times {task_sum:.1f} s, "
                  f"{result.ok} ok / {result.failed} failed; cores busy before {busy:.0%} (load {load:.2f}), "
                  f"other processes used {others:.1f} CPU s during it; "
                  f"metrics identical to the first: {record['identical_metrics']}", flush=True)
    base = [r["wall_s"] for r in records if r["workers"] == counts[0]]
    summary = {}
    for n in counts:
        walls = [r["wall_s"] for r in records if r["workers"] == n]
        summary[n] = {"wall_s": walls, "best_wall_s": min(walls), "speedup_best": min(base) / min(walls)}
        print(f"workers {n}: best wall {min(walls):.1f} s, speed-up over {counts[0]} worker(s) "
              f"{min(base) / min(walls):.2f}x")
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "bench.json").write_text(json.dumps({"file": str(args.file), "runs": len(sweep.runs),
                                                     "cpu_count": os.cpu_count(), "records": records,
                                                     "summary": summary}, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
