"""Guaranteed GP constants (safempc.models.gp_bounds): random pairs never exceed a bound.

Every case is fitted on seeded random data (hyperparameters by marginal likelihood, or fixed
for the tight cases that make a bound nearly attained). The "true" quantities are computed
independently of the module under test: the posterior weights from GPyTorch's kernel and a
dense solve, the stationary mean from them, the exact Hessian of the exported mean by CasADi.
The largest ratio of each bound is printed (``pytest -s``).
"""

from __future__ import annotations

import casadi as ca
import gpytorch
import numpy as np
import pytest
import torch

from safempc.models.exceptions import DimensionError, NotFittedError, ParameterError
from safempc.models.gp import GPHyperparameters, GPResidualModel
from safempc.models.gp_bounds import (KAPPA, ConstantsLayout, GuaranteedConstants,
                                      casadi_increment_factor, casadi_unpack, correlation,
                                      guaranteed_constants, increment_factor, pack_constants,
                                      unpack_constants)

FITTED = [(kernel, linear) for kernel in ("matern52", "rbf") for linear in (False, True)]


def _data(n: int, seed: int, width: int = 3) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    Z = rng.uniform(-1.0, 1.0, (n, width))
    Y = np.column_stack([np.sin(2.0 * Z[:, 0]) + 0.5 * Z[:, 1] * Z[:, 2],
                         Z[:, 0] - 0.3 * Z[:, 1] + np.cos(2.0 * Z[:, 2])])
    return Z, Y + 0.05 * rng.normal(size=Y.shape)


def _build(name: str) -> GPResidualModel:
    if name.startswith("fitted"):
        _, kernel, linear = name.split("-")
        gp = GPResidualModel(kernel, linear == "lin", max_points=30, n_iterations=25)
        return gp.fit(*_data(30, seed=len(name)))
    if name == "tight-matern":   # isolated points, tiny noise: (a) nearly attained near them
        Z = 3.0 * np.eye(3)[[0, 1, 2, 0, 1]] * np.array([[1], [1], [1], [-1], [-1]])
        Y = np.array([[1.0], [-0.5], [0.3], [0.8], [-1.2]])
        hyp = GPHyperparameters([[0.3, 0.4, 0.5]], [1.0], [1e-8])
        return GPResidualModel("matern52", False, max_points=5, noise_lower_bound=1e-9,
                               hyperparameters=hyp).fit(Z, Y)
    if name == "tight-linear":   # weak stationary part, few points: R_l dominates far out
        Z, Y = _data(4, seed=3)
        hyp = GPHyperparameters(np.ones((2, 3)), [0.01, 0.01], [1e-2, 1e-2], [1.0, 1.0])
        return GPResidualModel("rbf", True, max_points=4, hyperparameters=hyp).fit(Z, Y)
    if name.startswith("tight-curvature"):   # data = a second derivative of the kernel
        kernel, l = name.split("-")[-1], 0.5
        t = np.linspace(-2.0, 2.0, 33)
        Z = np.zeros((len(t), 3))
        Z[:, 0] = t
        r = np.abs(t) / l
        a = np.sqrt(5.0) * r
        y = ((r**2 - 1.0) * np.exp(-0.5 * r**2) if kernel == "rbf"
             else 5.0 / 3.0 * np.exp(-a) * (a**2 - a - 1.0)) / l**2   # d^2 k(z, 0) / dz_0^2
        hyp = GPHyperparameters([[l, l, l]], [1.0], [1e-8], None, [0.0], [1.0])
        return GPResidualModel(kernel, False, max_points=33, noise_lower_bound=1e-9,
                               hyperparameters=hyp).fit(Z, y[:, None])
    if name == "mapped":         # input map P (2 x 3): kernels see (z0, (z1 + z2) / 2)
        hyp = GPHyperparameters([[0.6, 0.8], [0.9, 0.5]], [1.2, 0.8], [1e-3, 2e-3],
                                [0.3, 0.5])
        gp = GPResidualModel("matern52", True, max_points=25,
                             input_map=[[1, 0, 0], [0, 0.5, 0.5]], hyperparameters=hyp)
        return gp.fit(*_data(25, seed=4))
    raise AssertionError(name)


NAMES = ([f"fitted-{k}-{'lin' if lin else 'nolin'}" for k, lin in FITTED]
         + ["tight-matern", "tight-linear", "tight-curvature-matern52", "tight-curvature-rbf",
            "mapped"])
MAX_RATIO: dict[tuple[str, str], float] = {}


@pytest.fixture(scope="module", params=NAMES)
def case(request: pytest.FixtureRequest) -> tuple[str, GPResidualModel]:
    return request.param, _build(request.param)


# ------------------------------------------------------------ independent references
def _gpytorch_gram(gp: GPResidualModel, j: int, A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """The stationary kernel of output j by GPyTorch (an independent implementation)."""
    ls, sf2, _, _ = gp.hyperparameters_.output(j)
    base = (gpytorch.kernels.RBFKernel(ard_num_dims=len(ls)) if gp.kernel == "rbf"
            else gpytorch.kernels.MaternKernel(nu=2.5, ard_num_dims=len(ls))).double()
    base.lengthscale = torch.tensor(ls[None, :], dtype=torch.float64)
    with torch.no_grad():
        return sf2 * base(torch.tensor(A), torch.tensor(B)).to_dense().numpy()


class Reference:
    """The posterior's parts recomputed from the data with GPyTorch's kernel."""

    def __init__(self, gp: GPResidualModel):
        self.gp, hyp = gp, gp.hyperparameters_
        self.P = np.eye(gp.n_inputs) if gp.input_map is None else np.asarray(gp.input_map, float)
        self.X = gp.Z_ @ self.P.T
        self.alphas, self.grams = [], []
        for j in range(gp.n_outputs):
            _, _, v, noise = hyp.output(j)
            K_s = _gpytorch_gram(gp, j, self.X, self.X)
            K = K_s + v * self.X @ self.X.T + noise * np.eye(len(self.X))
            y = (gp.Y_[:, j] - hyp.target_mean[j]) / hyp.target_scale[j]
            self.alphas.append(np.linalg.solve(K, y))
            self.grams.append(K_s)

    def norm(self, j: int) -> float:
        return float(np.sqrt(self.alphas[j] @ self.grams[j] @ self.alphas[j]))

    def stationary_mean(self, Z: np.ndarray) -> np.ndarray:
        """``c_j f_s,j(z)``, shape (N, n_outputs)."""
        hyp = self.gp.hyperparameters_
        return np.column_stack([hyp.target_scale[j] * _gpytorch_gram(
            self.gp, j, Z @ self.P.T, self.X) @ self.alphas[j] for j in range(len(self.alphas))])


def _pairs(gp: GPResidualModel, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Pairs near the data (from training points and uniform), far, tiny and large steps."""
    rng = np.random.default_rng(seed)
    n = gp.n_inputs
    starts = [gp.Z_[rng.integers(len(gp.Z_), size=150)], rng.uniform(-1.2, 1.2, (150, n)),
              rng.uniform(-10.0, 10.0, (150, n))]
    z = np.vstack(starts)
    directions = rng.normal(size=z.shape)
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    lengths = 10.0 ** rng.uniform(-6.0, 1.3, len(z))
    return z, z + lengths[:, None] * directions


def _record(name: str, bound: str, ratios: np.ndarray) -> float:
    worst = float(np.max(ratios))
    MAX_RATIO[(name, bound)] = max(worst, MAX_RATIO.get((name, bound), 0.0))
    print(f"\n{name:22s} {bound:26s} largest ratio {worst:.4f}")
    return worst


def _ratio(true: np.ndarray, bound: np.ndarray) -> np.ndarray:
    return np.where(true == 0.0, 0.0, np.abs(true) / np.where(bound > 0, bound, 1e-300))


# ------------------------------------------------------------ the property tests
def test_std_split_bound(case) -> None:
    name, gp = case
    constants = gp.guaranteed_constants()
    z, w = _pairs(gp)
    sd = lambda Z: np.sqrt(gp.predict(Z)[1])
    exported = gp.casadi_function().map(len(z))
    sd_casadi = lambda Z: np.asarray(exported(Z.T, gp.parameter_vector())[1]).T
    bounds = np.array([constants.std_increment(d) for d in w - z])
    worst = _record(name, "std (a) predict", _ratio(sd(w) - sd(z), bounds))
    worst_export = _record(name, "std (a) export", _ratio(sd_casadi(w) - sd_casadi(z), bounds))
    assert worst <= 1.0 and worst_export <= 1.0
    if name == "tight-matern":   # nearly attained: the bound is not vacuous
        assert worst > 0.9


def test_stationary_increment_bound(case) -> None:
    name, gp = case
    constants, reference = gp.guaranteed_constants(), Reference(gp)
    z, w = _pairs(gp, seed=1)
    true = reference.stationary_mean(w) - reference.stationary_mean(z)
    exact = np.array([constants.stationary_increment(d) for d in w - z])
    linear = np.array([constants.stationary_increment(d, linear=True) for d in w - z])
    assert _record(name, "zeroth order (c) exact", _ratio(true, exact)) <= 1.0
    assert _record(name, "zeroth order (c) linear", _ratio(true, linear)) <= 1.0
    assert np.all(exact <= linear * (1 + 1e-12))
    # The same through the model's own mean: its increment minus the linear part's.
    mean = lambda Z: gp.predict(Z)[0]
    full = mean(w) - mean(z) - (w - z) @ constants.linear_gradient.T
    np.testing.assert_allclose(full, true, rtol=1e-6, atol=1e-8 * np.abs(mean(z)).max())
    assert _record(name, "zeroth order (c) via mean", _ratio(full, exact * (1 + 1e-6)
                                                             + 1e-9)) <= 1.0


def _hessians(gp: GPResidualModel, Z: np.ndarray) -> np.ndarray:
    """Exact Hessians of the exported mean by CasADi, shape (N, n_outputs, n, n)."""
    z = ca.MX.sym("z", gp.n_inputs)
    theta = ca.MX.sym("theta", gp.n_parameters)
    mean = gp.casadi_function()(z, theta)[0]
    rows = [ca.vec(ca.hessian(mean[j], z)[0]) for j in range(gp.n_outputs)]
    values = ca.Function("h", [z, theta], [ca.vertcat(*rows)]).map(len(Z))(
        Z.T, gp.parameter_vector())
    n = gp.n_inputs
    return np.asarray(values).T.reshape(len(Z), gp.n_outputs, n, n)


def test_mean_curvature_bound(case) -> None:
    name, gp = case
    constants, reference = gp.guaranteed_constants(), Reference(gp)
    z, _ = _pairs(gp, seed=2)
    rng = np.random.default_rng(3)
    d = rng.normal(size=z.shape) * 10.0 ** rng.uniform(-2, 1, (len(z), 1))
    bounds = np.array([constants.curvature(di) for di in d])
    exact = np.einsum("ki,kjil,kl->kj", d, _hessians(gp, z), d)
    worst = _record(name, "curvature (b) CasADi", _ratio(exact, bounds))
    assert worst <= 1.0
    if name.startswith("tight-curvature"):   # at z = 0 along z_0 nearly attained
        e0 = np.eye(gp.n_inputs)[0]
        at_zero = e0 @ _hessians(gp, np.zeros((1, gp.n_inputs)))[0, 0] @ e0
        tight = _record(name, "curvature (b) at the peak",
                        _ratio(at_zero, constants.curvature(e0)))
        assert 0.8 < tight <= 1.0
    # Central second differences of the independently computed stationary mean, in steps
    # of 1e-3 in the stationary metric.
    r = np.array([constants.scaled_distance(di).max() for di in d])
    h = (1e-3 / r)[:, None]
    f = reference.stationary_mean
    fd = (f(z + h * d) - 2.0 * f(z) + f(z - h * d)) / h**2
    np.testing.assert_allclose(fd, exact, rtol=1e-3, atol=1e-4 * np.abs(bounds).max())
    assert _record(name, "curvature (b) differences", _ratio(fd, bounds * (1 + 1e-3))) <= 1.0


# ------------------------------------------------------------ cross-checks
def test_rkhs_norm_and_weights_independent(case) -> None:
    name, gp = case
    constants, reference = gp.guaranteed_constants(), Reference(gp)
    hyp = gp.hyperparameters_
    for j in range(gp.n_outputs):
        _, sf2, _, _ = hyp.output(j)
        norm = reference.norm(j)
        np.testing.assert_allclose(constants.stationary_norm[j],
                                   hyp.target_scale[j] * np.sqrt(sf2) * norm, rtol=1e-6)
        kernel_fourth = 25.0 if gp.kernel == "matern52" else 3.0
        np.testing.assert_allclose(constants.mean_curvature[j],
                                   hyp.target_scale[j] * np.sqrt(kernel_fourth * sf2) * norm,
                                   rtol=1e-6)
        # The minimum-norm interpolant of f_s on any points Q has norm^2
        # f(Q)^T K_QQ^{-1} f(Q) <= ||f_s||^2, with equality once Q contains the data.
        rng = np.random.default_rng(j)
        Q = rng.uniform(-1.0, 1.0, (6, gp.n_inputs))
        values = reference.stationary_mean(Q)[:, j] / hyp.target_scale[j]
        K_QQ = _gpytorch_gram(gp, j, Q @ reference.P.T, Q @ reference.P.T)
        assert values @ np.linalg.solve(K_QQ, values) <= norm**2 * (1 + 1e-9)
    if name == "tight-matern":   # a well-conditioned Gram: equality on Q = data + points
        Q = np.vstack([gp.Z_, [[0.0, 0.0, 0.0], [1.5, -1.5, 0.0]]])
        values = reference.stationary_mean(Q)[:, 0] / hyp.target_scale[0]
        K_QQ = _gpytorch_gram(gp, 0, Q, Q)
        np.testing.assert_allclose(values @ np.linalg.solve(K_QQ, values),
                                   reference.norm(0) ** 2, rtol=1e-8)


def test_linear_weight_covariance_and_gradient(case) -> None:
    name, gp = case
    constants, reference = gp.guaranteed_constants(), Reference(gp)
    hyp, X, P = gp.hyperparameters_, reference.X, reference.P
    for j in range(gp.n_outputs):
        ls, sf2, v, noise = hyp.output(j)
        c = hyp.target_scale[j]
        K = reference.grams[j] + v * X @ X.T + noise * np.eye(len(X))
        Sigma = v * np.eye(X.shape[1]) - v**2 * X.T @ np.linalg.solve(K, X)
        R_l = constants.std_linear[j]
        np.testing.assert_allclose(R_l.T @ R_l, c**2 * P.T @ Sigma @ P,
                                   atol=1e-9 * max(c**2 * v, 1e-300))
        R_s = constants.std_stationary[j]
        np.testing.assert_allclose(R_s.T @ R_s, c**2 * KAPPA[gp.kernel] * sf2
                                   * P.T @ np.diag(ls**-2.0) @ P, rtol=1e-10, atol=1e-12)
        D = constants.curvature_metric[j]
        np.testing.assert_allclose(D.T @ D, P.T @ np.diag(ls**-2.0) @ P, rtol=1e-10,
                                   atol=1e-12)
        np.testing.assert_allclose(constants.linear_gradient[j],
                                   c * v * reference.alphas[j] @ X @ P, rtol=1e-6,
                                   atol=1e-9)
    if not gp.linear:
        assert not np.any(constants.std_linear) and not np.any(constants.linear_gradient)


def test_methods_agree_with_constants(case) -> None:
    name, gp = case
    constants = gp.guaranteed_constants()
    R_s, R_l = gp.std_metric_factors()
    C, D = gp.mean_curvature_bound()
    for got, want in ((R_s, constants.std_stationary), (R_l, constants.std_linear),
                      (C, constants.mean_curvature), (D, constants.curvature_metric),
                      (gp.stationary_mean_bound(), constants.stationary_norm),
                      (gp.linear_mean_gradient(), constants.linear_gradient)):
        np.testing.assert_array_equal(got, want)


def test_pack_unpack_round_trip(case) -> None:
    name, gp = case
    constants = gp.guaranteed_constants()
    vector = gp.guaranteed_constant_vector()
    layout = ConstantsLayout(gp.n_outputs, gp.n_inputs)
    assert vector.shape == (layout.size,) == (gp.n_outputs * (3 * 9 + 3 + 2),)
    back = unpack_constants(vector, gp.n_outputs, gp.n_inputs, gp.kernel)
    for field in ("std_stationary", "std_linear", "curvature_metric", "mean_curvature",
                  "stationary_norm", "linear_gradient"):
        np.testing.assert_array_equal(getattr(back, field), getattr(constants, field))
    p = ca.SX.sym("p", layout.size)
    parts = casadi_unpack(p, gp.n_outputs, gp.n_inputs)
    evaluate = ca.Function("u", [p], [parts[-1]["std_linear"], parts[-1]["mean_curvature"],
                                      parts[-1]["linear_gradient"]])
    R_l, C, g = evaluate(vector)
    np.testing.assert_array_equal(np.asarray(R_l), constants.std_linear[-1])
    assert float(C) == constants.mean_curvature[-1]
    np.testing.assert_array_equal(np.asarray(g).ravel(), constants.linear_gradient[-1])


# ------------------------------------------------------------ the function of r
@pytest.mark.parametrize("kernel", ["matern52", "rbf"])
def test_increment_factor_known_values(kernel: str) -> None:
    import mpmath
    mpmath.mp.dps = 40
    r = np.concatenate([[0.0], np.logspace(-12, 2.5, 300)])
    five = mpmath.sqrt(5)

    def exact(x: float) -> float:
        x = mpmath.mpf(x)
        rho = mpmath.exp(-x * x / 2) if kernel == "rbf" else \
            (1 + five * x + 5 * x * x / 3) * mpmath.exp(-five * x)
        return float(mpmath.sqrt(2 * (1 - rho)))

    value = increment_factor(kernel, r)
    np.testing.assert_allclose(value, [exact(x) for x in r], rtol=1e-12, atol=0)
    np.testing.assert_allclose(value**2, 2 * (1 - correlation(kernel, r)), atol=1e-14)
    assert np.all(value <= np.sqrt(KAPPA[kernel]) * r * (1 + 1e-15))
    x = ca.SX.sym("r")
    expression = casadi_increment_factor(kernel, x)
    function = ca.Function("f", [x], [expression, ca.jacobian(expression, x)])
    symbolic = np.array([float(function(ri)[0]) for ri in r])
    np.testing.assert_allclose(symbolic, value, rtol=1e-14, atol=0)
    assert float(function(0.0)[1]) == pytest.approx(np.sqrt(KAPPA[kernel]))
    with pytest.raises(ParameterError, match="r"):
        increment_factor(kernel, [-1.0])


# ------------------------------------------------------------ bad input
def test_unfitted_raises_not_fitted() -> None:
    for call in (lambda gp: gp.guaranteed_constants(), lambda gp: gp.std_metric_factors(),
                 lambda gp: gp.mean_curvature_bound(), lambda gp: gp.stationary_mean_bound(),
                 lambda gp: gp.linear_mean_gradient(),
                 lambda gp: gp.guaranteed_constant_vector()):
        with pytest.raises(NotFittedError):
            call(GPResidualModel())


def test_unsupported_kernel_is_named() -> None:
    gp = _build("tight-matern")
    gp.kernel = "matern32"
    with pytest.raises(ParameterError, match="matern32"):
        gp.guaranteed_constants()
    with pytest.raises(ParameterError, match="periodic"):
        guaranteed_constants("periodic", gp.hyperparameters_, gp.Z_, gp._alpha, np.eye(3))
    with pytest.raises(ParameterError, match="periodic"):
        increment_factor("periodic", 1.0)


def test_constants_check_shapes() -> None:
    constants = _build("tight-matern").guaranteed_constants()
    fields = {name: getattr(constants, name) for name in
              ("std_stationary", "std_linear", "curvature_metric", "mean_curvature",
               "stationary_norm", "linear_gradient")}
    with pytest.raises(DimensionError, match="linear_gradient"):
        GuaranteedConstants(**{**fields, "linear_gradient": np.zeros((1, 2))}, kernel="rbf")
    with pytest.raises(ParameterError, match="mean_curvature"):
        GuaranteedConstants(**{**fields, "mean_curvature": [-1.0]}, kernel="rbf")
    with pytest.raises(DimensionError, match="vector"):
        unpack_constants(np.zeros(3), 1, 3, "rbf")
    with pytest.raises(DimensionError, match="p"):
        casadi_unpack(ca.SX.sym("p", 3), 1, 3)
    assert pack_constants(constants).shape == (ConstantsLayout(1, 3).size,)


# ------------------------------------------------------------ coverage of the intervals
def test_coverage_known_answer() -> None:
    gp = _build("mapped")
    Z = np.random.default_rng(5).uniform(-2.0, 2.0, (5, 3))
    mean, std, _ = gp.casadi_function().map(5)(Z.T, gp.parameter_vector())
    mean, std = np.asarray(mean).T, np.asarray(std).T
    t = np.array([[0.5, 1.0], [-1.99, 1.0], [2.5, 1.0], [0.0, -1.0], [-3.0, 4.0]])
    result = gp.coverage(Z, mean + t * std, beta=2.0)
    np.testing.assert_allclose(result.share, [3 / 5, 4 / 5])
    np.testing.assert_allclose(result.worst_ratio, [3.0, 4.0], rtol=1e-9)
    assert result.n_points == 5 and result.beta == 2.0 and not result.held
    wide = gp.coverage(Z, mean + t * std, beta=4.5)
    np.testing.assert_array_equal(wide.share, [1.0, 1.0])
    assert wide.held


def test_coverage_bad_input() -> None:
    gp = _build("mapped")
    Z = np.zeros((4, 3))
    with pytest.raises(DimensionError, match="residuals"):
        gp.coverage(Z, np.zeros((4, 3)), 2.0)
    with pytest.raises(ParameterError, match="beta"):
        gp.coverage(Z, np.zeros((4, 2)), 0.0)
    with pytest.raises(NotFittedError):
        GPResidualModel().coverage(Z, np.zeros((4, 2)), 2.0)


def test_constants_are_computed_once_per_state_of_the_data() -> None:
    """The constants are cached for unchanged data (the controller reads them at every
    solve) and follow every change: after ``add`` (a rank-one update and a reselection at
    capacity) and after a refit they equal a fresh model's on the same data; the cached
    arrays are read-only."""
    hyp = _build("fitted-matern52-lin").hyperparameters_
    Z, Y = _data(40, seed=5)
    gp = GPResidualModel("matern52", True, max_points=30, hyperparameters=hyp)
    gp.fit(Z[:20], Y[:20])
    first = gp.guaranteed_constants()
    assert gp.guaranteed_constants() is first
    with pytest.raises(ValueError, match="read-only"):
        first.mean_curvature[...] = 0.0

    def fresh(model: GPResidualModel) -> np.ndarray:
        again = GPResidualModel("matern52", True, max_points=30,
                                hyperparameters=model.hyperparameters_)
        return again.fit(model.Z_, model.Y_).guaranteed_constant_vector()

    for batch in (slice(20, 21), slice(21, 40)):      # below, then beyond the capacity
        gp.add(Z[batch], Y[batch])
        assert gp.guaranteed_constants() is not first
        np.testing.assert_allclose(gp.guaranteed_constant_vector(), fresh(gp), rtol=1e-9)
        first = gp.guaranteed_constants()
