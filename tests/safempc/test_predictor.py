"""The ellipsoidal predictor: closed forms, interface, derivatives, validation."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest
from _synthetic import SyntheticResidual, linear_system, sine_system

from safempc.models.dynamics import LinearModel
from safempc.models.exceptions import DimensionError, NonFiniteError, ParameterError
from safempc.models.residual import LipschitzConstants, ResidualModel
from safempc.predictor import EllipsoidalPredictor


class ConstantResidual:
    """mean = m, std = s, no dependence on z: all Lipschitz constants zero."""

    def __init__(self, n_x: int, n_u: int, m: np.ndarray, s: np.ndarray) -> None:
        z = ca.SX.sym("z", n_x + n_u)
        theta = ca.SX.sym("theta", 1)
        self._f = ca.Function("c", [z, theta], [ca.DM(m) + 0 * z[0], ca.DM(s) + 0 * theta,
                                                ca.DM.zeros(n_x, n_x + n_u)])
        self.n_inputs, self.n_outputs, self.n_parameters = n_x + n_u, n_x, 1

    def casadi_function(self) -> ca.Function:
        return self._f

    def parameter_vector(self) -> np.ndarray:
        return np.zeros(1)


def _linear_case():  # type: ignore[no-untyped-def]
    A = np.array([[1.0, 0.1], [-0.2, 0.9]])
    B = np.array([[0.0], [0.5]])
    m, s = np.array([0.01, -0.02]), np.array([0.03, 0.05])
    residual = ConstantResidual(2, 1, m, s)
    return A, B, m, s, EllipsoidalPredictor(LinearModel(A, B), residual,
                                            LipschitzConstants.zeros(2), 2.0)


def test_protocol_and_properties() -> None:
    rng = np.random.default_rng(0)
    system = sine_system(3, 2, rng)
    assert isinstance(system.residual, ResidualModel)
    predictor = EllipsoidalPredictor(system.prior, system.residual,
                                     system.residual.lipschitz(), 1.5)
    assert (predictor.n_x, predictor.n_u, predictor.n_parameters) == (3, 2, 3)
    assert predictor.beta == 1.5 and predictor.eigenvalue_bound == "schatten8"


def test_first_step_closed_form() -> None:
    A, B, m, s, predictor = _linear_case()
    x, u = np.array([0.3, -0.1]), np.array([0.2])
    p1, Q1 = predictor.one_step_from_point(ca.DM(x), ca.DM(u), ca.DM(0.0))
    assert isinstance(p1, ca.DM) and isinstance(Q1, ca.DM)
    np.testing.assert_allclose(np.asarray(p1).ravel(), A @ x + B @ u + m, rtol=1e-14)
    np.testing.assert_allclose(np.asarray(Q1), 2 * np.diag((2.0 * s) ** 2), rtol=1e-14)


def test_one_step_closed_form_without_remainder() -> None:
    """Zero Lipschitz constants, affine model: R+ = E(A p + B k + m, G Q G^T (+) box)."""
    A, B, m, s, predictor = _linear_case()
    p, Q = np.array([0.1, 0.2]), np.array([[0.04, 0.01], [0.01, 0.02]])
    K, k = np.array([[-0.5, -1.0]]), np.array([0.3])
    p_next, Q_next = predictor.propagate(p, Q, K, k)
    G = A + B @ K
    Q1, Q2 = G @ Q @ G.T, 2 * np.diag((2.0 * s) ** 2)
    c = np.sqrt(np.trace(Q1) / np.trace(Q2))
    np.testing.assert_allclose(p_next, A @ p + B @ k + m, rtol=1e-14)
    np.testing.assert_allclose(Q_next, (1 + 1 / c) * Q1 + (1 + c) * Q2, rtol=1e-8)


def test_remainder_matches_the_formula() -> None:
    """With curvature and std Lipschitz constants, Q+ equals the DESIGN formula built from
    an independent NumPy evaluation (schatten8 from eigenvalues)."""
    rng = np.random.default_rng(1)
    system = linear_system(2, 1, rng, curvature=0.5, s1=0.05)
    r = system.residual
    L = r.lipschitz()
    predictor = EllipsoidalPredictor(system.prior, r, L, 2.0)
    p, Q = np.array([0.1, -0.3]), np.array([[0.2, 0.05], [0.05, 0.1]])
    K, k = np.array([[0.4, -0.7]]), np.array([0.2])
    _, Q_next = predictor.propagate(p, Q, K, k)
    z = np.concatenate([p, k])[None]
    J = np.asarray(r.casadi_function()(z.T, r.parameter_vector())[2])
    G = system.prior.A + J[:, :2] + (system.prior.B + J[:, 2:]) @ K
    eig = np.linalg.eigvals(Q @ (np.eye(2) + K.T @ K)).real
    l2 = np.sum(eig ** 8) ** (1 / 8)
    d = L.mean_gradient / 2 * l2 + 2.0 * (r.std(z)[0] + L.std * np.sqrt(l2))
    Q1, Q2 = G @ Q @ G.T, 2 * np.diag(d ** 2)
    c = np.sqrt(np.trace(Q1) / np.trace(Q2))
    np.testing.assert_allclose(Q_next, (1 + 1 / c) * Q1 + (1 + c) * Q2, rtol=1e-7)


def test_metric_remainder_matches_the_formula() -> None:
    """With per-output metrics the remainder uses l_j^2 = lambda_max(Q S^T M_j S) for the
    model terms and the Euclidean l^2 for the prior's curvature (sine prior, L_dh > 0)."""
    rng = np.random.default_rng(4)
    system = sine_system(2, 1, rng, prior_amplitude=0.5)
    r = system.residual
    metric = np.stack([np.diag([2.0, 0.5, 0.1]), np.diag([0.3, 1.0, 4.0])])
    L = r.lipschitz(metric)
    predictor = EllipsoidalPredictor(system.prior, r, L, 2.0)
    p, Q = np.array([0.1, -0.3]), np.array([[0.2, 0.05], [0.05, 0.1]])
    K, k = np.array([[0.4, -0.7]]), np.array([0.2])
    _, Q_next = predictor.propagate(p, Q, K, k)
    z = np.concatenate([p, k])[None]
    A, B = system.prior.jacobians(p, k)
    J = np.asarray(r.casadi_function()(z.T, r.parameter_vector())[2])
    G = A + J[:, :2] + (B + J[:, 2:]) @ K
    S = np.vstack([np.eye(2), K])

    def schatten8(W: np.ndarray) -> float:
        return float(np.sum(np.linalg.eigvals(Q @ S.T @ W @ S).real ** 8) ** (1 / 8))

    l2 = np.array([schatten8(metric[j]) for j in range(2)])
    prior_l2 = schatten8(np.eye(3))
    d = (np.asarray(system.prior.gradient_lipschitz) / 2 * prior_l2
         + L.mean_gradient / 2 * l2 + 2.0 * (r.std(z)[0] + L.std * np.sqrt(l2)))
    Q1, Q2 = G @ Q @ G.T, 2 * np.diag(d ** 2)
    c = np.sqrt(np.trace(Q1) / np.trace(Q2))
    np.testing.assert_allclose(Q_next, (1 + 1 / c) * Q1 + (1 + c) * Q2, rtol=1e-7)
    # The identity metric reproduces the Euclidean predictor.
    identity = np.repeat(np.eye(3)[None], 2, axis=0)
    euclidean = EllipsoidalPredictor(system.prior, r, r.lipschitz(), 2.0)
    same = EllipsoidalPredictor(system.prior, r, LipschitzConstants(
        r.lipschitz().std, r.lipschitz().mean_gradient, identity), 2.0)
    np.testing.assert_allclose(same.propagate(p, Q, K, k)[1],
                               euclidean.propagate(p, Q, K, k)[1], rtol=1e-12)


def test_rollout_list_function_and_predict_agree() -> None:
    rng = np.random.default_rng(2)
    system = sine_system(3, 1, rng)
    predictor = EllipsoidalPredictor(system.prior, system.residual,
                                     system.residual.lipschitz(), 2.0)
    T = 4
    x0, k = rng.standard_normal(3), 0.3 * rng.standard_normal((1, T))
    K = [0.3 * rng.standard_normal((1, 3)) for _ in range(T)]
    theta = system.residual.parameter_vector()
    centres, shapes = predictor.rollout(ca.DM(x0), ca.DM(k), [ca.DM(G) for G in K],
                                        ca.DM(theta))
    f = predictor.rollout_function(T)
    assert f is predictor.rollout_function(T)
    assert f.size_in(2) == (1, 3 * T) and f.size_out(1) == (3, 3 * T)
    C, S = f(x0, k, np.hstack(K), theta)
    np.testing.assert_allclose(np.asarray(C), np.hstack([np.asarray(c) for c in centres]),
                               rtol=1e-12)
    np.testing.assert_allclose(np.asarray(S), np.hstack([np.asarray(Q) for Q in shapes]),
                               rtol=1e-12)
    C2, S2 = predictor.predict(x0, k, np.array(K))
    np.testing.assert_allclose(C2, np.asarray(C))
    for t in range(T):
        np.testing.assert_allclose(S2[t], np.asarray(shapes[t]), rtol=1e-12)
    # Step t uses the gain K[t]; K[0] is unused.
    K_changed = [G.copy() for G in K]
    K_changed[0] += 5.0
    np.testing.assert_allclose(predictor.predict(x0, k, np.array(K_changed))[1], S2)
    # MX in -> MX out
    p, Q = predictor.one_step(ca.MX.sym("p", 3), ca.MX.sym("Q", 3, 3), ca.MX.sym("K", 1, 3),
                              ca.MX.sym("k", 1), ca.MX.sym("t", 3))
    assert isinstance(p, ca.MX) and isinstance(Q, ca.MX)


@pytest.mark.parametrize("gain_scale", [0.0, 0.5])
def test_gradients_and_hessians_wrt_k_are_finite_and_match_fd(gain_scale: float) -> None:
    """Derivatives of the rollout w.r.t. the feed-forward inputs, with K = 0 or not; and
    one step from Q = 0."""
    rng = np.random.default_rng(3)
    system = sine_system(2, 1, rng)
    r = system.residual
    predictor = EllipsoidalPredictor(system.prior, r, r.lipschitz(), 2.0)
    T = 3
    k = ca.MX.sym("k", 1, T)
    x0, theta = rng.standard_normal(2), r.parameter_vector()
    K = gain_scale * rng.standard_normal((1, 2 * T))
    C, S = predictor.rollout_function(T)(x0, k, K, theta)
    out = ca.vertcat(ca.vec(C), ca.vec(S))
    scalar = ca.sum1(out * ca.DM(rng.standard_normal(out.shape[0])))
    kv = ca.vec(k)
    f = ca.Function("f", [k], [out, ca.jacobian(out, kv), ca.hessian(scalar, kv)[0]])
    k0 = 0.2 * rng.standard_normal((1, T))
    value, jac, hess = (np.asarray(v) for v in f(k0))
    assert np.all(np.isfinite(jac)) and np.all(np.isfinite(hess))
    step = 1e-6
    fd = np.column_stack([(np.asarray(f(k0 + step * e.reshape(1, T))[0])
                           - np.asarray(f(k0 - step * e.reshape(1, T))[0])).ravel() / (2 * step)
                          for e in np.eye(T)])
    np.testing.assert_allclose(jac, fd, rtol=1e-5, atol=1e-8)
    grad = ca.Function("g", [k], [ca.gradient(scalar, kv)])
    fd_hess = np.column_stack([(np.asarray(grad(k0 + step * e.reshape(1, T)))
                                - np.asarray(grad(k0 - step * e.reshape(1, T)))).ravel()
                               / (2 * step) for e in np.eye(T)])
    np.testing.assert_allclose(hess, fd_hess, rtol=1e-4, atol=1e-6)
    # One step from a point (Q = 0): finite derivatives w.r.t. k, and no smaller than R_1.
    ks = ca.MX.sym("k1", 1)
    p, Q = predictor.one_step(ca.DM(x0), ca.DM.zeros(2, 2), ca.DM(K[:, :2]), ks, ca.DM(theta))
    g = ca.Function("g", [ks], [ca.jacobian(ca.vec(Q), ks), ca.hessian(ca.sum1(ca.vec(Q)),
                                                                      ks)[0], Q])
    jq, hq, Qv = g(0.1)
    assert np.all(np.isfinite(np.asarray(jq))) and np.all(np.isfinite(np.asarray(hq)))
    _, Q1 = predictor.one_step_from_point(x0, np.array([0.1]), theta)
    assert np.all(np.linalg.eigvalsh(np.asarray(Qv) - np.asarray(Q1)) >= -1e-12)


def test_noise_enlarges_every_step() -> None:
    rng = np.random.default_rng(4)
    system = linear_system(2, 1, rng)
    r = system.residual
    W = np.diag([1e-3, 2e-3])
    plain = EllipsoidalPredictor(system.prior, r, r.lipschitz(), 2.0)
    noisy = EllipsoidalPredictor(system.prior, r, r.lipschitz(), 2.0, noise_shape=W)
    args = (rng.standard_normal(2), 0.1 * np.ones((1, 3)), np.zeros((3, 1, 2)))
    for Qp, Qn in zip(plain.predict(*args)[1], noisy.predict(*args)[1]):
        assert np.all(np.linalg.eigvalsh(Qn - Qp - W) >= -1e-12)


def test_bad_input_raises_typed_errors() -> None:
    rng = np.random.default_rng(5)
    system = linear_system(2, 1, rng)
    r = system.residual
    L = r.lipschitz()
    with pytest.raises(ParameterError, match="beta"):
        EllipsoidalPredictor(system.prior, r, L, 0.0)
    with pytest.raises(ParameterError, match="beta"):
        EllipsoidalPredictor(system.prior, r, L, -1.0)
    with pytest.raises(ParameterError, match="eigenvalue_bound"):
        EllipsoidalPredictor(system.prior, r, L, 2.0, eigenvalue_bound="power")
    with pytest.raises(DimensionError, match="lipschitz"):
        EllipsoidalPredictor(system.prior, r, LipschitzConstants.zeros(3), 2.0)
    with pytest.raises(ParameterError, match="non-negative"):
        LipschitzConstants([0.1, -0.1], [0.0, 0.0])
    with pytest.raises(ParameterError, match=r"metric\[1\]"):
        LipschitzConstants([0.1, 0.1], [0.0, 0.0], np.stack([np.eye(3), -np.eye(3)]))
    with pytest.raises(DimensionError, match="metric"):
        LipschitzConstants([0.1, 0.1], [0.0, 0.0], np.ones((2, 3, 2)))
    with pytest.raises(DimensionError, match="metric"):
        LipschitzConstants([0.1, 0.1], [0.0, 0.0], np.ones((3, 3, 3)))
    # Rounding-level negative eigenvalues pass the check; the stored metric is PSD and
    # dominates the given one, so the trace bound can neither under-estimate nor go NaN.
    rounded = np.diag([1.0, -1e-10, 0.0])
    stored = LipschitzConstants([0.1, 0.1], [0.0, 0.0], np.stack([rounded, rounded])).metric
    assert np.linalg.eigvalsh(stored[0]).min() >= 0.0
    assert np.linalg.eigvalsh(stored[0] - rounded).min() >= -1e-15
    with pytest.raises(DimensionError, match="metric is for 2 inputs"):
        EllipsoidalPredictor(system.prior, r, LipschitzConstants(
            L.std, L.mean_gradient, np.repeat(np.eye(2)[None], 2, axis=0)), 2.0)
    with pytest.raises(DimensionError, match="n_inputs"):
        EllipsoidalPredictor(LinearModel(np.eye(2), np.ones((2, 2))), r, L, 2.0)
    with pytest.raises(DimensionError, match="n_outputs"):
        EllipsoidalPredictor(LinearModel(np.eye(3), np.ones((3, 1))),
                             SyntheticResidual(2, 2, rng), LipschitzConstants.zeros(3), 2.0)
    with pytest.raises(ParameterError, match="noise_shape"):
        EllipsoidalPredictor(system.prior, r, L, 2.0, noise_shape=np.diag([1.0, -1.0]))
    predictor = EllipsoidalPredictor(system.prior, r, L, 2.0)
    p, K, k = np.zeros(2), np.zeros((1, 2)), np.zeros(1)
    with pytest.raises(ParameterError, match="Q must be symmetric"):
        predictor.propagate(p, [[1.0, 0.5], [0.0, 1.0]], K, k)
    with pytest.raises(ParameterError, match="Q must be positive semi-definite"):
        predictor.propagate(p, np.diag([1.0, -0.5]), K, k)
    with pytest.raises(ParameterError, match="Q must be"):
        predictor.one_step(ca.DM(p), ca.DM(np.diag([1.0, -0.5])), ca.DM(K), ca.DM(k),
                           ca.DM(r.parameter_vector()))
    with pytest.raises(DimensionError, match="K"):
        predictor.propagate(p, np.eye(2), np.zeros((2, 2)), k)
    with pytest.raises(DimensionError, match="K"):
        predictor.predict(p, np.zeros((1, 3)), np.zeros((2, 1, 2)))
    with pytest.raises(DimensionError, match="x0"):
        predictor.predict(np.zeros(3), np.zeros((1, 3)), np.zeros((3, 1, 2)))
    with pytest.raises(DimensionError, match="theta"):
        predictor.predict(p, np.zeros((1, 3)), np.zeros((3, 1, 2)), theta=np.zeros(5))
    with pytest.raises(NonFiniteError, match="x0"):
        predictor.predict([np.nan, 0.0], np.zeros((1, 3)), np.zeros((3, 1, 2)))
    with pytest.raises(DimensionError, match="gains"):
        predictor.rollout(ca.DM(p), ca.DM.zeros(1, 3), [ca.DM(K)] * 2,
                          ca.DM(r.parameter_vector()))
    with pytest.raises(DimensionError, match="u"):
        predictor.one_step_from_point(ca.MX.sym("x", 2), ca.MX.sym("u", 2),
                                      ca.MX.sym("t", 2))


def test_a_shape_with_a_rounding_negative_eigenvalue_is_used_by_its_psd_part() -> None:
    """A noise shape or tube shape that passes the PSD check with an eigenvalue just below
    0 must not enter a bound with that negative direction (with diag(1e-6, -5e-10) the
    trace bound of the largest eigenvalue came out at 9.995e-7, below the true 1e-6): it
    is used by its PSD part, which is >= it, and gives the tube of the clean shape."""
    rng = np.random.default_rng(6)
    system = linear_system(2, 1, rng)
    r = system.residual
    rotation = np.array([[np.cos(0.3), -np.sin(0.3)], [np.sin(0.3), np.cos(0.3)]])
    W = rotation @ np.diag([1e-6, -5e-10]) @ rotation.T
    clean_W = rotation @ np.diag([1e-6, 0.0]) @ rotation.T
    used = EllipsoidalPredictor(system.prior, r, r.lipschitz(), 2.0, noise_shape=W).noise_shape
    rounding = 1e-15 * 1e-6          # what V max(w, 0) V^T itself leaves, relative 1e-15
    assert np.linalg.eigvalsh(used).min() >= -rounding         # was -5e-10
    assert np.linalg.eigvalsh(used - W).min() >= -rounding     # used >= W (Loewner)
    np.testing.assert_allclose(used, clean_W, atol=1e-20)
    predictor = EllipsoidalPredictor(system.prior, r, r.lipschitz(), 2.0)
    K, k, p = np.zeros((1, 2)), np.zeros(1), np.zeros(2)
    np.testing.assert_allclose(predictor.propagate(p, W, K, k)[1],
                               predictor.propagate(p, clean_W, K, k)[1], rtol=1e-9, atol=1e-20)


@pytest.mark.parametrize("with_metric", [False, True])
def test_remainder_terms_add_up_to_the_step_remainder(with_metric: bool) -> None:
    """The diagnostic split: each term by its formula, and together the box of the step
    (Q+ rebuilt from their sum equals propagate's), Euclidean and with metrics."""
    rng = np.random.default_rng(4)
    system = sine_system(2, 1, rng, prior_amplitude=0.5)
    r = system.residual
    metric = np.stack([np.diag([2.0, 0.5, 0.1]), np.diag([0.3, 1.0, 4.0])])
    L = r.lipschitz(metric if with_metric else None)
    predictor = EllipsoidalPredictor(system.prior, r, L, 2.0)
    p, Q = np.array([0.1, -0.3]), np.array([[0.2, 0.05], [0.05, 0.1]])
    K, k = np.array([[0.4, -0.7]]), np.array([0.2])
    terms = predictor.remainder_terms(p, Q, K, k)
    z = np.concatenate([p, k])[None]
    S = np.vstack([np.eye(2), K])
    W = metric if with_metric else np.repeat(np.eye(3)[None], 2, axis=0)
    l2 = np.array([np.sum(np.linalg.eigvals(Q @ S.T @ W[j] @ S).real ** 8) ** (1 / 8)
                   for j in range(2)])
    euclidean_l2 = np.sum(np.linalg.eigvals(Q @ S.T @ S).real ** 8) ** (1 / 8)
    np.testing.assert_allclose(terms["reach"], np.sqrt(l2), rtol=1e-9)
    np.testing.assert_allclose(terms["confidence"], 2.0 * r.std(z)[0], rtol=1e-12)
    np.testing.assert_allclose(terms["std_lipschitz"], 2.0 * L.std * np.sqrt(l2), rtol=1e-9)
    np.testing.assert_allclose(terms["mean_curvature"], L.mean_gradient / 2 * l2, rtol=1e-9)
    np.testing.assert_allclose(terms["prior_curvature"],
                               np.asarray(system.prior.gradient_lipschitz) / 2 * euclidean_l2,
                               rtol=1e-9)
    assert np.all(terms["prior_curvature"] > 0) and np.all(terms["mean_curvature"] > 0)
    d = sum(terms[name] for name in ("confidence", "std_lipschitz", "mean_curvature",
                                     "prior_curvature"))
    A, B = system.prior.jacobians(p, k)
    J = np.asarray(r.casadi_function()(z.T, r.parameter_vector())[2])
    G = A + J[:, :2] + (B + J[:, 2:]) @ K
    Q1, Q2 = G @ Q @ G.T, 2 * np.diag(d ** 2)
    c = np.sqrt(np.trace(Q1) / np.trace(Q2))
    np.testing.assert_allclose(predictor.propagate(p, Q, K, k)[1],
                               (1 + 1 / c) * Q1 + (1 + c) * Q2, rtol=1e-10)


def test_remainder_terms_of_an_output_without_lipschitz_terms() -> None:
    """With a metric, an output whose constants are both zero has no reach of its own
    (0) and no Lipschitz terms; the other output and propagate are unaffected."""
    rng = np.random.default_rng(4)
    system = sine_system(2, 1, rng)
    r = system.residual
    metric = np.stack([np.diag([2.0, 0.5, 0.1]), np.diag([0.3, 1.0, 4.0])])
    full = r.lipschitz(metric)
    zeroed = LipschitzConstants(full.std * [1.0, 0.0], full.mean_gradient * [1.0, 0.0],
                                metric)
    p, Q = np.array([0.1, -0.3]), np.array([[0.2, 0.05], [0.05, 0.1]])
    K, k = np.array([[0.4, -0.7]]), np.array([0.2])
    both = EllipsoidalPredictor(system.prior, r, full, 2.0).remainder_terms(p, Q, K, k)
    one = EllipsoidalPredictor(system.prior, r, zeroed, 2.0)
    terms = one.remainder_terms(p, Q, K, k)
    assert both["reach"][1] > 0 and both["std_lipschitz"][1] > 0
    assert terms["reach"][1] == 0.0 and terms["reach"][0] == both["reach"][0] > 0
    assert terms["std_lipschitz"][1] == terms["mean_curvature"][1] == 0.0
    for name in ("std_lipschitz", "mean_curvature", "confidence"):
        assert terms[name][0] == both[name][0]
    d = terms["confidence"] + terms["std_lipschitz"] + terms["mean_curvature"] \
        + terms["prior_curvature"]
    z = np.concatenate([p, k])[None]
    A, B = system.prior.jacobians(p, k)
    J = np.asarray(r.casadi_function()(z.T, r.parameter_vector())[2])
    G = A + J[:, :2] + (B + J[:, 2:]) @ K
    Q1, Q2 = G @ Q @ G.T, 2 * np.diag(d ** 2)
    c = np.sqrt(np.trace(Q1) / np.trace(Q2))
    np.testing.assert_allclose(one.propagate(p, Q, K, k)[1], (1 + 1 / c) * Q1 + (1 + c) * Q2,
                               rtol=1e-10)


def test_casadi_matrix_takes_1d_only_for_vectors_and_names_the_argument() -> None:
    """A 1-D array is a column only where a vector is meant (or one generator of a set of
    any width); a matrix argument must be 2-D even when it has one column, and more than
    two dimensions is refused."""
    import casadi as ca
    from safempc.models.exceptions import DimensionError
    from safempc.tube_predictor import casadi_matrix

    assert casadi_matrix(np.full(1, 0.5), "k", 1, 1, column=True).shape == (1, 1)
    assert casadi_matrix(np.ones(3), "G", 3, None).shape == (3, 1)
    with pytest.raises(DimensionError, match="Q"):
        casadi_matrix(np.full(1, 0.01), "Q", 1, 1)
    with pytest.raises(DimensionError, match="G must be a vector or a matrix"):
        casadi_matrix(np.zeros((2, 1, 1)), "G", 2, None)
    with pytest.raises(DimensionError, match=r"K must have shape \(1, 2\)"):
        casadi_matrix(ca.MX.sym("K", 2, 1), "K", 1, 2)


def test_a_tube_predictor_must_name_its_rollout() -> None:
    from safempc.tube_predictor import TubePredictorBase

    with pytest.raises(TypeError, match="_rollout_name, _set_name"):
        type("Unnamed", (TubePredictorBase,), {})
