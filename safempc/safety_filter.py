"""A safety filter for any policy: the safe input closest to the one it proposes.

The "overrule an unsafe proposal" step of task-driven exploration (Chapter 5.3.3): each
step a policy (an RL agent, a human, a heuristic) proposes an input ``u_rl``; the filter
solves the controller's own safety NLP (the same confidence tube, state and input
constraints and terminal safe set, 5.11) with the objective ``||k_0 - u_rl||^2_W``, where
``k_0`` is the first planned input (at the measured state the affine law gives
``u_0 = K_0 (x - p_0) + k_0 = k_0``), and applies ``k_0``. A proposal for which a safe
return tube exists is its own optimum and passes unchanged (to the solver's tolerance);
one for which none exists is moved to the nearest input that has one. The proposal and
its weight are NLP parameters: the graph is built once, as for every controller.

An interior-point solver returns a point strictly inside the feasible set, so a proposal
on the boundary of the safe inputs (where an exploring planner's inputs lie) would come
back moved by the barrier's offset. After every solve the filter therefore also checks
the plan with its first input replaced by the proposal itself, with the same exact
numeric re-check as every plan (:meth:`safempc.TubeMPC.step`); if every margin holds, the
proposal is applied bit for bit and that plan becomes the controller's plan (the one its
fallback shifts). This catches every proposal strictly inside the safe inputs; one on
their boundary comes back inside by about ``sqrt(tol / 2)`` for Ipopt's ``tol`` (the
objective's gradient vanishes at the optimum, so the barrier's complementarity ``tol``
is met at that distance): measured on the pendulum, 6e-4 to 9e-4 with the default
``tol = 1e-6`` and 5e-6 to 7e-6 with ``IpoptOptions(tol=1e-10)``. Within
``pass_tolerance`` such a step still counts as passed.

When no verified plan is found, the controller's Algorithm 3 fallback answers, as for
:meth:`safempc.TubeMPC.step`: the previous plan shifted by one step, then the backup. The
proposal is then ignored: only a verified plan may move the input away from the fallback's.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from enum import Enum
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from safempc.models._validation import as_array, check_positive
from safempc.models.exceptions import DimensionError, NonFiniteError, ParameterError
from safempc.controller import TubeMPC
from safempc.plan import InputSource, StepInfo

__all__ = ["SafetyFilter", "FilterInfo", "FilterSource"]


class FilterSource(str, Enum):
    """Why the filter applied the input it applied."""

    PASSED = "passed"                 #: a verified plan keeps it (to pass_tolerance)
    PROJECTED = "projected"           #: a verified plan moved it to the nearest safe input
    PREVIOUS_PLAN = "previous plan"   #: no new plan: the last plan's next step
    BACKUP = "backup"                 #: no plan to fall back on: the backup controller

    def __str__(self) -> str:
        return self.value


@dataclass(frozen=True)
class FilterInfo:
    """What one call of :meth:`SafetyFilter.filter` did.

    Attributes
    ----------
    proposal : ndarray, shape (n_u,)
        The input the policy proposed, ``u_rl``.
    applied : ndarray, shape (n_u,)
        The input the filter returned, ``u``.
    change : float
        ``||u - u_rl||_2``.
    weighted_change : float
        ``||u - u_rl||_W = sqrt((u - u_rl)^T W (u - u_rl))``.
    source : FilterSource
        Why: passed, projected, previous plan or backup.
    step : StepInfo
        The controller's record of the step (solver status, iterations, time, margins).
    """

    proposal: NDArray[np.float64]
    applied: NDArray[np.float64]
    change: float
    weighted_change: float
    source: FilterSource
    step: StepInfo

    @property
    def modified(self) -> bool:
        """The applied input is not the proposal (beyond the pass tolerance)."""
        return self.source is not FilterSource.PASSED


class SafetyFilter:
    """Put a tube MPC's safety guarantee in front of any policy.

    Parameters
    ----------
    controller : TubeMPC
        A :class:`safempc.SafeMPC` (or other :class:`TubeMPC`) whose configuration has
        ``objective="filter"`` (or a callable objective, which then decides itself how it
        uses ``TrajectorySymbols.proposal``; the pass-through promise is then the
        callable's). Its NLP, tube, constraints, safe set, fallback and model are used
        as they are; the filter only sets the proposal parameter before each step.
    weight : array_like, shape (n_u, n_u), optional
        Symmetric positive definite W of ``||k_0 - u_rl||^2_W``; default the identity.
        A diagonal W scales inputs of different units.
    pass_tolerance : float, default 1e-5
        A verified plan whose input lies within this Euclidean distance of the proposal
        counts as ``"passed"`` (the input returned is the plan's); a proposal that passes
        the exact re-check itself is returned bit for bit.

    Raises
    ------
    ParameterError
        ``controller`` is not a :class:`TubeMPC`, has another named objective, optimises
        its initial state, or ``weight`` is not symmetric positive definite.
    DimensionError
        ``weight`` has another shape.

    Attributes
    ----------
    controller : TubeMPC
    weight : ndarray, shape (n_u, n_u)
    info : FilterInfo or None
        The record of the last call.

    Examples
    --------
    >>> config = sm.SafeMPCConfig.for_plant(plant, horizon=2, lipschitz=lipschitz,
    ...                                     objective="filter")            # doctest: +SKIP
    >>> safe = sm.SafetyFilter(sm.SafeMPC(config, prior, gp, backup))    # doctest: +SKIP
    >>> u, info = safe.filter(x, policy(x))                              # doctest: +SKIP
    """

    def __init__(self, controller: TubeMPC, weight: ArrayLike | None = None, *,
                 pass_tolerance: float = 1e-5) -> None:
        if not isinstance(controller, TubeMPC):
            raise ParameterError(f"controller must be a TubeMPC (e.g. a SafeMPC), got "
                                 f"{type(controller).__name__}")
        objective = controller.config.objective
        if isinstance(objective, str) and objective != "filter":
            raise ParameterError(f"the controller plans objective {objective!r}; a safety "
                                 "filter needs one built with objective='filter'")
        if controller.problem.free_initial_state:
            raise ParameterError("the controller optimises its initial state "
                                 "(initial_state_set); a filter needs a measured state")
        n_u = controller.config.n_u
        W = np.eye(n_u) if weight is None else as_array(weight, "weight", shape=(n_u, n_u))
        if not np.allclose(W, W.T, rtol=1e-12, atol=1e-12) or \
                np.linalg.eigvalsh(0.5 * (W + W.T)).min() <= 0:
            raise ParameterError(f"weight must be symmetric positive definite, got {W}")
        self.controller = controller
        self.weight = 0.5 * (W + W.T)
        self.pass_tolerance = check_positive(pass_tolerance, "pass_tolerance")
        self.info: FilterInfo | None = None

    @property
    def n_x(self) -> int:
        """State dimension."""
        return self.controller.config.n_x

    @property
    def n_u(self) -> int:
        """Input dimension."""
        return self.controller.config.n_u

    def reset(self) -> None:
        """Forget the controller's plan and warm start (e.g. at a new episode)."""
        self.controller.reset()
        self.info = None

    def filter(self, x: ArrayLike, u_rl: ArrayLike
               ) -> tuple[NDArray[np.float64], FilterInfo]:
        """The safe input closest to ``u_rl`` in state ``x``.

        Parameters
        ----------
        x : array_like, shape (n_x,)
            The measured state.
        u_rl : array_like, shape (n_u,)
            The proposed input (a scalar is accepted when n_u = 1). It may lie outside
            the input constraints: it is then projected into them too.

        Returns
        -------
        u : ndarray, shape (n_u,)
            A verified plan's first input, or the fallback's (Algorithm 3).
        info : FilterInfo

        Raises
        ------
        DimensionError, NonFiniteError
            ``u_rl`` (or ``x``) of the wrong shape or not finite, before any solve.
        """
        proposal = check_action(u_rl, self.n_u, "u_rl")
        controller = self.controller
        controller.set_proposal(proposal, self.weight)
        u = np.asarray(controller.step(x), dtype=float).reshape(self.n_u)
        step = controller.info
        assert step is not None  # step() always records its info
        if step.source is InputSource.PLAN:
            exact = np.array_equal(u, proposal) or self._adopt_proposal(proposal)
            if exact:
                u = proposal.copy()
                step = controller.info
            near = exact or float(np.linalg.norm(u - proposal)) <= self.pass_tolerance
            source = FilterSource.PASSED if near else FilterSource.PROJECTED
        elif step.source is InputSource.SHIFTED:
            source = FilterSource.PREVIOUS_PLAN
        else:
            source = FilterSource.BACKUP
        difference = u - proposal
        change = float(np.linalg.norm(difference))
        weighted = float(np.sqrt(max(difference @ self.weight @ difference, 0.0)))
        self.info = FilterInfo(proposal=proposal, applied=u.copy(), change=change,
                               weighted_change=weighted, source=source, step=step)
        return u, self.info

    __call__ = filter

    def _adopt_proposal(self, proposal: NDArray[np.float64]) -> bool:
        """Whether the controller's new plan with its first input replaced by
        ``proposal`` passes the exact re-check; if so it becomes the controller's plan."""
        controller = self.controller
        plan = controller.plan
        assert plan is not None  # a PLAN step has just stored it
        problem = controller.problem
        k = plan.k.copy()
        k[0] = proposal
        theta = np.asarray(controller.model.parameter_vector(), dtype=float)
        centres, sets = problem.rollout(plan.x0, k, plan.gains, theta)
        smallest = float(problem.margins(centres, sets, k, plan.gains)["min"])
        if not np.isfinite(smallest) or smallest < 0.0:
            return False
        perf = None if plan.perf_inputs is None else plan.perf_inputs.copy()
        if perf is not None:
            perf[0] = proposal          # the first input is always shared (5.12)
        zonotope = plan.generators is not None
        controller.plan = dataclasses.replace(
            plan, centres=centres, k=k, min_margin=smallest, perf_inputs=perf,
            shapes=None if zonotope else sets,
            generators=tuple(sets) if zonotope else None)
        if controller.info is not None:
            controller.info = dataclasses.replace(controller.info, min_margin=smallest)
        return True

    def update_model(self, x: ArrayLike, u: ArrayLike, x_next: ArrayLike) -> None:
        """Add the transition ``(x, u) -> x_next`` to the controller's model
        (:meth:`TubeMPC.update_model`)."""
        self.controller.update_model(x, u, x_next)


def check_action(action: Any, n_u: int, name: str = "action") -> NDArray[np.float64]:
    """``action`` as a finite vector (n_u,) (a scalar when n_u = 1), or a typed error
    naming ``name``: a policy's proposal to :class:`SafetyFilter` (``u_rl``) or an agent's
    action to :class:`safempc.envs.PlantEnv` and its wrapper.

    Raises
    ------
    DimensionError
        Not numeric or of another shape.
    NonFiniteError
        NaN or infinite entries.
    """
    if action is None or isinstance(action, (str, bytes)):
        raise DimensionError(f"{name} must be a numeric array of shape ({n_u},), got "
                             f"{action!r}")
    try:
        array = np.asarray(action, dtype=np.float64)
    except (TypeError, ValueError) as error:
        raise DimensionError(f"{name} must be a numeric array of shape ({n_u},): "
                             f"{error}") from None
    if array.ndim == 0 and n_u == 1:
        array = array.reshape(1)
    if array.shape != (n_u,):
        raise DimensionError(f"{name} must have shape ({n_u},), got {array.shape}")
    if not np.all(np.isfinite(array)):
        raise NonFiniteError(f"{name} must be finite, got {array}")
    return array.copy()
