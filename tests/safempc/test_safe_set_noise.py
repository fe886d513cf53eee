"""Safe-set verification under the tube's noise bound: corners of its box at every step."""

from __future__ import annotations

import numpy as np
import pytest

from safempc.backup import LQRBackup
from safempc.exceptions import ParameterError
from safempc.models.cartpole import CartPole
from safempc.models.noise import gaussian_noise_bound
from safempc.models.pendulum import InvertedPendulum
from safempc.polytope import Polytope
from safempc.safe_set import verify_safe_set


def _pendulum() -> tuple[InvertedPendulum, LQRBackup, Polytope]:
    plant = InvertedPendulum()
    return plant, LQRBackup.for_plant(plant), Polytope(*plant.safe_set)


def test_zero_noise_needs_only_the_return_to_the_safe_set() -> None:
    plant, backup, safe = _pendulum()
    report = verify_safe_set(plant, backup, safe, n_samples=100, horizon=100,
                             noise_shape=np.zeros((2, 2)))
    assert report.passed and report.noise_box.tolist() == [0.0, 0.0]


def test_noise_corners_move_the_state() -> None:
    """A noise box far larger than the safe set: no trajectory can end inside it."""
    plant, backup, safe = _pendulum()
    report = verify_safe_set(plant, backup, safe, n_samples=50, horizon=5,
                             noise_shape=np.diag([4.0, 25.0]))
    assert not report.passed and report.n_not_converged == report.n_checked
    np.testing.assert_allclose(report.noise_box, [2.0, 5.0])


def test_cartpole_noise_check_catches_the_wall() -> None:
    """With the 99 %-over-50-steps box the shipped cart-pole set is not robustly safe for
    ten steps (the noise-free margin is 6 mm); without noise the same states pass."""
    plant = CartPole()
    backup = LQRBackup.for_plant(plant)
    safe, X = Polytope(*plant.safe_set), Polytope(*plant.state_constraints, bounded=False)
    bound = gaussian_noise_bound(plant.noise_std, 0.99, 50)
    noisy = verify_safe_set(plant, backup, safe, X, n_samples=300, horizon=10,
                            noise_shape=bound.shape, rng=np.random.default_rng(2))
    assert noisy.n_left_constraints > 0 and noisy.min_constraint_margin < 0
    clean = verify_safe_set(plant, backup, safe, X, n_samples=300, horizon=10,
                            rng=np.random.default_rng(2))
    assert clean.n_left_constraints == 0


def test_bad_noise_shape_is_named() -> None:
    plant, backup, safe = _pendulum()
    with pytest.raises(ParameterError, match="noise_shape"):
        verify_safe_set(plant, backup, safe, n_samples=10, noise_shape=np.diag([1.0, -1.0]))
