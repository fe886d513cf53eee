"""Constraint tightening on a zonotope tube: state, input and terminal margins.

Every constraint is a margin that must be ``>= 0`` (compare :mod:`safempc.tightening`):

- ``Z(c, G)`` in ``{x : H x <= h}``: ``h - H c - sum_i |H g_i|`` (exact support function);
- the inputs ``u = K (x - c) + k`` over ``Z(c, G)`` form ``Z(k, K G)`` (exact) and must lie
  in ``{u : H_u u <= h_u}``: the same margin with ``(k, K G)``;
- the first input ``u_0 = k_0`` is a point: ``h_u - H_u k_0``.

:meth:`ZonotopeTubeConstraints.symbolic` builds them for an NLP in one of two forms
(``form``):

- ``"smooth"`` (default): ``|a|`` replaced by :func:`safempc.zonotope.smooth_abs`
  ``sqrt(a^2 + eps^2) >= |a|``, so each margin is at most the exact one (sound) and at
  least the exact one minus ``m eps``; no extra variables;
- ``"slack"``: one slack variable ``s >= 0`` per entry ``a`` of every ``H G`` (a decision
  block, :meth:`ZonotopeTubeConstraints.n_slacks` entries) with the linear rows
  ``s - a >= 0`` and ``s + a >= 0`` (row block ``"slack"``) and ``sum_i s_i`` in place
  of ``sum_i |a_i|``: wherever the slack rows hold, ``s >= |a|`` and the margin is at most
  the exact one, with equality at the slacks' optimum; exact and smooth, at the price of
  variables and rows.

:meth:`ZonotopeTubeConstraints.margins` computes the exact margins in NumPy,
independently, for checking a solver's answer. The rows are in the order of
:class:`safempc.tightening.TubeConstraints` (then the slack rows).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence, Union

import casadi as ca
import numpy as np
from numpy.typing import ArrayLike, NDArray

from safempc.models.exceptions import DimensionError, ParameterError
from safempc.layout import BlockLayout
from safempc.zonotope import EPS_ABS, exact_halfspace_margins, halfspace_margins
from safempc.tightening import TubePolytopes, stage_blocks, stage_columns

__all__ = ["ZonotopeTubeConstraints", "zonotope_input_margins", "split_generators",
           "MARGIN_FORMS"]

#: The forms of the symbolic margins: "smooth" (:func:`safempc.zonotope.smooth_abs`) and
#: "slack" (one slack variable per entry of ``H G``).
MARGIN_FORMS = ("smooth", "slack")

Expr = Union[ca.SX, ca.MX, ca.DM]


def zonotope_input_margins(H: ArrayLike, h: ArrayLike, G: Expr, K: Expr, k: Expr,
                           eps: float = EPS_ABS) -> Expr:
    """Margins of the input zonotope ``Z(k, K G)`` against ``H u <= h``, shape (r, 1)."""
    return halfspace_margins(H, h, k, ca.mtimes(K, G), eps=eps)


def split_generators(stacked: Expr | ArrayLike, counts: Sequence[int]) -> list:
    """Split horizontally stacked generator blocks of widths ``counts``."""
    edges = np.cumsum([0, *[int(c) for c in counts]])
    if stacked.shape[1] != edges[-1]:
        raise DimensionError(f"generators have {stacked.shape[1]} columns, counts sum to "
                             f"{edges[-1]}")
    return [stacked[:, int(edges[t]):int(edges[t + 1])] for t in range(len(counts))]


@dataclass(frozen=True)
class ZonotopeTubeConstraints(TubePolytopes):
    """State, input and terminal constraints on a zonotope tube ``R_1..R_T`` with inputs.

    Parameters
    ----------
    state, inputs, terminal, state_dim
        As for :class:`safempc.tightening.TubeConstraints`: ``state`` on ``R_1..R_{T-1}``
        (and ``R_T`` without a terminal set), ``inputs`` on ``u_0 = k_0`` and on the input
        zonotopes ``Z(k_t, K_t G_{t-1})``, ``t = 1..T-1``, ``terminal`` on ``R_T``.
    eps : float, default EPS_ABS
        Smoothing of ``|.|`` in the symbolic margins of the "smooth" form (safe side;
        costs at most ``m eps``).
    form : {"smooth", "slack"}, default "smooth"
        The symbolic margins' form (module docstring).

    Notes
    -----
    The rows of ``g`` are the blocks of :meth:`add_rows`: state (t = 1..T-1, each
    ``state.n_rows``), inputs (t = 0..T-1, each ``inputs.n_rows``), terminal
    (``terminal.n_rows``).
    """

    eps: float = EPS_ABS
    form: str = "smooth"

    def __post_init__(self) -> None:
        if self.form not in MARGIN_FORMS:
            raise ParameterError(f"form must be one of {MARGIN_FORMS}, got {self.form!r}")
        if not (np.isfinite(self.eps) and self.eps >= 0):
            raise ParameterError(f"eps must be finite and >= 0, got {self.eps}")
        super().__post_init__()

    def n_constraints(self, horizon: int, generator_counts: Sequence[int] | None = None
                      ) -> int:
        """Number of rows of ``g`` for a tube of ``horizon`` steps (the slack form needs
        the ``generator_counts`` of its sets)."""
        return self.add_rows(BlockLayout(), horizon,
                             generator_counts=generator_counts).size

    def _check(self, cs: list, Gs: list, ks: list, Ks: list) -> int:
        horizon = len(cs)
        if not (len(Gs) == len(ks) == len(Ks) == horizon) or horizon < 1:
            raise DimensionError(f"centres, generators, k and K must cover the same horizon, "
                                 f"got {len(cs)}, {len(Gs)}, {len(ks)}, {len(Ks)}")
        for t, G in enumerate(Gs):
            if G.shape[0] != self.n_x:
                raise DimensionError(f"generators[{t}] must have {self.n_x} rows, got "
                                     f"shape {G.shape}")
        return horizon

    def _spread_shapes(self, counts: Sequence[int]) -> list[tuple[int, int]]:
        """``(rows, generators)`` of every ``H G`` of the tube, in row-block order: state
        sets, input sets t = 1..T-1 (``K G_{t-1}``), the terminal set."""
        horizon = len(counts)
        shapes = [] if self.state is None else [
            (self.state.n_rows, int(counts[t])) for t in range(self._state_steps(horizon))]
        shapes += [(self.inputs.n_rows, int(counts[t - 1])) for t in range(1, horizon)]
        if self.terminal is not None:
            shapes.append((self.terminal.n_rows, int(counts[-1])))
        return shapes

    def n_slacks(self, generator_counts: Sequence[int]) -> int:
        """Slack variables of the "slack" form for a tube with ``generator_counts`` (m_t
        of R_1..R_T): one per entry of every ``H G``; 0 for the "smooth" form."""
        if self.form != "slack":
            return 0
        return sum(r * m for r, m in self._spread_shapes(generator_counts))

    def add_variables(self, layout: BlockLayout, generator_counts: Sequence[int]
                      ) -> BlockLayout:
        """Append the decision block ``"slack"`` (:meth:`n_slacks` entries, ``>= 0``; empty
        for the "smooth" form) to ``layout``; returns ``layout``."""
        layout.add("slack", self.n_slacks(generator_counts), lower=0.0)
        return layout

    def add_rows(self, layout: BlockLayout, horizon: int, lower: float = 0.0,
                 generator_counts: Sequence[int] | None = None) -> BlockLayout:
        """Append the tube's row blocks to ``layout``, with bounds ``lower <= g <= inf``.

        The same blocks as :meth:`safempc.tightening.TubeConstraints.add_rows`:
        ``"state"`` (``state.n_rows`` per step, one step per tube set it applies to),
        ``"input"`` (``inputs.n_rows`` per step, t = 0..T-1) and ``"terminal"``
        (``terminal.n_rows``, not stepped); a missing polytope gives an empty block. Then
        ``"slack"``: ``2 n_slacks`` rows ``s - a >= 0``, ``s + a >= 0`` of the "slack"
        form (empty for the "smooth" form), which needs ``generator_counts``.

        Returns
        -------
        BlockLayout
            ``layout`` itself.
        """
        self._add_polytope_rows(layout, horizon, lower)
        if self.form == "slack" and generator_counts is None:
            raise ParameterError("the slack form needs generator_counts")
        layout.add("slack", 0 if generator_counts is None
                   else 2 * self.n_slacks(generator_counts), lower=0.0)
        return layout

    def symbolic_parts(self, centres: Expr | Sequence[Expr], generators: Sequence[Expr],
                       k: Expr, K: Expr | Sequence[Expr], slack: Expr | None = None
                       ) -> dict[str, list[Expr]]:
        """The sound margins by row block (see :meth:`add_rows`), one column per step.

        Parameters
        ----------
        centres : (n_x, T) or list of T (n_x, 1)
        generators : list of T (n_x, m_t); see :func:`split_generators`
        k : (n_u, T)
        K : (n_u, n_x T) or list of T (n_u, n_x); ``K[0]`` unused.
        slack : (n_slacks, 1), optional
            The slack variables of the "slack" form (required there, unused otherwise),
            ordered set by set as :meth:`add_rows` orders the sets, each ``H G`` block
            column-major.

        Returns
        -------
        dict
            ``"state"``, ``"input"``, ``"terminal"`` and ``"slack"``, each a list of
            CasADi columns. "smooth": every margin is at most the exact one (by at most
            ``m eps``); "slack": at most the exact one wherever the slack rows hold.
        """
        cs = stage_columns(centres, self.n_x, "centres")
        Gs = list(generators)
        ks = stage_columns(k, self.n_u, "k")
        Ks = stage_blocks(K, self.n_u, self.n_x, "K")
        horizon = self._check(cs, Gs, ks, Ks)
        counts = [int(G.shape[1]) for G in Gs]
        if self.form == "slack":
            n = self.n_slacks(counts)
            if slack is None or slack.shape != (n, 1):
                raise DimensionError(f"the slack form needs slack of shape ({n}, 1), got "
                                     f"{None if slack is None else slack.shape}")
        offset = [0]
        slack_rows: list[Expr] = []

        def margin(H: NDArray, h: NDArray, c: Expr, G: Expr) -> Expr:
            if self.form == "smooth":
                return halfspace_margins(H, h, c, G, self.eps)
            HG = ca.mtimes(ca.DM(H), G)
            r, m = HG.shape
            S = ca.reshape(slack[offset[0]:offset[0] + r * m], r, m)
            offset[0] += r * m
            slack_rows.extend([ca.vec(S - HG), ca.vec(S + HG)])
            base = ca.DM(np.reshape(h, (-1, 1))) - ca.mtimes(ca.DM(H), c)
            return base - ca.sum2(S) if m else base

        state: list[Expr] = []
        if self.state is not None:
            state = [margin(self.state.H, self.state.h, cs[t], Gs[t])
                     for t in range(self._state_steps(horizon))]
        inputs = [ca.DM(self.inputs.h[:, None]) - ca.mtimes(ca.DM(self.inputs.H), ks[0])]
        inputs += [margin(self.inputs.H, self.inputs.h, ks[t], ca.mtimes(Ks[t], Gs[t - 1]))
                   for t in range(1, horizon)]
        terminal = [] if self.terminal is None else [
            margin(self.terminal.H, self.terminal.h, cs[-1], Gs[-1])]
        return {"state": state, "input": inputs, "terminal": terminal, "slack": slack_rows}

    def symbolic(self, centres: Expr | Sequence[Expr], generators: Sequence[Expr],
                 k: Expr, K: Expr | Sequence[Expr], slack: Expr | None = None
                 ) -> tuple[Expr, NDArray, NDArray]:
        """All margins as one CasADi column (sound), with ``0 <= g <= inf``.

        Parameters
        ----------
        centres, generators, k, K, slack
            As in :meth:`symbolic_parts`.

        Returns
        -------
        g : shape (n_constraints, 1)
            The blocks of :meth:`add_rows` in order.
        lbg, ubg : ndarrays, shape (n_constraints,): zeros and inf
        """
        parts = self.symbolic_parts(centres, generators, k, K, slack)
        layout = self.add_rows(BlockLayout(), len(parts["input"]),
                               generator_counts=[int(G.shape[1]) for G in generators])
        return layout.vertcat(parts), layout.lower, layout.upper

    def margins(self, centres: ArrayLike, generators: Sequence[ArrayLike], k: ArrayLike,
                K: ArrayLike) -> dict[str, NDArray[np.float64]]:
        """Exact numeric margins in NumPy (``|.|`` itself), independent of :meth:`symbolic`.

        Returns
        -------
        dict
            ``"state"`` (T-1, n_state_rows), ``"input"`` (T, n_input_rows) with row 0 the
            point input, ``"terminal"`` (n_terminal_rows,), ``"min"`` (0-d array).
        """
        C = np.asarray(centres, dtype=np.float64)
        if C.ndim != 2 or C.shape[0] != self.n_x:
            raise DimensionError(f"centres must have shape ({self.n_x}, T), got {C.shape}")
        Gs = [np.asarray(G, dtype=np.float64) for G in generators]
        ks = np.asarray(k, dtype=np.float64)
        Ks = np.asarray(K, dtype=np.float64)
        if Ks.ndim == 2:
            Ks = Ks.reshape(self.n_u, -1, self.n_x).transpose(1, 0, 2)
        horizon = self._check(list(C.T), Gs, list(ks.T), list(Ks))
        n_steps = self._state_steps(horizon)
        if self.state is None:
            state = np.zeros((max(horizon - 1, 0), 0))
        else:
            state = np.array([exact_halfspace_margins(self.state.H, self.state.h, C[:, t],
                                                      Gs[t]) for t in range(n_steps)]
                             ).reshape(n_steps, self.state.n_rows)
        inputs = [self.inputs.h - self.inputs.H @ ks[:, 0]]
        for t in range(1, horizon):
            inputs.append(exact_halfspace_margins(self.inputs.H, self.inputs.h, ks[:, t],
                                                  Ks[t] @ Gs[t - 1]))
        terminal = (np.zeros(0) if self.terminal is None else
                    exact_halfspace_margins(self.terminal.H, self.terminal.h, C[:, -1],
                                            Gs[-1]))
        result = {"state": state, "input": np.array(inputs), "terminal": terminal}
        result["min"] = np.array(min(float(np.min(v)) for v in result.values() if v.size))
        return result
