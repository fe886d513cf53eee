"""Monte-Carlo soundness of both tubes with the GP's guaranteed constants.

The adversary is the whole premise band (``_guaranteed``): per sample the truth is
``h + mu + e`` with ``e`` the corner of ``+- beta sigma`` pushing that image furthest out
of the predicted set (all ``2^n`` corners for an ellipsoid, the exact facet gauge for a
zonotope). Since the gauge is convex, no consistent truth, smooth or not, has an image
outside the set at a sample where the worst corner has none. Start states: boundary
points and vertices (random and aimed where each constant's factor reaches furthest) and
interior points. Families:

- pendulum: a nonlinear Euler prior (curvature ``dt g / l``), angles up to +-1.6 rad, GPs
  with Matern-5/2 plus linear kernel and with a pure RBF kernel;
- cart-pole: its linear prior, Matern-5/2 plus linear kernel (four outputs);

each with every weighting (``"first"``, ``"zeroth"``, ``"auto"``, ``"min"``), small to large sets, and
random, LQR and zero gains; and whole trajectories, T = 1..10, under per-step gains.
Images must have gauge <= 1 + 1e-9; NaN is an escape. ``--run-slow`` gives the full
form (>= 1e5 samples per family); counts print with ``pytest -s``.
"""

from __future__ import annotations

import zlib

import numpy as np
import pytest
from _guaranteed import Band, aiming_factors, cartpole_band, pendulum_band, step_escapes, \
    worst_in_ellipsoid, worst_in_zonotope
from _synthetic import linearised_lqr_gain

import safempc as sm
from safempc.zonotope import Zonotope
from safempc.zonotope_predictor import ZonotopePredictor

RTOL = 1e-9
WEIGHTS = ("first", "zeroth", "auto", "min")


def bands(system: str) -> list[Band]:
    if system == "pendulum":
        return [pendulum_band("matern52", True), pendulum_band("rbf", False)]
    return [cartpole_band()]


def predictor(band: Band, tube: str, weights: str):
    cls = sm.EllipsoidalPredictor if tube == "ellipsoid" else ZonotopePredictor
    return cls(band.prior, band.model, band.model.terms(), band.beta, weights=weights)


def centre_and_input(system: str, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    if system == "pendulum":   # large angles: the prior's curvature matters
        return rng.uniform([-1.6, -1.0], [1.6, 1.0]), rng.uniform(-0.5, 0.5, 1)
    return rng.uniform(-0.3, 0.3, 4), rng.uniform(-0.5, 0.5, 1)


def one_step(band: Band, tube, p, S, K, k, n_samples, rng) -> tuple[int, int, float]:
    """Escapes, samples and the largest gauge of one step from ``(p, S)`` (S: Q or G),
    aimed where each of the model's constants reaches furthest."""
    return step_escapes(band, tube, p, S, K, k, aiming_factors(band.model), n_samples, rng,
                        RTOL)


def family_escapes(system: str, tube_name: str, n_samples: int, every_weighting: bool
                   ) -> tuple[int, int, float]:
    """One step from small to large sets under random, LQR and zero gains, for every band
    of ``system``; every weighting per case, or (short form) one per case in turn."""
    rng = np.random.default_rng(zlib.crc32(f"guaranteed/{system}/{tube_name}".encode()))
    escapes = total = 0
    worst = 0.0
    for band in bands(system):
        n_x, n_u = band.n_x, band.n_u
        tubes = [predictor(band, tube_name, weights) for weights in WEIGHTS]
        case = 0
        for scale in (0.01, 0.05, 0.2):
            p, k = centre_and_input(system, rng)
            M = scale * rng.standard_normal((n_x, n_x + 2)) / np.sqrt(n_x + 2)
            S = M if tube_name == "zonotope" else M @ M.T + 1e-8 * scale ** 2 * np.eye(n_x)
            for K in (0.5 * rng.standard_normal((n_u, n_x)), linearised_lqr_gain(band, p, k),
                      np.zeros((n_u, n_x))):
                for tube in tubes if every_weighting else [tubes[case % 3]]:
                    found, tried, gauge = one_step(band, tube, p, S, K, k, n_samples, rng)
                    escapes, total, worst = escapes + found, total + tried, max(worst, gauge)
                case += 1
    return escapes, total, worst


@pytest.mark.slow
@pytest.mark.parametrize("tube_name", ["ellipsoid", "zonotope"])
@pytest.mark.parametrize("system", ["pendulum", "cartpole"])
def test_one_step_contains_every_consistent_truth(system: str, tube_name: str,
                                                  long_run: bool) -> None:
    """>= 1e5 worst-corner images per family (long form), none leaves R+."""
    per_case = {"pendulum": 1500, "cartpole": 3000}[system] if long_run else 100
    escapes, total, worst = family_escapes(system, tube_name, per_case, long_run)
    print(f"guaranteed one-step {system} {tube_name}: {escapes} escapes / {total} samples, "
          f"max gauge {worst:.4f}")
    assert escapes == 0
    assert total >= (100_000 if long_run else 1_000)


# --- whole trajectories -------------------------------------------------------------------------
def _size(tube_name: str, S: np.ndarray) -> float:
    if not np.all(np.isfinite(S)):
        return np.inf
    if tube_name == "zonotope":
        return float(np.abs(S).sum(axis=1).max())
    return float(np.sqrt(np.linalg.eigvalsh(S).max()))


def trajectory_escapes(system: str, band: Band, tube_name: str, tube, horizon: int,
                       n_trajectories: int, rng: np.random.Generator) -> tuple[int, int, int]:
    """Trajectories from ``x0`` under per-step LQR gains (perturbed) of the linearisation
    at the tube's centres (the nominal ``h + mu`` chain) and feed-forward inputs steering
    the centre home; per step the error is the worst corner for the next set (70 %) or a
    random corner (30 %). Returns escaped trajectories, trajectories and steps checked
    (the check stops where a set's half-width exceeds 10: vacuous there)."""
    n_x, n_u = band.n_x, band.n_u
    x0 = 0.5 * centre_and_input(system, rng)[0]
    k = np.zeros((n_u, horizon))
    gains = [np.zeros((n_u, n_x))]
    K = linearised_lqr_gain(band, x0, k[:, 0])
    k[:, 0] = K @ x0 + 0.1 * rng.standard_normal(n_u)
    c = band.nominal(x0[None], k[None, :, 0])[0][0]
    for t in range(1, horizon):
        try:
            K = linearised_lqr_gain(band, c, k[:, t - 1])
        except (np.linalg.LinAlgError, ValueError):
            pass
        gains.append(K + 0.05 * rng.standard_normal((n_u, n_x)))
        k[:, t] = K @ c + 0.1 * rng.standard_normal(n_u)
        c = band.nominal(c[None], k[None, :, t])[0][0]
    centres, sets = tube.predict(x0, k, np.array(gains))
    sizes = np.array([_size(tube_name, S) for S in sets])
    n_checked = int(np.argmax(sizes > 10.0)) if np.any(sizes > 10.0) else horizon
    X = np.tile(x0, (n_trajectories, 1))
    escaped = np.zeros(n_trajectories, dtype=bool)
    for t in range(n_checked):
        U = np.tile(k[:, t], (n_trajectories, 1))
        if t > 0:
            U = U + (X - centres[:, t - 1]) @ gains[t].T
        nominal, half = band.nominal(X, U)
        if tube_name == "zonotope":
            normals = Zonotope(centres[:, t], sets[t]).facet_normals()
            greedy, _ = worst_in_zonotope(nominal, half, centres[:, t], sets[t], normals)
        else:
            greedy, _ = worst_in_ellipsoid(nominal, half, centres[:, t], sets[t])
        random = nominal + half * rng.choice([-1.0, 1.0], size=nominal.shape)
        X = np.where(rng.uniform(size=(n_trajectories, 1)) < 0.7, greedy, random)
        if tube_name == "zonotope":
            gauge = Zonotope(centres[:, t], sets[t]).gauge(X, normals)
        else:
            gauge = sm.Ellipsoid(centres[:, t], sets[t]).normalized_distance(X)
        escaped |= ~(gauge <= 1.0 + RTOL)
    return int(escaped.sum()), n_trajectories, n_checked


#: Share of the planned tube steps that must be checked (before a set exceeds 10). The
#: cart-pole's 40-point GP makes tubes blow up within 3-4 steps under LQR gains.
CHECKED_SHARE = {"pendulum": 0.5, "cartpole": 0.25}


@pytest.mark.slow
@pytest.mark.parametrize("tube_name", ["ellipsoid", "zonotope"])
@pytest.mark.parametrize("system", ["pendulum", "cartpole"])
def test_trajectories_stay_in_the_tube(system: str, tube_name: str, long_run: bool) -> None:
    """Worst-corner trajectories stay in R_1..R_T, T = 1..10 (long form, >= 1e5
    trajectory steps; the short form runs T = 4 and 10, whose steps 1..T are the tubes of
    every shorter horizon with the same inputs), the weighting cycling with T."""
    n_trajectories = {"pendulum": 1500, "cartpole": 4000}[system] if long_run else 100
    horizons = range(1, 11) if long_run else [4, 10]
    seeds = range(2) if long_run else range(1)
    escapes = checked = planned = samples = 0
    for seed in seeds:
        rng = np.random.default_rng(zlib.crc32(f"trajectory/{system}/{tube_name}/{seed}"
                                               .encode()))
        for band in bands(system):
            for horizon in horizons:
                tube = predictor(band, tube_name, WEIGHTS[(horizon + seed) % 3])
                found, tried, steps = trajectory_escapes(system, band, tube_name, tube,
                                                         horizon, n_trajectories, rng)
                escapes += found
                checked, planned = checked + steps, planned + horizon
                samples += tried * steps
    print(f"guaranteed trajectories {system} {tube_name}: {escapes} escapes, {samples} "
          f"trajectory steps (T = {min(horizons)}..10), {checked}/{planned} tube steps "
          f"checked")
    assert escapes == 0
    assert samples >= (100_000 if long_run else 300)
    assert checked >= CHECKED_SHARE[system] * planned
