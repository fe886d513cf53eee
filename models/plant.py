"""True plants: continuous-time physics, an RK4 sample-period step, constraints and priors.

Bring your own system with :meth:`Plant.from_ode` (or :class:`~safempc.models.ode_plant.ODEPlant`):
one vector field ``f(x, u)`` written with CasADi operations (or NumPy's, traced through
CasADi); the discrete step, the Jacobians (automatic differentiation) and the linearised
prior are derived from it.

A subclass of :class:`Plant` writes its ordinary differential equation once, in
:meth:`Plant._vector_field`, in terms of element-wise arithmetic and the ``sin``/``cos``
of a small operations table. The same source is evaluated on NumPy columns (batched
simulation) and on CasADi scalars (symbolic step), so the two cannot drift apart. Its
Jacobian comes from CasADi's automatic differentiation of that source unless the subclass
writes one by hand in :meth:`Plant._jacobian` (the shipped plants do; the tests check them
against automatic differentiation).

The discrete step holds the input constant over one sample period (zero-order hold) and
integrates with a fixed number of classical Runge-Kutta (RK4) substeps. The linearisation
for priors and backups is exact: the Jacobian at the origin, discretised with the matrix
exponential of the augmented matrix ``[[A_c, B_c], [0, 0]] * dt``.

This module is part of the leaf package ``safempc.models``: constraints and safe sets are
plain ``(H, h)`` arrays with ``H x <= h``, never ``safempc`` objects.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Any, Callable, Generic, Sequence, TypeVar

import casadi as ca
import numpy as np
import scipy.linalg
from numpy.typing import ArrayLike, NDArray

from ._validation import as_array, as_vector, check_nonnegative, check_positive
from .dynamics import LinearModel, Symbolic
from .exceptions import DimensionError, ParameterError

__all__ = ["Plant", "Operations", "NUMPY_OPERATIONS", "CASADI_OPERATIONS",
           "zoh_discretize", "halfspaces_from_polygon", "frozen_array"]

P = TypeVar("P")
Array = NDArray[np.float64]


@dataclass(frozen=True)
class Operations:
    """The elementary functions a vector field may call, for one numeric backend."""

    sin: Callable[[Any], Any]
    cos: Callable[[Any], Any]


NUMPY_OPERATIONS = Operations(sin=np.sin, cos=np.cos)
CASADI_OPERATIONS = Operations(sin=ca.sin, cos=ca.cos)


class Plant(ABC, Generic[P]):
    """A true, continuous-time plant sampled with period ``dt`` under zero-order hold.

    Parameters
    ----------
    parameters : frozen dataclass
        The true physical parameters (validated by the dataclass itself).
    dt : float
        Sample period in seconds, > 0.
    noise_std : array_like, shape (n_x,)
        Standard deviation of the additive Gaussian process noise per state, >= 0.
    input_lower, input_upper : array_like, shape (n_u,)
        Input bounds, ``input_lower < input_upper``.
    substeps : int
        Number of RK4 substeps per sample period, >= 1.

    Raises
    ------
    ParameterError
        A subclass that does not declare ``state_names``, ``input_names`` (tuples of
        strings) or ``default_lqr_weights`` (a pair of square arrays of matching sizes).

    Notes
    -----
    :meth:`step` applies the input as given, also outside ``[input_lower, input_upper]``:
    a controller that violates the bounds is a bug to be seen, not hidden by the plant.
    Use :meth:`clip_input` to saturate explicitly.
    """

    #: Default LQR weights ``(Q, R)`` of the backup controller, shapes (n_x, n_x), (n_u, n_u).
    default_lqr_weights: tuple[Array, Array]
    #: Names of the state components, for plots and logs.
    state_names: tuple[str, ...]
    #: Names of the input components, for plots and logs.
    input_names: tuple[str, ...]

    def __init__(self, parameters: P, dt: float, noise_std: ArrayLike,
                 input_lower: ArrayLike, input_upper: ArrayLike, substeps: int):
        self._parameters = parameters
        self._dt = check_positive(dt, "dt")
        n_x = len(_declared_names(self, "state_names"))
        n_u = len(_declared_names(self, "input_names"))
        _check_lqr_weights(getattr(self, "default_lqr_weights", None), n_x, n_u)
        noise = as_vector(noise_std, "noise_std", n_x).copy()
        for value in noise:
            check_nonnegative(value, "noise_std")
        lower = as_vector(input_lower, "input_lower", n_u).copy()
        upper = as_vector(input_upper, "input_upper", n_u).copy()
        if np.any(lower >= upper):
            raise ParameterError("input_lower must be < input_upper in every component")
        if isinstance(substeps, bool) or int(substeps) != substeps or substeps < 1:
            raise ParameterError(f"substeps must be an integer >= 1, got {substeps!r}")
        for array in (noise, lower, upper):
            array.setflags(write=False)
        self._noise_std, self._input_lower, self._input_upper = noise, lower, upper
        self._substeps = int(substeps)
        self._n_x, self._n_u = n_x, n_u
        self._ad_jacobians: dict[Any, tuple[P, ca.Function]] = {}

    # physics supplied by subclasses ----------------------------------------------------
    @abstractmethod
    def _vector_field(self, x: Sequence[Any], u: Sequence[Any], p: P,
                      ops: Operations) -> list[Any]:
        """The ODE right-hand side, component by component.

        ``x`` and ``u`` are sequences of scalars or of equally long NumPy columns (or CasADi
        scalars); only ``+ - * /``, powers and ``ops`` may be used.
        """

    def _jacobian(self, x: Array, u: Array, p: P) -> tuple[Array, Array]:
        """The Jacobian ``(df/dx, df/du)`` at one point, shapes (n_x, n_x), (n_x, n_u).

        By CasADi's automatic differentiation of :meth:`_vector_field` (compiled once per
        parameter object); a subclass may write it by hand instead.
        """
        key: Any = p   # frozen (hashable) parameters: equal ones share the function
        try:
            hash(p)
        except TypeError:
            key = ("id", id(p))
        cached = self._ad_jacobians.get(key)
        if cached is None or (isinstance(key, tuple) and cached[0] is not p):
            xs, us = ca.SX.sym("x", self.n_x), ca.SX.sym("u", self.n_u)
            field = self._symbolic_field(xs, us, p)
            cached = (p, ca.Function("jacobian", [xs, us],
                                     [ca.jacobian(field, xs), ca.jacobian(field, us)]))
            if len(self._ad_jacobians) >= 8:   # a few parameter sets, never a leak
                self._ad_jacobians.pop(next(iter(self._ad_jacobians)))
            self._ad_jacobians[key] = cached
        A, B = cached[1](x, u)
        return np.array(A, dtype=np.float64), np.array(B, dtype=np.float64)

    def ad_jacobian(self, x: ArrayLike, u: ArrayLike,
                    parameters: P | None = None) -> tuple[Array, Array]:
        """The Jacobians of the continuous dynamics by automatic differentiation.

        The same as :meth:`continuous_jacobian` for a plant without a hand-written
        Jacobian; for one with, the independent check of it.

        Parameters and returns as :meth:`continuous_jacobian`.
        """
        return self._jacobian_at(Plant._jacobian, x, u, parameters)

    def _jacobian_at(self, jacobian: Callable[..., tuple[Array, Array]], x: ArrayLike,
                     u: ArrayLike, parameters: P | None) -> tuple[Array, Array]:
        """``jacobian(self, x, u, p)`` at a checked point, ``p`` the true parameters by
        default."""
        xv = as_vector(x, "x", self.n_x)
        uv = as_vector(u, "u", self.n_u)
        return jacobian(self, xv, uv, self._parameters if parameters is None else parameters)

    @classmethod
    def from_ode(cls, vector_field: Callable[..., Any], n_x: int, n_u: int, dt: float,
                 **options: Any) -> "Plant[Any]":
        """A plant from one vector field ``f(x, u)`` (or ``f(x, u, p)``).

        Shorthand for :class:`safempc.models.ode_plant.ODEPlant`; see there for the
        options (bounds, names, noise, parameters, constraints, safe set).
        """
        from .ode_plant import ODEPlant
        return ODEPlant(vector_field, n_x, n_u, dt, **options)

    @property
    @abstractmethod
    def prior_parameters(self) -> P:
        """The deliberately wrong parameters from which :meth:`prior` is built."""

    @property
    @abstractmethod
    def safe_set(self) -> tuple[Array, Array]:
        """The terminal safe set ``X_safe = {x : H x <= h}`` as ``(H, h)``."""

    @property
    @abstractmethod
    def state_constraints(self) -> tuple[Array, Array] | None:
        """The state constraints ``X = {x : H x <= h}`` as ``(H, h)``, or None if X = R^n."""

    # properties ------------------------------------------------------------------------
    @property
    def parameters(self) -> P:
        """The true physical parameters."""
        return self._parameters

    @property
    def n_x(self) -> int:
        """State dimension."""
        return self._n_x

    @property
    def n_u(self) -> int:
        """Input dimension."""
        return self._n_u

    @property
    def dt(self) -> float:
        """Sample period in seconds."""
        return self._dt

    @property
    def substeps(self) -> int:
        """RK4 substeps per sample period."""
        return self._substeps

    @property
    def noise_std(self) -> Array:
        """Process-noise standard deviation per state, shape (n_x,)."""
        return self._noise_std

    @property
    def input_lower(self) -> Array:
        """Lower input bound, shape (n_u,)."""
        return self._input_lower

    @property
    def input_upper(self) -> Array:
        """Upper input bound, shape (n_u,)."""
        return self._input_upper

    # continuous time -------------------------------------------------------------------
    def continuous(self, x: ArrayLike, u: ArrayLike) -> Array:
        """The time derivative ``dx/dt = f_c(x, u)``.

        Parameters
        ----------
        x : array_like, shape (n_x,) or (N, n_x)
        u : array_like, shape (n_u,) or (N, n_u)

        Returns
        -------
        ndarray, shape (n_x,) or (N, n_x)
        """
        xs, us, single = self._batch(x, u)
        out = self._numeric_field(xs, us, self._parameters)
        return out[0] if single else out

    def continuous_symbolic(self, x: Symbolic, u: Symbolic) -> Symbolic:
        """``f_c(x, u)`` as a CasADi column of shape (n_x, 1), from the same source."""
        return self._symbolic_field(x, u, self._parameters)

    def continuous_jacobian(self, x: ArrayLike, u: ArrayLike,
                            parameters: P | None = None) -> tuple[Array, Array]:
        """The analytic Jacobians of the continuous dynamics at one point.

        Parameters
        ----------
        x : array_like, shape (n_x,)
        u : array_like, shape (n_u,)
        parameters : optional
            Parameters to use instead of the true ones.

        Returns
        -------
        A_c : ndarray, shape (n_x, n_x)
        B_c : ndarray, shape (n_x, n_u)
        """
        return self._jacobian_at(type(self)._jacobian, x, u, parameters)

    # discrete time ---------------------------------------------------------------------
    def step(self, x: ArrayLike, u: ArrayLike,
             rng: np.random.Generator | None = None) -> Array:
        """Advance the plant by one sample period with the input held constant.

        The input is applied as given, without clipping to the bounds.

        Parameters
        ----------
        x : array_like, shape (n_x,) or (N, n_x)
        u : array_like, shape (n_u,) or (N, n_u)
        rng : numpy.random.Generator, optional
            If given, Gaussian noise ``N(0, diag(noise_std**2))`` is added to the result;
            without it the step is deterministic.

        Returns
        -------
        ndarray, shape (n_x,) or (N, n_x)
        """
        xs, us, single = self._batch(x, u)
        p = self._parameters
        out = _rk4(lambda z: self._numeric_field(z, us, p), xs, self._dt, self._substeps)
        if rng is not None:
            if not isinstance(rng, np.random.Generator):
                raise ParameterError(
                    f"rng must be a numpy.random.Generator, got {type(rng).__name__}")
            out = out + rng.normal(size=out.shape) * self._noise_std
        return out[0] if single else out

    def step_symbolic(self, x: Symbolic, u: Symbolic) -> Symbolic:
        """The noise-free :meth:`step` as a CasADi expression of columns (n_x, 1), (n_u, 1)."""
        p = self._parameters
        return _rk4(lambda z: self._symbolic_field(z, u, p), x, self._dt, self._substeps)

    def clip_input(self, u: ArrayLike) -> Array:
        """Saturate ``u`` (shape (n_u,) or (N, n_u)) to the input bounds."""
        ua = np.asarray(u, dtype=np.float64)
        if ua.ndim == 2:
            ua = as_array(ua, "u", shape=(None, self.n_u))
        else:
            ua = as_vector(ua, "u", self.n_u)
        return np.clip(ua, self._input_lower, self._input_upper)

    def linearize(self, parameters: P | None = None) -> tuple[Array, Array]:
        """Linearise at the origin and discretise exactly with zero-order hold.

        Parameters
        ----------
        parameters : optional
            Parameters to use instead of the true ones.

        Returns
        -------
        A_d : ndarray, shape (n_x, n_x)
        B_d : ndarray, shape (n_x, n_u)
        """
        A_c, B_c = self.continuous_jacobian(np.zeros(self.n_x), np.zeros(self.n_u),
                                            parameters)
        return zoh_discretize(A_c, B_c, self._dt)

    def prior(self) -> LinearModel:
        """The linear prior ``h``: :meth:`linearize` with :attr:`prior_parameters`."""
        return LinearModel(*self.linearize(self.prior_parameters))

    # internals -------------------------------------------------------------------------
    def _numeric_field(self, xs: Array, us: Array, p: P) -> Array:
        columns = self._vector_field(list(xs.T), list(us.T), p, NUMPY_OPERATIONS)
        return np.stack(np.broadcast_arrays(*columns), axis=1)

    def _symbolic_field(self, x: Symbolic, u: Symbolic, p: P) -> Symbolic:
        if x.shape != (self.n_x, 1) or u.shape != (self.n_u, 1):
            raise DimensionError(f"x and u must be CasADi columns of shape ({self.n_x}, 1) "
                                 f"and ({self.n_u}, 1), got {x.shape} and {u.shape}")
        xs = [x[i] for i in range(self.n_x)]
        us = [u[j] for j in range(self.n_u)]
        return ca.vertcat(*self._vector_field(xs, us, p, CASADI_OPERATIONS))

    def _batch(self, x: ArrayLike, u: ArrayLike) -> tuple[Array, Array, bool]:
        xa = np.asarray(x, dtype=np.float64)
        single = xa.ndim == 1
        if single:
            xs = as_vector(xa, "x", self.n_x)[None, :]
            us = as_vector(u, "u", self.n_u)[None, :]
        else:
            xs = as_array(xa, "x", shape=(None, self.n_x))
            us = as_array(u, "u", shape=(xs.shape[0], self.n_u))
        return xs, us, single

    def __repr__(self) -> str:
        return (f"{type(self).__name__}(parameters={self._parameters!r}, dt={self._dt}, "
                f"substeps={self._substeps})")


def _declared_names(plant: Any, attribute: str) -> tuple[str, ...]:
    """The plant's ``state_names`` or ``input_names``, checked to be a non-empty tuple of str."""
    names = getattr(plant, attribute, None)
    if names is None:
        raise ParameterError(f"{type(plant).__name__} must declare {attribute} (a tuple of "
                             "str, one per component)")
    if (not isinstance(names, (tuple, list)) or len(names) == 0
            or not all(isinstance(name, str) for name in names)):
        raise ParameterError(f"{attribute} must be a non-empty tuple of str, got {names!r}")
    return tuple(names)


def _check_lqr_weights(weights: Any, n_x: int, n_u: int) -> None:
    """``default_lqr_weights`` must be a pair of arrays of shapes (n_x, n_x), (n_u, n_u)."""
    if weights is None:
        raise ParameterError("the plant must declare default_lqr_weights = (Q, R), shapes "
                             f"({n_x}, {n_x}) and ({n_u}, {n_u})")
    if not isinstance(weights, (tuple, list)) or len(weights) != 2:
        raise ParameterError(f"default_lqr_weights must be a pair (Q, R), got {weights!r}")
    as_array(weights[0], "default_lqr_weights[0]", shape=(n_x, n_x))
    as_array(weights[1], "default_lqr_weights[1]", shape=(n_u, n_u))


def _rk4(field: Callable[[Any], Any], x: Any, dt: float, substeps: int) -> Any:
    """Classical RK4 with ``substeps`` equal steps over ``dt``; works on NumPy and CasADi."""
    h = dt / substeps
    for _ in range(substeps):
        k1 = field(x)
        k2 = field(x + (0.5 * h) * k1)
        k3 = field(x + (0.5 * h) * k2)
        k4 = field(x + h * k3)
        x = x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    return x


def zoh_discretize(A_c: ArrayLike, B_c: ArrayLike, dt: float) -> tuple[Array, Array]:
    """Exact zero-order-hold discretisation of ``dx/dt = A_c x + B_c u``.

    Parameters
    ----------
    A_c : array_like, shape (n_x, n_x)
    B_c : array_like, shape (n_x, n_u)
    dt : float
        Sample period, > 0.

    Returns
    -------
    A_d : ndarray, shape (n_x, n_x)
        ``expm(A_c dt)``.
    B_d : ndarray, shape (n_x, n_u)
        ``int_0^dt expm(A_c s) ds B_c``, from the exponential of the augmented matrix.
    """
    A = as_array(A_c, "A_c", ndim=2)
    if A.shape[0] != A.shape[1]:
        raise DimensionError(f"A_c must be square, got shape {A.shape}")
    B = as_array(B_c, "B_c", shape=(A.shape[0], None))
    period = check_positive(dt, "dt")
    n_x, n_u = B.shape
    augmented = np.zeros((n_x + n_u, n_x + n_u))
    augmented[:n_x, :n_x] = A
    augmented[:n_x, n_x:] = B
    exponential = scipy.linalg.expm(augmented * period)
    return exponential[:n_x, :n_x].copy(), exponential[:n_x, n_x:].copy()


def frozen_array(value: ArrayLike) -> Array:
    """A read-only float64 copy of ``value``, for arrays stored as class attributes."""
    array = np.array(value, dtype=np.float64)
    array.setflags(write=False)
    return array


def halfspaces_from_polygon(vertices: ArrayLike) -> tuple[Array, Array]:
    """Half-spaces ``(H, h)`` of a convex polygon given by counter-clockwise vertices.

    Parameters
    ----------
    vertices : array_like, shape (n_vertices, 2)
        Corners in counter-clockwise order, n_vertices >= 3.

    Returns
    -------
    H : ndarray, shape (n_vertices, 2)
        Outward unit normals; row i belongs to the edge from vertex i to vertex i + 1.
    h : ndarray, shape (n_vertices,)
    """
    points = as_array(vertices, "vertices", shape=(None, 2))
    if points.shape[0] < 3:
        raise DimensionError(f"vertices must hold at least 3 corners, got {points.shape[0]}")
    edges = np.roll(points, -1, axis=0) - points
    normals = np.column_stack([edges[:, 1], -edges[:, 0]])
    lengths = np.linalg.norm(normals, axis=1)
    if np.any(lengths == 0.0):
        raise ParameterError("vertices must be distinct")
    normals /= lengths[:, None]
    offsets = np.einsum("ij,ij->i", normals, points)
    if np.any(points @ normals.T > offsets + 1e-12 * max(1.0, np.abs(offsets).max())):
        raise ParameterError("vertices must describe a convex polygon in counter-clockwise "
                             "order")
    return normals, offsets
