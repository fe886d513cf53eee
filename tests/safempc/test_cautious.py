"""The cautious-MPC baseline: its covariance propagation, its configuration (no safe set,
no Lipschitz constants, a noise covariance of its own) and its controller."""

from __future__ import annotations

import gc
import weakref

import numpy as np
import pytest

import safempc as sm
from _residuals import ConstantResidual
from safempc.models.dynamics import LinearModel
from safempc.models.residual import LipschitzConstants
from safempc.plan import InputSource

A = np.array([[1.0, 0.1], [0.0, 1.0]])
B = np.array([[0.005], [0.1]])


@pytest.mark.parametrize("noise", [None, np.array([[4e-4, 1e-4], [1e-4, 9e-4]])])
def test_covariance_propagation_matches_the_linear_closed_form(noise) -> None:
    """Zero mean, constant std s, noise covariance W: S_{t+1} = G S_t G^T + s^2 I + W with
    G = A + B K, and the shapes are beta^2 S_t; the means follow the prior."""
    std, beta, T = 0.05, 2.0, 4
    predictor = sm.CautiousPredictor(LinearModel(A, B), ConstantResidual(2, 1, std=std), beta,
                                     noise_covariance=noise)
    K = np.array([[-1.0, -0.5]])
    k = np.array([[0.3, -0.2, 0.1, 0.0]])
    x0 = np.array([0.2, -0.1])
    centres, shapes = predictor.rollout_function(T)(x0, k, np.hstack([K] * T), [std])
    centres, shapes = np.asarray(centres), np.asarray(shapes)
    mean, S = x0, np.zeros((2, 2))
    G = A + B @ K
    W = np.zeros((2, 2)) if noise is None else noise
    for t in range(T):
        S = G @ S @ G.T + std ** 2 * np.eye(2) + W
        mean = A @ mean + B @ k[:, t]
        np.testing.assert_allclose(centres[:, t], mean, atol=1e-12)
        np.testing.assert_allclose(shapes[:, 2 * t:2 * t + 2], beta ** 2 * S, atol=1e-12)


def _backup(gain: np.ndarray, limit: float = 5.0):
    class Backup:
        Q, R = np.eye(2), np.eye(1)

        def __call__(self, x):
            return np.clip(np.asarray(x) @ gain.T, -limit, limit)

    return Backup()


def test_the_configured_noise_covariance_enters_the_plan() -> None:
    """CautiousMPC's plan from x0 with zero gains: beta^2 S_t with S_{t+1} = A S_t A^T +
    s^2 I + W, W the configuration's ``noise_covariance`` (its own field, a covariance)."""
    std, beta, T = 0.01, 2.0, 3
    W = np.array([[1e-3, 2e-4], [2e-4, 5e-4]])
    config = sm.CautiousMPCConfig(
        horizon=T, input_constraints=sm.Polytope.from_box([-5], [5]), beta=beta,
        objective="tracking", tracking=sm.TrackingCost(np.eye(2), np.eye(1)),
        feedback_gains=np.zeros((1, 2)), noise_covariance=W)
    controller = sm.CautiousMPC(config, LinearModel(A, B), ConstantResidual(2, 1, std),
                                _backup(np.zeros((1, 2))))
    controller.step(np.array([0.1, 0.0]))
    assert controller.plan is not None
    S = np.zeros((2, 2))
    for t in range(T):
        S = A @ S @ A.T + std ** 2 * np.eye(2) + W
        np.testing.assert_allclose(controller.plan.shapes[t], beta ** 2 * S, rtol=1e-12)


def test_needs_no_safe_set_and_no_lipschitz_constants() -> None:
    """The cautious configuration has neither field; it takes its state dimension from
    the state constraints, the tracking cost or ``state_dim``; each controller refuses the
    other's configuration."""
    inputs = sm.Polytope.from_box([-5], [5])
    with pytest.raises(TypeError, match="safe_set"):
        sm.CautiousMPCConfig(horizon=2, input_constraints=inputs,  # type: ignore[call-arg]
                             safe_set=sm.Polytope.from_box([-1, -1], [1, 1]))
    with pytest.raises(TypeError, match="lipschitz"):
        sm.CautiousMPCConfig(horizon=2, input_constraints=inputs, state_dim=2,
                             lipschitz=LipschitzConstants.zeros(2))  # type: ignore[call-arg]
    with pytest.raises(sm.ParameterError, match="state_dim"):
        sm.CautiousMPCConfig(horizon=2, input_constraints=inputs)
    with pytest.raises(sm.DimensionError, match="state dimension"):
        sm.CautiousMPCConfig(horizon=2, input_constraints=inputs, state_dim=3,
                             tracking=sm.TrackingCost(np.eye(2), np.eye(1)))
    with pytest.raises(sm.ParameterError, match="noise_covariance"):
        sm.CautiousMPCConfig(horizon=2, input_constraints=inputs, state_dim=2,
                             noise_covariance=-np.eye(2))
    config = sm.CautiousMPCConfig(horizon=2, input_constraints=inputs, state_dim=2)
    assert config.n_x == 2 and config.terminal_set is None
    backup = _backup(np.array([[-3.0, -2.5]]))
    controller = sm.CautiousMPC(config, LinearModel(A, B), ConstantResidual(2, 1, 1e-3),
                                backup)
    controller.step(np.array([0.1, 0.0]))
    assert controller.info.feasible and controller.problem.tube.terminal is None
    assert not isinstance(controller, sm.SafeMPC)
    with pytest.raises(sm.ParameterError, match="SafeMPCConfig"):
        sm.SafeMPC(config, LinearModel(A, B), ConstantResidual(2, 1), backup)  # type: ignore
    safe_config = sm.SafeMPCConfig(horizon=2, input_constraints=inputs,
                                   safe_set=sm.Polytope.from_box([-1, -1], [1, 1]),
                                   lipschitz=LipschitzConstants.zeros(2))
    with pytest.raises(sm.ParameterError, match="CautiousMPCConfig"):
        sm.CautiousMPC(safe_config, LinearModel(A, B), ConstantResidual(2, 1),  # type: ignore
                       backup)


def test_rollout_functions_are_cached_per_predictor_and_released_with_it() -> None:
    """One function per horizon and predictor; the cache dies with the predictor (a
    cache on the class would keep every predictor and its model alive)."""
    predictor = sm.CautiousPredictor(LinearModel(A, B), ConstantResidual(2, 1), 2.0)
    assert predictor.rollout_function(3) is predictor.rollout_function(3)
    assert predictor.rollout_function(2) is not predictor.rollout_function(3)
    other = sm.CautiousPredictor(LinearModel(A, B), ConstantResidual(2, 1), 2.0)
    assert other.rollout_function(3) is not predictor.rollout_function(3)
    ref = weakref.ref(predictor)
    del predictor
    gc.collect()
    assert ref() is None


def test_cautious_controller_tracks_without_terminal_set() -> None:
    """A target outside the 'safe set' is reachable by the cautious baseline (no terminal
    constraint), while SafeMPC must end its tube in the safe set."""
    safe = sm.Polytope.from_box([-0.5, -0.5], [0.5, 0.5])
    backup = _backup(np.array([[-3.0, -2.5]]))
    shared = dict(horizon=3, input_constraints=sm.Polytope.from_box([-5], [5]),
                  objective="tracking",
                  tracking=sm.TrackingCost(np.diag([10.0, 1.0]), np.eye(1) * 0.01,
                                           target=[2.0, 0.0]))
    cautious = sm.CautiousMPC(sm.CautiousMPCConfig(**shared), LinearModel(A, B),
                              ConstantResidual(2, 1, 1e-4), backup)
    safe_mpc = sm.SafeMPC(sm.SafeMPCConfig(safe_set=safe, lipschitz=LipschitzConstants.zeros(2),
                                           **shared),
                          LinearModel(A, B), ConstantResidual(2, 1, 1e-4), backup)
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
    config = sm.CautiousMPCConfig(
        horizon=4, state_constraints=state, input_constraints=sm.Polytope.from_box([-5], [5]),
        beta=beta, objective="tracking",
        tracking=sm.TrackingCost(np.diag([0.0, 10.0]), np.eye(1) * 1e-3, target=[0.0, 1.0]),
        feedback_gains=np.zeros((1, 2)))
    controller = sm.CautiousMPC(config, LinearModel(A, B), ConstantResidual(2, 1, std),
                                _backup(np.zeros((1, 2))))
    controller.step(np.zeros(2))
    plan = controller.plan
    assert plan is not None
    for t in range(plan.horizon):
        spread = np.sqrt(plan.shapes[t][1, 1])  # beta * sqrt(S_t[1, 1])
        assert plan.centres[t][1] + spread <= 0.3 + 1e-7
    # the constraint is active: the tracking target 1.0 is beyond it
    assert plan.centres[-1][1] + np.sqrt(plan.shapes[-1][1, 1]) == pytest.approx(0.3, abs=1e-4)
