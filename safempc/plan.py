"""A feasible SafeMPC plan and the per-step record of what the controller did."""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum
from typing import Union

import numpy as np
from numpy.typing import NDArray

from safempc.models.exceptions import ParameterError
from safempc.ellipsoid import Ellipsoid
from safempc.zonotope import Zonotope

__all__ = ["Plan", "InputSource", "StepInfo"]


#: One set of a plan's tube.
TubeSet = Union[Ellipsoid, Zonotope]


@dataclass(frozen=True)
class Plan:
    """A verified sequence of affine feedback laws ``u_t = K_t (x - p_t) + k_t`` whose
    confidence tube satisfies every constraint and ends in the safe set.

    The tube is either ellipsoids ``E(p_t, Q_t)`` (``shapes`` given) or zonotopes
    ``Z(p_t, G_t)`` (``generators`` given); :attr:`kind` says which, :attr:`tube` gives
    the sets as objects of either kind.

    Attributes
    ----------
    x0 : ndarray, shape (n_x,)
        The state the plan was made from (``p_0``).
    centres : ndarray, shape (T, n_x)
        Centres ``p_1 .. p_T``.
    shapes : ndarray, shape (T, n_x, n_x), or None
        Shapes ``Q_1 .. Q_T`` of an ellipsoid tube; None for a zonotope tube.
    k : ndarray, shape (T, n_u)
        Feed-forward inputs ``k_0 .. k_{T-1}``.
    gains : ndarray, shape (T, n_u, n_x)
        Gains ``K_0 .. K_{T-1}``.
    min_margin : float
        The smallest constraint margin of the tube, re-evaluated numerically.
    perf_inputs : ndarray, shape (H, n_u), or None
        The performance trajectory's inputs, if one was planned.
    generators : tuple of T ndarrays, shapes (n_x, m_t), or None
        Generator matrices ``G_1 .. G_T`` of a zonotope tube; None for an ellipsoid tube.

    Raises
    ------
    ParameterError
        Both or neither of ``shapes`` and ``generators`` given.
    """

    x0: NDArray[np.float64]
    centres: NDArray[np.float64]
    shapes: NDArray[np.float64] | None
    k: NDArray[np.float64]
    gains: NDArray[np.float64]
    min_margin: float
    perf_inputs: NDArray[np.float64] | None = None
    generators: tuple[NDArray[np.float64], ...] | None = None

    def __post_init__(self) -> None:
        if (self.shapes is None) == (self.generators is None):
            raise ParameterError("a plan needs exactly one of shapes (an ellipsoid tube) "
                                 "and generators (a zonotope tube)")
        if self.generators is not None:
            object.__setattr__(self, "generators", tuple(
                np.asarray(G, dtype=np.float64) for G in self.generators))

    @property
    def horizon(self) -> int:
        """The safety horizon T."""
        return int(self.k.shape[0])

    @property
    def kind(self) -> str:
        """``"ellipsoid"`` or ``"zonotope"``: the kind of tube."""
        return "ellipsoid" if self.generators is None else "zonotope"

    @property
    def tube(self) -> tuple[TubeSet, ...]:
        """The tube's sets ``R_1 .. R_T``: :class:`Ellipsoid` ``E(p_t, Q_t)`` or
        :class:`Zonotope` ``Z(p_t, G_t)`` objects."""
        if self.generators is None:
            return tuple(Ellipsoid(p, Q) for p, Q in zip(self.centres, self.shapes))
        return tuple(Zonotope(p, G) for p, G in zip(self.centres, self.generators))

    def half_widths(self) -> NDArray[np.float64]:
        """Half-widths of each set's interval hull (the smallest box around it), shape
        (T, n_x): ``sqrt(diag(Q_t))`` for an ellipsoid, ``sum_i |g_i|`` for a zonotope."""
        if self.generators is None:
            return np.sqrt(np.maximum(np.diagonal(self.shapes, axis1=1, axis2=2), 0.0))
        return np.stack([np.abs(G).sum(axis=1) for G in self.generators])

    def input(self, step: int, x: NDArray[np.float64]) -> NDArray[np.float64]:
        """The plan's input ``K_i (x - p_i) + k_i`` at step ``i`` (0 <= i < T) in state x."""
        if not 0 <= step < self.horizon:
            raise IndexError(f"plan step {step} outside 0..{self.horizon - 1}")
        if step == 0:
            return self.k[0] + self.gains[0] @ (x - self.x0)
        return self.k[step] + self.gains[step] @ (x - self.centres[step - 1])


class InputSource(str, Enum):
    """Where the applied input came from (Algorithm 3)."""

    PLAN = "plan"             #: the first input of a plan solved at this step
    SHIFTED = "shifted"       #: step i >= 1 of the last feasible plan
    BACKUP = "backup"         #: the backup controller

    def __str__(self) -> str:
        return self.value


@dataclass(frozen=True)
class StepInfo:
    """What happened in one call of ``step``.

    Attributes
    ----------
    feasible : bool
        A new plan was found: every margin of the solver's answer, re-evaluated
        numerically, is >= 0, and the solver succeeded or (with
        ``accept_feasible_iterates``) stopped at an iterate that passes that check.
    solver_success : bool
        The solver's own success flag.
    status : str
        The solver's return status (or the reason the plan was rejected).
    iterations : int
    solve_time : float
        Seconds spent in the solver.
    source : InputSource
        Which input was applied.
    plan_step : int
        With ``source == SHIFTED``: the step i of the last plan applied; else 0 or -1.
    min_margin : float
        Smallest re-evaluated constraint margin of the returned solution (NaN if none).
    clipped : bool
        The input was saturated to the input box (a shifted plan step outside its tube).
    objective : float
        The objective value of the returned solution (NaN if none).
    consecutive_failures : int
        Steps in a row, this one included, without a new plan (0 when this step planned).
    outside_constraints : bool
        The measured state lay outside the configuration's state constraints: the
        guarantee assumes it inside, and the plan (if any) starts from where it is.
    """

    feasible: bool
    solver_success: bool
    status: str
    iterations: int
    solve_time: float
    source: InputSource
    plan_step: int
    min_margin: float
    clipped: bool = False
    objective: float = float("nan")
    consecutive_failures: int = 0
    outside_constraints: bool = False
