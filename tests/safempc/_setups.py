"""Closed-loop setups shared by the closed-loop tests and the controller benchmark.

A setup is the recipe of :mod:`safempc.demo`: GP hyperparameters fitted ONCE on random
transitions of the region the tubes can reach and then fixed, initial data from the backup
near the origin, Lipschitz constants from :meth:`GPResidualModel.estimate_lipschitz` on that
region (a sampled estimate with a safety factor), and a :class:`SafeMPC` on the plant's safe
set, input box and state constraints.

The expensive parts (the hyperparameter fit and the Lipschitz estimate) are cached per
plant and seed with :func:`functools.lru_cache`; every call returns a FRESH GP and
controller, since both are mutated by a closed-loop run.
"""

from __future__ import annotations

import dataclasses
import functools
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from safempc.models.cartpole import CartPole
from safempc.models.gp import GPHyperparameters, GPResidualModel
from safempc.models.pendulum import InvertedPendulum
from safempc.models.plant import Plant
from safempc.models.residual import LipschitzConstants
from safempc.models.transitions import policy_transitions, random_transitions
from safempc.backup import LQRBackup
from safempc.config import SafeMPCConfig, TrackingCost
from safempc.controller import SafeMPC

__all__ = ["Setup", "pendulum_setup", "cartpole_setup", "PENDULUM_REGION", "CARTPOLE_REGION",
           "CARTPOLE_TARGET", "EXCITATION"]

#: Half-widths of the box of ``z = (theta, theta', u)`` on which the pendulum's
#: hyperparameters and Lipschitz constants are fitted (as in :mod:`safempc.demo`).
PENDULUM_REGION = np.array([0.6, 2.5, 1.0])
#: Half-widths of the box of ``z = (x, x', theta, theta', u)`` for the cart-pole.
CARTPOLE_REGION = np.array([3.0, 2.0, 0.5, 2.5, 4.0])
#: The cart-pole's tracking target: the cart at x = 2.5 m, beyond the safe set's
#: x <= 0.92 * 2.6 = 2.39 m and close to the state constraint x <= 3 m.
CARTPOLE_TARGET = np.array([2.5, 0.0, 0.0, 0.0])
#: The cart-pole GP ignores the cart position (the dynamics do not depend on it).
CARTPOLE_INPUT_MAP = np.eye(5)[1:]

#: Dither of the 25 initial inputs, as a fraction of the input bound. The demo applies
#: the pure backup ``u = K x``; then every initial ``z = (x, u)`` lies in the subspace
#: ``u = K x``, the linear kernel's posterior std keeps its prior slope across it, and the
#: sampled Lipschitz constant of the pendulum's theta'-std is 0.88 instead of 0.16
#: (seed 0). With 0.88 the tube's semi-axes grow ~3x per step and no T = 5 plan exists
#: from the origin (the demo at T = 5 finds none).
EXCITATION = 0.3
#: Smallest lengthscale kept from the fit, per plant. The cart-pole's fit on 200 noisy
#: transitions returns lengthscales down to 0.04 rad on theta for outputs whose residual
#: is mostly noise (noise variance 0.75 on the standardised scale); the sampled Lipschitz
#: constant of the mean's gradient is then 23 and the T >= 2 tube explodes (semi-axes
#: 1e3 at step 3). Clamping is a smoothness prior; it is applied after the fit.
_MIN_LENGTHSCALE = {"pendulum": 0.0, "cartpole": 1.0}
_N_HYPER = 200
_N_INITIAL = 25
#: Half-widths of the box of initial states (inside the safe sets) from which the 25
#: initial backup transitions start.
_INITIAL_HALF_WIDTHS = {"pendulum": np.array([0.1, 0.3]),
                        "cartpole": np.array([0.3, 0.3, 0.05, 0.2])}


@dataclass
class Setup:
    """Everything a closed-loop run needs.

    Attributes
    ----------
    plant : Plant
        The true plant (with its default process noise when stepped with an rng).
    backup : LQRBackup
    gp : GPResidualModel
        The residual model, fitted on the initial data, hyperparameters fixed.
    config : SafeMPCConfig
    controller : SafeMPC
    rng : numpy.random.Generator
        The run's generator (process noise), already advanced past the setup's draws.
    """

    plant: Plant
    backup: LQRBackup
    gp: GPResidualModel
    config: SafeMPCConfig
    controller: SafeMPC
    rng: np.random.Generator


@functools.lru_cache(maxsize=None)
def _hyperparameters(name: str) -> GPHyperparameters:
    """The hyperparameters of plant ``name``, fitted once on 200 noisy random transitions
    (seed 1234, independent of the run seeds)."""
    plant, region, input_map = _PLANTS[name]()
    rng = np.random.default_rng(1234)
    Z, Y = random_transitions(plant, region, _N_HYPER, rng)
    gp = GPResidualModel(max_points=_N_HYPER, input_map=input_map).fit(Z, Y)
    fitted = gp.hyperparameters_
    return dataclasses.replace(fitted, lengthscales=np.maximum(fitted.lengthscales,
                                                               _MIN_LENGTHSCALE[name]))


@functools.lru_cache(maxsize=None)
def _initial(name: str, seed: int, excitation: float
             ) -> tuple[NDArray[np.float64], NDArray[np.float64], LipschitzConstants, int]:
    """Initial data (25 backup transitions from small states, inputs dithered by
    ``excitation`` times the input bound), the Lipschitz estimate of the GP fitted on it,
    and a seed for the run drawn from the seed's generator afterwards."""
    plant, region, input_map = _PLANTS[name]()
    rng = np.random.default_rng(seed)
    backup = LQRBackup.for_plant(plant)
    small = _INITIAL_HALF_WIDTHS[name]
    states = rng.uniform(-small, small, size=(_N_INITIAL, plant.n_x))
    Z, Y = policy_transitions(plant, backup, states, rng, excitation)
    gp = GPResidualModel(hyperparameters=_hyperparameters(name), input_map=input_map).fit(Z, Y)
    lipschitz = gp.estimate_lipschitz(-region, region, n_samples=500, safety_factor=2.0,
                                      rng=rng)
    return Z, Y, lipschitz, int(rng.integers(2**31))


def _pendulum() -> tuple[Plant, NDArray[np.float64], None]:
    return InvertedPendulum(), PENDULUM_REGION, None


def _cartpole() -> tuple[Plant, NDArray[np.float64], NDArray[np.float64]]:
    return CartPole(), CARTPOLE_REGION, CARTPOLE_INPUT_MAP


_PLANTS = {"pendulum": _pendulum, "cartpole": _cartpole}


def _make(name: str, horizon: int, seed: int, max_points: int, excitation: float,
          **settings: Any) -> Setup:
    plant, _, input_map = _PLANTS[name]()
    Z, Y, lipschitz, run_seed = _initial(name, seed, float(excitation))
    gp = GPResidualModel(hyperparameters=_hyperparameters(name), input_map=input_map,
                         max_points=max_points).fit(Z, Y)
    backup = LQRBackup.for_plant(plant)
    config = SafeMPCConfig.for_plant(plant, horizon=horizon, lipschitz=lipschitz, **settings)
    controller = SafeMPC(config, plant.prior(), gp, backup)
    return Setup(plant=plant, backup=backup, gp=gp, config=config, controller=controller,
                 rng=np.random.default_rng(run_seed))


def pendulum_setup(horizon: int, seed: int = 0, max_points: int = 150,
                   excitation: float = EXCITATION, **settings: Any) -> Setup:
    """The pendulum of :mod:`safempc.demo`: dynamic exploration by default.

    Parameters
    ----------
    horizon : int
        Safety horizon T.
    seed : int, default 0
        Seed of the initial data, the Lipschitz samples and the run's process noise.
    max_points : int, default 150
        GP capacity (slots in the NLP's parameter vector).
    excitation : float, default EXCITATION
        Dither of the initial inputs as a fraction of the input bound (0 reproduces the
        demo's pure backup transitions).
    **settings
        Further :class:`SafeMPCConfig` fields; default ``objective="exploration"``.
    """
    settings.setdefault("objective", "exploration")
    return _make("pendulum", horizon, seed, max_points, excitation, **settings)


def cartpole_setup(horizon: int, seed: int = 0, max_points: int = 150,
                   excitation: float = EXCITATION, **settings: Any) -> Setup:
    """The cart-pole tracking ``CARTPOLE_TARGET`` (the cart towards x = 2.5 m) under its
    state constraints, by default.

    Parameters
    ----------
    horizon : int
    seed : int, default 0
    max_points : int, default 150
    excitation : float, default EXCITATION
    **settings
        Further :class:`SafeMPCConfig` fields; default a tracking objective with weights
        ``diag(1, 0.1, 1, 0.1)`` on the state and 0.1 on the input.
    """
    if "objective" not in settings:
        settings["objective"] = "tracking"
        settings["tracking"] = TrackingCost(np.diag([1.0, 0.1, 1.0, 0.1]), np.array([[0.1]]),
                                            target=CARTPOLE_TARGET)
    return _make("cartpole", horizon, seed, max_points, excitation, **settings)
