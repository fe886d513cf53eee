"""Incremental maximum-variance reselection at capacity: one new point, the same rule.

At capacity, :meth:`GPResidualModel.add` of one point reselects ``m`` of the ``m + 1``
candidates ``Z_all = [s_0, ..., s_{m-1}, x]`` (the kept points in their stored order, then
the new one) with :func:`safempc.models.selection.greedy_max_variance`: at step ``t`` the
candidate with the largest score (summed standardised posterior variance given the points
chosen at steps ``< t``) is chosen, ties to the lowest index. This module computes the SAME
selection, in the same order, without re-running the sweep from the start.

Why a prefix can be reused (exact arithmetic). Let ``L`` be the Cholesky factor of
``K_S + s_n^2 I`` in the stored order. The score of a kept point ``s_u`` before step
``t <= u`` is ``V[t, u] = sum_j (k_j(s_u, s_u) - sum_{i<t} L_j[u, i]^2)``, and the new
point's is ``v_x[t] = sum_j (k_j(x, x) - sum_{i<t} l_j[i]^2)`` with ``l_j = L_j^{-1}
k_j(S, x)``: the pivoted sweep's columns ARE the Cholesky columns, and a score depends only
on the points chosen before, never on the other candidates. Suppose the sweep on
``Z_all`` has chosen ``s_0, ..., s_{t-1}`` at steps ``0..t-1``. At step ``t`` it chooses
``s_t`` iff ``V[t, t] >= V[t, u]`` for every ``u > t`` and ``V[t, t] >= v_x[t]`` (``s_t``
has the lowest index of all remaining candidates, so it wins every tie). By induction, the
sweep reproduces the stored order for the steps ``0..k-1`` before the first step ``k`` at
which that test fails; if it never fails, the kept set and its order are unchanged and
``x`` is dropped. From step ``k`` on, this module runs the reference's own recursion
(``column = K[:, p] - F F[p]^T``, ``F[:, t] = column / sqrt(column[p] + s_n^2)``,
``variance -= F[:, t]^2``) on the remaining candidates, started from the state the
reference has after step ``k - 1``: the first ``k`` columns of ``F`` are the rows of ``L``
(and ``l`` for ``x``). So the result is the reference's in exact arithmetic, for ANY
stored order (a stored order that is not a greedy order just fails the test earlier).

Rounding. The two paths compute the same scores along different roundings, so a decision
between candidates whose scores differ by less than the rounding error is made by the
rounding, and could differ. Every decision here is therefore CERTIFIED: the winner must
beat every other remaining candidate by more than ``TIE_TOLERANCE`` times the largest
prior score (``max_u sum_j k_j(z_u, z_u)``); a decision closer than that (exact ties, a
repeated point, near-duplicates) makes :func:`incremental_reselect` return ``None`` and
the caller runs the full reference instead, so the kept set always equals the
reference's. The tolerance is far above the scores' rounding error in the tests
(``tests/models/test_reselection.py`` measures both paths' scores against each other).

Every entry of the new factor is computed by the left-looking Cholesky recursion from the
kernel entries and earlier entries of the factor, as a fresh factorisation computes it;
reused entries were computed the same way. Errors therefore do not accumulate over
updates (no periodic refactorisation is needed; the drift test checks 1000 updates).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np
from numpy.typing import NDArray
from scipy.linalg import lapack

from .exceptions import DimensionError

__all__ = ["TIE_TOLERANCE", "Reselection", "incremental_reselect"]

#: Smallest certified score gap, relative to the largest prior score of the candidates.
TIE_TOLERANCE = 1e-10


@dataclass(frozen=True)
class Reselection:
    """The result of one incremental reselection (the reference's choice, in its order).

    Attributes
    ----------
    order : ndarray of int, shape (m,)
        Indices into the ``m + 1`` candidates (``0..m-1`` the kept points, ``m`` the new
        one) in the order chosen, the same as ``greedy_max_variance`` returns.
    cholesky : ndarray, shape (n_outputs, m, m)
        Lower Cholesky factor of ``K + s_n^2 I`` of the chosen points in that order.
    kernels : ndarray, shape (n_outputs, m, m)
        Their kernel matrix (without noise) in that order.
    reused : int
        Steps of the stored order kept before the sweep restarted (``m``: unchanged).
    """

    order: NDArray[np.intp]
    cholesky: NDArray[np.float64]
    kernels: NDArray[np.float64]
    reused: int

    @property
    def unchanged(self) -> bool:
        """Whether the kept set and its order stay as they are (the new point dropped)."""
        return self.reused == self.order.shape[0]


def incremental_reselect(cholesky: NDArray[np.float64], kernels: NDArray[np.float64],
                         cross: NDArray[np.float64], prior_new: NDArray[np.float64],
                         noise: NDArray[np.float64],
                         tolerance: float = TIE_TOLERANCE) -> Optional[Reselection]:
    """Greedy max-variance choice of ``m`` of the kept points and one new one, reusing ``L``.

    Parameters
    ----------
    cholesky : ndarray, shape (n_outputs, m, m)
        ``L_j``, lower Cholesky factor of ``K_j + s_n,j^2 I`` of the kept points, stored order.
    kernels : ndarray, shape (n_outputs, m, m)
        ``K_j`` of the kept points (without noise); its diagonal gives the prior variances.
    cross : ndarray, shape (n_outputs, m)
        ``k_j(s_u, x)``.
    prior_new : ndarray, shape (n_outputs,)
        ``k_j(x, x)``.
    noise : ndarray, shape (n_outputs,)
    tolerance : float
        Certified gap relative to the largest prior score (see the module docstring).

    Returns
    -------
    Reselection or None
        ``None`` when a decision is closer than the tolerance (call the reference then).
    """
    n_out, m, _ = cholesky.shape
    if kernels.shape != cholesky.shape or cross.shape != (n_out, m) \
            or prior_new.shape != (n_out,) or noise.shape != (n_out,):
        raise DimensionError(f"cholesky {cholesky.shape}, kernels {kernels.shape}, cross "
                             f"{cross.shape}, prior_new {prior_new.shape} and noise "
                             f"{noise.shape} do not fit together")
    prior = np.diagonal(kernels, axis1=1, axis2=2)                     # (n_out, m)
    # L x = b as U^T x = b with U = L^T, which is L's memory in Fortran order (no copy)
    proj = np.stack([lapack.dtrtrs(cholesky[j].T, cross[j], lower=0, trans=1)[0]
                     for j in range(n_out)])
    score_prior = prior.sum(axis=0)                                   # (m,)
    score_new = float(prior_new.sum())
    gap_min = tolerance * max(float(score_prior.max()), score_new)
    k = _reused_steps(cholesky, score_prior, score_new, proj, gap_min)
    if k == m:
        return Reselection(np.arange(m), cholesky, kernels, m)
    # Candidates from step k on, in index order: kept points k..m-1, then the new one.
    full = np.empty((n_out, m + 1, m + 1))
    full[:, :m, :m] = kernels
    full[:, :m, m] = cross
    full[:, m, :m] = cross
    full[:, m, m] = prior_new
    r = m + 1 - k
    factors = np.zeros((n_out, r, m))
    factors[:, :r - 1, :k] = cholesky[:, k:, :k]
    factors[:, r - 1, :k] = proj[:, :k]
    candidate_prior = np.concatenate([prior[:, k:], prior_new[:, None]], axis=1)
    total = (candidate_prior - np.sum(factors[:, :, :k] ** 2, axis=2)).sum(axis=0)
    block = full[:, k:, k:]                                            # (n_out, r, r)
    pivots = np.empty(r - 1, dtype=np.intp)
    roots = np.empty((n_out, r - 1))
    for s in range(r - 1):
        t = k + s
        p = int(total.argmax())
        total[p] = -np.inf
        pivots[s] = p
        column = block[:, p, :] - np.matmul(factors[:, :, :t], factors[:, p, :t, None])[:, :, 0]
        root = np.sqrt(column[:, p] + noise)
        column /= root[:, None]
        factors[:, :, t] = column
        roots[:, s] = root
        column *= column
        total -= np.add.reduce(column, axis=0)
    if not _certified(factors, candidate_prior, pivots, k, gap_min):
        return None
    order = np.concatenate([np.arange(k), k + pivots])
    new = np.zeros((n_out, m, m))
    new[:, :k, :k] = cholesky[:, :k, :k]
    new[:, k:, :] = np.tril(factors[:, pivots, :], k - 1)
    rows = np.arange(k, m)
    new[:, rows, rows] = roots
    return Reselection(order, new, full[:, order][:, :, order], k)


def _certified(factors: NDArray[np.float64], candidate_prior: NDArray[np.float64],
               pivots: NDArray[np.intp], k: int, gap_min: float) -> bool:
    """Whether every pivot of the restarted sweep beat all remaining rivals by > gap_min.

    The scores are recomputed from the factor columns (not the sweep's running totals):
    ``V[s, u] = sum_j (k_j(u, u) - sum_{i < k+s} F_j[u, i]^2)`` for the candidates ``u``
    still available at step ``s``, whose rows of ``F`` are their conditional columns.
    """
    r = factors.shape[1]
    steps = r - 1
    squares = np.sum(factors[:, :, k:k + steps - 1] ** 2, axis=0)           # (r, steps-1)
    start = candidate_prior.sum(axis=0) - np.sum(factors[:, :, :k] ** 2, axis=(0, 2))
    taken = np.zeros((r, steps))
    np.cumsum(squares, axis=1, out=taken[:, 1:])
    scores = start[None, :] - taken.T                                         # [s, u]
    rank = np.full(r, steps)
    rank[pivots] = np.arange(steps)
    own = scores[np.arange(steps), pivots]
    rivals = np.where(rank[None, :] > np.arange(steps)[:, None], scores, -np.inf).max(axis=1)
    return bool(np.all(own - rivals > gap_min))


def _reused_steps(cholesky: NDArray[np.float64], score_prior: NDArray[np.float64],
                  score_new: float, proj: NDArray[np.float64], gap_min: float) -> int:
    """First step at which the stored order is not the certified greedy choice (or m)."""
    m = score_prior.shape[0]
    # taken[u, t] = sum_j sum_{i<t} L_j[u, i]^2 (exclusive cumulative sum over columns).
    squares = np.sum(cholesky * cholesky, axis=0)                     # (m, m)
    taken = np.zeros((m, m))
    np.cumsum(squares[:, :-1], axis=1, out=taken[:, 1:])
    scores = score_prior[None, :] - taken.T                            # [t, u]
    own = np.diagonal(scores).copy()
    later = np.where(np.triu(np.ones((m, m), dtype=bool), 1), scores, -np.inf).max(axis=1)
    new_taken = np.zeros(m)
    np.cumsum(np.sum(proj * proj, axis=0)[:-1], out=new_taken[1:])
    rival = np.maximum(later, score_new - new_taken)
    failed = ~(own - rival > gap_min)
    return int(np.argmax(failed)) if failed.any() else m
