"""Frozen, validated configurations of the tube MPC problems: SafeMPC (5.11)-(5.12) and
the cautious-MPC baseline.

A configuration describes the problem; the controller (:class:`safempc.SafeMPC`,
:class:`safempc.CautiousMPC`) compiles it once.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from typing import Any, Callable, Union

import numpy as np
from numpy.typing import ArrayLike, NDArray

from safempc.models._validation import as_array, as_matrix, check_count, check_flag, \
    check_positive, check_symmetric_psd
from safempc.models.exceptions import DimensionError, ParameterError
from safempc.models.guaranteed_residual import GuaranteedTerms
from safempc.models.noise import check_noise_set
from safempc.models.residual import LipschitzConstants
from safempc.guaranteed_remainder import WEIGHTINGS
from safempc.objective_settings import PerformanceTrajectory, TrackingCost
from safempc.polytope import Polytope, plant_polytope
from safempc.solvers import IpoptOptions, SolverInputError, SolverSpec, backend_name, \
    solver_options
from safempc.terminal_invariance import TerminalInvariance

__all__ = ["check_gains", "PerformanceTrajectory", "TrackingCost", "MPCConfig",
           "SafeMPCConfig", "CautiousMPCConfig", "Objective", "OBJECTIVES", "TUBES"]

#: An objective: a name (one of :data:`OBJECTIVES`) or a
#: callable receiving :class:`safempc.objectives.TrajectorySymbols` and returning a CasADi
#: scalar to MINIMISE.
Objective = Union[str, Callable[..., object]]

#: The objectives known by name.
OBJECTIVES = ("exploration", "initial_std", "exploration_performance", "tracking", "filter")

#: The tubes SafeMPC can plan with: "ellipsoid" (:class:`safempc.EllipsoidalPredictor`,
#: the method's source) and "zonotope" (:class:`safempc.ZonotopePredictor`).
TUBES = ("ellipsoid", "zonotope")


def check_gains(gains: ArrayLike, horizon: int, n_u: int, n_x: int,
                name: str) -> NDArray[np.float64]:
    """Feedback gains as a finite array of shape (T, n_u, n_x); one (n_u, n_x) gain is
    repeated over the horizon.

    Raises
    ------
    DimensionError
        Any other shape (the message names ``name``).
    NonFiniteError
        Non-finite entries.
    """
    array = as_array(gains, name)
    if array.ndim == 2:
        array = np.repeat(array[None], horizon, axis=0)
    if array.shape != (horizon, n_u, n_x):
        raise DimensionError(f"{name} must have shape (n_u, n_x) = ({n_u}, {n_x}) or "
                             f"(T, n_u, n_x) = ({horizon}, {n_u}, {n_x}), got "
                             f"{np.shape(gains)}")
    return array


@dataclass(frozen=True, kw_only=True)
class MPCConfig(ABC):
    """What every tube MPC of this package shares: horizon, constraints, objective, solver.

    The base of :class:`SafeMPCConfig` and :class:`CautiousMPCConfig`, which add what
    their predictor needs and fix the state dimension :attr:`n_x`; it is not used on its
    own. All fields are keyword-only.

    Parameters
    ----------
    horizon : int
        Horizon T >= 1 of the tube.
    input_constraints : Polytope
        Input set U; build a box with ``Polytope.from_box``.
    beta : float, default 2.0
        Confidence scaling of the residual model.
    state_constraints : Polytope, optional
        State set X; ``None`` for X = R^n.
    feedback_gains : array_like, shape (n_u, n_x) or (T, n_u, n_x), optional
        Fixed gains K_t of the affine laws ``u_t = K_t (x - p_t) + k_t``; default: the LQR
        gain of the prior model with the backup's weights, the same at every step. They
        are NLP parameters, not decision variables.
    objective : str or callable, default "exploration"
        "exploration" maximises the summed std along the tube's centres;
        "initial_std" maximises ``||sigma(x0, u0)||`` (5.14), for static exploration;
        "exploration_performance" the summed std along the performance trajectory minus
        its deviation penalty; "tracking" minimises :attr:`tracking`; "filter" minimises
        ``||k_0 - u_rl||^2_W``, the distance of the first input from a proposal (the
        objective of :class:`safempc.SafetyFilter`). A callable receives
        :class:`safempc.objectives.TrajectorySymbols` and returns a CasADi scalar to
        minimise.
    tracking : TrackingCost, optional
        Required by "tracking"; available to a callable objective.
    performance : PerformanceTrajectory, optional
        Plan a performance trajectory too (5.12).
    initial_state_set : Polytope, optional
        Make the initial state a decision variable constrained to this set (static
        exploration: the system can be reset to any state). Use
        :meth:`safempc.TubeMPC.plan_once`; ``step`` needs a measured state and refuses.
    solver : {"ipopt", "sqp", "rti"} or IpoptOptions or SQPOptions, default IpoptOptions()
        The NLP backend (:mod:`safempc.solvers.backends`): a name, which stands for its
        preset settings (:data:`safempc.solvers.backends.PRESETS`), or an options object,
        which selects the backend and carries its settings. "ipopt" or an
        :class:`~safempc.solvers.IpoptOptions`: interior point (the default); "sqp" or an
        :class:`~safempc.solvers.SQPOptions`: SQP on OSQP, iterated to a KKT point; "rti"
        or an ``SQPOptions`` in real-time mode (``max_iter=1``, or ``real_time=True``
        for a fixed few iterations): each step takes one SQP iteration from the shifted
        previous iterate. After construction the field holds the options object;
        :attr:`backend` gives the name. Whatever the backend, a plan is used only if its
        exact margins re-check >= 0; an RTI step whose iterate fails that check is a
        failed step (Algorithm 3's fallback), and its iterate is still the next step's
        warm start (a starting point, never a plan).
    accept_feasible_iterates : bool, default True
        A solve that ends without success (an iteration or CPU-time cap, a real-time
        iteration short of the solver's own feasibility tolerance) still gives a plan when
        its iterate is finite and passes the same exact re-check as a converged one:
        Theorem 7 needs a feasible plan, not an optimal one. ``info.solver_success``
        tells the two apart. False: only a successful solve is re-checked.
    margin_tolerance : float, default 1e-6
        Every tube constraint of the NLP is tightened by this back-off, so that a solution
        within the solver's tolerances still satisfies the exact constraints; a returned
        plan counts as feasible only if every margin, re-evaluated numerically, is >= 0.
    strict : bool, default False
        Raise :class:`safempc.exceptions.PlanningError` instead of falling back.
    failures_before_warning : int, default 10
        After this many consecutive steps without a new plan, ``step`` warns once
        (:class:`safempc.exceptions.BackupWarning`) that the controller runs on its
        backup; ``info.consecutive_failures`` counts them at every step.
    """

    horizon: int
    input_constraints: Polytope
    beta: float = 2.0
    state_constraints: Polytope | None = None
    feedback_gains: NDArray[np.float64] | None = None
    objective: Objective = "exploration"
    tracking: TrackingCost | None = None
    performance: PerformanceTrajectory | None = None
    initial_state_set: Polytope | None = None
    solver: SolverSpec = field(default_factory=IpoptOptions)
    accept_feasible_iterates: bool = True
    margin_tolerance: float = 1e-6
    strict: bool = False
    failures_before_warning: int = 10

    def __post_init__(self) -> None:
        raise TypeError("MPCConfig is the shared base; use SafeMPCConfig or "
                        "CautiousMPCConfig")

    def _check_shared_types(self) -> None:
        """Checks that need no state dimension."""
        check_count(self.horizon, "horizon")
        check_count(self.failures_before_warning, "failures_before_warning")
        object.__setattr__(self, "horizon", int(self.horizon))
        for name in ("beta", "margin_tolerance"):   # stored as floats: "2" is not beta
            object.__setattr__(self, name, check_positive(getattr(self, name), name))
        for name in ("accept_feasible_iterates", "strict"):
            object.__setattr__(self, name, check_flag(getattr(self, name), name))
        try:
            object.__setattr__(self, "solver", solver_options(self.solver))
        except SolverInputError as error:
            raise ParameterError(str(error)) from None
        if not isinstance(self.input_constraints, Polytope):
            raise ParameterError("input_constraints must be a Polytope")
        for name, kind in (("tracking", TrackingCost), ("performance", PerformanceTrajectory)):
            if getattr(self, name) is not None and not isinstance(getattr(self, name), kind):
                raise ParameterError(f"{name} must be a {kind.__name__} or None, got "
                                     f"{type(getattr(self, name)).__name__}")
        for name in ("state_constraints", "initial_state_set"):
            if getattr(self, name) is not None and not isinstance(getattr(self, name),
                                                                  Polytope):
                raise ParameterError(f"{name} must be a Polytope or None")

    def _check_shared(self) -> None:
        """Checks of the shared fields against :attr:`n_x`."""
        n_x = self.n_x
        if self.state_constraints is not None and self.state_constraints.dim != n_x:
            raise DimensionError(f"state_constraints has dimension "
                                 f"{self.state_constraints.dim}, the state {n_x}")
        if self.feedback_gains is not None:
            object.__setattr__(self, "feedback_gains", check_gains(
                self.feedback_gains, self.horizon, self.input_constraints.dim, n_x,
                "feedback_gains"))
        if isinstance(self.objective, str):
            if self.objective not in OBJECTIVES:
                raise ParameterError(f"objective must be one of {OBJECTIVES} or a callable, "
                                     f"got {self.objective!r}")
            if self.objective == "tracking" and self.tracking is None:
                raise ParameterError("objective 'tracking' needs a TrackingCost in tracking")
            if self.objective == "exploration_performance" and self.performance is None:
                raise ParameterError("objective 'exploration_performance' needs a "
                                     "PerformanceTrajectory in performance")
        elif not callable(self.objective):
            raise ParameterError("objective must be a name or a callable")
        weights = []
        if self.tracking is not None:
            weights += [("tracking.state_weight", self.tracking.state_weight, n_x),
                        ("tracking.terminal_weight", self.tracking.terminal_weight, n_x),
                        ("tracking.input_weight", self.tracking.input_weight, self.n_u)]
        if self.performance is not None and self.performance.deviation_weight is not None:
            weights.append(("performance.deviation_weight",
                            self.performance.deviation_weight, n_x))
        for name, weight, size in weights:
            if weight.shape != (size, size):
                raise DimensionError(f"{name} has shape {weight.shape}, needs ({size}, {size})")
        if self.performance is not None and self.performance.shared_inputs > self.horizon:
            raise ParameterError(f"performance.shared_inputs ({self.performance.shared_inputs})"
                                 f" must not exceed the horizon ({self.horizon})")
        if self.initial_state_set is not None and (self.initial_state_set.dim != n_x
                                                   or not self.initial_state_set.bounded):
            raise ParameterError("initial_state_set must be a bounded polytope of the "
                                 "state dimension")

    @property
    @abstractmethod
    def n_x(self) -> int:
        """State dimension (each configuration knows where its state dimension comes from)."""

    @property
    def n_u(self) -> int:
        """Input dimension."""
        return self.input_constraints.dim

    @property
    def backend(self) -> str:
        """The solver backend's name, one of ``("ipopt", "sqp", "rti")``."""
        return backend_name(self.solver)

    @property
    def terminal_set(self) -> Polytope | None:
        """The set the last tube set must lie in, or None (no terminal constraint)."""
        return None


def _plant_constraints(plant: Any) -> dict[str, Any]:
    """The input box and state constraints of a plant, as configuration fields."""
    state = plant.state_constraints
    return {"input_constraints": Polytope.from_box(plant.input_lower, plant.input_upper),
            "state_constraints": None if state is None
            else plant_polytope(state, "state_constraints", bounded=False)}


@dataclass(frozen=True, kw_only=True)
class SafeMPCConfig(MPCConfig):
    """The SafeMPC problem: an outer-bound tube that ends in the safe set (5.11).

    Parameters
    ----------
    **shared
        The fields of :class:`MPCConfig`.
    safe_set : Polytope
        Terminal safe set X_safe (5.9), where the backup controller is known to be safe.
        It must lie in ``state_constraints``, which :class:`safempc.SafeMPC` checks: the
        last tube ellipsoid R_T is kept in X_safe only, so X_safe is what keeps it in X.
    lipschitz : LipschitzConstants or GuaranteedTerms
        Lipschitz constants of the residual model's std and mean gradient (per output),
        stated by the user; or ``GuaranteedResidual(gp).terms()``: the GP's guaranteed,
        data-dependent constants, read from the model's parameter vector at every solve
        (:mod:`safempc.guaranteed_remainder`; the model must then be that
        ``GuaranteedResidual``).
    tube : {"ellipsoid", "zonotope"}, default "ellipsoid"
        The confidence tube (one of :data:`TUBES`). "ellipsoid": the ellipsoidal outer
        bounds of the method's source (:class:`safempc.EllipsoidalPredictor`, margins
        (4.40)-(4.41)). "zonotope": centre plus generators
        (:class:`safempc.ZonotopePredictor`): the linear map and the sum with the
        remainder box are exact, and the margins are the support function
        ``h - H c - sum_i |H g_i|`` (smoothed on the safe side in the NLP, exact in the
        re-check of a plan; :mod:`safempc.zonotope_tightening`).
    zonotope_margins : {"smooth", "slack"}, default "smooth"
        How the NLP writes a zonotope's ``sum_i |H g_i|``: "smooth" with
        ``sqrt(a^2 + eps^2) >= |a|`` (sound, no extra variables), "slack" with one slack
        variable per entry and two linear rows (exact at the optimum; more variables and
        rows). Either way the plan is re-checked with the exact margins. Ignored for
        ``tube="ellipsoid"``.
    eigenvalue_bound : str, optional
        Upper bound of the largest eigenvalue in the ellipsoid's reach radius (see
        :mod:`safempc.eigen_bounds`); default: that module's default. Irrelevant for
        ``tube="zonotope"``, whose reach radius is the interval-hull bound of its
        generators and needs no eigenvalue (the name is still validated).
    noise_shape : array_like, shape (n_x, n_x), optional
        Ellipsoid ``E(0, W)`` bounding additive process noise at the confidence the user
        wants (a zonotope tube adds its bounding box ``+- sqrt(W_ii)``).
    noise_box : array_like, shape (n_x,), optional
        Or a box ``|w_i| <= b_i`` bounding the noise (not with ``noise_shape``): a zonotope
        tube adds it exactly, an ellipsoid tube its bounding ellipsoid. For Gaussian noise
        the box of :func:`safempc.models.noise.gaussian_noise_bound` is narrower than the
        bounding box of its ellipsoid at the same probability, so it suits the zonotope.
    terminal_invariance : TerminalInvariance, optional
        Extra NLP rows that keep a plan's last set where the backup's next steps would
        still fit in X_safe, so that the next step can plan again; they restrict plans
        only and are not part of the guarantee. Default: none (the method's source).
    remainder_weights : {"auto", "min", "first", "zeroth"}, default "auto"
        With guaranteed constants (``lipschitz`` a :class:`GuaranteedTerms`): how the
        first- and zeroth-order bounds of the mean's remainder combine per output
        (:mod:`safempc.guaranteed_remainder`; every choice is sound). "auto" blends them
        smoothly, within twice the smaller; "min" takes the smaller exactly, and the NLP
        is then not smooth where the two cross. Ignored with stated
        :class:`LipschitzConstants`.
    """

    safe_set: Polytope
    lipschitz: LipschitzConstants | GuaranteedTerms
    tube: str = "ellipsoid"
    zonotope_margins: str = "smooth"
    eigenvalue_bound: str | None = None
    noise_shape: NDArray[np.float64] | None = None
    noise_box: NDArray[np.float64] | None = None
    terminal_invariance: TerminalInvariance | None = None
    remainder_weights: str = "auto"

    def __post_init__(self) -> None:
        self._check_shared_types()
        if not isinstance(self.safe_set, Polytope):
            raise ParameterError("safe_set must be a Polytope")
        if not self.safe_set.bounded:
            raise ParameterError("safe_set must be bounded: the backup is known to be safe "
                                 "on a bounded set only (Assumption 8)")
        if not isinstance(self.lipschitz, (LipschitzConstants, GuaranteedTerms)):
            raise ParameterError("lipschitz must be LipschitzConstants or GuaranteedTerms "
                                 f"(GuaranteedResidual.terms()), got "
                                 f"{type(self.lipschitz).__name__}")
        if not isinstance(self.tube, str) or self.tube not in TUBES:
            raise ParameterError(f"tube must be one of {TUBES}, got {self.tube!r}")
        if self.zonotope_margins not in ("smooth", "slack"):
            raise ParameterError(f"zonotope_margins must be one of ('smooth', 'slack'), got "
                                 f"{self.zonotope_margins!r}")
        if not isinstance(self.remainder_weights, str) \
                or self.remainder_weights not in WEIGHTINGS:
            raise ParameterError(f"remainder_weights must be one of {WEIGHTINGS}, got "
                                 f"{self.remainder_weights!r}")
        n_x = self.n_x
        if self.lipschitz.n_outputs != n_x:
            raise DimensionError(f"lipschitz has {self.lipschitz.n_outputs} outputs, the "
                                 f"state has {n_x}")
        self._check_shared()
        shape, box = check_noise_set(self.noise_shape, self.noise_box, n_x)
        object.__setattr__(self, "noise_shape", shape)
        object.__setattr__(self, "noise_box", box)
        if self.terminal_invariance is not None:
            if not isinstance(self.terminal_invariance, TerminalInvariance):
                raise ParameterError("terminal_invariance must be a TerminalInvariance, got "
                                     f"{type(self.terminal_invariance).__name__}")
            if self.terminal_invariance.closed_loop.shape != (n_x, n_x):
                raise DimensionError(
                    f"terminal_invariance.closed_loop has shape "
                    f"{self.terminal_invariance.closed_loop.shape}, the state has {n_x} "
                    f"entries")

    @classmethod
    def for_plant(cls, plant: Any, horizon: int,
                  lipschitz: LipschitzConstants | GuaranteedTerms,
                  **settings: Any) -> "SafeMPCConfig":
        """A configuration with the plant's safe set, input box and state constraints.

        Parameters
        ----------
        plant : safempc.models.plant.Plant
            Provides ``safe_set`` and ``state_constraints`` as ``(H, h)`` arrays and
            ``input_lower`` / ``input_upper``.
        horizon : int
        lipschitz : LipschitzConstants or GuaranteedTerms
        **settings
            Any other field of :class:`SafeMPCConfig`; ``safe_set`` replaces the plant's
            (a plant without one, such as an :class:`ODEPlant` given none, needs it).
        """
        defaults: dict[str, Any] = dict(_plant_constraints(plant))
        if "safe_set" not in settings:
            defaults["safe_set"] = plant_polytope(plant.safe_set, "safe_set", bounded=True)
        defaults.update(settings)
        return cls(horizon=horizon, lipschitz=lipschitz, **defaults)

    @property
    def n_x(self) -> int:
        """State dimension."""
        return self.safe_set.dim

    @property
    def terminal_set(self) -> Polytope:
        """The safe set."""
        return self.safe_set


@dataclass(frozen=True, kw_only=True)
class CautiousMPCConfig(MPCConfig):
    """The cautious-MPC baseline's problem: a linearised-covariance tube with constraints
    tightened by ``beta`` standard deviations and no terminal set
    (:mod:`safempc.cautious`). It needs no safe set and no Lipschitz constants.

    Parameters
    ----------
    **shared
        The fields of :class:`MPCConfig`.
    noise_covariance : array_like, shape (n_x, n_x), optional
        Covariance of additive process noise, added to the predicted covariance at every
        step (symmetric positive semi-definite). Default: none.
    state_dim : int, optional
        The state dimension. Needed only when none of ``state_constraints``,
        ``initial_state_set`` and ``tracking`` fixes it; must agree with them.
    """

    noise_covariance: NDArray[np.float64] | None = None
    state_dim: int | None = None

    def __post_init__(self) -> None:
        self._check_shared_types()
        dims = {name: dim for name, dim in (
            ("state_dim", None if self.state_dim is None
             else check_count(self.state_dim, "state_dim")),
            ("state_constraints", getattr(self.state_constraints, "dim", None)),
            ("initial_state_set", getattr(self.initial_state_set, "dim", None)),
            ("tracking", None if self.tracking is None
             else self.tracking.state_weight.shape[0])) if dim is not None}
        if not dims:
            raise ParameterError("state_dim is needed when none of state_constraints, "
                                 "initial_state_set and tracking fixes the state dimension")
        if len(set(dims.values())) > 1:
            raise DimensionError(f"the state dimension differs between fields: {dims}")
        n_x = next(iter(dims.values()))
        if n_x < 1:
            raise ParameterError(f"state_dim must be >= 1, got {n_x}")
        object.__setattr__(self, "state_dim", n_x)
        self._check_shared()
        if self.noise_covariance is not None:
            noise = as_matrix(self.noise_covariance, "noise_covariance", n_x, n_x)
            object.__setattr__(self, "noise_covariance",
                               check_symmetric_psd(noise, "noise_covariance"))

    @classmethod
    def for_plant(cls, plant: Any, horizon: int, **settings: Any) -> "CautiousMPCConfig":
        """A configuration with the plant's state dimension, input box and state
        constraints.

        Parameters
        ----------
        plant : safempc.models.plant.Plant
            Provides ``n_x``, ``state_constraints`` as ``(H, h)`` arrays or None and
            ``input_lower`` / ``input_upper``.
        horizon : int
        **settings
            Any other field of :class:`CautiousMPCConfig`.
        """
        defaults: dict[str, Any] = {"state_dim": int(plant.n_x), **_plant_constraints(plant)}
        defaults.update(settings)
        return cls(horizon=horizon, **defaults)

    @property
    def n_x(self) -> int:
        """State dimension."""
        return int(self.state_dim)  # type: ignore[arg-type]
