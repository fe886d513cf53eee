"""The SafeMPC nonlinear program (5.11)-(5.12), built once as a parametric CasADi graph.

Decision variables ``w``: the safety trajectory's feed-forward inputs ``k_0 .. k_{T-1}``
(single shooting over the ellipsoidal predictor), then, with a performance trajectory,
its inputs ``u_perf_r .. u_perf_{H-1}`` (the first r are the shared ``k_t``).

Parameters ``p``: the current state ``x0``, the residual model's parameter vector
``theta``, the feedback gains ``K_0 .. K_{T-1}`` and the tracking target. New data, a new
state or new gains change these numbers only; the graph is never rebuilt.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np
from numpy.typing import NDArray

from safempc.models.dynamics import PriorModel
from safempc.models.residual import ResidualModel
from safempc.config import SafeMPCConfig
from safempc.objectives import TrajectorySymbols, build_objective
from safempc.predictor import EllipsoidalPredictor, call_inline
from safempc.tightening import TubeConstraints
from safempc.solvers import NLPProblem

__all__ = ["SafeMPCProblem", "Solution"]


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
    """Build the NLP of one SafeMPC configuration.

    Parameters
    ----------
    config : SafeMPCConfig
    prior : PriorModel
    model : ResidualModel
    predictor : EllipsoidalPredictor
        Or any predictor with its ``rollout`` interface (the cautious baseline's).
    terminal_set : bool, default True
        Constrain the last tube set to the safe set (5.11e).
    """

    def __init__(self, config: SafeMPCConfig, prior: PriorModel, model: ResidualModel,
                 predictor: EllipsoidalPredictor, terminal_set: bool = True) -> None:
        self.config = config
        self.predictor = predictor
        n_x, n_u, T = config.n_x, config.n_u, config.horizon
        self.n_x, self.n_u, self.horizon = n_x, n_u, T
        self.n_theta = model.n_parameters
        perf = config.performance
        self.perf_horizon = perf.horizon if perf is not None else 0
        self.n_free_perf = (perf.horizon - perf.shared_inputs) if perf is not None else 0
        self.free_initial_state = config.initial_state_set is not None

        # ---- symbols
        k = ca.MX.sym("k", n_u, T)
        v = ca.MX.sym("u_perf", n_u, self.n_free_perf)
        x0 = ca.MX.sym("x0", n_x)
        theta = ca.MX.sym("theta", self.n_theta)
        K_stack = ca.MX.sym("K", n_u, n_x * T)
        target = ca.MX.sym("target", n_x)
        gains = [K_stack[:, t * n_x:(t + 1) * n_x] for t in range(T)]

        # ---- safety trajectory
        centres, shapes, std = predictor.rollout_with_std(x0, k, gains, theta)
        residual = model.casadi_function()

        # ---- performance trajectory
        perf_states = perf_inputs = perf_std = None
        constraint_parts, lower_parts, upper_parts = [], [], []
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
            # The performance inputs beyond the shared ones must be admissible inputs.
            U = config.input_constraints
            for u in applied[perf.shared_inputs:]:
                constraint_parts.append(ca.DM(U.h) - ca.mtimes(ca.DM(U.H), u))
                lower_parts.append(np.zeros(U.n_rows))
                upper_parts.append(np.full(U.n_rows, np.inf))

        # ---- a free initial state must lie in its set
        if self.free_initial_state:
            X0 = config.initial_state_set
            constraint_parts.append(ca.DM(X0.h) - ca.mtimes(ca.DM(X0.H), x0))
            lower_parts.append(np.full(X0.n_rows, config.margin_tolerance))
            upper_parts.append(np.full(X0.n_rows, np.inf))

        # ---- tube constraints (5.11c-e)
        self.tube = TubeConstraints(config.state_constraints, config.input_constraints,
                                    config.safe_set if terminal_set else None, n_x)
        g_tube, lbg_tube, ubg_tube = self.tube.symbolic(centres, shapes, k, gains)
        # Back off from every tube constraint by the margin tolerance, so that a solution
        # within Ipopt's tolerances still has non-negative exact margins (re-checked).
        lbg_tube = np.asarray(lbg_tube, float) + config.margin_tolerance
        g = ca.vertcat(g_tube, *constraint_parts)
        self.lbg = np.concatenate([np.asarray(lbg_tube, float).ravel(), *lower_parts])
        self.ubg = np.concatenate([np.asarray(ubg_tube, float).ravel(), *upper_parts])
        # Row blocks of g, in order: (rows per step, number of steps); a block of steps
        # moves one step earlier when the plan is shifted.
        tube = self.tube
        n_state = 0 if tube.state is None else tube.state.n_rows
        self._row_blocks = [
            (n_state, (T - 1) if tube.terminal is not None else T),
            (config.input_constraints.n_rows, T),
            (0 if tube.terminal is None else tube.terminal.n_rows, 1),
            (config.input_constraints.n_rows, self.n_free_perf),
            (config.initial_state_set.n_rows if self.free_initial_state else 0, 1),
        ]
        assert sum(r * n for r, n in self._row_blocks) == self.lbg.shape[0]

        deviation = None
        if perf is not None:
            deviation = ca.DM(np.eye(n_x) if perf.deviation_weight is None
                              else perf.deviation_weight)
        self.symbols = TrajectorySymbols(
            x0=x0, centres=centres, shapes=shapes, k=k, gains=gains, std=std,
            perf_states=perf_states, perf_inputs=perf_inputs, perf_std=perf_std,
            target=target, tracking=config.tracking, deviation_weight=deviation)
        f = build_objective(config, self.symbols)

        if self.free_initial_state:
            w = ca.vertcat(ca.vec(k), ca.vec(v), x0)
            p = ca.vertcat(theta, ca.vec(K_stack), target)
        else:
            w = ca.vertcat(ca.vec(k), ca.vec(v))
            p = ca.vertcat(x0, theta, ca.vec(K_stack), target)
        self.nlp = NLPProblem(x=w, p=p, f=f, g=g)

        # ---- bounds on w: the bounding box of U (implied by u(R) in U, so exact-safe),
        # and that of the initial-state set.
        low, high = config.input_constraints.bounding_box()
        n_inputs = T + self.n_free_perf
        self.lbx, self.ubx = np.tile(low, n_inputs), np.tile(high, n_inputs)
        if self.free_initial_state:
            x_low, x_high = config.initial_state_set.bounding_box()
            self.lbx = np.concatenate([self.lbx, x_low])
            self.ubx = np.concatenate([self.ubx, x_high])

    # ---- numbers in and out ----------------------------------------------------------
    def parameters(self, x0: NDArray[np.float64], theta: NDArray[np.float64],
                   gains: NDArray[np.float64], target: NDArray[np.float64]
                   ) -> NDArray[np.float64]:
        """The parameter vector for state ``x0`` (n_x,), model parameters ``theta``,
        gains (T, n_u, n_x) and tracking target (n_x,). With a free initial state,
        ``x0`` is not a parameter and is ignored."""
        K_stack = np.hstack(list(gains))  # (n_u, n_x * T)
        parts = [theta, K_stack.ravel(order="F"), target]
        return np.concatenate(parts if self.free_initial_state else [x0, *parts])

    def split(self, w: NDArray[np.float64]) -> Solution:
        """Split a decision vector into safety and performance inputs."""
        n_u, T = self.n_u, self.horizon
        w = np.asarray(w, dtype=float)
        k = w[:n_u * T].reshape(T, n_u)
        end = n_u * (T + self.n_free_perf)
        perf = None
        if self.config.performance is not None:
            r = self.config.performance.shared_inputs
            perf = np.vstack([k[:r], w[n_u * T:end].reshape(self.n_free_perf, n_u)])
        x0 = w[end:end + self.n_x].copy() if self.free_initial_state else None
        return Solution(k=k, perf_inputs=perf, x0=x0)

    def join(self, k: NDArray[np.float64], perf_inputs: NDArray[np.float64] | None = None,
             x0: NDArray[np.float64] | None = None) -> NDArray[np.float64]:
        """The decision vector of safety inputs ``k`` (T, n_u), performance inputs
        (H, n_u) (the shared first r rows of ``perf_inputs`` are ignored) and, with a
        free initial state, ``x0`` (n_x,) (default: zeros)."""
        parts = [np.asarray(k, float).reshape(-1)]
        if self.config.performance is not None:
            r = self.config.performance.shared_inputs
            if perf_inputs is None:
                perf_inputs = np.zeros((self.perf_horizon, self.n_u))
            parts.append(np.asarray(perf_inputs, float)[r:].reshape(-1))
        if self.free_initial_state:
            parts.append(np.zeros(self.n_x) if x0 is None else np.asarray(x0, float))
        return np.concatenate(parts)

    def shift_constraint_multipliers(self, lam_g: NDArray[np.float64]) -> NDArray[np.float64]:
        """Constraint multipliers shifted by one step (zeros for the new last step): the
        warm start that matches :meth:`shift`."""
        out, start = [], 0
        for rows, steps in self._row_blocks:
            block = np.asarray(lam_g[start:start + rows * steps]).reshape(steps, rows)
            start += rows * steps
            if steps > 1:
                block = np.vstack([block[1:], np.zeros((1, rows))])
            out.append(block.reshape(-1))
        return np.concatenate(out)

    def shift(self, w: NDArray[np.float64], tail: NDArray[np.float64]) -> NDArray[np.float64]:
        """The decision vector shifted by one step, ``tail`` (n_u,) appended to both
        trajectories: the warm start for the next step."""
        sol = self.split(w)
        k = np.vstack([sol.k[1:], tail[None]])
        perf = None if sol.perf_inputs is None else np.vstack([sol.perf_inputs[1:], tail[None]])
        return self.join(k, perf, sol.x0)

