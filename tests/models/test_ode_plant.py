"""A user's own plant from one vector field (Plant.from_ode / ODEPlant)."""

from __future__ import annotations

import warnings

import casadi as ca
import numpy as np
import pytest
from scipy.integrate import solve_ivp

import safempc as sm
from safempc.models.exceptions import DimensionError, ParameterError
from safempc.models.ode_plant import ODEPlant
from safempc.models.plant import Plant


def van_der_pol(x, u, p):
    return [x[1], p["mu"] * (1 - x[0] ** 2) * x[1] - x[0] + ca.tanh(u[0])]


def make(**options) -> ODEPlant:
    settings = dict(input_lower=[-1.0], input_upper=[1.0], parameters={"mu": 1.5},
                    substeps=10)
    settings.update(options)
    return Plant.from_ode(van_der_pol, 2, 1, 0.1, **settings)


def test_the_step_integrates_the_vector_field() -> None:
    plant = make()
    x0, u = np.array([0.7, -0.3]), np.array([0.4])
    exact = solve_ivp(lambda t, x: [x[1], 1.5 * (1 - x[0] ** 2) * x[1] - x[0] + np.tanh(0.4)],
                      (0.0, 0.1), x0, rtol=1e-12, atol=1e-12).y[:, -1]
    np.testing.assert_allclose(plant.step(x0, u), exact, atol=1e-9)
    batch = plant.step(np.stack([x0, -x0]), np.stack([u, -u]))
    np.testing.assert_array_equal(batch[0], plant.step(x0, u))
    np.testing.assert_array_equal(batch[1], plant.step(-x0, -u))
    symbolic = ca.Function("s", [x := ca.SX.sym("x", 2), v := ca.SX.sym("u", 1)],
                           [plant.step_symbolic(x, v)])
    np.testing.assert_allclose(np.asarray(symbolic(x0, u)).ravel(), plant.step(x0, u),
                               atol=1e-14)


def test_the_jacobian_is_automatic_and_agrees_with_finite_differences() -> None:
    plant = make()
    rng = np.random.default_rng(0)
    for _ in range(5):
        x, u = rng.normal(size=2), rng.normal(size=1)
        A, B = plant.continuous_jacobian(x, u)
        eps = 1e-6
        A_fd = np.column_stack([(plant.continuous(x + eps * e, u)
                                 - plant.continuous(x - eps * e, u)) / (2 * eps)
                                for e in np.eye(2)])
        B_fd = ((plant.continuous(x, u + eps) - plant.continuous(x, u - eps)) / (2 * eps))
        np.testing.assert_allclose(A, A_fd, atol=1e-7)
        np.testing.assert_allclose(B, B_fd[:, None], atol=1e-7)
        # the closed form, for a known answer
        np.testing.assert_allclose(A, [[0, 1], [-3.0 * x[0] * x[1] - 1, 1.5 * (1 - x[0] ** 2)]],
                                   atol=1e-12)


def test_the_prior_linearises_with_the_prior_parameters() -> None:
    plant = make(prior_parameters={"mu": 0.5})
    A_c = np.array([[0.0, 1.0], [-1.0, 0.5]])
    B_c = np.array([[0.0], [1.0]])
    A_d, B_d = sm.models.plant.zoh_discretize(A_c, B_c, 0.1)
    prior = plant.prior()
    np.testing.assert_allclose(prior.A, A_d, atol=1e-12)
    np.testing.assert_allclose(prior.B, B_d, atol=1e-12)
    # without prior parameters the prior is the true linearisation
    np.testing.assert_allclose(make().prior().A,
                               sm.models.plant.zoh_discretize([[0, 1], [-1, 1.5]], B_c, 0.1)[0],
                               atol=1e-12)


def test_numpy_operations_are_traced_without_warnings() -> None:
    def field(x, u):
        return [x[1], np.tanh(x[0]) - np.sin(x[1]) + u[0]]
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        plant = Plant.from_ode(field, 2, 1, 0.05, input_lower=[-2], input_upper=[2])
        value = plant.continuous([0.3, 0.2], [0.1])
    np.testing.assert_allclose(value, [0.2, np.tanh(0.3) - np.sin(0.2) + 0.1], atol=1e-15)


def test_defaults_and_the_backup_work_on_a_user_plant() -> None:
    plant = make(safe_set=(np.vstack([np.eye(2), -np.eye(2)]), 0.5 * np.ones(4)))
    assert plant.state_names == ("x0", "x1") and plant.input_names == ("u0",)
    assert plant.state_constraints is None
    np.testing.assert_array_equal(plant.noise_std, [0.0, 0.0])
    backup = sm.LQRBackup.for_plant(plant)
    assert backup(np.array([0.1, 0.0])).shape == (1,)
    with pytest.raises(ParameterError, match="safe_set"):
        _ = make().safe_set


@pytest.mark.parametrize("field, n_x, error, match", [
    (lambda x, u: [x[1]], 2, DimensionError, "2 components"),
    (lambda x, u: [x[1], x[0], u[0]], 2, DimensionError, "2 components"),
    (lambda x, u: [x[1], x[5]], 2, ParameterError, "vector_field failed"),
    (lambda x, u: [x[1], ca.SX.sym("c")], 2, ParameterError, "other symbols"),
    ("not a function", 2, ParameterError, "callable"),
])
def test_a_wrong_vector_field_is_a_clear_error(field, n_x, error, match) -> None:
    with pytest.raises(error, match=match):
        Plant.from_ode(field, n_x, 1, 0.1, input_lower=[-1], input_upper=[1])


@pytest.mark.parametrize("options, error, match", [
    (dict(state_names=("a",)), DimensionError, "state_names"),
    (dict(input_lower=[1.0]), ParameterError, "input_lower"),
    (dict(lqr_weights=(np.eye(3), np.eye(1))), DimensionError, "lqr_weights"),
    (dict(noise_std=[0.1]), DimensionError, "noise_std"),
    (dict(substeps=0), ParameterError, "substeps"),
    (dict(safe_set=(np.eye(3), np.ones(3))), DimensionError, "safe_set"),
])
def test_bad_settings_name_the_argument(options, error, match) -> None:
    with pytest.raises(error, match=match):
        make(**options)


def test_a_subclass_must_declare_its_names_and_weights() -> None:
    class Bare(Plant):
        prior_parameters = None
        safe_set = None
        state_constraints = None

        def _vector_field(self, x, u, p, ops):
            return [x[1], u[0]]

    with pytest.raises(ParameterError, match="state_names"):
        Bare(None, 0.1, [0, 0], [-1], [1], 1)
    Bare.state_names, Bare.input_names = ("a", "b"), ("f",)
    with pytest.raises(ParameterError, match="default_lqr_weights"):
        Bare(None, 0.1, [0, 0], [-1], [1], 1)
    Bare.default_lqr_weights = (np.eye(2), np.eye(1))
    plant = Bare(None, 0.1, [0, 0], [-1], [1], 1)
    # no hand-written Jacobian: automatic differentiation gives it
    A, B = plant.continuous_jacobian([0.0, 0.0], [0.0])
    np.testing.assert_array_equal(A, [[0, 1], [0, 0]])
    np.testing.assert_array_equal(B, [[0], [1]])


@pytest.mark.parametrize("plant", [sm.InvertedPendulum(), sm.CartPole()],
                         ids=["pendulum", "cartpole"])
def test_the_shipped_hand_written_jacobians_agree_with_automatic_differentiation(plant) -> None:
    rng = np.random.default_rng(1)
    for parameters in (plant.parameters, plant.prior_parameters):
        for _ in range(10):
            x = rng.normal(size=plant.n_x)
            u = rng.normal(size=plant.n_u)
            A, B = plant.continuous_jacobian(x, u, parameters)
            A_ad, B_ad = plant.ad_jacobian(x, u, parameters)
            np.testing.assert_allclose(A, A_ad, rtol=1e-12, atol=1e-12)
            np.testing.assert_allclose(B, B_ad, rtol=1e-12, atol=1e-12)


def test_the_pendulum_written_as_an_ode_steps_the_same() -> None:
    pendulum = sm.InvertedPendulum()
    p = pendulum.parameters

    def field(x, u):
        inertia = p.mass * p.length ** 2
        return [x[1], (p.gravity * p.mass * p.length * ca.sin(x[0]) - p.friction * x[1]
                       + u[0]) / inertia]

    plant = Plant.from_ode(field, 2, 1, pendulum.dt, input_lower=[-1], input_upper=[1],
                           substeps=pendulum.substeps)
    rng = np.random.default_rng(2)
    X, U = rng.normal(size=(20, 2)), rng.normal(size=(20, 1))
    np.testing.assert_allclose(plant.step(X, U), pendulum.step(X, U), rtol=1e-13, atol=1e-14)
    np.testing.assert_allclose(plant.linearize()[0], pendulum.linearize()[0], atol=1e-13)
