"""Monte-Carlo soundness of the ellipsoidal tube against an adversarial true system.

The true system is ``x+ = h + mean + e`` with ``e`` the corner of ``+- beta std`` that
pushes each image furthest out of the predicted ellipsoid (see ``_synthetic``), which is a
legal truth under the model's promise ``|g - mean| <= beta std``. Every image must lie in
the predicted ellipsoid up to a relative tolerance of 1e-9. Mutants of the predictor (a
deleted Lipschitz remainder, an under-estimated eigenvalue, a dropped box factor n) must be
caught: escapes > 0. Counts are printed (``pytest -s``) for the record.
"""

from __future__ import annotations

import zlib

import casadi as ca
import numpy as np
import pytest
from _synthetic import SYSTEMS, TRAJECTORY_SYSTEMS, SyntheticResidual, System, \
    anisotropic_metrics, linearised_lqr_gain, normalized_distance

import safempc.predictor as predictor_module
from safempc.models.dynamics import LinearModel
from safempc.eigen_bounds import EIGENVALUE_BOUNDS, lambda_max_upper_bound
from safempc.ellipsoid import Ellipsoid
from safempc.predictor import EllipsoidalPredictor

RTOL = 1e-9

def _predictor(system: System, metric: np.ndarray | None = None,
               **options: object) -> EllipsoidalPredictor:
    r = system.residual
    return EllipsoidalPredictor(system.prior, r, r.lipschitz(metric), system.beta, **options)



def _linearisation(system: System, p: np.ndarray, K: np.ndarray, k: np.ndarray) -> np.ndarray:
    A, B = system.prior.jacobians(p, k)
    r = system.residual
    _, _, J = r.casadi_function()(np.concatenate([p, k]), r.parameter_vector())
    J = np.asarray(J)
    return A + J[:, :system.n_x] + (B + J[:, system.n_x:]) @ K


def _worst_points(system: System, p: np.ndarray, Q: np.ndarray, K: np.ndarray,
                  k: np.ndarray, Q_next: np.ndarray, rng: np.random.Generator,
                  n_cap: int) -> np.ndarray:
    """Boundary points in the directions where the linearisation matters most: the largest
    reach ``||(x - p, K (x - p))||``, the largest linear push in the metric of ``Q_next``,
    their combination, and small caps of random points around them."""
    values, vectors = np.linalg.eigh(Q)
    root = vectors * np.sqrt(np.maximum(values, 0.0))
    S = np.vstack([np.eye(system.n_x), K])
    G = _linearisation(system, p, K, k)
    directions = []
    for M in (root.T @ S.T @ S @ root, root.T @ G.T @ np.linalg.inv(Q_next) @ G @ root):
        directions.append(np.linalg.eigh(M)[1][:, -1])
    metric = system.residual.lipschitz_metric
    for W in ([] if metric is None else metric):  # the reach directions of every output
        directions.append(np.linalg.eigh(root.T @ S.T @ W @ S @ root)[1][:, -1])
    directions.append(directions[0] + directions[1])
    directions.append(directions[0] - directions[1])
    D = np.array(directions)
    D = np.vstack([D, -D])
    caps = D[rng.integers(0, D.shape[0], n_cap)] + 0.1 * rng.standard_normal(
        (n_cap, system.n_x))
    D = np.vstack([D, caps])
    norms = np.linalg.norm(D, axis=1)
    D = D[norms > 1e-6] / norms[norms > 1e-6, None]
    return p + D @ root.T


def one_step_escapes(system: System, predictor: EllipsoidalPredictor, p: np.ndarray,
                     Q: np.ndarray, K: np.ndarray, k: np.ndarray, n_samples: int,
                     rng: np.random.Generator) -> tuple[int, int, float]:
    """Push boundary, interior and worst-direction points of ``E(p, Q)`` through the true
    system under ``u = K (x - p) + k``; count images outside the predicted ``R+``."""
    p_next, Q_next = predictor.propagate(p, Q, K, k)
    region = Ellipsoid(p, Q)
    X = np.vstack([region.sample_boundary(n_samples, rng),
                   region.sample_interior(n_samples // 3, rng),
                   _worst_points(system, p, Q, K, k, Q_next, rng, n_samples // 3)])
    U = (X - p) @ K.T + k
    Y = system.adversarial_step(X, U, p_next, Q_next, predictor.noise_shape)
    dist = normalized_distance(Y, p_next, Q_next)
    # NaN counts as an escape: a comparison with NaN must not hide one.
    return int(np.sum(~(dist <= 1.0 + RTOL))), X.shape[0], float(dist.max())


def _random_region(n_x: int, scale: float, rng: np.random.Generator) -> tuple[np.ndarray,
                                                                              np.ndarray]:
    L = rng.standard_normal((n_x, n_x)) * scale
    return rng.standard_normal(n_x), L @ L.T + 1e-6 * scale ** 2 * np.eye(n_x)


# --- the first step from a point: exact corners ---------------------------------------------
@pytest.mark.parametrize("name", sorted(SYSTEMS))
def test_first_step_from_point_holds_and_is_tight(name: str) -> None:
    """From a point the adversarial corner lies exactly on the boundary of R_1."""
    rng = np.random.default_rng(10)
    system = SYSTEMS[name](rng)
    predictor = _predictor(system)
    theta = system.residual.parameter_vector()
    for _ in range(20):
        x0, u0 = rng.standard_normal(system.n_x), rng.standard_normal(system.n_u)
        p1, Q1 = predictor.one_step_from_point(x0, u0, theta)
        p1, Q1 = np.asarray(p1).ravel(), np.asarray(Q1)
        Y = system.adversarial_step(x0[None], u0[None], p1, Q1)
        assert normalized_distance(Y, p1, Q1)[0] == pytest.approx(1.0, abs=1e-9)


# --- one step from ellipsoids -----------------------------------------------------------------
@pytest.mark.parametrize("name", sorted(SYSTEMS))
@pytest.mark.parametrize("bound", sorted(EIGENVALUE_BOUNDS))
def test_one_step_contains_adversarial_images(name: str, bound: str, long_run: bool) -> None:
    """No image of R = E(p, Q) under the adversarial truth leaves R+, for small to large
    regions, random and LQR gains, every eigenvalue bound."""
    rng = np.random.default_rng(zlib.crc32(f"{name}/{bound}".encode()))
    system = SYSTEMS[name](rng)
    predictor = _predictor(system, eigenvalue_bound=bound)
    n_samples = 6000 if long_run else 1200
    total = escapes = 0
    worst = 0.0
    for scale in (0.01, 0.3, 1.5):
        p, Q = _random_region(system.n_x, scale, rng)
        k = rng.standard_normal(system.n_u)
        for K in (0.5 * rng.standard_normal((system.n_u, system.n_x)),
                  linearised_lqr_gain(system, p, k), np.zeros((system.n_u, system.n_x))):
            found, tried, dist = one_step_escapes(system, predictor, p, Q, K, k, n_samples,
                                                  rng)
            escapes, total, worst = escapes + found, total + tried, max(worst, dist)
    print(f"one-step {name} {bound}: {escapes} escapes / {total} samples, max dist {worst:.4f}")
    assert escapes == 0


def _metric_escapes(name: str, n_samples: int) -> tuple[int, int]:
    """One-step escapes with constants stated in anisotropic metrics (exact for the
    synthetic residual), over small to large regions and random, LQR and zero gains."""
    rng = np.random.default_rng(zlib.crc32(f"metric/{name}".encode()))
    system = SYSTEMS[name](rng)
    metric = anisotropic_metrics(system, rng)
    system.residual.lipschitz_metric = metric
    predictor = _predictor(system, metric)
    total = escapes = 0
    for scale in (0.01, 0.3, 1.5):
        p, Q = _random_region(system.n_x, scale, rng)
        k = rng.standard_normal(system.n_u)
        for K in (0.5 * rng.standard_normal((system.n_u, system.n_x)),
                  linearised_lqr_gain(system, p, k), np.zeros((system.n_u, system.n_x))):
            found, tried, _ = one_step_escapes(system, predictor, p, Q, K, k, n_samples, rng)
            escapes, total = escapes + found, total + tried
    return escapes, total


@pytest.mark.parametrize("name", sorted(SYSTEMS))
def test_one_step_with_metric_constants_contains_adversarial_images(name: str,
                                                                    long_run: bool) -> None:
    """Exact constants in anisotropic metrics (the remainder as small as the math
    allows): no image leaves R+."""
    escapes, total = _metric_escapes(name, 6000 if long_run else 1200)
    print(f"one-step metric {name}: {escapes} escapes / {total} samples")
    assert escapes == 0


def _metric_ignored(Q, K, method, metric=None):  # type: ignore[no-untyped-def]
    return lambda_max_upper_bound(Q, K, method)


def test_metric_tight_case_is_sound_and_its_mutant_caught(monkeypatch: pytest.MonkeyPatch,
                                                         long_run: bool) -> None:
    """The tight case with the constants stated in the metric 4 I (the curvature constant
    becomes q / 4, the squared radius 4 l^2: the same remainder, still attained). Radii
    taken in the Euclidean norm instead (the metric silently dropped) let images escape."""
    escapes, total, worst = _tight_escapes(long_run, metric_scale=4.0)
    print(f"metric tight case: {escapes} escapes / {total} samples, max dist {worst:.4f}")
    assert escapes == 0
    assert worst > 0.8
    monkeypatch.setattr(predictor_module, "lambda_max_upper_bound", _metric_ignored)
    escapes, total, _ = _tight_escapes(long_run, metric_scale=4.0)
    print(f"mutant metric-ignored: {escapes} escapes / {total} samples")
    assert escapes > 0


def test_metric_constants_tighten_the_tube() -> None:
    """A metric that is small along an input the model barely depends on gives a smaller
    tube than the Euclidean constants of the same model (under a large feedback gain)."""
    rng = np.random.default_rng(3)
    system = SYSTEMS["linear-2x1"](rng)
    r = system.residual
    r.W[:, -1] *= 0.01   # mean and std almost flat along the input, no quadratic term
    r.V[:, -1] *= 0.01
    r.q[:] = 0.0
    r.build()
    metric = np.repeat(np.diag([1.0, 1.0, 1e-3])[None], 2, axis=0)
    p, Q, K, k = np.zeros(2), 0.01 * np.eye(2), np.array([[20.0, 5.0]]), np.zeros(1)
    euclidean = EllipsoidalPredictor(system.prior, r, r.lipschitz(), system.beta)
    anisotropic = EllipsoidalPredictor(system.prior, r, r.lipschitz(metric), system.beta)
    _, Q_e = euclidean.propagate(p, Q, K, k)
    _, Q_m = anisotropic.propagate(p, Q, K, k)
    assert np.trace(Q_m) < 0.5 * np.trace(Q_e)


@pytest.mark.parametrize("name", ["linear-2x1", "sine-3x1"])
def test_one_step_with_noise_contains_adversarial_images(name: str, long_run: bool) -> None:
    """With process noise in E(0, W) pushed adversarially, images stay in R+."""
    rng = np.random.default_rng(7)
    system = SYSTEMS[name](rng)
    L = 0.05 * rng.standard_normal((system.n_x, system.n_x))
    predictor = _predictor(system, noise_shape=L @ L.T + 1e-4 * np.eye(system.n_x))
    n_samples = 6000 if long_run else 1500
    escapes = total = 0
    for scale in (0.0, 0.05, 0.5):
        p, Q = _random_region(system.n_x, scale, rng)
        k = rng.standard_normal(system.n_u)
        K = 0.5 * rng.standard_normal((system.n_u, system.n_x))
        found, tried, _ = one_step_escapes(system, predictor, p, Q, K, k, n_samples, rng)
        escapes, total = escapes + found, total + tried
    print(f"one-step noise {name}: {escapes} escapes / {total} samples")
    assert escapes == 0


# --- whole trajectories -------------------------------------------------------------------------
def trajectory_escapes(system: System, predictor: EllipsoidalPredictor, horizon: int,
                       n_trajectories: int,
                       rng: np.random.Generator) -> tuple[int, int, int]:
    """Simulate the adversarial truth from x0 under per-step gains; count trajectories that
    leave the tube at any step. Per step and trajectory the error is the corner pushing
    furthest out of the next ellipsoid (70 %) or a random corner (30 %)."""
    n_x, n_u = system.n_x, system.n_u
    x0 = 0.5 * rng.standard_normal(n_x)
    # Plan like a controller would: per-step LQR gains of the linearisation at the centre
    # and feed-forward inputs that steer the centre towards the origin, plus noise.
    theta = system.residual.parameter_vector()
    k = np.zeros((n_u, horizon))
    gains = [np.zeros((n_u, n_x))]
    k[:, 0] = linearised_lqr_gain(system, x0, k[:, 0]) @ x0 + 0.1 * rng.standard_normal(n_u)
    p, Q = (np.asarray(v) for v in predictor.one_step_from_point(x0, k[:, 0], theta))
    p = p.ravel()
    K = linearised_lqr_gain(system, x0, k[:, 0])
    for t in range(1, horizon):
        try:  # once a tube has blown up its centre may be far out: keep the last gain
            K = linearised_lqr_gain(system, p, k[:, t - 1])
        except (np.linalg.LinAlgError, ValueError):
            pass
        gains.append(K + 0.05 * rng.standard_normal((n_u, n_x)))
        k[:, t] = K @ p + 0.1 * rng.standard_normal(n_u)
        if np.all(np.isfinite(Q)) and np.abs(Q).max() < 1e6:
            p, Q = predictor.propagate(p, Q, gains[t], k[:, t])
    centres, shapes = predictor.predict(x0, k, np.array(gains))
    # Steps whose ellipsoid has blown up (lambda_max > 100, or overflow) make the check
    # vacuous: stop there and report how many steps were checked.
    with np.errstate(invalid="ignore", over="ignore"):
        finite = np.all(np.isfinite(shapes), axis=(1, 2))
        size = np.array([np.linalg.eigvalsh(S).max() if ok else np.inf
                         for S, ok in zip(shapes, finite)])
    n_checked = int(np.argmax(size > 100.0)) if np.any(size > 100.0) else horizon
    X = np.tile(x0, (n_trajectories, 1))
    escaped = np.zeros(n_trajectories, dtype=bool)
    for t in range(n_checked):
        U = np.tile(k[:, t], (n_trajectories, 1))
        if t > 0:
            U = U + (X - centres[:, t - 1]) @ gains[t].T
        greedy = system.adversarial_step(X, U, centres[:, t], shapes[t])
        nominal, half = system.nominal(X, U)
        random = nominal + half * rng.choice([-1.0, 1.0], size=nominal.shape)
        X = np.where(rng.uniform(size=(n_trajectories, 1)) < 0.7, greedy, random)
        escaped |= ~(normalized_distance(X, centres[:, t], shapes[t]) <= 1.0 + RTOL)
    return int(escaped.sum()), n_trajectories, n_checked


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(TRAJECTORY_SYSTEMS))
def test_trajectories_stay_in_tube(name: str, long_run: bool) -> None:
    """Adversarial trajectories from x0 stay in R_1..R_T for T = 1..10, per-step gains."""
    seeds = range(5) if long_run else range(1)
    n_trajectories = 2000 if long_run else 300
    escapes = total = checked = planned = 0
    for seed in seeds:
        rng = np.random.default_rng(100 + seed)
        system = TRAJECTORY_SYSTEMS[name](rng)
        predictor = _predictor(system)
        for horizon in range(1, 11):
            found, tried, steps = trajectory_escapes(system, predictor, horizon,
                                                     n_trajectories, rng)
            escapes, total = escapes + found, total + tried
            checked, planned = checked + steps, planned + horizon
    print(f"trajectories {name}: {escapes} escapes / {total} trajectories (T = 1..10), "
          f"{checked}/{planned} tube steps checked")
    assert escapes == 0
    assert checked >= 0.6 * planned  # most of the tube is meaningful


# --- mutants -----------------------------------------------------------------------------------
def tight_system(n_x: int, K: np.ndarray, p: np.ndarray, k: np.ndarray,
                 curvature: float = 2.0, s0: float = 0.01) -> System:
    """A case where every over-approximation is attained: a linear prior with
    ``G = A + B K = 0``, a purely quadratic mean ``q/2 ||z - a||^2`` centred at the
    linearisation point (so its Jacobian there vanishes and its Taylor remainder equals
    the bound ``q/2 ||a - a_bar||^2`` in every output at once: a box corner), constant std."""
    rng = np.random.default_rng(0)
    n_u = K.shape[0]
    B = np.eye(n_x)[:, :n_u] if n_u < n_x else np.eye(n_x)
    A = -B @ K
    residual = SyntheticResidual(n_x, n_u, rng, centre=np.concatenate([p, k]))
    residual.a[:] = 0.0
    residual.q[:] = curvature
    residual.M[:] = 0.0
    residual.s0[:] = s0
    residual.s1[:] = 0.0
    residual.build()
    return System(LinearModel(A, B), lambda X, U: X @ A.T + U @ B.T, residual, 2.0)


def _tight_cases() -> list[tuple[System, np.ndarray, np.ndarray, np.ndarray, np.ndarray]]:
    """(system, p, Q, K, k): one with K = 0 and the largest axis of Q orthogonal to the
    all-ones vector (a power iteration started there stalls on the small axis), one with
    a coupled gain K != 0 so that the K^T K part of the reach radius matters."""
    cases = []
    p, k = np.array([0.3, -0.2]), np.array([0.1, 0.4])
    V = np.array([[1.0, 1.0], [1.0, -1.0]]) / np.sqrt(2.0)
    Q = V @ np.diag([0.05, 1.0]) @ V.T
    K = np.zeros((2, 2))
    cases.append((tight_system(2, K, p, k), p, Q, K, k))
    K2 = np.array([[0.8, 0.3], [-0.2, 0.5]])
    Q2 = np.array([[0.6, 0.1], [0.1, 0.3]])
    cases.append((tight_system(2, K2, p, k), p, Q2, K2, k))
    return cases


def _no_remainder(radius, sigma, curvature, std_lipschitz, beta):  # type: ignore[no-untyped-def]
    return beta * sigma


def _half_eigenvalue(Q, K, method, metric=None):  # type: ignore[no-untyped-def]
    return 0.5 * lambda_max_upper_bound(Q, K, "schatten16", metric=metric)


def _power_iteration(Q, K, method, metric=None):  # type: ignore[no-untyped-def]
    assert metric is None
    M = Q + ca.mtimes(ca.mtimes(Q, ca.transpose(K)), K)
    v = ca.DM.ones(M.shape[0], 1)
    for _ in range(2):
        v = ca.mtimes(M, v)
        v = v / ca.norm_2(v)
    return ca.norm_2(ca.mtimes(M, v))


def _no_dimension_factor(half_widths):  # type: ignore[no-untyped-def]
    b = ca.DM(half_widths) if not isinstance(half_widths, (ca.SX, ca.MX, ca.DM)) else half_widths
    return ca.diag(b * b)


MUTANTS = {
    "no-lipschitz-remainder": ("remainder_half_widths", _no_remainder),
    "half-eigenvalue": ("lambda_max_upper_bound", _half_eigenvalue),
    "power-iteration-2": ("lambda_max_upper_bound", _power_iteration),
    "no-box-factor-n": ("box_to_ellipsoid_shape", _no_dimension_factor),
}


def _tight_escapes(long_run: bool, metric_scale: float | None = None
                   ) -> tuple[int, int, float]:
    """Escapes on the tight cases; with ``metric_scale`` the constants are stated in the
    metric ``metric_scale * I`` of every output."""
    rng = np.random.default_rng(3)
    n_samples = 6000 if long_run else 1500
    escapes = total = 0
    worst = 0.0
    for system, p, Q, K, k in _tight_cases():
        metric = None
        if metric_scale is not None:
            n_z = system.n_x + system.n_u
            metric = np.repeat(metric_scale * np.eye(n_z)[None], system.n_x, axis=0)
            system.residual.lipschitz_metric = metric
        found, tried, dist = one_step_escapes(system, _predictor(system, metric), p, Q, K,
                                              k, n_samples, rng)
        escapes, total, worst = escapes + found, total + tried, max(worst, dist)
    return escapes, total, worst


def test_tight_case_is_sound_and_nearly_attained(long_run: bool) -> None:
    """The unmutated predictor has no escapes on the tight case, and the worst image comes
    close to the boundary (so the case has no slack that could hide a mutant)."""
    escapes, total, worst = _tight_escapes(long_run)
    print(f"tight case, unmutated: {escapes} escapes / {total} samples, max dist {worst:.4f}")
    assert escapes == 0
    assert worst > 0.8


@pytest.mark.parametrize("mutant", sorted(MUTANTS))
def test_mutant_is_caught(mutant: str, monkeypatch: pytest.MonkeyPatch,
                          long_run: bool) -> None:
    """Each mutant of the predictor lets adversarial images escape."""
    attribute, replacement = MUTANTS[mutant]
    monkeypatch.setattr(predictor_module, attribute, replacement)
    escapes, total, worst = _tight_escapes(long_run)
    print(f"mutant {mutant}: {escapes} escapes / {total} samples, max dist {worst:.3f}")
    assert escapes > 0
