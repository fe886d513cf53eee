"""The NLP layout: named blocks, their shift by known answer, and the rows of g by name."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

import safempc as sm
from _residuals import ConstantResidual
from safempc.layout import BlockLayout
from safempc.models.dynamics import LinearModel
from safempc.models.residual import LipschitzConstants
from safempc.nlp import SafeMPCProblem
from safempc.predictor import EllipsoidalPredictor

A = np.array([[1.0, 0.1], [0.0, 1.0]])
B = np.array([[0.005], [0.1]])


def _layout() -> BlockLayout:
    layout = BlockLayout()
    layout.add("a", 2, steps=3, lower=[-1.0, -2.0], upper=5.0)
    layout.add("b", 1)
    layout.add("c", 1, steps=1)
    return layout


def test_blocks_have_offsets_bounds_and_split_join_by_name() -> None:
    layout = _layout()
    assert layout.names == ("a", "b", "c") and layout.size == 8
    assert [(blk.offset, blk.size, blk.stepped) for blk in layout] == \
        [(0, 6, True), (6, 1, False), (7, 1, True)]
    np.testing.assert_array_equal(layout.lower, [-1, -2, -1, -2, -1, -2, -np.inf, -np.inf])
    np.testing.assert_array_equal(layout.upper, [5, 5, 5, 5, 5, 5, np.inf, np.inf])
    v = np.arange(1.0, 9.0)
    parts = layout.split(v)
    np.testing.assert_array_equal(parts["a"], [[1, 2], [3, 4], [5, 6]])
    np.testing.assert_array_equal(parts["b"], [7])
    np.testing.assert_array_equal(parts["c"], [[8]])
    np.testing.assert_array_equal(layout.join(parts), v)
    np.testing.assert_array_equal(layout.join({"b": [7.0]}), [0, 0, 0, 0, 0, 0, 7, 0])


def test_shift_by_known_answer() -> None:
    layout = _layout()
    v = np.arange(1.0, 9.0)
    np.testing.assert_array_equal(layout.shift(v), [3, 4, 5, 6, 0, 0, 7, 0])
    np.testing.assert_array_equal(layout.shift(v, {"a": [10, 11], "c": [12]}),
                                  [3, 4, 5, 6, 10, 11, 7, 12])
    np.testing.assert_array_equal(layout.shift(v, keep_single_steps=True),
                                  [3, 4, 5, 6, 0, 0, 7, 8])


def test_bad_blocks_and_parts_are_refused() -> None:
    layout = _layout()
    with pytest.raises(sm.ParameterError, match="already"):
        layout.add("a", 1)
    with pytest.raises(sm.DimensionError, match="lower"):
        layout.add("d", 2, steps=2, lower=[1.0, 2.0, 3.0])
    with pytest.raises(sm.DimensionError, match="length 8"):
        layout.split(np.zeros(7))
    with pytest.raises(sm.DimensionError, match="'b'"):
        layout.join({"b": [1.0, 2.0]})
    with pytest.raises(sm.ParameterError, match="no blocks"):
        layout.join({"z": [1.0]})
    with pytest.raises(sm.DimensionError, match="fill of 'a'"):
        layout.shift(np.zeros(8), {"a": [1.0]})
    x = ca.MX.sym("x", 6)
    with pytest.raises(sm.ParameterError, match="missing"):
        layout.vertcat({"a": x})
    with pytest.raises(sm.DimensionError, match="'b'"):
        layout.vertcat({"a": x, "b": ca.MX.sym("y", 2), "c": ca.MX.sym("z", 1)})


def _problem(horizon: int, perf_horizon: int | None = 4,
             invariance: sm.TerminalInvariance | None = None) -> SafeMPCProblem:
    """T steps, 4 state rows, 2 input rows, 4 terminal rows, optionally a performance
    trajectory of H = 4 (r = 1: 3 free inputs), and a free initial state in a box (4 rows)."""
    box = sm.Polytope.from_box([-1.0, -1.0], [1.0, 1.0])
    perf = None if perf_horizon is None else sm.PerformanceTrajectory(perf_horizon)
    config = sm.SafeMPCConfig(
        horizon=horizon, safe_set=sm.Polytope.from_box([-0.5, -0.5], [0.5, 0.5]),
        state_constraints=sm.Polytope.from_box([-2.0, -2.0], [2.0, 2.0]),
        input_constraints=sm.Polytope.from_box([-3.0], [3.0]),
        lipschitz=LipschitzConstants.zeros(2), objective="tracking",
        tracking=sm.TrackingCost(np.eye(2), np.eye(1)), performance=perf,
        initial_state_set=box, terminal_invariance=invariance)
    prior, model = LinearModel(A, B), ConstantResidual(2, 1, std=1e-3)
    predictor = EllipsoidalPredictor(prior, model, config.lipschitz, config.beta)
    return SafeMPCProblem(config, prior, model, predictor)


def test_problem_shifts_w_and_multipliers_by_known_answer() -> None:
    """T = 3, H = 4, r = 1 and a free initial state: w = (k_0..k_2 | u_perf_1..u_perf_3 |
    x0). g = (state rows at t = 1, 2 | input rows at t = 0..2 | terminal | perf input rows
    at t = 1..3 | initial-state rows)."""
    problem = _problem(3)
    assert [(b.name, b.width, b.steps) for b in problem.variables] == \
        [("k", 1, 3), ("u_perf", 1, 3), ("x0", 2, 1)]
    assert [(b.name, b.width, b.steps) for b in problem.rows] == \
        [("state", 4, 2), ("input", 2, 3), ("terminal", 4, 1), ("terminal_invariance", 0, 1),
         ("perf_input", 2, 3), ("initial_state", 4, 1)]
    assert problem.nlp.n_x == 8 and problem.nlp.n_g == 28
    w = np.arange(1.0, 9.0)
    np.testing.assert_array_equal(problem.shift(w, np.array([9.0])),
                                  [2, 3, 9, 5, 6, 9, 7, 8])
    np.testing.assert_array_equal(problem.shift_bound_multipliers(w),
                                  [2, 3, 0, 5, 6, 0, 7, 8])
    lam_g = np.arange(1.0, 29.0)
    expected = [5, 6, 7, 8, 0, 0, 0, 0,          # state: t = 2 moves to t = 1
                11, 12, 13, 14, 0, 0,            # inputs
                15, 16, 17, 18,                  # terminal: kept
                21, 22, 23, 24, 0, 0,            # performance inputs
                25, 26, 27, 28]                  # initial state: kept
    np.testing.assert_array_equal(problem.shift_constraint_multipliers(lam_g), expected)


def test_terminal_invariance_rows_follow_the_terminal_rows_and_keep_their_multipliers(
        ) -> None:
    """With 2 moved copies of the 4 terminal rows: 8 rows after the terminal block, lower
    bound the margin, and (not stepped in time) multipliers kept on a shift."""
    invariance = sm.TerminalInvariance(0.5 * np.eye(2), steps=2, margin=0.1)
    problem = _problem(3, invariance=invariance)
    assert [(b.name, b.width, b.steps) for b in problem.rows][2:5] == \
        [("terminal", 4, 1), ("terminal_invariance", 8, 1), ("perf_input", 2, 3)]
    assert problem.nlp.n_g == 36
    np.testing.assert_array_equal(problem.rows.split(problem.lbg)["terminal_invariance"],
                                  0.1)
    lam_g = np.arange(1.0, 37.0)
    shifted = problem.rows.split(problem.shift_constraint_multipliers(lam_g))
    np.testing.assert_array_equal(shifted["terminal_invariance"], np.arange(19.0, 27.0))


def test_single_step_blocks_shift_primal_but_keep_their_multipliers() -> None:
    """T = 1 without a performance trajectory: k_0 becomes the tail; the input rows'
    multipliers (one step) and the terminal's stay."""
    problem = _problem(1, perf_horizon=None)
    assert [(b.name, b.width, b.steps) for b in problem.rows] == \
        [("state", 4, 0), ("input", 2, 1), ("terminal", 4, 1), ("terminal_invariance", 0, 1),
         ("perf_input", 2, 0), ("initial_state", 4, 1)]
    np.testing.assert_array_equal(problem.shift(np.array([1.0, 2.0, 3.0]), np.array([9.0])),
                                  [9, 2, 3])
    lam_g = np.arange(1.0, 11.0)
    np.testing.assert_array_equal(problem.shift_constraint_multipliers(lam_g), lam_g)


def test_the_row_blocks_are_the_rows_of_g() -> None:
    """g evaluated at a point, split by the layout, equals per block the independently
    computed margins (NumPy tube margins; the input and initial-set rows by hand), less
    the tube's eps: the layout and the graph cannot drift apart."""
    problem = _problem(3)
    g = ca.Function("g", [problem.nlp.x, problem.nlp.p], [problem.nlp.g])
    k = np.array([[0.2], [-0.1], [0.3]])
    perf = np.array([[0.2], [0.5], [-0.4], [1.0]])
    x0 = np.array([0.3, -0.2])
    gains = np.repeat(np.array([[[-1.0, -0.8]]]), 3, axis=0)
    w = problem.join(k, perf, x0)
    p = problem.parameters(x0, np.array([1e-3]), gains, np.zeros(2))
    parts = problem.rows.split(np.asarray(g(w, p)).ravel())
    predictor = problem.predictor
    centres, shapes = predictor.rollout_function(3)(x0, k.T, np.hstack(list(gains)), 1e-3)
    centres = np.asarray(centres)
    shapes = [np.asarray(shapes)[:, 2 * t:2 * t + 2] for t in range(3)]
    margins = problem.tube.margins(centres, shapes, k.T, gains)
    for name in ("state", "input", "terminal"):
        np.testing.assert_allclose(parts[name].reshape(margins[name].shape), margins[name],
                                   atol=1e-4, err_msg=name)
    U, X0 = problem.config.input_constraints, problem.config.initial_state_set
    np.testing.assert_allclose(parts["perf_input"], [U.h - U.H @ u for u in perf[1:]])
    np.testing.assert_allclose(parts["initial_state"], X0.h - X0.H @ x0)
