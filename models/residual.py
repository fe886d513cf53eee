"""The interface of a learned residual model ``g(x, u)`` as the predictor sees it.

The ellipsoidal predictor accepts any object with this interface, not only the GP, so
tests can plug in a model whose error bound is known exactly.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import casadi as ca
import numpy as np
from numpy.typing import ArrayLike, NDArray

from models._validation import as_vector
from models.exceptions import ParameterError

__all__ = ["ResidualModel", "LipschitzConstants"]


@runtime_checkable
class ResidualModel(Protocol):
    """A statistical model of the residual ``g(z)``, ``z = (x, u)``, with calibrated bounds.

    The promise the safety tube relies on: ``|g_j(z) - mean_j(z)| <= beta * std_j(z)`` for
    every output ``j`` and every ``z`` in the operating region.
    """

    @property
    def n_inputs(self) -> int:
        """Width of ``z = (x, u)``: n_x + n_u."""

    @property
    def n_outputs(self) -> int:
        """Number of outputs: n_x."""

    @property
    def n_parameters(self) -> int:
        """Length of the numeric parameter vector ``theta``."""

    def casadi_function(self) -> ca.Function:
        """A CasADi function ``(z, theta) -> (mean, std, mean_jacobian)``.

        Inputs: ``z`` shape (n_inputs, 1), ``theta`` shape (n_parameters, 1). Outputs: the
        mean, shape (n_outputs, 1); the standard deviation, shape (n_outputs, 1), smooth and
        strictly positive; the mean's Jacobian d mean / d z, shape (n_outputs, n_inputs).
        The graph must not change when the data change: all data enter through ``theta``.
        The same function object is returned on every call.
        """

    def parameter_vector(self) -> NDArray[np.float64]:
        """The current numeric value of ``theta``, shape (n_parameters,)."""


@dataclass(frozen=True)
class LipschitzConstants:
    """Lipschitz constants of a residual model, per output, over its operating region.

    Parameters
    ----------
    std : array_like, shape (n_outputs,)
        ``|std_j(z) - std_j(z')| <= std[j] * ||z - z'||``.
    mean_gradient : array_like, shape (n_outputs,)
        ``||grad mean_j(z) - grad mean_j(z')|| <= mean_gradient[j] * ||z - z'||``.
    """

    std: NDArray[np.float64]
    mean_gradient: NDArray[np.float64]

    def __post_init__(self) -> None:
        std = as_vector(self.std, "std")
        grad = as_vector(self.mean_gradient, "mean_gradient", std.shape[0])
        for name, values in (("std", std), ("mean_gradient", grad)):
            if np.any(values < 0):
                raise ParameterError(f"Lipschitz constants {name} must be non-negative")
        std.setflags(write=False)
        grad.setflags(write=False)
        object.__setattr__(self, "std", std)
        object.__setattr__(self, "mean_gradient", grad)

    @property
    def n_outputs(self) -> int:
        """Number of outputs."""
        return int(self.std.shape[0])

    @classmethod
    def zeros(cls, n_outputs: int) -> "LipschitzConstants":
        """All-zero constants: a model with constant std and affine mean."""
        return cls(np.zeros(n_outputs), np.zeros(n_outputs))

    def scaled(self, factor: float) -> "LipschitzConstants":
        """Both constants multiplied by a safety factor >= 1."""
        return LipschitzConstants(self.std * factor, self.mean_gradient * factor)


