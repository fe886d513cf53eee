"""Safe-set verification under the tube's noise bound: corners of its box at every step."""

from __future__ import annotations

import numpy as np
import pytest

from safempc.backup import LQRBackup
from safempc.exceptions import DimensionError, ParameterError
from safempc.models.cartpole import CartPole
from safempc.models.noise import gaussian_noise_bound
from safempc.models.pendulum import InvertedPendulum
from safempc.polytope import Polytope
from safempc.safe_set import largest_noise_robust_scale, noise_exit_shares, verify_safe_set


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


class _ScalarPlant:
    """``x+ = a x + b + u + std w``, batched, as ``Plant.step`` is."""

    n_x = 1

    def __init__(self, a: float, b: float, std: float) -> None:
        self.a, self.b, self.std = a, b, std

    def step(self, x, u, rng=None):
        x_next = self.a * np.asarray(x) + self.b + np.asarray(u)
        if rng is not None:
            x_next = x_next + self.std * rng.standard_normal(x_next.shape)
        return x_next


_BELOW_ONE = Polytope(np.array([[1.0]]), np.array([1.0]), bounded=False)   # x <= 1


def test_noise_exit_share_is_the_gaussian_tail_on_a_known_case() -> None:
    """One step of ``x+ = x / 2 + 0.5 w`` from 0.4 leaves x <= 1 iff w > 1.6; from 0.9
    (below 1, so starting inside) iff w > 1.1. The noise-free run's smallest margin is its
    start's."""
    from scipy.stats import norm

    report = noise_exit_shares(_ScalarPlant(0.5, 0.0, 0.5), np.zeros_like, _BELOW_ONE, 1,
                               starts=[[0.4], [0.9]], runs=40_000,
                               rng=np.random.default_rng(1))
    np.testing.assert_allclose(report.exit_shares, norm.sf([1.6, 1.1]), atol=0.005)
    np.testing.assert_allclose(report.noise_free_margins, [0.6, 0.1], atol=1e-12)
    assert report.worst == report.exit_shares[1] and 0 < report.standard_error < 0.003


def test_noise_exit_share_counts_a_run_once_and_a_start_outside_as_left() -> None:
    """A drift of 0.3 per step from 0.5 crosses x = 1 at step 2 without noise: every run
    leaves (counted once, share 1) and the margin is 1 - 1.4; a start outside has left."""
    report = noise_exit_shares(_ScalarPlant(1.0, 0.3, 1e-9), np.zeros_like, _BELOW_ONE, 3,
                               starts=[[0.5], [1.5]], runs=10)
    assert report.exit_shares.tolist() == [1.0, 1.0]
    np.testing.assert_allclose(report.noise_free_margins, [1.0 - 1.4, 1.0 - 2.4])


def test_noise_exit_shares_without_noise_agree_with_the_noise_free_margin() -> None:
    """Cross-check on the cart-pole with its noise switched off: a start's runs all leave
    X exactly when its noise-free run does (the oversized source set has both kinds)."""
    plant = CartPole(noise_std=np.zeros(4))
    backup = LQRBackup.for_plant(plant)
    X = Polytope(*plant.state_constraints, bounded=False)
    H, h = plant.safe_set
    report = noise_exit_shares(plant, backup, X, 60, safe_set=Polytope(H, 1.3 * h),
                               n_samples=150, runs=2, rng=np.random.default_rng(3))
    left = report.noise_free_margins < 0
    assert 0 < left.sum() < left.size
    np.testing.assert_array_equal(report.exit_shares, left.astype(float))


def test_noise_exit_shares_bad_input_is_named() -> None:
    plant = CartPole()
    backup = LQRBackup.for_plant(plant)
    X = Polytope(*plant.state_constraints, bounded=False)
    with pytest.raises(ParameterError, match="steps"):
        noise_exit_shares(plant, backup, X, 0, starts=np.zeros((1, 4)))
    with pytest.raises(ParameterError, match="exactly one of starts and a safe_set"):
        noise_exit_shares(plant, backup, X, 5)
    with pytest.raises(ParameterError, match="exactly one of starts and a safe_set"):
        noise_exit_shares(plant, backup, X, 5, starts=np.zeros((1, 4)),
                          safe_set=Polytope(*plant.safe_set))
    with pytest.raises(ParameterError, match="safe_set must be a Polytope of dimension 4"):
        noise_exit_shares(plant, backup, X, 5, safe_set=_BELOW_ONE)
    with pytest.raises(DimensionError, match="state_constraints"):
        noise_exit_shares(plant, backup, _BELOW_ONE, 5, starts=np.zeros((1, 4)))


class _PlanePlant(_ScalarPlant):
    """The same law in each of two coordinates (the safe set's vertices need 2-D)."""

    n_x = 2


def test_largest_noise_robust_scale_is_the_gaussian_quantile_on_a_known_case() -> None:
    """One step of ``x+ = x / 2 + 0.5 w`` from a corner of [-s, s]^2 with x_1 = s leaves
    x_1 <= 1 with probability ``P(w > 2 - s)``; a 5 % cap gives ``s = 2 - z_0.95 = 0.355``
    (the Monte Carlo error of 50,000 runs moves it by about 0.01)."""
    from scipy.stats import norm

    X = Polytope(np.array([[1.0, 0.0]]), np.array([1.0]), bounded=False)
    square = Polytope.from_box([-1.0, -1.0], [1.0, 1.0])
    scale = largest_noise_robust_scale(_PlanePlant(0.5, 0.0, 0.5), np.zeros_like, square,
                                       X, 1, 0.05, iterations=10, n_samples=2,
                                       runs=50_000)
    np.testing.assert_allclose(scale, 2.0 - norm.isf(0.05), atol=0.03)
    # a set that passes as it is comes back unscaled
    assert largest_noise_robust_scale(_PlanePlant(0.5, 0.0, 1e-3), np.zeros_like, square,
                                      X, 1, 0.01, n_samples=2, runs=100) == 1.0
    with pytest.raises(ParameterError, match="max_exit_share"):
        largest_noise_robust_scale(_PlanePlant(0.5, 0.0, 0.5), np.zeros_like, square, X,
                                   1, 1.0)
