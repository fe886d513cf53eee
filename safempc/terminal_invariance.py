"""Rows that keep a SafeMPC plan continuable: its last tube set, moved along the backup's
linear closed loop, must stay in the terminal set (:class:`TerminalInvariance`).

They restrict plans only; :class:`safempc.nlp.SafeMPCProblem` adds them as its
``"terminal_invariance"`` row block, and the guarantee rests on the tube constraints alone.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from safempc.models._validation import as_matrix, check_count
from safempc.models.exceptions import DimensionError, ParameterError

__all__ = ["TerminalInvariance"]


@dataclass(frozen=True)
class TerminalInvariance:
    """Rows that keep a plan's end where the backup's next steps would fit: a sound tube
    that ends in X_safe once can usually end in it again one step later.

    With the last tube set ``R_T = c_T + Z_T`` and the safe set ``{x : H x <= h}``, the
    NLP gets, for ``j = 1..steps``, the rows

    ``h - H A^j c_T - spread(Z_T) >= margin``,

    where ``A`` is ``closed_loop`` and ``spread`` is the terminal constraint's own term
    (``sum_i |H g_i|`` for a zonotope, ``sqrt(diag(H Q H^T))`` for an ellipsoid). They
    ask that the last set, moved along the backup's linear closed loop for ``steps``
    steps without shrinking, stays in X_safe with ``margin`` to spare. That is what the
    next step's plan needs: a tube from the state one step on, with the shifted inputs
    and the backup's input appended, ends about ``A c_T`` plus a set of about the size of
    ``Z_T``. The terminal constraint alone does not ask it, since X_safe is where the
    backup is safe, not a set it keeps the state in, so plans that end at its edge
    moving outwards cannot be continued and the controller falls back.

    These rows only restrict plans: the guarantee still rests on the tube constraints,
    and a plan is accepted on their exact margins alone. ``steps`` should reach the step
    count after which the rows of ``X_safe`` repeat themselves (its maximal invariant
    subset under ``A`` is finitely determined there); ``margin`` absorbs where the real
    next tube differs from the moved one (the model is not ``A``).

    Parameters
    ----------
    closed_loop : array_like, shape (n_x, n_x)
        The backup's linear closed loop, e.g. :attr:`safempc.LQRBackup.closed_loop`; it
        must be Schur stable (spectral radius < 1).
    steps : int, default 20
        The number of moved copies, >= 1.
    margin : float, default 0.0
        The distance (the safe set's rows are unit length) each copy keeps from X_safe's
        faces, >= 0.
    """

    closed_loop: NDArray[np.float64]
    steps: int = 20
    margin: float = 0.0

    def __post_init__(self) -> None:
        A = np.array(as_matrix(self.closed_loop, "closed_loop"))  # a copy: frozen below
        if A.shape[0] != A.shape[1] or A.size == 0:
            raise DimensionError(f"closed_loop must be square and non-empty, "
                                 f"got shape {A.shape}")
        if np.max(np.abs(np.linalg.eigvals(A))) >= 1.0:
            raise ParameterError("closed_loop must be Schur stable (spectral radius < 1): "
                                 "the backup's closed loop keeps no set otherwise")
        steps = check_count(self.steps, "steps")
        if isinstance(self.margin, (bool, np.bool_)) \
                or not isinstance(self.margin, (int, float, np.integer, np.floating)) \
                or not np.isfinite(self.margin) or self.margin < 0:
            raise ParameterError(f"margin must be a finite number >= 0, got {self.margin!r}")
        A.setflags(write=False)
        object.__setattr__(self, "closed_loop", A)
        object.__setattr__(self, "steps", steps)
        object.__setattr__(self, "margin", float(self.margin))

    def row_matrices(self, H: ArrayLike) -> NDArray[np.float64]:
        """``H (A^j - I)`` for ``j = 1..steps``, shape (steps, n_rows, n_x): row ``j-1``
        takes the terminal margin ``h - H c_T - spread`` to ``h - H A^j c_T - spread``
        (subtracted times ``c_T``)."""
        A = self.closed_loop
        H_ = as_matrix(H, "H", None, A.shape[0])
        power, eye, out = np.eye(A.shape[0]), np.eye(A.shape[0]), []
        for _ in range(self.steps):
            power = A @ power
            out.append(H_ @ (power - eye))
        return np.array(out)
