"""ZonotopePredictor and ZonotopeTubeConstraints: known answers, reach bounds,
symbolic against numeric, and bad input."""

from __future__ import annotations

import itertools

import casadi as ca
import numpy as np
import pytest
from _residuals import ConstantResidual
from _synthetic import linear_system, sine_system

from safempc.exceptions import DimensionError, NonFiniteError, ParameterError
from safempc.models.dynamics import LinearModel
from safempc.models.residual import LipschitzConstants
from safempc.polytope import Polytope
from safempc.predictor import EllipsoidalPredictor
from safempc.tightening import TubeConstraints
from safempc.zonotope import EPS_ABS, Zonotope
from safempc.zonotope_predictor import ZonotopePredictor, reach_radius, \
    triangle_reach_radius
from safempc.zonotope_tightening import ZonotopeTubeConstraints, split_generators


def _exact_reach(Y: np.ndarray) -> float:
    """max over the vertices of ||Y xi|| (a convex function: its maximum is at a vertex)."""
    signs = np.array(list(itertools.product((-1.0, 1.0), repeat=Y.shape[1])))
    return float(np.linalg.norm(signs @ Y.T, axis=1).max())


def _sine(seed: int = 0):  # type: ignore[no-untyped-def]
    rng = np.random.default_rng(seed)
    system = sine_system(3, 2, rng)
    r = system.residual
    return system, ZonotopePredictor(system.prior, r, r.lipschitz(), system.beta), rng


# --- the first step and a linear step: known answers --------------------------------------
def test_first_step_is_the_box_the_ellipsoid_inflates() -> None:
    """R_1 = Z(h + mu, diag(beta sigma)); the ellipsoid's R_1 is E(h + mu, n diag((beta
    sigma)^2)) of the same box."""
    system, zono, rng = _sine()
    r = system.residual
    ell = EllipsoidalPredictor(system.prior, r, r.lipschitz(), system.beta)
    x0, u0, theta = rng.standard_normal(3), rng.standard_normal(2), r.parameter_vector()
    c1, G1 = (np.asarray(v) for v in zono.one_step_from_point(x0, u0, theta))
    p1, Q1 = (np.asarray(v) for v in ell.one_step_from_point(x0, u0, theta))
    np.testing.assert_allclose(c1, p1, rtol=1e-12)
    np.testing.assert_allclose(G1, np.diag(np.diag(G1)))
    np.testing.assert_allclose(3 * np.diag(G1) ** 2, np.diag(Q1), rtol=1e-12)
    np.testing.assert_allclose(np.diag(G1),
                               system.beta * r.std(np.concatenate([x0, u0])[None])[0],
                               rtol=1e-12)


def test_linear_step_is_exact() -> None:
    """Linear prior, constant std, zero constants: R+ = Z(A p + B k, [(A + B K) G,
    diag(beta s)])."""
    A = np.array([[1.0, 0.1], [0.0, 0.9]])
    B = np.array([[0.0], [0.1]])
    residual = ConstantResidual(2, 1, std=0.03)
    zono = ZonotopePredictor(LinearModel(A, B), residual, LipschitzConstants.zeros(2), 2.0)
    p, G = np.array([0.2, -0.1]), np.array([[0.1, 0.02, 0.0], [0.0, 0.05, 0.01]])
    K, k = np.array([[-1.0, -2.0]]), np.array([0.3])
    c, G_next = zono.propagate(p, G, K, k)
    np.testing.assert_allclose(c, A @ p + B @ k, rtol=1e-12)
    np.testing.assert_allclose(G_next, np.hstack([(A + B @ K) @ G, np.diag([0.06, 0.06])]),
                               rtol=1e-12, atol=1e-15)
    assert zono.generator_counts(3) == [2, 4, 6]


def test_noise_is_boxed_and_appended() -> None:
    W = np.array([[0.04, 0.01], [0.01, 0.09]])
    zono = ZonotopePredictor(LinearModel(np.eye(2), np.ones((2, 1))),
                             ConstantResidual(2, 1, std=0.0), LipschitzConstants.zeros(2),
                             2.0, noise_shape=W)
    c1, G1 = zono.one_step_from_point(np.zeros(2), np.zeros(1), np.zeros(1))
    np.testing.assert_allclose(np.asarray(G1)[:, 2:], np.diag([0.2, 0.3]))
    assert zono.generator_counts(2) == [4, 8]
    np.testing.assert_allclose(zono.noise_shape, W)
    # The box contains the ellipsoid: every support value of E(0, W) is below the box's.
    D = np.random.default_rng(0).standard_normal((100, 2))
    box = Zonotope(np.zeros(2), np.diag([0.2, 0.3]))
    assert np.all(np.sqrt(np.einsum("fi,ij,fj->f", D, W, D)) <= box.support(D) + 1e-15)


# --- the reach radius -----------------------------------------------------------------------
def test_reach_radius_is_exact_for_a_box() -> None:
    b = np.array([0.3, 0.4, 1.2])
    value = float(reach_radius(ca.DM(np.diag(b))))
    assert value >= np.linalg.norm(b)
    assert value == pytest.approx(np.linalg.norm(b), abs=1e-6)


@pytest.mark.parametrize("seed", range(5))
def test_reach_bounds_are_sound_and_ordered(seed: int) -> None:
    """exact <= box bound <= triangle bound, for random generator matrices."""
    rng = np.random.default_rng(seed)
    Y = rng.standard_normal((4, 7)) * 10.0 ** rng.uniform(-2, 1, 7)
    exact = _exact_reach(Y)
    box = float(reach_radius(ca.DM(Y)))
    triangle = float(triangle_reach_radius(ca.DM(Y)))
    assert exact <= box <= triangle + 1e-12
    assert float(reach_radius(ca.DM(Y), 0.0)) <= box


def test_reach_in_the_metric_is_sound() -> None:
    """remainder_terms' reach l_j bounds max ||S (x - p)||_{M_j} over the vertices, and
    without a metric every output has the Euclidean reach."""
    rng = np.random.default_rng(1)
    system = sine_system(3, 2, rng)
    r = system.residual
    bases = [np.linalg.qr(rng.standard_normal((5, 5)))[0] for _ in range(3)]
    metrics = np.array([b @ np.diag(10.0 ** rng.uniform(-1, 1, 5)) @ b.T for b in bases])
    zono = ZonotopePredictor(system.prior, r, r.lipschitz(metrics), system.beta)
    p, G = rng.standard_normal(3), 0.3 * rng.standard_normal((3, 6))
    K, k = rng.standard_normal((2, 3)), rng.standard_normal(2)
    S = np.vstack([np.eye(3), K])
    reach = zono.remainder_terms(p, G, K, k)["reach"]
    for j in range(3):
        values, vectors = np.linalg.eigh(metrics[j])
        root = (vectors * np.sqrt(values)) @ vectors.T
        exact = _exact_reach(root @ S @ G)
        assert exact <= reach[j] <= 1.5 * exact
    euclidean = ZonotopePredictor(system.prior, r, r.lipschitz(), system.beta)
    reach = euclidean.remainder_terms(p, G, K, k)["reach"]
    assert np.all(reach == reach[0]) and _exact_reach(S @ G) <= reach[0]


def test_remainder_terms_add_up_to_the_box() -> None:
    system, zono, rng = _sine(2)
    p, G = rng.standard_normal(3), 0.2 * rng.standard_normal((3, 4))
    K, k = rng.standard_normal((2, 3)), rng.standard_normal(2)
    terms = zono.remainder_terms(p, G, K, k)
    total = sum(terms[name] for name in ("confidence", "std_lipschitz", "mean_curvature",
                                         "prior_curvature"))
    _, G_next = zono.propagate(p, G, K, k)
    np.testing.assert_allclose(np.diag(G_next[:, -3:]), total, rtol=1e-12)
    assert np.all(terms["prior_curvature"] > 0)  # the sine prior's curvature enters


def test_constants_enter_as_arguments() -> None:
    """Zero constants leave beta sigma; symbolic constants evaluate to the defaults."""
    system, zono, rng = _sine(3)
    p, G = rng.standard_normal(3), 0.2 * rng.standard_normal((3, 4))
    K, k, theta = rng.standard_normal((2, 3)), rng.standard_normal(2), \
        system.residual.parameter_vector()
    zeros = {name: np.zeros(3) for name in zono.remainder_constants()}
    _, G0 = zono.one_step(p, G, K, k, theta, constants=zeros)
    std = system.residual.std(np.concatenate([p, k])[None])[0]
    np.testing.assert_allclose(np.diag(np.asarray(G0)[:, -3:]), system.beta * std,
                               rtol=1e-12)
    symbols = {name: ca.MX.sym(name, 3) for name in zono.remainder_constants()}
    _, G_sym = zono.one_step(p, G, K, k, theta, constants=symbols)
    f = ca.Function("f", list(symbols.values()), [G_sym])
    default = f(*zono.remainder_constants().values())
    np.testing.assert_allclose(np.asarray(default), zono.propagate(p, G, K, k)[1],
                               rtol=1e-12)
    with pytest.raises(ParameterError, match="unknown"):
        zono.one_step(p, G, K, k, theta, constants={"beta": np.ones(3)})


# --- rollouts ---------------------------------------------------------------------------------
def test_predict_agrees_with_chained_steps() -> None:
    """The cached MX rollout function and chained numeric steps give the same tube."""
    system, zono, rng = _sine(4)
    x0, T = rng.standard_normal(3), 4
    k = 0.3 * rng.standard_normal((2, T))
    gains = 0.3 * rng.standard_normal((T, 2, 3))
    centres, generators = zono.predict(x0, k, gains)
    assert centres.shape == (3, T)
    assert [G.shape[1] for G in generators] == zono.generator_counts(T)
    theta = system.residual.parameter_vector()
    c, G = (np.asarray(v) for v in zono.one_step_from_point(x0, k[:, 0], theta))
    for t in range(T):
        if t:
            c, G = zono.propagate(c.ravel(), G, gains[t], k[:, t])
        np.testing.assert_allclose(centres[:, t], np.ravel(c), rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(generators[t], G, rtol=1e-10, atol=1e-12)
    _, _, stds = zono.rollout_with_std(x0, k, list(gains), theta)
    assert len(stds) == T


def test_bad_input_raises_typed_errors() -> None:
    system, zono, rng = _sine(5)
    p, G = np.zeros(3), np.eye(3)
    with pytest.raises(DimensionError, match="K"):
        zono.propagate(p, G, np.zeros((3, 3)), np.zeros(2))
    with pytest.raises(DimensionError, match="G"):
        zono.propagate(p, np.ones((2, 3)), np.zeros((2, 3)), np.zeros(2))
    with pytest.raises(NonFiniteError, match="G"):
        zono.propagate(p, np.full((3, 2), np.nan), np.zeros((2, 3)), np.zeros(2))
    with pytest.raises(DimensionError, match="K"):
        zono.predict(p, np.zeros((2, 3)), np.zeros((2, 2, 3)))
    r = system.residual
    with pytest.raises(ParameterError, match="reach_bound"):
        ZonotopePredictor(system.prior, r, r.lipschitz(), 2.0, reach_bound="max")
    with pytest.raises(ParameterError, match="beta"):
        ZonotopePredictor(system.prior, r, r.lipschitz(), 0.0)
    with pytest.raises(DimensionError, match="lipschitz"):
        ZonotopePredictor(system.prior, r, LipschitzConstants.zeros(2), 2.0)


def test_triangle_reach_gives_a_larger_tube() -> None:
    system, zono, rng = _sine(6)
    r = system.residual
    tri = ZonotopePredictor(system.prior, r, r.lipschitz(), system.beta,
                            reach_bound="triangle")
    p, G = rng.standard_normal(3), 0.3 * rng.standard_normal((3, 6))
    K, k = rng.standard_normal((2, 3)), rng.standard_normal(2)
    box = zono.propagate(p, G, K, k)[1][:, -3:]
    wide = tri.propagate(p, G, K, k)[1][:, -3:]
    assert np.all(np.diag(wide) > np.diag(box))


# --- tube constraints ----------------------------------------------------------------------------
def _constraints() -> tuple[ZonotopeTubeConstraints, TubeConstraints]:
    state = Polytope.from_box([-2.0, -2.0, -2.0], [2.0, 2.0, 2.0])
    inputs = Polytope.from_box([-1.0, -1.0], [1.0, 1.0])
    terminal = Polytope(np.vstack([np.eye(3), -np.eye(3), np.ones((1, 3))]),
                        np.concatenate([np.ones(6), [1.5]]))
    return (ZonotopeTubeConstraints(state, inputs, terminal),
            TubeConstraints(state, inputs, terminal))


def test_tube_margins_symbolic_agree_with_numeric() -> None:
    """SX margins over a tube are <= the exact NumPy margins and within m eps of them;
    same row count as TubeConstraints."""
    system, zono, rng = _sine(7)
    zc, ec = _constraints()
    T = 4
    x0, k = 0.1 * rng.standard_normal(3), 0.2 * rng.standard_normal((2, T))
    gains = 0.3 * rng.standard_normal((T, 2, 3))
    centres, generators = zono.predict(x0, k, gains)
    assert zc.n_constraints(T) == ec.n_constraints(T)
    exact = zc.margins(centres, generators, k, gains)
    counts = zono.generator_counts(T)
    C, Gs = ca.SX.sym("C", 3, T), ca.SX.sym("G", 3, sum(counts))
    ks, Ks = ca.SX.sym("k", 2, T), ca.SX.sym("K", 2, 3 * T)
    g, lbg, ubg = zc.symbolic(C, split_generators(Gs, counts), ks, Ks)
    assert g.shape == (zc.n_constraints(T), 1) and np.all(lbg == 0) and np.all(ubg == np.inf)
    value = np.asarray(ca.Function("g", [C, Gs, ks, Ks], [g])(
        centres, np.hstack(generators), k, np.hstack(list(gains)))).ravel()
    flat = np.concatenate([exact["state"].ravel(), exact["input"].ravel(),
                           exact["terminal"]])
    assert np.all(value <= flat)
    assert np.all(value >= flat - max(counts) * EPS_ABS - 1e-12)
    assert float(exact["min"]) == pytest.approx(flat.min())
    assert exact["state"].shape == (T - 1, 6) and exact["input"].shape == (T, 4)


def test_tube_margins_by_hand() -> None:
    """A one-step tube that is the box 0.5 +- 0.25 and input zonotopes Z(k, K G)."""
    zc = ZonotopeTubeConstraints(None, Polytope.from_box([-1.0], [1.0]),
                                 Polytope.from_box([-1.0, -1.0], [1.0, 1.0]))
    centres = np.array([[0.5, 0.0], [0.5, 0.0]])
    G1 = 0.25 * np.eye(2)
    m = zc.margins(centres, [G1, np.hstack([G1, G1])], np.array([[0.2, 0.1]]),
                   np.array([[[0.0, 0.0]], [[2.0, -1.0]]]))
    np.testing.assert_allclose(m["input"], [[0.8, 1.2], [0.15, 0.35]])
    np.testing.assert_allclose(m["terminal"], [0.5, 0.5, 0.5, 0.5])
    with pytest.raises(DimensionError):
        zc.margins(centres, [G1], np.array([[0.2, 0.1]]), np.zeros((2, 1, 2)))
    with pytest.raises(ParameterError):
        ZonotopeTubeConstraints(None, Polytope.from_box([-1.0], [1.0]), None)


def test_sound_margins_of_a_linear_system_tube() -> None:
    """Exact margins match the vertices' worst values on a linear, constant-std tube."""
    system = linear_system(2, 1, np.random.default_rng(8))
    zc = ZonotopeTubeConstraints(Polytope.from_box([-5.0, -5.0], [5.0, 5.0]),
                                 Polytope.from_box([-3.0], [3.0]), None)
    zono = ZonotopePredictor(system.prior, system.residual, system.residual.lipschitz(),
                             system.beta)
    k, gains = np.full((1, 3), 0.1), np.full((3, 1, 2), -0.2)
    centres, generators = zono.predict(np.zeros(2), k, gains)
    margins = zc.margins(centres, generators, k, gains)
    for t in range(3):
        Z = Zonotope(centres[:, t], generators[t])
        worst = Z.support(zc.state.H)
        np.testing.assert_allclose(margins["state"][t], zc.state.h - worst, rtol=1e-12)


def test_step_matches_an_independent_numpy_step() -> None:
    """One step re-derived in NumPy (prior Jacobians, residual Jacobian, interval-hull reach
    per output metric, remainder formula) equals propagate to rounding and eps."""
    rng = np.random.default_rng(9)
    system = sine_system(3, 2, rng)
    r = system.residual
    bases = [np.linalg.qr(rng.standard_normal((5, 5)))[0] for _ in range(3)]
    metrics = np.array([b @ np.diag(10.0 ** rng.uniform(-1, 1, 5)) @ b.T for b in bases])
    constants = r.lipschitz(metrics)
    zono = ZonotopePredictor(system.prior, r, constants, system.beta)
    p, G = rng.standard_normal(3), 0.3 * rng.standard_normal((3, 5))
    K, k = rng.standard_normal((2, 3)), rng.standard_normal(2)
    a = np.concatenate([p, k])
    A_h, B_h = system.prior.jacobians(p, k)
    J = np.asarray(r.casadi_function()(a, r.parameter_vector())[2])
    A = A_h + J[:, :3] + (B_h + J[:, 3:]) @ K
    SG = np.vstack([np.eye(3), K]) @ G
    l = np.linalg.norm(np.abs(SG).sum(axis=1))
    lj = []
    for M in metrics:
        values, vectors = np.linalg.eigh(M)
        lj.append(np.linalg.norm(np.abs((vectors * np.sqrt(values)) @ vectors.T @ SG)
                                 .sum(axis=1)))
    lj = np.array(lj)
    d = (0.5 * system.prior.gradient_lipschitz * l ** 2
         + 0.5 * constants.mean_gradient * lj ** 2
         + system.beta * (r.std(a[None])[0] + constants.std * lj))
    c, G_next = zono.propagate(p, G, K, k)
    np.testing.assert_allclose(c, system.h(p[None], k[None])[0] + r.mean(a[None])[0],
                               rtol=1e-12)
    np.testing.assert_allclose(G_next[:, :5], A @ G, rtol=1e-10, atol=1e-14)
    box = np.diag(G_next[:, 5:])
    assert np.all(box >= d)
    np.testing.assert_allclose(box, d, rtol=1e-6)
