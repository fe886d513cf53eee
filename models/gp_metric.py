"""The GP kernel's own metric and the guaranteed Lipschitz bound of the posterior std.

For a stationary kernel ``s^2 rho(delta)`` plus a linear kernel ``v z^T z'`` on mapped
inputs ``P z``, the kernel metric of output ``j`` is
``M_j = c_j^2 P^T diag(kappa s_j^2 / l_j^2 + v_j) P`` with the target scale ``c_j``,
lengthscales ``l_j`` and ``kappa = 1`` (RBF) or ``5/3`` (Matern-5/2). The posterior std
is 1-Lipschitz in ``||.||_M`` for any data (Bochner's theorem; see
``GPResidualModel.std_lipschitz_bound``). These are closed forms of the hyperparameters
only: no data, no sampling.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from .exceptions import ParameterError
from .kernels import GPHyperparameters

__all__ = ["LIPSCHITZ_METRICS", "check_metric_name", "kernel_rates", "metric_factors",
           "gram", "std_lipschitz_bound"]

LIPSCHITZ_METRICS: tuple[str, ...] = ("euclidean", "kernel")
"""The norms Lipschitz constants can be stated in (see ``GPResidualModel.kernel_metric``)."""


def check_metric_name(metric: str) -> None:
    """Raise :class:`ParameterError` unless ``metric`` is one of :data:`LIPSCHITZ_METRICS`."""
    if metric not in LIPSCHITZ_METRICS:
        raise ParameterError(f"metric must be one of {LIPSCHITZ_METRICS}, got {metric!r}")


def kernel_rates(hyp: GPHyperparameters, kernel: str) -> NDArray[np.float64]:
    """``kappa s_j^2 / l_j^2 + v_j`` per output and mapped input, shape (n_outputs, d):
    the kernel metric's weights on the standardised scale."""
    kappa = 1.0 if kernel == "rbf" else 5.0 / 3.0
    return kappa * hyp.signal_variance[:, None] / hyp.lengthscales ** 2 \
        + hyp.linear_variance[:, None]


def metric_factors(hyp: GPHyperparameters, kernel: str, input_map: NDArray[np.float64]
                   ) -> NDArray[np.float64]:
    """``R_j = c_j diag(sqrt(kappa s_j^2 / l_j^2 + v_j)) P``, shape (n_outputs, d, n_inputs),
    with ``M_j = R_j^T R_j``."""
    roots = hyp.target_scale[:, None] * np.sqrt(kernel_rates(hyp, kernel))
    return roots[:, :, None] * input_map[None]


def gram(factors: NDArray[np.float64]) -> NDArray[np.float64]:
    """``R_j^T R_j`` for factors of shape (n_outputs, d, n_inputs)."""
    return np.einsum("jdi,jdk->jik", factors, factors)


def std_lipschitz_bound(hyp: GPHyperparameters, kernel: str, input_map: NDArray[np.float64],
                        metric: str) -> NDArray[np.float64]:
    """The guaranteed Lipschitz constant of the posterior std per output, shape
    (n_outputs,): 1 in the kernel metric, ``c_j ||P|| sqrt(max_d rate_jd)`` in the
    Euclidean norm."""
    check_metric_name(metric)
    if metric == "kernel":
        return np.ones(hyp.target_scale.shape[0])
    map_norm = float(np.linalg.norm(input_map, 2))
    return hyp.target_scale * map_norm * np.sqrt(kernel_rates(hyp, kernel).max(axis=1))
