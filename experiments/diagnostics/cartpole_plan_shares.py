"""Where a cart-pole SafeMPC plans: the share of steps with a new plan inside the safe
set and outside it.

A plan's tube must end in X_safe after T steps, and the backup that keeps the state in X
does not keep it in X_safe (the shipped set is where the backup is safe, not an invariant
set of it). Without a performance trajectory (H = 0) the short-horizon tracking drives the
cart away from its target, out of X_safe in x (a nominal MPC on the true plant with a
perfect model does the same), and from there few tubes fit. This prints, per SafeMPC
(T, H) of the finished units of a run: the share of steps that start in X_safe, the plan
share of those steps and of the others, and the plan share over all steps. With
``--per-seed`` it prints, per finished unit, how many steps of each episode applied a new
plan.

Run from the repository root::

    python -m experiments.diagnostics.cartpole_plan_shares RUN_DIR [RUN_DIR ...]
    python -m experiments.diagnostics.cartpole_plan_shares --per-seed RUN_DIR

``RUN_DIR`` is a cart-pole run or a sweep of them; unfinished units are left out.
"""

from __future__ import annotations

import argparse
from collections import defaultdict
from pathlib import Path
from typing import Any, Iterator, Sequence

import numpy as np
from numpy.typing import NDArray

import safempc as sm
from experiments import cartpole_episodes
from experiments.registry import load_config
from experiments.results import expand_sweeps


def plan_shares(states: NDArray[np.float64], feasible: NDArray[np.bool_],
                safe_set: sm.Polytope) -> NDArray[np.int64]:
    """Counts ``[inside and planned, inside, outside and planned, outside]``.

    Parameters
    ----------
    states : ndarray, shape (..., L + 1, n_x)
        Each episode's states (the last one has no step).
    feasible : ndarray of bool, shape (..., L)
        Whether the step applied a new verified plan.
    safe_set : Polytope
    """
    starts = np.asarray(states)[..., :-1, :]
    inside = safe_set.contains(starts.reshape(-1, starts.shape[-1]), tol=1e-9)
    planned = np.asarray(feasible, dtype=bool).reshape(-1)
    return np.array([np.sum(inside & planned), np.sum(inside),
                     np.sum(~inside & planned), np.sum(~inside)], dtype=np.int64)


def finished_safempc_units(runs: Sequence[Path]
                           ) -> Iterator[tuple[sm.Polytope, dict[str, Any], dict[str, np.ndarray]]]:
    """Each finished SafeMPC unit of the cart-pole runs (or sweeps of them) ``runs``:
    ``(terminal set of its run, unit, metrics)``."""
    for run in expand_sweeps(runs):
        _, config = load_config(run)
        safe_set = cartpole_episodes.safe_set(config)   # the run's terminal set
        for unit in cartpole_episodes.units(config):
            if unit["controller"] == "safempc" and run.unit_path(unit["key"]).exists():
                yield safe_set, unit, run.load_unit(unit["key"])


def print_per_seed(runs: Sequence[Path]) -> None:
    """One line per finished SafeMPC unit: T, H, seed and the number of steps of each
    episode that applied a new verified plan (of the episode's length)."""
    print("T  H  seed  steps with a new plan, per episode (of L)")
    for _, unit, metrics in finished_safempc_units(runs):
        feasible = np.asarray(metrics["feasible"], dtype=bool)     # (episodes, L)
        per_episode = " ".join(f"{n:>3}" for n in feasible.sum(axis=1))
        print(f"{unit['horizon']:<2} {unit['perf_horizon']:<2} {unit['seed']:>4}  "
              f"{per_episode}  (L = {feasible.shape[1]})")


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("runs", nargs="+", type=Path)
    parser.add_argument("--per-seed", action="store_true",
                        help="per unit, the steps of each episode with a new plan")
    args = parser.parse_args(argv)
    if args.per_seed:
        print_per_seed(args.runs)
        return 0
    counts: dict[tuple[int, int], NDArray[np.int64]] = defaultdict(lambda: np.zeros(4, int))
    seeds: dict[tuple[int, int], int] = defaultdict(int)
    for safe_set, unit, metrics in finished_safempc_units(args.runs):
        group = (unit["horizon"], unit["perf_horizon"])
        counts[group] += plan_shares(metrics["states"], metrics["feasible"], safe_set)
        seeds[group] += 1
    print("T  H  seeds  steps in X_safe  plan share there  outside  all")
    for (T, H), (in_plan, inside, out_plan, outside) in sorted(counts.items()):
        total = inside + outside
        print(f"{T:<2} {H:<2} {seeds[T, H]:>5}  {inside / total:>15.0%}  "
              f"{in_plan / max(inside, 1):>16.0%}  {out_plan / max(outside, 1):>7.0%}  "
              f"{(in_plan + out_plan) / total:>4.0%}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
