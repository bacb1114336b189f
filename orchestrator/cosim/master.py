"""Fixed-step FMI 2.0 co-simulation master on fmpy's low-level ``FMU2Slave`` API.

The master instantiates every component, connects outputs to inputs and steps
all instances on the grid ``t_k = t0 + k * h`` with Jacobi (default) or
Gauss-Seidel coupling. All per-step work goes through value-reference arrays
and value buffers built once per instance, and through the FMUs' own
``fmi2GetReal`` / ``fmi2SetReal`` / ``fmi2DoStep`` C functions:

* every recorded output (connected or asked for) has one slot in a global
  float buffer; ``fmi2GetReal`` writes an instance's Real outputs straight
  into its contiguous slice of that buffer, which is also the recorded row;
* an instance's Real inputs are gathered from the global buffer with one
  ``ndarray.take`` into a preallocated array that ``fmi2SetReal`` reads;
* Integer and Boolean ports use a slower path with an extra copy.

Sanity guards run on that global buffer after every step, before the
communication point is recorded (docs/robustness.md): by default every
exported output must be finite (one ``sum`` of the buffer), and optional
:class:`Bound` and :class:`Streak` guards stop the run when an output leaves an
interval or keeps one value for too long.  A tripped guard raises
:class:`GuardError` (a :class:`MasterError`): nothing non-finite or out of
bounds is ever recorded.
"""

from __future__ import annotations

import ctypes
import math
import numbers
import operator
import re
import time as _time
import zipfile
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path
from typing import Callable, Mapping, Sequence

import numpy as np
from fmpy import calloc, extract, free, read_model_description
from fmpy.fmi1 import FMICallException
from fmpy.model_description import ValidationError
from fmpy.fmi2 import (
    FMU2Slave,
    fmi2CallbackAllocateMemoryTYPE,
    fmi2CallbackFreeMemoryTYPE,
    fmi2CallbackFunctions,
    fmi2CallbackLoggerTYPE,
    fmi2Warning,
)

from ..errors import describe_os_error
from ..outputs import make_temp_dir, remove_temp_dir
from .fmu_exit import guard_pythonfmu_exit
from .recorder import MemoryRecorder, Recorder

__all__ = ["Bound", "ComponentSpec", "Connection", "GuardError", "Master", "MasterError", "RunInterrupted",
           "RunResult", "Streak"]

_STATUS_LABELS = ("OK", "WARNING", "DISCARD", "ERROR", "FATAL", "PENDING")
_STEPPINGS = ("jacobi", "gauss-seidel")
_PORT_TYPES = ("Real", "Integer", "Boolean")
_SETTABLE_VARIABILITIES = ("fixed", "tunable")
_ERROR_STATUS = 3  # fmi2Error: from here on the instance may only be freed
_FATAL_STATUS = 4  # fmi2Fatal: from here on no function of any instance of that FMU may be called
_MAX_MESSAGES_SHOWN = 5
_FATAL_NOTE = "[master] not terminated or freed: an instance of this FMU returned fmi2Fatal"
_REBUILD = "rebuild it: formation build --force"
_GRID_TOLERANCE = 1e-6  # in steps: how far (stop - start) / h may be from a whole number
_TRACEBACK_HEAD = "Traceback (most recent call last):"
_EXCEPTION_LINE = re.compile(r"^(?!During handling|The above exception)[A-Za-z_][\w.]*(: |:?$)")

_c_uint_p = ctypes.POINTER(ctypes.c_uint)


@dataclass(frozen=True)
class ComponentSpec:
    """One FMU instance of the system.

    Parameters
    ----------
    name : str
        Instance name, unique in the system.
    fmu : pathlib.Path
        FMU file; several components may share one file.
    parameters : mapping of str to float, int, bool or str
        Values set by variable name during initialisation mode.
    """

    name: str
    fmu: Path
    parameters: Mapping[str, float | int | bool | str] = field(default_factory=dict)


@dataclass(frozen=True)
class Connection:
    """Output ``src.src_var`` drives input ``dst.dst_var`` (Real, Integer or Boolean)."""

    src: str
    src_var: str
    dst: str
    dst_var: str


@dataclass(frozen=True)
class Bound:
    """Sanity guard: stop the run when output ``component.variable`` leaves ``[low, high]``.

    Checked after every step, before the communication point is recorded (a
    NaN is outside every interval).  ``what`` starts the message, e.g.
    ``"robot 'robot1' left the bounding box"``.
    """

    component: str
    variable: str
    low: float
    high: float
    what: str = ""


@dataclass(frozen=True)
class Streak:
    """Sanity guard: stop the run when output ``component.variable`` equals ``value`` at
    more than ``max_steps`` consecutive communication points (e.g. a controller whose
    solver keeps failing).  ``what`` starts the message."""

    component: str
    variable: str
    value: float
    max_steps: int
    what: str = ""


@dataclass(frozen=True)
class RunResult:
    """Outcome of :meth:`Master.run`.

    Attributes
    ----------
    steps : int
        Communication steps completed by every instance.
    completed : bool
        Whether all steps up to the stop time were done.
    wall_time_s : float
        Wall-clock time of the whole run (instantiation to cleanup), in s.
    step_wall_times : numpy.ndarray or None
        Wall-clock time of each completed step, in s.
    recorder : Recorder or None
        The recorder the run wrote to.
    warnings : tuple of str
        What the instances logged at ``fmi2Warning``, one line per distinct message, naming every
        instance that logged it (``"robot1_controller, robot2_controller: text"``; the message's own
        leading ``"<instance>: "`` dropped, a traceback shortened to its last line).
    """

    steps: int
    completed: bool
    wall_time_s: float
    step_wall_times: np.ndarray | None = None
    recorder: Recorder | None = None
    warnings: tuple[str, ...] = ()


def _warnings(slaves) -> tuple[str, ...]:
    """:attr:`RunResult.warnings` of the instances ``slaves``."""
    tag = f"[{_status_label(fmi2Warning)}] "
    named: dict[str, list[str]] = {}
    for slave in slaves:
        own = f"{slave.name}: "
        for message in slave.messages:
            if message.startswith(tag):
                text = _condense(message[len(tag):].removeprefix(own))
                names = named.setdefault(text, [])
                if slave.name not in names:
                    names.append(slave.name)
    return tuple(f"{', '.join(names)}: {text}" for text, names in named.items())


class MasterError(RuntimeError):
    """An FMU instance failed during a run.

    Parameters
    ----------
    component : str
        Name of the failing instance.
    time : float
        Communication time of the failing call (``t_k`` of the step it was in).
    messages : list of str
        Every log line the instance sent, oldest first.
    reason : str
        What failed, e.g. ``"fmi2DoStep returned DISCARD"``.
    result : RunResult or None
        Progress of the run up to the failure.
    """

    def __init__(self, component: str, time: float, messages: Sequence[str], reason: str,
                 result: RunResult | None = None) -> None:
        self.component = component
        self.time = time
        self.messages = list(messages)
        self.reason = reason
        self.result = result
        super().__init__(self._summary())

    def __reduce__(self):
        """Pickle with the constructor arguments (e.g. across process pools)."""
        return type(self), (self.component, self.time, self.messages, self.reason, self.result)

    def _summary(self) -> str:
        """Return one line naming the component, the time and its log messages (a traceback
        in a message shortened to its last line; ``messages`` keeps it whole)."""
        shown = [_condense(m) for m in self.messages[-_MAX_MESSAGES_SHOWN:]]
        hidden = len(self.messages) - len(shown)
        log = " | ".join(([f"({hidden} earlier)"] if hidden else []) + shown) or "(no log messages)"
        return f"component {self.component!r} failed at t={self.time!r}: {self.reason}; log: {log}"


class GuardError(MasterError):
    """A sanity guard stopped the run (see :class:`Master`, ``check_finite``, :class:`Bound`,
    :class:`Streak`).

    ``component`` is the instance whose output tripped the guard, ``time`` the
    communication point at which the offending value appeared (it was not
    recorded), ``reason`` says which value, where and why; ``messages`` is
    that instance's log.  The instances themselves did not fail: they are
    terminated and freed normally.
    """

    def _summary(self) -> str:
        return f"run stopped at t={self.time:.10g} s by a sanity guard: {self.reason}"


class RunInterrupted(MasterError):
    """The run was asked to stop (``Master.run(interrupt=...)``: a signal, a closing worker).

    ``component`` is ``"master"``, ``time`` the last communication point reached (recorded),
    ``reason`` what asked, e.g. ``"SIGTERM"``.  The instances are terminated and freed normally.
    """

    def _summary(self) -> str:
        return f"interrupted by {self.reason} at t = {self.time:.10g} s"


def _condense(message: str) -> str:
    """One line of a log message: a Python traceback in it is replaced by its exception line
    (what followed the traceback, e.g. a note, is kept)."""
    head, sep, tail = message.partition(_TRACEBACK_HEAD)
    if sep:
        lines = tail.splitlines()
        ends = [i for i, line in enumerate(lines) if _EXCEPTION_LINE.match(line)]
        if ends:
            rest = " ".join(lines[ends[-1]:])
            message = f"{head.rstrip()} {rest} [traceback in the full log]"
    return " ".join(message.split())


class _CallFailed(Exception):
    """Internal: an FMI call of one instance returned a status worse than warning."""

    def __init__(self, slave: _Slave, reason: str) -> None:
        super().__init__(reason)
        self.slave = slave
        self.reason = reason


def _status_label(status: int) -> str:
    """Return the FMI name of a status code, e.g. ``"DISCARD"``."""
    return _STATUS_LABELS[status] if 0 <= status < len(_STATUS_LABELS) else str(status)


def _status_reason(function: str, status: int) -> str:
    """Return e.g. ``"fmi2DoStep returned DISCARD"``."""
    return f"{function} returned {_status_label(status)}"


# ---------------------------------------------------------------------------
# Plan: everything derived from the specs and model descriptions, no FMU loaded
# ---------------------------------------------------------------------------


@dataclass
class _Ports:
    """Value references of one variable type on one instance, with global buffer indices."""

    vrs: list[int] = field(default_factory=list)
    slots: list[int] = field(default_factory=list)


@dataclass
class _ComponentPlan:
    """What one instance reads, writes and is initialised with."""

    spec: ComponentSpec
    path: Path
    model: object
    variables: dict
    outputs: dict[str, _Ports] = field(default_factory=lambda: {t: _Ports() for t in _PORT_TYPES})
    inputs: dict[str, _Ports] = field(default_factory=lambda: {t: _Ports() for t in _PORT_TYPES})
    parameters: list[tuple[str, int, object]] = field(default_factory=list)


def _load_models(components: Sequence[ComponentSpec]) -> dict[Path, object]:
    """Read each distinct FMU file's model description once."""
    models: dict[Path, object] = {}
    for spec in components:
        path = Path(spec.fmu).resolve()
        if path in models:
            continue
        if not path.is_file():
            raise ValueError(f"component {spec.name!r}: FMU file not found: {spec.fmu}")
        _check_archive(spec)
        try:
            model = _model_description(path)
        except ValidationError as exc:
            raise ValueError(f"component {spec.name!r}: invalid {spec.fmu}: {exc}") from None
        if model.fmiVersion != "2.0" or model.coSimulation is None:
            raise ValueError(f"component {spec.name!r}: {spec.fmu} is not an FMI 2.0 co-simulation FMU")
        models[path] = model
    return models


#: most FMU files whose model description :func:`_model_description` keeps
_MODEL_CACHE_SIZE = 32
_model_cache: dict[tuple, object] = {}


def _model_description(path: Path):
    """fmpy's model description of the FMU file ``path`` (resolved), read once per version of the
    file and process (a file of another size, modification or change time or inode is read again:
    a rebuilt FMU is a new file); the masters of one process (a bench, a study) share it, and
    read it only."""
    st = path.stat()
    key = (str(path), st.st_size, st.st_mtime_ns, st.st_ctime_ns, st.st_ino)
    model = _model_cache.get(key)
    if model is None:
        model = read_model_description(str(path))
        for k in [k for k in _model_cache if k[0] == key[0] or len(_model_cache) >= _MODEL_CACHE_SIZE]:
            del _model_cache[k]  # the file's earlier versions (everything, when full)
        _model_cache[key] = model
    return model


def _check_archive(spec: ComponentSpec) -> None:
    """Raise ValueError naming the component and file unless its FMU is a readable zip archive
    whose every member matches its CRC (a truncated or corrupted file fails here, before
    anything is loaded, rather than half way through extracting it)."""
    try:
        with zipfile.ZipFile(spec.fmu) as archive:
            bad = archive.testzip()
    except (zipfile.BadZipFile, OSError, EOFError, ValueError) as exc:
        raise ValueError(f"component {spec.name!r}: {spec.fmu} is not a readable FMU ({exc}); {_REBUILD}") from None
    if bad is not None:
        raise ValueError(f"component {spec.name!r}: {spec.fmu} is corrupted ({bad} does not match its CRC); {_REBUILD}")


def _variable(plan: _ComponentPlan, name: str, role: str, causality: str):
    """Return the named variable of a component, checking its causality and type."""
    variable = plan.variables.get(name)
    where = f"{role} {plan.spec.name}.{name}"
    if variable is None:
        raise ValueError(f"{where}: component {plan.spec.name!r} has no variable {name!r}")
    if variable.causality != causality:
        raise ValueError(f"{where}: must be an {causality}, but its causality is {variable.causality!r}")
    if variable.type not in _PORT_TYPES:
        raise ValueError(f"{where}: type {variable.type} cannot be connected or recorded "
                         f"(only {', '.join(_PORT_TYPES)})")
    return variable


def _check_parameter_value(component: str, variable, value) -> object:
    """Return ``value`` converted for ``variable``'s type, or raise ValueError."""
    is_bool = isinstance(value, (bool, np.bool_))
    checks = {
        "Real": (isinstance(value, numbers.Real) and not is_bool, float),
        "Integer": (isinstance(value, numbers.Integral) and not is_bool, int),
        "Enumeration": (isinstance(value, numbers.Integral) and not is_bool, int),
        "Boolean": (is_bool, bool),
        "String": (isinstance(value, str), str),
    }
    valid, convert = checks[variable.type]
    if not valid:
        raise ValueError(f"parameter {component}.{variable.name}: {variable.type} variable "
                         f"cannot take {value!r} ({type(value).__name__})")
    return convert(value)


def _plan_parameters(plan: _ComponentPlan) -> None:
    """Resolve and type-check a component's parameter values."""
    for name, value in plan.spec.parameters.items():
        variable = plan.variables.get(name)
        where = f"parameter {plan.spec.name}.{name}"
        if variable is None:
            raise ValueError(f"{where}: component {plan.spec.name!r} has no variable {name!r}")
        if variable.causality != "parameter" or variable.variability not in _SETTABLE_VARIABILITIES:
            raise ValueError(f"{where}: not a settable parameter (causality {variable.causality!r}, "
                             f"variability {variable.variability!r})")
        converted = _check_parameter_value(plan.spec.name, variable, value)
        plan.parameters.append((variable.type, variable.valueReference, converted))


def _validate_components(components: Sequence[ComponentSpec]) -> None:
    """Check the component list itself (names unique and non-empty)."""
    if not components:
        raise ValueError("at least one component is needed")
    seen: set[str] = set()
    for spec in components:
        if not isinstance(spec, ComponentSpec):
            raise ValueError(f"components must be ComponentSpec, got {spec!r}")
        if not spec.name:
            raise ValueError(f"component with FMU {spec.fmu} has an empty name")
        if spec.name in seen:
            raise ValueError(f"component name {spec.name!r} is used twice")
        seen.add(spec.name)


def _plan_components(components: Sequence[ComponentSpec]) -> dict[str, _ComponentPlan]:
    """Build one plan per component, with parameters resolved."""
    _validate_components(components)
    models = _load_models(components)
    plans = {}
    for spec in components:
        path = Path(spec.fmu).resolve()
        model = models[path]
        plan = _ComponentPlan(spec, path, model, {v.name: v for v in model.modelVariables})
        _plan_parameters(plan)
        plans[spec.name] = plan
    return plans


def _component(plans: Mapping[str, _ComponentPlan], name: str, role: str) -> _ComponentPlan:
    """Return the plan of a named component or raise ValueError."""
    if name not in plans:
        raise ValueError(f"{role}: unknown component {name!r} (known: {', '.join(plans)})")
    return plans[name]


def _resolve_connections(plans, connections: Sequence[Connection]) -> list[tuple]:
    """Return ``(src_plan, src_var, dst_plan, dst_var)`` per connection, all validated."""
    resolved = []
    driven: dict[tuple[str, str], Connection] = {}
    for c in connections:
        role = f"connection {c.src}.{c.src_var} -> {c.dst}.{c.dst_var}"
        src = _component(plans, c.src, role)
        dst = _component(plans, c.dst, role)
        src_var = _variable(src, c.src_var, f"{role}: source", "output")
        dst_var = _variable(dst, c.dst_var, f"{role}: destination", "input")
        if src_var.type != dst_var.type:
            raise ValueError(f"{role}: type mismatch, {c.src}.{c.src_var} is {src_var.type} but "
                             f"{c.dst}.{c.dst_var} is {dst_var.type}")
        key = (c.dst, c.dst_var)
        if key in driven:
            first = driven[key]
            raise ValueError(f"{role}: input {c.dst}.{c.dst_var} is already driven by "
                             f"{first.src}.{first.src_var}")
        driven[key] = c
        resolved.append((src, src_var, dst, dst_var))
    return resolved


def _layout_outputs(plans, exported: set[tuple[str, str]]) -> list[tuple[str, str]]:
    """Give every exported output a global slot; return ``(component, variable)`` per slot.

    Slots follow the component order; within a component Real outputs come
    first (one contiguous slice), then Integer, then Boolean, each in the
    FMU's declaration order.
    """
    owners: list[tuple[str, str]] = []
    for plan in plans.values():
        for port_type in _PORT_TYPES:
            ports = plan.outputs[port_type]
            for variable in plan.model.modelVariables:
                if variable.type == port_type and (plan.spec.name, variable.name) in exported:
                    ports.vrs.append(variable.valueReference)
                    ports.slots.append(len(owners))
                    owners.append((plan.spec.name, variable.name))
    return owners


def _plan_records(plans, record) -> set[tuple[str, str]]:
    """Validate the extra recorded outputs; return them as ``(component, variable)``."""
    exported = set()
    for entry in record or ():
        try:
            component, name = entry
        except (TypeError, ValueError):
            raise ValueError(f"record entries must be (component, variable) pairs, got {entry!r}") from None
        _variable(_component(plans, component, f"record {component}.{name}"), name, "record", "output")
        exported.add((component, name))
    return exported


def _plan_guards(plans, guards) -> set[tuple[str, str]]:
    """Validate the Bound and Streak guards; return their outputs as ``(component, variable)``."""
    watched = set()
    for guard in guards:
        if not isinstance(guard, (Bound, Streak)):
            raise ValueError(f"guards must be Bound or Streak, got {guard!r}")
        role = f"guard {guard.component}.{guard.variable}"
        _variable(_component(plans, guard.component, role), guard.variable, role, "output")
        if isinstance(guard, Bound):
            low, high = guard.low, guard.high
            if not (isinstance(low, numbers.Real) and isinstance(high, numbers.Real) and low <= high):
                raise ValueError(f"{role}: need numbers low <= high, got [{low!r}, {high!r}]")
        elif not (isinstance(guard.max_steps, numbers.Integral) and guard.max_steps >= 1
                  and isinstance(guard.value, numbers.Real) and math.isfinite(guard.value)):
            raise ValueError(f"{role}: need a finite value and max_steps >= 1, got {guard.value!r}, "
                             f"{guard.max_steps!r}")
        watched.add((guard.component, guard.variable))
    return watched


def _plan_io(plans, connections, record, guards=()) -> list[tuple[str, str]]:
    """Lay out the global output buffer and every instance's inputs; return the owner
    ``(component, variable)`` of every slot."""
    resolved = _resolve_connections(plans, connections)
    exported = _plan_records(plans, record)
    exported.update(_plan_guards(plans, guards))
    exported.update((src.spec.name, src_var.name) for src, src_var, _, _ in resolved)
    owners = _layout_outputs(plans, exported)
    slot_of = {owner: slot for slot, owner in enumerate(owners)}
    for src, src_var, dst, dst_var in resolved:
        ports = dst.inputs[dst_var.type]
        ports.vrs.append(dst_var.valueReference)
        ports.slots.append(slot_of[(src.spec.name, src_var.name)])
    return owners


class _Guards:
    """The sanity guards of one master, on slots of the global output buffer.

    Kept cheap, about 3 us per step whatever the number of guards (small NumPy
    reductions cost 1-2 us each, so there are none): the finite check is one
    dot product of the buffer with ones (finite only if every value is); the
    bounds gather every bounded value twice into ``u``, make it ``low - v`` and
    ``v - high``, clip it at 0 from below and take one dot product with ones
    (0 only if every value is within its bounds; a NaN stays NaN); the streaks
    compare the watched values in Python, and update their counters only
    while one matches.
    """

    def __init__(self, owners: Sequence[tuple[str, str]], guards, check_finite: bool) -> None:
        slot = {owner: k for k, owner in enumerate(owners)}
        self.owners = list(owners)
        self.check_finite = bool(check_finite)
        self.ones = np.ones(len(owners))
        self.bounds = [g for g in guards if isinstance(g, Bound)]
        self.streaks = [g for g in guards if isinstance(g, Streak)]
        bound_slots = [slot[(g.component, g.variable)] for g in self.bounds]
        self.bound_slots = np.array(bound_slots * 2, dtype=np.intp)
        self.signs = np.repeat([-1.0, 1.0], len(self.bounds))
        self.offsets = np.array([g.low for g in self.bounds] + [-g.high for g in self.bounds], dtype=float)
        self.u = np.zeros(self.bound_slots.size)
        self.u_ones = np.ones(self.bound_slots.size)
        self.streak_slots = np.array([slot[(g.component, g.variable)] for g in self.streaks], dtype=np.intp)
        self.streak_values = [float(g.value) for g in self.streaks]
        self.streak_max = np.array([g.max_steps for g in self.streaks], dtype=np.int64)
        self.counts = np.zeros(len(self.streaks), dtype=np.int64)
        self.since = np.zeros(len(self.streaks))  # time of the first point of the current streak
        self.counting = False  # some counter is non-zero
        self.active = self.check_finite or bool(self.bounds) or bool(self.streaks)

    def check(self, t: float, values: np.ndarray) -> None:
        """Raise `_GuardTripped` if the values of communication point ``t`` trip a guard."""
        if self.check_finite and not math.isfinite(values.dot(self.ones)):
            self._check_finite(t, values)  # the sum may also have overflowed: look closer
        if self.bounds:
            u = self.u
            values.take(self.bound_slots, out=u, mode="clip")  # slots were validated when planned
            u *= self.signs
            u += self.offsets
            np.maximum(u, 0.0, out=u)
            if u.dot(self.u_ones) != 0.0:
                self._trip_bound(t, values.take(self.bound_slots[: len(self.bounds)]))
        if self.streaks:
            watched = values.take(self.streak_slots).tolist()
            if self.counting or any(map(operator.eq, watched, self.streak_values)):
                self._count(t, np.equal(watched, self.streak_values))

    def _count(self, t: float, hit: np.ndarray) -> None:
        counts = self.counts
        self.since[counts == 0] = t
        counts += 1
        counts *= hit
        self.counting = bool(counts.any())
        if (counts > self.streak_max).any():
            self._trip_streak(t)

    def _check_finite(self, t: float, values: np.ndarray) -> None:
        bad = np.flatnonzero(~np.isfinite(values))
        if bad.size:
            component, variable = self.owners[bad[0]]
            others = f" (and {bad.size - 1} other outputs)" if bad.size > 1 else ""
            raise _GuardTripped(component, t, f"output {component}.{variable} is {float(values[bad[0]])!r}{others}: "
                                              "not finite, so not recorded")

    def _trip_bound(self, t: float, v: np.ndarray) -> None:
        low = np.array([g.low for g in self.bounds])
        high = np.array([g.high for g in self.bounds])
        k = int(np.flatnonzero(~((v >= low) & (v <= high)))[0])
        g = self.bounds[k]
        raise _GuardTripped(g.component, t, f"{g.what or 'output out of bounds'}: {g.component}.{g.variable} = "
                                            f"{float(v[k]):.6g} is outside [{g.low:g}, {g.high:g}]")

    def _trip_streak(self, t: float) -> None:
        k = int(np.flatnonzero(self.counts > self.streak_max)[0])
        g = self.streaks[k]
        raise _GuardTripped(g.component, t, f"{g.what or 'output stuck'}: {g.component}.{g.variable} = {g.value:g} "
                                            f"at all of the last {int(self.counts[k])} communication points "
                                            f"(t={float(self.since[k]):.10g} s to {t:.10g} s; at most {g.max_steps} allowed)")


class _StopAsked(Exception):
    """Internal: ``interrupt()`` gave ``reason``."""

    def __init__(self, reason: str) -> None:
        super().__init__(reason)
        self.reason = reason


class _GuardTripped(Exception):
    """Internal: a guard tripped at communication point ``time``."""

    def __init__(self, component: str, time: float, reason: str) -> None:
        super().__init__(reason)
        self.component = component
        self.time = time
        self.reason = reason


# ---------------------------------------------------------------------------
# Runtime: one loaded and instantiated FMU
# ---------------------------------------------------------------------------


def _c_function(fmu: FMU2Slave, name: str, argtypes: list) -> Callable[..., int]:
    """Return a fresh ctypes prototype of one FMI function of the FMU's library."""
    function = fmu.dll[name]
    function.argtypes = argtypes
    function.restype = ctypes.c_int
    return function


def _held_gil_function(fmu: FMU2Slave, name: str) -> Callable[..., int]:
    """One FMI function of the FMU's library, called with the GIL held and without argument
    conversion: its ctypes arguments are passed as they are (``c_void_p``, pointers, ``c_size_t``).

    The transfer functions of the project's FMUs (pythonfmu) take the GIL at once, so releasing
    it for the call (``ctypes.CDLL``) and converting the arguments each time (``argtypes``) only
    cost time (about 0.6 us per call, measured).  Any other FMU's transfer function is called
    the same way: it then runs with the GIL held, so other Python threads of the process wait for
    it (as they wait for a pythonfmu FMU's Python code in any case).  ``fmi2DoStep`` keeps the
    plain call."""
    library = ctypes.PyDLL(fmu.dll._name, handle=fmu.dll._handle)
    function = library[name]
    function.restype = ctypes.c_int
    return function


class _Block:
    """A fixed list of value references of one type and the buffer their values live in.

    Parameters
    ----------
    slave : _Slave
        Owning instance (for error reports), already instantiated.
    function : str
        ``"fmi2GetReal"``, ``"fmi2SetInteger"``, ...
    value_type : type
        ``ctypes.c_double`` or ``ctypes.c_int``.
    vrs : list of int
        Value references.
    values : numpy.ndarray or None
        Buffer to use (e.g. a slice of the global output buffer); a new one if None.
    """

    def __init__(self, slave: _Slave, function: str, value_type, vrs, values=None) -> None:
        pointer_type = ctypes.POINTER(value_type)
        self.slave = slave
        self.name = function
        self.vrs = np.asarray(vrs, dtype=np.uint32)
        self.values = np.zeros(len(vrs), dtype=np.ctypeslib.as_ctypes_type(value_type)) \
            if values is None else values
        self.count = len(vrs)
        self.vr_pointer = self.vrs.ctypes.data_as(_c_uint_p)
        self.value_pointer = self.values.ctypes.data_as(pointer_type)
        # the call with its arguments bound once (the buffers above stay where they are)
        self._call = partial(_held_gil_function(slave.fmu, function), slave.component, self.vr_pointer,
                             ctypes.c_size_t(self.count), self.value_pointer)

    def call(self) -> None:
        """Call the function on all value references; raise `_CallFailed` on error."""
        status = self._call()
        if status > fmi2Warning:
            raise self.slave.fail(_status_reason(self.name, status), status)


def _parameter_calls(parameters: Sequence[tuple[str, int, object]]) -> dict[str, tuple[list, list]]:
    """The parameters ``(type, value reference, value)`` as one ``fmi2Set<type>`` call per type
    (Enumerations are set as Integers), in their order: type -> (value references, values).
    One call for a component's parameters instead of one per parameter: each call costs a
    pythonfmu FMU about 50 us (a new reference list), the paper scenario has about 200."""
    calls: dict[str, tuple[list, list]] = {}
    for value_type, vr, value in parameters:
        vrs, values = calls.setdefault("Integer" if value_type == "Enumeration" else value_type, ([], []))
        vrs.append(vr)
        values.append(value)
    return calls


class _Slave:
    """One FMU instance with its prebuilt input and output transfers.

    Construction loads the FMU's library; :meth:`instantiate` creates the
    instance and :meth:`release` frees both.

    Parameters
    ----------
    plan : _ComponentPlan
        What the instance reads, writes and is initialised with.
    unzip_dir : str
        Directory the FMU file was extracted to.
    """

    def __init__(self, plan: _ComponentPlan, unzip_dir: str) -> None:
        self.name = plan.spec.name
        self.plan = plan
        self.messages: list[str] = []
        self.component = None
        self.failed_status = 0
        self.terminated = False
        self.fmu = FMU2Slave(guid=plan.model.guid, unzipDirectory=unzip_dir,
                             modelIdentifier=plan.model.coSimulation.modelIdentifier,
                             instanceName=self.name)
        self._callbacks = self._make_callbacks()
        self._do_step = _c_function(self.fmu, "fmi2DoStep", [ctypes.c_void_p, ctypes.c_double,
                                                             ctypes.c_double, ctypes.c_int])

    def _make_callbacks(self) -> fmi2CallbackFunctions:
        """Build the callback struct whose logger keeps this instance's messages.

        fmpy's native logger proxy (``addLoggerProxy``) is not used: it treats
        every message as a printf format without arguments, which corrupts or
        crashes on a ``%`` in a message (pythonfmu passes tracebacks as the
        format), and it has one process-wide target for all instances.
        """
        def log(_env, _instance, status, _category, message):
            text = message.decode("utf-8", "replace") if message else ""
            self.messages.append(f"[{_status_label(status)}] {text}")

        callbacks = fmi2CallbackFunctions()
        callbacks.logger = fmi2CallbackLoggerTYPE(log)
        callbacks.allocateMemory = fmi2CallbackAllocateMemoryTYPE(calloc)
        callbacks.freeMemory = fmi2CallbackFreeMemoryTYPE(free)
        return callbacks

    def fail(self, reason: str, status: int) -> _CallFailed:
        """Remember the instance's worst failure and return the exception to raise."""
        self.failed_status = max(self.failed_status, status)
        return _CallFailed(self, reason)

    def instantiate(self, logging_on: bool) -> None:
        """Call ``fmi2Instantiate``.

        Parameters
        ----------
        logging_on : bool
            ``loggingOn`` argument.
        """
        try:
            self.fmu.instantiate(callbacks=self._callbacks, loggingOn=logging_on)
        except Exception as exc:  # fmpy raises a bare Exception when fmi2Instantiate returns NULL
            raise self.fail(f"fmi2Instantiate failed ({exc})", _ERROR_STATUS) from None
        self.component = ctypes.c_void_p(self.fmu.component)

    def initialise(self, start_time: float) -> None:
        """Set up the experiment, set the parameters and leave initialisation mode.

        Parameters
        ----------
        start_time : float
            ``startTime`` of ``fmi2SetupExperiment``.
        """
        fmu = self.fmu
        self._fmpy_call("fmi2SetupExperiment", fmu.setupExperiment, startTime=start_time)
        self._fmpy_call("fmi2EnterInitializationMode", fmu.enterInitializationMode)
        setters = {"Real": fmu.setReal, "Integer": fmu.setInteger, "Boolean": fmu.setBoolean,
                   "String": fmu.setString}
        for value_type, (vrs, values) in _parameter_calls(self.plan.parameters).items():
            if len(set(vrs)) == len(vrs):
                self._fmpy_call(f"fmi2Set{value_type}", setters[value_type], vrs, values)
            else:  # the same variable twice (aliases): one by one, so that the last value is kept
                for vr, value in zip(vrs, values):
                    self._fmpy_call(f"fmi2Set{value_type}", setters[value_type], [vr], [value])
        self._fmpy_call("fmi2ExitInitializationMode", fmu.exitInitializationMode)

    def _fmpy_call(self, function: str, method, *args, **kwargs) -> None:
        """Call an fmpy wrapper, turning fmpy's status exception into `_CallFailed`."""
        try:
            method(*args, **kwargs)
        except FMICallException as exc:
            raise self.fail(_status_reason(function, exc.status), exc.status) from None

    def bind(self, out_buffer: np.ndarray) -> None:
        """Build the transfer blocks against the global output buffer.

        Parameters
        ----------
        out_buffer : numpy.ndarray
            Global float buffer holding every exported output.
        """
        real_out = self.plan.outputs["Real"]
        first = real_out.slots[0] if real_out.slots else 0
        self.real_outputs = _Block(self, "fmi2GetReal", ctypes.c_double, real_out.vrs,
                                   out_buffer[first:first + len(real_out.slots)])
        real_in = self.plan.inputs["Real"]
        self.real_input_slots = np.asarray(real_in.slots, dtype=np.intp)
        self.real_inputs = _Block(self, "fmi2SetReal", ctypes.c_double, real_in.vrs)
        self.discrete_outputs = self._discrete_blocks(self.plan.outputs, "Get")
        self.discrete_inputs = self._discrete_blocks(self.plan.inputs, "Set")
        self.has_outputs = bool(real_out.vrs or self.discrete_outputs)
        self.has_inputs = bool(real_in.vrs or self.discrete_inputs)

    def _discrete_blocks(self, ports: Mapping[str, _Ports], verb: str) -> list[tuple[_Block, np.ndarray]]:
        """Return ``(block, global slots)`` for the Integer and Boolean ports in use."""
        return [(_Block(self, f"fmi2{verb}{t}", ctypes.c_int, ports[t].vrs),
                 np.asarray(ports[t].slots, dtype=np.intp))
                for t in _PORT_TYPES[1:] if ports[t].vrs]

    def write_inputs(self, out_buffer: np.ndarray) -> None:
        """Set every connected input from the global output buffer."""
        # mode="clip" lets numpy write straight into `out` (slots were validated when planned)
        out_buffer.take(self.real_input_slots, out=self.real_inputs.values, mode="clip")
        self.real_inputs.call()
        for block, slots in self.discrete_inputs:
            block.values[:] = out_buffer[slots]
            block.call()

    def do_step(self, t: float, h: float) -> None:
        """Advance the instance from ``t`` by ``h``."""
        status = self._do_step(self.component, t, h, 1)
        if status > fmi2Warning:
            raise self.fail(_status_reason("fmi2DoStep", status), status)

    def read_outputs(self, out_buffer: np.ndarray) -> None:
        """Read every exported output into the global output buffer."""
        self.real_outputs.call()
        for block, slots in self.discrete_outputs:
            block.call()
            out_buffer[slots] = block.values

    def terminate(self) -> None:
        """Call ``fmi2Terminate`` (checked)."""
        self.terminated = True
        self._fmpy_call("fmi2Terminate", self.fmu.terminate)

    def release(self) -> None:
        """Free the instance and unload the library; terminate first where still allowed.

        After an ``fmi2Error`` or ``fmi2Fatal`` only ``fmi2FreeInstance`` is
        called. Never raises for a bad FMI status.
        """
        if self.component is not None:
            if not self.terminated and self.failed_status < _ERROR_STATUS:
                self._terminate_quietly()
            self.fmu.fmi2FreeInstance(self.component)
            self.component = None
        self.fmu.freeLibrary()

    def _terminate_quietly(self) -> None:
        """Call ``fmi2Terminate`` during cleanup, logging instead of raising a bad status."""
        self.terminated = True
        try:
            self.fmu.terminate()
        except FMICallException as exc:
            self.messages.append(f"[master] {_status_reason('fmi2Terminate', exc.status)} during cleanup")


# ---------------------------------------------------------------------------
# Master
# ---------------------------------------------------------------------------


def _validate_grid(step_size: float, start_time: float, stop_time: float) -> int:
    """Check the time grid; return the number of steps."""
    for name, value in (("step_size", step_size), ("start_time", start_time), ("stop_time", stop_time)):
        if not isinstance(value, numbers.Real) or not math.isfinite(value):
            raise ValueError(f"{name} must be a finite number, got {value!r}")
    if step_size <= 0.0:
        raise ValueError(f"step_size must be > 0, got {step_size!r}")
    steps = (stop_time - start_time) / step_size
    if steps < 1.0 - _GRID_TOLERANCE:
        raise ValueError(f"stop_time ({stop_time!r}) must be at least start_time + step_size "
                         f"({start_time!r} + {step_size!r})")
    n_steps = round(steps)
    if abs(steps - n_steps) > _GRID_TOLERANCE:
        raise ValueError(f"stop_time - start_time ({stop_time - start_time!r}) is not a whole number "
                         f"of steps of {step_size!r}")
    return n_steps


def _validate_order(stepping: str, order, names: Sequence[str]) -> tuple[str, ...]:
    """Check the stepping method and order; return the order to use."""
    if stepping not in _STEPPINGS:
        raise ValueError(f"stepping must be one of {_STEPPINGS}, got {stepping!r}")
    if order is None:
        return tuple(names)
    order = tuple(order)
    if sorted(order) != sorted(names):
        raise ValueError(f"order must be a permutation of the components {list(names)}, got {list(order)}")
    return order


class Master:
    """Fixed-step co-simulation master.

    Everything is validated here, before any FMU is loaded (the model
    descriptions are read).

    Parameters
    ----------
    components : sequence of ComponentSpec
        The instances, with unique names.
    connections : sequence of Connection
        Output-to-input links; each input at most once, same type at both ends.
    step_size : float
        Communication step ``h`` in s.
    stop_time : float
        End of the run in s; ``stop_time - start_time`` must be a whole number
        of steps, at least one.
    start_time : float, optional
        ``t0`` in s.
    stepping : {"jacobi", "gauss-seidel"}, optional
        Jacobi: all instances step on the outputs of the previous communication
        point. Gauss-Seidel: instances step one after another in `order`, each
        on the latest outputs, including those of this step.
    order : sequence of str, optional
        Gauss-Seidel stepping order, a permutation of the component names;
        default the order of `components`. Irrelevant for Jacobi.
    record : sequence of (str, str), optional
        ``(component, variable)`` outputs to record besides the connected
        outputs, which are always recorded.
    logging : bool, optional
        ``loggingOn`` of every instance (pythonfmu delivers error text only
        when it is on).
    guards : sequence of Bound or Streak, optional
        Sanity guards checked at every communication point before it is
        recorded; their outputs are recorded too.
    check_finite : bool, optional
        Stop the run (:class:`GuardError`) as soon as any recorded output is
        NaN or infinite, before recording it.

    Raises
    ------
    ValueError
        If a component, variable, connection, parameter, record entry, guard,
        the time grid, `stepping` or `order` is invalid; the message names the
        offending component and variable.

    Attributes
    ----------
    columns : list of str
        Recorded columns, ``"time"`` first, then ``"<component>.<variable>"``
        for every connected or recorded output (component order; within a
        component Real, then Integer, then Boolean, each in declaration order).
    n_steps : int
        Number of communication steps.
    """

    def __init__(self, components: Sequence[ComponentSpec], connections: Sequence[Connection],
                 step_size: float, stop_time: float, *, start_time: float = 0.0,
                 stepping: str = "jacobi", order: Sequence[str] | None = None,
                 record: Sequence[tuple[str, str]] | None = None, logging: bool = True,
                 guards: Sequence[Bound | Streak] = (), check_finite: bool = True) -> None:
        self.n_steps = _validate_grid(step_size, start_time, stop_time)
        self._plans = _plan_components(components)
        self.order = _validate_order(stepping, order, list(self._plans))
        guards = tuple(guards)
        owners = _plan_io(self._plans, connections, record, guards)
        self.columns = ["time", *(f"{c}.{v}" for c, v in owners)]
        self._owners = owners
        self.guards = guards
        self.check_finite = bool(check_finite)
        self.step_size = float(step_size)
        self.start_time = float(start_time)
        self.stop_time = float(stop_time)
        self.stepping = stepping
        self.logging = bool(logging)

    def run(self, recorder: Recorder | None = None,
            progress: Callable[[int, int], object] | None = None,
            interrupt: Callable[[], str | None] | None = None) -> RunResult:
        """Instantiate, initialise, step to the stop time, and free everything.

        Parameters
        ----------
        recorder : Recorder, optional
            Receives every communication point, ``t0`` included; a new
            `MemoryRecorder` if None. Closed at the end, also after a failure.
        progress : callable, optional
            ``progress(k, n_steps)`` after each step, ``k`` = steps done.
        interrupt : callable, optional
            ``interrupt()`` after each instance is loaded and after each step: a
            reason (e.g. ``"SIGTERM"``) stops the run there with
            :class:`RunInterrupted`; None goes on.

        Returns
        -------
        RunResult
            With ``completed=True``.

        Raises
        ------
        MasterError
            If an FMI call of an instance returns a status worse than
            ``fmi2Warning`` (or an instance cannot be loaded or created), or,
            as its subclass GuardError, if a sanity guard trips, or as
            RunInterrupted when ``interrupt`` said so; raised after every
            instance is freed and the recorder is closed.  Its ``result``
            holds the steps completed (and recorded) before.
        """
        guard_pythonfmu_exit()
        recorder = MemoryRecorder() if recorder is None else recorder
        run = _Run(self, recorder, progress, interrupt)
        return run.execute()


class _Run:
    """State of one :meth:`Master.run`: loaded instances, buffers, step counter."""

    def __init__(self, master: Master, recorder: Recorder, progress, interrupt=None) -> None:
        self.master = master
        self.recorder = recorder
        self.progress = progress
        self.interrupt = interrupt
        self.slaves: list[_Slave] = []
        self.unzip_dirs: dict[Path, str] = {}
        self.out_buffer = np.zeros(len(master.columns) - 1)
        self.step_wall_times = np.zeros(master.n_steps)
        self.steps = 0
        self.time = master.start_time
        self.started = _time.perf_counter()
        self.recorder_open = False
        self.guards = _Guards(master._owners, master.guards, master.check_finite)

    def execute(self) -> RunResult:
        """Run to the stop time, always cleaning up; see `Master.run`."""
        try:
            try:
                self._start()
                self._record_open()
                self._loop()
                for slave in self.slaves:
                    slave.terminate()
            finally:
                self._release()
        except _CallFailed as exc:
            raise MasterError(exc.slave.name, self.time, exc.slave.messages, exc.reason,
                              self._result(completed=False)) from None
        except _GuardTripped as exc:
            messages = next((slave.messages for slave in self.slaves if slave.name == exc.component), [])
            raise GuardError(exc.component, exc.time, messages, exc.reason, self._result(completed=False)) from None
        except _StopAsked as exc:
            raise RunInterrupted("master", self.time, [], exc.reason, self._result(completed=False)) from None
        return self._result(completed=True)

    def _check_interrupt(self) -> None:
        """Raise `_StopAsked` when ``interrupt()`` gives a reason."""
        reason = self.interrupt() if self.interrupt is not None else None
        if reason:
            raise _StopAsked(reason)

    def _result(self, completed: bool) -> RunResult:
        """Return the run's outcome so far."""
        return RunResult(steps=self.steps, completed=completed,
                         wall_time_s=_time.perf_counter() - self.started,
                         step_wall_times=self.step_wall_times[: self.steps].copy(),
                         recorder=self.recorder, warnings=_warnings(self.slaves))

    def _start(self) -> None:
        """Extract each FMU file once, then load, instantiate and initialise every instance."""
        master = self.master
        for plan in master._plans.values():
            self._check_interrupt()
            if plan.path not in self.unzip_dirs:
                self._extract(plan)
            self._load(plan, self.unzip_dirs[plan.path])
        self._check_interrupt()
        for slave in self.slaves:
            slave.initialise(master.start_time)
            slave.bind(self.out_buffer)

    def _extract(self, plan: _ComponentPlan) -> None:
        """Extract an FMU file into a temporary folder of its own (removed by `_release`, also
        when the extraction fails half way)."""
        try:
            unzip_dir = str(make_temp_dir(plan.path.stem))
            self.unzip_dirs[plan.path] = unzip_dir
            extract(str(plan.path), unzipdir=unzip_dir)
        except (OSError, zipfile.BadZipFile) as exc:
            what = describe_os_error(exc) if isinstance(exc, OSError) else str(exc)
            raise MasterError(plan.spec.name, self.time, [], f"cannot extract {plan.spec.fmu} ({what})") from None

    def _load(self, plan: _ComponentPlan, unzip_dir: str) -> None:
        """Load the library and instantiate one component, keeping it for cleanup."""
        try:
            slave = _Slave(plan, unzip_dir)
        except Exception as exc:  # fmpy raises bare Exception when the library cannot be loaded
            raise MasterError(plan.spec.name, self.time, [], f"cannot load FMU: {exc}") from exc
        self.slaves.append(slave)
        slave.instantiate(self.master.logging)

    def _record_open(self) -> None:
        """Open the recorder and record the initial communication point."""
        self.recorder.open(self.master.columns)
        self.recorder_open = True
        for slave in self.slaves:
            if slave.has_outputs:
                slave.read_outputs(self.out_buffer)
        if self.guards.active:
            self.guards.check(self.time, self.out_buffer)
        self.recorder.append(self.time, self.out_buffer)

    def _loop(self) -> None:
        """Step every instance ``n_steps`` times with the chosen coupling."""
        master = self.master
        by_name = {slave.name: slave for slave in self.slaves}
        ordered = [by_name[name] for name in master.order]
        step = self._jacobi_step if master.stepping == "jacobi" else self._gauss_seidel_step
        step_plan = self._jacobi_plan(ordered) if master.stepping == "jacobi" else ordered
        h = master.step_size
        out_buffer = self.out_buffer
        append = self.recorder.append
        progress = self.progress
        n_steps = master.n_steps
        wall = self.step_wall_times
        clock = _time.perf_counter
        check = self.guards.check if self.guards.active else None
        interrupt = self.interrupt
        for k in range(n_steps):
            began = clock()
            self.time = t = master.start_time + k * h
            step(step_plan, t, h, out_buffer)
            t_next = master.start_time + (k + 1) * h
            if check is not None:
                check(t_next, out_buffer)
            self.steps = k + 1
            self.time = t_next
            append(t_next, out_buffer)
            wall[k] = clock() - began
            if progress is not None:
                progress(k + 1, n_steps)
            if interrupt is not None and k + 1 < n_steps and interrupt():
                raise _StopAsked(interrupt())

    def _jacobi_plan(self, slaves: Sequence[_Slave]) -> tuple[list, list, list]:
        """Return ``(input writers, steppers, output readers)`` as bound methods."""
        return ([s.write_inputs for s in slaves if s.has_inputs],
                [s.do_step for s in slaves],
                [s.read_outputs for s in slaves if s.has_outputs])

    @staticmethod
    def _jacobi_step(plan, t: float, h: float, out_buffer: np.ndarray) -> None:
        """Set all inputs from the current outputs, step all, then read all outputs."""
        writers, steppers, readers = plan
        for write in writers:
            write(out_buffer)
        for do_step in steppers:
            do_step(t, h)
        for read in readers:
            read(out_buffer)

    @staticmethod
    def _gauss_seidel_step(ordered: Sequence[_Slave], t: float, h: float, out_buffer: np.ndarray) -> None:
        """Step the instances one after another, each on the latest outputs."""
        for slave in ordered:
            if slave.has_inputs:
                slave.write_inputs(out_buffer)
            slave.do_step(t, h)
            if slave.has_outputs:
                slave.read_outputs(out_buffer)

    def _release(self) -> None:
        """Close the recorder, free every instance and remove the extracted files.

        Instances of an FMU one of whose instances returned ``fmi2Fatal`` are
        left alone, as FMI 2.0 demands (pythonfmu would even corrupt the heap:
        its ``fmi2FreeInstance`` after a fatal error releases the Python
        objects a second time).
        """
        try:
            if self.recorder_open:
                self.recorder.close()
        finally:
            poisoned = {slave.plan.path for slave in self.slaves if slave.failed_status >= _FATAL_STATUS}
            for slave in reversed(self.slaves):
                if slave.plan.path in poisoned:
                    slave.messages.append(_FATAL_NOTE)
                else:
                    slave.release()
            for unzip_dir in self.unzip_dirs.values():
                remove_temp_dir(Path(unzip_dir))
