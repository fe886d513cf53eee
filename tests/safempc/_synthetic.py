"""Test-only systems with exactly known error bounds, and the adversarial true system.

The residual model has real curvature and a non-constant standard deviation::

    mean_j(z) = a_j sin(w_j^T z) + q_j / 2 ||z - c||^2 + m_j^T z
    std_j(z)  = s0_j + s1_j sin(v_j^T z)^2

with exact global Lipschitz constants, computed in closed form:

- Hessian of mean_j is ``-a_j sin(w_j^T z) w_j w_j^T + q_j I``; its operator norm has
  supremum ``|q_j| + |a_j| ||w_j||^2`` (reached where ``sin = -sign(a_j q_j)``), which is
  the Lipschitz constant of ``grad mean_j``;
- ``grad std_j = s1_j sin(2 v_j^T z) v_j`` has supremum norm ``s1_j ||v_j||``.

The sine prior ``h(z) = A x + B u + b * sin(R z)`` has gradient-Lipschitz constants
``|b_j| ||R_j||^2`` for the same reason. Amplitudes ``a`` enter through ``theta``.

The *true* system is ``x+ = h(x, u) + mean(x, u) + e`` with ``e`` a corner of the box
``+- beta std(x, u)`` chosen per sample to push the image furthest out of the predicted
ellipsoid; a legal truth under ``|g - mean| <= beta std``.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from typing import Callable

import casadi as ca
import numpy as np
import scipy.linalg
from numpy.typing import NDArray

from safempc.models.dynamics import LinearModel, NonlinearModel, PriorModel
from safempc.models.residual import LipschitzConstants


class SyntheticResidual:
    """A smooth residual model with known Lipschitz constants (implements ResidualModel)."""

    def __init__(self, n_x: int, n_u: int, rng: np.random.Generator, *,
                 amplitude: float = 0.3, frequency: float = 1.0, curvature: float = 0.2,
                 linear: float = 0.1, s0: float = 0.02, s1: float = 0.02,
                 std_frequency: float = 1.0, centre: NDArray | None = None) -> None:
        n_z = n_x + n_u
        self._n_x, self._n_z = n_x, n_z
        self.a = amplitude * rng.uniform(0.5, 1.0, n_x) * rng.choice([-1.0, 1.0], n_x)
        self.W = frequency * rng.standard_normal((n_x, n_z)) / np.sqrt(n_z)
        self.q = curvature * rng.uniform(0.5, 1.0, n_x) * rng.choice([-1.0, 1.0], n_x)
        self.c = rng.standard_normal(n_z) if centre is None else np.asarray(centre, float)
        self.M = linear * rng.standard_normal((n_x, n_z))
        self.s0 = s0 * rng.uniform(0.5, 1.5, n_x)
        self.s1 = s1 * rng.uniform(0.5, 1.5, n_x)
        self.V = std_frequency * rng.standard_normal((n_x, n_z)) / np.sqrt(n_z)
        #: Metrics the tests state the constants in (used to aim the adversarial samples).
        self.lipschitz_metric: NDArray | None = None
        self.build()

    def build(self) -> None:
        """(Re)build the CasADi function from the current coefficients."""
        z = ca.SX.sym("z", self._n_z)
        n_x = self._n_x
        theta = ca.SX.sym("theta", n_x)
        mean = self._mean_expr(z, theta)
        std = ca.DM(self.s0) + ca.DM(self.s1) * ca.sin(ca.mtimes(ca.DM(self.V), z)) ** 2
        self._function = ca.Function("synthetic", [z, theta],
                                     [mean, std, ca.jacobian(mean, z)])

    def _mean_expr(self, z: ca.SX, theta: ca.SX) -> ca.SX:
        dz = z - ca.DM(self.c)
        return (theta * ca.sin(ca.mtimes(ca.DM(self.W), z))
                + 0.5 * ca.DM(self.q) * ca.dot(dz, dz) + ca.mtimes(ca.DM(self.M), z))

    # ResidualModel protocol ------------------------------------------------------------
    @property
    def n_inputs(self) -> int:
        return self._n_z

    @property
    def n_outputs(self) -> int:
        return self._n_x

    @property
    def n_parameters(self) -> int:
        return self._n_x

    def casadi_function(self) -> ca.Function:
        return self._function

    def parameter_vector(self) -> NDArray[np.float64]:
        return self.a.copy()

    # exact constants and NumPy evaluation ------------------------------------------------
    def lipschitz(self, metric: NDArray | None = None) -> LipschitzConstants:
        """Exact global Lipschitz constants of std and grad mean.

        In the Euclidean norm by default; with positive definite metrics ``M_j`` (shape
        (n_x, n_z, n_z)) in ``||.||_j``: the dual norm ``s1_j ||v_j||_{M_j^-1}`` of the std
        gradient, and for the Hessian the supremum of ``|delta^T H delta| / delta^T M_j delta``,
        ``|a_j| w_j^T M_j^-1 w_j + |q_j| lambda_max(M_j^-1)``.
        """
        if metric is None:
            return LipschitzConstants(
                std=self.s1 * np.linalg.norm(self.V, axis=1),
                mean_gradient=np.abs(self.q) + np.abs(self.a) * np.sum(self.W ** 2, axis=1))
        inverse = np.linalg.inv(metric)
        dual = lambda j, v: float(np.sqrt(v @ inverse[j] @ v))  # noqa: E731
        n_x = self._n_x
        return LipschitzConstants(
            std=np.array([self.s1[j] * dual(j, self.V[j]) for j in range(n_x)]),
            mean_gradient=np.array([abs(self.a[j]) * dual(j, self.W[j]) ** 2
                                    + abs(self.q[j]) * np.linalg.eigvalsh(inverse[j]).max()
                                    for j in range(n_x)]),
            metric=metric)

    def mean(self, Z: NDArray) -> NDArray:
        """Mean at points Z, shape (N, n_z) -> (N, n_x)."""
        dz = Z - self.c
        return (self.a * np.sin(Z @ self.W.T) + 0.5 * self.q * np.sum(dz ** 2, axis=1)[:, None]
                + Z @ self.M.T)

    def std(self, Z: NDArray) -> NDArray:
        """Standard deviation at points Z, shape (N, n_z) -> (N, n_x)."""
        return self.s0 + self.s1 * np.sin(Z @ self.V.T) ** 2


@dataclass
class System:
    """A prior (CasADi and NumPy) and a synthetic residual; the truth is adversarial."""

    prior: PriorModel
    h: Callable[[NDArray, NDArray], NDArray]
    residual: SyntheticResidual
    beta: float

    @property
    def n_x(self) -> int:
        return self.prior.n_x

    @property
    def n_u(self) -> int:
        return self.prior.n_u

    @property
    def model(self) -> SyntheticResidual:
        """The residual model (the name :class:`_guaranteed.Band` uses)."""
        return self.residual

    def nominal(self, X: NDArray, U: NDArray) -> tuple[NDArray, NDArray]:
        """``h + mean`` and the error half-widths ``beta std``, each (N, n_x)."""
        Z = np.hstack([X, U])
        return self.h(X, U) + self.residual.mean(Z), self.beta * self.residual.std(Z)

    def adversarial_step(self, X: NDArray, U: NDArray, centre: NDArray, shape: NDArray,
                         noise: NDArray | None = None) -> NDArray:
        """True next states with the box corner (and noise) pushing furthest out of
        ``E(centre, shape)``, shape (N, n_x)."""
        nominal, half = self.nominal(X, U)
        Qinv = np.linalg.inv(shape)
        best = nominal.copy()
        best_dist = np.full(X.shape[0], -np.inf)
        for signs in itertools.product((-1.0, 1.0), repeat=self.n_x):
            Y = nominal + half * np.array(signs)
            if noise is not None:
                Y = Y + _support_push(Y - centre, Qinv, noise)
            dist = np.einsum("ni,ij,nj->n", Y - centre, Qinv, Y - centre)
            better = dist > best_dist
            best[better], best_dist[better] = Y[better], dist[better]
        return best


def _support_push(offset: NDArray, Qinv: NDArray, noise: NDArray) -> NDArray:
    """Noise on the boundary of E(0, W) in the direction that increases the distance most
    to first order: ``w = W g / sqrt(g^T W g)``, ``g = Q^{-1} offset``."""
    g = offset @ Qinv
    Wg = g @ noise
    return Wg / np.sqrt(np.maximum(np.sum(Wg * g, axis=1), 1e-300))[:, None]


def normalized_distance(Y: NDArray, centre: NDArray, shape: NDArray) -> NDArray:
    """``(y - p)^T Q^{-1} (y - p)`` per row."""
    offset = Y - centre
    return np.einsum("ni,ni->n", offset, np.linalg.solve(shape, offset.T).T)


def _state_matrix(n_x: int, rng: np.random.Generator, stable: bool) -> NDArray:
    """``I + 0.3 N`` (often unstable, strongly non-normal in closed loop) or the nearly
    normal, stable ``0.85 I + 0.05 N`` used for long tubes."""
    if stable:
        return 0.85 * np.eye(n_x) + 0.05 * rng.standard_normal((n_x, n_x))
    return np.eye(n_x) + 0.3 * rng.standard_normal((n_x, n_x))


def linear_system(n_x: int, n_u: int, rng: np.random.Generator, beta: float = 2.0,
                  stable: bool = False, **residual_options: float) -> System:
    """A random linear prior with a synthetic residual."""
    A = _state_matrix(n_x, rng, stable)
    B = rng.standard_normal((n_x, n_u))
    prior = LinearModel(A, B)
    return System(prior, lambda X, U: X @ A.T + U @ B.T,
                  SyntheticResidual(n_x, n_u, rng, **residual_options), beta)


def sine_system(n_x: int, n_u: int, rng: np.random.Generator, beta: float = 2.0,
                prior_amplitude: float = 0.3, stable: bool = False,
                **residual_options: float) -> System:
    """A nonlinear prior ``A x + B u + b sin(R z)`` with exact gradient-Lipschitz constants."""
    A = _state_matrix(n_x, rng, stable)
    B = rng.standard_normal((n_x, n_u))
    b = prior_amplitude * rng.uniform(0.5, 1.0, n_x)
    R = rng.standard_normal((n_x, n_x + n_u)) / np.sqrt(n_x + n_u)

    def symbolic(x: ca.SX, u: ca.SX) -> ca.SX:
        z = ca.vertcat(x, u)
        return (ca.mtimes(ca.DM(A), x) + ca.mtimes(ca.DM(B), u)
                + ca.DM(b) * ca.sin(ca.mtimes(ca.DM(R), z)))

    def numeric(X: NDArray, U: NDArray) -> NDArray:
        return X @ A.T + U @ B.T + b * np.sin(np.hstack([X, U]) @ R.T)

    prior = NonlinearModel(symbolic, n_x, n_u, np.abs(b) * np.sum(R ** 2, axis=1))
    return System(prior, numeric, SyntheticResidual(n_x, n_u, rng, **residual_options), beta)


#: The one-step families of the soundness suites (both tubes), built from a seeded rng.
SYSTEMS: dict[str, Callable[[np.random.Generator], System]] = {
    "linear-2x1": lambda rng: linear_system(2, 1, rng),
    "linear-3x2": lambda rng: linear_system(3, 2, rng, curvature=0.5, s1=0.05),
    "sine-2x1": lambda rng: sine_system(2, 1, rng, prior_amplitude=0.5),
    "sine-3x1": lambda rng: sine_system(3, 1, rng, amplitude=0.6, frequency=2.0),
    "sine-4x2": lambda rng: sine_system(4, 2, rng, curvature=0.4, std_frequency=3.0),
}

#: Long tubes: stable, nearly normal state matrices and the origin an equilibrium of
#: h + mean (quadratic centred at 0). The remainder grows with l^2, so a nominal that
#: drifts away or a strongly non-normal closed loop makes tubes explode doubly
#: exponentially within ten steps and the containment check vacuous.
TRAJECTORY_SYSTEMS: dict[str, Callable[[np.random.Generator], System]] = {
    "linear-2x1": lambda rng: linear_system(2, 1, rng, stable=True, centre=np.zeros(3)),
    "linear-3x2": lambda rng: linear_system(3, 2, rng, stable=True, s1=0.05,
                                            centre=np.zeros(5)),
    "sine-2x1": lambda rng: sine_system(2, 1, rng, stable=True, centre=np.zeros(3)),
    "sine-3x1": lambda rng: sine_system(3, 1, rng, stable=True, prior_amplitude=0.15,
                                        amplitude=0.15, curvature=0.1, centre=np.zeros(4)),
    "sine-4x2": lambda rng: sine_system(4, 2, rng, stable=True, prior_amplitude=0.15,
                                        amplitude=0.15, curvature=0.1, std_frequency=3.0,
                                        centre=np.zeros(6)),
}


def anisotropic_metrics(system: System, rng: np.random.Generator) -> NDArray:
    """Per output a random positive definite metric with eigenvalues spread over 1e-2..1e2,
    shape (n_x, n_x + n_u, n_x + n_u)."""
    n_z = system.n_x + system.n_u
    metrics = []
    for _ in range(system.n_x):
        basis = np.linalg.qr(rng.standard_normal((n_z, n_z)))[0]
        metrics.append(basis @ np.diag(10.0 ** rng.uniform(-2, 2, n_z)) @ basis.T)
    return np.array(metrics)


def linearised_lqr_gain(system, p: NDArray, k: NDArray) -> NDArray:  # type: ignore[no-untyped-def]
    """LQR gain (Q = I, R = I) of the linearisation of ``h + mean`` at ``(p, k)``, shape
    (n_u, n_x), for a :class:`System` or any object with ``prior`` and ``model`` (a
    residual model with ``casadi_function`` and ``parameter_vector``)."""
    prior, model = system.prior, system.model
    A, B = prior.jacobians(p, k)
    J = np.asarray(model.casadi_function()(np.concatenate([p, k]),
                                           model.parameter_vector())[2])
    n_x, n_u = prior.n_x, prior.n_u
    A, B = A + J[:, :n_x], B + J[:, n_x:]
    P = scipy.linalg.solve_discrete_are(A, B, np.eye(n_x), np.eye(n_u))
    return -np.linalg.solve(np.eye(n_u) + B.T @ P @ B, B.T @ P @ A)
