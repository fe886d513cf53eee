"""The backup controller: a saturated discrete-time infinite-horizon LQR.

The backup ``pi_safe`` of Assumption 8 (5.9, 5.10) is applied whenever the MPC has no
plan left. It is an LQR of the true plant linearised and ZOH-discretised at the origin,
with its output clipped to the input bounds. The gain follows the package's sign
convention for affine laws ``u = K (x - p) + k``: ``u = K x``, i.e. ``K = -K_dlqr``.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import control
import numpy as np
from numpy.typing import ArrayLike, NDArray

from safempc.models._validation import as_array, as_matrix, as_vector, check_symmetric_psd
from safempc.models.exceptions import DimensionError, ParameterError
from safempc.models.dynamics import PriorModel
from safempc.models.plant import Plant

__all__ = ["LQRBackup", "check_backup", "default_gain"]

if TYPE_CHECKING:
    from safempc.polytope import Polytope

Array = NDArray[np.float64]


def check_backup(backup: Any, n_x: int, n_u: int, *, input_constraints: "Polytope | None" = None,
                 input_lower: ArrayLike | None = None, input_upper: ArrayLike | None = None,
                 where: str = "the plant's input bounds") -> None:
    """Raise unless ``backup`` can serve as the backup of a system with ``n_x`` states and
    ``n_u`` inputs whose admissible inputs are ``input_constraints`` (a polytope) or the box
    ``[input_lower, input_upper]``.

    The guarantee assumes that the backup's inputs are admissible. A backup that says
    where it saturates (``input_lower``, ``input_upper``, as :class:`LQRBackup`) must
    therefore saturate inside the admissible inputs: every input of its box must be
    admissible, checked exactly by the box's support function on each face (infinite
    bounds included). A backup that does not say (any callable) is taken as it is, and
    its sizes are checked where it states them (``n_x``, ``n_u``).

    Parameters
    ----------
    backup : callable
        ``backup(x) -> u``.
    n_x, n_u : int
    input_constraints : Polytope, optional
        The admissible inputs, dimension ``n_u``.
    input_lower, input_upper : array_like, shape (n_u,), optional
        Or the admissible inputs as a box.
    where : str
        What the admissible inputs are, for the message.

    Raises
    ------
    ParameterError
        ``backup`` is not callable, or saturates outside the admissible inputs.
    DimensionError
        Its ``n_x`` or ``n_u`` differ from the system's.
    """
    if not callable(backup):
        raise ParameterError(f"backup must be callable (backup(x) -> u), got "
                             f"{type(backup).__name__}")
    sizes = (getattr(backup, "n_x", n_x), getattr(backup, "n_u", n_u))
    if sizes != (n_x, n_u):
        raise DimensionError(f"backup has (n_x, n_u) = {sizes}, the system ({n_x}, {n_u})")
    lower, upper = getattr(backup, "input_lower", None), getattr(backup, "input_upper", None)
    if lower is None or upper is None:
        return
    lower = as_vector(lower, "backup.input_lower", n_u, finite=False)
    upper = as_vector(upper, "backup.input_upper", n_u, finite=False)
    if np.any(np.isnan(lower)) or np.any(np.isnan(upper)) or np.any(lower > upper):
        raise ParameterError(f"backup's bounds must be numbers with input_lower <= "
                             f"input_upper, got {lower.tolist()} and {upper.tolist()}")
    if input_constraints is not None:
        faces, offsets = input_constraints.H, input_constraints.h
    elif input_lower is not None and input_upper is not None:
        eye = np.eye(n_u)
        faces = np.vstack([eye, -eye])
        offsets = np.concatenate([as_vector(input_upper, "input_upper", n_u, finite=False),
                                  -as_vector(input_lower, "input_lower", n_u, finite=False)])
    else:
        return
    # max over the box of a^T u, face by face (0 where a_i = 0, even for an infinite bound)
    with np.errstate(invalid="ignore"):
        terms = (np.where(faces > 0, faces * upper, 0.0)
                 + np.where(faces < 0, faces * lower, 0.0))
    support = terms.sum(axis=1)
    # round-off of the sum: relative to its finite terms and the offset
    scale = np.abs(np.where(np.isfinite(terms), terms, 0.0)).sum(axis=1)
    excess = support - offsets
    with np.errstate(invalid="ignore"):
        outside = ~(excess <= 1e-9 * (scale + np.abs(np.where(np.isfinite(offsets), offsets,
                                                                 0.0))) + 1e-12)
    if np.any(outside):
        worst = int(np.flatnonzero(outside)[np.argmax(np.nan_to_num(excess[outside],
                                                                    nan=np.inf))])
        raise ParameterError(
            f"backup saturates at input_lower = {lower.tolist()}, input_upper = "
            f"{upper.tolist()}, outside {where}: its inputs reach {support[worst]:.6g} on "
            f"the face {np.round(faces[worst], 6).tolist()} u <= {offsets[worst]:.6g}. The "
            "guarantee assumes admissible backup inputs: saturate the backup inside them "
            "(LQRBackup(A, B, Q, R, input_lower, input_upper))")


class LQRBackup:
    """Saturated linear state feedback ``u = clip(K x, input_lower, input_upper)``.

    ``K`` is the infinite-horizon LQR gain of ``x+ = A x + B u`` for the cost
    ``sum x^T Q x + u^T R u``.

    Parameters
    ----------
    A : array_like, shape (n_x, n_x)
    B : array_like, shape (n_x, n_u)
    Q : array_like, shape (n_x, n_x)
        Symmetric positive semi-definite state weight.
    R : array_like, shape (n_u, n_u)
        Symmetric positive definite input weight.
    input_lower, input_upper : array_like, shape (n_u,)
        Saturation bounds, ``input_lower < input_upper``; infinite entries allowed.

    Attributes
    ----------
    gain : ndarray, shape (n_u, n_x)
        ``K`` with ``u = K x`` (the negative of :func:`control.dlqr`'s gain).
    cost_to_go : ndarray, shape (n_x, n_x)
        ``P``, the stabilising solution of the discrete algebraic Riccati equation.
    closed_loop_eigenvalues : ndarray, shape (n_x,)
        Eigenvalues of ``A + B K`` (complex in general), all inside the unit circle.

    Raises
    ------
    DimensionError, NonFiniteError
        Wrong shapes or non-finite entries.
    ParameterError
        ``Q`` not PSD, ``R`` not PD, bounds not ordered, or ``(A, B)`` not stabilisable
        for these weights.
    """

    def __init__(self, A: ArrayLike, B: ArrayLike, Q: ArrayLike, R: ArrayLike,
                 input_lower: ArrayLike, input_upper: ArrayLike):
        A_ = as_matrix(A, "A")
        if A_.shape[0] != A_.shape[1]:
            raise DimensionError(f"A must be square, got shape {A_.shape}")
        n_x = A_.shape[0]
        B_ = as_matrix(B, "B", n_x)
        n_u = B_.shape[1]
        Q_ = check_symmetric_psd(as_matrix(Q, "Q", n_x, n_x), "Q")
        R_ = check_symmetric_psd(as_matrix(R, "R", n_u, n_u), "R", definite=True)
        lower = as_vector(input_lower, "input_lower", n_u, finite=False)
        upper = as_vector(input_upper, "input_upper", n_u, finite=False)
        if np.any(np.isnan(lower)) or np.any(np.isnan(upper)):
            raise ParameterError("input_lower and input_upper must not be NaN")
        if np.any(lower >= upper):
            raise ParameterError("input_lower must be < input_upper in every component")
        try:
            K_dlqr, P, eigenvalues = control.dlqr(A_, B_, Q_, R_)
        except Exception as error:  # python-control raises several types here
            raise ParameterError(f"no stabilising LQR solution for (A, B, Q, R): "
                                 f"{error}") from None
        eigenvalues = np.asarray(eigenvalues)
        if not np.all(np.isfinite(P)) or np.max(np.abs(eigenvalues)) >= 1.0:
            raise ParameterError("no stabilising LQR solution for (A, B, Q, R): the closed "
                                 "loop is not stable")
        self._A, self._B = _frozen(A_), _frozen(B_)
        self._gain = _frozen(-np.asarray(K_dlqr, dtype=np.float64))
        self._closed_loop = _frozen(self._A + self._B @ self._gain)
        self._cost_to_go = _frozen(np.asarray(P, dtype=np.float64))
        self._eigenvalues = eigenvalues
        self._eigenvalues.setflags(write=False)
        self._lower, self._upper = _frozen(lower), _frozen(upper)
        self._Q, self._R = _frozen(Q_), _frozen(R_)

    @classmethod
    def for_plant(cls, plant: Plant, Q: ArrayLike | None = None,
                  R: ArrayLike | None = None) -> "LQRBackup":
        """The backup of a plant: LQR of its TRUE linearisation at the origin.

        Parameters
        ----------
        plant : safempc.models.plant.Plant
        Q : array_like, shape (n_x, n_x), optional
            Default: ``plant.default_lqr_weights[0]``.
        R : array_like, shape (n_u, n_u), optional
            Default: ``plant.default_lqr_weights[1]``.
        """
        if not isinstance(plant, Plant):
            raise ParameterError(f"plant must be a safempc Plant, got {type(plant).__name__}")
        Q_default, R_default = plant.default_lqr_weights
        A, B = plant.linearize()
        return cls(A, B, Q_default if Q is None else Q, R_default if R is None else R,
                   plant.input_lower, plant.input_upper)

    @property
    def n_x(self) -> int:
        """State dimension."""
        return int(self._A.shape[0])

    @property
    def n_u(self) -> int:
        """Input dimension."""
        return int(self._B.shape[1])

    @property
    def Q(self) -> Array:
        """The state weight, shape (n_x, n_x)."""
        return self._Q

    @property
    def R(self) -> Array:
        """The input weight, shape (n_u, n_u)."""
        return self._R

    @property
    def gain(self) -> Array:
        """``K``, shape (n_u, n_x), with ``u = K x`` before saturation."""
        return self._gain

    @property
    def cost_to_go(self) -> Array:
        """``P``, shape (n_x, n_x): the unsaturated cost from ``x`` is ``x^T P x``."""
        return self._cost_to_go

    @property
    def closed_loop(self) -> Array:
        """The unsaturated closed loop ``A + B K`` of the backup's linear model, shape
        (n_x, n_x)."""
        return self._closed_loop

    @property
    def closed_loop_eigenvalues(self) -> NDArray[np.complex128]:
        """Eigenvalues of ``A + B K``, shape (n_x,)."""
        return self._eigenvalues

    @property
    def input_lower(self) -> Array:
        """Lower saturation bound, shape (n_u,)."""
        return self._lower

    @property
    def input_upper(self) -> Array:
        """Upper saturation bound, shape (n_u,)."""
        return self._upper

    def __call__(self, x: ArrayLike) -> Array:
        """The saturated input ``clip(K x)``.

        Parameters
        ----------
        x : array_like, shape (n_x,) or (N, n_x)

        Returns
        -------
        ndarray, shape (n_u,) or (N, n_u)
        """
        xa = np.asarray(x, dtype=np.float64)
        if xa.ndim == 1:
            xs = as_vector(xa, "x", self.n_x)[None, :]
        else:
            xs = as_array(xa, "x", shape=(None, self.n_x))
        u = np.clip(xs @ self._gain.T, self._lower, self._upper)
        return u[0] if xa.ndim == 1 else u

    def __repr__(self) -> str:
        return f"LQRBackup(n_x={self.n_x}, n_u={self.n_u})"


def _frozen(array: Array) -> Array:
    out = np.array(array, dtype=np.float64)
    out.setflags(write=False)
    return out


def default_gain(prior: PriorModel, backup: Any) -> NDArray[np.float64]:
    """The LQR gain ``K`` (``u = K x``) of the prior linearised at the origin, with the
    backup's weights ``Q`` and ``R``.

    Parameters
    ----------
    prior : PriorModel
        Linearised at ``x = 0, u = 0``.
    backup : LQRBackup or any backup with LQR weights
        Must have the LQR weights ``Q``, shape (n_x, n_x), and ``R``, shape (n_u, n_u),
        as :class:`LQRBackup` has.

    Returns
    -------
    ndarray, shape (n_u, n_x)

    Raises
    ------
    ParameterError
        The backup has no ``Q`` and ``R``.
    """
    Q = getattr(backup, "Q", None)
    R = getattr(backup, "R", None)
    if Q is None or R is None:
        raise ParameterError("the backup has no Q and R weights; pass feedback_gains in the "
                             "config")
    A, B = prior.jacobians(np.zeros(prior.n_x), np.zeros(prior.n_u))
    K, _, _ = control.dlqr(A, B, Q, R)
    return -np.asarray(K, dtype=float)

