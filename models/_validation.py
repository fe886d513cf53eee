"""Argument checks shared by the packages: shapes, finiteness, signs.

Every function names the offending argument in its error message, so that a bad input
fails at the boundary with a clear message instead of a broadcasting error deep inside.
"""

from __future__ import annotations

from typing import Any, Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .exceptions import DimensionError, NonFiniteError, ParameterError

__all__ = [
    "as_array",
    "as_vector",
    "as_matrix",
    "check_count",
    "check_positive",
    "check_nonnegative",
    "check_symmetric_psd",
]


def as_array(value: ArrayLike, name: str, *, ndim: int | None = None,
             shape: Sequence[int | None] | None = None,
             finite: bool = True) -> NDArray[np.float64]:
    """Convert ``value`` to a float64 array and check its shape and entries.

    Parameters
    ----------
    value : array_like
        The argument to convert.
    name : str
        The argument's name, used in error messages.
    ndim : int, optional
        Required number of dimensions.
    shape : sequence of int or None, optional
        Required shape; ``None`` entries match any length. Implies ``ndim``.
    finite : bool, default True
        Reject NaN and infinite entries.

    Returns
    -------
    ndarray
        A float64 copy-or-view of ``value``.

    Raises
    ------
    DimensionError
        Wrong number of dimensions or shape.
    NonFiniteError
        Non-finite entries while ``finite`` is true.
    """
    try:
        array = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as error:
        raise DimensionError(f"{name} must be a numeric array, got {type(value).__name__}: "
                             f"{error}") from None
    if shape is not None:
        ndim = len(shape)
    if ndim is not None and array.ndim != ndim:
        raise DimensionError(f"{name} must have {ndim} dimension(s), got shape {array.shape}")
    if shape is not None:
        for axis, (actual, wanted) in enumerate(zip(array.shape, shape)):
            if wanted is not None and actual != wanted:
                wanted_text = tuple("*" if s is None else s for s in shape)
                raise DimensionError(
                    f"{name} must have shape {wanted_text}, got {array.shape}")
    if finite and not np.all(np.isfinite(array)):
        raise NonFiniteError(f"{name} must be finite, got non-finite entries")
    return array


def as_vector(value: ArrayLike, name: str, length: int | None = None,
              *, finite: bool = True) -> NDArray[np.float64]:
    """Convert ``value`` to a 1-D float64 array of the given length.

    A scalar is accepted where ``length`` is 1.
    """
    if isinstance(value, (str, bytes)):
        raise DimensionError(f"{name} must be a numeric array, got the string {value!r}")
    array = np.asarray(value, dtype=np.float64) if np.isscalar(value) else value
    if np.ndim(array) == 0 and length == 1:
        array = np.reshape(array, (1,))
    return as_array(array, name, shape=(length,), finite=finite)


def as_matrix(value: ArrayLike, name: str, rows: int | None = None,
              cols: int | None = None, *, finite: bool = True) -> NDArray[np.float64]:
    """Convert ``value`` to a 2-D float64 array with the given number of rows and columns."""
    return as_array(value, name, shape=(rows, cols), finite=finite)


def check_count(value: Any, name: str) -> int:
    """Return ``value`` as an int, raising :class:`ParameterError` unless it is an integer
    >= 1 (a bool is not one, and ``2.5`` is not truncated)."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)) \
            or value < 1:
        raise ParameterError(f"{name} must be an integer >= 1, got {value!r}")
    return int(value)


def as_batch_inputs(value: ArrayLike, n_rows: int, n_u: int, name: str
                    ) -> NDArray[np.float64]:
    """A policy's inputs for ``n_rows`` states as shape (n_rows, n_u); shape (n_rows,) is
    taken for one input. Any other shape is an error: a reshape would mix the rows'
    inputs."""
    u = np.asarray(value, dtype=float)
    if u.shape == (n_rows,) and n_u == 1:
        u = u[:, None]
    if u.shape != (n_rows, n_u):
        raise DimensionError(f"{name} must return shape ({n_rows}, {n_u}), got {u.shape}")
    return u


def check_flag(value: Any, name: str) -> bool:
    """Return ``value`` as a bool, raising :class:`ParameterError` unless it is one (a
    string such as ``"no"`` would otherwise count as true)."""
    if not isinstance(value, (bool, np.bool_)):
        raise ParameterError(f"{name} must be True or False, got {value!r}")
    return bool(value)


def check_positive(value: Any, name: str) -> float:
    """Return ``value`` as a float, raising :class:`ParameterError` unless it is > 0 and finite."""
    number = _as_scalar(value, name)
    if not number > 0.0:
        raise ParameterError(f"{name} must be positive, got {number}")
    return number


def check_nonnegative(value: Any, name: str) -> float:
    """Return ``value`` as a float, raising :class:`ParameterError` unless it is >= 0 and finite."""
    number = _as_scalar(value, name)
    if not number >= 0.0:
        raise ParameterError(f"{name} must be non-negative, got {number}")
    return number


def check_symmetric_psd(matrix: NDArray[np.float64], name: str, *, definite: bool = False,
                        rtol: float = 1e-9) -> NDArray[np.float64]:
    """Check that a square matrix is symmetric and positive (semi-)definite.

    Parameters
    ----------
    matrix : ndarray, shape (n, n)
        The matrix to check (already converted with :func:`as_matrix`).
    name : str
        The argument's name, used in error messages.
    definite : bool, default False
        Require strict positive definiteness.
    rtol : float, default 1e-9
        Relative tolerance of the symmetry check, against the largest absolute entry.

    Returns
    -------
    ndarray, shape (n, n)
        The exactly symmetrised matrix ``S = (M + M^T) / 2``; if round-off left ``S`` an
        eigenvalue in ``[-rtol * scale, 0)``, its positive part ``V max(w, 0) V^T`` instead
        (``S = V diag(w) V^T``), which is PSD and ``>= S`` in the Loewner order. An
        ellipsoid shape, a noise shape or a metric is thereby never used with a negative
        direction, which would make an outer bound (a largest-eigenvalue bound, a
        Minkowski sum) smaller than it must be.
    """
    if matrix.ndim != 2 or matrix.shape[0] != matrix.shape[1]:
        raise DimensionError(f"{name} must be a square matrix, got shape {matrix.shape}")
    scale = max(float(np.max(np.abs(matrix))), 1.0) if matrix.size else 1.0
    if not np.allclose(matrix, matrix.T, rtol=0.0, atol=rtol * scale):
        raise ParameterError(f"{name} must be symmetric")
    symmetric = 0.5 * (matrix + matrix.T)
    if not symmetric.size:
        return symmetric
    values, vectors = np.linalg.eigh(symmetric)
    floor = 0.0 if definite else -rtol * scale
    if values.min() <= floor if definite else values.min() < floor:
        kind = "positive definite" if definite else "positive semi-definite"
        raise ParameterError(
            f"{name} must be {kind}, smallest eigenvalue is {values.min():.3g}")
    if values.min() < 0.0:
        return (vectors * np.maximum(values, 0.0)) @ vectors.T
    return symmetric


def _as_scalar(value: Any, name: str) -> float:
    try:
        number = float(value)
    except (TypeError, ValueError):
        raise ParameterError(f"{name} must be a real number, got {value!r}") from None
    if not np.isfinite(number):
        raise NonFiniteError(f"{name} must be finite, got {number}")
    return number
