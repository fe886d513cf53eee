"""The learning setup shared by all experiments, prepared once per seed.

The setup is the one of :class:`safempc.SetupRecipe`, with every number from the
experiment's configuration. Per seed: GP hyperparameters fitted once on ``n_hyper`` random
transitions of a region and then FIXED (with their target standardisation), ``n_initial``
transitions of the backup controller from small random states, and the Lipschitz constants
estimated on the initial GP over the region (a sampled estimate times a safety factor).
The setup is stored as ``setup/seed<k>.npz`` in the run directory, so every unit of that
seed (every horizon, every worker process) uses the same numbers.
"""

from __future__ import annotations

from typing import Any, Mapping

import numpy as np
from numpy.typing import NDArray

import safempc as sm

__all__ = ["recipe_from", "prepare_setup", "hyperparameters_from", "lipschitz_from",
           "tube_model", "initial_gp", "replay", "true_residuals", "coverage_summary",
           "noise_summary"]

_HYPER_FIELDS = ("lengthscales", "signal_variance", "noise_variance", "linear_variance",
                 "target_mean", "target_scale")


def recipe_from(config: Any, region: NDArray[np.float64], initial_spread: NDArray[np.float64],
                input_map: NDArray[np.float64] | None = None) -> sm.SetupRecipe:
    """The experiment's :class:`safempc.SetupRecipe`: every number from ``config``.

    Parameters
    ----------
    config : CommonConfig
        Reads ``n_hyper``, ``hyper_iterations``, ``n_initial``, ``initial_excitation``,
        ``kernel``, ``lipschitz_samples``, ``lipschitz_safety_factor``,
        ``lipschitz_metric``, ``lengthscale_floor`` (the constraint in the fit). No floor
        after the fit (``min_lengthscale = 0``).
    region : ndarray, shape (n_x + n_u,)
        Half-widths of the box of ``z = (x, u)`` for the fit data and the Lipschitz
        estimate.
    initial_spread : ndarray, shape (n_x,)
        Half-widths of the box of initial states of the backup data.
    input_map : ndarray, shape (d, n_x + n_u), optional
        The GP's input map.
    """
    return sm.SetupRecipe(region=region, initial_spread=initial_spread,
                          n_hyper=config.n_hyper, hyper_iterations=config.hyper_iterations,
                          n_initial=config.n_initial, excitation=config.initial_excitation,
                          lipschitz_samples=config.lipschitz_samples,
                          lipschitz_safety_factor=config.lipschitz_safety_factor,
                          lipschitz_metric=config.lipschitz_metric, kernel=config.kernel,
                          input_map=input_map, lengthscale_floor=config.lengthscale_floor)


def prepare_setup(plant: Any, seed: int, config: Any, region: NDArray[np.float64],
                  initial_spread: NDArray[np.float64],
                  input_map: NDArray[np.float64] | None = None) -> dict[str, np.ndarray]:
    """Fit the hyperparameters, gather the initial data, estimate Lipschitz constants.

    :meth:`safempc.SetupRecipe.prepare` with the recipe of :func:`recipe_from`, drawing
    from ``default_rng([seed, 0])``; the Lipschitz constants are estimated on a GP of
    capacity ``max(config.max_points, config.n_initial)``.

    Parameters
    ----------
    plant : sm.InvertedPendulum or sm.CartPole
    seed : int
    config : CommonConfig
        Reads the fields of :func:`recipe_from` and ``max_points``.
    region : ndarray, shape (n_x + n_u,)
    initial_spread : ndarray, shape (n_x,)
    input_map : ndarray, shape (d, n_x + n_u), optional

    Returns
    -------
    dict of ndarray
        ``hyp_<field>``, ``Z0``, ``Y0``, ``lip_std``, ``lip_mean_gradient``, ``region``,
        and ``lip_metric`` (shape (n_x, n_z, n_z)) for the kernel metric.
    """
    recipe = recipe_from(config, region, initial_spread, input_map)
    learned = recipe.prepare(plant, np.random.default_rng([int(seed), 0]),
                             max_points=max(config.max_points, config.n_initial))
    setup: dict[str, np.ndarray] = {f"hyp_{name}": np.asarray(getattr(learned.hyperparameters,
                                                                      name))
                                    for name in _HYPER_FIELDS}
    lipschitz = learned.lipschitz
    setup.update(Z0=learned.Z, Y0=learned.Y, region=np.asarray(region, float),
                 lip_std=np.asarray(lipschitz.std),
                 lip_mean_gradient=np.asarray(lipschitz.mean_gradient))
    if lipschitz.metric is not None:
        setup.update(lip_metric=np.asarray(lipschitz.metric))
    return setup


def hyperparameters_from(setup: Mapping[str, np.ndarray]) -> sm.GPHyperparameters:
    """The fixed hyperparameters stored in a setup."""
    return sm.GPHyperparameters(**{name: np.array(setup[f"hyp_{name}"])
                                   for name in _HYPER_FIELDS})


def lipschitz_from(setup: Mapping[str, np.ndarray]) -> sm.LipschitzConstants:
    """The Lipschitz constants stored in a setup."""
    metric = np.array(setup["lip_metric"]) if "lip_metric" in setup else None
    return sm.LipschitzConstants(np.array(setup["lip_std"]),
                                 np.array(setup["lip_mean_gradient"]), metric)


def tube_model(config: Any, gp: sm.GPResidualModel, setup: Mapping[str, np.ndarray]
               ) -> tuple[sm.ResidualModel, sm.LipschitzConstants | sm.GuaranteedTerms]:
    """The residual model a SafeMPC plans with and its remainder constants.

    ``config.constants == "sampled"``: the GP itself and the setup's sampled Lipschitz
    estimate; ``"guaranteed"``: the GP wrapped in :class:`safempc.GuaranteedResidual`,
    whose guaranteed constants follow the data at every solve. Data are added to ``gp``
    in both cases.
    """
    if config.constants == "guaranteed":
        model = sm.GuaranteedResidual(gp)
        return model, model.terms()
    return gp, lipschitz_from(setup)


def initial_gp(setup: Mapping[str, np.ndarray], config: Any,
               input_map: NDArray[np.float64] | None = None,
               max_points: int | None = None) -> sm.GPResidualModel:
    """The GP with the fixed hyperparameters, fitted on the initial data."""
    gp = sm.GPResidualModel(kernel=config.kernel, hyperparameters=hyperparameters_from(setup),
                            max_points=config.max_points if max_points is None else max_points,
                            input_map=input_map)
    return gp.fit(np.array(setup["Z0"]), np.array(setup["Y0"]))


def replay(gp: sm.GPResidualModel, batches: list[tuple[np.ndarray, np.ndarray]]
           ) -> sm.GPResidualModel:
    """Add the batches in order, exactly as the interrupted run did (bit-identical)."""
    for Z, Y in batches:
        if len(Z):
            gp.add(Z, Y)
    return gp


def true_residuals(plant: Any, states: np.ndarray, inputs: np.ndarray) -> np.ndarray:
    """The noise-free residual ``g(x, u) = f(x, u) - h(x, u)`` of the true plant, shape
    (N, n_x): what the tube's premise ``|g - mean| <= beta std`` is about (known in
    simulation)."""
    X = np.asarray(states, float).reshape(-1, plant.n_x)
    U = np.asarray(inputs, float).reshape(-1, plant.n_u)
    return np.asarray(plant.step(X, U), float) - np.asarray(plant.prior()(X, U), float)


def coverage_summary(ratios: np.ndarray | None, beta: float) -> dict[str, Any]:
    """Whether the premise of the guarantee held on a unit's transitions.

    Parameters
    ----------
    ratios : ndarray, shape (..., n_x), or None
        ``|g - mean| / std`` of every transition the unit saw, scored by the GP it had
        when the transition happened (``GPResidualModel.interval_ratios``, NaN rows for
        steps that did not happen); None for a unit recorded before this metric.
    beta : float

    Returns
    -------
    dict
        ``coverage_share`` (per output, the share of transitions with ratio ``<= beta``),
        ``coverage_worst_ratio`` (per output), ``coverage_points`` and ``coverage_held``
        (every ratio ``<= beta``); all None without ratios.
    """
    if ratios is None:
        return {"coverage_share": None, "coverage_worst_ratio": None,
                "coverage_points": None, "coverage_held": None}
    r = np.asarray(ratios, float)
    r = r.reshape(-1, r.shape[-1])
    r = r[~np.isnan(r).any(axis=1)]
    if r.shape[0] == 0:
        return {"coverage_share": None, "coverage_worst_ratio": None,
                "coverage_points": 0, "coverage_held": None}
    return {"coverage_share": np.mean(r <= beta, axis=0).tolist(),
            "coverage_worst_ratio": r.max(axis=0).tolist(),
            "coverage_points": int(r.shape[0]), "coverage_held": bool(np.all(r <= beta))}


#: Initial states of the safe set's check under noise in a run's summary.
NOISE_CHECK_SAMPLES = 400


def noise_summary(plant: Any, bound: Any, tube: str, safe_set: sm.Polytope | None = None
                  ) -> dict[str, Any]:
    """The tube's noise bound and the safe set's check under that noise, as summary fields.

    The check is ``safempc.verify_safe_set`` of ``safe_set`` and the plant's backup with
    the tube's noise set (``bound.for_tube(tube)``), for ``bound.steps`` steps: a random
    corner of its box at every step, from :data:`NOISE_CHECK_SAMPLES` initial states,
    drawn from ``default_rng(0)``.

    Parameters
    ----------
    plant : sm.InvertedPendulum or sm.CartPole
    bound : safempc.models.noise.NoiseBound or None
        The tube's noise bound; None: the tube ignores the noise.
    tube : {"ellipsoid", "zonotope"}
        The experiment's tube: the zonotope adds ``bound.box``, the ellipsoid
        ``bound.shape``, whose bounding box the check then uses.
    safe_set : Polytope, optional
        The terminal set to check; default: the plant's safe set.

    Returns
    -------
    dict
        ``noise_probability``, ``noise_steps``, ``noise_box`` (the box of the check) and
        ``safe_set_noise``:
        whether the check passed (no state left ``X``, every final state back in the safe
        set), how many states left ``X`` and how many ended outside the safe set. All None
        without a bound.
    """
    if bound is None:
        return {"noise_probability": None, "noise_steps": None, "noise_box": None,
                "safe_set_noise": None}
    state = plant.state_constraints
    report = sm.verify_safe_set(plant, sm.LQRBackup.for_plant(plant),
                                sm.Polytope(*plant.safe_set) if safe_set is None else safe_set,
                                None if state is None else sm.Polytope(*state, bounded=False),
                                n_samples=NOISE_CHECK_SAMPLES, horizon=bound.steps,
                                rng=np.random.default_rng(0), **bound.for_tube(tube))
    return {"noise_probability": bound.probability, "noise_steps": bound.steps,
            "noise_box": report.noise_box.tolist(),
            "safe_set_noise": {"passed": report.passed, "n_checked": report.n_checked,
                               "left_constraints": report.n_left_constraints,
                               "ended_outside": report.n_not_converged,
                               "min_constraint_margin": report.min_constraint_margin}}
