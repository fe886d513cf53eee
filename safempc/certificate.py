"""A terminal safe set certified from the model: a level set of a Lyapunov function.

Chapter 4.2 of the method's source certifies a level set ``V(c) = {x : v(x) <= c}`` of a
Lyapunov function ``v`` as safe for a policy ``pi`` from the GP's confidence intervals on
a discretisation of the state space, with a Lipschitz margin for the states between the
grid points (Theorem 4, Lemma 22), and caps ``c`` by ``c_max``, the smallest value of
``v`` outside the state constraints (4.14). SafeMPC's terminal set needs exactly that: a
set inside ``X`` that the backup never leaves (Assumption 8, (5.9)-(5.10)). Here
``v(x) = x^T P x`` (default: the backup's LQR cost-to-go) and ``pi`` is the saturated
backup.

The check works in the norm ``||x||_P = sqrt(v(x))``. The state space is covered by box
cells; for a cell with centre ``x_c``, every ``x`` in it, ``a = (x, pi(x))`` and
``a_c = (x_c, pi(x_c))``::

    ||f(a)||_P <= ||m(a_c)||_P + max_{|e_j| <= beta sigma_j(a_c)} ||e||_P
                  + sqrt(lambda_max(P)) w + margin                          =: r_up
    ||x||_P    >= ||x_c||_P - kappa_P                                        =: r_low

with ``m = h + mu`` the prior plus the GP mean and ``|f_j - m_j| <= beta sigma_j`` per
output (the premise of the guarantee; the maximum of the convex ``||e||_P`` over the box
is taken exactly at its corners for n_x <= 12, beyond that by
``sqrt(lambda_max(P)) ||beta sigma||``), ``w`` a bound on the 2-norm of the process noise
(0 for the certainty-equivalent system, as in the source), ``kappa_P`` the largest
``||x - x_c||_P`` over the cell (exact, at its corners), and the Lipschitz margin
``||f(a) - f(a_c)||_P <= margin`` from a stated constant ``L``:

- ``lipschitz_metric="euclidean"`` (the source's premise): ``L`` bounds the Lipschitz
  constant of the true ``f(x, u)`` in the 2-norm of ``(x, u)``;
  ``margin = sqrt(lambda_max(P)) L sqrt(1 + L_pi^2) kappa``, ``kappa`` the cell's
  2-norm radius and ``L_pi = ||K||_2`` (saturation is 1-Lipschitz); ``sqrt(1 + L_pi^2)``
  is the exact norm of ``(I, L_pi)`` where the source has ``1 + L_pi``.
- ``lipschitz_metric="lyapunov"``: ``L`` bounds the Lipschitz constant of the true closed
  loop ``x -> f(x, pi(x))`` in the ``P``-norm; ``margin = L kappa_P``. Near 1 for a
  stabilising backup, where the Euclidean margin multiplies three large factors.

Both follow from the triangle inequality. ``V(c)`` is **positive invariant** under the
backup when every cell that meets it (``r_low <= sqrt(c)``) has ``r_up <= sqrt(c)``: each
``x`` in ``V(c)`` lies in such a cell, so ``||f(x)||_P <= sqrt(c)``; with ``c <= c_max``
it lies in ``X``: Assumption 8. The decrease condition (4.13) in this form,
``r_up < r_low``, is stronger; it cannot hold for a cell around the origin (there
``r_up > 0 >= r_low``), so it is reported, not required: the certificate gives a level
``c_0`` such that ``v`` decreases at every state of ``V(c) \\ V(c_0)``.

The level is found by stepping down from the top and bisecting on ``sqrt(c)`` (the
certified levels form an interval: near the origin the uncertainty does not fit, far out
the backup saturates): for each trial level, the cells that meet
it without mapping into it are split in ``2^n`` (refinement near the boundary) until none
is left (certified), or a cell's centre inside the level maps outside it, a cell reaches
the resolution limit or the budget ends (not certified).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from itertools import product
from typing import Protocol

import numpy as np
import scipy.linalg
from numpy.typing import ArrayLike, NDArray
from scipy.spatial import ConvexHull

from safempc.models._validation import as_matrix, check_nonnegative, \
    check_positive, check_symmetric_psd
from safempc.models.dynamics import PriorModel
from safempc.models.exceptions import DimensionError, ParameterError
from safempc.backup import LQRBackup
from safempc.ellipsoid import Ellipsoid
from safempc.certificate_grid import Cells, box_corners, box_norms, search_level
from safempc.polytope import Polytope

__all__ = ["SafeSetCertificate", "certify_safe_set", "largest_level_inside",
           "LIPSCHITZ_METRICS"]

#: The metrics of the stated Lipschitz constant (see the module docstring).
LIPSCHITZ_METRICS = ("euclidean", "lyapunov")

Array = NDArray[np.float64]


class PredictiveModel(Protocol):
    """What the certificate needs of the residual model: batched mean and variance."""

    def predict(self, Z: ArrayLike) -> tuple[Array, Array]: ...


@dataclass(frozen=True, eq=False)
class SafeSetCertificate:
    """The outcome of :func:`certify_safe_set`.

    Attributes
    ----------
    level : float
        The certified ``c``: ``V(c)`` is positive invariant under the backup and lies in
        the state constraints. 0 when nothing could be certified.
    c_max : float
        The largest level inside the state constraints (4.14); ``inf`` without them.
    search_level : float
        The largest level examined (``min(c_max, max_level)``).
    lyapunov : ndarray, shape (n_x, n_x)
        ``P`` of ``v(x) = x^T P x``.
    decrease_level : float
        A level ``c_0`` such that ``v`` decreases (4.13) at every state of
        ``V(level) \\ V(c_0)``; it may exceed ``level`` (then nothing is claimed).
    n_cells : int
        Cells (grid points) at which the model was evaluated, refinements included.
    smallest_radius : float
        The smallest cell radius ``kappa`` used.
    blocking_point : ndarray, shape (n_x,) or None
        Centre of the cell that stopped the level from growing (the first violating
        point), or None when ``level`` reached ``search_level``.
    seconds : float
        Wall time of the certification.
    steps : int, default 1
        ``k``: 1 for positive invariance (:func:`certify_safe_set`), ``k > 1`` for a
        ``k``-step recurrent set (:func:`safempc.certificate_kstep.certify_recurrent_set`).
    """

    level: float
    c_max: float
    search_level: float
    lyapunov: Array
    decrease_level: float
    n_cells: int
    smallest_radius: float
    blocking_point: Array | None
    seconds: float
    steps: int = 1

    @property
    def ellipsoid(self) -> Ellipsoid:
        """``V(level) = E(0, level P^{-1})`` as an :class:`Ellipsoid`.

        Raises
        ------
        ParameterError
            Nothing was certified (``level == 0``).
        """
        self._require_level()
        n = self.lyapunov.shape[0]
        shape = self.level * np.linalg.inv(self.lyapunov)
        return Ellipsoid(np.zeros(n), 0.5 * (shape + shape.T))

    def polytope(self, n_directions: int | None = None) -> Polytope:
        """A polytope inside ``V(level)``, usable as SafeMPC's ``safe_set``.

        The convex hull of points on the ellipsoid's boundary (inside it, since the
        ellipsoid is convex), at the images of unit directions in whitened coordinates:
        ``+-e_i`` and the normalised sign vectors (n_x <= 6), or ``n_directions``
        equally spaced angles in 2-D.

        Parameters
        ----------
        n_directions : int, optional
            2-D only: number of boundary points (default 16).

        Returns
        -------
        Polytope
        """
        self._require_level()
        n = self.lyapunov.shape[0]
        directions = _directions(n, n_directions)
        root = scipy.linalg.sqrtm(np.linalg.inv(self.lyapunov)).real
        points = np.sqrt(self.level) * directions @ root.T
        hull = ConvexHull(points)
        H, h = hull.equations[:, :-1], -hull.equations[:, -1]
        # Coplanar facets come out as repeated rows: keep one of each.
        rows = np.unique(np.round(np.column_stack([H, h]), 12), axis=0)
        return Polytope(rows[:, :-1], rows[:, -1])

    def _require_level(self) -> None:
        if self.level <= 0.0:
            raise ParameterError("no level set was certified (level == 0): more data, a "
                                 "smaller beta or a finer grid may help")


def _directions(n: int, n_directions: int | None) -> Array:
    if n == 1:
        return np.array([[1.0], [-1.0]])
    if n == 2:
        count = 16 if n_directions is None else int(n_directions)
        if count < 3:
            raise ParameterError(f"n_directions must be >= 3, got {n_directions}")
        angles = 2 * np.pi * np.arange(count) / count
        return np.column_stack([np.cos(angles), np.sin(angles)])
    if n_directions is not None:
        raise ParameterError("n_directions applies to 2-D sets only")
    if n > 6:
        raise ParameterError(f"polytope() supports n_x <= 6, got {n}")
    axes = np.vstack([np.eye(n), -np.eye(n)])
    signs = np.array(list(product((-1.0, 1.0), repeat=n))) / np.sqrt(n)
    return np.vstack([axes, signs])


def largest_level_inside(P: ArrayLike, state_constraints: Polytope | None) -> float:
    """``c_max`` of (4.14) for ``v(x) = x^T P x``: the largest level inside ``X``.

    ``E(0, c P^{-1})`` lies in ``{x : a^T x <= b}`` iff ``c a^T P^{-1} a <= b^2`` (4.40)
    and ``b >= 0``.

    Parameters
    ----------
    P : array_like, shape (n_x, n_x)
        Symmetric positive definite.
    state_constraints : Polytope or None

    Returns
    -------
    float
        ``inf`` without state constraints.

    Raises
    ------
    ParameterError
        The origin lies outside the state constraints.
    """
    P_ = check_symmetric_psd(as_matrix(P, "P"), "P", definite=True)
    if state_constraints is None:
        return float("inf")
    if np.any(state_constraints.h < 0):
        raise ParameterError("the origin must lie inside the state constraints")
    P_inv = np.linalg.inv(P_)
    spread = np.einsum("ij,jk,ik->i", state_constraints.H, P_inv, state_constraints.H)
    return float(np.min(state_constraints.h ** 2 / spread))


def certify_safe_set(prior: PriorModel, model: PredictiveModel, backup: LQRBackup,
                     beta: float, lipschitz: float, *,
                     lipschitz_metric: str = "euclidean",
                     state_constraints: Polytope | None = None, lyapunov: ArrayLike | None = None,
                     max_level: float | None = None, noise_radius: float = 0.0,
                     points_per_dim: int | None = None, max_cells: int = 400_000,
                     min_radius: float = 1e-6, batch: int = 20_000) -> SafeSetCertificate:
    """The largest level set ``V(c)``, ``c <= c_max``, certified safe for the backup.

    See the module docstring for the bound. Every number in it is an upper bound given
    the premises: the confidence intervals ``|g_j - mu_j| <= beta sigma_j`` hold and
    ``lipschitz`` bounds the stated Lipschitz constant of the true dynamics.

    Parameters
    ----------
    prior : PriorModel
        The known model ``h``.
    model : object with ``predict(Z) -> (mean, variance)``
        The residual model (e.g. :class:`GPResidualModel`), ``Z`` of shape (N, n_x + n_u),
        both outputs of shape (N, n_x).
    backup : LQRBackup
        The saturated linear backup ``pi``.
    beta : float
        Confidence scaling, > 0.
    lipschitz : float
        ``L`` >= 0, a Lipschitz constant of the true dynamics in ``lipschitz_metric``. A
        premise, as in Theorem 4.
    lipschitz_metric : {"euclidean", "lyapunov"}, default "euclidean"
        ``"euclidean"``: of ``f(x, u)`` in the 2-norm of ``(x, u)`` (the source's
        premise). ``"lyapunov"``: of the closed loop ``x -> f(x, pi(x))`` in the
        ``P``-norm.
    state_constraints : Polytope, optional
        ``X``; the level is capped by :func:`largest_level_inside`.
    lyapunov : array_like, shape (n_x, n_x), optional
        ``P``; default ``backup.cost_to_go``.
    max_level : float, optional
        Largest level to examine. Required without state constraints.
    noise_radius : float, default 0
        A bound on the 2-norm of the additive process noise (0: the certainty-equivalent
        system, as in the source).
    points_per_dim : int, optional
        Initial grid per dimension over the bounding box of ``V(search_level)`` (default:
        41 for n_x <= 2, 15 for 3, 9 for 4 and more).
    max_cells : int, default 400000
        Budget of model evaluations, refinements included.
    min_radius : float, default 1e-6
        Cells are not split below this 2-norm radius.
    batch : int, default 20000
        Cells evaluated per call of ``model.predict``.

    Returns
    -------
    SafeSetCertificate

    Raises
    ------
    DimensionError
        Dimensions of prior, backup, Lyapunov matrix or constraints disagree.
    ParameterError
        Bad numbers, an unknown metric, or no ``max_level`` without state constraints.
    """
    start = time.perf_counter()
    n_x, n_u = prior.n_x, prior.n_u
    if backup.n_x != n_x or backup.n_u != n_u:
        raise DimensionError(f"backup must have n_x = {n_x}, n_u = {n_u}, got "
                             f"{backup.n_x}, {backup.n_u}")
    beta = check_positive(beta, "beta")
    lip = check_nonnegative(lipschitz, "lipschitz")
    if lipschitz_metric not in LIPSCHITZ_METRICS:
        raise ParameterError(f"lipschitz_metric must be one of {LIPSCHITZ_METRICS}, got "
                             f"{lipschitz_metric!r}")
    noise = check_nonnegative(noise_radius, "noise_radius")
    P, c_max, search, count = search_settings(backup, lyapunov, n_x, state_constraints,
                                              max_level, points_per_dim, max_cells, batch)
    min_radius = check_positive(min_radius, "min_radius")

    bound = _CellBound(prior, model, backup, beta, P, lip, lipschitz_metric, noise,
                       int(batch))
    found = search_level(bound, P, float(search), int(count), int(max_cells), min_radius)
    return SafeSetCertificate(
        level=found.level, c_max=c_max, search_level=float(search), lyapunov=P,
        decrease_level=found.decrease_level, n_cells=found.n_cells,
        smallest_radius=found.smallest_radius, blocking_point=found.blocking_point,
        seconds=time.perf_counter() - start)


class _CellBound:
    """Evaluates ``r_up`` and ``r_low`` of cells (module docstring)."""

    def __init__(self, prior: PriorModel, model: PredictiveModel, backup: LQRBackup,
                 beta: float, P: Array, lipschitz: float, metric: str, noise: float,
                 batch: int) -> None:
        self.prior, self.model, self.backup, self.beta, self.P = prior, model, backup, beta, P
        self.batch = batch
        n = P.shape[0]
        self.root_lambda = float(np.sqrt(np.linalg.eigvalsh(P)[-1]))
        self.corners = box_corners(n)
        self.noise_term = self.root_lambda * noise
        gain_norm = float(np.linalg.norm(backup.gain, 2))
        self.metric = metric
        self.rate = (self.root_lambda * lipschitz * np.sqrt(1.0 + gain_norm ** 2)
                     if metric == "euclidean" else lipschitz)

    def box_norm(self, halves: Array) -> Array:
        """``max ||e||_P`` over boxes ``|e| <= halves`` (N, n), exact for n <= 12."""
        return box_norms(self.P, self.corners, halves)

    def cells(self, centres: Array, halves: Array) -> Cells:
        radius = np.linalg.norm(halves, axis=1)
        kappa_p = self.box_norm(halves)
        at_centre = np.empty(len(centres))
        for lo in range(0, len(centres), self.batch):
            x = centres[lo:lo + self.batch]
            u = self.backup(x)
            mean, variance = self.model.predict(np.hstack([x, u]))
            nxt = self.prior(x, u) + np.asarray(mean)
            spread = self.box_norm(self.beta * np.sqrt(np.maximum(np.asarray(variance), 0.0)))
            at_centre[lo:lo + len(x)] = (np.sqrt(np.einsum("ij,jk,ik->i", nxt, self.P, nxt))
                                         + spread + self.noise_term)
        margin = self.rate * (radius if self.metric == "euclidean" else kappa_p)
        norms = np.sqrt(np.einsum("ij,jk,ik->i", centres, self.P, centres))
        return Cells(centres, halves, radius, kappa_p, norms, at_centre, at_centre + margin)


def search_settings(backup: LQRBackup, lyapunov: ArrayLike | None, n_x: int,
                    state_constraints: Polytope | None, max_level: float | None,
                    points_per_dim: int | None, max_cells: int, batch: int
                    ) -> tuple[NDArray[np.float64], float, float, int]:
    """The checked settings of a level search, shared by the one-step and the k-step
    certificates.

    Returns
    -------
    P : ndarray, shape (n_x, n_x)
        The Lyapunov matrix (default the backup's cost-to-go), symmetric positive definite.
    c_max : float
        The largest level inside the state constraints (4.14), ``inf`` without them.
    search : float
        The level the search starts from: ``c_max``, capped by ``max_level``.
    count : int
        Grid points per dimension (default 41, 15 or 9 for n_x <= 2, 3, more).

    Raises
    ------
    DimensionError, ParameterError
        Named after the offending argument.
    """
    P = backup.cost_to_go if lyapunov is None else lyapunov
    P = check_symmetric_psd(as_matrix(P, "lyapunov", n_x, n_x), "lyapunov", definite=True)
    if state_constraints is not None and state_constraints.dim != n_x:
        raise DimensionError(f"state_constraints must have dim n_x = {n_x}, "
                             f"got {state_constraints.dim}")
    c_max = largest_level_inside(P, state_constraints)
    if max_level is None and not np.isfinite(c_max):
        raise ParameterError("max_level is required without state constraints")
    search = c_max if max_level is None else min(c_max, check_positive(max_level, "max_level"))
    count = points_per_dim if points_per_dim is not None else (
        41 if n_x <= 2 else 15 if n_x == 3 else 9)
    if isinstance(count, bool) or int(count) != count or count < 2:
        raise ParameterError(f"points_per_dim must be an integer >= 2, got {points_per_dim!r}")
    if int(max_cells) < 1 or int(batch) < 1:
        raise ParameterError("max_cells and batch must be >= 1")
    return P, c_max, float(search), int(count)
