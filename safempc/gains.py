"""Per-step feedback gains that shrink the tube, designed offline.

The tube of :class:`safempc.SafeMPC` is predicted under affine laws
``u_t = K_t (x_t - p_t) + k_t``: the NLP chooses the feed-forward inputs ``k_t`` and the
predicted centres ``p_t``, the gains ``K_t`` are fixed parameters
(``MPCConfig.feedback_gains``, shape (T, n_u, n_x)). By default every ``K_t`` is the LQR
gain of the prior. :func:`design_tube_gains` chooses ``K_1 .. K_{T-1}`` instead so that the
tube uses as little of its constraints as possible.

Why any gains keep the tube sound
---------------------------------
Each prediction step bounds the next state for *every* state ``x`` in the current set and
the input ``u = K_t (x - p_t) + k_t`` it is given: the linear part is the exact image
``(A + B K_t)`` of the set, and the remainder bounds (the GP's confidence box, the
Lipschitz and curvature terms) are stated over the reach ``||(x - p_t, K_t (x - p_t))||``,
which contains ``K_t``. None of this assumes anything about ``K_t`` beyond being a fixed
matrix, known when the tube is predicted; so the over-approximation holds for any gains,
designed or not, and the controller's numeric re-check of every plan uses the same gains.
The gains do not touch the backup controller: the terminal set stays safe under the
backup (the LQR of the prior), as Theorem 7 asks.

What is minimised
-----------------
From a reference state ``x_ref`` (default: the mean of the terminal set's vertices) with
feed-forward ``k_t = k_ref``, every constraint row ``H_i y <= h_i`` that the tube must meet
(state constraints at steps 1..T, input constraints at steps 1..T-1 on the input set
``K_t R_t + k_t``, the terminal set at step T) has a *usage*
``support_i(R) / (h_i - H_i y_ref)``: the fraction of the row's slack at the reference
that the set's spread takes (``y_ref`` is ``x_ref`` or ``k_ref``). Usage below 1 in every
row means the set, centred at the reference, fits. The design minimises a smooth maximum
(log-sum-exp with the given ``sharpness``) of the usages over ``K_1 .. K_{T-1}`` with
L-BFGS-B, from the given gains. ``K_0`` is returned unchanged: the first set is predicted
from the measured point, where no gain acts.

The usage measures the tube's spread only; where the centres go is the NLP's business
(it chooses ``k``). The design is evidence for good gains, never part of the guarantee.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.optimize import minimize

from safempc.models._validation import as_array, as_vector, check_count
from safempc.models.exceptions import DimensionError, ParameterError
from safempc.config import check_gains
from safempc.nlp import tube_kind
from safempc.polytope import Polytope
from safempc.solvers.interrupts import signals_reraised

__all__ = ["GainDesign", "design_tube_gains", "reference_state", "tube_usage"]

#: Smoothing of ``|.|`` in the zonotope's support (its size does not matter for
#: soundness: the design only picks gains).
_ABS_EPS = 1e-12


@dataclass(frozen=True)
class GainDesign:
    """The result of :func:`design_tube_gains`.

    Attributes
    ----------
    gains : ndarray, shape (T, n_u, n_x)
        The designed gains, for ``feedback_gains``.
    usage : float
        The largest constraint usage of the tube with the designed gains (< 1: the tube
        centred at the reference fits every constraint).
    initial_usage : float
        The same with the gains the design started from.
    binding : str
        The most used constraint row with the designed gains, e.g. ``"terminal[1] at
        step 5"``.
    iterations : int
        L-BFGS-B iterations.
    converged : bool
        Whether L-BFGS-B reported convergence (not the iteration limit).
    message : str
        L-BFGS-B's message.
    seconds : float
        Wall-clock time of the design, build included.
    """

    gains: NDArray[np.float64]
    usage: float
    initial_usage: float
    binding: str
    iterations: int
    converged: bool
    message: str
    seconds: float


def _support(H: NDArray[np.float64], tube: str, spread: Any) -> ca.MX:
    """Support of the zero-centred set in the rows of ``H``: zonotope generators
    ``spread`` (n, m), or an ellipsoid shape ``spread`` (n, n)."""
    HD = ca.DM(H)
    if tube == "zonotope":
        return ca.sum2(ca.sqrt(ca.mtimes(HD, spread) ** 2 + _ABS_EPS))
    return ca.sqrt(ca.fmax(ca.sum2(ca.mtimes(HD, spread) * HD), 0.0) + _ABS_EPS)


def _input_spread(tube: str, K: Any, spread: Any) -> ca.MX:
    """The input set's spread under the gain ``K``: ``K G`` or ``K Q K^T``."""
    return ca.mtimes(K, spread) if tube == "zonotope" else ca.mtimes([K, spread, K.T])


def _slack(poly: Polytope, reference: NDArray[np.float64], name: str) -> NDArray[np.float64]:
    slack = poly.h - poly.H @ reference
    if not np.all(slack > 0):
        raise ParameterError(f"the reference lies on or outside the {name} "
                             f"(smallest slack {slack.min():.3g})")
    return slack


class _UsageProblem:
    """The usages of one tube as a CasADi function of the stacked gains."""

    def __init__(self, predictor: Any, horizon: int, terminal_set: Polytope,
                 state_constraints: Polytope | None, input_constraints: Polytope | None,
                 x_ref: NDArray[np.float64], k_ref: NDArray[np.float64],
                 theta: NDArray[np.float64]) -> None:
        n_x, n_u, T = predictor.n_x, predictor.n_u, horizon
        tube = tube_kind(predictor)
        K = ca.MX.sym("K", n_u, n_x * T)
        _, stacked = predictor.rollout_function(T)(x_ref, np.repeat(k_ref[:, None], T, 1),
                                                   K, theta)
        widths = (predictor.generator_counts(T) if tube == "zonotope" else [n_x] * T)
        edges = np.cumsum([0] + list(widths))
        spreads = [stacked[:, edges[t]:edges[t + 1]] for t in range(T)]
        usages, labels = [], []

        def add(poly: Polytope, reference: NDArray[np.float64], spread: Any,
                name: str, step: int) -> None:
            slack = _slack(poly, reference, name)
            usages.append(_support(poly.H, tube, spread) / ca.DM(slack))
            labels.extend(f"{name}[{i}] at step {step}" for i in range(poly.n_rows))

        for t in range(T):
            if state_constraints is not None:
                add(state_constraints, x_ref, spreads[t], "state constraints", t + 1)
            if input_constraints is not None and t + 1 < T:
                gain = K[:, (t + 1) * n_x:(t + 2) * n_x]
                add(input_constraints, k_ref, _input_spread(tube, gain, spreads[t]),
                    "input constraints", t + 1)
        add(terminal_set, x_ref, spreads[T - 1], "terminal set", T)
        self.labels = labels
        self.usage = ca.Function("usage", [K], [ca.vertcat(*usages)])
        self.K = K

    def objective(self, sharpness: float) -> ca.Function:
        """``K -> (smooth max of the usages, its gradient)``."""
        r = self.usage(self.K)
        top = ca.mmax(r)
        J = top + ca.log(ca.sum1(ca.exp(sharpness * (r - top)))) / sharpness
        return ca.Function("smooth_max", [self.K], [J, ca.gradient(J, self.K)])


def reference_state(terminal_set: Polytope) -> NDArray[np.float64]:
    """The default reference of the design: the mean of the terminal set's vertices.

    For a set symmetric about the backup's equilibrium (as the shipped safe sets are about
    the origin) that is the equilibrium; the Chebyshev centre is not unique for an
    elongated set and can sit near an end of it.
    """
    return terminal_set.vertices().mean(axis=0)


def tube_usage(predictor: Any, gains: ArrayLike, terminal_set: Polytope, *,
               state: ArrayLike | None = None, inputs: ArrayLike | None = None,
               state_constraints: Polytope | None = None,
               input_constraints: Polytope | None = None,
               theta: ArrayLike | None = None) -> tuple[NDArray[np.float64], list[str]]:
    """The constraint usages of the tube under ``gains`` (see the module docstring).

    Parameters
    ----------
    predictor : EllipsoidalPredictor or ZonotopePredictor
    gains : array_like, shape (T, n_u, n_x)
    terminal_set, state, inputs, state_constraints, input_constraints, theta
        As for :func:`design_tube_gains`.

    Returns
    -------
    usages : ndarray, shape (n_rows,)
    labels : list of str, length n_rows
    """
    n_x, n_u = predictor.n_x, predictor.n_u
    K = as_array(gains, "gains")
    if K.ndim != 3:
        raise DimensionError(f"gains must have shape (T, {n_u}, {n_x}), got {K.shape}")
    problem = _problem(predictor, K.shape[0], terminal_set, state, inputs,
                       state_constraints, input_constraints, theta)
    K = check_gains(K, K.shape[0], n_u, n_x, "gains")
    return np.asarray(problem.usage(np.hstack(list(K)))).ravel(), problem.labels


def _problem(predictor: Any, horizon: int, terminal_set: Polytope, state: ArrayLike | None,
             inputs: ArrayLike | None, state_constraints: Polytope | None,
             input_constraints: Polytope | None, theta: ArrayLike | None) -> _UsageProblem:
    n_x, n_u = predictor.n_x, predictor.n_u
    check_count(horizon, "horizon")
    for poly, name, dim in ((terminal_set, "terminal_set", n_x),
                            (state_constraints, "state_constraints", n_x),
                            (input_constraints, "input_constraints", n_u)):
        if poly is None and name != "terminal_set":
            continue
        if not isinstance(poly, Polytope):
            raise ParameterError(f"{name} must be a Polytope, got {type(poly).__name__}")
        if poly.dim != dim:
            raise DimensionError(f"{name} has dimension {poly.dim}, needs {dim}")
    x_ref = (reference_state(terminal_set) if state is None
             else as_vector(state, "state", n_x))
    k_ref = np.zeros(n_u) if inputs is None else as_vector(inputs, "inputs", n_u)
    return _UsageProblem(predictor, int(horizon), terminal_set, state_constraints,
                         input_constraints, x_ref, k_ref, predictor._theta(theta))


def design_tube_gains(predictor: Any, horizon: int, terminal_set: Polytope,
                      initial_gains: ArrayLike, *, state: ArrayLike | None = None,
                      inputs: ArrayLike | None = None,
                      state_constraints: Polytope | None = None,
                      input_constraints: Polytope | None = None,
                      theta: ArrayLike | None = None, sharpness: float = 20.0,
                      max_iter: int = 300) -> GainDesign:
    """Gains ``K_0 .. K_{T-1}`` that minimise the tube's largest constraint usage.

    Parameters
    ----------
    predictor : EllipsoidalPredictor or ZonotopePredictor
        The controller's predictor (``controller.predictor``).
    horizon : int
        T >= 1.
    terminal_set : Polytope
        The safe set the tube must end in.
    initial_gains : array_like, shape (n_u, n_x) or (T, n_u, n_x)
        Where the design starts (``controller.gains``); ``K_0`` is kept.
    state : array_like, shape (n_x,), optional
        The reference state; default :func:`reference_state` (the mean of the terminal
        set's vertices).
    inputs : array_like, shape (n_u,), optional
        The reference feed-forward input ``k_ref``; default zeros.
    state_constraints, input_constraints : Polytope, optional
        The constraints the tube must meet along the way (``config.state_constraints``,
        ``config.input_constraints``).
    theta : array_like, shape (n_parameters,), optional
        The model's parameters; default the model's current ones.
    sharpness : float, default 20
        Of the log-sum-exp smooth maximum (it exceeds the maximum by at most
        ``log(rows) / sharpness``).
    max_iter : int, default 300
        L-BFGS-B iterations.

    Returns
    -------
    GainDesign

    Raises
    ------
    ParameterError
        A reference outside a constraint set, a non-positive ``sharpness``, ``max_iter``
        below 1.
    DimensionError
        Gains, reference or sets of the wrong shape.
    NonFiniteError
        Non-finite gains or reference.

    Examples
    --------
    >>> design = design_tube_gains(controller.predictor, 3, config.safe_set,  # doctest: +SKIP
    ...                            controller.gains, input_constraints=config.input_constraints)
    >>> config = dataclasses.replace(config, feedback_gains=design.gains)  # doctest: +SKIP
    """
    start = time.perf_counter()
    if not (isinstance(sharpness, (int, float)) and np.isfinite(sharpness) and sharpness > 0):
        raise ParameterError(f"sharpness must be a positive number, got {sharpness!r}")
    check_count(max_iter, "max_iter")
    # Ctrl-C inside any CasADi call of the design (building the tube too) is not lost.
    with signals_reraised():
        problem = _problem(predictor, horizon, terminal_set, state, inputs,
                           state_constraints, input_constraints, theta)
        n_x, n_u, T = predictor.n_x, predictor.n_u, int(horizon)
        K_init = check_gains(initial_gains, T, n_u, n_x, "initial_gains")
        stacked = np.hstack(list(K_init))
        smooth_max = problem.objective(float(sharpness))
        free = slice(n_u * n_x, None)  # K_0 (the first n_x columns, column-major) is fixed

        def value_and_gradient(v: NDArray[np.float64]) -> tuple[float, NDArray[np.float64]]:
            full = stacked.ravel(order="F").copy()
            full[free] = v
            J, grad = smooth_max(full.reshape(n_u, n_x * T, order="F"))
            return float(J), np.asarray(grad).ravel(order="F")[free]

        x_init = stacked.ravel(order="F")[free]
        if x_init.size:
            result = minimize(value_and_gradient, x_init, jac=True, method="L-BFGS-B",
                              options={"maxiter": int(max_iter)})
            solution, iterations = result.x, int(result.nit)
            converged, message = bool(result.success), str(result.message)
        else:  # T = 1: no gain acts on the tube
            solution, iterations, converged, message = x_init, 0, True, "nothing to design"
        full = stacked.ravel(order="F").copy()
        full[free] = solution
        designed = full.reshape(n_u, n_x * T, order="F")
        usage_before = np.asarray(problem.usage(stacked)).ravel()
        usage_after = np.asarray(problem.usage(designed)).ravel()
        if usage_after.max() > usage_before.max():  # a smooth maximum may trade the max
            designed, usage_after = stacked, usage_before
        gains = np.stack([designed[:, t * n_x:(t + 1) * n_x] for t in range(T)])
        return GainDesign(gains=gains, usage=float(usage_after.max()),
                          initial_usage=float(usage_before.max()),
                          binding=problem.labels[int(np.argmax(usage_after))],
                          iterations=iterations, converged=converged, message=message,
                          seconds=time.perf_counter() - start)
