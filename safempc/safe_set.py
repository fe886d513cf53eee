"""Sampling-based verification of the terminal safe set (Assumption 8, eq. 5.9-5.10).

The safety argument needs a polytope ``X_safe`` in ``X`` from which the backup controller
never leaves the state constraints. :func:`verify_safe_set` checks it on the TRUE,
noise-free plant: from a dense sample of ``X_safe`` (its vertices, points on its boundary
and uniform points inside) the closed loop under the saturated backup is simulated for a
long horizon; it must stay in ``X`` at every step and end near the origin. This is
evidence, not a proof: a failure is conclusive, a pass holds for the states checked.

With ``noise_shape`` (the tube's noise ellipsoid ``E(0, W)``) every simulated step adds
a corner of its bounding box ``+-sqrt(W_ii)`` (with ``noise_box``, of that box) with
independent random signs (the extreme points of the box, so excursions are larger than
for draws inside it), one sequence per initial state; the loop must then stay in ``X``
and END IN ``X_safe`` (noise keeps it from converging to the origin). A pass is evidence
for those sequences only.

:func:`noise_exit_shares` asks the statistical question instead: under the plant's own
noise model, how often does the backup, started at given states, leave ``X`` within a
number of steps? A Monte-Carlo estimate with a binomial error, not a bound.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable

import numpy as np
from numpy.typing import ArrayLike, NDArray

from safempc.models._validation import as_batch_inputs, as_matrix
from safempc.models.exceptions import DimensionError, ParameterError
from safempc.models.noise import check_noise_set, noise_half_widths
from safempc.models.plant import Plant
from safempc.backup import LQRBackup, check_backup
from safempc.polytope import Polytope

__all__ = ["SafeSetReport", "verify_safe_set", "largest_verified_scale",
           "check_safe_set_inside", "NoiseExitReport", "noise_exit_shares",
           "largest_noise_robust_scale"]

Array = NDArray[np.float64]

#: Tolerance of :func:`check_safe_set_inside`: the accuracy of the LP solver.
CONTAINMENT_TOL = 1e-9


def _admissible(plant: Plant, backup: Any, states: Array) -> Array:
    """``backup(states)``, shape (N, n_u), after checking that every input lies in the
    plant's bounds: the plant applies any input as given, so a backup without stated
    bounds (any callable) that exceeds them would make a check pass unseen.

    Raises
    ------
    ParameterError
        An input outside the plant's bounds (beyond round-off).
    """
    if not all(hasattr(plant, name) for name in ("n_u", "input_lower", "input_upper")):
        return backup(states)   # a stand-in plant that states no inputs (noise_exit_shares)
    u = as_batch_inputs(backup(states), states.shape[0], plant.n_u, "backup(states)")
    scale = 1e-9 * (1.0 + np.abs(np.where(np.isfinite(u), u, 0.0)))
    outside = (u < plant.input_lower - scale) | (u > plant.input_upper + scale)
    if np.any(outside):
        i = int(np.flatnonzero(outside.any(axis=1))[0])
        raise ParameterError(
            f"backup({states[i].tolist()}) = {u[i].tolist()} lies outside the plant's input "
            f"bounds [{plant.input_lower.tolist()}, {plant.input_upper.tolist()}]: the "
            "guarantee assumes admissible backup inputs (saturate the backup at them)")
    return u


def check_safe_set_inside(safe_set: Polytope, state_constraints: Polytope) -> None:
    """Raise :class:`ParameterError` unless ``X_safe`` lies in ``X`` (Assumption 8, (5.9)).

    Exact up to :data:`CONTAINMENT_TOL` (relative to the row's offset): one LP per row of
    ``X`` (:meth:`Polytope.excess_over`).
    """
    excess = safe_set.excess_over(state_constraints)
    worst = int(np.argmax(excess))
    if excess[worst] > CONTAINMENT_TOL * max(1.0, abs(float(state_constraints.h[worst]))):
        raise ParameterError(
            f"safe_set must lie in state_constraints (5.9): it reaches {excess[worst]:.3g} "
            f"past row {worst} of the state constraints "
            f"({np.round(state_constraints.H[worst], 6).tolist()} x <= "
            f"{state_constraints.h[worst]:.6g})")


@dataclass(frozen=True, eq=False)
class SafeSetReport:
    """The outcome of :func:`verify_safe_set`.

    Attributes
    ----------
    passed : bool
        No checked state left ``X`` and every one converged.
    n_checked : int
        Number of initial states simulated (vertices included).
    n_left_constraints : int
        Initial states whose trajectory left ``X`` at some step (step 0 included).
    n_not_converged : int
        Initial states with ``||x_T|| > convergence_tol`` (with noise: ``x_T`` outside the
        safe set), including those that left.
    failed_states : ndarray, shape (n_failed, n_x)
        The initial states that failed either way.
    worst_state : ndarray, shape (n_x,)
        The initial state with the largest final norm.
    max_final_norm : float
        Largest ``||x_T||`` over the samples (inf if a trajectory diverged numerically).
    min_constraint_margin : float or None
        Smallest margin ``h - H x`` to ``X`` over all samples and steps; None if X = R^n.
        A trajectory is stopped at its first violation, so a negative value is the depth
        of the first crossing, not of the worst excursion.
    horizon : int
        Number of closed-loop steps simulated.
    convergence_tol : float
        The tolerance on ``||x_T||``.
    noise_box : ndarray, shape (n_x,) or None
        The half-widths of the noise corners added at every step, or None (no noise).
    """

    passed: bool
    n_checked: int
    n_left_constraints: int
    n_not_converged: int
    failed_states: Array
    worst_state: Array
    max_final_norm: float
    min_constraint_margin: float | None
    horizon: int
    convergence_tol: float
    noise_box: Array | None = None


def verify_safe_set(plant: Plant, backup: LQRBackup, safe_set: Polytope,
                    state_constraints: Polytope | None = None, n_samples: int = 4000,
                    horizon: int = 300, rng: np.random.Generator | None = None,
                    convergence_tol: float = 1e-3,
                    noise_shape: ArrayLike | None = None,
                    noise_box: ArrayLike | None = None) -> SafeSetReport:
    """Check (5.10) for ``safe_set`` and the saturated ``backup`` on the true plant.

    Parameters
    ----------
    plant : safempc.models.plant.Plant
        The true plant; simulated without noise.
    backup : LQRBackup
        The backup controller, saturated to its input bounds.
    safe_set : Polytope
        The candidate ``X_safe``, bounded, dimension n_x.
    state_constraints : Polytope, optional
        ``X``; None means ``X = R^n`` (only convergence is checked).
    n_samples : int, default 4000
        Samples besides the vertices: half on the boundary (rays from the Chebyshev
        centre in uniformly random directions), half uniform inside.
    horizon : int, default 300
        Closed-loop steps.
    rng : numpy.random.Generator, optional
        Source of the samples; default ``numpy.random.default_rng(0)``.
    convergence_tol : float, default 1e-3
        Bound on the Euclidean norm of the final state (without noise).
    noise_shape : array_like, shape (n_x, n_x), optional
        The noise ellipsoid ``E(0, W)`` (symmetric PSD); each step adds a random corner of
        its bounding box, and "converged" means: the final state lies in ``safe_set``
        (module docstring). The corners are drawn from ``rng`` after the samples.
    noise_box : array_like, shape (n_x,), optional
        Or the half-widths of a noise box (not with ``noise_shape``): each step adds a
        random corner of this box.

    Returns
    -------
    SafeSetReport
    """
    n_x = plant.n_x
    if not isinstance(safe_set, Polytope):
        raise ParameterError(f"safe_set must be a Polytope, got {type(safe_set).__name__}")
    if safe_set.dim != n_x:
        raise DimensionError(f"safe_set has dimension {safe_set.dim}, the plant {n_x} states")
    # the plant applies any input as given: a backup beyond its bounds would pass unseen
    check_backup(backup, n_x, plant.n_u, input_lower=plant.input_lower,
                 input_upper=plant.input_upper)
    if not safe_set.bounded:
        raise ParameterError("safe_set must be bounded")
    if state_constraints is not None and (not isinstance(state_constraints, Polytope)
                                          or state_constraints.dim != n_x):
        raise DimensionError(f"state_constraints must be a Polytope of dimension {n_x}")
    for name, value in (("n_samples", n_samples), ("horizon", horizon)):
        if isinstance(value, bool) or int(value) != value or value < 1:
            raise ParameterError(f"{name} must be an integer >= 1, got {value!r}")
    if not convergence_tol > 0:
        raise ParameterError(f"convergence_tol must be positive, got {convergence_tol}")
    rng = np.random.default_rng(0) if rng is None else rng
    box = noise_half_widths(*check_noise_set(noise_shape, noise_box, n_x))

    starts = _sample_states(safe_set, int(n_samples), rng)
    x = starts.copy()
    left = np.zeros(x.shape[0], dtype=bool)
    min_margin = np.inf
    with np.errstate(over="ignore", invalid="ignore"):
        for step in range(int(horizon) + 1):
            if state_constraints is not None:
                margins = state_constraints.margins(np.where(left[:, None], 0.0, x))
                lowest = margins.min(axis=1)
                lowest[~np.isfinite(lowest)] = -np.inf
                left |= lowest < 0.0
                min_margin = min(min_margin, float(lowest.min()))
            if step == horizon:
                break
            active = ~left & np.all(np.isfinite(x), axis=1)
            if np.any(active):
                x[active] = plant.step(x[active], _admissible(plant, backup, x[active]))
                if box is not None:
                    signs = rng.choice((-1.0, 1.0), size=(int(active.sum()), n_x))
                    x[active] = x[active] + signs * box
        final_norm = np.linalg.norm(x, axis=1)
    final_norm[~np.isfinite(final_norm)] = np.inf
    if box is None:
        not_converged = left | (final_norm > convergence_tol)
    else:
        finite = np.all(np.isfinite(x), axis=1)
        inside = np.zeros(x.shape[0], dtype=bool)
        inside[finite] = safe_set.contains(x[finite])
        not_converged = left | ~inside
    final_for_worst = np.where(left, np.inf, final_norm)
    return SafeSetReport(
        passed=not bool(np.any(not_converged)),
        n_checked=int(starts.shape[0]),
        n_left_constraints=int(left.sum()),
        n_not_converged=int(not_converged.sum()),
        failed_states=starts[not_converged],
        worst_state=starts[int(np.argmax(final_for_worst))],
        max_final_norm=float(final_for_worst.max()),
        min_constraint_margin=None if state_constraints is None else min_margin,
        horizon=int(horizon),
        convergence_tol=float(convergence_tol),
        noise_box=box,
    )


def largest_verified_scale(plant: Plant, backup: LQRBackup, safe_set: Polytope,
                           state_constraints: Polytope | None = None, *,
                           upper: float = 1.0, iterations: int = 12,
                           **verify_options: object) -> float:
    """The largest factor ``s <= upper`` for which ``safe_set.scaled(s)`` passes.

    Bisection on the scale about the origin, assuming (as for star-shaped regions of
    attraction) that passing is monotone in the factor. Returns ``upper`` if that
    already passes and 0.0 if no factor above ``upper / 2**iterations`` does.

    Parameters
    ----------
    plant, backup, safe_set, state_constraints
        As in :func:`verify_safe_set`.
    upper : float, default 1.0
        The largest factor tried.
    iterations : int, default 12
        Bisection steps.
    **verify_options
        Passed on to :func:`verify_safe_set`.
    """
    def passes(scale: float) -> bool:
        return verify_safe_set(plant, backup, safe_set.scaled(scale), state_constraints,
                               **verify_options).passed  # type: ignore[arg-type]

    return _largest_passing_scale(passes, upper, iterations)


def _largest_passing_scale(passes: Callable[[float], bool], upper: float,
                           iterations: int) -> float:
    """Bisection for the largest factor in (0, upper] that ``passes``, assuming passing is
    monotone in the factor: ``upper`` if it passes, 0.0 if nothing above
    ``upper / 2**iterations`` does."""
    if not upper > 0:
        raise ParameterError(f"upper must be positive, got {upper}")
    if passes(upper):
        return float(upper)
    low, high = 0.0, float(upper)
    for _ in range(int(iterations)):
        middle = 0.5 * (low + high)
        if passes(middle):
            low = middle
        else:
            high = middle
    return low


@dataclass(frozen=True, eq=False)
class NoiseExitReport:
    """The outcome of :func:`noise_exit_shares`.

    Attributes
    ----------
    starts : ndarray, shape (n_starts, n_x)
        The initial states.
    exit_shares : ndarray, shape (n_starts,)
        Per initial state, the share of its noisy runs that left ``X`` within ``steps``.
    noise_free_margins : ndarray, shape (n_starts,)
        Per initial state, the smallest margin ``h - H x`` to ``X`` of its noise-free run
        (negative: the backup leaves ``X`` even without noise).
    runs : int
        Noisy runs per initial state.
    steps : int
        Closed-loop steps of each run.
    """

    starts: Array
    exit_shares: Array
    noise_free_margins: Array
    runs: int
    steps: int

    @property
    def worst(self) -> float:
        """The largest exit share over the initial states."""
        return float(self.exit_shares.max())

    @property
    def standard_error(self) -> float:
        """The binomial standard error ``sqrt(p (1 - p) / runs)`` of the worst share
        ``p`` (of that one state; the maximum over many states is biased upwards)."""
        p = self.worst
        return float(np.sqrt(p * (1.0 - p) / self.runs))


def noise_exit_shares(plant: Plant, backup: LQRBackup, state_constraints: Polytope,
                      steps: int, *, starts: ArrayLike | None = None,
                      safe_set: Polytope | None = None, n_samples: int = 200,
                      runs: int = 200,
                      rng: np.random.Generator | None = None) -> NoiseExitReport:
    """How often the saturated backup leaves ``X`` under the plant's own process noise.

    Where :func:`verify_safe_set` adds a random corner of a noise box at every step, this is a
    Monte-Carlo estimate under the plant's noise model (``plant.step(x, u, rng)``, for the
    shipped plants Gaussian with ``plant.noise_std``): from each initial state, ``runs``
    noisy closed-loop runs of ``steps`` steps, and the share that leaves ``X``. It is an
    estimate with a binomial error (:meth:`NoiseExitReport.standard_error`), not a bound:
    the premise of Theorem 7 excludes noise the tube does not bound, and this says how
    likely that noise is to matter once the backup has taken over.

    Parameters
    ----------
    plant : safempc.models.plant.Plant
        The true plant, with its noise; ``step(x, u, rng)`` is called on batches.
    backup : LQRBackup or callable
        The saturated backup, ``(N, n_x) -> (N, n_u)``.
    state_constraints : Polytope
        ``X`` (may be unbounded).
    steps : int
        Closed-loop steps per run (for example an episode's length).
    starts : array_like, shape (n_starts, n_x), optional
        The initial states; default: ``n_samples`` states of ``safe_set`` sampled as
        :func:`verify_safe_set` does (vertices, boundary, interior).
    safe_set : Polytope, optional
        The set to sample; give exactly one of ``starts`` and ``safe_set``.
    n_samples : int, default 200
        Samples of ``safe_set`` besides its vertices.
    runs : int, default 200
        Noisy runs per initial state.
    rng : numpy.random.Generator, optional
        Source of the samples and the noise; default ``numpy.random.default_rng(0)``.

    Returns
    -------
    NoiseExitReport

    Raises
    ------
    DimensionError
        If ``state_constraints`` is not a Polytope of the plant's dimension.
    ParameterError
        If ``steps``, ``runs`` or ``n_samples`` is not an integer >= 1, or not exactly one
        of ``starts`` and ``safe_set`` is given (or ``safe_set`` is not a Polytope of the
        plant's dimension).
    """
    n_x = plant.n_x
    if not isinstance(state_constraints, Polytope) or state_constraints.dim != n_x:
        raise DimensionError(f"state_constraints must be a Polytope of dimension {n_x}")
    for name, value in (("steps", steps), ("runs", runs), ("n_samples", n_samples)):
        if isinstance(value, bool) or int(value) != value or value < 1:
            raise ParameterError(f"{name} must be an integer >= 1, got {value!r}")
    rng = np.random.default_rng(0) if rng is None else rng
    if (starts is None) == (safe_set is None):
        raise ParameterError("noise_exit_shares needs exactly one of starts and a "
                             "safe_set to sample")
    if starts is None:
        if not isinstance(safe_set, Polytope) or safe_set.dim != n_x:
            raise ParameterError(f"safe_set must be a Polytope of dimension {n_x}")
        x0 = _sample_states(safe_set, int(n_samples), rng)
    else:
        x0 = as_matrix(starts, "starts", cols=n_x)
    n, r = x0.shape[0], int(runs)
    clean = x0.copy()
    noisy = np.repeat(x0, r, axis=0)
    clean_margin = state_constraints.margins(clean).min(axis=1)
    left = state_constraints.margins(noisy).min(axis=1) < 0.0
    with np.errstate(over="ignore", invalid="ignore"):
        for _ in range(int(steps)):
            clean = plant.step(clean, _admissible(plant, backup, clean))
            clean_margin = np.minimum(clean_margin,
                                      state_constraints.margins(clean).min(axis=1))
            active = ~left
            if np.any(active):
                noisy[active] = plant.step(noisy[active],
                                           _admissible(plant, backup, noisy[active]), rng)
                margin = state_constraints.margins(noisy[active]).min(axis=1)
                left[active] = ~(margin >= 0.0)     # NaN (diverged) counts as left
    clean_margin[~np.isfinite(clean_margin)] = -np.inf
    return NoiseExitReport(starts=x0, exit_shares=left.reshape(n, r).mean(axis=1),
                           noise_free_margins=clean_margin, runs=r, steps=int(steps))


def largest_noise_robust_scale(plant: Plant, backup: LQRBackup, safe_set: Polytope,
                               state_constraints: Polytope, steps: int,
                               max_exit_share: float, *, upper: float = 1.0,
                               iterations: int = 8, n_samples: int = 200, runs: int = 200,
                               seed: int = 0) -> float:
    """The largest factor ``s <= upper`` whose ``safe_set.scaled(s)`` the backup leaves,
    under the plant's noise, in at most ``max_exit_share`` of the runs from its worst
    sampled state (:func:`noise_exit_shares`).

    Bisection as :func:`largest_verified_scale`; every factor is estimated with the same
    seed, so the comparison between factors is not blurred by new noise. An estimate, as
    :func:`noise_exit_shares` is: a terminal set with a margin for the backup phase, not
    a bound on it.

    Parameters
    ----------
    plant, backup, safe_set, state_constraints
        As in :func:`noise_exit_shares`; ``safe_set`` is scaled about the origin.
    steps : int
        Closed-loop steps per run (an episode's length).
    max_exit_share : float
        The largest acceptable share, in [0, 1).
    upper : float, default 1.0
    iterations : int, default 8
    n_samples, runs : int, default 200
        As in :func:`noise_exit_shares`.
    seed : int, default 0
        Seed of the samples and the noise of every factor.

    Returns
    -------
    float
        The factor (0.0 if none above ``upper / 2**iterations`` passes).
    """
    if not 0.0 <= max_exit_share < 1.0:
        raise ParameterError(f"max_exit_share must lie in [0, 1), got {max_exit_share}")

    def passes(scale: float) -> bool:
        report = noise_exit_shares(plant, backup, state_constraints, steps,
                                   safe_set=safe_set.scaled(scale), n_samples=n_samples,
                                   runs=runs, rng=np.random.default_rng(seed))
        return report.worst <= max_exit_share

    return _largest_passing_scale(passes, upper, iterations)


def _sample_states(safe_set: Polytope, n_samples: int, rng: np.random.Generator) -> Array:
    """Vertices, boundary points on random rays, and uniform interior points."""
    vertices = safe_set.vertices()
    n_boundary = n_samples // 2
    centre = safe_set.interior_point
    directions = rng.standard_normal((n_boundary, safe_set.dim))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    rates = directions @ safe_set.H.T                    # (n_boundary, n_rows)
    slack = safe_set.h - safe_set.H @ centre             # > 0: centre is interior
    with np.errstate(divide="ignore"):
        reach = np.where(rates > 0.0, slack / rates, np.inf).min(axis=1)
    boundary = centre + reach[:, None] * directions
    interior = safe_set.sample(n_samples - n_boundary, rng)
    return np.vstack([vertices, boundary, interior])
