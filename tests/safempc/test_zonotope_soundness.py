"""Monte-Carlo soundness of the zonotope tube against an adversarial true system.

The true system is ``x+ = h + mean + e`` (``+ w`` with noise) with ``e`` the corner of the
box ``+- beta std`` that pushes each image furthest out of the predicted zonotope
``Z(c, G)``, and ``w`` the point of the noise ellipsoid ``E(0, W)`` (or of the noise box
``|w_i| <= b_i``) doing the same: a legal
truth under ``|g - mean| <= beta std``. "Furthest out" is the zonotope's gauge, computed
exactly from its facet normals ``D``: ``max_f |d_f^T (y - c)| / sum_i |d_f^T g_i|``, and the
worst corner and noise per sample have the closed form ``|d_f^T (n - c)| + |d_f|^T beta
std + sqrt(d_f^T W d_f)`` (``+ |d_f|^T b`` for a box) maximised over the facets (no corner enumeration). Start points
are vertices ``p + G xi``, ``xi in {-1, 1}^m`` (random and aimed), and interior points.
Every image must have gauge <= 1 + 1e-9; NaN counts as an escape. Mutants (a dropped
generator, an unsound reach, a dropped metric part, a dropped remainder term) must be
caught by a tight case: escapes > 0. Counts print with ``pytest -s``.
"""

from __future__ import annotations

import zlib

import casadi as ca
import numpy as np
import pytest
from _synthetic import SYSTEMS, TRAJECTORY_SYSTEMS, SyntheticResidual, System, \
    anisotropic_metrics, linearised_lqr_gain

import safempc.zonotope_predictor as zp
from safempc.models.dynamics import LinearModel, NonlinearModel
from safempc.zonotope import Zonotope, smooth_abs
from safempc.zonotope_predictor import ZonotopePredictor

RTOL = 1e-9

def _predictor(system: System, metric: np.ndarray | None = None,
               **options: object) -> ZonotopePredictor:
    r = system.residual
    return ZonotopePredictor(system.prior, r, r.lipschitz(metric), system.beta, **options)


def worst_images(system: System, X: np.ndarray, U: np.ndarray, c: np.ndarray,
                 G: np.ndarray, noise: np.ndarray | None = None,
                 normals: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The adversarial images of ``(X, U)`` (N, n_x) and their gauges (N,) in ``Z(c, G)``
    (``inf`` past a degenerate zonotope's flat side); in chunks that bound memory.
    ``noise``: an ellipsoid's shape (n_x, n_x) or a box's half-widths (n_x,)."""
    D = Zonotope(c, G).facet_normals() if normals is None else normals
    spread = np.abs(D @ G).sum(axis=1)
    nominal, half = system.nominal(X, U)
    box = noise is not None and np.ndim(noise) == 1
    if noise is None:
        noise_push = 0.0
    elif box:
        noise_push = np.abs(D) @ noise
    else:
        noise_push = np.sqrt(np.maximum(np.einsum("fi,ij,fj->f", D, noise, D), 0.0))
    best = np.empty(X.shape[0], dtype=int)
    gauge = np.empty(X.shape[0])
    sign = np.empty(X.shape[0])
    chunk = max(1, 2 ** 22 // D.shape[0])
    for i in range(0, X.shape[0], chunk):
        part = slice(i, i + chunk)
        offset = (nominal[part] - c) @ D.T                        # (n, F)
        with np.errstate(divide="ignore"):
            score = (np.abs(offset) + half[part] @ np.abs(D).T + noise_push) / spread
        best[part] = np.argmax(score, axis=1)
        rows = np.arange(offset.shape[0])
        gauge[part] = score[rows, best[part]]
        sign[part] = np.where(offset[rows, best[part]] >= 0, 1.0, -1.0)
    d, s = D[best], sign[:, None]
    Y = nominal + s * np.sign(d) * half
    if box:
        Y = Y + s * np.sign(d) * noise
    elif noise is not None:
        Wd = d @ noise
        Y = Y + s * Wd / np.sqrt(np.maximum(np.sum(Wd * d, axis=1), 1e-300))[:, None]
    return Y, gauge


def _start_points(system: System, p: np.ndarray, G: np.ndarray, K: np.ndarray,
                  n_samples: int, rng: np.random.Generator) -> np.ndarray:
    """Random vertices, vertices aimed along random directions of ``z - a = S G xi``
    (they maximise ``v^T S G xi``), and interior points of ``Z(p, G)``."""
    Z = Zonotope(p, G)
    Y = np.vstack([np.eye(system.n_x), K]) @ G
    v = rng.standard_normal((n_samples // 3, Y.shape[0]))
    aimed = np.sign(v @ Y + 1e-3 * rng.standard_normal((v.shape[0], G.shape[1])))
    return np.vstack([Z.sample_vertices(n_samples, rng), p + aimed @ G.T,
                      Z.sample_interior(n_samples // 3, rng)])


def one_step_escapes(system: System, predictor: ZonotopePredictor, p: np.ndarray,
                     G: np.ndarray, K: np.ndarray, k: np.ndarray, n_samples: int,
                     rng: np.random.Generator, noise: np.ndarray | None = None
                     ) -> tuple[int, int, float]:
    """Images of vertices and interior points of ``Z(p, G)`` outside the predicted R+,
    under the adversarial ``noise`` (default: the box the predictor adds, ``noise_box``:
    the given box, or the bounding box of a given ellipsoid, which holds the ellipsoid)."""
    c_next, G_next = predictor.propagate(p, G, K, k)
    X = _start_points(system, p, G, K, n_samples, rng)
    U = (X - p) @ K.T + k
    if noise is None:
        noise = predictor.noise_box
    _, gauge = worst_images(system, X, U, c_next, G_next, noise)
    return int(np.sum(~(gauge <= 1.0 + RTOL))), X.shape[0], float(np.nanmax(gauge))


def _random_region(n_x: int, n_generators: int, scale: float, rng: np.random.Generator
                   ) -> tuple[np.ndarray, np.ndarray]:
    return rng.standard_normal(n_x), scale * rng.standard_normal((n_x, n_generators))



def _family_escapes(name: str, n_samples: int, metric: bool = False,
                    noise: bool | str = False, box_scale: float = 1.0
                    ) -> tuple[int, int, float]:
    """One step from small to large regions (few and many generators) under random, LQR
    and zero gains. ``noise``: True for an ellipsoid, ``"box"`` for a box, whose predictor
    gets ``box_scale`` times the box the adversary uses."""
    rng = np.random.default_rng(zlib.crc32(f"zonotope/{name}/{metric}/{noise}".encode()))
    system = SYSTEMS[name](rng)
    metrics = None
    if metric:
        metrics = anisotropic_metrics(system, rng)
        system.residual.lipschitz_metric = metrics
    options: dict[str, object] = {}
    adversary = None
    if noise == "box":
        adversary = rng.uniform(0.01, 0.1, system.n_x)
        adversary[0] = 0.0          # a noise-free coordinate gets no width
        options["noise_box"] = box_scale * adversary
    elif noise:
        L = 0.05 * rng.standard_normal((system.n_x, system.n_x))
        options["noise_shape"] = L @ L.T + 1e-4 * np.eye(system.n_x)
    predictor = _predictor(system, metrics, **options)
    escapes = total = 0
    worst = 0.0
    for scale, n_generators in ((0.01, system.n_x), (0.3, system.n_x + 2),
                                (1.0, 3 * system.n_x)):
        p, G = _random_region(system.n_x, n_generators, scale / np.sqrt(n_generators), rng)
        k = rng.standard_normal(system.n_u)
        for K in (0.5 * rng.standard_normal((system.n_u, system.n_x)),
                  linearised_lqr_gain(system, p, k), np.zeros((system.n_u, system.n_x))):
            found, tried, gauge = one_step_escapes(system, predictor, p, G, K, k, n_samples,
                                                   rng, adversary)
            escapes, total, worst = escapes + found, total + tried, max(worst, gauge)
    return escapes, total, worst


# --- the first step from a point -----------------------------------------------------------
@pytest.mark.parametrize("name", sorted(SYSTEMS))
def test_first_step_from_point_is_the_box_and_is_attained(name: str) -> None:
    """From a point R_1 is exactly the box +- beta sigma: the worst corner has gauge 1."""
    rng = np.random.default_rng(10)
    system = SYSTEMS[name](rng)
    predictor = _predictor(system)
    theta = system.residual.parameter_vector()
    for _ in range(20):
        x0, u0 = rng.standard_normal(system.n_x), rng.standard_normal(system.n_u)
        c1, G1 = (np.asarray(v) for v in predictor.one_step_from_point(x0, u0, theta))
        _, gauge = worst_images(system, x0[None], u0[None], c1.ravel(), G1)
        assert gauge[0] == pytest.approx(1.0, abs=1e-12)


# --- one step from zonotopes ----------------------------------------------------------------
@pytest.mark.parametrize("name", sorted(SYSTEMS))
def test_one_step_contains_adversarial_images(name: str, long_run: bool) -> None:
    """>= 1e5 adversarial images per family (9 regions x gains), none leaves R+."""
    escapes, total, worst = _family_escapes(name, 40000 if long_run else 7000)
    print(f"zonotope one-step {name}: {escapes} escapes / {total} samples, "
          f"max gauge {worst:.4f}")
    assert total >= 100_000
    assert escapes == 0


@pytest.mark.parametrize("name", sorted(SYSTEMS))
def test_one_step_with_metric_constants_contains_adversarial_images(name: str,
                                                                    long_run: bool) -> None:
    """Exact constants in anisotropic per-output metrics: none leaves R+."""
    escapes, total, worst = _family_escapes(name, 40000 if long_run else 7000, metric=True)
    print(f"zonotope one-step metric {name}: {escapes} escapes / {total} samples, "
          f"max gauge {worst:.4f}")
    assert total >= 100_000
    assert escapes == 0


@pytest.mark.parametrize("name", ["linear-2x1", "sine-3x1"])
def test_one_step_with_noise_contains_adversarial_images(name: str, long_run: bool) -> None:
    """Noise in the bounding box of E(0, W) pushed adversarially (a superset of the
    ellipsoid: the boxed generators must cover it exactly)."""
    escapes, total, worst = _family_escapes(name, 40000 if long_run else 7000, noise=True)
    print(f"zonotope one-step noise {name}: {escapes} escapes / {total} samples, "
          f"max gauge {worst:.4f}")
    assert total >= 100_000
    assert escapes == 0


@pytest.mark.parametrize("name", ["linear-2x1", "sine-3x1"])
def test_one_step_with_box_noise_contains_adversarial_images(name: str, long_run: bool) -> None:
    """Noise in a box (``noise_box``), each image pushed to the box's worst corner: the
    box's generators cover it exactly, so none leaves R+; with the predictor's box at 0.9
    of the adversary's (a box too narrow), the tight small regions show escapes."""
    escapes, total, worst = _family_escapes(name, 40000 if long_run else 7000, noise="box")
    print(f"zonotope one-step box noise {name}: {escapes} escapes / {total} samples, "
          f"max gauge {worst:.4f}")
    assert total >= 100_000
    assert escapes == 0
    assert _family_escapes(name, 3000, noise="box", box_scale=0.9)[0] > 0


# --- whole trajectories -------------------------------------------------------------------------
def trajectory_escapes(system: System, predictor: ZonotopePredictor, horizon: int,
                       n_trajectories: int, rng: np.random.Generator
                       ) -> tuple[int, int, int]:
    """Adversarial trajectories from x0 under per-step LQR gains; per step the error is
    the worst corner for the next set (70 %) or a random corner (30 %). Returns escaped
    trajectories, trajectories, and tube steps checked (stops where the hull > 100)."""
    n_x, n_u = system.n_x, system.n_u
    x0 = 0.5 * rng.standard_normal(n_x)
    theta = system.residual.parameter_vector()
    k = np.zeros((n_u, horizon))
    gains = [np.zeros((n_u, n_x))]
    K = linearised_lqr_gain(system, x0, k[:, 0])
    k[:, 0] = K @ x0 + 0.1 * rng.standard_normal(n_u)
    c, G = (np.asarray(v) for v in predictor.one_step_from_point(x0, k[:, 0], theta))
    c = c.ravel()
    for t in range(1, horizon):
        try:
            K = linearised_lqr_gain(system, c, k[:, t - 1])
        except (np.linalg.LinAlgError, ValueError):
            pass
        gains.append(K + 0.05 * rng.standard_normal((n_u, n_x)))
        k[:, t] = K @ c + 0.1 * rng.standard_normal(n_u)
        if np.all(np.isfinite(G)) and np.abs(G).sum(axis=1).max() < 1e6:
            c, G = predictor.propagate(c, G, gains[t], k[:, t])
    centres, generators = predictor.predict(x0, k, np.array(gains))
    size = np.array([np.abs(G).sum(axis=1).max() if np.all(np.isfinite(G)) else np.inf
                     for G in generators])
    n_checked = int(np.argmax(size > 100.0)) if np.any(size > 100.0) else horizon
    X = np.tile(x0, (n_trajectories, 1))
    escaped = np.zeros(n_trajectories, dtype=bool)
    for t in range(n_checked):
        U = np.tile(k[:, t], (n_trajectories, 1))
        if t > 0:
            U = U + (X - centres[:, t - 1]) @ gains[t].T
        tube = Zonotope(centres[:, t], generators[t])
        normals = tube.facet_normals()
        greedy, _ = worst_images(system, X, U, centres[:, t], generators[t],
                                 normals=normals)
        nominal, half = system.nominal(X, U)
        random = nominal + half * rng.choice([-1.0, 1.0], size=nominal.shape)
        X = np.where(rng.uniform(size=(n_trajectories, 1)) < 0.7, greedy, random)
        gauge = tube.gauge(X, normals)
        escaped |= ~(gauge <= 1.0 + RTOL)
    return int(escaped.sum()), n_trajectories, n_checked


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(TRAJECTORY_SYSTEMS))
def test_trajectories_stay_in_tube(name: str, long_run: bool) -> None:
    """Adversarial trajectories stay in R_1..R_T for T = 1..10 (>= 1e5 trajectory steps)."""
    seeds = range(3) if long_run else range(1)
    n_trajectories = 6000 if long_run else 2500
    escapes = total = checked = planned = samples = 0
    for seed in seeds:
        rng = np.random.default_rng(200 + seed)
        system = TRAJECTORY_SYSTEMS[name](rng)
        predictor = _predictor(system)
        for horizon in range(1, 11):
            found, tried, steps = trajectory_escapes(system, predictor, horizon,
                                                     n_trajectories, rng)
            escapes, total = escapes + found, total + tried
            checked, planned = checked + steps, planned + horizon
            samples += tried * steps
    print(f"zonotope trajectories {name}: {escapes} escapes / {total} trajectories "
          f"({samples} trajectory steps, T = 1..10), {checked}/{planned} tube steps checked")
    assert escapes == 0
    assert samples >= 100_000
    assert checked >= 0.6 * planned


# --- tight cases and mutants ---------------------------------------------------------------------
def tight_system(K: np.ndarray, p: np.ndarray, k: np.ndarray, linear_part: float,
                 curvature: float = 2.0, prior_curvature: float = 0.0,
                 s0: float = 0.01) -> System:
    """Every over-approximation attained: ``B = I``, ``A = linear_part I - K`` so the closed
    loop's linear part is ``linear_part I``; a purely quadratic mean ``q/2 ||z - a||^2``
    (or a prior ``h = A x + B u + b/2 ||z - a||^2``, ``b = prior_curvature``) centred at the
    linearisation point ``a = (p, k)``: its Jacobian there vanishes and its Taylor
    remainder equals the bound in every output at once; constant std ``s0``."""
    n_x = p.shape[0]
    A = linear_part * np.eye(n_x) - K
    a = np.concatenate([p, k])
    residual = SyntheticResidual(n_x, n_x, np.random.default_rng(0), centre=a)
    residual.a[:] = 0.0
    residual.q[:] = curvature
    residual.M[:] = 0.0
    residual.s0[:] = s0
    residual.s1[:] = 0.0
    residual.build()
    if prior_curvature == 0.0:
        return System(LinearModel(A, np.eye(n_x)), lambda X, U: X @ A.T + U, residual, 2.0)

    def symbolic(x: ca.SX, u: ca.SX) -> ca.SX:
        dz = ca.vertcat(x, u) - ca.DM(a)
        return ca.mtimes(ca.DM(A), x) + u + 0.5 * prior_curvature * ca.dot(dz, dz)

    def numeric(X: np.ndarray, U: np.ndarray) -> np.ndarray:
        dz = np.hstack([X, U]) - a
        return X @ A.T + U + 0.5 * prior_curvature * np.sum(dz ** 2, axis=1)[:, None]

    prior = NonlinearModel(symbolic, n_x, n_x, np.full(n_x, prior_curvature))
    return System(prior, numeric, residual, 2.0)


_P, _K0 = np.array([0.3, -0.2]), np.zeros((2, 2))
_KC = np.array([[0.8, 0.3], [0.2, 0.5]])   # non-negative: one vertex attains every row
_G = np.array([[0.6, 0.0, 0.1], [0.0, 0.4, 0.05]])


def _tight_cases(prior: bool) -> list[tuple[System, np.ndarray, np.ndarray, np.ndarray,
                                            np.ndarray]]:
    """(system, p, G, K, k): K = 0 with a vanishing linear part, and a coupled K >= 0 with
    the identity linear part (so the linear generators matter); with ``prior`` the
    curvature sits in the prior instead of the mean."""
    k = np.array([0.1, 0.4])
    curv = {"curvature": 0.0, "prior_curvature": 2.0} if prior else {}
    return [(tight_system(_K0, _P, k, 0.0, **curv), _P, _G, _K0, k),
            (tight_system(_KC, _P, k, 1.0, **curv), _P, _G, _KC, k)]


def _tight_escapes(long_run: bool, prior: bool = False, metric_scale: float | None = None
                   ) -> tuple[int, int, float]:
    rng = np.random.default_rng(3)
    n_samples = 20000 if long_run else 3000
    escapes = total = 0
    worst = 0.0
    for system, p, G, K, k in _tight_cases(prior):
        metric = None
        if metric_scale is not None:
            metric = np.repeat(metric_scale * np.eye(4)[None], 2, axis=0)
            system.residual.lipschitz_metric = metric
        found, tried, gauge = one_step_escapes(system, _predictor(system, metric), p, G, K,
                                               k, n_samples, rng)
        escapes, total, worst = escapes + found, total + tried, max(worst, gauge)
    return escapes, total, worst


@pytest.mark.parametrize("variant", ["mean", "prior", "metric"])
def test_tight_case_is_sound_and_attained(variant: str, long_run: bool) -> None:
    """No escapes, and the worst image reaches the boundary (gauge > 0.999): the case has
    no slack that could hide a mutant. ``metric``: constants in the metric 4 I (the
    curvature constant q / 4, the reach doubled: the same remainder)."""
    escapes, total, worst = _tight_escapes(long_run, prior=variant == "prior",
                                           metric_scale=4.0 if variant == "metric" else None)
    print(f"zonotope tight {variant}: {escapes} escapes / {total} samples, "
          f"max gauge {worst:.6f}")
    assert escapes == 0
    assert worst > 0.999


def _no_remainder(reach, reach_euclidean, sigma, prior_curvature, mean_curvature,  # type: ignore
                  std_lipschitz, beta):
    return beta * sigma


def _no_prior_curvature(reach, reach_euclidean, sigma, prior_curvature,  # type: ignore
                        mean_curvature, std_lipschitz, beta):
    return 0.5 * mean_curvature * reach ** 2 + beta * (sigma + std_lipschitz * reach)


def _drop_box_column(half_widths):  # type: ignore[no-untyped-def]
    return ca.diag(half_widths)[:, :-1]


def _drop_linear_generator(A, G):  # type: ignore[no-untyped-def]
    return ca.mtimes(A, G)[:, 1:]


def _max_reach(Y, eps=0.0):  # type: ignore[no-untyped-def]
    return ca.mmax(ca.sqrt(ca.sum1(Y * Y)))


def _row_max_hull_reach(Y, eps=0.0):  # type: ignore[no-untyped-def]
    rows = [ca.mmax(smooth_abs(Y[r, :], 1e-8)) for r in range(Y.shape[0])]
    return ca.sqrt(ca.sumsqr(ca.vertcat(*rows)) + 1e-12)


MUTANTS = {
    "no-remainder": ("zonotope_remainder", _no_remainder, False),
    "no-prior-curvature": ("zonotope_remainder", _no_prior_curvature, True),
    "drop-box-column": ("box_generators", _drop_box_column, False),
    "drop-linear-generator": ("linear_generators", _drop_linear_generator, False),
    "max-instead-of-sum-reach": ("reach_radius", _max_reach, False),
    "row-max-hull-reach": ("reach_radius", _row_max_hull_reach, False),
}


@pytest.mark.parametrize("mutant", sorted(MUTANTS))
def test_mutant_is_caught(mutant: str, monkeypatch: pytest.MonkeyPatch,
                          long_run: bool) -> None:
    """Each mutant lets adversarial images escape on the tight cases."""
    attribute, replacement, prior = MUTANTS[mutant]
    monkeypatch.setattr(zp, attribute, replacement)
    escapes, total, worst = _tight_escapes(long_run, prior=prior)
    print(f"zonotope mutant {mutant}: {escapes} escapes / {total} samples, "
          f"max gauge {worst:.3f}")
    assert escapes > 0


def _reach_metric_ignored(self, G, K):  # type: ignore[no-untyped-def]
    euclidean = self._radius(ca.vertcat(G, ca.mtimes(K, G)))
    return ca.repmat(euclidean, self.n_x, 1), euclidean


def _reach_feedback_dropped(self, G, K):  # type: ignore[no-untyped-def]
    return _ORIGINAL_REACH(self, G, ca.DM.zeros(*K.shape))


_ORIGINAL_REACH = ZonotopePredictor._reach


@pytest.mark.parametrize("mutant", ["metric-ignored", "feedback-part-dropped"])
def test_metric_mutant_is_caught(mutant: str, monkeypatch: pytest.MonkeyPatch,
                                 long_run: bool) -> None:
    """Radii taken in the Euclidean norm although the constants hold in 4 I, or the
    input part ``K G`` of ``z - a`` dropped from the reach: images escape."""
    replacement = _reach_metric_ignored if mutant == "metric-ignored" \
        else _reach_feedback_dropped
    monkeypatch.setattr(ZonotopePredictor, "_reach", replacement)
    escapes, total, worst = _tight_escapes(long_run, metric_scale=4.0)
    print(f"zonotope mutant {mutant}: {escapes} escapes / {total} samples, "
          f"max gauge {worst:.3f}")
    assert escapes > 0
