"""Named blocks of a flat vector: the one owner of an NLP's variable and row layout.

An NLP hands the solver flat vectors: the decision vector ``w`` with its bound
multipliers ``lam_x``, and the constraint rows ``g`` with their multipliers ``lam_g``.
A :class:`BlockLayout` records, in order, the named blocks such a vector is made of, each
``steps`` repetitions of ``width`` entries, with its bounds. Everything that depends on the
order is derived from it: the symbolic concatenation of ``g`` (:meth:`BlockLayout.vertcat`),
the bound vectors, splitting and joining numbers by name, and the shift of a solution and
its multipliers by one step for the next warm start. A new kind of tube adds its slack
variables or its rows per step with one :meth:`BlockLayout.add` call each.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Iterator, Mapping, Sequence, Union

import casadi as ca
import numpy as np
from numpy.typing import ArrayLike, NDArray

from safempc.models.exceptions import DimensionError, ParameterError

__all__ = ["Block", "BlockLayout"]

Expr = Union[ca.SX, ca.MX, ca.DM]


@dataclass(frozen=True)
class Block:
    """One named block of a flat vector.

    Attributes
    ----------
    name : str
    offset : int
        Index of its first entry in the vector.
    width : int
        Entries per step.
    steps : int
        Number of steps (1 for a block without per-step structure).
    stepped : bool
        Whether the block is a sequence over time steps: on a shift, step ``i + 1`` moves
        to step ``i``. A block that is not stepped (an initial state, a terminal
        constraint) is kept as it is.
    lower, upper : ndarray, shape (size,)
        Bounds of its entries.
    """

    name: str
    offset: int
    width: int
    steps: int
    stepped: bool
    lower: NDArray[np.float64]
    upper: NDArray[np.float64]

    @property
    def size(self) -> int:
        """Number of entries, ``width * steps``."""
        return self.width * self.steps

    @property
    def stop(self) -> int:
        """Index one past its last entry."""
        return self.offset + self.size

    @property
    def slice(self) -> slice:
        """Its entries in the vector."""
        return slice(self.offset, self.stop)


class BlockLayout:
    """An ordered set of named blocks that make up one flat vector.

    Blocks are appended with :meth:`add`; the vector is their concatenation, each block
    stored step by step (step 0's ``width`` entries first).
    """

    def __init__(self) -> None:
        self._blocks: dict[str, Block] = {}
        self._size = 0

    # ---- building -----------------------------------------------------------------------
    def add(self, name: str, width: int, steps: int | None = None, *,
            lower: ArrayLike = -np.inf, upper: ArrayLike = np.inf) -> Block:
        """Append a block.

        Parameters
        ----------
        name : str
            Unique within the layout.
        width : int
            Entries per step, >= 0.
        steps : int, optional
            Number of time steps, >= 0: a stepped block. ``None``: one block without
            per-step structure (kept on a shift).
        lower, upper : array_like, shape (), (width,) or (width * steps,)
            Bounds: a scalar for every entry, one step's bounds repeated at every step, or
            every entry's.

        Returns
        -------
        Block

        Raises
        ------
        ParameterError
            A repeated name or a negative width or step count.
        DimensionError
            Bounds of another length.
        """
        if name in self._blocks:
            raise ParameterError(f"block {name!r} is already in the layout")
        width, stepped = int(width), steps is not None
        n_steps = int(steps) if stepped else 1
        if width < 0 or n_steps < 0:
            raise ParameterError(f"block {name!r}: width and steps must be >= 0, got "
                                 f"{width} and {n_steps}")
        block = Block(name, self._size, width, n_steps, stepped,
                      self._bounds(lower, width, n_steps, f"{name} lower"),
                      self._bounds(upper, width, n_steps, f"{name} upper"))
        self._blocks[name] = block
        self._size = block.stop
        return block

    @staticmethod
    def _bounds(value: ArrayLike, width: int, steps: int, name: str) -> NDArray[np.float64]:
        arr = np.asarray(value, dtype=np.float64)
        size = width * steps
        if arr.ndim == 0:
            return np.full(size, float(arr))
        arr = arr.ravel()
        if arr.shape[0] == width:
            return np.tile(arr, steps)
        if arr.shape[0] != size:
            raise DimensionError(f"{name} bounds must have length 1, {width} or {size}, got "
                                 f"{arr.shape[0]}")
        return arr.copy()

    # ---- queries ------------------------------------------------------------------------
    @property
    def size(self) -> int:
        """Length of the vector."""
        return self._size

    @property
    def names(self) -> tuple[str, ...]:
        """Block names in vector order."""
        return tuple(self._blocks)

    def __getitem__(self, name: str) -> Block:
        try:
            return self._blocks[name]
        except KeyError:
            raise ParameterError(f"no block {name!r}; the layout has {self.names}") from None

    def __contains__(self, name: object) -> bool:
        return name in self._blocks

    def __iter__(self) -> Iterator[Block]:
        return iter(self._blocks.values())

    def __len__(self) -> int:
        return len(self._blocks)

    @property
    def lower(self) -> NDArray[np.float64]:
        """Lower bounds of the whole vector, shape (size,)."""
        return np.concatenate([b.lower for b in self] or [np.zeros(0)])

    @property
    def upper(self) -> NDArray[np.float64]:
        """Upper bounds of the whole vector, shape (size,)."""
        return np.concatenate([b.upper for b in self] or [np.zeros(0)])

    # ---- numbers ------------------------------------------------------------------------
    def _vector(self, vector: ArrayLike, name: str = "vector") -> NDArray[np.float64]:
        arr = np.asarray(vector, dtype=np.float64).ravel()
        if arr.shape[0] != self._size:
            raise DimensionError(f"{name} must have length {self._size}, got {arr.shape[0]}")
        return arr

    def split(self, vector: ArrayLike) -> dict[str, NDArray[np.float64]]:
        """The blocks of ``vector`` (size,) by name: shape (steps, width) for a stepped
        block, (width,) for one that is not (copies)."""
        v = self._vector(vector)
        return {b.name: (v[b.slice].reshape(b.steps, b.width) if b.stepped
                         else v[b.slice].copy()) for b in self}

    def join(self, parts: Mapping[str, ArrayLike]) -> NDArray[np.float64]:
        """The vector of the named ``parts`` (any shape with the block's size); a block
        left out is zeros.

        Raises
        ------
        ParameterError
            A name that is not a block.
        DimensionError
            A part of another size.
        """
        unknown = set(parts) - set(self._blocks)
        if unknown:
            raise ParameterError(f"no blocks {sorted(unknown)}; the layout has {self.names}")
        out = np.zeros(self._size)
        for name, value in parts.items():
            block = self._blocks[name]
            arr = np.asarray(value, dtype=np.float64).ravel()
            if arr.shape[0] != block.size:
                raise DimensionError(f"part {name!r} must have {block.size} entries, got "
                                     f"{arr.shape[0]}")
            out[block.slice] = arr
        return out

    def shift(self, vector: ArrayLike, fill: Mapping[str, ArrayLike] | None = None, *,
              keep_single_steps: bool = False) -> NDArray[np.float64]:
        """``vector`` moved one step earlier: the warm start for the next time step.

        In every stepped block, step ``i + 1`` becomes step ``i`` and the last step is
        ``fill[name]`` (width,) (zeros by default); blocks that are not stepped are kept.

        Parameters
        ----------
        vector : array_like, shape (size,)
        fill : mapping of str to array_like, shape (width,), optional
        keep_single_steps : bool, default False
            Keep a stepped block of one step as it is instead of replacing it by its fill.

        Returns
        -------
        ndarray, shape (size,)
        """
        v = self._vector(vector)
        fill = {} if fill is None else fill
        unknown = set(fill) - set(self._blocks)
        if unknown:
            raise ParameterError(f"no blocks {sorted(unknown)}; the layout has {self.names}")
        out = v.copy()
        for b in self:
            if not b.stepped or b.steps == 0 or (keep_single_steps and b.steps == 1):
                continue
            last = np.zeros(b.width) if b.name not in fill else np.asarray(
                fill[b.name], dtype=np.float64).ravel()
            if last.shape[0] != b.width:
                raise DimensionError(f"fill of {b.name!r} must have {b.width} entries, got "
                                     f"{last.shape[0]}")
            steps = v[b.slice].reshape(b.steps, b.width)
            out[b.slice] = np.vstack([steps[1:], last[None]]).ravel()
        return out

    # ---- symbols ------------------------------------------------------------------------
    def vertcat(self, parts: Mapping[str, Expr | Sequence[Expr]]) -> Expr:
        """The column of the named symbolic ``parts`` in layout order.

        Parameters
        ----------
        parts : mapping of str to a CasADi column or a list of columns (one per step)
            Every block of the layout, each with exactly the block's size.

        Returns
        -------
        CasADi column, shape (size, 1)

        Raises
        ------
        ParameterError
            A block missing from ``parts`` or a part with no block.
        DimensionError
            A part of another size.
        """
        missing, unknown = set(self._blocks) - set(parts), set(parts) - set(self._blocks)
        if missing or unknown:
            raise ParameterError(f"parts must name exactly the blocks {self.names}; missing "
                                 f"{sorted(missing)}, unknown {sorted(unknown)}")
        columns: list[Expr] = []
        for b in self:
            value = parts[b.name]
            pieces = list(value) if isinstance(value, (list, tuple)) else [value]
            size = sum(int(p.numel()) for p in pieces)
            if size != b.size:
                raise DimensionError(f"part {b.name!r} has {size} entries, the block "
                                     f"{b.size}")
            columns.extend(p if p.shape[1] == 1 else ca.vec(p) for p in pieces)
        return ca.vertcat(*columns)
