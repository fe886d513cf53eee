"""How large the cart-pole's tubes are: per seed and step, with the GP's guaranteed constants.

For each seed of a cart-pole run (its setup: the fixed hyperparameters and the initial
data, so the GP of the first episode), the tube from a given state under the
feed-forward inputs ``k = 0`` and the prior's LQR gains, for each tube shape and
weighting of the guaranteed remainder (``safempc.guaranteed_remainder``). Its size per
step is the zonotope's largest interval-hull half-width, ``max_i sum_j |G_ij|``, or the
ellipsoid's largest semi-axis, ``sqrt(lambda_max(Q))``: the figures the README's
cart-pole section quotes. Beside each size it prints the set's smallest margin in the
run's terminal set (negative: the plan of that horizon with ``k = 0`` ends outside it;
``k = 0`` is one plan among many, so that is evidence, not proof, that no plan exists).
The tube is the run's own (its beta, noise bound and terminal set) but with the
guaranteed constants and without gain design, whatever the run used;
``--noise-probability p`` replaces the run's noise bound with the one that holds for all
of an episode's draws with probability ``p`` (0: no noise in the tube; a box for the
zonotope, an ellipsoid for the ellipsoid), which shows what bounding the plant's noise
costs. With noise it also prints :func:`noise_fit_margin`: where that is negative, no
plan of any horizon can end in the terminal set, since every set of the tube contains a
translate of the noise set.

Run from the repository root::

    python -m experiments.diagnostics.cartpole_tube_sizes RUN_DIR [--seeds 0,1,2]
        [--horizon 5] [--tubes zonotope,ellipsoid] [--weights auto,min]
        [--state 0,0,0,0] [--noise-probability 0.99]
"""

from __future__ import annotations

import os

for _name in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_name, "1")

import argparse  # noqa: E402
import dataclasses  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import scipy.optimize  # noqa: E402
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


def tube(run: RunDir, seed: int, horizon: int, tube_name: str, weights: str,
         state: NDArray[np.float64], noise_probability: float | None = None
         ) -> tuple[NDArray[np.float64], list[NDArray[np.float64]], sm.Polytope,
                    dict[str, NDArray[np.float64]]]:
    """The ``k = 0`` tube of the run's SafeMPC (see the module docstring).

    Parameters
    ----------
    run : RunDir
        A cart-pole run with the setup of ``seed``.
    seed, horizon : int
    tube_name : {"zonotope", "ellipsoid"}
    weights : str
        The guaranteed remainder's weighting (``safempc.guaranteed_remainder``).
    state : ndarray, shape (4,)
    noise_probability : float, optional
        Replaces the run's ``noise_probability`` (0: no noise in the tube).

    Returns
    -------
    centres : ndarray, shape (4, horizon)
    sets : list of ``horizon`` ndarrays
        The zonotope's generators (4, m_t) or the ellipsoid's shapes (4, 4).
    terminal_set : Polytope
        The set the run's plans end in.
    noise : dict
        The noise set the tube adds at every step, as keywords of
        :func:`noise_fit_margin`: ``{"noise_box": (4,)}`` (zonotope), ``{"noise_shape":
        (4, 4)}`` (ellipsoid), ``{}`` without noise. The experiment's config gives the
        zonotope its box and the ellipsoid its ellipsoid (``CommonConfig.noise_fields``).
    """
    _check_tube(tube_name)
    _, config = load_config(run)
    config = dataclasses.replace(config, constants="guaranteed", gain_design=False,
                                 tube=tube_name)
    if noise_probability is not None:
        config = dataclasses.replace(config, noise_probability=noise_probability)
    setup = load_npz(run.setup_path(seed))
    plant = sm.CartPole()
    gp = initial_gp(setup, config, input_map=cartpole_episodes.INPUT_MAP)
    unit = {"controller": "safempc", "horizon": horizon, "perf_horizon": 0, "seed": seed}
    model, constants = tube_model(config, gp, setup)   # the run's SafeMPC, without its NLP
    mpc = cartpole_episodes.mpc_config(config, unit, plant, constants)
    prior = plant.prior()
    predictor = TUBES[tube_name](prior, model, mpc.lipschitz, mpc.beta,
                                 noise_shape=mpc.noise_shape, noise_box=mpc.noise_box,
                                 weights=weights)
    gains = planning_gains(mpc, prior, sm.LQRBackup.for_plant(plant))
    centres, sets = predictor.predict(state, np.zeros((plant.n_u, horizon)), gains)
    noise = {name: value for name in ("noise_shape", "noise_box")
             if (value := getattr(mpc, name)) is not None}   # the set this tube adds
    return np.asarray(centres), [np.asarray(s) for s in sets], mpc.terminal_set, noise


def tube_sizes(run: RunDir, seed: int, horizon: int, tube_name: str, weights: str,
               state: NDArray[np.float64], noise_probability: float | None = None
               ) -> list[float]:
    """The sizes of the ``k = 0`` tube's sets after steps ``1 .. horizon`` (arguments as
    for :func:`tube`), length ``horizon``."""
    _, sets, _, _ = tube(run, seed, horizon, tube_name, weights, state, noise_probability)
    return [set_size(s, tube_name) for s in sets]


def terminal_margins(centres: NDArray[np.float64], sets: list[NDArray[np.float64]],
                     tube_name: str, terminal_set: sm.Polytope) -> list[float]:
    """Each set's smallest exact margin in ``terminal_set`` (negative: not inside it),
    length ``len(sets)``; ``centres`` shape (n_x, len(sets))."""
    _check_tube(tube_name)
    if tube_name == "zonotope":
        return [float(sm.Zonotope(centres[:, t], G).margins(terminal_set.H,
                                                             terminal_set.h).min())
                for t, G in enumerate(sets)]
    return [float(terminal_set.ellipsoid_margins(centres[:, t], Q).min())
            for t, Q in enumerate(sets)]


def noise_fit_margin(terminal_set: sm.Polytope, *,
                     noise_shape: NDArray[np.float64] | None = None,
                     noise_box: NDArray[np.float64] | None = None) -> float:
    """The largest smallest-margin that a tube's noise set alone reaches in
    ``terminal_set``, over every centre ``c`` (a linear program).

    The zonotope adds its noise box as generators at every step, the ellipsoid adds its
    noise ellipsoid ``E(0, W)`` by an outer Minkowski sum; either way every set of the
    tube contains a translate of that noise set (all other generator weights zero; the
    outer sum contains the exact one). So where this margin is negative, no set of the
    tube, and no plan of any horizon, fits in the terminal set.

    Parameters
    ----------
    terminal_set : Polytope
        ``H x <= h``, r faces.
    noise_shape : ndarray, shape (n_x, n_x), optional
        ``W`` of the ellipsoid; or
    noise_box : ndarray, shape (n_x,), optional
        ``b`` of the box ``|w_i| <= b_i`` (exactly one of the two).

    Returns
    -------
    float
        ``max_c min_f (h_f - H_f c - s_f)`` with ``s_f = sum_i |H_fi| b_i`` (box) or
        ``sqrt(H_f W H_f^T)`` (ellipsoid).
    """
    if (noise_shape is None) == (noise_box is None):
        raise ValueError("noise_fit_margin takes exactly one of noise_shape and noise_box")
    H, h = terminal_set.H, terminal_set.h
    if noise_box is not None:
        spread = np.abs(H) @ np.asarray(noise_box, dtype=float)
    else:
        spread = np.sqrt(np.maximum(np.einsum("fi,ij,fj->f", H, noise_shape, H), 0.0))
    n_x = H.shape[1]   # variables (c, t): maximise t subject to H c + t <= h - spread
    result = scipy.optimize.linprog(np.r_[np.zeros(n_x), -1.0],
                                    A_ub=np.c_[H, np.ones(H.shape[0])], b_ub=h - spread,
                                    bounds=[(None, None)] * (n_x + 1))
    if not result.success:
        raise RuntimeError(f"the margin's linear program failed: {result.message}")
    return float(-result.fun)


def _noise_text(noise: dict[str, NDArray[np.float64]]) -> str:
    if not noise:
        return "none"
    if "noise_box" in noise:
        return "the box with half-widths " + ", ".join(f"{v:.4g}" for v in noise["noise_box"])
    return "the ellipsoid whose bounding box has half-widths " + ", ".join(
        f"{v:.4g}" for v in np.sqrt(np.diag(noise["noise_shape"])))


def _check_tube(tube_name: str) -> None:
    if tube_name not in TUBES:
        raise ValueError(f"tube_name must be one of {sorted(TUBES)}, got {tube_name!r}")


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
    parser.add_argument("--noise-probability", type=float, default=None,
                        help="in [0, 1); default the run's own")
    args = parser.parse_args(argv)
    run, config = run_of(parser, args.run, "cartpole", "a cart-pole run")
    horizon_of(parser, args.horizon)
    state = state_of(parser, args.state, 4)
    probability = args.noise_probability
    if probability is not None and not 0.0 <= probability < 1.0:
        parser.error("--noise-probability must lie in [0, 1)")
    seeds = list(config.seeds) if args.seeds is None else [
        int(v) for v in args.seeds.split(",")]
    print(f"{run.path.name}: the k = 0 tube from x0 = {state} with the LQR gains and the "
          "guaranteed constants; per step its size (zonotope: largest interval-hull "
          "half-width; ellipsoid: largest semi-axis) / its smallest margin in the "
          "terminal set")
    steps = " ".join(f"{f'step {t}':>17}" for t in range(1, args.horizon + 1))
    for tube_name in args.tubes:
        # The terminal set and the noise bound are the run's, the same for every seed.
        _, _, terminal_set, noise = tube(run, seeds[0], 1, tube_name, "auto", state,
                                         probability)
        print(f"\n{tube_name}: noise in the tube: " + _noise_text(noise))
        if noise:
            fit = noise_fit_margin(terminal_set, **noise)
            print(f"{tube_name}: the noise set alone reaches a margin of {fit:.4g} at best "
                  "in the terminal set" + (" (negative: no plan of any horizon ends in it)"
                                           if fit < 0 else ""))
        for weights in args.weights:
            sizes, margins = [], []
            for seed in seeds:
                centres, sets, terminal_set, _ = tube(run, seed, args.horizon, tube_name,
                                                      weights, state, probability)
                sizes.append([set_size(s, tube_name) for s in sets])
                margins.append(terminal_margins(centres, sets, tube_name, terminal_set))
            print(f"\n{tube_name}, weights={weights}\n{'seed':>6} {steps}")
            rows = [(str(seed), size, margin)
                    for seed, size, margin in zip(seeds, sizes, margins)]
            rows.append(("median", np.median(sizes, 0), np.median(margins, 0)))
            for label, size, margin in rows:
                print(f"{label:>6} " + " ".join(f"{f'{a:.4g}/{b:.4g}':>17}"
                                                for a, b in zip(size, margin)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
