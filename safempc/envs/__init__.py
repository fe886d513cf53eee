"""Gymnasium environments and the safety-filter wrapper (the optional ``gym`` extra).

Importing this package registers the environment ids (it needs ``gymnasium``;
``import safempc`` does not):

- ``"safempc/Pendulum-v0"``: the inverted pendulum with ``|theta| <= 0.5``,
  ``|theta'| <= 2`` (:func:`make_pendulum_env`), 500 steps of 0.05 s per episode;
- ``"safempc/CartPole-v0"``: the cart-pole with its state constraints
  (:func:`make_cartpole_env`), 500 steps of 0.1 s per episode.

``gymnasium.make("safempc/Pendulum-v0", noise=False)`` passes options to
:class:`PlantEnv`; ``PlantEnv(plant)`` makes an environment of any plant, your own
included.
"""

from __future__ import annotations

import gymnasium as gym

from safempc.envs.plant_env import (PENDULUM_STATE_BOUNDS, PlantEnv, check_action,
                                    make_cartpole_env, make_pendulum_env)
from safempc.envs.wrapper import SafetyFilterWrapper

__all__ = ["PlantEnv", "SafetyFilterWrapper", "make_pendulum_env", "make_cartpole_env",
           "check_action", "PENDULUM_STATE_BOUNDS", "ENV_IDS"]

#: The registered ids, with their entry points and episode lengths.
ENV_IDS = {
    "safempc/Pendulum-v0": ("safempc.envs.plant_env:make_pendulum_env", 500),
    "safempc/CartPole-v0": ("safempc.envs.plant_env:make_cartpole_env", 500),
}

for _id, (_entry, _steps) in ENV_IDS.items():
    if _id not in gym.registry:
        gym.register(id=_id, entry_point=_entry, max_episode_steps=_steps)
