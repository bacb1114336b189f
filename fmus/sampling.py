"""What the sampled blocks (the controller FMUs and the Estimator FMU) share: a settings
dataclass registered as FMU parameters, one sample per communication step, and the words
that describe a robot's state.

A settings dataclass declares each field once with its default, unit and description
(:func:`controllers.settings.setting`); :func:`add_settings` registers one FMU parameter
per field from them and :func:`settings_values` builds the dataclass back from the
parameters' current values.
"""
from __future__ import annotations

import dataclasses
import typing

from controllers.settings import DESCRIPTION, UNIT

#: a step size within this relative distance of ``step_size`` is the sampling time (rounding)
STEP_RTOL = 1e-9

#: what each state signal (``STATE_SIGNALS`` of :mod:`controllers.interface`) is, without its unit
STATE_DESCRIPTIONS = ("x position of the centre of mass", "y position of the centre of mass", "heading",
                      "right wheel speed", "left wheel speed")


def add_settings(slave, cls) -> dict[str, tuple[str, object]]:
    """Register on ``slave`` (a :class:`fmus.base.FormationSlave`) one parameter per field of
    the settings dataclass ``cls`` (a tuple of n numbers as ``name[1..n]``), with the field's
    default, unit and description; returns name -> (type, buffer index, slice or None for
    Integer and Boolean)."""
    registered = {}
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        unit, text = f.metadata[UNIT], f.metadata[DESCRIPTION]
        hint = hints[f.name]
        if hint is bool:
            slave.add_boolean(f.name, "parameter", text, start=f.default)
            registered[f.name] = ("bool", None)
        elif hint is int:
            slave.add_integer(f.name, "parameter", text, start=f.default)
            registered[f.name] = ("int", None)
        elif isinstance(f.default, tuple):
            registered[f.name] = ("tuple", slave.add_real_array(f.name, len(f.default), "parameter", unit,
                                                                f"{text} [{unit}]", f.default))
        else:
            registered[f.name] = ("float", slave.add_real(f.name, "parameter", unit, f"{text} [{unit}]", f.default))
    return registered


def settings_values(slave, cls, registered: dict[str, tuple[str, object]]):
    """The settings dataclass ``cls`` built from the current values of the parameters
    :func:`add_settings` registered on ``slave`` (``registered`` is what it returned)."""
    values = {}
    for name, (kind, where) in registered.items():
        if kind == "bool":
            values[name] = bool(slave.iv[name])
        elif kind == "int":
            values[name] = int(slave.iv[name])
        elif kind == "tuple":
            values[name] = tuple(float(v) for v in slave.r[where])
        else:
            values[name] = float(slave.r[where])
    return cls(**values)


def refuse_other_step(t: float, h: float, ts: float, block: str) -> str | None:
    """Why a ``block`` (e.g. "controller") that samples every ``ts`` [s] refuses a step of
    ``h`` [s] at ``t`` [s] (a step other than ``ts`` up to :data:`STEP_RTOL`), or None."""
    if abs(h - ts) > STEP_RTOL * ts:
        return (f"step size h={h!r} s at t={t!r} s is not this {block}'s sampling time step_size = "
                f"{ts!r} s (it samples once per communication step)")
    return None
