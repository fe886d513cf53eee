"""Constraint tightening: polytopic state, input and terminal constraints on a tube.

Every constraint is a *margin* that must be ``>= 0``:

- an ellipsoid ``E(p, Q)`` in ``{x : H x <= h}``: ``h - H p - sqrt(diag(H Q H^T) + eps)``
  (4.40; ``eps`` on the safe side);
- the inputs ``u = K (x - p) + k`` over ``E(p, Q)`` form ``E(k, K Q K^T)`` and must lie in
  ``{u : H_u u <= h_u}``: the same margin with ``(k, K Q K^T)`` (4.41);
- the first input ``u_0 = k_0`` is a point (``R_0 = {x_0}``): ``h_u - H_u k_0``.

:class:`TubeConstraints` assembles them for a whole tube, symbolically for the NLP and,
independently, in NumPy for checking a solver's answer.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence, Union

import casadi as ca
import numpy as np
from numpy.typing import ArrayLike, NDArray

from safempc.models.exceptions import DimensionError, ParameterError
from safempc.ellipsoid import EPS_MARGIN, halfspace_margins
from safempc.layout import BlockLayout
from safempc.polytope import Polytope

__all__ = [
    "halfspace_margins",
    "input_margins",
    "point_input_margins",
    "stage_columns",
    "stage_blocks",
    "TubeConstraints",
]

Expr = Union[ca.SX, ca.MX, ca.DM]


def input_margins(H: ArrayLike | Expr, h: ArrayLike | Expr, Q: Expr, K: Expr, k: Expr,
                  eps: float = EPS_MARGIN) -> Expr:
    """Margins of the input ellipsoid ``E(k, K Q K^T)`` against ``H u <= h`` (4.41).

    Parameters
    ----------
    H : shape (m, n_u)
    h : shape (m,)
    Q : shape (n_x, n_x)
    K : shape (n_u, n_x)
    k : shape (n_u, 1)

    Returns
    -------
    shape (m, 1)
    """
    KQK = ca.mtimes(ca.mtimes(K, Q), ca.transpose(K))
    return halfspace_margins(H, h, k, KQK, eps=eps)


def point_input_margins(H: ArrayLike | Expr, h: ArrayLike | Expr, u: Expr) -> Expr:
    """Margins ``h - H u`` of a point input, shape (m, 1)."""
    return ca.DM(np.reshape(np.asarray(h, dtype=np.float64), (-1, 1))) - \
        ca.mtimes(ca.DM(np.asarray(H, dtype=np.float64)), u)


def stage_columns(value: Expr | Sequence[Expr] | ArrayLike, rows: int, name: str
                  ) -> list[Expr]:
    """Split a horizon of columns into its T steps.

    Parameters
    ----------
    value : CasADi or array_like, shape (rows, T), or a list of T columns (rows, 1)
    rows : int
    name : str
        The argument's name, for the error.

    Returns
    -------
    list of T CasADi columns, shape (rows, 1)

    Raises
    ------
    DimensionError
        ``value`` does not have ``rows`` rows.
    """
    if isinstance(value, (list, tuple)):
        return [ca.DM(np.reshape(v, (-1, 1))) if isinstance(v, np.ndarray) else v
                for v in value]
    if not isinstance(value, (ca.SX, ca.MX, ca.DM)):
        value = ca.DM(np.asarray(value, dtype=np.float64))
    if value.shape[0] != rows:
        raise DimensionError(f"{name} must have {rows} rows, got shape {value.shape}")
    return [value[:, t] for t in range(value.shape[1])]


def stage_blocks(value: Expr | Sequence[Expr] | ArrayLike, rows: int, cols: int,
                 name: str) -> list[Expr]:
    """Split a horizon of matrices (shapes, gains) into its T steps.

    Parameters
    ----------
    value : CasADi or array_like, shape (rows, cols T) side by side, or array_like,
        shape (T, rows, cols), or a list of T matrices (rows, cols)
    rows, cols : int
    name : str
        The argument's name, for the error.

    Returns
    -------
    list of T CasADi matrices, shape (rows, cols)

    Raises
    ------
    DimensionError
        A side-by-side ``value`` whose shape is not (rows, cols T), or a stacked one whose
        blocks are not (rows, cols).
    """
    if isinstance(value, (list, tuple)):
        return [ca.DM(v) if isinstance(v, np.ndarray) else v for v in value]
    if not isinstance(value, (ca.SX, ca.MX, ca.DM)):
        arr = np.asarray(value, dtype=np.float64)
        if arr.ndim == 3:
            if arr.shape[1:] != (rows, cols):
                raise DimensionError(f"{name} blocks must have shape ({rows}, {cols}), "
                                     f"got {arr.shape}")
            return [ca.DM(a) for a in arr]
        value = ca.DM(arr)
    if value.shape[0] != rows or value.shape[1] % cols:
        raise DimensionError(f"{name} must have shape ({rows}, {cols} T), got {value.shape}")
    return [value[:, t * cols:(t + 1) * cols] for t in range(value.shape[1] // cols)]


def _np_columns(value: ArrayLike | Sequence[ArrayLike], rows: int, name: str) -> NDArray:
    if isinstance(value, (list, tuple)):
        value = np.hstack([np.reshape(np.asarray(v, dtype=np.float64), (-1, 1))
                           for v in value])
    arr = np.asarray(value, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[0] != rows:
        raise DimensionError(f"{name} must have shape ({rows}, T), got {arr.shape}")
    return arr


def _np_blocks(value: ArrayLike | Sequence[ArrayLike], rows: int, cols: int,
               name: str) -> NDArray:
    """Return shape (T, rows, cols)."""
    if isinstance(value, (list, tuple)):
        arr = np.stack([np.asarray(v, dtype=np.float64) for v in value])
    else:
        arr = np.asarray(value, dtype=np.float64)
        if arr.ndim == 2:
            if arr.shape[0] != rows or arr.shape[1] % cols:
                raise DimensionError(f"{name} must have shape ({rows}, {cols} T), "
                                     f"got {arr.shape}")
            arr = arr.reshape(rows, -1, cols).transpose(1, 0, 2)
    if arr.ndim != 3 or arr.shape[1:] != (rows, cols):
        raise DimensionError(f"{name} blocks must have shape ({rows}, {cols}), got {arr.shape}")
    return arr


def _np_margins(H: NDArray, h: NDArray, p: NDArray, Q: NDArray) -> NDArray:
    spread = np.einsum("ij,jk,ik->i", H, Q, H)
    return h - H @ p - np.sqrt(np.maximum(spread, 0.0))


@dataclass(frozen=True)
class TubePolytopes:
    """The polytopes a tube is kept in, checked once for every tube kind.

    Parameters
    ----------
    state : Polytope or None
        State constraints, imposed on ``R_1..R_{T-1}`` (and on ``R_T`` without ``terminal``).
    inputs : Polytope
        Input constraints, imposed on ``u_0 = k_0`` and on the input sets ``t = 1..T-1``.
    terminal : Polytope or None
        The safe set ``R_T`` must lie in; ``None`` drops the terminal constraint.
    state_dim : int, optional
        The state dimension; needed only when ``state`` and ``terminal`` are both None.
    """

    state: Polytope | None
    inputs: Polytope
    terminal: Polytope | None
    state_dim: int | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.inputs, Polytope):
            raise ParameterError("inputs must be a Polytope")
        for name in ("state", "terminal"):
            value = getattr(self, name)
            if value is not None and not isinstance(value, Polytope):
                raise ParameterError(f"{name} must be a Polytope or None")
        dims = {p.dim for p in (self.state, self.terminal) if p is not None}
        if self.state_dim is not None:
            dims.add(int(self.state_dim))
        if not dims:
            raise ParameterError("state_dim is needed when state and terminal are both None")
        if len(dims) > 1:
            raise DimensionError(f"state, terminal and state_dim disagree on the state "
                                 f"dimension: {sorted(dims)}")
        object.__setattr__(self, "state_dim", dims.pop())

    @property
    def n_x(self) -> int:
        """State dimension."""
        return int(self.state_dim)

    @property
    def n_u(self) -> int:
        """Input dimension."""
        return self.inputs.dim

    def _state_steps(self, horizon: int) -> int:
        """Tube sets the state constraints apply to: R_1..R_{T-1}, and R_T without a
        terminal set."""
        if self.state is None:
            return 0
        return horizon if self.terminal is None else horizon - 1

    def _add_polytope_rows(self, layout: BlockLayout, horizon: int, lower: float) -> None:
        """The ``"state"``, ``"input"`` and ``"terminal"`` row blocks (see ``add_rows``)."""
        n_state = 0 if self.state is None else self.state.n_rows
        layout.add("state", n_state, steps=self._state_steps(horizon), lower=lower)
        layout.add("input", self.inputs.n_rows, steps=horizon, lower=lower)
        layout.add("terminal", 0 if self.terminal is None else self.terminal.n_rows,
                   lower=lower)


@dataclass(frozen=True)
class TubeConstraints(TubePolytopes):
    """State, input and terminal constraints on a tube ``R_1..R_T`` with inputs.

    Parameters
    ----------
    state : Polytope or None
        State constraints, imposed on ``R_1..R_{T-1}``.
    inputs : Polytope
        Input constraints (``Polytope.from_box`` for boxes), imposed on the point input
        ``u_0 = k_0`` and on the input ellipsoids ``u_t(R_t)``, ``t = 1..T-1``.
    terminal : Polytope or None
        The safe set; ``R_T`` must lie inside it. ``None`` drops the terminal constraint
        (the cautious baseline); then the state constraints also apply to ``R_T``.
    state_dim : int, optional
        The state dimension; needed only when ``state`` and ``terminal`` are both None.

    Notes
    -----
    The rows of ``g`` are the blocks of :meth:`add_rows`.
    """

    def n_constraints(self, horizon: int) -> int:
        """Number of rows of ``g`` for a tube of ``horizon`` steps."""
        return self.add_rows(BlockLayout(), horizon).size

    def add_rows(self, layout: BlockLayout, horizon: int, lower: float = 0.0) -> BlockLayout:
        """Append the tube's row blocks to ``layout``, with bounds ``lower <= g <= inf``.

        The blocks, named as the parts of :meth:`symbolic_parts` and :meth:`margins`:
        ``"state"`` (``state.n_rows`` per step, one step per tube set it applies to, see
        ``state``), ``"input"`` (``inputs.n_rows`` per step, t = 0..T-1) and
        ``"terminal"`` (``terminal.n_rows``, not stepped). A missing polytope gives an
        empty block.

        Returns
        -------
        BlockLayout
            ``layout`` itself.
        """
        self._add_polytope_rows(layout, horizon, lower)
        return layout

    def symbolic_parts(self, centres: Expr | Sequence[Expr], shapes: Expr | Sequence[Expr],
                       k: Expr, K: Expr | Sequence[Expr]) -> dict[str, list[Expr]]:
        """The margins of a tube by row block (see :meth:`add_rows`), one column per step.

        Parameters
        ----------
        centres : (n_x, T) or list of T (n_x, 1)
        shapes : (n_x, n_x T) or list of T (n_x, n_x)
        k : (n_u, T)
        K : (n_u, n_x T) or list of T (n_u, n_x); ``K[0]`` unused.

        Returns
        -------
        dict
            ``"state"``, ``"input"`` and ``"terminal"``, each a list of CasADi columns.
        """
        ps = stage_columns(centres, self.n_x, "centres")
        Qs = stage_blocks(shapes, self.n_x, self.n_x, "shapes")
        ks = stage_columns(k, self.n_u, "k")
        Ks = stage_blocks(K, self.n_u, self.n_x, "K")
        horizon = len(ps)
        if not (len(Qs) == len(ks) == len(Ks) == horizon) or horizon < 1:
            raise DimensionError(f"centres, shapes, k and K must cover the same horizon, got "
                                 f"{len(ps)}, {len(Qs)}, {len(ks)}, {len(Ks)}")
        state: list[Expr] = []
        if self.state is not None:
            state = [halfspace_margins(self.state.H, self.state.h, ps[t], Qs[t])
                     for t in range(self._state_steps(horizon))]
        inputs = [point_input_margins(self.inputs.H, self.inputs.h, ks[0])]
        inputs += [input_margins(self.inputs.H, self.inputs.h, Qs[t - 1], Ks[t], ks[t])
                   for t in range(1, horizon)]
        terminal = [] if self.terminal is None else [
            halfspace_margins(self.terminal.H, self.terminal.h, ps[-1], Qs[-1])]
        return {"state": state, "input": inputs, "terminal": terminal}

    def symbolic(self, centres: Expr | Sequence[Expr], shapes: Expr | Sequence[Expr],
                 k: Expr, K: Expr | Sequence[Expr]) -> tuple[Expr, NDArray, NDArray]:
        """All margins of a tube as one CasADi column, with bounds ``0 <= g <= inf``.

        Parameters
        ----------
        centres, shapes, k, K
            As in :meth:`symbolic_parts`.

        Returns
        -------
        g : shape (n_constraints, 1)
            The blocks of :meth:`add_rows` in order.
        lbg : ndarray, shape (n_constraints,), zeros
        ubg : ndarray, shape (n_constraints,), inf
        """
        parts = self.symbolic_parts(centres, shapes, k, K)
        layout = self.add_rows(BlockLayout(), len(parts["input"]))
        return layout.vertcat(parts), layout.lower, layout.upper

    def margins(self, centres: ArrayLike, shapes: ArrayLike, k: ArrayLike,
                K: ArrayLike) -> dict[str, NDArray[np.float64]]:
        """Exact numeric margins of a tube in NumPy (no eps), independent of :meth:`symbolic`.

        Same arguments as :meth:`symbolic` but numeric; ``shapes`` and ``K`` may also be
        arrays of shape (T, n, n) and (T, n_u, n_x).

        Returns
        -------
        dict
            ``"state"`` (T-1, n_state_rows) (empty without state constraints), ``"input"``
            (T, n_input_rows) with row 0 the point input ``u_0``, ``"terminal"``
            (n_terminal_rows,), and ``"min"`` the smallest of all (0-d array).
        """
        P = _np_columns(centres, self.n_x, "centres")
        horizon = P.shape[1]
        Qs = _np_blocks(shapes, self.n_x, self.n_x, "shapes")
        ks = _np_columns(k, self.n_u, "k")
        Ks = _np_blocks(K, self.n_u, self.n_x, "K")
        if not (Qs.shape[0] == ks.shape[1] == Ks.shape[0] == horizon) or horizon < 1:
            raise DimensionError("centres, shapes, k and K must cover the same horizon")
        n_steps = self._state_steps(horizon)
        if self.state is None:
            state = np.zeros((max(horizon - 1, 0), 0))
        else:
            state = np.array([_np_margins(self.state.H, self.state.h, P[:, t], Qs[t])
                              for t in range(n_steps)]).reshape(n_steps, self.state.n_rows)
        inputs = [self.inputs.h - self.inputs.H @ ks[:, 0]]
        for t in range(1, horizon):
            inputs.append(_np_margins(self.inputs.H, self.inputs.h, ks[:, t],
                                      Ks[t] @ Qs[t - 1] @ Ks[t].T))
        terminal = (np.zeros(0) if self.terminal is None
                    else _np_margins(self.terminal.H, self.terminal.h, P[:, -1], Qs[-1]))
        result = {"state": state, "input": np.array(inputs), "terminal": terminal}
        result["min"] = np.array(min(float(np.min(v)) for v in result.values() if v.size))
        return result
