"""What the planning objectives take beside their name: the performance trajectory of the
source's (5.12) and the quadratic tracking cost, as frozen, validated settings of
:class:`safempc.SafeMPCConfig` and :class:`safempc.CautiousMPCConfig`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from safempc.models._validation import (as_matrix, as_vector, check_count,
                                        check_symmetric_psd)
from safempc.models.exceptions import DimensionError, ParameterError

__all__ = ["PerformanceTrajectory", "TrackingCost"]


@dataclass(frozen=True)
class PerformanceTrajectory:
    """A performance trajectory planned beside the safety trajectory (5.12).

    Parameters
    ----------
    horizon : int
        Its length H >= 1.
    shared_inputs : int, default 1
        The number r >= 1 of first inputs it shares with the safety trajectory
        (r <= min(H, T)). Safety needs only r >= 1: the first input is always shared.
    deviation_weight : array_like, shape (n_x, n_x), optional
        ``Q_perf`` of the penalty ``(m_t - p_t)^T Q_perf (m_t - p_t)`` on the distance of
        its states from the safety centres (used by "exploration_performance"); symmetric
        positive semi-definite, default the identity.
    feedback : bool, default False
        Propagate it under the safety trajectory's feedback law ``u = K_t (m_t - p_t) +
        u_perf_t`` for the steps that overlap the safety trajectory, instead of pure
        feed-forward inputs.
    """

    horizon: int
    shared_inputs: int = 1
    deviation_weight: NDArray[np.float64] | None = None
    feedback: bool = False

    def __post_init__(self) -> None:
        check_count(self.horizon, "horizon")
        check_count(self.shared_inputs, "shared_inputs")
        if not 1 <= int(self.shared_inputs) <= int(self.horizon):
            raise ParameterError(f"shared_inputs must be in [1, horizon], got "
                                 f"{self.shared_inputs}")
        object.__setattr__(self, "horizon", int(self.horizon))
        object.__setattr__(self, "shared_inputs", int(self.shared_inputs))
        if self.deviation_weight is not None:
            weight = as_matrix(self.deviation_weight, "deviation_weight")
            check_symmetric_psd(weight, "deviation_weight")   # else it rewards drifting off
            object.__setattr__(self, "deviation_weight", 0.5 * (weight + weight.T))


@dataclass(frozen=True)
class TrackingCost:
    """Quadratic tracking cost ``sum_t (p_t - x*)^T Q (p_t - x*) + k_t^T R k_t`` plus the
    terminal ``(p_T - x*)^T P (p_T - x*)``, on the safety centres (or on the performance
    trajectory when one is planned).

    Parameters
    ----------
    state_weight : array_like, shape (n_x, n_x)
        Symmetric positive semi-definite, as are the other two weights.
    input_weight : array_like, shape (n_u, n_u)
    terminal_weight : array_like, shape (n_x, n_x), optional
        Default: ``state_weight``.
    target : array_like, shape (n_x,), optional
        Default: the origin. It is an NLP parameter and can be changed per step with
        :meth:`safempc.SafeMPC.set_target`.
    """

    state_weight: NDArray[np.float64]
    input_weight: NDArray[np.float64]
    terminal_weight: NDArray[np.float64] | None = None
    target: NDArray[np.float64] | None = None

    def __post_init__(self) -> None:
        Q = as_matrix(self.state_weight, "state_weight")
        n_x = Q.shape[0]
        R = as_matrix(self.input_weight, "input_weight")
        P = Q if self.terminal_weight is None else as_matrix(self.terminal_weight,
                                                            "terminal_weight", n_x, n_x)
        target = np.zeros(n_x) if self.target is None else as_vector(self.target, "target",
                                                                     n_x)
        for name, M in (("state_weight", Q), ("input_weight", R), ("terminal_weight", P)):
            if M.shape[0] != M.shape[1]:
                raise DimensionError(f"{name} must be square, got {M.shape}")
            # PSD: a negative direction rewards leaving the target. Stored as the symmetric
            # part (the same numbers for a symmetric weight; no eigenvalue clipping)
            check_symmetric_psd(M, name)
            object.__setattr__(self, name, 0.5 * (M + M.T))
        object.__setattr__(self, "target", target)
