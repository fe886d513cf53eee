"""The guaranteed constants and the interval coverage of a fitted GP residual model.

:class:`GuaranteedBounds` holds the methods of :class:`safempc.models.gp.GPResidualModel`
that state what the fitted GP guarantees: each bound of :mod:`safempc.models.gp_bounds`
with the derivation in its docstring, and the coverage of its confidence intervals on
given transitions. It reads the model's fitted state (``kernel``, ``hyperparameters_``,
``Z_``, the input map and the posterior weights) and defines none of its own.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ._validation import as_array
from .gp_bounds import GuaranteedConstants, check_kernel, guaranteed_constants, pack_constants
from .gp_export import STD_EPS
from .residual import IntervalCoverage, interval_coverage

__all__ = ["GuaranteedBounds"]


class GuaranteedBounds:
    """The guaranteed-constant and coverage methods of ``GPResidualModel`` (a mixin)."""

    def guaranteed_constants(self) -> GuaranteedConstants:
        """The guaranteed, data-dependent constants (a)-(d) of every output, in target units.

        They hold for these data everywhere in ``z``, with no sampling (unlike
        :meth:`estimate_lipschitz`); each field's derivation is in the method named below,
        the formulas in :mod:`safempc.models.gp_bounds`. Computed from the kept data
        (``O(m^3)`` per output, 40 ms for the cart-pole's 4 outputs at 150 points) once per
        state of the data: every change of the data or the hyperparameters goes through
        the posterior's packing, which makes a new parameter vector, and a call with the
        same one returns the same (immutable) constants.

        Returns
        -------
        GuaranteedConstants
            ``std_stationary``, ``std_linear`` (:meth:`std_metric_factors`),
            ``curvature_metric`` and ``mean_curvature`` (:meth:`mean_curvature_bound`),
            ``stationary_norm`` (:meth:`stationary_mean_bound`), ``linear_gradient``
            (:meth:`linear_mean_gradient`).

        Raises
        ------
        NotFittedError
            Before :meth:`fit`.
        ParameterError
            The kernel has no guaranteed constants.
        """
        self._require_fitted()
        check_kernel(self.kernel)
        cached = getattr(self, "_constants_cache", None)
        if cached is not None and cached[0] is self._theta:
            return cached[1]
        constants = guaranteed_constants(self.kernel, self.hyperparameters_,
                                         self.Z_ @ self._map.T, self._alpha, self._map)
        for value in vars(constants).values():   # shared by every later call: read-only
            if isinstance(value, np.ndarray):
                value.setflags(write=False)
        self._constants_cache = (self._theta, constants)   # keeps _theta alive: no id reuse
        return constants

    def guaranteed_constant_vector(self) -> NDArray[np.float64]:
        """:meth:`guaranteed_constants` as one flat vector, for an NLP that takes them as
        parameters (layout: :class:`safempc.models.gp_bounds.ConstantsLayout`; inverse:
        :func:`safempc.models.gp_bounds.unpack_constants`).

        Returns
        -------
        ndarray, shape (n_outputs * (3 n_inputs^2 + n_inputs + 2),)
        """
        return pack_constants(self.guaranteed_constants())

    def std_metric_factors(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """(a) ``|sigma_j(z) - sigma_j(z')| <= ||R_s,j d|| + ||R_l,j d||``, ``d = z - z'``.

        Derivation (standardised scale, mapped inputs ``x = P z``, ``e = P d``). The prior is
        ``f = f_s + w^T x`` with ``f_s ~ GP(0, s^2 rho)`` and ``w ~ N(0, v I)`` independent;
        ``sigma(x)`` is the L2 norm of the centred posterior ``f(x)``, so by the triangle
        inequality ``|sigma(x) - sigma(x')| <= sd(f(x) - f(x') | y)``, and by Minkowski this
        is at most ``sd(f_s(x) - f_s(x') | y) + sd(w^T e | y)``. Conditioning a Gaussian
        never raises a variance, so the first is at most the prior
        ``sqrt(2 s^2 (1 - rho(||D e||))) <= sqrt(kappa s^2) ||D e||`` (Bochner:
        ``1 - cos t <= t^2 / 2`` gives ``2 (1 - rho) <= kappa r^2``, ``kappa = -rho''(0)``:
        1 for RBF, 5/3 for Matern-5/2). The second is exactly ``||Sigma^(1/2) e||``, with the
        posterior covariance ``Sigma = v I - v^2 X^T (K + sn^2 I)^{-1} X`` of ``w`` given the
        kept inputs ``X``. In target units multiply by ``c_j``: ``R_s = c sqrt(kappa s^2) D P``,
        ``R_l = c Sigma^(1/2) P`` (zero without the linear kernel), each returned as a square
        factor with the same norm. The exported std (smooth clamp, ``STD_EPS``) is a
        non-expansive function of the exact one, so the bound holds for it too.

        Returns
        -------
        R_s, R_l : ndarray, shape (n_outputs, n_inputs, n_inputs) each
        """
        constants = self.guaranteed_constants()
        return constants.std_stationary, constants.std_linear

    def mean_curvature_bound(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """(b) ``|d^T Hess mean_j(z) d| <= C_j ||D_j d||^2`` for all ``z`` and ``d``.

        Derivation. The posterior mean is ``m = f_s + (v X^T alpha)^T x`` with
        ``f_s = sum_i alpha_i k_s(., x_i)`` (``alpha`` the weights of the full kernel), so
        its Hessian is that of ``f_s``. By the reproducing property and Cauchy-Schwarz in
        ``k_s``'s RKHS, ``|d^2/dt^2 f_s(x + t e)| = |<f_s, d^2_t k_s(., x + t e)>| <=
        ||f_s||_H sqrt(d^4/dt^4 k_s(t e)|_0)``, with ``||f_s||_H^2 = alpha^T K_s alpha`` and
        ``d^4/dt^4 s^2 rho(t u)|_0 = k4 s^2 u^4``, ``u = ||D e||``: ``k4 = 3`` (RBF), 25
        (Matern-5/2, from ``rho = 1 - 5 r^2 / 6 + 25 r^4 / 24 + O(r^5)``; the kernel is
        ``C^4``). So ``C_j = c_j sqrt(k4 s^2) ||f_s||_H``, in the stationary metric
        ``D_j = diag(1 / l_j) P`` only: the input direction amplified by a feedback gain enters
        through the lengthscales alone.

        Returns
        -------
        C : ndarray, shape (n_outputs,)
        D : ndarray, shape (n_outputs, n_inputs, n_inputs)
            A square factor of ``P^T diag(1 / l_j^2) P``.
        """
        constants = self.guaranteed_constants()
        return constants.mean_curvature, constants.curvature_metric

    def stationary_mean_bound(self) -> NDArray[np.float64]:
        """(c) ``N_j`` with ``|f_s,j(z + d) - f_s,j(z)| <= N_j sqrt(2 (1 - rho(r)))``,
        ``r = ||D_j d||``; hence ``<= N_j sqrt(kappa) r``.

        Derivation. ``f_s(x + e) - f_s(x) = <f_s, k_s(., x + e) - k_s(., x)>_H``, and
        ``||k_s(., x + e) - k_s(., x)||_H^2 = 2 s^2 (1 - rho(||D e||))``; Cauchy-Schwarz gives
        ``N_j = c_j s ||f_s||_H``. Unlike a first-order bound this needs no gradient: keep
        only :meth:`linear_mean_gradient` in the linear map and bound the stationary mean by
        this (``safempc.models.gp_bounds.increment_factor`` and its CasADi form give
        ``sqrt(2 (1 - rho(r)))``; ``<= sqrt(kappa) r`` as in :meth:`std_metric_factors`).

        Returns
        -------
        ndarray, shape (n_outputs,)
        """
        return self.guaranteed_constants().stationary_norm

    def linear_mean_gradient(self) -> NDArray[np.float64]:
        """(d) The gradient of the posterior mean's linear part, constant in ``z``.

        ``mean_j(z) = mu_j + c_j (f_s(P z) + (v X^T alpha)^T P z)``, so the linear part's
        gradient is ``c_j v alpha^T X P`` (zero without the linear kernel): ``mean_j(z + d) -
        mean_j(z) = g_j^T d + (f_s,j(z + d) - f_s,j(z))``, the last term bounded by
        :meth:`stationary_mean_bound`.

        Returns
        -------
        ndarray, shape (n_outputs, n_inputs)
        """
        return self.guaranteed_constants().linear_gradient

    def interval_ratios(self, Z: ArrayLike, residuals: ArrayLike) -> NDArray[np.float64]:
        """Per transition and output, ``|g - mean| / std``: the interval ``mean +- beta
        std`` holds the residual iff the ratio is ``<= beta``.

        ``std`` is the exported one, ``c_j sqrt(clamped + STD_EPS)`` (what the tube uses);
        the mean and std are those of the model as it is now (call before adding the
        transitions to score them as unseen).

        Parameters
        ----------
        Z : array_like, shape (N, n_inputs)
        residuals : array_like, shape (N, n_outputs)
            ``g(z_i)``: for the tube's premise the noise-free residual ``f(z) - h(z)``
            (known in simulation), or the observed ``Y`` of :func:`residual_data`.

        Returns
        -------
        ndarray, shape (N, n_outputs)
        """
        mean, variance = self.predict(Z)
        scale = self.hyperparameters_.target_scale
        g = as_array(residuals, "residuals", shape=mean.shape)
        return np.abs(g - mean) / np.sqrt(variance + scale**2 * STD_EPS)

    def coverage(self, Z: ArrayLike, residuals: ArrayLike, beta: float) -> IntervalCoverage:
        """Per output, the share of transitions with ``|g - mean| <= beta std`` (the premise
        of the tube's guarantee: Theorem 7 needs it for the true, noise-free ``g``) and the
        worst ``|g - mean| / std``.

        A point exactly on the interval's edge counts as covered. ``std`` and the mean as in
        :meth:`interval_ratios`.

        Parameters
        ----------
        Z : array_like, shape (N, n_inputs)
            ``N >= 1``.
        residuals : array_like, shape (N, n_outputs)
            ``g(z_i)``, e.g. the noise-free residual of the plant, or the ``Y`` of
            :func:`residual_data` (held-out or seen).
        beta : float
            Positive.

        Returns
        -------
        IntervalCoverage
            ``share`` and ``worst_ratio`` of shape (n_outputs,); ``held`` iff every point
            of every output is covered.
        """
        mean, variance = self.predict(Z)
        scale = self.hyperparameters_.target_scale
        g = as_array(residuals, "residuals", shape=mean.shape)
        return interval_coverage(mean, np.sqrt(variance + scale**2 * STD_EPS), g, beta)
