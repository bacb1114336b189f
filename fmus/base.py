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
- ``do_step`` never raises: a failing step is logged with its traceback and
  returns fmi2Discard (an escaping exception is fmi2Fatal in pythonfmu and
  drops the instance);
- the FMU's source hash, read from ``resources/source_hash.txt`` (written by
  :mod:`fmus.build`), becomes the modelDescription ``version``.

A subclass registers its variables in ``__init__`` with :meth:`add_real`,
:meth:`add_real_array`, :meth:`add_integer`, :meth:`add_boolean` and
:meth:`add_string`, builds its derived objects in :meth:`setup` (called when
initialisation mode is left, after the master has set the parameters) and
advances in :meth:`step`.
"""
from __future__ import annotations

import math
import traceback
from abc import abstractmethod
from functools import partial
from pathlib import Path
from typing import Sequence
from xml.etree.ElementTree import Element, SubElement

import numpy as np
from pythonfmu import DefaultExperiment, Fmi2Slave
from pythonfmu.enums import Fmi2Causality, Fmi2Initial, Fmi2Status, Fmi2Variability
from pythonfmu.variables import Boolean, Integer, Real, ScalarVariable, String

from wmr.params import RobotParams

#: name of the file, under the FMU's ``resources/``, that holds the source hash
SOURCE_HASH_FILE = "source_hash.txt"

#: number of distinct value-reference lists whose buffer indices are cached
INDEX_CACHE_SIZE = 256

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


#: robot parameters shared by the FMUs: (name, unit, description); defaults from RobotParams
ROBOT_PARAMETERS = (
    ("mass", "kg", "Robot mass m"),
    ("inertia", "kg.m2", "Robot yaw moment of inertia I about the centre of mass"),
    ("half_track", "m", "Half track b: distance from the longitudinal axis to each wheel"),
    ("wheel_radius", "m", "Radius r of each driven wheel"),
    ("com_offset", "m", "Distance d from the wheel-axle midpoint to the centre of mass"),
    ("max_torque", "N.m", "Wheel torque limit |tau| <= max_torque"),
    ("max_wheel_speed", "rad/s", "Wheel speed limit |w| <= max_wheel_speed"),
    ("body_radius", "m", "Radius of the disc around the centre of mass that the robot occupies"),
)


class FormationSlave(Fmi2Slave):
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

    default_experiment = DefaultExperiment(start_time=0.0, stop_time=60.0, step_size=0.05)

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self.r = np.zeros(0)
        self.iv: dict[str, int | bool | str] = {}
        self._vr_to_index = np.zeros(0, dtype=np.intp)  # -1 for non-Real
        self._units: list[str] = []  # per buffer index
        self._names: list[str] = []  # per buffer index
        self._output_index = np.zeros(0, dtype=np.intp)
        self._registered: set[str] = set()
        self._index_cache: dict[tuple[int, ...], np.ndarray] = {}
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
        values = np.broadcast_to(np.asarray(start, dtype=float), (len(names),))
        if not np.isfinite(values).all():
            raise ValueError(f"{name}: start values must be finite, got {start!r}")
        causality = _as_enum(Fmi2Causality, causality)
        first = self.r.size
        self.r = np.concatenate([self.r, values])
        for k, scalar in enumerate(names):
            self._register(Real, scalar, causality, description, variability, initial,
                           index=first + k)
            self._units.append(unit)
            self._names.append(scalar)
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
        self._register(var_type, name, _as_enum(Fmi2Causality, causality), description,
                       variability, initial, convert=convert)
        self.iv[name] = convert(start)

    def _register(self, var_type, name, causality, description, variability, initial,
                  index: int = -1, convert=None) -> None:
        """Create and register one scalar; ``index`` >= 0 for Reals, else ``convert``."""
        if not description:
            raise ValueError(f"{name}: every variable needs a description")
        if name in self._registered:
            raise ValueError(f"{name}: already registered")
        self._registered.add(name)
        variability, initial = _defaults(causality, _as_enum(Fmi2Variability, variability),
                                         _as_enum(Fmi2Initial, initial), var_type is Real)
        if index >= 0:
            getter = partial(self._get_scalar, index)
            setter = partial(self._set_scalar, index)
        else:
            getter = partial(self.iv.__getitem__, name)
            setter = partial(self._set_other, name, convert)
        var = var_type(name, causality=causality, description=description, variability=variability,
                       initial=initial, getter=getter, setter=setter)
        self.register_variable(var, nested=False)
        self._vr_to_index = np.append(self._vr_to_index, index)

    def _get_scalar(self, index: int) -> float:
        return float(self.r[index])

    def _set_scalar(self, index: int, value: float) -> None:
        self._store(np.array([index]), np.array([value], dtype=float))

    def _set_other(self, name: str, convert, value) -> None:
        self.iv[name] = convert(value)

    # Vectorised Real access --------------------------------------------------
    def _real_index(self, vrs: Sequence[int]) -> np.ndarray:
        """Buffer indices of Real value references; TypeError for any other.

        Masters repeat the same few reference lists every step: the indices
        of the last :data:`INDEX_CACHE_SIZE` distinct lists are cached.
        """
        key = tuple(vrs)
        index = self._index_cache.get(key)
        if index is None:
            index = self._lookup_real_index(key)
            if len(self._index_cache) >= INDEX_CACHE_SIZE:
                self._index_cache.clear()
            self._index_cache[key] = index
        return index

    def _lookup_real_index(self, vrs: tuple[int, ...]) -> np.ndarray:
        vr = np.asarray(vrs, dtype=np.int64)
        if vr.size and (vr.min() < 0 or vr.max() >= self._vr_to_index.size):
            raise KeyError(f"unknown valueReference in {vr.tolist()}")
        index = self._vr_to_index[vr]
        if (index < 0).any():
            first = int(vr[index < 0][0])
            raise TypeError(f"Variable with valueReference={first} is not of type Real!")
        return index

    def get_real(self, vrs: Sequence[int]) -> list[float]:
        """Values of the Real variables ``vrs`` (a list, as the C side requires)."""
        return self.r[self._real_index(vrs)].tolist()

    def set_real(self, vrs: Sequence[int], values: Sequence[float]) -> None:
        """Set Real variables; refuses (logs, raises ValueError) non-finite values.

        Nothing is stored when any value is NaN or infinite.
        """
        self._store(self._real_index(vrs), np.asarray(values, dtype=float))

    def _store(self, index: np.ndarray, values: np.ndarray) -> None:
        """Write ``values`` at buffer ``index`` unless any is non-finite (then log, raise)."""
        bad = ~np.isfinite(values)
        if bad.any():
            refused = ", ".join(f"{self._names[i]}={float(v)!r}"
                                for i, v in zip(index[bad], values[bad]))
            msg = f"{self.instance_name}: refused non-finite value(s) {refused}"
            self.log(msg, Fmi2Status.error)
            raise ValueError(msg)
        self.r[index] = values

    # Model description -------------------------------------------------------
    def to_xml(self, model_options: dict[str, str] | None = None) -> Element:
        """pythonfmu's model description plus units and ``InitialUnknowns``."""
        root = super().to_xml(model_options or {})
        self._add_units(root)
        self._add_initial_unknowns(root)
        return root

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

        Called once when initialisation mode is left.  The default does nothing.
        """

    @abstractmethod
    def step(self, t: float, h: float) -> None:
        """Advance from ``t`` [s] to ``t + h`` [s] and write the outputs."""

    def exit_initialization_mode(self) -> None:
        """Run :meth:`setup`; a failure is logged with its traceback and re-raised."""
        try:
            self.setup()
        except Exception:
            self.log(f"{self.instance_name}: setup failed:\n{traceback.format_exc()}",
                     Fmi2Status.error)
            raise

    def do_step(self, current_time: float, step_size: float) -> bool:
        """Run :meth:`step`; log and return False (fmi2Discard) instead of failing.

        Rejects a step size that is not finite and positive, an exception from
        :meth:`step` (logged with its traceback) and non-finite Real outputs.
        """
        if not (math.isfinite(current_time) and math.isfinite(step_size) and step_size > 0):
            return self._discard(f"invalid step t={current_time!r} s, h={step_size!r} s "
                                 "(need finite t and finite h > 0)")
        try:
            self.step(current_time, step_size)
        except Exception:
            return self._discard(f"step at t={current_time!r} s failed:\n{traceback.format_exc()}")
        outputs = self.r[self._output_index]
        bad = ~np.isfinite(outputs)
        if bad.any():
            names = [self._names[i] for i in self._output_index[bad]]
            return self._discard(f"step at t={current_time!r} s gave non-finite outputs {names}")
        return True

    def _discard(self, msg: str) -> bool:
        self.log(f"{self.instance_name}: {msg}", Fmi2Status.error)
        return False


def _is_initial_unknown(var: ScalarVariable) -> bool:
    """Whether FMI 2.0 requires ``var`` in ``ModelStructure/InitialUnknowns``."""
    if var.causality == Fmi2Causality.calculatedParameter:
        return True
    return var.causality == Fmi2Causality.output and var.initial != Fmi2Initial.exact
