"""The safety filter: known answers on a linear system whose safe inputs form an interval,
pass-through of a safe proposal, the fallback chain, one build, and bad input.

The known-answer system: ``x+ = A x + B u`` with the residual ``g = 0`` and a std of 1e-9
(:class:`ConstantResidual`), horizon T = 1, a box safe set. The one tube set is then a
point up to 3e-9, so the inputs with a safe tube are the interval of ``k`` with
``H (A x + B k) <= h - margin_tolerance`` inside the input box, and the filter's answer to
a proposal is the proposal clipped to that interval.
"""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

import safempc as sm
from safempc.models.dynamics import LinearModel
from safempc.models.residual import LipschitzConstants
from safempc.controller import SafeMPC
from safempc.ellipsoid import EPS_MARGIN
from safempc.plan import InputSource
from safempc.safety_filter import FilterSource, SafetyFilter
from safempc.solvers import IpoptOptions, IpoptSolver, SolveResult
from _residuals import ConstantResidual

A = np.array([[1.0, 0.1], [0.0, 1.0]])
B = np.array([[0.005], [0.1]])
SAFE = sm.Polytope.from_box([-0.5, -0.5], [0.5, 0.5])
U_MAX = 2.0


class _Backup:
    """A fixed stabilising gain, saturated; with the LQR weights the default gain needs."""

    Q, R = np.diag([1.0, 2.0]), np.array([[0.5]])

    def __call__(self, x: np.ndarray) -> np.ndarray:
        return np.clip(np.array([-3.0, -4.0]) @ np.asarray(x), -U_MAX, U_MAX).reshape(1)


class _Counting:
    """A solver factory that counts solves and fails (as a result, with no usable iterate)
    once ``fail`` is set."""

    def __init__(self) -> None:
        self.calls, self.fail = 0, False

    def __call__(self, problem):
        real = IpoptSolver(problem, IpoptOptions(tol=1e-10, max_iter=200))
        outer = self

        class Solver:
            def solve(self, *args, **kwargs) -> SolveResult:
                outer.calls += 1
                result = real.solve(*args, **kwargs)
                if not outer.fail:
                    return result
                return SolveResult(False, "mocked failure", 3, 1e-3,
                                   np.full_like(result.x, np.nan), result.f, result.g,
                                   result.lam_x, result.lam_g)

        return Solver()


def _controller(horizon: int = 1, std: float = 1e-9, objective: str = "filter",
                factory: _Counting | None = None, **settings) -> SafeMPC:
    config = sm.SafeMPCConfig(
        horizon=horizon, safe_set=SAFE,
        state_constraints=sm.Polytope.from_box([-1.0, -1.0], [1.0, 1.0]),
        input_constraints=sm.Polytope.from_box([-U_MAX], [U_MAX]),
        lipschitz=LipschitzConstants.zeros(2), objective=objective,
        solver=IpoptOptions(tol=1e-10, max_iter=200), **settings)
    return SafeMPC(config, LinearModel(A, B), ConstantResidual(2, 1, std=std), _Backup(),
                   solver=factory)


#: What a state row of the NLP backs off by: the margin tolerance (1e-6) plus the
#: half-space spread sqrt(a^T Q a + EPS_MARGIN) of the point-like tube (Q = 2 (2e-9)^2 I
#: for unit rows; EPS_MARGIN on the safe side). The first input is exact: its rows back
#: off by the margin tolerance only.
BACK_OFF = 1e-6 + np.sqrt(EPS_MARGIN + 2 * (2 * 1e-9) ** 2)


def _safe_interval(x: np.ndarray) -> tuple[float, float]:
    """The inputs k with ``A x + B k`` in SAFE (backed off by BACK_OFF) and |k| <= U_MAX
    (backed off by the margin tolerance): an interval, since n_u = 1."""
    a = SAFE.H @ B[:, 0]
    b = SAFE.h - BACK_OFF - SAFE.H @ (A @ x)
    limit = U_MAX - 1e-6
    upper = min([limit] + [bi / ai for ai, bi in zip(a, b) if ai > 0])
    lower = max([-limit] + [bi / ai for ai, bi in zip(a, b) if ai < 0])
    return lower, upper


STATES = [np.array([0.0, 0.0]), np.array([0.3, -0.2]), np.array([-0.45, 0.4]),
          np.array([0.2, 0.45])]


@pytest.mark.parametrize("x", STATES, ids=range(len(STATES)))
def test_the_answer_is_the_proposal_clipped_to_the_safe_interval(x: np.ndarray) -> None:
    """Known answer: inside the interval the proposal passes bit for bit; outside it is
    moved to the nearer end (to 1e-6: the solver's tolerance)."""
    safe = SafetyFilter(_controller())
    lower, upper = _safe_interval(x)
    assert lower < upper
    inside = np.linspace(lower, upper, 7)[1:-1]
    outside = [lower - 0.3, upper + 0.3, lower - 5.0, upper + 5.0]
    for proposal in [*inside, *outside]:
        u, info = safe.filter(x, [proposal])
        expected = float(np.clip(proposal, lower, upper))
        is_inside = lower < proposal < upper
        if is_inside:
            assert u[0] == proposal, (proposal, u)
        else:
            assert abs(u[0] - expected) <= 1e-6, (proposal, u, expected)
        assert info.source is (FilterSource.PASSED if is_inside else FilterSource.PROJECTED)
        assert info.step.source is InputSource.PLAN and info.step.min_margin >= 0
        np.testing.assert_array_equal(info.proposal, [proposal])
        np.testing.assert_array_equal(info.applied, u)
        assert info.change == pytest.approx(abs(u[0] - proposal), abs=1e-15)


def test_the_weight_enters_the_objective_and_the_record() -> None:
    """With W = 3 the NLP's optimal value is 3 (u - u_rl)^2, and the record's weighted
    change sqrt(3) |u - u_rl|; the projection itself (n_u = 1) does not depend on W."""
    x = np.array([0.3, -0.2])
    lower, upper = _safe_interval(x)
    for weight in (1.0, 3.0):
        safe = SafetyFilter(_controller(), weight=[[weight]])
        u, info = safe.filter(x, [upper + 0.5])
        assert u[0] == pytest.approx(upper, abs=1e-6)
        assert info.step.objective == pytest.approx(weight * info.change ** 2, rel=1e-6)
        assert info.weighted_change == pytest.approx(np.sqrt(weight) * info.change,
                                                     rel=1e-12)


def test_a_feasible_plans_first_input_passes_unchanged() -> None:
    """A T = 3 tube with a real width (std 1e-3): the first input of a plan that another
    objective found is safe by construction, so the filter must return it unchanged
    (the brief's bound is 1e-5; the re-check makes it exact), and so must it a small
    input at the safe set's centre."""
    planner = _controller(horizon=3, std=1e-3, objective="exploration")
    safe = SafetyFilter(_controller(horizon=3, std=1e-3))
    for x in (np.array([0.1, -0.1]), np.array([-0.3, 0.2]), np.array([0.25, 0.3])):
        planner.reset()
        k0 = planner.step(x)
        assert planner.info.source is InputSource.PLAN
        safe.reset()
        u, info = safe.filter(x, k0)
        assert np.array_equal(u, k0) and info.source is FilterSource.PASSED, info
        assert info.change == 0.0 and not info.modified
    u, info = safe.filter(np.zeros(2), [0.05])
    assert u[0] == 0.05 and info.source is FilterSource.PASSED


def test_a_projection_is_a_fixed_point_and_never_overshoots() -> None:
    """Property: a projected input is safe, so filtering it again passes it; and a
    proposal just beyond it is moved back onto it."""
    rng = np.random.default_rng(3)
    safe = SafetyFilter(_controller(horizon=2, std=1e-3))
    projected = 0
    for _ in range(8):
        x = SAFE.scaled(1.6).sample(1, rng)[0]   # in X = [-1, 1]^2, partly outside SAFE
        u, info = safe.filter(x, [np.sign(x[1]) * U_MAX])   # towards the nearer face
        if info.source is not FilterSource.PROJECTED:
            continue
        projected += 1
        again, second = safe.filter(x, u)
        assert second.source is FilterSource.PASSED and again[0] == u[0]
        beyond = u + 1e-2 * np.sign(info.proposal - u)
        back, third = safe.filter(x, beyond)
        assert third.source is FilterSource.PROJECTED
        assert abs(back[0] - u[0]) <= 1e-5
    assert projected >= 2


def test_fallback_applies_the_previous_plan_then_the_backup() -> None:
    """Algorithm 3 inside the filter: when no plan is found the proposal is ignored; the
    last plan's next laws apply while they last, then the backup."""
    factory = _Counting()
    safe = SafetyFilter(_controller(horizon=3, std=1e-3, factory=factory))
    x = np.array([0.2, -0.1])
    u, info = safe.filter(x, [0.1])
    plan = safe.controller.plan
    assert info.source is FilterSource.PASSED and plan is not None
    factory.fail = True
    x1 = A @ x + B @ u + np.array([0.001, -0.002])
    u1, info1 = safe.filter(x1, [1.5])
    assert info1.source is FilterSource.PREVIOUS_PLAN
    np.testing.assert_allclose(u1, np.clip(plan.input(1, x1), -U_MAX, U_MAX), atol=1e-12)
    x2 = A @ x1 + B @ u1
    u2, info2 = safe.filter(x2, [1.5])
    assert info2.source is FilterSource.PREVIOUS_PLAN
    np.testing.assert_allclose(u2, np.clip(plan.input(2, x2), -U_MAX, U_MAX), atol=1e-12)
    x3 = A @ x2 + B @ u2
    u3, info3 = safe.filter(x3, [1.5])
    assert info3.source is FilterSource.BACKUP and info3.modified
    np.testing.assert_allclose(u3, _Backup()(x3), atol=1e-15)
    assert info3.change == pytest.approx(abs(u3[0] - 1.5))


def test_proposals_change_numbers_only(monkeypatch: pytest.MonkeyPatch) -> None:
    """The proposal and its weight are parameters: no NLP is built after construction."""
    safe = SafetyFilter(_controller(horizon=2), weight=[[2.0]])
    problem = safe.controller.problem
    assert problem.parameter_layout["proposal"].size == 1
    assert problem.parameter_layout["proposal_weight"].size == 1
    calls = []
    monkeypatch.setattr(ca, "nlpsol", lambda *a, **k: calls.append(a))
    for proposal in (0.1, -3.0, 0.7):
        safe.filter(np.array([0.1, 0.1]), [proposal])
    assert calls == [] and safe.controller.n_builds == 1


BAD_PROPOSALS = [([0.1, 0.2], sm.DimensionError), ([[0.1]], sm.DimensionError),
                 (np.zeros((0,)), sm.DimensionError), ("0.1", sm.DimensionError),
                 (None, sm.DimensionError), ([np.nan], sm.NonFiniteError),
                 ([np.inf], sm.NonFiniteError), (object(), sm.DimensionError)]


@pytest.mark.parametrize("proposal, error", BAD_PROPOSALS, ids=range(len(BAD_PROPOSALS)))
def test_bad_proposals_are_typed_errors_before_any_solve(proposal, error) -> None:
    factory = _Counting()
    safe = SafetyFilter(_controller(factory=factory))
    with pytest.raises(error, match="u_rl"):
        safe.filter(np.zeros(2), proposal)
    assert factory.calls == 0 and safe.info is None


def test_a_scalar_proposal_is_accepted_for_one_input() -> None:
    safe = SafetyFilter(_controller())
    u, info = safe(np.zeros(2), 0.05)
    assert u.shape == (1,) and info.source is FilterSource.PASSED


def test_bad_filters_are_refused() -> None:
    with pytest.raises(sm.ParameterError, match="objective='filter'"):
        SafetyFilter(_controller(objective="exploration"))
    with pytest.raises(sm.ParameterError, match="TubeMPC"):
        SafetyFilter(object())
    with pytest.raises(sm.ParameterError, match="positive definite"):
        SafetyFilter(_controller(), weight=[[-1.0]])
    with pytest.raises(sm.DimensionError, match="weight"):
        SafetyFilter(_controller(), weight=np.eye(2))
    with pytest.raises(sm.ParameterError, match="pass_tolerance"):
        SafetyFilter(_controller(), pass_tolerance=0.0)
    with pytest.raises(sm.ParameterError, match="objective"):
        sm.SafeMPCConfig(horizon=1, safe_set=SAFE, lipschitz=LipschitzConstants.zeros(2),
                         input_constraints=sm.Polytope.from_box([-1.0], [1.0]),
                         objective="filtre")


def test_set_proposal_checks_its_arguments() -> None:
    controller = _controller()
    with pytest.raises(sm.DimensionError, match="proposal"):
        controller.set_proposal([0.1, 0.2])
    with pytest.raises(sm.NonFiniteError, match="proposal"):
        controller.set_proposal([np.nan])
    with pytest.raises(sm.ParameterError, match="positive definite"):
        controller.set_proposal([0.1], weight=[[0.0]])
