"""The cautious-MPC baseline: its covariance propagation and its controller."""

from __future__ import annotations

import numpy as np
import pytest

import safempc as sm
from _residuals import ConstantResidual
from safempc.models.dynamics import LinearModel
from safempc.models.residual import LipschitzConstants
from safempc.plan import InputSource

A = np.array([[1.0, 0.1], [0.0, 1.0]])
B = np.array([[0.005], [0.1]])


def test_covariance_propagation_matches_the_linear_closed_form() -> None:
    """Zero mean, constant std s: S_{t+1} = G S_t G^T + s^2 I with G = A + B K, and the
    shapes are beta^2 S_t; the means follow the prior."""
    std, beta, T = 0.05, 2.0, 4
    predictor = sm.CautiousPredictor(LinearModel(A, B), ConstantResidual(2, 1, std=std), beta)
    K = np.array([[-1.0, -0.5]])
    k = np.array([[0.3, -0.2, 0.1, 0.0]])
    x0 = np.array([0.2, -0.1])
    centres, shapes = predictor.rollout_function(T)(x0, k, np.hstack([K] * T), [std])
    centres, shapes = np.asarray(centres), np.asarray(shapes)
    mean, S = x0, np.zeros((2, 2))
    G = A + B @ K
    for t in range(T):
        S = G @ S @ G.T + std ** 2 * np.eye(2)
        mean = A @ mean + B @ k[:, t]
        np.testing.assert_allclose(centres[:, t], mean, atol=1e-12)
        np.testing.assert_allclose(shapes[:, 2 * t:2 * t + 2], beta ** 2 * S, atol=1e-12)


def test_cautious_controller_tracks_without_terminal_set() -> None:
    """A target outside the 'safe set' is reachable by the cautious baseline (no terminal
    constraint), while SafeMPC must end its tube in the safe set."""
    safe = sm.Polytope.from_box([-0.5, -0.5], [0.5, 0.5])
    backup_gain = np.array([[-3.0, -2.5]])

    class Backup:
        Q, R = np.eye(2), np.eye(1)

        def __call__(self, x):
            return np.clip(np.asarray(x) @ backup_gain.T, -5, 5)

    config = sm.SafeMPCConfig(
        horizon=3, safe_set=safe, input_constraints=sm.Polytope.from_box([-5], [5]),
        lipschitz=LipschitzConstants.zeros(2), objective="tracking",
        tracking=sm.TrackingCost(np.diag([10.0, 1.0]), np.eye(1) * 0.01, target=[2.0, 0.0]))
    cautious = sm.CautiousMPC(config, LinearModel(A, B), ConstantResidual(2, 1, 1e-4),
                              Backup())
    safe_mpc = sm.SafeMPC(config, LinearModel(A, B), ConstantResidual(2, 1, 1e-4), Backup())
    x = np.array([0.45, 0.4])
    u_cautious = cautious.step(x)
    assert cautious.info.source is InputSource.PLAN
    assert cautious.problem.tube.terminal is None
    final_cautious = cautious.plan.centres[-1]
    u_safe = safe_mpc.step(x)
    if safe_mpc.info.feasible:
        final_safe = safe_mpc.plan.centres[-1]
        assert np.all(safe.H @ final_safe <= safe.h + 1e-9)
    assert not safe.contains(final_cautious)  # it heads for the target, outside the set
    assert u_cautious[0] > u_safe[0]


def test_state_constraints_are_tightened_with_beta_sigma() -> None:
    """With a state constraint x_1 <= c, the cautious plan keeps m_t + beta * sqrt(S_t)
    below c (Hewing-style tightening)."""
    std, beta = 0.02, 2.0
    state = sm.Polytope(np.array([[0.0, 1.0]]), np.array([0.3]), bounded=False)
    config = sm.SafeMPCConfig(
        horizon=4, safe_set=sm.Polytope.from_box([-10, -10], [10, 10]),
        state_constraints=state, input_constraints=sm.Polytope.from_box([-5], [5]),
        lipschitz=LipschitzConstants.zeros(2), beta=beta, objective="tracking",
        tracking=sm.TrackingCost(np.diag([0.0, 10.0]), np.eye(1) * 1e-3, target=[0.0, 1.0]),
        feedback_gains=np.zeros((1, 2)))

    class Backup:
        Q, R = np.eye(2), np.eye(1)

        def __call__(self, x):
            return np.zeros(1)

    controller = sm.CautiousMPC(config, LinearModel(A, B), ConstantResidual(2, 1, std),
                                Backup())
    controller.step(np.zeros(2))
    plan = controller.plan
    assert plan is not None
    for t in range(plan.horizon):
        spread = np.sqrt(plan.shapes[t][1, 1])  # beta * sqrt(S_t[1, 1])
        assert plan.centres[t][1] + spread <= 0.3 + 1e-7
    # the constraint is active: the tracking target 1.0 is beyond it
    assert plan.centres[-1][1] + np.sqrt(plan.shapes[-1][1, 1]) == pytest.approx(0.3, abs=1e-4)
