"""The learning setup of a closed-loop run, in one recipe.

Before SafeMPC runs, three things are prepared from the plant, in this order and from one
random generator:

1. GP hyperparameters, fitted ONCE by marginal likelihood on ``n_hyper`` random
   transitions drawn uniformly from the box ``+-region`` of ``z = (x, u)``, then FIXED
   (with their target standardisation), as in the method's experiments;
2. the initial data: ``n_initial`` transitions of the backup controller from random states
   in the box ``+-initial_spread``, its inputs dithered by ``excitation`` times the input
   bound, and the GP with the fixed hyperparameters fitted on them;
3. the Lipschitz constants: :meth:`GPResidualModel.estimate_lipschitz` of that GP on the
   same box ``+-region`` (a sampled estimate times a safety factor, not a bound).

:class:`SetupRecipe` holds every number of these steps; :meth:`SetupRecipe.for_plant` has
the defaults per plant and :meth:`SetupRecipe.prepare` returns a :class:`LearnedSetup`.
The demo (:mod:`safempc.demo`), the experiments, the controller benchmark and the
closed-loop tests all prepare their setups here, each with its settings stated as
arguments.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, Optional

import numpy as np
from numpy.typing import ArrayLike, NDArray

from safempc.models._validation import as_matrix, as_vector, check_nonnegative
from safempc.models.cartpole import CartPole
from safempc.models.exceptions import DimensionError, ParameterError
from safempc.models.gp import (LENGTHSCALE_FLOOR, LIPSCHITZ_METRICS, GPHyperparameters,
                               GPResidualModel)
from safempc.models.kernels import KERNELS
from safempc.models.pendulum import InvertedPendulum
from safempc.models.residual import LipschitzConstants
from safempc.models.transitions import policy_transitions, random_transitions
from safempc.backup import LQRBackup

__all__ = ["SetupRecipe", "LearnedSetup"]

Array = NDArray[np.float64]


@dataclass(frozen=True, eq=False)
class LearnedSetup:
    """What :meth:`SetupRecipe.prepare` returns.

    Attributes
    ----------
    recipe : SetupRecipe
        The recipe that produced it.
    hyperparameters : GPHyperparameters
        The fixed hyperparameters (lengthscales already floored, target scaling filled in).
    Z : ndarray, shape (n_initial, n_x + n_u)
        The initial inputs ``(x, u)``.
    Y : ndarray, shape (n_initial, n_x)
        The initial targets ``x_next - h(x, u)``.
    gp : GPResidualModel
        The GP with the fixed hyperparameters fitted on ``(Z, Y)``. A closed loop adds data
        to it: build a fresh one with :meth:`SetupRecipe.initial_gp` to start again.
    lipschitz : LipschitzConstants
        The sampled estimate on ``+-recipe.region`` from ``gp``.
    """

    recipe: "SetupRecipe"
    hyperparameters: GPHyperparameters
    Z: Array
    Y: Array
    gp: GPResidualModel
    lipschitz: LipschitzConstants


@dataclass(frozen=True)
class SetupRecipe:
    """The numbers of a learning setup (see the module docstring for the three steps).

    Frozen and hashable (arrays are stored as tuples), so a recipe can key a cache.

    Parameters
    ----------
    region : array_like, shape (n_x + n_u,)
        Half-widths of the box of ``z = (x, u)`` of the hyperparameter data and of the
        Lipschitz estimate: the part of the input space the tubes can reach.
    initial_spread : array_like, shape (n_x,)
        Half-widths of the box of initial states of the backup data (inside the safe set).
    n_hyper : int, default 200
        Random transitions of the hyperparameter fit (>= 2).
    hyper_iterations : int, default 100
        Optimiser iterations of that fit.
    n_initial : int, default 25
        Backup transitions of the initial data (>= 2).
    excitation : float, default 0.3
        Uniform dither of those inputs, as a fraction of the input bound. With 0 (the pure
        backup ``u = K x``) every initial ``z`` lies on the subspace ``u = K x``, the linear
        kernel's std keeps its prior slope across it, and the sampled Lipschitz constant
        of the std is several times larger: on the pendulum no T = 5 tube then fits the
        safe set from the origin.
    lipschitz_samples : int, default 500
        Uniform samples of the Lipschitz estimate.
    lipschitz_safety_factor : float, default 2.0
        Factor on the sampled maxima (>= 1).
    lipschitz_metric : {"euclidean", "kernel"}, default "euclidean"
        The norm of the constants (see :meth:`GPResidualModel.estimate_lipschitz`).
    kernel : {"matern52", "rbf"}, default "matern52"
        Stationary kernel, with a linear kernel added.
    input_map : array_like, shape (d, n_x + n_u), optional
        The GP's input map (e.g. dropping the cart position); default the identity.
    min_lengthscale : float, default 0.0
        Floor applied to the FITTED lengthscales (0: none), a smoothness prior the user
        states. Off by default for both plants: ``lengthscale_floor`` keeps noise-dominated
        outputs from fitting lengthscales far below the data's spacing, and on the
        cart-pole it beat a clamp at 1 in held-out log likelihood on every seed, near the
        initial data and over the safe set (``experiments/recorded/gp-calibration/``). The
        cart-pole's recipe clamped at 1.0 before, because without any bound its fit
        returned lengthscales of a few hundredths of a radian on theta and the tube with
        sampled constants blew up; that was a choice by the tube's feasibility, which
        the calibration replaces.
    lengthscale_floor : float, default ``safempc.models.gp.LENGTHSCALE_FLOOR``
        The hyperparameter fit's ``GPResidualModel.lengthscale_floor``: each lengthscale
        is constrained DURING the fit to at least this multiple of the fit data's spacing
        along its input (0: unconstrained). Unlike ``min_lengthscale`` (applied after the
        fit) it was chosen by held-out log likelihood, not by how the tube behaves
        (``experiments/diagnostics/gp_calibration.py``).

    Raises
    ------
    ParameterError, DimensionError, NonFiniteError
        At construction, naming the bad field. Dimensions that depend on the plant are
        checked by :meth:`prepare` (and the steps).
    """

    region: tuple[float, ...]
    initial_spread: tuple[float, ...]
    n_hyper: int = 200
    hyper_iterations: int = 100
    n_initial: int = 25
    excitation: float = 0.3
    lipschitz_samples: int = 500
    lipschitz_safety_factor: float = 2.0
    lipschitz_metric: str = "euclidean"
    kernel: str = "matern52"
    input_map: Optional[tuple[tuple[float, ...], ...]] = None
    min_lengthscale: float = 0.0
    lengthscale_floor: float = LENGTHSCALE_FLOOR

    def __post_init__(self) -> None:
        region = as_vector(self.region, "region")
        if not np.all(region > 0):
            raise ParameterError(f"region must be positive half-widths, got {region}")
        spread = as_vector(self.initial_spread, "initial_spread")
        if not np.all(spread >= 0):
            raise ParameterError(f"initial_spread must be non-negative, got {spread}")
        object.__setattr__(self, "region", tuple(float(v) for v in region))
        object.__setattr__(self, "initial_spread", tuple(float(v) for v in spread))
        for name, smallest in (("n_hyper", 2), ("hyper_iterations", 1), ("n_initial", 2),
                               ("lipschitz_samples", 1)):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) \
                    or value < smallest:
                raise ParameterError(f"{name} must be an integer >= {smallest}, got {value!r}")
            object.__setattr__(self, name, int(value))
        object.__setattr__(self, "excitation", check_nonnegative(self.excitation,
                                                                 "excitation"))
        factor = check_nonnegative(self.lipschitz_safety_factor, "lipschitz_safety_factor")
        if factor < 1.0:
            raise ParameterError(f"lipschitz_safety_factor must be >= 1, got {factor}")
        object.__setattr__(self, "lipschitz_safety_factor", factor)
        if self.lipschitz_metric not in LIPSCHITZ_METRICS:
            raise ParameterError(f"lipschitz_metric must be one of {LIPSCHITZ_METRICS}, "
                                 f"got {self.lipschitz_metric!r}")
        if self.kernel not in KERNELS:
            raise ParameterError(f"kernel must be one of {KERNELS}, got {self.kernel!r}")
        if self.input_map is not None:
            matrix = as_matrix(self.input_map, "input_map", cols=region.size)
            object.__setattr__(self, "input_map", tuple(tuple(float(v) for v in row)
                                                        for row in matrix))
        object.__setattr__(self, "min_lengthscale", check_nonnegative(self.min_lengthscale,
                                                                      "min_lengthscale"))
        object.__setattr__(self, "lengthscale_floor",
                           check_nonnegative(self.lengthscale_floor, "lengthscale_floor"))

    @classmethod
    def for_plant(cls, plant: Any, **overrides: Any) -> "SetupRecipe":
        """The default recipe of a plant, with ``overrides`` of any field.

        - :class:`InvertedPendulum`: ``region = (0.6, 2.5, u_max)`` (theta, theta', u),
          ``initial_spread = (0.1, 0.3)``.
        - :class:`CartPole`: ``region = (3.0, 2.0, 0.5, 2.5, u_max)`` (x, x', theta,
          theta', u), ``initial_spread = (0.3, 0.3, 0.05, 0.2)``, the input map drops the
          cart position (the dynamics do not depend on it).
          The episodic cart-pole experiment (``experiments/cartpole_episodes.py``) states
          its own narrower region, spread and the kernel metric in its configuration,
          and fits with ``lengthscale_floor`` alone (``min_lengthscale = 0``).

        Parameters
        ----------
        plant : InvertedPendulum or CartPole
        **overrides
            Fields of :class:`SetupRecipe`.

        Raises
        ------
        ParameterError
            ``plant`` is of another type, or an override is not a field.
        """
        u_max = float(np.max(np.asarray(getattr(plant, "input_upper", [np.nan]))))
        if isinstance(plant, InvertedPendulum):
            defaults: dict[str, Any] = dict(region=(0.6, 2.5, u_max),
                                            initial_spread=(0.1, 0.3))
        elif isinstance(plant, CartPole):
            defaults = dict(region=(3.0, 2.0, 0.5, 2.5, u_max),
                            initial_spread=(0.3, 0.3, 0.05, 0.2),
                            input_map=np.eye(5)[1:])
        else:
            raise ParameterError(f"plant must be an InvertedPendulum or a CartPole for the "
                                 f"default recipe, got {type(plant).__name__}; build a "
                                 f"SetupRecipe(region=..., initial_spread=...) instead")
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(overrides) - names)
        if unknown:
            raise ParameterError(f"overrides {unknown} are not SetupRecipe fields; known: "
                                 f"{sorted(names)}")
        defaults.update(overrides)
        return cls(**defaults)

    # -- the steps ---------------------------------------------------------------------

    def fit_hyperparameters(self, plant: Any, rng: np.random.Generator) -> GPHyperparameters:
        """Step 1: the hyperparameters fitted on ``n_hyper`` random transitions of the
        region (lengthscales constrained by ``lengthscale_floor`` in the fit), then
        lengthscales floored at ``min_lengthscale``.

        Parameters
        ----------
        plant : Plant
            Stepped with ``rng`` (with its process noise).
        rng : numpy.random.Generator
            Draws the transitions (and their noise).

        Returns
        -------
        GPHyperparameters
        """
        self.check_plant(plant)
        _check_rng(rng)
        model = GPResidualModel(kernel=self.kernel, max_points=self.n_hyper,
                                input_map=self._input_map(),
                                n_iterations=self.hyper_iterations,
                                lengthscale_floor=self.lengthscale_floor)
        fitted = model.fit(*random_transitions(plant, np.array(self.region), self.n_hyper,
                                               rng)).hyperparameters_
        if self.min_lengthscale > 0:
            fitted = dataclasses.replace(fitted, lengthscales=np.maximum(
                fitted.lengthscales, self.min_lengthscale))
        return fitted

    def initial_data(self, plant: Any, rng: np.random.Generator,
                     backup: Optional[LQRBackup] = None) -> tuple[Array, Array]:
        """Step 2a: ``n_initial`` dithered backup transitions from the initial box.

        Parameters
        ----------
        plant : Plant
        rng : numpy.random.Generator
            Draws the states, then the dither and the process noise.
        backup : LQRBackup, optional
            Default ``LQRBackup.for_plant(plant)``.

        Returns
        -------
        Z : ndarray, shape (n_initial, n_x + n_u)
        Y : ndarray, shape (n_initial, n_x)
        """
        self.check_plant(plant)
        _check_rng(rng)
        backup = LQRBackup.for_plant(plant) if backup is None else backup
        spread = np.array(self.initial_spread)
        states = rng.uniform(-spread, spread, size=(self.n_initial, plant.n_x))
        return policy_transitions(plant, backup, states, rng, excitation=self.excitation)

    def initial_gp(self, hyperparameters: GPHyperparameters, Z: ArrayLike, Y: ArrayLike,
                   max_points: int = 150) -> GPResidualModel:
        """Step 2b: a fresh GP with the fixed hyperparameters, fitted on ``(Z, Y)``.

        Parameters
        ----------
        hyperparameters : GPHyperparameters
        Z : array_like, shape (N, n_x + n_u)
        Y : array_like, shape (N, n_x)
        max_points : int, default 150
            The GP's capacity (the NLP's data slots).

        Returns
        -------
        GPResidualModel
        """
        if not isinstance(hyperparameters, GPHyperparameters):
            raise ParameterError(f"hyperparameters must be a GPHyperparameters, got "
                                 f"{type(hyperparameters).__name__}")
        gp = GPResidualModel(kernel=self.kernel, hyperparameters=hyperparameters,
                             max_points=max_points, input_map=self._input_map())
        return gp.fit(Z, Y)

    def estimate_lipschitz(self, gp: GPResidualModel, rng: np.random.Generator
                           ) -> LipschitzConstants:
        """Step 3: the sampled Lipschitz estimate of ``gp`` on ``+-region``.

        Parameters
        ----------
        gp : GPResidualModel
            Fitted, with ``n_x + n_u`` inputs.
        rng : numpy.random.Generator
            Draws the samples.

        Returns
        -------
        LipschitzConstants
        """
        _check_rng(rng)
        region = np.array(self.region)
        return gp.estimate_lipschitz(-region, region, n_samples=self.lipschitz_samples,
                                     safety_factor=self.lipschitz_safety_factor, rng=rng,
                                     metric=self.lipschitz_metric)

    def prepare(self, plant: Any, rng: np.random.Generator, *,
                hyperparameters: Optional[GPHyperparameters] = None,
                backup: Optional[LQRBackup] = None, max_points: int = 150) -> LearnedSetup:
        """The three steps in order, all drawing from ``rng``.

        Parameters
        ----------
        plant : Plant
        rng : numpy.random.Generator
            Advanced past every draw of the setup (a caller may go on using it, e.g. for
            the closed loop's process noise).
        hyperparameters : GPHyperparameters, optional
            Skip step 1 and use these (e.g. one fit shared by several seeds); they are
            used as given (no floor applied).
        backup : LQRBackup, optional
            Default ``LQRBackup.for_plant(plant)``.
        max_points : int, default 150
            Capacity of the returned GP, on which the Lipschitz constants are estimated.

        Returns
        -------
        LearnedSetup
        """
        self.check_plant(plant)
        _check_rng(rng)
        if hyperparameters is None:
            hyperparameters = self.fit_hyperparameters(plant, rng)
        Z, Y = self.initial_data(plant, rng, backup)
        gp = self.initial_gp(hyperparameters, Z, Y, max_points)
        return LearnedSetup(recipe=self, hyperparameters=hyperparameters, Z=Z, Y=Y, gp=gp,
                            lipschitz=self.estimate_lipschitz(gp, rng))

    def check_plant(self, plant: Any) -> None:
        """Raise :class:`DimensionError` unless the recipe's sizes fit ``plant``."""
        n_x, n_u = int(plant.n_x), int(plant.n_u)
        if len(self.region) != n_x + n_u:
            raise DimensionError(f"region needs n_x + n_u = {n_x + n_u} entries for "
                                 f"{type(plant).__name__}, got {len(self.region)}")
        if len(self.initial_spread) != n_x:
            raise DimensionError(f"initial_spread needs n_x = {n_x} entries for "
                                 f"{type(plant).__name__}, got {len(self.initial_spread)}")

    def _input_map(self) -> Optional[Array]:
        return None if self.input_map is None else np.array(self.input_map)


def _check_rng(rng: Any) -> None:
    if not isinstance(rng, np.random.Generator):
        raise ParameterError(f"rng must be a numpy.random.Generator, got "
                             f"{type(rng).__name__}")
