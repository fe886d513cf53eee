"""Dynamic exploration of the inverted pendulum (no resets).

Starting in X_safe, SafeMPC's ``step`` is applied for ``iterations`` closed-loop steps and
the GP is updated after every step, in two settings: "exploration" (objective: summed GP
std along the safety trajectory) and "performance" (a performance trajectory with
``r = shared_inputs`` shared inputs; objective "exploration_performance": summed std
along it minus a quadratic penalty on its distance from the safety centres).

Units are (setting, horizon, seed). A unit is cheap (about a minute at T = 5), and the
controller's warm start and fallback state live inside it, so a unit is checkpointed as a
whole: a killed run resumes by skipping finished units and rerunning the interrupted one
from its start, which gives exactly the numbers of an uninterrupted run.

With ``noise_probability`` p > 0 the tubes bound the plant's process noise
(``CommonConfig.noise_fields``, :func:`noise_bound`: all ``iterations`` draws of a unit
with probability p); the default p = 0 leaves it out (``experiments/README.md`` says
why). Every step records ``|g - mean| / std`` of the true (noise-free) residual under
the GP of that step, before the step's transition was added (``coverage_ratio``); the
summary states the share within ``beta`` per output.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, fields
from typing import Any

import numpy as np

import safempc as sm
from experiments import dynamic_plots
from experiments.config import CommonConfig, ConfigError
from experiments.learning import (coverage_summary, initial_gp, noise_summary,
                                  prepare_setup, true_residuals, tube_model)
from experiments.progress import Progress
from experiments.registry import Finished
from experiments.results import RunDir
from experiments.unit_io import UnitIO
from experiments.units import load_units, stack_units, unit_key

__all__ = ["DESCRIPTION", "Config", "QUICK", "ITERATIONS_FIELD", "PLOTS", "SETTINGS",
           "units", "prepare_seed", "noise_bound", "run_unit", "collect", "summary_row",
           "status_rows", "overlay", "markdown_table"]

DESCRIPTION = "dynamic exploration of the pendulum (one closed loop, no resets)"

SETTINGS = ("exploration", "performance")


@dataclass(frozen=True)
class Config(CommonConfig):
    """Dynamic exploration settings (defaults: the full experiment).

    Parameters
    ----------
    iterations : int, default 200
        Closed-loop steps.
    settings : tuple of str, default ("exploration", "performance")
    perf_horizon : int, default 0
        Length H of the performance trajectory; 0 means H = T.
    shared_inputs : int, default 1
        r, the inputs shared by the two trajectories.
    deviation_weight : float, default 1.0
        ``Q_perf = deviation_weight * I``.
    x0 : tuple of float, default (0.0, 0.0)
        Initial state (inside X_safe).
    region, initial_spread : tuple of float
        As in the static experiment.
    """

    iterations: int = 200
    settings: tuple[str, ...] = SETTINGS
    perf_horizon: int = 0
    shared_inputs: int = 1
    deviation_weight: float = 1.0
    x0: tuple[float, ...] = (0.0, 0.0)
    region: tuple[float, ...] = (0.6, 2.5, 1.0)
    initial_spread: tuple[float, ...] = (0.1, 0.3)

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.iterations < 1:
            raise ConfigError("iterations must be >= 1")
        unknown = set(self.settings) - set(SETTINGS)
        if unknown or not self.settings:
            raise ConfigError(f"settings must be a non-empty subset of {SETTINGS}")
        if self.perf_horizon < 0 or self.shared_inputs < 1 or self.deviation_weight < 0:
            raise ConfigError("perf_horizon >= 0, shared_inputs >= 1, deviation_weight >= 0")
        if len(self.x0) != 2 or len(self.region) != 3:
            raise ConfigError("x0 needs 2 entries and region 3")


QUICK: dict[str, Any] = {"horizons": (1, 2), "iterations": 10, "max_points": 40,
                         "n_hyper": 60, "hyper_iterations": 30, "lipschitz_samples": 100}
ITERATIONS_FIELD = "iterations"
#: The information gain per T and setting, and the closed loops.
PLOTS = (dynamic_plots.information_gain, dynamic_plots.phase_plane)
#: The final information gain against T, overlaid for several runs.
overlay = dynamic_plots.final_gains
#: No table for ``status --markdown``.
markdown_table = None
_STREAM = 2


def units(config: Config) -> list[dict[str, Any]]:
    """One unit per (setting, horizon, seed)."""
    return [{"key": unit_key(setting[:4], T=T, s=seed), "setting": setting, "horizon": T,
             "seed": seed}
            for setting in config.settings for T in config.horizons for seed in config.seeds]


def prepare_seed(config: Config, seed: int) -> dict[str, np.ndarray]:
    """Hyperparameters, initial data and Lipschitz constants of ``seed``."""
    return prepare_setup(sm.InvertedPendulum(), seed, config, np.array(config.region),
                         np.array(config.initial_spread))


def noise_bound(config: Config, plant: Any) -> Any:
    """The tube's noise bound: all ``iterations`` draws of a unit lie in it with
    probability ``noise_probability`` (None if that is 0)."""
    return config.noise_bound(plant, config.iterations)


def mpc_config(config: Config, plant: Any, setting: str, horizon: int,
               lipschitz: sm.LipschitzConstants | sm.GuaranteedTerms) -> sm.SafeMPCConfig:
    """The SafeMPC configuration of one setting (the config's tube, the noise bound of
    :func:`noise_bound`)."""
    noise = config.noise_fields(noise_bound(config, plant))
    if setting == "exploration":
        return sm.SafeMPCConfig.for_plant(plant, horizon=horizon, lipschitz=lipschitz,
                                          beta=config.beta, objective="exploration",
                                          tube=config.tube, **noise,
                                          **config.controller_settings())
    H = config.perf_horizon or horizon
    performance = sm.PerformanceTrajectory(
        H, shared_inputs=min(config.shared_inputs, H, horizon),
        deviation_weight=config.deviation_weight * np.eye(plant.n_x))
    return sm.SafeMPCConfig.for_plant(plant, horizon=horizon, lipschitz=lipschitz,
                                      beta=config.beta, objective="exploration_performance",
                                      performance=performance, tube=config.tube,
                                      **noise, **config.controller_settings())


def run_unit(config: Config, unit: dict[str, Any], io: UnitIO, progress: Progress) -> None:
    """Run one (setting, horizon, seed) unit and write its metrics and record."""
    T, seed, setting, key = unit["horizon"], unit["seed"], unit["setting"], unit["key"]
    plant = sm.InvertedPendulum()
    prior, backup = plant.prior(), sm.LQRBackup.for_plant(plant)
    setup = io.setup(seed)
    gp = initial_gp(setup, config)
    model, constants = tube_model(config, gp, setup)
    controller = sm.SafeMPC(mpc_config(config, plant, setting, T, constants), prior, model,
                            backup)
    rng = np.random.default_rng([seed, T, SETTINGS.index(setting), _STREAM])
    collected = [np.asarray(setup["Z0"])]
    gains = [gp.information_gain(collected[0])]

    def after_step(t: int, x: np.ndarray, u: np.ndarray) -> None:
        # Every input collected so far, also those the GP's selection dropped.
        collected.append(np.hstack([x, u])[None])
        gains.append(gp.information_gain(np.vstack(collected)))
        progress.tick(gain=gains[-1], plan=float(controller.info.feasible))

    progress.start(config.iterations, 0, f"dynamic {key}")
    record = sm.simulate(plant, controller, np.array(config.x0), config.iterations,
                         learn=True, rng=rng, callback=after_step,
                         metadata={"setting": setting, "horizon": T, "seed": seed})
    io.save_file(f"records/{key}.npz", record_arrays(record))
    ratios = _ratios(initial_gp(setup, config), plant, record.states, record.inputs)
    counts = record.source_counts()
    io.save_unit(key, {
        "information_gain": np.array(gains), "states": record.states,
        "inputs": record.inputs, "feasible": record.feasible,
        **{f"n_{name}": counts.get(name, 0) for name in ("plan", "shifted", "backup")},
        "violations": record.n_violations, "solve_times": record.solve_times,
        "safe_set_H": plant.safe_set[0], "safe_set_h": plant.safe_set[1],
        "coverage_ratio": ratios})


def _ratios(gp: sm.GPResidualModel, plant: Any, states: np.ndarray, inputs: np.ndarray
            ) -> np.ndarray:
    """``|g - mean| / std`` of every step under the GP of that step: ``gp`` starts as the
    initial GP and gets each transition after it is scored, exactly as the controller's
    ``update_model`` added it. Shape (iterations, n_x)."""
    prior = plant.prior()
    G = true_residuals(plant, states[:-1], inputs)
    ratios = np.empty_like(G)
    for t in range(inputs.shape[0]):
        z = np.hstack([states[t], inputs[t]])[None]
        ratios[t] = gp.interval_ratios(z, G[t][None])[0]
        gp.add(z, (states[t + 1] - np.asarray(prior(states[t], inputs[t]), float)
                   .reshape(-1))[None])
    return ratios


def record_arrays(record: sm.SimulationRecord) -> dict[str, np.ndarray]:
    """The arrays of ``record.save`` (what ``sm.SimulationRecord.load`` reads), for the
    coordinator to write."""
    arrays = {f.name: getattr(record, f.name) for f in fields(record) if f.name != "metadata"}
    return {"metadata": np.array(json.dumps(record.metadata)), **arrays}


def collect(config: Config, run: RunDir) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """Metrics of shape ``(n_settings, n_horizons, n_seeds, ...)`` and per-unit rows."""
    grid = (len(config.settings), len(config.horizons), len(config.seeds))
    names = ("information_gain", "states", "inputs", "feasible", "n_plan", "n_shifted",
             "n_backup", "violations", "solve_times")
    loaded = load_units(run, units(config))
    if all("coverage_ratio" in u for u in loaded):  # not in units run before it existed
        names = (*names, "coverage_ratio")
    metrics = stack_units(loaded, names, grid)
    metrics.update(horizons=np.array(config.horizons), seeds=np.array(config.seeds),
                   settings=np.array(config.settings))
    rows = [summary_row(config, unit, u) for unit, u in zip(units(config), loaded)]
    return metrics, {"rows": rows,
                     **noise_summary(sm.InvertedPendulum(),
                                     noise_bound(config, sm.InvertedPendulum()), config.tube)}


def summary_row(config: Config, unit: dict[str, Any], u: dict[str, np.ndarray]
                ) -> dict[str, Any]:
    """The summary row of one finished unit (its metrics ``u``)."""
    gain, times = u["information_gain"], u["solve_times"] * 1e3
    return {"setting": unit["setting"], "horizon": unit["horizon"], "seed": unit["seed"],
            "information_gain_50": float(gain[min(50, len(gain) - 1)]),
            "final_information_gain": float(gain[-1]),
            "violations": int(u["violations"]),
            "feasible_share": float(u["feasible"].mean()),
            "n_plan": int(u["n_plan"]), "n_shifted": int(u["n_shifted"]),
            "n_backup": int(u["n_backup"]),
            "solve_ms_median": float(np.median(times)),
            "solve_ms_p90": float(np.percentile(times, 90)),
            "solve_ms_max": float(times.max()),
            **coverage_summary(u.get("coverage_ratio"), config.beta)}


def status_rows(config: Config, finished: Finished) -> tuple[str, list[dict[str, Any]]]:
    """The ``status`` table: a :func:`summary_row` per finished unit (no heading)."""
    return "", [summary_row(config, unit, u) for unit, u in finished]
