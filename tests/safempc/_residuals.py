"""Small residual models with exactly known behaviour, for controller tests."""

from __future__ import annotations

import casadi as ca
import numpy as np
from numpy.typing import NDArray


class ConstantResidual:
    """``g = 0`` with a constant std: mean 0, std ``std``, zero Jacobian.

    Its error bound is exact when the true residual is zero; the Lipschitz constants of
    its std and mean gradient are zero.
    """

    def __init__(self, n_x: int, n_u: int, std: float = 1e-9) -> None:
        self.n_inputs = n_x + n_u
        self.n_outputs = n_x
        self.n_parameters = 1
        z = ca.MX.sym("z", self.n_inputs)
        theta = ca.MX.sym("theta", 1)
        zeros = ca.MX.zeros(n_x, 1)
        self._function = ca.Function(
            "constant_residual", [z, theta],
            [zeros + 0 * theta, ca.repmat(theta, n_x, 1), ca.MX.zeros(n_x, self.n_inputs)],
            ["z", "theta"], ["mean", "std", "mean_jacobian"])
        self._theta = np.array([std])
        self.added: list[tuple[NDArray[np.float64], NDArray[np.float64]]] = []

    def casadi_function(self) -> ca.Function:
        return self._function

    def parameter_vector(self) -> NDArray[np.float64]:
        return self._theta.copy()

    def add(self, z: NDArray[np.float64], y: NDArray[np.float64]) -> None:
        self.added.append((np.asarray(z), np.asarray(y)))
