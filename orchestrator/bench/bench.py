"""``formation bench``: what the product costs, measured in one run on this machine.

Printed as a table and written as JSON (``--out``, default ``bench.json``).  Nothing
here is a pass/fail test: machines are shared and noisy, so compare the ratios taken
within one run, and read ``machine.load_average`` before trusting absolute times.

Sections (JSON keys):

``controllers.<kind>``
    The paper scenario (formation term on, the disturbance on robot 1, full length)
    co-simulated with each controller through the fmpy master: ``median_ms`` /
    ``p95_ms`` of the controllers' solve time per robot-step (the ``solve_time``
    output, after each controller's first sample), and ``closed_loop_cost``: the
    NMPC's stage cost summed over the run and the robots, ``sum e'Qe + du'R du``
    with the scenario's Q and R, e the true state minus the reference, du the change
    of the commanded torque (:func:`orchestrator.bench.ipopt.closed_loop_cost`).
``end_to_end.<kind>``
    ``real_time_factor``: simulated time over the master's wall time (FMU loading,
    instantiation, initialisation and stepping; the plan is computed once per
    process, timed as ``planner.plan_s``); ``loop_real_time_factor``: over the
    stepping alone.
``nmpc_vs_ipopt``
    Our NMPC against an independent CasADi + IPOPT implementation of the same
    optimal control problem, robot 1 of the paper scenario in closed loop
    (:func:`orchestrator.bench.ipopt.compare_nmpc_ipopt`; needs ``casadi``, the
    ``bench`` extra).
``master``
    The paper's system with trivial controllers (the HoldTorque FMU, zero torque)
    exported as one SSP and stepped by our master and by libcosim (libcosimpy, in the
    ``bench`` extra).  ``us_per_fmu_step`` is the master's own cost per FMU and step: the
    stepping wall time minus the time spent inside the FMUs' functions
    (``fmi2DoStep``, and ``fmi2SetReal`` / ``fmi2GetReal`` of the connected
    variables, reported as ``do_step_us_per_fmu_step`` and
    ``transfer_us_per_fmu_step``; ``transfer_share`` is the transfers' part of the stepping
    wall time, ``values_per_step`` the Real values they move), over FMUs x steps.  libcosim's is its stepping
    wall time minus the same time inside the FMUs (the same FMUs do the same work
    and move the same connections there), over FMUs x steps.  The totals per FMU
    and step, FMU time included, are ``ours_total_us_per_fmu_step`` and
    ``libcosim_total_us_per_fmu_step``.
``scaling.<robots>``
    ``real_time_factor`` (and ``loop_real_time_factor``) with NMPC for 3, 5 and 8
    robots on a regular polygon of radius 1 m, the paper's start and goal, no
    obstacles, :data:`SCALING_STOP_TIME` s simulated.
"""
from __future__ import annotations

import importlib.util
import math
import os
import platform
import tempfile
import time
import tomllib
from dataclasses import replace
from pathlib import Path

import numpy as np

from controllers import registry
from wmr.planner import plan

from ..cosim import master as master_module
from ..cosim.interop import run_libcosim
from ..cosim.master import Master
from ..cosim.recorder import MemoryRecorder
from ..cosim.ssp import write_ssp
from ..cosim.system import build_system, controller_parameters
from ..errors import UsageError
from ..pipeline import run_scenario
from ..planning import stop_time_for
from ..scenario import BUILTIN_DIR, load_scenario, scenario_from_dict
from .ipopt import closed_loop_cost as cost

DEFAULT_OUT = Path("bench.json")
#: the controller kinds measured (controllers.registry)
KINDS = registry.kind_names()
#: the sections of the bench
SECTIONS = ("controllers", "ipopt", "master", "scaling")
SCALING_ROBOTS = (3, 5, 8)
#: simulated time of each scaling run [s] (a rate does not need the whole path)
SCALING_STOP_TIME = 20.0
#: radius of the scaling formations [m]
SCALING_RADIUS = 1.0
#: share of the master section's stepping time spent in the transfers (``transfer_share``) before
#: issue 18: 58.4 of 182.0 us per FMU and step, ``formation bench --skip controllers,ipopt,scaling``
#: on the commit before issue 18's lean transfers (load average 1.8)
TRANSFER_SHARE_BEFORE = 0.321
#: the transfers' own time per FMU and step [us] in that run (the share's numerator); the share
#: also falls or rises with the FMUs' step times, this one does not
TRANSFER_US_BEFORE = 58.4
#: targets of issue 18 (reported beside the measurements, never asserted)
TARGETS = {"nmpc_median_ms": 0.15, "nmpc_speedup_vs_ipopt": 10.0, "nmpc_cost_rel_diff": 0.01,
           "master_us_per_fmu_step": 10.0, "master_speedup_vs_libcosim": 5.0,
           "master_transfer_share": TRANSFER_SHARE_BEFORE / 2, "master_transfer_us_per_fmu_step": TRANSFER_US_BEFORE / 2,
           "paper_nmpc_real_time_factor": 40.0, "eight_robots_nmpc_real_time_factor": 10.0}


# --------------------------------------------------------------------------- options
def check_sections(skip: str, *, stop_time: float | None = None, ipopt_steps: int | None = None) -> set[str]:
    """The sections to leave out, from ``--skip`` (comma-separated); UsageError for an unknown
    section, a non-positive ``stop_time`` or ``ipopt_steps``, or a section whose optional package
    (casadi for ``ipopt``, libcosimpy for ``master``, the ``bench`` extra) is missing."""
    sections = {s.strip() for s in skip.split(",") if s.strip()}
    unknown = sections - set(SECTIONS)
    if unknown:
        raise UsageError(f"formation bench: --skip: unknown section(s) {sorted(unknown)} "
                         f"(expected {', '.join(SECTIONS)})")
    for name, value in (("--stop-time", stop_time), ("--ipopt-steps", ipopt_steps)):
        if value is not None and not (math.isfinite(value) and value > 0):
            raise UsageError(f"formation bench: {name}: expected a number > 0, got {value!r}")
    for section, package in (("ipopt", "casadi"), ("master", "libcosimpy")):
        if section not in sections and importlib.util.find_spec(package) is None:
            raise UsageError(f"formation bench: {package} is not installed: pip install '.[bench]' "
                             f"(or --skip {section})")
    return sections


# --------------------------------------------------------------------------- measurements
def run_bench(fmus: dict, *, stop_time: float | None = None, ipopt_steps: int | None = None,
              skip=(), say=print) -> dict:
    """Every section of the module docstring; returns the JSON document."""
    paper = load_scenario("paper")
    result = {"machine": _machine(), "targets": TARGETS}
    started = time.perf_counter()
    result["planner"] = {"plan_s": _time_plan(paper)}
    say(f"plan: {result['planner']['plan_s']:.2f} s")
    if "controllers" not in skip:
        result["controllers"], result["end_to_end"] = {}, {}
        for kind in KINDS:
            say(f"paper scenario, {kind} ...")
            run = _cosimulate(paper.with_overrides(controller_kind=kind), fmus, stop_time)
            result["controllers"][kind] = {k: run[k] for k in ("median_ms", "p95_ms", "closed_loop_cost",
                                                               "solver_failures", "goal_reached")}
            result["end_to_end"][kind] = {k: run[k] for k in ("real_time_factor", "loop_real_time_factor",
                                                              "simulated_s", "wall_s")}
    if "ipopt" not in skip:
        say("NMPC against CasADi + IPOPT ...")
        from .ipopt import compare_nmpc_ipopt  # casadi (optional, ~1 s to import): only for this section

        cmp = compare_nmpc_ipopt(ipopt_steps, converged=False)
        result["nmpc_vs_ipopt"] = {k: v for k, v in cmp.items() if k != "runs"}
    if "master" not in skip:
        say("master overhead: ours and libcosim on one SSP ...")
        result["master"] = master_overhead(paper, fmus, stop_time)
    if "scaling" not in skip:
        result["scaling"] = {}
        for n in SCALING_ROBOTS:
            say(f"scaling: {n} robots, nmpc ...")
            run = _cosimulate(scaling_scenario(n), fmus, SCALING_STOP_TIME)
            result["scaling"][str(n)] = {k: run[k] for k in ("real_time_factor", "loop_real_time_factor",
                                                             "median_ms", "simulated_s", "wall_s")}
    result["machine"]["load_average_after"] = _load()
    result["bench_wall_s"] = time.perf_counter() - started
    return result


def _machine() -> dict:
    return {"cpu_count": os.cpu_count(), "python": platform.python_version(), "platform": platform.platform(),
            "load_average_before": _load(),
            "blas_threads": os.environ.get("OPENBLAS_NUM_THREADS")}


def _load() -> float | None:
    try:
        return os.getloadavg()[0]
    except OSError:
        return None


def _time_plan(s) -> float:
    """Wall time of one plan of ``s`` [s] (:func:`wmr.planner.plan`, bypassing the cache)."""
    arguments = s.planner_arguments()
    start = time.perf_counter()
    plan(*arguments)
    return time.perf_counter() - start


def _cosimulate(s, fmus: dict, stop_time: float | None) -> dict:
    """One co-simulation of ``s`` through the run pipeline, in memory (no guards, nothing written)."""
    outcome = run_scenario(s, fmus, None, stop_time=_stop(s, stop_time), progress=False, guards=False)
    if not outcome.completed:
        raise RuntimeError(f"bench run of {s.controller.kind} failed: {outcome.error}")
    table, res, metrics = outcome.table, outcome.result, outcome.metrics
    simulated = float(table.time[-1] - table.time[0])
    loop = float(np.sum(res.step_wall_times))
    return {"median_ms": metrics["controller_step_ms"]["median"], "p95_ms": metrics["controller_step_ms"]["p95"],
            "closed_loop_cost": closed_loop_cost(table, s), "solver_failures": metrics["solver_failures"],
            "goal_reached": metrics["goal_reached"], "simulated_s": simulated, "wall_s": res.wall_time_s,
            "real_time_factor": simulated / res.wall_time_s, "loop_real_time_factor": simulated / loop}


def _stop(s, stop_time: float | None) -> float:
    """``stop_time`` (None: the scenario's, automatic: arrival + settle time) on the step grid [s]."""
    if stop_time is not None:
        s = s.with_overrides(stop_time=stop_time)
    return stop_time_for(s)


def closed_loop_cost(table, s) -> float:
    """``sum e'Qe + du'R du`` over the robots and the run (see the module docstring)."""
    total = 0.0
    for i, r in enumerate(s.robots, start=1):
        states = np.stack([table.column(f"{r.name}.{v}") for v in ("x", "y", "phi", "wR", "wL")], axis=1)
        refs = np.stack([table.column(f"planner.r{i}_ref_{v}[1]") for v in ("x", "y", "phi", "wR", "wL")], axis=1)
        tau = np.stack([table.column(f"{r.name}_controller.{v}") for v in ("tauR", "tauL")], axis=1)
        # the torque a robot integrates over [t_k, t_k+1]: under Jacobi the controller output
        # recorded at t_k (computed from the state at t_k-1); under Gauss-Seidel the one
        # computed from the state at t_k in the same step, recorded at t_k+1
        applied = tau[:-1] if s.simulation.stepping == "jacobi" else tau[1:]
        total += cost(states, refs, applied, s.controller.q, s.controller.r)
    return total


def hold_system(s, fmus: dict):
    """The block diagram of ``s`` with every controller replaced by the HoldTorque FMU
    (same ports and connections; the other controller's tuning parameters dropped)."""
    system = build_system(s, fmus)
    tuning = set(controller_parameters(s.controller.kind))
    controllers = {c.name for c in system.components if c.name.endswith("_controller")}
    comps = tuple(replace(c, fmu=fmus["HoldTorque"],
                          parameters={k: v for k, v in c.parameters.items() if k not in tuning})
                  if c.name in controllers else c for c in system.components)
    return replace(system, components=comps)


def master_overhead(s, fmus: dict, stop_time: float | None = None) -> dict:
    """Our master's and libcosim's own cost per FMU and step on one SSP (module docstring)."""
    stop = _stop(s, stop_time)
    system = hold_system(s, fmus)
    record = [(r.name, v) for r in s.robots for v in ("x", "y", "phi")]
    n_fmus = len(system.components)
    with tempfile.TemporaryDirectory(prefix="bench_") as tmp:
        ssp = write_ssp(Path(tmp) / "hold.ssp", system.components, system.connections,
                        s.simulation.step_size, stop, record=record)
        # ours: the same components and connections, timing every call into the FMUs
        inside = {"do_step": 0.0, "transfer": 0.0}
        patched = [(master_module._Slave, "do_step", "do_step"), (master_module._Block, "call", "transfer")]
        originals = [getattr(cls, name) for cls, name, _ in patched]
        for (cls, name, key), original in zip(patched, originals):
            setattr(cls, name, _timed(original, inside, key))
        try:
            m = Master(system.components, system.connections, s.simulation.step_size, stop,
                       stepping="jacobi", record=record)
            res = m.run(MemoryRecorder())
        finally:
            for (cls, name, _), original in zip(patched, originals):
                setattr(cls, name, original)
        steps = res.steps
        ours_loop = float(np.sum(res.step_wall_times))
        lib_times: list[float] = []
        run_libcosim(ssp, record, s.simulation.step_size, stop, step_times=lib_times)
        lib_loop = float(np.sum(lib_times))
    per = 1e6 / (n_fmus * steps)  # [us per FMU and step]
    in_fmus = inside["do_step"] + inside["transfer"]
    ours, lib = (ours_loop - in_fmus) * per, (lib_loop - in_fmus) * per
    return {"us_per_fmu_step": ours, "libcosim_us_per_fmu_step": lib, "speedup_vs_libcosim": lib / ours,
            "do_step_us_per_fmu_step": inside["do_step"] * per,
            "transfer_us_per_fmu_step": inside["transfer"] * per, "transfer_share": inside["transfer"] / ours_loop,
            "values_per_step": _values_per_step(m),
            "ours_total_us_per_fmu_step": ours_loop * per, "libcosim_total_us_per_fmu_step": lib_loop * per,
            "total_speedup_vs_libcosim": lib_loop / ours_loop,
            "fmus": n_fmus, "steps": steps, "recorded_variables": len(record)}


def _values_per_step(m: Master) -> int:
    """Real values one step of ``m`` moves: every connected input set, every exported output read."""
    return sum(len(p.inputs["Real"].vrs) + len(p.outputs["Real"].vrs) for p in m._plans.values())


def _timed(function, totals: dict, key: str):
    """``function`` with its wall time added to ``totals[key]`` [s]."""
    clock = time.perf_counter

    def wrapper(*args, **kwargs):
        began = clock()
        try:
            return function(*args, **kwargs)
        finally:
            totals[key] += clock() - began

    return wrapper


def scaling_scenario(n: int):
    """``n`` robots on a regular polygon (radius :data:`SCALING_RADIUS`) around the paper's
    virtual centre, each starting on its slot, no obstacles, NMPC."""
    doc = tomllib.loads((BUILTIN_DIR / "paper.toml").read_text())
    x0, y0, phi0 = doc["planner"]["start"]
    robots = []
    for i in range(n):
        a = 2.0 * math.pi * i / n
        ox, oy = SCALING_RADIUS * math.cos(a), SCALING_RADIUS * math.sin(a)
        px = x0 + math.cos(phi0) * ox - math.sin(phi0) * oy
        py = y0 + math.sin(phi0) * ox + math.cos(phi0) * oy
        robots.append({"name": f"robot{i + 1}", "offset": [round(ox, 6), round(oy, 6)],
                       "initial_pose": [round(px, 6), round(py, 6), phi0]})
    doc["robots"] = robots
    doc["obstacles"] = []
    doc["disturbances"] = []
    doc["controller"]["kind"] = "nmpc"
    return scenario_from_dict(doc, f"<bench: {n} robots>")


# --------------------------------------------------------------------------- report
def table_lines(r: dict) -> list[str]:
    """The measurements as a Markdown table, with the issue's targets."""
    rows = ["| quantity | measured | target |", "|---|---|---|"]

    def row(name, value, fmt, target=""):
        rows.append(f"| {name} | {'-' if value is None else format(value, fmt)} | {target} |")

    t = r.get("targets", TARGETS)
    row("plan of the paper scenario [s]", r.get("planner", {}).get("plan_s"), ".2f")
    for kind, c in r.get("controllers", {}).items():
        rows.append(f"| {kind}: solve time median / p95 [ms] | {c['median_ms']:.3f} / {c['p95_ms']:.3f} | "
                    f"{'<= ' + str(t['nmpc_median_ms']) if kind == 'nmpc' else ''} |")
        row(f"{kind}: closed-loop cost", c["closed_loop_cost"], ".1f")
    for kind, e in r.get("end_to_end", {}).items():
        rows.append(f"| {kind}: real-time factor, whole run / stepping | {e['real_time_factor']:.1f} / "
                    f"{e['loop_real_time_factor']:.1f} | {'>= ' + str(t['paper_nmpc_real_time_factor']) if kind == 'nmpc' else ''} |")
    if "nmpc_vs_ipopt" in r:
        v = r["nmpc_vs_ipopt"]
        rows.append(f"| NMPC vs CasADi + IPOPT: median [ms] | {v['ours_median_ms']:.3f} vs {v['ipopt_median_ms']:.3f} | |")
        row("NMPC vs CasADi + IPOPT: speed-up (wall)", v["speedup"], ".1f", f">= {t['nmpc_speedup_vs_ipopt']}")
        if "speedup_cpu" in v:
            row("NMPC vs CasADi + IPOPT: speed-up (CPU time)", v["speedup_cpu"], ".1f")
        row("NMPC vs CasADi + IPOPT: closed-loop cost difference [%]", 100 * v["cost_rel_diff"], "+.3f",
            f"within +-{100 * t['nmpc_cost_rel_diff']:.0f}")
    if "master" in r:
        m = r["master"]
        row("master overhead per FMU and step [us]", m["us_per_fmu_step"], ".2f", f"<= {t['master_us_per_fmu_step']}")
        row("libcosim overhead per FMU and step [us]", m["libcosim_us_per_fmu_step"], ".2f")
        row("master vs libcosim", m["speedup_vs_libcosim"], ".1f", f">= {t['master_speedup_vs_libcosim']}")
        if "transfer_share" in m:
            row("transfers' share of the master's stepping time", m["transfer_share"], ".3f",
                f"<= {t.get('master_transfer_share', float('nan')):.3f}")
            row(f"transfers per FMU and step [us] ({TRANSFER_US_BEFORE} before issue 18)", m["transfer_us_per_fmu_step"], ".1f",
                f"(half: {t.get('master_transfer_us_per_fmu_step', float('nan')):.1f})")
    for n, sc in r.get("scaling", {}).items():
        rows.append(f"| {n} robots, nmpc: real-time factor, whole run / stepping | {sc['real_time_factor']:.1f} / "
                    f"{sc['loop_real_time_factor']:.1f} | {'>= ' + str(t['eight_robots_nmpc_real_time_factor']) if n == '8' else ''} |")
    m = r.get("machine", {})
    load = lambda v: "?" if v is None else f"{v:.2f}"  # noqa: E731
    rows.append(f"\nmachine: {m.get('cpu_count')} cores, load average {load(m.get('load_average_before'))} before, "
                f"{load(m.get('load_average_after'))} after; bench {r.get('bench_wall_s', float('nan')):.0f} s")
    return rows
