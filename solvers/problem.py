"""The description of a parametric nonlinear program and the record of one solve.

A solver backend takes an :class:`NLPProblem` once (its CasADi graph) and then solves it
many times for new parameter values, bounds and warm starts, returning a
:class:`SolveResult` that never raises: a failure is a result with ``success=False``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol

import casadi as ca
import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = ["NLPProblem", "SolveResult", "NLPSolver", "SolverInputError"]


class SolverInputError(ValueError):
    """A solve was called with arrays of the wrong size or with non-finite entries.

    Raised for programming errors only; a numerical failure of the solver is reported
    as a :class:`SolveResult` with ``success=False`` instead.
    """


@dataclass(frozen=True)
class NLPProblem:
    """``min_x f(x, p)  s.t.  lbg <= g(x, p) <= ubg,  lbx <= x <= ubx``.

    Parameters
    ----------
    x : casadi.MX or casadi.SX, shape (n_x, 1)
        Decision variables (one column).
    p : casadi.MX or casadi.SX, shape (n_p, 1)
        Parameters: everything that changes between solves without changing the graph.
    f : casadi expression, scalar
        Objective (minimised).
    g : casadi expression, shape (n_g, 1)
        Constraint functions.
    """

    x: ca.MX | ca.SX
    p: ca.MX | ca.SX
    f: ca.MX | ca.SX
    g: ca.MX | ca.SX

    def __post_init__(self) -> None:
        for name in ("x", "p", "g"):
            value = getattr(self, name)
            if value.shape[1] != 1 and value.numel() > 0:
                raise SolverInputError(f"{name} must be a column, got shape {value.shape}")
        if self.f.numel() != 1:
            raise SolverInputError(f"f must be a scalar, got shape {self.f.shape}")

    @property
    def n_x(self) -> int:
        """Number of decision variables."""
        return int(self.x.numel())

    @property
    def n_p(self) -> int:
        """Number of parameters."""
        return int(self.p.numel())

    @property
    def n_g(self) -> int:
        """Number of constraint functions."""
        return int(self.g.numel())

    def as_dict(self) -> dict[str, ca.MX | ca.SX]:
        """The ``{'x', 'p', 'f', 'g'}`` dictionary that ``casadi.nlpsol`` takes."""
        return {"x": self.x, "p": self.p, "f": self.f, "g": self.g}


@dataclass(frozen=True)
class SolveResult:
    """The outcome of one solve.

    Attributes
    ----------
    success : bool
        The backend's own success flag (for Ipopt: ``stats()['success']``) and finite
        numbers in the solution. A caller must still check constraint margins itself.
    status : str
        The backend's return status, e.g. ``'Solve_Succeeded'``,
        ``'Maximum_Iterations_Exceeded'``, ``'Infeasible_Problem_Detected'``, or
        ``'exception: ...'`` / ``'non-finite solution'``.
    iterations : int
        Iterations taken (0 when the solver raised before iterating).
    solve_time : float
        Wall-clock seconds of the call.
    x : ndarray, shape (n_x,)
        The primal solution (NaN-filled when the solver raised).
    f : float
        Objective value.
    g : ndarray, shape (n_g,)
        Constraint values at ``x``.
    lam_x, lam_g : ndarray, shape (n_x,), (n_g,)
        Multipliers of the bounds and constraints, for warm starts.
    stats : dict
        The backend's own statistics (not compared).
    warm_started : bool
        Whether the solve started from given multipliers (a warm start).
    """

    success: bool
    status: str
    iterations: int
    solve_time: float
    x: NDArray[np.float64]
    f: float
    g: NDArray[np.float64]
    lam_x: NDArray[np.float64]
    lam_g: NDArray[np.float64]
    stats: dict = field(default_factory=dict, repr=False, compare=False)
    warm_started: bool = False


class NLPSolver(Protocol):
    """A backend that solves one :class:`NLPProblem` repeatedly.

    A solver may also have a ``real_time`` attribute: True tells a controller that it
    does real-time iterations, so that a failed step's iterate is the next step's warm
    start (:class:`.sqp.SQPSolver` has it; without it the controller goes by its
    configured backend's name).
    """

    problem: NLPProblem

    def solve(self, x0: ArrayLike, p: ArrayLike, lbx: ArrayLike, ubx: ArrayLike,
              lbg: ArrayLike, ubg: ArrayLike, lam_x0: ArrayLike | None = None,
              lam_g0: ArrayLike | None = None) -> SolveResult:
        """Solve for parameter ``p`` from the initial guess ``x0`` (and multipliers)."""
