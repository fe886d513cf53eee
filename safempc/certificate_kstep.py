"""A k-step recurrent level set of the backup, certified with zonotope tubes.

One-step positive invariance of a level set ``V(c) = {x : x^T P x <= c}``
(:func:`safempc.certify_safe_set`) needs the backup to contract ``||x||_P`` by more than
the model's one-step uncertainty; a slowly contracting closed loop (the cart-pole's LQR
contracts its cost-to-go norm by well under 1 % per step) never does. Over ``k`` steps it
contracts much more, so :func:`certify_recurrent_set` certifies instead that from every
state of ``V(c)`` the backup's true ``k``-step trajectory stays in ``X`` and returns to
``V(c)``.

**The tube.** Every cell (box) of the grid of :mod:`safempc.certificate_grid` is an initial
zonotope ``Z(x_c, diag(halves))``, propagated ``k`` steps by
:meth:`safempc.ZonotopePredictor.one_step` (its soundness argument: the GP's confidence
intervals ``|g_j - mu_j| <= beta sigma_j`` plus stated Lipschitz constants, or the GP's
guaranteed constants whose only premise is the confidence interval). The saturated backup
``u = clip(K x)`` enters the predictor's ``u = K' (x - p) + k'`` exactly: per input ``i``,
``K_i x`` ranges over ``K_i p +- sum_g |K_i g|`` on ``Z(p, G)``; inside the bounds,
``K'_i = K_i, k'_i = K_i p``; wholly beyond a bound, ``K'_i = 0`` and ``k'_i`` that bound.
A set on which an input straddles a bound is not propagated: the cell fails (and is
refined). A cell passes at level ``c`` when its tube lies in ``X`` at steps ``1..k-1``
(exact for a zonotope in a polytope: ``H c + sum_g |H g| <= h``) and
``r_up = ||c_k||_P + min(||sum_g |R g|||_2, sum_g ||R g||_2) <= sqrt(c)`` at step ``k``
(``R^T R = P``; both bound ``max ||R G xi||_2`` over ``|xi| <= 1``).

**What holds.** If every cell that meets ``V(c)``, ``c <= c_max``, passes, then for
every ``x_0`` in ``V(c)`` the true closed loop ``x_{t+1} = f(x_t, pi(x_t))`` (+ noise in
``E(0, W)`` with ``noise_shape``, in the box with ``noise_box``; without it the
certainty-equivalent system, as in the source) has ``x_t`` in ``X`` for all ``t >= 0``
and ``x_{jk}`` in ``V(c)`` for all ``j``: ``x_0`` lies in a passing cell, whose tube
holds ``x_1 .. x_k``, so ``x_1 .. x_{k-1}`` lie in ``X`` and ``x_k`` in ``V(c)`` (in
``X``, as ``c <= c_max``); induct on ``j``. ``V(c)`` is *k-step recurrent*, not positive
invariant: ``x_1`` may leave ``V(c)``.

**SafeMPC's terminal set.** Assumption 8 ((5.9)-(5.10)) asks of ``X_safe`` only that it
lie in ``X`` and that the backup, started in it, keep the state in ``X`` at every later
step; the source notes it is weaker than positive invariance. ``V(c)`` and every subset
(``polytope()``) satisfy it by the argument above. Theorem 7's (i), ``x_t`` in ``X`` and
``u_t`` in ``U`` for all ``t`` (``U`` the backup's saturation box), follows: each run of
the backup in Algorithm 3 starts at ``x_0`` in ``X_safe`` or where a feasible plan's tube
ended (in ``X_safe``), and the controller's fallback (:class:`safempc.TubeMPC`) keeps
applying the backup from wherever that run has brought the state until a new plan is
found, i.e. it continues one backup trajectory that started in ``X_safe``. Theorem 7's
(ii) holds for every plan found; for the fallback sequences ``(plan tail, pi_safe, ...)``
it would need ``pi_safe(X_safe)`` in ``X_safe`` (invariance); with k-step recurrence
what holds instead is that a backup run started in ``X_safe`` is back in ``V(c)`` (not
necessarily in the polytope ``X_safe``) after every ``k`` steps. Safety, (i), needs only
Assumption 8. The certificate is a statement about the true ``f`` derived from the GP it
was computed on: it stays valid as the GP learns, as long as that GP's intervals hold
(the premise, jointly over time in Corollary 4).
"""

from __future__ import annotations

import time

import casadi as ca
import numpy as np
from numpy.typing import ArrayLike, NDArray

from safempc.models._validation import as_matrix, check_positive
from safempc.models.dynamics import PriorModel
from safempc.models.exceptions import DimensionError, ParameterError
from safempc.models.guaranteed_residual import GuaranteedTerms
from safempc.models.residual import LipschitzConstants, ResidualModel
from safempc.backup import LQRBackup
from safempc.certificate import SafeSetCertificate, search_settings
from safempc.certificate_grid import Cells, box_corners, box_norms, search_level
from safempc.polytope import Polytope
from safempc.zonotope_predictor import ZonotopePredictor

__all__ = ["certify_recurrent_set", "tube_from_point"]

Array = NDArray[np.float64]


def certify_recurrent_set(prior: PriorModel, model: ResidualModel, backup: LQRBackup,
                          beta: float, lipschitz: LipschitzConstants | GuaranteedTerms,
                          steps: int, *, state_constraints: Polytope | None = None,
                          lyapunov: ArrayLike | None = None, max_level: float | None = None,
                          noise_shape: ArrayLike | None = None,
                          noise_box: ArrayLike | None = None,
                          points_per_dim: int | None = None, max_cells: int = 200_000,
                          min_radius: float = 1e-6, batch: int = 2_000
                          ) -> SafeSetCertificate:
    """The largest level set ``V(c)``, ``c <= c_max``, certified k-step recurrent and safe.

    See the module docstring for the tube, the claim and what it gives SafeMPC. Every
    number is an upper bound given the premises of :class:`safempc.ZonotopePredictor`.

    Parameters
    ----------
    prior : PriorModel
    model : ResidualModel
        With a CasADi graph (e.g. :class:`GPResidualModel`, or :class:`GuaranteedResidual`
        with guaranteed constants).
    backup : LQRBackup
        The saturated linear backup ``pi``.
    beta : float
        Confidence scaling, > 0.
    lipschitz : LipschitzConstants or GuaranteedTerms
        The tube's constants (a premise when stated; ``GuaranteedResidual.terms()`` for the
        GP's own).
    steps : int
        ``k >= 1``; ``k = 1`` certifies positive invariance.
    state_constraints : Polytope, optional
        ``X``: checked at steps ``1..k-1``; caps the level (:func:`largest_level_inside`).
    lyapunov : array_like, shape (n_x, n_x), optional
        ``P``; default ``backup.cost_to_go``.
    max_level : float, optional
        Largest level to examine; required without state constraints.
    noise_shape : array_like, shape (n_x, n_x), optional
        ``W`` of a bound ``E(0, W)`` on the process noise (default: none).
    noise_box : array_like, shape (n_x,), optional
        Or the half-widths of a box bounding it (not with ``noise_shape``).
    points_per_dim : int, optional
        Initial grid per dimension (default: 41 for n_x <= 2, 15 for 3, 9 for more).
    max_cells : int, default 200000
        Budget of cells (each costs two tubes: the cell and its centre).
    min_radius : float, default 1e-6
        Cells are not split below this 2-norm radius.
    batch : int, default 2000
        Tubes evaluated per call of the mapped CasADi step.

    Returns
    -------
    SafeSetCertificate
        With ``steps = k``; its ``decrease_level`` refers to the k-step decrease.

    Raises
    ------
    DimensionError, ParameterError
        Mismatched dimensions, bad numbers, no ``max_level`` without state constraints.
    """
    start = time.perf_counter()
    n_x, n_u = prior.n_x, prior.n_u
    if backup.n_x != n_x or backup.n_u != n_u:
        raise DimensionError(f"backup must have n_x = {n_x}, n_u = {n_u}, got "
                             f"{backup.n_x}, {backup.n_u}")
    if isinstance(steps, bool) or int(steps) != steps or steps < 1:
        raise ParameterError(f"steps must be an integer >= 1, got {steps!r}")
    predictor = ZonotopePredictor(prior, model, lipschitz, beta, noise_shape=noise_shape,
                                  noise_box=noise_box)
    P, c_max, search, count = search_settings(backup, lyapunov, n_x, state_constraints,
                                              max_level, points_per_dim, max_cells, batch)
    bound = _TubeBound(predictor, np.asarray(model.parameter_vector()), backup, P,
                       int(steps), state_constraints, int(batch))
    found = search_level(bound, P, float(search), int(count), int(max_cells),
                         check_positive(min_radius, "min_radius"))
    return SafeSetCertificate(
        level=found.level, c_max=c_max, search_level=float(search), lyapunov=P,
        decrease_level=found.decrease_level, n_cells=found.n_cells,
        smallest_radius=found.smallest_radius, blocking_point=found.blocking_point,
        seconds=time.perf_counter() - start, steps=int(steps))


def tube_from_point(prior: PriorModel, model: ResidualModel, backup: LQRBackup, beta: float,
                    lipschitz: LipschitzConstants | GuaranteedTerms, x0: ArrayLike,
                    steps: int, lyapunov: ArrayLike | None = None
                    ) -> tuple[Array, NDArray[np.bool_]]:
    """The backup's zonotope tube from the point ``x0``, step by step (a diagnostic).

    Returns
    -------
    spreads : ndarray, shape (steps,)
        ``min(||sum_g |R g|||_2, sum_g ||R g||_2)`` of each step's generators, the bound of
        the tube's reach around its centre in the ``P``-norm (``P`` default the backup's
        cost-to-go).
    straddles : ndarray of bool, shape (steps,)
        Whether an input of the backup straddles a saturation bound on the set the step
        starts from (the certificate then stops: the tube after it is not sound).
    """
    predictor = ZonotopePredictor(prior, model, lipschitz, beta)
    P = backup.cost_to_go if lyapunov is None else as_matrix(lyapunov, "lyapunov")
    bound = _TubeBound(predictor, np.asarray(model.parameter_vector()), backup, P, 1, None, 1)
    n = prior.n_x
    p, G = np.asarray(x0, float).reshape(1, n), np.zeros((1, n, n))
    spreads, straddles = [], []
    for _ in range(int(steps)):
        K, k, straddle = bound._saturation(p, G)
        p, G = bound._step(p, G, K, k)
        spreads.append(float(bound.spread(G)[0]))
        straddles.append(bool(straddle[0]))
    return np.array(spreads), np.array(straddles)


class _TubeBound:
    """``r_up`` of cells from their k-step zonotope tubes (module docstring)."""

    def __init__(self, predictor: ZonotopePredictor, theta: Array, backup: LQRBackup,
                 P: Array, steps: int, constraints: Polytope | None, batch: int) -> None:
        self.predictor, self.P, self.steps, self.batch = predictor, P, steps, batch
        self.gain = np.asarray(backup.gain, float)
        self.lower = np.asarray(backup.input_lower, float)
        self.upper = np.asarray(backup.input_upper, float)
        self.root = np.linalg.cholesky(P).T                 # ||x||_P = ||root x||_2
        self.corners = box_corners(P.shape[0])
        self.constraints = constraints
        self.theta = np.asarray(theta, float).reshape(-1, 1)
        self._steps: dict[tuple[int, int], ca.Function] = {}

    def cells(self, centres: Array, halves: Array) -> Cells:
        both = self.terminal_bounds(np.vstack([centres, centres]),
                                    np.vstack([halves, np.zeros_like(halves)]))
        ups, at_centre = both[:len(centres)], both[len(centres):]
        norms = np.sqrt(np.einsum("ij,jk,ik->i", centres, self.P, centres))
        return Cells(centres, halves, np.linalg.norm(halves, axis=1),
                     box_norms(self.P, self.corners, halves), norms, at_centre, ups)

    def terminal_bounds(self, centres: Array, halves: Array) -> Array:
        """``r_up`` of the tubes from the boxes ``(centres, halves)``, (N,); ``inf`` for a
        tube that leaves ``X`` at steps ``1..k-1`` or meets a saturation bound."""
        out = np.empty(len(centres))
        for lo in range(0, len(centres), self.batch):
            out[lo:lo + self.batch] = self._batch(centres[lo:lo + self.batch],
                                                  halves[lo:lo + self.batch])
        return out

    def _batch(self, p: Array, halves: Array) -> Array:
        n = p.shape[1]
        G = halves[:, :, None] * np.eye(n)[None]            # (N, n, m)
        failed = np.zeros(len(p), bool)
        for t in range(1, self.steps + 1):
            K, k, straddles = self._saturation(p, G)
            failed |= straddles
            p, G = self._step(p, G, K, k)
            failed |= ~np.all(np.isfinite(p), axis=1) | ~np.all(np.isfinite(G), axis=(1, 2))
            if t < self.steps and self.constraints is not None:
                H, h = self.constraints.H, self.constraints.h
                reach = p @ H.T + np.abs(np.einsum("rn,bnm->brm", H, G)).sum(axis=2)
                failed |= np.any(reach > h, axis=1)
        p, G = np.nan_to_num(p), np.nan_to_num(G)
        ups = np.linalg.norm(p @ self.root.T, axis=1) + self.spread(G)
        return np.where(failed, np.inf, ups)

    def spread(self, G: Array) -> Array:
        """``max ||G xi||_P`` over ``|xi| <= 1`` bounded above, (N,) for G (N, n, m)."""
        RG = np.einsum("rn,bnm->brm", self.root, G)
        with np.errstate(over="ignore", invalid="ignore"):
            return np.minimum(np.linalg.norm(np.abs(RG).sum(axis=2), axis=1),
                              np.linalg.norm(RG, axis=1).sum(axis=1))

    def _saturation(self, p: Array, G: Array) -> tuple[Array, Array, Array]:
        """``K'`` (N, n_u, n), ``k'`` (N, n_u) and whether an input straddles a bound."""
        centre = p @ self.gain.T                             # (N, n_u)
        spread = np.abs(np.einsum("un,bnm->bum", self.gain, G)).sum(axis=2)
        above, below = centre - spread >= self.upper, centre + spread <= self.lower
        inside = (centre - spread >= self.lower) & (centre + spread <= self.upper)
        K = np.where(inside[:, :, None], self.gain[None], 0.0)
        k = np.where(inside, centre, np.where(above, self.upper, self.lower))
        return K, k, ~(inside | above | below).all(axis=1)

    def _step(self, p: Array, G: Array, K: Array, k: Array) -> tuple[Array, Array]:
        N, n, m = G.shape
        n_u = K.shape[1]
        size = min(self.batch, N)
        function = self._mapped(m, size)
        pad = (-N) % size
        if pad:
            p, G, K, k = (np.concatenate([a, np.repeat(a[-1:], pad, axis=0)])
                          for a in (p, G, K, k))
        centres, generators = [], []
        for lo in range(0, len(p), size):
            sl = slice(lo, lo + size)
            c_next, G_next = function(p[sl].T, G[sl].transpose(1, 0, 2).reshape(n, -1),
                                      K[sl].transpose(1, 0, 2).reshape(n_u, -1), k[sl].T,
                                      self.theta)
            centres.append(np.asarray(c_next).T)
            G_next = np.asarray(G_next)
            width = G_next.shape[1] // size
            generators.append(G_next.reshape(n, size, width).transpose(1, 0, 2))
        return np.concatenate(centres)[:N], np.concatenate(generators)[:N]

    def _mapped(self, m: int, size: int) -> ca.Function:
        """The predictor's one step for ``m`` generators, mapped over ``size`` tubes."""
        if (m, size) not in self._steps:
            pred = self.predictor
            n, n_u = pred.n_x, pred.n_u
            p, G = ca.MX.sym("p", n), ca.MX.sym("G", n, m)
            K, k = ca.MX.sym("K", n_u, n), ca.MX.sym("k", n_u)
            theta = ca.MX.sym("theta", pred.n_parameters)
            c_next, G_next = pred.one_step(p, G, K, k, theta)
            single = ca.Function("tube_step", [p, G, K, k, theta], [c_next, G_next])
            self._steps[(m, size)] = single.map(size)
        return self._steps[(m, size)]
