"""Tubes of a GP fitted to the true pendulum and cart-pole transitions contain the truth.

What is checked, exactly: for each plant, a GP residual model (``GPResidualModel``, default
kernel, fitted by marginal likelihood) is trained on noise-free true transitions
``x+ = plant.step(x, u)`` minus the plant's linear prior, at inputs drawn uniformly from a
training box of ``z = (x, u)``. Its Lipschitz constants come from
``estimate_lipschitz`` over that box (a sampled estimate times 1.5 from 200 samples, 1000 with
``--run-slow``; not a bound), the prior's
gradient-Lipschitz constants are zero (it is linear). With ``beta = 2`` and the default
eigenvalue bound, we then measure, on fresh points from the inner half of the box:

1. one-step: the fraction of true next states ``plant.step(x0, u0)`` that lie in the
   predicted ``R_1`` (the point step);
2. multi-step: the fraction of true noise-free closed-loop trajectories under
   ``u_t = K (x_t - p_t) + k_t`` (K the prior's LQR gain, small random ``k_t``) whose states
   ``x_1..x_T`` all lie in ``R_1..R_T``, ``T = 4``.

Both fractions must be exactly 1.0. This is an empirical calibration check of the GP and
the tube together on the real plants, not a proof: the soundness proof-by-adversary lives in
``test_soundness.py``.
"""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg

pendulum = pytest.importorskip("safempc.models.pendulum")
cartpole = pytest.importorskip("safempc.models.cartpole")
gp = pytest.importorskip("safempc.models.gp")

from safempc.ellipsoid import Ellipsoid  # noqa: E402
from safempc.predictor import EllipsoidalPredictor  # noqa: E402

BETA = 2.0

CASES = {
    # plant factory, half-widths of the training box of (x, u), number of training points
    "pendulum": (lambda: pendulum.InvertedPendulum(), np.array([0.4, 1.5, 1.0]), 100),
    "cartpole": (lambda: cartpole.CartPole(), np.array([1.0, 1.0, 0.3, 1.0, 4.0]), 150),
}


def _fit(name: str, rng: np.random.Generator, n_lipschitz: int):  # type: ignore
    factory, half, n_train = CASES[name]
    plant = factory()
    prior = plant.prior()
    n_x = plant.n_x
    Z = rng.uniform(-half, half, size=(n_train, half.size))
    X, U = Z[:, :n_x], Z[:, n_x:]
    Y = plant.step(X, U) - prior(X, U)
    model = gp.GPResidualModel().fit(Z, Y)
    lipschitz = model.estimate_lipschitz(-half, half, n_samples=n_lipschitz)
    predictor = EllipsoidalPredictor(prior, model, lipschitz, BETA)
    return plant, prior, predictor, half


def _lqr(prior) -> np.ndarray:  # type: ignore[no-untyped-def]
    A, B = prior.A, prior.B
    P = scipy.linalg.solve_discrete_are(A, B, np.eye(A.shape[0]), np.eye(B.shape[1]))
    return -np.linalg.solve(np.eye(B.shape[1]) + B.T @ P @ B, B.T @ P @ A)


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(CASES))
def test_true_transitions_lie_in_learned_tubes(name: str, long_run: bool) -> None:
    """Fractions of true one-step states and of true T = 4 trajectories inside the tube."""
    rng = np.random.default_rng(0)
    plant, prior, predictor, half = _fit(name, rng, 1000 if long_run else 200)
    n_x = plant.n_x
    n_points = 400 if long_run else 100
    n_trajectories = 60 if long_run else 15
    theta = predictor._model.parameter_vector()

    inside = 0
    Z = rng.uniform(-half / 2, half / 2, size=(n_points, half.size))
    for z in Z:
        x0, u0 = z[:n_x], z[n_x:]
        p1, Q1 = predictor.one_step_from_point(x0, u0, theta)
        inside += bool(Ellipsoid(np.asarray(p1).ravel(), np.asarray(Q1)).contains(
            plant.step(x0, u0)))
    one_step_fraction = inside / n_points

    K = _lqr(prior)
    horizon = 4
    good = 0
    for _ in range(n_trajectories):
        x0 = rng.uniform(-half[:n_x] / 3, half[:n_x] / 3)
        k = rng.uniform(-half[n_x:] / 4, half[n_x:] / 4, size=(horizon, plant.n_u)).T
        k[:, 0] += (K @ x0)
        centres, shapes = predictor.predict(x0, k, np.array([K] * horizon))
        x, ok = x0, True
        for t in range(horizon):
            u = k[:, t] if t == 0 else K @ (x - centres[:, t - 1]) + k[:, t]
            x = plant.step(x, u)
            ok &= bool(Ellipsoid(centres[:, t], shapes[t]).contains(x))
        good += ok
    trajectory_fraction = good / n_trajectories
    print(f"{name}: one-step {inside}/{n_points}, trajectories {good}/{n_trajectories}")
    assert one_step_fraction == 1.0
    assert trajectory_fraction == 1.0
