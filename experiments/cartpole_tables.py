"""The cart-pole experiment's result tables: a summary row per unit, a row per controller
and the Markdown table of the top-level README, from finished units' metrics.

The experiment (:mod:`experiments.cartpole_episodes`) writes and reads the metrics; these
functions only tabulate them.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

from experiments.learning import coverage_summary
from experiments.registry import Finished

if TYPE_CHECKING:
    from experiments.cartpole_episodes import Config

__all__ = ["summary_row", "controller_rows", "markdown_rows"]


def summary_row(config: Config, unit: dict[str, Any], u: dict[str, np.ndarray]
                ) -> dict[str, Any]:
    """The summary row of one finished unit (its metrics ``u``)."""
    times = u["solve_times"].ravel() * 1e3
    return {"controller": unit["controller"], "horizon": unit["horizon"],
            "perf_horizon": unit["perf_horizon"], "seed": unit["seed"],
            "first_cost": float(u["cost"][0]), "final_cost": float(u["cost"][-1]),
            "mean_cost": float(u["cost"].mean()),
            "failed_episodes": int(u["failure"].sum()),
            "feasible_share": float(u["feasible"].mean()),
            "n_plan": int(u["n_plan"].sum()), "n_shifted": int(u["n_shifted"].sum()),
            "n_backup": int(u["n_backup"].sum()),
            "solve_ms_median": float(np.median(times)),
            "solve_ms_max": float(times.max()),
            **coverage_summary(u.get("coverage_ratio"), config.beta)}


def controller_rows(config: Config, finished: Finished) -> list[dict[str, Any]]:
    """One row per controller over its finished seeds: failed episodes (summed), the cost
    of the first and the last episode (means over seeds), the shares of steps whose input
    came from a new plan, from the previous plan (shifted) and from the backup (the three
    add up to 1), the solve-time median and 90th percentile over all its solves, and the
    interval coverage on all its steps (:func:`experiments.learning.coverage_summary`).

    Parameters
    ----------
    config : Config
    finished : list of (unit, metrics)
        Finished units (all of them, or those of an unfinished run).
    """
    groups: dict[tuple[str, int, int], list[dict[str, np.ndarray]]] = {}
    for unit, u in finished:
        key = (unit["controller"], unit["horizon"], unit["perf_horizon"])
        groups.setdefault(key, []).append(u)
    rows = []
    for (controller, T, H), us in groups.items():
        times = np.concatenate([u["solve_times"].ravel() for u in us]) * 1e3
        steps = sum(u["feasible"].size for u in us)
        rows.append({"controller": controller, "horizon": T, "perf_horizon": H,
                     "seeds": len(us), "of_seeds": len(config.seeds),
                     "failed_episodes": int(sum(u["failure"].sum() for u in us)),
                     "episodes": int(sum(u["failure"].size for u in us)),
                     "first_cost": float(np.mean([u["cost"][0] for u in us])),
                     "final_cost": float(np.mean([u["cost"][-1] for u in us])),
                     "plan_share": float(sum(u["n_plan"].sum() for u in us) / steps),
                     "shifted_share": float(sum(u["n_shifted"].sum() for u in us) / steps),
                     "backup_share": float(sum(u["n_backup"].sum() for u in us) / steps),
                     "solve_ms_median": float(np.median(times)),
                     "solve_ms_p90": float(np.percentile(times, 90)),
                     **coverage_summary(_stacked_ratios(us), config.beta)})
    return rows


def _stacked_ratios(us: list[dict[str, np.ndarray]]) -> np.ndarray | None:
    """The coverage ratios of every unit of a group, None if one lacks them."""
    if any("coverage_ratio" not in u for u in us):
        return None
    return np.concatenate([u["coverage_ratio"].reshape(-1, u["coverage_ratio"].shape[-1])
                           for u in us])


def markdown_rows(config: Config, rows: list[dict[str, Any]]) -> str:
    """:func:`markdown_table` of the :func:`controller_rows` ``rows`` (also those that a
    run's ``summary.json`` keeps under ``controllers``)."""
    complete = [r for r in rows if r["seeds"] == r["of_seeds"]]
    if not complete:
        return "(no controller has finished all its seeds yet)"
    episodes = len(config.seeds) * config.episodes
    lines = [f"| controller | failed episodes (of {episodes}) | cost, episode 1 | cost, "
             f"episode {config.episodes} | steps (of {episodes * config.episode_length:,}) "
             "applying a new plan / the previous plan / the backup |",
             "|---|---|---|---|---|"]
    for r in complete:
        name = (f"SafeMPC T = {r['horizon']}, H = {r['perf_horizon']}"
                if r["controller"] == "safempc" else f"cautious MPC, horizon {r['horizon']}")
        steps = r["episodes"] * config.episode_length
        counts = " / ".join(f"{round(r[f'{source}_share'] * steps):,}"
                            for source in ("plan", "shifted", "backup"))
        lines.append(f"| {name} | {r['failed_episodes']} | {r['first_cost']:,.0f} | "
                     f"{r['final_cost']:,.0f} | {counts} |")
    return "\n".join(lines)
