"""Random sequences of FMI calls on every FMU, through fmpy (docs/robustness.md, "FMU calls").

For every FMU of ``fmus/*_fmu.py``, a process of its own (so that a crash fails
the test instead of killing pytest) runs seeded random sequences of calls on
fresh instances: ``fmi2SetReal/Integer/Boolean`` and the getters with valid,
unknown and wrong-type value references and values such as NaN, +-inf,
+-1e300 and 5e-324; ``fmi2DoStep`` with good, zero, negative, NaN, infinite
and huge step sizes and times; the life-cycle calls in any order
(``SetupExperiment``, ``Enter/ExitInitializationMode``, ``Terminate``,
``Reset``); and ``fmi2Get/Set/Free/Serialize/DeSerializeFMUstate`` with
saved, freed-then-replaced and garbage states.  Checked after every call:

* the process survives, and no call returns fmi2Error or fmi2Fatal
  (pythonfmu 0.7.0 cannot return fmi2Error; fatal would mean an exception
  escaped into pythonfmu);
* every fmi2Discard comes with an fmi2Error-level log message (its reason);
* every call that must be refused (a non-finite value, an unknown or
  wrong-type reference, setting an output, setting a fixed parameter after
  initialisation, a bad step size, a step before initialisation or after
  fmi2Terminate) logs an fmi2Error-level message, and a doStep that must be
  discarded is;
* no input or parameter ever holds a non-finite value, and after every
  fmi2OK step every Real output is finite.

Instances are freed at the end of each sequence (never after fmi2Fatal).
Run one FMU by hand: ``python tests/test_fuzz_fmus.py FMU.fmu SEED SEQUENCES CALLS DIR``.
"""
from __future__ import annotations

import json
import math
import os
import random
import subprocess
import sys
from pathlib import Path

import pytest

TESTS = Path(__file__).resolve().parent
SEED = 20240601
SEQUENCES, CALLS = 20, 40
OK, DISCARD, ERROR, FATAL = 0, 2, 3, 4

REALS = [0.0, 1.0, -1.0, 0.05, 0.25, 3.7, -2.5, math.nan, math.inf, -math.inf, 1e300, -1e300, 1e-300, 5e-324]
INTS = [0, 1, 2, -1, 3, 7, 20, 2**31 - 1, -(2**31)]
EXTREMES = [1e300, -1e300, 1e-300, 5e-324, 1e6, -1e6, 0.0]
STEPS = [math.nan, math.inf, -math.inf, 0.0, -0.05, 1e300, 1e-300, 10.0, 61.0]
TIMES = [-1.0, math.nan, math.inf, 1e300]
UNKNOWN_VR = 987654321


# =========================================================================== the worker
class Fuzzer:
    """One FMU, fuzzed sequence by sequence; ``violations`` collects broken invariants."""

    def __init__(self, fmu: Path, root: Path, seed: int):
        from fmi_driver import model

        self.fmu, self.root, self.rng = fmu, root, random.Random(seed)
        self.md = model(fmu)
        self.vars = list(self.md.modelVariables)
        self.by_vr = {v.valueReference: v for v in self.vars}
        self.real_io = [v for v in self.vars if v.type == "Real" and v.causality in ("input", "parameter")]
        self.real_out = [v for v in self.vars if v.type == "Real" and v.causality == "output"]
        self.inputs = [v for v in self.vars if v.type == "Real" and v.causality == "input"]
        self.parameters = [v for v in self.vars if v.type == "Real" and v.causality == "parameter"]
        self.max_step = 60.0 if self.md.modelName == "Robot" else math.inf
        # the planner plans in setup: some finite parameter values make wmr's planner run for
        # minutes or exhaust memory (docs/robustness.md, "Known limits"), so its parameters are
        # fuzzed through single calls only
        self.flood_parameters = self.md.modelName != "Planner"
        self.violations: list[dict] = []
        self.counts = {"calls": 0, "discarded": 0, "refused": 0, "fatal": 0}
        self.log_line = ""

    # -- the model of the instance ---------------------------------------------------------
    def reset_model(self) -> None:
        self.mode = "instantiated"  # or "initialisation", "step", "terminated", None (unknown)
        self.unusable = False
        self.pending = False

    def violation(self, what: str, status=None, messages=()) -> None:
        self.violations.append({"call": self.log_line, "what": what, "status": status,
                                "messages": [m[:300] for m in messages][-3:]})

    # -- random calls ---------------------------------------------------------------------
    def vrs(self, var_type: str) -> list[int]:
        rng = self.rng
        pool = [v for v in self.vars if v.type == var_type]
        refs = [rng.choice(pool).valueReference for _ in range(rng.randint(1, 3))] if pool else []
        if rng.random() < 0.2 or not refs:
            refs.append(rng.choice([UNKNOWN_VR, rng.choice(self.vars).valueReference]))
        return refs

    def must_refuse_set(self, refs, values, var_type: str) -> bool:
        """Whether FMI 2.0 (and fmus/base.py) refuse this set call in the current mode: a set
        is allowed before initialisation on inputs and exact or approx variables, in
        initialisation mode on inputs and exact ones, when stepping on inputs and tunable
        parameters, after fmi2Terminate never."""
        for vr, value in zip(refs, values):
            v = self.by_vr.get(vr)
            if v is None or v.type != var_type or (var_type == "Real" and not math.isfinite(value)):
                return True
            initial = v.initial or _DEFAULT_INITIAL.get(v.causality)
            allowed = {"instantiated": v.causality == "input" or initial in ("exact", "approx"),
                       "initialisation": v.causality == "input" or initial == "exact",
                       "step": v.causality == "input" or (v.causality == "parameter" and v.variability == "tunable"),
                       "terminated": False}[self.mode]
            if not allowed:
                return True
        return False

    def run_call(self, inst) -> None:
        rng = self.rng
        kind = rng.choices(["set", "flood", "get", "step", "life", "state"], weights=[30, 5, 15, 35, 8, 7])[0]
        if kind == "flood" and self.inputs:  # every input at once, some at finite extremes
            refs = [v.valueReference for v in self.inputs]
            values = [rng.choice(EXTREMES) if rng.random() < 0.2 else rng.uniform(-3, 3) for _ in refs]
            self.call(inst, "setReal", (refs, values), must_log=self.mode == "terminated", refusal=True)
        elif kind == "set":
            var_type = rng.choices(["Real", "Integer", "Boolean"], weights=[70, 20, 10])[0]
            refs = self.vrs(var_type)
            if var_type == "Real":
                values = [rng.choice(REALS) if rng.random() < 0.5 else rng.uniform(-3, 3) for _ in refs]
            elif var_type == "Integer":
                values = [rng.choice(INTS) for _ in refs]
            else:
                values = [rng.random() < 0.5 for _ in refs]
            refuse = self.mode is not None and self.must_refuse_set(refs, values, var_type)
            value_level = any(self.by_vr.get(vr) is None or self.by_vr[vr].type != var_type
                              or (var_type == "Real" and not math.isfinite(x)) for vr, x in zip(refs, values))
            self.call(inst, f"set{var_type}", (refs, values), must_log=refuse or value_level, refusal=True)
        elif kind == "get":
            var_type = rng.choice(["Real", "Integer", "Boolean"])
            refs = self.vrs(var_type)
            bad = any(self.by_vr.get(vr) is None or self.by_vr[vr].type != var_type for vr in refs)
            self.call(inst, f"get{var_type}", (refs,), must_log=bad, refusal=True)
        elif kind == "step":
            h = 0.05 if rng.random() < 0.6 else rng.choice(STEPS)
            t = self.t if rng.random() < 0.85 else rng.choice(TIMES)
            bad = not (math.isfinite(t) and math.isfinite(h) and 0 < h <= self.max_step)
            must_discard = self.mode is not None and (bad or self.mode != "step" or self.unusable or self.pending)
            status = self.call(inst, "doStep", (t, h), must_discard=must_discard or (self.mode is not None and bad))
            if self.mode is not None:
                self.pending = False
            if status == OK:
                self.t = t + h if math.isfinite(t + h) else self.t
                self.check_outputs(inst)
        elif kind == "life":
            self.life_call(inst)
        else:
            self.state_call(inst)
        self.check_stored(inst)

    def life_call(self, inst) -> None:
        name = self.rng.choice(["setupExperiment", "enterInitializationMode", "exitInitializationMode",
                                "terminate", "reset"])
        before = len(inst.messages)
        if name == "setupExperiment":
            self.call(inst, name, (), kwargs={"startTime": 0.0})
        elif name == "enterInitializationMode":
            self.call(inst, name, (), must_log=self.mode not in (None, "instantiated"))
            if self.mode == "instantiated":
                self.mode = "initialisation"
        elif name == "exitInitializationMode":
            self.call(inst, name, (), must_log=self.mode not in (None, "instantiated", "initialisation"))
            if self.mode in ("instantiated", "initialisation"):
                self.mode = "step"
                self.unusable = any(s >= ERROR for s, _ in inst.messages[before:])
                self.pending = False
        elif name == "terminate":
            self.call(inst, name, (), must_log=self.mode not in (None, "step"))
            self.mode = "terminated" if self.mode is not None else None
        else:
            self.call(inst, name, ())
            self.reset_model()
            self.t = 0.0

    def state_call(self, inst) -> None:
        rng = self.rng
        name = rng.choice(["get", "set", "serialize", "garbage", "free"])
        if name == "get" or not self.states:
            status = self.call(inst, "getFMUstate", ())
            if status == OK:
                self.states.append(self.last_result)
        elif name == "set":
            self.call(inst, "setFMUstate", (rng.choice(self.states),))
            self.mode = None  # restored mode, failure and pending refusals: no longer modelled
        elif name == "serialize":
            state = rng.choice(self.states)
            if self.call(inst, "serializeFMUstate", (state,)) == OK:
                blob = self.last_result
                if rng.random() < 0.5:
                    blob = blob[: rng.randint(0, len(blob))]  # truncated: not a state
                if self.call(inst, "deSerializeFMUstate", (blob,)) == OK:
                    self.states.append(self.last_result)
        elif name == "garbage":
            blob = rng.choice([b"", b"null", b"[1, 2]", b'{"format": "x"}', bytes(rng.randrange(256) for _ in range(40))])
            if self.call(inst, "deSerializeFMUstate", (blob,)) == OK:
                self.states.append(self.last_result)
        else:
            state = self.states.pop(rng.randrange(len(self.states)))
            self.call(inst, "freeFMUstate", (state,))

    # -- one checked call ---------------------------------------------------------------------
    def call(self, inst, method: str, args: tuple, kwargs=None, must_log=False, must_discard=False,
             refusal=False) -> int:
        self.counts["calls"] += 1
        self.log_line = f"seq {self.seq} call {self.counts['calls']} mode {self.mode}: {method}{_short(args)}"
        print("CALL", self.log_line, flush=True)
        before = len(inst.messages)
        try:
            result = getattr(inst.fmu, method)(*args, **(kwargs or {}))
            status = OK
        except Exception as exc:  # fmpy raises FMICallException for a status worse than warning
            status, result = getattr(exc, "status", None), None
            if status is None:
                self.violation(f"fmpy raised {type(exc).__name__}: {exc}")
                return ERROR
        self.last_result = result
        new = inst.messages[before:]
        errors = [m for s, m in new if s >= ERROR]
        if status == FATAL:
            self.counts["fatal"] += 1
            self.violation("fmi2Fatal", status, [m for _, m in new])
            raise _Fatal()
        if status not in (OK, DISCARD):
            self.violation(f"status {status}", status, [m for _, m in new])
        if status == DISCARD:
            self.counts["discarded"] += 1
            if not errors:
                self.violation("fmi2Discard without a logged reason", status)
        if status != DISCARD and must_discard:
            self.violation("a step that must be discarded was taken", status, [m for _, m in new])
        if must_log or must_discard:
            self.counts["refused"] += 1
            if not errors:
                self.violation("refused call without an error message", status, [m for _, m in new])
        if refusal and errors and self.mode not in (None, "terminated"):
            self.pending = True  # the next doStep is discarded (or exitInitializationMode fails)
        return status

    def check_stored(self, inst) -> None:
        """No input or parameter holds a non-finite value."""
        values = inst.fmu.getReal([v.valueReference for v in self.real_io]) if self.real_io else []
        bad = [v.name for v, x in zip(self.real_io, values) if not math.isfinite(x)]
        if bad:
            self.violation(f"non-finite value stored in {bad[:5]}")

    def check_outputs(self, inst) -> None:
        """After an fmi2OK step every Real output is finite."""
        values = inst.fmu.getReal([v.valueReference for v in self.real_out])
        bad = [v.name for v, x in zip(self.real_out, values) if not math.isfinite(x)]
        if bad:
            self.violation(f"fmi2OK step with non-finite outputs {bad[:5]}")

    # -- sequences ------------------------------------------------------------------------------
    def run(self, sequences: int, calls: int) -> dict:
        from fmi_driver import Instance

        for self.seq in range(sequences):
            inst = Instance(self.fmu, self.root, f"fuzz{self.seq}")
            self.reset_model()
            self.t, self.states = 0.0, []
            fatal = False
            if self.rng.random() < 0.7:  # most sequences start from a properly initialised instance
                inst.fmu.setupExperiment(startTime=0.0)
                inst.fmu.enterInitializationMode()
                if self.flood_parameters and self.rng.random() < 0.3:  # odd but finite parameters
                    refs = [v.valueReference for v in self.parameters]
                    inst.fmu.setReal(refs, [self.rng.choice(EXTREMES + [0.5, 2.0, -1.0]) if self.rng.random() < 0.3
                                            else float(v.start or 0.0) for v in self.parameters])
                inst.fmu.exitInitializationMode()
                self.mode = "step"
                self.unusable = any(s >= ERROR for s, _ in inst.messages)
            try:
                for _ in range(calls):
                    self.run_call(inst)
            except _Fatal:
                fatal = True  # FMI 2.0: nothing more may be called, not even fmi2FreeInstance
            if not fatal:
                for state in self.states:
                    inst.fmu.freeFMUstate(state)
                inst.free()
        return {"counts": self.counts, "violations": self.violations}


class _Fatal(Exception):
    pass


#: FMI 2.0's default ``initial`` by causality (when the model description gives none)
_DEFAULT_INITIAL = {"parameter": "exact", "calculatedParameter": "calculated", "output": "calculated",
                    "local": "calculated"}


def _short(args) -> str:
    text = repr(args)
    return text if len(text) < 160 else text[:157] + "..."


def _worker(argv: list[str]) -> None:
    fmu, seed, sequences, calls, root = Path(argv[0]), int(argv[1]), int(argv[2]), int(argv[3]), Path(argv[4])
    result = Fuzzer(fmu, root, seed).run(sequences, calls)
    print("RESULT", json.dumps(result), flush=True)
    os._exit(0)  # skip the exit handlers: an instance left after fmi2Fatal is undefined (README, "At process exit")


# =========================================================================== the tests
def _fmu_names() -> list[str]:
    from fmus.build import FMU_SCRIPTS

    return sorted(FMU_SCRIPTS)


@pytest.mark.slow
@pytest.mark.integration
@pytest.mark.parametrize("name", _fmu_names())
def test_random_fmi_call_sequences(built_fmus, tmp_path, name):
    done = subprocess.run([sys.executable, str(Path(__file__)), str(built_fmus[name]), str(SEED), str(SEQUENCES),
                           str(CALLS), str(tmp_path)], cwd=TESTS.parent, capture_output=True, text=True,
                          timeout=300, env={**os.environ, "PYTHONPATH": str(TESTS.parent)})
    lines = done.stdout.splitlines()
    calls = [line for line in lines if line.startswith("CALL ")]
    assert done.returncode == 0, (f"the host process died (status {done.returncode}) after\n"
                                  + "\n".join(calls[-5:]) + "\n" + done.stderr[-3000:])
    result = json.loads(next(line for line in lines if line.startswith("RESULT "))[len("RESULT "):])
    assert result["violations"] == [], json.dumps(result["violations"][:10], indent=1)
    counts = result["counts"]
    print(f"\n{name}: {counts}")
    assert counts["calls"] >= SEQUENCES * CALLS and counts["fatal"] == 0
    assert counts["discarded"] > 0 and counts["refused"] > 0  # the bad calls were really made


if __name__ == "__main__":
    sys.path.insert(0, str(TESTS))
    _worker(sys.argv[1:])
