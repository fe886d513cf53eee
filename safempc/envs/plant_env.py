"""Any :class:`safempc.Plant` as a Gymnasium environment.

The observation is the plant's state, the action its input. An episode starts at a
seeded random state in the plant's safe set and ends (``terminated``) at the first state
outside the state constraints; the margins of both sets are in ``info`` at every step.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from numpy.typing import ArrayLike, NDArray

from safempc.models._validation import as_matrix, as_vector, check_flag, \
    check_nonnegative, check_positive
from safempc.models.cartpole import CartPole
from safempc.models.exceptions import DimensionError, ParameterError
from safempc.models.pendulum import InvertedPendulum
from safempc.models.plant import Plant
from safempc.config import SafeMPCConfig
from safempc.polytope import Polytope
from safempc.safe_set import check_safe_set_inside
from safempc.safety_filter import check_action

__all__ = ["PlantEnv", "make_pendulum_env", "make_cartpole_env", "check_action",
           "PENDULUM_STATE_BOUNDS"]

Array = NDArray[np.float64]

#: The registered pendulum's state constraints ``|theta| <= 0.5 rad, |theta'| <= 2 rad/s``
#: (the plant has none): they contain its safe set (|theta| <= 20 deg, |theta'| <= 1.2)
#: and lie inside the box ``(0.6, 2.5)`` on which the default setup recipe samples its
#: Lipschitz constants.
PENDULUM_STATE_BOUNDS = (0.5, 2.0)


def _polytope(value: Any, name: str, n_x: int, bounded: bool = False) -> Polytope | None:
    """``(H, h)`` or a Polytope as a Polytope (checked bounded if ``bounded``), or None."""
    if value is None:
        return None
    if isinstance(value, Polytope):
        polytope = value if value.bounded or not bounded else Polytope(value.H, value.h)
    else:
        try:
            H, h = value
        except (TypeError, ValueError):
            raise ParameterError(f"{name} must be a Polytope or a pair (H, h), got "
                                 f"{type(value).__name__}") from None
        polytope = Polytope(H, h, bounded=bounded)
    if polytope is not None and polytope.dim != n_x:
        raise DimensionError(f"{name} has dimension {polytope.dim}, the plant's state {n_x}")
    return polytope


class PlantEnv(gym.Env[NDArray[np.float64], NDArray[np.float64]]):
    """A :class:`safempc.Plant` (a shipped one or your own) as a ``gymnasium.Env``.

    Parameters
    ----------
    plant : Plant
        Stepped with its process noise (drawn from the environment's seeded
        ``np_random``) unless ``noise`` is False.
    state_constraints : Polytope or (H, h), optional
        The set whose exit ends an episode; default the plant's (None: episodes end only
        by truncation).
    safe_set : Polytope or (H, h), optional
        Where episodes start; default the plant's safe set.
    initial_scale : float, default 0.5
        Initial states are uniform in the safe set scaled by this factor (in (0, 1])
        about its Chebyshev centre.
    noise : bool, default True
        Add the plant's process noise.
    reward_weights : (Q, R), optional
        The reward is ``-(x'^T Q x' + u^T R u)`` for the applied input ``u`` and the
        state ``x'`` it leads to; default the plant's LQR weights
        (``plant.default_lqr_weights``).
    tolerance : float, default 1e-9
        A state counts as a violation when a state-constraint margin is below
        ``-tolerance``.

    Attributes
    ----------
    plant : Plant
    state_constraints : Polytope or None
    safe_set : Polytope
    state : ndarray, shape (n_x,), or None
        The current state (None before the first reset).
    action_space : Box
        The plant's input box, float64.
    observation_space : Box
        All of R^n_x, float64: the state that violates a constraint is observed too (at
        the step that ends the episode), so the state constraints do not bound the
        observations; they are :attr:`state_constraints`.

    Notes
    -----
    ``step`` saturates an action outside the input box (``info["input_clipped"]``); a
    wrong shape or a non-finite entry is an error. ``reset(options={"state": x0})``
    starts at ``x0`` instead of a random state. ``info`` holds ``"state_margins"`` (the
    state constraints' rows, Euclidean distances, negative outside; empty without
    constraints), ``"min_state_margin"``, ``"safe_set_margin"`` (the smallest),
    ``"violation"`` and ``"input"`` (the applied input).
    """

    metadata: dict[str, Any] = {"render_modes": []}

    def __init__(self, plant: Plant, *, state_constraints: Any = None, safe_set: Any = None,
                 initial_scale: float = 0.5, noise: bool = True,
                 reward_weights: tuple[ArrayLike, ArrayLike] | None = None,
                 tolerance: float = 1e-9) -> None:
        if not isinstance(plant, Plant):
            raise ParameterError(f"plant must be a safempc Plant, got {type(plant).__name__}")
        n_x, n_u = plant.n_x, plant.n_u
        self.plant = plant
        self.state_constraints = _polytope(
            plant.state_constraints if state_constraints is None else state_constraints,
            "state_constraints", n_x)
        safe = plant.safe_set if safe_set is None else safe_set
        if safe is None:
            raise ParameterError("the plant has no safe set: pass safe_set")
        self.safe_set: Polytope = _polytope(safe, "safe_set", n_x, bounded=True)
        if self.state_constraints is not None:   # else every episode starts in violation
            check_safe_set_inside(self.safe_set, self.state_constraints)
        scale = check_positive(initial_scale, "initial_scale")
        if scale > 1.0:
            raise ParameterError(f"initial_scale must be in (0, 1], got {scale}")
        self.initial_scale = scale
        self._initial_set = self.safe_set.scaled(scale, center=self.safe_set.interior_point)
        self._initial_box = self._initial_set.bounding_box()   # LPs: once, not per reset
        self.noise = check_flag(noise, "noise")
        Q, R = plant.default_lqr_weights if reward_weights is None else reward_weights
        self._Q = as_matrix(Q, "reward_weights[0]", n_x, n_x)
        self._R = as_matrix(R, "reward_weights[1]", n_u, n_u)
        self.tolerance = check_nonnegative(tolerance, "tolerance")
        self.action_space = spaces.Box(np.asarray(plant.input_lower, dtype=np.float64),
                                       np.asarray(plant.input_upper, dtype=np.float64),
                                       dtype=np.float64)
        self.observation_space = spaces.Box(-np.inf, np.inf, shape=(n_x,), dtype=np.float64)
        self.metadata = {"render_modes": [], "render_fps": 1.0 / plant.dt}
        self.state: Array | None = None

    # ---- the Gymnasium API ------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None
              ) -> tuple[Array, dict[str, Any]]:
        """Start an episode at a uniform random state of the scaled safe set (seeded),
        or at ``options["state"]``."""
        super().reset(seed=seed)
        options = {} if options is None else options
        if not isinstance(options, Mapping):
            raise ParameterError(f"options must be a dict such as {{'state': x0}} or None, "
                                 f"got {type(options).__name__}")
        if options.get("state") is not None:
            self.state = as_vector(options["state"], 'options["state"]', self.plant.n_x)
        else:
            self.state = self._sample_initial()
        return self.state.copy(), self._info(self.state, None, False)

    def step(self, action: ArrayLike
             ) -> tuple[Array, SupportsFloat, bool, bool, dict[str, Any]]:
        """Apply ``action`` (n_u,) for one sample period.

        Raises
        ------
        DimensionError, NonFiniteError
            ``action`` of another shape or with non-finite entries.
        ParameterError
            ``step`` before ``reset``.
        """
        if self.state is None:
            raise ParameterError("call reset() before step()")
        u = check_action(action, self.plant.n_u)
        applied = np.clip(u, self.action_space.low, self.action_space.high)
        x_next = self.plant.step(self.state, applied, self.np_random if self.noise else None)
        reward = -float(x_next @ self._Q @ x_next + applied @ self._R @ applied)
        self.state = np.asarray(x_next, dtype=np.float64)
        info = self._info(self.state, applied, not np.array_equal(u, applied))
        return self.state.copy(), reward, bool(info["violation"]), False, info

    # ---- helpers ----------------------------------------------------------------------
    def safe_mpc_config(self, horizon: int, lipschitz: Any, **settings: Any
                        ) -> SafeMPCConfig:
        """A :class:`SafeMPCConfig` for this environment: the plant's input box, this
        environment's state constraints and safe set, and ``settings``
        (:meth:`SafeMPCConfig.for_plant`)."""
        settings.setdefault("safe_set", self.safe_set)
        settings.setdefault("state_constraints", self.state_constraints)
        return SafeMPCConfig.for_plant(self.plant, horizon, lipschitz, **settings)

    def _sample_initial(self) -> Array:
        """A uniform state of the scaled safe set: rejection from its bounding box."""
        low, high = self._initial_box
        while True:
            batch = self.np_random.uniform(low, high, size=(16, low.shape[0]))
            inside = np.flatnonzero(self._initial_set.contains(batch))
            if inside.size:
                return batch[inside[0]].copy()

    def _info(self, x: Array, applied: Array | None, clipped: bool) -> dict[str, Any]:
        if self.state_constraints is None:
            margins = np.zeros(0)
        else:
            margins = np.asarray(self.state_constraints.margins(x), dtype=np.float64)
        smallest = float(margins.min()) if margins.size else np.inf
        return {"state_margins": margins, "min_state_margin": smallest,
                "safe_set_margin": float(np.min(self.safe_set.margins(x))),
                "violation": bool(smallest < -self.tolerance),
                "input": None if applied is None else applied.copy(),
                "input_clipped": bool(clipped)}


def make_pendulum_env(**options: Any) -> PlantEnv:
    """``"safempc/Pendulum-v0"``: the inverted pendulum with the state constraints
    :data:`PENDULUM_STATE_BOUNDS`; ``options`` go to :class:`PlantEnv` (a ``plant`` to
    replace the default :class:`InvertedPendulum`)."""
    plant = options.pop("plant", None) or InvertedPendulum()
    theta, omega = PENDULUM_STATE_BOUNDS
    options.setdefault("state_constraints",
                       Polytope.from_box([-theta, -omega], [theta, omega]))
    return PlantEnv(plant, **options)


def make_cartpole_env(**options: Any) -> PlantEnv:
    """``"safempc/CartPole-v0"``: the cart-pole with its own state constraints
    (``-10 <= x <= 3``, ``|theta| <= pi / 2``); ``options`` go to :class:`PlantEnv`."""
    plant = options.pop("plant", None) or CartPole()
    return PlantEnv(plant, **options)
