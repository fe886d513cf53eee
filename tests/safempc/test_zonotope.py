"""Zonotope geometry: known answers, exact calculus, sound reduction, symbolic margins."""

from __future__ import annotations

import itertools

import casadi as ca
import numpy as np
import pytest

from safempc.exceptions import DimensionError, NonFiniteError, ParameterError
from safempc.zonotope import EPS_ABS, Zonotope, exact_halfspace_margins, halfspace_margins, \
    smooth_abs


def _vertices(Z: Zonotope) -> np.ndarray:
    """All points ``c + G xi``, ``xi in {-1, 1}^m`` (a superset of the vertices)."""
    signs = np.array(list(itertools.product((-1.0, 1.0), repeat=Z.n_generators)))
    return Z.center + signs @ Z.generators.T


# --- validation ---------------------------------------------------------------------------
@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_generators_are_named(bad: float) -> None:
    G = np.eye(2)
    G[1, 0] = bad
    with pytest.raises(NonFiniteError, match="generators"):
        Zonotope(np.zeros(2), G)
    with pytest.raises(NonFiniteError, match="center"):
        Zonotope(np.array([0.0, bad]), np.eye(2))


@pytest.mark.parametrize("G", [np.ones(2), np.ones((3, 2)), np.ones((2, 2, 1))])
def test_wrong_generator_shapes_raise(G: np.ndarray) -> None:
    with pytest.raises(DimensionError, match="generators"):
        Zonotope(np.zeros(2), G)


def test_a_point_has_zero_generators() -> None:
    Z = Zonotope(np.array([1.0, 2.0]), np.zeros((2, 0)))
    assert Z.n_generators == 0
    np.testing.assert_allclose(Z.margins(np.eye(2), [1.5, 2.0]), [0.5, 0.0])
    assert Z.contains([1.0, 2.0]) and not Z.contains([1.0, 2.1])


def test_other_bad_arguments() -> None:
    Z = Zonotope.from_box(np.zeros(2), np.ones(2))
    with pytest.raises(ParameterError):
        Zonotope.from_box(np.zeros(2), [1.0, -1.0])
    with pytest.raises(DimensionError):
        Z.linear_map(np.ones((2, 3)))
    with pytest.raises(DimensionError):
        Z + Zonotope.from_box(np.zeros(3), np.ones(3))
    with pytest.raises(ParameterError):
        Z.reduced(-1)


# --- known answers -------------------------------------------------------------------------
def test_linear_map_of_a_box() -> None:
    """A [c +- b] = Z(A c, A diag(b)); its interval hull is A c +- |A| b."""
    c, b = np.array([1.0, -1.0]), np.array([0.5, 2.0])
    A = np.array([[1.0, 2.0], [-3.0, 0.5]])
    Z = Zonotope.from_box(c, b).linear_map(A, b=np.array([0.1, 0.2]))
    np.testing.assert_allclose(Z.center, [1.0 - 2.0 + 0.1, -3.0 - 0.5 + 0.2])
    np.testing.assert_allclose(Z.generators, [[0.5, 4.0], [-1.5, 1.0]])
    np.testing.assert_allclose(Z.half_widths(), [4.5, 2.5])
    lower, upper = Z.interval_hull()
    np.testing.assert_allclose(upper - lower, [9.0, 5.0])


def test_box_margins_by_hand() -> None:
    """Box (1, 2) +- (0.5, 1) against 3 x + 4 y <= 20: 20 - 11 - (1.5 + 4) = 3.5, and
    against -x <= 0: 0 + 1 - 0.5 = 0.5."""
    Z = Zonotope.from_box([1.0, 2.0], [0.5, 1.0])
    np.testing.assert_allclose(Z.margins([[3.0, 4.0], [-1.0, 0.0]], [20.0, 0.0]),
                               [3.5, 0.5])


def test_support_and_margins_match_the_vertices() -> None:
    rng = np.random.default_rng(0)
    Z = Zonotope(rng.standard_normal(3), rng.standard_normal((3, 5)))
    D = rng.standard_normal((7, 3))
    V = _vertices(Z)
    np.testing.assert_allclose(Z.support(D), (V @ D.T).max(axis=0), rtol=1e-12)
    h = rng.standard_normal(7)
    np.testing.assert_allclose(Z.margins(D, h), h - (V @ D.T).max(axis=0), rtol=1e-12,
                               atol=1e-12)
    np.testing.assert_allclose(Z.interval_hull()[1], V.max(axis=0), rtol=1e-12)


def test_minkowski_sums_are_exact() -> None:
    rng = np.random.default_rng(1)
    Z1 = Zonotope(rng.standard_normal(2), rng.standard_normal((2, 2)))
    Z2 = Zonotope(rng.standard_normal(2), rng.standard_normal((2, 3)))
    S = Z1 + Z2
    assert S.n_generators == 5
    D = rng.standard_normal((9, 2))
    np.testing.assert_allclose(S.support(D), Z1.support(D) + Z2.support(D), rtol=1e-12)
    B = Z1.plus_box([0.3, 0.1], center=[1.0, 0.0])
    np.testing.assert_allclose(B.generators[:, -2:], np.diag([0.3, 0.1]))
    np.testing.assert_allclose(B.center, Z1.center + [1.0, 0.0])


def test_input_zonotope() -> None:
    Z = Zonotope(np.zeros(2), np.array([[1.0, 0.5], [0.0, 2.0]]))
    U = Z.input_zonotope([[1.0, -1.0]], [0.5])
    np.testing.assert_allclose(U.center, [0.5])
    np.testing.assert_allclose(U.generators, [[1.0, -1.5]])
    np.testing.assert_allclose(U.interval_hull()[1], [3.0])


# --- containment and gauge -----------------------------------------------------------------
def test_contains_and_gauge_agree_with_the_lp() -> None:
    rng = np.random.default_rng(2)
    Z = Zonotope(rng.standard_normal(3), rng.standard_normal((3, 5)))
    X = np.vstack([Z.sample_interior(30, rng), Z.center + 3 * rng.standard_normal((30, 3))])
    gauge = Z.gauge(X)
    np.testing.assert_array_equal(gauge <= 1.0, Z.contains(X, tol=0.0))
    # A point scaled to gauge 1 from the centre lies on the boundary.
    on = Z.center + (X[0] - Z.center) / gauge[0]
    assert Z.gauge(on[None])[0] == pytest.approx(1.0, abs=1e-12)
    assert Z.contains(on, tol=1e-9)
    assert not Z.contains(Z.center + 1.001 * (on - Z.center), tol=1e-9)
    np.testing.assert_allclose(Z.gauge(Z.sample_vertices(50, rng)).max() <= 1 + 1e-12, True)


def test_facet_normals_of_a_box_are_the_axes() -> None:
    Z = Zonotope.from_box(np.zeros(3), [1.0, 2.0, 3.0])
    D = np.abs(Z.facet_normals())
    np.testing.assert_allclose(np.sort(D.argmax(axis=1)), [0, 1, 2])
    np.testing.assert_allclose(D.max(axis=1), 1.0)


# --- reduction -------------------------------------------------------------------------------
@pytest.mark.parametrize("n_keep", [0, 2, 3])
def test_reduction_contains_the_original(n_keep: int) -> None:
    """Every vertex of the original lies in the reduced zonotope (LP), and its support is
    never smaller in 50 random directions."""
    rng = np.random.default_rng(n_keep)
    Z = Zonotope(rng.standard_normal(2), rng.standard_normal((2, 7)))
    R = Z.reduced(n_keep)
    assert R.n_generators == n_keep + 2
    assert np.all(R.contains(_vertices(Z), tol=1e-9))
    D = rng.standard_normal((50, 2))
    assert np.all(R.support(D) >= Z.support(D) - 1e-12)
    # The reduction is not vacuous: some direction grows.
    assert np.any(R.support(D) > Z.support(D) + 1e-6)


def test_reduction_boxes_the_smallest_generators() -> None:
    """Girard's score ||g||_1 - ||g||_inf: axis-aligned generators (score 0) are boxed at
    no cost, then the smallest; the one kept is the diagonal (score 0.1)."""
    G = np.array([[1.0, 0.0, 0.1, 0.05], [0.0, 1.0, 0.1, -0.05]])
    R = Zonotope(np.zeros(2), G).reduced(1)
    np.testing.assert_allclose(R.generators, [[0.1, 1.05, 0.0], [0.1, 0.0, 1.05]])
    assert Zonotope(np.zeros(2), G).reduced(2).n_generators == 4   # nothing to do


# --- symbolic margins ------------------------------------------------------------------------
def test_smooth_abs_is_an_upper_bound_within_eps() -> None:
    a = np.concatenate([np.linspace(-1e-6, 1e-6, 101), np.linspace(-10, 10, 101)])
    value = np.asarray(smooth_abs(ca.DM(a), 1e-8)).ravel()
    assert np.all(value >= np.abs(a))
    assert np.all(value <= np.abs(a) + 1e-8 + 1e-15)


def test_symbolic_margins_are_sound_and_agree_with_numeric() -> None:
    """SX margins at numeric points equal the exact ones up to at most m eps, never above."""
    rng = np.random.default_rng(4)
    n, m, r = 3, 6, 5
    c_sym, G_sym = ca.SX.sym("c", n), ca.SX.sym("G", n, m)
    H, h = rng.standard_normal((r, n)), rng.standard_normal(r)
    f = ca.Function("margins", [c_sym, G_sym], [halfspace_margins(H, h, c_sym, G_sym)])
    for _ in range(20):
        c, G = rng.standard_normal(n), rng.standard_normal((n, m))
        G[:, 0] = 0.0   # exact zeros: where |.| is kinked
        smooth = np.asarray(f(c, G)).ravel()
        exact = exact_halfspace_margins(H, h, c, G)
        np.testing.assert_allclose(exact, Zonotope(c, G).margins(H, h), rtol=1e-12)
        assert np.all(smooth <= exact)
        assert np.all(smooth >= exact - m * EPS_ABS - 1e-12)
    exact0 = np.asarray(halfspace_margins(H, h, ca.DM(c), ca.DM(G), eps=0.0)).ravel()
    np.testing.assert_allclose(exact0, exact, rtol=1e-12)
    # Differentiable where an entry of H G vanishes (the kink of |.|).
    jac = ca.Function("j", [c_sym, G_sym], [ca.jacobian(halfspace_margins(
        H, h, c_sym, G_sym), G_sym)])(c, np.zeros((n, m)))
    assert np.all(np.isfinite(np.asarray(jac)))
