"""Why a cart-pole SafeMPC finds no plan: how its tube grows, and from which term.

For one seed of a cart-pole run (its setup: the fixed hyperparameters, the initial data and
the Lipschitz constants, so the GP of the first episode), the tube from a given state
under the feed-forward inputs ``k = 0`` and the controller's feedback gains. It prints per
step the largest semi-axis of the tube, the largest of each remainder term over the outputs
(``EllipsoidalPredictor.remainder_terms``) and the smallest terminal margin of the horizon
T that ends at that step (negative: the tube leaves the safe set), and how far the start
state lies inside the safe set. ``k = 0`` is one plan among many, so this is evidence, not
a proof, that no plan exists: the Lipschitz terms depend on ``k`` only through the reach,
and that only through the GP (its Jacobian and std) along the centres.

Run from the repository root::

    python -m experiments.diagnostics.cartpole_tube_growth RUN_DIR [--seed 0]
        [--horizon 5] [--state 0,0,0,0]

``RUN_DIR`` is a cart-pole run or a sweep of them (each child is diagnosed), e.g. the
full grid's ``results/sweep-cartpole-*`` (``experiments/recorded/README.md``).
"""

from __future__ import annotations

import os

for _name in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_name, "1")

import argparse  # noqa: E402
import dataclasses  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

import safempc as sm  # noqa: E402
from experiments.diagnostics._arguments import state_of  # noqa: E402
from experiments import cartpole_episodes  # noqa: E402
from experiments.learning import initial_gp  # noqa: E402
from experiments.registry import load_config  # noqa: E402
from experiments.results import RunDir, expand_sweeps, load_npz  # noqa: E402

TERMS = ("confidence", "std_lipschitz", "mean_curvature", "prior_curvature")


def tube_growth(run: RunDir, seed: int, horizon: int, state: np.ndarray
                ) -> tuple[list[dict[str, float]], list[float]]:
    """The ``k = 0`` tube of the longest horizon; shorter horizons are its prefixes.

    Returns
    -------
    steps : list of dict, length ``horizon``
        Per step: ``semi_axis``, the tube's largest semi-axis, and per remainder term the
        largest over the outputs, of the step that leads to it (NaN for the first step,
        whose box is ``beta sigma`` from the point state).
    terminal_margins : list of float, length ``horizon``
        For ``T = 1 .. horizon``: the smallest margin of the tube's step ``T`` in the safe
        set.
    """
    _, config = load_config(run)
    # The ellipsoid with the sampled constants: the tube this diagnosis is about.
    config = dataclasses.replace(config, tube="ellipsoid", constants="sampled",
                                 gain_design=False)
    setup = load_npz(run.setup_path(seed))
    plant = sm.CartPole()
    gp = initial_gp(setup, config, input_map=cartpole_episodes.INPUT_MAP)
    unit = {"controller": "safempc", "horizon": horizon, "perf_horizon": 0, "seed": seed}
    controller = cartpole_episodes.make_controller(config, unit, plant, gp, setup)
    predictor, gains = controller.predictor, controller.gains
    safe_set = controller.config.safe_set
    k = np.zeros((plant.n_u, horizon))
    centres, shapes = predictor.predict(state, k, gains)
    steps, terminal_margins = [], []
    for t in range(horizon):
        row = {"semi_axis": float(np.sqrt(np.linalg.eigvalsh(shapes[t]).max()))}
        if t == 0:
            row.update({name: np.nan for name in TERMS})
        else:
            terms = predictor.remainder_terms(centres[:, t - 1], shapes[t - 1], gains[t],
                                              k[:, t])
            row.update({name: float(terms[name].max()) for name in TERMS})
        steps.append(row)
        # Horizon t + 1 ends with this step; its terminal constraint is the safe set.
        terminal_margins.append(float(safe_set.ellipsoid_margins(centres[:, t],
                                                                 shapes[t]).min()))
    return steps, terminal_margins


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("run", type=Path)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--horizon", type=int, default=5,
                        help="the longest T (shorter ones are its prefixes)")
    parser.add_argument("--state", default="0,0,0,0")
    args = parser.parse_args(argv)
    try:
        runs = [run for run in expand_sweeps([args.run])
                if run.meta["experiment"] == "cartpole"]
    except FileNotFoundError as error:
        parser.error(f"{args.run} is not a run or sweep directory ({error})")
    if not runs:
        parser.error(f"{args.run} holds no cart-pole run")
    state = state_of(parser, args.state, 4)
    for run in runs:
        print(f"{run.path.name}, seed {args.seed}, from x0 = {state}, k = 0. Per step: "
              "the tube's largest semi-axis, the largest remainder term over the outputs, "
              "and the terminal margin of T = step")
        print(f"{'step':>4} {'semi-axis':>10} " + " ".join(f"{n:>15}" for n in TERMS)
              + f" {'terminal margin':>16}")
        steps, terminal = tube_growth(run, args.seed, args.horizon, state)
        for t, row in enumerate(steps):
            print(f"{t + 1:>4} {row['semi_axis']:>10.4g} "
                  + " ".join(f"{row[n]:>15.4g}" for n in TERMS) + f" {terminal[t]:>16.4g}")
        safe_set = cartpole_episodes.safe_set(load_config(run)[1])   # this run's
        low, high = safe_set.bounding_box()
        print(f"x0 lies {float(safe_set.margins(state).min()):.4g} inside the safe set "
              f"(distance to its nearest face); the set's half-widths (x, x', theta, "
              f"theta'): {np.round((high - low) / 2, 3)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
