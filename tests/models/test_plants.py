"""Plants: physics against independent forms, integrator accuracy, priors, bad input."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.integrate import solve_ivp

from safempc.models.cartpole import CartPole, CartPoleParameters
from safempc.models.dynamics import LinearModel
from safempc.models.exceptions import DimensionError, NonFiniteError, ParameterError
from safempc.models.pendulum import PendulumParameters, InvertedPendulum
from safempc.models.plant import halfspaces_from_polygon, zoh_discretize
from safempc.polytope import Polytope

PLANTS = [InvertedPendulum, CartPole]
# Operating ranges (per state) and input bounds used to draw test points.
RANGES = {InvertedPendulum: np.array([1.5, 4.0]), CartPole: np.array([3.0, 2.0, 1.2, 3.0])}


def _points(plant_type: type, count: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    plant = plant_type()
    rng = np.random.default_rng(seed)
    xs = rng.uniform(-1.0, 1.0, (count, plant.n_x)) * RANGES[plant_type]
    us = rng.uniform(plant.input_lower, plant.input_upper, (count, plant.n_u))
    return xs, us


# ---------------------------------------------------------------------------- physics
def test_pendulum_vector_field_is_equation_5_13() -> None:
    plant = InvertedPendulum()
    m, l, nu, g = 0.15, 0.5, 0.1, 9.81
    x, u = np.array([0.3, -1.2]), np.array([0.4])
    expected = [-1.2, (g * m * l * np.sin(0.3) + nu * 1.2 + 0.4) / (m * l ** 2)]
    np.testing.assert_allclose(plant.continuous(x, u), expected, rtol=1e-14)


@settings(max_examples=40, deadline=None)
@given(state=st.tuples(*[st.floats(-3, 3)] * 4), u=st.floats(-4, 4))
def test_cartpole_vector_field_solves_the_lagrange_equations(state: tuple, u: float) -> None:
    # Mass-matrix form of the point-mass cart-pole, solved independently:
    # [[M + m, m l c], [c, l]] [x'', theta''] = [u - b x' + m l theta'^2 s, g s].
    plant = CartPole()
    M, m, l, b, g = 0.5, 0.5, 0.5, 0.1, 9.81
    _, v, theta, omega = state
    s, c = np.sin(theta), np.cos(theta)
    mass = np.array([[M + m, m * l * c], [c, l]])
    rhs = np.array([u - b * v + m * l * omega ** 2 * s, g * s])
    accelerations = np.linalg.solve(mass, rhs)
    expected = [v, accelerations[0], omega, accelerations[1]]
    np.testing.assert_allclose(plant.continuous(np.array(state), [u]), expected,
                               rtol=1e-10, atol=1e-10)


@pytest.mark.parametrize("plant_type", PLANTS)
def test_continuous_numeric_symbolic_and_batched_agree(plant_type: type) -> None:
    plant = plant_type()
    xs, us = _points(plant_type, 6, 0)
    x_sym, u_sym = ca.SX.sym("x", plant.n_x), ca.SX.sym("u", plant.n_u)
    function = ca.Function("f", [x_sym, u_sym], [plant.continuous_symbolic(x_sym, u_sym)])
    batched = plant.continuous(xs, us)
    assert batched.shape == (6, plant.n_x)
    for x, u, row in zip(xs, us, batched):
        np.testing.assert_allclose(np.asarray(function(x, u)).ravel(), row, atol=1e-13)
        np.testing.assert_array_equal(plant.continuous(x, u), row)


@pytest.mark.parametrize("plant_type", PLANTS)
@pytest.mark.parametrize("seed", range(8))
def test_analytic_jacobian_matches_finite_differences(plant_type: type, seed: int) -> None:
    plant = plant_type()
    xs, us = _points(plant_type, 1, 100 + seed)
    x, u = xs[0], us[0]
    A_c, B_c = plant.continuous_jacobian(x, u)
    eps = 1e-6
    A_fd = np.column_stack([(plant.continuous(x + eps * e, u) - plant.continuous(x - eps * e, u))
                            / (2 * eps) for e in np.eye(plant.n_x)])
    B_fd = np.column_stack([(plant.continuous(x, u + eps * e) - plant.continuous(x, u - eps * e))
                            / (2 * eps) for e in np.eye(plant.n_u)])
    np.testing.assert_allclose(A_c, A_fd, atol=1e-7 * max(1.0, np.abs(A_c).max()))
    np.testing.assert_allclose(B_c, B_fd, atol=1e-7 * max(1.0, np.abs(B_c).max()))


# --------------------------------------------------------------------------- stepping
@pytest.mark.parametrize("plant_type", PLANTS)
def test_rk4_step_matches_tight_ode_solver(plant_type: type) -> None:
    plant = plant_type()
    xs, us = _points(plant_type, 6, 1)
    for x, u in zip(xs, us):
        reference = solve_ivp(lambda t, z: plant.continuous(z, u), (0.0, plant.dt), x,
                              method="DOP853", rtol=1e-10, atol=1e-10).y[:, -1]
        np.testing.assert_allclose(plant.step(x, u), reference, rtol=0, atol=1e-8)


@pytest.mark.parametrize("plant_type", PLANTS)
def test_too_few_substeps_are_detectably_inaccurate(plant_type: type) -> None:
    # The accuracy test above can fail: a single RK4 step per period misses it.
    coarse = plant_type(substeps=1)
    x, u = np.array(RANGES[plant_type]), coarse.input_upper
    reference = solve_ivp(lambda t, z: coarse.continuous(z, u), (0.0, coarse.dt), x,
                          method="DOP853", rtol=1e-10, atol=1e-10).y[:, -1]
    assert np.abs(coarse.step(x, u) - reference).max() > 1e-6


@pytest.mark.parametrize("plant_type", PLANTS)
@pytest.mark.parametrize("kind", [ca.SX, ca.MX])
def test_symbolic_step_equals_numeric_step(plant_type: type, kind: type) -> None:
    plant = plant_type()
    x_sym, u_sym = kind.sym("x", plant.n_x), kind.sym("u", plant.n_u)
    function = ca.Function("step", [x_sym, u_sym], [plant.step_symbolic(x_sym, u_sym)])
    xs, us = _points(plant_type, 5, 2)
    for x, u in zip(xs, us):
        np.testing.assert_allclose(np.asarray(function(x, u)).ravel(), plant.step(x, u),
                                   rtol=0, atol=1e-12)


@pytest.mark.parametrize("plant_type", PLANTS)
def test_batched_step_equals_single_steps(plant_type: type) -> None:
    plant = plant_type()
    xs, us = _points(plant_type, 7, 3)
    batched = plant.step(xs, us)
    assert batched.shape == xs.shape
    for x, u, row in zip(xs, us, batched):
        np.testing.assert_array_equal(plant.step(x, u), row)


@pytest.mark.parametrize("plant_type", PLANTS)
def test_noise_only_with_rng_and_with_the_documented_std(plant_type: type) -> None:
    plant = plant_type()
    x = np.tile(0.1 * RANGES[plant_type], (20000, 1))
    u = np.zeros((20000, plant.n_u))
    clean = plant.step(x, u)
    np.testing.assert_array_equal(clean, plant.step(x, u))
    noisy = plant.step(x, u, rng=np.random.default_rng(5))
    np.testing.assert_array_equal(noisy, plant.step(x, u, rng=np.random.default_rng(5)))
    deviation = noisy - clean
    np.testing.assert_allclose(deviation.std(axis=0), plant.noise_std, rtol=0.03)
    assert np.all(np.abs(deviation.mean(axis=0)) < 4.0 * plant.noise_std / np.sqrt(20000))


@pytest.mark.parametrize("plant_type", PLANTS)
def test_inputs_are_not_clipped_by_step_but_by_clip_input(plant_type: type) -> None:
    plant = plant_type()
    x = np.zeros(plant.n_x)
    over = 3.0 * plant.input_upper
    assert not np.allclose(plant.step(x, over), plant.step(x, plant.input_upper))
    np.testing.assert_array_equal(plant.clip_input(over), plant.input_upper)
    np.testing.assert_array_equal(plant.clip_input(np.array([[-100.0], [0.5]])),
                                  [[plant.input_lower[0]], [0.5]])


# ------------------------------------------------------------------ linearisation, prior
def test_zoh_of_a_double_integrator_is_the_closed_form() -> None:
    dt = 0.3
    A_d, B_d = zoh_discretize([[0.0, 1.0], [0.0, 0.0]], [[0.0], [1.0]], dt)
    np.testing.assert_allclose(A_d, [[1.0, dt], [0.0, 1.0]], atol=1e-15)
    np.testing.assert_allclose(B_d, [[dt ** 2 / 2], [dt]], atol=1e-15)


def test_pendulum_prior_is_the_frictionless_closed_form() -> None:
    # Without friction A_c = [[0, 1], [a, 0]], B_c = [[0], [b]] with a = g / l and
    # b = 1 / (m l^2); exp(A_c dt) consists of cosh and sinh of w dt, w = sqrt(a).
    plant = InvertedPendulum()
    m, l, g, dt = 0.1, 0.5, 9.81, 0.05
    w, b = np.sqrt(g / l), 1.0 / (m * l ** 2)
    ch, sh = np.cosh(w * dt), np.sinh(w * dt)
    prior = plant.prior()
    assert isinstance(prior, LinearModel)
    np.testing.assert_allclose(prior.A, [[ch, sh / w], [w * sh, ch]], rtol=1e-13)
    np.testing.assert_allclose(prior.B, [[b * (ch - 1) / w ** 2], [b * sh / w]], rtol=1e-13)


@pytest.mark.parametrize("plant_type", PLANTS)
def test_prior_is_linearize_with_the_documented_wrong_parameters(plant_type: type) -> None:
    plant = plant_type()
    if plant_type is InvertedPendulum:
        wrong = PendulumParameters(mass=0.1, friction=0.0)
    else:
        wrong = CartPoleParameters(cart_mass=0.55, pole_mass=0.55, friction=0.0)
    assert plant.prior_parameters == wrong
    A_wrong, B_wrong = plant.linearize(wrong)
    prior = plant.prior()
    np.testing.assert_array_equal(prior.A, A_wrong)
    np.testing.assert_array_equal(prior.B, B_wrong)
    A_true, B_true = plant.linearize()
    assert np.abs(prior.A - A_true).max() > 1e-3
    assert np.abs(prior.B - B_true).max() > 1e-3


@pytest.mark.parametrize("plant_type", PLANTS)
def test_linearize_matches_finite_differences_of_the_true_step(plant_type: type) -> None:
    plant = plant_type()
    A_d, B_d = plant.linearize()
    eps = 1e-5
    zero_x, zero_u = np.zeros(plant.n_x), np.zeros(plant.n_u)
    A_fd = np.column_stack([(plant.step(eps * e, zero_u) - plant.step(-eps * e, zero_u))
                            / (2 * eps) for e in np.eye(plant.n_x)])
    B_fd = np.column_stack([(plant.step(zero_x, eps * e) - plant.step(zero_x, -eps * e))
                            / (2 * eps) for e in np.eye(plant.n_u)])
    np.testing.assert_allclose(A_d, A_fd, atol=1e-7)
    np.testing.assert_allclose(B_d, B_fd, atol=1e-7)


# ---------------------------------------------------------------- sets and properties
def test_pendulum_safe_set_is_the_documented_quadrilateral() -> None:
    H, h = InvertedPendulum().safe_set
    corners = np.array([[np.deg2rad(20), -1.2], [0.0, 0.8], [np.deg2rad(-20), 1.2],
                        [0.0, -0.8]])
    reference = Polytope.from_vertices(corners)
    ours = Polytope(H, h)
    key = lambda P: np.sort(np.round(np.column_stack([P.H, P.h]), 10), axis=0)  # noqa: E731
    np.testing.assert_allclose(key(ours), key(reference), atol=1e-10)
    np.testing.assert_allclose(np.sort(ours.vertices(), axis=0), np.sort(corners, axis=0),
                               atol=1e-10)
    assert InvertedPendulum().state_constraints is None


def test_cartpole_sets() -> None:
    plant = CartPole()
    H_x, h_x = plant.state_constraints
    X = Polytope(H_x, h_x, bounded=False)
    assert X.contains([2.9, 50.0, 1.5, -50.0]) and not X.contains([3.1, 0.0, 0.0, 0.0])
    assert not X.contains([0.0, 0.0, -1.6, 0.0]) and X.contains([-9.9, 0.0, 0.0, 0.0])
    safe = Polytope(*plant.safe_set)
    assert safe.contains(np.zeros(4))
    assert np.all(X.contains(safe.vertices()))
    assert not safe.contains([0.0, 0.0, 0.2, 0.0])        # |7.25 theta| > 1


@pytest.mark.parametrize("plant_type", PLANTS)
def test_shapes_and_names(plant_type: type) -> None:
    plant = plant_type()
    assert plant.noise_std.shape == (plant.n_x,)
    assert plant.input_lower.shape == plant.input_upper.shape == (plant.n_u,)
    assert len(plant.state_names) == plant.n_x and len(plant.input_names) == plant.n_u
    Q, R = plant.default_lqr_weights
    assert Q.shape == (plant.n_x, plant.n_x) and R.shape == (plant.n_u, plant.n_u)
    with pytest.raises(ValueError):
        plant.noise_std[0] = 1.0
    H, h = plant.safe_set
    assert H.shape == (h.shape[0], plant.n_x)


def test_documented_numbers() -> None:
    pendulum, cartpole = InvertedPendulum(), CartPole()
    assert (pendulum.dt, cartpole.dt) == (0.05, 0.1)
    np.testing.assert_array_equal(pendulum.input_upper, [1.0])
    np.testing.assert_array_equal(cartpole.input_lower, [-4.0])
    np.testing.assert_array_equal(cartpole.noise_std, [0.02, 0.05, 0.02, 0.05])
    assert cartpole.parameters == CartPoleParameters(0.5, 0.5, 0.5, 0.1, 9.81)


# ------------------------------------------------------------------------- bad input
@pytest.mark.parametrize("factory, name", [
    (lambda: PendulumParameters(mass=-0.1), "mass"),
    (lambda: PendulumParameters(length=0.0), "length"),
    (lambda: PendulumParameters(friction=-1.0), "friction"),
    (lambda: CartPoleParameters(cart_mass=-1.0), "cart_mass"),
    (lambda: CartPoleParameters(pole_mass=0.0), "pole_mass"),
    (lambda: CartPoleParameters(length=-0.5), "length"),
    (lambda: CartPoleParameters(friction=-0.1), "friction"),
    (lambda: InvertedPendulum(dt=0.0), "dt"),
    (lambda: CartPole(dt=-0.1), "dt"),
    (lambda: InvertedPendulum(noise_std=[0.01, -0.01]), "noise_std"),
    (lambda: CartPole(substeps=0), "substeps"),
])
def test_bad_parameters_raise_naming_the_field(factory, name: str) -> None:
    with pytest.raises(ParameterError, match=name):
        factory()


def test_non_finite_parameters_and_wrong_types() -> None:
    with pytest.raises(NonFiniteError, match="gravity"):
        PendulumParameters(gravity=np.nan)
    with pytest.raises(DimensionError, match="noise_std"):
        CartPole(noise_std=[0.1, 0.1])
    with pytest.raises(TypeError, match="PendulumParameters"):
        InvertedPendulum(parameters=CartPoleParameters())


@pytest.mark.parametrize("x, u, error, name", [
    (np.zeros(3), np.zeros(1), DimensionError, "x"),
    (np.zeros(2), np.zeros(2), DimensionError, "u"),
    (np.zeros((4, 2)), np.zeros((3, 1)), DimensionError, "u"),
    (np.array([np.nan, 0.0]), np.zeros(1), NonFiniteError, "x"),
    (np.zeros(2), np.array([np.inf]), NonFiniteError, "u"),
])
def test_bad_state_or_input_raise_naming_the_argument(x: np.ndarray, u: np.ndarray,
                                                      error: type, name: str) -> None:
    plant = InvertedPendulum()
    for method in (plant.step, plant.continuous, plant.continuous_jacobian):
        if method is plant.continuous_jacobian and x.ndim == 2:
            continue
        with pytest.raises(error, match=name):
            method(x, u)


def test_bad_rng_and_symbolic_shapes() -> None:
    plant = InvertedPendulum()
    with pytest.raises(ParameterError, match="rng"):
        plant.step(np.zeros(2), np.zeros(1), rng=0)
    with pytest.raises(DimensionError, match="CasADi"):
        plant.step_symbolic(ca.SX.sym("x", 3), ca.SX.sym("u", 1))


def test_halfspaces_from_polygon_rejects_bad_polygons() -> None:
    square = np.array([[1.0, 1.0], [-1.0, 1.0], [-1.0, -1.0], [1.0, -1.0]])
    H, h = halfspaces_from_polygon(square)
    np.testing.assert_allclose(h, 1.0)
    with pytest.raises(ParameterError, match="counter-clockwise"):
        halfspaces_from_polygon(square[::-1])
    with pytest.raises(DimensionError, match="vertices"):
        halfspaces_from_polygon(square[:2])
    with pytest.raises(DimensionError, match="A_c"):
        zoh_discretize(np.ones((2, 3)), np.ones((2, 1)), 0.1)
    with pytest.raises(ParameterError, match="dt"):
        zoh_discretize(np.eye(2), np.ones((2, 1)), -0.1)
