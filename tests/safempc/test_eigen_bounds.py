"""Upper bounds of lambda_max(Q (I + K^T K)): soundness, ordering, equality, smoothness."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from safempc.models.exceptions import ParameterError
from safempc.eigen_bounds import DEFAULT_EIGENVALUE_BOUND, EIGENVALUE_BOUNDS, \
    lambda_max_upper_bound, schatten_bound

ORDER = sorted(EIGENVALUE_BOUNDS, key=EIGENVALUE_BOUNDS.get)  # trace ... schatten16


def _true_lambda_max(Q: np.ndarray, K: np.ndarray) -> float:
    # Q S is similar to S^(1/2) Q S^(1/2); use the symmetric form for an accurate reference.
    S = np.eye(Q.shape[0]) + K.T @ K
    w, V = np.linalg.eigh(S)
    root = V @ np.diag(np.sqrt(w)) @ V.T
    return float(np.linalg.eigvalsh(root @ Q @ root).max())


def _bound_functions(n: int, m: int) -> ca.Function:
    Q = ca.SX.sym("Q", n, n)
    K = ca.SX.sym("K", m, n)
    return ca.Function("bounds", [Q, K],
                       [ca.vertcat(*[lambda_max_upper_bound(Q, K, name) for name in ORDER])])


def _random_pair(n: int, m: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    rank = rng.integers(1, n + 1)
    L = rng.standard_normal((n, rank)) * 10.0 ** rng.uniform(-3, 2, size=rank)
    K = rng.standard_normal((m, n)) * 10.0 ** rng.uniform(-2, 1)
    return L @ L.T, K


@pytest.mark.parametrize("n,m", [(2, 1), (3, 2), (4, 1), (6, 3)])
def test_every_bound_is_an_upper_bound_and_ordered(n: int, m: int) -> None:
    """On 1500 random PSD pairs per size (ranks 1..n, scales 1e-6..1e4), every bound is
    >= lambda_max and trace >= frobenius >= schatten4 >= schatten8 >= schatten16."""
    rng = np.random.default_rng(n * 10 + m)
    pairs = [_random_pair(n, m, rng) for _ in range(1500)]
    f = _bound_functions(n, m).map(len(pairs))
    values = np.asarray(f(ca.horzcat(*[ca.DM(Q) for Q, _ in pairs]),
                          ca.horzcat(*[ca.DM(K) for _, K in pairs])))
    truth = np.array([_true_lambda_max(Q, K) for Q, K in pairs])
    assert np.all(values >= truth * (1.0 - 1e-12))
    assert np.all(np.diff(values, axis=0) <= 1e-12 * values[:-1])
    # Worst-case ratios n^(1/k) are never exceeded.
    ratios = values / truth
    for row, name in enumerate(ORDER):
        assert ratios[row].max() <= n ** (1.0 / EIGENVALUE_BOUNDS[name]) * (1 + 1e-9)


@settings(max_examples=200, deadline=None)
@given(eigenvalues=st.lists(st.floats(0.0, 1e3), min_size=2, max_size=4),
       angle=st.floats(0.0, np.pi), gain=st.floats(-30.0, 30.0))
def test_bounds_hold_for_adversarial_spectra(eigenvalues: list[float], angle: float,
                                             gain: float) -> None:
    """Hypothesis: zero, tiny, huge and repeated eigenvalues, large gains."""
    n = len(eigenvalues)
    if max(eigenvalues) == 0.0:
        eigenvalues[0] = 1e-9
    c, s = np.cos(angle), np.sin(angle)
    R = np.eye(n)
    R[:2, :2] = [[c, -s], [s, c]]
    Q = R @ np.diag(eigenvalues) @ R.T
    K = gain * np.ones((1, n)) / n
    truth = _true_lambda_max(Q, K)
    for name in ORDER:
        assert float(lambda_max_upper_bound(Q, K, name)) >= truth * (1.0 - 1e-12)


@pytest.mark.parametrize("name", ORDER)
def test_rank_one_is_exact(name: str) -> None:
    """For Q = v v^T every Schatten bound equals lambda_max = v^T (I + K^T K) v."""
    rng = np.random.default_rng(1)
    for _ in range(50):
        v = rng.standard_normal(3)
        K = rng.standard_normal((2, 3))
        truth = v @ (np.eye(3) + K.T @ K) @ v
        assert float(lambda_max_upper_bound(np.outer(v, v), K, name)) == pytest.approx(
            truth, rel=1e-8)


@pytest.mark.parametrize("name", ORDER)
def test_identity_attains_the_worst_case_ratio(name: str) -> None:
    """Equal eigenvalues: the bound is n^(1/k) lambda_max exactly."""
    n = 4
    value = float(lambda_max_upper_bound(np.eye(n), np.zeros((1, n)), name))
    assert value == pytest.approx(n ** (1.0 / EIGENVALUE_BOUNDS[name]), rel=1e-8)


def test_without_gain_bounds_lambda_max_of_q() -> None:
    Q = np.diag([3.0, 1.0])
    assert float(lambda_max_upper_bound(Q, None, "trace")) == pytest.approx(4.0)
    assert float(lambda_max_upper_bound(Q, None, "frobenius")) == pytest.approx(np.sqrt(10))


@pytest.mark.parametrize("name", ORDER)
def test_smooth_at_zero_and_matches_finite_differences(name: str) -> None:
    """Value, gradient and Hessian finite at Q = 0 (trace, k >= 4; k = 2 has a finite
    but large Hessian); the gradient matches central differences at a generic point."""
    Qs = ca.SX.sym("Q", 3, 3)
    Ks = ca.SX.sym("K", 1, 3)
    x = ca.vertcat(ca.vec(Qs), ca.vec(Ks))
    value = lambda_max_upper_bound(Qs, Ks, name)
    grad, hess = ca.jacobian(value, x), ca.hessian(value, x)[0]
    f = ca.Function("f", [x], [value, grad, hess])
    zero = np.concatenate([np.zeros(9), [0.5, -0.2, 0.1]])
    for out in f(zero):
        assert np.all(np.isfinite(np.asarray(out)))
    rng = np.random.default_rng(2)
    L = rng.standard_normal((3, 3))
    point = np.concatenate([(L @ L.T).ravel(), rng.standard_normal(3)])
    g = np.asarray(f(point)[1]).ravel()
    step = 1e-6
    fd = np.array([(float(f(point + step * e)[0]) - float(f(point - step * e)[0])) / (2 * step)
                   for e in np.eye(point.size)])
    np.testing.assert_allclose(g, fd, rtol=1e-5, atol=1e-7)


def test_unknown_name_and_bad_power_are_rejected() -> None:
    with pytest.raises(ParameterError, match="eigenvalue_bound"):
        lambda_max_upper_bound(np.eye(2), None, "power")
    with pytest.raises(ParameterError):
        schatten_bound(np.eye(2), 3)
    assert DEFAULT_EIGENVALUE_BOUND in EIGENVALUE_BOUNDS


def test_power_iteration_would_underestimate() -> None:
    """Why no power iteration is offered: two steps from the all-ones vector on a matrix
    whose top eigenvector is orthogonal to it return the small eigenvalue."""
    V = np.array([[1.0, 1.0], [1.0, -1.0]]) / np.sqrt(2.0)
    Q = V @ np.diag([0.1, 1.0]) @ V.T
    v = np.ones(2)
    for _ in range(2):
        v = Q @ v / np.linalg.norm(Q @ v)
    assert np.linalg.norm(Q @ v) < 0.5 * _true_lambda_max(Q, np.zeros((1, 2)))
    assert float(lambda_max_upper_bound(Q, None)) >= 1.0


@pytest.mark.parametrize("n,m", [(2, 1), (3, 2), (4, 1)])
@pytest.mark.parametrize("name", ORDER)
def test_metric_bound_is_an_upper_bound_of_the_metric_reach(n: int, m: int, name: str) -> None:
    """``lambda_max(Q S^T W S)`` with ``S = [I; K]`` and a random PSD (possibly singular) W
    is the squared reach ``max ||(x - p, K (x - p))||_W^2`` over E(p, Q): bound >= it."""
    rng = np.random.default_rng(n * 10 + m)
    for _ in range(60):
        Q, K = _random_pair(n, m, rng)
        F = rng.standard_normal((rng.integers(1, n + m + 1), n + m))
        W = F.T @ F * 10.0 ** rng.uniform(-3, 2)
        S = np.vstack([np.eye(n), K])
        w, V = np.linalg.eigh(Q)
        root = V @ np.diag(np.sqrt(np.maximum(w, 0.0))) @ V.T
        truth = float(np.linalg.eigvalsh(root @ S.T @ W @ S @ root).max())
        assert float(lambda_max_upper_bound(Q, K, name, metric=W)) >= truth * (1.0 - 1e-12)


def test_identity_metric_equals_the_euclidean_bound() -> None:
    rng = np.random.default_rng(1)
    Q, K = _random_pair(3, 2, rng)
    for name in ORDER:
        assert float(lambda_max_upper_bound(Q, K, name, metric=np.eye(5))) == pytest.approx(
            float(lambda_max_upper_bound(Q, K, name)), rel=1e-12)
        assert float(lambda_max_upper_bound(Q, None, name, metric=np.eye(3))) == \
            pytest.approx(float(lambda_max_upper_bound(Q, None, name)), rel=1e-12)


def _lambda_max_60_digits(Q: np.ndarray, K: np.ndarray) -> "mpmath.mpf":
    """lambda_max(Q (I + K^T K)) of the exact float64 inputs, in 60-digit arithmetic."""
    import mpmath

    with mpmath.workdps(60):
        Qm, Km = mpmath.matrix(Q.tolist()), mpmath.matrix(K.tolist())
        M = Qm * (mpmath.eye(Q.shape[0]) + Km.T * Km)
        return max(mpmath.re(value) for value in mpmath.eig(M, left=False, right=False))


@pytest.mark.parametrize("n,m", [(2, 1), (4, 1), (4, 2)])
def test_bounds_hold_without_slack_against_60_digit_eigenvalues(n: int, m: int) -> None:
    """The float64 bounds are >= the true lambda_max with no tolerance at all, on thin
    (rank 1) and generic Q with gains up to 1e2: the rounding factor covers the rounding.
    (The float64 reference of the tests above needs a 1e-12 slack of its own.)"""
    import mpmath

    rng = np.random.default_rng(60 + n * 10 + m)
    f = _bound_functions(n, m)
    for _ in range(40):
        Q, K = _random_pair(n, m, rng)
        K = K * 10.0 ** rng.uniform(0, 1)  # gains up to ~1e2
        truth = _lambda_max_60_digits(Q, K)
        for name, value in zip(ORDER, np.asarray(f(Q, K)).ravel()):
            assert mpmath.mpf(float(value)) >= truth, (name, value, truth)
