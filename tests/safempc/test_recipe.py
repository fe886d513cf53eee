"""The learning-setup recipe: known answers against the steps written out, typed errors."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

import safempc as sm
from safempc.models.exceptions import DimensionError, NonFiniteError, ParameterError
from safempc.models.gp import LENGTHSCALE_FLOOR

_HYPER_FIELDS = ("lengthscales", "signal_variance", "noise_variance", "linear_variance",
                 "target_mean", "target_scale")
#: Small numbers, so that every test is fast; the steps do not depend on the sizes.
_SMALL = dict(n_hyper=30, hyper_iterations=5, n_initial=8, lipschitz_samples=20)


def _assert_same_hyperparameters(a: sm.GPHyperparameters, b: sm.GPHyperparameters) -> None:
    for name in _HYPER_FIELDS:
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)


def _assert_same_lipschitz(a: sm.LipschitzConstants, b: sm.LipschitzConstants) -> None:
    np.testing.assert_array_equal(a.std, b.std)
    np.testing.assert_array_equal(a.mean_gradient, b.mean_gradient)
    assert (a.metric is None) == (b.metric is None)
    if a.metric is not None:
        np.testing.assert_array_equal(a.metric, b.metric)


@pytest.fixture(scope="module")
def demo_steps() -> dict[str, object]:
    """The demo's setup as it was written out before the recipe (small sizes): one
    generator, in order the fit on random transitions, the dithered backup data, the
    Lipschitz estimate; and the generator's next draw. The fit constrains the lengthscales
    as the recipe's default ``lengthscale_floor`` says."""
    plant = sm.InvertedPendulum()
    backup = sm.LQRBackup.for_plant(plant)
    rng = np.random.default_rng(7)
    region = np.array([0.6, 2.5, 1.0])
    hyper = sm.GPResidualModel(max_points=30, n_iterations=5,
                               lengthscale_floor=LENGTHSCALE_FLOOR).fit(
        *sm.random_transitions(plant, region, 30, rng)).hyperparameters_
    states = rng.uniform([-0.1, -0.3], [0.1, 0.3], size=(8, 2))
    Z, Y = sm.policy_transitions(plant, backup, states, rng, excitation=0.3)
    gp = sm.GPResidualModel(hyperparameters=hyper).fit(Z, Y)
    lipschitz = gp.estimate_lipschitz(-region, region, n_samples=20, safety_factor=2.0,
                                      rng=rng)
    return dict(hyper=hyper, Z=Z, Y=Y, gp=gp, lipschitz=lipschitz,
                next=rng.integers(2**62))


def test_prepare_is_the_demos_steps_bit_for_bit(demo_steps: dict) -> None:
    plant = sm.InvertedPendulum()
    recipe = sm.SetupRecipe.for_plant(plant, **_SMALL)
    rng = np.random.default_rng(7)
    learned = recipe.prepare(plant, rng)
    _assert_same_hyperparameters(learned.hyperparameters, demo_steps["hyper"])
    np.testing.assert_array_equal(learned.Z, demo_steps["Z"])
    np.testing.assert_array_equal(learned.Y, demo_steps["Y"])
    _assert_same_lipschitz(learned.lipschitz, demo_steps["lipschitz"])
    np.testing.assert_array_equal(learned.gp.parameter_vector(),
                                  demo_steps["gp"].parameter_vector())
    assert learned.gp.max_points == 150 and learned.recipe is recipe
    # The generator is left where the written-out steps left it (the run goes on with it).
    assert rng.integers(2**62) == demo_steps["next"]


def test_prepare_is_the_cartpole_experiments_steps_bit_for_bit() -> None:
    # The cart-pole experiment's setup written out: its region and spread, the input map
    # without the cart position, the kernel metric, a GP of capacity 60, no floor after
    # the fit (the recipe's lengthscale_floor constrains the fit itself).
    plant = sm.CartPole()
    backup = sm.LQRBackup.for_plant(plant)
    region, spread = np.array([3.0, 1.7, 0.5, 1.5, 4.0]), np.array([0.1, 0.1, 0.05, 0.1])
    input_map = np.hstack([np.zeros((4, 1)), np.eye(4)])
    rng = np.random.default_rng([3, 0])
    hyper = sm.GPResidualModel(kernel="rbf", max_points=30, input_map=input_map,
                               n_iterations=5, lengthscale_floor=LENGTHSCALE_FLOOR).fit(
        *sm.random_transitions(plant, region, 30, rng)).hyperparameters_
    states = rng.uniform(-spread, spread, size=(8, 4))
    Z, Y = sm.policy_transitions(plant, backup, states, rng, excitation=0.2)
    gp = sm.GPResidualModel(kernel="rbf", hyperparameters=hyper, max_points=60,
                            input_map=input_map).fit(Z, Y)
    lipschitz = gp.estimate_lipschitz(-region, region, n_samples=20, safety_factor=1.5,
                                      rng=rng, metric="kernel")

    recipe = sm.SetupRecipe(region=region, initial_spread=spread, excitation=0.2,
                            lipschitz_safety_factor=1.5, lipschitz_metric="kernel",
                            kernel="rbf", input_map=input_map, **_SMALL)
    learned = recipe.prepare(plant, np.random.default_rng([3, 0]), max_points=60)
    _assert_same_hyperparameters(learned.hyperparameters, hyper)
    np.testing.assert_array_equal(learned.Z, Z)
    np.testing.assert_array_equal(learned.Y, Y)
    _assert_same_lipschitz(learned.lipschitz, lipschitz)
    assert learned.lipschitz.metric is not None and learned.gp.max_points == 60


def test_the_lengthscale_floor_raises_only_the_short_lengthscales(demo_steps: dict
                                                                  ) -> None:
    plant = sm.InvertedPendulum()
    fitted = demo_steps["hyper"]                # the same fit without min_lengthscale
    floor = float(np.median(fitted.lengthscales))     # some lie below, some above
    recipe = sm.SetupRecipe.for_plant(plant, min_lengthscale=floor, **_SMALL)
    floored = recipe.fit_hyperparameters(plant, np.random.default_rng(7))
    np.testing.assert_array_equal(floored.lengthscales,
                                  np.maximum(fitted.lengthscales, floor))
    assert np.any(fitted.lengthscales < floor) and np.all(floored.lengthscales >= floor)
    for name in _HYPER_FIELDS[1:]:
        np.testing.assert_array_equal(getattr(floored, name), getattr(fitted, name))


def test_given_hyperparameters_skip_the_fit_and_its_draws(demo_steps: dict) -> None:
    plant = sm.InvertedPendulum()
    recipe = sm.SetupRecipe.for_plant(plant, excitation=0.0, **_SMALL)
    hyper = demo_steps["hyper"]
    rng, steps = np.random.default_rng(2), np.random.default_rng(2)
    learned = recipe.prepare(plant, rng, hyperparameters=hyper)
    Z, Y = recipe.initial_data(plant, steps)
    lipschitz = recipe.estimate_lipschitz(recipe.initial_gp(hyper, Z, Y), steps)
    assert learned.hyperparameters is hyper
    np.testing.assert_array_equal(learned.Z, Z)
    _assert_same_lipschitz(learned.lipschitz, lipschitz)
    assert rng.integers(2**62) == steps.integers(2**62)
    # excitation 0: the pure backup, u = K x exactly.
    backup = sm.LQRBackup.for_plant(plant)
    np.testing.assert_array_equal(learned.Z[:, 2:], backup(learned.Z[:, :2]))


def test_for_plant_defaults_and_overrides() -> None:
    pendulum = sm.SetupRecipe.for_plant(sm.InvertedPendulum())
    assert pendulum.region == (0.6, 2.5, 1.0) and pendulum.initial_spread == (0.1, 0.3)
    assert (pendulum.n_hyper, pendulum.n_initial, pendulum.excitation) == (200, 25, 0.3)
    assert pendulum.input_map is None and pendulum.min_lengthscale == 0.0
    assert pendulum.lengthscale_floor == LENGTHSCALE_FLOOR
    cartpole = sm.SetupRecipe.for_plant(sm.CartPole(), n_initial=10)
    assert cartpole.region == (3.0, 2.0, 0.5, 2.5, 4.0) and cartpole.n_initial == 10
    assert cartpole.min_lengthscale == 0.0 and cartpole.lengthscale_floor == LENGTHSCALE_FLOOR
    np.testing.assert_array_equal(np.array(cartpole.input_map), np.eye(5)[1:])


def test_a_recipe_is_frozen_and_equal_by_value() -> None:
    a = sm.SetupRecipe(region=np.array([0.6, 2.5, 1.0]), initial_spread=[0.1, 0.3],
                       input_map=np.eye(3))
    b = sm.SetupRecipe(region=(0.6, 2.5, 1.0), initial_spread=(0.1, 0.3),
                       input_map=tuple(map(tuple, np.eye(3))))
    assert a == b and hash(a) == hash(b) and {a: 1}[b] == 1
    assert a != dataclasses.replace(b, excitation=0.0)
    with pytest.raises(dataclasses.FrozenInstanceError):
        a.n_hyper = 3  # type: ignore[misc]


@pytest.mark.parametrize("field, value, error", [
    ("region", (0.6, -2.5, 1.0), ParameterError),
    ("region", (0.6, np.nan, 1.0), NonFiniteError),
    ("region", [[0.6, 2.5, 1.0]], DimensionError),
    ("initial_spread", (0.1, -0.3), ParameterError),
    ("n_hyper", 1, ParameterError),
    ("n_hyper", 20.0, ParameterError),
    ("n_initial", True, ParameterError),
    ("hyper_iterations", 0, ParameterError),
    ("lipschitz_samples", 0, ParameterError),
    ("excitation", -0.1, ParameterError),
    ("lipschitz_safety_factor", 0.5, ParameterError),
    ("lipschitz_metric", "manhattan", ParameterError),
    ("kernel", "periodic", ParameterError),
    ("input_map", np.eye(2), DimensionError),
    ("min_lengthscale", -1.0, ParameterError),
    ("lengthscale_floor", -1.0, ParameterError),
])
def test_bad_fields_raise_typed_errors_naming_them(field: str, value: object,
                                                   error: type) -> None:
    with pytest.raises(error, match=field):
        sm.SetupRecipe.for_plant(sm.InvertedPendulum(), **{field: value})


def test_a_recipe_of_another_plant_or_a_bad_generator_is_refused() -> None:
    pendulum, cartpole = sm.InvertedPendulum(), sm.CartPole()
    recipe = sm.SetupRecipe.for_plant(pendulum, **_SMALL)
    with pytest.raises(DimensionError, match="region"):
        recipe.prepare(cartpole, np.random.default_rng(0))
    with pytest.raises(DimensionError, match="initial_spread"):
        dataclasses.replace(recipe, region=(3.0, 2.0, 0.5, 2.5, 4.0)).prepare(
            cartpole, np.random.default_rng(0))
    with pytest.raises(ParameterError, match="rng"):
        recipe.prepare(pendulum, 0)  # type: ignore[arg-type]
    with pytest.raises(ParameterError, match="hyperparameters"):
        recipe.initial_gp({"lengthscales": 1.0}, np.zeros((3, 3)), np.zeros((3, 2)))
    with pytest.raises(ParameterError, match="plant"):
        sm.SetupRecipe.for_plant(object())
    with pytest.raises(ParameterError, match="n_hyperparameters"):
        sm.SetupRecipe.for_plant(pendulum, n_hyperparameters=10)
