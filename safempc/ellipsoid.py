"""Ellipsoids ``E(p, Q) = {x : (x - p)^T Q^{-1} (x - p) <= 1}`` and their calculus.

The functions below are written once against CasADi operations, so the same code builds
NLP graphs (SX/MX) and evaluates numbers (NumPy arrays or DM in, DM out). The numeric
:class:`Ellipsoid` wraps them with validation, containment tests and sampling.

Formulas (DESIGN section 2):

- affine image ``A E(p, Q) + b = E(A p + b, A Q A^T)``;
- outer Minkowski sum ``E(p1, Q1) + E(p2, Q2) in E(p1 + p2, (1 + 1/c) Q1 + (1 + c) Q2)``,
  any ``c > 0``, trace-optimal ``c = sqrt(tr Q1 / tr Q2)``;
- box ``a +- b`` in ``E(a, n diag(b^2))``;
- half-space: ``E(p, Q)`` lies in ``{x : a^T x <= c}`` iff ``c - a^T p - sqrt(a^T Q a) >= 0``;
- input set of ``u = K (x - p) + k`` over ``E(p, Q)``: ``E(k, K Q K^T)``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence, Union

import casadi as ca
import numpy as np
from numpy.typing import ArrayLike, NDArray

from safempc.models._validation import as_matrix, as_vector, check_symmetric_psd
from safempc.models.exceptions import DimensionError

__all__ = [
    "Ellipsoid",
    "affine_image",
    "minkowski_sum",
    "minkowski_shape",
    "box_to_ellipsoid",
    "box_to_ellipsoid_shape",
    "halfspace_margins",
    "feedback_input_ellipsoid",
    "EPS_MARGIN",
]

Expr = Union[ca.SX, ca.MX, ca.DM]

#: Added under the square root of the half-space spread: the margin shrinks (safe side).
EPS_MARGIN = 1e-10
_EPS_TRACE_REL = 1e-10  # relative floor of both traces in the trace-optimal c
_EPS_TRACE_ABS = 1e-30  # absolute floor, for tr Q1 = tr Q2 = 0


def _cas(value: ArrayLike | Expr) -> Expr:
    """CasADi types pass through; anything else becomes a DM (1-D -> column)."""
    if isinstance(value, (ca.SX, ca.MX, ca.DM)):
        return value
    return ca.DM(np.asarray(value, dtype=np.float64))


def affine_image(p: ArrayLike | Expr, Q: ArrayLike | Expr, A: ArrayLike | Expr,
                 b: ArrayLike | Expr | None = None) -> tuple[Expr, Expr]:
    """``A E(p, Q) + b = E(A p + b, A Q A^T)`` (4.17).

    Parameters
    ----------
    p : shape (n, 1)
    Q : shape (n, n)
    A : shape (m, n)
    b : shape (m, 1), optional

    Returns
    -------
    centre : shape (m, 1)
    shape : shape (m, m), exactly symmetric
    """
    p, Q, A = _cas(p), _cas(Q), _cas(A)
    centre = ca.mtimes(A, p)
    if b is not None:
        centre = centre + _cas(b)
    shape = ca.mtimes(ca.mtimes(A, Q), ca.transpose(A))
    return centre, 0.5 * (shape + ca.transpose(shape))


def minkowski_shape(Q1: ArrayLike | Expr, Q2: ArrayLike | Expr) -> Expr:
    """Shape of the trace-optimal outer ellipsoid of ``E(0, Q1) + E(0, Q2)`` (4.18).

    Uses ``c = sqrt((tr Q1 + e) / (tr Q2 + e))`` with a tiny ``e`` relative to
    ``tr Q1 + tr Q2``. Any ``c > 0`` gives a valid outer bound, so the floor costs nothing
    in soundness; it keeps the value and its derivatives finite when ``tr Q1 = 0`` (the
    first step from a point) or ``tr Q2 = 0``.

    Parameters
    ----------
    Q1, Q2 : shape (n, n), symmetric positive semi-definite

    Returns
    -------
    shape (n, n): ``(1 + 1/c) Q1 + (1 + c) Q2``
    """
    Q1, Q2 = _cas(Q1), _cas(Q2)
    t1, t2 = ca.trace(Q1), ca.trace(Q2)
    floor = _EPS_TRACE_REL * (t1 + t2) + _EPS_TRACE_ABS
    s1, s2 = ca.sqrt(t1 + floor), ca.sqrt(t2 + floor)
    # c = s1 / s2, written without dividing by a vanishing number.
    return (1.0 + s2 / s1) * Q1 + (1.0 + s1 / s2) * Q2


def minkowski_sum(p1: ArrayLike | Expr, Q1: ArrayLike | Expr, p2: ArrayLike | Expr,
                  Q2: ArrayLike | Expr) -> tuple[Expr, Expr]:
    """Trace-optimal outer ellipsoid of ``E(p1, Q1) + E(p2, Q2)``: ``(p1 + p2, shape)``."""
    return _cas(p1) + _cas(p2), minkowski_shape(Q1, Q2)


def box_to_ellipsoid_shape(half_widths: ArrayLike | Expr) -> Expr:
    """Shape ``n diag(b^2)`` of an ellipsoid containing the box ``0 +- b``.

    Parameters
    ----------
    half_widths : shape (n, 1), non-negative

    Returns
    -------
    shape (n, n)
    """
    b = _cas(half_widths)
    if b.shape[1] != 1:
        b = ca.vec(b)
    n = b.shape[0]
    return n * ca.diag(b * b)


def box_to_ellipsoid(center: ArrayLike | Expr,
                     half_widths: ArrayLike | Expr) -> tuple[Expr, Expr]:
    """The ellipsoid ``E(a, n diag(b^2))`` containing the box ``a +- b``."""
    return _cas(center), box_to_ellipsoid_shape(half_widths)


def halfspace_margins(H: ArrayLike | Expr, h: ArrayLike | Expr, p: ArrayLike | Expr,
                      Q: ArrayLike | Expr, eps: float = EPS_MARGIN) -> Expr:
    """Margins ``h - H p - sqrt(diag(H Q H^T) + eps)`` of ``E(p, Q)`` against ``H x <= h``.

    ``E(p, Q)`` lies in the polytope iff every margin with ``eps = 0`` is >= 0 (4.40); a
    positive ``eps`` shrinks each margin (the safe side) and keeps the square root
    differentiable at ``Q = 0``.

    Parameters
    ----------
    H : shape (m, n)
    h : shape (m,) or (m, 1)
    p : shape (n, 1)
    Q : shape (n, n)
    eps : float, default 1e-10
        With ``eps = 0`` the spread is clipped at zero (for exact numeric margins).

    Returns
    -------
    shape (m, 1)
    """
    H, h, p, Q = _cas(H), _cas(h), _cas(p), _cas(Q)
    spread = ca.sum2(ca.mtimes(H, Q) * H)
    if eps == 0.0:
        spread = ca.fmax(spread, 0.0)
    return h - ca.mtimes(H, p) - ca.sqrt(spread + eps)


def feedback_input_ellipsoid(Q: ArrayLike | Expr, K: ArrayLike | Expr,
                             k: ArrayLike | Expr) -> tuple[Expr, Expr]:
    """Inputs ``u = K (x - p) + k`` over ``x in E(p, Q)``: ``E(k, K Q K^T)`` (4.41)."""
    k = _cas(k)
    return affine_image(ca.DM.zeros(_cas(Q).shape[0], 1), Q, K, k)


def _to_numpy(value: Expr) -> NDArray[np.float64]:
    return np.asarray(ca.DM(value), dtype=np.float64)


@dataclass(frozen=True, eq=False)
class Ellipsoid:
    """A numeric ellipsoid ``E(center, shape)``; the shape may be singular (degenerate).

    Parameters
    ----------
    center : array_like, shape (n,)
    shape : array_like, shape (n, n)
        Symmetric positive semi-definite, finite.

    Raises
    ------
    DimensionError, NonFiniteError, ParameterError
        Wrong shapes, non-finite entries, a non-symmetric or indefinite shape.
    """

    center: NDArray[np.float64]
    shape: NDArray[np.float64]

    def __post_init__(self) -> None:
        c = np.array(as_vector(self.center, "center"), dtype=np.float64)
        n = c.shape[0]
        Q = check_symmetric_psd(as_matrix(self.shape, "shape", n, n), "shape")
        c.setflags(write=False)
        Q.setflags(write=False)
        object.__setattr__(self, "center", c)
        object.__setattr__(self, "shape", Q)

    @property
    def dim(self) -> int:
        """Dimension n."""
        return int(self.center.shape[0])

    # construction and calculus -----------------------------------------------------------
    @classmethod
    def from_box(cls, center: ArrayLike, half_widths: ArrayLike) -> "Ellipsoid":
        """The ellipsoid ``E(a, n diag(b^2))`` containing the box ``a +- b``."""
        b = as_vector(half_widths, "half_widths")
        c, Q = box_to_ellipsoid(as_vector(center, "center", b.shape[0]), b)
        return cls(_to_numpy(c).ravel(), _to_numpy(Q))

    def affine_image(self, A: ArrayLike, b: ArrayLike | None = None) -> "Ellipsoid":
        """``A E + b`` for ``A`` of shape (m, n) and ``b`` of shape (m,)."""
        A_ = as_matrix(A, "A", cols=self.dim)
        b_ = None if b is None else as_vector(b, "b", A_.shape[0])
        c, Q = affine_image(self.center, self.shape, A_, b_)
        return Ellipsoid(_to_numpy(c).ravel(), _to_numpy(Q))

    def minkowski_sum(self, other: "Ellipsoid") -> "Ellipsoid":
        """The trace-optimal outer ellipsoid of ``self + other``."""
        if other.dim != self.dim:
            raise DimensionError(f"other must have dimension {self.dim}, got {other.dim}")
        c, Q = minkowski_sum(self.center, self.shape, other.center, other.shape)
        return Ellipsoid(_to_numpy(c).ravel(), _to_numpy(Q))

    def __add__(self, other: "Ellipsoid") -> "Ellipsoid":
        return self.minkowski_sum(other)

    def input_ellipsoid(self, K: ArrayLike, k: ArrayLike) -> "Ellipsoid":
        """Inputs of ``u = K (x - center) + k`` over this ellipsoid: ``E(k, K Q K^T)``."""
        K_ = as_matrix(K, "K", cols=self.dim)
        k_ = as_vector(k, "k", K_.shape[0])
        c, Q = feedback_input_ellipsoid(self.shape, K_, k_)
        return Ellipsoid(_to_numpy(c).ravel(), _to_numpy(Q))

    def projection(self, dims: Sequence[int]) -> "Ellipsoid":
        """The projection onto coordinates ``dims``: ``E(p[dims], Q[dims][:, dims])``."""
        idx = list(dims)
        return Ellipsoid(self.center[idx], self.shape[np.ix_(idx, idx)])

    # queries -------------------------------------------------------------------------------
    def margins(self, H: ArrayLike, h: ArrayLike) -> NDArray[np.float64]:
        """Exact margins ``h - H p - sqrt(diag(H Q H^T))``, shape (m,); >= 0 means inside."""
        H_ = as_matrix(H, "H", cols=self.dim)
        h_ = as_vector(h, "h", H_.shape[0])
        return _to_numpy(halfspace_margins(H_, h_, self.center, self.shape, eps=0.0)).ravel()

    def normalized_distance(self, points: ArrayLike) -> NDArray[np.float64]:
        """``(x - p)^T Q^+ (x - p)`` per point, ``inf`` off the range of a singular ``Q``.

        Parameters
        ----------
        points : array_like, shape (N, n) or (n,)

        Returns
        -------
        ndarray, shape (N,) or scalar array
        """
        pts = np.asarray(points, dtype=np.float64)
        single = pts.ndim == 1
        pts = as_matrix(np.atleast_2d(pts), "points", cols=self.dim)
        values, vectors = np.linalg.eigh(self.shape)
        scale = max(float(values.max()), 1e-300)
        coords = (pts - self.center) @ vectors
        regular = values > 1e-13 * scale
        dist = np.sum(coords[:, regular] ** 2 / values[regular], axis=1)
        off_range = np.any(np.abs(coords[:, ~regular]) > 1e-9 * np.sqrt(scale) + 1e-300,
                           axis=1)
        dist = np.where(off_range, np.inf, dist)
        return dist[0] if single else dist

    def contains(self, points: ArrayLike, rtol: float = 1e-9) -> NDArray[np.bool_] | bool:
        """Whether points lie in the ellipsoid, up to ``(x-p)^T Q^{-1} (x-p) <= 1 + rtol``."""
        dist = self.normalized_distance(points)
        inside = dist <= 1.0 + rtol
        return bool(inside) if np.ndim(inside) == 0 else inside

    def _root(self) -> NDArray[np.float64]:
        values, vectors = np.linalg.eigh(self.shape)
        return vectors * np.sqrt(np.maximum(values, 0.0))

    def sample_boundary(self, n_samples: int, rng: np.random.Generator) -> NDArray[np.float64]:
        """Points ``p + Q^(1/2) s`` with ``s`` uniform on the unit sphere, shape (N, n)."""
        s = rng.standard_normal((int(n_samples), self.dim))
        s /= np.linalg.norm(s, axis=1, keepdims=True)
        return self.center + s @ self._root().T

    def sample_interior(self, n_samples: int, rng: np.random.Generator) -> NDArray[np.float64]:
        """Points uniformly distributed in the ellipsoid, shape (N, n)."""
        s = rng.standard_normal((int(n_samples), self.dim))
        s /= np.linalg.norm(s, axis=1, keepdims=True)
        s *= rng.uniform(size=(int(n_samples), 1)) ** (1.0 / self.dim)
        return self.center + s @ self._root().T

    def __repr__(self) -> str:
        return f"Ellipsoid(dim={self.dim}, center={self.center.tolist()})"
