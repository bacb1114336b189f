"""Drive built FMUs through fmpy's ``FMU2Slave`` (test helper, not a test module).

:class:`Instance` is one FMU instance with ``loggingOn`` and a logger that keeps
``(status, message)`` pairs (fmpy's printf-style logger proxy is not used:
pythonfmu passes messages as the format, and tracebacks may hold ``%``).
:class:`SystemDriver` steps a :class:`orchestrator.cosim.system.System` Jacobi-style,
as the master does, and saves, serialises and restores the FMU state of every
instance.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
from fmpy import calloc, extract, free, read_model_description
from fmpy.fmi1 import FMICallException
from fmpy.fmi2 import (FMU2Slave, fmi2CallbackAllocateMemoryTYPE, fmi2CallbackFreeMemoryTYPE,
                       fmi2CallbackFunctions, fmi2CallbackLoggerTYPE)

OK, DISCARD, ERROR, FATAL = 0, 2, 3, 4

_models: dict[Path, object] = {}
_unzipped: dict[tuple[Path, Path], str] = {}


def model(fmu: Path):
    """The FMU's model description (read once)."""
    fmu = Path(fmu).resolve()
    if fmu not in _models:
        _models[fmu] = read_model_description(str(fmu))
    return _models[fmu]


def unzipped(fmu: Path, root: Path) -> str:
    """The FMU extracted under ``root`` (once per FMU and root)."""
    key = (Path(fmu).resolve(), Path(root))
    if key not in _unzipped:
        _unzipped[key] = extract(str(fmu), unzipdir=str(Path(root) / Path(fmu).stem))
    return _unzipped[key]


class Instance:
    """One instantiated FMU (``loggingOn``), its variables by name and its log."""

    def __init__(self, fmu: Path, root: Path, name: str):
        self.md = model(fmu)
        self.var = {v.name: v for v in self.md.modelVariables}
        self.vr = {n: v.valueReference for n, v in self.var.items()}
        self.messages: list[tuple[int, str]] = []
        self.fmu = FMU2Slave(guid=self.md.guid, unzipDirectory=unzipped(fmu, root),
                             modelIdentifier=self.md.coSimulation.modelIdentifier, instanceName=name)
        self._callbacks = fmi2CallbackFunctions()
        self._callbacks.logger = fmi2CallbackLoggerTYPE(
            lambda env, inst, status, cat, msg: self.messages.append((status, msg.decode("utf-8", "replace"))))
        self._callbacks.allocateMemory = fmi2CallbackAllocateMemoryTYPE(calloc)
        self._callbacks.freeMemory = fmi2CallbackFreeMemoryTYPE(free)
        self.fmu.instantiate(callbacks=self._callbacks, loggingOn=True)
        self.freed = False

    def call(self, method: str, *args) -> tuple[int, object]:
        """``(status, result)`` of an fmpy method (status from its FMICallException, if any)."""
        try:
            return OK, getattr(self.fmu, method)(*args)
        except FMICallException as exc:
            return exc.status, None

    def set(self, values: dict) -> int:
        """Set variables by name with the setter of their type; the worst status."""
        worst = OK
        for name, value in values.items():
            kind = self.var[name].type
            setter = {"Real": "setReal", "Integer": "setInteger", "Boolean": "setBoolean",
                      "String": "setString"}[kind]
            worst = max(worst, self.call(setter, [self.vr[name]], [value])[0])
        return worst

    def initialise(self, parameters: dict) -> None:
        """setupExperiment(0), enterInitializationMode, the parameters, exitInitializationMode."""
        self.fmu.setupExperiment(startTime=0.0)
        self.fmu.enterInitializationMode()
        assert self.set(parameters) == OK
        self.fmu.exitInitializationMode()

    def reals(self, names) -> list[float]:
        return self.fmu.getReal([self.vr[n] for n in names])

    def errors(self) -> list[str]:
        return [m for s, m in self.messages if s >= ERROR]

    def free(self) -> None:
        if not self.freed:
            self.call("terminate")
            self.fmu.freeInstance()
            self.freed = True


class SystemDriver:
    """The components of a system on :class:`Instance`\\ s, stepped Jacobi-style.

    Parameters
    ----------
    system : orchestrator.cosim.system.System
    root : Path  where the FMUs are extracted
    suffix : str  appended to the instance names
    initialise : bool  set the parameters and leave initialisation mode (else only instantiate)
    """

    def __init__(self, system, root: Path, suffix: str = "", initialise: bool = True):
        self.system = system
        self.inst = {c.name: Instance(c.fmu, root, c.name + suffix) for c in system.components}
        if initialise:
            for c in system.components:
                self.inst[c.name].initialise(dict(c.parameters))
        self.outputs = {}  # name -> (Real output names, Integer/Boolean output names)
        for name, inst in self.inst.items():
            outs = [v for v in inst.md.modelVariables if v.causality == "output"]
            self.outputs[name] = ([v.name for v in outs if v.type == "Real"],
                                  [v.name for v in outs if v.type in ("Integer", "Boolean")])
        self.wiring = {name: ([], []) for name in self.inst}  # dst -> (dst vrs, (src, index))
        for c in system.connections:
            dst_vrs, sources = self.wiring[c.dst]
            dst_vrs.append(self.inst[c.dst].vr[c.dst_var])
            sources.append((c.src, self.outputs[c.src][0].index(c.src_var)))
        self.values: dict[str, np.ndarray] = {}
        self.discrete: dict[str, list] = {}

    def read(self) -> None:
        for name, inst in self.inst.items():
            reals, others = self.outputs[name]
            self.values[name] = np.array(inst.reals(reals))
            self.discrete[name] = [inst.fmu.getInteger([inst.vr[n]])[0] if inst.var[n].type == "Integer"
                                   else inst.fmu.getBoolean([inst.vr[n]])[0] for n in others]

    def step(self, t: float, h: float) -> None:
        """Inputs from the last outputs, every instance steps, outputs read (Jacobi)."""
        for name, (vrs, sources) in self.wiring.items():
            if vrs:
                self.inst[name].fmu.setReal(vrs, [float(self.values[s][i]) for s, i in sources])
        for inst in self.inst.values():
            inst.fmu.doStep(currentCommunicationPoint=t, communicationStepSize=h)
        self.read()

    def snapshot(self, exclude=("solve_time",)) -> dict:
        """Every output of every instance (Real outputs named in ``exclude`` left out)."""
        out = {}
        for name in self.inst:
            reals = self.outputs[name][0]
            keep = [i for i, n in enumerate(reals) if n not in exclude]
            out[name] = (self.values[name][keep].tolist(), list(self.discrete[name]))
        return out

    def run(self, k0: int, k1: int, h: float) -> list[dict]:
        """Steps k0..k1-1; the snapshot after each."""
        rows = []
        for k in range(k0, k1):
            self.step(k * h, h)
            rows.append(self.snapshot())
        return rows

    def get_states(self) -> dict:
        return {name: inst.fmu.getFMUstate() for name, inst in self.inst.items()}

    def set_states(self, states: dict) -> None:
        for name, inst in self.inst.items():
            inst.fmu.setFMUstate(states[name])
        self.read()

    def serialize(self, states: dict) -> dict:
        return {name: self.inst[name].fmu.serializeFMUstate(st) for name, st in states.items()}

    def deserialize(self, blobs: dict) -> dict:
        return {name: self.inst[name].fmu.deSerializeFMUstate(b) for name, b in blobs.items()}

    def free_states(self, states: dict) -> None:
        for name, st in states.items():
            self.inst[name].fmu.freeFMUstate(st)

    def errors(self) -> dict:
        return {name: inst.errors() for name, inst in self.inst.items() if inst.errors()}

    def free(self) -> None:
        for inst in self.inst.values():
            inst.free()
