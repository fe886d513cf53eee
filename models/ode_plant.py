"""A plant from one user-written vector field: ``Plant.from_ode(f, n_x, n_u, dt, ...)``.

The user writes ``f(x, u)`` (or ``f(x, u, p)`` with parameters ``p``) once, with CasADi
operations (``ca.sin``, ``ca.tanh``, ``ca.exp``, ``ca.if_else``, ...) or NumPy's
(``np.tanh`` on a CasADi symbol is traced through CasADi). ``x`` and ``u`` arrive as CasADi
columns of shapes (n_x, 1) and (n_u, 1), indexable as ``x[0]``; ``f`` returns a sequence
of n_x scalars or a column. From that one source the package derives the numeric and the
symbolic RK4 step, the Jacobians (automatic differentiation, never written by hand) and
the linearised prior (:meth:`Plant.prior`, with ``prior_parameters`` when they differ from
the true ones).
"""

from __future__ import annotations

import warnings
from typing import Any, Callable, Sequence

import casadi as ca
import numpy as np
from numpy.typing import ArrayLike, NDArray

from ._validation import as_array, as_vector, check_count, check_symmetric_psd
from .dynamics import Symbolic
from .exceptions import DimensionError, ParameterError
from .plant import Operations, Plant, frozen_array

__all__ = ["ODEPlant"]

Array = NDArray[np.float64]



def _names(value: Sequence[str] | None, name: str, length: int, prefix: str
           ) -> tuple[str, ...]:
    if value is None:
        return tuple(f"{prefix}{i}" for i in range(length))
    if isinstance(value, str) or not all(isinstance(item, str) for item in value):
        raise ParameterError(f"{name} must be a sequence of str, got {value!r}")
    names = tuple(value)
    if len(names) != length:
        raise DimensionError(f"{name} must hold {length} names, got {len(names)}")
    return names


def _halfspaces(value: tuple[ArrayLike, ArrayLike] | None, name: str, n_x: int
                ) -> tuple[Array, Array] | None:
    if value is None:
        return None
    try:
        H, h = value
    except (TypeError, ValueError):
        raise ParameterError(f"{name} must be a pair (H, h) with H x <= h") from None
    H_ = frozen_array(as_array(H, f"{name}[0]", shape=(None, n_x)))
    h_ = frozen_array(as_vector(h, f"{name}[1]", H_.shape[0]))
    return H_, h_


class ODEPlant(Plant[Any]):
    """A true plant ``dx/dt = f(x, u[, p])`` sampled with period ``dt`` (zero-order hold).

    Parameters
    ----------
    vector_field : callable
        ``f(x, u)``, or ``f(x, u, p)`` when ``parameters`` is given: the continuous-time
        right-hand side, with CasADi (or NumPy) operations on the CasADi columns
        ``x`` (n_x, 1) and ``u`` (n_u, 1); returns n_x scalars or a column.
    n_x, n_u : int
        State and input dimensions, >= 1.
    dt : float
        Sample period in seconds, > 0.
    input_lower, input_upper : array_like, shape (n_u,)
        Input bounds, ``input_lower < input_upper`` (required: the backup saturates to
        them).
    parameters : optional
        The true parameters passed to ``f`` as ``p`` (any object: a frozen dataclass, a
        dict, ...). Default None: ``f`` takes ``(x, u)``.
    prior_parameters : optional
        The parameters the prior is linearised with (:meth:`prior`); default the true ones.
    state_names, input_names : sequence of str, optional
        For plots and logs; default ``x0, x1, ...`` and ``u0, ...``.
    noise_std : array_like, shape (n_x,), optional
        Standard deviation of additive Gaussian process noise per state; default zeros.
    substeps : int, default 4
        RK4 substeps per sample period.
    state_constraints : (H, h), optional
        ``X = {x : H x <= h}``, H of shape (n_c, n_x); default None (``X = R^n``).
    safe_set : (H, h), optional
        A terminal safe set ``{x : H x <= h}``; without one :attr:`safe_set` raises.
    lqr_weights : (Q, R), optional
        Default LQR weights of the backup, shapes (n_x, n_x), (n_u, n_u); default
        identities.

    Raises
    ------
    ParameterError
        ``vector_field`` is not callable, fails on symbolic arguments, or a setting is
        invalid (names the argument).
    DimensionError
        ``vector_field`` returns other than n_x components, or an array has the wrong shape.
    """

    def __init__(self, vector_field: Callable[..., Any], n_x: int, n_u: int, dt: float, *,
                 input_lower: ArrayLike, input_upper: ArrayLike, parameters: Any = None,
                 prior_parameters: Any = None, state_names: Sequence[str] | None = None,
                 input_names: Sequence[str] | None = None,
                 noise_std: ArrayLike | None = None, substeps: int = 4,
                 state_constraints: tuple[ArrayLike, ArrayLike] | None = None,
                 safe_set: tuple[ArrayLike, ArrayLike] | None = None,
                 lqr_weights: tuple[ArrayLike, ArrayLike] | None = None) -> None:
        if not callable(vector_field):
            raise ParameterError(f"vector_field must be callable, got "
                                 f"{type(vector_field).__name__}")
        n_x, n_u = check_count(n_x, "n_x"), check_count(n_u, "n_u")
        self._f = vector_field
        self._takes_parameters = parameters is not None
        self.state_names = _names(state_names, "state_names", n_x, "x")
        self.input_names = _names(input_names, "input_names", n_u, "u")
        if lqr_weights is None:
            lqr_weights = (np.eye(n_x), np.eye(n_u))
        if not isinstance(lqr_weights, (tuple, list)) or len(lqr_weights) != 2:
            raise ParameterError(f"lqr_weights must be a pair (Q, R), got {lqr_weights!r}")
        Q = as_array(lqr_weights[0], "lqr_weights[0]", shape=(n_x, n_x))
        R = as_array(lqr_weights[1], "lqr_weights[1]", shape=(n_u, n_u))
        check_symmetric_psd(Q, "lqr_weights[0] (Q)")
        check_symmetric_psd(R, "lqr_weights[1] (R)", definite=True)
        self.default_lqr_weights = (frozen_array(Q), frozen_array(R))
        noise = np.zeros(n_x) if noise_std is None else noise_std
        super().__init__(parameters, dt, noise, input_lower, input_upper, substeps)
        self._prior_parameters = parameters if prior_parameters is None else prior_parameters
        self._state_constraints = _halfspaces(state_constraints, "state_constraints", n_x)
        self._safe_set = _halfspaces(safe_set, "safe_set", n_x)
        self._fields: dict[int, tuple[Any, ca.Function]] = {}
        self._numeric_function(parameters)          # traces f once: errors surface here
        if self._takes_parameters and prior_parameters is not None:
            self._numeric_function(prior_parameters)

    # the Plant contract ----------------------------------------------------------------
    @property
    def prior_parameters(self) -> Any:
        """The parameters :meth:`prior` is linearised with (default: the true ones)."""
        return self._prior_parameters

    @property
    def safe_set(self) -> tuple[Array, Array]:
        """The terminal safe set ``(H, h)`` given at construction.

        Raises
        ------
        ParameterError
            No safe set was given.
        """
        if self._safe_set is None:
            raise ParameterError(f"this {type(self).__name__} was given no safe_set: pass "
                                 "safe_set=(H, h) to its constructor")
        return self._safe_set

    @property
    def state_constraints(self) -> tuple[Array, Array] | None:
        """``(H, h)`` of the state constraints, or None (``X = R^n``)."""
        return self._state_constraints

    def _vector_field(self, x: Sequence[Any], u: Sequence[Any], p: Any,
                      ops: Operations) -> list[Any]:
        column = self._symbolic_field(ca.vertcat(*x), ca.vertcat(*u), p)
        return [column[i] for i in range(self.n_x)]

    def _symbolic_field(self, x: Symbolic, u: Symbolic, p: Any) -> Symbolic:
        if x.shape != (self.n_x, 1) or u.shape != (self.n_u, 1):
            raise DimensionError(f"x and u must be CasADi columns of shape ({self.n_x}, 1) "
                                 f"and ({self.n_u}, 1), got {x.shape} and {u.shape}")
        with warnings.catch_warnings():
            # np.tanh(x[0]) on a CasADi symbol is traced by CasADi, with a FutureWarning
            # about its NumPy mode that says nothing to the user of a plant.
            warnings.filterwarnings("ignore", category=FutureWarning, module="casadi")
            try:
                value = self._f(x, u, p) if self._takes_parameters else self._f(x, u)
            except Exception as error:   # noqa: BLE001 - re-raised with the argument named
                raise ParameterError(
                    f"vector_field failed on CasADi columns x ({self.n_x}, 1) and u "
                    f"({self.n_u}, 1): {type(error).__name__}: {error}. Write it with CasADi "
                    "(or NumPy) operations on x[i] and u[j]") from error
        return self._as_column(value)

    def _as_column(self, value: Any) -> Symbolic:
        if isinstance(value, (ca.SX, ca.MX, ca.DM)):
            column = value
        else:
            items = list(np.ravel(np.asarray(value, dtype=object)))
            column = ca.vertcat(*[ca.SX(item) if isinstance(item, (int, float, np.number))
                                  else item for item in items]) if items else ca.SX(0, 1)
        if column.shape == (1, self.n_x) and self.n_x > 1:
            column = column.T
        if column.shape != (self.n_x, 1):
            raise DimensionError(f"vector_field must return n_x = {self.n_x} components, "
                                 f"got shape {column.shape}")
        return column

    def _numeric_function(self, p: Any) -> ca.Function:
        cached = self._fields.get(id(p))
        if cached is None or cached[0] is not p:
            x, u = ca.SX.sym("x", self.n_x), ca.SX.sym("u", self.n_u)
            field = self._symbolic_field(x, u, p)
            free = [str(s) for s in ca.symvar(field)
                    if not (ca.depends_on(s, ca.vertcat(x, u)))] if isinstance(field, ca.SX) \
                else []
            if free or isinstance(field, ca.MX):
                raise ParameterError("vector_field must be built from x, u (and p) only; "
                                     f"it depends on other symbols {free}")
            cached = (p, ca.Function("vector_field", [x, u], [field]))
            self._fields[id(p)] = cached
        return cached[1]

    def _numeric_field(self, xs: Array, us: Array, p: Any) -> Array:
        out = self._numeric_function(p)(xs.T, us.T)   # CasADi maps over the columns
        return np.array(out, dtype=np.float64).reshape(self.n_x, -1).T

    def __repr__(self) -> str:
        name = getattr(self._f, "__name__", type(self._f).__name__)
        return (f"ODEPlant({name}, n_x={self.n_x}, n_u={self.n_u}, dt={self.dt}, "
                f"substeps={self.substeps})")
