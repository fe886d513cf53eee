"""Zonotopes ``Z(c, G) = {c + G xi : xi in [-1, 1]^m}`` and their calculus.

A zonotope is kept as its centre ``c`` (n,) and generator matrix ``G`` (n, m). Unlike the
ellipsoid, the operations a confidence tube needs are exact:

- linear map: ``A Z(c, G) + b = Z(A c + b, A G)``;
- Minkowski sum: ``Z(c1, G1) + Z(c2, G2) = Z(c1 + c2, [G1, G2])``; a box ``a +- b`` is the
  zonotope ``Z(a, diag(b))``, so adding it appends ``diag(b)``;
- interval hull: ``c +- sum_i |g_i|`` (row sums of ``|G|``);
- support function: ``max_{x in Z} d^T x = d^T c + sum_i |d^T g_i|``;
- half-space margins: ``Z`` lies in ``{x : H x <= h}`` iff every
  ``h - H c - sum_i |(H G)_{:, i}| >= 0``.

The only approximation is in the CasADi form of the margins, which an NLP must
differentiate: ``|a|`` is replaced by :func:`smooth_abs` ``sqrt(a^2 + eps^2)``. Since
``sqrt(a^2 + eps^2) >= |a|`` (and ``<= |a| + eps``), every margin computed with it is at
most the exact one and at least the exact one minus ``m eps``: the smooth form is sound,
and costs at most ``m eps`` of margin. Its second derivative ``eps^2 / (a^2 + eps^2)^1.5``
peaks at ``1 / eps`` at ``a = 0``, so ``eps`` trades margin for conditioning; the default
:data:`EPS_ABS` costs at most ``EPS_ABS`` of margin per generator. An exact smooth
alternative for an NLP is one slack ``s_i >= +-(H G)_i`` per entry with ``sum_i s_i`` in
the margin.

Order reduction (:meth:`Zonotope.reduced`) is the Girard-type outer boxing: the
generators with the smallest ``||g||_1 - ||g||_inf`` are replaced by the box
``diag(sum |g_i|)``, their interval hull; the result contains the original.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from typing import Union

import casadi as ca
import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.optimize import linprog

from safempc.models._validation import as_array, as_matrix, as_vector
from safempc.models.exceptions import DimensionError, ParameterError

__all__ = [
    "Zonotope",
    "EPS_ABS",
    "smooth_abs",
    "box_generators",
    "linear_generators",
    "halfspace_margins",
    "exact_halfspace_margins",
]

Expr = Union[ca.SX, ca.MX, ca.DM]

#: ``eps`` of :func:`smooth_abs`: each generator adds at most this much to a spread.
EPS_ABS = 1e-8


def _cas(value: ArrayLike | Expr) -> Expr:
    if isinstance(value, (ca.SX, ca.MX, ca.DM)):
        return value
    return ca.DM(np.asarray(value, dtype=np.float64))


def smooth_abs(a: Expr, eps: float = EPS_ABS) -> Expr:
    """``sqrt(a^2 + eps^2)``, elementwise: ``|a| <= . <= |a| + eps``, smooth for eps > 0."""
    if eps == 0.0:
        return ca.fabs(a)
    return ca.sqrt(a * a + eps * eps)


def box_generators(half_widths: ArrayLike | Expr) -> Expr:
    """Generators ``diag(b)`` of the box ``0 +- b``, shape (n, n); ``b`` of shape (n, 1)."""
    b = _cas(half_widths)
    if b.shape[1] != 1:
        b = ca.vec(b)
    return ca.diag(b)


def linear_generators(A: ArrayLike | Expr, G: ArrayLike | Expr) -> Expr:
    """Generators ``A G`` of the image ``A Z(c, G)``, shape (n_out, m)."""
    return ca.mtimes(_cas(A), _cas(G))


def halfspace_margins(H: ArrayLike | Expr, h: ArrayLike | Expr, c: ArrayLike | Expr,
                      G: ArrayLike | Expr, eps: float = EPS_ABS) -> Expr:
    """Margins ``h - H c - sum_i smooth_abs((H G)_{:, i})`` of ``Z(c, G)`` in ``H x <= h``.

    Sound: each margin is <= the exact one (by at most ``m eps``); ``eps = 0`` gives the
    exact margins (non-smooth).

    Parameters
    ----------
    H : shape (r, n)
    h : shape (r,) or (r, 1)
    c : shape (n, 1)
    G : shape (n, m); ``m = 0`` is a point.
    eps : float, default EPS_ABS

    Returns
    -------
    shape (r, 1)
    """
    H, c, G = _cas(H), _cas(c), _cas(G)
    h = _cas(h)
    if h.shape[1] != 1:
        h = ca.vec(h)
    margin = h - ca.mtimes(H, c)
    if G.shape[1] == 0:
        return margin
    return margin - ca.sum2(smooth_abs(ca.mtimes(H, G), eps))


def exact_halfspace_margins(H: ArrayLike, h: ArrayLike, c: ArrayLike,
                            G: ArrayLike) -> NDArray[np.float64]:
    """Exact margins ``h - H c - sum_i |H g_i|`` in NumPy, shape (r,)."""
    H_, G_ = np.asarray(H, dtype=np.float64), np.asarray(G, dtype=np.float64)
    c_ = np.ravel(np.asarray(c, dtype=np.float64))
    spread = np.abs(H_ @ G_).sum(axis=1) if G_.shape[1] else np.zeros(H_.shape[0])
    return np.ravel(np.asarray(h, dtype=np.float64)) - H_ @ c_ - spread


@dataclass(frozen=True, eq=False)
class Zonotope:
    """A numeric zonotope ``Z(center, generators) = {c + G xi : ||xi||_inf <= 1}``.

    Parameters
    ----------
    center : array_like, shape (n,)
    generators : array_like, shape (n, m)
        ``m = 0`` (shape (n, 0)) is the point ``{c}``.

    Raises
    ------
    DimensionError
        Wrong shapes (a 1-D generator array, rows that do not match the centre).
    NonFiniteError
        Non-finite entries in ``center`` or ``generators`` (named in the message).
    """

    center: NDArray[np.float64]
    generators: NDArray[np.float64]

    def __post_init__(self) -> None:
        c = np.array(as_vector(self.center, "center"), dtype=np.float64)
        G = np.array(as_array(self.generators, "generators", ndim=2,
                              shape=(c.shape[0], None)), dtype=np.float64)
        c.setflags(write=False)
        G.setflags(write=False)
        object.__setattr__(self, "center", c)
        object.__setattr__(self, "generators", G)

    # construction ---------------------------------------------------------------------
    @classmethod
    def from_box(cls, center: ArrayLike, half_widths: ArrayLike) -> "Zonotope":
        """The box ``center +- half_widths`` exactly: ``Z(a, diag(b))``, shapes (n,)."""
        b = as_vector(half_widths, "half_widths")
        if np.any(b < 0):
            raise ParameterError("half_widths must be non-negative")
        return cls(as_vector(center, "center", b.shape[0]), np.diag(b))

    @property
    def dim(self) -> int:
        """Dimension n."""
        return int(self.center.shape[0])

    @property
    def n_generators(self) -> int:
        """Number of generators m."""
        return int(self.generators.shape[1])

    # exact calculus -------------------------------------------------------------------
    def linear_map(self, A: ArrayLike, b: ArrayLike | None = None) -> "Zonotope":
        """``A Z + b = Z(A c + b, A G)`` (exact), ``A`` (k, n), ``b`` (k,)."""
        A_ = as_matrix(A, "A", cols=self.dim)
        b_ = np.zeros(A_.shape[0]) if b is None else as_vector(b, "b", A_.shape[0])
        return Zonotope(A_ @ self.center + b_, A_ @ self.generators)

    def minkowski_sum(self, other: "Zonotope") -> "Zonotope":
        """``Z(c1 + c2, [G1, G2])`` (exact)."""
        if not isinstance(other, Zonotope):
            raise ParameterError(f"other must be a Zonotope, got {type(other).__name__}")
        if other.dim != self.dim:
            raise DimensionError(f"other must have dimension {self.dim}, got {other.dim}")
        return Zonotope(self.center + other.center,
                        np.hstack([self.generators, other.generators]))

    def __add__(self, other: "Zonotope") -> "Zonotope":
        return self.minkowski_sum(other)

    def plus_box(self, half_widths: ArrayLike, center: ArrayLike | None = None) -> "Zonotope":
        """Exact sum with the box ``center +- half_widths`` (default centre 0)."""
        b = as_vector(half_widths, "half_widths", self.dim)
        a = np.zeros(self.dim) if center is None else as_vector(center, "center", self.dim)
        return self.minkowski_sum(Zonotope.from_box(a, b))

    def interval_hull(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """The smallest box ``(lower, upper)`` containing Z, shapes (n,) each."""
        w = self.half_widths()
        return self.center - w, self.center + w

    def half_widths(self) -> NDArray[np.float64]:
        """Half-widths ``sum_i |g_i|`` of the interval hull, shape (n,)."""
        return np.abs(self.generators).sum(axis=1)

    def support(self, directions: ArrayLike) -> NDArray[np.float64]:
        """``max_{x in Z} d^T x = d^T c + sum_i |d^T g_i|`` per row of ``directions`` (k, n)."""
        D = as_matrix(directions, "directions", cols=self.dim)
        return D @ self.center + np.abs(D @ self.generators).sum(axis=1)

    def margins(self, H: ArrayLike, h: ArrayLike) -> NDArray[np.float64]:
        """Exact margins ``h - H c - sum_i |H g_i|``, shape (r,); all >= 0 iff Z in H x <= h."""
        H_ = as_matrix(H, "H", cols=self.dim)
        h_ = as_vector(h, "h", H_.shape[0])
        return exact_halfspace_margins(H_, h_, self.center, self.generators)

    def input_zonotope(self, K: ArrayLike, k: ArrayLike) -> "Zonotope":
        """Inputs ``u = K (x - c) + k`` over Z: ``Z(k, K G)`` (exact)."""
        K_ = as_matrix(K, "K", cols=self.dim)
        return Zonotope(as_vector(k, "k", K_.shape[0]), K_ @ self.generators)

    # reduction -----------------------------------------------------------------------------
    def reduced(self, n_keep: int) -> "Zonotope":
        """A zonotope with at most ``n_keep + n`` generators that contains this one.

        Girard's reduction: the ``m - n_keep`` generators with the smallest
        ``||g||_1 - ||g||_inf`` (the ones a box over-approximates least) are replaced by
        ``diag(sum_i |g_i|)``. Sound: ``sum_i g_i xi_i`` over the boxed generators lies in
        their interval hull ``+- sum_i |g_i|``, which is that box.

        Parameters
        ----------
        n_keep : int, >= 0
            Generators kept unchanged.
        """
        n_keep = int(n_keep)
        if n_keep < 0:
            raise ParameterError(f"n_keep must be >= 0, got {n_keep}")
        G = self.generators
        if G.shape[1] <= n_keep + self.dim:
            return self
        score = np.abs(G).sum(axis=0) - np.abs(G).max(axis=0)
        order = np.argsort(score, kind="stable")
        boxed, kept = order[:G.shape[1] - n_keep], np.sort(order[G.shape[1] - n_keep:])
        box = np.diag(np.abs(G[:, boxed]).sum(axis=1))
        return Zonotope(self.center, np.hstack([G[:, kept], box]))

    # queries -------------------------------------------------------------------------------
    def contains(self, points: ArrayLike, tol: float = 1e-9) -> NDArray[np.bool_] | bool:
        """Whether points lie in Z: an LP ``G xi = x - c``, ``|xi| <= 1 + tol`` per point.

        For tests (one LP per point). Parameters: ``points`` (N, n) or (n,).
        """
        pts = np.asarray(points, dtype=np.float64)
        single = pts.ndim == 1
        pts = as_matrix(np.atleast_2d(pts), "points", cols=self.dim)
        m = self.n_generators
        out = np.empty(pts.shape[0], dtype=bool)
        for i, x in enumerate(pts):
            if m == 0:
                out[i] = bool(np.all(np.abs(x - self.center) <= tol))
                continue
            result = linprog(np.zeros(m), A_eq=self.generators, b_eq=x - self.center,
                             bounds=[(-1.0 - tol, 1.0 + tol)] * m, method="highs")
            out[i] = result.status == 0
        return bool(out[0]) if single else out

    def facet_normals(self) -> NDArray[np.float64]:
        """Unit normals of all facets (up to sign), shape (k, n), for full-dimensional Z.

        Every facet is normal to the span of some ``n - 1`` independent generators, so the
        normals of all such subsets (a superset of the facets' normals) give the exact
        H-representation ``|d^T (x - c)| <= sum_i |d^T g_i|``.
        """
        n = self.dim
        G = self.generators[:, np.linalg.norm(self.generators, axis=0) > 0]
        if n == 1:
            return np.ones((1, 1))
        subsets = np.array(list(itertools.combinations(range(G.shape[1]), n - 1)),
                           dtype=int).reshape(-1, n - 1)
        if subsets.shape[0] == 0:
            raise ParameterError("the zonotope is not full-dimensional")
        blocks = G.T[subsets]                       # (k, n - 1, n): the subsets' rows
        # Generalised cross product: cofactor i is (-1)^i det(blocks without column i).
        cofactors = np.stack([(-1.0) ** i * np.linalg.det(np.delete(blocks, i, axis=2))
                              for i in range(n)], axis=1)
        norms = np.linalg.norm(cofactors, axis=1)
        scale = np.prod(np.linalg.norm(blocks, axis=2), axis=1)
        keep = norms > 1e-12 * scale
        if not np.any(keep):
            raise ParameterError("the zonotope is not full-dimensional")
        return cofactors[keep] / norms[keep, None]

    def gauge(self, points: ArrayLike, normals: NDArray[np.float64] | None = None
              ) -> NDArray[np.float64]:
        """The Minkowski gauge ``min {s : x in c + s (Z - c)}`` per point, shape (N,).

        ``<= 1`` iff inside; from the facet normals (exact for a full-dimensional Z).
        """
        D = self.facet_normals() if normals is None else normals
        pts = as_matrix(np.atleast_2d(np.asarray(points, dtype=np.float64)), "points",
                        cols=self.dim)
        spread = np.abs(D @ self.generators).sum(axis=1)
        chunk = max(1, 2 ** 22 // max(D.shape[0], 1))   # bounds the (N, k) temporaries
        with np.errstate(divide="ignore"):
            return np.concatenate(
                [np.max(np.abs((pts[i:i + chunk] - self.center) @ D.T) / spread, axis=1)
                 for i in range(0, pts.shape[0], chunk)]) if pts.shape[0] else np.zeros(0)

    def sample_vertices(self, n_samples: int, rng: np.random.Generator) -> NDArray[np.float64]:
        """Points ``c + G xi`` with ``xi`` uniform on ``{-1, 1}^m`` (vertices and
        boundary points), shape (N, n)."""
        xi = rng.choice([-1.0, 1.0], size=(int(n_samples), self.n_generators))
        return self.center + xi @ self.generators.T

    def sample_interior(self, n_samples: int, rng: np.random.Generator) -> NDArray[np.float64]:
        """Points ``c + G xi`` with ``xi`` uniform in ``[-1, 1]^m``, shape (N, n)."""
        xi = rng.uniform(-1.0, 1.0, size=(int(n_samples), self.n_generators))
        return self.center + xi @ self.generators.T

    def __repr__(self) -> str:
        return f"Zonotope(dim={self.dim}, n_generators={self.n_generators})"
