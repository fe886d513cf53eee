"""A Stable-Baselines3 PPO agent trained through the safety filter, against one without.

Both agents train on ``safempc/Pendulum-v0`` (process noise on) for the same budget with
the same seed: one through :class:`safempc.envs.SafetyFilterWrapper` (the GP learned
online from every transition), one on the bare environment. A violation is an episode
that ends by leaving the state constraints (``|theta| <= 0.5``, ``|theta'| <= 2``). The
script prints the violations during training and in an evaluation of each trained agent
(the filtered one deployed with its filter). Needs the ``rl`` extra
(``pip install -e ".[rl]"``); not part of the tests. Run from the repository root::

    python -m experiments.examples.ppo_filter --timesteps 2048 --eval-steps 500
"""

from __future__ import annotations

import argparse
import time
from typing import Any

import gymnasium as gym
import numpy as np

import safempc as sm
from safempc.envs import SafetyFilterWrapper


class ViolationCounter(gym.Wrapper):
    """Counts the episodes that end by leaving the state constraints."""

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self.violations = 0
        self.steps = 0
        self.sources: dict[str, int] = {}

    def step(self, action: Any):
        observation, reward, terminated, truncated, info = self.env.step(action)
        self.steps += 1
        self.violations += int(terminated and info.get("violation", False))
        record = info.get("safety_filter")
        if record is not None:
            key = str(record.source)
            self.sources[key] = self.sources.get(key, 0) + 1
        return observation, reward, terminated, truncated, info


def filtered_env(seed: int, horizon: int, max_points: int) -> tuple[gym.Env, sm.SafeMPC]:
    """The pendulum environment behind a SafetyFilter whose GP comes from the default
    recipe (with the README's cheaper fit), with a tube that bounds the 3-sigma noise."""
    env = gym.make("safempc/Pendulum-v0")
    plant = env.unwrapped.plant
    rng = np.random.default_rng(seed)
    backup = sm.LQRBackup.for_plant(plant)
    recipe = sm.SetupRecipe.for_plant(plant, n_hyper=100, hyper_iterations=50,
                                      lipschitz_samples=200)
    learned = recipe.prepare(plant, rng, backup=backup, max_points=max_points)
    config = env.unwrapped.safe_mpc_config(horizon, learned.lipschitz, objective="filter",
                                           noise_box=3.0 * plant.noise_std)
    controller = sm.SafeMPC(config, plant.prior(), learned.gp, backup)
    return SafetyFilterWrapper(env, controller, learn=True), controller


def evaluate(model: Any, env: ViolationCounter, n_steps: int, seed: int) -> None:
    """Run the trained policy (deterministic) for ``n_steps``, resetting after an end."""
    observation, _ = env.reset(seed=seed)
    for _ in range(n_steps):
        action, _ = model.predict(observation, deterministic=True)
        observation, _, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            observation, _ = env.reset()


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--timesteps", type=int, default=2048, help="training budget")
    parser.add_argument("--eval-steps", type=int, default=500)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--horizon", type=int, default=2)
    parser.add_argument("--max-points", type=int, default=60, help="GP capacity")
    args = parser.parse_args(argv)
    from stable_baselines3 import PPO   # the rl extra; imported only when run

    for name in ("filtered", "unfiltered"):
        begin = time.perf_counter()
        controller = None
        if name == "filtered":
            inner, controller = filtered_env(args.seed, args.horizon, args.max_points)
        else:
            inner = gym.make("safempc/Pendulum-v0")
        env = ViolationCounter(inner)
        model = PPO("MlpPolicy", env, n_steps=256, batch_size=64, seed=args.seed,
                    verbose=0)
        model.learn(total_timesteps=args.timesteps)
        seconds = time.perf_counter() - begin
        trained = (env.violations, env.steps, dict(env.sources))
        env.violations, env.steps, env.sources = 0, 0, {}
        evaluate(model, env, args.eval_steps, args.seed + 1)   # filtered: with its filter
        print(f"{name}: training {trained[1]} steps ({seconds:.0f} s): {trained[0]} "
              f"violations; evaluation {env.steps} steps: {env.violations} violations",
              flush=True)
        if controller is not None:
            print(f"  filter sources in training {trained[2]}, in evaluation "
                  f"{env.sources}; GP points {controller.model.Z_.shape[0]}, NLP builds "
                  f"{controller.n_builds}", flush=True)

if __name__ == "__main__":
    main()
