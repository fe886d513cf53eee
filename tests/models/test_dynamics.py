"""Prior models: numeric vs symbolic vs batched, Jacobians vs finite differences, bad input."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from safempc.models.dynamics import LinearModel, NonlinearModel
from safempc.models.exceptions import DimensionError, NonFiniteError, ParameterError

DT = 0.1
A = np.array([[1.0, 0.1, 0.0], [0.2, 0.9, 0.1], [0.0, -0.3, 1.1]])
B = np.array([[0.0, 1.0], [0.5, 0.0], [1.0, -1.0]])


def _pendulum_euler(x: ca.SX, u: ca.SX) -> ca.SX:
    return ca.vertcat(x[0] + DT * x[1], x[1] + DT * (ca.sin(x[0]) - 0.1 * x[1] + u[0] ** 3))


def _pendulum_euler_numpy(x: np.ndarray, u: np.ndarray) -> np.ndarray:
    return np.array([x[0] + DT * x[1], x[1] + DT * (np.sin(x[0]) - 0.1 * x[1] + u[0] ** 3)])


def _nonlinear() -> NonlinearModel:
    return NonlinearModel(_pendulum_euler, 2, 1, gradient_lipschitz=[0.0, 0.5])


def _finite_difference(function, point: np.ndarray, eps: float = 1e-6) -> np.ndarray:
    columns = [(function(point + eps * e) - function(point - eps * e)) / (2 * eps)
               for e in np.eye(point.size)]
    return np.column_stack(columns)


def _symbolic_value(model, x: np.ndarray, u: np.ndarray, kind=ca.SX) -> np.ndarray:
    xs, us = kind.sym("x", model.n_x), kind.sym("u", model.n_u)
    function = ca.Function("h", [xs, us], [model.symbolic(xs, us)])
    return np.asarray(function(x, u)).ravel()


def test_linear_model_numeric_symbolic_and_batched_agree() -> None:
    model = LinearModel(A, B)
    rng = np.random.default_rng(0)
    xs, us = rng.normal(size=(7, 3)), rng.normal(size=(7, 2))
    batched = model(xs, us)
    assert batched.shape == (7, 3)
    for x, u, out in zip(xs, us, batched):
        np.testing.assert_allclose(model(x, u), A @ x + B @ u, rtol=0, atol=1e-14)
        np.testing.assert_allclose(out, A @ x + B @ u, rtol=0, atol=1e-14)
        np.testing.assert_allclose(_symbolic_value(model, x, u), A @ x + B @ u, atol=1e-14)
        np.testing.assert_allclose(_symbolic_value(model, x, u, ca.MX), A @ x + B @ u,
                                   atol=1e-14)


def test_linear_model_jacobians_and_lipschitz() -> None:
    model = LinearModel(A, B)
    A_out, B_out = model.jacobians(np.ones(3), np.zeros(2))
    np.testing.assert_array_equal(A_out, A)
    np.testing.assert_array_equal(B_out, B)
    np.testing.assert_array_equal(model.gradient_lipschitz, np.zeros(3))
    assert (model.n_x, model.n_u) == (3, 2)
    A_sym, B_sym = model.symbolic_jacobians(ca.DM(np.ones(3)), ca.DM(np.zeros(2)))
    np.testing.assert_array_equal(np.asarray(ca.DM(A_sym)), A)
    np.testing.assert_array_equal(np.asarray(ca.DM(B_sym)), B)


def test_linear_model_matrices_are_read_only() -> None:
    model = LinearModel(A, B)
    with pytest.raises(ValueError):
        model.A[0, 0] = 5.0


@settings(max_examples=30, deadline=None)
@given(x0=st.floats(-3, 3), x1=st.floats(-3, 3), u=st.floats(-2, 2))
def test_nonlinear_model_numeric_symbolic_and_closed_form_agree(x0: float, x1: float,
                                                                u: float) -> None:
    model = _nonlinear()
    x, uv = np.array([x0, x1]), np.array([u])
    expected = _pendulum_euler_numpy(x, uv)
    np.testing.assert_allclose(model(x, uv), expected, rtol=0, atol=1e-13)
    np.testing.assert_allclose(_symbolic_value(model, x, uv), expected, rtol=0, atol=1e-13)


def test_nonlinear_model_batched_matches_loop() -> None:
    model = _nonlinear()
    rng = np.random.default_rng(1)
    xs, us = rng.normal(size=(9, 2)), rng.normal(size=(9, 1))
    batched = model(xs, us)
    assert batched.shape == (9, 2)
    for x, u, out in zip(xs, us, batched):
        np.testing.assert_allclose(out, _pendulum_euler_numpy(x, u), atol=1e-13)


@settings(max_examples=30, deadline=None)
@given(x0=st.floats(-3, 3), x1=st.floats(-3, 3), u=st.floats(-2, 2))
def test_nonlinear_model_jacobians_match_finite_differences(x0: float, x1: float,
                                                            u: float) -> None:
    model = _nonlinear()
    x, uv = np.array([x0, x1]), np.array([u])
    A_out, B_out = model.jacobians(x, uv)
    A_fd = _finite_difference(lambda z: _pendulum_euler_numpy(z, uv), x)
    B_fd = _finite_difference(lambda v: _pendulum_euler_numpy(x, v), uv)
    np.testing.assert_allclose(A_out, A_fd, atol=1e-7)
    np.testing.assert_allclose(B_out, B_fd, atol=1e-7)
    # The closed form of the hand-derived Jacobian, independent of CasADi.
    np.testing.assert_allclose(A_out, [[1.0, DT], [DT * np.cos(x0), 1.0 - 0.1 * DT]],
                               atol=1e-14)
    np.testing.assert_allclose(B_out, [[0.0], [3.0 * DT * u ** 2]], atol=1e-14)


def test_nonlinear_model_stores_lipschitz_constants() -> None:
    np.testing.assert_array_equal(_nonlinear().gradient_lipschitz, [0.0, 0.5])


@pytest.mark.parametrize("A_bad, B_bad, error, name", [
    (np.ones((2, 3)), np.ones((2, 1)), DimensionError, "A"),
    (np.eye(2), np.ones((3, 1)), DimensionError, "B"),
    (np.array([[np.nan, 0.0], [0.0, 1.0]]), np.ones((2, 1)), NonFiniteError, "A"),
    (np.eye(2), np.array([[np.inf], [0.0]]), NonFiniteError, "B"),
    (np.ones(2), np.ones((2, 1)), DimensionError, "A"),
])
def test_linear_model_bad_matrices(A_bad: np.ndarray, B_bad: np.ndarray, error: type,
                                   name: str) -> None:
    with pytest.raises(error, match=name):
        LinearModel(A_bad, B_bad)


@pytest.mark.parametrize("x, u, error, name", [
    (np.zeros(2), np.zeros(2), DimensionError, "x"),
    (np.zeros(3), np.zeros(3), DimensionError, "u"),
    (np.zeros((4, 3)), np.zeros((5, 2)), DimensionError, "u"),
    (np.array([0.0, np.nan, 0.0]), np.zeros(2), NonFiniteError, "x"),
    (np.zeros(3), np.array([np.inf, 0.0]), NonFiniteError, "u"),
])
def test_prior_evaluation_bad_input(x: np.ndarray, u: np.ndarray, error: type,
                                    name: str) -> None:
    model = LinearModel(A, B)
    with pytest.raises(error, match=name):
        model(x, u)
    nonlinear = _nonlinear()
    with pytest.raises(DimensionError):
        nonlinear(np.zeros(5), np.zeros(1))


def test_jacobians_bad_input() -> None:
    with pytest.raises(DimensionError, match="x"):
        LinearModel(A, B).jacobians(np.zeros(2), np.zeros(2))
    with pytest.raises(NonFiniteError, match="u"):
        _nonlinear().jacobians(np.zeros(2), np.array([np.nan]))


def test_nonlinear_model_bad_construction() -> None:
    with pytest.raises(DimensionError, match="function must return"):
        NonlinearModel(lambda x, u: ca.vertcat(x, u), 2, 1, gradient_lipschitz=[0, 0])
    with pytest.raises(ParameterError, match="gradient_lipschitz"):
        NonlinearModel(_pendulum_euler, 2, 1, gradient_lipschitz=[-1.0, 0.0])
    with pytest.raises(DimensionError, match="gradient_lipschitz"):
        NonlinearModel(_pendulum_euler, 2, 1, gradient_lipschitz=[1.0, 0.0, 0.0])
    with pytest.raises(DimensionError, match="n_x"):
        NonlinearModel(_pendulum_euler, 0, 1, gradient_lipschitz=[])
    with pytest.raises(DimensionError, match="n_x must be an integer >= 1, got 2.7"):
        NonlinearModel(_pendulum_euler, 2.7, 1, gradient_lipschitz=[0.0, 0.0])   # not 2


def test_a_nonlinear_subclass_without_gradient_lipschitz_is_refused() -> None:
    """The curvature of h enters the safety tube; a user subclass of PriorModel that
    forgets it used to get 0 silently. Only an affine h may leave it out."""
    from safempc.models.dynamics import PriorModel

    class Pendulum(PriorModel):
        def __init__(self) -> None:
            super().__init__(2, 1)

        def symbolic(self, x, u):
            return ca.vertcat(x[0] + 0.1 * x[1], x[1] + 0.1 * ca.sin(x[0]) + 0.1 * u)

    class Shifted(PriorModel):
        def __init__(self) -> None:
            super().__init__(2, 1)

        def symbolic(self, x, u):
            return ca.vertcat(x[0] + 0.1 * x[1] + 1.0, 2.0 * x[1] - u)

    with pytest.raises(ParameterError, match="Pendulum is not affine.*gradient_lipschitz"):
        Pendulum()
    np.testing.assert_array_equal(Shifted().gradient_lipschitz, [0.0, 0.0])
