"""Polytope: construction against known half-spaces, membership, margins, bad input."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from safempc.exceptions import DimensionError, NonFiniteError, ParameterError
from safempc.polytope import Polytope


def _sorted_rows(H: np.ndarray, h: np.ndarray) -> np.ndarray:
    rows = np.round(np.column_stack([H, h]), 12)
    return rows[np.lexsort(rows.T[::-1])]


def test_from_box_rows_offsets_and_boundedness() -> None:
    box = Polytope.from_box([-1.0, 0.0], [2.0, 3.0])
    expected_H = np.array([[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]])
    np.testing.assert_array_equal(box.H, expected_H)
    np.testing.assert_array_equal(box.h, [2.0, 1.0, 3.0, 0.0])
    assert box.bounded and box.dim == 2 and box.n_rows == 4


def test_from_box_drops_infinite_sides_and_is_unbounded() -> None:
    wall = Polytope.from_box([-np.inf, -1.0], [3.0, np.inf])
    np.testing.assert_array_equal(wall.H, [[1.0, 0.0], [0.0, -1.0]])
    np.testing.assert_array_equal(wall.h, [3.0, 1.0])
    assert not wall.bounded
    with pytest.raises(ParameterError, match="unbounded"):
        wall.vertices()


def test_from_vertices_square_matches_known_halfspaces() -> None:
    square = Polytope.from_vertices([[1, 1], [-1, 1], [-1, -1], [1, -1], [0.2, 0.3]])
    expected = _sorted_rows(np.vstack([np.eye(2), -np.eye(2)]), np.ones(4))
    np.testing.assert_allclose(_sorted_rows(square.H, square.h), expected, atol=1e-12)


def test_from_vertices_triangle_matches_known_halfspaces() -> None:
    triangle = Polytope.from_vertices([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]])
    r = 1.0 / np.sqrt(2.0)
    expected = _sorted_rows(np.array([[-1.0, 0.0], [0.0, -1.0], [r, r]]),
                            np.array([0.0, 0.0, r]))
    np.testing.assert_allclose(_sorted_rows(triangle.H, triangle.h), expected, atol=1e-12)


def test_rows_are_normalised_with_offsets() -> None:
    poly = Polytope(np.array([[2.0, 0.0], [-4.0, 0.0], [0.0, 3.0], [0.0, -1.0]]),
                    np.array([2.0, 4.0, 6.0, 1.0]))
    np.testing.assert_allclose(np.linalg.norm(poly.H, axis=1), 1.0)
    np.testing.assert_allclose(poly.h, [1.0, 1.0, 2.0, 1.0])


def test_contains_single_batched_and_tolerance() -> None:
    box = Polytope.from_box([-1.0, -1.0], [1.0, 1.0])
    assert box.contains([0.5, -0.5]) is True
    assert box.contains([1.5, 0.0]) is False
    inside = box.contains(np.array([[0.0, 0.0], [1.0, 1.0], [1.0 + 1e-9, 0.0], [2, 0]]))
    assert inside.shape == (4,)
    np.testing.assert_array_equal(inside, [True, True, False, False])
    assert box.contains([1.0 + 1e-9, 0.0], tol=1e-8) is True


def test_margins_are_signed_distances() -> None:
    box = Polytope.from_box([-1.0, -2.0], [1.0, 2.0])
    np.testing.assert_allclose(box.margins([0.5, 1.0]), [0.5, 1.5, 1.0, 3.0])
    assert box.margins(np.zeros((5, 2))).shape == (5, 4)


@settings(max_examples=50, deadline=None)
@given(angle=st.floats(0.0, 2 * np.pi), offset=st.floats(-3.0, 3.0),
       centre=st.tuples(st.floats(-2.0, 2.0), st.floats(-2.0, 2.0)),
       radius=st.floats(0.0, 2.0))
def test_ellipsoid_margin_of_a_ball_is_the_closed_form(angle: float, offset: float,
                                                       centre: tuple[float, float],
                                                       radius: float) -> None:
    # One half-space a^T x <= c (closed by a far box) and a ball E(p, r^2 I):
    # margin = c - a^T p - r for unit a.
    a = np.array([np.cos(angle), np.sin(angle)])
    far = 100.0
    H = np.vstack([a, np.eye(2), -np.eye(2)])
    h = np.array([offset, far, far, far, far])
    poly = Polytope(H, h)
    p = np.array(centre)
    margins = poly.ellipsoid_margins(p, radius ** 2 * np.eye(2))
    assert margins[0] == pytest.approx(offset - a @ p - radius, abs=1e-12)
    assert margins[1] == pytest.approx(far - p[0] - radius, abs=1e-12)


def test_ellipsoid_margin_matches_the_support_of_sampled_boundary() -> None:
    rng = np.random.default_rng(3)
    L = rng.normal(size=(2, 2))
    Q = L @ L.T + 0.1 * np.eye(2)
    p = np.array([0.3, -0.2])
    poly = Polytope.from_box([-5.0, -4.0], [6.0, 3.0])
    angles = np.linspace(0.0, 2 * np.pi, 20001)
    boundary = p + np.column_stack([np.cos(angles), np.sin(angles)]) @ np.linalg.cholesky(Q).T
    sampled = poly.margins(boundary).min(axis=0)
    exact = poly.ellipsoid_margins(p, Q)
    assert np.all(exact <= sampled + 1e-12)
    np.testing.assert_allclose(exact, sampled, atol=1e-6)
    assert poly.contains_ellipsoid(p, Q)
    assert not poly.contains_ellipsoid(p, 100.0 * Q)


def test_vertices_of_a_box_counter_clockwise() -> None:
    vertices = Polytope.from_box([0.0, 0.0], [2.0, 1.0]).vertices()
    assert vertices.shape == (4, 2)
    np.testing.assert_allclose(vertices, [[0, 0], [2, 0], [2, 1], [0, 1]], atol=1e-12)
    first, second = vertices[1] - vertices[0], vertices[2] - vertices[1]
    assert first[0] * second[1] - first[1] * second[0] > 0


def test_interior_point_is_the_chebyshev_centre() -> None:
    np.testing.assert_allclose(Polytope.from_box([0.0, 0.0], [2.0, 2.0]).interior_point,
                               [1.0, 1.0], atol=1e-9)


def test_sample_shape_and_membership() -> None:
    triangle = Polytope.from_vertices([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]])
    points = triangle.sample(500, np.random.default_rng(0))
    assert points.shape == (500, 2)
    assert np.all(triangle.contains(points))
    # Uniform on the triangle: the mean is its centroid (1/3, 1/3).
    np.testing.assert_allclose(points.mean(axis=0), [1 / 3, 1 / 3], atol=0.03)


def test_scaled_about_origin_and_centre() -> None:
    box = Polytope.from_box([-1.0, -2.0], [1.0, 2.0])
    np.testing.assert_allclose(box.scaled(0.5).h, 0.5 * box.h)
    shifted = Polytope.from_box([0.0, 0.0], [2.0, 2.0]).scaled(0.5, center=[1.0, 1.0])
    np.testing.assert_allclose(shifted.vertices(), [[0.5, 0.5], [1.5, 0.5], [1.5, 1.5],
                                                    [0.5, 1.5]], atol=1e-12)
    with pytest.raises(ParameterError, match="factor"):
        box.scaled(0.0)


def test_empty_polytope_raises() -> None:
    with pytest.raises(ParameterError, match="empty"):
        Polytope(np.array([[1.0], [-1.0]]), np.array([0.0, -1.0]))


def test_unbounded_polytope_raises_unless_allowed() -> None:
    H, h = np.array([[1.0, 0.0]]), np.array([3.0])
    with pytest.raises(ParameterError, match="unbounded"):
        Polytope(H, h)
    assert not Polytope(H, h, bounded=False).bounded


@pytest.mark.parametrize("H, h, error, name", [
    (np.eye(2), np.ones(3), DimensionError, "h"),
    (np.ones(2), np.ones(2), DimensionError, "H"),
    (np.array([[np.nan, 0.0], [0.0, 1.0]]), np.ones(2), NonFiniteError, "H"),
    (np.eye(2), np.array([1.0, np.inf]), NonFiniteError, "h"),
    (np.array([[0.0, 0.0], [1.0, 0.0]]), np.ones(2), ParameterError, "zero rows"),
])
def test_bad_construction_raises_naming_the_argument(H: np.ndarray, h: np.ndarray,
                                                     error: type, name: str) -> None:
    with pytest.raises(error, match=name):
        Polytope(H, h)


def test_bad_box_and_vertex_input() -> None:
    with pytest.raises(ParameterError, match="lower < upper"):
        Polytope.from_box([0.0, 1.0], [1.0, 1.0])
    with pytest.raises(DimensionError, match="upper"):
        Polytope.from_box([0.0, 0.0], [1.0, 1.0, 1.0])
    with pytest.raises(ParameterError, match="full-dimensional"):
        Polytope.from_vertices([[0.0, 0.0], [1.0, 1.0], [2.0, 2.0]])
    with pytest.raises(DimensionError, match="vertices"):
        Polytope.from_vertices([[0.0], [1.0]])


def test_query_shapes_are_checked() -> None:
    box = Polytope.from_box([-1.0, -1.0], [1.0, 1.0])
    with pytest.raises(DimensionError, match="points"):
        box.contains(np.zeros((3, 3)))
    with pytest.raises(DimensionError, match="center"):
        box.ellipsoid_margins(np.zeros(3), np.eye(2))
    with pytest.raises(ParameterError, match="shape"):
        box.ellipsoid_margins(np.zeros(2), -np.eye(2))


def test_support_and_bounding_box_of_a_triangle() -> None:
    triangle = Polytope.from_vertices([[0.0, 0.0], [2.0, 0.0], [0.0, 1.0]])
    np.testing.assert_allclose(triangle.support([[1.0, 0.0], [0.0, 1.0], [1.0, 1.0],
                                                 [-1.0, -1.0]]), [2.0, 1.0, 2.0, 0.0],
                               atol=1e-12)
    lower, upper = triangle.bounding_box()
    np.testing.assert_allclose(lower, [0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(upper, [2.0, 1.0], atol=1e-12)
    half_plane = Polytope(np.array([[1.0, 0.0]]), np.array([1.0]), bounded=False)
    assert half_plane.support([[1.0, 0.0]])[0] == pytest.approx(1.0)
    assert half_plane.support([[0.0, 1.0]])[0] == np.inf


def test_excess_over_is_the_distance_past_each_outer_row() -> None:
    box = Polytope.from_box([-1.0, -1.0], [1.0, 1.0])
    inner = Polytope.from_box([-0.5, -0.5], [0.5, 0.5])
    assert np.all(inner.excess_over(box) == pytest.approx(-0.5))
    shifted = Polytope.from_box([0.5, -0.5], [1.25, 0.5])
    excess = shifted.excess_over(box)
    assert excess.max() == pytest.approx(0.25)
    # The sampled points of the shifted box that leave the outer box go no further.
    points = shifted.sample(2000, np.random.default_rng(0))
    assert np.max(box.margins(points) * -1.0) <= 0.25 + 1e-12
    with pytest.raises(DimensionError):
        inner.excess_over(Polytope.from_box([-1.0], [1.0]))
