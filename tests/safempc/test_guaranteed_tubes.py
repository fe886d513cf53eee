"""Tubes with the GP's guaranteed constants contain every adversarial true transition.

The GP is fitted to transitions of a real plant; the true residual is any function inside
the band the tube accounts for, ``mean(z) +- beta std(z)`` of the exported GP. Per sample
the adversary takes the corner of that box that pushes the image furthest out of the
predicted set (all ``2^n`` corners are tried). Start states are boundary points of the
ellipsoid and vertices of the zonotope, with random centres, shapes, gains and inputs. Every
image must lie in the next set (gauge <= 1 + 1e-9). A mutant with the remainder's Lipschitz
terms removed must escape on the same cases, so the check has the power to fail.
"""

from __future__ import annotations

import dataclasses
from itertools import product

import numpy as np
import pytest

import safempc as sm
import safempc.guaranteed_remainder as gr
from safempc.models.gp_export import STD_EPS
from safempc.models.guaranteed_residual import GuaranteedResidual, GuaranteedTerms
from safempc.zonotope import Zonotope
from safempc.zonotope_predictor import ZonotopePredictor

RTOL = 1e-9
BETA = 2.0


def fitted_gp(plant, kernel: str, linear: bool, seed: int) -> GuaranteedResidual:
    rng = np.random.default_rng(seed)
    half = np.concatenate([0.4 * np.ones(plant.n_x), plant.input_upper])
    Z, Y = sm.random_transitions(plant, half, 40, rng)
    return GuaranteedResidual(sm.GPResidualModel(kernel=kernel, linear=linear,
                                                 n_iterations=25).fit(Z, Y))


def corners(n: int) -> np.ndarray:
    return np.array(list(product((-1.0, 1.0), repeat=n)))


def images(prior, model, X, K, p, k):
    """``h + mean`` and ``beta std`` at the states ``X`` (N, n_x) under ``u = K (x - p) + k``."""
    U = (X - p) @ K.T + k
    Z = np.hstack([X, U])
    mean, variance = model.gp.predict(Z)
    # The exported std, which the tube bounds: scale * sqrt(clamped variance + STD_EPS).
    std = np.sqrt(variance + model.gp.hyperparameters_.target_scale ** 2 * STD_EPS)
    return prior(X, U) + mean, BETA * std


def random_case(rng, n_x: int, n_u: int):
    p = rng.uniform(-0.3, 0.3, n_x)
    k = rng.uniform(-0.5, 0.5, n_u)
    K = rng.normal(scale=1.0, size=(n_u, n_x))
    M = rng.normal(size=(n_x, n_x)) * rng.uniform(0.02, 0.2)
    return p, k, K, M


def ellipsoid_escapes(prior, model, predictor, rng, n_cases: int, n_samples: int) -> tuple:
    worst, escapes = 0.0, 0
    signs = corners(prior.n_x)
    for _ in range(n_cases):
        p, k, K, M = random_case(rng, prior.n_x, prior.n_u)
        Q = M @ M.T + 1e-6 * np.eye(prior.n_x)
        p1, Q1 = predictor.propagate(p, Q, K, k)
        X = sm.Ellipsoid(p, Q).sample_boundary(n_samples, rng)
        base, half = images(prior, model, X, K, p, k)
        next_set = sm.Ellipsoid(p1, Q1)
        gauge = np.max([next_set.normalized_distance(base + s * half) for s in signs], axis=0)
        escapes += int(np.sum(~(gauge <= 1.0 + RTOL)))
        worst = max(worst, float(np.max(gauge)))
    return escapes, worst


def zonotope_escapes(prior, model, predictor, rng, n_cases: int, n_samples: int) -> tuple:
    worst, escapes = 0.0, 0
    signs = corners(prior.n_x)
    for _ in range(n_cases):
        p, k, K, M = random_case(rng, prior.n_x, prior.n_u)
        G = np.hstack([M, np.diag(rng.uniform(0.0, 0.05, prior.n_x))])
        c1, G1 = predictor.propagate(p, G, K, k)
        X = Zonotope(p, G).sample_vertices(n_samples, rng)
        base, half = images(prior, model, X, K, p, k)
        next_set = Zonotope(c1, G1)
        gauge = np.max([next_set.gauge(base + s * half) for s in signs], axis=0)
        escapes += int(np.sum(~(gauge <= 1.0 + RTOL)))
        worst = max(worst, float(np.max(gauge)))
    return escapes, worst


CASES = [(kernel, linear) for kernel in ("matern52", "rbf") for linear in (True, False)]


@pytest.mark.parametrize("kernel, linear", CASES)
@pytest.mark.parametrize("weights", ["first", "zeroth", "auto", "min"])
def test_pendulum_tubes_with_guaranteed_constants_hold(kernel, linear, weights) -> None:
    plant = sm.InvertedPendulum()
    model = fitted_gp(plant, kernel, linear, seed=3)
    prior = sm.NonlinearModel.from_plant(plant) if hasattr(sm.NonlinearModel, "from_plant") \
        else plant.prior()
    rng = np.random.default_rng(7)
    ellipsoid = sm.EllipsoidalPredictor(prior, model, model.terms(), BETA, weights=weights)
    zonotope = ZonotopePredictor(prior, model, model.terms(), BETA, weights=weights)
    e = ellipsoid_escapes(prior, model, ellipsoid, rng, 20, 500)
    z = zonotope_escapes(prior, model, zonotope, rng, 20, 500)
    print(f"{kernel} linear={linear} {weights}: ellipsoid {e}, zonotope {z}")
    assert e[0] == 0 and z[0] == 0


def test_cartpole_tubes_with_guaranteed_constants_hold() -> None:
    plant = sm.CartPole()
    model = fitted_gp(plant, "matern52", True, seed=5)
    prior = plant.prior()
    rng = np.random.default_rng(11)
    for weights in ("first", "auto"):
        e = ellipsoid_escapes(prior, model, sm.EllipsoidalPredictor(
            prior, model, model.terms(), BETA, weights=weights), rng, 10, 400)
        z = zonotope_escapes(prior, model, ZonotopePredictor(
            prior, model, model.terms(), BETA, weights=weights), rng, 10, 400)
        print(f"cart-pole {weights}: ellipsoid {e}, zonotope {z}")
        assert e[0] == 0 and z[0] == 0


def test_a_remainder_without_its_lipschitz_terms_escapes(monkeypatch) -> None:
    """The check has power: keep only ``beta sigma(a)`` and the prior term, and images
    leave the sets."""
    plant = sm.InvertedPendulum()
    model = fitted_gp(plant, "matern52", True, seed=3)
    prior = plant.prior()

    def no_lipschitz_terms(self, theta, jacobian, std, euclidean_reach, reach):
        return jacobian, self.beta * std

    monkeypatch.setattr(gr.GuaranteedRemainder, "apply", no_lipschitz_terms)
    rng = np.random.default_rng(7)
    e = ellipsoid_escapes(prior, model, sm.EllipsoidalPredictor(
        prior, model, model.terms(), BETA), rng, 20, 500)
    z = zonotope_escapes(prior, model, ZonotopePredictor(
        prior, model, model.terms(), BETA), rng, 20, 500)
    print(f"mutant: ellipsoid {e}, zonotope {z}")
    assert e[0] > 0 and z[0] > 0


def test_the_band_is_the_exported_one() -> None:
    plant = sm.InvertedPendulum()
    model = fitted_gp(plant, "rbf", True, seed=3)
    rng = np.random.default_rng(1)
    X, p, k, K = rng.normal(size=(5, 2)) * 0.3, np.zeros(2), np.zeros(1), np.ones((1, 2))
    base, half = images(plant.prior(), model, X, K, p, k)
    U = X @ K.T
    for x, u, b, w in zip(X, U, base, half):
        mean, std, _ = model.casadi_function()(np.concatenate([x, u]), model.parameter_vector())
        np.testing.assert_allclose(b, plant.prior()(x, u) + np.asarray(mean).ravel(),
                                   rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(w, BETA * np.asarray(std).ravel(), rtol=1e-10)


def test_the_constants_are_read_from_theta_per_solve() -> None:
    """New data change the tube through theta alone (no rebuild)."""
    plant = sm.InvertedPendulum()
    model = fitted_gp(plant, "matern52", True, seed=3)
    predictor = ZonotopePredictor(plant.prior(), model, model.terms(), BETA)
    function = predictor.rollout_function(3)
    args = (np.zeros(2), np.zeros((1, 3)), np.zeros((1, 6)))
    before = np.asarray(function(*args, model.parameter_vector())[1])
    rng = np.random.default_rng(0)
    model.add(*sm.random_transitions(plant, [0.3, 0.3, 1.0], 20, rng))
    after = np.asarray(function(*args, model.parameter_vector())[1])
    assert predictor.rollout_function(3) is function
    assert not np.allclose(before, after)
    np.testing.assert_allclose(after, np.asarray(ZonotopePredictor(
        plant.prior(), model, model.terms(), BETA).rollout_function(3)(
        *args, model.parameter_vector())[1]), rtol=1e-12, atol=1e-14)


def test_bad_guaranteed_input_is_named() -> None:
    plant = sm.InvertedPendulum()
    model = fitted_gp(plant, "matern52", True, seed=3)
    with pytest.raises(sm.ParameterError, match="weights"):
        ZonotopePredictor(plant.prior(), model, model.terms(), BETA, weights="best")
    wrong = GuaranteedTerms(0, model.terms().layout, "matern52")
    with pytest.raises(sm.DimensionError, match="n_parameters"):
        sm.EllipsoidalPredictor(plant.prior(), model, wrong, BETA)
    with pytest.raises(sm.ParameterError, match="GPResidualModel"):
        GuaranteedResidual(object())
    with pytest.raises(sm.NotFittedError):
        GuaranteedResidual(sm.GPResidualModel())
    with pytest.raises(sm.ParameterError, match="remainder_terms"):
        sm.EllipsoidalPredictor(plant.prior(), model, model.terms(), BETA).remainder_terms(
            np.zeros(2), np.eye(2) * 1e-2, np.zeros((1, 2)), np.zeros(1))


@pytest.mark.parametrize("tube", ["zonotope", "ellipsoid"])
def test_the_config_chooses_the_remainder_weighting(tube: str) -> None:
    """``SafeMPCConfig.remainder_weights`` reaches the controller's tube: each weighting's
    tube is the predictor built with that ``weights``, they differ once a remainder
    enters, a hand-built predictor with another weighting is refused, stated constants
    ignore it, and a weighting that does not exist is named."""
    plant = sm.InvertedPendulum()
    model = fitted_gp(plant, "matern52", True, seed=3)
    prior, backup = plant.prior(), sm.LQRBackup.for_plant(plant)
    cls = ZonotopePredictor if tube == "zonotope" else sm.EllipsoidalPredictor
    x0, k = np.array([0.1, -0.2]), np.full((1, 3), 0.1)
    sets = {}
    for weights in gr.WEIGHTINGS:
        config = sm.SafeMPCConfig.for_plant(plant, horizon=3, lipschitz=model.terms(),
                                            tube=tube, remainder_weights=weights)
        controller = sm.SafeMPC(config, prior, model, backup)
        assert controller.predictor.weights == weights
        gains = controller.gains
        centres, sets[weights] = controller.predictor.predict(x0, k, gains)
        expected = cls(prior, model, model.terms(), config.beta, weights=weights)
        np.testing.assert_allclose(centres, expected.predict(x0, k, gains)[0], rtol=1e-12)
        for found, wanted in zip(sets[weights], expected.predict(x0, k, gains)[1]):
            np.testing.assert_allclose(found, wanted, rtol=1e-12, atol=1e-15)
    # From a point the first step has no remainder, so the weightings differ from step 2.
    # (None need be smaller everywhere: the weighting also sets the linear part.)
    for weights in gr.WEIGHTINGS:
        np.testing.assert_allclose(sets["auto"][0], sets[weights][0], rtol=1e-12)
        if weights != "auto":
            assert not np.allclose(sets["auto"][2], sets[weights][2], rtol=1e-6)
    mismatched = cls(prior, model, model.terms(), config.beta, weights="auto")
    with pytest.raises(sm.ParameterError, match="remainder_weights='min'"):
        sm.TubeMPC(dataclasses.replace(config, remainder_weights="min"), prior, model,
                   backup, mismatched)
    stated = sm.SafeMPCConfig.for_plant(plant, horizon=3, lipschitz=model.gp.estimate_lipschitz(
        -np.ones(3), np.ones(3), n_samples=50), tube=tube, remainder_weights="min")
    assert sm.SafeMPC(stated, prior, model.gp, backup).predictor.weights is None
    with pytest.raises(sm.ParameterError, match="remainder_weights"):
        sm.SafeMPCConfig.for_plant(plant, horizon=3, lipschitz=model.terms(),
                                   remainder_weights="best")
