"""GP calibration: the data spacing, the lengthscale floor and prior, interval coverage
with known answers, and the plant-noise bound (closed forms and seeded Monte-Carlo)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.stats import chi2, norm

from safempc.models.cartpole import CartPole
from safempc.models.exceptions import DimensionError, ParameterError
from safempc.models.gp import LENGTHSCALE_FLOOR, GPHyperparameters, GPResidualModel, data_spacing
from safempc.models.kernels import learn_hyperparameters
from safempc.models.noise import gaussian_noise_bound
from safempc.models.pendulum import InvertedPendulum
from safempc.models.residual import interval_coverage


def test_data_spacing_of_a_grid_is_its_step() -> None:
    # a 4 x 5 grid on [0, 3] x [1, 2]: N = 20 points, d = 2, spacing (range) / 20^(1/2)
    X = np.array([[a, b] for a in np.linspace(0, 3, 4) for b in np.linspace(1, 2, 5)])
    np.testing.assert_allclose(data_spacing(X), np.array([3.0, 1.0]) / np.sqrt(20.0))
    assert data_spacing(np.zeros((3, 2))).tolist() == [0.0, 0.0]
    with pytest.raises(DimensionError, match="inputs"):
        data_spacing(np.zeros((0, 2)))


def _wiggly_noise(n: int = 30) -> tuple[np.ndarray, np.ndarray]:
    """1-D inputs and a target that is mostly noise (an over-fitting optimum exists)."""
    rng = np.random.default_rng(3)
    Z = np.sort(rng.uniform(-1.0, 1.0, (n, 1)), axis=0)
    return Z, 0.05 * Z[:, 0] + rng.normal(size=n)


def test_lengthscale_floor_holds_in_the_fit_and_binds() -> None:
    Z, y = _wiggly_noise()
    spacing = data_spacing(Z)[0]
    free = GPResidualModel(lengthscale_floor=0.0, n_iterations=60, linear=False).fit(Z, y)
    floored = GPResidualModel(lengthscale_floor=3.0, n_iterations=60, linear=False).fit(Z, y)
    assert floored.hyperparameters_.lengthscales[0, 0] >= 3.0 * spacing * (1 - 1e-9)
    # without the floor this noise is explained by a lengthscale below it: the floor binds
    assert free.hyperparameters_.lengthscales[0, 0] < 3.0 * spacing
    assert GPResidualModel().lengthscale_floor == 0.0 and LENGTHSCALE_FLOOR == 2.0
    with pytest.raises(ParameterError, match="lengthscale_floor"):
        GPResidualModel(lengthscale_floor=-1.0).fit(Z, y)


def test_a_sharp_gamma_prior_pins_the_lengthscale() -> None:
    """A Gamma(a, b) prior with a large a has its mode (a - 1) / b; the MAP fit stays near
    it whatever the data say."""
    Z, y = _wiggly_noise()
    y = (y - y.mean()) / y.std()
    a = 4000.0
    b = (a - 1.0) / 0.7
    found = learn_hyperparameters(Z, y, "matern52", False, 1e-6, "adam", 150, 0.05,
                                  lengthscale_prior=(np.array([a]), np.array([b])))
    assert abs(found[0][0] - 0.7) < 0.05


def _fixed_gp() -> GPResidualModel:
    hyp = GPHyperparameters(lengthscales=[[0.5, 0.5]], signal_variance=[1.0],
                            noise_variance=[0.01], target_mean=[0.0], target_scale=[1.0])
    Z = np.array([[0.0, 0.0], [0.3, -0.2], [-0.4, 0.1]])
    return GPResidualModel(hyperparameters=hyp, linear=False).fit(Z, np.array([0.1, -0.2,
                                                                               0.3]))


def test_coverage_known_answer_on_both_sides() -> None:
    """Residuals placed at mean + k std for known k: at beta = 2 the points with |k| <= 2
    (the edge included) are covered, on either side of the mean."""
    gp = _fixed_gp()
    Z = np.array([[0.1, 0.1], [0.5, -0.5], [-0.2, 0.4], [0.9, 0.9], [-0.6, -0.1],
                  [0.2, -0.3]])
    k = np.array([0.5, -1.5, 2.0, 2.5, -3.0, -2.0])
    mean, variance = gp.predict(Z)
    std = gp.casadi_function()  # the exported std, what the tube uses
    sd = np.array([float(std(z, gp.parameter_vector())[1]) for z in Z])
    g = mean[:, 0] + k * sd
    np.testing.assert_allclose(gp.interval_ratios(Z, g[:, None])[:, 0], np.abs(k),
                               rtol=1e-9)
    cov = gp.coverage(Z, g[:, None], beta=2.0 * (1 + 1e-12))
    assert cov.share.tolist() == [4 / 6] and cov.n_points == 6
    np.testing.assert_allclose(cov.worst_ratio, [3.0], rtol=1e-9)
    assert not cov.held
    assert gp.coverage(Z, g[:, None], beta=3.0 * (1 + 1e-9)).held
    # mirrored residuals (every k negated) give the same share: both sides count alike
    mirrored = gp.coverage(Z, (mean[:, 0] - k * sd)[:, None], beta=2.0 * (1 + 1e-12))
    assert mirrored.share.tolist() == [4 / 6]


def test_interval_coverage_per_output() -> None:
    mean = np.zeros((4, 2))
    std = np.ones((4, 2))
    g = np.array([[0.5, 3.0], [-2.5, 0.0], [1.0, -1.0], [-0.1, 2.1]])
    cov = interval_coverage(mean, std, g, 2.0)
    assert cov.share.tolist() == [0.75, 0.5]
    assert cov.worst_ratio.tolist() == [2.5, 3.0]


def test_noise_bound_closed_forms() -> None:
    # one coordinate, one step: the two-sided normal quantile
    one = gaussian_noise_bound([0.2], 0.95, 1)
    assert one.radius == pytest.approx(norm.ppf(0.975), rel=1e-9)
    np.testing.assert_allclose(one.box, [0.2 * norm.ppf(0.975)])
    # over L steps every step holds with q = p^(1/L)
    many = gaussian_noise_bound([0.1, 0.0, 0.3], 0.99, 50)
    assert many.per_step ** 50 == pytest.approx(0.99, rel=1e-12)
    np.testing.assert_allclose(np.diag(many.shape), (many.radius * np.array([0.1, 0, 0.3]))
                               ** 2)
    # one coordinate: the box is the ellipsoid's; two noisy ones: each holds q^(1/2)
    assert one.box_radius == pytest.approx(one.radius, rel=1e-9)
    assert many.box_radius == pytest.approx(norm.ppf((1 + many.per_step ** 0.5) / 2),
                                            rel=1e-9)
    np.testing.assert_allclose(many.box, many.box_radius * np.array([0.1, 0, 0.3]))
    # 4 states, 50 steps, p = 0.99: the figures of the module docstring
    four = gaussian_noise_bound(np.ones(4), 0.99, 50)
    assert (round(four.box_radius, 2), round(four.radius, 2)) == (4.05, 4.69)
    for bad in (0.0, 1.0, 1.5):
        with pytest.raises(ParameterError, match="probability"):
            gaussian_noise_bound([0.1], bad, 3)
    with pytest.raises(ParameterError, match="steps"):
        gaussian_noise_bound([0.1], 0.9, 0)
    with pytest.raises(ParameterError, match="noise_std"):
        gaussian_noise_bound([-0.1], 0.9, 3)


def test_a_noise_free_coordinate_does_not_widen_the_noise_bound() -> None:
    """With s = (0.1, 0, 0.3) the ellipsoid counts two degrees of freedom and the box two
    coordinates: seeded Monte-Carlo of p = 0.8 over 3 draws gives p for both (4 standard
    errors); counting the zero coordinate (chi-square with 3 degrees of freedom, the
    earlier bound) covered about 0.91. The sets equal those of the plant without it."""
    std = np.array([0.1, 0.0, 0.3])
    bound = gaussian_noise_bound(std, 0.8, 3)
    without = gaussian_noise_bound(std[[0, 2]], 0.8, 3)
    assert (bound.radius, bound.box_radius) == (without.radius, without.box_radius)
    assert bound.radius < np.sqrt(chi2.isf(1 - 0.8 ** (1 / 3), df=3))
    runs = 40000
    draws = np.random.default_rng(12).standard_normal((runs, 3, 3)) * std
    se = np.sqrt(0.8 * 0.2 / runs)
    assert abs(bound.contains(draws).all(axis=1).mean() - 0.8) < 4 * se
    assert abs(bound.in_box(draws).all(axis=1).mean() - 0.8) < 4 * se


@pytest.mark.parametrize("plant, steps", [(CartPole(), 20), (InvertedPendulum(), 20)])
def test_noise_bound_covers_the_plants_draws_at_the_stated_probability(plant, steps) -> None:
    """Seeded Monte-Carlo with the plant's own noise (``step`` with a generator minus
    without): at p = 0.9 over 20 steps, the share of episodes whose every draw lies in
    the ellipsoid matches p (4 standard errors), and per draw q = p^(1/20); the same
    holds for the box, which is narrower than the ellipsoid's bounding box."""
    bound = gaussian_noise_bound(plant.noise_std, 0.9, steps)
    rng = np.random.default_rng(11)
    episodes = 3000
    x = np.zeros((episodes * steps, plant.n_x))
    u = np.zeros((episodes * steps, plant.n_u))
    draws = (plant.step(x, u, rng) - plant.step(x, u)).reshape(episodes, steps, plant.n_x)
    inside = bound.contains(draws)
    se = np.sqrt(0.9 * 0.1 / episodes)
    assert abs(inside.all(axis=1).mean() - 0.9) < 4 * se
    assert abs(inside.mean() - bound.per_step) < 4 * np.sqrt(bound.per_step
                                                             * (1 - bound.per_step)
                                                             / inside.size)
    in_box = bound.in_box(draws)
    assert abs(in_box.all(axis=1).mean() - 0.9) < 4 * se
    assert abs(in_box.mean() - bound.per_step) < 4 * np.sqrt(bound.per_step
                                                             * (1 - bound.per_step)
                                                             / in_box.size)
    assert np.all(bound.box < np.sqrt(np.diag(bound.shape)))
