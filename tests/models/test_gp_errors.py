"""GPResidualModel: bad input raises typed errors naming the argument; use before fit fails."""

from __future__ import annotations

import numpy as np
import pytest

from safempc.models.exceptions import DimensionError, NonFiniteError, NotFittedError, ParameterError
from safempc.models.gp import GPHyperparameters, GPResidualModel

HYP = GPHyperparameters([[0.5, 0.5, 0.5]], [1.0], [1e-3])


def _data(n: int = 10) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(0)
    Z = rng.uniform(-1.0, 1.0, (n, 3))
    return Z, np.sin(Z[:, :1])


def _fitted() -> GPResidualModel:
    return GPResidualModel("rbf", False, hyperparameters=HYP).fit(*_data())


@pytest.mark.parametrize("call", [
    lambda gp: gp.predict(np.zeros((1, 3))),
    lambda gp: gp.information_gain(),
    lambda gp: gp.casadi_function(),
    lambda gp: gp.casadi_mean_variance(),
    lambda gp: gp.parameter_vector(),
    lambda gp: gp.n_parameters,
    lambda gp: gp.add(np.zeros(3), np.zeros(1)),
    lambda gp: gp.estimate_lipschitz(-np.ones(3), np.ones(3)),
])
def test_use_before_fit(call) -> None:
    with pytest.raises(NotFittedError):
        call(GPResidualModel())


@pytest.mark.parametrize("Z, Y, error, name", [
    (np.full((10, 3), np.nan), np.zeros((10, 1)), NonFiniteError, "Z"),
    (np.zeros((10, 3)), np.full((10, 1), np.inf), NonFiniteError, "Y"),
    (np.zeros((10, 3)), np.zeros((9, 1)), DimensionError, "Y"),
    (np.zeros(10), np.zeros((10, 1)), DimensionError, "Z"),
    (np.zeros((1, 3)), np.zeros((1, 1)), DimensionError, "at least 2"),
    ([["a", "b", "c"]] * 3, np.zeros((3, 1)), DimensionError, "Z"),
])
def test_bad_training_data(Z, Y, error: type, name: str) -> None:
    with pytest.raises(error, match=name):
        GPResidualModel("rbf", False, hyperparameters=HYP).fit(Z, Y)


def test_bad_query_and_added_data() -> None:
    gp = _fitted()
    with pytest.raises(DimensionError, match="Z"):
        gp.predict(np.zeros((2, 4)))
    with pytest.raises(NonFiniteError, match="Z"):
        gp.predict(np.full((2, 3), np.nan))
    with pytest.raises(DimensionError, match="z"):
        gp.add(np.zeros(4), np.zeros(1))
    with pytest.raises(DimensionError, match="y"):
        gp.add(np.zeros((2, 3)), np.zeros((3, 1)))
    with pytest.raises(NonFiniteError, match="y"):
        gp.add(np.zeros(3), [np.nan])
    with pytest.raises(ParameterError, match="upper"):
        gp.estimate_lipschitz(np.ones(3), -np.ones(3))
    with pytest.raises(ParameterError, match="safety_factor"):
        gp.estimate_lipschitz(-np.ones(3), np.ones(3), safety_factor=0.5)


@pytest.mark.parametrize("kwargs, name", [
    (dict(lengthscales=[[0.5, -1.0, 0.5]], signal_variance=[1.0], noise_variance=[1e-3]),
     "lengthscales"),
    (dict(lengthscales=[[0.5, 1.0, 0.5]], signal_variance=[1.0], noise_variance=[0.0]),
     "noise_variance"),
    (dict(lengthscales=[[0.5, 1.0, 0.5]], signal_variance=[-1.0], noise_variance=[1e-3]),
     "signal_variance"),
    (dict(lengthscales=[[0.5, 1.0, 0.5]], signal_variance=[1.0], noise_variance=[1e-3],
          linear_variance=[-1.0]), "linear_variance"),
    (dict(lengthscales=[[0.5, 1.0, 0.5]], signal_variance=[1.0, 2.0], noise_variance=[1e-3]),
     "signal_variance"),
    (dict(lengthscales=[[0.5, 1.0, np.nan]], signal_variance=[1.0], noise_variance=[1e-3]),
     "lengthscales"),
])
def test_bad_hyperparameters(kwargs: dict, name: str) -> None:
    with pytest.raises((ParameterError, DimensionError, NonFiniteError), match=name):
        GPHyperparameters(**kwargs)


@pytest.mark.parametrize("settings, error, name", [
    (dict(hyperparameters=GPHyperparameters([[0.5, 0.5, 0.5]], [1.0], [1e-8])),
     ParameterError, "noise lower bound"),
    (dict(hyperparameters=GPHyperparameters([[0.5, 0.5]], [1.0], [1e-3])),
     DimensionError, "lengthscales"),
    (dict(hyperparameters=GPHyperparameters([[0.5] * 3], [1.0], [1e-3], [0.1])),
     ParameterError, "linear"),
    (dict(kernel="matern32"), ParameterError, "kernel"),
    (dict(max_points=0), ParameterError, "max_points"),
    (dict(noise_lower_bound=-1.0), ParameterError, "noise_lower_bound"),
    (dict(input_map=np.eye(2)), DimensionError, "input_map"),
    (dict(optimizer="sgd"), ParameterError, "optimizer"),
])
def test_bad_settings(settings: dict, error: type, name: str) -> None:
    merged = dict(kernel="rbf", linear=False, hyperparameters=HYP) | settings
    with pytest.raises(error, match=name):
        GPResidualModel(**merged).fit(*_data())
