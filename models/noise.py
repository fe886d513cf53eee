"""A high-probability bound of a plant's Gaussian process noise, for the tube.

The plants add ``w ~ N(0, diag(s^2))`` to every step (:meth:`Plant.step` with a
generator). A tube that is to cover what the plant does must bound ``w``; Gaussian noise
is unbounded, so the bound holds with a stated probability. For ``steps`` independent
draws the ellipsoid

    E(0, W),  W = c diag(s^2),  c = the chi-square(n_x) quantile at q = p^(1 / steps),

holds each draw with probability exactly ``q`` (``w^T diag(s^2)^{-1} w`` is chi-square
with ``n_x`` degrees of freedom) and all ``steps`` draws with probability exactly ``p``.
Its bounding box ``|w_i| <= sqrt(c) s_i`` (what a zonotope tube adds) holds them at least
as often. ``W`` is the ``noise_shape`` of :class:`safempc.SafeMPCConfig`. Coordinates with
``s_i = 0`` get no width (that draw is exactly zero).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.stats import chi2

from ._validation import as_vector, check_nonnegative
from .exceptions import ParameterError

__all__ = ["NoiseBound", "gaussian_noise_bound"]


@dataclass(frozen=True, eq=False)
class NoiseBound:
    """What :func:`gaussian_noise_bound` returns.

    Attributes
    ----------
    shape : ndarray, shape (n_x, n_x)
        ``W``: every one of ``steps`` draws lies in ``E(0, W)`` with probability
        ``probability``.
    box : ndarray, shape (n_x,)
        Half-widths ``sqrt(W_ii)`` of the ellipsoid's bounding box.
    probability : float
        ``p``, over all ``steps`` draws.
    steps : int
    per_step : float
        ``q = p^(1 / steps)``, the probability of one draw.
    radius : float
        ``sqrt(c)``: the box is ``radius * noise_std``.
    """

    shape: NDArray[np.float64]
    box: NDArray[np.float64]
    probability: float
    steps: int
    per_step: float
    radius: float

    def contains(self, draws: ArrayLike) -> NDArray[np.bool_]:
        """Whether each draw lies in ``E(0, W)``.

        Parameters
        ----------
        draws : array_like, shape (..., n_x)

        Returns
        -------
        ndarray of bool, shape (...)
        """
        w = np.asarray(draws, dtype=float)
        std = np.sqrt(np.diag(self.shape))
        scaled = np.divide(w, std, out=np.zeros_like(w), where=std > 0)
        # a zero-width coordinate must be exactly zero
        exact = np.all((std > 0) | (w == 0), axis=-1)
        return exact & (np.sum(scaled ** 2, axis=-1) <= 1.0 + 1e-12)


def gaussian_noise_bound(noise_std: ArrayLike, probability: float, steps: int) -> NoiseBound:
    """The ellipsoid that holds ``steps`` draws of ``N(0, diag(noise_std^2))`` with
    probability ``probability`` (module docstring).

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
    for value in std:
        check_nonnegative(value, "noise_std")
    p = float(probability)
    if not 0.0 < p < 1.0:
        raise ParameterError(f"probability must lie in (0, 1), got {probability!r}")
    if isinstance(steps, bool) or int(steps) != steps or steps < 1:
        raise ParameterError(f"steps must be an integer >= 1, got {steps!r}")
    per_step = p ** (1.0 / int(steps))
    # the tail 1 - q without cancellation
    radius = float(np.sqrt(chi2.isf(-np.expm1(np.log(p) / int(steps)), df=std.size)))
    shape = np.diag((radius * std) ** 2)
    return NoiseBound(shape=shape, box=radius * std, probability=p, steps=int(steps),
                      per_step=per_step, radius=radius)
