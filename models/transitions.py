"""Gathering residual training data from a plant: random transitions and policy rollouts.

Both return ``(Z, Y)`` with ``Z = (x, u)`` per row and ``Y = x_next - h(x, u)``, the
targets of a residual model, for the prior ``h`` (default: the plant's own prior).
"""

from __future__ import annotations

from typing import Any, Callable

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ._validation import as_array, as_batch_inputs, as_vector, check_count, \
    check_nonnegative
from .gp import residual_data

__all__ = ["random_transitions", "policy_transitions"]

Array = NDArray[np.float64]


def random_transitions(plant: Any, half_widths: ArrayLike, n: int, rng: np.random.Generator,
                       prior: Callable[[Array, Array], Array] | None = None
                       ) -> tuple[Array, Array]:
    """Transitions from ``z = (x, u)`` drawn uniformly from the box ``+-half_widths``.

    Parameters
    ----------
    plant : safempc.models.plant.Plant
        Stepped with ``rng`` (so with its process noise).
    half_widths : array_like, shape (n_x + n_u,)
    n : int
    rng : numpy.random.Generator
    prior : callable, optional
        Batched ``h(X, U)``; default ``plant.prior()``.

    Returns
    -------
    Z : ndarray, shape (n, n_x + n_u)
    Y : ndarray, shape (n, n_x)
    """
    widths = as_vector(half_widths, "half_widths", plant.n_x + plant.n_u)
    Z = rng.uniform(-widths, widths, size=(check_count(n, "n"), widths.size))
    return _residuals(plant, Z[:, :plant.n_x], Z[:, plant.n_x:], rng, prior)


def policy_transitions(plant: Any, policy: Callable[[Array], Array], states: ArrayLike,
                       rng: np.random.Generator, excitation: float = 0.0,
                       prior: Callable[[Array, Array], Array] | None = None
                       ) -> tuple[Array, Array]:
    """One transition from each state under ``policy``, its inputs optionally dithered.

    Parameters
    ----------
    plant : safempc.models.plant.Plant
    policy : callable
        Batched ``u = policy(X)``, e.g. the backup controller: shape (N, n_u), or (N,)
        for one input.
    states : array_like, shape (N, n_x)
    rng : numpy.random.Generator
    excitation : float, default 0
        Uniform dither of the inputs, as a fraction of the plant's input bound, clipped
        to the bounds. A pure feedback ``u = K x`` puts every ``z`` on the subspace
        ``u = K x``, where a GP cannot tell the input's effect from the state's.
    prior : callable, optional
        Batched ``h(X, U)``; default ``plant.prior()``.

    Returns
    -------
    Z : ndarray, shape (N, n_x + n_u)
    Y : ndarray, shape (N, n_x)
    """
    X = as_array(states, "states", shape=(None, plant.n_x))
    scale = check_nonnegative(excitation, "excitation")
    U = as_batch_inputs(policy(X), X.shape[0], plant.n_u, "policy(states)")
    if scale > 0:
        U = plant.clip_input(U + scale * plant.input_upper
                             * rng.uniform(-1.0, 1.0, size=U.shape))
    return _residuals(plant, X, U, rng, prior)


def _residuals(plant: Any, X: Array, U: Array, rng: np.random.Generator,
               prior: Callable[[Array, Array], Array] | None) -> tuple[Array, Array]:
    return residual_data(X, U, plant.step(X, U, rng), plant.prior() if prior is None else prior)
