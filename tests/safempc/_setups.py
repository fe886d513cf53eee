"""Closed-loop setups shared by the closed-loop tests.

A setup is :class:`safempc.SetupRecipe` with the plant's defaults
(:meth:`SetupRecipe.for_plant`; on the cart-pole with the clamp ``min_lengthscale = 1.0``
on top, below) and a :class:`SafeMPC` on the plant's safe set, input box and
state constraints. The seeds: the hyperparameters are fitted ONCE per plant from
``default_rng(1234)`` (independent of the run seeds), then per seed ``default_rng(seed)``
draws the initial data and the Lipschitz samples, and afterwards the seed of the run's
process noise. The controller benchmark (``experiments/benchmarks/bench_controller.py``)
prepares its setups the same way.

The expensive parts (the hyperparameter fit and the Lipschitz estimate) are cached per
plant and seed with :func:`functools.lru_cache`; every call returns a FRESH GP and
controller, since both are mutated by a closed-loop run.
"""

from __future__ import annotations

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
from safempc.backup import LQRBackup
from safempc.config import SafeMPCConfig, TrackingCost
from safempc.controller import SafeMPC
from safempc.recipe import SetupRecipe

__all__ = ["Setup", "pendulum_setup", "cartpole_setup", "CARTPOLE_TARGET", "EXCITATION"]

#: The cart-pole's tracking target: the cart at x = 2.5 m, beyond the safe set's
#: x <= 0.92 * 2.6 = 2.39 m and close to the state constraint x <= 3 m.
CARTPOLE_TARGET = np.array([2.5, 0.0, 0.0, 0.0])
#: Dither of the 25 initial inputs, as a fraction of the input bound (the recipe's
#: default). With 0 every initial ``z = (x, u)`` lies in the subspace ``u = K x``, the
#: linear kernel's posterior std keeps its prior slope across it, and the sampled Lipschitz
#: constant of the pendulum's theta'-std is 0.88 instead of 0.16 (seed 0). With 0.88 the
#: tube's semi-axes grow ~3x per step and no T = 5 plan exists from the origin.
EXCITATION = 0.3
#: Seed of the one hyperparameter fit per plant.
HYPER_SEED = 1234
#: The cart-pole setups' clamp of the fitted lengthscales (``min_lengthscale``; the
#: recipe's default until the calibration replaced it by the fit's floor alone). These
#: tests plan with the ellipsoid and sampled constants, and were written with it: measured
#: with HYPER_SEED before the floor existed, the fit on 200 noisy transitions returned
#: lengthscales down to 0.04 rad on theta for outputs whose residual is mostly noise; the
#: sampled Lipschitz constant of the mean's gradient was then 23 and the T >= 2 tube
#: exploded (semi-axes 1e3 at step 3).
CARTPOLE_CLAMP = {"min_lengthscale": 1.0}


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


def _recipe(name: str, excitation: float = EXCITATION) -> tuple[Plant, SetupRecipe]:
    plant = _PLANTS[name]()
    clamp = CARTPOLE_CLAMP if name == "cartpole" else {}
    return plant, SetupRecipe.for_plant(plant, excitation=excitation, **clamp)


@functools.lru_cache(maxsize=None)
def _hyperparameters(name: str) -> GPHyperparameters:
    """The hyperparameters of plant ``name``, fitted once on 200 noisy random transitions
    (seed ``HYPER_SEED``, independent of the run seeds)."""
    plant, recipe = _recipe(name)
    return recipe.fit_hyperparameters(plant, np.random.default_rng(HYPER_SEED))


@functools.lru_cache(maxsize=None)
def _initial(name: str, seed: int, excitation: float
             ) -> tuple[NDArray[np.float64], NDArray[np.float64], LipschitzConstants, int]:
    """Initial data (25 backup transitions from small states, inputs dithered by
    ``excitation`` times the input bound), the Lipschitz estimate of the GP fitted on it,
    and a seed for the run drawn from the seed's generator afterwards."""
    plant, recipe = _recipe(name, excitation)
    rng = np.random.default_rng(seed)
    learned = recipe.prepare(plant, rng, hyperparameters=_hyperparameters(name))
    return learned.Z, learned.Y, learned.lipschitz, int(rng.integers(2**31))


_PLANTS = {"pendulum": InvertedPendulum, "cartpole": CartPole}


def _make(name: str, horizon: int, seed: int, max_points: int, excitation: float,
          **settings: Any) -> Setup:
    plant, recipe = _recipe(name, float(excitation))
    Z, Y, lipschitz, run_seed = _initial(name, seed, float(excitation))
    gp = recipe.initial_gp(_hyperparameters(name), Z, Y, max_points)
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
        Dither of the initial inputs as a fraction of the input bound (0: the pure
        backup transitions).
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
