"""The posterior factors of a GP residual model and their updates when data arrive.

:class:`PosteriorFactors` holds the methods of :class:`safempc.models.gp.GPResidualModel`
that keep, per output ``j``, the kernel matrix ``K_j`` of the kept inputs (without noise),
its Cholesky factor ``L_j`` (of ``K_j + s_n,j^2 I``), ``L_j^{-1}`` and the weights
``alpha_j`` consistent with ``Z_`` and ``Y_``: a factorisation from scratch, the rank-one
extension below capacity, and the incremental reselection at capacity
(:mod:`safempc.models.reselection`). It reads the model's settings and fitted state
(``kernel``, ``hyperparameters_``, the input map, ``Z_``, ``Y_``) and calls its
``_standardised`` and ``_pack``.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.linalg import lapack

from .exceptions import ParameterError
from .gp_export import cholesky_factors, cholesky_of, extend_factors
from .kernels import kernel_columns, kernel_diagonal, kernel_matrix
from .reselection import incremental_reselect

__all__ = ["PosteriorFactors"]


class PosteriorFactors:
    """Factorisation and updates of the posterior factors of ``GPResidualModel`` (a mixin)."""

    kernel: str
    hyperparameters_: Any
    _map: NDArray[np.float64]
    Z_: NDArray[np.float64]
    Y_: NDArray[np.float64]

    def _factorise(self) -> None:
        """``K``, ``L``, ``L^{-1}`` and weights of every output from scratch (``O(m^3)``)."""
        mapped = self.Z_ @ self._map.T
        hyp = self.hyperparameters_
        self._kernels = np.stack([kernel_matrix(self.kernel, mapped, mapped,
                                                *hyp.output(j)[:3])
                                  for j in range(hyp.n_outputs)])
        self._chol = np.stack([cholesky_of(K + noise * np.eye(K.shape[0]), f"output {j}")
                               for j, (K, noise) in enumerate(zip(self._kernels,
                                                                  hyp.noise_variance))])
        targets = self._standardised(self.Y_)  # type: ignore[attr-defined]
        self._linv, self._alpha = [], []
        for j in range(hyp.n_outputs):
            linv, alpha = cholesky_factors(self._chol[j], targets[:, j], f"output {j}")
            self._linv.append(linv)
            self._alpha.append(alpha)
        self._pack()  # type: ignore[attr-defined]

    def _extend(self, z: NDArray[np.float64], y: NDArray[np.float64]) -> None:
        """Append one point by a rank-one extension of every factor (``O(m^2)`` each)."""
        hyp = self.hyperparameters_
        new = self._map @ z
        cross = kernel_columns(self.kernel, self.Z_ @ self._map.T, new, hyp)  # (n_out, m)
        self.Z_, self.Y_ = np.vstack([self.Z_, z]), np.vstack([self.Y_, y])
        targets = self._standardised(self.Y_)  # type: ignore[attr-defined]
        m = cross.shape[1]
        chol, kernels = np.zeros((2, hyp.n_outputs, m + 1, m + 1))
        kernels[:, :m, :m], kernels[:, :m, m], kernels[:, m, :m] = self._kernels, cross, cross
        chol[:, :m, :m] = self._chol
        for j in range(hyp.n_outputs):
            _, sf2, slin, noise = hyp.output(j)
            prior = kernel_diagonal(self.kernel, new[None, :], sf2, slin)[0]
            chol[j, m, :m] = self._linv[j] @ cross[j]
            self._linv[j], self._alpha[j] = extend_factors(self._linv[j], cross[j], prior,
                                                           noise, targets[:, j])
            kernels[j, m, m] = prior
            chol[j, m, m] = 1.0 / self._linv[j][m, m]
        self._chol, self._kernels = chol, kernels
        self._pack()  # type: ignore[attr-defined]

    def _reselect(self, z: NDArray[np.float64], y: NDArray[np.float64]) -> bool:
        """Incremental reselection at capacity with one new point (the reference's result).

        Returns False, changing nothing, when a decision is a near-tie: the caller then
        runs the full reselection. When the first ``k`` points stay, the leading block of
        ``L^{-1}`` stays too and the rest is ``[[A^{-1}, 0], [-D^{-1} B A^{-1}, D^{-1}]]``
        for ``L = [[A, 0], [B, D]]``.
        """
        hyp = self.hyperparameters_
        new = self._map @ z
        cross = kernel_columns(self.kernel, self.Z_ @ self._map.T, new, hyp)
        prior = np.array([kernel_diagonal(self.kernel, new[None, :], *hyp.output(j)[1:3])[0]
                          for j in range(hyp.n_outputs)])
        result = incremental_reselect(self._chol, self._kernels, cross, prior,
                                      hyp.noise_variance)
        if result is None:
            return False
        if result.unchanged:
            return True
        self.Z_ = np.vstack([self.Z_, z])[result.order]
        self.Y_ = np.vstack([self.Y_, y])[result.order]
        self._kernels, self._chol = result.kernels, result.cholesky
        targets = self._standardised(self.Y_)  # type: ignore[attr-defined]
        k = result.reused
        for j in range(hyp.n_outputs):
            L = self._chol[j]
            # LAPACK on U = L^T (L's memory in Fortran order, no copy): inv(U) = inv(L)^T
            tail, info = lapack.dtrtri(L[k:, k:].T, lower=0)
            if info != 0:
                raise ParameterError(f"the Cholesky factor of output {j} is singular")
            linv = np.zeros_like(L)
            linv[:k, :k] = self._linv[j][:k, :k]
            linv[k:, k:] = np.tril(tail.T)
            linv[k:, :k] = -linv[k:, k:] @ (L[k:, :k] @ linv[:k, :k])
            self._linv[j] = linv
            self._alpha[j] = lapack.dpotrs(L.T, targets[:, j], lower=0)[0]
        self._pack()  # type: ignore[attr-defined]
        return True
