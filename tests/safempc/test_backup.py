"""LQR backup: against scipy's DARE and the scalar closed form; saturation; bad input."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg
from hypothesis import given, settings
from hypothesis import strategies as st

from safempc.models.cartpole import CartPole
from safempc.models.pendulum import InvertedPendulum
from safempc.backup import LQRBackup
from safempc.exceptions import DimensionError, NonFiniteError, ParameterError

A2 = np.array([[1.0, 0.1], [0.0, 1.0]])
B2 = np.array([[0.005], [0.1]])
INF = np.array([np.inf])


@pytest.mark.parametrize("plant_type", [InvertedPendulum, CartPole])
def test_gain_and_cost_match_scipy_dare(plant_type: type) -> None:
    plant = plant_type()
    A, B = plant.linearize()
    Q, R = plant.default_lqr_weights
    backup = LQRBackup.for_plant(plant)
    P = scipy.linalg.solve_discrete_are(A, B, Q, R)
    K = -np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)
    np.testing.assert_allclose(backup.cost_to_go, P, rtol=1e-8)
    np.testing.assert_allclose(backup.gain, K, rtol=1e-8)
    eigenvalues = np.linalg.eigvals(A + B @ backup.gain)
    assert np.max(np.abs(eigenvalues)) < 1.0
    np.testing.assert_allclose(np.sort_complex(backup.closed_loop_eigenvalues),
                               np.sort_complex(eigenvalues), atol=1e-10)
    # The Riccati residual of the stored P vanishes.
    residual = A.T @ P @ A - P + Q + A.T @ P @ B @ backup.gain
    np.testing.assert_allclose(residual, 0.0, atol=1e-8 * np.abs(P).max())


@settings(max_examples=50, deadline=None)
@given(a=st.floats(-3.0, 3.0), b=st.floats(0.05, 3.0),
       q=st.floats(0.01, 10.0), r=st.floats(0.01, 10.0), sign=st.sampled_from([-1, 1]))
def test_scalar_lqr_matches_the_closed_form_root(a: float, b: float, q: float, r: float,
                                                 sign: int) -> None:
    # Scalar DARE: b^2 p^2 + (r (1 - a^2) - q b^2) p - q r = 0, take the positive root;
    # the gain is k = -a b p / (r + b^2 p).
    b = sign * b
    c = r * (1.0 - a ** 2) - q * b ** 2
    p = (-c + np.sqrt(c ** 2 + 4.0 * b ** 2 * q * r)) / (2.0 * b ** 2)
    k = -a * b * p / (r + b ** 2 * p)
    backup = LQRBackup([[a]], [[b]], [[q]], [[r]], -INF, INF)
    assert backup.cost_to_go[0, 0] == pytest.approx(p, rel=1e-7)
    assert backup.gain[0, 0] == pytest.approx(k, rel=1e-7, abs=1e-10)


def test_sign_convention_u_equals_K_x() -> None:
    backup = LQRBackup(A2, B2, np.eye(2), [[1.0]], -INF, INF)
    x = np.array([0.3, -0.2])
    np.testing.assert_allclose(backup(x), backup.gain @ x, rtol=1e-15)
    # Stabilising with u = K x, destabilising with the opposite sign.
    assert np.max(np.abs(np.linalg.eigvals(A2 + B2 @ backup.gain))) < 1.0
    assert np.max(np.abs(np.linalg.eigvals(A2 - B2 @ backup.gain))) > 1.0


def test_saturation_to_the_bounds_single_and_batched() -> None:
    backup = LQRBackup(A2, B2, np.eye(2), [[0.1]], [-1.0], [2.0])
    small = np.array([1e-3, 1e-3])
    np.testing.assert_allclose(backup(small), backup.gain @ small)
    np.testing.assert_array_equal(backup(np.array([100.0, 0.0])), [-1.0])
    np.testing.assert_array_equal(backup(np.array([-100.0, 0.0])), [2.0])
    batch = np.array([[100.0, 0.0], [-100.0, 0.0], [1e-3, 1e-3]])
    out = backup(batch)
    assert out.shape == (3, 1)
    np.testing.assert_allclose(out[:, 0], [-1.0, 2.0, (backup.gain @ small)[0]])


def test_for_plant_uses_true_linearisation_and_default_weights() -> None:
    plant = CartPole()
    A, B = plant.linearize()
    Q, R = plant.default_lqr_weights
    explicit = LQRBackup(A, B, Q, R, plant.input_lower, plant.input_upper)
    np.testing.assert_array_equal(LQRBackup.for_plant(plant).gain, explicit.gain)
    np.testing.assert_array_equal(Q, np.diag([2.0, 6.0, 12.0, 4.0]))
    np.testing.assert_array_equal(R, [[40.0]])
    other = LQRBackup.for_plant(plant, Q=np.eye(4), R=[[1.0]])
    assert not np.allclose(other.gain, explicit.gain)
    prior = LQRBackup(*plant.linearize(plant.prior_parameters), Q, R, [-4.0], [4.0])
    assert not np.allclose(prior.gain, explicit.gain)
    np.testing.assert_array_equal(InvertedPendulum.default_lqr_weights[0], np.diag([1, 2]))
    np.testing.assert_array_equal(InvertedPendulum.default_lqr_weights[1], [[20.0]])


def test_attributes_are_read_only() -> None:
    backup = LQRBackup(A2, B2, np.eye(2), [[1.0]], [-1.0], [1.0])
    with pytest.raises(ValueError):
        backup.gain[0, 0] = 0.0
    with pytest.raises(ValueError):
        backup.cost_to_go[0, 0] = 0.0


@pytest.mark.parametrize("kwargs, error, name", [
    (dict(A=np.ones((2, 3))), DimensionError, "A"),
    (dict(B=np.ones((3, 1))), DimensionError, "B"),
    (dict(Q=np.eye(3)), DimensionError, "Q"),
    (dict(R=np.eye(2)), DimensionError, "R"),
    (dict(A=np.array([[np.nan, 0.1], [0.0, 1.0]])), NonFiniteError, "A"),
    (dict(B=np.array([[np.inf], [0.1]])), NonFiniteError, "B"),
    (dict(Q=-np.eye(2)), ParameterError, "Q"),
    (dict(Q=np.array([[1.0, 0.5], [0.0, 1.0]])), ParameterError, "Q"),
    (dict(R=np.zeros((1, 1))), ParameterError, "R"),
    (dict(R=-np.ones((1, 1))), ParameterError, "R"),
    (dict(input_lower=[1.0], input_upper=[1.0]), ParameterError, "input_lower"),
    (dict(input_lower=[np.nan]), ParameterError, "NaN"),
    (dict(input_upper=[1.0, 2.0]), DimensionError, "input_upper"),
    (dict(A=np.diag([2.0, 0.5]), B=np.array([[0.0], [1.0]])), ParameterError, "stabilis"),
])
def test_bad_input_raises_naming_the_argument(kwargs: dict, error: type, name: str) -> None:
    arguments = dict(A=A2, B=B2, Q=np.eye(2), R=np.eye(1), input_lower=[-1.0],
                     input_upper=[1.0])
    arguments.update(kwargs)
    with pytest.raises(error, match=name):
        LQRBackup(**arguments)


def test_bad_state_raises() -> None:
    backup = LQRBackup(A2, B2, np.eye(2), [[1.0]], [-1.0], [1.0])
    with pytest.raises(DimensionError, match="x"):
        backup(np.zeros(3))
    with pytest.raises(DimensionError, match="x"):
        backup(np.zeros((4, 3)))
    with pytest.raises(NonFiniteError, match="x"):
        backup(np.array([np.nan, 0.0]))
