"""A GP residual whose parameter vector carries its guaranteed constants.

An NLP built once reads new data only through the model's parameter vector ``theta``
(DESIGN 4). The guaranteed constants of :mod:`safempc.models.gp_bounds` change with the
data too, so :class:`GuaranteedResidual` appends them to ``theta``::

    theta = [ gp.parameter_vector() | gp.guaranteed_constant_vector() ]

Its CasADi function is the GP's on the first part; a predictor built with
:meth:`GuaranteedResidual.terms` reads its remainder constants from the second part. Every
solve then plans with the constants of the data it plans on, with no rebuild and nothing
for the caller to refresh.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np
from numpy.typing import ArrayLike, NDArray

from .exceptions import ParameterError
from .gp import GPResidualModel
from .gp_bounds import ConstantsLayout, check_kernel

__all__ = ["GuaranteedResidual", "GuaranteedTerms"]


@dataclass(frozen=True)
class GuaranteedTerms:
    """Where a predictor finds the guaranteed constants: ``theta[offset:offset + size]``.

    Attributes
    ----------
    offset : int
        Start of the constants in ``theta``.
    layout : ConstantsLayout
        Their flat layout (per output: R_s, R_l, D, C, N, linear gradient).
    kernel : str
        The stationary kernel (for the zeroth-order increment factor).
    """

    offset: int
    layout: ConstantsLayout
    kernel: str

    @property
    def n_outputs(self) -> int:
        """Number of outputs the constants hold."""
        return self.layout.n_outputs

    @property
    def size(self) -> int:
        """Length of the constants in ``theta``."""
        return self.layout.size


class GuaranteedResidual:
    """Wraps a :class:`GPResidualModel` so that ``theta`` ends with its guaranteed constants.

    Parameters
    ----------
    gp : GPResidualModel
        Fitted, with a kernel that has guaranteed constants (``"matern52"``, ``"rbf"``).

    Raises
    ------
    ParameterError
        ``gp`` is not a GPResidualModel or its kernel has no guaranteed constants.
    NotFittedError
        ``gp`` was not fitted.

    Notes
    -----
    Data are added through :meth:`add` (or directly to ``gp``: the vector is recomputed on
    every :meth:`parameter_vector` call, ``O(m^3)`` per output, with ``m`` kept points).
    Other attributes are the GP's (``predict``, ``information_gain``, ...).
    """

    def __init__(self, gp: GPResidualModel) -> None:
        if not isinstance(gp, GPResidualModel):
            raise ParameterError(f"gp must be a GPResidualModel, got {type(gp).__name__}")
        check_kernel(gp.kernel)
        gp.parameter_vector()          # NotFittedError before a fit
        self.gp = gp
        self._layout = ConstantsLayout(gp.n_outputs, gp.n_inputs)
        self._function: ca.Function | None = None

    @property
    def n_inputs(self) -> int:
        """Width of ``z``."""
        return self.gp.n_inputs

    @property
    def n_outputs(self) -> int:
        """Number of outputs."""
        return self.gp.n_outputs

    @property
    def n_parameters(self) -> int:
        """The GP's ``theta`` plus the constants."""
        return self.gp.n_parameters + self._layout.size

    def terms(self) -> GuaranteedTerms:
        """Where the constants sit in :meth:`parameter_vector`, for the predictors."""
        return GuaranteedTerms(self.gp.n_parameters, self._layout, self.gp.kernel)

    def parameter_vector(self) -> NDArray[np.float64]:
        """``[gp.parameter_vector() | gp.guaranteed_constant_vector()]`` (a new array)."""
        return np.concatenate([self.gp.parameter_vector(), self.gp.guaranteed_constant_vector()])

    def casadi_function(self) -> ca.Function:
        """``(z, theta) -> (mean, std, mean_jacobian)``: the GP's on ``theta``'s first part."""
        if self._function is None:
            inner = self.gp.casadi_function()
            z = ca.MX.sym("z", self.n_inputs)
            theta = ca.MX.sym("theta", self.n_parameters)
            outputs = inner.call([z, theta[:self.gp.n_parameters]], True, False)
            self._function = ca.Function("guaranteed_residual", [z, theta], outputs,
                                         ["z", "theta"], ["mean", "std", "mean_jacobian"])
        return self._function

    def add(self, z: ArrayLike, y: ArrayLike, refit: bool = False) -> "GuaranteedResidual":
        """Add data to the GP (see :meth:`GPResidualModel.add`); returns self."""
        self.gp.add(z, y, refit=refit)
        return self

    def __getattr__(self, name: str) -> Any:
        if name == "gp":            # not yet set: no recursion while unpickling
            raise AttributeError(name)
        return getattr(self.gp, name)

    def __repr__(self) -> str:
        return f"GuaranteedResidual({self.gp!r})"
