"""What bounding the process noise costs the pendulum's tube: its size and terminal margin.

For a dynamic-exploration run (its setup: the fixed hyperparameters and the initial data,
so the GP of the first step) and each noise probability ``p``, the tube of the run's
constants from a given state under ``k = 0`` and the LQR gain, with the noise ellipsoid
of :meth:`experiments.config.CommonConfig.noise_bound` (all ``iterations`` draws of a
unit with probability ``p``; ``p = 0``: no noise in the tube) added at every step. It
prints per step the tube's largest semi-axis and its smallest margin in the safe set (the
terminal margin of the horizon that ends there; negative: no such plan with ``k = 0``).
``k = 0`` is one plan among many, so a negative margin is evidence, not proof, that no
plan exists.

Run from the repository root::

    python -m experiments.diagnostics.pendulum_noise_tube RUN_DIR [--probabilities 0,0.99]
        [--horizon 5] [--state 0,0]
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
from experiments import dynamic_exploration  # noqa: E402
from experiments.learning import initial_gp, tube_model  # noqa: E402
from experiments.registry import load_config  # noqa: E402
from experiments.results import RunDir, load_npz  # noqa: E402


def noisy_tube(run: RunDir, probability: float, horizon: int, state: NDArray[np.float64]
               ) -> tuple[list[float], list[float], float]:
    """The ``k = 0`` tube with the noise bound of ``probability``.

    Returns
    -------
    semi_axes : list of float, length ``horizon``
        The largest semi-axis of each step's ellipsoid.
    margins : list of float, length ``horizon``
        Each step's smallest margin in the plant's safe set.
    noise_half_width : float
        The largest half-width of the noise ellipsoid (0 without noise).
    """
    _, config = load_config(run)
    # the ellipsoid tube, whatever the run used: its noise set is the ellipsoid
    config = dataclasses.replace(config, noise_probability=probability, tube="ellipsoid")
    setup = load_npz(run.setup_path(config.seeds[0]))
    plant = sm.InvertedPendulum()
    model, constants = tube_model(config, initial_gp(setup, config), setup)
    mpc = dynamic_exploration.mpc_config(config, plant, "exploration", horizon, constants)
    predictor = sm.EllipsoidalPredictor(plant.prior(), model, mpc.lipschitz, mpc.beta,
                                        noise_shape=mpc.noise_shape,
                                        weights=mpc.remainder_weights)
    gain = sm.default_gain(plant.prior(), sm.LQRBackup.for_plant(plant))
    centres, shapes = predictor.predict(state, np.zeros((plant.n_u, horizon)),
                                        np.repeat(gain[None], horizon, 0))
    safe_set = sm.Polytope(*plant.safe_set)
    semi_axes = [float(np.sqrt(np.linalg.eigvalsh(Q).max())) for Q in shapes]
    margins = [float(safe_set.ellipsoid_margins(centres[:, t], shapes[t]).min())
               for t in range(horizon)]
    noise = 0.0 if mpc.noise_shape is None else float(
        np.sqrt(np.linalg.eigvalsh(mpc.noise_shape).max()))
    return semi_axes, margins, noise


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("run", type=Path)
    parser.add_argument("--probabilities", default="0,0.99")
    parser.add_argument("--horizon", type=int, default=5)
    parser.add_argument("--state", default="0,0")
    args = parser.parse_args(argv)
    run, _ = run_of(parser, args.run, "dynamic", "a dynamic-exploration run")
    horizon_of(parser, args.horizon)
    state = state_of(parser, args.state, 2)
    probabilities = [float(v) for v in args.probabilities.split(",")]
    if any(not 0.0 <= p < 1.0 for p in probabilities):
        parser.error("--probabilities must lie in [0, 1)")
    print(f"{run.path.name}: the k = 0 tube from x0 = {state} with the LQR gain; per step "
          "its largest semi-axis / its smallest margin in the safe set")
    print(f"{'p':>6} {'noise':>8} " + " ".join(f"{'step ' + str(t):>15}"
                                                 for t in range(1, args.horizon + 1)))
    for p in probabilities:
        semi_axes, margins, noise = noisy_tube(run, p, args.horizon, state)
        print(f"{p:>6g} {noise:>8.4g} " + " ".join(
            f"{a:>7.3f}/{m:>7.3f}" for a, m in zip(semi_axes, margins)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
