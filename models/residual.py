"""The interface of a learned residual model ``g(x, u)`` as the predictor sees it.

The ellipsoidal predictor accepts any object with this interface, not only the GP, so
tests can plug in a model whose error bound is known exactly.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Protocol, runtime_checkable

import casadi as ca
import numpy as np
from numpy.typing import ArrayLike, NDArray

from ._validation import as_array, as_vector, check_positive, check_symmetric_psd
from .exceptions import DimensionError, ParameterError

__all__ = ["ResidualModel", "LipschitzConstants", "IntervalCoverage", "interval_coverage"]


@runtime_checkable
class ResidualModel(Protocol):
    """A statistical model of the residual ``g(z)``, ``z = (x, u)``, with calibrated bounds.

    The promise the safety tube relies on: ``|g_j(z) - mean_j(z)| <= beta * std_j(z)`` for
    every output ``j`` and every ``z`` in the operating region.
    """

    @property
    def n_inputs(self) -> int:
        """Width of ``z = (x, u)``: n_x + n_u."""

    @property
    def n_outputs(self) -> int:
        """Number of outputs: n_x."""

    @property
    def n_parameters(self) -> int:
        """Length of the numeric parameter vector ``theta``."""

    def casadi_function(self) -> ca.Function:
        """A CasADi function ``(z, theta) -> (mean, std, mean_jacobian)``.

        Inputs: ``z`` shape (n_inputs, 1), ``theta`` shape (n_parameters, 1). Outputs: the
        mean, shape (n_outputs, 1); the standard deviation, shape (n_outputs, 1), smooth and
        strictly positive; the mean's Jacobian d mean / d z, shape (n_outputs, n_inputs).
        The graph must not change when the data change: all data enter through ``theta``.
        The same function object is returned on every call.
        """

    def parameter_vector(self) -> NDArray[np.float64]:
        """The current numeric value of ``theta``, shape (n_parameters,)."""


@dataclass(frozen=True)
class LipschitzConstants:
    """Lipschitz constants of a residual model, per output, over its operating region.

    The constants hold in a (semi)norm ``||delta||_j``: the Euclidean norm by default, or
    ``||delta||_j = sqrt(delta^T M_j delta)`` for given PSD metric matrices ``M_j``. A
    metric adapted to the model (for a GP, its lengthscales) makes the tube far tighter
    where the model is flat in some directions, e.g. along an input it barely depends on.

    Parameters
    ----------
    std : array_like, shape (n_outputs,)
        ``|std_j(z) - std_j(z')| <= std[j] * ||z - z'||_j``.
    mean_gradient : array_like, shape (n_outputs,)
        Bounds the curvature of the mean: ``|delta^T Hess mean_j(z) delta| <= mean_gradient[j]
        * ||delta||_j^2`` for all ``z`` and ``delta`` (for the Euclidean norm, the Lipschitz
        constant of the gradient), so the first-order Taylor remainder of ``mean_j`` over
        ``delta`` is at most ``mean_gradient[j] / 2 * ||delta||_j^2``.
    metric : array_like, shape (n_outputs, n_inputs, n_inputs), optional
        Symmetric positive semi-definite ``M_j``; ``None`` (the default) is the Euclidean
        norm. Along a direction in the null space of ``M_j`` the std must be constant and
        the mean affine. A metric that passes the PSD check with a tiny negative
        eigenvalue (rounding) is replaced by its PSD part ``V max(w, 0) V^T``, which is
        larger, so the constants still hold in it and every eigenvalue bound stays valid.

    Raises
    ------
    DimensionError
        Shapes disagree.
    ParameterError
        A negative constant; a non-symmetric, indefinite or non-finite metric.
    """

    std: NDArray[np.float64]
    mean_gradient: NDArray[np.float64]
    metric: Optional[NDArray[np.float64]] = None

    def __post_init__(self) -> None:
        std = as_vector(self.std, "std")
        grad = as_vector(self.mean_gradient, "mean_gradient", std.shape[0])
        for name, values in (("std", std), ("mean_gradient", grad)):
            if np.any(values < 0):
                raise ParameterError(f"Lipschitz constants {name} must be non-negative")
        metric = None
        if self.metric is not None:
            metric = as_array(self.metric, "metric", shape=(std.shape[0], None, None))
            if metric.shape[1] != metric.shape[2]:
                raise DimensionError(f"metric must have shape (n_outputs, n, n), got "
                                     f"{metric.shape}")
            metric = np.array([check_symmetric_psd(m, f"metric[{j}]")
                               for j, m in enumerate(metric)]).reshape(metric.shape)
            metric.setflags(write=False)
        std.setflags(write=False)
        grad.setflags(write=False)
        object.__setattr__(self, "std", std)
        object.__setattr__(self, "mean_gradient", grad)
        object.__setattr__(self, "metric", metric)

    @property
    def n_outputs(self) -> int:
        """Number of outputs."""
        return int(self.std.shape[0])

    @property
    def is_euclidean(self) -> bool:
        """Whether the constants hold in the Euclidean norm (no metric given)."""
        return self.metric is None

    def metric_matrices(self, n_inputs: int) -> NDArray[np.float64]:
        """The metric matrices, shape (n_outputs, n_inputs, n_inputs) (identities if none).

        Raises
        ------
        DimensionError
            The metric is for a different ``n_inputs``.
        """
        if self.metric is None:
            return np.repeat(np.eye(n_inputs)[None], self.n_outputs, axis=0)
        if self.metric.shape[1] != n_inputs:
            raise DimensionError(f"lipschitz.metric is for {self.metric.shape[1]} inputs, "
                                 f"the model has {n_inputs}")
        return np.array(self.metric)

    @classmethod
    def zeros(cls, n_outputs: int) -> "LipschitzConstants":
        """All-zero constants: a model with constant std and affine mean."""
        return cls(np.zeros(n_outputs), np.zeros(n_outputs))

    def scaled(self, factor: float) -> "LipschitzConstants":
        """Both constants multiplied by a safety factor >= 1 (the metric is kept).

        Raises
        ------
        ParameterError
            ``factor`` is below 1 or not finite: smaller constants than the given ones
            would shrink the tube below what they bound.
        """
        factor = check_positive(factor, "factor")
        if not 1.0 <= factor < np.inf:
            raise ParameterError(f"factor must be a finite safety factor >= 1, got {factor}")
        return LipschitzConstants(self.std * factor, self.mean_gradient * factor, self.metric)


@dataclass(frozen=True)
class IntervalCoverage:
    """How often the promise ``|g_j - mean_j| <= beta std_j`` held on given transitions.

    Parameters
    ----------
    share : ndarray, shape (n_outputs,)
        Fraction of the points with ``|g_j - mean_j| <= beta std_j``, per output.
    worst_ratio : ndarray, shape (n_outputs,)
        ``max_i |g_j(z_i) - mean_j(z_i)| / std_j(z_i)`` (the promise held on every point
        iff it is ``<= beta``).
    beta : float
    n_points : int
    """

    share: NDArray[np.float64]
    worst_ratio: NDArray[np.float64]
    beta: float
    n_points: int

    @property
    def held(self) -> bool:
        """Whether the promise held on every point and output."""
        return bool(np.all(self.worst_ratio <= self.beta))


def interval_coverage(mean: ArrayLike, std: ArrayLike, residuals: ArrayLike,
                      beta: float) -> IntervalCoverage:
    """Coverage of the ``beta``-``std`` intervals around ``mean`` on observed ``residuals``.

    Parameters
    ----------
    mean, std : array_like, shape (N, n_outputs)
        The model's prediction at the points; ``std`` positive.
    residuals : array_like, shape (N, n_outputs)
        The observed ``g(z_i)`` (e.g. ``x_next - h(x, u)``), ``N >= 1``.
    beta : float
        Positive.

    Returns
    -------
    IntervalCoverage
    """
    beta = check_positive(beta, "beta")
    mu = as_array(mean, "mean", ndim=2)
    if mu.shape[0] < 1:
        raise DimensionError("residuals must hold at least one point")
    sd = as_array(std, "std", shape=mu.shape)
    g = as_array(residuals, "residuals", shape=mu.shape)
    if np.any(sd <= 0):
        raise ParameterError("std must be positive")
    ratio = np.abs(g - mu) / sd
    return IntervalCoverage(np.mean(ratio <= beta, axis=0), ratio.max(axis=0), beta,
                            int(mu.shape[0]))
