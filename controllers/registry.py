"""The controller kinds: the one place that knows, per kind, its name, labels, FMU model,
settings dataclass, factory and relative run cost.

A kind is a :class:`ControllerKind` given to :func:`register`; the four of the paper
(``fl``, ``mpc``, ``laguerre``, ``nmpc``) are registered below.  Everything else reads the
registry: the controller FMU base registers its tuning parameters from the settings
dataclass (:class:`fmus.controller_base.ControllerSlave`), the FMU builder builds the kinds'
FMU scripts, the scenario loader reads the ``[controller]`` table (:class:`ControllerConfig`),
the block diagram passes the settings to the FMU as parameters, and the command line, report,
figures, sweep and bench take their kinds, labels and costs from here.  Adding a kind takes
its algorithm module (with its settings dataclass and factory), its FMU script (a
:class:`~fmus.controller_base.ControllerSlave` naming the kind) and its registry entry.

The ``[controller]`` table keeps one flat format for all kinds: ``kind``, the common keys
(:data:`COMMON_FIELDS`) and every kind's tuning keys, so that one table serves a sweep over
kinds; each key is validated by the settings dataclass that owns it (a key owned by several
kinds, like the MPCs' ``q``, must have the same default in each).
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from wmr.config import ConfigError, check_range, range_of

from .feedback_linearization import FLGains, feedback_linearization
from .interface import DEFAULT_MARGIN_SIGMAS, MAX_HORIZON
from .laguerre_mpc import LaguerreSettings, laguerre_mpc
from .linear_mpc import LinearMPCSettings, linear_mpc
from .nmpc import NMPCTuning, nonlinear_mpc
from .settings import NON_NEGATIVE, Range, check_bool, check_integer, setting


@dataclass(frozen=True)
class ControllerKind:
    """One controller kind.

    Attributes
    ----------
    name : str
        The kind, as in ``[controller] kind`` and ``--controller``.
    label : str
        Short name in tables and legends (``"FL"``).
    title : str
        Readable name in figure titles (``"feedback linearisation"``).
    model : str
        FMU model name: the class of its FMU script, the built file ``<model>.fmu``.
    settings : type
        Frozen dataclass of its tuning, every field made with :func:`controllers.settings.setting`.
    factory : callable
        ``factory(params, step_size, settings, *, horizon, formation_cost, delay_steps, margin_sigmas,
        resources)`` -> the algorithm (``compute(ControllerInputs) -> ControllerOutputs``, ``get_state``,
        ``set_state``); ``resources`` is the FMU's resources folder (None in-process).
    cost : float
        Relative wall time of one run (``fl`` = 1): batch runs start with the dearest.
    fmu_script : Path or None
        Its FMU script when it lies outside ``fmus/`` (None: the ``fmus/*_fmu.py`` defining ``model``).
    bundle : tuple of Path
        Files its FMU needs besides the packages ``wmr``, ``controllers``, ``fmus`` (its
        algorithm module when it lies outside them), copied into the FMU's ``resources/``.
    """

    name: str
    label: str
    title: str
    model: str
    settings: type
    factory: Callable
    cost: float
    fmu_script: Path | None = None
    bundle: tuple = ()

    def tuning(self) -> tuple[dataclasses.Field, ...]:
        """The settings dataclass's fields (the kind's tuning keys)."""
        return tuple(f for f in dataclasses.fields(self.settings) if f.init)


_KINDS: dict[str, ControllerKind] = {}


def register(kind: ControllerKind) -> ControllerKind:
    """Add ``kind`` (again registering an equal entry does nothing) and return it.

    Raises
    ------
    ValueError
        If the name is taken by another entry, the settings are not a frozen dataclass whose
        fields carry a unit and a description, or a tuning key clashes with a common key or
        with another kind's key of the same name but another default.
    """
    if _KINDS.get(kind.name) == kind:
        return kind
    if kind.name in _KINDS:
        raise ValueError(f"controller kind {kind.name!r} is already registered")
    if not (dataclasses.is_dataclass(kind.settings) and kind.settings.__dataclass_params__.frozen):
        raise ValueError(f"controller kind {kind.name!r}: settings must be a frozen dataclass")
    owners = _tuning_owners()
    for f in kind.tuning():
        if "unit" not in f.metadata or not f.metadata.get("description"):
            raise ValueError(f"controller kind {kind.name!r}: setting {f.name} needs a unit and a description "
                             "(controllers.settings.setting)")
        if f.name in COMMON_FIELDS or f.name == "kind":
            raise ValueError(f"controller kind {kind.name!r}: setting {f.name} is a common [controller] key")
        if f.name in owners and owners[f.name].default != f.default:
            raise ValueError(f"controller kind {kind.name!r}: setting {f.name} has default {f.default!r}, "
                             f"another kind's has {owners[f.name].default!r}")
    _KINDS[kind.name] = kind
    return kind


def get(name: str) -> ControllerKind:
    """The kind called ``name``; KeyError naming the registered kinds."""
    try:
        return _KINDS[name]
    except KeyError:
        raise KeyError(f"unknown controller kind {name!r}; registered: {', '.join(_KINDS)}") from None


def kinds() -> tuple[ControllerKind, ...]:
    """Every registered kind, in registration order (the order of every table and figure)."""
    return tuple(_KINDS.values())


def kind_names() -> tuple[str, ...]:
    """The names of :func:`kinds`."""
    return tuple(_KINDS)


def by_model(model: str) -> ControllerKind | None:
    """The kind whose FMU model name is ``model``, or None."""
    return next((k for k in _KINDS.values() if k.model == model), None)


def _tuning_owners() -> dict[str, dataclasses.Field]:
    owners: dict[str, dataclasses.Field] = {}
    for k in _KINDS.values():
        for f in k.tuning():
            owners.setdefault(f.name, f)
    return owners


# --------------------------------------------------------------------------- the [controller] table
@dataclass(frozen=True)
class _Common:
    """The ``[controller]`` keys every kind shares."""

    kind: str = setting("fl", None, "Controller kind")
    horizon: int = setting(10, None, "Prediction horizon Np (paper, simulation section: Np = 10)",
                           Range(1, MAX_HORIZON))
    formation_cost: bool = setting(True, None, "Include the formation term (eqs. 56, 70) / formation coupling")
    margin_sigmas: float = setting(DEFAULT_MARGIN_SIGMAS, "1", "Constraint tightening: the wheel-speed limit is kept "
                                   "on the state estimate minus this many of its standard deviations (no effect "
                                   "without an [estimator])", NON_NEGATIVE)


#: the common keys of the ``[controller]`` table besides ``kind``
COMMON_FIELDS = ("horizon", "formation_cost", "margin_sigmas")


def common_setting(name: str) -> dataclasses.Field:
    """The field of the common ``[controller]`` key ``name`` (its default, unit and description)."""
    return next(f for f in dataclasses.fields(_Common) if f.name == name)


@dataclass(frozen=True)
class ControllerConfig:
    """The ``[controller]`` table: the kind, the common settings and every kind's tuning.

    Attributes
    ----------
    kind : str
        A registered kind (:func:`kind_names`).
    horizon : int
        Prediction horizon Np, 1..20.
    formation_cost : bool
        Add the formation term (eqs. 56, 70) / formation coupling.
    margin_sigmas : float
        Constraint tightening (>= 0): the wheel-speed limit is kept on the state estimate minus
        this many of its standard deviations (:func:`controllers.interface.tightened_wheel_speed_limit`).
    tuning : tuple of (str, value)
        Every registered kind's tuning key with its value (given or default), in
        registry order; read them as attributes (``config.kp``) or per kind with
        :meth:`settings_for`.

    Build it from table values with :meth:`from_values`; :meth:`with_values` replaces any key.
    Construction raises :class:`wmr.config.ConfigError` naming the first invalid key.
    """

    kind: str = "fl"
    horizon: int = 10
    formation_cost: bool = True
    margin_sigmas: float = DEFAULT_MARGIN_SIGMAS
    tuning: tuple = ()

    def __post_init__(self) -> None:
        if self.kind not in _KINDS:
            raise ConfigError("kind", "one of " + ", ".join(_KINDS), self.kind)
        bounds = range_of(_Common, "horizon")
        check_integer("horizon", self.horizon, int(bounds.low), int(bounds.high))
        check_bool("formation_cost", self.formation_cost)
        check_range(self, "margin_sigmas", range_of(_Common, "margin_sigmas"))
        object.__setattr__(self, "margin_sigmas", float(self.margin_sigmas))
        given = dict(self.tuning)
        owners = _tuning_owners()
        unknown = [k for k in given if k not in owners]
        if unknown:
            raise ConfigError(unknown[0], "a tuning key of a controller kind: " + ", ".join(owners), given[unknown[0]])
        values: dict = {}
        for k in _KINDS.values():
            settings = k.settings(**{f.name: given[f.name] for f in k.tuning() if f.name in given})
            if hasattr(settings, "check_horizon"):
                settings.check_horizon(self.horizon)
            if k.name == self.kind and hasattr(settings, "check_selected"):
                settings.check_selected(self.horizon)
            for f in k.tuning():
                values.setdefault(f.name, getattr(settings, f.name))
        object.__setattr__(self, "tuning", tuple(values.items()))

    @classmethod
    def table_fields(cls) -> tuple[dataclasses.Field, ...]:
        """The keys of the ``[controller]`` table as dataclass fields: ``kind``, the common
        keys, then every kind's tuning keys (each once, from its first owner)."""
        return dataclasses.fields(_Common) + tuple(_tuning_owners().values())

    @classmethod
    def from_values(cls, **values) -> ControllerConfig:
        """From ``[controller]`` keys: ``kind``, the common keys and any tuning keys."""
        common = {name: values.pop(name) for name in ("kind",) + COMMON_FIELDS if name in values}
        return cls(**common, tuning=tuple(values.items()))

    def with_values(self, **changes) -> ControllerConfig:
        """A copy with any keys replaced (validated again)."""
        values = {"kind": self.kind, "horizon": self.horizon, "formation_cost": self.formation_cost,
                  "margin_sigmas": self.margin_sigmas, **dict(self.tuning)}
        values.update(changes)
        return ControllerConfig.from_values(**values)

    def settings_for(self, kind: str | None = None):
        """The settings dataclass of ``kind`` (default: this config's kind) with this config's values."""
        entry = get(self.kind if kind is None else kind)
        values = dict(self.tuning)
        return entry.settings(**{f.name: values[f.name] for f in entry.tuning() if f.name in values})

    def __getattr__(self, name: str):
        if not name.startswith("_"):
            for key, value in self.__dict__.get("tuning", ()):
                if key == name:
                    return value
        raise AttributeError(f"{type(self).__name__!s} has no attribute {name!r}")


# --------------------------------------------------------------------------- the paper's kinds
register(ControllerKind("fl", "FL", "feedback linearisation", "FeedbackLinearization", FLGains,
                        feedback_linearization, cost=1.0))
register(ControllerKind("mpc", "MPC", "linear MPC", "LinearMPC", LinearMPCSettings, linear_mpc, cost=2.0))
register(ControllerKind("laguerre", "Laguerre MPC", "Laguerre MPC", "LaguerreMPC", LaguerreSettings,
                        laguerre_mpc, cost=2.0))
register(ControllerKind("nmpc", "NMPC", "nonlinear MPC", "NonlinearMPC", NMPCTuning, nonlinear_mpc, cost=3.0))
