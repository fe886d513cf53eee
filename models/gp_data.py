"""The GP's training data: residual targets from observed transitions, and the data's
spacing that bounds the fitted lengthscales from below (:data:`LENGTHSCALE_FLOOR`)."""

from __future__ import annotations

from typing import Callable

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ._validation import as_array
from .exceptions import DimensionError

__all__ = ["LENGTHSCALE_FLOOR", "data_spacing", "residual_data"]

LENGTHSCALE_FLOOR = 2.0
"""Default of :attr:`safempc.SetupRecipe.lengthscale_floor` (the experiments' and the
demo's hyperparameter fit): every fitted lengthscale is at least twice the data's
spacing along its input (:func:`data_spacing`). Chosen by held-out log likelihood
(``experiments/diagnostics/gp_calibration.py`` on the experiments' pendulum and cart-pole
setups, six seeds, held-out transitions near the initial data and over the safe set; the
rows are kept in ``experiments/recorded/gp-calibration/``): the best mean over both plants
of no bound, floors of 0.25, 0.5, 1, 2 and 4 spacings and a Gamma prior, and better than
the cart-pole's old clamp at 1 on every seed. A floor of 4 is ahead on the pendulum alone
(11.869 against 11.852) and behind on the cart-pole (14.514 against 14.875)."""


def data_spacing(inputs: ArrayLike) -> NDArray[np.float64]:
    """The data's spacing along each input: ``(max_d - min_d) / N^(1/d)``.

    The side of the cell per point if the ``N`` points filled their bounding box as a
    regular grid in ``d`` dimensions; a lengthscale far below it lets the GP explain
    noise by wiggles between neighbouring points.

    Parameters
    ----------
    inputs : array_like, shape (N, d)
        The (mapped) kernel inputs, ``N >= 1``.

    Returns
    -------
    ndarray, shape (d,)
        Zero along inputs that do not vary.
    """
    X = as_array(inputs, "inputs", ndim=2)
    if X.shape[0] < 1:
        raise DimensionError("inputs must hold at least one point")
    return (X.max(axis=0) - X.min(axis=0)) / X.shape[0] ** (1.0 / X.shape[1])


def residual_data(states: ArrayLike, inputs: ArrayLike, next_states: ArrayLike,
                  prior: Callable[[NDArray[np.float64], NDArray[np.float64]], ArrayLike]
                  ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Training data ``(Z, Y)`` of the residual from observed transitions.

    Parameters
    ----------
    states : array_like, shape (N, n_x)
    inputs : array_like, shape (N, n_u)
    next_states : array_like, shape (N, n_x)
    prior : callable
        Batched prior ``h(X, U) -> X_next``, shape (N, n_x) (e.g. a
        :class:`safempc.models.dynamics.PriorModel`).

    Returns
    -------
    Z : ndarray, shape (N, n_x + n_u)
        ``(x, u)`` per row.
    Y : ndarray, shape (N, n_x)
        ``x_next - h(x, u)`` per row.
    """
    X = as_array(states, "states", ndim=2)
    U = as_array(inputs, "inputs", shape=(X.shape[0], None))
    X_next = as_array(next_states, "next_states", shape=X.shape)
    predicted = as_array(prior(X, U), "prior(states, inputs)", shape=X.shape)
    return np.hstack([X, U]), X_next - predicted
