"""The ellipsoidal multi-step predictor: confidence tubes ``R_1, ..., R_T`` (DESIGN 2).

From a point ``x_0`` under ``u_0``::

    R_1 = E(h(x_0, u_0) + mu(x_0, u_0), n diag((beta sigma(x_0, u_0))^2))  [+ noise]

From ``R = E(p, Q)`` under ``u = K (x - p) + k``, linearised at ``a = (p, k)``::

    p+  = h(a) + mu(a)
    G   = (A_h + A_mu) + (B_h + B_mu) K
    l   = sqrt(lambda_max_bound(Q (I + K^T K)) + eps)
    d_j = (L_dh_j + L_dmu_j) / 2 * l^2 + beta (sigma_j(a) + L_sigma_j l)
    R+  = E(p+, G Q G^T) (+) E(0, n diag(d^2))   [(+) noise]

When the Lipschitz constants hold in metrics ``||.||_j`` (``M_j``, see
:class:`safempc.models.residual.LipschitzConstants`), output ``j`` uses its own reach radius
``l_j = sqrt(lambda_max_bound(Q S^T M_j S))``, ``S = [I; K]``, in the mean and std terms::

    d_j = L_dh_j / 2 * l^2 + L_dmu_j / 2 * l_j^2 + beta (sigma_j(a) + L_sigma_j l_j)

with ``(+)`` the trace-optimal outer Minkowski sum. The pieces are module-level functions
(:func:`remainder_half_widths`, and the imported :func:`lambda_max_upper_bound` and
:func:`box_to_ellipsoid_shape`) looked up at graph-build time, so tests can replace them.
"""

from __future__ import annotations

from typing import Sequence

import casadi as ca
import numpy as np
from numpy.typing import ArrayLike, NDArray

from safempc.models._validation import as_matrix, as_vector, check_symmetric_psd
from safempc.models.dynamics import PriorModel
from safempc.models.guaranteed_residual import GuaranteedTerms
from safempc.models.residual import LipschitzConstants, ResidualModel
from safempc.eigen_bounds import DEFAULT_EIGENVALUE_BOUND, factor_lambda_max_bound, \
    lambda_max_upper_bound
from safempc.ellipsoid import box_to_ellipsoid_shape, minkowski_shape
from safempc.tube_predictor import Expr, TubePredictorBase, call_inline, casadi_matrix, \
    is_numeric, rollout_function

# call_inline and rollout_function live in safempc.tube_predictor; they stay importable
# from here, where they were first defined.
__all__ = ["EllipsoidalPredictor", "remainder_half_widths", "EPS_RADIUS", "call_inline",
           "rollout_function"]

#: Added to the eigenvalue bound under the square root of the reach radius: keeps the
#: square root differentiable at ``Q = 0`` (safe side). Rounding needs no absolute term:
#: :func:`lambda_max_upper_bound` covers it by a relative factor and a margin that scale
#: with ``lambda_max`` and with ``|K|^2 tr(Q)`` (see :mod:`safempc.eigen_bounds`).
EPS_RADIUS = 1e-12


def remainder_half_widths(radius: Expr, sigma: Expr, curvature: Expr, std_lipschitz: Expr,
                          beta: float) -> Expr:
    """Half-widths ``d = curvature / 2 * l^2 + beta (sigma + L_sigma l)`` of the remainder box.

    Parameters
    ----------
    radius : scalar or shape (n_x, 1)
        The reach radius ``l`` (one per output when the constants have a metric).
    sigma : shape (n_x, 1)
        Standard deviation at the linearisation point.
    curvature : shape (n_x, 1)
        ``L_dh + L_dmu``, Lipschitz constants of the gradients of prior and mean.
    std_lipschitz : shape (n_x, 1)
        ``L_sigma``.
    beta : float
        Confidence scaling.

    Returns
    -------
    shape (n_x, 1)
    """
    return 0.5 * curvature * radius ** 2 + beta * (sigma + std_lipschitz * radius)


class EllipsoidalPredictor(TubePredictorBase):
    """Propagates ellipsoidal confidence sets of a prior plus a learned residual.

    Parameters
    ----------
    prior : PriorModel
        The known model ``h``; its ``gradient_lipschitz`` enters the remainder.
    model : ResidualModel
        Learned residual with ``n_inputs = n_x + n_u`` and ``n_outputs = n_x``.
    lipschitz : LipschitzConstants or GuaranteedTerms
        Of the residual's std and mean gradient, ``n_outputs = n_x``; or where the model's
        ``theta`` carries its guaranteed constants (:class:`GuaranteedResidual.terms`),
        whose remainder is :class:`safempc.guaranteed_remainder.GuaranteedRemainder`.
    beta : float
        Confidence scaling, > 0.
    eigenvalue_bound : str, default ``"schatten8"``
        Upper bound of ``lambda_max`` (see :mod:`safempc.eigen_bounds`).
    noise_shape : array_like, shape (n_x, n_x), optional
        Shape of an ellipsoid ``E(0, W)`` bounding additive process noise, added to every
        step by the outer Minkowski sum.
    weights : {"auto", "first", "zeroth", "min"}, default "auto"
        With guaranteed constants: how the first- and zeroth-order mean terms combine.
    noise_box : array_like, shape (n_x,), optional
        Half-widths ``b`` of a box bounding the noise instead (not with ``noise_shape``);
        its bounding ellipsoid ``m diag(b^2)`` (``m`` positive entries) is added.

    Raises
    ------
    DimensionError
        Dimensions of prior, model, Lipschitz constants or noise bound disagree.
    ParameterError
        ``beta <= 0``, an unknown bound, an indefinite or non-symmetric noise shape, a
        negative noise box, or both noise bounds.
    """

    _rollout_name = "tube"
    _set_name = "shapes"

    def __init__(self, prior: PriorModel, model: ResidualModel,
                 lipschitz: LipschitzConstants | GuaranteedTerms, beta: float, *,
                 eigenvalue_bound: str = DEFAULT_EIGENVALUE_BOUND,
                 noise_shape: ArrayLike | None = None, weights: str = "auto",
                 noise_box: ArrayLike | None = None) -> None:
        lipschitz = self._setup(prior, model, lipschitz, beta, eigenvalue_bound, noise_shape,
                                weights, noise_box)
        n_x, n_u = self._n_x, self._n_u
        prior_curvature = np.asarray(prior.gradient_lipschitz, dtype=float)
        mean_curvature = np.asarray(lipschitz.mean_gradient, dtype=float)
        self._metric: list[ca.DM | None] | None = None
        if lipschitz.is_euclidean:
            self._curvature = ca.DM(prior_curvature + mean_curvature)
        else:
            metric = lipschitz.metric_matrices(n_x + n_u)
            # An output with no Lipschitz terms needs no reach radius of its own.
            self._metric = [ca.DM(metric[j]) if lipschitz.std[j] > 0 or mean_curvature[j] > 0
                            else None for j in range(n_x)]
            self._curvature = ca.DM(mean_curvature)
            self._prior_curvature = ca.DM(prior_curvature) if np.any(prior_curvature > 0) \
                else None
        self._std_lipschitz = ca.DM(np.asarray(lipschitz.std))
        self._term_constants = {"prior_curvature": prior_curvature,   # for remainder_terms
                                "mean_curvature": mean_curvature,
                                "std_lipschitz": np.asarray(lipschitz.std, dtype=float)}

    # graph building --------------------------------------------------------------------------
    def _add_noise(self, Q: Expr) -> Expr:
        if self._noise is None:
            return Q
        return minkowski_shape(Q, ca.DM(self._noise))

    def _box_set(self, half_widths: Expr) -> Expr:
        return box_to_ellipsoid_shape(half_widths)

    def one_step(self, p: Expr, Q: Expr, K: Expr, k: Expr, theta: Expr) -> tuple[Expr, Expr]:
        """``R+`` from ``R = E(p, Q)`` under ``u = K (x - p) + k``.

        Parameters
        ----------
        p : shape (n_x, 1)
        Q : shape (n_x, n_x)
            Symmetric PSD (checked when numeric).
        K : shape (n_u, n_x)
        k : shape (n_u, 1)
        theta : shape (n_parameters, 1)

        Returns
        -------
        p_next : shape (n_x, 1)
        Q_next : shape (n_x, n_x)
        """
        return self._step(p, Q, K, k, theta)[:2]

    def _step(self, p: Expr, Q: Expr, K: Expr, k: Expr, theta: Expr
              ) -> tuple[Expr, Expr, Expr]:
        p = casadi_matrix(p, "p", self.n_x, 1, column=True)
        Q = casadi_matrix(Q, "Q", self.n_x, self.n_x)
        if is_numeric(Q):
            Q = ca.DM(check_symmetric_psd(np.asarray(Q), "Q"))
        K = casadi_matrix(K, "K", self.n_u, self.n_x)
        k = casadi_matrix(k, "k", self.n_u, 1, column=True)
        theta = casadi_matrix(theta, "theta", self.n_parameters, 1, column=True)
        n_x = self.n_x
        h, A_h, B_h = call_inline(self._h, p, k)
        mean, std, jac = call_inline(self._residual, ca.vertcat(p, k), theta)
        p_next = h + mean
        if self._guaranteed is not None:
            jac, d = self._guaranteed.apply(theta, jac, std, self._radius(Q, K),
                                            lambda F: self._factor_reach(Q, K, F))
        else:
            d = self._remainder(Q, K, std)
        G = (A_h + jac[:, :n_x]) + ca.mtimes(B_h + jac[:, n_x:], K)
        linear = ca.mtimes(ca.mtimes(G, Q), ca.transpose(G))
        linear = 0.5 * (linear + ca.transpose(linear))
        Q_next = minkowski_shape(linear, box_to_ellipsoid_shape(d))
        return p_next, self._add_noise(Q_next), std

    def _radius(self, Q: Expr, K: Expr, metric: Expr | None = None) -> Expr:
        bound = lambda_max_upper_bound(Q, K, self._eigenvalue_bound, metric=metric)
        return ca.sqrt(bound + EPS_RADIUS)

    def _factor_reach(self, Q: Expr, K: Expr, F: Expr) -> Expr:
        """``sqrt(lambda_max(F S Q S^T F^T))``, bounded: ``max ||F S (x - p)||`` over E(p, Q)."""
        F_x, F_u = F[:, :self.n_x], F[:, self.n_x:]
        FS = F_x + ca.mtimes(F_u, K)
        spread = ca.norm_fro(F_x) + ca.norm_fro(F_u) * ca.norm_fro(K)
        bound = factor_lambda_max_bound(Q, FS, self._eigenvalue_bound, spread)
        return ca.sqrt(bound + EPS_RADIUS)

    def _remainder(self, Q: Expr, K: Expr, std: Expr) -> Expr:
        """Half-widths of the remainder box, shape (n_x, 1).

        Euclidean constants share one reach radius ``l``. With a metric, output ``j`` has
        its own ``l_j = sqrt(lambda_max(Q S^T M_j S))``, the reach in ``||.||_j``, and the
        prior's curvature (Euclidean) keeps the Euclidean ``l``.
        """
        if self._metric is None:
            return remainder_half_widths(self._radius(Q, K), std, self._curvature,
                                         self._std_lipschitz, self._beta)
        zero = ca.DM.zeros(1, 1)
        radii = ca.vertcat(*(zero if metric is None else self._radius(Q, K, metric)
                             for metric in self._metric))
        d = remainder_half_widths(radii, std, self._curvature, self._std_lipschitz,
                                  self._beta)
        if self._prior_curvature is not None:
            d = d + 0.5 * self._prior_curvature * self._radius(Q, K) ** 2
        return d

    def rollout(self, x0: Expr, k: Expr, K: Sequence[Expr],
                theta: Expr) -> tuple[list[Expr], list[Expr]]:
        """The tube ``R_1..R_T`` from the point ``x0``.

        Parameters
        ----------
        x0 : shape (n_x, 1)
        k : shape (n_u, T)
            Feed-forward inputs; ``u_0 = k[:, 0]``.
        K : sequence of T matrices, shape (n_u, n_x)
            Feedback gains; ``K[0]`` is unused because ``R_0`` is a point.
        theta : shape (n_parameters, 1)

        Returns
        -------
        centres : list of T expressions, shape (n_x, 1)
        shapes : list of T expressions, shape (n_x, n_x)
        """
        centres, shapes, _ = self.rollout_with_std(x0, k, K, theta)
        return centres, shapes

    def rollout_with_std(self, x0: Expr, k: Expr, K: Sequence[Expr], theta: Expr
                         ) -> tuple[list[Expr], list[Expr], list[Expr]]:
        """As :meth:`rollout`, plus the model's std at the linearisation points.

        Returns
        -------
        centres, shapes : as :meth:`rollout`
        std : list of T expressions, shape (n_x, 1)
            ``sigma(p_t, k_t)`` for t = 0..T-1 (``p_0 = x0``), the very expressions the
            tube uses (objectives built on them add no second evaluation of the model).
        """
        return self._rollout_loop(x0, k, K, theta,
                                  lambda p, Q, K_t, k_t: self._step(p, Q, K_t, k_t, theta))

    # numeric wrappers ------------------------------------------------------------------------
    def predict(self, x0: ArrayLike, k: ArrayLike, K: ArrayLike,
                theta: ArrayLike | None = None) -> tuple[NDArray[np.float64],
                                                         NDArray[np.float64]]:
        """Validated numeric tube.

        Parameters
        ----------
        x0 : array_like, shape (n_x,)
        k : array_like, shape (n_u, T)
        K : array_like, shape (T, n_u, n_x) or (n_u, n_x T)
        theta : array_like, shape (n_parameters,), optional
            Default: ``model.parameter_vector()``.

        Returns
        -------
        centres : ndarray, shape (n_x, T)
        shapes : ndarray, shape (T, n_x, n_x)
        """
        x0_, k_, K_ = self._rollout_arguments(x0, k, K)
        horizon = k_.shape[1]
        centres, shapes = self.rollout_function(horizon)(x0_, k_, K_, self._theta(theta))
        shapes_ = np.asarray(shapes).reshape(self.n_x, horizon, self.n_x).transpose(1, 0, 2)
        return np.asarray(centres), shapes_

    def _numeric_step(self, p: ArrayLike, Q: ArrayLike, K: ArrayLike, k: ArrayLike
                      ) -> tuple[NDArray[np.float64], ...]:
        """``p`` (n_x,), ``Q`` (n_x, n_x) symmetric PSD, ``K`` (n_u, n_x), ``k`` (n_u,),
        validated, for the numeric one-step methods."""
        return (as_vector(p, "p", self.n_x),
                check_symmetric_psd(as_matrix(Q, "Q", self.n_x, self.n_x), "Q"),
                as_matrix(K, "K", self.n_u, self.n_x), as_vector(k, "k", self.n_u))

    def _numeric_reach(self, S: NDArray[np.float64], K: NDArray[np.float64]
                       ) -> tuple[NDArray[np.float64], float]:
        Q, K_ = ca.DM(S), ca.DM(K)
        euclidean = float(self._radius(Q, K_))
        if self._metric is None:
            return np.full(self.n_x, euclidean), euclidean
        return np.array([0.0 if metric is None else float(self._radius(Q, K_, metric))
                         for metric in self._metric]), euclidean

    def _remainder_constants(self) -> dict[str, NDArray[np.float64]]:
        return dict(self._term_constants)

    def __repr__(self) -> str:
        return (f"EllipsoidalPredictor(n_x={self.n_x}, n_u={self.n_u}, beta={self.beta}, "
                f"eigenvalue_bound={self.eigenvalue_bound!r})")
