"""The remainder of one tube step with the GP's guaranteed constants (DESIGN 7).

For output ``j`` and a set ``R`` around the linearisation point ``a = (p, k)``, with
``z - a = S (x - p)``, ``S = [I; K]``, the true residual lies in
``mu_j(z) +- beta sigma_j(z)``, and ``mu_j = lin_j^T z + f_s,j(z) + const`` splits into the
linear kernel's part (exact in the linear map) and the stationary part ``f_s,j``. With the
constants of :mod:`safempc.models.gp_bounds` and a weight ``w_j`` in ``[0, 1]``::

    f_s(z) - f_s(a) - w grad f_s(a)^T (z - a)
        = w [f_s(z) - f_s(a) - grad f_s(a)^T (z - a)] + (1 - w) [f_s(z) - f_s(a)]

so the linear map keeps ``lin_j + w_j grad f_s,j(a)`` (``grad f_s = grad mu - lin``) and the
remainder box has the half-width::

    d_j = L_dh_j / 2 l^2                               (prior curvature, Euclidean reach l)
        + w_j C_j / 2 r_j^2 + (1 - w_j) N_j phi(r_j)  (first / zeroth order, (b) / (c))
        + beta (sigma_j(a) + s_j + t_j)                (std at a plus its increase, (a))

with the reaches ``r_j = max ||D_j S (x - p)||``, ``s_j = max ||R_s,j S (x - p)||`` and
``t_j = max ||R_l,j S (x - p)||`` over ``R`` (each a sound upper bound supplied by the tube:
an eigenvalue bound for an ellipsoid, the interval hull for a zonotope). Any ``w_j`` in
``[0, 1]`` that depends on the set and not on the point in it is sound.
``weights="auto"`` takes ``w_j = R0 / (R0 + R1)`` of the zeroth- and first-order terms at
the same reach: a smooth blend whose remainder ``2 R0 R1 / (R0 + R1)`` is at most twice
the smaller one (and the linear map follows the same weight, which keeps the step sound at
every iterate of the solver). ``weights="min"`` takes the smaller term exactly per output
(``w_j = 1`` where ``R1 <= R0``, else 0); the linear map then jumps where the two terms
cross, so the NLP is not smooth there. On the cart-pole's first-episode GPs (six seeds,
from the origin, ``k = 0``, LQR gains) the exact minimum makes the zonotope 0.6 % smaller
at T = 3 and 2.7 % at T = 5 and the ellipsoid 2.4 % and 6.4 % (medians of the largest
half-width or semi-axis, ``python -m experiments.diagnostics.cartpole_tube_sizes``), so
``"auto"`` is the default.
"""

from __future__ import annotations

from typing import Callable, Union

import casadi as ca

from safempc.models.gp_bounds import casadi_increment_factor, casadi_unpack
from safempc.models.guaranteed_residual import GuaranteedTerms
from safempc.models.exceptions import DimensionError, ParameterError

__all__ = ["GuaranteedRemainder", "WEIGHTINGS"]

Expr = Union[ca.SX, ca.MX, ca.DM]

#: How the first- and zeroth-order mean terms are weighted per output.
WEIGHTINGS = ("auto", "first", "zeroth", "min")

#: Keeps ``R0 + R1`` away from zero in the automatic weight (the weight stays in [0, 1]).
_WEIGHT_FLOOR = 1e-30


class GuaranteedRemainder:
    """Builds one step's linear-map rows and remainder box from the constants in ``theta``.

    Parameters
    ----------
    terms : GuaranteedTerms
        Where the constants sit in ``theta`` (from :meth:`GuaranteedResidual.terms`).
    n_x : int
        Number of outputs (the state dimension).
    prior_curvature : DM, shape (n_x, 1)
        ``L_dh``, the Lipschitz constants of the prior's gradient.
    beta : float
        Confidence scaling.
    weights : {"auto", "first", "zeroth", "min"}, default "auto"
        See the module docstring.
    """

    def __init__(self, terms: GuaranteedTerms, n_x: int, prior_curvature: ca.DM, beta: float,
                 weights: str = "auto") -> None:
        if not isinstance(terms, GuaranteedTerms):
            raise ParameterError(f"terms must be GuaranteedTerms, got {type(terms).__name__}")
        if terms.n_outputs != n_x:
            raise DimensionError(f"the guaranteed constants have {terms.n_outputs} outputs, "
                                 f"need n_x = {n_x}")
        if weights not in WEIGHTINGS:
            raise ParameterError(f"weights must be one of {WEIGHTINGS}, got {weights!r}")
        self.terms = terms
        self.n_x = n_x
        self.prior_curvature = prior_curvature
        self.beta = beta
        self.weights = weights

    def constants(self, theta: Expr) -> list[dict[str, Expr]]:
        """Per output the entries of the constants in ``theta`` (see ``casadi_unpack``)."""
        start = self.terms.offset
        block = theta[start:start + self.terms.size]
        return casadi_unpack(block, self.terms.n_outputs, self.terms.layout.n_inputs)

    def apply(self, theta: Expr, jacobian: Expr, std: Expr, euclidean_reach: Expr,
              reach: Callable[[Expr], Expr]) -> tuple[Expr, Expr]:
        """The mean Jacobian to use in the linear map and the remainder half-widths.

        Parameters
        ----------
        theta : shape (n_parameters, 1)
        jacobian : shape (n_x, n_z)
            The GP mean's Jacobian at ``a``.
        std : shape (n_x, 1)
            ``sigma(a)``.
        euclidean_reach : scalar
            ``l``, a bound of ``max ||S (x - p)||`` (for the prior's curvature).
        reach : callable
            ``reach(F)`` for ``F`` of shape (n, n_z): a sound upper bound of
            ``max ||F S (x - p)||`` over the set.

        Returns
        -------
        jacobian_used : shape (n_x, n_z)
        half_widths : shape (n_x, 1)
        """
        rows, widths = [], []
        for j, c in enumerate(self.constants(theta)):
            r = reach(c["curvature_metric"])
            first = 0.5 * c["mean_curvature"] * r ** 2
            zeroth = c["stationary_norm"] * casadi_increment_factor(self.terms.kernel, r)
            if self.weights == "first":
                w = 1.0
            elif self.weights == "zeroth":
                w = 0.0
            elif self.weights == "min":
                w = ca.if_else(first <= zeroth, 1.0, 0.0)
            else:
                w = zeroth / (zeroth + first + _WEIGHT_FLOOR)
            linear = ca.transpose(c["linear_gradient"])
            rows.append(linear + w * (jacobian[j, :] - linear))
            std_increase = reach(c["std_stationary"]) + reach(c["std_linear"])
            widths.append(0.5 * self.prior_curvature[j] * euclidean_reach ** 2
                          + w * first + (1.0 - w) * zeroth
                          + self.beta * (std[j] + std_increase))
        return ca.vertcat(*rows), ca.vertcat(*widths)
