"""The Gaussian-process model of the residual ``g(x, u) = f(x, u) - h(x, u)``.

One independent exact GP per output on ``z = (x, u)`` (optionally mapped by a fixed matrix
``P``), hyperparameters from GPyTorch's exact marginal likelihood or fixed by the user, and
an export to one fused CasADi function whose data all live in the parameter vector
``theta`` (layout in :mod:`safempc.models.gp_export`), so that new data never change the NLP graph.
"""

from __future__ import annotations

import dataclasses
from typing import Optional

import casadi as ca
import numpy as np
from numpy.typing import ArrayLike, NDArray

from ._validation import as_array, as_matrix, check_nonnegative, check_positive
from .exceptions import DimensionError, NotFittedError, ParameterError
from .gp_export import (VARIANCE_FLOOR, ThetaLayout, build_functions, lipschitz_maxima,
                        pack_theta)
from .gp_factors import PosteriorFactors
from .gp_guaranteed import GuaranteedBounds
from .gp_metric import (LIPSCHITZ_METRICS, check_metric_name, gram, metric_factors,
                              std_lipschitz_bound)
from .kernels import (KERNELS, GPHyperparameters, kernel_diagonal, kernel_matrix,
                      learn_hyperparameters)
from .residual import LipschitzConstants
from .selection import greedy_max_variance
from .gp_data import LENGTHSCALE_FLOOR, data_spacing, residual_data

__all__ = ["GPResidualModel", "GPHyperparameters", "residual_data", "LIPSCHITZ_METRICS",
           "LENGTHSCALE_FLOOR", "data_spacing"]

MIN_POINTS = 2
"""Fewest training points ``fit`` accepts (the target standardisation needs two)."""

class GPResidualModel(PosteriorFactors, GuaranteedBounds):
    """Independent exact GPs of the residual ``g(z)``, ``z = (x, u)``, one per output.

    Satisfies :class:`safempc.models.residual.ResidualModel`. ``__init__`` stores settings only;
    they are checked by :meth:`fit`.

    Parameters
    ----------
    kernel : {"matern52", "rbf"}, default "matern52"
        Stationary kernel with one lengthscale per (mapped) input.
    linear : bool, default True
        Add a linear kernel ``v z^T z'`` (the method's experiments use linear + Matern).
    max_points : int, default 150
        Training-set size kept (greedy maximum variance beyond it, see
        :mod:`safempc.models.selection`) and number of slots in ``theta``.
    noise_lower_bound : float, default 1e-6
        Smallest noise variance on the standardised target scale: a GPyTorch constraint
        when fitting, and a requirement on fixed hyperparameters.
    hyperparameters : GPHyperparameters, optional
        Fixed hyperparameters (no marginal-likelihood fit). Their target scaling, if given,
        fixes the standardisation too.
    input_map : array_like, shape (d, n_inputs), optional
        Fixed matrix ``P``: the kernels see ``P z`` (e.g. to drop the cart position). The
        exported function still takes the full ``z``. Default: identity.
    optimizer : {"adam", "lbfgs"}, default "adam"
    n_iterations : int, default 100
        Optimiser iterations (a fixed number: fitting is deterministic).
    learning_rate : float, default 0.05
    reselection : {"incremental", "full"}, default "incremental"
        How :meth:`add` of ONE point at capacity reselects: "full" runs the greedy sweep
        on all ``max_points + 1`` candidates and refactorises (the reference);
        "incremental" computes the same choice in the same order from the stored Cholesky
        factors (:mod:`safempc.models.reselection`) and runs the full path itself when a
        decision is a near-tie. Batches and ``refit`` always take the full path.
    lengthscale_floor : float, default 0.0
        When fitting, every lengthscale is constrained (a GPyTorch ``GreaterThan``) to at
        least this multiple of the fit data's spacing along its input
        (:func:`data_spacing` of the mapped inputs); 0: unconstrained (a plain
        marginal-likelihood fit). The marginal likelihood of an output that is mostly
        noise can have an optimum with lengthscales far below the spacing (the mean then
        interpolates the noise). :data:`LENGTHSCALE_FLOOR` is the value chosen by
        held-out log likelihood for the learning setups (the default of
        :class:`safempc.SetupRecipe` and the experiments); it is a strong smoothness
        prior, so a model fitted on its own keeps the plain fit unless asked. Unused with
        fixed ``hyperparameters``.

    Attributes
    ----------
    Z_ : ndarray, shape (m, n_inputs)
        The kept training inputs (unmapped), ``m <= max_points``.
    Y_ : ndarray, shape (m, n_outputs)
        The kept targets (original scale).
    hyperparameters_ : GPHyperparameters
        The hyperparameters in use, with the target scaling filled in.
    """

    def __init__(self, kernel: str = "matern52", linear: bool = True, max_points: int = 150,
                 noise_lower_bound: float = 1e-6,
                 hyperparameters: Optional[GPHyperparameters] = None,
                 input_map: Optional[ArrayLike] = None, optimizer: str = "adam",
                 n_iterations: int = 100, learning_rate: float = 0.05,
                 reselection: str = "incremental",
                 lengthscale_floor: float = 0.0):
        self.kernel = kernel
        self.linear = linear
        self.max_points = max_points
        self.noise_lower_bound = noise_lower_bound
        self.hyperparameters = hyperparameters
        self.input_map = input_map
        self.optimizer = optimizer
        self.n_iterations = n_iterations
        self.learning_rate = learning_rate
        self.reselection = reselection
        self.lengthscale_floor = lengthscale_floor
        self._functions: Optional[tuple[tuple, ca.Function, ca.Function]] = None

    def fit(self, Z: ArrayLike, Y: ArrayLike) -> "GPResidualModel":
        """Fit the GPs (hyperparameters unless fixed, standardisation, posterior).

        Parameters
        ----------
        Z : array_like, shape (N, n_inputs)
            Inputs ``(x, u)``, ``N >= 2``.
        Y : array_like, shape (N, n_outputs) or (N,)
            Targets ``x_next - h(x, u)``.

        Returns
        -------
        self
        """
        self._check_settings()
        Z_, Y_ = self._check_data(Z, Y)
        if Z_.shape[0] < MIN_POINTS:
            raise DimensionError(f"Z must hold at least {MIN_POINTS} points, got {Z_.shape[0]}")
        self._map = self._check_map(Z_.shape[1])
        mapped = Z_ @ self._map.T
        self.hyperparameters_ = self._resolve_hyperparameters(mapped, Y_)
        if Z_.shape[0] > self.max_points:
            keep = greedy_max_variance(mapped, self.hyperparameters_, self.kernel,
                                       self.max_points)
            Z_, Y_ = Z_[keep], Y_[keep]
        self.Z_, self.Y_ = Z_, Y_
        self._factorise()
        return self

    def add(self, z: ArrayLike, y: ArrayLike, refit: bool = False) -> "GPResidualModel":
        """Add one point or a batch; keep at most ``max_points`` (greedy maximum variance).

        Hyperparameters and standardisation stay fixed unless ``refit`` is true, which
        refits both on the kept points plus the new ones (as :meth:`fit`). Below
        ``max_points`` the factors are extended by rank-one updates (``O(m^2)`` per point
        and output); otherwise the subset is reselected from the kept and new points
        (dropped points are forgotten) and refactorised. For one point at capacity with
        ``reselection="incremental"`` the same subset, in the same order, comes from the
        stored factors (:mod:`safempc.models.reselection`): ``O(m^2)`` per output when the
        new point is dropped, a sweep over the steps from the first changed one otherwise.

        Parameters
        ----------
        z : array_like, shape (n_inputs,) or (B, n_inputs)
        y : array_like, shape (n_outputs,) or (B, n_outputs)

        Returns
        -------
        self
        """
        self._require_fitted()
        z_new = as_array(np.atleast_2d(np.asarray(z, dtype=float)), "z",
                         shape=(None, self.n_inputs))
        y_new = as_array(np.atleast_2d(np.asarray(y, dtype=float)), "y",
                         shape=(z_new.shape[0], self.n_outputs))
        Z_all, Y_all = np.vstack([self.Z_, z_new]), np.vstack([self.Y_, y_new])
        if refit:
            return self.fit(Z_all, Y_all)
        if Z_all.shape[0] <= self.max_points:
            for row in range(z_new.shape[0]):
                self._extend(z_new[row], y_new[row])
        elif not (self.reselection == "incremental" and z_new.shape[0] == 1
                  and self._reselect(z_new[0], y_new[0])):
            keep = greedy_max_variance(Z_all @ self._map.T, self.hyperparameters_,
                                       self.kernel, self.max_points)
            self.Z_, self.Y_ = Z_all[keep], Y_all[keep]
            self._factorise()
        return self

    def predict(self, Z: ArrayLike) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Posterior mean and (clamped, latent) variance on the original target scale.

        Parameters
        ----------
        Z : array_like, shape (N, n_inputs)

        Returns
        -------
        mean, variance : ndarray, shape (N, n_outputs) each
            The same numbers as :meth:`casadi_mean_variance`.
        """
        self._require_fitted()
        query = as_array(Z, "Z", shape=(None, self.n_inputs)) @ self._map.T
        mapped = self.Z_ @ self._map.T
        hyp = self.hyperparameters_
        means, variances = [], []
        for j in range(self.n_outputs):
            ls, sf2, slin, _ = hyp.output(j)
            cross = kernel_matrix(self.kernel, query, mapped, ls, sf2, slin)
            variance = (kernel_diagonal(self.kernel, query, sf2, slin)
                        - np.sum((cross @ self._linv[j].T) ** 2, axis=1))
            clamped = 0.5 * (variance + np.sqrt(variance**2 + VARIANCE_FLOOR**2))
            scale = hyp.target_scale[j]
            means.append(hyp.target_mean[j] + scale * (cross @ self._alpha[j]))
            variances.append(scale**2 * clamped)
        return np.column_stack(means), np.column_stack(variances)

    def information_gain(self, Z: Optional[ArrayLike] = None) -> float:
        """``0.5 * sum_j log det(I + K_j / noise_j)`` (2.31), with the model's
        hyperparameters.

        Parameters
        ----------
        Z : array_like, shape (N, n_inputs), optional
            The inputs to measure, e.g. every point collected so far, also those that the
            selection dropped beyond ``max_points``. Default: the kept training set.
        """
        self._require_fitted()
        if Z is None:
            m = self.Z_.shape[0]
            return float(sum(-np.sum(np.log(np.diag(linv))) - 0.5 * m * np.log(noise)
                             for linv, noise in zip(self._linv,
                                                    self.hyperparameters_.noise_variance)))
        inputs = as_array(Z, "Z", shape=(None, self.n_inputs)) @ self._map.T
        total = 0.0
        for j in range(self.n_outputs):
            lengthscales, signal, linear, noise = self.hyperparameters_.output(j)
            K = kernel_matrix(self.kernel, inputs, inputs, lengthscales, signal, linear)
            total += 0.5 * np.linalg.slogdet(np.eye(inputs.shape[0]) + K / noise)[1]
        return float(total)

    @property
    def n_inputs(self) -> int:
        """Width of ``z``."""
        self._require_fitted()
        return int(self.Z_.shape[1])

    @property
    def n_outputs(self) -> int:
        """Number of outputs."""
        self._require_fitted()
        return int(self.Y_.shape[1])

    @property
    def n_parameters(self) -> int:
        """Length of ``theta``."""
        return self.theta_layout.size

    @property
    def theta_layout(self) -> ThetaLayout:
        """Where each quantity sits in ``theta`` (see :mod:`safempc.models.gp_export`)."""
        self._require_fitted()
        return ThetaLayout(self._map.shape[0], self.max_points, self.n_outputs)

    def parameter_vector(self) -> NDArray[np.float64]:
        """The current ``theta``, shape (n_parameters,) (a copy)."""
        self._require_fitted()
        return self._theta.copy()

    def casadi_function(self) -> ca.Function:
        """``(z (n_inputs,1), theta (n_parameters,1)) -> (mean, std, mean_jacobian)``.

        Shapes (n_outputs,1), (n_outputs,1), (n_outputs,n_inputs). The same object on every
        call while the structure (widths, kernel, linear, max_points, input map) is
        unchanged. ``std = target_scale * sqrt(clamped + STD_EPS)``, an upper bound of the
        exact posterior std (module :mod:`safempc.models.gp_export`).
        """
        return self._export()[1]

    def casadi_mean_variance(self) -> ca.Function:
        """``(z, theta) -> (mean (n_outputs,1), variance (n_outputs,1))``, for checks."""
        return self._export()[2]

    def kernel_metric(self) -> NDArray[np.float64]:
        """The kernel's own metric ``M_j`` per output, in which the std is 1-Lipschitz.

        ``M_j = c_j^2 P^T diag(kappa s_j^2 / l_j^2 + v_j) P`` with the target scale ``c_j``,
        signal and linear variances ``s_j^2``, ``v_j``, lengthscales ``l_j``, input map ``P``
        and ``kappa = 1`` (RBF) or ``5/3`` (Matern-5/2). Long lengthscales make a direction
        cheap: the feedback gain's amplification of the input then hardly widens the tube.

        Returns
        -------
        ndarray, shape (n_outputs, n_inputs, n_inputs)
        """
        return gram(self._metric_factors())

    def _metric_factors(self) -> NDArray[np.float64]:
        """The kernel metric's factors ``R_j`` (``M_j = R_j^T R_j``)."""
        self._require_fitted()
        return metric_factors(self.hyperparameters_, self.kernel, self._map)

    def std_lipschitz_bound(self, metric: str = "euclidean") -> NDArray[np.float64]:
        """A guaranteed Lipschitz constant of the posterior std, per output, for ANY data.

        The posterior std is ``sigma(z) = ||A^(1/2) phi(z)||`` with ``0 <= A <= I`` in the
        kernel's feature space, so ``|sigma(z) - sigma(z')| <= d_k(z, z')``, the kernel
        metric ``d_k^2 = k(z,z) + k(z',z') - 2 k(z,z')``. For ``s^2 rho(delta) + v z^T z'``,
        Bochner's theorem gives ``1 - rho(delta) <= delta^T Lambda delta / 2`` with
        ``Lambda = -Hess rho(0)`` (``diag(1/l^2)`` for RBF, ``5/3 diag(1/l^2)`` for
        Matern-5/2), hence ``d_k(z, z') <= ||z - z'||_M`` in the metric of
        :meth:`kernel_metric` (target units), and in the Euclidean norm
        ``d_k <= sqrt(s^2 lambda_max(Lambda) + v) ||P|| ||z - z'||``. The exported std
        (smooth clamp plus eps) is no steeper. Unlike :meth:`estimate_lipschitz` this is a
        bound, independent of the data and of any region, and it is loose where the data
        make the std flat.

        Parameters
        ----------
        metric : {"euclidean", "kernel"}, default "euclidean"
            The norm of ``z - z'``. In the kernel metric the bound is 1 for every output.

        Returns
        -------
        ndarray, shape (n_outputs,)
        """
        self._require_fitted()
        return std_lipschitz_bound(self.hyperparameters_, self.kernel, self._map, metric)

    def estimate_lipschitz(self, lower: ArrayLike, upper: ArrayLike, n_samples: int = 1000,
                           safety_factor: float = 1.5,
                           rng: Optional[np.random.Generator] = None,
                           metric: str = "euclidean") -> LipschitzConstants:
        """Sampled ESTIMATE of the Lipschitz constants of the std and of the mean's gradient.

        An estimate, not a bound: for guaranteed constants see :meth:`guaranteed_constants`.

        The mean's constant is not a bound: the maximum over ``n_samples`` uniform samples
        of the box (plus the kept training inputs inside it) of the spectral norm of the
        Hessian of ``mean_j`` (from the exported function, relative to the metric),
        multiplied by ``safety_factor``. The true constant can be larger; choosing the
        factor, and whether the estimate is good enough for the guarantee, is the user's
        decision. The std's constant is the same sampled maximum of ``||d std_j / dz||``
        (dual norm) times the factor, but never more than the guaranteed
        :meth:`std_lipschitz_bound`, which caps it.

        Parameters
        ----------
        lower, upper : array_like, shape (n_inputs,)
            The box of ``z`` to sample.
        n_samples : int, default 1000
        safety_factor : float, default 1.5
            Must be >= 1.
        rng : numpy.random.Generator, optional
            Default ``np.random.default_rng(0)``.
        metric : {"euclidean", "kernel"}, default "euclidean"
            The norm the constants hold in: Euclidean, or per output the metric of
            :meth:`kernel_metric` (stored in the result), much tighter when the
            lengthscales differ.

        Returns
        -------
        LipschitzConstants
        """
        self._require_fitted()
        check_metric_name(metric)
        lo = as_array(lower, "lower", shape=(self.n_inputs,))
        hi = as_array(upper, "upper", shape=(self.n_inputs,))
        if np.any(hi < lo):
            raise ParameterError("upper must be >= lower elementwise")
        if check_positive(safety_factor, "safety_factor") < 1.0:
            raise ParameterError(f"safety_factor must be >= 1, got {safety_factor}")
        if int(n_samples) < 1:
            raise ParameterError(f"n_samples must be >= 1, got {n_samples}")
        rng = np.random.default_rng(0) if rng is None else rng
        inside = np.all((self.Z_ >= lo) & (self.Z_ <= hi), axis=1)
        points = np.vstack([lo + (hi - lo) * rng.random((int(n_samples), self.n_inputs)),
                            self.Z_[inside]])
        factors = self._metric_factors() if metric == "kernel" else None
        std_gradient, mean_hessian = lipschitz_maxima(self.casadi_function(), self._theta,
                                                      points, factors)
        std = np.minimum(std_gradient * safety_factor, self.std_lipschitz_bound(metric))
        return LipschitzConstants(std, mean_hessian * safety_factor,
                                  None if factors is None else gram(factors))

    def _check_settings(self) -> None:
        if self.kernel not in KERNELS:
            raise ParameterError(f"kernel must be one of {KERNELS}, got {self.kernel!r}")
        if self.reselection not in ("incremental", "full"):
            raise ParameterError(f"reselection must be 'incremental' or 'full', got "
                                 f"{self.reselection!r}")
        if self.optimizer not in ("adam", "lbfgs"):
            raise ParameterError(f"optimizer must be 'adam' or 'lbfgs', got {self.optimizer!r}")
        for name in ("max_points", "n_iterations"):
            value = getattr(self, name)
            if not isinstance(value, (int, np.integer)) or value < 1:
                raise ParameterError(f"{name} must be a positive integer, got {value!r}")
        check_positive(self.noise_lower_bound, "noise_lower_bound")
        check_positive(self.learning_rate, "learning_rate")
        check_nonnegative(self.lengthscale_floor, "lengthscale_floor")
        if self.hyperparameters is not None and not isinstance(self.hyperparameters,
                                                               GPHyperparameters):
            raise ParameterError("hyperparameters must be a GPHyperparameters or None")

    @staticmethod
    def _check_data(Z: ArrayLike, Y: ArrayLike) -> tuple[NDArray[np.float64],
                                                         NDArray[np.float64]]:
        Z_ = as_array(Z, "Z", ndim=2)
        Y_ = as_array(Y, "Y")
        Y_ = as_array(Y_[:, None] if Y_.ndim == 1 else Y_, "Y", shape=(Z_.shape[0], None))
        if Z_.shape[1] < 1 or Y_.shape[1] < 1:
            raise DimensionError(f"Z and Y need at least one column, got {Z_.shape}, {Y_.shape}")
        return Z_.copy(), Y_.copy()

    def _check_map(self, n_inputs: int) -> NDArray[np.float64]:
        if self.input_map is None:
            return np.eye(n_inputs)
        return as_matrix(self.input_map, "input_map", None, n_inputs).copy()

    def _resolve_hyperparameters(self, mapped: NDArray[np.float64],
                                 Y: NDArray[np.float64]) -> GPHyperparameters:
        fixed = self.hyperparameters
        if fixed is not None:
            fixed.check(Y.shape[1], mapped.shape[1], self.linear, self.noise_lower_bound)
        mean = Y.mean(axis=0) if fixed is None or fixed.target_mean is None \
            else fixed.target_mean
        spread = Y.std(axis=0)
        scale = np.where(spread > 1e-12, spread, 1.0) \
            if fixed is None or fixed.target_scale is None else fixed.target_scale
        if fixed is not None:
            return dataclasses.replace(fixed, target_mean=mean, target_scale=scale)
        standardised = (Y - mean) / scale
        lower = None
        if self.lengthscale_floor > 0:
            spacing = data_spacing(mapped)
            # an input that does not vary in the data gets no bound (its lengthscale is free)
            lower = np.where(spacing > 0, self.lengthscale_floor * spacing, 1e-12)
        values = [learn_hyperparameters(mapped, standardised[:, j], self.kernel, self.linear,
                                        self.noise_lower_bound, self.optimizer,
                                        self.n_iterations, self.learning_rate, lower)
                  for j in range(Y.shape[1])]
        return GPHyperparameters(np.array([v[0] for v in values]), [v[1] for v in values],
                                 [v[3] for v in values], [v[2] for v in values], mean, scale)

    def _standardised(self, Y: NDArray[np.float64]) -> NDArray[np.float64]:
        hyp = self.hyperparameters_
        return (Y - hyp.target_mean) / hyp.target_scale

    def _pack(self) -> None:
        self._theta = pack_theta(self.theta_layout, self.Z_ @ self._map.T, self._alpha,
                                 self._linv, self.hyperparameters_)

    def _export(self) -> tuple[tuple, ca.Function, ca.Function]:
        self._require_fitted()
        key = (self.kernel, bool(self.linear), self.theta_layout, self.n_inputs,
               self._map.tobytes())
        if self._functions is None or self._functions[0] != key:
            gp, mean_variance = build_functions(self.theta_layout, self.kernel,
                                                bool(self.linear), self._map)
            self._functions = (key, gp, mean_variance)
        return self._functions

    def _require_fitted(self) -> None:
        if not hasattr(self, "hyperparameters_"):
            raise NotFittedError("GPResidualModel is not fitted: call fit(Z, Y) first")
