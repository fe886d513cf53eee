"""Polytopes ``{x : H x <= h}``: state constraints, input constraints and safe sets."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.optimize import linprog
from scipy.spatial import ConvexHull, QhullError

from safempc.models._validation import as_matrix, as_vector, check_count, check_flag, \
    check_positive, check_symmetric_psd
from safempc.models.exceptions import DimensionError, NonFiniteError, ParameterError

__all__ = ["Polytope", "plant_polytope"]


@dataclass(frozen=True, eq=False)
class Polytope:
    """A bounded, non-empty polytope ``P = {x : H x <= h}``.

    Parameters
    ----------
    H : array_like, shape (n_rows, n)
        Row normals. Rows are normalised to unit length on construction (with ``h``
        scaled alike), so that margins are Euclidean distances.
    h : array_like, shape (n_rows,)
        Offsets.
    bounded : bool, default True
        Require the polytope to be bounded. Constraint sets such as a single wall
        ``x <= 3`` are unbounded; pass ``bounded=False`` for those.

    Raises
    ------
    DimensionError
        ``H`` and ``h`` do not match.
    ParameterError
        A zero row, an empty set, or (with ``bounded``) an unbounded one.
    """

    H: NDArray[np.float64]
    h: NDArray[np.float64]
    bounded: bool = True
    _interior_point: NDArray[np.float64] = field(init=False, repr=False)

    def __post_init__(self) -> None:
        H = as_matrix(self.H, "H")
        h = as_vector(self.h, "h", H.shape[0])
        object.__setattr__(self, "bounded", check_flag(self.bounded, "bounded"))
        if H.shape[0] == 0 or H.shape[1] == 0:
            raise DimensionError(f"H must have at least one row and column, got {H.shape}")
        norms = np.linalg.norm(H, axis=1)
        if np.any(norms == 0.0):
            raise ParameterError(f"H has zero rows: {np.flatnonzero(norms == 0.0).tolist()}")
        H = H / norms[:, None]
        h = h / norms
        H.setflags(write=False)
        h.setflags(write=False)
        object.__setattr__(self, "H", H)
        object.__setattr__(self, "h", h)
        object.__setattr__(self, "_interior_point", self._find_interior_point())
        if self.bounded:
            self._check_bounded()

    # construction ----------------------------------------------------------------------
    @classmethod
    def from_box(cls, lower: ArrayLike, upper: ArrayLike) -> "Polytope":
        """The box ``lower <= x <= upper``, with shapes (n,) each; infinite sides are dropped."""
        lower = as_vector(lower, "lower", finite=False)
        upper = as_vector(upper, "upper", lower.shape[0], finite=False)
        if np.any(np.isnan(lower)) or np.any(np.isnan(upper)):
            raise ParameterError("box bounds must not be NaN")
        if np.any(lower >= upper):
            raise ParameterError("box must have lower < upper in every coordinate")
        n = lower.shape[0]
        eye = np.eye(n)
        rows, offsets = [], []
        for i in range(n):
            if np.isfinite(upper[i]):
                rows.append(eye[i])
                offsets.append(upper[i])
            if np.isfinite(lower[i]):
                rows.append(-eye[i])
                offsets.append(-lower[i])
        if not rows:
            raise ParameterError("box has no finite side")
        bounded = bool(np.all(np.isfinite(lower)) and np.all(np.isfinite(upper)))
        return cls(np.array(rows), np.array(offsets), bounded=bounded)

    @classmethod
    def from_vertices(cls, vertices: ArrayLike) -> "Polytope":
        """The convex hull of ``vertices``, shape (n_vertices, n), with n >= 2."""
        points = as_matrix(vertices, "vertices")
        if points.shape[1] < 2:
            raise DimensionError("vertices must be at least 2-dimensional; use from_box in 1-D")
        try:
            hull = ConvexHull(points)
        except QhullError as error:
            raise ParameterError(f"vertices do not span a full-dimensional hull: {error}") \
                from None
        # Qhull facets: normal . x + offset <= 0 inside.
        return cls(hull.equations[:, :-1], -hull.equations[:, -1])

    # queries ---------------------------------------------------------------------------
    @property
    def dim(self) -> int:
        """The dimension n of the space."""
        return int(self.H.shape[1])

    @property
    def n_rows(self) -> int:
        """The number of half-spaces."""
        return int(self.H.shape[0])

    @property
    def interior_point(self) -> NDArray[np.float64]:
        """The Chebyshev centre: the centre of the largest ball inside, shape (n,)."""
        return self._interior_point.copy()

    def contains(self, points: ArrayLike, tol: float = 0.0) -> NDArray[np.bool_] | bool:
        """Whether points lie in the polytope (within ``tol``).

        Parameters
        ----------
        points : array_like, shape (n,) or (N, n)

        Returns
        -------
        bool or ndarray of bool, shape (N,)
        """
        pts = np.asarray(points, dtype=np.float64)
        single = pts.ndim == 1
        pts = as_matrix(np.atleast_2d(pts), "points", cols=self.dim)
        tol = float(tol)   # negative: at least -tol inside; NaN would contain nothing
        if np.isnan(tol):
            raise NonFiniteError("tol must not be NaN")
        inside = np.all(pts @ self.H.T <= self.h + tol, axis=1)
        return bool(inside[0]) if single else inside

    def margins(self, points: ArrayLike) -> NDArray[np.float64]:
        """Signed distances ``h - H x`` of points to each face; shape (n_rows,) or (N, n_rows)."""
        pts = np.asarray(points, dtype=np.float64)
        single = pts.ndim == 1
        pts = as_matrix(np.atleast_2d(pts), "points", cols=self.dim)
        margin = self.h - pts @ self.H.T
        return margin[0] if single else margin

    def ellipsoid_margins(self, center: ArrayLike, shape: ArrayLike) -> NDArray[np.float64]:
        """Margins of the ellipsoid ``E(center, shape)`` against each face (4.40).

        ``margin_i = h_i - H_i p - sqrt(H_i Q H_i^T)``; the ellipsoid lies in the polytope
        exactly when every margin is non-negative.

        Parameters
        ----------
        center : array_like, shape (n,)
        shape : array_like, shape (n, n)
            Symmetric positive semi-definite.

        Returns
        -------
        ndarray, shape (n_rows,)
        """
        p = as_vector(center, "center", self.dim)
        Q = check_symmetric_psd(as_matrix(shape, "shape", self.dim, self.dim), "shape")
        spread = np.einsum("ij,jk,ik->i", self.H, Q, self.H)
        return self.h - self.H @ p - np.sqrt(np.maximum(spread, 0.0))

    def contains_ellipsoid(self, center: ArrayLike, shape: ArrayLike, tol: float = 0.0) -> bool:
        """Whether ``E(center, shape)`` lies in the polytope (within ``tol``)."""
        return bool(np.all(self.ellipsoid_margins(center, shape) >= -tol))

    def vertices(self) -> NDArray[np.float64]:
        """The vertices of a bounded polytope, shape (n_vertices, n), via Qhull's half-space
        intersection; in 2-D ordered counter-clockwise."""
        if not self.bounded:
            raise ParameterError("an unbounded polytope has no finite vertex list")
        from scipy.spatial import HalfspaceIntersection

        halfspaces = np.hstack([self.H, -self.h[:, None]])
        points = HalfspaceIntersection(halfspaces, self._interior_point).intersections
        points = np.unique(np.round(points, 12), axis=0)
        if self.dim == 2:
            centre = points.mean(axis=0)
            order = np.argsort(np.arctan2(points[:, 1] - centre[1], points[:, 0] - centre[0]))
            points = points[order]
        return points

    def support(self, directions: ArrayLike) -> NDArray[np.float64]:
        """The support function ``max {d^T x : x in P}`` per direction (one LP each).

        Parameters
        ----------
        directions : array_like, shape (m, n)

        Returns
        -------
        ndarray, shape (m,)
            ``inf`` where the polytope is unbounded along the direction.
        """
        D = as_matrix(directions, "directions", None, self.dim)
        out = np.empty(D.shape[0])
        for i, direction in enumerate(D):
            result = linprog(-direction, A_ub=self.H, b_ub=self.h,
                             bounds=[(None, None)] * self.dim, method="highs")
            if result.status not in (0, 3):
                raise ParameterError(f"support LP failed: {result.message}")
            out[i] = np.inf if result.status == 3 else -result.fun
        return out

    def excess_over(self, outer: "Polytope") -> NDArray[np.float64]:
        """How far this polytope reaches past each half-space of ``outer``: ``max_{x in P}
        H_i x - h_i`` per row ``i`` of ``outer``, shape (outer.n_rows,); all ``<= 0`` iff
        ``P`` lies in ``outer`` (rows are unit length, so these are distances)."""
        if outer.dim != self.dim:
            raise DimensionError(f"outer has dimension {outer.dim}, this polytope {self.dim}")
        return self.support(outer.H) - outer.h

    def bounding_box(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """The smallest box ``(lower, upper)`` containing the polytope, shapes (n,) each;
        infinite entries where the polytope is unbounded in that direction."""
        eye = np.eye(self.dim)
        return -self.support(-eye), self.support(eye)

    def sample(self, n_samples: int, rng: np.random.Generator) -> NDArray[np.float64]:
        """Uniform samples by rejection from the bounding box, shape (n_samples, n)."""
        n_samples = check_count(n_samples, "n_samples")
        if not isinstance(rng, np.random.Generator):
            raise ParameterError(f"rng must be a numpy.random.Generator (np.random.default_rng"
                                 f"(seed)), got {type(rng).__name__}")
        if not self.bounded:
            raise ParameterError("cannot sample an unbounded polytope uniformly")
        low, high = self.bounding_box()
        out: list[NDArray[np.float64]] = []
        count = 0
        while count < n_samples:
            batch = rng.uniform(low, high, size=(max(4 * n_samples, 64), self.dim))
            batch = batch[self.contains(batch)]
            out.append(batch)
            count += batch.shape[0]
        return np.vstack(out)[:n_samples]

    def scaled(self, factor: float, center: ArrayLike | None = None) -> "Polytope":
        """The polytope scaled by ``factor`` about ``center`` (default: the origin)."""
        c = np.zeros(self.dim) if center is None else as_vector(center, "center", self.dim)
        factor = check_positive(factor, "factor")
        return Polytope(self.H, factor * (self.h - self.H @ c) + self.H @ c,
                        bounded=self.bounded)

    # internals -------------------------------------------------------------------------
    def _find_interior_point(self) -> NDArray[np.float64]:
        # Chebyshev centre: max r s.t. H x + r ||H_i|| <= h (rows are unit length), r <= 1e6.
        n = self.dim
        cost = np.zeros(n + 1)
        cost[-1] = -1.0
        A = np.hstack([self.H, np.ones((self.n_rows, 1))])
        result = linprog(cost, A_ub=A, b_ub=self.h,
                         bounds=[(None, None)] * n + [(0.0, 1e6)], method="highs")
        if result.status != 0 or result.x[-1] <= 1e-12:
            raise ParameterError("polytope H x <= h is empty or has no interior")
        return np.asarray(result.x[:n])

    def _check_bounded(self) -> None:
        if np.any(np.isinf(self.support(np.vstack([np.eye(self.dim), -np.eye(self.dim)])))):
            raise ParameterError("polytope H x <= h is unbounded; pass bounded=False "
                                 "for a constraint set that is meant to be unbounded")


def plant_polytope(pair: tuple[ArrayLike, ArrayLike], name: str, *, bounded: bool
                   ) -> Polytope:
    """A plant's ``(H, h)`` field (``state_constraints``, ``safe_set``) as a Polytope; its
    errors name the field (a plant stores the pair as given).

    Raises
    ------
    DimensionError, ParameterError
        As :class:`Polytope`, prefixed with ``plant.<name>``.
    """
    try:
        return Polytope(*pair, bounded=bounded)
    except (DimensionError, ParameterError) as error:
        raise type(error)(f"plant.{name}: {error}") from None
