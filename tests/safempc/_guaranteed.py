"""Test-only pieces for the soundness of the tubes with guaranteed GP constants.

The adversary. A tube with guaranteed constants promises containment for every true
residual ``g`` with ``|g_j(z) - mu_j(z)| <= beta sigma_j(z)`` (the premise); the constants
(a)-(d) of :mod:`safempc.models.gp_bounds` are properties of the GP's own ``mu`` and
``sigma``, which hold for the exported GP by construction (their property tests are in
``tests/models/test_gp_bounds.py``). The family sampled here is therefore the whole band:
per sample ``z`` the truth is ``mu(z) + e`` with ``e`` a corner of ``+- beta sigma(z)``,
the corner that pushes the image furthest out of the predicted set. Every premise-
consistent truth (a function of the GP's RKHS ball inside the band, a posterior sample
that stays in the band, ...) maps ``z`` into the box ``h + mu +- beta sigma``; the gauge of
an ellipsoid or zonotope is convex, so its maximum over that box is at a corner. No
image of the worst corner outside the set means no image of any consistent truth outside
it, at that sample.

Tight cases. :class:`TightGuaranteedModel` is a residual model with the GP's interface
(``casadi_function``, ``parameter_vector`` ending with packed constants, ``terms``) whose
mean and std *attain* the bounds at the linearisation point ``a0``:

- ``sigma_j(z) = s0_j + ||R_s,j dz||_e + ||R_l,j dz||_e`` (``||v||_e = sqrt(||v||^2 + e^2)
  - e``, 1-Lipschitz in ``v``), so (a) holds everywhere and is attained from ``a0``;
- ``mode="first"``: ``f_s,j = C_j / 2 ||D_j dz||^2``, Hessian ``C_j D_j^T D_j``: (b) holds
  with equality everywhere;
- ``mode="zeroth"``: ``f_s,j = N_j phi(||D_j dz||_e)`` with ``phi = increment_factor``;
  ``phi(||D (x - y)||)`` is the RKHS distance of two kernel sections, a metric, and
  ``phi`` is increasing and subadditive, so ``|f_s(z + d) - f_s(z)| <= N phi(||D d||)``:
  (c) holds everywhere and is attained from ``a0``;
- the linear part's gradient (d) is ``lin_j``.

With ``weights="first"`` a predictor uses (a), (b), (d) only, with ``"zeroth"`` (a), (c),
(d) only; the constant not used is set to a large value (it does not bound that mode's
``f_s`` and is multiplied by a zero weight).
"""

from __future__ import annotations

import functools
import itertools
from dataclasses import dataclass
from typing import Callable

import casadi as ca
import numpy as np
from numpy.typing import NDArray

import safempc as sm
from safempc.models.dynamics import NonlinearModel
from safempc.models.gp_export import STD_EPS
from safempc.models.gp_bounds import GuaranteedConstants, ConstantsLayout, \
    casadi_increment_factor, increment_factor, pack_constants
from safempc.models.guaranteed_residual import GuaranteedResidual, GuaranteedTerms
from safempc.zonotope import Zonotope

#: Smoothing of the norms inside the tight model (keeps its Jacobian finite at ``a0``).
NORM_EPS = 1e-12


def smooth_norm(V: NDArray) -> NDArray:
    """``sqrt(||v||^2 + e^2) - e`` per row: ``<= ||v||``, 1-Lipschitz."""
    return np.sqrt(np.sum(V * V, axis=-1) + NORM_EPS ** 2) - NORM_EPS


def _casadi_smooth_norm(v: ca.SX) -> ca.SX:
    return ca.sqrt(ca.sumsqr(v) + NORM_EPS ** 2) - NORM_EPS


class TightGuaranteedModel:
    """A residual model with guaranteed terms that attain their bounds (module docstring).

    Parameters
    ----------
    centre : ndarray, shape (n_z,)
        ``a0``, where every bound is attained.
    std_stationary, std_linear, curvature_metric : ndarray, shape (n_x, n_z, n_z)
    mean_curvature, stationary_norm, s0 : ndarray, shape (n_x,)
    linear_gradient : ndarray, shape (n_x, n_z)
    mode : {"first", "zeroth", "none"}
        Which stationary mean (``"none"``: ``f_s = 0``).
    kernel : {"matern52", "rbf"}
    """

    def __init__(self, centre, std_stationary, std_linear, curvature_metric, mean_curvature,
                 stationary_norm, s0, linear_gradient, mode: str = "first",
                 kernel: str = "matern52") -> None:
        self.a0 = np.asarray(centre, float)
        self.R_s, self.R_l = np.asarray(std_stationary, float), np.asarray(std_linear, float)
        self.D = np.asarray(curvature_metric, float)
        self.C, self.N = np.asarray(mean_curvature, float), np.asarray(stationary_norm, float)
        self.s0, self.lin = np.asarray(s0, float), np.asarray(linear_gradient, float)
        self.mode, self.kernel = mode, kernel
        self.n_outputs, self.n_inputs = self.lin.shape
        self.constants = GuaranteedConstants(self.R_s, self.R_l, self.D, self.C, self.N,
                                             kernel, self.lin)
        self._layout = ConstantsLayout(self.n_outputs, self.n_inputs)
        self._theta = np.concatenate([[0.0], pack_constants(self.constants)])
        z = ca.SX.sym("z", self.n_inputs)
        theta = ca.SX.sym("theta", self._theta.size)
        dz = z - ca.DM(self.a0)
        means, stds = [], []
        for j in range(self.n_outputs):
            r = _casadi_smooth_norm(ca.mtimes(ca.DM(self.D[j]), dz))
            if mode == "first":
                f_s = 0.5 * self.C[j] * ca.sumsqr(ca.mtimes(ca.DM(self.D[j]), dz))
            elif mode == "zeroth":
                f_s = self.N[j] * casadi_increment_factor(kernel, r)
            else:
                f_s = ca.SX(0.0)
            means.append(ca.dot(ca.DM(self.lin[j]), z) + f_s + 0.0 * theta[0])
            stds.append(self.s0[j] + _casadi_smooth_norm(ca.mtimes(ca.DM(self.R_s[j]), dz))
                        + _casadi_smooth_norm(ca.mtimes(ca.DM(self.R_l[j]), dz)))
        mean = ca.vertcat(*means)
        self._function = ca.Function("tight_guaranteed", [z, theta],
                                     [mean, ca.vertcat(*stds), ca.jacobian(mean, z)],
                                     ["z", "theta"], ["mean", "std", "mean_jacobian"])

    # ResidualModel protocol ---------------------------------------------------------------
    @property
    def n_parameters(self) -> int:
        return int(self._theta.size)

    def casadi_function(self) -> ca.Function:
        return self._function

    def parameter_vector(self) -> NDArray[np.float64]:
        return self._theta.copy()

    def terms(self) -> GuaranteedTerms:
        return GuaranteedTerms(1, self._layout, self.kernel)

    # NumPy evaluation --------------------------------------------------------------------
    def predict_std(self, Z: NDArray) -> tuple[NDArray, NDArray]:
        """Mean and std at ``Z`` (N, n_z), each (N, n_x)."""
        dz = Z - self.a0
        mean = Z @ self.lin.T
        std = np.empty_like(mean)
        for j in range(self.n_outputs):
            y = dz @ self.D[j].T
            if self.mode == "first":
                mean[:, j] += 0.5 * self.C[j] * np.sum(y * y, axis=1)
            elif self.mode == "zeroth":
                mean[:, j] += self.N[j] * increment_factor(self.kernel, smooth_norm(y))
            std[:, j] = (self.s0[j] + smooth_norm(dz @ self.R_s[j].T)
                         + smooth_norm(dz @ self.R_l[j].T))
        return mean, std


@dataclass
class Band:
    """A prior and a residual model: the truth is ``h + mu + e``, ``|e| <= beta sigma``.

    ``h(X, U)`` and ``band(Z) -> (mu, sigma)`` are batched NumPy functions, (N, .) each.
    """

    prior: object
    model: object
    h: Callable[[NDArray, NDArray], NDArray]
    band: Callable[[NDArray], tuple[NDArray, NDArray]]
    beta: float = 2.0

    @property
    def n_x(self) -> int:
        return self.prior.n_x

    @property
    def n_u(self) -> int:
        return self.prior.n_u

    def nominal(self, X: NDArray, U: NDArray) -> tuple[NDArray, NDArray]:
        """``h + mu`` and the half-widths ``beta sigma``, (N, n_x) each."""
        mean, std = self.band(np.hstack([X, U]))
        return self.h(X, U) + mean, self.beta * std


# --- worst corners ---------------------------------------------------------------------------
def worst_in_ellipsoid(nominal: NDArray, half: NDArray, p: NDArray, Q: NDArray
                       ) -> tuple[NDArray, NDArray]:
    """The corner images with the largest ``(y - p)^T Q^{-1} (y - p)`` and that value."""
    Qinv = np.linalg.inv(Q)
    best, best_dist = nominal.copy(), np.full(nominal.shape[0], -np.inf)
    for signs in itertools.product((-1.0, 1.0), repeat=nominal.shape[1]):
        Y = nominal + half * np.array(signs)
        dist = np.einsum("ni,ij,nj->n", Y - p, Qinv, Y - p)
        better = ~(dist <= best_dist)             # NaN counts as worse
        best[better], best_dist[better] = Y[better], dist[better]
    return best, best_dist


def worst_in_zonotope(nominal: NDArray, half: NDArray, c: NDArray, G: NDArray,
                      normals: NDArray | None = None) -> tuple[NDArray, NDArray]:
    """The corner images with the largest gauge in ``Z(c, G)`` and that gauge, from the
    facet normals ``D``: ``max_f (|d_f^T (n - c)| + |d_f|^T half) / sum_i |d_f^T g_i|``."""
    D = Zonotope(c, G).facet_normals() if normals is None else normals
    spread = np.abs(D @ G).sum(axis=1)
    best = np.empty(nominal.shape[0], dtype=int)
    gauge, sign = np.empty(nominal.shape[0]), np.empty(nominal.shape[0])
    chunk = max(1, 2 ** 21 // D.shape[0])
    for i in range(0, nominal.shape[0], chunk):
        part = slice(i, i + chunk)
        offset = (nominal[part] - c) @ D.T
        with np.errstate(divide="ignore", invalid="ignore"):
            score = (np.abs(offset) + half[part] @ np.abs(D).T) / spread
        score = np.where(np.isnan(score), np.inf, score)
        best[part] = np.argmax(score, axis=1)
        rows = np.arange(offset.shape[0])
        gauge[part] = score[rows, best[part]]
        sign[part] = np.where(offset[rows, best[part]] >= 0, 1.0, -1.0)
    return nominal + sign[:, None] * np.sign(D[best]) * half, gauge


# --- start points ----------------------------------------------------------------------------
def ellipsoid_points(p: NDArray, Q: NDArray, K: NDArray, factors: list[NDArray],
                     n_samples: int, rng: np.random.Generator) -> NDArray:
    """Boundary points, interior points, and boundary points aimed where each factor ``F``
    (n, n_z) reaches furthest, ``max ||F S (x - p)||`` with ``S = [I; K]``, and at pairs of
    those directions, with small caps of random boundary points around them."""
    n_x = p.size
    values, vectors = np.linalg.eigh(Q)
    root = vectors * np.sqrt(np.maximum(values, 0.0))
    S = np.vstack([np.eye(n_x), K])
    aims = [np.linalg.eigh(root.T @ S.T @ F.T @ F @ S @ root)[1][:, -1] for F in factors]
    aims = np.array(aims + [aims[i] + aims[j] for i in range(len(aims))
                            for j in range(i + 1, min(len(aims), i + 3))])
    aims = np.vstack([aims, -aims])
    caps = aims[rng.integers(0, aims.shape[0], n_samples // 3)] \
        + 0.05 * rng.standard_normal((n_samples // 3, n_x))
    on = np.vstack([rng.standard_normal((n_samples, n_x)), aims, caps])
    on /= np.maximum(np.linalg.norm(on, axis=1, keepdims=True), 1e-300)
    inner = rng.standard_normal((n_samples // 3, n_x))
    inner *= rng.uniform(size=(inner.shape[0], 1)) ** (1.0 / n_x) \
        / np.linalg.norm(inner, axis=1, keepdims=True)
    return p + np.vstack([on, inner]) @ root.T


def zonotope_points(p: NDArray, G: NDArray, K: NDArray, factors: list[NDArray],
                    n_samples: int, rng: np.random.Generator) -> NDArray:
    """Random vertices, vertices aimed along random directions of every ``F S G``
    (``xi = sign(v^T F S G)`` maximises ``v^T F S G xi``), the all-ones pattern and its
    negation, and interior points of ``Z(p, G)``."""
    n_x, m = G.shape
    S = np.vstack([np.eye(n_x), K])
    xi = [rng.choice([-1.0, 1.0], size=(n_samples, m)), np.ones((1, m)), -np.ones((1, m))]
    per = max(1, n_samples // (3 * len(factors)))
    for F in factors:
        Y = F @ S @ G
        v = rng.standard_normal((per, Y.shape[0]))
        xi.append(np.sign(v @ Y + 1e-9 * rng.standard_normal((per, m))))
    xi.append(rng.uniform(-1.0, 1.0, size=(n_samples // 3, m)))
    return p + np.vstack(xi) @ G.T


# --- GP bands -----------------------------------------------------------------------------------
def euler_pendulum_prior(plant) -> tuple[NonlinearModel, Callable[[NDArray, NDArray], NDArray]]:
    """The pendulum's prior parameters in an explicit Euler step, kept nonlinear:
    ``h = (x0 + dt x1, x1 + dt (g / l sin x0 + u / (m l^2)))``. Its only curvature is
    ``-dt g / l sin(x0)`` in the (x0, x0) entry of output 1's Hessian, so the gradient
    Lipschitz constants are ``(0, dt g / l)``, attained at ``x0 = +-pi / 2``."""
    p, dt = plant.prior_parameters, plant.dt
    a, b = p.gravity / p.length, 1.0 / (p.mass * p.length ** 2)

    def symbolic(x, u):
        return ca.vertcat(x[0] + dt * x[1], x[1] + dt * (a * ca.sin(x[0]) + b * u[0]))

    def numeric(X, U):
        return np.column_stack([X[:, 0] + dt * X[:, 1],
                                X[:, 1] + dt * (a * np.sin(X[:, 0]) + b * U[:, 0])])

    return NonlinearModel(symbolic, 2, 1, [0.0, dt * a]), numeric


def gp_band(plant, prior, h, half_widths, n_points: int, kernel: str, linear: bool,
            seed: int, beta: float = 2.0) -> Band:
    """A GP fitted to noisy transitions of ``plant`` from the box ``+- half_widths``,
    residuals w.r.t. ``h``; its band is the exported ``mu +- beta sigma``."""
    rng = np.random.default_rng(seed)
    Z = rng.uniform(-1.0, 1.0, size=(n_points, half_widths.size)) * half_widths
    X, U = Z[:, :plant.n_x], Z[:, plant.n_x:]
    Y = plant.step(X, U, rng) - h(X, U)
    gp = sm.GPResidualModel(kernel=kernel, linear=linear, n_iterations=25).fit(Z, Y)
    model = GuaranteedResidual(gp)
    floor = gp.hyperparameters_.target_scale ** 2 * STD_EPS

    def band(Zq: NDArray) -> tuple[NDArray, NDArray]:
        mean, variance = gp.predict(Zq)
        return mean, np.sqrt(variance + floor)

    return Band(prior, model, h, band, beta)


@functools.lru_cache(maxsize=None)
def pendulum_band(kernel: str, linear: bool) -> Band:
    """The pendulum with its nonlinear Euler prior, angles up to +-1.6 rad."""
    plant = sm.InvertedPendulum()
    prior, h = euler_pendulum_prior(plant)
    return gp_band(plant, prior, h, np.array([1.6, 1.5, 1.0]), 40, kernel, linear, seed=3)


@functools.lru_cache(maxsize=None)
def cartpole_band() -> Band:
    """The cart-pole with its linear prior (Matern-5/2 plus linear kernel)."""
    plant = sm.CartPole()
    prior = plant.prior()
    h = lambda X, U: prior(X, U)  # noqa: E731
    half = np.concatenate([0.4 * np.ones(plant.n_x), plant.input_upper])
    return gp_band(plant, prior, h, half, 40, "matern52", True, seed=5)


def aiming_factors(model) -> list[NDArray]:
    """The identity (Euclidean reach) and every non-zero factor of the constants."""
    constants = model.gp.guaranteed_constants() if hasattr(model, "gp") else model.constants
    n_z = constants.n_inputs
    factors = [np.eye(n_z)]
    for name in ("curvature_metric", "std_stationary", "std_linear"):
        factors += [F for F in getattr(constants, name) if np.abs(F).max() > 0]
    return factors


def step_escapes(band: Band, tube, p: NDArray, S: NDArray, K: NDArray,  # type: ignore[no-untyped-def]
                 k: NDArray, factors: list[NDArray], n_samples: int,
                 rng: np.random.Generator, rtol: float) -> tuple[int, int, float]:
    """Escapes, samples and the largest gauge of one step of ``tube`` (either predictor)
    from ``(p, S)`` (S: the ellipsoid's Q or the zonotope's G) under ``u = K (x - p) + k``:
    start points aimed along ``factors`` (see the point samplers), each image the worst
    corner of the band; an image with gauge above ``1 + rtol`` or NaN is an escape."""
    c_next, S_next = tube.propagate(p, S, K, k)
    zonotope = isinstance(tube, sm.ZonotopePredictor)
    points = zonotope_points if zonotope else ellipsoid_points
    X = points(p, S, K, factors, n_samples, rng)
    U = (X - p) @ K.T + k
    nominal, half = band.nominal(X, U)
    worst = worst_in_zonotope if zonotope else worst_in_ellipsoid
    _, gauge = worst(nominal, half, c_next, S_next)
    return int(np.sum(~(gauge <= 1.0 + rtol))), X.shape[0], float(np.nanmax(gauge))
