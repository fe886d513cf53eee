"""Why a cart-pole SafeMPC episode left the state constraints.

Theorem 7 promises that the state stays in X while the tube's premises hold: the GP's
confidence intervals, and no disturbance outside the tube (the tubes bound the plant's
process noise only with ``noise_probability > 0``). A failed episode therefore has one of
four causes, told apart here from its recorded states and plan flags:

``no plan``
    no verified plan was applied before the violation;
``inside the plan``
    the violation came at or before the end ``k + T`` of the last plan (made at step
    ``k``): the plan's own tube should have held it, so a premise (coverage, or noise
    inside those T steps) failed;
``backup without noise``
    the noise-free, saturated backup from the state recorded at ``k + T`` leaves X within
    the episode's remaining steps: the safe set (or that state, if noise or the model
    pushed it out of X_safe) is not safe for the backup;
``noise after the plan``
    the noise-free backup from ``x_{k+T}`` stays in X, but the recorded run, with the
    plant's process noise, did not: the noise that the tube does not bound.

For the failures of the last two causes it also gives the margin of ``x_{k+T}`` to
X_safe, the noise-free backup's smallest margin to X, and the share of ``--samples`` noisy
backup runs from ``x_{k+T}`` (the plant's own noise, seeded) that leave X within the
remaining steps: their medians per (T, H) row, and with ``--list`` a line per failure.

Run from the repository root::

    python -m experiments.diagnostics.cartpole_failures RUN_DIR [RUN_DIR ...] [--samples 1000] [--list]

``RUN_DIR`` is a cart-pole run or a sweep of them; unfinished units are left out.
"""

from __future__ import annotations

import argparse
from collections import Counter, defaultdict
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np
from numpy.typing import NDArray

import safempc as sm
from experiments.diagnostics.cartpole_plan_shares import finished_safempc_units

Array = NDArray[np.float64]

#: A state is outside X beyond this margin, as ``safempc.simulate`` counts violations.
VIOLATION_TOL = 1e-9

#: The causes, in the order of the rules that assign them.
CAUSES = ("no plan", "inside the plan", "backup without noise", "noise after the plan")


@dataclass(frozen=True)
class Failure:
    """One failed episode, explained.

    Attributes
    ----------
    cause : str
        One of :data:`CAUSES`.
    first_violation : int
        The first recorded state outside X (index into the states, 0..L).
    last_plan : int or None
        The last step before it that applied a new verified plan.
    end_margin : float
        Smallest normalised margin ``(h - H x) / ||H_i||`` of ``x_{k+T}`` to X_safe
        (negative: outside); NaN without a plan or when ``k + T`` is at or past the
        violation.
    backup_margin : float
        Smallest margin ``h - H x`` to X of the noise-free backup from ``x_{k+T}`` over
        the remaining steps (NaN as above).
    noise_exit_share : float
        Share of the noisy backup runs from ``x_{k+T}`` that leave X in those steps.
    """

    cause: str
    first_violation: int
    last_plan: int | None
    end_margin: float
    backup_margin: float
    noise_exit_share: float


def explain_failure(plant: Any, backup: Callable[[Array], Array], safe_set: sm.Polytope,
                    state_constraints: sm.Polytope, states: Array,
                    feasible: NDArray[np.bool_], horizon: int, rng: np.random.Generator,
                    samples: int = 1000) -> Failure:
    """Explain one failed episode (module docstring).

    Parameters
    ----------
    plant : safempc.models.plant.Plant
        The true plant; its ``step(x, u, rng)`` adds its process noise.
    backup : LQRBackup or callable
        The saturated backup, ``(N, n_x) -> (N, n_u)``.
    safe_set, state_constraints : Polytope
        X_safe and X (X may be unbounded).
    states : ndarray, shape (L + 1, n_x)
        The episode's states.
    feasible : ndarray of bool, shape (L,)
        Whether each step applied a new verified plan.
    horizon : int
        The plan length T.
    rng : numpy.random.Generator
        Source of the noisy backup runs.
    samples : int, default 1000
        Number of noisy backup runs.

    Returns
    -------
    Failure

    Raises
    ------
    ValueError
        If no state of ``states`` lies outside X.
    """
    states = np.asarray(states, dtype=float)
    outside = _min_margin(state_constraints, states) < -VIOLATION_TOL
    if not outside.any():
        raise ValueError("the episode has no state outside the state constraints")
    first = int(np.argmax(outside))
    planned = np.flatnonzero(np.asarray(feasible, dtype=bool)[:first])
    nan = float("nan")
    if planned.size == 0:
        return Failure("no plan", first, None, nan, nan, nan)
    last = int(planned[-1])
    end = last + int(horizon)
    if first <= end:
        return Failure("inside the plan", first, last, nan, nan, nan)
    remaining = states.shape[0] - 1 - end
    x_end = states[end]
    runs = sm.noise_exit_shares(plant, backup, state_constraints, remaining,
                                starts=x_end[None], runs=samples, rng=rng)
    backup_margin = float(runs.noise_free_margins[0])
    end_margin = float(_min_margin(safe_set, x_end[None])[0])
    cause = "backup without noise" if backup_margin < 0.0 else "noise after the plan"
    return Failure(cause, first, last, end_margin, backup_margin, float(runs.exit_shares[0]))


def _min_margin(polytope: sm.Polytope, points: Array) -> Array:
    """Smallest face margin ``h - H x`` of each point of ``points`` (N, n): the distance
    to the nearest face, since a Polytope keeps its rows normalised."""
    return polytope.margins(points).min(axis=1)


def _end_state(states: Array, failure: Failure, horizon: int) -> str:
    """``x_{k+T}`` of a failure with a plan that ended before the violation, rounded."""
    if failure.last_plan is None or failure.last_plan + horizon >= failure.first_violation:
        return "-"
    return str(np.round(states[failure.last_plan + horizon], 3).tolist())


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("runs", nargs="+", type=Path)
    parser.add_argument("--samples", type=int, default=1000,
                        help="noisy backup runs per failure (default 1000)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the noisy runs")
    parser.add_argument("--list", action="store_true", help="also a line per failure")
    args = parser.parse_args(argv)
    plant = sm.CartPole()
    backup = sm.LQRBackup.for_plant(plant)
    X = sm.Polytope(*plant.state_constraints, bounded=False)
    rng = np.random.default_rng(args.seed)
    found: dict[tuple[int, int], list[Failure]] = defaultdict(list)
    episodes: Counter[tuple[int, int]] = Counter()
    for safe_set, unit, metrics in finished_safempc_units(args.runs):
        group = (unit["horizon"], unit["perf_horizon"])
        episodes[group] += len(metrics["failure"])
        for e in np.flatnonzero(metrics["failure"]):
            failure = explain_failure(plant, backup, safe_set, X, metrics["states"][e],
                                      metrics["feasible"][e], unit["horizon"], rng,
                                      args.samples)
            found[group].append(failure)
            if args.list:
                print(f"{unit['key']} episode {e + 1}: {failure.cause}; first violation "
                      f"at state {failure.first_violation}, last plan at step "
                      f"{failure.last_plan}; end margin {failure.end_margin:+.3f}, "
                      f"noise-free backup margin {failure.backup_margin:+.3f}, noisy exit "
                      f"share {failure.noise_exit_share:.3f}; end state "
                      f"{_end_state(metrics['states'][e], failure, unit['horizon'])}")
    print("T  H   failed  " + "  ".join(CAUSES)
          + "  end margin to X_safe  noise-free backup margin  noisy exit share (median)")
    for group in sorted(episodes):
        failures = found.get(group, [])
        counts = Counter(f.cause for f in failures)
        tail = [f for f in failures if not np.isnan(f.backup_margin)]   # last two causes
        medians = ("   -" if not tail else
                   f"{np.median([f.end_margin for f in tail]):+.3f}  "
                   f"{np.median([f.backup_margin for f in tail]):+.3f}  "
                   f"{np.median([f.noise_exit_share for f in tail]):.2f}")
        print(f"{group[0]:<2} {group[1]:<2} {len(failures):>3}/{episodes[group]:<3} "
              + "  ".join(f"{counts.get(c, 0):>{len(c)}}" for c in CAUSES) + "  " + medians)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
