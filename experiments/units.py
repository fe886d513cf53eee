"""Unit names and the stacking of per-unit metrics into grid-shaped arrays."""

from __future__ import annotations

from typing import Any, Sequence

import numpy as np

from experiments.results import RunDir

__all__ = ["unit_key", "load_units", "stack_units"]


def unit_key(prefix: str = "", **parts: Any) -> str:
    """A file-name-safe unit name, e.g. ``unit_key(T=3, s=0) == "T3-s0"``."""
    body = "-".join(f"{name}{value}" for name, value in parts.items())
    return f"{prefix}-{body}" if prefix else body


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
