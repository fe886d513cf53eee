"""Which lengthscale rule calibrates the GP: held-out likelihood and interval coverage.

For the pendulum (the static and dynamic experiments' setup) and the cart-pole (the
episodic experiment's setup) and each seed, the hyperparameters are fitted as the
experiments fit them (:class:`safempc.SetupRecipe`: ``n_hyper`` random transitions of the
region, drawn from ``default_rng([seed, 0])``, then the initial backup data from the same
generator) under each candidate lengthscale rule:

- ``none``: no bound (the fit before this rule existed);
- ``floor 0.25`` / ``floor 0.5`` / ``floor 1`` / ``floor 2`` / ``floor 4``: every lengthscale constrained to at least that
  multiple of the fit data's spacing (:func:`safempc.models.gp.data_spacing`), the GP's
  ``lengthscale_floor``;
- ``gamma``: a Gamma(3, 6 / range_d) prior on each lengthscale (BoTorch's classic prior
  on inputs scaled to the unit cube), a MAP fit;
- ``clamp 1`` (cart-pole only): the unconstrained fit with its lengthscales raised to 1
  afterwards (``SetupRecipe.min_lengthscale = 1``, the cart-pole recipe's old default).

The GP with those fixed hyperparameters on the initial data (as every experiment starts)
is scored on held-out transitions of the true plant (another generator,
``default_rng([seed, 7])``), ``n_test`` of each kind:

- ``near``: like the initial data (backup inputs, dithered, from the initial box);
- ``safe``: states uniform in the plant's safe set, inputs uniform in the input box;

by the mean held-out log predictive density of the noisy observations
(``log N(y; mean, std^2 + noise)``, summed over outputs), by the coverage of the
``beta``-std intervals of the noise-free residual ``g`` per output (the premise of the
tube), and (``latent_ll_*``, in runs after it was added) the log density of ``g`` under
the latent posterior ``N(mean, std^2)`` (the noisy log density does not see a latent std
that is over-confident below the noise level; on the kept rows both scores pick the same
rule per plant). ``region``: the same log density of the GP on the ``n_hyper`` fit data
themselves on fresh transitions of the region (the textbook held-out score of the fit).

The rule with the best mean of ``near + safe`` log density over both plants and all seeds
is the default (:data:`safempc.models.gp.LENGTHSCALE_FLOOR`): floor 2, in the rows of six
seeds kept in ``experiments/recorded/gp-calibration/`` (``--from-json`` prints their
table). Run from the repository root::

    python -m experiments.diagnostics.gp_calibration [--seeds 0,1,2,3,4,5]
        [--n-test 400] [--json PATH]
"""

from __future__ import annotations

import os

for _name in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_name, "1")

import argparse  # noqa: E402
import dataclasses  # noqa: E402
import json  # noqa: E402
from typing import Any, Callable  # noqa: E402

import numpy as np  # noqa: E402

import safempc as sm  # noqa: E402
from experiments import cartpole_episodes, dynamic_exploration  # noqa: E402
from experiments.learning import recipe_from  # noqa: E402
from safempc.models.gp import data_spacing  # noqa: E402
from safempc.models.kernels import learn_hyperparameters  # noqa: E402
from safempc.models.transitions import policy_transitions, random_transitions  # noqa: E402

Array = np.ndarray

#: name -> (floor multiple of the spacing, Gamma prior?, clamp after the fit)
RULES: dict[str, tuple[float, bool, float]] = {
    "none": (0.0, False, 0.0), "floor 0.25": (0.25, False, 0.0),
    "floor 0.5": (0.5, False, 0.0), "floor 1": (1.0, False, 0.0),
    "floor 2": (2.0, False, 0.0), "floor 4": (4.0, False, 0.0),
    "gamma": (0.0, True, 0.0), "clamp 1": (0.0, False, 1.0)}


def plants() -> dict[str, tuple[Any, sm.SetupRecipe]]:
    """The two setups with the experiments' recipes (default configurations)."""
    pendulum = dynamic_exploration.Config()
    cartpole = cartpole_episodes.Config()
    return {
        "pendulum": (sm.InvertedPendulum(),
                     recipe_from(pendulum, np.array(pendulum.region),
                                 np.array(pendulum.initial_spread))),
        "cartpole": (sm.CartPole(),
                     recipe_from(cartpole, np.array(cartpole.region),
                                 np.array(cartpole.initial_spread),
                                 cartpole_episodes.INPUT_MAP))}


def fit_rule(rule: str, recipe: sm.SetupRecipe, Z: Array, Y: Array) -> sm.GPHyperparameters:
    """The hyperparameters of ``rule`` on the fit data ``(Z, Y)`` (the recipe's GP)."""
    floor, gamma, clamp = RULES[rule]
    model = sm.GPResidualModel(kernel=recipe.kernel, max_points=recipe.n_hyper,
                               input_map=recipe._input_map(),
                               n_iterations=recipe.hyper_iterations, lengthscale_floor=floor)
    if not gamma:
        fitted = model.fit(Z, Y).hyperparameters_
        if clamp > 0:
            fitted = dataclasses.replace(fitted, lengthscales=np.maximum(fitted.lengthscales,
                                                                         clamp))
        return fitted
    mapped = Z @ (np.eye(Z.shape[1]) if recipe.input_map is None
                  else np.array(recipe.input_map)).T
    mean, scale = Y.mean(axis=0), np.where(Y.std(axis=0) > 1e-12, Y.std(axis=0), 1.0)
    ranges = np.ptp(mapped, axis=0)
    prior = (np.full(mapped.shape[1], 3.0), 6.0 / ranges)
    values = [learn_hyperparameters(mapped, (Y[:, j] - mean[j]) / scale[j], recipe.kernel,
                                    True, model.noise_lower_bound, model.optimizer,
                                    recipe.hyper_iterations, model.learning_rate,
                                    lengthscale_prior=prior)
              for j in range(Y.shape[1])]
    return sm.GPHyperparameters(np.array([v[0] for v in values]), [v[1] for v in values],
                                [v[3] for v in values], [v[2] for v in values], mean, scale)


def held_out(plant: Any, recipe: sm.SetupRecipe, n: int, rng: np.random.Generator
             ) -> dict[str, tuple[Array, Array, Array]]:
    """``(Z, Y observed, G noise-free)`` of the three held-out sets."""
    prior = plant.prior()
    spread = np.array(recipe.initial_spread)
    states = rng.uniform(-spread, spread, size=(n, plant.n_x))
    near = policy_transitions(plant, sm.LQRBackup.for_plant(plant), states, rng,
                              excitation=recipe.excitation)
    X = sm.Polytope(*plant.safe_set).sample(n, rng)
    U = rng.uniform(plant.input_lower, plant.input_upper, size=(n, plant.n_u))
    safe = sm.residual_data(X, U, plant.step(X, U, rng), prior)
    region = random_transitions(plant, np.array(recipe.region), n, rng)
    out = {}
    for name, (Z, Y) in (("near", near), ("safe", safe), ("region", region)):
        X, U = Z[:, :plant.n_x], Z[:, plant.n_x:]
        out[name] = (Z, Y, sm.residual_data(X, U, plant.step(X, U), prior)[1])
    return out


def log_density(gp: sm.GPResidualModel, Z: Array, Y: Array) -> float:
    """Mean over the points of ``sum_j log N(y_j; mean_j, var_j + noise_j)``."""
    mean, variance = gp.predict(Z)
    hyp = gp.hyperparameters_
    total = variance + hyp.noise_variance * hyp.target_scale ** 2
    return float(np.mean(np.sum(-0.5 * (np.log(2 * np.pi * total) + (Y - mean) ** 2 / total),
                                axis=1)))


def latent_log_density(gp: sm.GPResidualModel, Z: Array, G: Array) -> float:
    """Mean over the points of ``sum_j log N(g_j; mean_j, std_j^2)``: the noise-free
    residual under the latent posterior (the distribution the tube's intervals come
    from). Unlike :func:`log_density` it sees an over-confident latent std below the
    noise level."""
    mean, variance = gp.predict(Z)
    return float(np.mean(np.sum(-0.5 * (np.log(2 * np.pi * variance)
                                        + (G - mean) ** 2 / variance), axis=1)))


def evaluate(seeds: list[int], n_test: int, beta: float, rules: list[str] | None = None,
             which: list[str] | None = None,
             report: Callable[[str], None] = print) -> list[dict[str, Any]]:
    """One row per (plant, seed, rule), for ``rules`` (default all) on the plants
    ``which`` (default both)."""
    rows = []
    for name, (plant, recipe) in plants().items():
        if which is not None and name not in which:
            continue
        for seed in seeds:
            rng = np.random.default_rng([seed, 0])
            Zh, Yh = random_transitions(plant, np.array(recipe.region), recipe.n_hyper, rng)
            Z0, Y0 = recipe.initial_data(plant, rng)
            tests = held_out(plant, recipe, n_test, np.random.default_rng([seed, 7]))
            spacing = data_spacing(Zh @ (np.eye(Zh.shape[1]) if recipe.input_map is None
                                         else np.array(recipe.input_map)).T)
            for rule in RULES if rules is None else rules:
                if rule == "clamp 1" and name != "cartpole":
                    continue
                hyp = fit_rule(rule, recipe, Zh, Yh)
                gp = recipe.initial_gp(hyp, Z0, Y0)
                fit_gp = sm.GPResidualModel(kernel=recipe.kernel, hyperparameters=hyp,
                                            max_points=recipe.n_hyper,
                                            input_map=recipe._input_map()).fit(Zh, Yh)
                row: dict[str, Any] = {"plant": name, "seed": seed, "rule": rule,
                                       "lengthscales": hyp.lengthscales.tolist(),
                                       "spacing": spacing.tolist(),
                                       "min_ls_over_spacing": float(np.min(
                                           hyp.lengthscales / spacing))}
                for kind in ("near", "safe"):
                    Z, Y, G = tests[kind]
                    row[f"ll_{kind}"] = log_density(gp, Z, Y)
                    row[f"latent_ll_{kind}"] = latent_log_density(gp, Z, G)
                    row[f"coverage_{kind}"] = gp.coverage(Z, G, beta).share.tolist()
                Z, Y, _ = tests["region"]
                row["ll_region"] = log_density(fit_gp, Z, Y)
                rows.append(row)
                report(f"{name} seed {seed} {rule:10s} ll near {row['ll_near']:8.3f} safe "
                       f"{row['ll_safe']:8.3f} region {row['ll_region']:8.3f} "
                       f"cov near {min(row['coverage_near']):.3f} safe "
                       f"{min(row['coverage_safe']):.3f} "
                       f"min l/spacing {row['min_ls_over_spacing']:.3f}", flush=True)
    return rows


def table(rows: list[dict[str, Any]]) -> str:
    """Markdown: per plant and rule, the means over seeds of the held-out log densities,
    the worst output's coverage (median and minimum over seeds) and the smallest
    lengthscale over the spacing (minimum over seeds)."""
    lines = ["| plant | rule | LL near | LL safe | LL near + safe | LL region | worst-output "
             "coverage near (median / min) | worst-output coverage safe (median / min) | "
             "min l / spacing |", "|---|---|---|---|---|---|---|---|---|"]
    for plant in dict.fromkeys(r["plant"] for r in rows):
        for rule in dict.fromkeys(r["rule"] for r in rows if r["plant"] == plant):
            rs = [r for r in rows if r["plant"] == plant and r["rule"] == rule]
            near = [min(r["coverage_near"]) for r in rs]
            safe = [min(r["coverage_safe"]) for r in rs]
            ll = {k: np.mean([r[f"ll_{k}"] for r in rs]) for k in ("near", "safe", "region")}
            lines.append(f"| {plant} | {rule} | {ll['near']:.3f} | {ll['safe']:.3f} | "
                         f"{ll['near'] + ll['safe']:.3f} | {ll['region']:.3f} | "
                         f"{np.median(near):.3f} / {min(near):.3f} | "
                         f"{np.median(safe):.3f} / {min(safe):.3f} | "
                         f"{min(r['min_ls_over_spacing'] for r in rs):.3f} |")
    return "\n".join(lines)


def best_rule(rows: list[dict[str, Any]]) -> str:
    """The rule (among those run on every plant) with the best mean ``near + safe`` log
    density, each plant's mean over seeds weighted equally."""
    plants_run = set(r["plant"] for r in rows)
    common = [rule for rule in RULES
              if {r["plant"] for r in rows if r["rule"] == rule} == plants_run]

    def score(rule: str) -> float:
        return float(np.mean([np.mean([r["ll_near"] + r["ll_safe"] for r in rows
                                       if r["plant"] == p and r["rule"] == rule])
                              for p in plants_run]))
    return max(common, key=score)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", default="0,1,2,3,4,5")
    parser.add_argument("--n-test", type=int, default=400)
    parser.add_argument("--beta", type=float, default=2.0)
    parser.add_argument("--rules", default=None, help="comma-separated; default all")
    parser.add_argument("--plants", default=None, help="pendulum,cartpole (default both)")
    parser.add_argument("--json", default=None, help="write the rows to this file")
    parser.add_argument("--from-json", nargs="*", default=None,
                        help="print the table of rows written before (no fitting)")
    args = parser.parse_args(argv)
    if args.from_json:
        rows = [row for path in args.from_json
                for row in json.load(open(path, encoding="utf-8"))]
    else:
        rows = evaluate([int(s) for s in args.seeds.split(",")], args.n_test, args.beta,
                        None if args.rules is None else args.rules.split(","),
                        None if args.plants is None else args.plants.split(","))
    print(table(rows))
    print(f"best held-out log likelihood (near + safe): {best_rule(rows)}")
    if args.json:
        with open(args.json, "w", encoding="utf-8") as handle:
            json.dump(rows, handle, indent=1)


if __name__ == "__main__":
    main()
