"""How large the cart-pole's tubes are: per seed and step, with the GP's guaranteed constants.

For each seed of a cart-pole run (its setup: the fixed hyperparameters and the initial
data, so the GP of the first episode), the tube from a given state under the feed-forward
inputs ``k = 0`` and the prior's LQR gains, for each tube shape and weighting of the
guaranteed remainder (``safempc.guaranteed_remainder``). Its size per step is the
zonotope's largest interval-hull half-width, ``max_i sum_j |G_ij|``, or the ellipsoid's
largest semi-axis, ``sqrt(lambda_max(Q))``: the figures the README's cart-pole section
quotes. The tube is the run's own (its beta and noise bound) but with the guaranteed
constants and without gain design, whatever the run used.

Run from the repository root::

    python -m experiments.diagnostics.cartpole_tube_sizes RUN_DIR [--seeds 0,1,2]
        [--horizon 5] [--tubes zonotope,ellipsoid] [--weights auto,min]
        [--state 0,0,0,0]
"""

from __future__ import annotations

import os

for _name in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_name, "1")

import argparse  # noqa: E402
import dataclasses  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
from numpy.typing import NDArray  # noqa: E402

import safempc as sm  # noqa: E402
from experiments.diagnostics._arguments import horizon_of, run_of, state_of  # noqa: E402
from experiments import cartpole_episodes  # noqa: E402
from experiments.learning import initial_gp, tube_model  # noqa: E402
from experiments.registry import load_config  # noqa: E402
from experiments.results import RunDir, load_npz  # noqa: E402
from safempc.controller import planning_gains  # noqa: E402
from safempc.guaranteed_remainder import WEIGHTINGS  # noqa: E402

TUBES = {"zonotope": sm.ZonotopePredictor, "ellipsoid": sm.EllipsoidalPredictor}


def set_size(tube_set: NDArray[np.float64], tube: str) -> float:
    """The zonotope's largest interval-hull half-width (``tube_set``: its generators, shape
    (n_x, m)) or the ellipsoid's largest semi-axis (``tube_set``: its shape matrix)."""
    if tube == "zonotope":
        return float(np.max(np.sum(np.abs(tube_set), axis=1)))
    return float(np.sqrt(np.linalg.eigvalsh(tube_set).max()))


def tube_sizes(run: RunDir, seed: int, horizon: int, tube: str, weights: str,
               state: NDArray[np.float64]) -> list[float]:
    """The sizes of the ``k = 0`` tube's sets after steps ``1 .. horizon``, shape
    (horizon,)."""
    if tube not in TUBES:
        raise ValueError(f"tube must be one of {sorted(TUBES)}, got {tube!r}")
    _, config = load_config(run)
    config = dataclasses.replace(config, constants="guaranteed", gain_design=False)
    setup = load_npz(run.setup_path(seed))
    plant = sm.CartPole()
    gp = initial_gp(setup, config, input_map=cartpole_episodes.INPUT_MAP)
    unit = {"controller": "safempc", "horizon": horizon, "perf_horizon": 0, "seed": seed}
    model, constants = tube_model(config, gp, setup)   # the run's SafeMPC, without its NLP
    mpc = cartpole_episodes.mpc_config(config, unit, plant, constants)
    prior = plant.prior()
    predictor = TUBES[tube](prior, model, mpc.lipschitz, mpc.beta,
                            noise_shape=mpc.noise_shape, weights=weights)
    gains = planning_gains(mpc, prior, sm.LQRBackup.for_plant(plant))
    _, sets = predictor.predict(state, np.zeros((plant.n_u, horizon)), gains)
    return [set_size(np.asarray(s), tube) for s in sets]


def _values(text: str, name: str, allowed: tuple[str, ...]) -> list[str]:
    values = [v.strip() for v in text.split(",") if v.strip()]
    bad = [v for v in values if v not in allowed]
    if not values or bad:
        raise argparse.ArgumentTypeError(f"--{name} takes values of {allowed}, got {text!r}")
    return values


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("run", type=Path)
    parser.add_argument("--seeds", default=None, help="comma-separated; default the run's")
    parser.add_argument("--horizon", type=int, default=5)
    parser.add_argument("--tubes", default="zonotope,ellipsoid",
                        type=lambda s: _values(s, "tubes", tuple(TUBES)))
    parser.add_argument("--weights", default="auto",
                        type=lambda s: _values(s, "weights", WEIGHTINGS))
    parser.add_argument("--state", default="0,0,0,0")
    args = parser.parse_args(argv)
    run, config = run_of(parser, args.run, "cartpole", "a cart-pole run")
    horizon_of(parser, args.horizon)
    state = state_of(parser, args.state, 4)
    seeds = list(config.seeds) if args.seeds is None else [
        int(v) for v in args.seeds.split(",")]
    print(f"{run.path.name}: the k = 0 tube from x0 = {state} with the LQR gains and the "
          "guaranteed constants, size per step (zonotope: largest interval-hull "
          "half-width; ellipsoid: largest semi-axis)")
    steps = " ".join(f"{t:>8}" for t in range(1, args.horizon + 1))
    for tube in args.tubes:
        for weights in args.weights:
            print(f"\n{tube}, weights={weights}\n{'seed':>6} {steps}")
            sizes = np.array([tube_sizes(run, seed, args.horizon, tube, weights, state)
                              for seed in seeds])
            for seed, row in zip(seeds, sizes):
                print(f"{seed:>6} " + " ".join(f"{v:>8.4g}" for v in row))
            print(f"{'median':>6} " + " ".join(f"{v:>8.4g}" for v in np.median(sizes, 0)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
