"""What the ellipsoidal and the zonotope predictor share: checked inputs and properties.

Both propagate a tube of the prior ``h`` plus a learned residual, with Lipschitz constants
stated by the user (:class:`LipschitzConstants`) or the GP's guaranteed ones carried in the
residual's parameter vector (:class:`GuaranteedTerms`, remainder
:class:`safempc.guaranteed_remainder.GuaranteedRemainder`). :class:`TubePredictorBase`
validates that once and holds the common properties; each tube adds its own geometry.
"""

from __future__ import annotations

import casadi as ca
import numpy as np
from numpy.typing import ArrayLike, NDArray

from safempc.models._validation import as_array, as_matrix, as_vector, check_positive, \
    check_symmetric_psd
from safempc.models.dynamics import PriorModel
from safempc.models.exceptions import DimensionError, ParameterError
from safempc.models.guaranteed_residual import GuaranteedTerms
from safempc.models.residual import LipschitzConstants, ResidualModel
from safempc.eigen_bounds import check_bound_name
from safempc.guaranteed_remainder import GuaranteedRemainder

__all__ = ["TubePredictorBase"]


class TubePredictorBase:
    """Checks and stores the inputs every tube predictor takes (see the subclasses)."""

    def _setup(self, prior: PriorModel, model: ResidualModel,
               lipschitz: LipschitzConstants | GuaranteedTerms, beta: float,
               eigenvalue_bound: str, noise_shape: ArrayLike | None,
               weights: str) -> LipschitzConstants:
        """Validate and store the shared inputs; returns the stated constants (zeros with
        guaranteed ones, whose remainder is then ``self._guaranteed``).

        Raises
        ------
        DimensionError
            Dimensions of prior, model, constants or noise shape disagree.
        ParameterError
            Wrong types, ``beta <= 0``, an unknown bound or weighting, a bad noise shape.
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
        self._noise: NDArray[np.float64] | None = None
        if noise_shape is not None:
            self._noise = check_symmetric_psd(as_matrix(noise_shape, "noise_shape", n_x, n_x),
                                              "noise_shape")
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
    def noise_shape(self) -> NDArray[np.float64] | None:
        """Shape of the noise ellipsoid, or None."""
        return None if self._noise is None else self._noise.copy()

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
