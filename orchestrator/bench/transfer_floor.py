"""What the transfers of a pythonfmu FMU cost, and how much of it is pythonfmu's own C layer.

``python -m orchestrator.bench.transfer_floor [--fmu-dir DIR] [--bench FILE] [--repeat N]``

Loads the HoldTorque FMU (the controller interface: about a thousand Real inputs, a hundred outputs)
in this process through fmpy and times, for 1 to 200 values per call:

- ``fmi2SetReal`` / ``fmi2GetReal`` called through the FMU's binary, as the master calls them
  (ctypes, arguments bound once, the GIL held);
- the slave's Python ``set_real`` / ``get_real`` called directly with the same lists (what
  pythonfmu's C layer calls: our code, :mod:`fmus.base`).

The difference is pythonfmu's C layer: per call it takes the GIL, builds a Python list of the
references and one of the values (``Py_BuildValue`` per value), calls the method and reads the
floats back.  A straight line through the timings gives each part's cost per call and per value.

With ``--bench FILE`` (a ``formation bench`` JSON, default ``bench.json`` when it exists) it also
prints the least ``master.transfer_share`` that C layer allows on the paper's system: its cost for
the values and calls one step of the bench's master section moves, over that plus the FMUs' steps
and the master's own time as measured there (both unchanged), i.e. the share if our Python code in
the transfers cost nothing.  Nothing is asserted: this is a measurement.
"""
from __future__ import annotations

import argparse
import ctypes
import gc
import json
import sys
import time
from pathlib import Path

import numpy as np
from fmpy import extract, read_model_description
from fmpy.fmi2 import FMU2Slave
from pythonfmu import Fmi2Slave

from ..cosim.build import DEFAULT_FMU_DIR, build
from ..cosim.master import Master
from ..errors import EXIT_BAD_INPUT, OneLineParser, UsageError
from ..scenario import load_scenario
from .bench import hold_system

COUNTS = (1, 10, 50, 100, 200)
DEFAULT_BENCH = Path("bench.json")


def _slave(component) -> object:
    """The pythonfmu slave object fmpy's instance ``component`` runs (found among the live objects)."""
    found = [o for o in gc.get_objects() if isinstance(o, Fmi2Slave) and o.instance_name == component]
    if len(found) != 1:
        raise RuntimeError(f"expected one pythonfmu slave named {component!r}, found {len(found)}")
    return found[0]


def _per_call(function, repeat: int) -> float:
    """Median over 5 rounds of the mean wall time of ``function()`` over ``repeat`` calls [us]."""
    for _ in range(min(200, repeat)):
        function()
    rounds = []
    for _ in range(5):
        start = time.perf_counter()
        for _ in range(repeat):
            function()
        rounds.append((time.perf_counter() - start) / repeat * 1e6)
    return float(np.median(rounds))


def measure(fmu_path: Path, repeat: int = 2000) -> dict:
    """Timings of :data:`COUNTS` values per call through the binary and in Python, and the fitted
    per-call and per-value costs of pythonfmu's C layer (``c_layer``) [us]."""
    md = read_model_description(str(fmu_path))
    unzip = extract(str(fmu_path))
    name = "transfer_floor"
    fmu = FMU2Slave(guid=md.guid, unzipDirectory=unzip, modelIdentifier=md.coSimulation.modelIdentifier,
                    instanceName=name)
    fmu.instantiate()
    try:
        fmu.setupExperiment(startTime=0.0)
        fmu.enterInitializationMode()
        fmu.exitInitializationMode()
        slave = _slave(name)
        reals = [v for v in md.modelVariables if v.type == "Real"]
        refs = {"set": [v.valueReference for v in reals if v.causality == "input"],
                "get": [v.valueReference for v in reals if v.causality == "output"]}
        library = ctypes.PyDLL(fmu.dll._name, handle=fmu.dll._handle)
        rows = []
        for kind, c_name, method in (("set", "fmi2SetReal", slave.set_real), ("get", "fmi2GetReal", slave.get_real)):
            function = library[c_name]
            function.restype = ctypes.c_int
            for n in COUNTS:
                if n > len(refs[kind]):
                    continue
                vrs = refs[kind][:n]
                values = (ctypes.c_double * n)(*([0.0] * n))
                args = (ctypes.c_void_p(fmu.component), (ctypes.c_uint * n)(*vrs), ctypes.c_size_t(n), values)
                if function(*args) != 0:
                    raise RuntimeError(f"{c_name} of {n} values failed")
                through = _per_call(lambda: function(*args), repeat)
                py_args = (list(vrs), [0.0] * n) if kind == "set" else (list(vrs),)
                python = _per_call(lambda: method(*py_args), repeat)
                rows.append({"kind": kind, "values": n, "binary_us": through, "python_us": python,
                             "c_layer_us": through - python})
    finally:
        fmu.terminate()
        fmu.freeInstance()
    fits = {}
    for kind in ("set", "get"):
        mine = [r for r in rows if r["kind"] == kind]
        slope, intercept = np.polyfit([r["values"] for r in mine], [r["c_layer_us"] for r in mine], 1)
        fits[kind] = {"per_call_us": float(intercept), "per_value_us": float(slope)}
    return {"rows": rows, "c_layer": fits}


def floor_share(fits: dict, bench: dict, sets: int, gets: int, calls: dict) -> dict:
    """The transfer share if only pythonfmu's C layer cost anything: its cost for ``sets`` and
    ``gets`` values in ``calls['set']`` and ``calls['get']`` calls per step over the FMUs' steps
    and the master's own time of ``bench['master']`` (per FMU and step) plus that cost."""
    m = bench["master"]
    fmus = m["fmus"]
    c_layer = (sets * fits["set"]["per_value_us"] + calls["set"] * fits["set"]["per_call_us"]
               + gets * fits["get"]["per_value_us"] + calls["get"] * fits["get"]["per_call_us"]) / fmus
    rest = m["do_step_us_per_fmu_step"] + m["us_per_fmu_step"]
    return {"c_layer_us_per_fmu_step": c_layer, "share_floor": c_layer / (c_layer + rest),
            "measured_share": m["transfer_share"], "measured_transfer_us_per_fmu_step": m["transfer_us_per_fmu_step"]}


def paper_transfers(fmus: dict) -> tuple[int, int, dict]:
    """Real values set and got, and set and get calls, in one step of the bench's master section
    (the paper's system with HoldTorque controllers)."""
    paper = load_scenario("paper")
    system = hold_system(paper, fmus)
    m = Master(system.components, system.connections, paper.simulation.step_size, 1.0, stepping="jacobi")
    sets = sum(len(p.inputs["Real"].vrs) for p in m._plans.values())
    gets = sum(len(p.outputs["Real"].vrs) for p in m._plans.values())
    calls = {"set": sum(1 for p in m._plans.values() if len(p.inputs["Real"].vrs)),
             "get": sum(1 for p in m._plans.values() if len(p.outputs["Real"].vrs))}
    return sets, gets, calls


def main(argv=None) -> int:
    parser = OneLineParser(prog="python -m orchestrator.bench.transfer_floor", description=__doc__.split("\n")[0])
    parser.add_argument("--fmu-dir", type=Path, default=DEFAULT_FMU_DIR, help="where FMUs are built")
    parser.add_argument("--bench", type=Path, default=None,
                        help=f"a formation bench JSON for the share floor (default {DEFAULT_BENCH} if it exists)")
    parser.add_argument("--repeat", type=int, default=2000, help="calls per timing round (default 2000)")
    try:
        a = parser.parse_args(argv)
        if a.repeat < 1:
            raise UsageError(f"--repeat: expected a number >= 1, got {a.repeat}")
        bench_file = a.bench if a.bench is not None else (DEFAULT_BENCH if DEFAULT_BENCH.is_file() else None)
        bench = None
        if bench_file is not None:
            try:
                bench = json.loads(Path(bench_file).read_text())
                bench["master"]["transfer_share"]
            except (OSError, ValueError, KeyError, TypeError) as exc:
                raise UsageError(f"--bench {bench_file}: not a formation bench JSON with a master section ({exc})")
    except UsageError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    fmus = build(a.fmu_dir, quiet=True)
    result = measure(fmus["HoldTorque"], a.repeat)
    print("| call | values | through the binary [us] | our Python [us] | pythonfmu's C layer [us] |")
    print("|---|---|---|---|---|")
    for r in result["rows"]:
        print(f"| {r['kind']} | {r['values']} | {r['binary_us']:.2f} | {r['python_us']:.2f} | {r['c_layer_us']:.2f} |")
    for kind, f in result["c_layer"].items():
        print(f"C layer, {kind}: {f['per_call_us']:.2f} us per call + {f['per_value_us'] * 1e3:.1f} ns per value")
    if bench is not None:
        sets, gets, calls = paper_transfers(fmus)
        fl = floor_share(result["c_layer"], bench, sets, gets, calls)
        print(f"paper system, one step: {sets} values set in {calls['set']} calls, {gets} got in {calls['get']} calls")
        print(f"C layer alone: {fl['c_layer_us_per_fmu_step']:.1f} us per FMU and step "
              f"(measured transfers: {fl['measured_transfer_us_per_fmu_step']:.1f})")
        print(f"least transfer share with {bench_file}'s FMU steps and master: {fl['share_floor']:.3f} "
              f"(measured there: {fl['measured_share']:.3f})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
