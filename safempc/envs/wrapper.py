"""A Gymnasium wrapper that puts a :class:`safempc.SafetyFilter` in front of an agent.

The agent acts on the wrapped environment as usual; each action is a proposal that the
filter keeps, moves to the nearest safe input, or overrules with the fallback, and the
filtered input is what the environment receives. With ``learn`` the filter's model learns
online from every transition the wrapper sees.
"""

from __future__ import annotations

from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np
from numpy.typing import ArrayLike, NDArray

from safempc.models._validation import as_vector, check_flag
from safempc.models.exceptions import DimensionError, ParameterError
from safempc.controller import TubeMPC
from safempc.envs.plant_env import check_action
from safempc.safety_filter import SafetyFilter

__all__ = ["SafetyFilterWrapper"]

Array = NDArray[np.float64]


class SafetyFilterWrapper(gym.Wrapper[Array, Array, Array, Array]):
    """Filter every action of an agent through a :class:`SafetyFilter`.

    Parameters
    ----------
    env : gymnasium.Env
        Its observation must be the full state, shape (n_x,), that the filter plans from
        (as :class:`PlantEnv`'s is), and its action the input, shape (n_u,).
    filter_or_controller : SafetyFilter or TubeMPC
        A controller (built with ``objective="filter"``) is wrapped in a
        :class:`SafetyFilter` with the identity weight.
    learn : bool, default True
        After every step, add the transition (state, applied input, next state) to the
        controller's residual model with :meth:`TubeMPC.update_model`; its capacity
        (``max_points`` of a :class:`GPResidualModel`, beyond which the kept points are
        reselected) is the budget of the updates. The model is kept across episodes.

    Raises
    ------
    ParameterError
        ``filter_or_controller`` is neither, or ``env`` is not a ``gymnasium.Env``.
    DimensionError
        The spaces' shapes do not match the filter's n_x and n_u.

    Notes
    -----
    ``info["safety_filter"]`` is the step's :class:`FilterInfo` (the proposal, the applied
    input, how far it moved and why); ``info["proposed_action"]`` the agent's action.
    ``reset`` also resets the controller's plan and warm start (not its model).
    """

    def __init__(self, env: gym.Env[Any, Any], filter_or_controller: SafetyFilter | TubeMPC,
                 learn: bool = True) -> None:
        if not isinstance(env, gym.Env):
            raise ParameterError(f"env must be a gymnasium.Env, got {type(env).__name__}")
        super().__init__(env)
        if isinstance(filter_or_controller, SafetyFilter):
            self.safety_filter = filter_or_controller
        elif isinstance(filter_or_controller, TubeMPC):
            self.safety_filter = SafetyFilter(filter_or_controller)
        else:
            raise ParameterError(f"filter_or_controller must be a SafetyFilter or a TubeMPC, "
                                 f"got {type(filter_or_controller).__name__}")
        n_x, n_u = self.safety_filter.n_x, self.safety_filter.n_u
        for name, space, size in (("observation_space", env.observation_space, n_x),
                                  ("action_space", env.action_space, n_u)):
            if getattr(space, "shape", None) != (size,):
                raise DimensionError(f"the environment's {name} has shape "
                                     f"{getattr(space, 'shape', None)}, the filter needs "
                                     f"({size},)")
        self.learn = check_flag(learn, "learn")
        self._state: Array | None = None

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None
              ) -> tuple[Array, dict[str, Any]]:
        """Reset the environment and the controller's plan (the model is kept)."""
        observation, info = self.env.reset(seed=seed, options=options)
        self.safety_filter.reset()
        self._state = as_vector(observation, "observation", self.safety_filter.n_x).copy()
        return observation, info

    def step(self, action: ArrayLike
             ) -> tuple[Array, SupportsFloat, bool, bool, dict[str, Any]]:
        """Filter ``action`` (n_u,), step the environment with the result, learn.

        Raises
        ------
        DimensionError, NonFiniteError
            ``action`` of another shape or with non-finite entries (before any solve).
        ParameterError
            ``step`` before ``reset``.
        """
        if self._state is None:
            raise ParameterError("call reset() before step()")
        proposal = check_action(action, self.safety_filter.n_u)
        state = self._state
        u, filter_info = self.safety_filter.filter(state, proposal)
        observation, reward, terminated, truncated, info = self.env.step(u)
        next_state = as_vector(observation, "observation", self.safety_filter.n_x).copy()
        applied = info.get("input")   # what the environment applied (PlantEnv says)
        if not (isinstance(applied, np.ndarray) and applied.shape == u.shape):
            applied = u
        if self.learn:
            self.safety_filter.update_model(state, applied, next_state)
        self._state = next_state
        info = dict(info)
        info["safety_filter"] = filter_info
        info["proposed_action"] = proposal
        return observation, reward, terminated, truncated, info
