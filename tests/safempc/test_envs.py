"""Gymnasium environments of the plants and the safety-filter wrapper: the env checker,
seeded resets, termination and margins, the reward, online learning, bad actions.

The wrapper's fast closed loop runs on a double integrator written as a user plant
(``Plant.from_ode``): its prior is exact (ZOH of a nilpotent system, which RK4 also
integrates exactly), so a residual of zero with a std of 1e-6 is a true error bound, and
a random policy through the filter must never leave the state constraints, while the
same policy unfiltered does.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import safempc as sm
from safempc.envs import ENV_IDS, PENDULUM_STATE_BOUNDS, PlantEnv, SafetyFilterWrapper
from safempc.safety_filter import FilterInfo, FilterSource
from _residuals import ConstantResidual


def _double_integrator() -> sm.Plant:
    box = (np.vstack([np.eye(2), -np.eye(2)]), np.ones(4))
    return sm.Plant.from_ode(lambda x, u: [x[1], u[0]], n_x=2, n_u=1, dt=0.1,
                             input_lower=[-1.0], input_upper=[1.0], state_constraints=box,
                             safe_set=(box[0], 0.5 * box[1]))


def _filtered(plant: sm.Plant, horizon: int = 2, learn: bool = True
              ) -> tuple[PlantEnv, SafetyFilterWrapper, ConstantResidual]:
    env = PlantEnv(plant)
    model = ConstantResidual(2, 1, std=1e-6)
    config = env.safe_mpc_config(horizon, sm.LipschitzConstants.zeros(2),
                                 objective="filter")
    controller = sm.SafeMPC(config, plant.prior(), model, sm.LQRBackup.for_plant(plant))
    return env, SafetyFilterWrapper(env, controller, learn=learn), model


@pytest.mark.parametrize("env_id", sorted(ENV_IDS))
def test_registered_environments_pass_the_env_checker(env_id: str) -> None:
    env = gym.make(env_id)
    check_env(env.unwrapped)
    assert env.spec.max_episode_steps == 500
    assert isinstance(env.unwrapped, PlantEnv)


def test_a_user_plant_passes_the_env_checker() -> None:
    env = PlantEnv(_double_integrator())
    check_env(env)
    np.testing.assert_array_equal(env.action_space.low, [-1.0])
    np.testing.assert_array_equal(env.action_space.high, [1.0])
    assert env.observation_space.shape == (2,)


def test_resets_are_seeded_and_start_in_the_scaled_safe_set() -> None:
    env = gym.make("safempc/CartPole-v0")
    inner = env.unwrapped
    starts = np.array([env.reset(seed=s)[0] for s in range(30)])
    again = np.array([env.reset(seed=s)[0] for s in range(30)])
    np.testing.assert_array_equal(starts, again)
    assert len(np.unique(starts[:, 0])) == 30
    scaled = inner.safe_set.scaled(inner.initial_scale, center=inner.safe_set.interior_point)
    assert np.all(scaled.contains(starts))
    x0 = np.array([0.1, 0.0, -0.02, 0.0])
    np.testing.assert_array_equal(env.reset(options={"state": x0})[0], x0)


def test_leaving_the_state_constraints_terminates_with_the_margins_in_info() -> None:
    """The pendulum from theta = 0.2 driven by a torque away from upright: the margins
    are the Euclidean distances to the box faces, and the first state beyond
    |theta| <= 0.5 ends the episode, not earlier."""
    env = gym.make("safempc/Pendulum-v0", noise=False)
    theta_max, omega_max = PENDULUM_STATE_BOUNDS
    x, info = env.reset(seed=0, options={"state": [0.2, 0.0]})
    for step in range(100):
        x, reward, terminated, truncated, info = env.step(np.array([0.3]))
        expected = np.array([theta_max - x[0], theta_max + x[0], omega_max - x[1],
                             omega_max + x[1]])
        np.testing.assert_allclose(np.sort(info["state_margins"]), np.sort(expected),
                                   atol=1e-12)
        outside = abs(x[0]) > theta_max or abs(x[1]) > omega_max
        assert terminated == outside == info["violation"]
        assert info["min_state_margin"] == pytest.approx(expected.min(), abs=1e-12)
        if terminated:
            break
    assert terminated and step > 0 and not truncated


def test_the_reward_is_the_quadratic_cost_with_the_lqr_weights() -> None:
    plant = sm.InvertedPendulum()
    env = PlantEnv(plant, noise=False)
    x, _ = env.reset(seed=1)
    Q, R = plant.default_lqr_weights
    for u in (0.3, -0.7):
        x_next, reward, *_ , info = env.step(np.array([u]))
        np.testing.assert_allclose(x_next, plant.step(x, np.array([u])), atol=0)
        assert reward == pytest.approx(-(x_next @ Q @ x_next + R[0, 0] * u ** 2), rel=1e-14)
        x = x_next
    _, _, _, _, info = env.step(np.array([5.0]))
    assert info["input_clipped"] and info["input"][0] == 1.0


def test_noise_is_drawn_from_the_seeded_generator() -> None:
    env = gym.make("safempc/Pendulum-v0")
    runs = []
    for _ in range(2):
        env.reset(seed=7)
        runs.append(np.array([env.step(np.array([0.1]))[0] for _ in range(5)]))
    np.testing.assert_array_equal(runs[0], runs[1])
    quiet = gym.make("safempc/Pendulum-v0", noise=False)
    quiet.reset(seed=7)
    assert not np.allclose(runs[0][0], quiet.step(np.array([0.1]))[0], atol=1e-6)


BAD_ACTIONS = [([0.1, 0.2], sm.DimensionError), ([[0.1, 0.2]], sm.DimensionError),
               ("0.1", sm.DimensionError), (None, sm.DimensionError),
               ([np.nan], sm.NonFiniteError), ([-np.inf], sm.NonFiniteError)]


@pytest.mark.parametrize("action, error", BAD_ACTIONS, ids=range(len(BAD_ACTIONS)))
def test_bad_actions_are_typed_errors_in_the_env_and_the_wrapper(action, error) -> None:
    env, wrapped, model = _filtered(_double_integrator())
    for target in (env, wrapped):
        target.reset(seed=0)
        with pytest.raises(error, match="action"):
            target.step(action)
    assert wrapped.safety_filter.info is None and model.added == []


def test_the_wrapper_filters_learns_and_records() -> None:
    """Every step: the applied input is the filter's, the transition (x, u, x') enters the
    model as z = (x, u), y = x' - h(x, u); with learn=False nothing does."""
    plant = _double_integrator()
    env, wrapped, model = _filtered(plant)
    x, _ = wrapped.reset(seed=0)
    prior = plant.prior()
    for proposal in (0.9, -0.9, 0.05):
        x_next, _, _, _, info = wrapped.step(np.array([proposal]))
        record = info["safety_filter"]
        assert isinstance(record, FilterInfo)
        np.testing.assert_array_equal(info["proposed_action"], [proposal])
        np.testing.assert_array_equal(info["input"], record.applied)
        z, y = model.added[-1]
        np.testing.assert_allclose(z, [np.concatenate([x, record.applied])], atol=0)
        np.testing.assert_allclose(y, [x_next - prior(x, record.applied)], atol=1e-15)
        x = x_next
    assert len(model.added) == 3
    _, quiet, quiet_model = _filtered(plant, learn=False)
    quiet.reset(seed=0)
    quiet.step(np.array([0.5]))
    assert quiet_model.added == []


def test_random_policy_never_violates_through_the_filter_and_does_without() -> None:
    """The fast closed loop (the noisy GP version is test_filter_closed_loop): 120 steps
    of a uniform random policy, 2 seeds, counts printed."""
    plant = _double_integrator()
    counts = {"filtered": 0, "unfiltered": 0}
    sources: dict[str, int] = {}
    for seed in range(2):
        for name in counts:
            env, wrapped, _ = _filtered(plant)
            target = wrapped if name == "filtered" else env
            target.reset(seed=seed)
            target.action_space.seed(seed)
            for _ in range(120):
                _, _, terminated, _, info = target.step(target.action_space.sample())
                if name == "filtered":
                    key = str(info["safety_filter"].source)
                    sources[key] = sources.get(key, 0) + 1
                if terminated:
                    counts[name] += 1
                    target.reset()
    print(f"\ndouble integrator, 2 seeds x 120 steps: violations {counts}, filter {sources}")
    assert counts["filtered"] == 0 and counts["unfiltered"] > 0
    assert sources.get(str(FilterSource.PROJECTED), 0) > 0


def test_the_wrapper_checks_its_arguments() -> None:
    env, _, _ = _filtered(_double_integrator())
    with pytest.raises(sm.ParameterError, match="SafetyFilter or a TubeMPC"):
        SafetyFilterWrapper(env, object())
    _, wrapped, _ = _filtered(_double_integrator())
    with pytest.raises(sm.DimensionError, match="observation_space"):
        SafetyFilterWrapper(gym.make("safempc/CartPole-v0"), wrapped.safety_filter)
    with pytest.raises(sm.ParameterError, match="reset"):
        _filtered(_double_integrator())[1].step(np.array([0.0]))
    with pytest.raises(sm.ParameterError, match="safe_set"):
        PlantEnv(sm.Plant.from_ode(lambda x, u: [u[0]], n_x=1, n_u=1, dt=0.1,
                                   input_lower=[-1.0], input_upper=[1.0]))
    with pytest.raises(sm.ParameterError, match="initial_scale"):
        PlantEnv(_double_integrator(), initial_scale=1.5)
