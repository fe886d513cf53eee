"""The grid, the refinement and the level search shared by the safe-set certificates.

A certificate (:mod:`safempc.certificate`, :mod:`safempc.certificate_kstep`) covers the
bounding box of ``V(search) = {x : x^T P x <= search}`` with box cells. For each cell its
*bound* gives two numbers in the norm ``||x||_P = sqrt(x^T P x)``: ``r_low``, a lower
bound of ``||x||_P`` over the cell, and ``r_up``, an upper bound of the norm of the set
the cell is certified to land in (one step of the backup, or ``k`` steps with the states
in between admissible; ``inf`` when that fails). ``V(s^2)`` is certified when every cell
that meets it (``r_low <= s``) has ``r_up <= s``: every state of ``V(s^2)`` lies in such
a cell. :func:`search_level` finds the largest such ``s``, refining the cells that block
it.
"""

from __future__ import annotations

from dataclasses import dataclass
from itertools import product
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

__all__ = ["Cells", "CellBound", "LevelSearch", "search_level", "split_cells",
           "largest_invariant_radius", "box_norms"]

Array = NDArray[np.float64]


@dataclass(frozen=True)
class Cells:
    """Box cells with their bounds; arrays of length N (centres, halves: (N, n)).

    ``ups_at_centre`` is the bound of the cell's centre alone (a point, no margin): when a
    centre inside a level does not land in it, no refinement can certify that level.
    """

    centres: Array
    halves: Array
    radius: Array
    kappa_p: Array
    centre_norms: Array
    ups_at_centre: Array
    ups: Array

    @property
    def lows(self) -> Array:
        """``r_low = ||x_c||_P - kappa_P``."""
        return self.centre_norms - self.kappa_p

    def without(self, index: Array) -> "Cells":
        keep = np.ones(len(self.centres), bool)
        keep[index] = False
        return Cells(*(getattr(self, f)[keep] for f in _CELL_FIELDS))

    def extended(self, other: "Cells") -> "Cells":
        return Cells(*(np.concatenate([getattr(self, f), getattr(other, f)])
                       for f in _CELL_FIELDS))


_CELL_FIELDS = ("centres", "halves", "radius", "kappa_p", "centre_norms", "ups_at_centre",
                "ups")


class CellBound(Protocol):
    """What :func:`search_level` needs: the bounds of a batch of cells."""

    def cells(self, centres: Array, halves: Array) -> Cells: ...


def box_norms(P: Array, corners: Array, halves: Array) -> Array:
    """``max ||e||_P`` over boxes ``|e| <= halves`` (N, n), exact for n <= 12 (at the
    corners ``corners``, (2^(n-1), n), one per sign pair); beyond, ``sqrt(lambda_max(P))
    ||halves||``."""
    if halves.shape[1] > 12:
        return float(np.sqrt(np.linalg.eigvalsh(P)[-1])) * np.linalg.norm(halves, axis=1)
    e = corners[None, :, :] * halves[:, None, :]
    return np.sqrt(np.max(np.einsum("nci,ij,ncj->nc", e, P, e), axis=1))


def box_corners(n: int) -> Array:
    """The corners of ``[-1, 1]^n`` up to sign, shape (2^(n-1), n) (``n <= 12``)."""
    signs = list(product((-1.0, 1.0), repeat=min(n, 12) - 1))
    return np.hstack([np.ones((len(signs), 1)),
                      np.array(signs, dtype=float).reshape(len(signs), min(n, 12) - 1)])


def split_cells(centres: Array, halves: Array) -> tuple[Array, Array]:
    """The ``2^n`` children of box cells, shapes (N 2^n, n) each."""
    n = centres.shape[1]
    offsets = np.array(list(product((-0.5, 0.5), repeat=n)))
    child_halves = np.repeat(halves / 2.0, 2 ** n, axis=0)
    child_centres = (np.repeat(centres, 2 ** n, axis=0)
                     + np.tile(offsets, (len(centres), 1)) * 2.0 * child_halves)
    return child_centres, child_halves


@dataclass(frozen=True)
class LevelSearch:
    """The outcome of :func:`search_level`.

    Attributes
    ----------
    level : float
        The certified ``c = s^2`` (0: nothing).
    decrease_level : float
        ``c_0``: every cell meeting ``V(level)`` outside ``V(c_0)`` has ``r_up < r_low``.
    n_cells : int
        Cells evaluated, refinements included.
    smallest_radius : float
    blocking_point : ndarray, shape (n,) or None
    """

    level: float
    decrease_level: float
    n_cells: int
    smallest_radius: float
    blocking_point: Array | None


def search_level(bound: CellBound, P: Array, search: float, count: int, max_cells: int,
                 min_radius: float) -> LevelSearch:
    """The largest certified level ``c <= search`` on a ``count^n`` grid with refinement.

    The grid covers the bounding box of ``V(search)``. For each trial level, the cells that
    meet it without landing in it are split in ``2^n`` until none is left (certified), or a
    cell's centre inside the level lands outside it, a cell reaches ``min_radius`` or the
    budget ``max_cells`` ends (not certified). The certified levels form an interval (too
    low, the uncertainty at the origin does not fit; too high, the backup saturates): the
    search steps down from the top by factors 0.8 on ``s`` until a level is certified, then
    bisects between it and the failed level above. Each success is a certificate by the
    cells of that moment (a later refinement changes the cells, not that proof).
    """
    n = P.shape[0]
    half_box = np.sqrt(search * np.diag(np.linalg.inv(P)))
    step = 2.0 * half_box / count
    axes = [-half_box[i] + step[i] * (np.arange(count) + 0.5) for i in range(n)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, n)
    state = {"cells": bound.cells(grid, np.tile(step / 2.0, (count ** n, 1))),
             "n_cells": count ** n}

    def attempt(level: float) -> bool:
        while True:
            current = state["cells"]
            bad = (current.lows <= level) & (current.ups > level)
            if not np.any(bad):
                return True
            if np.any(bad & (current.centre_norms <= level) & (current.ups_at_centre > level)):
                return False
            if np.any(bad & (current.radius <= min_radius)):
                return False
            index = np.flatnonzero(bad)
            if state["n_cells"] + len(index) * 2 ** n > max_cells:
                return False
            children = bound.cells(*split_cells(current.centres[index],
                                                current.halves[index]))
            state["cells"] = current.without(index).extended(children)
            state["n_cells"] += len(children.centres)

    high = float(np.sqrt(search))
    certified = 0.0
    if attempt(high):
        certified = high
    else:
        trial = high
        while trial > 1e-9 * np.sqrt(search):
            trial *= 0.8
            if attempt(trial):
                certified = trial
                break
            high = trial
        if certified > 0.0:
            low = certified
            while high - low > 1e-4 * high:
                middle = 0.5 * (low + high)
                if attempt(middle):
                    low = certified = middle
                else:
                    high = middle
    cells = state["cells"]
    s_star, blocker = largest_invariant_radius(cells.ups, cells.lows, float(np.sqrt(search)))
    s_star = max(s_star, certified)
    if s_star >= float(np.sqrt(search)):
        blocker = None
    # Cells meeting V(level) without the decrease (4.13) must lie inside V(c_0).
    failing = (cells.lows <= s_star) & (cells.ups >= cells.lows)
    reach = cells.centre_norms[failing] + cells.kappa_p[failing]
    return LevelSearch(
        level=float(s_star ** 2),
        decrease_level=float(np.max(reach) ** 2) if np.any(failing) else 0.0,
        n_cells=int(state["n_cells"]), smallest_radius=float(cells.radius.min()),
        blocking_point=None if blocker is None else cells.centres[blocker].copy())


def largest_invariant_radius(ups: Array, lows: Array, s_cap: float
                             ) -> tuple[float, int | None]:
    """Largest ``s <= s_cap`` with ``ups <= s`` for every cell with ``lows <= s``.

    Returns ``(s, blocker)``: the blocker is the index of the cell whose inclusion the
    level could not pass (None when ``s == s_cap``). ``s = 0`` when even the cells around
    the origin do not land in their own level.
    """
    order = np.argsort(lows, kind="stable")
    sorted_lows, sorted_ups = lows[order], ups[order]
    prefix = np.maximum.accumulate(sorted_ups)
    # With cells 0..i included, s is feasible on [max(lows_i, prefix_i), next_low).
    next_lows = np.append(sorted_lows[1:], np.inf)
    upper = np.minimum(next_lows, s_cap)
    lower = np.maximum(sorted_lows, prefix)
    feasible = np.flatnonzero(lower <= upper)
    # The cells that hold the origin have lows < 0: the level starts with them included.
    if len(feasible) == 0:
        return 0.0, int(order[np.argmax(sorted_ups > np.maximum(sorted_lows, 0.0))])
    i = int(feasible[-1])
    s = float(upper[i])
    if s >= s_cap:
        return float(s_cap), None
    # s equals the next cell's r_low: that cell is where the level stops; the level just
    # below it is certified (strictly inside, the cell is not met).
    return float(np.nextafter(s, 0.0)), int(order[i + 1])
