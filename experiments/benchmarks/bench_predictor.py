"""Benchmark of the ellipsoidal predictor: a T = 5 tube and its Jacobian w.r.t. k.

For the pendulum and the cart-pole, a ``GPResidualModel`` with 150 training points is fitted
to true transitions (fitting is not timed). Timed: building the CasADi graph of
``rollout_function(5)`` and of its Jacobian w.r.t. the feed-forward inputs (Python graph
construction), and evaluating each (median and interquartile range over repeats), for
every eigenvalue bound. Lipschitz constants are placeholders (all 1.0): they change the
numbers, not the cost.

Run from the repository root: ``python experiments/benchmarks/bench_predictor.py``.
"""

from __future__ import annotations

import time
from typing import Callable

import casadi as ca
import numpy as np

from safempc.models.cartpole import CartPole
from safempc.models.gp import GPResidualModel
from safempc.models.residual import LipschitzConstants
from safempc.eigen_bounds import EIGENVALUE_BOUNDS
from safempc.predictor import EllipsoidalPredictor

HORIZON = 5
N_POINTS = 150
REPEATS = 200


def _stats(function: Callable[[], object], repeats: int = REPEATS) -> tuple[float, float, float]:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        function()
        times.append(time.perf_counter() - start)
    q1, median, q3 = np.percentile(np.array(times) * 1e3, [25, 50, 75])
    return median, q1, q3


def _fit(plant, half: np.ndarray, rng: np.random.Generator) -> GPResidualModel:  # type: ignore
    prior = plant.prior()
    Z = rng.uniform(-half, half, size=(N_POINTS, half.size))
    X, U = Z[:, :plant.n_x], Z[:, plant.n_x:]
    return GPResidualModel(max_points=N_POINTS).fit(Z, plant.step(X, U) - prior(X, U))


def bench(name: str, plant, half: np.ndarray) -> None:  # type: ignore[no-untyped-def]
    rng = np.random.default_rng(0)
    model = _fit(plant, half, rng)
    prior = plant.prior()
    n_x, n_u = plant.n_x, plant.n_u
    lipschitz = LipschitzConstants(np.ones(n_x), np.ones(n_x))
    theta = model.parameter_vector()
    x0 = 0.1 * rng.standard_normal(n_x)
    k = 0.1 * rng.standard_normal((n_u, HORIZON))
    K = 0.1 * rng.standard_normal((n_u, n_x * HORIZON))
    print(f"\n{name}: n_x={n_x}, n_u={n_u}, GP points={model.Z_.shape[0]}, T={HORIZON}, "
          f"theta={theta.size}")
    print(f"{'bound':<11} {'build tube':>11} {'eval tube [ms]':>22} "
          f"{'build jac':>10} {'eval jac w.r.t. k [ms]':>24}")
    for bound in EIGENVALUE_BOUNDS:
        predictor = EllipsoidalPredictor(prior, model, lipschitz, 2.0, eigenvalue_bound=bound)
        start = time.perf_counter()
        tube = predictor.rollout_function(HORIZON)
        build = (time.perf_counter() - start) * 1e3
        start = time.perf_counter()
        ks = ca.MX.sym("k", n_u, HORIZON)
        centres, shapes = tube(x0, ks, K, theta)
        out = ca.vertcat(ca.vec(centres), ca.vec(shapes))
        jac = ca.Function("tube_jacobian", [ks], [ca.jacobian(out, ca.vec(ks))])
        build_jac = (time.perf_counter() - start) * 1e3
        tube(x0, k, K, theta)
        jac(k)
        t_med, t_q1, t_q3 = _stats(lambda: tube(x0, k, K, theta))
        j_med, j_q1, j_q3 = _stats(lambda: jac(k))
        print(f"{bound:<11} {build:9.1f}ms {t_med:8.3f} [{t_q1:.3f}, {t_q3:.3f}] "
              f"{build_jac:8.1f}ms {j_med:10.3f} [{j_q1:.3f}, {j_q3:.3f}]")


def main() -> None:
    from safempc.models.pendulum import InvertedPendulum

    print("median [interquartile range] over", REPEATS, "evaluations; build = graph "
          "construction in Python")
    bench("pendulum", InvertedPendulum(), np.array([0.4, 1.5, 1.0]))
    bench("cart-pole", CartPole(), np.array([1.0, 1.0, 0.3, 1.0, 4.0]))


if __name__ == "__main__":
    main()
