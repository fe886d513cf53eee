"""The tube MPC controller: solve (5.11)/(5.12) every step, fall back as Algorithm 3 says.

:class:`TubeMPC` is the one controller; it takes its tube predictor. :class:`SafeMPC`
gives it the outer-bound predictor of a :class:`SafeMPCConfig`'s ``tube`` (ellipsoids or
zonotopes) and its safe set; :class:`safempc.CautiousMPC` gives it the cautious
baseline's linearised covariance and no terminal set.

Whatever the tube and the solver backend (``config.solver``: Ipopt, SQP or the SQP
real-time iteration, :mod:`safempc.solvers.backends`), a solver's answer becomes a plan
only after the tube is rolled out again numerically and every exact margin (NumPy, no
smoothing: (4.40)-(4.41) for ellipsoids, ``h - H c - sum_i |H g_i|`` for zonotopes) is
>= 0; otherwise the step falls back.

Warm starts: a solve starts from the last verified plan's solution, shifted once per
step since (with its multipliers); with the "rti" backend, from the last finite iterate,
verified or not, since one SQP iteration per step converges only over steps. An
unverified iterate is only ever a starting point, never a plan or a fallback. Once the
backup acts, every backend restarts from the backup's guess.
"""

from __future__ import annotations

import time
import warnings
from typing import Callable, Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray

from safempc.models._validation import as_array, as_vector
from safempc.models.dynamics import PriorModel
from safempc.models.exceptions import DimensionError, ParameterError
from safempc.models.residual import ResidualModel
from safempc.backup import check_backup, default_gain
from safempc.config import MPCConfig, SafeMPCConfig, check_gains
from safempc.exceptions import BackupWarning, OutsideConstraintsWarning, PlanningError
from safempc.nlp import SafeMPCProblem, TubePredictor
from safempc.plan import InputSource, Plan, StepInfo
from safempc.predictor import EllipsoidalPredictor
from safempc.zonotope_predictor import ZonotopePredictor
from safempc.safe_set import check_safe_set_inside
from safempc.solvers import NLPProblem, NLPSolver, SolveResult, make_solver
from safempc.solvers.interrupts import signals_reraised

__all__ = ["TubeMPC", "SafeMPC", "BackupController", "SolverFactory", "default_gain",
           "planning_gains"]


class BackupController(Protocol):
    """The backup policy ``pi_safe``: ``backup(x) -> u`` (saturated), with LQR weights."""

    def __call__(self, x: NDArray[np.float64]) -> NDArray[np.float64]: ...


#: Builds a solver for an NLP; the default is ``make_solver(problem, config.solver)``.
SolverFactory = Callable[[NLPProblem], NLPSolver]


class TubeMPC:
    """Learning-based MPC over a confidence tube, with Algorithm 3's fallback.

    The NLP is built once here; :meth:`step` only solves it for new numbers. The
    predictor decides what the tube is; the configuration's ``terminal_set`` whether it
    must end in a safe set. Build it through :class:`SafeMPC` (the method, with its
    guarantee) or :class:`safempc.CautiousMPC` (the baseline, without one).

    Parameters
    ----------
    config : MPCConfig
        A :class:`SafeMPCConfig` or :class:`safempc.CautiousMPCConfig`.
    prior : PriorModel
        The known model ``h``.
    model : ResidualModel
        The learned residual ``g``; its ``parameter_vector()`` is read at every solve, so
        data added to it directly (e.g. ``gp.add``) enter the next plan.
        :meth:`update_model` needs it to have ``add(z, y)`` (as
        :class:`safempc.models.gp.GPResidualModel` has).
    backup : callable
        ``backup(x) -> u``, the controller under which the terminal set is safe (5.10).
        Its ``Q`` and ``R`` weights give the default feedback gains.
    predictor : TubePredictor
        The tube's predictor, built on ``prior`` and ``model``.
    solver : callable, optional
        ``solver(problem) -> NLPSolver``; default the backend of ``config.solver``
        (:func:`safempc.solvers.make_solver`). Given a factory, ``config.backend`` still
        decides the warm-start rule (the "rti" one keeps unverified iterates).

    Raises
    ------
    ParameterError
        The terminal set does not lie in ``config.state_constraints`` (5.9), or the
        predictor is not the configuration's: another tube, remainder weighting or noise
        bound (a predictor without the configuration's noise would drop it silently).
    DimensionError
        The prior, the model or the predictor does not fit the configuration.

    Attributes
    ----------
    plan : Plan or None
        The last feasible plan.
    info : StepInfo or None
        The record of the last step.
    n_builds : int
        How many times the NLP was built (1 for the controller's lifetime).
    """

    def __init__(self, config: MPCConfig, prior: PriorModel, model: ResidualModel,
                 backup: BackupController, predictor: TubePredictor,
                 solver: SolverFactory | None = None) -> None:
        check_models(config, prior, model)
        check_backup(backup, config.n_x, config.n_u,
                     input_constraints=config.input_constraints,
                     where="the config's input_constraints")
        if (predictor.n_x, predictor.n_u) != (config.n_x, config.n_u) or \
                predictor.n_parameters != model.n_parameters:
            raise DimensionError(
                f"predictor has (n_x, n_u, n_parameters) = ({predictor.n_x}, "
                f"{predictor.n_u}, {predictor.n_parameters}), needs ({config.n_x}, "
                f"{config.n_u}, {model.n_parameters})")
        if config.terminal_set is not None and config.state_constraints is not None:
            check_safe_set_inside(config.terminal_set, config.state_constraints)
        self.config = config
        self.prior = prior
        self.model = model
        self.backup = backup
        self.gains = planning_gains(config, prior, backup)
        self.predictor = predictor
        self.problem = SafeMPCProblem(config, prior, model, predictor)
        factory = solver or (lambda nlp: make_solver(nlp, config.solver))
        self.solver = factory(self.problem.nlp)
        # RTI goes on from its own iterates: the solver says so (a factory's solver too),
        # else the configured backend does.
        self._keep_iterates = bool(getattr(self.solver, "real_time",
                                           config.backend == "rti"))
        self.n_builds = 1
        low, high = config.input_constraints.bounding_box()
        self._input_low, self._input_high = low, high
        self._target = (config.tracking.target.copy() if config.tracking is not None
                        else np.zeros(config.n_x))
        self._proposal = np.zeros(config.n_u)
        self._proposal_weight = np.eye(config.n_u)
        self.reset()

    # ---- public API ----------------------------------------------------------------
    def reset(self) -> None:
        """Forget the plan and the warm start."""
        self.plan: Plan | None = None
        self.info: StepInfo | None = None
        self._plan_age = 0
        # The warm start, the input each shift appends, and the steps since it was found.
        self._warm: SolveResult | None = None
        self._warm_tail = np.zeros(self.config.n_u)
        self._warm_age = 0
        self._failures = 0
        self._outside = False
        self._warned_outside = getattr(self, "_warned_outside", False)

    def set_gains(self, gains: ArrayLike) -> None:
        """Change the feedback gains K_t, shape (n_u, n_x) or (T, n_u, n_x) (parameters:
        no rebuild), e.g. to gains from :func:`safempc.design_tube_gains` as data come in.

        The current plan keeps the gains it was verified with.

        Raises
        ------
        DimensionError, NonFiniteError
            Gains of the wrong shape or not finite.
        """
        self.gains = check_gains(gains, self.config.horizon, self.config.n_u, self.config.n_x,
                                 "gains")

    def set_target(self, target: ArrayLike) -> None:
        """Change the tracking target, shape (n_x,) (a parameter: no rebuild)."""
        self._target = as_vector(target, "target", self.config.n_x)

    def set_proposal(self, proposal: ArrayLike, weight: ArrayLike | None = None) -> None:
        """Set the input proposal ``u_rl`` (n_u,) and, if given, its weight W (n_u, n_u)
        that the "filter" objective ``||k_0 - u_rl||^2_W`` reads (parameters: no
        rebuild). :class:`safempc.SafetyFilter` calls it every step.

        Raises
        ------
        DimensionError, NonFiniteError
            Naming ``proposal`` or ``weight``.
        ParameterError
            ``weight`` is not symmetric positive definite.
        """
        n_u = self.config.n_u
        u = as_vector(proposal, "proposal", n_u)
        if weight is not None:
            W = as_array(weight, "weight", shape=(n_u, n_u))
            if not np.allclose(W, W.T, rtol=1e-12, atol=1e-12) or \
                    np.linalg.eigvalsh(0.5 * (W + W.T)).min() <= 0:
                raise ParameterError("weight must be symmetric positive definite")
            self._proposal_weight = 0.5 * (W + W.T)
        self._proposal = u.copy()

    def update_model(self, x: ArrayLike, u: ArrayLike, x_next: ArrayLike) -> None:
        """Add the transition ``(x, u) -> x_next`` to the residual model.

        Only the NLP's numeric parameters change.

        Parameters
        ----------
        x : array_like, shape (n_x,)
        u : array_like, shape (n_u,)
        x_next : array_like, shape (n_x,)
        """
        n_x, n_u = self.config.n_x, self.config.n_u
        xv = as_vector(x, "x", n_x)
        uv = as_vector(u, "u", n_u)
        nv = as_vector(x_next, "x_next", n_x)
        add = getattr(self.model, "add", None)
        if add is None:
            raise ParameterError("the residual model has no add(z, y) method")
        add(np.concatenate([xv, uv])[None], (nv - self.prior(xv, uv))[None])

    def step(self, x: ArrayLike) -> NDArray[np.float64]:
        """The input to apply in state ``x`` (Algorithm 3).

        Parameters
        ----------
        x : array_like, shape (n_x,)
            The measured state.

        Returns
        -------
        ndarray, shape (n_u,)
            A new plan's first input if one is found and verified; else the next step of
            the last feasible plan; once that is used up (or before any plan), the backup.
            :attr:`info` records which.

        Raises
        ------
        KeyboardInterrupt
            On Ctrl-C during the step, wherever it lands: CasADi can turn a signal into a
            failed solve or another exception, which the fallback would answer;
            :func:`safempc.solvers.interrupts.signals_reraised` raises it again instead.
        """
        with signals_reraised():
            return self._step(x)

    def _step(self, x: ArrayLike) -> NDArray[np.float64]:
        if self.problem.free_initial_state:
            raise ParameterError("this configuration optimises the initial state "
                                 "(initial_state_set); use plan_once() instead of step()")
        state = as_vector(x, "x", self.config.n_x)
        self._outside = self._check_inside(state)
        theta = self._model_parameters()
        result = self._solve(state, theta, self._warm_guess())
        plan, reason = self._verify(state, theta, result)
        if plan is not None:
            self.plan, self._plan_age = plan, 0
            self._keep_warm(result, np.asarray(self.backup(plan.centres[-1]), float))
            self._failures = 0
            self.info = self._info(result, True, InputSource.PLAN, 0, plan.min_margin,
                                   result.status)
            return plan.k[0].copy()
        if self.config.strict:
            raise PlanningError(f"no feasible plan at x = {state}: {reason}")
        self._warm_age += 1
        if self._keep_iterates and all(np.isfinite(a).all() for a in (  # RTI: go on from
                result.x, result.lam_x, result.lam_g)):  # its iterate (a start only)
            self._keep_warm(result, self.problem.split(result.x).k[-1])
        self._failures += 1
        if self._failures == self.config.failures_before_warning:
            warnings.warn(f"no plan in {self._failures} consecutive steps (last: {reason}): "
                          "the controller runs on its shifted plan and backup; see "
                          "info.consecutive_failures", BackupWarning, stacklevel=2)
        return self._fallback(state, result, reason)

    def _check_inside(self, state: NDArray[np.float64]) -> bool:
        """Whether ``state`` lies outside the state constraints (warned about once)."""
        constraints = self.config.state_constraints
        if constraints is None or bool(constraints.contains(state, tol=1e-9)):
            return False
        if not self._warned_outside:
            self._warned_outside = True
            warnings.warn(f"x = {state} lies outside the state constraints: the guarantee "
                          "assumes states inside them (info.outside_constraints)",
                          OutsideConstraintsWarning, stacklevel=3)
        return True

    def plan_once(self, x: ArrayLike, guess: ArrayLike | None = None
                  ) -> tuple[Plan | None, StepInfo]:
        """Solve the problem once, without applying anything or touching the fallback.

        Parameters
        ----------
        x : array_like, shape (n_x,)
            The state; with ``initial_state_set`` in the configuration, the initial guess
            of the optimised initial state.
        guess : array_like, shape (T, n_u), optional
            Initial guess of the feed-forward inputs; default the backup's inputs along
            the prior's nominal trajectory from ``x``.

        Returns
        -------
        plan : Plan or None
            The verified plan (its ``x0`` is the chosen initial state), or None.
        info : StepInfo
            ``source`` is PLAN when a plan was found, else BACKUP (nothing was applied).
        """
        state = as_vector(x, "x", self.config.n_x)
        if guess is None:
            start = self._initial_guess(state)
        else:
            k = as_array(guess, "guess", shape=(self.config.horizon, self.config.n_u))
            start = self.problem.join(k, None, state)
        theta = self._model_parameters()
        result = self._solve(state, theta, (start, None, None))
        plan, reason = self._verify(state, theta, result)
        source = InputSource.PLAN if plan is not None else InputSource.BACKUP
        margin = plan.min_margin if plan is not None else np.nan
        return plan, self._info(result, plan is not None, source, 0, margin, reason)

    # ---- internals ----------------------------------------------------------------
    def _model_parameters(self) -> NDArray[np.float64]:
        """The model's parameter vector now (read at every solve: no stale copy)."""
        theta = np.asarray(self.model.parameter_vector(), dtype=float)
        if theta.shape != (self.model.n_parameters,):
            raise DimensionError(f"the model's parameter vector has shape {theta.shape}, "
                                 f"the NLP was built for ({self.model.n_parameters},); a "
                                 f"model with a different structure needs a new controller")
        return theta

    def _keep_warm(self, result: SolveResult, tail: NDArray[np.float64]) -> None:
        """Make ``result`` (found in this step) the warm start, extended by ``tail``."""
        self._warm, self._warm_age = result, 0
        self._warm_tail = np.asarray(tail, float).reshape(-1)

    def _warm_guess(self) -> tuple[NDArray[np.float64], NDArray[np.float64],
                                   NDArray[np.float64]] | None:
        """The warm start shifted ``_warm_age + 1`` times, with its multipliers; each shift
        appends the backup's input at the plan's last centre (an RTI iterate's own last
        input), or None."""
        warm, problem = self._warm, self.problem
        if warm is None:
            return None
        tail = self._warm_tail
        w, lam_x, lam_g = warm.x, warm.lam_x, warm.lam_g
        for _ in range(self._warm_age + 1):
            w = problem.shift(w, tail)
            lam_x = problem.shift_bound_multipliers(lam_x)
            lam_g = problem.shift_constraint_multipliers(lam_g)
        return w, lam_x, lam_g

    def _solve(self, state: NDArray[np.float64], theta: NDArray[np.float64],
               start: tuple[NDArray[np.float64], NDArray[np.float64] | None,
                            NDArray[np.float64] | None] | None) -> SolveResult:
        problem = self.problem
        params = problem.parameters(state, theta, self.gains, self._target,
                                    proposal=self._proposal,
                                    proposal_weight=self._proposal_weight)
        x0, lam_x, lam_g = start if start is not None else (self._initial_guess(state),
                                                            None, None)
        begin = time.perf_counter()
        try:
            return self.solver.solve(x0, params, problem.lbx, problem.ubx, problem.lbg,
                                     problem.ubg, lam_x, lam_g)
        except Exception as error:  # noqa: BLE001 - a solver failure is a result
            n_w, n_g = problem.nlp.n_x, problem.nlp.n_g
            return SolveResult(False, f"solver raised {type(error).__name__}: {error}", 0,
                               time.perf_counter() - begin, np.full(n_w, np.nan), np.nan,
                               np.full(n_g, np.nan), np.zeros(n_w), np.zeros(n_g))

    def _initial_guess(self, state: NDArray[np.float64]) -> NDArray[np.float64]:
        """The backup's inputs along the prior's nominal trajectory."""
        T = self.config.horizon
        H = self.problem.perf_horizon
        x, inputs = state, []
        for _ in range(max(T, H)):
            u = np.clip(np.asarray(self.backup(x), float).reshape(-1), self._input_low,
                        self._input_high)
            inputs.append(u)
            x = self.prior(x, u)
        inputs = np.asarray(inputs)
        return self.problem.join(inputs[:T], inputs[:H] if H else None, state)

    def _verify(self, state: NDArray[np.float64], theta: NDArray[np.float64],
                result: SolveResult) -> tuple[Plan | None, str]:
        """A plan from the result, if every margin holds and the solver succeeded (or, with
        ``accept_feasible_iterates``, left a finite iterate)."""
        usable = result.success or (self.config.accept_feasible_iterates
                                    and bool(np.isfinite(result.x).all()))
        if not usable:
            return None, result.status
        solution = self.problem.split(result.x)
        k = solution.k
        if solution.x0 is not None:
            state = solution.x0
            inside = self.config.initial_state_set.margins(state).min()
            if inside < 0:
                return None, f"initial state outside its set by {-inside:.3g}"
        centres, sets = self.problem.rollout(state, k, self.gains, theta)
        margins = self.problem.margins(centres, sets, k, self.gains)
        min_margin = float(margins["min"])
        if not np.isfinite(min_margin) or min_margin < 0.0:
            return None, f"constraint margin {min_margin:.3g} after {result.status}"
        zonotope = self.problem.kind == "zonotope"
        return Plan(x0=state.copy(), centres=centres, shapes=None if zonotope else sets, k=k,
                    gains=self.gains, min_margin=min_margin, perf_inputs=solution.perf_inputs,
                    generators=tuple(sets) if zonotope else None), result.status

    def _fallback(self, state: NDArray[np.float64], result: SolveResult, reason: str
                  ) -> NDArray[np.float64]:
        self._plan_age += 1
        plan = self.plan
        if plan is not None and self._plan_age < plan.horizon:
            u = plan.input(self._plan_age, state)
            clipped_u = np.clip(u, self._input_low, self._input_high)
            self.info = self._info(result, False, InputSource.SHIFTED, self._plan_age,
                                   np.nan, reason, clipped=not np.array_equal(u, clipped_u))
            return clipped_u
        self.plan, self._warm = None, None  # the backup acts: restart from its guess
        u = np.asarray(self.backup(state), float).reshape(-1)
        self.info = self._info(result, False, InputSource.BACKUP, -1, np.nan, reason)
        return u

    def _info(self, result: SolveResult, feasible: bool, source: InputSource, plan_step: int,
              min_margin: float, status: str, clipped: bool = False) -> StepInfo:
        return StepInfo(feasible=feasible, solver_success=result.success, status=status,
                        iterations=result.iterations, solve_time=result.solve_time,
                        source=source, plan_step=plan_step, min_margin=min_margin,
                        clipped=clipped, objective=result.f,
                        consecutive_failures=self._failures,
                        outside_constraints=self._outside)


class SafeMPC(TubeMPC):
    """SafeMPC: an outer-bound tube that ends in the safe set (Theorem 7).

    A :class:`TubeMPC` whose predictor is the configuration's ``tube``:
    :class:`safempc.EllipsoidalPredictor` ("ellipsoid", with the configuration's Lipschitz
    constants, ``beta``, eigenvalue bound and noise bound) or
    :class:`safempc.ZonotopePredictor` ("zonotope", with the Lipschitz constants, ``beta``
    and noise bound; the eigenvalue bound is only validated).

    Parameters
    ----------
    config : SafeMPCConfig
    prior, model, backup, solver
        As for :class:`TubeMPC`.

    Raises
    ------
    ParameterError
        ``config`` is not a :class:`SafeMPCConfig`, or ``config.safe_set`` does not lie
        in ``config.state_constraints`` (5.9).
    DimensionError
        The prior or the model does not fit the configuration.
    """

    def __init__(self, config: SafeMPCConfig, prior: PriorModel, model: ResidualModel,
                 backup: BackupController, solver: SolverFactory | None = None) -> None:
        if not isinstance(config, SafeMPCConfig):
            raise ParameterError("config must be a SafeMPCConfig")
        check_models(config, prior, model)
        options = {} if config.eigenvalue_bound is None else {
            "eigenvalue_bound": config.eigenvalue_bound}
        predictor_type = ZonotopePredictor if config.tube == "zonotope" \
            else EllipsoidalPredictor
        predictor = predictor_type(prior, model, config.lipschitz, config.beta,
                                   noise_shape=config.noise_shape,
                                   noise_box=config.noise_box,
                                   weights=config.remainder_weights, **options)
        super().__init__(config, prior, model, backup, predictor, solver)


def planning_gains(config: MPCConfig, prior: PriorModel, backup: BackupController
                   ) -> NDArray[np.float64]:
    """The gains a controller of ``config`` starts with, shape (T, n_u, n_x):
    ``config.feedback_gains``, or else the prior's LQR gain with the backup's weights
    (:func:`default_gain`) at every step."""
    if config.feedback_gains is not None:
        return config.feedback_gains
    return np.repeat(default_gain(prior, backup)[None], config.horizon, 0)


def check_models(config: MPCConfig, prior: PriorModel, model: ResidualModel) -> None:
    """Raise :class:`DimensionError` unless prior and model fit the configuration.

    Raises
    ------
    ParameterError
        ``config`` is not an :class:`MPCConfig`.
    """
    if not isinstance(config, MPCConfig):
        raise ParameterError("config must be a SafeMPCConfig or a CautiousMPCConfig")
    n_x, n_u = config.n_x, config.n_u
    if prior.n_x != n_x or prior.n_u != n_u:
        raise DimensionError(f"prior has (n_x, n_u) = ({prior.n_x}, {prior.n_u}), the "
                             f"config ({n_x}, {n_u})")
    if model.n_inputs != n_x + n_u or model.n_outputs != n_x:
        raise DimensionError(f"model maps {model.n_inputs} -> {model.n_outputs}, needs "
                             f"{n_x + n_u} -> {n_x}")
