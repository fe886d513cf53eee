"""Smooth, guaranteed upper bounds of the largest eigenvalue of ``M = Q (I + K^T K)``
(or, with a metric ``W``, of ``M = Q S^T W S``, ``S = [I; K]``).

The ellipsoidal predictor needs the reach radius
``l^2 = max_{x in E(p, Q)} ||(x - p, K (x - p))||^2 = lambda_max(Q (I + K^T K))``. The
product ``M = Q S`` with ``S = I + K^T K`` positive definite is similar to the positive
semi-definite matrix ``C = S^(1/2) Q S^(1/2)``, so its eigenvalues ``lambda_i`` are real and
non-negative and ``tr(M^k) = sum_i lambda_i^k``. For every ``k >= 1``

    lambda_max <= (sum_i lambda_i^k)^(1/k) = tr(M^k)^(1/k) <= n^(1/k) lambda_max,

the Schatten-k norm of ``C``; it decreases towards ``lambda_max`` as ``k`` grows and equals
it exactly when ``C`` has rank one. The bounds offered (by name):

=============  ====  ==============================  =====================================
name           k     worst-case ratio to lambda_max  cost beyond forming M (n x n)
=============  ====  ==============================  =====================================
``trace``      1     n                               none; linear in M
``frobenius``  2     sqrt(n)                         one elementwise product
``schatten4``  4     n^(1/4)                         one matrix product
``schatten8``  8     n^(1/8)                         two matrix products
``schatten16`` 16    n^(1/16)                        three matrix products
=============  ====  ==============================  =====================================

(``frobenius`` is the Frobenius norm of ``C``, not of ``M``; ``||M||_F`` is looser.)

Trade-off. *Tightness* improves with ``k``; the ratio is the worst case (all eigenvalues
equal) and is much smaller for the elongated ellipsoids of a tube. *Cost* grows by one
``n x n`` product per doubling of ``k``, which is negligible next to a GP for state
dimensions of a few. *Conditioning*: the trace is linear in ``M``, the others are
homogeneous of degree one and their second derivatives scale like ``(k - 1) / lambda_max``,
so they grow with ``k`` and blow up where ``M`` approaches zero (any tight bound of
``lambda_max`` is norm-like and therefore kinked at zero). The default, ``schatten8``, is
within 9 % (n = 2) and 19 % (n = 4) of ``lambda_max`` in the worst case and keeps the
curvature moderate; ``trace`` is the robust choice when the solver struggles.

A fixed number of power iterations converges to ``lambda_max`` from *below*; it is an
under-estimate, breaks the safety guarantee, and is deliberately not offered.

Numerics: ``tr(M^k)`` is computed from ``N = M / s`` with ``s = tr(M) + tiny`` (so the
eigenvalues of ``N`` lie in ``[0, 1]`` and no power overflows or underflows), as
``s * (tr(N^k) + delta^k)^(1/k)``; both ``tiny`` and ``delta`` only increase the bound and
keep it smooth at ``M = 0``, and a relative factor ``1 + 1e-12`` covers rounding. That
factor covers it where ``M`` is not far from normal (checked against 60-digit arithmetic
on random shapes with gains up to 1e2: every bound held, the tightest by 2e-13). The
powers of ``N`` are formed from the non-symmetric ``M = Q S``, whose rounding error is
relative to ``||N||_F^2``, not to the eigenvalues: for a strongly non-normal ``M`` (a thin
``Q`` under gains near 1e4) ``schatten8`` came out up to 5e-12 *below* ``lambda_max``.
That is orders of magnitude below the NLP's margin back-off (``margin_tolerance``, 1e-6),
but the factor alone does not cover it; bounding the symmetric ``L^T Q L`` with
``S = L L^T`` instead would. All functions accept NumPy arrays and CasADi SX/MX/DM alike.
"""

from __future__ import annotations

from typing import Union

import casadi as ca
import numpy as np
from numpy.typing import NDArray

from safempc.models.exceptions import ParameterError

__all__ = [
    "EIGENVALUE_BOUNDS",
    "DEFAULT_EIGENVALUE_BOUND",
    "lambda_max_upper_bound",
    "schatten_bound",
    "trace_bound",
    "check_bound_name",
]

Matrix = Union[ca.SX, ca.MX, ca.DM, NDArray[np.float64]]

#: Name -> power ``k`` of the Schatten bound ``tr(M^k)^(1/k)``.
EIGENVALUE_BOUNDS: dict[str, int] = {
    "trace": 1,
    "frobenius": 2,
    "schatten4": 4,
    "schatten8": 8,
    "schatten16": 16,
}

#: The bound used when none is named.
DEFAULT_EIGENVALUE_BOUND = "schatten8"

_SCALE_FLOOR = 1e-12   # keeps s = tr(M) + floor > 0 (and 1/s moderate) at M = 0
_DELTA = 1e-9          # relative smoothing of tr(N^k); adds at most delta * tr(M)
#: Added to every bound: relative rounding factors cannot cover subnormal numbers, whose
#: relative precision is lost (hypothesis found eigenvalues ~1e-321 where ``tr(M)`` came
#: out 3 % below ``lambda_max``).
_UNDERFLOW = 1e-300
_ROUNDING = 1e-12      # relative inflation that covers floating-point rounding


def check_bound_name(name: str) -> int:
    """Return the power ``k`` of the bound called ``name``.

    Raises
    ------
    ParameterError
        ``name`` is not one of :data:`EIGENVALUE_BOUNDS`.
    """
    if name not in EIGENVALUE_BOUNDS:
        raise ParameterError(f"eigenvalue_bound must be one of {sorted(EIGENVALUE_BOUNDS)}, "
                             f"got {name!r}")
    return EIGENVALUE_BOUNDS[name]


def _product_matrix(Q: Matrix, K: Matrix | None, metric: Matrix | None = None) -> Matrix:
    """``M = Q S^T W S`` with ``S = [I; K]`` (``S = I`` for ``K = None``).

    ``W = None`` is the identity: ``M = Q (I + K^T K) = Q + (Q K^T) K``. Otherwise ``W`` is
    PSD of shape (n + m, n + m) (or (n, n) without ``K``), split into blocks.
    """
    if metric is None:
        if K is None:
            return Q
        return Q + ca.mtimes(ca.mtimes(Q, ca.transpose(K)), K)
    if K is None:
        return ca.mtimes(Q, metric)
    n = Q.shape[0]
    W_xx, W_xu, W_uu = metric[:n, :n], metric[:n, n:], metric[n:, n:]
    cross = ca.mtimes(W_xu, K)
    W = W_xx + cross + ca.transpose(cross) + ca.mtimes(ca.mtimes(ca.transpose(K), W_uu), K)
    return ca.mtimes(Q, W)


def trace_bound(M: Matrix) -> Matrix:
    """``tr(M) >= lambda_max(M)`` for ``M`` similar to a PSD matrix; linear in ``M``."""
    return ca.trace(M)


def schatten_bound(M: Matrix, k: int) -> Matrix:
    """``tr(M^k)^(1/k) >= lambda_max(M)``, smoothed upwards, for ``k`` a power of two.

    Parameters
    ----------
    M : matrix, shape (n, n)
        Similar to a positive semi-definite matrix (e.g. ``Q S`` with ``Q`` PSD, ``S`` PD).
    k : int
        1, 2, 4, 8, ...

    Returns
    -------
    scalar
        ``(1 + 1e-12) s (tr((M/s)^k) + delta^k)^(1/k)`` with ``s = tr(M) + tiny``; same CasADi type
        as ``M`` (DM for NumPy input).
    """
    if k < 1 or k & (k - 1):
        raise ParameterError(f"k must be a power of two, got {k}")
    if k == 1:
        return (1.0 + _ROUNDING) * trace_bound(M) + _UNDERFLOW
    s = ca.trace(M) + _SCALE_FLOOR
    P = M / s
    power = 1
    while 2 * power < k:  # P = N^(k/2)
        P = ca.mtimes(P, P)
        power *= 2
    # tr(P P) = sum_ij P_ij P_ji, no matrix product needed.
    trace_power = ca.sum1(ca.sum2(P * ca.transpose(P)))
    return (1.0 + _ROUNDING) * s * (trace_power + _DELTA ** k) ** (1.0 / k) + _UNDERFLOW


def lambda_max_upper_bound(Q: Matrix, K: Matrix | None = None,
                           method: str = DEFAULT_EIGENVALUE_BOUND,
                           metric: Matrix | None = None) -> Matrix:
    """A smooth guaranteed upper bound of ``lambda_max(Q S^T W S)``, ``S = [I; K]``.

    With the default ``W = I`` this is ``lambda_max(Q (I + K^T K))``, the squared Euclidean
    reach radius ``max ||(x - p, K (x - p))||^2`` over ``E(p, Q)``; with a metric ``W`` it is
    the same maximum of ``||(x - p, K (x - p))||_W^2``. ``Q S^T W S`` is similar to a PSD
    matrix for every PSD ``W``, so the Schatten bounds apply unchanged.

    Parameters
    ----------
    Q : matrix, shape (n, n)
        Symmetric positive semi-definite shape matrix (NumPy, DM, SX or MX).
    K : matrix, shape (m, n), optional
        Feedback gain; ``None`` means ``S = I``.
    method : str, default ``"schatten8"``
        One of :data:`EIGENVALUE_BOUNDS`.
    metric : matrix, shape (n + m, n + m) (or (n, n) without ``K``), optional
        Symmetric PSD ``W`` (not checked here); default identity.

    Returns
    -------
    scalar (1 x 1 CasADi matrix; DM for numeric input)
    """
    k = check_bound_name(method)
    return schatten_bound(_product_matrix(Q, K, metric), k)
