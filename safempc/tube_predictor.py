"""What the ellipsoidal and the zonotope predictor share: checked inputs and properties.

Both propagate a tube of the prior ``h`` plus a learned residual, with Lipschitz constants
stated by the user (:class:`LipschitzConstants`) or the GP's guaranteed ones carried in the
residual's parameter vector (:class:`GuaranteedTerms`, remainder
:class:`safempc.guaranteed_remainder.GuaranteedRemainder`). :class:`TubePredictorBase`
validates that once, holds the common properties and runs what does not depend on the
set's geometry: the rollout loop, its cached CasADi function, the numeric one step and the
split of the Lipschitz-constant remainder, and the first step from a point. Each tube adds
its set's form of a box and of the noise (``_box_set``, ``_add_noise``), its step
(``one_step``), its numeric checks (``_numeric_step``) and its reach radii
(``_numeric_reach``).
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Any, Callable, Sequence, Union

import casadi as ca
import numpy as np
from numpy.typing import ArrayLike, NDArray

from safempc.models._validation import as_array, as_matrix, as_vector, check_positive
from safempc.models.dynamics import PriorModel
from safempc.models.exceptions import DimensionError, NonFiniteError, ParameterError
from safempc.models.guaranteed_residual import GuaranteedTerms
from safempc.models.noise import check_noise_set, noise_ellipsoid, noise_half_widths
from safempc.models.residual import LipschitzConstants, ResidualModel
from safempc.eigen_bounds import check_bound_name
from safempc.guaranteed_remainder import GuaranteedRemainder

__all__ = ["TubePredictorBase", "call_inline", "casadi_matrix", "is_numeric",
           "rollout_function"]

Expr = Union[ca.SX, ca.MX, ca.DM]

#: One step of a tube in the rollout loop: ``(centre, set, K_t, k_t) -> (centre, set, std)``.
Step = Callable[[Expr, Expr, Expr, Expr], tuple[Expr, Expr, Expr]]


def is_numeric(value: object) -> bool:
    """Whether ``value`` is a number or array rather than a CasADi symbol (SX or MX)."""
    return not isinstance(value, (ca.SX, ca.MX))


def casadi_matrix(value: ArrayLike | Expr, name: str, rows: int, cols: int | None, *,
                  column: bool = False) -> Expr:
    """``value`` as a CasADi matrix of shape ``(rows, cols)`` (``cols=None``: any number).

    NumPy input becomes a DM. A 1-D array is accepted only for a vector argument
    (``column=True``, or a set of generators, where it is one generator) and becomes a
    column; a matrix argument must be 2-D. Symbols pass with their shape checked.

    Raises
    ------
    DimensionError
        Another shape or number of dimensions.
    NonFiniteError
        A numeric value with a non-finite entry.
    """
    if not isinstance(value, (ca.SX, ca.MX, ca.DM)):
        arr = as_array(value, name) if column or cols is None else as_matrix(value, name)
        if arr.ndim > 2:
            raise DimensionError(f"{name} must be a vector or a matrix, got shape {arr.shape}")
        value = ca.DM(arr[:, None] if arr.ndim == 1 else arr)
    if value.shape[0] != rows or (cols is not None and value.shape[1] != cols):
        want = f"({rows}, {'m' if cols is None else cols})"
        raise DimensionError(f"{name} must have shape {want}, got {value.shape}")
    if isinstance(value, ca.DM) and not np.all(np.isfinite(np.asarray(value))):
        raise NonFiniteError(f"{name} must be finite")
    return value


def call_inline(function: ca.Function, *args: Expr) -> list[Expr]:
    """Evaluate ``function`` with its graph inlined into symbolic arguments.

    An MX call node is differentiated through derivative functions generated per call,
    which makes the exact Hessian of the SafeMPC Lagrangian markedly slower than
    differentiating the inlined expressions. Numeric arguments are evaluated directly.
    """
    if all(is_numeric(arg) for arg in args):
        return function(*args) if function.n_out() > 1 else [function(*args)]
    return function.call(list(args), True, False)


def rollout_function(predictor: Any, horizon: int, name: str,
                     set_name: str = "shapes") -> ca.Function:
    """A CasADi function of ``predictor.rollout`` over ``horizon`` steps.

    ``(x0 (n_x, 1), k (n_u, T), K (n_u, n_x T), theta (n_p, 1)) -> (centres (n_x, T),
    <set_name> (n_x, sum of the sets' widths))``, gains and sets stacked horizontally.
    Works for any object with ``n_x``, ``n_u``, ``n_parameters`` and
    ``rollout(x0, k, gains, theta)``.
    """
    n_x, n_u = predictor.n_x, predictor.n_u
    x0 = ca.MX.sym("x0", n_x)
    k = ca.MX.sym("k", n_u, horizon)
    K = ca.MX.sym("K", n_u, n_x * horizon)
    theta = ca.MX.sym("theta", predictor.n_parameters)
    gains = [K[:, t * n_x:(t + 1) * n_x] for t in range(horizon)]
    centres, sets = predictor.rollout(x0, k, gains, theta)
    return ca.Function(name, [x0, k, K, theta], [ca.hcat(centres), ca.hcat(sets)],
                       ["x0", "k", "K", "theta"], ["centres", set_name])


class TubePredictorBase(ABC):
    """Checks and stores the inputs every tube predictor takes (see the subclasses).

    A subclass sets ``_rollout_name`` and ``_set_name`` (the name of its CasADi rollout
    function and of that function's set output), calls :meth:`_setup` from its
    ``__init__`` and implements the abstract methods (``_box_set``, ``_add_noise``,
    ``one_step``, ``rollout``, ``_numeric_step``, ``_numeric_reach``,
    ``_remainder_constants``).
    """

    _rollout_name: str
    _set_name: str

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        missing = [name for name in ("_rollout_name", "_set_name") if not hasattr(cls, name)]
        if missing:
            raise TypeError(f"{cls.__name__} must set {', '.join(missing)}")

    def _setup(self, prior: PriorModel, model: ResidualModel,
               lipschitz: LipschitzConstants | GuaranteedTerms, beta: float,
               eigenvalue_bound: str, noise_shape: ArrayLike | None,
               weights: str, noise_box: ArrayLike | None = None) -> LipschitzConstants:
        """Validate and store the shared inputs; returns the stated constants (zeros with
        guaranteed ones, whose remainder is then ``self._guaranteed``).

        The noise bound, given as an ellipsoid ``noise_shape`` or a box ``noise_box``, is
        kept in both forms: ``self._noise`` the shape of an ellipsoid containing it (what
        the ellipsoid adds) and ``self._noise_widths`` the half-widths of a box containing
        it (what the zonotope adds); each is the given set itself where it has that form
        (:func:`safempc.models.noise.noise_ellipsoid`,
        :func:`safempc.models.noise.noise_half_widths`).

        Raises
        ------
        DimensionError
            Dimensions of prior, model, constants or noise bound disagree.
        ParameterError
            Wrong types, ``beta <= 0``, an unknown bound or weighting, a bad noise shape or
            box, or both.
        """
        if not isinstance(prior, PriorModel):
            raise ParameterError(f"prior must be a PriorModel, got {type(prior).__name__}")
        n_x, n_u = prior.n_x, prior.n_u
        self._beta = check_positive(beta, "beta")
        self._guaranteed: GuaranteedRemainder | None = None
        if isinstance(lipschitz, GuaranteedTerms):
            self._guaranteed = GuaranteedRemainder(
                lipschitz, n_x, ca.DM(np.asarray(prior.gradient_lipschitz, dtype=float)),
                self._beta, weights)
            if lipschitz.offset + lipschitz.size != int(model.n_parameters):
                raise DimensionError("lipschitz (GuaranteedTerms) must end at the model's "
                                     f"n_parameters = {model.n_parameters}")
            lipschitz = LipschitzConstants.zeros(n_x)
        if not isinstance(lipschitz, LipschitzConstants):
            raise ParameterError("lipschitz must be LipschitzConstants, got "
                                 f"{type(lipschitz).__name__}")
        if int(model.n_inputs) != n_x + n_u:
            raise DimensionError(f"model.n_inputs must be n_x + n_u = {n_x + n_u}, "
                                 f"got {model.n_inputs}")
        if int(model.n_outputs) != n_x:
            raise DimensionError(f"model.n_outputs must be n_x = {n_x}, got {model.n_outputs}")
        if lipschitz.n_outputs != n_x:
            raise DimensionError(f"lipschitz must have n_outputs = n_x = {n_x}, "
                                 f"got {lipschitz.n_outputs}")
        function = model.casadi_function()
        n_p = int(model.n_parameters)
        expected = [(n_x + n_u, 1), (n_p, 1)]
        if function.n_in() != 2 or [function.size_in(i) for i in range(2)] != expected:
            raise DimensionError(f"model.casadi_function() inputs must have shapes {expected}")
        out_expected = [(n_x, 1), (n_x, 1), (n_x, n_x + n_u)]
        if function.n_out() != 3 or [function.size_out(i) for i in range(3)] != out_expected:
            raise DimensionError(f"model.casadi_function() outputs must have shapes "
                                 f"{out_expected}")
        check_bound_name(eigenvalue_bound)
        self._eigenvalue_bound = eigenvalue_bound
        shape, box = check_noise_set(noise_shape, noise_box, n_x)
        self._noise = noise_ellipsoid(shape, box)
        self._noise_widths = noise_half_widths(shape, box)
        self._prior, self._model, self._residual = prior, model, function
        self._n_x, self._n_u, self._n_p = n_x, n_u, n_p
        self._h = prior.casadi_function()
        self._rollouts: dict[int, ca.Function] = {}
        return lipschitz

    @property
    def n_x(self) -> int:
        """State dimension."""
        return self._n_x

    @property
    def n_u(self) -> int:
        """Input dimension."""
        return self._n_u

    @property
    def n_parameters(self) -> int:
        """Length of the residual model's parameter vector ``theta``."""
        return self._n_p

    @property
    def beta(self) -> float:
        """Confidence scaling."""
        return self._beta

    @property
    def eigenvalue_bound(self) -> str:
        """Name of the ``lambda_max`` upper bound (used by the ellipsoid only)."""
        return self._eigenvalue_bound

    @property
    def weights(self) -> str | None:
        """With guaranteed constants, how the remainder's first- and zeroth-order mean terms
        combine (:data:`safempc.guaranteed_remainder.WEIGHTINGS`); None with stated ones."""
        return None if self._guaranteed is None else self._guaranteed.weights

    @property
    def noise_shape(self) -> NDArray[np.float64] | None:
        """Shape (n_x, n_x) of an ellipsoid ``E(0, W)`` containing the noise bound (the
        given ``noise_shape``, or the bounding ellipsoid of ``noise_box``), or None."""
        return None if self._noise is None else self._noise.copy()

    @property
    def noise_box(self) -> NDArray[np.float64] | None:
        """Half-widths (n_x,) of a box containing the noise bound (the given
        ``noise_box``, or the bounding box of ``noise_shape``), or None."""
        return None if self._noise_widths is None else self._noise_widths.copy()

    def _theta(self, theta: ArrayLike | None) -> NDArray[np.float64]:
        """``theta`` as a checked vector; default the model's current one."""
        if theta is None:
            theta = self._model.parameter_vector()
        return as_vector(np.ravel(np.asarray(theta, dtype=np.float64)), "theta",
                         self.n_parameters)

    def _rollout_arguments(self, x0: ArrayLike, k: ArrayLike, K: ArrayLike
                           ) -> tuple[NDArray[np.float64], NDArray[np.float64],
                                      NDArray[np.float64]]:
        """The checked numeric arguments of a whole-tube rollout.

        Parameters
        ----------
        x0 : array_like, shape (n_x,)
        k : array_like, shape (n_u, T)
        K : array_like, shape (T, n_u, n_x) or (n_u, n_x T)

        Returns
        -------
        x0 : ndarray, shape (n_x,)
        k : ndarray, shape (n_u, T)
        K : ndarray, shape (n_u, n_x T)
            The gains side by side, as the rollout functions take them.

        Raises
        ------
        DimensionError
            A shape that does not match the others or the predictor.
        NonFiniteError
            A non-finite entry.
        """
        x0_ = as_vector(x0, "x0", self.n_x)
        k_ = as_matrix(k, "k", self.n_u)
        horizon = k_.shape[1]
        K_ = as_array(K, "K")
        if K_.ndim == 3:
            K_ = as_array(K_, "K", shape=(horizon, self.n_u, self.n_x))
            K_ = np.hstack(list(K_)) if horizon else K_
        return x0_, k_, as_matrix(K_, "K", self.n_u, self.n_x * horizon)

    # the rollout ------------------------------------------------------------------------------
    def _rollout_loop(self, x0: Expr, k: Expr, K: Sequence[Expr], theta: Expr, step: Step
                      ) -> tuple[list[Expr], list[Expr], list[Expr]]:
        """``R_1..R_T`` from the point ``x0``: ``self._from_point``, then ``step`` for
        ``t = 1..T-1`` (``K[0]`` is unused because ``R_0`` is a point).

        Returns
        -------
        centres, sets, std : lists of T expressions
            The centres (n_x, 1), the sets and the model's std (n_x, 1) at the
            linearisation points ``(p_t, k_t)``, ``p_0 = x0``.
        """
        if not isinstance(k, (ca.SX, ca.MX, ca.DM)):
            k = ca.DM(as_matrix(k, "k", self.n_u))
        if k.shape[0] != self.n_u or k.shape[1] < 1:
            raise DimensionError(f"k must have shape ({self.n_u}, T) with T >= 1, "
                                 f"got {k.shape}")
        horizon = k.shape[1]
        if len(K) != horizon:
            raise DimensionError(f"K must hold T = {horizon} gains, got {len(K)}")
        centre, tube_set, std = self._from_point(x0, k[:, 0], theta)
        centres, sets, stds = [centre], [tube_set], [std]
        for t in range(1, horizon):
            centre, tube_set, std = step(centre, tube_set, K[t], k[:, t])
            centres.append(centre)
            sets.append(tube_set)
            stds.append(std)
        return centres, sets, stds

    def rollout_function(self, horizon: int) -> ca.Function:
        """A cached CasADi function of the tube over ``horizon`` steps.

        Signature ``(x0 (n_x, 1), k (n_u, T), K (n_u, n_x T), theta (n_p, 1)) ->
        (centres (n_x, T), sets)``, gains and sets stacked horizontally: the ellipsoid's
        ``shapes`` (n_x, n_x T), the zonotope's ``generators`` (n_x, sum_t m_t). Evaluate
        it with DM/NumPy or call it on MX symbols; ``predict`` is the validated numeric
        wrapper.
        """
        horizon = int(horizon)
        if horizon < 1:
            raise ParameterError(f"horizon must be >= 1, got {horizon}")
        if horizon not in self._rollouts:
            self._rollouts[horizon] = rollout_function(
                self, horizon, f"{self._rollout_name}_{horizon}", self._set_name)
        return self._rollouts[horizon]

    # numeric wrappers ------------------------------------------------------------------------
    def propagate(self, p: ArrayLike, S: ArrayLike, K: ArrayLike, k: ArrayLike, /,
                  theta: ArrayLike | None = None) -> tuple[NDArray[np.float64],
                                                           NDArray[np.float64]]:
        """Validated numeric one step (see ``one_step``).

        Parameters
        ----------
        p : array_like, shape (n_x,)
        S : array_like
            The set: the ellipsoid's shape (n_x, n_x), symmetric PSD, or the zonotope's
            generators (n_x, m).
        K : array_like, shape (n_u, n_x)
        k : array_like, shape (n_u,)
        theta : array_like, shape (n_parameters,), optional
            Default: ``model.parameter_vector()``.

        Returns
        -------
        p_next : ndarray, shape (n_x,)
        S_next : ndarray
            Shape (n_x, n_x), or generators (n_x, m + generators per step).
        """
        p_, S_, K_, k_ = self._numeric_step(p, S, K, k)
        p_next, S_next = self.one_step(p_, S_, K_, k_, self._theta(theta))
        return np.asarray(p_next).ravel(), np.asarray(S_next)

    def remainder_terms(self, p: ArrayLike, S: ArrayLike, K: ArrayLike, k: ArrayLike, /,
                        theta: ArrayLike | None = None) -> dict[str, NDArray[np.float64]]:
        """The half-widths of one step's remainder box, split by where they come from.

        For diagnosis: which term makes a tube grow (and a problem infeasible). The terms
        add up to the box :meth:`propagate` uses (to rounding); with a metric the model
        terms use each output's reach ``l_j`` and the prior's term the Euclidean ``l``.

        Parameters
        ----------
        p, S, K, k, theta
            As for :meth:`propagate`.

        Returns
        -------
        dict of str to ndarray, each shape (n_x,)
            ``"confidence"`` ``beta sigma(a)`` at ``a = (p, k)``; ``"std_lipschitz"``
            ``beta L_sigma l_j``; ``"mean_curvature"`` ``L_dmu / 2 l_j^2``;
            ``"prior_curvature"`` ``L_dh / 2 l^2``; ``"reach"`` the reach radii ``l_j``:
            the Euclidean ``l`` for every output when the constants are Euclidean, and
            with a metric 0 for an output whose constants are both zero.

        Raises
        ------
        ParameterError
            With guaranteed constants (their remainder is not split this way).
        """
        if self._guaranteed is not None:
            raise ParameterError("remainder_terms splits the Lipschitz-constant remainder; "
                                 "with guaranteed constants use propagate")
        p_, S_, K_, k_ = self._numeric_step(p, S, K, k)
        _, std, _ = self._residual(np.concatenate([p_, k_]), self._theta(theta))
        reach, euclidean = self._numeric_reach(S_, K_)
        constants = self._remainder_constants()
        return {"confidence": self._beta * np.asarray(std).ravel(),
                "std_lipschitz": self._beta * constants["std_lipschitz"] * reach,
                "mean_curvature": 0.5 * constants["mean_curvature"] * reach ** 2,
                "prior_curvature": 0.5 * constants["prior_curvature"] * euclidean ** 2,
                "reach": reach}

    def one_step_from_point(self, x: Expr, u: Expr, theta: Expr) -> tuple[Expr, Expr]:
        """``R_1`` from the point ``x`` under the input ``u``: the centre ``h + mu`` and the
        box ``+- beta sigma`` in the set's form (the ellipsoid ``E(., n diag((beta
        sigma)^2))``, the zonotope ``Z(., diag(beta sigma))``), plus the noise bound.

        Parameters
        ----------
        x : shape (n_x, 1)
        u : shape (n_u, 1)
        theta : shape (n_parameters, 1)

        Returns
        -------
        centre : shape (n_x, 1)
        set : the shape (n_x, n_x) or the generators (n_x, generators_per_step())
            CasADi expressions (DM for numeric input).
        """
        return self._from_point(x, u, theta)[:2]

    def _from_point(self, x: Expr, u: Expr, theta: Expr) -> tuple[Expr, Expr, Expr]:
        """``(centre, set, std)`` of ``R_1`` (:meth:`one_step_from_point`)."""
        x = casadi_matrix(x, "x", self.n_x, 1, column=True)
        u = casadi_matrix(u, "u", self.n_u, 1, column=True)
        theta = casadi_matrix(theta, "theta", self.n_parameters, 1, column=True)
        h, _, _ = call_inline(self._h, x, u)
        mean, std, _ = call_inline(self._residual, ca.vertcat(x, u), theta)
        return h + mean, self._add_noise(self._box_set(self._beta * std)), std

    # what a subclass provides ----------------------------------------------------------------
    @abstractmethod
    def _box_set(self, half_widths: Expr) -> Expr:
        """The box ``0 +- half_widths`` ((n_x, 1)) in the set's form (an outer ellipsoid's
        shape, or generators)."""

    @abstractmethod
    def _add_noise(self, S: Expr) -> Expr:
        """The set ``S`` plus the noise bound, in the set's form (``S`` without noise)."""

    @abstractmethod
    def one_step(self, p: Expr, S: Expr, K: Expr, k: Expr, theta: Expr
                 ) -> tuple[Expr, Expr]:
        """``(centre, set)`` of ``R+`` from the set ``(p, S)`` under ``u = K (x - p) + k``."""

    @abstractmethod
    def rollout(self, x0: Expr, k: Expr, K: Sequence[Expr], theta: Expr
                ) -> tuple[list[Expr], list[Expr]]:
        """The centres and sets of ``R_1..R_T`` from the point ``x0``."""

    @abstractmethod
    def _numeric_step(self, p: ArrayLike, S: ArrayLike, K: ArrayLike, k: ArrayLike
                      ) -> tuple[NDArray[np.float64], ...]:
        """``p`` (n_x,), the set, ``K`` (n_u, n_x), ``k`` (n_u,), validated."""

    @abstractmethod
    def _numeric_reach(self, S: NDArray[np.float64], K: NDArray[np.float64]
                       ) -> tuple[NDArray[np.float64], float]:
        """The reach radii ``l_j`` (n_x,) of the remainder's model terms (0 for an output
        without terms) and the Euclidean ``l`` of the prior's, for the set ``S``."""

    @abstractmethod
    def _remainder_constants(self) -> dict[str, NDArray[np.float64]]:
        """``prior_curvature``, ``mean_curvature``, ``std_lipschitz``, each (n_x,)."""
