"""Speed-up of ``formation sweep`` with the number of workers.

``python -m orchestrator.sweep_bench [FILE] [--workers 1,2] [--repeat N] [--out DIR]`` runs the
same sweep (default ``examples/sweep_16.toml``) from scratch on a new LocalCluster for every
worker count, back to back (``--repeat`` alternates them N times), and prints for each: the wall
time of the whole call (cluster start to cluster closed, what a user waits), the sum of the runs'
task times, how busy the machine's cores were just before it started (other processes), and the
speed-up over the first worker count.  It also checks that every repetition gave the same metrics
(wall-clock columns excluded).  Results go to ``DIR/bench.json`` (default ``sweeps/bench``).
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import time
from pathlib import Path

from .sweep import load_sweep, run_sweep
from .sweep_results import WALL_CLOCK_COLUMNS, read_results

DEFAULT_FILE = Path(__file__).resolve().parent.parent / "examples" / "sweep_16.toml"


def cpu_busy(seconds: float = 2.0) -> float:
    """Fraction of all cores' time spent busy over the next ``seconds`` [0..1] (/proc/stat)."""
    def sample():
        with open("/proc/stat", encoding="ascii") as f:
            values = [int(v) for v in f.readline().split()[1:]]
        idle = values[3] + values[4]
        return sum(values), idle

    total0, idle0 = sample()
    time.sleep(seconds)
    total1, idle1 = sample()
    return 1.0 - (idle1 - idle0) / max(total1 - total0, 1)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m orchestrator.sweep_bench", description=__doc__.splitlines()[0])
    ap.add_argument("file", nargs="?", type=Path, default=DEFAULT_FILE)
    ap.add_argument("--workers", default="1,2", help="comma-separated worker counts (default 1,2)")
    ap.add_argument("--repeat", type=int, default=1, help="alternate the worker counts this many times")
    ap.add_argument("--out", type=Path, default=Path("sweeps") / "bench")
    ap.add_argument("--fmu-dir", type=Path, default=Path("build") / "fmus")
    args = ap.parse_args(argv)
    counts = [int(w) for w in args.workers.split(",")]
    from fmus.build import build_fmus

    fmus = build_fmus(args.fmu_dir)
    sweep = load_sweep(args.file)
    records = []
    reference = None
    for rep in range(args.repeat):
        for n in counts:
            out = args.out / f"w{n}_r{rep}"
            if out.exists():
                shutil.rmtree(out)
            busy = cpu_busy()
            load = os.getloadavg()[0]
            result = run_sweep(sweep, out, workers=n, fmus=fmus, progress=False)
            header, rows = read_results(out / "results.csv")
            task_sum = sum(float(r["task_wall_s"]) for r in rows if r.get("task_wall_s"))
            keep = [c for c in header if c not in WALL_CLOCK_COLUMNS]
            metrics = {r["run_id"]: [r[c] for c in keep] for r in rows}
            reference = reference or metrics
            record = {"workers": n, "repeat": rep, "wall_s": result.wall_time_s, "task_sum_s": task_sum,
                      "ok": result.ok, "failed": result.failed, "busy_before": busy, "loadavg_before": load,
                      "identical_metrics": metrics == reference}
            records.append(record)
            print(f"workers {n} (repeat {rep}): wall {result.wall_time_s:.1f} s, sum of task times {task_sum:.1f} s, "
                  f"{result.ok} ok / {result.failed} failed; cores busy before {busy:.0%} (load {load:.2f}); "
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
