"""Shared base class of every FMU of the component set.

:class:`FormationSlave` extends :class:`pythonfmu.Fmi2Slave` with what
pythonfmu 0.7.0 lacks or gets wrong for this project:

- all Real variables live in one float64 buffer :attr:`FormationSlave.r`, read
  and written by vectorised ``get_real``/``set_real`` (value reference ->
  buffer index through one integer array);
- units: ``<UnitDefinitions>`` and ``unit=`` on every ``<Real>`` (pythonfmu
  issue 33), taken from :data:`UNITS`;
- ``<ModelStructure><InitialUnknowns>`` (pythonfmu issue 193), so that
  ``fmpy validate`` reports no problems;
- no FMI call ever raises (see "Errors" below): a failure is logged with its
  reason (and traceback) and reported by the status pythonfmu lets us return;
- FMU state (``fmi2Get/Set/Serialize/DeSerializeFMUstate``, built with
  ``canGetAndSetFMUstate`` and ``canSerializeFMUstate``): the Real buffer, the
  other variables, the life-cycle mode and the subclass's hidden state
  (:meth:`FormationSlave.get_hidden_state`), as a JSON-serialisable dict;
- the FMU's source hash, read from ``resources/source_hash.txt`` (written by
  :mod:`fmus.build`), becomes the modelDescription ``version``;
- what the host needs (:func:`fmus.host.host_sentence`, from ``resources/requirements.txt``)
  ends the model description's ``description``;
- a failure of ``__init__`` in ``fmi2Instantiate`` gives a stand-in that says why instead of a
  NULL instance (:class:`fmus.host.GuardedMeta`), and every instance guards the process exit
  against pythonfmu 0.7.0's heap corruption (:func:`fmus.host.guard_exit`).

A subclass registers its variables in ``__init__`` with :meth:`add_real`,
:meth:`add_real_array`, :meth:`add_integer`, :meth:`add_boolean` and
:meth:`add_string`, builds its derived objects in :meth:`setup` (called when
initialisation mode is left, after the master has set the parameters),
advances in :meth:`step`, and saves and restores whatever else decides its next
outputs in :meth:`get_hidden_state` / :meth:`set_hidden_state`.

Errors: what pythonfmu 0.7.0 permits
------------------------------------
pythonfmu's C layer calls one Python method per FMI function and derives the
status from it alone:

- a Python exception escaping *any* method (``set_real``, ``get_real``,
  ``exit_initialization_mode``, ``do_step``, ``_get_fmu_state``, ...) becomes
  ``fmi2Fatal``; the logged text is only "Fatal py exception encountered:
  [<call>] PyObject_CallMethod / unknown error" (the exception's message is
  lost, messages the method logged before raising are delivered), and
  pythonfmu releases a reference to the Python instance each time: later calls,
  ``fmi2Terminate`` and ``fmi2FreeInstance`` are undefined (they may work, or
  crash the process; measured both);
- otherwise every call returns ``fmi2OK``, except ``fmi2DoStep``, which returns
  ``fmi2Discard`` when ``do_step`` returns False; return values of the setters,
  of ``exit_initialization_mode`` etc. are ignored.  There is no way to return
  ``fmi2Error`` or ``fmi2Warning``;
- messages reach the host only with ``loggingOn`` (fmpy:
  ``instantiate(loggingOn=True)``), with the status given to :meth:`log`.

So nothing here raises, and every refusal is an ``fmi2Error``-level log
message now plus ``fmi2Discard`` from the next ``fmi2DoStep`` (which does not
advance the instance):

=======================================  ======================================================
call                                     behaviour (FMI 2.0 asks for fmi2Error unless noted)
=======================================  ======================================================
setReal/Integer/Boolean/String with a    fmi2OK, logged, *nothing* of the call is stored; the
non-finite Real, an unknown or           next fmi2DoStep returns fmi2Discard with the reason
wrong-type value reference, or a         (refusals before initialisation ends make
variable not settable in this mode       exitInitializationMode fail, see below)
(an output, a calculated parameter, a
fixed parameter after initialisation,
anything after fmi2Terminate)
getReal/... with an unknown or           fmi2OK, NaN (0, False, "") returned for those, logged;
wrong-type value reference               the next fmi2DoStep returns fmi2Discard
exitInitializationMode whose             fmi2OK, logged with the traceback; the instance stays
:meth:`setup` fails (bad parameter)      unusable: every fmi2DoStep returns fmi2Discard with the
                                         reason (until fmi2Reset or a valid fmi2SetFMUstate)
fmi2DoStep before initialisation ends,   fmi2Discard, logged
after fmi2Terminate, with a bad step
size (not finite and > 0, or above
``max_step_size``, or one the FMU
refuses: a controller's step that is
not its sampling time), whose step
raises or gives non-finite outputs
enterInitializationMode /                fmi2OK, logged; the next fmi2DoStep returns fmi2Discard
exitInitializationMode out of order
fmi2SetFMUstate with a malformed or      fmi2OK, logged, nothing restored; the next fmi2DoStep
foreign state (other FMU, other          returns fmi2Discard
sources), fmi2DeSerializeFMUstate of
bytes that are not a state
=======================================  ======================================================

FMU state
---------
``_get_fmu_state`` returns a new dict (``format``, ``model``, ``source_hash``,
``mode``, ``failure``, ``r``, ``iv`` and ``hidden``: :meth:`get_hidden_state`
once set up) that shares nothing with the instance; ``_set_fmu_state`` checks
it completely before changing anything, never mutates or keeps it, and
restores by copying.  When the state's parameters differ from those the
instance was set up with (e.g. a fresh instance), :meth:`setup` runs first on
the restored parameters, then the saved buffer and hidden state are put back.
pythonfmu serialises the dict with :mod:`json` (floats round-trip exactly).
"""
from __future__ import annotations

import json
import math
import operator
import struct
import traceback
from abc import abstractmethod
from dataclasses import fields
from functools import partial
from pathlib import Path
from typing import Any, Callable, NamedTuple, Sequence
from xml.etree.ElementTree import Element, SubElement

import numpy as np
from pythonfmu import DefaultExperiment, Fmi2Slave
from pythonfmu.enums import Fmi2Causality, Fmi2Initial, Fmi2Status, Fmi2Variability
from pythonfmu.variables import Boolean, Integer, Real, ScalarVariable, String

from fmus.host import GuardedMeta, guard_exit, host_sentence, read_requirements
from wmr.params import RobotParams

#: name of the file, under the FMU's ``resources/``, that holds the source hash
SOURCE_HASH_FILE = "source_hash.txt"

_INF = math.inf

#: number of distinct value-reference lists whose buffer indices are cached
INDEX_CACHE_SIZE = 256

#: life-cycle modes, in order (FMI 2.0 co-simulation states "instantiated", "initialization
#: mode", "slave initialized" = step, "terminated")
INSTANTIATED, INITIALISATION, STEP, TERMINATED = MODES = (
    "instantiated", "initialisation", "step", "terminated")

#: ``format`` entry of every FMU state of this component set
STATE_FORMAT = "formation-fmu-state/1"

#: every unit a Real variable may carry, with its SI base-unit exponents
UNITS: dict[str, dict[str, int]] = {
    "1": {},
    "m": {"m": 1},
    "rad": {"rad": 1},
    "s": {"s": 1},
    "m/s": {"m": 1, "s": -1},
    "rad/s": {"rad": 1, "s": -1},
    "1/s": {"s": -1},
    "1/s2": {"s": -2},
    "kg": {"kg": 1},
    "kg.m2": {"kg": 1, "m": 2},
    "N.m": {"kg": 1, "m": 2, "s": -2},
}


def read_source_hash(resources: str | None) -> str | None:
    """Source hash stored in an FMU's resources directory.

    Parameters
    ----------
    resources : str or None
        Path of the (unpacked) ``resources`` directory.

    Returns
    -------
    str or None
        The hex digest, or None when there is no hash file.
    """
    if resources is None:
        return None
    path = Path(resources) / SOURCE_HASH_FILE
    return path.read_text(encoding="ascii").strip() if path.is_file() else None


def _as_enum(enum_type, value):
    """``value`` as a member of ``enum_type`` (strings are member names); None stays None."""
    if value is None:
        return None
    return enum_type[value] if isinstance(value, str) else enum_type(value)


def _defaults(causality: Fmi2Causality, variability, initial, real: bool):
    """Variability and initial of a variable, with this project's defaults.

    Parameters are fixed and exact; calculated parameters fixed and
    calculated; inputs continuous (discrete unless Real) with no ``initial``;
    outputs and locals continuous (discrete unless Real) and calculated.
    """
    if causality in (Fmi2Causality.parameter, Fmi2Causality.calculatedParameter):
        exact = causality == Fmi2Causality.parameter
        return (variability or Fmi2Variability.fixed,
                initial or (Fmi2Initial.exact if exact else Fmi2Initial.calculated))
    time_varying = Fmi2Variability.continuous if real else Fmi2Variability.discrete
    if causality == Fmi2Causality.input:
        return variability or time_varying, None
    return variability or time_varying, initial or Fmi2Initial.calculated


def _settable_modes(causality: Fmi2Causality, variability: Fmi2Variability,
                    initial: Fmi2Initial | None) -> dict[str, bool]:
    """In which modes FMI 2.0 allows ``fmi2Set<Type>`` on a variable (co-simulation state
    machine): before initialisation, inputs and variables with an exact or approximate
    start; in initialisation mode, inputs and exact ones; when stepping, inputs and tunable
    parameters; never after fmi2Terminate, never a constant."""
    if variability == Fmi2Variability.constant:
        return dict.fromkeys(MODES, False)
    is_input = causality == Fmi2Causality.input
    return {INSTANTIATED: is_input or initial in (Fmi2Initial.exact, Fmi2Initial.approx),
            INITIALISATION: is_input or initial == Fmi2Initial.exact,
            STEP: is_input or (causality == Fmi2Causality.parameter
                               and variability == Fmi2Variability.tunable),
            TERMINATED: False}


class _RealRefs(NamedTuple):
    """A checked list of Real value references: buffer indices, whether all of them may be set
    in each mode, the ``struct`` of as many doubles :meth:`FormationSlave.set_real` packs
    their values with, and the cheapest way to read and write them: ``span``, the byte range
    of :attr:`FormationSlave.r` they fill when the indices are consecutive and increasing (else None), and
    ``get``, a function of the buffer and its memoryview that returns their values as a list."""

    index: np.ndarray
    vr: np.ndarray
    settable: dict[str, bool]
    pack: struct.Struct
    span: slice | None
    get: Callable[[np.ndarray, memoryview], list]


#: value-reference lists up to this length are cached by their tuple, longer ones by their values
#: packed as unsigned ints: hashing and comparing the bytes is cheaper than the tuple's
#: per-element hash and compare from about 16 references on (measured)
SHORT_KEY = 16

#: scattered buffer indices up to this many are read one by one, more with NumPy's gather (measured)
SHORT_GET = 8


def _key_struct(n: int, cache: dict[int, struct.Struct] = {}) -> struct.Struct:  # noqa: B006 (a cache)
    """The ``struct`` that packs ``n`` value references (unsigned 32-bit, as FMI's)."""
    packer = cache.get(n)
    if packer is None:
        packer = cache[n] = struct.Struct(f"={n}I")
    return packer


def _refs_key(vrs: Sequence[int]):
    """Cache key of a value-reference list: its tuple (short lists) or its packed bytes; its tuple
    also when it does not pack (a negative or huge reference, a non-integer), so that the lookup
    reports it."""
    if len(vrs) <= SHORT_KEY:
        return tuple(vrs)
    try:
        return _key_struct(len(vrs)).pack(*vrs)
    except struct.error:
        return tuple(vrs)


def span_of(indices) -> slice | None:
    """Buffer ``indices`` (any shape, read in C order) as a slice when they are consecutive and
    increasing (``r[span_of(i)]`` is then a view of them), else None."""
    items = np.asarray(indices, np.intp).ravel().tolist()
    if items and items == list(range(items[0], items[0] + len(items))):
        return slice(items[0], items[-1] + 1)
    return None


def buffer_slice(indices) -> slice:
    """:func:`span_of` for variables registered one after the other: ValueError when their
    ``indices`` are not consecutive."""
    span = span_of(indices)
    if span is None:
        raise ValueError(f"buffer indices {np.ravel(indices).tolist()} are not consecutive")
    return span


def _list_getter(index: np.ndarray) -> Callable[[np.ndarray, memoryview], list]:
    """The fastest reader of the buffer indices ``index`` (measured per size),
    a function of the buffer and its memoryview: a slice of the memoryview for consecutive
    indices, an ``itemgetter`` on it for up to :data:`SHORT_GET` scattered ones, else NumPy's
    gather."""
    span = span_of(index)
    if span is not None:
        return lambda r, view: view[span].tolist()
    items = index.tolist()
    if not items:
        return lambda r, view: []
    if len(items) == 1:
        (item,) = items
        return lambda r, view: [view[item]]
    if len(items) <= SHORT_GET:
        pick = operator.itemgetter(*items)
        return lambda r, view: list(pick(view))
    return lambda r, view: r[index].tolist()


def _names_getter(names: list[str]) -> Callable[[dict], list]:
    """A function of a dict that returns its values at ``names``, as a new list."""
    if not names:
        return lambda iv: []
    if len(names) == 1:
        (name,) = names
        return lambda iv: [iv[name]]
    pick = operator.itemgetter(*names)
    return lambda iv: list(pick(iv))


class StateError(ValueError):
    """An FMU state that cannot be restored into this instance."""


#: robot parameters shared by the FMUs: (name, unit, description), from the fields of RobotParams
ROBOT_PARAMETERS = tuple((f.name, f.metadata["unit"], f.metadata["description"]) for f in fields(RobotParams))


class FormationSlave(Fmi2Slave, metaclass=GuardedMeta):
    """Abstract base of the project's co-simulation slaves.

    Attributes
    ----------
    r : (n,) float64 array
        Values of all Real variables, in registration order.  It is
        reallocated while variables are registered: index it afresh
        (``self.r[i]``) rather than keeping views made in ``__init__``.
    iv : dict[str, int | bool | str]
        Values of the Integer, Boolean and String variables, by name.
    source_hash : str or None
        Hash of the sources the FMU was built from (None when run unbuilt).
    """

    #: no stop time: a component has none of its own (a scenario's runs last from seconds to
    #: minutes; the SSP and the container FMU carry theirs); the step is the paper's Ts
    #: (docs/choices.md), the controllers' default sampling time
    default_experiment = DefaultExperiment(start_time=0.0, step_size=0.05)

    #: largest communication step [s] fmi2DoStep takes (larger ones are discarded)
    max_step_size: float = math.inf

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        guard_exit(self.resources, type(self).__name__)
        self.r = np.zeros(0)
        self.iv: dict[str, int | bool | str] = {}
        self._vr_to_index: list[int] = []  # per value reference, -1 for non-Real
        self._vr_names: list[str] = []  # per value reference
        self._vr_types: list[type] = []  # per value reference: Real, Integer, Boolean or String
        self._units: list[str] = []  # per buffer index
        self._names: list[str] = []  # per buffer index
        self._output_index = np.zeros(0, dtype=np.intp)
        self._output_view: np.ndarray | None = None  # made by the first do_step (_outputs)
        self._output_gather = False  # the outputs are not consecutive (found by _outputs)
        self._registered: set[str] = set()
        self._index_cache: dict[tuple[int, ...] | bytes, _RealRefs] = {}
        # per type: references -> reader of their values in iv (_names_getter)
        self._other_cache: dict[type, dict[tuple, Callable[[dict], list]]] = {
            Integer: {}, Boolean: {}, String: {}}
        self._index_to_vr: list[int] = []  # per buffer index
        self._settable: dict[str, list[bool]] = {mode: [] for mode in MODES}  # per value reference
        self._tables: tuple | None = None  # the two above as arrays, made on first lookup
        self._view: memoryview | None = None  # r as doubles, made with the tables
        self._bytes: memoryview | None = None  # r as bytes, made with the tables
        self._param_index: list[int] = []  # buffer indices of the Real parameters
        self._param_names: list[str] = []  # names of the other parameters
        self._convert: dict[str, type] = {}  # iv name -> type
        self._mode = INSTANTIATED
        self._initialised = False  # setup() succeeded and its objects are current
        self._failure: str | None = None  # why the instance cannot step (sticky)
        self._pending: list[str] = []  # refused calls, reported by the next doStep
        self._setup_fingerprint: tuple | None = None  # parameters of the last successful setup()
        self.source_hash = read_source_hash(self.resources)
        if self.source_hash is not None:
            self.version = self.source_hash

    # Registration ----------------------------------------------------------
    def add_real(self, name: str, causality, unit: str, description: str, start: float = 0.0,
                 variability=None, initial=None) -> int:
        """Register one Real variable.

        Parameters
        ----------
        name : str
            FMI name (registered with ``nested=False``: dots, brackets and
            underscores are literal).
        causality : Fmi2Causality or str
        unit : str
            A key of :data:`UNITS`.
        description : str
            Non-empty; state the meaning and the unit.
        start : float
            Initial value, written to the modelDescription when the variable
            needs a start (parameters, inputs, exact outputs).
        variability, initial : Fmi2Variability, Fmi2Initial, str or None
            Override the defaults of :func:`_defaults`.

        Returns
        -------
        int
            Index of the variable in :attr:`r`.
        """
        return self.add_real_array(name, None, causality, unit, description, start,
                                   variability, initial).start

    def add_real_array(self, name: str, n: int | None, causality, unit: str, description: str,
                       start: float | Sequence[float] = 0.0, variability=None,
                       initial=None) -> slice:
        """Register Real scalars ``name[1]..name[n]`` (FMI 2 has no arrays).

        Parameters are those of :meth:`add_real`, plus ``n``, the number of
        elements (None registers the single scalar ``name``), and ``start``,
        a scalar or ``n`` values.

        Returns
        -------
        slice
            The elements' indices in :attr:`r`.
        """
        if unit not in UNITS:
            raise ValueError(f"{name}: unit {unit!r} is not one of {sorted(UNITS)}")
        names = [name] if n is None else [f"{name}[{k + 1}]" for k in range(n)]
        if type(start) is float or type(start) is int:  # (the common case, without NumPy's calls)
            if not math.isfinite(start):
                raise ValueError(f"{name}: start values must be finite, got {start!r}")
            values = [float(start)] * len(names)
        else:
            values = np.broadcast_to(np.asarray(start, dtype=float), (len(names),))
            if not np.isfinite(values).all():
                raise ValueError(f"{name}: start values must be finite, got {start!r}")
        causality = _as_enum(Fmi2Causality, causality)
        first = self.r.size
        self._register(Real, names, causality, description, variability, initial, first=first)
        self.r = np.concatenate([self.r, values])
        self._output_view, self._output_gather = None, False  # (a view of the old buffer)
        self._units.extend([unit] * len(names))
        self._names.extend(names)
        if causality == Fmi2Causality.output:
            self._output_index = np.append(self._output_index, np.arange(first, self.r.size))
        return slice(first, self.r.size)

    def add_integer(self, name: str, causality, description: str, start: int = 0,
                    variability=None, initial=None) -> None:
        """Register an Integer variable; its value is ``self.iv[name]``."""
        self._add_other(Integer, int, name, causality, description, start, variability, initial)

    def add_boolean(self, name: str, causality, description: str, start: bool = False,
                    variability=None, initial=None) -> None:
        """Register a Boolean variable; its value is ``self.iv[name]``."""
        self._add_other(Boolean, bool, name, causality, description, start, variability, initial)

    def add_string(self, name: str, causality, description: str, start: str = "",
                   variability=None, initial=None) -> None:
        """Register a String variable; its value is ``self.iv[name]``."""
        self._add_other(String, str, name, causality, description, start, variability, initial)

    def _add_other(self, var_type, convert, name, causality, description, start, variability,
                   initial) -> None:
        self._register(var_type, [name], _as_enum(Fmi2Causality, causality), description,
                       variability, initial, convert=convert)
        self.iv[name] = convert(start)
        self._convert[name] = convert

    def _register(self, var_type, names, causality, description, variability, initial,
                  first: int = -1, convert=None) -> None:
        """Register the scalars ``names`` of one type and causality, all at once.

        Reals (``first`` >= 0, their first buffer index; the indices follow in order) or
        one other variable (``convert``).  What the FMI calls need (name and type per value
        reference, buffer indices, settable modes) goes into tables now; the pythonfmu
        variable objects of :attr:`vars` are made when it is first read (:meth:`_build_vars`;
        the model description, error messages, never a transfer), which was most of the
        start-up of a controller instance (1254 variables)."""
        if not description:
            raise ValueError(f"{names[0]}: every variable needs a description")
        registered = self._registered
        if not registered.isdisjoint(names):
            taken = next(n for n in names if n in registered)
            raise ValueError(f"{taken}: already registered")
        registered.update(names)
        variability, initial = _defaults(causality, _as_enum(Fmi2Variability, variability),
                                         _as_enum(Fmi2Initial, initial), var_type is Real)
        n = len(names)
        vr0 = len(self._vr_names)
        self._unbuilt.append((var_type, names, vr0, first, convert, causality, description, variability, initial))
        self._vr_names.extend(names)
        self._vr_types.extend([var_type] * n)
        if first >= 0:  # (lists: np.append per variable made registration quadratic)
            self._vr_to_index.extend(range(first, first + n))
            self._index_to_vr.extend(range(vr0, vr0 + n))
        else:
            self._vr_to_index.append(-1)
        for mode, ok in _settable_modes(causality, variability, initial).items():
            self._settable[mode].extend([ok] * n)
        self._tables = self._view = self._bytes = None
        self._index_cache.clear()  # (its references stay valid, but the fast paths use the views)
        for cache in self._other_cache.values():
            cache.clear()
        if causality == Fmi2Causality.parameter:
            if first >= 0:
                self._param_index.extend(range(first, first + n))
            else:
                self._param_names.extend(names)

    @property
    def vars(self) -> dict[int, ScalarVariable]:
        """pythonfmu's table of the variables, value reference -> variable (made on first use)."""
        if self._unbuilt:
            self._build_vars()
        return self._vars

    @vars.setter
    def vars(self, value) -> None:  # (Fmi2Slave.__init__ sets the empty table)
        self._vars = value
        self._unbuilt: list[tuple] = []  # registrations whose variable objects are not made yet

    def _build_vars(self) -> None:
        """Make the variables registered since the last call: pythonfmu's own classes with the
        attributes its ``ScalarVariable.__init__`` and ``Fmi2Slave.register_variable(var,
        nested=False)`` give them (same attribute order, so the same model description),
        their getters and setters reading and writing the variable."""
        new, vars_, get, put = object.__new__, self._vars, self._get_scalar, self._set_scalar
        for var_type, names, vr0, first, convert, causality, description, variability, initial in self._unbuilt:
            if first >= 0:
                accessors = [(partial(get, i), partial(put, i)) for i in range(first, first + len(names))]
            else:
                (name,) = names
                accessors = [(partial(self.iv.__getitem__, name), partial(self._set_other, name, convert))]
            own_attrs = f"_{var_type.__name__}__attrs"  # the start of Real/Integer/Boolean/String
            for vr, name, (getter, setter) in zip(range(vr0, vr0 + len(names)), names, accessors):
                var = new(var_type)
                var.__dict__ = {
                    "getter": getter, "setter": setter, "local_name": name.rpartition(".")[2],
                    "_ScalarVariable__attrs": {"name": name, "valueReference": vr, "description": description,
                                               "causality": causality, "variability": variability,
                                               "initial": initial},
                    own_attrs: {"start": None}}
                vars_[vr] = var
        self._unbuilt.clear()

    def _var_of(self, vr, var_type) -> str | None:
        """The name of variable ``vr`` when it is one of ``var_type`` (else None)."""
        vr = int(vr)
        if 0 <= vr < len(self._vr_names) and issubclass(self._vr_types[vr], var_type):
            return self._vr_names[vr]
        return None

    def _get_scalar(self, index: int) -> float:
        return float(self.r[index])

    def _set_scalar(self, index: int, value: float) -> None:
        self.set_real([self._index_to_vr[index]], [value])

    def _set_other(self, name: str, convert, value) -> None:
        # direct store: pythonfmu's per-variable setter; the checked FMI path is set_integer etc.
        self.iv[name] = convert(value)

    # Vectorised access ---------------------------------------------------------
    def _real_refs(self, vrs: Sequence[int]) -> _RealRefs:
        """Checked Real value references; KeyError or TypeError for any other.

        Masters repeat the same few reference lists every step: the last
        :data:`INDEX_CACHE_SIZE` distinct lists are cached (key: :func:`_refs_key`).
        """
        key = _refs_key(vrs)
        refs = self._index_cache.get(key)
        if refs is None:
            refs = self._lookup_real_refs(tuple(vrs))
            if len(self._index_cache) >= INDEX_CACHE_SIZE:
                self._index_cache.clear()
            self._index_cache[key] = refs
        return refs

    def _lookup_real_refs(self, vrs: tuple[int, ...]) -> _RealRefs:
        if self._tables is None:
            self._tables = (np.array(self._vr_to_index, dtype=np.intp),
                            np.array([self._settable[m] for m in MODES], dtype=bool))  # (mode, vr)
            # views of the buffer for the fast paths (r is final once registration ends; a
            # registration resets them with the cache)
            self._view = memoryview(self.r)
            self._bytes = self._view.cast("B")
        vr_to_index, settable = self._tables
        vr = np.asarray(vrs, dtype=np.int64)
        if vr.size and (vr.min() < 0 or vr.max() >= vr_to_index.size):
            raise KeyError(f"unknown valueReference in {vr.tolist()}")
        index = vr_to_index[vr]
        if (index < 0).any():
            first = int(vr[index < 0][0])
            raise TypeError(f"Variable with valueReference={first} is not of type Real!")
        span = span_of(index)
        return _RealRefs(index, vr, dict(zip(MODES, settable[:, vr].all(axis=1).tolist())),
                         struct.Struct(f"{vr.size}d"),  # (native: a fifth cheaper than "=")
                         None if span is None else slice(8 * span.start, 8 * span.stop),
                         _list_getter(index))

    def _bad_refs(self, vrs: Sequence[int], var_type) -> list[str]:
        """Describe the references of ``vrs`` that are unknown or not of ``var_type``."""
        n = len(self._vr_names)
        unknown = [int(vr) for vr in vrs if not 0 <= int(vr) < n]
        wrong = [f"{self._vr_names[int(vr)]} (valueReference {int(vr)})" for vr in vrs
                 if 0 <= int(vr) < n and not issubclass(self._vr_types[int(vr)], var_type)]
        out = [f"unknown value reference(s) {unknown}"] if unknown else []
        if wrong:
            out.append(f"not {var_type.__name__} variable(s): {', '.join(wrong)}")
        return out

    def get_real(self, vrs: Sequence[int]) -> list[float]:
        """Values of the Real variables ``vrs`` (a list, as the C side requires).

        An unknown or non-Real reference gives NaN, logged (never raises).
        """
        refs = self._index_cache.get(tuple(vrs) if len(vrs) <= SHORT_KEY else _refs_key(vrs))
        if refs is not None:  # (the cache lookup of _real_refs inlined: the master's every call)
            return refs.get(self.r, self._view)
        try:
            return self._real_refs(vrs).get(self.r, self._view)
        except (KeyError, TypeError):
            pass
        out = [float(self.r[self._vr_to_index[int(vr)]])
               if 0 <= int(vr) < len(self._vr_to_index) and self._vr_to_index[int(vr)] >= 0
               else math.nan for vr in vrs]
        self._refuse("fmi2GetReal", self._bad_refs(vrs, Real), "NaN returned for them")
        return out

    def set_real(self, vrs: Sequence[int], values: Sequence[float]) -> None:
        """Set Real variables, or refuse the whole call (log, store nothing, never raise).

        Refused: a NaN or infinite value, an unknown or non-Real reference, a
        variable that may not be set in the current mode (:func:`_settable_modes`).

        Fast path (every call of a master that sets valid values): the cached references, the
        values packed at C speed and one finiteness test of their sum -- NaN or an infinity
        makes the sum non-finite; a sum that overflows from finite values takes the exact path,
        which refuses nothing then.
        """
        refs = self._index_cache.get(tuple(vrs) if len(vrs) <= SHORT_KEY else _refs_key(vrs))
        if refs is not None and refs.settable[self._mode]:
            try:
                packed = refs.pack.pack(*values)
                finite = math.isfinite(sum(values))  # (no NumPy test: it would warn on a NaN)
            except (struct.error, TypeError, ValueError, OverflowError):
                finite = False
            if finite:
                if refs.span is not None:
                    self._bytes[refs.span] = packed
                else:
                    self.r[refs.index] = np.frombuffer(packed)
                return None
        return self._set_real_checked(vrs, values)

    def _set_real_checked(self, vrs: Sequence[int], values: Sequence[float]) -> None:
        """:meth:`set_real` value by value: store, or refuse with the reasons."""
        try:
            refs = self._real_refs(vrs)
        except (KeyError, TypeError):
            return self._refuse("fmi2SetReal", self._bad_refs(vrs, Real))
        try:  # pythonfmu passes a list of floats: packed at C speed, about half of np.asarray's cost
            values = np.frombuffer(refs.pack.pack(*values))
        except struct.error:
            values = np.asarray(values, dtype=float)
        if refs.settable[self._mode] and np.count_nonzero(np.isfinite(values)) == values.size:
            self.r[refs.index] = values
            return None
        reasons = []
        bad = ~np.isfinite(values)
        if bad.any():
            reasons.append("refused non-finite value(s) " + ", ".join(
                f"{self._names[i]}={float(v)!r}" for i, v in zip(refs.index[bad], values[bad])))
        reasons += self._not_settable(refs.vr)
        return self._refuse("fmi2SetReal", reasons)

    def _not_settable(self, vrs) -> list[str]:
        """Describe the variables of ``vrs`` that may not be set in the current mode."""
        names = [self.vars[int(vr)] for vr in vrs if not self._settable[self._mode][int(vr)]]
        if not names:
            return []
        listed = ", ".join(f"{v.name} ({v.causality.name}, {v.variability.name})" for v in names)
        return [f"refused to set {listed}: not settable in {self._mode} mode (FMI 2.0: inputs; "
                "exact-start variables before initialisation ends; tunable parameters)"]

    def get_integer(self, vrs: Sequence[int]) -> list[int]:
        get = self._other_cache[Integer].get(tuple(vrs))
        if get is not None:  # (the cache lookup of _get_other inlined: the master's every call)
            return get(self.iv)
        return self._get_other("fmi2GetInteger", Integer, vrs, 0)

    def get_boolean(self, vrs: Sequence[int]) -> list[bool]:
        get = self._other_cache[Boolean].get(tuple(vrs))
        if get is not None:
            return get(self.iv)
        return self._get_other("fmi2GetBoolean", Boolean, vrs, False)

    def get_string(self, vrs: Sequence[int]) -> list[str]:
        get = self._other_cache[String].get(tuple(vrs))
        if get is not None:
            return get(self.iv)
        return self._get_other("fmi2GetString", String, vrs, "")

    def set_integer(self, vrs: Sequence[int], values: Sequence[int]) -> None:
        self._set_others("fmi2SetInteger", Integer, vrs, values)

    def set_boolean(self, vrs: Sequence[int], values: Sequence[bool]) -> None:
        self._set_others("fmi2SetBoolean", Boolean, vrs, values)

    def set_string(self, vrs: Sequence[int], values: Sequence[str]) -> None:
        self._set_others("fmi2SetString", String, vrs, values)

    def _get_other(self, function: str, var_type, vrs, default) -> list:
        """Values of Integer/Boolean/String variables; ``default`` (logged) for bad references.

        A reader of the values by name (:func:`_names_getter`) is cached for each of the last
        :data:`INDEX_CACHE_SIZE` good reference lists of each type (the getters look it up)."""
        iv = self.iv
        out, ok = [], True
        for vr in vrs:
            name = self._var_of(vr, var_type)
            if name is not None:
                out.append(iv[name])
            else:
                out.append(default)
                ok = False
        if not ok:
            self._refuse(function, self._bad_refs(vrs, var_type), f"{default!r} returned for them")
        else:
            cache = self._other_cache[var_type]
            if len(cache) >= INDEX_CACHE_SIZE:
                cache.clear()
            cache[tuple(vrs)] = _names_getter([self._vr_names[int(vr)] for vr in vrs])
        return out

    def _set_others(self, function: str, var_type, vrs, values) -> None:
        """Set Integer/Boolean/String variables, or refuse the whole call (log, never raise)."""
        bad = self._bad_refs(vrs, var_type)
        if bad:
            return self._refuse(function, bad)
        refused = self._not_settable(vrs)
        if refused:
            return self._refuse(function, refused)
        for vr, value in zip(vrs, values):
            name = self._vr_names[int(vr)]
            self.iv[name] = self._convert[name](value)
        return None

    def _refuse(self, function: str, reasons: Sequence[str], done: str = "nothing stored") -> None:
        """Log a refused call at error level; the next doStep reports it (fmi2Discard)."""
        consequence = ("exitInitializationMode will fail" if self._mode in (INSTANTIATED, INITIALISATION)
                       else "the next fmi2DoStep returns fmi2Discard")
        msg = f"{function} in {self._mode} mode: {'; '.join(reasons)} ({done}; {consequence})"
        self.log(f"{self.instance_name}: {msg}", Fmi2Status.error)
        self._pending.append(msg)

    # Model description -------------------------------------------------------
    def to_xml(self, model_options: dict[str, str] | None = None) -> Element:
        """pythonfmu's model description plus units, ``InitialUnknowns`` and, at the end of
        the description, what the host needs (from ``resources/requirements.txt``)."""
        root = super().to_xml(model_options or {})
        self._add_host_sentence(root)
        self._add_units(root)
        self._add_initial_unknowns(root)
        return root

    def _add_host_sentence(self, root: Element) -> None:
        """End the description with :func:`fmus.host.host_sentence` (when built: the builder
        instantiates the class with the staged resources, which hold ``requirements.txt``)."""
        specifiers = read_requirements(self.resources) if self.resources is not None else []
        if specifiers:
            text = (root.get("description") or "").rstrip()
            ending = "" if not text or text.endswith(".") else "."
            root.set("description", f"{text}{ending} {host_sentence(specifiers)}".lstrip())

    def _add_units(self, root: Element) -> None:
        """Put ``<UnitDefinitions>`` after ``<CoSimulation>``; unit and exact start on Reals."""
        definitions = Element("UnitDefinitions")
        for unit in sorted(set(self._units)):
            exponents = {k: str(v) for k, v in UNITS[unit].items()}
            SubElement(SubElement(definitions, "Unit", name=unit), "BaseUnit", exponents)
        root.insert(list(root).index(root.find("CoSimulation")) + 1, definitions)
        for scalar in root.find("ModelVariables"):
            real = scalar.find("Real")
            if real is None:
                continue
            index = int(self._vr_to_index[int(scalar.get("valueReference"))])
            real.set("unit", self._units[index])
            if "start" in real.attrib:  # pythonfmu writes 16 digits; repr round-trips
                real.set("start", repr(float(self.r[index])))

    def _add_initial_unknowns(self, root: Element) -> None:
        """List outputs that are not exact, and calculated parameters (pythonfmu issue 193)."""
        unknowns = [vr for vr, v in self.vars.items() if _is_initial_unknown(v)]
        if unknowns:
            node = SubElement(root.find("ModelStructure"), "InitialUnknowns")
            for vr in sorted(unknowns):
                SubElement(node, "Unknown", index=str(vr + 1))

    # Life cycle ----------------------------------------------------------------
    def add_robot_parameters(self, names: Sequence[str] | None = None) -> dict[str, int]:
        """Register the robot parameters ``names`` (default all of :data:`ROBOT_PARAMETERS`)
        with the defaults of :class:`wmr.params.RobotParams`; returns name -> buffer index."""
        defaults = RobotParams()
        table = {n: (u, d) for n, u, d in ROBOT_PARAMETERS}
        names = [n for n, _, _ in ROBOT_PARAMETERS] if names is None else list(names)
        return {n: self.add_real(n, "parameter", table[n][0], f"{table[n][1]} [{table[n][0]}]",
                                 getattr(defaults, n)) for n in names}

    def robot_params(self, indices: dict[str, int]):
        """:class:`wmr.params.RobotParams` from parameters registered by :meth:`add_robot_parameters`
        (unregistered fields keep their defaults)."""
        return RobotParams(**{n: float(self.r[i]) for n, i in indices.items()})

    def setup(self) -> None:
        """Build derived objects from the parameters; write the initial outputs.

        Called when initialisation mode is left, and by :meth:`_set_fmu_state`
        when a state's parameters differ from those of the last setup.  The
        default does nothing.
        """

    @abstractmethod
    def step(self, t: float, h: float) -> None:
        """Advance from ``t`` [s] to ``t + h`` [s] and write the outputs."""

    def refuse_step(self, t: float, h: float) -> str | None:
        """Why this FMU does not take a step of ``h`` [s] at ``t`` [s] (fmi2Discard, logged), or
        None.  Called by ``fmi2DoStep`` after the general checks; the default takes every step."""
        return None

    def get_hidden_state(self) -> dict:
        """Everything besides the variables that decides the next outputs, as a new
        JSON-serialisable dict (lists, floats, ints, bools, str, None).  Called only once
        :meth:`setup` has succeeded.  The default: nothing."""
        return {}

    def set_hidden_state(self, state: dict) -> None:
        """Restore a :meth:`get_hidden_state` result; called after :meth:`setup` with the
        state's parameters (and with the variables already restored).  Must neither mutate
        nor keep ``state``; may raise for a malformed one."""

    # Life cycle ----------------------------------------------------------------
    def enter_initialization_mode(self, *args, **kwargs) -> None:
        """Enter initialisation mode (only from the instantiated mode, else refused)."""
        if self._mode != INSTANTIATED:
            return self._refuse("fmi2EnterInitializationMode", ["allowed only once, after "
                                                                "fmi2Instantiate or fmi2Reset"], "ignored")
        self._mode = INITIALISATION
        return None

    def exit_initialization_mode(self) -> None:
        """Run :meth:`setup` and enter step mode.  Never raises.

        If a call was refused since instantiation, or :meth:`setup` fails (logged
        with its traceback), the instance enters step mode unusable: every
        ``fmi2DoStep`` returns fmi2Discard with the reason.  Out of order (after
        initialisation): refused.
        """
        if self._mode not in (INSTANTIATED, INITIALISATION):
            return self._refuse("fmi2ExitInitializationMode", ["not in initialisation mode"], "ignored")
        self._mode = STEP
        self._initialised = False
        if self._pending:
            refused = " | ".join(self._pending)
            self._pending.clear()
            return self._fail(f"initialisation refused because of earlier calls: {refused}")
        try:
            self._run_setup()
        except Exception:
            return self._fail(f"setup failed:\n{traceback.format_exc()}")
        self._initialised = True
        return None

    def _run_setup(self) -> None:
        self._setup_fingerprint = None
        self.setup()
        self._setup_fingerprint = self._parameter_fingerprint()

    def _parameter_fingerprint(self) -> tuple:
        return (self.r[self._param_index].tobytes(), tuple(self.iv[n] for n in self._param_names))

    def _fail(self, reason: str) -> None:
        """Make the instance unusable (sticky) and log why."""
        self._failure = reason
        self._initialised = False
        self.log(f"{self.instance_name}: {reason}\n(every fmi2DoStep returns fmi2Discard until "
                 "fmi2Reset or a valid fmi2SetFMUstate)", Fmi2Status.error)

    def terminate(self) -> None:
        if self._mode != STEP:
            self._refuse("fmi2Terminate", ["called before initialisation ended"], "terminated anyway")
        self._mode = TERMINATED

    def do_step(self, current_time: float, step_size: float) -> bool:
        """Run :meth:`step`; log and return False (fmi2Discard) instead of failing.

        Discards (without stepping) a call outside step mode, on an unusable
        instance, after a refused call since the last step, or with a step size
        that is not finite and positive; discards an exception from :meth:`step`
        (logged with its traceback) and non-finite Real outputs.

        The common case (every check passes) is one chained test, then :meth:`refuse_step`;
        anything else goes through the checks one by one (:meth:`_step_refusal`), with their
        messages.
        """
        if (self._mode == STEP and self._failure is None and not self._pending
                and -_INF < current_time < _INF and 0.0 < step_size < _INF
                and step_size <= self.max_step_size):
            refused = self.refuse_step(current_time, step_size)
        else:
            refused = self._step_refusal(current_time, step_size)
        if refused is not None:
            return self._discard(refused)
        try:
            self.step(current_time, step_size)
        except Exception:
            return self._discard(f"step at t={current_time!r} s failed:\n{traceback.format_exc()}")
        outputs = self._output_view
        if outputs is None:
            outputs = self._outputs()
        # (a dot product with zeros would be cheaper, but warns on inf * 0)
        if np.count_nonzero(np.isfinite(outputs)) != outputs.size:  # (a third of .all()'s cost)
            bad = ~np.isfinite(outputs)
            names = [self._names[i] for i in self._output_index[bad]]
            return self._discard(f"step at t={current_time!r} s gave non-finite outputs {names}")
        return True

    def _step_refusal(self, current_time: float, step_size: float) -> str | None:
        """Why fmi2DoStep does not step now, checked in order (clears the refused calls it
        reports), or None."""
        if self._mode != STEP:
            when = "after fmi2Terminate" if self._mode == TERMINATED else "before initialisation ended"
            return f"fmi2DoStep called {when} ({self._mode} mode)"
        if self._failure is not None:
            return f"fmi2DoStep on an unusable instance: {self._failure}"
        if self._pending:
            refused = " | ".join(self._pending)
            self._pending.clear()
            return (f"step at t={current_time!r} s not taken: refused call(s) since the "
                    f"last step: {refused}")
        if not (math.isfinite(current_time) and math.isfinite(step_size) and step_size > 0):
            return (f"invalid step t={current_time!r} s, h={step_size!r} s "
                    "(need finite t and finite h > 0)")
        if step_size > self.max_step_size:
            return (f"step size h={step_size!r} s at t={current_time!r} s is larger than this FMU "
                    f"takes ({self.max_step_size:g} s)")
        return self.refuse_step(current_time, step_size)

    def _outputs(self) -> np.ndarray:
        """The Real outputs' values; when they are consecutive in :attr:`r`, a view of them, kept
        in ``_output_view`` (until a registration reallocates the buffer), else a gather (and
        ``_output_gather`` remembers that they are not)."""
        if not self._output_gather:
            span = span_of(self._output_index)
            if span is not None:
                self._output_view = self.r[span]
                return self._output_view
            self._output_gather = True
        return self.r[self._output_index]

    def _discard(self, msg: str) -> bool:
        self.log(f"{self.instance_name}: {msg}", Fmi2Status.error)
        return False

    # FMU state -------------------------------------------------------------------
    def _get_fmu_state(self) -> dict[str, Any]:
        """A new JSON-serialisable dict with everything the instance's future depends on."""
        try:
            return {"format": STATE_FORMAT, "model": self.modelName, "source_hash": self.source_hash,
                    "mode": self._mode, "failure": self._failure, "r": self.r.tolist(),
                    "iv": dict(self.iv),
                    "hidden": self.get_hidden_state() if self._initialised else None}
        except Exception:
            reason = f"could not save the state:\n{traceback.format_exc()}"
            self._refuse("fmi2GetFMUstate", [reason], "an invalid state returned")
            return {"format": STATE_FORMAT, "invalid": reason}

    def _set_fmu_state(self, state: dict[str, Any]) -> None:
        """Restore a state of :meth:`_get_fmu_state` (checked first; never raises, never
        mutates or keeps ``state``)."""
        try:
            r, iv, mode, failure, hidden = self._parse_state(state)
        except Exception as exc:  # noqa: BLE001 -- anything malformed: refuse, change nothing
            return self._refuse("fmi2SetFMUstate", [f"refused the FMU state: {exc}"], "nothing restored")
        try:
            self.r[:] = r
            self.iv.update(iv)
            self._mode, self._failure, self._initialised = mode, failure, False
            self._pending.clear()
            if hidden is not None:
                if self._setup_fingerprint != self._parameter_fingerprint():
                    self._run_setup()  # derived objects for the restored parameters
                    self.r[:] = r  # setup wrote initial outputs
                self.set_hidden_state(hidden)
                self._initialised = True
        except Exception:
            self._fail(f"fmi2SetFMUstate failed while restoring:\n{traceback.format_exc()}")
        return None

    def _parse_state(self, state) -> tuple:
        """The parts of ``state``, converted and checked against this instance; StateError."""
        if not isinstance(state, dict) or state.get("format") != STATE_FORMAT:
            raise StateError(f"not an FMU state of this component set (format {STATE_FORMAT!r})")
        if "invalid" in state:
            raise StateError(f"the state is invalid: {state['invalid']}")
        missing = [k for k in ("model", "source_hash", "mode", "failure", "r", "iv", "hidden")
                   if k not in state]
        if missing:
            raise StateError(f"the state lacks {missing}")
        if state["model"] != self.modelName:
            raise StateError(f"the state is one of {state['model']!r}, this FMU is {self.modelName!r}")
        saved_hash = state["source_hash"]
        if saved_hash is not None and self.source_hash is not None and saved_hash != self.source_hash:
            raise StateError(f"the state comes from an FMU built from other sources "
                             f"({saved_hash[:12]}..., this one {self.source_hash[:12]}...)")
        mode, failure, hidden = state["mode"], state["failure"], state["hidden"]
        if mode not in MODES:
            raise StateError(f"unknown mode {mode!r}")
        if failure is not None and not isinstance(failure, str):
            raise StateError("failure must be a string or null")
        values = state["r"]
        if not isinstance(values, list) or len(values) != self.r.size or not all(
                isinstance(v, (int, float)) and not isinstance(v, bool) for v in values):
            raise StateError(f"r must be a list of {self.r.size} numbers")
        ivs = state["iv"]
        if not isinstance(ivs, dict) or set(ivs) != set(self.iv):
            raise StateError("iv must hold exactly this FMU's Integer, Boolean and String variables")
        iv = {}
        for name, value in ivs.items():
            convert = self._convert[name]
            if convert is int and not (isinstance(value, int) and not isinstance(value, bool)) \
                    or convert is not int and not isinstance(value, convert):
                raise StateError(f"iv[{name!r}] must be {convert.__name__}, got {value!r}")
            iv[name] = convert(value)
        ready = mode in (STEP, TERMINATED) and failure is None
        if ready != isinstance(hidden, dict) or (hidden is not None and not isinstance(hidden, dict)):
            raise StateError("hidden state present exactly when the instance was set up")
        return np.array(values, dtype=float), iv, mode, failure, hidden

    @staticmethod
    def _fmu_state_to_bytes(state: dict[str, Any]) -> bytes:
        """JSON (floats round-trip exactly); never raises."""
        try:
            return json.dumps(state, separators=(",", ":")).encode("utf-8")
        except Exception as exc:  # noqa: BLE001
            return json.dumps({"format": STATE_FORMAT,
                               "invalid": f"could not serialise the state: {exc!r}"}).encode("utf-8")

    @staticmethod
    def _fmu_state_from_bytes(data: bytes) -> dict[str, Any]:
        """The state of :meth:`_fmu_state_to_bytes`; an invalid-state marker (refused by
        ``fmi2SetFMUstate``) for anything else.  Never raises."""
        try:
            state = json.loads(bytes(data).decode("utf-8"))
        except Exception as exc:  # noqa: BLE001
            return {"format": STATE_FORMAT, "invalid": f"not a serialised FMU state ({exc})"}
        if not isinstance(state, dict):
            return {"format": STATE_FORMAT, "invalid": "not a serialised FMU state (not an object)"}
        return state


def _is_initial_unknown(var: ScalarVariable) -> bool:
    """Whether FMI 2.0 requires ``var`` in ``ModelStructure/InitialUnknowns``."""
    if var.causality == Fmi2Causality.calculatedParameter:
        return True
    return var.causality == Fmi2Causality.output and var.initial != Fmi2Initial.exact
