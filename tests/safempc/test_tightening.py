"""Constraint tightening: closed forms, conservatism, symbolic vs NumPy margins, layout."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from safempc.models.exceptions import DimensionError, ParameterError
from safempc.ellipsoid import Ellipsoid
from safempc.polytope import Polytope
from safempc.tightening import TubeConstraints, halfspace_margins, input_margins, \
    point_input_margins, stage_blocks, stage_columns


def test_ball_against_halfspace_closed_form() -> None:
    """E(p, r^2 I) in {a^T x <= c}: margin = c - a^T p - r ||a|| (eps 1e-10 on the safe side)."""
    rng = np.random.default_rng(0)
    for _ in range(50):
        a, p = rng.standard_normal(3) * 3, rng.standard_normal(3)
        r, c = rng.uniform(0.01, 2.0), rng.standard_normal()
        margin = float(halfspace_margins(a[None], [c], p, r ** 2 * np.eye(3)))
        exact = c - a @ p - r * np.linalg.norm(a)
        assert margin <= exact
        assert margin == pytest.approx(exact, abs=1e-9)


def test_point_margin_at_zero_shape_is_finite_and_differentiable() -> None:
    p = ca.SX.sym("p", 2)
    Q = ca.SX.sym("Q", 2, 2)
    m = halfspace_margins(np.array([[1.0, 0.0]]), [1.0], p, Q)
    f = ca.Function("f", [p, Q], [m, ca.jacobian(m, ca.vertcat(p, ca.vec(Q)))])
    value, jac = f(np.zeros(2), np.zeros((2, 2)))
    assert float(value) == pytest.approx(1.0, abs=1e-5) and float(value) < 1.0
    assert np.all(np.isfinite(np.asarray(jac)))


def test_feasible_ellipsoids_satisfy_every_row() -> None:
    """Polytope rows: when all margins are >= 0, every sampled point satisfies every row;
    when one is negative, the support point of that row violates it (exactness)."""
    rng = np.random.default_rng(1)
    box = Polytope.from_vertices(rng.uniform(-2, 2, (12, 2)))
    feasible = infeasible = 0
    for _ in range(300):
        E = Ellipsoid(box.interior_point + 0.5 * rng.standard_normal(2),
                      np.diag(rng.uniform(0.001, 0.5, 2)))
        margins = np.asarray(halfspace_margins(box.H, box.h, E.center, E.shape)).ravel()
        points = E.sample_boundary(400, rng)
        if np.all(margins >= 0):
            feasible += 1
            assert np.all(box.contains(points))
        else:
            infeasible += 1
            i = int(np.argmin(margins))
            a = box.H[i]
            support = E.center + E.shape @ a / np.sqrt(a @ E.shape @ a)
            assert a @ support > box.h[i]
    assert feasible > 20 and infeasible > 20


def test_input_margins_match_sampled_feedback_inputs() -> None:
    rng = np.random.default_rng(2)
    inputs = Polytope.from_box([-1.0, -2.0], [1.0, 0.5])
    E = Ellipsoid(rng.standard_normal(3), 0.05 * np.eye(3))
    K, k = rng.standard_normal((2, 3)), np.array([0.1, -0.4])
    margins = np.asarray(input_margins(inputs.H, inputs.h, E.shape, K, k[:, None])).ravel()
    U = (E.sample_boundary(20000, rng) - E.center) @ K.T + k
    sampled = np.min(inputs.h - U @ inputs.H.T, axis=0)
    assert np.all(sampled >= margins)
    np.testing.assert_allclose(sampled, margins, atol=1e-2)
    np.testing.assert_allclose(np.asarray(point_input_margins(inputs.H, inputs.h,
                                                              ca.DM(k))).ravel(),
                               inputs.h - inputs.H @ k)


def _tube(rng: np.random.Generator, horizon: int, scale: float = 0.01):  # type: ignore
    centres = 0.2 * rng.standard_normal((2, horizon))
    shapes = []
    for _ in range(horizon):
        L = scale * rng.standard_normal((2, 2))
        shapes.append(L @ L.T)
    k = 0.3 * rng.standard_normal((1, horizon))
    K = [rng.standard_normal((1, 2)) for _ in range(horizon)]
    return centres, shapes, k, K


def _constraints() -> TubeConstraints:
    return TubeConstraints(state=Polytope.from_box([-1.0, -1.0], [1.0, 1.0]),
                           inputs=Polytope.from_box([-1.0], [1.0]),
                           terminal=Polytope.from_box([-0.5, -0.5], [0.5, 0.5]))


@pytest.mark.parametrize("horizon", [1, 2, 5])
def test_symbolic_and_numeric_margins_agree(horizon: int) -> None:
    rng = np.random.default_rng(horizon)
    tc = _constraints()
    centres, shapes, k, K = _tube(rng, horizon)
    g, lbg, ubg = tc.symbolic(ca.DM(centres), ca.hcat([ca.DM(Q) for Q in shapes]), ca.DM(k),
                              ca.hcat([ca.DM(G) for G in K]))
    assert g.shape == (tc.n_constraints(horizon), 1)
    assert np.all(lbg == 0) and np.all(np.isinf(ubg))
    numeric = tc.margins(centres, np.stack(shapes), k, np.stack(K))
    flat = np.concatenate([numeric["state"].ravel(), numeric["input"].ravel(),
                           numeric["terminal"]])
    g = np.asarray(g).ravel()
    assert np.all(g <= flat) and np.allclose(g, flat, atol=1e-4)
    assert float(numeric["min"]) == pytest.approx(flat.min())
    # Independent known answers for single rows.
    np.testing.assert_allclose(numeric["input"][0], [1 - k[0, 0], 1 + k[0, 0]])
    last = Ellipsoid(centres[:, -1], shapes[-1]).margins(tc.terminal.H, tc.terminal.h)
    np.testing.assert_allclose(numeric["terminal"], last)
    if horizon > 1:
        U = Ellipsoid(centres[:, 0], shapes[0]).input_ellipsoid(K[1], k[:, 1])
        np.testing.assert_allclose(numeric["input"][1], U.margins(tc.inputs.H, tc.inputs.h))


def test_symbolic_accepts_lists_and_mx() -> None:
    tc = _constraints()
    horizon = 3
    P, S = ca.MX.sym("P", 2, horizon), ca.MX.sym("S", 2, 2 * horizon)
    k, K = ca.MX.sym("k", 1, horizon), ca.MX.sym("K", 1, 2 * horizon)
    g, _, _ = tc.symbolic(P, S, k, K)
    assert isinstance(g, ca.MX) and g.shape[0] == tc.n_constraints(horizon)
    rng = np.random.default_rng(9)
    centres, shapes, kk, KK = _tube(rng, horizon)
    f = ca.Function("g", [P, S, k, K], [g])
    from_lists, _, _ = tc.symbolic([ca.DM(c) for c in centres.T], [ca.DM(Q) for Q in shapes],
                                   ca.DM(kk), [ca.DM(G) for G in KK])
    np.testing.assert_allclose(np.asarray(f(centres, np.hstack(shapes), kk, np.hstack(KK))),
                               np.asarray(from_lists), rtol=1e-12)


def test_stage_splits_take_side_by_side_stacked_and_listed_forms() -> None:
    rng = np.random.default_rng(4)
    blocks = rng.normal(size=(3, 2, 5))
    side_by_side = np.hstack(list(blocks))
    for form in (side_by_side, ca.DM(side_by_side), blocks, list(blocks)):
        split = stage_blocks(form, 2, 5, "K")
        assert len(split) == 3
        for got, want in zip(split, blocks):
            np.testing.assert_array_equal(np.asarray(ca.DM(got)), want)
    columns = rng.normal(size=(2, 4))
    for form in (columns, ca.DM(columns), list(columns.T)):
        split = stage_columns(form, 2, "k")
        np.testing.assert_array_equal(np.hstack([np.asarray(ca.DM(c)) for c in split]),
                                      columns)
    with pytest.raises(DimensionError, match="K must have shape \\(2, 5 T\\)"):
        stage_blocks(side_by_side[:, :-1], 2, 5, "K")
    with pytest.raises(DimensionError, match="K blocks must have shape \\(2, 5\\)"):
        stage_blocks(blocks[:, :, :-1], 2, 5, "K")
    with pytest.raises(DimensionError, match="k must have 3 rows"):
        stage_columns(columns, 3, "k")


def test_without_state_constraints_and_infeasible_terminal() -> None:
    tc = TubeConstraints(None, Polytope.from_box([-1.0], [1.0]),
                         Polytope.from_box([-0.5, -0.5], [0.5, 0.5]))
    centres = np.array([[0.0, 0.6], [0.0, 0.0]])
    shapes = np.stack([0.01 * np.eye(2)] * 2)
    m = tc.margins(centres, shapes, np.zeros((1, 2)), np.zeros((2, 1, 2)))
    assert m["state"].shape == (1, 0)
    assert m["terminal"][0] == pytest.approx(0.5 - 0.6 - 0.1)
    assert float(m["min"]) == pytest.approx(-0.2)


def test_bad_input_is_rejected() -> None:
    tc = _constraints()
    with pytest.raises(DimensionError):
        tc.margins(np.zeros((3, 2)), np.zeros((2, 2, 2)), np.zeros((1, 2)), np.zeros((2, 1, 2)))
    with pytest.raises(DimensionError):
        tc.margins(np.zeros((2, 2)), np.zeros((3, 2, 2)), np.zeros((1, 2)), np.zeros((2, 1, 2)))
    with pytest.raises(DimensionError):
        tc.symbolic(ca.DM.zeros(2, 2), ca.DM.zeros(2, 4), ca.DM.zeros(1, 3), ca.DM.zeros(1, 4))
    with pytest.raises(DimensionError):
        TubeConstraints(Polytope.from_box([-1.0] * 3, [1.0] * 3), tc.inputs, tc.terminal)
    with pytest.raises(ParameterError):
        TubeConstraints(None, "box", tc.terminal)  # type: ignore[arg-type]
