"""Static exploration of the inverted pendulum (the system can be reset to any state).

Every iteration solves the SafeMPC problem with objective "initial_std"
(``||sigma(x_0, u_0)||``) and the initial state ``x_0`` as a decision variable in a box of
the region, from ``restarts`` random initial guesses of ``x_0`` and of the inputs, and
keeps the feasible solution with the lowest objective (a feasible return tube to X_safe
exists from it). The true plant (with noise) is evaluated at ``(x_0, u_0)`` and the
transition is added to the GP (fixed hyperparameters). If no restart is feasible, the
iteration is recorded as infeasible and nothing is sampled.

The metric is the information gain of all data collected so far (the initial data and every
sample, also those the GP's maximum-variance selection dropped beyond ``max_points``),
with the fixed hyperparameters, after every iteration. Units are
(horizon, seed); each checkpoints after every iteration (the transitions added so far and
the generator state), and a resumed unit replays the additions to rebuild the GP exactly.

With ``noise_probability`` p > 0 the tubes bound the plant's process noise
(``CommonConfig.noise_fields``, :func:`noise_bound`: all ``iterations`` draws of a unit
with probability p); the default p = 0 leaves it out (``experiments/README.md`` says
why). Every sample records ``|g - mean| / std`` of the true (noise-free) residual under
the GP before it was added (``coverage_ratio``); the summary states the share within
``beta`` per output.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

import safempc as sm
from experiments import static_plots
from experiments.config import CommonConfig, ConfigError
from experiments.learning import (coverage_summary, initial_gp, noise_summary,
                                  prepare_setup, replay, true_residuals, tube_model)
from experiments.progress import Progress
from experiments.registry import Finished
from safempc.solvers.interrupts import signals_reraised
from experiments.results import RunDir
from experiments.unit_io import UnitIO
from experiments.units import load_units, stack_units, unit_key

__all__ = ["DESCRIPTION", "Config", "QUICK", "ITERATIONS_FIELD", "PLOTS", "units",
           "prepare_seed", "run_unit", "collect", "summary_row", "status_rows", "overlay",
           "markdown_table", "noise_bound", "mpc_config"]

DESCRIPTION = "static exploration of the pendulum (resets to any state)"


@dataclass(frozen=True)
class Config(CommonConfig):
    """Static exploration settings (defaults: the full experiment).

    Parameters
    ----------
    iterations : int, default 200
    restarts : int, default 25
        Random initial guesses per iteration.
    region : tuple of float, default (0.6, 2.5, 1.0)
        Half-widths of the box of ``(theta, theta', u)`` for the hyperparameter data and
        the Lipschitz estimate.
    state_box : tuple of float, default (0.6, 2.5)
        Half-widths of the box of ``x_0`` (the ``initial_state_set``).
    initial_spread : tuple of float, default (0.1, 0.3)
        Half-widths of the box of initial states of the backup data.
    """

    iterations: int = 200
    restarts: int = 25
    region: tuple[float, ...] = (0.6, 2.5, 1.0)
    state_box: tuple[float, ...] = (0.6, 2.5)
    initial_spread: tuple[float, ...] = (0.1, 0.3)

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.iterations < 1 or self.restarts < 1:
            raise ConfigError("iterations and restarts must be >= 1")
        if len(self.region) != 3 or len(self.state_box) != 2 or len(self.initial_spread) != 2:
            raise ConfigError("region needs 3 entries, state_box and initial_spread 2")


#: ``--quick``: a run of a few seconds.
QUICK: dict[str, Any] = {"horizons": (1, 2), "iterations": 5, "restarts": 3,
                         "max_points": 30, "n_hyper": 60, "hyper_iterations": 30,
                         "lipschitz_samples": 100}
ITERATIONS_FIELD = "iterations"
#: The samples per T and the information gain per iteration.
PLOTS = (static_plots.samples, static_plots.information_gain)
#: The information-gain curves, overlaid for several runs.
overlay = static_plots.curves
#: No table for ``status --markdown``.
markdown_table = None
_STREAM = 1


def units(config: Config) -> list[dict[str, Any]]:
    """One unit per (horizon, seed)."""
    return [{"key": unit_key(T=T, s=seed), "horizon": T, "seed": seed}
            for T in config.horizons for seed in config.seeds]


def prepare_seed(config: Config, seed: int) -> dict[str, np.ndarray]:
    """Hyperparameters, initial data and Lipschitz constants of ``seed``."""
    return prepare_setup(sm.InvertedPendulum(), seed, config, np.array(config.region),
                         np.array(config.initial_spread))


def noise_bound(config: Config, plant: Any) -> Any:
    """The tube's noise bound: all ``iterations`` draws of a unit (one real step per
    iteration) lie in it with probability ``noise_probability`` (None if that is 0)."""
    return config.noise_bound(plant, config.iterations)


def mpc_config(config: Config, plant: Any, horizon: int,
               lipschitz: sm.LipschitzConstants | sm.GuaranteedTerms) -> sm.SafeMPCConfig:
    """The SafeMPC configuration of a unit: objective "initial_std", ``x_0`` free in the
    state box, the config's tube, the noise bound of :func:`noise_bound`."""
    box = np.array(config.state_box)
    return sm.SafeMPCConfig.for_plant(
        plant, horizon=horizon, lipschitz=lipschitz, beta=config.beta, tube=config.tube,
        objective="initial_std", initial_state_set=sm.Polytope.from_box(-box, box),
        **config.noise_fields(noise_bound(config, plant)), **config.controller_settings())


def run_unit(config: Config, unit: dict[str, Any], io: UnitIO, progress: Progress) -> None:
    """Run (or continue) one (horizon, seed) unit and write its metrics."""
    T, seed, key = unit["horizon"], unit["seed"], unit["key"]
    plant = sm.InvertedPendulum()
    prior, backup = plant.prior(), sm.LQRBackup.for_plant(plant)
    setup = io.setup(seed)
    gp = initial_gp(setup, config)
    n, n_x, n_u = config.iterations, plant.n_x, plant.n_u
    m = _empty_metrics(n, n_x, n_u)
    start, rng, m = io.resume_unit(key, m, [seed, T, _STREAM])
    if start == 0:
        m["information_gain"][0] = gp.information_gain(setup["Z0"])
    else:
        for i in np.flatnonzero(m["sampled"][:start]):
            z = np.hstack([m["x0"][i], m["u0"][i]])[None]
            if np.isnan(m["coverage_ratio"][i]).all():  # a checkpoint without ratios
                m["coverage_ratio"][i] = _ratio(gp, plant, m["x0"][i], m["u0"][i])
            replay(gp, [(z, m["residual"][i][None])])
    box = np.array(config.state_box)
    model, constants = tube_model(config, gp, setup)
    controller = sm.SafeMPC(mpc_config(config, plant, T, constants), prior, model, backup)
    progress.start(n, start, f"static {key}")
    for i in range(start, n):
        # A Ctrl-C that a CasADi call swallowed is raised at the end of the iteration.
        with signals_reraised():
            best, best_objective = None, np.inf
            for _ in range(config.restarts):
                x_guess = rng.uniform(-box, box)
                k_guess = rng.uniform(plant.input_lower, plant.input_upper, size=(T, n_u))
                plan, info = controller.plan_once(x_guess, k_guess)
                m["solve_time"][i] += info.solve_time
                if plan is not None:
                    m["n_feasible"][i] += 1
                    if info.objective < best_objective:
                        best, best_objective = plan, info.objective
            if best is not None:
                x0, u0 = best.x0, best.k[0]
                x_next = np.asarray(plant.step(x0, u0, rng), float).reshape(n_x)
                residual = x_next - np.asarray(prior(x0, u0), float).reshape(n_x)
                m["coverage_ratio"][i] = _ratio(gp, plant, x0, u0)
                gp.add(np.hstack([x0, u0])[None], residual[None])
                m["sampled"][i] = True
                m["x0"][i], m["u0"][i], m["x_next"][i], m["residual"][i] = x0, u0, x_next, residual
                m["objective"][i] = best_objective
            m["information_gain"][i + 1] = gp.information_gain(_collected(setup["Z0"], m, i + 1))
            io.save_checkpoint(key, m, i + 1, rng)
            progress.tick(gain=m["information_gain"][i + 1])
    io.save_unit(key, {**m, "safe_set_H": plant.safe_set[0], "safe_set_h": plant.safe_set[1]})


def _ratio(gp: sm.GPResidualModel, plant: Any, x0: np.ndarray, u0: np.ndarray
           ) -> np.ndarray:
    """``|g - mean| / std`` of one sample under the GP before it is added, shape (n_x,)."""
    z = np.hstack([x0, u0])[None]
    return gp.interval_ratios(z, true_residuals(plant, x0[None], u0[None]))[0]


def _empty_metrics(n: int, n_x: int, n_u: int) -> dict[str, np.ndarray]:
    return {"information_gain": np.full(n + 1, np.nan), "sampled": np.zeros(n, bool),
            "n_feasible": np.zeros(n, np.int64), "objective": np.full(n, np.nan),
            "x0": np.full((n, n_x), np.nan), "u0": np.full((n, n_u), np.nan),
            "x_next": np.full((n, n_x), np.nan), "residual": np.full((n, n_x), np.nan),
            "solve_time": np.zeros(n), "coverage_ratio": np.full((n, n_x), np.nan)}


def collect(config: Config, run: RunDir) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """Stacked metrics ``(n_horizons, n_seeds, ...)`` and the summary with one row per
    unit."""
    names = ("information_gain", "sampled", "n_feasible", "objective", "x0", "u0", "x_next",
             "solve_time")
    loaded = load_units(run, units(config))
    if all("coverage_ratio" in u for u in loaded):  # not in units run before it existed
        names = (*names, "coverage_ratio")
    metrics = stack_units(loaded, names, (len(config.horizons), len(config.seeds)))
    metrics.update(horizons=np.array(config.horizons), seeds=np.array(config.seeds))
    rows = [summary_row(config, unit, u) for unit, u in zip(units(config), loaded)]
    return metrics, {"rows": rows, "infeasible_policy": "an iteration without a feasible "
                     "restart samples nothing and is counted in infeasible_iterations",
                     **noise_summary(sm.InvertedPendulum(),
                                     noise_bound(config, sm.InvertedPendulum()), config.tube)}


def summary_row(config: Config, unit: dict[str, Any], u: dict[str, np.ndarray]
                ) -> dict[str, Any]:
    """The summary row of one finished unit (its metrics ``u``)."""
    gain = u["information_gain"]
    return {"horizon": unit["horizon"], "seed": unit["seed"],
            "final_information_gain": float(gain[-1]),
            "information_gain_50": float(gain[min(50, len(gain) - 1)]),
            "samples": int(u["sampled"].sum()),
            "infeasible_iterations": int((~u["sampled"]).sum()),
            "feasible_restart_share": float(u["n_feasible"].mean() / config.restarts),
            "mean_iteration_time_s": float(u["solve_time"].mean()),
            **coverage_summary(u.get("coverage_ratio"), config.beta)}


def status_rows(config: Config, finished: Finished) -> tuple[str, list[dict[str, Any]]]:
    """The ``status`` table: a :func:`summary_row` per finished unit (no heading)."""
    return "", [summary_row(config, unit, u) for unit, u in finished]


def _collected(Z0: np.ndarray, m: dict[str, np.ndarray], n_done: int) -> np.ndarray:
    """Every input collected after ``n_done`` iterations: the initial data and the samples
    (also those the GP's selection dropped beyond ``max_points``)."""
    sampled = m["sampled"][:n_done]
    return np.vstack([Z0, np.hstack([m["x0"][:n_done], m["u0"][:n_done]])[sampled]])
