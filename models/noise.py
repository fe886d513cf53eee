"""A high-probability bound of a plant's Gaussian process noise, for the tube.

The plants add ``w ~ N(0, diag(s^2))`` to every step (:meth:`Plant.step` with a
generator). A tube that is to cover what the plant does must bound ``w``; Gaussian noise
is unbounded, so the bound holds with a stated probability. For ``steps`` independent
draws the ellipsoid

    E(0, W),  W = c diag(s^2),  c = the chi-square(m) quantile at q = p^(1 / steps),
    m = #{i : s_i > 0},

holds each draw with probability exactly ``q`` (``sum_{s_i > 0} (w_i / s_i)^2`` is
chi-square with ``m`` degrees of freedom; the other coordinates are exactly zero) and all
``steps`` draws with probability exactly ``p``.
``W`` is the ``noise_shape`` of :class:`safempc.SafeMPCConfig`, the set an ellipsoid tube
adds.

A zonotope tube adds a box, and the box need not be the ellipsoid's bounding box
``|w_i| <= sqrt(c) s_i``. The coordinates of ``w`` are independent, so the box

    |w_i| <= r s_i,  r = Phi^{-1}((1 + q^(1/m)) / 2),  m = #{i : s_i > 0},

holds each of the ``m`` noisy coordinates with probability ``q^(1/m)``, a draw with
probability exactly ``q`` and all ``steps`` draws with probability exactly ``p`` (with
``m = 0``, no noise, it holds always). It is narrower than the ellipsoid's bounding box
whenever ``n_x >= 2`` (that box holds a draw with a probability above ``q``):
``r = 4.05`` against ``sqrt(c) = 4.69`` at ``p = 0.99`` over 50 steps with 4 states,
14 % narrower. That box is ``noise_box`` of :class:`safempc.SafeMPCConfig`. Coordinates with
``s_i = 0`` get no width in either set (that draw is exactly zero).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.stats import chi2, norm

from ._validation import as_matrix, as_vector, check_nonnegative, check_symmetric_psd
from .exceptions import DimensionError, ParameterError

__all__ = ["NoiseBound", "gaussian_noise_bound", "check_noise_set", "noise_ellipsoid",
           "noise_half_widths"]


@dataclass(frozen=True, eq=False)
class NoiseBound:
    """What :func:`gaussian_noise_bound` returns.

    Attributes
    ----------
    shape : ndarray, shape (n_x, n_x)
        ``W``: every one of ``steps`` draws lies in ``E(0, W)`` with probability
        ``probability``.
    box : ndarray, shape (n_x,)
        Half-widths ``r s_i`` of the box that holds all ``steps`` draws with probability
        ``probability`` (module docstring); narrower than the ellipsoid's bounding box
        ``sqrt(W_ii)`` for ``n_x >= 2``.
    probability : float
        ``p``, over all ``steps`` draws.
    steps : int
    per_step : float
        ``q = p^(1 / steps)``, the probability of one draw.
    radius : float
        ``sqrt(c)``: the ellipsoid's semi-axes are ``radius * noise_std``.
    box_radius : float
        ``r``: the box is ``box_radius * noise_std``.
    """

    shape: NDArray[np.float64]
    box: NDArray[np.float64]
    probability: float
    steps: int
    per_step: float
    radius: float
    box_radius: float

    def contains(self, draws: ArrayLike) -> NDArray[np.bool_]:
        """Whether each draw lies in ``E(0, W)``.

        Parameters
        ----------
        draws : array_like, shape (..., n_x)

        Returns
        -------
        ndarray of bool, shape (...)
        """
        w = self._draws(draws)
        std = np.sqrt(np.diag(self.shape))
        scaled = np.divide(w, std, out=np.zeros_like(w), where=std > 0)
        # a zero-width coordinate must be exactly zero
        exact = np.all((std > 0) | (w == 0), axis=-1)
        return exact & (np.sum(scaled ** 2, axis=-1) <= 1.0 + 1e-12)

    def for_tube(self, tube: str) -> dict[str, NDArray[np.float64]]:
        """The :class:`safempc.SafeMPCConfig` field of this bound for a tube: ``noise_box``
        for ``"zonotope"`` (the narrower box), ``noise_shape`` for ``"ellipsoid"``.

        Parameters
        ----------
        tube : {"ellipsoid", "zonotope"}

        Returns
        -------
        dict
            ``{"noise_box": box}`` or ``{"noise_shape": shape}``, to pass as keywords.

        Raises
        ------
        ParameterError
            Another ``tube``.
        """
        if tube == "zonotope":
            return {"noise_box": self.box.copy()}
        if tube == "ellipsoid":
            return {"noise_shape": self.shape.copy()}
        raise ParameterError(f"tube must be 'ellipsoid' or 'zonotope', got {tube!r}")

    def in_box(self, draws: ArrayLike) -> NDArray[np.bool_]:
        """Whether each draw (shape (..., n_x)) lies in the box ``|w_i| <= box_i``; shape
        (...), as for :meth:`contains`."""
        return np.all(np.abs(self._draws(draws)) <= self.box, axis=-1)

    def _draws(self, draws: ArrayLike) -> NDArray[np.float64]:
        """``draws`` as floats of shape (..., n_x): a shorter last axis would broadcast."""
        w = np.asarray(draws, dtype=float)
        if w.ndim == 0 or w.shape[-1] != self.box.shape[0]:
            raise DimensionError(f"draws must have shape (..., {self.box.shape[0]}), got "
                                 f"{w.shape}")
        return w


def gaussian_noise_bound(noise_std: ArrayLike, probability: float, steps: int) -> NoiseBound:
    """The ellipsoid and the box that each hold ``steps`` draws of
    ``N(0, diag(noise_std^2))`` with probability ``probability`` (module docstring).

    Parameters
    ----------
    noise_std : array_like, shape (n_x,)
        Per state, >= 0 (e.g. :attr:`Plant.noise_std`).
    probability : float
        In (0, 1).
    steps : int
        Draws the bound must hold for together (e.g. an episode's length), >= 1.

    Returns
    -------
    NoiseBound

    Raises
    ------
    ParameterError
        ``probability`` outside (0, 1), ``steps`` < 1 or a negative ``noise_std``.
    """
    std = as_vector(noise_std, "noise_std")
    if std.size == 0:
        raise DimensionError("noise_std must hold one standard deviation per state, got none")
    for value in std:
        check_nonnegative(value, "noise_std")
    if isinstance(probability, (str, bytes, bool, np.bool_)):
        raise ParameterError(f"probability must be a number in (0, 1), got {probability!r}")
    p = float(probability)
    if not 0.0 < p < 1.0:
        raise ParameterError(f"probability must lie in (0, 1), got {probability!r}")
    if isinstance(steps, bool) or int(steps) != steps or steps < 1:
        raise ParameterError(f"steps must be an integer >= 1, got {steps!r}")
    per_step = p ** (1.0 / int(steps))
    # the tails 1 - q and 1 - q^(1/m) without cancellation
    noisy = _noisy(std)
    radius = float(np.sqrt(chi2.isf(-np.expm1(np.log(p) / int(steps)), df=noisy)))
    box_radius = float(norm.isf(-np.expm1(np.log(p) / (int(steps) * noisy)) / 2.0))
    shape = np.diag((radius * std) ** 2)
    return NoiseBound(shape=shape, box=box_radius * std, probability=p, steps=int(steps),
                      per_step=per_step, radius=radius, box_radius=box_radius)


def check_noise_set(noise_shape: ArrayLike | None, noise_box: ArrayLike | None, n_x: int
                    ) -> tuple[NDArray[np.float64] | None, NDArray[np.float64] | None]:
    """Validate a bound of additive noise, given as an ellipsoid ``E(0, W)`` or as a box
    ``|w_i| <= b_i``, not both.

    Parameters
    ----------
    noise_shape : array_like, shape (n_x, n_x), or None
        ``W``, symmetric positive semi-definite.
    noise_box : array_like, shape (n_x,), or None
        ``b``, finite and >= 0.
    n_x : int

    Returns
    -------
    (ndarray, shape (n_x, n_x), or None; ndarray, shape (n_x,), or None)
        The checked ``W`` and ``b``.

    Raises
    ------
    ParameterError
        Both are given, ``W`` is not symmetric PSD or ``b`` has a negative or non-finite
        entry.
    DimensionError
        A shape does not fit ``n_x``.
    """
    if noise_shape is not None and noise_box is not None:
        raise ParameterError("give the noise bound as noise_shape (an ellipsoid) or as "
                             "noise_box (a box), not both")
    shape = None if noise_shape is None else check_symmetric_psd(
        as_matrix(noise_shape, "noise_shape", n_x, n_x), "noise_shape")
    box = None
    if noise_box is not None:
        box = as_vector(noise_box, "noise_box", n_x).copy()   # not a view of the caller's
        if np.any(box < 0):
            raise ParameterError(f"noise_box must be >= 0, got {box.tolist()}")
    return shape, box


def noise_ellipsoid(noise_shape: NDArray[np.float64] | None,
                    noise_box: NDArray[np.float64] | None) -> NDArray[np.float64] | None:
    """The shape of an ellipsoid ``E(0, .)`` that contains the noise bound: ``noise_shape``
    itself, or for a box ``b`` with ``m`` positive entries ``m diag(b^2)`` (a point of the
    box has ``sum_{b_i > 0} (w_i / b_i)^2 <= m``); None without a bound. Arguments as
    returned by :func:`check_noise_set`."""
    if noise_box is None:
        return None if noise_shape is None else noise_shape.copy()
    return _noisy(noise_box) * np.diag(noise_box ** 2)


def noise_half_widths(noise_shape: NDArray[np.float64] | None,
                      noise_box: NDArray[np.float64] | None) -> NDArray[np.float64] | None:
    """Half-widths of a box ``|w_i| <= b_i`` that contains the noise bound: ``noise_box``
    itself, or the bounding box ``sqrt(W_ii)`` of ``E(0, W)``; None without a bound.
    Arguments as returned by :func:`check_noise_set`."""
    if noise_shape is None:
        return None if noise_box is None else noise_box.copy()
    return np.sqrt(np.maximum(np.diag(noise_shape), 0.0))


def _noisy(widths: NDArray[np.float64]) -> int:
    """``m``, the number of positive entries of ``widths`` (at least 1: with none the set
    is the point 0 whatever ``m``)."""
    return max(int(np.count_nonzero(widths > 0)), 1)
