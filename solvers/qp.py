"""The QP subproblem of the SQP solver: fixed sparsity, convexified Hessian, OSQP.

:class:`ConvexQP` owns one OSQP workspace for

    min_d  1/2 d' P d + q' d   s.t.   l <= A d <= u,     A = [J_g; I],

where ``P`` is the Lagrangian Hessian made positive definite by
:class:`HessianConvexifier`. Both matrices keep the sparsity pattern fixed at
construction, so OSQP analyses and factorises the pattern once (``setup``) and each
iteration only passes new numbers (``update(q=, l=, u=, Px=, Ax=)`` and ``warm_start``).

Convexification works per connected component of the Hessian's sparsity graph (for a
multiple-shooting problem: per stage). The pattern of ``P`` is the dense upper triangle of
every component up to ``max_block`` variables, so an eigenvalue modification of a
component stays inside the pattern:

- ``"mirror"``: eigenvalues ``w -> max(|w|, min_eigenvalue)`` (acados' MIRROR, Nocedal and
  Wright 3.4), a Newton-like step length along negative curvature;
- ``"project"``: ``w -> max(w, min_eigenvalue)`` (acados' PROJECT).

A component whose eigenvalues are all ``>= min_eigenvalue`` is left exact, so the QP is the
exact-Hessian QP wherever the Hessian is already positive definite. A component larger than
``max_block`` keeps its own pattern plus the diagonal and gets a diagonal (Gershgorin) shift
``P_ii += max(0, min_eigenvalue - (H_ii - sum_j |H_ij|))``, which makes it strictly
diagonally dominant, hence positive definite, at O(nnz) cost (conservative).

A QP on which OSQP reaches its iteration cap is solved once more at a loose tolerance
from where it stopped, and that solution kept only if polishing succeeds
(:class:`ConvexQP`'s ``retry_eps``).
"""

from __future__ import annotations

import contextlib
import signal
from dataclasses import dataclass

import casadi as ca
import numpy as np
import osqp
import scipy.sparse as sp
from numpy.typing import NDArray
from osqp.interface import SolverStatus
from scipy.sparse.csgraph import connected_components

__all__ = ["ConvexQP", "HessianConvexifier", "QPSolution", "REGULARISATIONS", "ccs_indices"]

#: Names of the eigenvalue modifications of :class:`HessianConvexifier`.
REGULARISATIONS: tuple[str, ...] = ("mirror", "project")

_Index = NDArray[np.int64]


def ccs_indices(sparsity: ca.Sparsity) -> tuple[_Index, _Index]:
    """Row and column of every nonzero of a CasADi sparsity, in CasADi's nonzero order."""
    colind, row = sparsity.get_ccs()
    colind = np.asarray(colind, dtype=np.int64)
    cols = np.repeat(np.arange(sparsity.size2(), dtype=np.int64), np.diff(colind))
    return np.asarray(row, dtype=np.int64), cols


def _pattern(rows: _Index, cols: _Index, shape: tuple[int, int]) -> sp.csc_matrix:
    """The CSC pattern (sorted, no duplicates, data zero) of the given entries."""
    keys = np.unique(cols * shape[0] + rows)
    r, c = keys % shape[0], keys // shape[0]
    indptr = np.searchsorted(c, np.arange(shape[1] + 1)).astype(np.int64)
    return sp.csc_matrix((np.zeros(keys.size), r, indptr), shape=shape)


def _positions(pattern: sp.csc_matrix, rows: _Index, cols: _Index) -> _Index:
    """Positions in ``pattern.data`` of the entries ``(rows, cols)`` (all in the pattern)."""
    n_rows = pattern.shape[0]
    col_of = np.repeat(np.arange(pattern.shape[1]), np.diff(pattern.indptr))
    keys = col_of * n_rows + pattern.indices
    wanted = cols * n_rows + rows
    found = np.searchsorted(keys, wanted)
    if wanted.size and (found.max() >= keys.size or np.any(keys[found] != wanted)):
        raise AssertionError("entry outside the fixed pattern")  # an internal error
    return found.astype(np.int64)


class HessianConvexifier:
    """Maps the nonzeros of ``triu(H)`` to the values of a positive definite ``P``.

    Parameters
    ----------
    hessian_sparsity : casadi.Sparsity, shape (n, n)
        The upper triangle's sparsity of the Lagrangian Hessian.
    method : {"mirror", "project"}
    min_eigenvalue : float
        Smallest eigenvalue (or Gershgorin bound) of ``P``.
    max_block : int
        Largest component convexified through a dense eigendecomposition.

    Attributes
    ----------
    pattern : scipy.sparse.csc_matrix, shape (n, n)
        The fixed upper-triangular pattern of ``P`` (includes the whole diagonal).
    """

    def __init__(self, hessian_sparsity: ca.Sparsity, method: str, min_eigenvalue: float,
                 max_block: int) -> None:
        n = hessian_sparsity.size1()
        self.method, self.min_eigenvalue = method, float(min_eigenvalue)
        h_rows, h_cols = ccs_indices(hessian_sparsity)
        upper = h_rows <= h_cols
        if not np.all(upper):
            raise AssertionError("the Hessian sparsity must be upper triangular")
        diag = np.arange(n, dtype=np.int64)
        graph = sp.csr_matrix((np.ones(h_rows.size), (h_rows, h_cols)), shape=(n, n))
        _, labels = connected_components(graph, directed=False)
        members = [np.flatnonzero(labels == c) for c in range(labels.max(initial=-1) + 1)]
        dense = [m for m in members if m.size <= max_block]
        sparse_vars = np.concatenate([m for m in members if m.size > max_block]
                                     + [np.zeros(0, np.int64)])
        rows, cols = [h_rows, diag], [h_cols, diag]
        for m in dense:
            i, j = np.meshgrid(m, m, indexing="ij")
            keep = i <= j
            rows.append(i[keep])
            cols.append(j[keep])
        self.pattern = _pattern(np.concatenate(rows), np.concatenate(cols), (n, n))
        self._from_h = _positions(self.pattern, h_rows, h_cols)
        self._diag = _positions(self.pattern, diag, diag)
        # Single-variable components: a scalar test on their diagonal entries.
        singles = [m[0] for m in dense if m.size == 1]
        self._singles = _positions(self.pattern, np.array(singles, np.int64),
                                   np.array(singles, np.int64))
        # Larger dense components grouped by size: symmetric position arrays (K, s, s).
        self._groups: list[_Index] = []
        for size in sorted({m.size for m in dense} - {1}):
            blocks = [m for m in dense if m.size == size]
            pos = np.empty((len(blocks), size, size), dtype=np.int64)
            for k, m in enumerate(blocks):
                i, j = np.meshgrid(m, m, indexing="ij")
                lo, hi = np.minimum(i, j), np.maximum(i, j)
                pos[k] = _positions(self.pattern, lo.ravel(), hi.ravel()).reshape(size, size)
            self._groups.append(pos)
        self._shifts = [self.min_eigenvalue * np.eye(pos.shape[1]) for pos in self._groups]
        self._exact_last = [True] * len(self._groups)
        # Gershgorin rows of the large components: off-diagonal entries of triu(H).
        in_sparse = np.zeros(n, dtype=bool)
        in_sparse[sparse_vars] = True
        off = (h_rows != h_cols) & in_sparse[h_rows]
        self._sparse_vars = sparse_vars
        self._off_pos, self._off_r, self._off_c = (
            _positions(self.pattern, h_rows[off], h_cols[off]), h_rows[off], h_cols[off])
        self.n = n

    def __call__(self, h_nonzeros: NDArray[np.float64], out: NDArray[np.float64]) -> bool:
        """Write the values of ``P`` (in ``pattern`` order) into ``out``.

        Parameters
        ----------
        h_nonzeros : ndarray, shape (nnz(triu(H)),)
            CasADi's nonzeros of the Hessian's upper triangle.
        out : ndarray, shape (pattern.nnz,)

        Returns
        -------
        bool
            Whether ``P`` differs from the exact Hessian (a modification was needed).
        """
        out[:] = 0.0
        out[self._from_h] = h_nonzeros
        modified = False
        if self._singles.size:
            diag = out[self._singles]
            if diag.min() < self.min_eigenvalue:
                out[self._singles] = (np.maximum(np.abs(diag), self.min_eigenvalue)
                                      if self.method == "mirror"
                                      else np.maximum(diag, self.min_eigenvalue))
                modified = True
        for k, pos in enumerate(self._groups):
            blocks = out[pos]
            if self._exact_last[k]:
                try:  # all eigenvalues > min_eigenvalue: exact, no eigendecomposition
                    np.linalg.cholesky(blocks - self._shifts[k])
                    continue
                except np.linalg.LinAlgError:
                    pass
            w, v = np.linalg.eigh(blocks)
            bad = (w[:, 0] < self.min_eigenvalue)  # eigh sorts ascending
            # The next call tries the cheap Cholesky test first only if this one passed.
            self._exact_last[k] = not bad.any()
            if self._exact_last[k]:
                continue
            w, v = w[bad], v[bad]
            w = (np.maximum(np.abs(w), self.min_eigenvalue) if self.method == "mirror"
                 else np.maximum(w, self.min_eigenvalue))
            fixed = (v * w[:, None, :]) @ np.swapaxes(v, 1, 2)
            out[pos[bad]] = 0.5 * (fixed + np.swapaxes(fixed, 1, 2))
            modified = True
        if self._sparse_vars.size:
            radius = np.zeros(self.n)
            np.add.at(radius, self._off_r, np.abs(out[self._off_pos]))
            np.add.at(radius, self._off_c, np.abs(out[self._off_pos]))
            idx = self._sparse_vars
            shift = np.maximum(0.0, self.min_eigenvalue - (out[self._diag[idx]] - radius[idx]))
            if (shift > 0).any():
                out[self._diag[idx]] += shift
                modified = True
        return modified


@dataclass(frozen=True)
class QPSolution:
    """One OSQP solve: ``status`` is OSQP's, ``ok`` whether ``x``/``y`` may be used."""

    ok: bool
    status: str
    x: NDArray[np.float64]
    y: NDArray[np.float64]
    iterations: int


#: OSQP outcomes whose solution the SQP step may use.
_USABLE = (SolverStatus.OSQP_SOLVED, SolverStatus.OSQP_SOLVED_INACCURATE)


class _Discard:
    """A text sink for OSQP's unconditional messages."""

    def write(self, text: str) -> int:
        return len(text)

    def flush(self) -> None:
        pass


_DISCARD = _Discard()


class ConvexQP:
    """One OSQP workspace for the SQP subproblem, set up once with a fixed pattern.

    Parameters
    ----------
    hessian : HessianConvexifier
        Gives the fixed pattern of ``P``.
    jacobian_sparsity : casadi.Sparsity, shape (m, n)
        Sparsity of the constraint Jacobian; ``A = [J_g; I]``.
    settings : dict
        OSQP settings (``eps_abs``, ``polishing``, ...).
    retry_eps : float or None, default 1e-3
        When OSQP ends at its iteration cap, solve once more from where it stopped with
        ``eps_abs = eps_rel = retry_eps`` and keep that solution only if polishing then
        succeeds (it solves the KKT system of the identified active set, so the solution
        is as accurate as a converged one). ADMM stalls this way on degenerate QPs, with
        as many active rows at a vertex as variables, which the tube MPC's small QPs often
        are. None: no retry (polishing needs ``settings["polishing"]``).
    """

    def __init__(self, hessian: HessianConvexifier, jacobian_sparsity: ca.Sparsity,
                 settings: dict, retry_eps: float | None = 1e-3) -> None:
        n, m = hessian.n, jacobian_sparsity.size1()
        j_rows, j_cols = ccs_indices(jacobian_sparsity)
        eye = np.arange(n, dtype=np.int64)
        a_pattern = _pattern(np.concatenate([j_rows, m + eye]), np.concatenate([j_cols, eye]),
                             (m + n, n))
        self._a_from_j = _positions(a_pattern, j_rows, j_cols)
        a_eye = _positions(a_pattern, m + eye, eye)
        self.Px = np.zeros(hessian.pattern.nnz)
        self.Px[_positions(hessian.pattern, eye, eye)] = 1.0
        self.Ax = np.zeros(a_pattern.nnz)
        self.Ax[a_eye] = 1.0
        self.n, self.m = n, m
        P = sp.csc_matrix((self.Px.copy(), hessian.pattern.indices, hessian.pattern.indptr),
                          shape=(n, n))
        A = sp.csc_matrix((self.Ax.copy(), a_pattern.indices, a_pattern.indptr),
                          shape=(m + n, n))
        self._osqp = osqp.OSQP()
        self._osqp.setup(P, np.zeros(n), A, -np.ones(m + n), np.ones(m + n), **settings)
        self.setups = 1
        self._eps = (settings.get("eps_abs", 1e-3), settings.get("eps_rel", 1e-3))
        self._retry_eps = retry_eps if settings.get("polishing", False) else None
        self.retries = 0

    def set_jacobian(self, j_nonzeros: NDArray[np.float64]) -> None:
        """Put CasADi's Jacobian nonzeros into ``Ax`` (the identity rows stay)."""
        self.Ax[self._a_from_j] = j_nonzeros

    def solve(self, q: NDArray[np.float64], lower: NDArray[np.float64],
              upper: NDArray[np.float64], y0: NDArray[np.float64]) -> QPSolution:
        """Solve with the current ``Px``/``Ax`` from ``d = 0`` and the duals ``y0``.

        Parameters
        ----------
        q : ndarray, shape (n,)
        lower, upper : ndarray, shape (m + n,)
        y0 : ndarray, shape (m + n,)

        Raises
        ------
        KeyboardInterrupt
            OSQP catches SIGINT itself and returns "interrupted"; the signal is raised
            again in Python, so that its handler (``KeyboardInterrupt`` by default) runs.
        """
        qp = self._osqp
        qp.update(q=q, l=lower, u=upper, Px=self.Px, Ax=self.Ax)
        qp.warm_start(x=np.zeros(self.n), y=y0)
        return self._finish()

    def _finish(self) -> QPSolution:
        """Run OSQP from its warm start (with the capped-QP retry) into a solution."""
        qp = self._osqp
        # OSQP 1.x prints "Polishing not needed ..." through Python's sys.stdout even
        # with verbose=False; it is discarded (output of other threads meanwhile too).
        with contextlib.redirect_stdout(_DISCARD):
            result = qp.solve(raise_error=False)
            if (result.info.status_val == SolverStatus.OSQP_MAX_ITER_REACHED
                    and self._retry_eps is not None):
                result = self._retry(result)
        status = result.info.status_val
        if status == SolverStatus.OSQP_SIGINT:
            signal.raise_signal(signal.SIGINT)  # a handler that does not raise: failed QP
        ok = status in _USABLE and np.isfinite(result.x).all()
        return QPSolution(ok=bool(ok), status=str(result.info.status),
                          x=np.array(result.x, dtype=np.float64),
                          y=np.array(result.y, dtype=np.float64),
                          iterations=int(result.info.iter))

    def resolve_bounds(self, lower: NDArray[np.float64], upper: NDArray[np.float64],
                       x0: NDArray[np.float64], y0: NDArray[np.float64]) -> QPSolution:
        """Solve again with new bounds only: ``P``, ``A`` and ``q`` stay those of the last
        :meth:`solve`, so OSQP reuses its factorisation; warm-started at ``(x0, y0)``.

        Parameters
        ----------
        lower, upper : ndarray, shape (m + n,)
        x0 : ndarray, shape (n,)
        y0 : ndarray, shape (m + n,)
        """
        qp = self._osqp
        qp.update(l=lower, u=upper)
        qp.warm_start(x=x0, y=y0)
        return self._finish()

    def _retry(self, capped):  # type: ignore[no-untyped-def]
        """The polished solution at ``retry_eps`` from OSQP's last iterate, or ``capped``."""
        qp = self._osqp
        self.retries += 1
        qp.update_settings(eps_abs=self._retry_eps, eps_rel=self._retry_eps)
        try:
            retry = qp.solve(raise_error=False)
        finally:
            qp.update_settings(eps_abs=self._eps[0], eps_rel=self._eps[1])
        polished = retry.info.status_val in _USABLE and retry.info.status_polish == 1
        if polished or retry.info.status_val == SolverStatus.OSQP_SIGINT:
            return retry
        return capped
