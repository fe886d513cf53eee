"""The tube MPC nonlinear program (5.11)-(5.12), built once as a parametric CasADi graph.

Its layout is owned by three :class:`safempc.layout.BlockLayout` objects:

- decision variables ``w`` (:attr:`SafeMPCProblem.variables`): ``"k"``, the safety
  trajectory's feed-forward inputs ``k_0 .. k_{T-1}`` (single shooting over the tube
  predictor); ``"u_perf"``, with a performance trajectory, its free inputs
  ``u_perf_r .. u_perf_{H-1}`` (the first r are the shared ``k_t``); ``"x0"``, the initial
  state when it is optimised (empty otherwise); for a zonotope tube, ``"slack"``, the
  slack variables of its margins in the "slack" form
  (:meth:`ZonotopeTubeConstraints.n_slacks`; empty in the "smooth" form);
- constraint rows ``g`` (:attr:`SafeMPCProblem.rows`): the tube's ``"state"``,
  ``"input"`` and ``"terminal"`` blocks (:meth:`TubeConstraints.add_rows`, or
  :meth:`ZonotopeTubeConstraints.add_rows` for a zonotope tube: the same blocks, then
  its ``"slack"`` rows, empty in the default "smooth" form), then
  ``"terminal_invariance"`` (the rows of a :class:`safempc.TerminalInvariance`, ``steps``
  copies of the terminal rows, ``j = 1..steps`` in order; empty without one; they restrict
  plans and are not re-checked), ``"perf_input"`` and ``"initial_state"``;
- parameters ``p`` (:attr:`SafeMPCProblem.parameter_layout`): ``"x0"`` (empty when it is
  optimised), the residual model's parameter vector ``"theta"``, the feedback gains
  ``"K"``, the tracking ``"target"``, the predictor's remainder ``"constants"``, and an
  input ``"proposal"`` u_rl (n_u) with its weight ``"proposal_weight"`` W (n_u x n_u,
  column-major), which the "filter" objective ``||k_0 - u_rl||^2_W`` reads
  (:class:`safempc.SafetyFilter`). New data, a new state, new gains or a new proposal
  change these numbers only; the graph is never rebuilt.

The tube's kind follows the predictor (:func:`tube_kind`): an ellipsoid tube
(:class:`safempc.EllipsoidalPredictor`, :class:`safempc.CautiousPredictor`) has shape
matrices and the margins of :mod:`safempc.tightening`; a zonotope tube
(:class:`safempc.ZonotopePredictor`) has generator matrices and the smooth, sound
support-function margins of :mod:`safempc.zonotope_tightening` (each at most the exact
margin ``h - H c - sum_i |H g_i|``: by at most ``m eps`` in the "smooth" form, with
equality at the optimum in the "slack" form; the re-check of a plan uses the exact one).

The ``"constants"`` block holds, in :attr:`SafeMPCProblem.constant_names` order, the
constants of a predictor that offers them (``remainder_constants()`` and a
``constants=`` argument of ``rollout_with_std``, as :class:`safempc.ZonotopePredictor`
has), each ``(n_x, 1)``; the numbers are read from ``predictor.remainder_constants()`` at
every solve, so data-dependent constants change numbers only. A predictor without them
(the ellipsoid today) has an empty block: its graph is unchanged.
"""

from __future__ import annotations

import inspect
from dataclasses import dataclass
from typing import Any, Protocol, Sequence, Union

import casadi as ca
import numpy as np
from numpy.typing import NDArray

from safempc.models.dynamics import PriorModel
from safempc.models.exceptions import DimensionError, ParameterError
from safempc.models.noise import noise_ellipsoid, noise_half_widths
from safempc.models.residual import ResidualModel
from safempc.config import MPCConfig, SafeMPCConfig
from safempc.layout import BlockLayout
from safempc.objectives import TrajectorySymbols, build_objective
from safempc.tube_predictor import call_inline
from safempc.tightening import TubeConstraints
from safempc.zonotope_predictor import ZonotopePredictor
from safempc.zonotope_tightening import ZonotopeTubeConstraints, split_generators
from safempc.solvers import NLPProblem

__all__ = ["SafeMPCProblem", "Solution", "TubePredictor", "tube_kind"]

#: Numeric tube sets: shapes (T, n_x, n_x) of an ellipsoid tube, or the list of T
#: generator matrices (n_x, m_t) of a zonotope tube.
TubeSets = Union[NDArray[np.float64], list]


def tube_kind(predictor: Any) -> str:
    """``"zonotope"`` for a :class:`safempc.ZonotopePredictor`, else ``"ellipsoid"``."""
    return "zonotope" if isinstance(predictor, ZonotopePredictor) else "ellipsoid"


def _uses_constants(predictor: Any) -> bool:
    """Whether the predictor takes its remainder constants as arguments."""
    method = getattr(predictor, "rollout_with_std", None)
    return (callable(getattr(predictor, "remainder_constants", None)) and method is not None
            and "constants" in inspect.signature(method).parameters)


class TubePredictor(Protocol):
    """What the NLP and the controller need of a tube predictor
    (:class:`safempc.EllipsoidalPredictor`, :class:`safempc.CautiousPredictor`)."""

    @property
    def n_x(self) -> int: ...

    @property
    def n_u(self) -> int: ...

    @property
    def n_parameters(self) -> int: ...

    def rollout_with_std(self, x0: Any, k: Any, K: Sequence[Any], theta: Any
                         ) -> tuple[list[Any], list[Any], list[Any]]:
        """Centres, sets (shapes, or generators of a zonotope tube) and the model's std
        at the linearisation points, T each."""

    def rollout_function(self, horizon: int) -> ca.Function:
        """``(x0, k (n_u, T), K (n_u, n_x T), theta) -> (centres (n_x, T), shapes
        (n_x, n_x T))``."""


@dataclass(frozen=True)
class Solution:
    """A decision vector split into its parts.

    Attributes
    ----------
    k : ndarray, shape (T, n_u)
        Safety feed-forward inputs.
    perf_inputs : ndarray, shape (H, n_u), or None
        All performance inputs (the first r equal ``k[:r]``).
    x0 : ndarray, shape (n_x,), or None
        The initial state, when it is a decision variable.
    """

    k: NDArray[np.float64]
    perf_inputs: NDArray[np.float64] | None
    x0: NDArray[np.float64] | None = None


class SafeMPCProblem:
    """Build the NLP of one tube MPC configuration.

    Parameters
    ----------
    config : MPCConfig
        Its ``terminal_set`` (the safe set of a :class:`SafeMPCConfig`, None for the
        cautious baseline) constrains the last tube set (5.11e).
    prior : PriorModel
    model : ResidualModel
    predictor : TubePredictor

    Raises
    ------
    ParameterError
        The configuration asks for another tube (``config.tube``) than the predictor's.

    Attributes
    ----------
    variables, rows, parameter_layout : BlockLayout
        The layouts of ``w`` (with ``lbx``/``ubx``), ``g`` (with ``lbg``/``ubg``) and ``p``.
    kind : str
        ``"ellipsoid"`` or ``"zonotope"`` (:func:`tube_kind`).
    tube : TubeConstraints or ZonotopeTubeConstraints
    constant_names : tuple of str
        The predictor's remainder constants in the ``"constants"`` parameter block (each
        ``n_x`` entries); empty for a predictor without them.
    nlp : NLPProblem
    symbols : TrajectorySymbols
        For a zonotope tube, ``symbols.shapes`` holds the generator matrices
        ``G_1 .. G_T`` (n_x, m_t).
    """

    def __init__(self, config: MPCConfig, prior: PriorModel, model: ResidualModel,
                 predictor: TubePredictor) -> None:
        self.config = config
        self.predictor = predictor
        self.kind = tube_kind(predictor)
        wanted = getattr(config, "tube", self.kind)
        if wanted != self.kind:
            raise ParameterError(f"the configuration asks for tube={wanted!r}, the predictor "
                                 f"{type(predictor).__name__} gives a {self.kind} tube")
        weights = getattr(config, "remainder_weights", None)
        built = getattr(predictor, "weights", None)
        if weights is not None and built is not None and built != weights:
            raise ParameterError(f"the configuration asks for remainder_weights={weights!r}, "
                                 f"the predictor was built with weights={built!r}")
        _check_same_noise(config, predictor, self.kind)
        self.constant_names: tuple[str, ...] = (
            tuple(predictor.remainder_constants()) if _uses_constants(predictor) else ())
        n_x, n_u, T = config.n_x, config.n_u, config.horizon
        self.n_x, self.n_u, self.horizon = n_x, n_u, T
        self.n_theta = model.n_parameters
        perf = config.performance
        self.perf_horizon = perf.horizon if perf is not None else 0
        self.n_free_perf = (perf.horizon - perf.shared_inputs) if perf is not None else 0
        self.free_initial_state = config.initial_state_set is not None
        U, X0 = config.input_constraints, config.initial_state_set

        # ---- layouts: decision variables (with their bounds: the bounding box of U,
        # implied by u(R) in U and so exact-safe, and that of the initial-state set),
        # parameters, and constraint rows (below, with the tube).
        low, high = U.bounding_box()
        x_low, x_high = X0.bounding_box() if X0 is not None else (np.zeros(0), np.zeros(0))
        w_layout = BlockLayout()
        w_layout.add("k", n_u, steps=T, lower=low, upper=high)
        w_layout.add("u_perf", n_u, steps=self.n_free_perf, lower=low, upper=high)
        w_layout.add("x0", x_low.shape[0], lower=x_low, upper=x_high)
        # the tube's constraints; a zonotope's slack variables (empty unless "slack")
        self.generator_counts: list[int] = []
        n_slack = 0
        if self.kind == "zonotope":
            self.tube = ZonotopeTubeConstraints(
                config.state_constraints, U, config.terminal_set, n_x,
                form=getattr(config, "zonotope_margins", "smooth"))
            self.generator_counts = list(predictor.generator_counts(T))
            n_slack = self.tube.n_slacks(self.generator_counts)
            self.tube.add_variables(w_layout, self.generator_counts)
        else:
            self.tube = TubeConstraints(config.state_constraints, U, config.terminal_set, n_x)
        self.variables = w_layout
        p_layout = BlockLayout()
        p_layout.add("x0", 0 if self.free_initial_state else n_x)
        p_layout.add("theta", self.n_theta)
        p_layout.add("K", n_u * n_x, steps=T)
        p_layout.add("target", n_x)
        p_layout.add("constants", n_x * len(self.constant_names))
        p_layout.add("proposal", n_u)
        p_layout.add("proposal_weight", n_u * n_u)
        self.parameter_layout = p_layout

        # ---- symbols
        k = ca.MX.sym("k", n_u, T)
        v = ca.MX.sym("u_perf", n_u, self.n_free_perf)
        x0 = ca.MX.sym("x0", n_x)
        slack = ca.MX.sym("slack", n_slack)
        theta = ca.MX.sym("theta", self.n_theta)
        K_stack = ca.MX.sym("K", n_u, n_x * T)
        target = ca.MX.sym("target", n_x)
        constants = ca.MX.sym("constants", n_x * len(self.constant_names))
        proposal = ca.MX.sym("proposal", n_u)
        proposal_weight = ca.MX.sym("proposal_weight", n_u, n_u)
        gains = [K_stack[:, t * n_x:(t + 1) * n_x] for t in range(T)]

        # ---- safety trajectory (shapes: generator matrices for a zonotope tube)
        options = {} if not self.constant_names else {
            "constants": self._constant_columns(constants)}
        centres, shapes, std = predictor.rollout_with_std(x0, k, gains, theta, **options)
        residual = model.casadi_function()
        self._tube_function: ca.Function | None = None
        if self.kind == "zonotope":
            tube_inputs = [x0, k, K_stack, theta, constants]
            self._tube_function = ca.Function(
                "zonotope_tube", tube_inputs, [ca.hcat(centres), ca.hcat(shapes)],
                ["x0", "k", "K", "theta", "constants"], ["centres", "generators"])
            if self.generator_counts != [int(G.shape[1]) for G in shapes]:
                raise DimensionError("the predictor's generator_counts do not match its "
                                     "rollout")

        # ---- performance trajectory; its inputs beyond the shared ones must be
        # admissible inputs
        perf_states = perf_inputs = perf_std = None
        perf_rows: list[ca.MX] = []
        if perf is not None:
            perf_inputs = ca.horzcat(k[:, :perf.shared_inputs], v)
            perf_states, perf_std, applied = [x0], [], []
            for t in range(perf.horizon):
                m = perf_states[-1]
                u = perf_inputs[:, t]
                if perf.feedback and 0 < t < T:
                    u = gains[t] @ (m - centres[t - 1]) + u
                mean, sigma, _ = call_inline(residual, ca.vertcat(m, u), theta)
                perf_states.append(prior.symbolic(m, u) + mean)
                perf_std.append(sigma)
                applied.append(u)
            perf_rows = [ca.DM(U.h) - ca.mtimes(ca.DM(U.H), u)
                         for u in applied[perf.shared_inputs:]]

        # ---- constraint rows. Every tube constraint backs off by the margin tolerance,
        # so that a solution within Ipopt's tolerances still has non-negative exact
        # margins (re-checked); a free initial state must lie in its set.
        if self.kind == "zonotope":
            rows = self.tube.add_rows(BlockLayout(), T, lower=config.margin_tolerance,
                                      generator_counts=self.generator_counts)
            tube_parts = self.tube.symbolic_parts(centres, shapes, k, gains,
                                                  slack if n_slack else None)
        else:
            rows = self.tube.add_rows(BlockLayout(), T, lower=config.margin_tolerance)
            tube_parts = self.tube.symbolic_parts(centres, shapes, k, gains)
        invariance = getattr(config, "terminal_invariance", None)  # SafeMPC's only
        invariance_rows: list[ca.MX] = []
        invariance_margin = 0.0
        if invariance is not None and tube_parts["terminal"]:
            terminal_margin = tube_parts["terminal"][0]
            invariance_rows = [terminal_margin - ca.mtimes(ca.DM(M), centres[-1])
                               for M in invariance.row_matrices(config.terminal_set.H)]
            invariance_margin = invariance.margin
        # not stepped in time: its multipliers are kept on a shift
        rows.add("terminal_invariance", sum(row.shape[0] for row in invariance_rows),
                 lower=invariance_margin)
        rows.add("perf_input", U.n_rows, steps=self.n_free_perf, lower=0.0)
        rows.add("initial_state", X0.n_rows if X0 is not None else 0,
                 lower=config.margin_tolerance)
        self.rows = rows
        g = rows.vertcat({
            **tube_parts,
            "terminal_invariance": invariance_rows,
            "perf_input": perf_rows,
            "initial_state": [] if X0 is None else [ca.DM(X0.h) - ca.mtimes(ca.DM(X0.H),
                                                                             x0)]})

        deviation = None
        if perf is not None:
            deviation = ca.DM(np.eye(n_x) if perf.deviation_weight is None
                              else perf.deviation_weight)
        self.symbols = TrajectorySymbols(
            x0=x0, centres=centres, shapes=shapes, k=k, gains=gains, std=std,
            perf_states=perf_states, perf_inputs=perf_inputs, perf_std=perf_std,
            target=target, tracking=config.tracking, deviation_weight=deviation,
            proposal=proposal, proposal_weight=proposal_weight)
        f = build_objective(config, self.symbols)

        free_x0 = [x0] if self.free_initial_state else []
        w_parts = {"k": ca.vec(k), "u_perf": ca.vec(v), "x0": free_x0}
        if self.kind == "zonotope":
            w_parts["slack"] = [slack] if n_slack else []
        w = w_layout.vertcat(w_parts)
        p = p_layout.vertcat({"x0": [] if self.free_initial_state else [x0],
                              "theta": theta, "K": ca.vec(K_stack), "target": target,
                              "constants": [constants] if self.constant_names else [],
                              "proposal": proposal,
                              "proposal_weight": ca.vec(proposal_weight)})
        self.nlp = NLPProblem(x=w, p=p, f=f, g=g)
        if self.kind == "ellipsoid":
            self._rollout = predictor.rollout_function(T)

    def _constant_columns(self, stacked: ca.MX) -> dict[str, ca.MX]:
        """The ``"constants"`` symbol split into its named (n_x, 1) columns."""
        n_x = self.n_x
        return {name: stacked[i * n_x:(i + 1) * n_x]
                for i, name in enumerate(self.constant_names)}

    def constant_values(self) -> NDArray[np.float64]:
        """The predictor's remainder constants now, stacked in :attr:`constant_names`
        order, shape (n_x * len(constant_names),)."""
        if not self.constant_names:
            return np.zeros(0)
        values = self.predictor.remainder_constants()
        return np.concatenate([np.asarray(values[name], dtype=float).ravel()
                               for name in self.constant_names])

    @property
    def lbx(self) -> NDArray[np.float64]:
        """Lower bounds of ``w``, shape (n_w,)."""
        return self.variables.lower

    @property
    def ubx(self) -> NDArray[np.float64]:
        """Upper bounds of ``w``, shape (n_w,)."""
        return self.variables.upper

    @property
    def lbg(self) -> NDArray[np.float64]:
        """Lower bounds of ``g``, shape (n_g,)."""
        return self.rows.lower

    @property
    def ubg(self) -> NDArray[np.float64]:
        """Upper bounds of ``g``, shape (n_g,)."""
        return self.rows.upper

    # ---- numbers in and out ----------------------------------------------------------
    def parameters(self, x0: NDArray[np.float64], theta: NDArray[np.float64],
                   gains: NDArray[np.float64], target: NDArray[np.float64],
                   constants: NDArray[np.float64] | None = None,
                   proposal: NDArray[np.float64] | None = None,
                   proposal_weight: NDArray[np.float64] | None = None
                   ) -> NDArray[np.float64]:
        """The parameter vector for state ``x0`` (n_x,), model parameters ``theta``
        (n_theta,), gains (T, n_u, n_x), tracking target (n_x,), remainder constants
        (default :meth:`constant_values`), the input proposal (n_u,) (default zeros) and
        its weight (n_u, n_u) (default the identity). With a free initial state, ``x0``
        is not a parameter and is ignored."""
        K_steps = [np.asarray(G, dtype=float).ravel(order="F") for G in gains]
        n_u = self.n_u
        return self.parameter_layout.join({
            "x0": np.zeros(0) if self.free_initial_state else x0, "theta": theta,
            "K": np.concatenate(K_steps), "target": target,
            "constants": self.constant_values() if constants is None else constants,
            "proposal": np.zeros(n_u) if proposal is None else proposal,
            "proposal_weight": (np.eye(n_u) if proposal_weight is None
                                else np.asarray(proposal_weight, float).ravel(order="F"))})

    def rollout(self, x0: NDArray[np.float64], k: NDArray[np.float64],
                gains: NDArray[np.float64], theta: NDArray[np.float64],
                constants: NDArray[np.float64] | None = None
                ) -> tuple[NDArray[np.float64], TubeSets]:
        """The numeric tube of inputs ``k`` (T, n_u) from ``x0`` (n_x,) with gains
        (T, n_u, n_x), model parameters ``theta`` and (for a predictor that takes them)
        the remainder constants (default :meth:`constant_values`).

        Returns
        -------
        centres : ndarray, shape (T, n_x)
        sets : ndarray, shape (T, n_x, n_x), the shapes of an ellipsoid tube; or a list
            of T generator matrices, shape (n_x, m_t), of a zonotope tube.
        """
        n_x, T = self.n_x, self.horizon
        K_stack = np.hstack(list(gains))
        if self._tube_function is None:
            centres, shapes = self._rollout(x0, k.T, K_stack, theta)
            shapes = np.asarray(shapes).reshape(n_x, T, n_x).transpose(1, 0, 2)
            return np.asarray(centres).T, shapes
        constants = self.constant_values() if constants is None else constants
        centres, stacked = self._tube_function(x0, k.T, K_stack, theta, constants)
        return (np.asarray(centres).T,
                split_generators(np.asarray(stacked), self.generator_counts))

    def margins(self, centres: NDArray[np.float64], sets: TubeSets,
                k: NDArray[np.float64], gains: NDArray[np.float64]
                ) -> dict[str, NDArray[np.float64]]:
        """Exact numeric margins of a tube from :meth:`rollout` (centres (T, n_x)), in
        NumPy: (4.40)-(4.41) for ellipsoids, ``h - H c - sum_i |H g_i|`` for zonotopes.
        See :meth:`TubeConstraints.margins`."""
        if self.kind == "zonotope":
            return self.tube.margins(np.asarray(centres).T, list(sets), k.T,
                                     np.asarray(gains))
        return self.tube.margins(list(centres), list(sets), k.T, list(gains))

    def split(self, w: NDArray[np.float64]) -> Solution:
        """Split a decision vector into safety and performance inputs."""
        parts = self.variables.split(w)
        k = parts["k"]
        perf = None
        if self.config.performance is not None:
            r = self.config.performance.shared_inputs
            perf = np.vstack([k[:r], parts["u_perf"]])
        x0 = parts["x0"] if self.free_initial_state else None
        return Solution(k=k, perf_inputs=perf, x0=x0)

    def join(self, k: NDArray[np.float64], perf_inputs: NDArray[np.float64] | None = None,
             x0: NDArray[np.float64] | None = None) -> NDArray[np.float64]:
        """The decision vector of safety inputs ``k`` (T, n_u), performance inputs
        (H, n_u) (the shared first r rows of ``perf_inputs`` are ignored) and, with a
        free initial state, ``x0`` (n_x,) (default: zeros)."""
        parts = {"k": k}
        if self.config.performance is not None and perf_inputs is not None:
            parts["u_perf"] = np.asarray(perf_inputs, float)[
                self.config.performance.shared_inputs:]
        if self.free_initial_state and x0 is not None:
            parts["x0"] = x0
        return self.variables.join(parts)

    def shift(self, w: NDArray[np.float64], tail: NDArray[np.float64]) -> NDArray[np.float64]:
        """The decision vector shifted by one step, ``tail`` (n_u,) appended to both
        trajectories: the warm start for the next step. (The shared performance inputs
        are the safety inputs, so the free ones shift by one step on their own.)"""
        return self.variables.shift(w, {"k": tail, "u_perf": tail})

    def shift_bound_multipliers(self, lam_x: NDArray[np.float64]) -> NDArray[np.float64]:
        """Bound multipliers shifted as :meth:`shift` shifts ``w``, zeros for the new
        last step."""
        return self.variables.shift(lam_x)

    def shift_constraint_multipliers(self, lam_g: NDArray[np.float64]) -> NDArray[np.float64]:
        """Constraint multipliers shifted by one step (zeros for the new last step): the
        warm start that matches :meth:`shift`. The multipliers of a row block with a
        single step (e.g. the inputs at T = 1) are kept as they are."""
        return self.rows.shift(lam_g, keep_single_steps=True)


def _check_same_noise(config: MPCConfig, predictor: TubePredictor, kind: str) -> None:
    """Raise :class:`ParameterError` unless the noise set a SafeMPC configuration's bound
    (``noise_shape`` or ``noise_box``) gives its tube is the one the predictor adds (the
    box for a zonotope, the ellipsoid for an ellipsoid): a predictor built without it
    would drop the noise from the guarantee without a word."""
    if not isinstance(config, SafeMPCConfig) or not hasattr(predictor, "noise_box"):
        return
    shape, box = config.noise_shape, config.noise_box
    if kind == "zonotope":
        wanted, built = noise_half_widths(shape, box), predictor.noise_box
    else:
        wanted, built = noise_ellipsoid(shape, box), predictor.noise_shape
    if (wanted is None) != (built is None) or (
            wanted is not None and not np.array_equal(wanted, built)):
        given = "none" if wanted is None else ("noise_shape" if box is None else "noise_box")
        added = "none" if built is None else "a different one"
        raise ParameterError(f"the configuration's noise bound ({given}) is not the one "
                             f"the predictor adds ({added}): build the predictor with the "
                             "configuration's noise_shape or noise_box")
