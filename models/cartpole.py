"""The cart-pole of the episodic experiment: a pole balanced upright on a driven cart.

The model is the standard cart-pole with the pole's mass concentrated in a point at
distance ``l`` from the pivot on a massless rod, viscous friction ``b`` on the cart and
none at the pivot. With ``s = sin(theta)``, ``c = cos(theta)`` and ``F = u - b x' +
m l theta'^2 s``, the Lagrange equations solved for the accelerations read

    x''     = (F - m g s c) / (M + m s^2)
    theta'' = ((M + m) g s - c F) / (l (M + m s^2))

State ``(x, x', theta, theta')``; ``theta = 0`` is upright and positive ``theta`` tilts
the pole towards positive ``x``; the input is the horizontal force on the cart.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ._validation import check_nonnegative, check_positive
from .plant import Operations, Plant, frozen_array

__all__ = ["CartPoleParameters", "CartPole"]

Array = NDArray[np.float64]

#: The safe set of the source experiment, rows over (x, x', theta, theta'):
#: |7.25 theta + theta'| <= 1, |1.25 theta + theta'| <= 1, |x'| <= 1.66,
#: -4 <= x <= 2.6, x + 2 x' <= 3.
SAFE_SET_SOURCE_H = np.array([[0.0, 0.0, 7.25, 1.0],
                              [0.0, 0.0, -7.25, -1.0],
                              [0.0, 0.0, 1.25, 1.0],
                              [0.0, 0.0, -1.25, -1.0],
                              [0.0, 1.0, 0.0, 0.0],
                              [0.0, -1.0, 0.0, 0.0],
                              [1.0, 0.0, 0.0, 0.0],
                              [-1.0, 0.0, 0.0, 0.0],
                              [1.0, 2.0, 0.0, 0.0]])
SAFE_SET_SOURCE_h = np.array([1.0, 1.0, 1.0, 1.0, 1.66, 1.66, 2.6, 4.0, 3.0])
#: Scale factor about the origin applied to the source safe set; the shipped set is
#: ``{x : H x <= SAFE_SET_SCALE * h}``. Changed from 1.0 because the source set FAILS the
#: backup verification (``safempc.safe_set.verify_safe_set``, 300 steps) on this plant:
#: from its vertex (x, x', theta, theta') = (2.6, 0.2, 0, 1) the saturated LQR swings the
#: cart to x = 3.254 m, beyond x <= 3 (1 of 4020 and 3 of 20020 sampled states fail, all
#: near that corner). Changing the LQR weights around the source ones (Q_xx in 2..6,
#: Q_vv in 6..12, R in 20..40) did not remove the violation. Bisection on the scale gives
#: 0.9219 as the largest passing factor; 0.92 passes 20020 samples with a smallest margin
#: of 6 mm to X and is shipped.
SAFE_SET_SCALE = 0.92


@dataclass(frozen=True)
class CartPoleParameters:
    """Physical parameters of the cart-pole.

    Parameters
    ----------
    cart_mass : float, default 0.5
        Cart mass M in kg, > 0.
    pole_mass : float, default 0.5
        Point mass m at the pole's tip in kg, > 0.
    length : float, default 0.5
        Distance l of the point mass from the pivot in m, > 0.
    friction : float, default 0.1
        Viscous cart friction b in N s/m, >= 0.
    gravity : float, default 9.81
        Gravitational acceleration in m/s^2, >= 0.
    """

    cart_mass: float = 0.5
    pole_mass: float = 0.5
    length: float = 0.5
    friction: float = 0.1
    gravity: float = 9.81

    def __post_init__(self) -> None:
        for name in ("cart_mass", "pole_mass", "length"):
            object.__setattr__(self, name, check_positive(getattr(self, name), name))
        for name in ("friction", "gravity"):
            object.__setattr__(self, name, check_nonnegative(getattr(self, name), name))


class CartPole(Plant[CartPoleParameters]):
    """The force-limited cart-pole, sampled at ``dt = 0.1`` s.

    Parameters
    ----------
    parameters : CartPoleParameters, optional
        True parameters; default ``CartPoleParameters()``.
    dt : float, default 0.1
        Sample period in s.
    noise_std : array_like, shape (4,), default (0.02, 0.05, 0.02, 0.05)
        Process-noise standard deviation per state.
    substeps : int, default 30
        RK4 substeps per sample period (error below 5e-9 against a tight ODE solver
        over the operating range).

    Notes
    -----
    Input ``|u| <= 4`` N; state constraints ``-10 <= x <= 3`` m and ``|theta| <= 90``
    deg. The prior (:meth:`prior`) is linearised at the origin and ZOH-discretised with
    the wrong masses ``M = m = 0.55`` kg and no friction. Inputs outside the bounds are
    applied as given by :meth:`step`; see :meth:`clip_input`.
    """

    default_lqr_weights = (frozen_array(np.diag([2.0, 6.0, 12.0, 4.0])),
                           frozen_array([[40.0]]))
    state_names = ("x [m]", "x_dot [m/s]", "theta [rad]", "theta_dot [rad/s]")
    input_names = ("force [N]",)

    def __init__(self, parameters: CartPoleParameters | None = None, dt: float = 0.1,
                 noise_std: ArrayLike = (0.02, 0.05, 0.02, 0.05), substeps: int = 30):
        parameters = CartPoleParameters() if parameters is None else parameters
        if not isinstance(parameters, CartPoleParameters):
            raise TypeError(f"parameters must be CartPoleParameters, got "
                            f"{type(parameters).__name__}")
        super().__init__(parameters, dt, noise_std, input_lower=[-4.0], input_upper=[4.0],
                         substeps=substeps)

    @property
    def prior_parameters(self) -> CartPoleParameters:
        """The prior's wrong parameters: both masses 0.55 kg, no friction."""
        return CartPoleParameters(cart_mass=0.55, pole_mass=0.55,
                                  length=self.parameters.length, friction=0.0,
                                  gravity=self.parameters.gravity)

    @property
    def safe_set(self) -> tuple[Array, Array]:
        """The safe set as ``(H, h)``, H of shape (9, 4): the source set scaled by
        ``SAFE_SET_SCALE = 0.92`` about the origin (see the module constants)."""
        return SAFE_SET_SOURCE_H.copy(), SAFE_SET_SCALE * SAFE_SET_SOURCE_h

    @property
    def state_constraints(self) -> tuple[Array, Array]:
        """``-10 <= x <= 3`` and ``|theta| <= pi / 2`` as ``(H, h)``, H of shape (4, 4)."""
        H = np.array([[1.0, 0.0, 0.0, 0.0],
                      [-1.0, 0.0, 0.0, 0.0],
                      [0.0, 0.0, 1.0, 0.0],
                      [0.0, 0.0, -1.0, 0.0]])
        return H, np.array([3.0, 10.0, np.pi / 2, np.pi / 2])

    def _vector_field(self, x: Sequence[Any], u: Sequence[Any], p: CartPoleParameters,
                      ops: Operations) -> list[Any]:
        _, velocity, theta, omega = x
        s, c = ops.sin(theta), ops.cos(theta)
        M, m, l, g = p.cart_mass, p.pole_mass, p.length, p.gravity
        force = u[0] - p.friction * velocity + m * l * omega * omega * s
        denominator = M + m * s * s
        cart = (force - m * g * s * c) / denominator
        pole = ((M + m) * g * s - c * force) / (l * denominator)
        return [velocity, cart, omega, pole]

    def _jacobian(self, x: Array, u: Array, p: CartPoleParameters) -> tuple[Array, Array]:
        _, v, theta, omega = x
        s, c = np.sin(theta), np.cos(theta)
        M, m, l, g, b = p.cart_mass, p.pole_mass, p.length, p.gravity, p.friction
        force = u[0] - b * v + m * l * omega ** 2 * s
        D = M + m * s ** 2
        dD = 2.0 * m * s * c                                  # dD / dtheta
        N1 = force - m * g * s * c                            # cart numerator
        dN1_dtheta = m * l * omega ** 2 * c - m * g * (c ** 2 - s ** 2)
        N2 = (M + m) * g * s - c * force                      # pole numerator
        dN2_dtheta = (M + m) * g * c + s * force - c * m * l * omega ** 2 * c
        A = np.zeros((4, 4))
        A[0, 1] = 1.0
        A[1, 1] = -b / D
        A[1, 2] = (dN1_dtheta * D - N1 * dD) / D ** 2
        A[1, 3] = 2.0 * m * l * omega * s / D
        A[2, 3] = 1.0
        A[3, 1] = c * b / (l * D)
        A[3, 2] = (dN2_dtheta * D - N2 * dD) / (l * D ** 2)
        A[3, 3] = -2.0 * c * m * l * omega * s / (l * D)
        B = np.array([[0.0], [1.0 / D], [0.0], [-c / (l * D)]])
        return A, B
