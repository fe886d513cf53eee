"""Upper bounds of lambda_max(Q S^T W S): soundness (against 60-digit eigenvalues), tightness,
ordering, equality, smoothness."""

from __future__ import annotations

import casadi as ca
import mpmath
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from safempc.models.exceptions import ParameterError
from safempc.eigen_bounds import DEFAULT_EIGENVALUE_BOUND, EIGENVALUE_BOUNDS, \
    _symmetric_form, lambda_max_upper_bound, schatten_bound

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


def _eigenvalues_60_digits(Q: np.ndarray, K: np.ndarray, W: np.ndarray | None = None
                           ) -> list:
    """Eigenvalues of ``R^T S^T W S R``, ``S = [I; K]``, in 60-digit arithmetic, for the
    exact float64 inputs, with ``Q_+ = R R^T`` the PSD part of ``Q``: those of ``Q_+ S^T W
    S``. ``Q_+ >= Q``, so for PSD ``W`` its largest is >= ``lambda_max(Q S^T W S)``: a
    stricter reference for a ``Q = fl(L L^T)`` that is indefinite by rounding. The matrix is
    symmetric, so ``eigsy`` applies (no non-symmetric eigensolver in the reference)."""
    n = Q.shape[0]
    with mpmath.workdps(60):
        w, V = mpmath.eigsy(mpmath.matrix(Q.tolist()))
        R = V * mpmath.diag([mpmath.sqrt(max(x, 0)) for x in w])
        S = mpmath.matrix(np.vstack([np.eye(n), K]).tolist())
        Wm = mpmath.eye(S.rows) if W is None else mpmath.matrix(W.tolist())
        T = R.T * S.T * Wm * S * R
        return list(mpmath.eigsy((T + T.T) / 2, eigvals_only=True))


def _lambda_max_60_digits(Q: np.ndarray, K: np.ndarray, W: np.ndarray | None = None
                          ) -> "mpmath.mpf":
    return max(_eigenvalues_60_digits(Q, K, W))


def _hard_case(n: int, m: int, metric: str, rng: np.random.Generator
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """A random ``(Q, K, W)``: one of three kinds, gains up to 1e4.

    0. generic: ranks 1..n, scales 1e-6..1e4, gains 1e-2..1e4;
    1. strongly non-normal ``Q S^T W S``: a thin ``Q`` (rank one plus 1e-8..1e-4) under
       gains 1e2..1e4;
    2. cancellation: gain rows nearly orthogonal to a rank-one ``Q`` (``K Q K^T`` is
       1e-12..1e-4 of ``|K| |Q| |K^T|``), gains 1e2..1e4.

    ``metric`` is ``"none"``, ``"dense"`` (``F^T F`` of rank 1..n + m) or ``"diagonal"``
    (with zeros).
    """
    kind = rng.integers(3)
    if kind == 0:
        Q, K = _random_pair(n, m, rng)
        K = K * 10.0 ** rng.uniform(0, 3)
    elif kind == 1:
        v = rng.standard_normal((n, 1)) * 10.0 ** rng.uniform(-3, 2)
        L = np.hstack([v, rng.standard_normal((n, 1)) * np.linalg.norm(v)
                       * 10.0 ** rng.uniform(-8, -4)])
        Q, K = L @ L.T, rng.standard_normal((m, n)) * 10.0 ** rng.uniform(2, 4)
    else:
        v = rng.standard_normal(n)
        G = rng.standard_normal((m, n))
        G = G - np.outer(G @ v, v) / (v @ v)
        Q = np.outer(v, v) * 10.0 ** rng.uniform(-6, 4)
        K = 10.0 ** rng.uniform(2, 4) * (G + 10.0 ** rng.uniform(-6, -2)
                                         * rng.standard_normal((m, n)))
    W = None
    if metric == "dense":
        F = rng.standard_normal((rng.integers(1, n + m + 1), n + m))
        W = F.T @ F * 10.0 ** rng.uniform(-3, 2)
    elif metric == "diagonal":
        w = 10.0 ** rng.uniform(-3, 2, size=n + m)
        w[rng.random(n + m) < 0.3] = 0.0
        W = np.diag(w)
    return Q, K, W


_SIZES = [(2, 1), (3, 2), (4, 1), (4, 2), (6, 3)]
_METRICS = ["none", "dense", "diagonal"]


@pytest.mark.slow
def test_bounds_hold_without_slack_against_60_digit_eigenvalues(long_run: bool) -> None:
    """Property test over seeded random ``(Q, K, W)`` (:func:`_hard_case`: gains up to 1e4,
    strongly non-normal products, near-cancellation in ``K Q K^T``; Euclidean, dense and
    diagonal metrics): every float64 bound is >= the 60-digit ``lambda_max`` with no
    tolerance, and exceeds the 60-digit Schatten norm it stands for by less than 1 %
    (the margin where ``K`` nearly annihilates ``Q``). The earlier form, Schatten norms of
    the non-symmetric ``Q S^T W S``, fails it. Short form 150 cases, long 3000."""
    import mpmath

    rng = np.random.default_rng(60)
    cases = 3000 if long_run else 150
    worst = {name: 0.0 for name in ORDER}
    for index in range(cases):
        n, m = _SIZES[index % len(_SIZES)]
        Q, K, W = _hard_case(n, m, _METRICS[(index // len(_SIZES)) % 3], rng)
        eigenvalues = _eigenvalues_60_digits(Q, K, W)
        truth = max(eigenvalues)
        for name in ORDER:
            value = mpmath.mpf(float(lambda_max_upper_bound(Q, K, name, metric=W)))
            assert value >= truth, (index, name, value, truth)
            k = EIGENVALUE_BOUNDS[name]
            with mpmath.workdps(60):
                norm = mpmath.fsum(max(x, 0) ** k for x in eigenvalues) ** (mpmath.mpf(1) / k)
                if norm > 0:
                    worst[name] = max(worst[name], float(value / norm - 1))
    print("largest bound / (60-digit Schatten norm) - 1:", worst)
    assert max(worst.values()) < 1e-2


@pytest.mark.parametrize("n,m", [(2, 1), (4, 2)])
def test_tightness_at_moderate_gains_against_60_digit_schatten_norms(n: int, m: int) -> None:
    """Generic ``Q``, gains up to 1e2, Euclidean: every bound lies between the 60-digit
    Schatten norm ``(sum_i lambda_i^k)^(1/k)`` it bounds and that norm plus the rounding
    factor (1e-12 relative) and a margin of at most ``40 u (n + ||K||_F^2) tr(Q)``."""
    import mpmath

    rng = np.random.default_rng(61 + n * 10 + m)
    f = _bound_functions(n, m)
    for _ in range(40):
        Q, K = _random_pair(n, m, rng)
        K = K * 10.0 ** rng.uniform(0, 1)
        eigenvalues = [max(x, 0) for x in _eigenvalues_60_digits(Q, K)]
        for name, value in zip(ORDER, np.asarray(f(Q, K)).ravel()):
            k = EIGENVALUE_BOUNDS[name]
            with mpmath.workdps(60):
                norm = mpmath.fsum(x ** k for x in eigenvalues) ** (mpmath.mpf(1) / k)
                excess = float(mpmath.mpf(float(value)) / norm - 1)
            margin = 40 * 2.0 ** -53 * (n + np.sum(K * K)) * np.trace(Q) / float(norm)
            assert 0.0 <= excess <= 1.01e-12 + margin, (name, excess, margin)


def test_known_cancellation_case_is_covered() -> None:
    """Known answer: a rank-one ``Q`` under ``K ~ 1e4`` that nearly annihilates it
    (``lambda_max = 0.899...``, 60 digits). The Schatten norms of the non-symmetric
    ``Q (I + K^T K)`` came out below it by more than any 1e-12 factor covers; the symmetric
    form with its margin ``~ u ||K||^2 tr(Q)`` is above it, by less than 3e-7 relative."""
    import mpmath

    Q = np.array([[0.3355128909842655, 0.39143170614830974],
                  [0.39143170614830974, 0.4566703238396947]])
    K = np.array([[12572.014, -10775.528]])
    truth = _lambda_max_60_digits(Q, K)
    assert abs(float(truth) - 0.8991609783755167) < 1e-15
    for name in ORDER:
        value = float(lambda_max_upper_bound(Q, K, name))
        assert mpmath.mpf(value) >= truth, name
        assert value <= float(truth) * (1.0 + 3e-7), name


@pytest.mark.parametrize("metric", _METRICS)
def test_symmetric_form_is_exactly_symmetric(metric: str) -> None:
    """The matrix whose Schatten norm is taken is symmetric to the last bit (the
    rounding argument rests on it), for numeric inputs and for an SX graph."""
    rng = np.random.default_rng(7)
    Q, K, W = _hard_case(4, 2, metric, rng)
    B, _ = _symmetric_form(Q, K, W)
    B = np.asarray(B)
    assert np.array_equal(B, B.T)
    Qs, Ks = ca.SX.sym("Q", 4, 4), ca.SX.sym("K", 2, 4)
    Bs, _ = _symmetric_form(Qs, Ks, W)
    value = np.asarray(ca.Function("B", [Qs, Ks], [Bs])(Q, K))
    assert np.array_equal(value, value.T)


def test_the_factor_bound_holds_against_60_digit_eigenvalues() -> None:
    """factor_lambda_max_bound(Q, F) >= lambda_max(F Q F^T), F symbolic or not, with
    near-cancelling factors F = R_x + R_u K (the guaranteed remainder's reach)."""
    import casadi as ca
    import mpmath

    from safempc.eigen_bounds import factor_lambda_max_bound

    mpmath.mp.dps = 60
    rng = np.random.default_rng(42)
    for case in range(60):
        n, m = 4, 1
        L = rng.normal(size=(n, n)) * 10.0 ** rng.uniform(-3, 1)
        Q = L @ L.T if case % 3 else np.outer(L[:, 0], L[:, 0])   # thin Q too
        K = rng.normal(size=(m, n)) * 10.0 ** rng.uniform(0, 4)
        R_u = rng.normal(size=(n + m, m))
        R_x = -R_u @ K + 1e-6 * rng.normal(size=(n + m, n)) if case % 2 else \
            rng.normal(size=(n + m, n))
        F = R_x + R_u @ K
        spread = np.linalg.norm(R_x) + np.linalg.norm(R_u) * np.linalg.norm(K)
        bound = float(factor_lambda_max_bound(Q, F, spread=spread))
        exact = mpmath.matrix(F.tolist()) * mpmath.matrix(Q.tolist()) \
            * mpmath.matrix(F.T.tolist())
        top = max(mpmath.eigsy(exact)[0])
        assert bound >= float(top), (case, bound, float(top))
        # symbolic F: the same number
        X = ca.SX.sym("F", *F.shape)
        f = ca.Function("f", [X], [factor_lambda_max_bound(Q, X, spread=spread)])
        assert abs(float(f(F)) - bound) <= 1e-12 * max(1.0, abs(bound))
