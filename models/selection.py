"""Greedy maximum-variance selection of a training subset of bounded size.

Starting from the empty set, repeatedly add the candidate whose posterior variance, given
the points chosen so far (and the observation noise), is largest. With several outputs
the score is the sum over outputs of the latent variance on the **standardised** scale
(each output's variance in units of its own target spread), so the choice does not depend
on the physical units of the states. Ties go to the lowest index, so the result is
deterministic. The incremental update is a pivoted Cholesky factorisation of
``K + s_n^2 I`` per output: ``O(N n_select (n_select + d))`` per output for N candidates.
:mod:`safempc.models.reselection` computes the same choice for the kept points plus one
new point from the stored factors (the model's update at capacity); this function stays
the reference.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from .exceptions import ParameterError
from .kernels import GPHyperparameters, kernel_diagonal, kernel_matrix

__all__ = ["greedy_max_variance"]


def greedy_max_variance(inputs: NDArray[np.float64], hyperparameters: GPHyperparameters,
                        kind: str, n_select: int) -> NDArray[np.intp]:
    """Indices of a greedy maximum-variance subset of the candidates.

    Parameters
    ----------
    inputs : ndarray, shape (N, d)
        Candidate (mapped) inputs.
    hyperparameters : GPHyperparameters
        Kernels and noise of the outputs (variances on the standardised scale).
    kind : {"rbf", "matern52"}
    n_select : int
        Number of points to keep, ``1 <= n_select``; all N are returned if N <= n_select.

    Returns
    -------
    ndarray of int, shape (min(N, n_select),)
        Indices into ``inputs`` in the order they were chosen.
    """
    n = inputs.shape[0]
    if n_select < 1:
        raise ParameterError(f"n_select must be >= 1, got {n_select}")
    count = min(n, n_select)
    n_out = hyperparameters.n_outputs
    noise = hyperparameters.noise_variance
    variance = np.array([kernel_diagonal(kind, inputs, *hyperparameters.output(j)[1:3])
                         for j in range(n_out)])              # (n_out, N)
    # All kernel columns at once (exact differences), then a pivoted Cholesky sweep of
    # K + s_n^2 I per output with columns in the last axis: factors[j, :, t] is column t.
    kernels = np.stack([kernel_matrix(kind, inputs, inputs, *hyperparameters.output(j)[:3])
                        for j in range(n_out)])              # (n_out, N, N)
    factors = np.zeros((n_out, n, count))
    chosen = np.zeros(count, dtype=np.intp)
    available = np.ones(n, dtype=bool)
    for t in range(count):
        score = np.where(available, variance.sum(axis=0), -np.inf)
        pivot = int(np.argmax(score))
        chosen[t] = pivot
        available[pivot] = False
        columns = kernels[:, :, pivot] - np.matmul(factors[:, :, :t],
                                                   factors[:, pivot, :t, None])[:, :, 0]
        factors[:, :, t] = columns / np.sqrt(columns[:, pivot] + noise)[:, None]
        variance -= factors[:, :, t] ** 2
    return chosen
