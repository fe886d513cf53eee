"""``SafeMPCConfig(terminal_invariance=TerminalInvariance(...))``: the NLP rows that keep
a plan's last set where the backup's next steps still fit in X_safe.

Known answers for the rows (both tubes), the property they exist for (on a linear model
the shifted plan with the backup's input appended passes the exact re-check one step
later, which it does not without them), that they restrict plans only (the safety
re-check and ``min_margin`` are unchanged), and bad input."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

import safempc as sm
from safempc.controller import SafeMPC
from safempc.models.dynamics import LinearModel
from safempc.models.exceptions import DimensionError, NonFiniteError, ParameterError
from safempc.models.residual import LipschitzConstants
from safempc.plan import InputSource
from safempc.solvers import IpoptOptions
from _residuals import ConstantResidual

A = np.array([[1.0, 0.1], [0.0, 1.0]])
B = np.array([[0.005], [0.1]])
BACKUP = sm.LQRBackup(A, B, np.diag([1.0, 2.0]), np.array([[0.5]]), [-5.0], [5.0])
SAFE = sm.Polytope.from_box([-1.0, -1.0], [1.0, 0.3])
STD = 0.01
#: Near the face x[0] <= 1 and moving towards it: the plan ends there moving outwards.
START = np.array([0.85, 0.3])


def _controller(horizon: int = 3, invariance: sm.TerminalInvariance | None = None,
                tube: str = "zonotope") -> SafeMPC:
    """Tracking x = (2, 0), beyond the face x[0] <= 1, on an exact linear model with a
    constant std: the plan ends as close to the face as the tube allows."""
    config = sm.SafeMPCConfig(
        horizon=horizon, tube=tube, safe_set=SAFE,
        input_constraints=sm.Polytope.from_box([-5.0], [5.0]),
        lipschitz=LipschitzConstants.zeros(2), beta=2.0, objective="tracking",
        tracking=sm.TrackingCost(np.diag([1.0, 0.01]), np.array([[0.01]]),
                                 target=np.array([2.0, 0.0])),
        solver=IpoptOptions(tol=1e-10, max_iter=300), terminal_invariance=invariance)
    return SafeMPC(config, LinearModel(A, B), ConstantResidual(2, 1, std=STD), BACKUP)


def _moved_margins(controller: SafeMPC, steps: int) -> np.ndarray:
    """Exact margins of the plan's last set moved along the backup's closed loop,
    ``h - H A^j c_T - sum_i |H g_i|`` for j = 1..steps, shape (steps, n_rows)."""
    plan = controller.plan
    c, G = plan.centres[-1], plan.generators[-1]
    spread = np.abs(SAFE.H @ G).sum(axis=1)
    out, moved = [], c
    for _ in range(steps):
        moved = BACKUP.closed_loop @ moved
        out.append(SAFE.h - SAFE.H @ moved - spread)
    return np.array(out)


# ---- the rows -----------------------------------------------------------------------------
def test_row_matrices_are_h_times_powers_minus_identity() -> None:
    """Known answer: with A = diag(0.5, 0.25) and H = I the rows are diag(a^j - 1)."""
    invariance = sm.TerminalInvariance(np.diag([0.5, 0.25]), steps=3)
    rows = invariance.row_matrices(np.eye(2))
    assert rows.shape == (3, 2, 2)
    for j in range(1, 4):
        np.testing.assert_allclose(rows[j - 1], np.diag([0.5 ** j - 1, 0.25 ** j - 1]),
                                   rtol=0, atol=1e-15)


@pytest.mark.parametrize("tube", ["zonotope", "ellipsoid"])
def test_nlp_rows_are_the_terminal_margin_of_the_moved_set(tube: str) -> None:
    """At random inputs and states, row j of the block is the NLP's own terminal margin
    minus H (A^j - I) c_T, with c_T the numeric rollout's last centre; the block holds
    steps x n_rows rows with the margin as lower bound, and none without the option."""
    steps = 4
    invariance = sm.TerminalInvariance(BACKUP.closed_loop, steps=steps, margin=0.02)
    controller = _controller(3, invariance, tube=tube)
    problem = controller.problem
    assert problem.rows["terminal_invariance"].size == steps * SAFE.n_rows
    np.testing.assert_array_equal(problem.rows.split(problem.lbg)["terminal_invariance"],
                                  0.02)
    assert _controller(3, tube=tube).problem.rows["terminal_invariance"].size == 0
    g = ca.Function("g", [problem.nlp.x, problem.nlp.p], [problem.nlp.g])
    theta = controller.model.parameter_vector()
    rng = np.random.default_rng(1)
    for _ in range(10):
        k = rng.uniform(-2.0, 2.0, size=(3, 1))
        x0 = rng.uniform(-0.5, 0.5, size=2)
        rows = problem.rows.split(np.asarray(g(problem.join(k), problem.parameters(
            x0, theta, controller.gains, np.zeros(2)))).ravel())
        centres, _ = problem.rollout(x0, k, controller.gains, theta)
        expected = [rows["terminal"].ravel() - M @ centres[-1]
                    for M in invariance.row_matrices(SAFE.H)]
        np.testing.assert_allclose(rows["terminal_invariance"], np.concatenate(expected),
                                   rtol=0, atol=1e-10)


# ---- what they are for --------------------------------------------------------------------
def test_with_the_rows_the_shifted_plan_fits_one_step_later() -> None:
    """Recursive feasibility on an exact linear model: the next state is the plan's first
    centre, and the plan's inputs shifted by one step with the backup's input at its last
    centre appended give a tube whose last set is A c_T + Z_T (same generators, one gain
    for all steps). With the rows that candidate passes the exact re-check; without them
    the plan ends at the face moving outwards, and the same candidate leaves X_safe."""
    margins = {}
    for name, invariance in (("with", sm.TerminalInvariance(BACKUP.closed_loop, steps=30)),
                             ("without", None)):
        controller = _controller(3, invariance)
        controller.step(START)
        assert controller.info.source is InputSource.PLAN
        plan, problem = controller.plan, controller.problem
        x1 = plan.centres[0]
        tail = BACKUP.gain @ plan.centres[-1]
        k = np.vstack([plan.k[1:], tail])
        theta = controller.model.parameter_vector()
        centres, sets = problem.rollout(x1, k, controller.gains, theta)
        margins[name] = float(problem.margins(centres, sets, k, controller.gains)["min"])
        if invariance is not None:
            assert np.min(_moved_margins(controller, 30)) >= -1e-6
    assert margins["with"] >= -1e-6
    assert margins["without"] < -1e-3


def test_the_rows_restrict_plans_but_not_the_safety_check() -> None:
    """With a margin, every moved copy of the plan's last set keeps it (exact margins);
    ``min_margin`` is the tube's own smallest exact margin either way, also where the
    rows are tighter than every tube margin (margin 0: they are active), and the rows
    cost tracking performance (the plan ends further from the face)."""
    margin = 0.05
    with_rows = _controller(3, sm.TerminalInvariance(BACKUP.closed_loop, steps=30,
                                                     margin=margin))
    without = _controller(3)
    active = _controller(3, sm.TerminalInvariance(BACKUP.closed_loop, steps=30))
    for controller in (with_rows, without, active):
        controller.step(START)
        assert controller.info.source is InputSource.PLAN
        plan, problem = controller.plan, controller.problem
        theta = controller.model.parameter_vector()
        centres, sets = problem.rollout(plan.x0, plan.k, controller.gains, theta)
        exact = problem.margins(centres, sets, plan.k, controller.gains)
        assert plan.min_margin == pytest.approx(float(exact["min"]), abs=1e-12)
        assert "terminal_invariance" not in exact
    assert np.min(_moved_margins(with_rows, 30)) >= margin - 1e-6
    assert np.min(_moved_margins(without, 30)) < 0.0
    assert abs(np.min(_moved_margins(active, 30))) < 1e-6 < active.plan.min_margin - 1e-3
    assert with_rows.plan.centres[-1][0] < without.plan.centres[-1][0]


# ---- bad input ----------------------------------------------------------------------------
@pytest.mark.parametrize("kwargs, error, name", [
    (dict(closed_loop=np.ones((2, 3))), DimensionError, "closed_loop"),
    (dict(closed_loop=np.zeros((0, 0))), DimensionError, "closed_loop"),
    (dict(closed_loop=np.diag([0.5, 1.0])), ParameterError, "Schur"),   # not Schur stable
    (dict(closed_loop=np.diag([0.5, np.nan])), NonFiniteError, "closed_loop"),
    (dict(closed_loop=np.eye(2) * 0.5, steps=0), ParameterError, "steps"),
    (dict(closed_loop=np.eye(2) * 0.5, steps=2.5), ParameterError, "steps"),
    (dict(closed_loop=np.eye(2) * 0.5, steps=True), ParameterError, "steps"),
    (dict(closed_loop=np.eye(2) * 0.5, margin=-0.1), ParameterError, "margin"),
    (dict(closed_loop=np.eye(2) * 0.5, margin=np.inf), ParameterError, "margin"),
    (dict(closed_loop=np.eye(2) * 0.5, margin=np.nan), ParameterError, "margin"),
    (dict(closed_loop=np.eye(2) * 0.5, margin=True), ParameterError, "margin"),
    (dict(closed_loop=np.eye(2) * 0.5, margin="0.1"), ParameterError, "margin"),
    (dict(closed_loop=np.eye(2) * 0.5, margin=None), ParameterError, "margin"),
    (dict(closed_loop=np.eye(2) * 0.5, margin=np.array([0.1, 0.2])), ParameterError,
     "margin"),
])
def test_bad_terminal_invariance_raises(kwargs, error, name) -> None:
    with pytest.raises(error, match=name):
        sm.TerminalInvariance(**kwargs)


def test_the_rows_keep_their_own_copy_of_the_closed_loop() -> None:
    """The caller's array stays writable, and writing to it does not move the rows."""
    A = np.diag([0.5, 0.9])
    invariance = sm.TerminalInvariance(A, steps=2)
    assert A.flags.writeable and not invariance.closed_loop.flags.writeable
    A[0, 0] = 0.1
    np.testing.assert_array_equal(invariance.closed_loop, np.diag([0.5, 0.9]))


def test_the_config_checks_the_closed_loop_against_the_state() -> None:
    with pytest.raises(DimensionError, match="closed_loop"):
        _controller(3, sm.TerminalInvariance(0.5 * np.eye(3)))
    with pytest.raises(ParameterError, match="TerminalInvariance"):
        _controller(3, BACKUP.closed_loop)  # the matrix alone, not the object


def test_closed_loop_is_a_plus_b_k() -> None:
    np.testing.assert_allclose(BACKUP.closed_loop, A + B @ BACKUP.gain, rtol=0, atol=1e-15)
    assert not BACKUP.closed_loop.flags.writeable
