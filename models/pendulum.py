"""The inverted pendulum of the dissertation's MPC experiment (Ch. 5.2.3, eq. 5.13).

``m l^2 theta'' = g m l sin(theta) - nu theta' + u``, state ``x = (theta, theta')``, with
``theta = 0`` upright; the torque is bounded by ``|u| <= 1`` N m, so beyond some angle the
pendulum falls whatever the controller does.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ._validation import check_nonnegative, check_positive
from .plant import Operations, Plant, frozen_array, halfspaces_from_polygon

__all__ = ["PendulumParameters", "InvertedPendulum"]

Array = NDArray[np.float64]

#: Corners (theta [rad], theta' [rad/s]) of the safe set of the source experiment, in
#: counter-clockwise order: (20 deg, -1.2), (0, 0.8), (-20 deg, 1.2), (0, -0.8).
SAFE_SET_SOURCE_VERTICES = np.array([[np.deg2rad(20.0), -1.2],
                                     [0.0, 0.8],
                                     [np.deg2rad(-20.0), 1.2],
                                     [0.0, -0.8]])
#: Scale factor about the origin applied to the source safe set. The source set passes
#: the backup verification (``safempc.safe_set.verify_safe_set``, 300 steps, 20004
#: states) on this plant unchanged, so it is shipped as is. It is conservative: since the
#: torque limit 1 N m exceeds m g l = 0.736 N m, the saturated LQR also brought every
#: sampled state of the set scaled by 40 back to the origin (the angle is not wrapped).
SAFE_SET_SCALE = 1.0


@dataclass(frozen=True)
class PendulumParameters:
    """Physical parameters of the inverted pendulum.

    Parameters
    ----------
    mass : float, default 0.15
        Point mass at the tip in kg, > 0.
    length : float, default 0.5
        Pendulum length in m, > 0.
    friction : float, default 0.1
        Rotational friction coefficient nu in N m s/rad, >= 0.
    gravity : float, default 9.81
        Gravitational acceleration in m/s^2, >= 0.
    """

    mass: float = 0.15
    length: float = 0.5
    friction: float = 0.1
    gravity: float = 9.81

    def __post_init__(self) -> None:
        object.__setattr__(self, "mass", check_positive(self.mass, "mass"))
        object.__setattr__(self, "length", check_positive(self.length, "length"))
        object.__setattr__(self, "friction", check_nonnegative(self.friction, "friction"))
        object.__setattr__(self, "gravity", check_nonnegative(self.gravity, "gravity"))


class InvertedPendulum(Plant[PendulumParameters]):
    """The torque-limited inverted pendulum, sampled at ``dt = 0.05`` s.

    Parameters
    ----------
    parameters : PendulumParameters, optional
        True parameters; default ``PendulumParameters()``.
    dt : float, default 0.05
        Sample period in s.
    noise_std : array_like, shape (2,), default (0.01, 0.01)
        Process-noise standard deviation per state.
    substeps : int, default 20
        RK4 substeps per sample period (error below 1e-9 against a tight ODE solver
        over the operating range).

    Notes
    -----
    The prior (:meth:`prior`) is the model of the experiment: linearised at the upright
    position, ZOH-discretised, friction neglected (``nu = 0``) and a lower mass
    ``m = 0.1`` kg. There are no state constraints (``X = R^2``): the terminal safe-set
    constraint alone keeps the pendulum from falling. Inputs outside ``|u| <= 1`` are
    applied as given by :meth:`step`; see :meth:`clip_input`.
    """

    default_lqr_weights = (frozen_array(np.diag([1.0, 2.0])), frozen_array([[20.0]]))
    state_names = ("theta [rad]", "theta_dot [rad/s]")
    input_names = ("torque [N m]",)

    def __init__(self, parameters: PendulumParameters | None = None, dt: float = 0.05,
                 noise_std: ArrayLike = (0.01, 0.01), substeps: int = 20):
        parameters = PendulumParameters() if parameters is None else parameters
        if not isinstance(parameters, PendulumParameters):
            raise TypeError(f"parameters must be PendulumParameters, got "
                            f"{type(parameters).__name__}")
        super().__init__(parameters, dt, noise_std, input_lower=[-1.0], input_upper=[1.0],
                         substeps=substeps)

    @property
    def prior_parameters(self) -> PendulumParameters:
        """The prior's wrong parameters: mass 0.1 kg, no friction."""
        return PendulumParameters(mass=0.1, length=self.parameters.length, friction=0.0,
                                  gravity=self.parameters.gravity)

    @property
    def safe_set(self) -> tuple[Array, Array]:
        """The parallelogram safe set as ``(H, h)``, H of shape (4, 2), rows unit length."""
        H, h = halfspaces_from_polygon(SAFE_SET_SOURCE_VERTICES)
        return H, SAFE_SET_SCALE * h

    @property
    def state_constraints(self) -> None:
        """None: the pendulum has no state constraints."""
        return None

    def _vector_field(self, x: Sequence[Any], u: Sequence[Any], p: PendulumParameters,
                      ops: Operations) -> list[Any]:
        theta, omega = x
        inertia = p.mass * p.length ** 2
        acceleration = (p.gravity * p.mass * p.length * ops.sin(theta)
                        - p.friction * omega + u[0]) / inertia
        return [omega, acceleration]

    def _jacobian(self, x: Array, u: Array, p: PendulumParameters) -> tuple[Array, Array]:
        inertia = p.mass * p.length ** 2
        A = np.array([[0.0, 1.0],
                      [p.gravity * p.mass * p.length * np.cos(x[0]) / inertia,
                       -p.friction / inertia]])
        B = np.array([[0.0], [1.0 / inertia]])
        return A, B
