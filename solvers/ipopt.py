"""Ipopt through ``casadi.nlpsol``: built once, solved many times, failures as results."""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace
from typing import Any, Mapping

import casadi as ca
import numpy as np
from numpy.typing import ArrayLike, NDArray

from .functions import jit_options, jit_working_directory
from .interrupts import signals_reraised
from .problem import NLPProblem, SolveResult, SolverInputError

__all__ = ["IpoptOptions", "IpoptSolver"]


@dataclass(frozen=True)
class IpoptOptions:
    """Ipopt settings with real-time defaults.

    Parameters
    ----------
    max_iter : int, default 100
        Iteration cap of one solve.
    max_cpu_time : float, default 1.0
        CPU-time cap of one solve, in seconds, for real-time use. A solve that reaches it
        ends where the machine's load put it, so its result depends on that load;
        ``math.inf`` removes the cap, and ``max_iter`` alone then ends a solve, which makes
        results reproducible (the experiments do this).
    tol : float, default 1e-6
        Ipopt's overall convergence tolerance.
    constr_viol_tol : float, default 1e-8
        Constraint-violation tolerance. Kept tight: the caller re-checks every margin,
        and a plan that violates the tube constraints by Ipopt's default 1e-4 is unsafe.
    exact_hessian : bool, default True
        Exact Hessian of the Lagrangian (``False`` selects L-BFGS, which does not converge
        on the cart-pole GP problem here).
    warm_start : bool, default True
        When multipliers are passed to :meth:`IpoptSolver.solve`, start from them with
        Ipopt's warm-start options (``warm_start_init_point``, a small ``mu_init``, small
        bound pushes). Shifting only the primal guess does not reduce the iteration count.
    warm_mu_init : float, default 1e-4
        Initial barrier parameter of a warm-started solve.
    linear_solver : str, default "mumps"
    print_level : int, default 0
    record_time : bool, default False
        Record CasADi's per-function timers (``t_wall_nlp_hess_l``, ``t_wall_nlp_jac_g``,
        ``t_wall_total``, ...) in :attr:`SolveResult.stats`, for benchmarks.
    jit : bool, default False
        JIT-compile every function Ipopt evaluates with the system's C compiler
        (:func:`.functions.jit_options`); the compile runs once per solver object, when
        the solver is built (the cold and the warm-start solver compile separately).
    extra : mapping, optional
        Further Ipopt options by name (without the ``ipopt.`` prefix).
    """

    max_iter: int = 100
    max_cpu_time: float = 1.0
    tol: float = 1e-6
    constr_viol_tol: float = 1e-8
    exact_hessian: bool = True
    warm_start: bool = True
    warm_mu_init: float = 1e-4
    linear_solver: str = "mumps"
    print_level: int = 0
    record_time: bool = False
    jit: bool = False
    extra: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not (isinstance(self.max_iter, (int, np.integer))
                and not isinstance(self.max_iter, bool) and self.max_iter >= 1):
            raise SolverInputError(f"max_iter must be an integer >= 1, got {self.max_iter!r}")
        if self.max_cpu_time != math.inf:  # math.inf: no CPU-time cap
            _check_positive("max_cpu_time", self.max_cpu_time, "a positive number or math.inf")
        for name in ("tol", "constr_viol_tol", "warm_mu_init"):
            _check_positive(name, getattr(self, name), "a positive number")
        for name in ("exact_hessian", "warm_start", "record_time", "jit"):
            if not isinstance(getattr(self, name), bool):
                raise SolverInputError(f"{name} must be True or False, "
                                       f"got {getattr(self, name)!r}")
        object.__setattr__(self, "extra", dict(self.extra))

    def casadi_options(self, warm: bool) -> dict[str, Any]:
        """The option dictionary for ``casadi.nlpsol`` (cold or warm-start variant)."""
        ipopt: dict[str, Any] = {
            "max_iter": int(self.max_iter),
            "tol": float(self.tol),
            "constr_viol_tol": float(self.constr_viol_tol),
            "print_level": int(self.print_level),
            "sb": "yes",
            "linear_solver": self.linear_solver,
            "hessian_approximation": "exact" if self.exact_hessian else "limited-memory",
        }
        if math.isfinite(self.max_cpu_time):
            ipopt["max_cpu_time"] = float(self.max_cpu_time)
        if warm:
            ipopt.update({
                "warm_start_init_point": "yes",
                "mu_init": float(self.warm_mu_init),
                "mu_strategy": "adaptive",
                "warm_start_bound_push": 1e-9,
                "warm_start_bound_frac": 1e-9,
                "warm_start_slack_bound_push": 1e-9,
                "warm_start_slack_bound_frac": 1e-9,
                "warm_start_mult_bound_push": 1e-9,
            })
        ipopt.update(self.extra)
        options = {"ipopt": ipopt, "print_time": False, "record_time": bool(self.record_time),
                   "error_on_fail": False}
        return {**options, **jit_options()} if self.jit else options


def _check_positive(name: str, value: Any, expected: str) -> None:
    number = isinstance(value, (int, float)) and not isinstance(value, bool)
    if not (number and math.isfinite(value) and value > 0):
        raise SolverInputError(f"{name} must be {expected}, got {value!r}")


class IpoptSolver:
    """Solve one parametric NLP repeatedly with Ipopt.

    The CasADi solver objects are created once here (one for cold starts, one for
    warm starts with multipliers); :meth:`solve` only passes numbers.

    Parameters
    ----------
    problem : NLPProblem
    options : IpoptOptions, optional
    """

    #: Not a real-time iteration: a failed solve's iterate is no warm start.
    real_time = False

    def __init__(self, problem: NLPProblem, options: IpoptOptions | None = None) -> None:
        self.problem = problem
        self.options = options or IpoptOptions()
        nlp = problem.as_dict()
        with jit_working_directory(self.options.jit):  # nlpsol's JIT source lands there
            self._cold = ca.nlpsol("safempc_cold", "ipopt", nlp,
                                   self.options.casadi_options(False))
            self._warm = (ca.nlpsol("safempc_warm", "ipopt", nlp,
                                    self.options.casadi_options(True))
                          if self.options.warm_start else None)
        self.n_solves = 0

    def solve(self, x0: ArrayLike, p: ArrayLike, lbx: ArrayLike, ubx: ArrayLike,
              lbg: ArrayLike, ubg: ArrayLike, lam_x0: ArrayLike | None = None,
              lam_g0: ArrayLike | None = None) -> SolveResult:
        """Solve from ``x0`` for parameter ``p``.

        Parameters
        ----------
        x0, lbx, ubx : array_like, shape (n_x,)
        p : array_like, shape (n_p,)
        lbg, ubg : array_like, shape (n_g,)
        lam_x0, lam_g0 : array_like, shape (n_x,), (n_g,), optional
            Multipliers of a previous solution; given both, the warm-start solver is used.

        Returns
        -------
        SolveResult
            Never raises for a numerical failure: an exception inside Ipopt or a
            non-finite solution is a result with ``success=False``.

        Raises
        ------
        KeyboardInterrupt
            Ctrl-C during the solve (more generally, what a Python SIGINT or SIGTERM
            handler raised during it; see :mod:`safempc.solvers.interrupts`), which CasADi would
            otherwise turn into a failed solve.
        """
        prob = self.problem
        args = {
            "x0": _vector(x0, "x0", prob.n_x),
            "p": _vector(p, "p", prob.n_p),
            "lbx": _vector(lbx, "lbx", prob.n_x, allow_inf=True),
            "ubx": _vector(ubx, "ubx", prob.n_x, allow_inf=True),
            "lbg": _vector(lbg, "lbg", prob.n_g, allow_inf=True),
            "ubg": _vector(ubg, "ubg", prob.n_g, allow_inf=True),
        }
        solver = self._cold
        if self._warm is not None and lam_x0 is not None and lam_g0 is not None:
            args["lam_x0"] = _vector(lam_x0, "lam_x0", prob.n_x)
            args["lam_g0"] = _vector(lam_g0, "lam_g0", prob.n_g)
            solver = self._warm
        self.n_solves += 1
        start = time.perf_counter()
        try:
            # CasADi turns Ctrl-C inside Ipopt into a failed solve (or an exception in its
            # place); signals_reraised raises the KeyboardInterrupt, which passes below.
            with signals_reraised():
                out = solver(**args)
                elapsed = time.perf_counter() - start
                # The conversions stay in the block: a signal that lands inside one of
                # CasADi's __array__ calls surfaces as a SystemError, not as itself.
                stats = solver.stats()
                x, g = _flat(out["x"]), _flat(out["g"])
                result_f = float(out["f"])
                lam_x, lam_g = _flat(out["lam_x"]), _flat(out["lam_g"])
        except Exception as error:  # noqa: BLE001 - any solver failure is a result
            elapsed = time.perf_counter() - start
            return replace(_failed(prob, f"exception: {error}", elapsed),
                           warm_started=solver is self._warm)
        success = bool(stats.get("success", False))
        status = str(stats.get("return_status", "unknown"))
        if not (np.all(np.isfinite(x)) and np.isfinite(result_f) and np.all(np.isfinite(g))):
            success, status = False, "non-finite solution"
        return SolveResult(success=success, status=status,
                           iterations=int(stats.get("iter_count", 0)), solve_time=elapsed,
                           x=x, f=result_f, g=g, lam_x=lam_x, lam_g=lam_g, stats=stats,
                           warm_started=solver is self._warm)


def _vector(value: ArrayLike, name: str, length: int, allow_inf: bool = False
            ) -> NDArray[np.float64]:
    array = np.asarray(value, dtype=np.float64).reshape(-1)
    if array.shape[0] != length:
        raise SolverInputError(f"{name} must have length {length}, got {array.shape[0]}")
    bad = np.isnan(array) if allow_inf else ~np.isfinite(array)
    if np.any(bad):
        raise SolverInputError(f"{name} must be finite (bounds may be infinite), "
                               f"got non-finite entries")
    return array


def _flat(value: Any) -> NDArray[np.float64]:
    return np.asarray(ca.DM(value), dtype=np.float64).reshape(-1)


def _failed(problem: NLPProblem, status: str, elapsed: float) -> SolveResult:
    nan = np.full
    return SolveResult(success=False, status=status, iterations=0, solve_time=elapsed,
                       x=nan(problem.n_x, np.nan), f=float("nan"), g=nan(problem.n_g, np.nan),
                       lam_x=np.zeros(problem.n_x), lam_g=np.zeros(problem.n_g))
