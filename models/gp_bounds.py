"""Guaranteed, data-dependent constants of the GP residual model, per output.

The model of output ``j`` (module :mod:`safempc.models.gp`) is, on the standardised scale and
on mapped inputs ``x = P z``, a GP with kernel ``k = k_s + k_l``: the stationary part
``k_s(x, x') = s^2 rho(||D (x - x')||)``, ``D = diag(1 / l)``, and the linear part
``k_l(x, x') = v x^T x'``. With the kept inputs ``X`` (rows ``x_i``), the noise variance
``sn^2`` and the weights ``alpha = (K + sn^2 I)^{-1} y~`` of the full Gram ``K = K_s + v X X^T``,
the posterior mean is

    m(x) = sum_i alpha_i (k_s(x, x_i) + v x^T x_i) = f_s(x) + (v X^T alpha)^T x,

so ``f_s = sum_i alpha_i k_s(., x_i)`` is exactly its stationary part and the rest is linear.
In target units both are multiplied by the output's scale ``c_j`` (the offset cancels in every
difference). The bounds below hold for any data, everywhere, with no sampling:

(a) ``|sigma(z) - sigma(z')| <= ||R_s d|| + ||R_l d||``, ``d = z - z'``, with
    ``R_s = c sqrt(kappa s^2) D P`` and ``R_l = c Sigma^(1/2) P``, ``Sigma`` the posterior
    covariance of the linear weights (:func:`linear_weight_factor`);
(b) ``|d^T Hess f_s(z) d| <= C ||D P d||^2``, ``C = c ||f_s||_H sqrt(k4 s^2)``;
(c) ``|f_s(z + d) - f_s(z)| <= N sqrt(2 (1 - rho(r)))``, ``r = ||D P d||``,
    ``N = c s ||f_s||_H``, and ``<= N sqrt(kappa) r``;
(d) the linear part's gradient ``c v alpha^T X P`` (constant in ``z``);

with ``kappa = 1, k4 = 3`` (RBF) and ``kappa = 5/3, k4 = 25`` (Matern-5/2) and the RKHS norm
``||f_s||_H = sqrt(alpha^T K_s alpha)`` (:func:`rkhs_norms`). Derivations in the docstrings
of the corresponding ``GPResidualModel`` methods.

The model evaluates Matern-5/2 as ``g(r^2 + DISTANCE_EPS)`` with ``g(t) = rho(sqrt t)``
(module :mod:`safempc.models.kernels`). ``g`` is completely monotone (Schoenberg: the kernel
is positive definite in every dimension), so the shifted kernel is a kernel too, and the
formulas above, stated for ``rho``, still bound it: ``g(eps) - g(r^2 + eps) <= 1 - g(r^2)``
(``g`` convex) and its fourth derivative ``12 g''(eps) u^4 <= 12 g''(0) u^4 = 25 u^4``
(``g''`` decreasing). ``alpha`` and ``K_s`` are those of the shifted kernel, as exported.

Flat layout (:class:`ConstantsLayout`, ``n`` = ``n_inputs``, matrices column-major as CasADi
stores them, so ``ca.reshape(p[s], n, n)`` gives the matrix)::

    vector  = [ block_0 | ... | block_{n_outputs-1} ]
    block_j = [ std_stationary_j (n*n) | std_linear_j (n*n) | curvature_metric_j (n*n)
                | mean_curvature_j | stationary_norm_j | linear_gradient_j (n) ]
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Sequence

import casadi as ca
import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.linalg import solve_triangular

from ._validation import as_array
from .exceptions import DimensionError, ParameterError
from .kernels import GPHyperparameters, kernel_matrix

__all__ = ["GUARANTEED_KERNELS", "KAPPA", "FOURTH_DERIVATIVE", "check_kernel", "correlation",
           "increment_factor", "casadi_increment_factor", "rkhs_norms",
           "linear_weight_factor", "square_factor", "GuaranteedConstants",
           "guaranteed_constants", "ConstantsLayout", "pack_constants", "unpack_constants",
           "casadi_unpack"]

#: Kernels the guaranteed constants exist for.
GUARANTEED_KERNELS: tuple[str, ...] = ("matern52", "rbf")
#: ``kappa`` with ``2 (1 - rho(r)) <= kappa r^2`` (``-rho''(0)``).
KAPPA = {"rbf": 1.0, "matern52": 5.0 / 3.0}
#: ``rho''''(0)``: ``d^4/dt^4 rho(t u) = FOURTH_DERIVATIVE * u^4`` at ``t = 0``.
FOURTH_DERIVATIVE = {"rbf": 3.0, "matern52": 25.0}

_SQRT5 = float(np.sqrt(5.0))
_SERIES_BELOW = 0.1
"""Below this scaled distance ``a`` (``a = sqrt5 r`` for Matern, ``r^2 / 2`` for RBF) the gap
``2 (1 - rho) / r^2`` is evaluated by its series (the closed form cancels there)."""
# (1 - rho) / a^2 = sum_{n >= 2} -(-1)^n (n - 1)(n - 3) a^(n - 2) / (3 n!) for Matern-5/2.
_MATERN_SERIES = [-((-1) ** n) * (n - 1) * (n - 3) / (3.0 * float(np.prod(range(1, n + 1))))
                  for n in range(2, 12)]
# (1 - exp(-x)) / x = sum_{n >= 0} (-x)^n / (n + 1)!
_EXP_SERIES = [(-1.0) ** n / float(np.prod(range(1, n + 2))) for n in range(10)]


def check_kernel(kernel: str) -> str:
    """Raise :class:`ParameterError` naming ``kernel`` unless it has guaranteed constants."""
    if kernel not in GUARANTEED_KERNELS:
        raise ParameterError(f"kernel {kernel!r} has no guaranteed constants (supported: "
                             f"{GUARANTEED_KERNELS})")
    return kernel


def correlation(kernel: str, r: ArrayLike) -> NDArray[np.float64]:
    """The kernel's correlation ``rho(r)`` of the scaled distance ``r >= 0`` (no eps)."""
    check_kernel(kernel)
    r = np.asarray(r, dtype=np.float64)
    if kernel == "rbf":
        return np.exp(-0.5 * r * r)
    return (1.0 + _SQRT5 * r + 5.0 / 3.0 * r * r) * np.exp(-_SQRT5 * r)


def _polyval(coefficients: Sequence[float], x: Any) -> Any:
    """``sum_n coefficients[n] x^n`` by Horner's rule (NumPy or CasADi)."""
    value = coefficients[-1]
    for c in reversed(coefficients[:-1]):
        value = value * x + c
    return value


def _gap_ratio(kernel: str, r: Any, casadi: bool) -> Any:
    """``q(r) = 2 (1 - rho(r)) / r^2``, smooth, ``q(0) = kappa``, ``0 < q <= kappa``."""
    where = ca.if_else if casadi else np.where
    exp, expm1 = (ca.exp, ca.expm1) if casadi else (np.exp, np.expm1)
    if kernel == "rbf":
        x = 0.5 * r * r
        small = x < _SERIES_BELOW
        safe, tiny = where(small, 1.0, x), where(small, x, 0.0)
        return where(small, _polyval(_EXP_SERIES, tiny), -expm1(-safe) / safe)
    a = _SQRT5 * r
    small = a < _SERIES_BELOW
    safe, tiny = where(small, 1.0, a), where(small, a, 0.0)
    closed = (1.0 - (1.0 + safe + safe * safe / 3.0) * exp(-safe)) / (safe * safe)
    return 10.0 * where(small, _polyval(_MATERN_SERIES, tiny), closed)


def increment_factor(kernel: str, r: ArrayLike) -> NDArray[np.float64]:
    """``sqrt(2 (1 - rho(r)))``: the RKHS distance of two unit kernel sections at scaled
    distance ``r >= 0``; at most ``sqrt(kappa) r`` and at most ``sqrt(2)``.

    Evaluated as ``r sqrt(q(r))`` with ``q = 2 (1 - rho) / r^2`` by its series for small ``r``
    (no cancellation, relative accuracy near machine precision at any ``r``).

    Parameters
    ----------
    kernel : {"matern52", "rbf"}
    r : array_like
        Scaled distances ``||D d||``, non-negative.

    Returns
    -------
    ndarray, the shape of ``r``
    """
    check_kernel(kernel)
    r = np.asarray(r, dtype=np.float64)
    if np.any(r < 0):
        raise ParameterError("r must be non-negative")
    return r * np.sqrt(_gap_ratio(kernel, r, casadi=False))


def casadi_increment_factor(kernel: str, r: Any) -> Any:
    """:func:`increment_factor` for a CasADi expression ``r >= 0`` (SX, MX or DM).

    Smooth in ``r`` with derivative ``sqrt(kappa)`` at ``r = 0`` (no ``sqrt`` of zero), so it
    can sit inside an NLP; it is increasing, so any upper bound of ``r`` (e.g.
    ``sqrt(||D d||^2 + eps)``) gives a valid upper bound.
    """
    check_kernel(kernel)
    return r * ca.sqrt(_gap_ratio(kernel, r, casadi=True))


def rkhs_norms(kernel: str, hyp: GPHyperparameters, inputs: NDArray[np.float64],
               alphas: Sequence[NDArray[np.float64]]) -> NDArray[np.float64]:
    """``||f_s,j||_H = sqrt(alpha_j^T K_s,j alpha_j)`` per output (standardised scale).

    Parameters
    ----------
    kernel : {"matern52", "rbf"}
    hyp : GPHyperparameters
    inputs : ndarray, shape (m, d)
        Mapped kept inputs.
    alphas : sequence of ndarray, shape (m,)

    Returns
    -------
    ndarray, shape (n_outputs,)
        In the RKHS of ``k_s = s^2 rho`` (signal variance included).
    """
    norms = []
    for j, alpha in enumerate(alphas):
        ls, sf2, _, _ = hyp.output(j)
        gram_s = kernel_matrix(kernel, inputs, inputs, ls, sf2, 0.0)
        norms.append(np.sqrt(max(float(alpha @ gram_s @ alpha), 0.0)))
    return np.array(norms)


def linear_weight_factor(kernel: str, hyp: GPHyperparameters, inputs: NDArray[np.float64],
                         j: int) -> NDArray[np.float64]:
    """``F`` with ``F^T F = Sigma``, the posterior covariance of output j's linear weights.

    The weights ``w ~ N(0, v I)`` of ``k_l`` see the data as ``y = X w + e`` with
    ``e = f_s(X) + noise ~ N(0, A)``, ``A = K_s + sn^2 I``, so ``Sigma = (I / v + X^T A^{-1}
    X)^{-1}`` (Woodbury: the same as ``v I - v^2 X^T (K + sn^2 I)^{-1} X``). With
    ``G = L L^T`` (Cholesky) ``F = L^{-1}``. Zero if ``v = 0``.

    Returns
    -------
    ndarray, shape (d, d)
        Lower triangular.
    """
    ls, sf2, v, noise = hyp.output(j)
    d = inputs.shape[1]
    if v <= 0.0:
        return np.zeros((d, d))
    A = kernel_matrix(kernel, inputs, inputs, ls, sf2, 0.0) + noise * np.eye(inputs.shape[0])
    try:
        B = solve_triangular(np.linalg.cholesky(A), inputs, lower=True)
        L = np.linalg.cholesky(np.eye(d) / v + B.T @ B)
    except np.linalg.LinAlgError:
        raise ParameterError(f"K_s + noise I of output {j} is not numerically positive "
                             f"definite: increase noise_variance") from None
    return solve_triangular(L, np.eye(d), lower=True)


def square_factor(factor: NDArray[np.float64]) -> NDArray[np.float64]:
    """A square ``T`` (n, n) with ``||T d|| = ||factor d||`` for a (k, n) ``factor``.

    The factor itself when ``k == n``; otherwise the triangle of its QR decomposition,
    padded with zero rows when ``k < n``.
    """
    k, n = factor.shape
    if k == n:
        return factor.copy()
    triangle = np.linalg.qr(factor, mode="r")
    square = np.zeros((n, n))
    square[:triangle.shape[0]] = triangle
    return square


@dataclass(frozen=True)
class GuaranteedConstants:
    """The guaranteed constants of a GP residual model, per output ``j``, in target units.

    Parameters
    ----------
    std_stationary : array_like, shape (n_outputs, n_inputs, n_inputs)
        ``R_s,j``, see ``std_linear``.
    std_linear : array_like, shape (n_outputs, n_inputs, n_inputs)
        ``R_l,j``: ``|sigma_j(z) - sigma_j(z')| <= ||R_s,j d|| + ||R_l,j d||``, ``d = z - z'``.
        Zero without the linear kernel.
    curvature_metric : array_like, shape (n_outputs, n_inputs, n_inputs)
        ``D_j`` (``diag(1 / l_j)`` composed with the input map), the stationary metric.
    mean_curvature : array_like, shape (n_outputs,)
        ``C_j``: ``|d^T Hess f_s,j(z) d| <= C_j ||D_j d||^2`` (the linear part has none).
    stationary_norm : array_like, shape (n_outputs,)
        ``N_j``: ``|f_s,j(z + d) - f_s,j(z)| <= N_j increment_factor(kernel, ||D_j d||)
        <= N_j sqrt(kappa) ||D_j d||``.
    kernel : {"matern52", "rbf"}
    linear_gradient : array_like, shape (n_outputs, n_inputs)
        The gradient of the posterior mean's linear part (constant in ``z``).
    """

    std_stationary: NDArray[np.float64]
    std_linear: NDArray[np.float64]
    curvature_metric: NDArray[np.float64]
    mean_curvature: NDArray[np.float64]
    stationary_norm: NDArray[np.float64]
    kernel: str
    linear_gradient: NDArray[np.float64]

    def __post_init__(self) -> None:
        check_kernel(self.kernel)
        R_s = as_array(self.std_stationary, "std_stationary", ndim=3)
        n_out, n_in = R_s.shape[0], R_s.shape[1]
        if R_s.shape[2] != n_in:
            raise DimensionError(f"std_stationary must have shape (n_outputs, n_inputs, "
                                 f"n_inputs), got {R_s.shape}")
        shapes = {"std_stationary": (n_out, n_in, n_in), "std_linear": (n_out, n_in, n_in),
                  "curvature_metric": (n_out, n_in, n_in), "mean_curvature": (n_out,),
                  "stationary_norm": (n_out,), "linear_gradient": (n_out, n_in)}
        for name, shape in shapes.items():
            value = np.array(as_array(getattr(self, name), name, shape=shape))
            if name in ("mean_curvature", "stationary_norm") and np.any(value < 0):
                raise ParameterError(f"{name} must be non-negative, got {value}")
            value.setflags(write=False)
            object.__setattr__(self, name, value)

    @property
    def n_outputs(self) -> int:
        """Number of outputs."""
        return int(self.mean_curvature.shape[0])

    @property
    def n_inputs(self) -> int:
        """Width of ``z``."""
        return int(self.linear_gradient.shape[1])

    @property
    def kappa(self) -> float:
        """``kappa`` of the kernel (``2 (1 - rho(r)) <= kappa r^2``)."""
        return KAPPA[self.kernel]

    def _steps(self, d: ArrayLike) -> NDArray[np.float64]:
        return as_array(d, "d", shape=(self.n_inputs,))

    def std_increment(self, d: ArrayLike) -> NDArray[np.float64]:
        """Bound (a) of ``|sigma_j(z + d) - sigma_j(z)|``, shape (n_outputs,)."""
        d = self._steps(d)
        return (np.linalg.norm(self.std_stationary @ d, axis=1)
                + np.linalg.norm(self.std_linear @ d, axis=1))

    def scaled_distance(self, d: ArrayLike) -> NDArray[np.float64]:
        """``r_j = ||D_j d||``, shape (n_outputs,)."""
        return np.linalg.norm(self.curvature_metric @ self._steps(d), axis=1)

    def curvature(self, d: ArrayLike) -> NDArray[np.float64]:
        """Bound (b) of ``|d^T Hess f_s,j d|``: ``C_j r_j^2``, shape (n_outputs,)."""
        return self.mean_curvature * self.scaled_distance(d) ** 2

    def stationary_increment(self, d: ArrayLike, linear: bool = False) -> NDArray[np.float64]:
        """Bound (c) of ``|f_s,j(z + d) - f_s,j(z)|``, shape (n_outputs,); with ``linear``
        its upper bound ``N_j sqrt(kappa) r_j``."""
        r = self.scaled_distance(d)
        factor = np.sqrt(self.kappa) * r if linear else increment_factor(self.kernel, r)
        return self.stationary_norm * factor


def guaranteed_constants(kernel: str, hyp: GPHyperparameters, inputs: NDArray[np.float64],
                         alphas: Sequence[NDArray[np.float64]],
                         input_map: NDArray[np.float64]) -> GuaranteedConstants:
    """The constants (a)-(d) of the module docstring.

    Parameters
    ----------
    kernel : {"matern52", "rbf"}
    hyp : GPHyperparameters
        With the target scaling filled in; ``linear_variance`` zero without a linear kernel.
    inputs : ndarray, shape (m, d)
        Mapped kept inputs ``X``.
    alphas : sequence of ndarray, shape (m,)
        The posterior weights of the full kernel, one per output.
    input_map : ndarray, shape (d, n_inputs)

    Returns
    -------
    GuaranteedConstants
    """
    check_kernel(kernel)
    norms = rkhs_norms(kernel, hyp, inputs, alphas)
    R_s, R_l, D, C, N, gradient = [], [], [], [], [], []
    for j in range(hyp.n_outputs):
        ls, sf2, v, _ = hyp.output(j)
        c = float(hyp.target_scale[j])
        metric = input_map / ls[:, None]
        D.append(square_factor(metric))
        R_s.append(square_factor(c * np.sqrt(KAPPA[kernel] * sf2) * metric))
        R_l.append(square_factor(c * linear_weight_factor(kernel, hyp, inputs, j) @ input_map))
        C.append(c * np.sqrt(FOURTH_DERIVATIVE[kernel] * sf2) * norms[j])
        N.append(c * np.sqrt(sf2) * norms[j])
        gradient.append(c * v * (inputs.T @ alphas[j]) @ input_map)
    return GuaranteedConstants(np.array(R_s), np.array(R_l), np.array(D), np.array(C),
                               np.array(N), kernel, np.array(gradient))


@dataclass(frozen=True)
class ConstantsLayout:
    """Positions in the flat vector of :func:`pack_constants` (module docstring)."""

    n_outputs: int
    n_inputs: int

    @property
    def block_size(self) -> int:
        """Length of one output's block: ``3 n^2 + 2 + n``."""
        return 3 * self.n_inputs**2 + 2 + self.n_inputs

    @property
    def size(self) -> int:
        """Total length."""
        return self.n_outputs * self.block_size

    def block(self, j: int) -> dict[str, slice]:
        """Slices of output j's entries, keyed by the field names."""
        n2, n = self.n_inputs**2, self.n_inputs
        sizes = [("std_stationary", n2), ("std_linear", n2), ("curvature_metric", n2),
                 ("mean_curvature", 1), ("stationary_norm", 1), ("linear_gradient", n)]
        start, slices = j * self.block_size, {}
        for name, size in sizes:
            slices[name] = slice(start, start + size)
            start += size
        return slices


_MATRICES = ("std_stationary", "std_linear", "curvature_metric")
_SCALAR_FIELDS = ("mean_curvature", "stationary_norm")


def pack_constants(constants: GuaranteedConstants) -> NDArray[np.float64]:
    """The flat vector, shape (ConstantsLayout.size,), matrices column-major."""
    layout = ConstantsLayout(constants.n_outputs, constants.n_inputs)
    vector = np.zeros(layout.size)
    for j in range(layout.n_outputs):
        block = layout.block(j)
        for name in _MATRICES:
            vector[block[name]] = getattr(constants, name)[j].ravel(order="F")
        vector[block["mean_curvature"]] = constants.mean_curvature[j]
        vector[block["stationary_norm"]] = constants.stationary_norm[j]
        vector[block["linear_gradient"]] = constants.linear_gradient[j]
    return vector


def unpack_constants(vector: ArrayLike, n_outputs: int, n_inputs: int,
                     kernel: str) -> GuaranteedConstants:
    """Inverse of :func:`pack_constants` (the kernel is structure, not part of the vector)."""
    layout = ConstantsLayout(int(n_outputs), int(n_inputs))
    p = as_array(vector, "vector", shape=(layout.size,))
    n = layout.n_inputs
    fields: dict[str, list] = {name: [] for name in ConstantsLayout(1, 1).block(0)}
    for j in range(layout.n_outputs):
        for name, where in layout.block(j).items():
            value = p[where]
            if name in _MATRICES:
                value = value.reshape(n, n, order="F")
            elif name in _SCALAR_FIELDS:
                value = value[0]
            fields[name].append(value)
    return GuaranteedConstants(kernel=kernel, **{k: np.array(v) for k, v in fields.items()})


def casadi_unpack(p: Any, n_outputs: int, n_inputs: int) -> list[dict[str, Any]]:
    """Per output, the entries of a symbolic flat vector ``p`` (SX or MX, (size, 1)):
    matrices (n, n), scalars (1, 1), ``linear_gradient`` (n, 1), keyed by field name."""
    layout = ConstantsLayout(int(n_outputs), int(n_inputs))
    if p.shape != (layout.size, 1):
        raise DimensionError(f"p must have shape ({layout.size}, 1), got {p.shape}")
    n = layout.n_inputs
    return [{name: ca.reshape(p[where], n, n) if name in _MATRICES else p[where]
             for name, where in layout.block(j).items()} for j in range(layout.n_outputs)]
