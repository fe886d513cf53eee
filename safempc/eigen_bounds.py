"""Smooth, guaranteed upper bounds of the largest eigenvalue of ``Q (I + K^T K)``
(or, with a metric ``W``, of ``Q S^T W S``, ``S = [I; K]``).

The ellipsoidal predictor needs the reach radius
``l^2 = max_{x in E(p, Q)} ||(x - p, K (x - p))||_W^2 = lambda_max(Q S^T W S)``. With a
factor ``W = C C^T`` (``C`` of shape (n + m, r), ``C = I`` for ``W = I``) and ``F = C^T S``
(r x n), ``Q F^T F`` and the symmetric positive semi-definite

    A = F Q F^T                                                     (r x r)

have the same non-zero eigenvalues (those of ``XY`` and ``YX`` for ``X = Q F^T``,
``Y = F``), so ``lambda_max(Q S^T W S) = lambda_max(A)``. ``A`` is built from ``Q`` and
``K`` by products only (no factor of the symbolic ``Q`` or of the ``K``-dependent
``S^T W S``; ``C`` is a constant, factored once) and symmetrised, ``B = (A + A^T) / 2``,
which is exactly symmetric in floating point. For the eigenvalues ``lambda_i >= 0`` of
``A`` and every ``k >= 1``

    lambda_max <= (sum_i lambda_i^k)^(1/k) = tr(A^k)^(1/k) <= n^(1/k) lambda_max,

the Schatten-k norm of ``A``; it decreases towards ``lambda_max`` as ``k`` grows and equals
it exactly when ``A`` has rank one. The bounds offered (by name):

=============  ====  ==============================  =====================================
name           k     worst-case ratio to lambda_max  cost beyond forming A (r x r)
=============  ====  ==============================  =====================================
``trace``      1     n                               none; linear in A
``frobenius``  2     sqrt(n)                         one elementwise product
``schatten4``  4     n^(1/4)                         one matrix product
``schatten8``  8     n^(1/8)                         two matrix products
``schatten16`` 16    n^(1/16)                        three matrix products
=============  ====  ==============================  =====================================

Trade-off. *Tightness* improves with ``k``; the ratio is the worst case (all eigenvalues
equal) and is much smaller for the elongated ellipsoids of a tube. *Cost* grows by one
``r x r`` product per doubling of ``k``, which is negligible next to a GP for state
dimensions of a few. *Conditioning*: the trace is linear in ``A``, the others are
homogeneous of degree one and their second derivatives scale like ``(k - 1) / lambda_max``,
so they grow with ``k`` and blow up where ``A`` approaches zero (any tight bound of
``lambda_max`` is norm-like and therefore kinked at zero). The default, ``schatten8``, is
within 2^(1/8) (n = 2) and 4^(1/8) (n = 4) of ``lambda_max`` in the worst case and keeps
the curvature moderate; ``trace`` is the robust choice when the solver struggles.

A fixed number of power iterations converges to ``lambda_max`` from *below*; it is an
under-estimate, breaks the safety guarantee, and is deliberately not offered.

Rounding (``u = 2^-53``, ``gamma_j = j u / (1 - j u)``, bounds as in Higham, *Accuracy and
Stability of Numerical Algorithms*, 2nd ed., sections 3.1 and 3.5: ``|fl(XY) - XY| <=
gamma_j |X| |Y|`` for inner dimension ``j``, and ``(1 + gamma_i)(1 + gamma_j) <= 1 +
gamma_(i+j)``). The value returned is

    (1 + rho) (schatten_k(B) + margin) + 1e-300,
    margin = 2 (gamma_N g + e_W ||S||_F^2) tr(Q),   ||S||_F^2 = n + ||K||_F^2,

which is >= ``lambda_max(Q S^T W S)`` of the exact floating-point inputs, by two steps.

1. *Forming B.* The computed ``B`` is ``A + E`` (symmetric part) with ``|E| <= gamma_N
   |C^T| |S| |Q| |S^T| |C|`` elementwise, ``N`` counting the roundings of ``F`` (twice:
   none for ``W = I``, where ``F = S``, one for a diagonal ``W``, ``n + m`` otherwise), of
   the two products (``n`` each) and of the symmetrisation (one). For PSD ``Q``, ``|Q_ij|
   <= sqrt(Q_ii Q_jj)``, so ``|E| <= gamma_N y y^T`` with ``y = |C^T| |S| sqrt(diag Q)``
   and ``||E||_2 <= gamma_N g tr(Q)``, ``g = || |C^T| |S| ||_F^2``: that is ``||F||_F^2``
   for a diagonal ``C`` (``W = I`` or diagonal) and at most ``||C||_F^2 ||S||_F^2``
   otherwise. This error is relative to ``|F| |Q| |F^T|``, not to ``lambda_max``: where
   ``K`` nearly annihilates a thin ``Q`` (gains near 1e4) it reaches ~``1e8 u`` times
   ``lambda_max``, and no relative factor alone covers it. With ``e_W >= ||W - C C^T||_2``
   (the factor's error, bounded when ``C`` is formed) ``lambda_max(Q S^T W S) <=
   lambda_max(B) + ||E||_2 + e_W ||S||_F^2 tr(Q)`` by Weyl's inequality; the same sum
   bounds ``tr(A) - tr(B)``, so ``tr(B) + margin >= tr(A) >= 0``. The factor 2 absorbs a
   ``Q`` that is PSD only to a few ulps (such as ``fl(L L^T)``) and the rounding of the
   margin itself. The margin is linear in ``Q``: it scales with ``lambda_max``, unlike an
   absolute term.
2. *Schatten norm of the symmetric B.* ``tr(B^k)^(1/k)`` is computed as ``s (||P||_F^2 +
   delta^k)^(1/k)`` with ``s = tr(B) + margin + 1e-12 > 0`` (so the eigenvalues of ``N =
   B / s`` lie in ``[-1, 1]``: no power overflows) and ``P = N^(k/2)`` by repeated squaring.
   For a symmetric ``X``, ``|| |X| |X| ||_2 <= ||X||_F^2 <= r ||X||_2^2``, so each squaring
   errs by at most ``r gamma_r`` relative to the spectral radius; the relative errors of the
   ``log2(k/2)`` squarings add up to at most ``(k/2) r gamma_r`` of ``||N^(k/2)||_2``, hence
   ``sqrt(r) (k/2) r gamma_r`` of ``||P||_F``, and after the ``1/k`` power the deficit
   against the spectral radius of ``B`` (``>= lambda_max(B)``) is at most about ``r^2.5
   u`` (plus ``r^2 u`` for the final sum of squares and a few ``u`` for the rest). ``rho =
   max(1e-12, 2 (r^2.5 + r^2 + 8) u)`` covers it (it is 1e-12 for r <= 26). Had ``N`` been
   non-symmetric, the same errors would be relative to ``||N||_F``, which for a non-normal
   ``N`` is not bounded by its spectral radius: the reason ``A`` is formed symmetrically.

``delta = 1e-9`` keeps the bound smooth at ``A = 0`` and covers the underflow of powers
of eigenvalues below ``delta`` (it adds at most ``delta s``); ``1e-300`` covers subnormal
inputs, whose relative precision is lost. In exact arithmetic the Schatten norm of ``A``
equals that of the non-symmetric ``Q S^T W S`` (same eigenvalues), so the bound differs
from that form only by the rounding it covers and by the margin, ``O(u ||S||_F^2)`` relative
where nothing cancels. All functions accept NumPy arrays and CasADi SX/MX/DM alike; ``Q``
enters through its symmetric part and must be PSD, the metric must be numeric.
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
    "factor_lambda_max_bound",
    "schatten_bound",
    "trace_bound",
    "check_bound_name",
]

Matrix = Union[ca.SX, ca.MX, ca.DM, NDArray[np.float64]]

#: Name -> power ``k`` of the Schatten bound ``tr(A^k)^(1/k)``.
EIGENVALUE_BOUNDS: dict[str, int] = {
    "trace": 1,
    "frobenius": 2,
    "schatten4": 4,
    "schatten8": 8,
    "schatten16": 16,
}

#: The bound used when none is named.
DEFAULT_EIGENVALUE_BOUND = "schatten8"

_UNIT_ROUNDOFF = 2.0 ** -53
_SCALE_FLOOR = 1e-12   # keeps s = tr(B) + margin + floor > 0 (and 1/s moderate) at A = 0
_DELTA = 1e-9          # relative smoothing of tr(N^k); adds at most delta * s
_UNDERFLOW = 1e-300    # covers subnormal inputs, where relative rounding bounds fail
_ROUNDING = 1e-12      # floor of the relative inflation rho (module docstring, step 2)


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


def _gamma(count: int) -> float:
    """Higham's ``gamma_count = count u / (1 - count u)``."""
    return count * _UNIT_ROUNDOFF / (1.0 - count * _UNIT_ROUNDOFF)


def _relative_rounding(r: int) -> float:
    """``rho`` of step 2 of the module docstring for an ``r x r`` symmetric matrix."""
    return max(_ROUNDING, 2.0 * (r ** 2.5 + r ** 2 + 8) * _UNIT_ROUNDOFF)


def _casadi(value: Matrix) -> Union[ca.SX, ca.MX, ca.DM]:
    if isinstance(value, (ca.SX, ca.MX, ca.DM)):
        return value
    return ca.DM(np.asarray(value, dtype=np.float64))


def _metric_factor(metric: Matrix, size: int
                   ) -> tuple[NDArray[np.int64], NDArray[np.float64], float, int]:
    """Factor the numeric PSD ``W`` (size x size) as ``C C^T`` up to ``e_W``.

    Returns
    -------
    rows : ndarray of int, shape (r,)
        For a diagonal ``W``: the indices of its positive entries (``C^T S`` is then those
        rows of ``S``, scaled); else ``arange(r)``.
    factor : ndarray, shape (r,) or (r, size)
        The scales ``sqrt(W_ii)`` (diagonal ``W``) or ``C^T``.
    e_W : float
        Upper bound of ``||W - C C^T||_2``, including the rounding of its own evaluation.
    rounding_steps : int
        Roundings of ``C^T S`` per entry (1 for a diagonal ``W``, ``size`` otherwise).
    """
    if isinstance(metric, (ca.SX, ca.MX)):
        raise ParameterError("metric must be numeric (it is factored once, outside the "
                             "graph)")
    W = np.asarray(metric, dtype=np.float64)
    if W.shape != (size, size) or not np.all(np.isfinite(W)):
        raise ParameterError(f"metric must be a finite ({size}, {size}) matrix, "
                             f"got shape {W.shape}")
    W = 0.5 * (W + W.T)
    if not np.any(W - np.diag(np.diag(W))):
        rows = np.flatnonzero(np.diag(W) > 0.0)
        factor = np.sqrt(np.diag(W)[rows])
        C = np.zeros((size, rows.size))
        C[rows, np.arange(rows.size)] = factor
        steps = 1
    else:
        w, V = np.linalg.eigh(W)
        keep = w > 0.0
        C = V[:, keep] * np.sqrt(w[keep])
        rows, factor, steps = np.arange(C.shape[1]), C.T.copy(), size
    r = C.shape[1]
    residual = float(np.linalg.norm(W - C @ C.T))
    e_W = 1.01 * residual + 2.0 * _gamma(r + 2) * (float(np.sum(C * C))
                                                   + float(np.linalg.norm(W)))
    return rows, factor, e_W, steps


def _symmetric_form(Q: Matrix, K: Matrix | None, metric: Matrix | None
                    ) -> tuple[Union[ca.SX, ca.MX, ca.DM] | None, Union[ca.SX, ca.MX, ca.DM]]:
    """``B = sym(F Q F^T)`` with ``F = C^T S`` and the margin of step 1 (module docstring).

    Returns ``(None, margin)`` when ``W = 0`` (``lambda_max = 0``, ``r = 0``).
    """
    Q = _casadi(Q)
    n = Q.shape[0]
    S = ca.DM.eye(n) if K is None else ca.vertcat(ca.DM.eye(n), _casadi(K))
    m = S.shape[0] - n
    gain_norm = float(n) if K is None else n + ca.sumsqr(S[n:, :])   # ||S||_F^2
    if metric is None:
        F, e_W, steps = S, 0.0, 0
    else:
        rows, factor, e_W, steps = _metric_factor(metric, n + m)
        if rows.size == 0:
            F = None
        elif factor.ndim == 1:   # diagonal W: scaled rows of S
            F = ca.vertcat(*[float(c) * S[int(i), :] for i, c in zip(rows, factor)])
        else:
            F = ca.mtimes(ca.DM(factor), S)
    if F is None:
        g = 0.0
    elif metric is None or factor.ndim == 1:   # C diagonal: |C^T| |S| = |F|
        g = ca.sumsqr(F)
    else:                                      # || |C^T| |S| ||_F^2 <= ||C||_F^2 ||S||_F^2
        g = float(np.sum(factor * factor)) * gain_norm
    gamma = _gamma(2 * steps + 2 * n + 1)
    margin = 2.0 * (gamma * g + e_W * gain_norm) * ca.trace(Q)
    if F is None:
        return None, margin
    FQ = ca.mtimes(F, Q)
    A = ca.mtimes(FQ, ca.transpose(F))
    return 0.5 * (A + ca.transpose(A)), margin


def trace_bound(M: Matrix) -> Matrix:
    """``tr(M) >= lambda_max(M)`` for ``M`` PSD (or similar to PSD); linear in ``M``."""
    return ca.trace(_casadi(M))


def _schatten(B: Union[ca.SX, ca.MX, ca.DM], k: int,
              margin: Union[ca.SX, ca.MX, ca.DM, float]) -> Union[ca.SX, ca.MX, ca.DM]:
    """``(1 + rho) (schatten_k(B) + margin) + 1e-300`` for the exactly symmetric ``B``."""
    rho = _relative_rounding(B.shape[0])
    if k == 1:
        return (1.0 + rho) * (ca.trace(B) + margin) + _UNDERFLOW
    s = ca.trace(B) + margin + _SCALE_FLOOR
    P = B / s
    power = 1
    while 2 * power < k:  # P = N^(k/2)
        P = ca.mtimes(P, P)
        power *= 2
    trace_power = ca.sumsqr(P)   # ||P||_F^2 = tr(N^k) for symmetric P; never negative
    schatten = s * (trace_power + _DELTA ** k) ** (1.0 / k)
    return (1.0 + rho) * (schatten + margin) + _UNDERFLOW


def schatten_bound(M: Matrix, k: int) -> Matrix:
    """``tr(M^k)^(1/k) >= lambda_max(M)``, smoothed upwards, for ``k`` a power of two.

    Parameters
    ----------
    M : matrix, shape (n, n)
        Symmetric positive semi-definite (symmetrised here as ``(M + M^T) / 2``; a
        non-symmetric product such as ``Q S`` must go through
        :func:`lambda_max_upper_bound`, which forms its symmetric counterpart).
    k : int
        1, 2, 4, 8, ...

    Returns
    -------
    scalar
        ``(1 + rho) s (tr((M/s)^k) + delta^k)^(1/k) + 1e-300`` with ``s = tr(M) + tiny``;
        same CasADi type as ``M`` (DM for NumPy input).
    """
    if k < 1 or k & (k - 1):
        raise ParameterError(f"k must be a power of two, got {k}")
    M = _casadi(M)
    return _schatten(0.5 * (M + ca.transpose(M)), k, 0.0)


def factor_lambda_max_bound(Q: Matrix, F: Matrix, method: str = DEFAULT_EIGENVALUE_BOUND,
                            spread: Matrix | None = None) -> Matrix:
    """A smooth guaranteed upper bound of ``lambda_max(F Q F^T)`` for any (symbolic) ``F``.

    ``max ||F (x - p)||^2`` over ``E(p, Q)``, for a factor that is itself a CasADi
    expression (a metric factor read from parameters times ``S = [I; K]``), where
    :func:`lambda_max_upper_bound` needs a constant metric. The matrix ``F Q F^T`` is formed
    and symmetrised as in step 1 of the module docstring; the margin that covers forming it
    is ``2 gamma_(4 n + 3) spread^2 tr(Q)`` (entrywise ``|F| |Q| |F^T|`` with
    ``|Q_ij| <= sqrt(Q_ii Q_jj)``), and step 2's factor covers the squarings.

    Parameters
    ----------
    Q : matrix, shape (n, n)
        Symmetric positive semi-definite.
    F : matrix, shape (r, n)
        Any factor (NumPy, DM, SX or MX).
    method : str, default ``"schatten8"``
    spread : scalar, optional
        An upper bound of ``|| |F| ||_F`` over the exact factor's entries, for a factor
        that was itself computed, e.g. ``F = R_x + R_u K``: ``||R_x||_F + ||R_u||_F ||K||_F``
        bounds both it and the rounding of forming it (counted in ``gamma``). Default
        ``||F||_F`` for a factor given exactly.

    Returns
    -------
    scalar (1 x 1 CasADi matrix)
    """
    k = check_bound_name(method)
    Q, F = _casadi(Q), _casadi(F)
    n = Q.shape[0]
    A = ca.mtimes(ca.mtimes(F, Q), ca.transpose(F))
    spread_sq = ca.sumsqr(F) if spread is None else spread ** 2
    margin = 2.0 * _gamma(4 * n + 3) * spread_sq * ca.trace(Q)
    return _schatten(0.5 * (A + ca.transpose(A)), k, margin)


def lambda_max_upper_bound(Q: Matrix, K: Matrix | None = None,
                           method: str = DEFAULT_EIGENVALUE_BOUND,
                           metric: Matrix | None = None) -> Matrix:
    """A smooth guaranteed upper bound of ``lambda_max(Q S^T W S)``, ``S = [I; K]``.

    With the default ``W = I`` this is ``lambda_max(Q (I + K^T K))``, the squared Euclidean
    reach radius ``max ||(x - p, K (x - p))||^2`` over ``E(p, Q)``; with a metric ``W`` it is
    the same maximum of ``||(x - p, K (x - p))||_W^2``. The Schatten bound is taken of the
    symmetric ``C^T S Q S^T C`` (``W = C C^T``) and covers the rounding of the
    floating-point evaluation (module docstring).

    Parameters
    ----------
    Q : matrix, shape (n, n)
        Symmetric positive semi-definite shape matrix (NumPy, DM, SX or MX).
    K : matrix, shape (m, n), optional
        Feedback gain; ``None`` means ``S = I``.
    method : str, default ``"schatten8"``
        One of :data:`EIGENVALUE_BOUNDS`.
    metric : matrix, shape (n + m, n + m) (or (n, n) without ``K``), optional
        Numeric symmetric PSD ``W`` (NumPy or DM; factored here, PSD not checked);
        default identity.

    Returns
    -------
    scalar (1 x 1 CasADi matrix; DM for numeric input)

    Raises
    ------
    ParameterError
        An unknown ``method``; a symbolic, non-finite or wrongly shaped ``metric``.
    """
    k = check_bound_name(method)
    B, margin = _symmetric_form(Q, K, metric)
    if B is None:
        return (1.0 + _ROUNDING) * margin + _UNDERFLOW
    return _schatten(B, k, margin)
