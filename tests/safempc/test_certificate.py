"""The safe set certified from the model (Chapter 4.2, Theorem 4; module certificate)."""

from __future__ import annotations

import numpy as np
import pytest

import safempc as sm
from safempc.certificate import certify_safe_set, largest_level_inside
from safempc.models.exceptions import DimensionError, ParameterError


class BandModel:
    """A residual with mean 0 and a constant std: the true system is any in the band."""

    def __init__(self, n_x: int, std: float) -> None:
        self.n_x, self.std = n_x, std

    def predict(self, Z):
        Z = np.asarray(Z)
        return np.zeros((len(Z), self.n_x)), np.full((len(Z), self.n_x), self.std ** 2)


A, B, U_MAX = 1.2, 1.0, 0.5


def scalar_setup():
    prior = sm.LinearModel([[A]], [[B]])
    backup = sm.LQRBackup([[A]], [[B]], [[1.0]], [[1.0]], [-U_MAX], [U_MAX])
    return prior, backup


def largest_invariant_half_width(gain: float, band: float) -> float:
    """``x+ = A x + B sat(K x) + e``, ``|e| <= band``: the largest invariant [-r, r].

    Saturated (|x| > U_MAX / |K|): ``|x+| <= A |x| - B U_MAX + band <= r`` for |x| <= r
    iff ``r <= (B U_MAX - band) / (A - 1)``; unsaturated states map to
    ``|A + B K| U_MAX / |K| + band``, which must fit too.
    """
    r = (B * U_MAX - band) / (A - 1.0)
    assert abs(A + B * gain) * U_MAX / abs(gain) + band <= r
    return r


@pytest.mark.parametrize("std", [0.0, 0.02, 0.05])
def test_a_scalar_system_is_certified_up_to_its_largest_invariant_interval(std) -> None:
    prior, backup = scalar_setup()
    beta = 2.0
    truth = largest_invariant_half_width(float(backup.gain[0, 0]), beta * std)
    p = float(backup.cost_to_go[0, 0])
    for count, budget in [(5, 5), (11, 11), (11, 5000), (101, 20000)]:
        cert = certify_safe_set(prior, BandModel(1, std), backup, beta,
                                np.hypot(A, B), max_level=p * 9.0,
                                points_per_dim=count, max_cells=budget)
        half_width = np.sqrt(cert.level / p)
        assert half_width <= truth          # sound, however coarse the grid
        if budget >= 5000:
            assert half_width >= 0.995 * truth, (count, budget, half_width, truth)
            assert cert.blocking_point is not None
            assert abs(abs(cert.blocking_point[0]) - truth) < 0.01
    assert cert.n_cells <= 20000 and cert.seconds > 0


def test_the_certificate_shrinks_when_the_model_is_less_certain() -> None:
    prior, backup = scalar_setup()
    levels = [certify_safe_set(prior, BandModel(1, std), backup, 2.0, np.hypot(A, B),
                               max_level=100.0, max_cells=5000).level
              for std in (0.0, 0.03, 0.06, 0.2)]
    assert levels[0] > levels[1] > levels[2] > levels[3]
    assert levels[3] < levels[0] * 0.2


def test_the_level_is_capped_by_the_state_constraints() -> None:
    prior, backup = scalar_setup()
    p = float(backup.cost_to_go[0, 0])
    X = sm.Polytope(np.array([[1.0], [-1.0]]), np.array([0.8, 1.0]))
    assert largest_level_inside([[p]], X) == pytest.approx(p * 0.64)
    cert = certify_safe_set(prior, BandModel(1, 0.0), backup, 2.0, np.hypot(A, B),
                            state_constraints=X)
    assert cert.c_max == pytest.approx(p * 0.64)
    assert cert.level == pytest.approx(cert.c_max)
    assert cert.blocking_point is None


def test_the_polytope_lies_inside_the_ellipsoid_and_close_to_it() -> None:
    rng = np.random.default_rng(0)
    for n in (2, 3, 4):
        M = rng.normal(size=(n, n))
        P = M @ M.T + n * np.eye(n)
        cert = sm.SafeSetCertificate(level=2.0, c_max=np.inf, search_level=2.0, lyapunov=P,
                                     decrease_level=0.0, n_cells=0, smallest_radius=0.0,
                                     blocking_point=None, seconds=0.0)
        polytope = cert.polytope()
        vertices = polytope.vertices()
        assert np.all(np.einsum("ij,jk,ik->i", vertices, P, vertices) <= 2.0 * (1 + 1e-9))
        # a decent inner approximation: the inscribed ball of the hull, in whitened
        # coordinates, has a radius of at least half of the ellipsoid's
        inner = polytope.scaled(1.0 / 0.5)
        sample = cert.ellipsoid.sample_boundary(200, rng)
        assert np.all(inner.contains(sample, tol=1e-9))


def closed_loop_lipschitz(plant, backup, half_widths) -> float:
    """The stated constant: the largest P-norm gain of the true closed loop's Jacobian
    over a fine grid of the region (saturated or not), with 5 % to spare."""
    P = backup.cost_to_go
    root = np.linalg.cholesky(P).T                    # ||x||_P = ||root x||
    grid = np.stack(np.meshgrid(*[np.linspace(-w, w, 41) for w in half_widths]), -1)
    worst, eps = 0.0, 1e-6
    for x in grid.reshape(-1, plant.n_x):
        J = np.column_stack([(plant.step(x + eps * e, backup(x + eps * e))
                              - plant.step(x - eps * e, backup(x - eps * e))) / (2 * eps)
                             for e in np.eye(plant.n_x)])
        worst = max(worst, np.linalg.norm(root @ J @ np.linalg.inv(root), 2))
    return 1.05 * worst


def test_the_certified_pendulum_set_is_safe_on_the_true_plant_and_grows_with_data() -> None:
    rng = np.random.default_rng(0)
    plant = sm.InvertedPendulum()
    prior, backup = plant.prior(), sm.LQRBackup.for_plant(plant)
    region = np.array([0.6, 2.5, 1.0])
    hyper = sm.GPResidualModel(n_iterations=30).fit(
        *sm.random_transitions(plant, region, 80, rng)).hyperparameters_
    lipschitz = closed_loop_lipschitz(plant, backup, region[:2])
    levels = []
    states = rng.uniform(-1.0, 1.0, size=(100, 2)) * region[:2] * 0.5
    Z, Y = sm.policy_transitions(plant, backup, states, rng, excitation=0.3)
    for n_data in (10, 25, 100):        # the same transitions, as they come in
        gp = sm.GPResidualModel(hyperparameters=hyper).fit(Z[:n_data], Y[:n_data])
        cert = certify_safe_set(prior, gp, backup, 2.0, lipschitz, max_level=40.0,
                                lipschitz_metric="lyapunov", max_cells=100_000)
        levels.append(cert.level)
        if cert.level > 0:          # the true plant as the oracle of every certified set
            report = sm.verify_safe_set(plant, backup, cert.polytope(), n_samples=300,
                                        rng=np.random.default_rng(1))
            assert report.passed, report
    print("certified levels with 10, 25, 100 points:", levels)
    assert levels[0] <= levels[1] < levels[2]
    # With 100 points the certified set holds the source's quadrilateral.
    corners = sm.Polytope(*plant.safe_set).vertices()
    assert np.max(np.einsum("ij,jk,ik->i", corners, backup.cost_to_go, corners)) < levels[2]


def test_bad_input_is_named() -> None:
    prior, backup = scalar_setup()
    model = BandModel(1, 0.0)
    with pytest.raises(ParameterError, match="max_level"):
        certify_safe_set(prior, model, backup, 2.0, 1.0)
    with pytest.raises(ParameterError, match="beta"):
        certify_safe_set(prior, model, backup, 0.0, 1.0, max_level=1.0)
    with pytest.raises(ParameterError, match="lipschitz_metric"):
        certify_safe_set(prior, model, backup, 2.0, 1.0, max_level=1.0, lipschitz_metric="x")
    with pytest.raises(ParameterError, match="lipschitz"):
        certify_safe_set(prior, model, backup, 2.0, -1.0, max_level=1.0)
    with pytest.raises(DimensionError, match="lyapunov"):
        certify_safe_set(prior, model, backup, 2.0, 1.0, max_level=1.0, lyapunov=np.eye(2))
    with pytest.raises(ParameterError, match="lyapunov"):
        certify_safe_set(prior, model, backup, 2.0, 1.0, max_level=1.0, lyapunov=[[-1.0]])
    with pytest.raises(ParameterError, match="points_per_dim"):
        certify_safe_set(prior, model, backup, 2.0, 1.0, max_level=1.0, points_per_dim=1)
    pendulum = sm.InvertedPendulum()
    with pytest.raises(DimensionError, match="backup"):
        certify_safe_set(pendulum.prior(), model, backup, 2.0, 1.0, max_level=1.0)
