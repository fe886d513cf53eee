"""Objectives of the SafeMPC problem, written on named symbolic trajectory quantities.

Every objective is a function of :class:`TrajectorySymbols` returning a CasADi scalar to
MINIMISE (exploration objectives return the negative of what they maximise). A user
objective has the same signature.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import casadi as ca

from safempc.models.exceptions import ParameterError
from safempc.config import MPCConfig, TrackingCost

__all__ = ["TrajectorySymbols", "build_objective", "exploration", "initial_std",
           "exploration_performance", "tracking", "proposal_distance"]


@dataclass(frozen=True)
class TrajectorySymbols:
    """The symbolic quantities of one SafeMPC problem, for writing objectives.

    Attributes
    ----------
    x0 : MX, shape (n_x, 1)
        The current state (a parameter, or a decision variable when the initial state is
        optimised).
    centres : list of MX, each (n_x, 1)
        Safety-trajectory centres p_1 .. p_T.
    shapes : list of MX, each (n_x, n_x)
        Safety-trajectory shape matrices Q_1 .. Q_T.
    k : MX, shape (n_u, T)
        Feed-forward inputs k_0 .. k_{T-1}; k_0 is the input applied now.
    gains : list of MX, each (n_u, n_x)
        Feedback gains K_0 .. K_{T-1} (parameters).
    std : list of MX, each (n_x, 1)
        Residual-model std at the linearisation points (p_t, k_t), t = 0 .. T-1 (p_0 = x0).
    perf_states : list of MX or None
        Performance-trajectory states m_0 = x0, m_1 .. m_H.
    perf_inputs : MX, shape (n_u, H), or None
        Performance-trajectory inputs (the first r are k_0 .. k_{r-1}).
    perf_std : list of MX or None
        Residual-model std at (m_t, u_perf_t), t = 0 .. H-1.
    target : MX, shape (n_x, 1)
        The tracking target (a parameter).
    tracking : TrackingCost or None
        The configured tracking weights.
    deviation_weight : MX or DM, shape (n_x, n_x), or None
        The performance trajectory's deviation weight Q_perf.
    proposal : MX, shape (n_u, 1), or None
        An input proposed from outside (a policy's action, for :class:`safempc.SafetyFilter`;
        a parameter, set with :meth:`safempc.TubeMPC.set_proposal`).
    proposal_weight : MX, shape (n_u, n_u), or None
        The weight W of the distance to the proposal (a parameter).
    """

    x0: ca.MX
    centres: list
    shapes: list
    k: ca.MX
    gains: list
    std: list
    perf_states: list | None
    perf_inputs: ca.MX | None
    perf_std: list | None
    target: ca.MX
    tracking: TrackingCost | None
    deviation_weight: ca.DM | None
    proposal: ca.MX | None = None
    proposal_weight: ca.MX | None = None


def exploration(s: TrajectorySymbols) -> ca.MX:
    """Minus the summed residual std along the safety trajectory (5.14, summed over t)."""
    return -ca.sum1(ca.vertcat(*s.std))


def initial_std(s: TrajectorySymbols) -> ca.MX:
    """Minus ``||sigma(x0, u0)||_2`` (5.14): the most informative first sample."""
    return -ca.sqrt(ca.sumsqr(s.std[0]) + _EPS_NORM)


#: Added under the square root of the std norm (smooth where the std vanishes).
_EPS_NORM = 1e-16


def exploration_performance(s: TrajectorySymbols) -> ca.MX:
    """Minus the summed std along the performance trajectory, plus the penalty
    ``sum_t (m_t - p_t)^T Q_perf (m_t - p_t)`` for the steps both trajectories have."""
    if s.perf_std is None or s.perf_states is None:
        raise ParameterError("exploration_performance needs a performance trajectory")
    value = -ca.sum1(ca.vertcat(*s.perf_std))
    overlap = min(len(s.centres), len(s.perf_states) - 1)
    for t in range(overlap):
        deviation = s.perf_states[t + 1] - s.centres[t]
        value = value + ca.bilin(s.deviation_weight, deviation, deviation)
    return value


def tracking(s: TrajectorySymbols) -> ca.MX:
    """Quadratic tracking of ``target`` on the performance trajectory if one is planned,
    else on the safety centres, with the terminal weight on the last state."""
    cost = s.tracking
    if cost is None:
        raise ParameterError("tracking needs a TrackingCost")
    Q, R, P = (ca.DM(cost.state_weight), ca.DM(cost.input_weight),
               ca.DM(cost.terminal_weight))
    if s.perf_states is not None and s.perf_inputs is not None:
        states, inputs = s.perf_states, s.perf_inputs
    else:
        states, inputs = [s.x0, *s.centres], s.k
    value = 0
    for t in range(inputs.shape[1]):
        error = states[t] - s.target
        value = value + ca.bilin(Q, error, error) + ca.bilin(R, inputs[:, t], inputs[:, t])
    terminal = states[-1] - s.target
    return value + ca.bilin(P, terminal, terminal)


def proposal_distance(s: TrajectorySymbols) -> ca.MX:
    """``(k_0 - u_rl)^T W (k_0 - u_rl)``: the distance of the input applied now from the
    proposal ``u_rl`` (the safety filter's objective; at the measured state the affine law
    gives ``u_0 = K_0 (x0 - p_0) + k_0 = k_0``)."""
    if s.proposal is None or s.proposal_weight is None:
        raise ParameterError("the filter objective needs the proposal parameters")
    deviation = s.k[:, 0] - s.proposal
    return ca.bilin(s.proposal_weight, deviation, deviation)


_BY_NAME: dict[str, Callable[[TrajectorySymbols], ca.MX]] = {
    "exploration": exploration,
    "initial_std": initial_std,
    "exploration_performance": exploration_performance,
    "tracking": tracking,
    "filter": proposal_distance,
}


def build_objective(config: MPCConfig, symbols: TrajectorySymbols) -> ca.MX:
    """The configured objective as a CasADi scalar to minimise."""
    function = _BY_NAME[config.objective] if isinstance(config.objective, str) \
        else config.objective
    value = function(symbols)
    value = ca.MX(value) if not isinstance(value, ca.MX) else value
    if value.numel() != 1:
        raise ParameterError(f"the objective must return a scalar, got shape {value.shape}")
    return value
