"""A noise bound given as a box (``noise_box``): the zonotope adds it exactly, the
ellipsoid its bounding ellipsoid, the safe-set check its corners; the same tube as the
equivalent ``noise_shape`` where the two describe the same set; bad input named.

The adversarial soundness of the box lives in ``test_zonotope_soundness.py``."""

from __future__ import annotations

import numpy as np
import pytest
from _synthetic import sine_system

import safempc as sm
from safempc.exceptions import DimensionError, NonFiniteError, ParameterError
from safempc.models.noise import check_noise_set, gaussian_noise_bound, noise_ellipsoid, \
    noise_half_widths
from safempc.predictor import EllipsoidalPredictor
from safempc.zonotope_predictor import ZonotopePredictor

BOX = np.array([0.02, 0.0, 0.05])


def _tube(predictor_type: type, **noise: object) -> tuple[np.ndarray, list[np.ndarray]]:
    """The tube of a fixed 3-state system over 4 steps with an LQR-like gain."""
    system = sine_system(3, 2, np.random.default_rng(3))
    r = system.residual
    predictor = predictor_type(system.prior, r, r.lipschitz(), system.beta, **noise)
    K = np.repeat(-0.2 * np.ones((1, 2, 3)), 4, axis=0)
    centres, sets = predictor.predict(0.1 * np.ones(3), 0.05 * np.ones((2, 4)), K)
    return np.asarray(centres), [np.asarray(s) for s in sets]


def test_the_zonotope_adds_the_box_and_equals_the_bounding_box_of_a_shape() -> None:
    """With noise_box b the zonotope is that with noise_shape diag(b^2), whose bounding
    box is b: bit-identical centres and generators; the last generators of R_1 are
    diag(b)."""
    centres, sets = _tube(ZonotopePredictor, noise_box=BOX)
    same_centres, same_sets = _tube(ZonotopePredictor, noise_shape=np.diag(BOX ** 2))
    np.testing.assert_array_equal(centres, same_centres)
    for G, H in zip(sets, same_sets):
        np.testing.assert_array_equal(G, H)
    np.testing.assert_array_equal(sets[0][:, 3:], np.diag(BOX))
    quiet = _tube(ZonotopePredictor)[1]
    assert all(G.shape[1] == H.shape[1] + 3 * (t + 1) for t, (G, H)
               in enumerate(zip(sets, quiet)))


def test_the_ellipsoid_adds_the_boxs_bounding_ellipsoid() -> None:
    """noise_box b in the ellipsoid tube is noise_shape m diag(b^2) with m = 2 positive
    entries: the same tube to the last bit; the predictors report both forms."""
    centres, shapes = _tube(EllipsoidalPredictor, noise_box=BOX)
    same_centres, same_shapes = _tube(EllipsoidalPredictor, noise_shape=2 * np.diag(BOX ** 2))
    np.testing.assert_array_equal(centres, same_centres)
    for Q, R in zip(shapes, same_shapes):
        np.testing.assert_array_equal(Q, R)
    system = sine_system(3, 2, np.random.default_rng(3))
    r = system.residual
    ell = EllipsoidalPredictor(system.prior, r, r.lipschitz(), system.beta, noise_box=BOX)
    np.testing.assert_array_equal(ell.noise_box, BOX)
    np.testing.assert_array_equal(ell.noise_shape, 2 * np.diag(BOX ** 2))
    W = np.array([[0.04, 0.01, 0.0], [0.01, 0.09, 0.0], [0.0, 0.0, 0.0]])
    zono = ZonotopePredictor(system.prior, r, r.lipschitz(), system.beta, noise_shape=W)
    np.testing.assert_allclose(zono.noise_box, [0.2, 0.3, 0.0])
    quiet = ZonotopePredictor(system.prior, r, r.lipschitz(), system.beta)
    assert quiet.noise_box is None and quiet.noise_shape is None


def test_the_bounding_sets_contain_the_given_one() -> None:
    """Every corner of the box lies in E(0, m diag(b^2)); every support value of E(0, W)
    is at most its bounding box's."""
    rng = np.random.default_rng(4)
    b = rng.uniform(0.01, 1.0, 4)
    b[2] = 0.0
    shape = noise_ellipsoid(None, b)
    corners = np.array(np.meshgrid(*[[-v, v] for v in b])).reshape(4, -1).T
    positive = b > 0
    gauge = np.sum((corners[:, positive] ** 2) / np.diag(shape)[positive], axis=1)
    assert np.all(gauge <= 1.0 + 1e-12) and gauge.max() == pytest.approx(1.0)
    L = rng.standard_normal((4, 4))
    W = L @ L.T
    half = noise_half_widths(W, None)
    D = rng.standard_normal((500, 4))
    assert np.all(np.sqrt(np.einsum("fi,ij,fj->f", D, W, D)) <= np.abs(D) @ half + 1e-12)
    assert noise_ellipsoid(None, None) is None and noise_half_widths(None, None) is None


def test_safempc_passes_the_configs_box_to_its_tube() -> None:
    """SafeMPCConfig.noise_box reaches the predictor of either tube."""
    plant = sm.InvertedPendulum()
    rng = np.random.default_rng(5)
    gp = sm.GPResidualModel(n_iterations=5).fit(rng.uniform(-0.2, 0.2, (8, 3)),
                                                0.01 * rng.standard_normal((8, 2)))
    backup = sm.LQRBackup.for_plant(plant)
    box = 4.0 * plant.noise_std
    for tube in ("zonotope", "ellipsoid"):
        config = sm.SafeMPCConfig.for_plant(plant, horizon=2,
                                            lipschitz=sm.LipschitzConstants.zeros(2),
                                            tube=tube, noise_box=box)
        np.testing.assert_array_equal(config.noise_box, box)
        assert config.noise_shape is None
        mutable = box.copy()
        kept = sm.SafeMPCConfig.for_plant(plant, horizon=2, tube=tube, noise_box=mutable,
                                          lipschitz=sm.LipschitzConstants.zeros(2))
        mutable[0] = -5.0                      # the frozen config holds its own copy
        np.testing.assert_array_equal(kept.noise_box, box)
        controller = sm.SafeMPC(config, plant.prior(), gp, backup)
        np.testing.assert_array_equal(controller.predictor.noise_box, box)


def test_the_safe_set_check_adds_the_boxs_corners() -> None:
    """verify_safe_set with noise_box b and with noise_shape diag(b^2) draw the same
    corners from the same generator: the same report."""
    plant = sm.CartPole()
    backup = sm.LQRBackup.for_plant(plant)
    safe = sm.Polytope(*plant.safe_set)
    X = sm.Polytope(*plant.state_constraints, bounded=False)
    b = gaussian_noise_bound(plant.noise_std, 0.99, 10).box
    runs = [sm.verify_safe_set(plant, backup, safe, X, n_samples=200, horizon=10,
                               rng=np.random.default_rng(1), **noise)
            for noise in ({"noise_box": b}, {"noise_shape": np.diag(b ** 2)})]
    np.testing.assert_array_equal(runs[0].noise_box, b)
    assert runs[0].min_constraint_margin == runs[1].min_constraint_margin
    assert runs[0].n_not_converged == runs[1].n_not_converged
    np.testing.assert_array_equal(runs[0].failed_states, runs[1].failed_states)


def test_noise_bound_for_tube_gives_each_tube_its_form() -> None:
    bound = gaussian_noise_bound([0.02, 0.05], 0.99, 50)
    np.testing.assert_array_equal(bound.for_tube("zonotope")["noise_box"], bound.box)
    np.testing.assert_array_equal(bound.for_tube("ellipsoid")["noise_shape"], bound.shape)
    assert list(bound.for_tube("zonotope")) == ["noise_box"]
    with pytest.raises(ParameterError, match="tube"):
        bound.for_tube("polytope")


@pytest.mark.parametrize("noise, error, match", [
    ({"noise_shape": np.eye(3), "noise_box": BOX}, ParameterError, "not both"),
    ({"noise_box": [0.1, -0.1, 0.0]}, ParameterError, "noise_box must be >= 0"),
    ({"noise_box": [0.1, np.nan, 0.0]}, NonFiniteError, "noise_box"),
    ({"noise_box": [0.1, 0.1]}, DimensionError, "noise_box"),
    ({"noise_shape": -np.eye(3)}, ParameterError, "noise_shape"),
])
def test_bad_noise_bounds_are_named(noise, error, match) -> None:
    system = sine_system(3, 2, np.random.default_rng(0))
    r = system.residual
    with pytest.raises(error, match=match):
        check_noise_set(noise.get("noise_shape"), noise.get("noise_box"), 3)
    for predictor_type in (ZonotopePredictor, EllipsoidalPredictor):
        with pytest.raises(error, match=match):
            predictor_type(system.prior, r, r.lipschitz(), system.beta, **noise)
    plant = sm.CartPole()
    scaled = {k: np.pad(np.asarray(v, dtype=float), (0, 1)) for k, v in noise.items()}
    with pytest.raises(error, match=match):
        sm.SafeMPCConfig.for_plant(plant, horizon=2, lipschitz=sm.LipschitzConstants.zeros(4),
                                   **scaled)
    with pytest.raises(error, match=match):
        sm.verify_safe_set(plant, sm.LQRBackup.for_plant(plant),
                           sm.Polytope(*plant.safe_set), n_samples=10, horizon=2, **scaled)
