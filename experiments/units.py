"""Unit names, finding units by their fields, and stacking per-unit metrics into arrays.

A unit's key is written once, by its experiment's ``units(config)`` through
:func:`unit_key`; everyone else finds units by their fields (:func:`find_unit`,
:func:`group_units`) and reads the key from them.
"""

from __future__ import annotations

from typing import Any, Sequence

import numpy as np

from experiments.results import RunDir

__all__ = ["unit_key", "find_unit", "group_units", "load_units", "stack_units"]


def unit_key(prefix: str = "", **parts: Any) -> str:
    """A file-name-safe unit name, e.g. ``unit_key(T=3, s=0) == "T3-s0"``."""
    body = "-".join(f"{name}{value}" for name, value in parts.items())
    return f"{prefix}-{body}" if prefix else body


def find_unit(units: Sequence[dict[str, Any]], **fields: Any) -> dict[str, Any]:
    """The one unit whose fields have the given values.

    Raises
    ------
    KeyError
        No unit, or more than one, matches ``fields``.
    """
    found = [unit for unit in units if all(unit[k] == v for k, v in fields.items())]
    if len(found) != 1:
        raise KeyError(f"{len(found)} units match {fields}, not one")
    return found[0]


def group_units(units: Sequence[dict[str, Any]], *fields: str
                ) -> dict[tuple[Any, ...], list[dict[str, Any]]]:
    """The units grouped by the values of ``fields``, groups and members in the order of
    ``units``, e.g. ``group_units(units, "horizon")[(3,)]`` is every seed of T = 3."""
    groups: dict[tuple[Any, ...], list[dict[str, Any]]] = {}
    for unit in units:
        groups.setdefault(tuple(unit[name] for name in fields), []).append(unit)
    return groups


def load_units(run: RunDir, units: Sequence[dict[str, Any]]) -> list[dict[str, np.ndarray]]:
    """The metrics of every unit, in order (each file read once)."""
    return [run.load_unit(unit["key"]) for unit in units]


def stack_units(loaded: Sequence[dict[str, np.ndarray]], names: Sequence[str],
                grid: tuple[int, ...]) -> dict[str, np.ndarray]:
    """Stack each metric of the units (in order) into an array of shape ``grid + shape``.

    Parameters
    ----------
    loaded : sequence of dict
        The units' metrics (:func:`load_units`), in row-major order of ``grid``.
    names : sequence of str
        Metric names present in every unit file with a common shape.
    grid : tuple of int
        The grid shape; its product is ``len(units)``.
    """
    if int(np.prod(grid)) != len(loaded):
        raise ValueError(f"grid {grid} does not hold {len(loaded)} units")
    return {name: np.stack([u[name] for u in loaded]).reshape(grid + loaded[0][name].shape)
            for name in names}
