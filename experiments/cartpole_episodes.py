"""Episodic safe RL on the cart-pole: SafeMPC against the cautious-MPC baseline.

Each episode starts near ``start`` (a small uniform spread) and lasts ``episode_length``
steps; the task is a quadratic tracking cost towards ``target`` (close to the wall
``x <= 3``, a state constraint). After every episode the GP gets the episode's
transitions as one batch (``gp.add``; the controller reads the GP's parameters at every
solve); the episode itself runs with ``learn=False`` and starts from a reset controller (no plan, no
warm start). The GP sees ``(x', theta, theta', u)``: the residual does not depend on the
cart position.

Controllers: SafeMPC for every safety horizon T and performance horizon H (0: none; the
tracking cost is then on the safety centres) and ``sm.CautiousMPC`` for every cautious
horizon. Units are (controller, horizons, seed); each checkpoints after every episode
(the batches added so far, the generator state, the metrics), and a resumed unit replays
the batches to rebuild the GP exactly.

With ``noise_probability`` p > 0 the SafeMPC tubes bound the plant's process noise
(``CommonConfig.noise_fields``: the box, for the zonotope, or the ellipsoid that holds
all ``episode_length`` noise draws of an episode with probability p,
:func:`noise_bound`); the default p = 0 leaves the noise out
of the tube, and the terminal set's ``safe_set_scale`` is a margin against it, not a
bound (``experiments/README.md`` says why). Every unit records, per step, how far the
true (noise-free) residual lay from the GP's mean in units of its std, scored by the GP of
that episode (``coverage_ratio``); the summary states the share within ``beta`` per
output, i.e. whether the premise of the tube's guarantee held on the visited transitions.
"""

from __future__ import annotations

import math

from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np

import safempc as sm
from experiments import cartpole_plots
from experiments.cartpole_tables import controller_rows, markdown_rows, summary_row
from experiments.config import CommonConfig, ConfigError
from experiments.learning import (initial_gp, noise_summary,
                                  prepare_setup, replay, true_residuals, tube_model)
from experiments.progress import Progress
from experiments.registry import Finished
from safempc.solvers.interrupts import signals_reraised
from experiments.results import RunDir
from experiments.unit_io import UnitIO
from experiments.units import unit_key

__all__ = ["DESCRIPTION", "Config", "QUICK", "ITERATIONS_FIELD", "PLOTS", "units",
           "safe_set", "prepare_seed", "noise_bound", "run_unit", "collect", "summary_row",
           "status_rows", "overlay", "controller_rows", "mpc_config", "markdown_table",
           "markdown_rows", "INPUT_MAP"]

DESCRIPTION = "episodic cart-pole: SafeMPC against cautious MPC"

#: Where the tracking cost's terminal weight comes from (``Config.terminal_weight``).
TERMINAL_WEIGHTS = ("state", "lqr")
#: Keeps (x', theta, theta', u) of z = (x, x', theta, theta', u).
INPUT_MAP = np.hstack([np.zeros((4, 1)), np.eye(4)])


@dataclass(frozen=True)
class Config(CommonConfig):
    """Cart-pole episode settings (defaults: the full comparison).

    Parameters
    ----------
    horizons : tuple of int, default (1, ..., 5)
        SafeMPC safety horizons T.
    lipschitz_metric : str, default "kernel"
        Unlike the pendulum experiments (and the method's source), the Lipschitz constants
        are stated in the GP's kernel metric: the tube's LQR gain multiplies theta by 18
        into the input, and in the Euclidean norm that reach dominates the remainder.
        Measured (seed 0, 2 episodes, T = 2, H = 0): 0 % of the steps had a feasible plan
        with Euclidean constants, 13 % with the kernel metric.
    perf_horizons : tuple of int, default (0, 5, 10, 15)
        SafeMPC performance-trajectory horizons H (0: none).
    cautious_horizons : tuple of int, default (5, 10, 15, 20)
        Cautious-MPC horizons (empty: no baseline).
    shared_inputs : int, default 1
    episodes : int, default 8
    episode_length : int, default 50
    start, start_spread : tuple of float
        Episode start ``(-1, 0, 0, 0)`` plus a uniform spread of these half-widths.
    target : tuple of float, default (2.5, 0, 0, 0)
    state_weight : tuple of float, default (1, 0.1, 0.5, 0.1)
        Diagonal of Q.
    input_weight : float, default 0.1
        R.
    terminal_weight : {"state", "lqr"}, default "state"
        The weight of the last planned state's distance to the target: Q itself, or the
        cost-to-go of the prior's infinite-horizon LQR with (Q, R) (the discrete Riccati
        solution), which makes a short horizon plan like the long one. With Q and no
        performance trajectory (H = 0) the plans drive the cart away from the target (a
        nominal T = 3 MPC with a perfect model on the true plant drifts from x = -1 to
        -7.1 in 50 steps; with "lqr" it reaches 2.49). For SafeMPC with the current
        defaults (seed 0, T = 3, H = 0, 3 episodes) "lqr" costs 434, 339 and 254 against
        768, 752 and 701 with Q, and plans in 63 % of the steps against 93 % (the README's
        cart-pole section; an earlier measurement, before the invariance rows, gave 35
        against about 55 %).
    feedback_gain_scale : float, default 1.0
        The tube's feedback gains are this multiple of the LQR gain of the prior with the
        backup's weights (1: the controller's default gains); the start of the design.
    tube : str, default "zonotope"
    constants : str, default "guaranteed"
        As in :class:`experiments.config.CommonConfig`; the cart-pole defaults are the
        tube that fits (issue 19), the pendulum experiments keep the ellipsoid.
    gain_design : bool, default True
        Before every episode, SafeMPC's gains ``K_1..K_{T-1}`` are redesigned for the
        current data by :func:`safempc.design_tube_gains` (from the origin, where the
        backup rests, warm-started at the last episode's gains); the usage it reaches is
        recorded.
    gain_design_iterations : int, default 100
        L-BFGS-B iterations per design.
    region : tuple of float
        Half-widths of the box of ``(x, x', theta, theta', u)`` for the hyperparameter data
        and the Lipschitz estimate.
    initial_spread : tuple of float
        Half-widths of the box of initial states of the backup data.
    safe_set_scale : float, default 0.8
        SafeMPC's terminal set is the shipped safe set scaled about the origin by this
        factor in (0, 1] (:func:`safe_set`), which gives the backup a margin against the
        process noise the tube does not bound. Under the plant's noise, the backup leaves
        X within an episode's 50 steps in 1.4-1.8 % of the runs (two seeds) from the
        worst of 420 sampled states of the set scaled by 0.8, against 59 % from the worst
        of the shipped set (``safempc.noise_exit_shares``); 1.0 is the shipped set, as
        runs before this key used.
    terminal_invariance_steps : int, default 20
        With ``steps >= 1``, SafeMPC gets :class:`safempc.TerminalInvariance` rows along
        the backup's linear closed loop (:func:`terminal_invariance`): the plan's last
        set, moved ``steps`` steps along it, must stay in the terminal set, so that the
        next step can plan again. 20 steps reach past the 15 after which the rows of
        the terminal set's invariant subset repeat. 0: none, as runs before this key.
    terminal_invariance_margin : float, default 0.03
        The distance those moved sets keep from the terminal set's faces; it absorbs
        that the next tube is not exactly the moved one (the model is not the backup's
        linearisation). Measured on seed 0 (T = 3, H = 0, 8 episodes): without the rows
        57 % of the steps plan, with them and margin 0, 0.03 and 0.1, 81, 96 and 88 %.
    """

    seeds: tuple[int, ...] = (0, 1, 2, 3, 4, 5)
    lipschitz_metric: str = "kernel"
    perf_horizons: tuple[int, ...] = (0, 5, 10, 15)
    cautious_horizons: tuple[int, ...] = (5, 10, 15, 20)
    shared_inputs: int = 1
    episodes: int = 8
    episode_length: int = 50
    start: tuple[float, ...] = (-1.0, 0.0, 0.0, 0.0)
    start_spread: tuple[float, ...] = (0.05, 0.05, 0.02, 0.02)
    target: tuple[float, ...] = (2.5, 0.0, 0.0, 0.0)
    state_weight: tuple[float, ...] = (1.0, 0.1, 0.5, 0.1)
    input_weight: float = 0.1
    terminal_weight: str = "state"
    feedback_gain_scale: float = 1.0
    tube: str = "zonotope"
    constants: str = "guaranteed"
    gain_design: bool = True
    gain_design_iterations: int = 100
    region: tuple[float, ...] = (3.0, 1.7, 0.5, 1.5, 4.0)
    initial_spread: tuple[float, ...] = (0.1, 0.1, 0.05, 0.1)
    safe_set_scale: float = 0.8
    terminal_invariance_steps: int = 20
    terminal_invariance_margin: float = 0.03

    def __post_init__(self) -> None:
        super().__post_init__()
        steps, margin = self.terminal_invariance_steps, self.terminal_invariance_margin
        if isinstance(steps, bool) or not isinstance(steps, int) or steps < 0:
            raise ConfigError(f"terminal_invariance_steps must be an integer >= 0 "
                              f"(0: no rows), got {steps!r}")
        if isinstance(margin, bool) or not isinstance(margin, (int, float)) \
                or not math.isfinite(margin) or margin < 0:
            raise ConfigError(f"terminal_invariance_margin must be a finite number >= 0, "
                              f"got {margin!r}")
        if not 0.0 < self.safe_set_scale <= 1.0:
            raise ConfigError(f"safe_set_scale must lie in (0, 1], got {self.safe_set_scale}")
        if self.episodes < 1 or self.episode_length < 1 or self.gain_design_iterations < 1:
            raise ConfigError("episodes, episode_length and gain_design_iterations must be "
                              ">= 1")
        if min(self.perf_horizons, default=0) < 0 or not self.perf_horizons:
            raise ConfigError("perf_horizons must be non-empty and >= 0 (0: none)")
        if min(self.cautious_horizons, default=1) < 1:
            raise ConfigError("cautious_horizons must be >= 1")
        if self.terminal_weight not in TERMINAL_WEIGHTS:
            raise ConfigError(f"terminal_weight must be one of {TERMINAL_WEIGHTS}, "
                              f"got {self.terminal_weight!r}")
        for name, size in (("start", 4), ("start_spread", 4), ("target", 4),
                           ("state_weight", 4), ("region", 5), ("initial_spread", 4)):
            if len(getattr(self, name)) != size:
                raise ConfigError(f"{name} needs {size} entries")


QUICK: dict[str, Any] = {"horizons": (2,), "perf_horizons": (0,), "cautious_horizons": (5,),
                         "seeds": (0,), "episodes": 2, "episode_length": 10,
                         "max_points": 60, "n_hyper": 60, "hyper_iterations": 30,
                         "lipschitz_samples": 100}
ITERATIONS_FIELD = "episodes"
#: The cost per episode and the failures, per controller.
PLOTS = (cartpole_plots.cost, cartpole_plots.failures)
#: The cost curves of every finished controller, overlaid for several runs.
overlay = cartpole_plots.curves
_STREAM = 3


def units(config: Config) -> list[dict[str, Any]]:
    """SafeMPC units (T, H, seed), then cautious units (horizon, seed)."""
    safe = [{"key": unit_key("safempc", T=T, H=H, s=seed), "controller": "safempc",
             "horizon": T, "perf_horizon": H, "seed": seed}
            for T in config.horizons for H in config.perf_horizons for seed in config.seeds]
    cautious = [{"key": unit_key("cautious", T=T, s=seed), "controller": "cautious",
                 "horizon": T, "perf_horizon": 0, "seed": seed}
                for T in config.cautious_horizons for seed in config.seeds]
    return safe + cautious


def prepare_seed(config: Config, seed: int) -> dict[str, np.ndarray]:
    """Hyperparameters, initial data and Lipschitz constants of ``seed``."""
    return prepare_setup(sm.CartPole(), seed, config, np.array(config.region),
                         np.array(config.initial_spread), input_map=INPUT_MAP)


def safe_set(config: Config) -> sm.Polytope:
    """SafeMPC's terminal set.

    Parameters
    ----------
    config : Config
        Reads ``safe_set_scale``.

    Returns
    -------
    Polytope
        The cart-pole's shipped safe set scaled about the origin by ``safe_set_scale``: a
        subset of it (the origin is inside), so still safe for the backup.
    """
    H, h = sm.CartPole().safe_set
    return sm.Polytope(H, config.safe_set_scale * h)   # the recorded runs' exact numbers


def terminal_invariance(config: Config, backup: sm.LQRBackup) -> sm.TerminalInvariance | None:
    """SafeMPC's :class:`safempc.TerminalInvariance` rows, along the backup's closed loop
    (None with ``terminal_invariance_steps = 0``)."""
    if config.terminal_invariance_steps == 0:
        return None
    return sm.TerminalInvariance(backup.closed_loop, steps=config.terminal_invariance_steps,
                                 margin=config.terminal_invariance_margin)


def noise_bound(config: Config, plant: Any) -> Any:
    """The tube's noise bound: all ``episode_length`` draws of an episode lie in it with
    probability ``noise_probability`` (None if that is 0)."""
    return config.noise_bound(plant, config.episode_length)


def stage_cost(config: Config, states: np.ndarray, inputs: np.ndarray) -> float:
    """``sum_t (x_t - x*)^T Q (x_t - x*) + u_t^T R u_t`` over the steps of an episode."""
    error = states[:-1] - np.array(config.target)
    return float(np.sum(error ** 2 * np.array(config.state_weight))
                 + config.input_weight * np.sum(inputs ** 2))


def mpc_config(config: Config, unit: dict[str, Any], plant: sm.CartPole,
               lipschitz: sm.LipschitzConstants | sm.GuaranteedTerms | None) -> Any:
    """The unit's ``SafeMPCConfig`` (the config's tube, the noise bound of
    :func:`noise_bound`) or ``CautiousMPCConfig`` (``lipschitz`` unused)."""
    prior, backup = plant.prior(), sm.LQRBackup.for_plant(plant)
    T, H = unit["horizon"], unit["perf_horizon"]
    Q, R = np.diag(config.state_weight), np.array([[config.input_weight]])
    terminal = (sm.LQRBackup(prior.A, prior.B, Q, R, plant.input_lower,
                             plant.input_upper).cost_to_go
                if config.terminal_weight == "lqr" else None)   # None: Q
    tracking = sm.TrackingCost(Q, R, terminal_weight=terminal, target=np.array(config.target))
    performance = (sm.PerformanceTrajectory(H, shared_inputs=min(config.shared_inputs, H, T))
                   if H > 0 else None)
    gains = None  # 1: the controller's default, the prior's LQR gain
    if config.feedback_gain_scale != 1.0:
        gains = config.feedback_gain_scale * sm.default_gain(prior, backup)
    settings = dict(beta=config.beta, objective="tracking", tracking=tracking,
                    performance=performance, feedback_gains=gains,
                    **config.controller_settings())
    if unit["controller"] == "safempc":
        return sm.SafeMPCConfig.for_plant(plant, horizon=T, lipschitz=lipschitz,
                                          safe_set=safe_set(config),
                                          terminal_invariance=terminal_invariance(config, backup),
                                          tube=config.tube, **settings,
                                          **config.noise_fields(noise_bound(config, plant)))
    return sm.CautiousMPCConfig.for_plant(plant, horizon=T, **settings)


def make_controller(config: Config, unit: dict[str, Any], plant: sm.CartPole,
                    gp: sm.GPResidualModel, setup: Mapping[str, np.ndarray]) -> sm.TubeMPC:
    """The unit's SafeMPC (the config's tube and constants, :func:`mpc_config`) or
    CautiousMPC."""
    prior, backup = plant.prior(), sm.LQRBackup.for_plant(plant)
    if unit["controller"] == "safempc":
        model, constants = tube_model(config, gp, setup)
        return sm.SafeMPC(mpc_config(config, unit, plant, constants), prior, model, backup)
    return sm.CautiousMPC(mpc_config(config, unit, plant, None), prior, gp, backup)


def redesign_gains(config: Config, controller: sm.TubeMPC) -> float:
    """Redesign a SafeMPC's gains for its current data (:attr:`Config.gain_design`),
    from the backup's equilibrium (the origin), warm-started at its current gains; the
    usage reached
    (NaN: no design, for a cautious controller, T = 1 or ``gain_design`` off)."""
    if not (config.gain_design and isinstance(controller, sm.SafeMPC)
            and controller.config.horizon > 1):
        return float("nan")
    mpc = controller.config
    design = sm.design_tube_gains(controller.predictor, mpc.horizon, mpc.safe_set,
                                  controller.gains, state=np.zeros(4),  # the upright rest
                                  state_constraints=mpc.state_constraints,
                                  input_constraints=mpc.input_constraints,
                                  max_iter=config.gain_design_iterations)
    controller.set_gains(design.gains)
    return design.usage


def run_unit(config: Config, unit: dict[str, Any], io: UnitIO, progress: Progress) -> None:
    """Run (or continue) the episodes of one unit and write its metrics."""
    key, seed = unit["key"], unit["seed"]
    plant = sm.CartPole()
    prior = plant.prior()
    setup = io.setup(seed)
    gp = initial_gp(setup, config, input_map=INPUT_MAP)
    E, L = config.episodes, config.episode_length
    m = {"cost": np.full(E, np.nan), "failure": np.zeros(E, bool),
         "violating_steps": np.zeros(E, np.int64), "states": np.full((E, L + 1, 4), np.nan),
         "inputs": np.full((E, L, 1), np.nan), "solve_times": np.full((E, L), np.nan),
         "feasible": np.zeros((E, L), bool), "n_plan": np.zeros(E, np.int64),
         "n_shifted": np.zeros(E, np.int64), "n_backup": np.zeros(E, np.int64),
         "gain_usage": np.full(E, np.nan), "gains": np.full((E, unit["horizon"], 1, 4), np.nan),
         "coverage_ratio": np.full((E, L, 4), np.nan)}
    start, rng, m = io.resume_unit(key, m, [seed, unit["horizon"], unit["perf_horizon"],
                                            int(unit["controller"] == "cautious"), _STREAM])
    for e in range(start):  # rebuild the GP; score episodes of a checkpoint without ratios
        if np.isnan(m["coverage_ratio"][e]).all():
            m["coverage_ratio"][e] = _ratios(gp, plant, m["states"][e], m["inputs"][e])
        replay(gp, [_batch(m["states"][e], m["inputs"][e], prior)])
    controller = make_controller(config, unit, plant, gp, setup)
    if start > 0 and np.isfinite(m["gains"][start - 1]).all():
        controller.set_gains(m["gains"][start - 1])  # the design resumes where it was
    progress.start(E, start, f"cartpole {key}")
    for e in range(start, E):
        # A Ctrl-C that a CasADi call between the controller's steps swallowed (not
        # seen raised, but recorded) is raised at the end of the episode at the latest.
        with signals_reraised():
            controller.reset()
            m["gain_usage"][e] = redesign_gains(config, controller)
            m["gains"][e] = controller.gains
            x0 = np.array(config.start) + rng.uniform(-1, 1, 4) * np.array(config.start_spread)
            record = sm.simulate(plant, controller, x0, L, learn=False, rng=rng)
            m["states"][e], m["inputs"][e] = record.states, record.inputs
            m["cost"][e] = stage_cost(config, record.states, record.inputs)
            m["failure"][e] = bool(record.state_violations.any())
            m["violating_steps"][e] = int(record.state_violations.sum())
            m["solve_times"][e], m["feasible"][e] = record.solve_times, record.feasible
            counts = record.source_counts()
            for name in ("plan", "shifted", "backup"):
                m[f"n_{name}"][e] = counts.get(name, 0)
            m["coverage_ratio"][e] = _ratios(gp, plant, record.states, record.inputs)
            gp.add(*_batch(record.states, record.inputs, prior))
            io.save_checkpoint(key, m, e + 1, rng)
            progress.tick(cost=m["cost"][e], failures=float(m["failure"][:e + 1].sum()))
    io.save_unit(key, m)


def _ratios(gp: sm.GPResidualModel, plant: Any, states: np.ndarray, inputs: np.ndarray
            ) -> np.ndarray:
    """``|g - mean| / std`` of an episode's transitions under the episode's GP."""
    Z = np.hstack([states[:-1], inputs])
    return gp.interval_ratios(Z, true_residuals(plant, states[:-1], inputs))


def _batch(states: np.ndarray, inputs: np.ndarray, prior: Any
           ) -> tuple[np.ndarray, np.ndarray]:
    return sm.residual_data(states[:-1], inputs, states[1:], prior)


def collect(config: Config, run: RunDir) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """Per-unit metrics as ``<key>/<name>`` arrays (controllers differ in structure), one
    summary row per unit and one per controller."""
    metrics: dict[str, np.ndarray] = {}
    finished = [(unit, run.load_unit(unit["key"])) for unit in units(config)]
    for unit, u in finished:
        for name, value in u.items():
            metrics[f"{unit['key']}/{name}"] = value
    return metrics, {"rows": [summary_row(config, unit, u) for unit, u in finished],
                     "controllers": controller_rows(config, finished),
                     **noise_summary(sm.CartPole(), noise_bound(config, sm.CartPole()),
                                    config.tube, safe_set(config))}


def status_rows(config: Config, finished: Finished) -> tuple[str, list[dict[str, Any]]]:
    """The ``status`` table: one row per controller (:func:`controller_rows`), since a
    run has many seeds."""
    return "per controller, over its finished seeds:", controller_rows(config, finished)


def markdown_table(config: Config, finished: Finished) -> str:
    """The per-controller results as a Markdown table (the top-level README's), one row
    per controller whose seeds have all finished: failed episodes, the cost of the first
    and the last episode (means over seeds, rounded once from the full values), and how
    many steps applied a new plan, the previous plan and the backup.

    Parameters
    ----------
    config : Config
    finished : list of (unit, metrics)
        Finished units (all of them, or those of an unfinished run).

    Returns
    -------
    str
        The table: a header, a rule and a row per complete controller, in the order of
        :func:`units`; or a one-line note if no controller has finished all its seeds.
    """
    return markdown_rows(config, controller_rows(config, finished))
