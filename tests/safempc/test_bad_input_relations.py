"""Bad input between objects and in settings, found by an audit of the public API: each
was accepted and gave a wrong or confusing result later; now it is a typed error that
names the argument, at construction."""

from __future__ import annotations

import numpy as np
import pytest

import safempc as sm
from safempc.envs import PlantEnv


@pytest.fixture(scope="module")
def pendulum_gp() -> sm.GPResidualModel:
    """A pendulum residual GP with fixed hyperparameters on 10 random transitions."""
    plant, rng = sm.InvertedPendulum(), np.random.default_rng(0)
    hyper = sm.GPHyperparameters(lengthscales=np.ones((2, 3)), signal_variance=[1.0, 1.0],
                                 noise_variance=[1e-4, 1e-4])
    data = sm.random_transitions(plant, [0.3, 1.0, 1.0], 10, rng)
    return sm.GPResidualModel(hyperparameters=hyper, max_points=20).fit(*data)


def _unsaturated_backup(plant: sm.Plant) -> sm.LQRBackup:
    A, B = plant.linearize()
    Q, R = plant.default_lqr_weights
    return sm.LQRBackup(A, B, Q, R, [-np.inf] * plant.n_u, [np.inf] * plant.n_u)


def test_a_backup_beyond_the_plants_inputs_cannot_verify_a_safe_set() -> None:
    """A heavy pendulum (m g l = 2.45 > |u| <= 1) whose plant backup cannot hold the set;
    the unsaturated backup would, with inputs up to 6, which the plant applies as given:
    that verification was reported as passed."""
    plant = sm.InvertedPendulum(parameters=sm.PendulumParameters(mass=0.5))
    box = sm.Polytope.from_box([-1.0, -2.0], [1.0, 2.0])
    report = sm.verify_safe_set(plant, sm.LQRBackup.for_plant(plant), box, n_samples=50,
                                horizon=100)
    assert not report.passed       # the honest backup fails: the set is too large
    wide = _unsaturated_backup(plant)
    with pytest.raises(sm.ParameterError, match="backup saturates at .* outside the plant"):
        sm.verify_safe_set(plant, wide, box, n_samples=50, horizon=100)
    # the same law as a plain callable, which states no bounds: its inputs are checked
    with pytest.raises(sm.ParameterError, match=r"backup\(\[.*\]\) = .* outside the plant"):
        sm.verify_safe_set(plant, lambda x: x @ wide.gain.T, box, n_samples=50, horizon=100)
    with pytest.raises(sm.ParameterError, match=r"backup\(\[.*\]\) = .* outside the plant"):
        sm.noise_exit_shares(plant, lambda x: x @ wide.gain.T, plant_box(), steps=20, runs=2,
                             safe_set=box, n_samples=10)
    within = sm.LQRBackup.for_plant(plant)
    report = sm.verify_safe_set(plant, lambda x: within(x), box, n_samples=50, horizon=100)
    assert not report.passed     # a callable inside the bounds is checked as before


def plant_box() -> sm.Polytope:
    """State constraints of the pendulum tests: |theta| <= 3, |omega| <= 10."""
    return sm.Polytope.from_box([-3.0, -10.0], [3.0, 10.0])


def test_the_controller_refuses_a_backup_that_does_not_fit_the_config(pendulum_gp) -> None:
    plant = sm.InvertedPendulum()
    lipschitz = sm.LipschitzConstants.zeros(2)
    narrow = sm.SafeMPCConfig.for_plant(plant, 2, lipschitz,
                                        input_constraints=sm.Polytope.from_box([-0.1], [0.1]))
    backup = sm.LQRBackup.for_plant(plant)   # saturates at +-1, outside U = [-0.1, 0.1]
    with pytest.raises(sm.ParameterError, match="outside the config's input_constraints"):
        sm.SafeMPC(narrow, plant.prior(), pendulum_gp, backup)
    config = sm.SafeMPCConfig.for_plant(plant, 2, lipschitz)
    with pytest.raises(sm.DimensionError, match=r"backup has \(n_x, n_u\) = \(4, 1\)"):
        sm.SafeMPC(config, plant.prior(), pendulum_gp, sm.LQRBackup.for_plant(sm.CartPole()))
    with pytest.raises(sm.ParameterError, match="backup must be callable"):
        sm.SafeMPC(config, plant.prior(), pendulum_gp, "lqr")
    # a box inside U passes, also an infinite bound along which U is unbounded (u <= 1)
    from safempc.backup import check_backup

    check_backup(backup, 2, 1, input_constraints=sm.Polytope.from_box([-2.0], [1.0]))
    A, B = plant.linearize()
    free_below = sm.LQRBackup(A, B, np.eye(2), np.eye(1), [-np.inf], [1.0])
    half_line = sm.Polytope(np.array([[1.0]]), np.array([1.0]), bounded=False)
    check_backup(free_below, 2, 1, input_constraints=half_line)
    with pytest.raises(sm.ParameterError, match="outside"):
        check_backup(free_below, 2, 1, input_lower=[-5.0], input_upper=[5.0])
    # bounds that are not bounds, and bounds on the edge up to round-off
    odd = type("Odd", (), {"__call__": lambda self, x: x[..., :1], "input_lower": [np.nan],
                           "input_upper": [1.0]})()
    with pytest.raises(sm.ParameterError, match="must be numbers with input_lower <="):
        check_backup(odd, 2, 1, input_lower=[-1.0], input_upper=[1.0])
    edge = sm.LQRBackup(A, B, np.eye(2), np.eye(1), [-0.3], [0.1 + 0.2])
    check_backup(edge, 2, 1, input_constraints=sm.Polytope.from_box([-0.3], [0.3]))


@pytest.mark.parametrize("weights", [
    dict(state_weight=-np.eye(2), input_weight=np.eye(1)),
    dict(state_weight=np.eye(2), input_weight=-np.eye(1)),
    dict(state_weight=np.eye(2), input_weight=np.eye(1), terminal_weight=np.diag([1.0, -1.0])),
])
def test_a_tracking_weight_with_a_negative_direction_is_refused(weights) -> None:
    with pytest.raises(sm.ParameterError, match="must be positive semi-definite"):
        sm.TrackingCost(**weights)


def test_weights_are_stored_symmetrised() -> None:
    skew = np.array([[1.0, 1e-12], [0.0, 1.0]])      # round-off, as from a computation
    cost = sm.TrackingCost(skew, np.eye(1))
    np.testing.assert_array_equal(cost.state_weight, cost.state_weight.T)
    np.testing.assert_array_equal(cost.terminal_weight, cost.state_weight)
    weight = sm.PerformanceTrajectory(2, deviation_weight=skew).deviation_weight
    np.testing.assert_array_equal(weight, weight.T)


def test_a_negative_deviation_weight_is_refused() -> None:
    with pytest.raises(sm.ParameterError, match="deviation_weight must be positive semi"):
        sm.PerformanceTrajectory(3, deviation_weight=-np.eye(2))
    with pytest.raises(sm.DimensionError, match="deviation_weight must be a square"):
        sm.PerformanceTrajectory(3, deviation_weight=np.ones((1, 5)))


@pytest.mark.parametrize("factor", [0.1, 0.0, -1.0, np.inf, np.nan])
def test_lipschitz_constants_are_never_scaled_down(factor) -> None:
    constants = sm.LipschitzConstants(std=[0.8, 1.2], mean_gradient=[2.0, 3.0])
    error = sm.ParameterError if np.isfinite(factor) else sm.NonFiniteError
    with pytest.raises(error, match="factor must be"):
        constants.scaled(factor)
    np.testing.assert_array_equal(constants.scaled(2).std, [1.6, 2.4])


def test_a_policy_output_of_the_wrong_shape_is_refused_not_reshaped() -> None:
    plant = sm.Plant.from_ode(lambda x, u: [x[1] + u[0], -x[0] + u[1]], 2, 2, 0.1,
                              input_lower=[-10, -10], input_upper=[10, 10])
    K = np.array([[1.0, 0.0], [0.0, 0.0]])
    X = np.array([[1.0, 2.0], [3.0, 4.0], [5.0, 6.0]])
    rng = np.random.default_rng(0)
    with pytest.raises(sm.DimensionError, match=r"must return shape \(3, 2\), got \(2, 3\)"):
        sm.policy_transitions(plant, lambda X: K @ X.T, X, rng)
    Z, _ = sm.policy_transitions(plant, lambda X: X @ K.T, X, rng)
    np.testing.assert_array_equal(Z[:, 2:], [[1.0, 0.0], [3.0, 0.0], [5.0, 0.0]])
    # one input: a flat (N,) output is the natural one and is taken
    pendulum = sm.InvertedPendulum()
    Z, _ = sm.policy_transitions(pendulum, lambda X: 0.1 * X[:, 0], X, rng)
    np.testing.assert_array_equal(Z[:, 2], 0.1 * X[:, 0])


@pytest.mark.parametrize("flag", ["strict", "accept_feasible_iterates"])
def test_a_flag_must_be_a_bool(flag) -> None:
    with pytest.raises(sm.ParameterError, match=f"{flag} must be True or False, got 'no'"):
        sm.SafeMPCConfig.for_plant(sm.InvertedPendulum(), 2, sm.LipschitzConstants.zeros(2),
                                   **{flag: "no"})


def test_flags_of_the_environment_and_the_polytope_must_be_bools() -> None:
    with pytest.raises(sm.ParameterError, match="noise must be True or False"):
        PlantEnv(sm.InvertedPendulum(), noise="False")
    with pytest.raises(sm.ParameterError, match="bounded must be True or False"):
        sm.Polytope(np.array([[1.0, 0.0]]), np.array([1.0]), bounded=None)


def test_beta_is_stored_as_the_number_it_was_checked_as() -> None:
    config = sm.SafeMPCConfig.for_plant(sm.InvertedPendulum(), 2,
                                        sm.LipschitzConstants.zeros(2), beta=np.float32(2))
    assert type(config.beta) is float and config.beta == 2.0


def test_noise_draws_of_the_wrong_width_are_refused() -> None:
    bound = sm.gaussian_noise_bound([0.1, 0.1], 0.9, 10)
    for draws in ([0.0], [[3.0], [0.0]], 0.0):
        with pytest.raises(sm.DimensionError, match=r"draws must have shape \(\.\.\., 2\)"):
            bound.in_box(draws)
        with pytest.raises(sm.DimensionError, match=r"draws must have shape \(\.\.\., 2\)"):
            bound.contains(draws)
    assert bound.in_box([[0.0, 0.0], [3.0, 0.0]]).tolist() == [True, False]


def test_counts_are_not_truncated(pendulum_gp) -> None:
    U = sm.Polytope.from_box([-1.0], [1.0])
    for value in (2.7, True, "two"):
        with pytest.raises(sm.ParameterError, match="state_dim must be an integer >= 1"):
            sm.CautiousMPCConfig(horizon=2, input_constraints=U, state_dim=value)
    plant = sm.InvertedPendulum()
    with pytest.raises(sm.ParameterError, match="n must be an integer >= 1"):
        sm.random_transitions(plant, [0.3, 1.0, 1.0], 2.9, np.random.default_rng(0))
    controller = sm.SafeMPC(sm.SafeMPCConfig.for_plant(plant, 1, sm.LipschitzConstants.zeros(2)),
                            plant.prior(), pendulum_gp, sm.LQRBackup.for_plant(plant))
    with pytest.raises(sm.ParameterError, match="n_steps must be an integer >= 1"):
        sm.simulate(plant, controller, [0.0, 0.0], 2.9, learn=False)


def test_an_environment_whose_safe_set_leaves_its_constraints_is_refused() -> None:
    with pytest.raises(sm.ParameterError, match="safe_set must lie in state_constraints"):
        PlantEnv(sm.InvertedPendulum(),
                 state_constraints=sm.Polytope.from_box([-0.5, -2.0], [0.5, 2.0]),
                 safe_set=sm.Polytope.from_box([1.0, -0.1], [1.2, 0.1]))


@pytest.mark.parametrize("settings, error, message", [
    (dict(objective="tracking", tracking=sm.TrackingCost(np.eye(3), np.eye(1))),
     sm.DimensionError, r"tracking.state_weight has shape \(3, 3\), needs \(2, 2\)"),
    (dict(objective="tracking", tracking=sm.TrackingCost(np.eye(2), np.eye(2))),
     sm.DimensionError, r"tracking.input_weight has shape \(2, 2\), needs \(1, 1\)"),
    (dict(objective="exploration_performance",
          performance=sm.PerformanceTrajectory(2, deviation_weight=np.eye(3))),
     sm.DimensionError, r"performance.deviation_weight has shape \(3, 3\)"),
    (dict(objective="tracking", tracking={"Q": 1}), sm.ParameterError,
     "tracking must be a TrackingCost or None, got dict"),
    (dict(performance=3), sm.ParameterError, "performance must be a PerformanceTrajectory"),
])
def test_objective_settings_must_fit_the_system(settings, error, message) -> None:
    with pytest.raises(error, match=message):
        sm.SafeMPCConfig.for_plant(sm.InvertedPendulum(), 2, sm.LipschitzConstants.zeros(2),
                                   **settings)


def test_a_user_plant_names_its_bad_lqr_weights_and_safe_set() -> None:
    common = dict(n_x=2, n_u=1, dt=0.1, input_lower=[-1], input_upper=[1])

    def field(x, u):
        return [x[1], u[0]]

    with pytest.raises(sm.ParameterError, match=r"lqr_weights\[1\] \(R\) must be positive "
                                                "definite"):
        sm.Plant.from_ode(field, **common, lqr_weights=(np.eye(2), np.zeros((1, 1))))
    with pytest.raises(sm.ParameterError, match=r"lqr_weights\[0\] \(Q\) must be positive "
                                                "semi-definite"):
        sm.Plant.from_ode(field, **common, lqr_weights=(-np.eye(2), np.eye(1)))
    # the plant keeps its (H, h) as given (safempc.models does not import the core); the
    # core's Polytope of it names the plant's field where a configuration is built
    square = np.vstack([np.eye(2), -np.eye(2)])

    def config_of(**sets):
        return sm.SafeMPCConfig.for_plant(sm.Plant.from_ode(field, **common, **sets), 2,
                                          sm.LipschitzConstants.zeros(2))

    with pytest.raises(sm.ParameterError, match="plant.safe_set: polytope H x <= h is empty"):
        config_of(safe_set=(square, [-1.0, 1, -1, 1]))
    with pytest.raises(sm.ParameterError, match="plant.safe_set: polytope H x <= h is unbou"):
        config_of(safe_set=(np.eye(2), [1.0, 1.0]))
    ok = (square, [1.0, 1, 1, 1])
    with pytest.raises(sm.ParameterError, match="plant.state_constraints: H has zero rows"):
        config_of(safe_set=ok, state_constraints=(np.zeros((1, 2)), [1.0]))
    with pytest.raises(sm.DimensionError,
                       match="plant.state_constraints: H must have at least"):
        config_of(safe_set=ok, state_constraints=(np.zeros((0, 2)), np.zeros(0)))
    plant = sm.Plant.from_ode(field, **common, safe_set=ok,
                              state_constraints=(np.array([[1.0, 0.0]]), [3.0]))
    assert plant.safe_set[0].shape == (4, 2)


def test_smaller_misuses_name_their_argument() -> None:
    box = sm.Polytope.from_box([-1.0, -1.0], [1.0, 1.0])
    rng = np.random.default_rng(0)
    for n in (0, -5, 2.5):
        with pytest.raises(sm.ParameterError, match="n_samples must be an integer >= 1"):
            box.sample(n, rng)
    with pytest.raises(sm.ParameterError, match="rng must be a numpy.random.Generator"):
        box.sample(3, 0)
    with pytest.raises(sm.NonFiniteError, match="factor must be finite"):
        box.scaled(np.inf)
    with pytest.raises(sm.ParameterError, match="factor must be a real number"):
        box.scaled([2.0, 3.0])
    with pytest.raises(sm.NonFiniteError, match="tol must not be NaN"):
        box.contains([0.0, 0.0], tol=np.nan)
    assert box.contains([1.0 + 1e-12, 0.0], tol=1e-9) and box.scaled(2).contains([1.5, 0.0])
    assert box.contains([0.5, 0.0], tol=-0.4) and not box.contains([0.5, 0.0], tol=-0.6)
    with pytest.raises(sm.ParameterError, match="plant must be a safempc Plant, got str"):
        sm.LQRBackup.for_plant("pend")
    with pytest.raises(sm.DimensionError, match="noise_std must hold one standard"):
        sm.gaussian_noise_bound([], 0.9, 10)
    with pytest.raises(sm.ParameterError, match="probability must be a number"):
        sm.gaussian_noise_bound([0.1], "0.9", 10)
    env = PlantEnv(sm.InvertedPendulum())
    with pytest.raises(sm.ParameterError, match="options must be a dict"):
        env.reset(options=[1, 2])
    from types import MappingProxyType

    state, _ = env.reset(options=MappingProxyType({"state": [0.2, 0.0]}))
    np.testing.assert_array_equal(state, [0.2, 0.0])
    state, _ = env.reset(options={"state": [0.1, 0.0]})
    np.testing.assert_array_equal(state, [0.1, 0.0])
