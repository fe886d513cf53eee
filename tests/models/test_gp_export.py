"""The CasADi export of GPResidualModel against GPyTorch, finite differences and itself."""

from __future__ import annotations

import casadi as ca
import gpytorch
import numpy as np
import pytest
import torch

import safempc.models.kernels
from safempc.models.gp import GPHyperparameters, GPResidualModel
from safempc.models.residual import ResidualModel

CASES = [(kernel, linear, width) for kernel in ("rbf", "matern52")
         for linear in (False, True) for width in (3, 5)]


def _data(width: int, n: int = 40, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    Z = rng.uniform(-1.0, 1.0, (n, width))
    Y = np.column_stack([np.sin(2.0 * Z[:, 0]) + Z[:, -1] ** 2,
                         np.cos(Z[:, 1]) * Z[:, 0] + 0.3])
    return Z, Y + 0.01 * rng.normal(size=Y.shape)


def _hyperparameters(width: int, linear: bool, noise: float = 1e-3) -> GPHyperparameters:
    lengthscales = np.array([np.linspace(0.5, 1.2, width), np.linspace(0.9, 0.6, width)])
    return GPHyperparameters(lengthscales, [1.3, 0.7], [noise, 2.0 * noise],
                             [0.4, 0.2] if linear else None)


def _model(kernel: str, linear: bool, width: int, max_points: int = 150,
           n: int = 40) -> GPResidualModel:
    Z, Y = _data(width, n)
    return GPResidualModel(kernel, linear, max_points=max_points,
                           hyperparameters=_hyperparameters(width, linear)).fit(Z, Y)


def _queries(width: int, seed: int = 1) -> np.ndarray:
    rng = np.random.default_rng(seed)
    inside = rng.uniform(-1.0, 1.0, (10, width))
    outside = 1.5 * np.sign(rng.normal(size=(5, width))) * rng.uniform(0.8, 1.0, (5, width))
    return np.vstack([inside, outside])


def _gpytorch_posterior(gp: GPResidualModel, j: int, query: np.ndarray
                        ) -> tuple[np.ndarray, np.ndarray]:
    """GPyTorch's latent posterior of output j on the standardised scale, built here."""
    hyp = gp.hyperparameters_
    x = torch.tensor(gp.Z_, dtype=torch.float64)
    y = torch.tensor((gp.Y_[:, j] - hyp.target_mean[j]) / hyp.target_scale[j],
                     dtype=torch.float64)
    d = x.shape[1]
    base = (gpytorch.kernels.RBFKernel(ard_num_dims=d) if gp.kernel == "rbf"
            else gpytorch.kernels.MaternKernel(nu=2.5, ard_num_dims=d))
    scaled = gpytorch.kernels.ScaleKernel(base)
    covar = scaled
    if gp.linear:
        linear = gpytorch.kernels.LinearKernel()
        covar = scaled + linear
    likelihood = gpytorch.likelihoods.GaussianLikelihood(
        noise_constraint=gpytorch.constraints.GreaterThan(1e-9)).double()

    class Exact(gpytorch.models.ExactGP):
        def __init__(self) -> None:
            super().__init__(x, y, likelihood)
            self.covar_module = covar

        def forward(self, t: torch.Tensor) -> gpytorch.distributions.MultivariateNormal:
            return gpytorch.distributions.MultivariateNormal(
                torch.zeros(t.shape[0], dtype=torch.float64), self.covar_module(t))

    model = Exact().double()
    base.lengthscale = torch.tensor(hyp.lengthscales[j], dtype=torch.float64).reshape(1, d)
    scaled.outputscale = torch.tensor(hyp.signal_variance[j], dtype=torch.float64)
    if gp.linear:
        linear.variance = torch.tensor(hyp.linear_variance[j], dtype=torch.float64)
    likelihood.noise = torch.tensor([hyp.noise_variance[j]], dtype=torch.float64)
    model.eval()
    with torch.no_grad(), gpytorch.settings.fast_pred_var(False), \
            gpytorch.settings.fast_computations(False, False, False), \
            gpytorch.settings.max_cholesky_size(10**9):
        latent = model(torch.tensor(query, dtype=torch.float64))
        return latent.mean.numpy(), latent.variance.numpy()


def _evaluate(function: ca.Function, gp: GPResidualModel, query: np.ndarray) -> list:
    theta = gp.parameter_vector()
    outputs = [function(z, theta) for z in query]
    return [np.array([np.asarray(out[i]) for out in outputs]) for i in range(len(outputs[0]))]


@pytest.mark.parametrize("kernel, linear, width", CASES)
def test_mean_and_variance_match_gpytorch(kernel: str, linear: bool, width: int) -> None:
    gp = _model(kernel, linear, width)
    query = _queries(width)
    mean, variance = _evaluate(gp.casadi_mean_variance(), gp, query)
    hyp = gp.hyperparameters_
    for j in range(2):
        ref_mean, ref_variance = _gpytorch_posterior(gp, j, query)
        scale = hyp.target_scale[j]
        np.testing.assert_allclose((mean[:, j, 0] - hyp.target_mean[j]) / scale, ref_mean,
                                   rtol=0, atol=1e-10)
        np.testing.assert_allclose(variance[:, j, 0] / scale**2, ref_variance,
                                   rtol=0, atol=1e-10)


@pytest.mark.parametrize("kernel, linear, width", CASES[::3])
def test_numpy_predict_equals_casadi(kernel: str, linear: bool, width: int) -> None:
    gp = _model(kernel, linear, width)
    query = _queries(width)
    mean, variance = _evaluate(gp.casadi_mean_variance(), gp, query)
    np_mean, np_variance = gp.predict(query)
    np.testing.assert_allclose(np_mean, mean[:, :, 0], rtol=0, atol=1e-12)
    np.testing.assert_allclose(np_variance, variance[:, :, 0], rtol=0, atol=1e-12)


@pytest.mark.parametrize("kernel, linear, width", CASES)
def test_jacobians_match_finite_differences(kernel: str, linear: bool, width: int) -> None:
    gp = _model(kernel, linear, width)
    function, theta = gp.casadi_function(), gp.parameter_vector()
    z = ca.MX.sym("z", width)
    mean, std, jacobian = function(z, theta)
    std_jacobian = ca.Function("dstd", [z], [ca.jacobian(std, z)])
    step = 1e-6
    for point in _queries(width)[::3]:
        numeric = np.zeros((2, 2, width))
        for i in range(width):
            offset = np.zeros(width)
            offset[i] = step
            plus = [np.asarray(v).ravel() for v in function(point + offset, theta)[:2]]
            minus = [np.asarray(v).ravel() for v in function(point - offset, theta)[:2]]
            numeric[0, :, i] = (plus[0] - minus[0]) / (2 * step)
            numeric[1, :, i] = (plus[1] - minus[1]) / (2 * step)
        closed_form = np.asarray(function(point, theta)[2])
        np.testing.assert_allclose(closed_form, numeric[0], rtol=1e-6, atol=1e-7)
        np.testing.assert_allclose(np.asarray(std_jacobian(point)), numeric[1],
                                   rtol=1e-5, atol=1e-7)


@pytest.mark.parametrize("kernel, linear, width", CASES[::2])
def test_closed_form_jacobian_equals_ad(kernel: str, linear: bool, width: int) -> None:
    gp = _model(kernel, linear, width)
    z = ca.MX.sym("z", width)
    mean, _, jacobian = gp.casadi_function()(z, gp.parameter_vector())
    both = ca.Function("both", [z], [jacobian, ca.jacobian(mean, z)])
    for point in np.vstack([_queries(width), gp.Z_[:3]]):
        closed_form, automatic = both(point)
        np.testing.assert_allclose(np.asarray(closed_form), np.asarray(automatic),
                                   rtol=1e-10, atol=1e-11)


@pytest.mark.parametrize("kernel, linear", [("rbf", True), ("matern52", False)])
def test_padding_contributes_nothing(kernel: str, linear: bool) -> None:
    tight = _model(kernel, linear, 3, max_points=20, n=20)
    padded = _model(kernel, linear, 3, max_points=150, n=20)
    assert padded.n_parameters > tight.n_parameters
    query = _queries(3)
    for a, b in zip(_evaluate(tight.casadi_function(), tight, query),
                    _evaluate(padded.casadi_function(), padded, query)):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-13)


@pytest.mark.parametrize("linear", [False, True])
def test_matern_derivatives_finite_at_training_inputs(linear: bool) -> None:
    gp = _model("matern52", linear, 3)
    z = ca.MX.sym("z", 3)
    mean, std, jacobian = gp.casadi_function()(z, gp.parameter_vector())
    second = [ca.hessian(mean[j], z)[0] for j in range(2)]
    second += [ca.hessian(std[j], z)[0] for j in range(2)]
    second += [ca.hessian(jacobian[0, i], z)[0] for i in range(3)]  # third derivatives
    function = ca.Function("second", [z], second)
    for point in gp.Z_[:5]:
        for value in function(point):
            assert np.all(np.isfinite(np.asarray(value)))


def test_distance_eps_is_what_keeps_matern_hessians_finite(monkeypatch) -> None:
    monkeypatch.setattr(safempc.models.kernels, "DISTANCE_EPS", 0.0)
    gp = _model("matern52", False, 3)
    z = ca.MX.sym("z", 3)
    mean, std, _ = gp.casadi_function()(z, gp.parameter_vector())
    function = ca.Function("h", [z], [ca.hessian(std[0], z)[0]])
    assert not np.all(np.isfinite(np.asarray(function(gp.Z_[0]))))


def test_std_is_positive_upper_bound_of_variance() -> None:
    gp = _model("matern52", True, 3)
    query = np.vstack([_queries(3), gp.Z_])
    _, variance = _evaluate(gp.casadi_mean_variance(), gp, query)
    _, std, _ = _evaluate(gp.casadi_function(), gp, query)
    assert np.all(std > 0)
    assert np.all(std**2 >= variance)
    np.testing.assert_allclose(std**2, variance, rtol=1e-5)


def test_function_object_and_protocol() -> None:
    gp = _model("rbf", False, 3)
    assert isinstance(gp, ResidualModel)
    function = gp.casadi_function()
    assert gp.casadi_function() is function
    gp.add(np.zeros(3), np.zeros(2))
    assert gp.casadi_function() is function
    assert function.size_in(0) == (3, 1) and function.size_in(1) == (gp.n_parameters, 1)
    assert function.size_out(2) == (2, 3)
    assert gp.parameter_vector().shape == (gp.n_parameters,)
    assert (gp.n_inputs, gp.n_outputs) == (3, 2)


def test_input_map_equals_model_on_mapped_inputs() -> None:
    Z, Y = _data(4)
    hyp = _hyperparameters(3, True)
    drop_first = np.eye(4)[1:]
    mapped = GPResidualModel("matern52", True, hyperparameters=hyp,
                             input_map=drop_first).fit(Z, Y)
    plain = GPResidualModel("matern52", True, hyperparameters=hyp).fit(Z[:, 1:], Y)
    query = _queries(4)
    a = _evaluate(mapped.casadi_function(), mapped, query)
    b = _evaluate(plain.casadi_function(), plain, query[:, 1:])
    np.testing.assert_allclose(a[0], b[0], atol=1e-12)
    np.testing.assert_allclose(a[1], b[1], atol=1e-12)
    np.testing.assert_allclose(a[2][:, :, 1:], b[2], atol=1e-12)
    np.testing.assert_array_equal(a[2][:, :, 0], 0.0)
