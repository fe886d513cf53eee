"""The SQP backend: known answers, agreement with Ipopt, warm starts, real-time iterations,
failures as results, Ctrl-C, bad options."""

from __future__ import annotations

import math
import os
import signal
import threading
import time
from typing import Iterator

import casadi as ca
import numpy as np
import pytest

from safempc.solvers import (IpoptOptions, IpoptSolver, NLPProblem, SQPOptions, SQPSolver,
                             SolverInputError)
from safempc.solvers.qp import HessianConvexifier


@pytest.fixture(autouse=True)
def _handlers_restored() -> Iterator[None]:
    before = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    yield
    for signum, handler in before.items():
        assert signal.getsignal(signum) is handler, "a test left a signal handler behind"
        signal.signal(signum, handler)


def _projection_problem() -> NLPProblem:
    """min (x0 - p)^2 + x1^2  s.t.  1 <= x0 + x1 <= 2: a QP with a closed form."""
    x = ca.MX.sym("x", 2)
    p = ca.MX.sym("p")
    return NLPProblem(x=x, p=p, f=(x[0] - p) ** 2 + x[1] ** 2, g=x[0] + x[1])


def _rosenbrock_disk() -> NLPProblem:
    """Rosenbrock on the unit disk (MATLAB's fmincon example: x* = (0.7864, 0.6177))."""
    x = ca.MX.sym("x", 2)
    rosenbrock = (1 - x[0]) ** 2 + 100 * (x[1] - x[0] ** 2) ** 2
    return NLPProblem(x=x, p=ca.MX.sym("p", 0), f=rosenbrock, g=ca.sumsqr(x))


def _pendulum(T: int = 5) -> tuple[NLPProblem, tuple[np.ndarray, ...]]:
    """Multiple-shooting pendulum (Euler, 2 substeps) with an active input bound."""
    w = ca.SX.sym("w", 3 * T + 2)
    p = ca.SX.sym("p", 3)
    xs = [w[3 * k:3 * k + 2] for k in range(T + 1)]
    us = [w[3 * k + 2] for k in range(T)]
    cost, g = 0, [xs[0] - p[:2]]
    for k in range(T):
        s = xs[k]
        for _ in range(2):
            s = s + 0.05 * ca.vertcat(s[1], -9.81 * ca.sin(s[0]) + us[k])
        cost += (xs[k][0] - p[2]) ** 2 + 0.1 * xs[k][1] ** 2 + 0.01 * us[k] ** 2
        g.append(xs[k + 1] - s)
    cost += 10 * (xs[T][0] - p[2]) ** 2
    for k in range(1, T + 1):
        g.append(xs[k][0] ** 2 + 0.1 * xs[k][1] ** 2)
    lbx = np.tile([-np.inf, -6.0, -1.5], T + 1)[:3 * T + 2]
    lbg = np.concatenate([np.zeros(2 * (T + 1)), np.full(T, -np.inf)])
    ubg = np.concatenate([np.zeros(2 * (T + 1)), np.full(T, 1.0)])
    return NLPProblem(x=w, p=p, f=cost, g=ca.vertcat(*g)), (lbx, -lbx, lbg, ubg)


def test_a_qp_is_solved_in_one_iteration_with_closed_form_multipliers() -> None:
    solver = SQPSolver(_projection_problem())
    for p in (-3.0, 0.5, 1.5, 4.0):
        result = solver.solve([0, 0], [p], [-10, -10], [10, 10], [1], [2])
        assert result.success and result.status == "Solve_Succeeded"
        assert result.iterations == 1
        c = min(max(p, 1.0), 2.0)
        np.testing.assert_allclose(result.x, [(p + c) / 2, (c - p) / 2], atol=1e-8)
        # grad f + lam_g * [1, 1] = 0 with grad f = (2 (x0 - p), 2 x1) = (c - p) * [1, 1].
        np.testing.assert_allclose(result.lam_g, [p - c], atol=1e-8)
        np.testing.assert_allclose(result.lam_x, [0, 0], atol=1e-8)
        np.testing.assert_allclose(result.g, [c], atol=1e-8)


def test_rosenbrock_on_the_disk_matches_the_known_answer_and_ipopt() -> None:
    problem = _rosenbrock_disk()
    args = ([-1.5, 2], [], [-5, -5], [5, 5], [-np.inf], [1])
    result = SQPSolver(problem).solve(*args)
    reference = IpoptSolver(problem).solve(*args)
    assert result.success and result.status == "Solve_Succeeded"
    np.testing.assert_allclose(result.x, [0.7864, 0.6177], atol=1e-4)
    np.testing.assert_allclose(result.x, reference.x, atol=1e-6)
    np.testing.assert_allclose(result.lam_g, reference.lam_g, atol=1e-5)
    assert result.lam_g[0] > 0  # an active upper bound: positive, as in CasADi
    assert abs(result.g[0] - 1) < 1e-8


def _lqr(T: int) -> tuple[NLPProblem, np.ndarray, np.ndarray, np.ndarray]:
    A = np.array([[1.0, 0.1], [-0.2, 0.95]])
    B = np.array([[0.0], [0.1]])
    Q, R, PT = np.diag([1.0, 0.5]), np.array([[0.2]]), np.diag([5.0, 2.0])
    w = ca.MX.sym("w", 3 * T + 2)
    p = ca.MX.sym("p", 2)
    xs = [w[3 * k:3 * k + 2] for k in range(T + 1)]
    us = [w[3 * k + 2] for k in range(T)]
    cost = ca.bilin(PT, xs[T], xs[T])
    g = [xs[0] - p]
    for k in range(T):
        cost += ca.bilin(Q, xs[k], xs[k]) + ca.bilin(R, us[k], us[k])
        g.append(xs[k + 1] - (A @ xs[k] + B @ us[k]))
    # Riccati recursion for V_k(x) = x' P_k x.
    P = [PT]
    for _ in range(T):
        Pn = P[0]
        K = np.linalg.solve(R + B.T @ Pn @ B, B.T @ Pn @ A)
        P.insert(0, Q + A.T @ Pn @ A - A.T @ Pn @ B @ K)
    return NLPProblem(x=w, p=p, f=cost, g=ca.vertcat(*g)), A, B, np.array(P)


def test_lqr_matches_the_riccati_solution_and_costates() -> None:
    T = 6
    problem, A, B, P = _lqr(T)
    x0 = np.array([1.0, -0.5])
    n = problem.n_x
    result = SQPSolver(problem).solve(np.zeros(n), x0, [-np.inf] * n, [np.inf] * n,
                                      np.zeros(problem.n_g), np.zeros(problem.n_g))
    assert result.success and result.iterations == 1
    xs = [x0]
    for k in range(T):
        Pn = P[k + 1]
        u = -np.linalg.solve(np.array([[0.2]]) + B.T @ Pn @ B, B.T @ Pn @ A) @ xs[k]
        np.testing.assert_allclose(result.x[3 * k + 2], u[0], atol=1e-8)
        xs.append(A @ xs[k] + B @ u)
    np.testing.assert_allclose(result.x[3 * T:], xs[T], atol=1e-8)
    assert result.f == pytest.approx(x0 @ P[0] @ x0, rel=1e-9)
    # Costates: the multiplier of x_{k+1} = A x_k + B u_k is -2 P_{k+1} x_{k+1};
    # that of x_0 = p is -2 P_0 x_0 (the cost's sensitivity to p with the opposite sign).
    expected = np.concatenate([-2 * P[k] @ xs[k] for k in range(T + 1)])
    np.testing.assert_allclose(result.lam_g, expected, atol=1e-7)


def test_nonconvex_problem_needs_the_regularisation_and_reaches_the_known_answer() -> None:
    """min x0 + 2 x1  s.t.  x0^2 + x1^2 >= 1, x in [-0.5, 2]^2: the Lagrangian Hessian
    lam_g * 2 I is negative definite at the solution (sqrt(3)/2, -1/2)."""
    x = ca.MX.sym("x", 2)
    problem = NLPProblem(x=x, p=ca.MX.sym("p", 0), f=x[0] + 2 * x[1], g=ca.sumsqr(x))
    args = ([1.5, 1.0], [], [-0.5, -0.5], [2, 2], [1], [np.inf])
    for method in ("mirror", "project"):
        result = SQPSolver(problem, SQPOptions(regularisation=method)).solve(*args)
        assert result.success, result.status
        assert result.stats["modified_hessians"] >= 1
        np.testing.assert_allclose(result.x, [math.sqrt(3) / 2, -0.5], atol=1e-7)
        np.testing.assert_allclose(result.lam_g, [-1 / math.sqrt(3)], atol=1e-6)
        np.testing.assert_allclose(result.lam_x, [0, -2 - 1 / math.sqrt(3)], atol=1e-6)


def test_double_well_from_negative_curvature_reaches_a_minimum() -> None:
    x = ca.SX.sym("x", 2)
    problem = NLPProblem(x=x, p=ca.SX.sym("p", 0), f=x[0] ** 4 / 4 - x[0] ** 2 / 2 + x[1] ** 2,
                         g=ca.SX(0, 1))
    result = SQPSolver(problem).solve([0.1, 0.3], [], [-3, -3], [3, 3], [], [])
    assert result.success and result.stats["modified_hessians"] >= 1
    np.testing.assert_allclose(result.x, [1, 0], atol=1e-7)


def test_convexifier_keeps_pd_components_exact_and_mirrors_the_rest() -> None:
    """Two components: a PD 2x2 block (left exact) and an indefinite one (mirrored)."""
    H = ca.DM([[2, 1, 0, 0], [1, 3, 0, 0], [0, 0, 1, 2], [0, 0, 2, 1]])
    triu = ca.triu(ca.sparsify(H))
    conv = HessianConvexifier(triu.sparsity(), "mirror", 1e-6, max_block=8)
    out = np.zeros(conv.pattern.nnz)
    assert conv(np.asarray(triu.nonzeros()), out)
    P = conv.pattern.copy()
    P.data = out
    full = P.toarray() + np.triu(P.toarray(), 1).T
    np.testing.assert_allclose(full[:2, :2], [[2, 1], [1, 3]])
    assert np.all(full[:2, 2:] == 0)
    # [[1, 2], [2, 1]] has eigenvalues 3 and -1: mirrored to 3 and 1.
    np.testing.assert_allclose(np.linalg.eigvalsh(full[2:, 2:]), [1, 3], atol=1e-12)
    # The Gershgorin fallback for components above max_block: diagonally dominant.
    gersh = HessianConvexifier(triu.sparsity(), "mirror", 1e-6, max_block=1)
    out = np.zeros(gersh.pattern.nnz)
    assert gersh(np.asarray(triu.nonzeros()), out)
    P.data[:] = 0
    P = gersh.pattern.copy()
    P.data = out
    full = P.toarray() + np.triu(P.toarray(), 1).T
    assert np.linalg.eigvalsh(full).min() > 0


def test_osqp_is_set_up_once_and_then_only_updated(monkeypatch) -> None:
    import osqp

    calls = {"setup": 0, "update": 0}
    real_setup, real_update = osqp.OSQP.setup, osqp.OSQP.update

    def setup(self, *args, **kwargs):
        calls["setup"] += 1
        return real_setup(self, *args, **kwargs)

    def update(self, **kwargs):
        calls["update"] += 1
        assert set(kwargs) == {"q", "l", "u", "Px", "Ax"}
        return real_update(self, **kwargs)

    monkeypatch.setattr(osqp.OSQP, "setup", setup)
    monkeypatch.setattr(osqp.OSQP, "update", update)
    problem, (lbx, ubx, lbg, ubg) = _pendulum()
    solver = SQPSolver(problem)
    total = 0
    for p0 in (0.5, 0.55, 0.6):
        total += solver.solve(np.zeros(problem.n_x), [p0, 0.0, 1.2], lbx, ubx, lbg,
                              ubg).iterations
    assert calls == {"setup": 1, "update": total} and total >= 3


def test_agreement_with_ipopt_on_multiple_shooting() -> None:
    problem, (lbx, ubx, lbg, ubg) = _pendulum()
    x0 = np.zeros(problem.n_x)
    p = [0.5, 0.0, 1.2]
    ours = SQPSolver(problem).solve(x0, p, lbx, ubx, lbg, ubg)
    theirs = IpoptSolver(problem, IpoptOptions(tol=1e-10, max_cpu_time=math.inf)).solve(
        x0, p, lbx, ubx, lbg, ubg)
    assert ours.success and theirs.success
    assert np.max(np.abs(ours.lam_x)) > 0.1  # an input bound is active
    np.testing.assert_allclose(ours.x, theirs.x, atol=1e-6)
    np.testing.assert_allclose(ours.lam_g, theirs.lam_g, atol=1e-5)
    np.testing.assert_allclose(ours.lam_x, theirs.lam_x, atol=1e-5)
    assert ours.f == pytest.approx(theirs.f, rel=1e-8)


def test_expanded_functions_give_the_same_solution() -> None:
    problem, (lbx, ubx, lbg, ubg) = _pendulum()
    args = (np.zeros(problem.n_x), [0.5, 0.0, 1.2], lbx, ubx, lbg, ubg)
    plain = SQPSolver(problem).solve(*args)
    expanded = SQPSolver(problem, SQPOptions(expand=True)).solve(*args)
    assert expanded.success and expanded.iterations == plain.iterations
    np.testing.assert_allclose(expanded.x, plain.x, atol=1e-12)


def test_agreement_with_casadi_sqpmethod_on_osqp() -> None:
    """CasADi's own SQP with the same QP solver and eigenvalue reflection."""
    problem, (lbx, ubx, lbg, ubg) = _pendulum()
    args = dict(x0=np.zeros(problem.n_x), p=[0.5, 0.0, 1.2], lbx=lbx, ubx=ubx, lbg=lbg,
                ubg=ubg)
    casadi_sqp = ca.nlpsol("reference", "sqpmethod", problem.as_dict(), {
        "qpsol": "osqp", "convexify_strategy": "eigen-reflect", "print_header": False,
        "print_iteration": False, "print_status": False, "print_time": False,
        "tol_pr": 1e-10, "tol_du": 1e-10, "error_on_fail": False,
        "qpsol_options": {"osqp": {"verbose": False, "eps_abs": 1e-10, "eps_rel": 1e-10,
                                   "polishing": True}, "error_on_fail": False}})
    reference = casadi_sqp(**args)
    assert casadi_sqp.stats()["success"]
    ours = SQPSolver(problem).solve(*args.values())
    assert ours.success
    np.testing.assert_allclose(ours.x, np.asarray(reference["x"]).ravel(), atol=1e-7)
    np.testing.assert_allclose(ours.lam_g, np.asarray(reference["lam_g"]).ravel(), atol=1e-6)
    np.testing.assert_allclose(ours.lam_x, np.asarray(reference["lam_x"]).ravel(), atol=1e-6)


def test_warm_start_from_a_solution_takes_at_most_one_iteration() -> None:
    problem, (lbx, ubx, lbg, ubg) = _pendulum()
    solver = SQPSolver(problem)
    p = [0.5, 0.0, 1.2]
    first = solver.solve(np.zeros(problem.n_x), p, lbx, ubx, lbg, ubg)
    again = solver.solve(first.x, p, lbx, ubx, lbg, ubg, first.lam_x, first.lam_g)
    assert again.success and again.warm_started and not first.warm_started
    assert again.iterations <= 1
    np.testing.assert_allclose(again.x, first.x, atol=1e-8)
    # Ipopt's solution and multipliers are a warm start too (same sign convention).
    ipopt = IpoptSolver(problem, IpoptOptions(tol=1e-10, max_cpu_time=math.inf)).solve(
        np.zeros(problem.n_x), p, lbx, ubx, lbg, ubg)
    cross = solver.solve(ipopt.x, p, lbx, ubx, lbg, ubg, ipopt.lam_x, ipopt.lam_g)
    assert cross.success and cross.iterations <= 1
    # A neighbouring parameter: still few iterations from the warm start.
    moved = solver.solve(first.x, [0.52, 0.0, 1.2], lbx, ubx, lbg, ubg, first.lam_x,
                         first.lam_g)
    assert moved.success and moved.iterations <= 3


def test_infeasible_constraints_are_a_failed_result() -> None:
    x = ca.MX.sym("x", 1)
    problem = NLPProblem(x=x, p=ca.MX.sym("p", 0), f=x ** 2, g=ca.vertcat(x, -x))
    result = SQPSolver(problem).solve([0], [], [-1], [1], [1, 1], [2, 2])
    assert not result.success
    assert result.status.startswith("Infeasible_Problem_Detected")
    assert np.all(np.isfinite(result.x))  # the last iterate


def test_inconsistent_bounds_are_a_failed_result() -> None:
    solver = SQPSolver(_projection_problem())
    result = solver.solve([0, 0], [1.0], [-10, -10], [10, 10], [3], [2])
    assert not result.success and result.status.startswith("Invalid_Bounds")
    result = solver.solve([0, 0], [1.0], [-10, 1], [10, 0], [1], [2])
    assert not result.success and result.status.startswith("Invalid_Bounds")


def test_nan_objective_is_a_failed_result() -> None:
    x = ca.MX.sym("x", 1)
    p = ca.MX.sym("p", 1)
    problem = NLPProblem(x=x, p=p, f=ca.sqrt(x - p) + x ** 2, g=ca.MX(0, 1))
    result = SQPSolver(problem).solve([0.0], [1.0], [-1], [0.5], [], [])
    assert not result.success and result.status == "Invalid_Number_Detected"


def test_line_search_backs_off_a_step_into_nan() -> None:
    """min x - 2 log(x) from x = 5: the Newton step lands at x = -2.5, where log is NaN."""
    x = ca.MX.sym("x", 1)
    problem = NLPProblem(x=x, p=ca.MX.sym("p", 0), f=x - 2 * ca.log(x), g=ca.MX(0, 1))
    result = SQPSolver(problem).solve([5.0], [], [-10], [10], [], [])
    assert result.success
    assert result.stats["line_search_trials"] > result.iterations  # a step was cut
    np.testing.assert_allclose(result.x, [2.0], atol=1e-6)


def test_iteration_cap_and_qp_failure_are_failed_results() -> None:
    problem = _rosenbrock_disk()
    args = ([-1.5, 2], [], [-5, -5], [5, 5], [-np.inf], [1])
    capped = SQPSolver(problem, SQPOptions(max_iter=2)).solve(*args)
    assert not capped.success and capped.status == "Maximum_Iterations_Exceeded"
    assert capped.iterations == 2
    qp_capped = SQPSolver(problem, SQPOptions(qp_max_iter=1)).solve(*args)
    assert not qp_capped.success and qp_capped.status.startswith("QP_Failed")


def test_a_qp_at_its_iteration_cap_is_retried_loosely_and_kept_only_if_polished() -> None:
    """OSQP stalls at its cap on degenerate QPs; the retry at eps 1e-3 from where it
    stopped is kept only when polishing succeeds, so the solution is the exact one."""
    problem, (lbx, ubx, lbg, ubg) = _pendulum()
    args = (np.zeros(problem.n_x), [0.5, 0.0, 1.2], lbx, ubx, lbg, ubg)
    reference = SQPSolver(problem).solve(*args)
    assert reference.success and reference.stats["qp_iterations"] > 3 * 25
    retried = SQPSolver(problem, SQPOptions(qp_max_iter=25))
    result = retried.solve(*args)
    assert result.success and retried._qp.retries >= 1
    np.testing.assert_allclose(result.x, reference.x, atol=1e-8)
    plain = SQPSolver(problem, SQPOptions(qp_max_iter=25))
    plain._qp._retry_eps = None
    assert plain.solve(*args).status == "QP_Failed (maximum iterations reached)"
    # Too few iterations for polishing to find the active set: still a failed QP.
    short = SQPSolver(problem, SQPOptions(qp_max_iter=5))
    assert short.solve(*args).status == "QP_Failed (maximum iterations reached)"
    assert short._qp.retries == 1


def test_a_non_convex_qp_is_a_failed_result() -> None:
    """Injected fault: a convexifier that leaves a negative diagonal; OSQP detects it."""
    solver = SQPSolver(_projection_problem())
    diagonal = solver._convexify._diag

    def broken(h_nonzeros: np.ndarray, out: np.ndarray) -> bool:
        out[:] = 0.0
        out[diagonal] = -1.0
        return False

    solver._convexify = broken
    result = solver.solve([0, 0], [4.0], [-10, -10], [10, 10], [1], [2])
    assert not result.success and result.status.startswith("QP_Failed")
    assert "non" in result.status and "convex" in result.status


def test_real_time_iteration_takes_one_step_and_succeeds_only_when_feasible() -> None:
    problem, (lbx, ubx, lbg, ubg) = _pendulum()
    rti = SQPSolver(problem, SQPOptions(max_iter=1, constr_viol_tol=1e-6))
    assert rti.options.real_time
    p = [0.5, 0.0, 1.2]
    # Far from the solution: one full step leaves the nonlinear dynamics violated.
    far = rti.solve(np.zeros(problem.n_x), p, lbx, ubx, lbg, ubg)
    assert far.iterations == 1
    assert not far.success and far.status == "Maximum_Iterations_Exceeded"
    assert far.stats["primal_infeasibility"] > 1e-6
    # From the solution of a nearby parameter: one step, feasible to the tolerance.
    exact = SQPSolver(problem).solve(np.zeros(problem.n_x), p, lbx, ubx, lbg, ubg)
    near = rti.solve(exact.x, [0.501, 0.0, 1.2], lbx, ubx, lbg, ubg, exact.lam_x,
                     exact.lam_g)
    assert near.iterations == 1 and near.success
    assert near.status in ("Feasible_Point_Found", "Solve_Succeeded")
    assert near.stats["primal_infeasibility"] <= 1e-6
    # The same single iteration without real-time mode is a failure unless converged.
    plain = SQPSolver(problem, SQPOptions(max_iter=1, real_time=False)).solve(
        exact.x, [0.501, 0.0, 1.2], lbx, ubx, lbg, ubg, exact.lam_x, exact.lam_g)
    assert plain.status != "Feasible_Point_Found"


def test_real_time_step_with_linear_constraints_is_feasible_not_converged() -> None:
    x = ca.MX.sym("x", 2)
    rosenbrock = (1 - x[0]) ** 2 + 100 * (x[1] - x[0] ** 2) ** 2
    problem = NLPProblem(x=x, p=ca.MX.sym("p", 0), f=rosenbrock, g=x[0] + x[1])
    result = SQPSolver(problem, SQPOptions(max_iter=1)).solve(
        [-1.0, 1.0], [], [-5, -5], [5, 5], [-np.inf], [0.5])
    assert result.success and result.status == "Feasible_Point_Found"
    assert result.iterations == 1 and result.g[0] <= 0.5 + 1e-8


def _disk_projection() -> NLPProblem:
    """min (x0 - 2)^2 + (x1 - 1)^2  s.t.  x0^2 + x1^2 <= 1: a convex constraint that a
    linearisation under-estimates, so a full step from inside lands outside."""
    x = ca.MX.sym("x", 2)
    return NLPProblem(x=x, p=ca.MX.sym("p", 0), f=(x[0] - 2) ** 2 + (x[1] - 1) ** 2,
                      g=ca.sumsqr(x))


def test_second_order_corrections_bring_an_infeasible_real_time_step_inside() -> None:
    problem, start = _disk_projection(), [0.8, 0.3]
    bounds = ([-5, -5], [5, 5], [-np.inf], [1.0])
    plain = SQPSolver(problem, SQPOptions(max_iter=1)).solve(start, [], *bounds)
    assert not plain.success and plain.g[0] > 1.0 + 1e-3      # the full step is outside
    assert plain.stats["corrections"] == 0
    corrected = SQPSolver(problem, SQPOptions(max_iter=1, corrections=10)).solve(
        start, [], *bounds)
    assert corrected.success and corrected.status == "Feasible_Point_Found"
    assert corrected.iterations == 1 and 1 <= corrected.stats["corrections"] <= 10
    assert corrected.g[0] <= 1.0 + 1e-8
    np.testing.assert_allclose(corrected.g[0], ca.sumsqr(ca.DM(corrected.x)).__float__(),
                               rtol=1e-12)            # g is that of the returned point
    # The correction moves the point along the boundary towards the solution, not back
    # to the start: the objective is below the start's.
    assert corrected.f < (start[0] - 2) ** 2 + (start[1] - 1) ** 2


def test_corrections_are_not_taken_after_a_feasible_step_nor_outside_real_time() -> None:
    x = ca.MX.sym("x", 2)
    linear = NLPProblem(x=x, p=ca.MX.sym("p", 0), f=ca.sumsqr(x - 3), g=x[0] + x[1])
    result = SQPSolver(linear, SQPOptions(max_iter=1, corrections=5)).solve(
        [0.0, 0.0], [], [-5, -5], [5, 5], [-np.inf], [1.0])
    assert result.success and result.stats["corrections"] == 0
    full = SQPSolver(_disk_projection(), SQPOptions(corrections=5)).solve(
        [0.8, 0.3], [], [-5, -5], [5, 5], [-np.inf], [1.0])
    assert full.success and full.stats["corrections"] == 0     # the line search globalises
    np.testing.assert_allclose(full.x, np.array([2.0, 1.0]) / math.sqrt(5), atol=1e-6)


def test_a_real_time_iteration_evaluates_derivatives_once() -> None:
    """RTI differentiates at its start only: the last point is checked for feasibility
    (its stationarity is NaN), while the iterated SQP differentiates every new point."""
    problem, (lbx, ubx, lbg, ubg) = _pendulum()
    p = [0.5, 0.0, 1.2]
    exact = SQPSolver(problem).solve(np.zeros(problem.n_x), p, lbx, ubx, lbg, ubg)
    counts = {}
    for name, options in (("rti", SQPOptions(max_iter=1, corrections=3)),
                          ("sqp", SQPOptions(max_iter=2, real_time=False))):
        solver = SQPSolver(problem, options)
        inner, calls = solver._derivs, []
        solver._derivs = lambda *args, inner=inner, calls=calls: calls.append(1) or inner(*args)
        result = solver.solve(exact.x, [0.501, 0.0, 1.2], lbx, ubx, lbg, ubg, exact.lam_x,
                              exact.lam_g)
        counts[name] = (len(calls), result)
    calls, rti = counts["rti"]
    assert calls == 1 and rti.success and rti.status == "Feasible_Point_Found"
    assert math.isnan(rti.stats["stationarity"]) and rti.stats["primal_infeasibility"] <= 1e-8
    calls, sqp = counts["sqp"]
    assert calls == 1 + sqp.iterations and math.isfinite(sqp.stats["stationarity"])


@pytest.mark.parametrize("field,value", [
    ("max_iter", 0), ("max_iter", 2.0), ("max_iter", True), ("qp_max_iter", -1),
    ("max_block", 0), ("tol", -1.0), ("tol", math.inf), ("constr_viol_tol", float("nan")),
    ("min_eigenvalue", 0.0), ("qp_eps", "1e-6"), ("armijo", 1.0), ("backtrack", 0.0),
    ("backtrack", 1), ("regularisation", "clip"), ("line_search", 1), ("real_time", "yes"),
    ("qp_polish", None), ("expand", "no"), ("corrections", -1), ("corrections", 1.0),
    ("corrections", True), ("jit", "yes")])
def test_bad_options_raise(field: str, value: object) -> None:
    with pytest.raises(SolverInputError, match=field):
        SQPOptions(**{field: value})


def test_bad_option_errors_list_the_valid_values_and_unknown_names_fail() -> None:
    with pytest.raises(SolverInputError, match="mirror.*project"):
        SQPOptions(regularisation="clip")
    with pytest.raises(TypeError, match="maxiter"):
        SQPOptions(maxiter=3)  # type: ignore[call-arg]
    with pytest.raises(SolverInputError, match="SQPOptions"):
        SQPSolver(_projection_problem(), IpoptOptions())  # type: ignore[arg-type]


def test_bad_input_raises_before_solving() -> None:
    solver = SQPSolver(_projection_problem())
    with pytest.raises(SolverInputError, match="x0"):
        solver.solve([0, 0, 0], [1.0], [-10, -10], [10, 10], [1], [2])
    with pytest.raises(SolverInputError, match="lam_g0"):
        solver.solve([0, 0], [1.0], [-10, -10], [10, 10], [1], [2], [0, 0], [np.nan])
    assert solver.n_solves == 0


def _qp_heavy_problem(n: int = 1500) -> NLPProblem:
    """A chain quadratic whose QP OSQP works on for seconds at a tolerance of 1e-14."""
    x = ca.SX.sym("x", n)
    p = ca.SX.sym("p")
    f = ca.sumsqr(x[1:] - x[:-1]) * 100 + ca.sumsqr(x - p) * 1e-3
    return NLPProblem(x=x, p=p, f=f, g=ca.cumsum(x)[::7])


def _qp_heavy_solver() -> tuple[SQPSolver, tuple]:
    problem = _qp_heavy_problem()
    n, m = problem.n_x, problem.n_g
    solver = SQPSolver(problem, SQPOptions(qp_eps=1e-14, qp_max_iter=10 ** 8,
                                           qp_polish=False))
    args = (np.zeros(n), [1.0], [-0.1] * n, [2.0] * n, [-np.inf] * m, np.linspace(0.5, 3, m))
    return solver, args


def test_ctrl_c_inside_osqp_reaches_the_caller() -> None:
    """OSQP catches SIGINT itself and returns 'interrupted'; the solve raises it."""
    solver, args = _qp_heavy_solver()
    real_solve, inside = solver._qp._osqp.solve, []

    def recorded_solve(*a, **k):
        inside.append(True)
        out = real_solve(*a, **k)
        inside.append(False)
        return out

    solver._qp._osqp.solve = recorded_solve
    timer = threading.Timer(0.5, os.kill, (os.getpid(), signal.SIGINT))
    start = time.monotonic()
    timer.start()
    try:
        with pytest.raises(KeyboardInterrupt):
            solver.solve(*args)
    finally:
        timer.cancel()
    assert time.monotonic() - start < 20, "Ctrl-C was lost"
    assert inside[-1] is False and len(inside) >= 2  # it returned from inside OSQP


def test_sigint_handler_that_does_not_raise_leaves_a_failed_qp() -> None:
    solver, args = _qp_heavy_solver()
    calls: list[int] = []
    signal.signal(signal.SIGINT, lambda signum, frame: calls.append(signum))
    timer = threading.Timer(0.5, os.kill, (os.getpid(), signal.SIGINT))
    timer.start()
    try:
        result = solver.solve(*args)
    finally:
        timer.cancel()
        signal.signal(signal.SIGINT, signal.default_int_handler)
    assert calls == [signal.SIGINT]
    assert not result.success and result.status == "QP_Failed (interrupted)"
