"""The cautious-MPC baseline (Hewing-style): mean prediction, linearised covariance.

The method this package implements was compared against a cautious MPC that predicts the
mean of the learned model and propagates its uncertainty by linearisation,

    m_{t+1} = h(m_t, u_t) + mu(m_t, u_t),
    S_{t+1} = G_t S_t G_t^T + diag(sigma(m_t, u_t)^2) (+ noise covariance),
    G_t = (A_h + A_mu) + (B_h + B_mu) K_t,

and tightens the constraints with ``beta`` standard deviations of the predicted
uncertainty, ``H m_t + beta sqrt(H S_t H^T) <= h``, with **no** terminal safe set. Written as
ellipsoids, the tightened constraints are exactly the tube constraints on
``E(m_t, beta^2 S_t)``, so the baseline is the same controller (:class:`TubeMPC`) with
this predictor and without the terminal constraint. It gives no safety guarantee: the
linearised covariance is not an outer bound, and nothing ensures a return path.
"""

from __future__ import annotations

import casadi as ca
from numpy.typing import ArrayLike

from safempc.models._validation import as_matrix, check_positive, check_symmetric_psd
from safempc.models.dynamics import PriorModel
from safempc.models.exceptions import DimensionError, ParameterError
from safempc.models.residual import ResidualModel
from safempc.config import CautiousMPCConfig
from safempc.controller import BackupController, SolverFactory, TubeMPC, check_models
from safempc.tube_predictor import call_inline, rollout_function

__all__ = ["CautiousPredictor", "CautiousMPC"]


class CautiousPredictor:
    """Mean and linearised-covariance rollout with the predictor interface of
    :class:`safempc.predictor.EllipsoidalPredictor`; the shapes it returns are
    ``beta^2 S_t``.

    Parameters
    ----------
    prior : PriorModel
    model : ResidualModel
    beta : float
    noise_covariance : array_like, shape (n_x, n_x), optional
        Covariance of additive process noise, added at every step.
    """

    def __init__(self, prior: PriorModel, model: ResidualModel, beta: float,
                 noise_covariance: ArrayLike | None = None) -> None:
        if model.n_inputs != prior.n_x + prior.n_u or model.n_outputs != prior.n_x:
            raise DimensionError("model and prior dimensions do not match")
        self.prior = prior
        self.model = model
        self.beta = check_positive(beta, "beta")
        self._residual = model.casadi_function()
        self._h = prior.casadi_function()
        n_x = prior.n_x
        self._noise = ca.DM.zeros(n_x, n_x) if noise_covariance is None else ca.DM(
            check_symmetric_psd(as_matrix(noise_covariance, "noise_covariance", n_x, n_x),
                                "noise_covariance"))
        self._rollouts: dict[int, ca.Function] = {}

    @property
    def n_x(self) -> int:
        """State dimension."""
        return self.prior.n_x

    @property
    def n_u(self) -> int:
        """Input dimension."""
        return self.prior.n_u

    @property
    def n_parameters(self) -> int:
        """Length of the model's parameter vector."""
        return self.model.n_parameters

    def rollout(self, x0, k, K, theta):
        """Means ``m_1 .. m_T`` and shapes ``beta^2 S_1 .. beta^2 S_T``.

        Parameters
        ----------
        x0 : (n_x, 1); k : (n_u, T); K : list of T gains (n_u, n_x); theta : (n_p, 1)
        """
        centres, shapes, _ = self.rollout_with_std(x0, k, K, theta)
        return centres, shapes

    def rollout_with_std(self, x0, k, K, theta):
        """As :meth:`rollout`, plus the model's std at ``(m_t, k_t)``, t = 0..T-1."""
        n_x = self.n_x
        mean, cov = x0, ca.DM.zeros(n_x, n_x)
        centres, shapes, stds = [], [], []
        for t in range(k.shape[1]):
            u = k[:, t]
            mu, sigma, jac = call_inline(self._residual, ca.vertcat(mean, u), theta)
            h, A_h, B_h = call_inline(self._h, mean, u)
            G = (A_h + jac[:, :n_x]) + ca.mtimes(B_h + jac[:, n_x:], K[t])
            cov = ca.mtimes([G, cov, G.T]) + ca.diag(sigma ** 2) + self._noise
            mean = h + mu
            centres.append(mean)
            shapes.append(self.beta ** 2 * cov)
            stds.append(sigma)
        return centres, shapes, stds

    def rollout_function(self, horizon: int) -> ca.Function:
        """``(x0, k (n_u, T), K (n_u, n_x T), theta) -> (centres (n_x, T), shapes
        (n_x, n_x T))`` for numeric evaluation; built once per horizon and kept by this
        predictor."""
        horizon = int(horizon)
        if horizon < 1:
            raise ParameterError(f"horizon must be >= 1, got {horizon}")
        if horizon not in self._rollouts:
            self._rollouts[horizon] = rollout_function(self, horizon,
                                                       f"cautious_rollout_{horizon}")
        return self._rollouts[horizon]


class CautiousMPC(TubeMPC):
    """The cautious-MPC baseline: a :class:`TubeMPC` with the :class:`CautiousPredictor`
    and no terminal set.

    On failure it applies the shifted previous plan and then the backup, as SafeMPC does,
    but without SafeMPC's guarantee.

    Parameters
    ----------
    config : CautiousMPCConfig
        Its ``beta`` and ``noise_covariance`` set the predictor; it has no safe set and
        no Lipschitz constants.
    prior : PriorModel
    model : ResidualModel
    backup : callable
        ``backup(x) -> u``, applied when no plan is left; its ``Q`` and ``R`` weights give
        the default feedback gains.
    solver : callable, optional
        ``solver(problem) -> NLPSolver``; default the backend of ``config.solver``.

    Raises
    ------
    ParameterError
        ``config`` is not a :class:`CautiousMPCConfig`.
    DimensionError
        The prior or the model does not fit the configuration.
    """

    def __init__(self, config: CautiousMPCConfig, prior: PriorModel, model: ResidualModel,
                 backup: BackupController, solver: SolverFactory | None = None) -> None:
        if not isinstance(config, CautiousMPCConfig):
            raise ParameterError("config must be a CautiousMPCConfig")
        check_models(config, prior, model)
        predictor = CautiousPredictor(prior, model, config.beta,
                                      noise_covariance=config.noise_covariance)
        super().__init__(config, prior, model, backup, predictor, solver)
