"""The zonotope (generator) multi-step predictor: tubes ``R_t = Z(c_t, G_t)`` (DESIGN 7).

The same prediction steps as :class:`safempc.predictor.EllipsoidalPredictor`, with each set
kept as a centre and a generator matrix, so that the linear map and the sum with the
remainder box are exact. From a point ``x_0`` under ``u_0``::

    R_1 = Z(h(x_0, u_0) + mu(x_0, u_0), diag(beta sigma(x_0, u_0)))      [+ noise]

(the box itself: no ``sqrt(n)`` inflation). From ``R = Z(p, G)`` under
``u = K (x - p) + k``, linearised at ``a = (p, k)``::

    c+ = h(a) + mu(a)
    A  = (A_h + A_mu) + (B_h + B_mu) K
    R+ = Z(c+, [A G, diag(d)])                                           [+ noise]
    d_j = L_dh_j / 2 * l^2 + L_dmu_j / 2 * l_j^2 + beta (sigma_j(a) + L_sigma_j l_j)

Why it is sound: for ``x = p + G xi`` in ``R`` the input is ``u = K (x - p) + k``, so
``z - a = S G xi`` with ``S = [I; K]``. Taylor's theorem bounds the remainders of ``h_j``
and ``mu_j`` by ``L / 2 ||z - a||^2`` and the model's promise ``|g_j - mu_j| <= beta
sigma_j(z) <= beta (sigma_j(a) + L_sigma_j ||z - a||_j)``; the linear part ``A G xi`` is
kept exactly, so the true successor is ``c+ + A G xi + e`` with ``|e_j| <= d_j`` whenever
``l_j >= ||z - a||_j``.

Reach radius (:func:`reach_radius`). ``l_j`` must bound ``max_{xi in [-1, 1]^m}
||S G xi||_{M_j}`` (``M_j = I`` for Euclidean constants, and for the prior's ``l``). With
``R_j = M_j^(1/2)`` (symmetric root), ``||S G xi||_{M_j} = ||Y xi||_2`` for ``Y = R_j S G``,
and every coordinate satisfies ``|(Y xi)_r| <= w_r = sum_i |Y_ri|`` (interval hull), so

    l_j = ||w||_2 = || sum_i |R_j S g_i| ||_2

is a sound bound; it is exact when one sign vector attains every row's maximum (a box
with ``K = 0``). By the triangle inequality it never exceeds the triangle bound
``sum_i ||R_j S g_i||_2`` (also offered, ``reach_bound="triangle"``), so the minimum of the
two is always the interval-hull form. In the graph it is
``sqrt(sum_r (sum_i smooth_abs(Y_ri))^2 + eps)`` with :func:`safempc.zonotope.smooth_abs`:
both changes only increase it (safe side) and keep it differentiable.

Process noise bounded by ``E(0, W)`` is boxed soundly: ``|w_i| <= sqrt(W_ii)`` on that
ellipsoid, so ``diag(sqrt(W_ii))`` is appended as ``n_x`` generators every step.

Generators grow by ``n_x`` per step (``2 n_x`` with noise): ``m_t = t n_x`` (or ``2 t
n_x``); no order reduction is applied. The pieces (:func:`reach_radius`,
:func:`zonotope_remainder`, and the imported :func:`linear_generators`,
:func:`box_generators`) are looked up at graph-build time, so tests can replace them.
"""

from __future__ import annotations

from typing import Any, Mapping, Sequence

import casadi as ca
import numpy as np
from numpy.typing import ArrayLike, NDArray

from safempc.models._validation import as_matrix, as_vector, check_positive
from safempc.models.dynamics import PriorModel
from safempc.models.exceptions import ParameterError
from safempc.models.guaranteed_residual import GuaranteedTerms
from safempc.models.residual import LipschitzConstants, ResidualModel
from safempc.eigen_bounds import DEFAULT_EIGENVALUE_BOUND
from safempc.tube_predictor import Expr, TubePredictorBase, call_inline, casadi_matrix
from safempc.predictor import EPS_RADIUS
from safempc.zonotope import EPS_ABS, box_generators, linear_generators, smooth_abs

__all__ = ["ZonotopePredictor", "reach_radius", "triangle_reach_radius",
           "zonotope_remainder", "REACH_BOUNDS"]


def reach_radius(Y: Expr, eps: float = EPS_ABS) -> Expr:
    """``sqrt(||sum_i smooth_abs(y_i)||^2 + EPS_RADIUS) >= max_{|xi| <= 1} ||Y xi||_2``.

    Parameters
    ----------
    Y : shape (n_z, m)
        ``R S G``: the generators of ``z - a`` in the metric's coordinates.
    eps : float
        Of :func:`smooth_abs`.

    Returns
    -------
    scalar
    """
    if Y.shape[1] == 0:
        return ca.sqrt(ca.DM(EPS_RADIUS))
    w = ca.sum2(smooth_abs(Y, eps))
    return ca.sqrt(ca.sumsqr(w) + EPS_RADIUS)


def triangle_reach_radius(Y: Expr, eps: float = EPS_ABS) -> Expr:
    """The triangle bound ``sum_i sqrt(||y_i||^2 + eps^2)`` (never below :func:`reach_radius`
    up to the smoothing; for comparison)."""
    if Y.shape[1] == 0:
        return ca.sqrt(ca.DM(EPS_RADIUS))
    return ca.sum2(ca.sqrt(ca.sum1(Y * Y) + eps * eps))


#: Name -> function of the reach radius bound.
REACH_BOUNDS = {"box": "reach_radius", "triangle": "triangle_reach_radius"}


def zonotope_remainder(reach: Expr, reach_euclidean: Expr, sigma: Expr,
                       prior_curvature: Expr, mean_curvature: Expr, std_lipschitz: Expr,
                       beta: float | Expr) -> Expr:
    """Half-widths ``d`` of the remainder box, shape (n_x, 1).

    ``d = L_dh / 2 l^2 + L_dmu / 2 l_j^2 + beta (sigma + L_sigma l_j)``; every constant is
    an argument (numbers or CasADi symbols), so data-dependent constants can enter an NLP
    as parameters.

    Parameters
    ----------
    reach : shape (n_x, 1)
        ``l_j``, the reach in output j's metric (the Euclidean ``l`` without a metric).
    reach_euclidean : scalar
        ``l``, the Euclidean reach (for the prior's curvature).
    sigma : shape (n_x, 1)
    prior_curvature, mean_curvature, std_lipschitz : shape (n_x, 1)
        ``L_dh``, ``L_dmu``, ``L_sigma``.
    beta : float or scalar
    """
    return (0.5 * prior_curvature * reach_euclidean ** 2 + 0.5 * mean_curvature * reach ** 2
            + beta * (sigma + std_lipschitz * reach))


def _psd_root(matrix: NDArray[np.float64]) -> NDArray[np.float64]:
    values, vectors = np.linalg.eigh(matrix)
    return (vectors * np.sqrt(np.maximum(values, 0.0))) @ vectors.T


class ZonotopePredictor(TubePredictorBase):
    """Propagates zonotopic confidence sets of a prior plus a learned residual.

    Parameters
    ----------
    prior, model, lipschitz, beta
        As for :class:`safempc.predictor.EllipsoidalPredictor`.
    eigenvalue_bound : str, default ``"schatten8"``
        Validated and kept for a common signature; a zonotope needs no eigenvalue bound.
    noise_shape : array_like, shape (n_x, n_x), optional
        Shape of an ellipsoid ``E(0, W)`` bounding additive process noise; its bounding
        box ``+- sqrt(W_ii)`` is appended as generators every step.
    noise_box : array_like, shape (n_x,), optional
        Half-widths ``b`` of a box ``|w_i| <= b_i`` bounding the noise instead (not with
        ``noise_shape``); ``diag(b)`` is appended as generators every step, exactly
        (:func:`safempc.models.noise.gaussian_noise_bound` gives a box that is narrower
        than the bounding box of its ellipsoid at the same probability).
    reach_bound : {"box", "triangle"}, default ``"box"``
        The reach radius bound (module docstring); ``"box"`` is never larger.
    abs_eps : float, default EPS_ABS
        Smoothing of ``|.|`` in the reach radius (safe side).
    weights : {"auto", "first", "zeroth", "min"}, default "auto"
        With guaranteed constants: how the first- and zeroth-order mean terms combine
        (:mod:`safempc.guaranteed_remainder`).

    Raises
    ------
    DimensionError, ParameterError
        As for the ellipsoidal predictor; an unknown ``reach_bound``.
    """

    _rollout_name = "zonotope_tube"
    _set_name = "generators"

    def __init__(self, prior: PriorModel, model: ResidualModel,
                 lipschitz: LipschitzConstants | GuaranteedTerms,
                 beta: float, *, eigenvalue_bound: str = DEFAULT_EIGENVALUE_BOUND,
                 noise_shape: ArrayLike | None = None, reach_bound: str = "box",
                 abs_eps: float = EPS_ABS, weights: str = "auto",
                 noise_box: ArrayLike | None = None) -> None:
        lipschitz = self._setup(prior, model, lipschitz, beta, eigenvalue_bound, noise_shape,
                                weights, noise_box)
        n_x, n_u = self._n_x, self._n_u
        if reach_bound not in REACH_BOUNDS:
            raise ParameterError(f"reach_bound must be one of {sorted(REACH_BOUNDS)}, "
                                 f"got {reach_bound!r}")
        self._reach_bound = reach_bound
        self._abs_eps = check_positive(abs_eps, "abs_eps")
        self._noise_generators: ca.DM | None = None
        if self._noise_widths is not None:
            self._noise_generators = ca.DM(np.diag(self._noise_widths))
        mean_curvature = np.asarray(lipschitz.mean_gradient, dtype=float)
        # Output j's metric root R_j (None: Euclidean); None in the list: no terms at all.
        self._roots: list[ca.DM | None] | None = None
        if not lipschitz.is_euclidean:
            metric = lipschitz.metric_matrices(n_x + n_u)
            self._roots = [ca.DM(_psd_root(metric[j]))
                           if lipschitz.std[j] > 0 or mean_curvature[j] > 0 else None
                           for j in range(n_x)]
        self._constants = {
            "prior_curvature": ca.DM(np.asarray(prior.gradient_lipschitz, dtype=float)),
            "mean_curvature": ca.DM(mean_curvature),
            "std_lipschitz": ca.DM(np.asarray(lipschitz.std, dtype=float))}

    # properties ------------------------------------------------------------------------------
    @property
    def reach_bound(self) -> str:
        """Name of the reach radius bound."""
        return self._reach_bound

    def remainder_constants(self) -> dict[str, ca.DM]:
        """The constants the remainder uses, each (n_x, 1): ``prior_curvature``,
        ``mean_curvature``, ``std_lipschitz`` (the default of the ``constants`` argument)."""
        return dict(self._constants)

    def generators_per_step(self) -> int:
        """Generators added per step: ``n_x``, or ``2 n_x`` with process noise."""
        return self.n_x * (1 if self._noise_generators is None else 2)

    def generator_counts(self, horizon: int) -> list[int]:
        """``m_t`` of ``R_1..R_T``: ``t * generators_per_step()``."""
        return [t * self.generators_per_step() for t in range(1, int(horizon) + 1)]

    # graph building ----------------------------------------------------------------------------
    def _add_noise(self, G: Expr) -> Expr:
        return G if self._noise_generators is None else ca.horzcat(G, self._noise_generators)

    def _constants_of(self, constants: Mapping[str, Any] | None) -> dict[str, Expr]:
        merged: dict[str, Expr] = dict(self._constants)
        for name, value in (constants or {}).items():
            if name not in merged:
                raise ParameterError(f"constants has an unknown entry {name!r}; expected "
                                     f"{sorted(merged)}")
            merged[name] = casadi_matrix(value, f"constants[{name!r}]", self.n_x, 1,
                                         column=True)
        return merged

    def _box_set(self, half_widths: Expr) -> Expr:
        return box_generators(half_widths)

    def one_step(self, p: Expr, G: Expr, K: Expr, k: Expr, theta: Expr,
                 constants: Mapping[str, Any] | None = None) -> tuple[Expr, Expr]:
        """``R+`` from ``R = Z(p, G)`` under ``u = K (x - p) + k``.

        Parameters
        ----------
        p : shape (n_x, 1)
        G : shape (n_x, m)
        K : shape (n_u, n_x)
        k : shape (n_u, 1)
        theta : shape (n_parameters, 1)
        constants : mapping, optional
            Overrides of :meth:`remainder_constants` (numbers or CasADi columns).

        Returns
        -------
        c_next : shape (n_x, 1)
        G_next : shape (n_x, m + generators_per_step())
        """
        return self._step(p, G, K, k, theta, self._constants_of(constants))[:2]

    def _step(self, p: Expr, G: Expr, K: Expr, k: Expr, theta: Expr,
              constants: Mapping[str, Expr]) -> tuple[Expr, Expr, Expr]:
        p = casadi_matrix(p, "p", self.n_x, 1, column=True)
        G = casadi_matrix(G, "G", self.n_x, None)
        K = casadi_matrix(K, "K", self.n_u, self.n_x)
        k = casadi_matrix(k, "k", self.n_u, 1, column=True)
        theta = casadi_matrix(theta, "theta", self.n_parameters, 1, column=True)
        n_x = self.n_x
        h, A_h, B_h = call_inline(self._h, p, k)
        mean, std, jac = call_inline(self._residual, ca.vertcat(p, k), theta)
        if self._guaranteed is not None:
            SG = ca.vertcat(G, ca.mtimes(K, G))
            jac, d = self._guaranteed.apply(theta, jac, std, self._radius(SG),
                                            lambda F: self._radius(ca.mtimes(F, SG)))
        else:
            reach, euclidean = self._reach(G, K)
            d = zonotope_remainder(reach, euclidean, std, constants["prior_curvature"],
                                   constants["mean_curvature"], constants["std_lipschitz"],
                                   self._beta)
        A = (A_h + jac[:, :n_x]) + ca.mtimes(B_h + jac[:, n_x:], K)
        G_next = ca.horzcat(linear_generators(A, G), box_generators(d))
        return h + mean, self._add_noise(G_next), std

    def _radius(self, Y: Expr) -> Expr:
        bound = globals()[REACH_BOUNDS[self._reach_bound]]
        return bound(Y, self._abs_eps)

    def _reach(self, G: Expr, K: Expr) -> tuple[Expr, Expr]:
        """Reach radii ``l_j`` (n_x, 1) per output and the Euclidean ``l``."""
        SG = ca.vertcat(G, ca.mtimes(K, G))
        euclidean = self._radius(SG)
        if self._roots is None:
            return ca.repmat(euclidean, self.n_x, 1), euclidean
        zero = ca.DM.zeros(1, 1)
        radii = ca.vertcat(*(zero if root is None else self._radius(ca.mtimes(root, SG))
                             for root in self._roots))
        return radii, euclidean

    def rollout(self, x0: Expr, k: Expr, K: Sequence[Expr], theta: Expr,
                constants: Mapping[str, Any] | None = None
                ) -> tuple[list[Expr], list[Expr]]:
        """The tube ``R_1..R_T`` from the point ``x0``.

        Parameters
        ----------
        x0 : shape (n_x, 1)
        k : shape (n_u, T)
        K : sequence of T matrices, shape (n_u, n_x); ``K[0]`` unused.
        theta : shape (n_parameters, 1)
        constants : mapping, optional
            See :meth:`one_step`.

        Returns
        -------
        centres : list of T expressions, shape (n_x, 1)
        generators : list of T expressions, shape (n_x, m_t), see :meth:`generator_counts`
        """
        centres, generators, _ = self.rollout_with_std(x0, k, K, theta, constants)
        return centres, generators

    def rollout_with_std(self, x0: Expr, k: Expr, K: Sequence[Expr], theta: Expr,
                         constants: Mapping[str, Any] | None = None
                         ) -> tuple[list[Expr], list[Expr], list[Expr]]:
        """As :meth:`rollout`, plus the std at the linearisation points, (n_x, 1) each."""
        merged = self._constants_of(constants)
        return self._rollout_loop(
            x0, k, K, theta, lambda p, G, K_t, k_t: self._step(p, G, K_t, k_t, theta, merged))

    # numeric wrappers ------------------------------------------------------------------------
    def predict(self, x0: ArrayLike, k: ArrayLike, K: ArrayLike,
                theta: ArrayLike | None = None) -> tuple[NDArray[np.float64],
                                                         list[NDArray[np.float64]]]:
        """Validated numeric tube.

        Parameters
        ----------
        x0 : array_like, shape (n_x,)
        k : array_like, shape (n_u, T)
        K : array_like, shape (T, n_u, n_x) or (n_u, n_x T)
        theta : array_like, shape (n_parameters,), optional

        Returns
        -------
        centres : ndarray, shape (n_x, T)
        generators : list of T ndarrays, shape (n_x, m_t)
        """
        x0_, k_, K_ = self._rollout_arguments(x0, k, K)
        horizon = k_.shape[1]
        centres, stacked = self.rollout_function(horizon)(x0_, k_, K_, self._theta(theta))
        stacked = np.asarray(stacked)
        edges = np.cumsum([0] + self.generator_counts(horizon))
        return np.asarray(centres), [stacked[:, edges[t]:edges[t + 1]]
                                     for t in range(horizon)]

    def _numeric_step(self, p: ArrayLike, G: ArrayLike, K: ArrayLike, k: ArrayLike
                      ) -> tuple[NDArray[np.float64], ...]:
        return (as_vector(p, "p", self.n_x), as_matrix(G, "G", self.n_x),
                as_matrix(K, "K", self.n_u, self.n_x), as_vector(k, "k", self.n_u))

    def _numeric_reach(self, S: NDArray[np.float64], K: NDArray[np.float64]
                       ) -> tuple[NDArray[np.float64], float]:
        radii, euclidean = self._reach(ca.DM(S), ca.DM(K))
        reach = np.asarray(radii).ravel()
        if self._roots is not None:
            reach = np.where([root is None for root in self._roots], 0.0, reach)
        return reach, float(euclidean)

    def _remainder_constants(self) -> dict[str, NDArray[np.float64]]:
        return {name: np.asarray(value).ravel() for name, value in self._constants.items()}

    def __repr__(self) -> str:
        return (f"ZonotopePredictor(n_x={self.n_x}, n_u={self.n_u}, beta={self.beta}, "
                f"reach_bound={self.reach_bound!r})")
