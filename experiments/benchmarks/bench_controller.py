"""Benchmark of the SafeMPC controller in closed loop on the true plants (noise on).

Per plant, GP size and horizon T in 1..5, one closed-loop run (seed 0, starting at the
origin, GP updated after every step) with the plants' default :class:`safempc.SetupRecipe`
(hyperparameters fitted once from seed 1234 and fixed, 25 initial transitions and the
sampled Lipschitz constants from seed 0, then the run's noise seed drawn from that
generator: the setups of the closed-loop tests). The pendulum explores
(``objective="exploration"``); the cart-pole tracks the cart to x = 2.5 m. Printed per run:
median / p90 / max solve time, median Ipopt iterations, the share of steps with a new
feasible plan, the fallback counts (shifted plan / backup), the median time of one
``controller.update_model``, the median solve time and iterations of the warm-started
solves, a same-process cold-start baseline (``plan_once`` from the backup guess at every
10th visited state, not applied) and, from Ipopt's statistics, the share of solve time
spent in the Lagrangian Hessian and in the constraint Jacobian.

Cases:

- ``pendulum/25``: ``max_points=25``; the GP starts full, and ``update_model`` still runs
  every step: beyond 25 points the subset is re-selected greedily (maximum variance) and
  refactorised, so the NLP always sees 25 points of fresh data and the update time is
  that of a re-selection, not of a rank-one extension.
- ``pendulum/150`` and ``cartpole/150``: ``max_points=150``, the GP grows from 25 points
  by one per step (rank-one extensions). The NLP is padded to 150 slots from the start,
  so its cost per iteration is that of 150 points throughout.

Timing notes: ``OPENBLAS_NUM_THREADS=1`` (and OMP/MKL) is set before numpy is imported,
because the machine has 2 cores and BLAS threads make the timings erratic. Hyperparameter
fits and Lipschitz estimates are not timed. Run nothing else at the same time.

Run from the repository root: ``python experiments/benchmarks/bench_controller.py [--quick]``
(``--quick``: 30 steps per run instead of 100; the 150-point GPs then grow to 55 points
only).
"""

from __future__ import annotations

import os

for _name in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_name, "1")

import argparse  # noqa: E402
import time  # noqa: E402
from dataclasses import dataclass  # noqa: E402
from typing import Any, Sequence  # noqa: E402

import numpy as np  # noqa: E402

import safempc as sm  # noqa: E402
from safempc.plan import InputSource  # noqa: E402
from safempc.simulation import simulate  # noqa: E402
from safempc.solvers import IpoptOptions, SolveResult  # noqa: E402

HORIZONS = (1, 2, 3, 4, 5)
COLD_EVERY = 10
TARGETS = {("pendulum", 25): (5.0, 0.99), ("pendulum", 150): (15.0, 0.99),
           ("cartpole", 150): (60.0, 0.95)}
UPDATE_TARGET_MS = 5.0


HYPER_SEED = 1234
SEED = 0
PLANTS = {"pendulum": sm.InvertedPendulum, "cartpole": sm.CartPole}
#: The cart-pole's tracking objective: the cart to x = 2.5 m, beyond the safe set.
CARTPOLE_TRACKING = sm.TrackingCost(np.diag([1.0, 0.1, 1.0, 0.1]), np.array([[0.1]]),
                                    target=np.array([2.5, 0.0, 0.0, 0.0]))


@dataclass
class Setup:
    """A plant, its controller (learning GP) and the run's generator."""

    plant: Any
    gp: sm.GPResidualModel
    controller: sm.SafeMPC
    rng: np.random.Generator


def make_setup(plant_name: str, horizon: int, max_points: int,
               solver: IpoptOptions) -> Setup:
    """The closed-loop setup of one case (the recipe's steps are not timed)."""
    plant = PLANTS[plant_name]()
    recipe = sm.SetupRecipe.for_plant(plant)
    hyper = recipe.fit_hyperparameters(plant, np.random.default_rng(HYPER_SEED))
    rng = np.random.default_rng(SEED)
    learned = recipe.prepare(plant, rng, hyperparameters=hyper)
    run_rng = np.random.default_rng(int(rng.integers(2**31)))
    gp = recipe.initial_gp(hyper, learned.Z, learned.Y, max_points)
    objective: dict[str, Any] = ({"objective": "exploration"} if plant_name == "pendulum"
                                 else {"objective": "tracking",
                                       "tracking": CARTPOLE_TRACKING})
    config = sm.SafeMPCConfig.for_plant(plant, horizon=horizon, lipschitz=learned.lipschitz,
                                        solver=solver, **objective)
    controller = sm.SafeMPC(config, plant.prior(), gp, sm.LQRBackup.for_plant(plant))
    return Setup(plant=plant, gp=gp, controller=controller, rng=run_rng)


@dataclass
class Row:
    """The numbers of one closed-loop run."""

    plant: str
    points: int
    horizon: int
    steps: int
    feasible: float
    shifted: int
    backup: int
    median_ms: float
    p90_ms: float
    max_ms: float
    median_iterations: float
    warm_ms: float
    warm_iterations: float
    cold_ms: float
    cold_iterations: float
    hessian_share: float
    jacobian_share: float
    update_ms: float
    final_points: int


class _Timed:
    """The controller as ``simulate`` sees it, with ``update_model`` timed and a cold
    baseline solved (not applied) at every ``COLD_EVERY``-th state."""

    def __init__(self, controller: Any) -> None:
        self.controller = controller
        self.update_times: list[float] = []
        self.results: list[tuple[bool, SolveResult]] = []      # (warm?, result)
        self.cold: list[SolveResult] = []
        self._baseline = False
        self._n = 0
        solver = controller.solver
        original = solver.solve

        def solve(*args: Any, **kwargs: Any) -> SolveResult:
            result = original(*args, **kwargs)
            (self.cold.append(result) if self._baseline
             else self.results.append((result.warm_started, result)))
            return result

        solver.solve = solve

    @property
    def info(self) -> Any:
        return self.controller.info

    def step(self, x: np.ndarray) -> np.ndarray:
        if self._n % COLD_EVERY == 0:
            self._baseline = True
            try:
                self.controller.plan_once(x)
            finally:
                self._baseline = False
        self._n += 1
        return self.controller.step(x)

    def update_model(self, x: np.ndarray, u: np.ndarray, x_next: np.ndarray) -> None:
        start = time.perf_counter()
        self.controller.update_model(x, u, x_next)
        self.update_times.append(time.perf_counter() - start)


def _share(results: list[SolveResult], key: str) -> float:
    """Share of the solvers' total wall time spent in the timer ``key``."""
    part = sum(float(r.stats.get(key, 0.0)) for r in results)
    total = sum(float(r.stats.get("t_wall_total", 0.0)) for r in results)
    return part / total if total > 0 else float("nan")


def run_case(plant: str, points: int, horizon: int, n_steps: int) -> Row:
    """One closed-loop run and its numbers."""
    setup = make_setup(plant, horizon, points, IpoptOptions(record_time=True))
    timed = _Timed(setup.controller)
    record = simulate(setup.plant, timed, np.zeros(setup.plant.n_x), n_steps, learn=True,
                      rng=setup.rng)
    times = record.solve_times * 1e3
    counts = record.source_counts()
    warm = [r for w, r in timed.results if w]
    every = [r for _, r in timed.results]

    def med(values: Sequence[float]) -> float:
        return float(np.median(values)) if len(values) else float("nan")

    return Row(plant=plant, points=points, horizon=horizon, steps=record.n_steps,
               feasible=float(np.mean(record.feasible)),
               shifted=counts.get(InputSource.SHIFTED.value, 0),
               backup=counts.get(InputSource.BACKUP.value, 0),
               median_ms=float(np.median(times)), p90_ms=float(np.percentile(times, 90)),
               max_ms=float(times.max()), median_iterations=med(record.iterations),
               warm_ms=med([r.solve_time * 1e3 for r in warm]),
               warm_iterations=med([r.iterations for r in warm]),
               cold_ms=med([r.solve_time * 1e3 for r in timed.cold]),
               cold_iterations=med([r.iterations for r in timed.cold]),
               hessian_share=_share(every, "t_wall_nlp_hess_l"),
               jacobian_share=_share(every, "t_wall_nlp_jac_g"),
               update_ms=med(np.array(timed.update_times) * 1e3),
               final_points=int(setup.gp.Z_.shape[0]))


HEADER = (f"{'case':<13} {'T':>1} {'feas':>6} {'shift':>5} {'bkup':>4} {'med ms':>7} "
          f"{'p90':>7} {'max':>7} {'it':>4} {'warm ms':>7} {'it':>4} {'cold ms':>7} "
          f"{'it':>4} {'cold/warm':>9} {'hess':>5} {'jac':>5} {'upd ms':>6} {'pts':>4}")


def format_row(row: Row) -> str:
    """One table line."""
    ratio = row.cold_ms / row.warm_ms if row.warm_ms > 0 else float("nan")
    return (f"{row.plant + '/' + str(row.points):<13} {row.horizon:>1} "
            f"{row.feasible:>6.1%} {row.shifted:>5d} {row.backup:>4d} {row.median_ms:>7.1f} "
            f"{row.p90_ms:>7.1f} {row.max_ms:>7.1f} {row.median_iterations:>4.0f} "
            f"{row.warm_ms:>7.1f} {row.warm_iterations:>4.0f} {row.cold_ms:>7.1f} "
            f"{row.cold_iterations:>4.0f} {ratio:>9.2f} {row.hessian_share:>5.0%} "
            f"{row.jacobian_share:>5.0%} {row.update_ms:>6.2f} {row.final_points:>4d}")


def targets(rows: list[Row]) -> list[str]:
    """The targets at T = 5 and for the model update: met or not."""
    lines = []
    for (plant, points), (limit, share) in TARGETS.items():
        row = next((r for r in rows if (r.plant, r.points, r.horizon) == (plant, points, 5)),
                   None)
        if row is None:
            continue
        ok = row.median_ms <= limit and row.feasible >= share
        lines.append(f"  {plant}/{points} T=5: median {row.median_ms:.1f} ms (<= {limit:g}), "
                     f"feasible {row.feasible:.1%} (>= {share:.0%}): "
                     f"{'MET' if ok else 'NOT MET'}")
    worst = max(r.update_ms for r in rows)
    lines.append(f"  model update: largest median {worst:.2f} ms (<= {UPDATE_TARGET_MS:g}): "
                 f"{'MET' if worst <= UPDATE_TARGET_MS else 'NOT MET'}")
    return lines


def main(argv: Sequence[str] | None = None) -> int:
    """Run every case and print the table."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="30 steps per run, not 100")
    args = parser.parse_args(argv)
    n_steps = 30 if args.quick else 100
    start = time.perf_counter()
    print(f"SafeMPC closed loop, {n_steps} steps per run, seed 0, noise on; "
          f"OPENBLAS_NUM_THREADS={os.environ['OPENBLAS_NUM_THREADS']}")
    print("feas = share of steps with a new verified plan; shift/bkup = fallback counts; "
          "warm = solves started from the shifted solution and multipliers; cold = "
          f"plan_once from the backup guess at every {COLD_EVERY}th state (not applied); "
          "hess/jac = share of Ipopt wall time in the Lagrangian Hessian / constraint "
          "Jacobian; upd = median update_model; pts = GP points at the end\n")
    print(HEADER)
    rows = []
    for plant, points in (("pendulum", 25), ("pendulum", 150), ("cartpole", 150)):
        for horizon in HORIZONS:
            row = run_case(plant, points, horizon, n_steps)
            rows.append(row)
            print(format_row(row), flush=True)
    print("\nTargets:")
    print("\n".join(targets(rows)))
    print(f"\nwall time {time.perf_counter() - start:.0f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
