"""Residual training data from random transitions and policy rollouts."""

from __future__ import annotations

import numpy as np
import pytest

from safempc.models.exceptions import DimensionError, ParameterError
from safempc.models.pendulum import InvertedPendulum
from safempc.models.transitions import policy_transitions, random_transitions


def test_random_transitions_are_residuals_of_the_prior_in_the_box() -> None:
    plant = InvertedPendulum()
    widths = np.array([0.6, 2.5, 1.0])
    Z, Y = random_transitions(plant, widths, 50, np.random.default_rng(0))
    assert Z.shape == (50, 3) and Y.shape == (50, 2)
    assert np.all(np.abs(Z) <= widths)
    X, U = Z[:, :2], Z[:, 2:]
    # Without noise the targets are exactly f - h (same draws, noise-free plant).
    Z0, Y0 = random_transitions(InvertedPendulum(noise_std=(0.0, 0.0)), widths, 50,
                                np.random.default_rng(0))
    np.testing.assert_array_equal(Z0, Z)
    np.testing.assert_allclose(Y0, plant.step(X, U) - plant.prior()(X, U), atol=1e-15)


def test_policy_transitions_dither_and_clip() -> None:
    plant = InvertedPendulum(noise_std=(0.0, 0.0))
    states = np.random.default_rng(1).uniform(-0.4, 0.4, size=(200, 2))

    def policy(X):
        return X @ np.array([[-5.0], [-1.0]])   # saturates often

    Z, _ = policy_transitions(plant, policy, states, np.random.default_rng(2))
    np.testing.assert_allclose(Z[:, 2:], policy(states))  # no dither: the policy itself
    Z, _ = policy_transitions(plant, policy, states, np.random.default_rng(2), 0.3)
    assert np.all(np.abs(Z[:, 2:]) <= 1.0)                 # clipped to the input bound
    inner = np.abs(policy(states)[:, 0]) < 0.7             # where no clipping can occur
    dither = (Z[:, 2:] - policy(states))[inner, 0]
    assert inner.sum() > 20
    assert np.max(np.abs(dither)) <= 0.3 + 1e-12
    assert np.max(np.abs(dither)) > 0.2                    # uniform on +-0.3: not zero


def test_bad_input() -> None:
    plant = InvertedPendulum()
    rng = np.random.default_rng(0)
    with pytest.raises(DimensionError, match="half_widths"):
        random_transitions(plant, [1.0, 1.0], 5, rng)
    with pytest.raises(ParameterError, match="n"):
        random_transitions(plant, [1.0, 1.0, 1.0], 0, rng)
    with pytest.raises(DimensionError, match="states"):
        policy_transitions(plant, lambda X: X[:, :1], np.zeros((3, 3)), rng)
    with pytest.raises(ParameterError, match="excitation"):
        policy_transitions(plant, lambda X: X[:, :1], np.zeros((3, 2)), rng, -0.1)
