"""GPResidualModel data handling: online updates, subset selection, information gain,
hyperparameter fitting, Lipschitz estimates."""

from __future__ import annotations

import numpy as np
import pytest

from safempc.models.dynamics import LinearModel
from safempc.models.gp import GPHyperparameters, GPResidualModel, residual_data
from safempc.models.selection import greedy_max_variance


def _data(n: int, width: int = 3, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    Z = rng.uniform(-1.0, 1.0, (n, width))
    Y = np.column_stack([np.sin(2.0 * Z[:, 0]) * Z[:, 1], Z[:, 2] ** 2 - 0.5])
    return Z, Y + 0.01 * rng.normal(size=Y.shape)


def _rbf(A: np.ndarray, B: np.ndarray, lengthscales: np.ndarray, variance: float) -> np.ndarray:
    """An independent RBF kernel: elementwise differences, no expansions."""
    diff = (A[:, None, :] - B[None, :, :]) / lengthscales
    return variance * np.exp(-0.5 * np.sum(diff**2, axis=2))


HYP = GPHyperparameters([[0.6, 0.8, 1.0], [1.0, 0.7, 0.5]], [1.0, 0.5], [1e-3, 1e-2],
                        [0.2, 0.1])


def _predictions(gp: GPResidualModel, seed: int = 5) -> tuple[np.ndarray, ...]:
    query = np.random.default_rng(seed).uniform(-1.2, 1.2, (20, 3))
    theta = gp.parameter_vector()
    outputs = [gp.casadi_function()(z, theta) for z in query]
    return tuple(np.array([np.asarray(out[i]) for out in outputs]) for i in range(3))


@pytest.mark.parametrize("max_points, n_first", [(150, 10), (15, 10)])
def test_add_equals_fresh_fit(max_points: int, n_first: int) -> None:
    Z, Y = _data(20)
    online = GPResidualModel("matern52", True, max_points=max_points,
                             hyperparameters=HYP).fit(Z[:n_first], Y[:n_first])
    online.add(Z[n_first], Y[n_first])                 # one point
    online.add(Z[n_first + 1:], Y[n_first + 1:])       # a batch
    fresh = GPResidualModel("matern52", True, max_points=max_points,
                            hyperparameters=online.hyperparameters_).fit(Z, Y)
    assert online.Z_.shape[0] == min(20, max_points)
    np.testing.assert_array_equal(np.sort(online.Z_, axis=0), np.sort(fresh.Z_, axis=0))
    for a, b in zip(_predictions(online), _predictions(fresh)):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-9)
    assert online.information_gain() == pytest.approx(fresh.information_gain(), abs=1e-9)


def test_add_keeps_standardisation_unless_refit() -> None:
    Z, Y = _data(20)
    gp = GPResidualModel("rbf", True, hyperparameters=HYP).fit(Z[:10], Y[:10])
    before = gp.hyperparameters_.target_mean.copy()
    gp.add(Z[10:], Y[10:] + 5.0)
    np.testing.assert_array_equal(gp.hyperparameters_.target_mean, before)
    gp.add(Z[:1], Y[:1], refit=True)
    np.testing.assert_allclose(gp.hyperparameters_.target_mean, gp.Y_.mean(axis=0))


def test_information_gain_matches_direct_log_det() -> None:
    Z, Y = _data(12)
    hyp = GPHyperparameters([[0.6, 0.8, 1.0], [1.0, 0.7, 0.5]], [1.0, 0.5], [1e-3, 1e-2])
    gp = GPResidualModel("rbf", False, hyperparameters=hyp).fit(Z, Y)
    direct = 0.0
    for j in range(2):
        K = _rbf(Z, Z, hyp.lengthscales[j], hyp.signal_variance[j])
        sign, logdet = np.linalg.slogdet(np.eye(12) + K / hyp.noise_variance[j])
        assert sign > 0
        direct += 0.5 * logdet
    assert gp.information_gain() == pytest.approx(direct, rel=1e-10)


def test_information_gain_of_one_isolated_point() -> None:
    # two far-apart points: K is diagonal and the gain is m * 0.5 * log(1 + s2 / noise)
    Z = np.array([[0.0, 0.0, 0.0], [100.0, 0.0, 0.0]])
    hyp = GPHyperparameters([[1.0, 1.0, 1.0]], [2.0], [0.5])
    gp = GPResidualModel("matern52", False, hyperparameters=hyp).fit(Z, np.array([0.0, 1.0]))
    assert gp.information_gain() == pytest.approx(np.log(1.0 + 2.0 / 0.5), rel=1e-12)


def test_selection_keeps_isolated_points_and_one_per_cluster() -> None:
    rng = np.random.default_rng(3)
    centres = np.array([[0.0, 0.0, 0.0], [5.0, 0.0, 0.0], [0.0, 5.0, 0.0]])
    clusters = np.vstack([c + 1e-3 * rng.normal(size=(20, 3)) for c in centres])
    isolated = np.array([[10.0, 10.0, 0.0], [-5.0, 0.0, 5.0], [0.0, -6.0, -6.0],
                         [8.0, -8.0, 3.0], [-9.0, 4.0, -2.0]])
    Z = np.vstack([clusters, isolated])
    Y = np.column_stack([np.sin(Z[:, 0]), np.cos(Z[:, 1])])
    hyp = GPHyperparameters([[1.0, 1.0, 1.0], [0.8, 0.8, 0.8]], [1.0, 1.0], [1e-2, 1e-2])
    gp = GPResidualModel("rbf", False, max_points=8, hyperparameters=hyp).fit(Z, Y)
    kept = {tuple(row) for row in gp.Z_}
    assert all(tuple(row) in kept for row in isolated)
    for centre in centres:
        assert np.sum(np.linalg.norm(gp.Z_ - centre, axis=1) < 0.1) == 1


def test_greedy_choice_maximises_the_summed_posterior_variance() -> None:
    rng = np.random.default_rng(4)
    X = rng.uniform(-2.0, 2.0, (40, 3))
    hyp = GPHyperparameters([[0.7, 1.0, 1.3], [1.2, 0.5, 0.9]], [1.0, 2.0], [1e-2, 1e-1])
    chosen = greedy_max_variance(X, hyp, "rbf", 12)
    for t in range(12):
        S = chosen[:t]
        total = np.zeros(40)
        for j in range(2):
            ls, sf2, noise = hyp.lengthscales[j], hyp.signal_variance[j], hyp.noise_variance[j]
            k_xs = _rbf(X, X[S], ls, sf2)
            K_ss = _rbf(X[S], X[S], ls, sf2) + noise * np.eye(t)
            total += sf2 - np.sum(k_xs * np.linalg.solve(K_ss, k_xs.T).T, axis=1)
        total[S] = -np.inf
        assert total[chosen[t]] == pytest.approx(total.max(), rel=1e-9)


def test_fit_is_deterministic_and_respects_noise_bound() -> None:
    Z, _ = _data(30)
    Y = np.sin(2.0 * Z[:, :1]) * 3.0 + 1.0  # noise-free
    settings = dict(kernel="matern52", linear=True, noise_lower_bound=1e-3, n_iterations=30)
    first = GPResidualModel(**settings).fit(Z, Y)
    second = GPResidualModel(**settings).fit(Z, Y)
    np.testing.assert_array_equal(first.parameter_vector(), second.parameter_vector())
    assert first.hyperparameters_.noise_variance[0] >= 1e-3
    np.testing.assert_allclose(first.hyperparameters_.target_mean, Y.mean(axis=0))
    np.testing.assert_allclose(first.hyperparameters_.target_scale, Y.std(axis=0))
    mean, _ = first.predict(Z)
    assert np.max(np.abs(mean - Y)) < 0.1 * np.std(Y)


@pytest.mark.parametrize("optimizer", ["adam", "lbfgs"])
def test_fitting_improves_the_marginal_likelihood(optimizer: str) -> None:
    Z, Y = _data(30)

    def neg_log_marginal(gp: GPResidualModel) -> float:
        hyp = gp.hyperparameters_
        total = 0.0
        for j in range(2):
            y = (gp.Y_[:, j] - hyp.target_mean[j]) / hyp.target_scale[j]
            K = _rbf(gp.Z_, gp.Z_, hyp.lengthscales[j], hyp.signal_variance[j])
            K += hyp.linear_variance[j] * gp.Z_ @ gp.Z_.T + hyp.noise_variance[j] * np.eye(30)
            total += 0.5 * (y @ np.linalg.solve(K, y) + np.linalg.slogdet(K)[1])
        return total

    initial = GPResidualModel("rbf", True, n_iterations=1, learning_rate=1e-9).fit(Z, Y)
    trained = GPResidualModel("rbf", True, optimizer=optimizer, n_iterations=40,
                              learning_rate=0.05 if optimizer == "adam" else 1.0).fit(Z, Y)
    assert neg_log_marginal(trained) < neg_log_marginal(initial) - 5.0
    # passing the fitted hyperparameters back reproduces the model exactly
    again = GPResidualModel("rbf", True, hyperparameters=trained.hyperparameters_).fit(Z, Y)
    np.testing.assert_array_equal(again.parameter_vector(), trained.parameter_vector())


def _std_and_mean_derivatives(gp: GPResidualModel, point: np.ndarray, step: float = 1e-5
                              ) -> tuple[np.ndarray, np.ndarray]:
    """Central differences at ``point``: the std gradients, shape (n_out, n_in), and the
    mean Hessians (differences of the exported mean Jacobian), shape (n_out, n_in, n_in)."""
    function, theta = gp.casadi_function(), gp.parameter_vector()
    n_in, n_out = gp.n_inputs, gp.n_outputs
    grads, hessians = np.zeros((n_out, n_in)), np.zeros((n_out, n_in, n_in))
    for i in range(n_in):
        e = np.zeros(n_in)
        e[i] = step
        plus, minus = function(point + e, theta), function(point - e, theta)
        grads[:, i] = np.ravel(np.asarray(plus[1]) - np.asarray(minus[1])) / (2 * step)
        hessians[:, :, i] = (np.asarray(plus[2]) - np.asarray(minus[2])) / (2 * step)
    return grads, hessians


def test_lipschitz_estimate_matches_finite_differences_on_the_samples() -> None:
    Z, Y = _data(25)
    gp = GPResidualModel("matern52", True, hyperparameters=HYP).fit(Z, Y)
    lower, upper = -np.ones(3), np.ones(3)
    estimate = gp.estimate_lipschitz(lower, upper, n_samples=50, safety_factor=1.0,
                                     rng=np.random.default_rng(7))
    points = np.vstack([lower + 2.0 * np.random.default_rng(7).random((50, 3)), gp.Z_])
    std_norm, hess_norm = np.zeros((2, len(points))), np.zeros((2, len(points)))
    for k, point in enumerate(points):
        grads, hessians = _std_and_mean_derivatives(gp, point)
        std_norm[:, k] = np.linalg.norm(grads, axis=1)
        hess_norm[:, k] = [np.linalg.norm(hessians[j], 2) for j in range(2)]
    np.testing.assert_allclose(estimate.std, std_norm.max(axis=1), rtol=1e-4)
    np.testing.assert_allclose(estimate.mean_gradient, hess_norm.max(axis=1), rtol=1e-4)
    doubled = gp.estimate_lipschitz(lower, upper, n_samples=50, safety_factor=2.0,
                                    rng=np.random.default_rng(7))
    np.testing.assert_allclose(doubled.std, np.minimum(2.0 * estimate.std,
                                                       gp.std_lipschitz_bound()))
    np.testing.assert_allclose(doubled.mean_gradient, 2.0 * estimate.mean_gradient)


def test_residual_data_from_transitions() -> None:
    prior = LinearModel([[1.0, 0.1], [0.0, 1.0]], [[0.0], [0.1]])
    rng = np.random.default_rng(0)
    X, U = rng.normal(size=(5, 2)), rng.normal(size=(5, 1))
    X_next = X @ prior.A.T + U @ prior.B.T + np.array([0.5, -0.25])
    Z, Y = residual_data(X, U, X_next, prior)
    np.testing.assert_array_equal(Z, np.hstack([X, U]))
    np.testing.assert_allclose(Y, np.tile([0.5, -0.25], (5, 1)), atol=1e-14)


def test_fit_does_not_explain_noise_with_short_lengthscales() -> None:
    """Targets = linear function + white noise of std 0.01 (the pendulum's theta residual
    looks like this). From a small initial noise the marginal likelihood has an
    over-fitting optimum (short lengthscales, tiny noise); the fit must find the noise."""
    rng = np.random.default_rng(0)
    Z = rng.uniform(-1.0, 1.0, size=(200, 3))
    signal = Z @ np.array([-0.002, -0.003, -0.018])
    Y = np.column_stack([signal + 0.01 * rng.standard_normal(200),
                         np.sin(2 * Z[:, 0]) + 0.01 * rng.standard_normal(200)])
    gp = GPResidualModel("matern52", True, max_points=200).fit(Z, Y)
    hyp = gp.hyperparameters_
    noise_std = np.sqrt(hyp.noise_variance) * hyp.target_scale
    assert 0.007 < noise_std[0] < 0.013, noise_std
    Z_test = rng.uniform(-0.8, 0.8, size=(100, 3))
    mean, _ = gp.predict(Z_test)
    error = mean[:, 0] - Z_test @ np.array([-0.002, -0.003, -0.018])
    assert np.mean(np.abs(error)) < 0.003, np.mean(np.abs(error))


@pytest.mark.parametrize("kernel,linear", [("rbf", False), ("matern52", True)])
def test_std_lipschitz_bound_holds_on_random_pairs(kernel: str, linear: bool) -> None:
    """The data-independent bound is >= every difference quotient of the exported std,
    including pairs straddling training points (where the std is steepest), and it is
    attained to within a factor 2.5 by some pair (measured: 0.58-0.67 of it)."""
    rng = np.random.default_rng(3)
    Z = rng.uniform(-1.0, 1.0, size=(30, 3))
    Y = np.column_stack([np.sin(3 * Z[:, 0]), Z[:, 1] * Z[:, 2]]) \
        + 0.01 * rng.standard_normal((30, 2))
    gp = GPResidualModel(kernel, linear, n_iterations=30).fit(Z, Y)
    bound = gp.std_lipschitz_bound()
    a = np.vstack([rng.uniform(-2, 2, size=(3000, 3)), Z + 1e-3 * rng.standard_normal(Z.shape)])
    b = a + rng.normal(scale=rng.choice([1e-3, 1e-2, 1e-1, 1.0], size=(a.shape[0], 1)),
                       size=a.shape)
    _, va = gp.predict(a)
    _, vb = gp.predict(b)
    quotient = np.abs(np.sqrt(va) - np.sqrt(vb)) / np.linalg.norm(a - b, axis=1)[:, None]
    assert np.all(quotient <= bound * (1 + 1e-9))
    assert np.all(quotient.max(axis=0) > 0.4 * bound)
    # In the kernel metric the bound is 1 for every output, and just as tight.
    np.testing.assert_array_equal(gp.std_lipschitz_bound("kernel"), np.ones(2))
    metric = gp.kernel_metric()
    delta = a - b
    norms = np.sqrt(np.einsum("ni,jik,nk->nj", delta, metric, delta))
    quotient = np.abs(np.sqrt(va) - np.sqrt(vb)) / norms
    assert np.all(quotient <= 1 + 1e-9)
    assert np.all(quotient.max(axis=0) > 0.4)


def test_kernel_metric_estimate_matches_finite_differences_with_an_input_map() -> None:
    """With the input map dropping z_0, the metric is singular along z_0 and the sampled
    constants are the dual-norm maxima of finite-difference gradients and Hessians."""
    Z, Y = _data(25, width=4)
    P = np.eye(4)[1:]
    hyp = GPHyperparameters([[0.6, 0.8, 1.0], [1.0, 0.7, 0.5]], [1.0, 0.5], [1e-3, 1e-2],
                            [0.2, 0.1])
    gp = GPResidualModel("matern52", True, hyperparameters=hyp, input_map=P).fit(Z, Y)
    metric = gp.kernel_metric()
    assert metric.shape == (2, 4, 4)
    np.testing.assert_array_equal(metric[:, 0, :], 0.0)
    scale2 = gp.hyperparameters_.target_scale ** 2
    expected = scale2[:, None] * (5.0 / 3.0 * hyp.signal_variance[:, None]
                                  / hyp.lengthscales ** 2 + hyp.linear_variance[:, None])
    np.testing.assert_allclose(np.diagonal(metric, axis1=1, axis2=2)[:, 1:], expected)
    lower, upper = -np.ones(4), np.ones(4)
    estimate = gp.estimate_lipschitz(lower, upper, n_samples=30, safety_factor=1.0,
                                     rng=np.random.default_rng(2), metric="kernel")
    np.testing.assert_array_equal(estimate.metric, metric)
    points = np.vstack([lower + 2.0 * np.random.default_rng(2).random((30, 4)), gp.Z_])
    roots = np.sqrt(np.diagonal(metric, axis1=1, axis2=2)[:, 1:])     # R_j = diag(roots) P
    std_dual, hess_dual = np.zeros((2, len(points))), np.zeros((2, len(points)))
    for k, point in enumerate(points):
        grads, hessians = _std_and_mean_derivatives(gp, point)
        assert np.all(np.abs(grads[:, 0]) < 1e-8)            # flat along the dropped input
        for j in range(2):
            std_dual[j, k] = np.linalg.norm(grads[j, 1:] / roots[j])
            scaled = hessians[j, 1:, 1:] / np.outer(roots[j], roots[j])
            hess_dual[j, k] = np.linalg.norm(scaled, 2)
    np.testing.assert_allclose(estimate.std, np.minimum(std_dual.max(axis=1), 1.0), rtol=1e-4)
    np.testing.assert_allclose(estimate.mean_gradient, hess_dual.max(axis=1), rtol=1e-4)
    with pytest.raises(ValueError, match="metric"):
        gp.estimate_lipschitz(lower, upper, metric="mahalanobis")


def test_information_gain_of_given_inputs() -> None:
    """On the kept set it equals the factor-based value; beyond max_points it counts the
    dropped points too (so it keeps growing where the kept set's value is capped)."""
    rng = np.random.default_rng(5)
    Z = rng.uniform(-1, 1, size=(40, 3))
    Y = np.column_stack([np.sin(Z[:, 0]), np.cos(Z[:, 1])])
    gp = GPResidualModel("matern52", True, max_points=30, hyperparameters=HYP).fit(Z, Y)
    assert gp.information_gain(gp.Z_) == pytest.approx(gp.information_gain(), rel=1e-10)
    assert gp.information_gain(Z) > gp.information_gain() + 1e-3
