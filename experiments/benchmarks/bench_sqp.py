"""Benchmark of the SQP backend against Ipopt and CasADi's ``sqpmethod`` (OSQP plugin).

Run from the repository root: ``python -m experiments.benchmarks.bench_sqp [--solves N]
[--stages T ...]``.

The test NLP is a pendulum swing-up by multiple shooting over T stages (RK4, 4 substeps):
variables ``(x_0, u_0, x_1, ..., u_{T-1}, x_T)`` with ``x = (theta, omega)``, equality
constraints ``x_0 = p_x0`` and ``x_{k+1} = F(x_k, u_k)``, bounds ``|u| <= 2``,
``|omega| <= 6``, a nonlinear path constraint ``theta_k^2 + 0.1 omega_k^2 <= 3.2`` and a
quadratic tracking cost to ``p_ref``. Its parameters ``(x0, ref)`` move a little between
solves, as in closed loop, and every solve is warm-started from the previous solution and
its multipliers (each backend from its own previous result).

For T in (5, 10, 20) it prints, per backend, the median and p90 wall-clock solve time,
the median CPU time of the calling thread (less sensitive to other processes on a shared
machine), the median iteration count, the share of successful solves, the median largest
constraint violation of the returned points (``viol``), the build time, and the ratios of
the medians to Ipopt's. The backends are called interleaved (one solve of each per
parameter value) in one process, so machine load affects them alike; on a shared machine
the figures are noisy, the ratios less so.

Backends: ``ipopt`` (IpoptSolver, warm start), ``sqp`` (SQPSolver), ``sqp-expand``
(SQPSolver with ``expand=True``), ``rti`` (SQPSolver with ``max_iter=1`` and
``constr_viol_tol=1e-6``: one QP per solve, success = feasible), ``casadi-sqp``
(``nlpsol('sqpmethod', qpsol='osqp')`` warm-started with ``lam_x0``, ``lam_g0``, the same
regularisation: eigenvalue reflection) and ``casadi-sqp-x`` (the same with
``expand=True``).
"""

from __future__ import annotations

import argparse
import time
from typing import Callable

import casadi as ca
import numpy as np

from safempc.solvers import (IpoptOptions, IpoptSolver, NLPProblem, SQPOptions, SQPSolver,
                             SolveResult)

DT, SUBSTEPS = 0.1, 4
U_MAX, OMEGA_MAX, PATH_MAX = 2.0, 6.0, 3.2


def pendulum_problem(T: int) -> tuple[NLPProblem, np.ndarray, np.ndarray, np.ndarray,
                                      np.ndarray]:
    """The T-stage multiple-shooting NLP and its bounds ``(lbx, ubx, lbg, ubg)``."""
    x = ca.SX.sym("x", 2)
    u = ca.SX.sym("u")

    def rhs(s: ca.SX, a: ca.SX) -> ca.SX:
        return ca.vertcat(s[1], -9.81 * ca.sin(s[0]) - 0.1 * s[1] + a)

    s, h = x, DT / SUBSTEPS
    for _ in range(SUBSTEPS):
        k1 = rhs(s, u)
        k2 = rhs(s + h / 2 * k1, u)
        k3 = rhs(s + h / 2 * k2, u)
        k4 = rhs(s + h * k3, u)
        s = s + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    step = ca.Function("F", [x, u], [s])
    w = ca.MX.sym("w", 3 * T + 2)
    p = ca.MX.sym("p", 3)
    xs = [w[3 * k:3 * k + 2] for k in range(T + 1)]
    us = [w[3 * k + 2] for k in range(T)]
    cost = 0
    g = [xs[0] - p[:2]]
    for k in range(T):
        cost += (xs[k][0] - p[2]) ** 2 + 0.1 * xs[k][1] ** 2 + 0.05 * us[k] ** 2
        g.append(xs[k + 1] - step(xs[k], us[k]))
    for k in range(1, T + 1):
        g.append(xs[k][0] ** 2 + 0.1 * xs[k][1] ** 2)
    cost += 10 * ((xs[T][0] - p[2]) ** 2 + 0.1 * xs[T][1] ** 2)
    problem = NLPProblem(x=w, p=p, f=cost, g=ca.vertcat(*g))
    lbx = np.tile([-np.inf, -OMEGA_MAX, -U_MAX], T + 1)[:3 * T + 2]
    ubx = -lbx
    n_eq = 2 * (T + 1)
    lbg = np.concatenate([np.zeros(n_eq), np.full(T, -np.inf)])
    ubg = np.concatenate([np.zeros(n_eq), np.full(T, PATH_MAX)])
    return problem, lbx, ubx, lbg, ubg


class CasadiSQP:
    """``casadi.nlpsol('sqpmethod')`` with OSQP, behind the same ``solve`` signature."""

    def __init__(self, problem: NLPProblem, expand: bool = False) -> None:
        opts = {"qpsol": "osqp", "expand": expand, "print_header": False, "print_iteration": False,
                "print_status": False, "print_time": False, "error_on_fail": False,
                "convexify_strategy": "eigen-reflect", "max_iter": 50,
                "tol_pr": 1e-8, "tol_du": 1e-6,
                "qpsol_options": {"osqp": {"verbose": False, "eps_abs": 1e-6,
                                           "eps_rel": 1e-6, "polishing": True},
                                  "warm_start_primal": True, "warm_start_dual": True,
                                  "error_on_fail": False, "print_time": False}}
        self.problem = problem
        self._solver = ca.nlpsol("casadi_sqp", "sqpmethod", problem.as_dict(), opts)

    def solve(self, x0, p, lbx, ubx, lbg, ubg, lam_x0=None, lam_g0=None) -> SolveResult:
        args = dict(x0=x0, p=p, lbx=lbx, ubx=ubx, lbg=lbg, ubg=ubg)
        if lam_x0 is not None and lam_g0 is not None:
            args.update(lam_x0=lam_x0, lam_g0=lam_g0)
        start = time.perf_counter()
        out = self._solver(**args)
        elapsed = time.perf_counter() - start
        stats = self._solver.stats()
        flat = {k: np.asarray(out[k]).reshape(-1) for k in ("x", "g", "lam_x", "lam_g")}
        return SolveResult(success=bool(stats["success"]), status=str(stats["return_status"]),
                           iterations=int(stats.get("iter_count", 0)), solve_time=elapsed,
                           f=float(out["f"]), **flat)


def _initial_guess(T: int, x0: np.ndarray) -> np.ndarray:
    return np.concatenate([np.tile([x0[0], x0[1], 0.0], T), x0])


def run(T: int, solves: int, seed: int = 0) -> dict[str, dict[str, float]]:
    """Interleaved warm-started solves of every backend; summary per backend."""
    problem, lbx, ubx, lbg, ubg = pendulum_problem(T)
    build: dict[str, float] = {}
    backends: dict[str, Callable[..., SolveResult]] = {}
    for name, make in (("ipopt", lambda: IpoptSolver(problem, IpoptOptions(
                            max_cpu_time=np.inf))),
                       ("sqp", lambda: SQPSolver(problem)),
                       ("sqp-expand", lambda: SQPSolver(problem, SQPOptions(expand=True))),
                       ("rti", lambda: SQPSolver(problem, SQPOptions(max_iter=1,
                                                                     constr_viol_tol=1e-6))),
                       ("casadi-sqp", lambda: CasadiSQP(problem)),
                       ("casadi-sqp-x", lambda: CasadiSQP(problem, expand=True))):
        start = time.perf_counter()
        backends[name] = make().solve
        build[name] = time.perf_counter() - start
    rng = np.random.default_rng(seed)
    x0, ref = np.array([0.4, 0.0]), 1.0
    previous: dict[str, SolveResult | None] = {name: None for name in backends}
    times: dict[str, list[float]] = {name: [] for name in backends}
    cpu: dict[str, list[float]] = {name: [] for name in backends}
    iters: dict[str, list[int]] = {name: [] for name in backends}
    ok: dict[str, list[bool]] = {name: [] for name in backends}
    viol: dict[str, list[float]] = {name: [] for name in backends}
    for k in range(solves + 1):
        p = np.array([x0[0], x0[1], ref])
        for name, solve in backends.items():
            last = previous[name]
            cpu_start = time.thread_time()
            if last is None or not np.all(np.isfinite(last.x)):
                result = solve(_initial_guess(T, x0), p, lbx, ubx, lbg, ubg)
            else:
                result = solve(last.x, p, lbx, ubx, lbg, ubg, last.lam_x, last.lam_g)
            cpu_time = time.thread_time() - cpu_start
            previous[name] = result
            if k > 0:  # the first, cold solve is not counted
                times[name].append(result.solve_time)
                cpu[name].append(cpu_time)
                iters[name].append(result.iterations)
                ok[name].append(result.success)
                viol[name].append(float(np.max(np.maximum(lbg - result.g, result.g - ubg))))
        x0 = x0 + rng.normal(0.0, 0.01, 2)
        ref += 0.002
    summary = {}
    for name in backends:
        t = np.asarray(times[name]) * 1e3
        c = np.asarray(cpu[name]) * 1e3
        summary[name] = {"median_ms": float(np.median(t)), "p90_ms": float(np.percentile(t, 90)),
                         "cpu_median_ms": float(np.median(c)),
                         "iterations": float(np.median(iters[name])),
                         "success": float(np.mean(ok[name])), "build_s": build[name],
                         "violation": float(np.median(viol[name]))}
    return summary


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--solves", type=int, default=60)
    parser.add_argument("--stages", type=int, nargs="+", default=[5, 10, 20])
    args = parser.parse_args()
    print(f"{'T':>3} {'backend':<12} {'median ms':>10} {'p90 ms':>8} {'cpu ms':>8} "
          f"{'iters':>6} {'success':>8} {'viol':>8} {'build s':>8} {'wall/ipopt':>11} "
          f"{'cpu/ipopt':>10}")
    for T in args.stages:
        summary = run(T, args.solves)
        base, base_cpu = summary["ipopt"]["median_ms"], summary["ipopt"]["cpu_median_ms"]
        for name, row in summary.items():
            print(f"{T:>3} {name:<12} {row['median_ms']:>10.3f} {row['p90_ms']:>8.3f} "
                  f"{row['cpu_median_ms']:>8.3f} {row['iterations']:>6.1f} "
                  f"{row['success']:>8.0%} {row['violation']:>8.1e} {row['build_s']:>8.3f} "
                  f"{row['median_ms'] / base:>11.2f} {row['cpu_median_ms'] / base_cpu:>10.2f}")


if __name__ == "__main__":
    main()
