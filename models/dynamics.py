"""Prior models ``h(x, u)`` of the dynamics: linear and CasADi-expressible nonlinear.

A prior is evaluated numerically (NumPy, batched), symbolically (CasADi SX or MX column
vectors), and provides its Jacobians and per-output Lipschitz constants of its gradient,
which the ellipsoidal predictor needs for the linearisation remainder.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Callable, Union

import casadi as ca
import numpy as np
from numpy.typing import ArrayLike, NDArray

from ._validation import as_array, as_matrix, as_vector, check_count, check_nonnegative
from .exceptions import DimensionError, ParameterError

__all__ = ["PriorModel", "LinearModel", "NonlinearModel", "Symbolic"]

Symbolic = Union[ca.SX, ca.MX, ca.DM]


class PriorModel(ABC):
    """A known, deterministic model ``x_next = h(x, u)`` of a discrete-time system.

    Subclasses implement :meth:`symbolic`; numeric evaluation and Jacobians follow from it
    unless a subclass provides faster closed forms.

    Parameters
    ----------
    n_x, n_u : int
        State and input dimensions.
    gradient_lipschitz : array_like, shape (n_x,), optional
        See :attr:`gradient_lipschitz`. May be omitted only for an ``h`` that is affine in
        ``(x, u)`` (then it is 0); otherwise :class:`ParameterError` is raised.
    """

    def __init__(self, n_x: int, n_u: int, gradient_lipschitz: ArrayLike | None = None):
        try:   # not truncated: 2.7 states is an error, not 2
            self._n_x, self._n_u = check_count(n_x, "n_x"), check_count(n_u, "n_u")
        except ParameterError as error:
            raise DimensionError(str(error)) from None
        x = ca.SX.sym("x", self._n_x)
        u = ca.SX.sym("u", self._n_u)
        out = self.symbolic(x, u)
        if gradient_lipschitz is None:
            xu = ca.vertcat(x, u)
            if ca.depends_on(ca.jacobian(out, xu), xu):
                raise ParameterError(
                    f"{type(self).__name__} is not affine in (x, u), so it needs "
                    "gradient_lipschitz: the curvature of h enters the safety tube, and 0 "
                    "(the default, right for an affine h only) would be unsafe")
            lipschitz = np.zeros(self._n_x)
        else:
            lipschitz = as_vector(gradient_lipschitz, "gradient_lipschitz", self._n_x)
            for value in lipschitz:
                check_nonnegative(value, "gradient_lipschitz")
        lipschitz.setflags(write=False)
        self._gradient_lipschitz = lipschitz
        self._function = ca.Function("h", [x, u], [out, ca.jacobian(out, x),
                                                   ca.jacobian(out, u)],
                                     ["x", "u"], ["x_next", "A", "B"])

    @property
    def n_x(self) -> int:
        """State dimension."""
        return self._n_x

    @property
    def n_u(self) -> int:
        """Input dimension."""
        return self._n_u

    @property
    def gradient_lipschitz(self) -> NDArray[np.float64]:
        """Per-output Lipschitz constants of the gradient of ``h``, shape (n_x,).

        ``|| grad h_j(a) - grad h_j(a') || <= L_j || a - a' ||`` for ``a = (x, u)``; zero for
        a linear model.
        """
        return self._gradient_lipschitz

    @abstractmethod
    def symbolic(self, x: Symbolic, u: Symbolic) -> Symbolic:
        """``h(x, u)`` as a CasADi expression of column vectors of shape (n_x, 1), (n_u, 1)."""

    def __call__(self, x: ArrayLike, u: ArrayLike) -> NDArray[np.float64]:
        """Evaluate ``h`` numerically.

        Parameters
        ----------
        x : array_like, shape (n_x,) or (N, n_x)
        u : array_like, shape (n_u,) or (N, n_u)

        Returns
        -------
        ndarray, shape (n_x,) or (N, n_x)
        """
        xs, us, single = self._batch(x, u)
        out = np.asarray(self._function.map(xs.shape[0])(xs.T, us.T)[0]).T
        return out[0] if single else out

    def jacobians(self, x: ArrayLike, u: ArrayLike) -> tuple[NDArray[np.float64],
                                                              NDArray[np.float64]]:
        """Jacobians ``(A, B) = (dh/dx, dh/du)`` at one point, shapes (n_x, n_x), (n_x, n_u)."""
        xv = as_vector(x, "x", self.n_x)
        uv = as_vector(u, "u", self.n_u)
        _, A, B = self._function(xv, uv)
        return np.asarray(A), np.asarray(B)

    def casadi_function(self) -> ca.Function:
        """``(x (n_x,1), u (n_u,1)) -> (x_next (n_x,1), A (n_x,n_x), B (n_x,n_u))``, an SX
        function of ``h`` and its Jacobians (the same object on every call)."""
        return self._function

    def symbolic_jacobians(self, x: Symbolic, u: Symbolic) -> tuple[Symbolic, Symbolic]:
        """Jacobians ``(A, B)`` as CasADi expressions at symbolic ``(x, u)``."""
        _, A, B = self._function(x, u)
        return A, B

    def _batch(self, x: ArrayLike, u: ArrayLike) -> tuple[NDArray[np.float64],
                                                          NDArray[np.float64], bool]:
        xa = np.asarray(x, dtype=np.float64)
        single = xa.ndim == 1
        xs = as_array(np.atleast_2d(xa), "x", shape=(None, self.n_x))
        us = as_array(np.atleast_2d(np.asarray(u, dtype=np.float64)), "u",
                      shape=(xs.shape[0], self.n_u))
        return xs, us, single


class LinearModel(PriorModel):
    """The linear prior ``h(x, u) = A x + B u``.

    Parameters
    ----------
    A : array_like, shape (n_x, n_x)
    B : array_like, shape (n_x, n_u)
    """

    def __init__(self, A: ArrayLike, B: ArrayLike):
        A_ = as_matrix(A, "A")
        if A_.shape[0] != A_.shape[1]:
            raise DimensionError(f"A must be square, got shape {A_.shape}")
        B_ = as_matrix(B, "B", A_.shape[0])
        A_.setflags(write=False)
        B_.setflags(write=False)
        self.A = A_
        self.B = B_
        super().__init__(A_.shape[0], B_.shape[1])

    def symbolic(self, x: Symbolic, u: Symbolic) -> Symbolic:
        return ca.mtimes(ca.DM(self.A), x) + ca.mtimes(ca.DM(self.B), u)

    def __call__(self, x: ArrayLike, u: ArrayLike) -> NDArray[np.float64]:
        xs, us, single = self._batch(x, u)
        out = xs @ self.A.T + us @ self.B.T
        return out[0] if single else out

    def jacobians(self, x: ArrayLike, u: ArrayLike) -> tuple[NDArray[np.float64],
                                                              NDArray[np.float64]]:
        as_vector(x, "x", self.n_x)
        as_vector(u, "u", self.n_u)
        return self.A.copy(), self.B.copy()

    def __repr__(self) -> str:
        return f"LinearModel(n_x={self.n_x}, n_u={self.n_u})"


class NonlinearModel(PriorModel):
    """A nonlinear prior given by any CasADi-expressible function.

    Parameters
    ----------
    function : callable
        ``function(x, u) -> x_next`` on CasADi column vectors of shape (n_x, 1) and
        (n_u, 1); must use only operations CasADi supports on SX and MX.
    n_x, n_u : int
        State and input dimensions.
    gradient_lipschitz : array_like, shape (n_x,)
        Per-output Lipschitz constants of the gradient of ``h`` over the region where the
        model is used. They enter the safety tube; the user is responsible for them being
        upper bounds.
    """

    def __init__(self, function: Callable[[Symbolic, Symbolic], Symbolic], n_x: int,
                 n_u: int, gradient_lipschitz: ArrayLike):
        self._user_function = function
        super().__init__(n_x, n_u, gradient_lipschitz)
        probe = self._function.size_out(0)
        if probe != (self.n_x, 1):
            raise DimensionError(f"function must return shape ({self.n_x}, 1), got {probe}")

    def symbolic(self, x: Symbolic, u: Symbolic) -> Symbolic:
        return self._user_function(x, u)

    def __repr__(self) -> str:
        return f"NonlinearModel(n_x={self.n_x}, n_u={self.n_u})"
