"""The Ipopt wrapper: known answers, warm starts, failures as results, bad input."""

from __future__ import annotations

import math
from pathlib import Path

import casadi as ca
import numpy as np
import pytest

from safempc.solvers import IpoptOptions, IpoptSolver, NLPProblem, SolverInputError


def _projection_problem() -> NLPProblem:
    """min (x0 - p)^2 + x1^2  s.t.  1 <= x0 + x1 <= 2: a closed form exists."""
    x = ca.MX.sym("x", 2)
    p = ca.MX.sym("p")
    return NLPProblem(x=x, p=p, f=(x[0] - p) ** 2 + x[1] ** 2, g=x[0] + x[1])


def _closed_form(p: float) -> np.ndarray:
    # Unconstrained optimum (p, 0) if 1 <= p <= 2; else project onto x0 + x1 = bound:
    # minimising (x0 - p)^2 + x1^2 on x0 + x1 = c gives x0 = (p + c) / 2, x1 = (c - p) / 2.
    c = min(max(p, 1.0), 2.0)
    return np.array([(p + c) / 2, (c - p) / 2])


@pytest.mark.parametrize("p", [-3.0, 0.5, 1.5, 4.0])
def test_solution_matches_closed_form(p: float) -> None:
    solver = IpoptSolver(_projection_problem())
    result = solver.solve([0, 0], [p], [-10, -10], [10, 10], [1], [2])
    assert result.success
    assert result.status == "Solve_Succeeded"
    np.testing.assert_allclose(result.x, _closed_form(p), atol=1e-6)
    assert result.iterations > 0
    assert result.solve_time > 0


def test_warm_start_with_multipliers_needs_fewer_iterations() -> None:
    solver = IpoptSolver(_projection_problem())
    first = solver.solve([0, 0], [4.0], [-10, -10], [10, 10], [1], [2])
    cold = solver.solve([0, 0], [4.05], [-10, -10], [10, 10], [1], [2])
    warm = solver.solve(first.x, [4.05], [-10, -10], [10, 10], [1], [2], first.lam_x,
                        first.lam_g)
    assert warm.success
    np.testing.assert_allclose(warm.x, _closed_form(4.05), atol=1e-6)
    assert warm.iterations < cold.iterations
    assert warm.warm_started and not cold.warm_started and not first.warm_started
    # Multipliers only count with warm starts enabled, and only both of them.
    off = IpoptSolver(_projection_problem(), IpoptOptions(warm_start=False))
    args = (first.x, [4.05], [-10, -10], [10, 10], [1], [2])
    assert not off.solve(*args, first.lam_x, first.lam_g).warm_started
    assert not solver.solve(*args, first.lam_x, None).warm_started


def test_infeasible_problem_is_a_failed_result() -> None:
    x = ca.MX.sym("x", 1)
    p = ca.MX.sym("p", 0)
    problem = NLPProblem(x=x, p=p, f=x ** 2, g=ca.vertcat(x, -x))
    result = IpoptSolver(problem).solve([0], [], [-1], [1], [1, 1], [2, 2])
    assert not result.success
    assert "Infeasible" in result.status


def test_iteration_cap_is_a_failed_result() -> None:
    x = ca.MX.sym("x", 2)
    rosenbrock = (1 - x[0]) ** 2 + 100 * (x[1] - x[0] ** 2) ** 2
    problem = NLPProblem(x=x, p=ca.MX.sym("p", 0), f=rosenbrock, g=ca.MX(0, 1))
    result = IpoptSolver(problem, IpoptOptions(max_iter=2)).solve(
        [-1.5, 2], [], [-5, -5], [5, 5], [], [])
    assert not result.success
    assert result.status == "Maximum_Iterations_Exceeded"
    assert result.iterations == 2


def test_exception_inside_the_solver_is_a_failed_result() -> None:
    solver = IpoptSolver(_projection_problem())
    # lbg > ubg makes CasADi raise inside the call.
    result = solver.solve([0, 0], [1.0], [-10, -10], [10, 10], [3], [2])
    assert not result.success
    assert result.status.startswith("exception:")
    assert np.all(np.isnan(result.x))


def test_nan_objective_is_a_failed_result() -> None:
    x = ca.MX.sym("x", 1)
    p = ca.MX.sym("p", 1)
    problem = NLPProblem(x=x, p=p, f=ca.sqrt(x - p) + x ** 2, g=ca.MX(0, 1))
    result = IpoptSolver(problem).solve([0.0], [1.0], [-1], [0.5], [], [])
    assert not result.success


def test_bad_input_raises_before_solving() -> None:
    solver = IpoptSolver(_projection_problem())
    with pytest.raises(SolverInputError, match="x0"):
        solver.solve([0, 0, 0], [1.0], [-10, -10], [10, 10], [1], [2])
    with pytest.raises(SolverInputError, match="p"):
        solver.solve([0, 0], [np.nan], [-10, -10], [10, 10], [1], [2])
    assert solver.n_solves == 0
    # Infinite bounds are allowed.
    assert solver.solve([0, 0], [1.5], [-np.inf] * 2, [np.inf] * 2, [1], [2]).success


@pytest.mark.parametrize("field,value", [("max_iter", 0), ("max_iter", 2.7),
                                         ("max_iter", True), ("max_iter", "5"),
                                         ("max_iter", math.inf), ("tol", -1.0),
                                         ("max_cpu_time", float("nan")),
                                         ("max_cpu_time", -math.inf), ("max_cpu_time", 0.0),
                                         ("tol", math.inf), ("warm_mu_init", True)])
def test_bad_options_raise(field: str, value: float) -> None:
    with pytest.raises(SolverInputError, match=field):
        IpoptOptions(**{field: value})


def test_infinite_cpu_time_removes_the_cap() -> None:
    capped, uncapped = IpoptOptions(max_cpu_time=0.5), IpoptOptions(max_cpu_time=math.inf)
    for warm in (False, True):
        assert capped.casadi_options(warm)["ipopt"]["max_cpu_time"] == 0.5
        assert "max_cpu_time" not in uncapped.casadi_options(warm)["ipopt"]


def test_problem_checks_shapes() -> None:
    x = ca.MX.sym("x", 2, 2)
    with pytest.raises(SolverInputError, match="x"):
        NLPProblem(x=x, p=ca.MX.sym("p"), f=ca.sum1(ca.vec(x)), g=ca.MX(0, 1))


def test_a_jit_solver_solves_as_the_plain_one_and_leaves_no_files(tmp_path, monkeypatch
                                                                   ) -> None:
    """IpoptOptions(jit=True): the same solution, and nothing written into the working
    directory (casadi.nlpsol puts its JIT source there whatever its options say; 18 MB of
    them once reached a commit) while the working directory is restored."""
    monkeypatch.chdir(tmp_path)
    problem = _projection_problem()
    plain = IpoptSolver(problem).solve([0.0, 0.0], [3.0], [-10, -10], [10, 10], [1.0], [2.0])
    compiled = IpoptSolver(problem, IpoptOptions(jit=True)).solve(
        [0.0, 0.0], [3.0], [-10, -10], [10, 10], [1.0], [2.0])
    np.testing.assert_allclose(compiled.x, plain.x, atol=1e-8)
    assert Path.cwd() == tmp_path and list(tmp_path.iterdir()) == []
