"""Matplotlib drawing of tubes: 2-D projections of ellipsoids or zonotopes, centres and
the safe set; and ``add_headroom``, a band at the top of an axis where a legend covers no
data.

The projection of ``E(p, Q)`` onto coordinates ``(i, j)`` is ``E(p[[i, j]], Q[[i, j]][:,
[i, j]])``; that of ``Z(c, G)`` is the 2-D zonotope ``Z(c[[i, j]], G[[i, j]])``, a
centrally symmetric polygon drawn exactly by :func:`zonotope_outline`. Works with any
backend (tests use Agg); nothing is shown.
"""

from __future__ import annotations

from typing import Any, Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

from safempc.models.exceptions import DimensionError, NonFiniteError
from safempc.polytope import Polytope

__all__ = ["plot_tube", "plot_polytope", "ellipse_outline", "zonotope_outline",
           "add_headroom"]


def ellipse_outline(center: ArrayLike, shape: ArrayLike,
                    n_points: int = 100) -> NDArray[np.float64]:
    """Boundary points of the 2-D ellipse ``E(center, shape)``, shape (n_points, 2), closed."""
    c = np.asarray(center, dtype=np.float64).reshape(2)
    Q = np.asarray(shape, dtype=np.float64).reshape(2, 2)
    values, vectors = np.linalg.eigh(0.5 * (Q + Q.T))
    root = vectors * np.sqrt(np.maximum(values, 0.0))
    angles = np.linspace(0.0, 2.0 * np.pi, n_points)
    return c + np.stack([np.cos(angles), np.sin(angles)], axis=1) @ root.T


def zonotope_outline(center: ArrayLike, generators: ArrayLike,
                     rtol: float = 1e-12) -> NDArray[np.float64]:
    """Vertices of the 2-D zonotope ``Z(center, generators)``, counter-clockwise, shape
    (k, 2) (not closed): exactly its extreme points.

    Every generator is turned into the upper half-plane (``g`` and ``-g`` give the same
    zonotope), parallel ones are summed and zero ones dropped; sorted by angle in
    ``[0, pi)``, the ``p`` remaining generators give the ``2 p`` vertices
    ``v_0 = c - sum_i g_i``, ``v_{l+1} = v_l + 2 g_l`` for ``l < p``, then
    ``v_{p+l+1} = v_{p+l} - 2 g_l``: each edge is a generator, every turn is strictly
    left, so no vertex is redundant. A point (no non-zero generator) gives one vertex, a
    segment (all generators parallel) its two ends.

    Parameters
    ----------
    center : array_like, shape (2,)
    generators : array_like, shape (2, m)
    rtol : float
        Generators shorter than ``rtol`` times the longest are dropped, and angles closer
        than ``rtol`` are taken as parallel.

    Returns
    -------
    ndarray, shape (2 p, 2), or (1, 2) for a point

    Raises
    ------
    DimensionError
        ``generators`` is not of shape (2, m).
    NonFiniteError
        ``center`` or ``generators`` holds a NaN or an infinity, naming which.
    """
    c = np.asarray(center, dtype=np.float64).reshape(2)
    G = np.asarray(generators, dtype=np.float64)
    if G.ndim != 2 or G.shape[0] != 2:
        raise DimensionError(f"generators must have shape (2, m), got {G.shape}")
    for name, value in (("center", c), ("generators", G)):
        if not np.all(np.isfinite(value)):
            raise NonFiniteError(f"{name} must be finite")
    lengths = np.linalg.norm(G, axis=0)
    G = G[:, lengths > rtol * (lengths.max() if lengths.size else 0.0)]
    if G.shape[1] == 0:
        return c[None].copy()
    flip = (G[1] < 0) | ((G[1] == 0) & (G[0] < 0))
    G = np.where(flip, -G, G)
    angles = np.arctan2(G[1], G[0])                     # in [0, pi]
    angles = np.where(angles >= np.pi, 0.0, angles)     # pi and 0: the same direction
    order = np.argsort(angles, kind="stable")
    G, angles = G[:, order], angles[order]
    merged, last = [G[:, 0].copy()], angles[0]
    for g, angle in zip(G[:, 1:].T, angles[1:]):
        if angle - last <= rtol * np.pi:
            merged[-1] += g
        else:
            merged.append(g.copy())
            last = angle
    if len(merged) > 1 and np.pi - (last - angles[0]) <= rtol * np.pi:
        merged[0] += merged.pop()                       # nearly pi apart: parallel too
    steps = 2.0 * np.array(merged)                      # (p, 2)
    start = c - 0.5 * steps.sum(axis=0)
    path = np.vstack([steps, -steps])[:-1]
    return np.vstack([start, start + np.cumsum(path, axis=0)])


def _centre_matrix(centres: ArrayLike | Sequence[ArrayLike]) -> NDArray:
    """Centres as columns, shape (n, T)."""
    if isinstance(centres, (list, tuple)):
        return np.hstack([np.reshape(np.asarray(c, dtype=np.float64), (-1, 1))
                          for c in centres])
    return np.asarray(centres, dtype=np.float64)


def _split(centres: ArrayLike | Sequence[ArrayLike],
           shapes: ArrayLike | Sequence[ArrayLike]) -> tuple[NDArray, NDArray]:
    P = _centre_matrix(centres)
    n, T = P.shape
    if isinstance(shapes, (list, tuple)):
        Q = np.stack([np.asarray(s, dtype=np.float64) for s in shapes])
    else:
        Q = np.asarray(shapes, dtype=np.float64)
        if Q.ndim == 2:
            Q = Q.reshape(n, T, n).transpose(1, 0, 2)
    if Q.shape != (T, n, n):
        raise DimensionError(f"shapes must hold {T} matrices ({n}, {n}), got {Q.shape}")
    return P, Q


def plot_polytope(ax: Any, polytope: Polytope, dims: tuple[int, int] = (0, 1), *,
                  fill_alpha: float = 0.0, **style: Any) -> list[Any]:
    """Draw the 2-D projection of a bounded polytope onto ``dims`` as a closed outline.

    Parameters
    ----------
    ax : matplotlib Axes
    polytope : Polytope
    dims : (int, int), default (0, 1)
    fill_alpha : float, default 0
        Also fill the outline with this transparency (in the outline's colour).
    **style
        Passed to ``ax.plot`` (``color``, ``label``, ``lw``, ...).

    Returns
    -------
    list
        The artists drawn.
    """
    vertices = polytope.vertices()[:, list(dims)]
    if polytope.dim > 2:
        from scipy.spatial import ConvexHull

        vertices = vertices[ConvexHull(vertices).vertices]
    closed = np.vstack([vertices, vertices[:1]])
    artists = list(ax.plot(closed[:, 0], closed[:, 1], "-", **style))
    if fill_alpha > 0:
        artists.extend(ax.fill(closed[:, 0], closed[:, 1], color=artists[0].get_color(),
                               alpha=fill_alpha))
    return artists


def plot_tube(ax: Any, centres: ArrayLike | Sequence[ArrayLike],
              shapes: ArrayLike | Sequence[ArrayLike] | None = None,
              safe_set: Polytope | None = None, dims: tuple[int, int] = (0, 1), *,
              generators: Sequence[ArrayLike] | None = None, x0: ArrayLike | None = None,
              color: str = "C0", safe_color: str = "C2", alpha: float = 0.3,
              n_points: int = 100, label: str | None = "tube") -> dict[str, list[Any]]:
    """Draw a tube's 2-D projection onto ``dims``: ellipsoids (``shapes``) or zonotopes
    (``generators``). For a :class:`safempc.Plan`: ``plot_tube(ax, plan.centres.T,
    plan.shapes, generators=plan.generators)``.

    Parameters
    ----------
    ax : matplotlib Axes
    centres : array_like, shape (n_x, T), or list of T vectors
    shapes : array_like, shape (n_x, n_x T) or (T, n_x, n_x), or list of T matrices
        The ellipsoids' shapes; None for a zonotope tube.
    safe_set : Polytope, optional
        Drawn as a closed polygon of its projection's vertices (``dims`` of the vertices).
    dims : (int, int), default (0, 1)
    generators : sequence of T array_like, shapes (n_x, m_t), optional
        The zonotopes' generator matrices; exactly one of ``shapes`` and ``generators``.
    x0 : array_like, shape (n_x,), optional
        Initial state, drawn as a marker and joined to the centres.
    color, safe_color : str
    alpha : float
        Fill transparency of the sets.
    n_points : int
        Points per ellipse outline.
    label : str or None

    Returns
    -------
    dict
        The artists: ``"ellipses"`` or ``"zonotopes"`` (the other empty), ``"centres"``,
        ``"safe_set"``.

    Raises
    ------
    DimensionError
        Both or neither of ``shapes`` and ``generators``, or sets that do not match the
        centres.
    """
    if (shapes is None) == (generators is None):
        raise DimensionError("plot_tube needs exactly one of shapes (ellipsoids) and "
                             "generators (zonotopes)")
    i, j = dims
    artists: dict[str, list[Any]] = {"ellipses": [], "zonotopes": [], "centres": [],
                                     "safe_set": []}
    if generators is not None:
        P = _centre_matrix(centres)
        if P.ndim != 2 or P.shape[1] != len(generators):
            raise DimensionError(f"generators must hold one matrix per centre, got "
                                 f"{len(generators)} for centres of shape {P.shape}")
        for t, G in enumerate(generators):
            G = np.asarray(G, dtype=np.float64)
            if G.ndim != 2 or G.shape[0] != P.shape[0]:
                raise DimensionError(f"generators[{t}] must have {P.shape[0]} rows, got "
                                     f"shape {G.shape}")
            outline = zonotope_outline(P[[i, j], t], G[[i, j]])
            artists["zonotopes"].extend(ax.fill(outline[:, 0], outline[:, 1], color=color,
                                                alpha=alpha,
                                                label=label if t == 0 else None))
    else:
        P, Q = _split(centres, shapes)
        for t in range(P.shape[1]):
            outline = ellipse_outline(P[[i, j], t], Q[t][np.ix_([i, j], [i, j])], n_points)
            artists["ellipses"].extend(ax.fill(outline[:, 0], outline[:, 1], color=color,
                                               alpha=alpha, label=label if t == 0 else None))
    path = P[[i, j], :]
    if x0 is not None:
        start = np.asarray(x0, dtype=np.float64).ravel()[[i, j]]
        path = np.hstack([start[:, None], path])
    artists["centres"].extend(ax.plot(path[0], path[1], "o-", color=color, markersize=3))
    if safe_set is not None:
        artists["safe_set"].extend(plot_polytope(ax, safe_set, dims, color=safe_color,
                                                 label="safe set"))
    ax.set_xlabel(f"x[{i}]")
    ax.set_ylabel(f"x[{j}]")
    return artists


def add_headroom(ax: Any, fraction: float) -> None:
    """Raise the top of ``ax``'s y-axis so that its top ``fraction`` of the height holds
    no data: a band where a legend covers nothing, however the curves fill the axis.

    Call it after the data are drawn and the scale is set; on a log axis the band is a
    ``fraction`` of the height on the log scale. Shared y-axes are raised together.

    Parameters
    ----------
    ax : matplotlib Axes
    fraction : float
        Share of the axis height kept free, in [0, 1).
    """
    if not 0.0 <= fraction < 1.0:
        raise ValueError(f"fraction must lie in [0, 1), got {fraction}")
    low, high = ax.get_ylim()
    grow = fraction / (1.0 - fraction)
    if ax.get_yscale() == "log":
        ax.set_ylim(low, high * (high / low) ** grow)
    else:
        ax.set_ylim(low, high + (high - low) * grow)
