"""Matplotlib drawing of tubes: 2-D projections of ellipsoids, centres and the safe set;
and ``add_headroom``, a band at the top of an axis where a legend covers no data.

The projection of ``E(p, Q)`` onto coordinates ``(i, j)`` is ``E(p[[i, j]], Q[[i, j]][:,
[i, j]])``. Works with any backend (tests use Agg); nothing is shown.
"""

from __future__ import annotations

from typing import Any, Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

from safempc.models.exceptions import DimensionError
from safempc.polytope import Polytope

__all__ = ["plot_tube", "plot_polytope", "ellipse_outline", "add_headroom"]


def ellipse_outline(center: ArrayLike, shape: ArrayLike,
                    n_points: int = 100) -> NDArray[np.float64]:
    """Boundary points of the 2-D ellipse ``E(center, shape)``, shape (n_points, 2), closed."""
    c = np.asarray(center, dtype=np.float64).reshape(2)
    Q = np.asarray(shape, dtype=np.float64).reshape(2, 2)
    values, vectors = np.linalg.eigh(0.5 * (Q + Q.T))
    root = vectors * np.sqrt(np.maximum(values, 0.0))
    angles = np.linspace(0.0, 2.0 * np.pi, n_points)
    return c + np.stack([np.cos(angles), np.sin(angles)], axis=1) @ root.T


def _split(centres: ArrayLike | Sequence[ArrayLike],
           shapes: ArrayLike | Sequence[ArrayLike]) -> tuple[NDArray, NDArray]:
    if isinstance(centres, (list, tuple)):
        P = np.hstack([np.reshape(np.asarray(c, dtype=np.float64), (-1, 1)) for c in centres])
    else:
        P = np.asarray(centres, dtype=np.float64)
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
              shapes: ArrayLike | Sequence[ArrayLike], safe_set: Polytope | None = None,
              dims: tuple[int, int] = (0, 1), *, x0: ArrayLike | None = None,
              color: str = "C0", safe_color: str = "C2", alpha: float = 0.3,
              n_points: int = 100, label: str | None = "tube") -> dict[str, list[Any]]:
    """Draw a tube's 2-D projection onto ``dims``.

    Parameters
    ----------
    ax : matplotlib Axes
    centres : array_like, shape (n_x, T), or list of T vectors
    shapes : array_like, shape (n_x, n_x T) or (T, n_x, n_x), or list of T matrices
    safe_set : Polytope, optional
        Drawn as a closed polygon of its projection's vertices (``dims`` of the vertices).
    dims : (int, int), default (0, 1)
    x0 : array_like, shape (n_x,), optional
        Initial state, drawn as a marker and joined to the centres.
    color, safe_color : str
    alpha : float
        Fill transparency of the ellipses.
    n_points : int
        Points per ellipse outline.
    label : str or None

    Returns
    -------
    dict
        The artists: ``"ellipses"``, ``"centres"``, ``"safe_set"``.
    """
    P, Q = _split(centres, shapes)
    i, j = dims
    artists: dict[str, list[Any]] = {"ellipses": [], "centres": [], "safe_set": []}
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
