"""SQP with OSQP subproblems: built once, solved many times, failures as results.

Each iteration at ``(x, lam_g)`` solves the QP of :mod:`.qp`

    min_d 1/2 d' P d + grad_f' d   s.t.  lbg - g <= J_g d <= ubg - g,  lbx - x <= d <= ubx - x,

with ``P`` the exact Lagrangian Hessian ``hess_x(f + lam_g' g)`` made positive definite
(:class:`.qp.HessianConvexifier`). Its multipliers ``y = [y_g; y_x]`` are the new
multiplier estimates. The step is globalised by backtracking on the l1 merit function
``phi(x) = f(x) + mu * ||violation of lbg <= g(x) <= ubg||_1`` (Nocedal and Wright,
Algorithm 18.3) with ``mu`` raised to ``1.1 ||y_g||_inf`` whenever it is below it, so the
QP step is a descent direction of ``phi``; iterates are clipped to the variable bounds.
The solve ends when the KKT residuals at the current point pass the tolerances:
constraint violation ``<= constr_viol_tol`` and both stationarity
``||grad_f + J_g' lam_g + lam_x||_inf`` and complementarity ``<= tol * s_d`` (Ipopt's
scaling ``s_d = max(1, ||lam||_1 / (100 (n_g + n_x)))``).

Multipliers follow CasADi's (and Ipopt's) convention, so a result's ``lam_x``/``lam_g`` can
be passed back as a warm start: ``grad_f + J_g' lam_g + lam_x = 0``, positive where an upper
bound is active, negative where a lower one is.

Real-time iteration (``real_time=True``, the default when ``max_iter == 1``): at most
``max_iter`` full (undamped) steps from the given warm start, as in Diehl's RTI scheme; the
result is a success only when the returned point satisfies every constraint to
``constr_viol_tol`` (status ``'Feasible_Point_Found'``, or ``'Solve_Succeeded'`` when the
KKT test passed at an iterate before the last). The last step's point is evaluated without
derivatives, since only its feasibility is decided there (its stationarity and
complementarity are reported as NaN); that saves one constraint Jacobian per step. A full step that violates the constraints can be followed by up
to ``corrections`` second-order corrections (Nocedal and Wright, Section 18.3): the QP
solved again with the same matrices and its constraint bounds shifted by the linearisation
error ``g(x + d) - g(x) - J_g d`` at the trial point, from ``x``; each costs one evaluation
of ``f`` and ``g`` and one OSQP solve that reuses the factorisation. A correction changes
where the step lands, not what a success means: the returned point is still checked
against every constraint.

Not covered: a QP whose linearised constraints are inconsistent ends the solve as
``'Infeasible_Problem_Detected'`` (no elastic mode), even where the NLP is feasible; there
is no second-order correction, so the Maratos effect can cost extra iterations on
strongly curved constraints.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np
from numpy.typing import ArrayLike, NDArray

from .functions import BufferedFunction, jitted
from .interrupts import signals_reraised
from .ipopt import _vector
from .problem import NLPProblem, SolveResult, SolverInputError
from .qp import REGULARISATIONS, ConvexQP, HessianConvexifier, ccs_indices

__all__ = ["SQPOptions", "SQPSolver"]

Array = NDArray[np.float64]


@dataclass(frozen=True)
class SQPOptions:
    """Settings of :class:`SQPSolver`.

    Parameters
    ----------
    max_iter : int, default 50
        SQP iterations (QPs) per solve; 1 is the real-time iteration.
    tol : float, default 1e-6
        Stationarity and complementarity tolerance (scaled as Ipopt's ``tol``).
    constr_viol_tol : float, default 1e-8
        Constraint-violation tolerance, also the feasibility test of a real-time step.
    real_time : bool or None, default None
        Real-time iteration mode (full steps, success = feasible). ``None``: on exactly when
        ``max_iter == 1``.
    regularisation : {"mirror", "project"}, default "mirror"
        Eigenvalue modification of the Hessian components (see :mod:`.qp`).
    min_eigenvalue : float, default 1e-6
        Smallest eigenvalue of the QP Hessian.
    max_block : int, default 64
        Largest Hessian component modified through a dense eigendecomposition; larger ones
        get a Gershgorin diagonal shift.
    line_search : bool, default True
        Backtracking on the l1 merit function (not used in real-time mode).
    armijo : float, default 1e-4
        Sufficient-decrease constant of the line search.
    backtrack : float, default 0.5
        Step reduction per rejected trial.
    min_step : float, default 1e-8
        Smallest step length before the line search gives up.
    qp_eps : float, default 1e-6
        OSQP's ``eps_abs`` and ``eps_rel``; polishing then refines the solution.
    qp_max_iter : int, default 4000
        OSQP iterations per QP.
    qp_polish : bool, default True
        OSQP's solution polishing (an active-set refinement to high accuracy).
    expand : bool, default False
        Expand the derivative functions to CasADi SX (faster evaluation for scalar-heavy
        graphs, a larger build; fails for graphs with MX-only operations).
    corrections : int, default 0
        Second-order corrections after an infeasible full step, in real-time mode (see the
        module docstring); 0: none.
    jit : bool, default False
        JIT-compile the derivative functions with the system's C compiler
        (:func:`.functions.jit_options`); the compile runs once, when the solver is built.
    """

    max_iter: int = 50
    tol: float = 1e-6
    constr_viol_tol: float = 1e-8
    real_time: bool | None = None
    regularisation: str = "mirror"
    min_eigenvalue: float = 1e-6
    max_block: int = 64
    line_search: bool = True
    armijo: float = 1e-4
    backtrack: float = 0.5
    min_step: float = 1e-8
    qp_eps: float = 1e-6
    qp_max_iter: int = 4000
    qp_polish: bool = True
    expand: bool = False
    corrections: int = 0
    jit: bool = False

    def __post_init__(self) -> None:
        for name in ("max_iter", "max_block", "qp_max_iter"):
            value = getattr(self, name)
            if not (isinstance(value, (int, np.integer)) and not isinstance(value, bool)
                    and value >= 1):
                raise SolverInputError(f"{name} must be an integer >= 1, got {value!r}")
        for name in ("tol", "constr_viol_tol", "min_eigenvalue", "armijo", "min_step",
                     "qp_eps"):
            value = getattr(self, name)
            number = isinstance(value, (int, float)) and not isinstance(value, bool)
            if not (number and math.isfinite(value) and value > 0):
                raise SolverInputError(f"{name} must be a positive number, got {value!r}")
        for name in ("armijo", "backtrack"):
            value = getattr(self, name)
            if not (isinstance(value, float) and 0 < value < 1):
                raise SolverInputError(f"{name} must be a float in (0, 1), got {value!r}")
        if self.regularisation not in REGULARISATIONS:
            raise SolverInputError(f"regularisation must be one of {list(REGULARISATIONS)}, "
                                   f"got {self.regularisation!r}")
        if not (isinstance(self.corrections, (int, np.integer))
                and not isinstance(self.corrections, bool) and self.corrections >= 0):
            raise SolverInputError(f"corrections must be an integer >= 0, "
                                   f"got {self.corrections!r}")
        for name in ("line_search", "qp_polish", "expand", "jit"):
            if not isinstance(getattr(self, name), bool):
                raise SolverInputError(f"{name} must be True or False, "
                                       f"got {getattr(self, name)!r}")
        if self.real_time is None:
            object.__setattr__(self, "real_time", self.max_iter == 1)
        elif not isinstance(self.real_time, bool):
            raise SolverInputError(f"real_time must be True, False or None, "
                                   f"got {self.real_time!r}")

    def osqp_settings(self) -> dict[str, Any]:
        """The settings passed to ``osqp.OSQP.setup``."""
        return {"verbose": False, "eps_abs": float(self.qp_eps), "eps_rel": float(self.qp_eps),
                "max_iter": int(self.qp_max_iter), "polishing": bool(self.qp_polish),
                "warm_starting": True, "eps_prim_inf": 1e-7, "eps_dual_inf": 1e-7}


class SQPSolver:
    """Solve one parametric NLP repeatedly by SQP with OSQP subproblems.

    The derivative functions (objective gradient, constraint Jacobian, upper triangle of
    the Lagrangian Hessian) and the OSQP workspace are created once here; :meth:`solve`
    only passes numbers.

    Parameters
    ----------
    problem : NLPProblem
    options : SQPOptions, optional
    """

    def __init__(self, problem: NLPProblem, options: SQPOptions | None = None) -> None:
        self.problem = problem
        self.options = options or SQPOptions()
        if not isinstance(self.options, SQPOptions):
            raise SolverInputError(f"options must be SQPOptions, got {type(options).__name__}")
        x, p, f, g = problem.x, problem.p, problem.f, problem.g
        lam = type(x).sym("lam_g", problem.n_g)
        hess, _ = ca.hessian(f + ca.dot(lam, g), x)
        functions = [ca.Function("sqp_fg", [x, p], [f, g]),
                     ca.Function("sqp_derivs", [x, p],
                                 [f, g, ca.gradient(f, x), ca.jacobian(g, x)]),
                     ca.Function("sqp_hess", [x, p, lam], [ca.triu(hess)])]
        if self.options.expand:
            functions = [function.expand() for function in functions]
        if self.options.jit:
            functions = [jitted(function) for function in functions]
        self._fg, self._derivs, self._hess = (BufferedFunction(function)
                                              for function in functions)
        self._convexify = HessianConvexifier(
            self._hess.function.sparsity_out(0), self.options.regularisation,
            self.options.min_eigenvalue, self.options.max_block)
        self._jac_rows, self._jac_cols = ccs_indices(self._derivs.function.sparsity_out(3))
        self._qp = ConvexQP(self._convexify, self._derivs.function.sparsity_out(3),
                            self.options.osqp_settings())
        self.n_solves = 0

    @property
    def real_time(self) -> bool:
        """Whether this solver does real-time iterations (its options' ``real_time``)."""
        return bool(self.options.real_time)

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
            Multipliers of a previous solution (both, or they are ignored).

        Returns
        -------
        SolveResult
            Never raises for a numerical failure: inconsistent bounds, an infeasible or
            failed QP, a line search that stalls, or non-finite function values are a
            result with ``success=False`` (its ``x`` is the last iterate).

        Raises
        ------
        KeyboardInterrupt
            Ctrl-C during the solve, also inside OSQP (which catches SIGINT itself).
        SolverInputError
            Arrays of the wrong length or with NaN entries.
        """
        prob = self.problem
        x0 = _vector(x0, "x0", prob.n_x)
        p = _vector(p, "p", prob.n_p)
        lbx, ubx = (_vector(lbx, "lbx", prob.n_x, True), _vector(ubx, "ubx", prob.n_x, True))
        lbg, ubg = (_vector(lbg, "lbg", prob.n_g, True), _vector(ubg, "ubg", prob.n_g, True))
        warm = lam_x0 is not None and lam_g0 is not None
        lam_x = _vector(lam_x0, "lam_x0", prob.n_x) if warm else np.zeros(prob.n_x)
        lam_g = _vector(lam_g0, "lam_g0", prob.n_g) if warm else np.zeros(prob.n_g)
        self.n_solves += 1
        start = time.perf_counter()
        run = _Run(self, p, lbx, ubx, lbg, ubg)
        try:
            with signals_reraised():
                status, success = run.iterate(x0, lam_x, lam_g)
        except Exception as error:  # noqa: BLE001 - any failure inside is a result
            status, success = f"exception: {error}", False
        elapsed = time.perf_counter() - start
        return SolveResult(success=success, status=status, iterations=run.iterations,
                           solve_time=elapsed, x=run.x.copy(), f=run.f, g=run.g.copy(),
                           lam_x=run.lam_x.copy(), lam_g=run.lam_g.copy(),
                           stats=run.stats(), warm_started=warm)


class _Run:
    """The state of one :meth:`SQPSolver.solve` call.

    Constraint rows are stacked as in the QP: ``v = [g(x); x]`` with bounds ``[lbg; lbx]``,
    ``[ubg; ubx]`` and multipliers ``lam = [lam_g; lam_x]``.
    """

    def __init__(self, solver: SQPSolver, p: Array, lbx: Array, ubx: Array, lbg: Array,
                 ubg: Array) -> None:
        self.s, self.opt, self.p = solver, solver.options, p
        self.n, self.m = solver.problem.n_x, solver.problem.n_g
        self.lbx, self.ubx = lbx, ubx
        self.lower, self.upper = np.concatenate([lbg, lbx]), np.concatenate([ubg, ubx])
        # Complementarity slacks: an infinite bound has slack 1, so a multiplier that
        # pushes against it counts with its magnitude.
        self._lo_inf, self._up_inf = ~np.isfinite(self.lower), ~np.isfinite(self.upper)
        self._lo0 = np.where(self._lo_inf, 0.0, self.lower)
        self._up0 = np.where(self._up_inf, 0.0, self.upper)
        self.v = np.full(self.m + self.n, np.nan)
        self.f = math.nan
        self.lam = np.zeros(self.m + self.n)
        self.iterations, self.qp_iterations, self.line_search_trials = 0, 0, 0
        self.modified_hessians, self.mu, self.corrections = 0, 0.0, 0
        self.kkt = (math.inf, math.inf, math.inf)

    @property
    def x(self) -> Array:
        return self.v[self.m:]

    @property
    def g(self) -> Array:
        return self.v[:self.m]

    @property
    def lam_x(self) -> Array:
        return self.lam[self.m:]

    @property
    def lam_g(self) -> Array:
        return self.lam[:self.m]

    def stats(self) -> dict[str, Any]:
        primal, stationarity, complementarity = self.kkt
        return {"iter_count": self.iterations, "qp_iterations": self.qp_iterations,
                "line_search_trials": self.line_search_trials,
                "modified_hessians": self.modified_hessians, "penalty": self.mu,
                "corrections": self.corrections,
                "primal_infeasibility": primal, "stationarity": stationarity,
                "complementarity": complementarity}

    def _point(self, x: Array) -> tuple[float, Array]:
        """Objective and stacked ``[g(x); x]`` at ``x``."""
        f, g = self.s._fg(x, self.p)
        return float(f[0]), np.concatenate([g, x])

    def _point_and_derivatives(self, x: Array) -> tuple[float, Array, Array, Array]:
        """As :meth:`_point`, and the objective gradient and Jacobian nonzeros."""
        f, g, grad, jac_nz = self.s._derivs(x, self.p)
        return float(f[0]), np.concatenate([g, x]), grad.copy(), jac_nz.copy()

    def _primal(self, v: Array) -> float:
        """The largest violation of ``lbg <= g <= ubg`` in ``v = [g; x]`` (0 if none)."""
        m = self.m
        return float(np.maximum(self.lower[:m] - v[:m], v[:m] - self.upper[:m])
                     .max(initial=0.0))

    def _violation(self, v: Array) -> float:
        """l1 norm of the constraint violation of the g rows (x is always in its bounds)."""
        m = self.m
        return float(np.maximum(0.0, np.maximum(self.lower[:m] - v[:m],
                                                v[:m] - self.upper[:m])).sum())

    def _converged(self, grad: Array, jac_nz: Array) -> tuple[bool, bool]:
        """(KKT test passed, feasible) at the current point and multipliers."""
        v, lam, m = self.v, self.lam, self.m
        primal = self._primal(v)
        rows, cols = self.s._jac_rows, self.s._jac_cols
        dual = grad + lam[m:] + np.bincount(cols, weights=jac_nz * lam[rows],
                                            minlength=self.n)
        stationarity = float(np.abs(dual).max(initial=0.0))
        up, lo = np.abs(self._up0 - v), np.abs(v - self._lo0)
        up[self._up_inf] = 1.0
        lo[self._lo_inf] = 1.0
        comp = float(np.maximum(lam * up, -lam * lo).max(initial=0.0))
        self.kkt = (primal, stationarity, comp)
        s_d = max(1.0, float(np.abs(lam).sum()) / (100.0 * max(lam.size, 1)))
        feasible = primal <= self.opt.constr_viol_tol
        return feasible and max(stationarity, comp) <= self.opt.tol * s_d, feasible

    def iterate(self, x0: Array, lam_x: Array, lam_g: Array) -> tuple[str, bool]:
        """Run the SQP loop; returns ``(status, success)`` and leaves the point in self."""
        opt, qp = self.opt, self.s._qp
        if np.any(self.lower > self.upper):
            return "Invalid_Bounds: lbx > ubx or lbg > ubg", False
        self.lam = np.concatenate([lam_g, lam_x])
        self.f, self.v, grad, jac_nz = self._point_and_derivatives(
            np.clip(x0, self.lbx, self.ubx))
        feasible = False
        while True:
            if not (math.isfinite(self.f) and np.isfinite(self.v).all()
                    and np.isfinite(grad).all() and np.isfinite(jac_nz).all()):
                return "Invalid_Number_Detected", False
            converged, feasible = self._converged(grad, jac_nz)
            if converged:
                return "Solve_Succeeded", True
            if self.iterations >= opt.max_iter:
                break
            (h_nz,) = self.s._hess(self.x, self.p, self.lam_g)
            if not np.isfinite(h_nz).all():
                return "Invalid_Number_Detected", False
            self.modified_hessians += self.s._convexify(h_nz, qp.Px)
            qp.set_jacobian(jac_nz)
            sol = qp.solve(grad, self.lower - self.v, self.upper - self.v, self.lam)
            self.iterations += 1
            self.qp_iterations += sol.iterations
            if not sol.ok:
                if "infeasible" in sol.status and "dual" not in sol.status:
                    return f"Infeasible_Problem_Detected (QP {sol.status})", False
                return f"QP_Failed ({sol.status})", False
            last = opt.real_time and self.iterations >= opt.max_iter
            step = self._step(sol.x, sol.y, grad, jac_nz, derivatives=not last)
            if isinstance(step, str):
                return step, False
            if last:  # RTI's last step decides feasibility only: no derivatives there
                if not (math.isfinite(self.f) and np.isfinite(self.v).all()):
                    return "Invalid_Number_Detected", False
                feasible = self._feasible_point()
                break
            grad, jac_nz = step
        if opt.real_time and feasible:
            return "Feasible_Point_Found", True
        return "Maximum_Iterations_Exceeded", False

    def _step(self, d: Array, y: Array, grad: Array, jac_nz: Array,
              derivatives: bool = True) -> str | tuple[Array | None, Array | None]:
        """Take the (damped or corrected) step ``d``; returns a failure status, or the
        gradient and Jacobian nonzeros at the new point (None without ``derivatives``:
        the last step of a real-time iteration, where only feasibility is decided).

        The full step is evaluated with derivatives (it is accepted near a solution, and
        always in real-time mode); shorter trials and corrections evaluate only ``f`` and
        ``g``.
        """
        opt = self.opt
        alpha = 1.0
        if opt.line_search and not opt.real_time:
            self.mu = max(self.mu, 1.1 * float(np.abs(y[:self.m]).max(initial=0.0)))
            violation = self._violation(self.v)
            phi0 = self.f + self.mu * violation
            slope = min(float(grad @ d) - self.mu * violation, 0.0)
            slack = 1e-14 * max(1.0, abs(phi0))  # rounding at a converged point
            f_t, v_t, grad_t, jac_t = self._point_and_derivatives(
                np.clip(self.x + d, self.lbx, self.ubx))
            while True:
                self.line_search_trials += 1
                phi_t = f_t + self.mu * self._violation(v_t)
                if math.isfinite(phi_t) and phi_t <= phi0 + opt.armijo * alpha * slope + slack:
                    break
                alpha *= opt.backtrack
                if alpha < opt.min_step:
                    return "Search_Direction_Becomes_Too_Small"
                f_t, v_t = self._point(np.clip(self.x + alpha * d, self.lbx, self.ubx))
            if alpha < 1.0:
                f_t, v_t, grad_t, jac_t = self._point_and_derivatives(v_t[self.m:])
        else:
            point = None
            if opt.corrections and opt.real_time:
                d, y, point = self._corrected(d, y, jac_nz)
            x_t = np.clip(self.x + d, self.lbx, self.ubx)
            if derivatives:
                f_t, v_t, grad_t, jac_t = self._point_and_derivatives(x_t)
            else:
                f_t, v_t = point if point is not None else self._point(x_t)
                grad_t = jac_t = None
        self.f, self.v = f_t, v_t
        self.lam = self.lam + alpha * (y - self.lam)
        return grad_t, jac_t

    def _corrected(self, d: Array, y: Array, jac_nz: Array
                   ) -> tuple[Array, Array, tuple[float, Array] | None]:
        """The step and QP multipliers after up to ``corrections`` second-order corrections
        of the full step ``d`` (stops at the first feasible trial point or failed QP),
        and ``(f, [g; x])`` at the returned step if it was evaluated here (else None)."""
        m, rows, cols = self.m, self.s._jac_rows, self.s._jac_cols
        for _ in range(self.opt.corrections):
            point = self._point(np.clip(self.x + d, self.lbx, self.ubx))
            v_t = point[1]
            if not np.isfinite(v_t).all() or self._primal(v_t) <= self.opt.constr_viol_tol:
                return d, y, point
            error = np.zeros(m + self.n)  # the x rows are linear: no error there
            error[:m] = v_t[:m] - self.v[:m] - np.bincount(rows, weights=jac_nz * d[cols],
                                                           minlength=m)
            self.corrections += 1
            sol = self.s._qp.resolve_bounds(self.lower - self.v - error,
                                            self.upper - self.v - error, d, y)
            self.qp_iterations += sol.iterations
            if not sol.ok:
                return d, y, point
            d, y = sol.x, sol.y
        return d, y, None

    def _feasible_point(self) -> bool:
        """Whether the current point meets every constraint to ``constr_viol_tol``; the KKT
        record gets its violation (stationarity and complementarity unknown: NaN)."""
        primal = self._primal(self.v)
        self.kkt = (primal, math.nan, math.nan)
        return primal <= self.opt.constr_viol_tol
