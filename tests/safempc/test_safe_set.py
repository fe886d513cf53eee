"""Safe-set verification (5.10): shipped sets pass, oversized ones fail, bad input."""

from __future__ import annotations

import numpy as np
import pytest

from safempc.models.cartpole import SAFE_SET_SOURCE_H, SAFE_SET_SOURCE_h, CartPole
from safempc.models.pendulum import InvertedPendulum, PendulumParameters
from safempc.backup import LQRBackup
from safempc.exceptions import DimensionError, ParameterError
from safempc.polytope import Polytope
from safempc.safe_set import SafeSetReport, largest_verified_scale, verify_safe_set


def _setup(plant) -> tuple[LQRBackup, Polytope, Polytope | None]:
    constraints = plant.state_constraints
    X = None if constraints is None else Polytope(*constraints, bounded=False)
    return LQRBackup.for_plant(plant), Polytope(*plant.safe_set), X


@pytest.mark.slow
@pytest.mark.parametrize("plant_type", [InvertedPendulum, CartPole])
def test_shipped_safe_sets_pass(plant_type: type, long_run: bool) -> None:
    plant = plant_type()
    backup, safe, X = _setup(plant)
    report = verify_safe_set(plant, backup, safe, X, n_samples=20000 if long_run else 1500,
                             rng=np.random.default_rng(11))
    assert isinstance(report, SafeSetReport)
    assert report.passed, report.failed_states
    assert report.n_left_constraints == 0 and report.n_not_converged == 0
    assert report.failed_states.shape == (0, plant.n_x)
    assert report.max_final_norm <= report.convergence_tol
    if X is not None:
        assert report.min_constraint_margin > 0.0


def test_source_cartpole_set_fails_at_its_corner() -> None:
    # The unscaled source set is not safe for this plant: from the corner
    # (2.6, 0.2, 0, 1) the cart overshoots x <= 3. Why the plant ships it scaled.
    plant = CartPole()
    backup, _, X = _setup(plant)
    source = Polytope(SAFE_SET_SOURCE_H, SAFE_SET_SOURCE_h)
    report = verify_safe_set(plant, backup, source, X, n_samples=200)
    assert not report.passed
    assert report.n_left_constraints >= 1
    corner = np.array([2.6, 0.2, 0.0, 1.0])
    assert np.any(np.all(np.isclose(report.failed_states, corner), axis=1))
    assert report.min_constraint_margin < 0.0


def test_oversized_cartpole_set_fails_by_leaving_the_constraints() -> None:
    plant = CartPole()
    backup, safe, X = _setup(plant)
    report = verify_safe_set(plant, backup, safe.scaled(3.0), X, n_samples=300)
    assert not report.passed
    assert report.n_left_constraints > 0.2 * report.n_checked
    assert report.n_not_converged >= report.n_left_constraints


def test_oversized_pendulum_set_fails_by_not_converging() -> None:
    # With the nominal mass the torque limit exceeds m g l and the saturated LQR brings
    # even a 40-fold set home; with m = 0.3 kg (m g l = 1.47 N m > 1 N m) the pendulum
    # falls from the set scaled by 6 and ends hanging, far from the origin.
    plant = InvertedPendulum(PendulumParameters(mass=0.3))
    backup, safe, _ = _setup(plant)
    assert verify_safe_set(plant, backup, safe, n_samples=300).passed
    report = verify_safe_set(plant, backup, safe.scaled(6.0), n_samples=300)
    assert not report.passed
    assert report.n_left_constraints == 0 and report.n_not_converged > 0
    assert report.max_final_norm > 1.0


def test_short_horizon_is_reported_as_not_converged() -> None:
    plant = InvertedPendulum()
    backup, safe, _ = _setup(plant)
    report = verify_safe_set(plant, backup, safe, n_samples=100, horizon=3)
    assert not report.passed and report.n_not_converged > 0
    np.testing.assert_array_equal(report.worst_state.shape, (2,))


def test_vertices_and_boundary_are_sampled() -> None:
    plant = InvertedPendulum()
    backup, safe, _ = _setup(plant)
    report = verify_safe_set(plant, backup, safe, n_samples=50, horizon=1)
    assert report.n_checked == 50 + 4
    # After one step nothing has converged: every start fails and is listed.
    starts = report.failed_states
    assert starts.shape == (54, 2)
    margins = safe.margins(starts).min(axis=1)
    assert np.all(margins >= -1e-12)
    assert np.sum(np.abs(margins) < 1e-9) >= 4 + 25          # vertices and ray ends
    for vertex in safe.vertices():
        assert np.any(np.all(np.isclose(starts, vertex), axis=1))


def test_largest_verified_scale_brackets_the_boundary() -> None:
    plant = InvertedPendulum(PendulumParameters(mass=0.3))
    backup, safe, _ = _setup(plant)
    options = dict(n_samples=150, horizon=200)
    scale = largest_verified_scale(plant, backup, safe, upper=8.0, iterations=4, **options)
    assert 1.0 <= scale < 6.0
    assert verify_safe_set(plant, backup, safe.scaled(scale), **options).passed
    assert not verify_safe_set(plant, backup, safe.scaled(scale + 0.5), **options).passed
    nominal = InvertedPendulum()
    assert largest_verified_scale(nominal, LQRBackup.for_plant(nominal), safe,
                                  n_samples=100) == 1.0


def test_bad_input_raises() -> None:
    plant = InvertedPendulum()
    backup, safe, _ = _setup(plant)
    box4 = Polytope.from_box(-np.ones(4), np.ones(4))
    with pytest.raises(DimensionError, match="safe_set"):
        verify_safe_set(plant, backup, box4)
    with pytest.raises(ParameterError, match="Polytope"):
        verify_safe_set(plant, backup, (safe.H, safe.h))
    with pytest.raises(ParameterError, match="bounded"):
        verify_safe_set(plant, backup, Polytope(np.array([[1.0, 0.0]]), np.array([1.0]),
                                                bounded=False))
    with pytest.raises(DimensionError, match="state_constraints"):
        verify_safe_set(plant, backup, safe, state_constraints=box4)
    with pytest.raises(ParameterError, match="n_samples"):
        verify_safe_set(plant, backup, safe, n_samples=0)
    with pytest.raises(ParameterError, match="horizon"):
        verify_safe_set(plant, backup, safe, horizon=2.5)
    with pytest.raises(ParameterError, match="convergence_tol"):
        verify_safe_set(plant, backup, safe, convergence_tol=0.0)
    with pytest.raises(DimensionError, match="backup"):
        verify_safe_set(CartPole(), backup, box4)
    with pytest.raises(ParameterError, match="upper"):
        largest_verified_scale(plant, backup, safe, upper=-1.0)
