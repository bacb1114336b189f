"""Helpers for the controllers' ``get_state() -> dict`` / ``set_state(dict)``.

A controller state is JSON-serialisable (dicts, lists, floats, ints, bools,
None), holds no reference to the controller's live objects, and
``set_state`` neither mutates nor keeps what it is given: arrays are rebuilt
from the lists.  Python's ``json`` writes floats with ``repr``, so a state
survives serialisation bit for bit.
"""
from __future__ import annotations

from typing import Any, Mapping, Sequence

import numpy as np


def dump(a: np.ndarray | None) -> list | None:
    """``a`` as nested lists of Python floats (None stays None)."""
    return None if a is None else np.asarray(a, dtype=float).tolist()


def load(v: Sequence | None, shape: tuple[int, ...] | None = None, name: str = "value") -> np.ndarray | None:
    """A new float array from nested lists (None stays None), checked against ``shape``."""
    if v is None:
        return None
    a = np.array(v, dtype=float)
    if shape is not None and a.shape != tuple(shape):
        raise ValueError(f"{name}: expected shape {tuple(shape)}, got {a.shape}")
    return a


def fields(state: Mapping[str, Any], kind: str, names: Sequence[str]) -> Mapping[str, Any]:
    """Check that ``state`` is a state of ``kind`` with every key of ``names``; return it."""
    if not isinstance(state, Mapping):
        raise TypeError(f"{kind} state must be a dict, got {type(state).__name__}")
    if state.get("kind") != kind:
        raise ValueError(f"not a {kind} state (kind {state.get('kind')!r})")
    missing = [n for n in names if n not in state]
    if missing:
        raise ValueError(f"{kind} state lacks {missing}")
    return state
