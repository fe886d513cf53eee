"""Ellipsoid calculus: known answers, sampled containment, NumPy vs CasADi, validation."""

from __future__ import annotations

import itertools

import casadi as ca
import matplotlib
import numpy as np
import pytest

from safempc.models.exceptions import DimensionError, NonFiniteError, ParameterError
from safempc.ellipsoid import Ellipsoid, affine_image, box_to_ellipsoid_shape, \
    feedback_input_ellipsoid, halfspace_margins, minkowski_shape, minkowski_sum
from safempc.plotting import add_headroom, ellipse_outline, plot_tube
from safempc.polytope import Polytope

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402


def _random(n: int, rng: np.random.Generator, scale: float = 1.0) -> Ellipsoid:
    L = scale * rng.standard_normal((n, n))
    return Ellipsoid(rng.standard_normal(n), L @ L.T + 1e-3 * np.eye(n))


# --- validation -------------------------------------------------------------------------------
def test_validation_names_the_argument() -> None:
    with pytest.raises(ParameterError, match="shape must be symmetric"):
        Ellipsoid(np.zeros(2), [[1.0, 0.5], [0.0, 1.0]])
    with pytest.raises(ParameterError, match="semi-definite"):
        Ellipsoid(np.zeros(2), np.diag([1.0, -0.1]))
    with pytest.raises(NonFiniteError, match="shape"):
        Ellipsoid(np.zeros(2), [[np.nan, 0.0], [0.0, 1.0]])
    with pytest.raises(DimensionError, match="shape"):
        Ellipsoid(np.zeros(2), np.eye(3))
    with pytest.raises(DimensionError, match="center"):
        Ellipsoid(np.zeros((2, 1)), np.eye(2))


# --- containment and sampling -----------------------------------------------------------------
def test_samples_lie_where_they_should() -> None:
    rng = np.random.default_rng(0)
    E = _random(3, rng)
    boundary = E.sample_boundary(500, rng)
    np.testing.assert_allclose(E.normalized_distance(boundary), 1.0, rtol=1e-9)
    interior = E.sample_interior(4000, rng)
    assert np.all(E.contains(interior))
    # Uniform in volume: the fraction inside the half-size ellipsoid is 0.5^3.
    assert np.mean(E.normalized_distance(interior) <= 0.25) == pytest.approx(0.125, abs=0.02)
    assert not E.contains(E.center + 1.01 * (boundary[0] - E.center))


def test_degenerate_shape_contains_only_its_range() -> None:
    E = Ellipsoid([1.0, 2.0], np.diag([4.0, 0.0]))
    assert E.contains([3.0, 2.0]) and E.contains([-1.0, 2.0])
    assert not E.contains([1.0, 2.001])
    point = Ellipsoid([1.0, 2.0], np.zeros((2, 2)))
    assert point.contains([1.0, 2.0]) and not point.contains([1.0, 2.1])


# --- calculus -----------------------------------------------------------------------------------
def test_affine_image_maps_boundary_to_boundary() -> None:
    rng = np.random.default_rng(1)
    E = _random(3, rng)
    A, b = rng.standard_normal((3, 3)), rng.standard_normal(3)
    image = E.affine_image(A, b)
    np.testing.assert_allclose(image.normalized_distance(E.sample_boundary(300, rng) @ A.T + b),
                               1.0, rtol=1e-8)
    projected = E.affine_image(A[:2])  # onto R^2: contained, not necessarily boundary
    assert np.all(projected.contains(E.sample_interior(300, rng) @ A[:2].T))


def test_minkowski_sum_contains_sums_and_minimises_trace() -> None:
    rng = np.random.default_rng(2)
    E1, E2 = _random(3, rng), _random(3, rng, 0.3)
    total = E1 + E2
    sums = E1.sample_boundary(3000, rng) + E2.sample_boundary(3000, rng)
    assert np.all(total.contains(sums))
    np.testing.assert_allclose(total.center, E1.center + E2.center)
    t1, t2 = np.trace(E1.shape), np.trace(E2.shape)
    c = np.sqrt(t1 / t2)
    expected = (1 + 1 / c) * E1.shape + (1 + c) * E2.shape
    np.testing.assert_allclose(total.shape, expected, atol=1e-8 * np.abs(expected).max())
    traces = [np.trace((1 + 1 / x) * E1.shape + (1 + x) * E2.shape)
              for x in np.linspace(0.2 * c, 5 * c, 200)]
    assert np.trace(total.shape) <= min(traces) * (1 + 1e-9)
    # Support functions: the outer sum dominates the true sum in every direction.
    for a in rng.standard_normal((200, 3)):
        true = np.sqrt(a @ E1.shape @ a) + np.sqrt(a @ E2.shape @ a)
        assert np.sqrt(a @ total.shape @ a) >= true * (1 - 1e-12)


def test_minkowski_sum_with_a_point_is_finite_with_finite_derivatives() -> None:
    """tr Q1 = 0 (the first step from a point): no NaN in value, gradient, Hessian; the
    result is the other ellipsoid up to a relative inflation of at most 1e-4."""
    Q1 = ca.SX.sym("Q1", 2, 2)
    Q2 = np.diag([1.0, 2.0])
    out = ca.vec(minkowski_shape(Q1, Q2))
    f = ca.Function("f", [Q1], [out, ca.jacobian(out, ca.vec(Q1)),
                                ca.hessian(ca.sum1(out), ca.vec(Q1))[0]])
    for value in f(np.zeros((2, 2))):
        assert np.all(np.isfinite(np.asarray(value)))
    shape = np.asarray(f(np.zeros((2, 2)))[0]).reshape(2, 2)
    assert np.all(shape >= Q2 - 1e-15) and np.allclose(shape, Q2, rtol=1e-4)
    both = np.asarray(minkowski_shape(np.zeros((2, 2)), np.zeros((2, 2))))
    assert np.all(np.isfinite(both)) and np.all(both == 0.0)


def test_box_corners_lie_on_the_boundary() -> None:
    b = np.array([0.5, 2.0, 0.1])
    E = Ellipsoid.from_box([1.0, 0.0, -1.0], b)
    np.testing.assert_allclose(E.shape, 3 * np.diag(b ** 2))
    corners = E.center + np.array(list(itertools.product((-1, 1), repeat=3))) * b
    np.testing.assert_allclose(E.normalized_distance(corners), 1.0, rtol=1e-12)
    rng = np.random.default_rng(3)
    assert np.all(E.contains(E.center + rng.uniform(-1, 1, (1000, 3)) * b))


def test_halfspace_margin_is_the_support_function() -> None:
    rng = np.random.default_rng(4)
    E = _random(3, rng)
    H = rng.standard_normal((5, 3))
    h = rng.standard_normal(5)
    margins = E.margins(H, h)
    boundary = E.sample_boundary(20000, rng)
    worst = np.min(h - boundary @ H.T, axis=0)
    assert np.all(worst >= margins - 1e-12)
    np.testing.assert_allclose(worst, margins, atol=5e-2)
    eps_margins = np.asarray(halfspace_margins(H, h, E.center, E.shape)).ravel()
    assert np.all(eps_margins <= margins) and np.allclose(eps_margins, margins, atol=1e-8)


def test_input_ellipsoid_contains_feedback_inputs() -> None:
    rng = np.random.default_rng(5)
    E = _random(3, rng)
    K, k = rng.standard_normal((2, 3)), rng.standard_normal(2)
    U = E.input_ellipsoid(K, k)
    X = E.sample_boundary(1000, rng)
    np.testing.assert_allclose(U.normalized_distance((X - E.center) @ K.T + k) <= 1 + 1e-9,
                               True)
    np.testing.assert_allclose(U.shape, K @ E.shape @ K.T, rtol=1e-12)


def test_numpy_and_casadi_paths_agree() -> None:
    """The same functions on NumPy (DM out) and inside an MX graph agree to 1e-12."""
    rng = np.random.default_rng(6)
    p, Q, A, b = (rng.standard_normal((3, 1)), _random(3, rng).shape,
                  rng.standard_normal((2, 3)), rng.standard_normal((2, 1)))
    Q2, H, h = _random(3, rng).shape, rng.standard_normal((4, 3)), rng.standard_normal(4)
    K, k, d = rng.standard_normal((2, 3)), rng.standard_normal((2, 1)), rng.uniform(size=(3, 1))

    def everything(p, Q, A, b, Q2, K, k, d):  # type: ignore[no-untyped-def]
        c1, S1 = affine_image(p, Q, A, b)
        c2, S2 = minkowski_sum(p, Q, p, Q2)
        _, S3 = feedback_input_ellipsoid(Q, K, k)
        return [c1, S1, c2, S2, S3, box_to_ellipsoid_shape(d), halfspace_margins(H, h, p, Q)]

    numeric = everything(p, Q, A, b, Q2, K, k, d)
    symbols = [ca.MX.sym(f"a{i}", *np.shape(v)) for i, v in enumerate((p, Q, A, b, Q2, K, k, d))]
    f = ca.Function("f", symbols, everything(*symbols))
    for left, right in zip(numeric, f(p, Q, A, b, Q2, K, k, d)):
        assert isinstance(left, ca.DM)
        np.testing.assert_allclose(np.asarray(left), np.asarray(right), rtol=1e-12, atol=1e-12)
    # and against plain NumPy formulas
    np.testing.assert_allclose(np.asarray(numeric[1]), A @ Q @ A.T, rtol=1e-12)
    np.testing.assert_allclose(np.asarray(numeric[6]).ravel(),
                               h - H @ p.ravel() - np.sqrt(np.einsum("ij,jk,ik->i", H, Q, H)
                                                           + 1e-10), rtol=1e-12)


def test_projection() -> None:
    E = Ellipsoid([1.0, 2.0, 3.0], np.diag([1.0, 4.0, 9.0]))
    P = E.projection((2, 0))
    np.testing.assert_allclose(P.center, [3.0, 1.0])
    np.testing.assert_allclose(P.shape, np.diag([9.0, 1.0]))


# --- plotting ----------------------------------------------------------------------------------
def test_plot_tube_draws_projected_boundaries_and_safe_set() -> None:
    rng = np.random.default_rng(7)
    tube = [_random(3, rng, 0.2) for _ in range(3)]
    centres = np.stack([E.center for E in tube], axis=1)
    shapes = np.hstack([E.shape for E in tube])
    safe = Polytope.from_box(-3 * np.ones(3), 3 * np.ones(3))
    fig, ax = plt.subplots()
    artists = plot_tube(ax, centres, shapes, safe_set=safe, dims=(0, 2), x0=np.zeros(3))
    assert len(artists["ellipses"]) == 3 and artists["safe_set"]
    for E, patch in zip(tube, artists["ellipses"]):
        xy = patch.get_xy()
        np.testing.assert_allclose(E.projection((0, 2)).normalized_distance(xy), 1.0,
                                   rtol=1e-8)
    square = artists["safe_set"][0].get_xydata()
    np.testing.assert_allclose(np.abs(square), 3.0)
    plt.close(fig)
    outline = ellipse_outline([0, 0], np.diag([4.0, 1.0]), 9)
    np.testing.assert_allclose(np.sum(outline ** 2 / [4.0, 1.0], axis=1), 1.0)


@pytest.mark.parametrize("scale, data, top", [("linear", (0.0, 1.0), 1.25),
                                              ("log", (1.0, 100.0), 100.0 * 100.0 ** 0.25)])
def test_headroom_frees_the_top_fraction_of_the_axis(scale: str, data: tuple[float, float],
                                                     top: float) -> None:
    """Data filling [low, high]: after ``add_headroom(ax, 0.2)`` the axis reaches
    ``top``, so the data end at 80 % of its height (on the log scale for a log axis)."""
    fig, ax = plt.subplots()
    ax.plot([0, 1], data)
    ax.set_yscale(scale)
    ax.set_ylim(*data)
    add_headroom(ax, 0.2)
    assert ax.get_ylim() == pytest.approx((data[0], top))
    height = ax.transData.transform([[0, data[0]], [0, data[1]], [0, top]])[:, 1]
    assert (height[1] - height[0]) / (height[2] - height[0]) == pytest.approx(0.8)
    for bad in (-0.1, 1.0):
        with pytest.raises(ValueError, match=r"fraction must lie in \[0, 1\)"):
            add_headroom(ax, bad)
    plt.close(fig)



def test_the_public_namespace_holds_numeric_geometry_only() -> None:
    """``sm`` offers the numeric Ellipsoid (NumPy in, NumPy out); the graph builders, which
    return CasADi matrices by design, stay in ``safempc.ellipsoid``."""
    import safempc as sm

    assert not hasattr(sm, "box_to_ellipsoid_shape")
    shape = sm.Ellipsoid.from_box([0.0, 0.0], [0.5, 2.0]).shape
    assert isinstance(shape, np.ndarray)
    np.testing.assert_array_equal(shape, 2 * np.diag([0.25, 4.0]))
