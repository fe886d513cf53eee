"""The GP posterior's numeric factors and their export to one fused CasADi function.

The graph depends only on the structure (kernel, linear part, input map, widths and the
maximum number of training points ``m``); everything that changes with the data is a
number in the parameter vector ``theta``. Layout (``d`` = width of the mapped inputs,
``n`` = number of outputs, all matrices column-major as CasADi stores them)::

    theta = [ inputs (d*m) | block_0 | ... | block_{n-1} ]
    block_j = [ alpha_j (m) | L_j^{-1} lower triangle (m(m+1)/2) | lengthscales_j (d)
                | signal_variance_j | linear_variance_j | target_mean_j | target_scale_j ]

``inputs`` are the mapped training inputs ``P z_i`` (column i is point i);
``alpha_j = (K_j + s_n^2 I)^{-1} (y_j - c_j) / s_j`` and ``L_j`` the Cholesky factor of
``K_j + s_n^2 I``, both on the standardised scale. Slots beyond the current number of points
are padding: zero inputs, ``alpha = 0`` and zero rows and columns of ``L^{-1}``, so they
contribute exactly nothing to the mean, the variance or the Jacobian.

Per output ``j`` (standardised quantities carry a tilde)::

    mean_j = c_j + s_j * k^T alpha_j
    var~_j = k(z, z) - || L_j^{-1} k ||^2,   var~c = (var~ + sqrt(var~^2 + FLOOR^2)) / 2
    variance_j = s_j^2 var~c,                std_j = s_j sqrt(var~c + STD_EPS)

``var~c`` is a smooth upper bound of ``max(var~, 0)`` (at least ``FLOOR / 2``), so ``std`` is
an upper bound of the exact posterior std (up to the rounding error of ``var~`` itself),
smooth and strictly positive. ``L_j^{-1}`` is stored column by column (CasADi's order for
``Sparsity.lower(m)``).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from typing import Optional

import casadi as ca
import numpy as np
from numpy.typing import NDArray
from scipy.linalg import cho_solve, lapack

from .exceptions import ParameterError
from .kernels import GPHyperparameters, casadi_kernel_terms

__all__ = ["VARIANCE_FLOOR", "STD_EPS", "ThetaLayout", "posterior_factors", "cholesky_of",
           "cholesky_factors", "extend_factors",
           "pack_theta", "build_functions",
           "lipschitz_maxima"]

#: Floor of the smooth clamp of the standardised variance (a value of 0 maps to FLOOR / 2).
VARIANCE_FLOOR = 1e-10
#: Added to the clamped standardised variance inside the std's square root.
STD_EPS = 1e-12

_SCALARS = ("signal_variance", "linear_variance", "target_mean", "target_scale")


@dataclass(frozen=True)
class ThetaLayout:
    """Positions of the parts of ``theta`` (see the module docstring).

    Parameters
    ----------
    n_features : int
        Width ``d`` of the mapped inputs.
    max_points : int
        Number ``m`` of training-point slots.
    n_outputs : int
    """

    n_features: int
    max_points: int
    n_outputs: int

    @property
    def tri_size(self) -> int:
        """Number of stored entries of each lower-triangular ``L^{-1}``."""
        return self.max_points * (self.max_points + 1) // 2

    @property
    def block_size(self) -> int:
        """Length of one output block."""
        return self.max_points + self.tri_size + self.n_features + len(_SCALARS)

    @property
    def size(self) -> int:
        """Total length ``n_parameters`` of ``theta``."""
        return self.n_features * self.max_points + self.n_outputs * self.block_size

    def inputs(self) -> slice:
        """Slice of the training inputs."""
        return slice(0, self.n_features * self.max_points)

    def block(self, j: int) -> dict[str, slice]:
        """Slices of output ``j``'s block: alpha, linv, lengthscales and the scalars."""
        start = self.n_features * self.max_points + j * self.block_size
        sizes = [("alpha", self.max_points), ("linv", self.tri_size),
                 ("lengthscales", self.n_features)] + [(name, 1) for name in _SCALARS]
        slices = {}
        for name, size in sizes:
            slices[name] = slice(start, start + size)
            start += size
        return slices


def posterior_factors(covariance: NDArray[np.float64], targets: NDArray[np.float64],
                      name: str) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """``L^{-1}`` and ``alpha = (K + s_n^2 I)^{-1} y`` from ``K + s_n^2 I``.

    Parameters
    ----------
    covariance : ndarray, shape (m, m)
        ``K + s_n^2 I``.
    targets : ndarray, shape (m,)
        Standardised targets.
    name : str
        Used in the error message.

    Returns
    -------
    linv : ndarray, shape (m, m)
        Lower triangular.
    alpha : ndarray, shape (m,)
    """
    L = cholesky_of(covariance, name)
    return cholesky_factors(L, targets, name)


def cholesky_of(covariance: NDArray[np.float64], name: str) -> NDArray[np.float64]:
    """Lower Cholesky factor of ``K + s_n^2 I``, shape (m, m); ParameterError naming ``name``
    if it is not numerically positive definite."""
    try:
        return np.linalg.cholesky(covariance)
    except np.linalg.LinAlgError:
        raise ParameterError(f"K + noise I of {name} is not numerically positive definite: "
                             f"increase noise_variance") from None


def cholesky_factors(L: NDArray[np.float64], targets: NDArray[np.float64], name: str
                     ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """``L^{-1}`` (lower triangular, shape (m, m)) and ``alpha = (L L^T)^{-1} y``, shape (m,),
    from the lower Cholesky factor ``L`` and the standardised targets ``y``."""
    linv, info = lapack.dtrtri(L, lower=1)
    if info != 0:
        raise ParameterError(f"the Cholesky factor of {name} is singular")
    return np.tril(linv), cho_solve((L, True), targets)


def extend_factors(linv: NDArray[np.float64], cross: NDArray[np.float64], prior: float,
                   noise: float, targets: NDArray[np.float64]
                   ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Rank-one extension of ``L^{-1}`` by one point, and the new weights.

    With ``l = L^{-1} k_new`` and ``d = sqrt(k(z,z) + s_n^2 - l^T l)`` the new inverse factor
    is ``[[L^{-1}, 0], [-l^T L^{-1} / d, 1 / d]]``.

    Parameters
    ----------
    linv : ndarray, shape (m, m)
    cross : ndarray, shape (m,)
        Kernel between the kept inputs and the new one.
    prior : float
        ``k(z_new, z_new)``.
    noise : float
    targets : ndarray, shape (m + 1,)
        Standardised targets including the new one.

    Returns
    -------
    linv : ndarray, shape (m + 1, m + 1)
    alpha : ndarray, shape (m + 1,)
    """
    m = cross.shape[0]
    projected = linv @ cross
    diag = np.sqrt(max(prior + noise - projected @ projected, noise))  # >= noise exactly
    extended = np.zeros((m + 1, m + 1))
    extended[:m, :m] = linv
    extended[m, :m] = -(projected @ linv) / diag
    extended[m, m] = 1.0 / diag
    return extended, extended.T @ (extended @ targets)


@lru_cache(maxsize=8)
def _lower_by_columns(m: int) -> NDArray[np.intp]:
    """Flat (row-major) indices of the lower triangle of an (m, m) matrix, column by column."""
    rows, cols = np.triu_indices(m)  # of the transpose
    indices = cols * m + rows
    indices.setflags(write=False)
    return indices


def pack_theta(layout: ThetaLayout, inputs: NDArray[np.float64],
               alphas: list[NDArray[np.float64]], linvs: list[NDArray[np.float64]],
               hyperparameters: GPHyperparameters) -> NDArray[np.float64]:
    """Assemble ``theta`` from the active (unpadded) quantities.

    Parameters
    ----------
    layout : ThetaLayout
    inputs : ndarray, shape (n_active, d)
        Mapped training inputs, ``n_active <= max_points``.
    alphas : list of ndarray, shape (n_active,)
        One weight vector per output.
    linvs : list of ndarray, shape (n_active, n_active)
        One lower-triangular ``L^{-1}`` per output.
    hyperparameters : GPHyperparameters
        With the target scaling filled in.

    Returns
    -------
    ndarray, shape (layout.size,)
    """
    m, n_active = layout.max_points, inputs.shape[0]
    theta = np.zeros(layout.size)
    padded = np.zeros((layout.n_features, m))
    padded[:, :n_active] = inputs.T
    theta[layout.inputs()] = padded.ravel(order="F")
    lower = _lower_by_columns(m)
    for j in range(layout.n_outputs):
        block = layout.block(j)
        alpha = np.zeros(m)
        alpha[:n_active] = alphas[j]
        linv = linvs[j]
        if n_active < m:
            linv = np.zeros((m, m))
            linv[:n_active, :n_active] = linvs[j]
        theta[block["alpha"]] = alpha
        theta[block["linv"]] = np.take(linv, lower)
        theta[block["lengthscales"]] = hyperparameters.lengthscales[j]
        for name in _SCALARS:
            theta[block[name]] = getattr(hyperparameters, name)[j]
    return theta


def _output_terms(layout: ThetaLayout, kind: str, linear: bool, zt: ca.MX, theta: ca.MX,
                  inputs: ca.MX, j: int) -> tuple[ca.MX, ca.MX, ca.MX, ca.MX]:
    """Mean, clamped variance, std and mean gradient (w.r.t. mapped z) of output j."""
    block = layout.block(j)
    m = layout.max_points
    alpha = theta[block["alpha"]]
    linv = ca.MX(ca.Sparsity.lower(m), theta[block["linv"]])
    ls = theta[block["lengthscales"]]
    sf2, slin, c, s = (theta[block[name]] for name in _SCALARS)
    k, weight, diff, k_zz = casadi_kernel_terms(kind, zt, inputs, ls, sf2)
    gradient = ca.mtimes(diff, weight * alpha) / (ls * ls)
    if linear:
        k = k + slin * ca.mtimes(inputs.T, zt)
        k_zz = k_zz + slin * ca.dot(zt, zt)
        gradient = gradient + slin * ca.mtimes(inputs, alpha)
    variance = k_zz - ca.sumsqr(ca.mtimes(linv, k))
    clamped = 0.5 * (variance + ca.sqrt(variance * variance + VARIANCE_FLOOR**2))
    mean = c + s * ca.dot(k, alpha)
    return mean, s * s * clamped, s * ca.sqrt(clamped + STD_EPS), s * gradient


def build_functions(layout: ThetaLayout, kind: str, linear: bool,
                    input_map: NDArray[np.float64]) -> tuple[ca.Function, ca.Function]:
    """Build the fused export and the mean-variance check function.

    Parameters
    ----------
    layout : ThetaLayout
    kind : {"rbf", "matern52"}
    linear : bool
        Whether the linear kernel is part of the graph.
    input_map : ndarray, shape (d, n_inputs)
        The fixed map ``P`` applied to ``z`` inside the graph.

    Returns
    -------
    gp : casadi.Function
        ``(z (n_inputs,1), theta (n_p,1)) -> (mean (n,1), std (n,1), mean_jacobian (n,n_inputs))``.
    mean_variance : casadi.Function
        ``(z, theta) -> (mean (n,1), variance (n,1))``, the clamped variance in target units.
    """
    n_in = input_map.shape[1]
    z = ca.MX.sym("z", n_in)
    theta = ca.MX.sym("theta", layout.size)
    identity = input_map.shape[0] == n_in and np.array_equal(input_map, np.eye(n_in))
    P = ca.DM(input_map)
    zt = z if identity else ca.mtimes(P, z)
    inputs = ca.reshape(theta[layout.inputs()], layout.n_features, layout.max_points)
    terms = [_output_terms(layout, kind, linear, zt, theta, inputs, j)
             for j in range(layout.n_outputs)]
    mean = ca.vertcat(*(t[0] for t in terms))
    variance = ca.vertcat(*(t[1] for t in terms))
    std = ca.vertcat(*(t[2] for t in terms))
    gradient = ca.horzcat(*(t[3] for t in terms)).T
    jacobian = gradient if identity else ca.mtimes(gradient, P)
    gp = ca.Function("gp_residual", [z, theta], [mean, std, jacobian],
                     ["z", "theta"], ["mean", "std", "mean_jacobian"])
    mean_variance = ca.Function("gp_mean_variance", [z, theta], [mean, variance],
                                ["z", "theta"], ["mean", "variance"])
    return gp, mean_variance


def lipschitz_maxima(gp: ca.Function, theta: NDArray[np.float64],
                     points: NDArray[np.float64],
                     factors: Optional[NDArray[np.float64]] = None
                     ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Per output, the maxima over ``points`` of ``||d std_j/dz||`` and ``||Hess mean_j||_2``.

    Both by AD of the exported function: the Hessian of ``mean_j`` is the Jacobian of row
    ``j`` of the closed-form ``mean_jacobian``. With metric factors ``R_j`` (the metric is
    ``M_j = R_j^T R_j``) the norms are relative to it: the dual norm
    ``||pinv(R_j^T) g||`` of a gradient ``g`` and the spectral norm of
    ``pinv(R_j^T) H pinv(R_j)``, exact when ``g`` and ``H`` live in the row space of
    ``R_j`` (as for a GP whose kernels see ``P z`` and ``R_j = D_j P``).

    Parameters
    ----------
    gp : casadi.Function
        The fused export ``(z, theta) -> (mean, std, mean_jacobian)``.
    theta : ndarray, shape (n_parameters,)
    points : ndarray, shape (N, n_inputs)
    factors : ndarray, shape (n_outputs, d, n_inputs), optional
        ``R_j``; default: the Euclidean norm.

    Returns
    -------
    std_gradient, mean_hessian : ndarray, shape (n_outputs,) each
    """
    n, n_in = points.shape
    n_outputs = gp.size1_out(0)
    z = ca.MX.sym("z", n_in)
    theta_sym = ca.MX.sym("theta", gp.size1_in(1))
    _, std, jacobian = gp(z, theta_sym)
    function = ca.Function("gp_lipschitz", [z, theta_sym],
                           [ca.jacobian(std, z), ca.jacobian(ca.vec(jacobian.T), z)])
    std_jac, hessians = function.map(n)(points.T, theta)
    std_jac = np.asarray(std_jac).reshape(n_outputs, n_in, n, order="F")       # [j, c, k]
    hessians = np.asarray(hessians).reshape(n_in, n_outputs, n_in, n, order="F")
    hessians = np.transpose(hessians, (1, 3, 0, 2))                           # [j, k, a, c]
    if factors is not None:
        dual = np.linalg.pinv(np.transpose(factors, (0, 2, 1)))              # [j, d, n_in]
        std_jac = np.einsum("jdc,jck->jdk", dual, std_jac)
        hessians = np.einsum("jda,jkac,jec->jkde", dual, hessians, dual)
    std_norm = np.linalg.norm(std_jac, axis=1).max(axis=1)
    spectral = np.linalg.norm(hessians, ord=2, axis=(2, 3))
    return std_norm, spectral.max(axis=1)
