"""Tight cases for every term of the guaranteed remainder and of the prior's curvature, and
the mutants they catch.

Guaranteed constants (:class:`_guaranteed.TightGuaranteedModel`): mean and std attain
bounds (a)-(c) from the linearisation point ``a0 = (p, k)``; the prior is linear with
``B = I`` and ``A = lp I - K``, so the closed loop's linear part is ``lp I``. All factors,
generators and gains are non-negative, so one vertex (``xi = 1``) attains every reach at
once and the interval hull is exact there: the image of that vertex under the worst
corner is a vertex of ``R+`` (gauge 1). For the ellipsoid the set is nearly rank one
(``Q = 0.5 v v^T + 1e-6 I``, ``v >= 0``), so all reaches are attained at ``p + sqrt(0.5) v``
and with ``lp = 0`` that image is the box corner on the boundary of ``R+``.

Prior curvature: the pendulum's Euler prior (``h_1 = x1 + dt (g / l sin x0 + b u)``,
gradient Lipschitz ``dt g / l = 0.98``) at ``x0 = pi / 2``, where ``sin'' = -1``, with a
residual of zero mean and a tiny constant std, from a set long along the angle: the
prior's Taylor remainder ``dt g / l (cos d - 1)`` attains 98.6 % of its bound. It covers
all four places the term enters: the ellipsoid with Euclidean and with metric constants,
the zonotope, and the guaranteed remainder (both tubes).

Each mutant is applied with ``monkeypatch`` (or, for a prior constant, a prior that states
zero curvature: the same as deleting the term) and must let images escape.
"""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest
from _guaranteed import Band, TightGuaranteedModel, euler_pendulum_prior, step_escapes
from _synthetic import SyntheticResidual

import safempc as sm
import safempc.guaranteed_remainder as gr
import safempc.predictor as predictor_module
import safempc.zonotope_predictor as zp
from safempc.models.dynamics import LinearModel, NonlinearModel
from safempc.zonotope_predictor import ZonotopePredictor

RTOL = 1e-9
BETA = 2.0
P, k_ = np.array([0.3, -0.2]), np.array([0.1, 0.4])
K0 = np.zeros((2, 2))
KC = np.array([[0.8, 0.3], [0.2, 0.5]])
G0 = np.array([[0.6, 0.0, 0.1], [0.0, 0.4, 0.05]])
V = np.array([0.8, 0.6])
Q0 = 0.5 * np.outer(V, V) + 1e-6 * np.eye(2)


def tight_band(mode: str, K: np.ndarray, lp: float) -> Band:
    """The tight guaranteed model at ``a0 = (P, k_)`` with the linear prior ``lp I - K``."""
    rng = np.random.default_rng(0)
    nonneg = lambda scale: scale * rng.uniform(0.2, 1.0, (2, 4, 4))  # noqa: E731
    model = TightGuaranteedModel(
        np.concatenate([P, k_]), std_stationary=nonneg(0.05), std_linear=nonneg(0.05),
        curvature_metric=nonneg(0.5), mean_curvature=[2.0, 1.5] if mode == "first" else
        [1e6, 1e6], stationary_norm=[3.0, 2.0] if mode == "zeroth" else [1e6, 1e6],
        s0=[0.01, 0.02], linear_gradient=np.zeros((2, 4)), mode=mode)
    A = lp * np.eye(2) - K
    return Band(LinearModel(A, np.eye(2)), model, lambda X, U: X @ A.T + U,
                model.predict_std, BETA)


def escapes(band: Band, tube: str, weights: str, S: np.ndarray, K: np.ndarray, p=P, k=k_,
            n_samples: int = 1500, seed: int = 3) -> tuple[int, int, float]:
    """Worst-corner escapes of one step from ``(p, S)`` (``S``: Q or G)."""
    rng = np.random.default_rng(seed)
    model = band.model
    terms = model.terms() if hasattr(model, "terms") else model.lipschitz(
        getattr(model, "lipschitz_metric", None))
    if tube == "zonotope":
        predictor = ZonotopePredictor(band.prior, model, terms, BETA, weights=weights)
    else:
        predictor = sm.EllipsoidalPredictor(band.prior, model, terms, BETA, weights=weights)
    return _escapes(band, predictor, S, K, p, k, n_samples, rng)


def _escapes(band, predictor, S, K, p, k, n_samples, rng) -> tuple[int, int, float]:
    factors = [np.eye(band.n_x + band.n_u)]
    if isinstance(band.model, TightGuaranteedModel):
        factors += list(band.model.D) + list(band.model.R_s) + list(band.model.R_l)
    return step_escapes(band, predictor, p, S, K, k, factors, n_samples, rng, RTOL)


def guaranteed_cases(tube: str, weights: str) -> list[tuple[Band, np.ndarray, np.ndarray]]:
    """(band, S, K): the vanishing linear part with K = 0, and the identity linear part
    with the coupled gain (its generators and feedback matter)."""
    S0 = G0 if tube == "zonotope" else Q0
    return [(tight_band(weights, K0, 0.0), S0, K0), (tight_band(weights, KC, 1.0), S0, KC)]


def case_escapes(tube: str, weights: str, n_samples: int) -> tuple[int, int, float, float]:
    """Escapes, samples, the worst gauge of all cases and of the first (K = 0) case."""
    total = found = 0
    worst = first = 0.0
    for i, (band, S, K) in enumerate(guaranteed_cases(tube, weights)):
        e, n, g = escapes(band, tube, weights, S, K, n_samples=n_samples)
        found, total, worst = found + e, total + n, max(worst, g)
        first = g if i == 0 else first
    return found, total, worst, first


def test_tight_model_meets_its_premise() -> None:
    """The tight model's CasADi and NumPy forms agree, and random pairs of points never
    exceed bounds (a)-(c) it carries (the premise the tube relies on)."""
    rng = np.random.default_rng(1)
    for mode in ("first", "zeroth"):
        model = tight_band(mode, KC, 1.0).model
        f = model.casadi_function()
        Z = np.concatenate([P, k_]) + 0.5 * rng.standard_normal((200, 4))
        mean, std = model.predict_std(Z)
        for z, m, s in zip(Z[:5], mean, std):
            mu, sd, _ = f(z, model.parameter_vector())
            np.testing.assert_allclose(np.asarray(mu).ravel(), m, rtol=1e-12, atol=1e-14)
            np.testing.assert_allclose(np.asarray(sd).ravel(), s, rtol=1e-12)
        c = model.constants
        Z2 = Z + 0.7 * rng.standard_normal(Z.shape)
        m2, s2 = model.predict_std(Z2)
        for i in range(Z.shape[0]):
            d = Z2[i] - Z[i]
            assert np.all(np.abs(s2[i] - std[i]) <= c.std_increment(d) * (1 + 1e-12) + 1e-15)
            if mode == "zeroth":
                assert np.all(np.abs(m2[i] - mean[i])
                              <= c.stationary_increment(d) * (1 + 1e-10) + 1e-15)
        if mode == "first":   # f_s is quadratic: d^T Hess d = C ||D d||^2 exactly
            d = rng.standard_normal(4)
            a = np.concatenate([P, k_])
            pts = np.array([a - d, a, a + d])
            second = np.array([1.0, -2.0, 1.0]) @ model.predict_std(pts)[0]
            np.testing.assert_allclose(second, c.curvature(d), rtol=1e-8)


@pytest.mark.parametrize("tube", ["ellipsoid", "zonotope"])
@pytest.mark.parametrize("weights", ["first", "zeroth"])
def test_guaranteed_tight_case_is_sound_and_attained(tube: str, weights: str,
                                                     long_run: bool) -> None:
    """No escapes, and the K = 0 case's worst image reaches the boundary."""
    found, total, worst, first = case_escapes(tube, weights, 6000 if long_run else 1000)
    print(f"tight {tube} {weights}: {found} escapes / {total} samples, max gauge "
          f"{worst:.6f} (K = 0 case {first:.6f})")
    assert found == 0
    assert first > (0.999 if tube == "zonotope" else 0.99)


# --- mutants of the guaranteed remainder -------------------------------------------------------
_UNPACK = gr.casadi_unpack


def _unpack_with(change):  # type: ignore[no-untyped-def]
    def unpack(p, n_outputs, n_inputs):  # type: ignore[no-untyped-def]
        blocks = _UNPACK(p, n_outputs, n_inputs)
        for c in blocks:
            change(c)
        return blocks
    return unpack


def _zero(name):  # type: ignore[no-untyped-def]
    def change(c):  # type: ignore[no-untyped-def]
        c[name] = 0 * c[name]
    return change


def _norm_factor_dropped(c):  # type: ignore[no-untyped-def]
    c["stationary_norm"] = 0 * c["stationary_norm"] + 1.0


#: name -> (weights, change of the unpacked constants)
CONSTANT_MUTANTS = {
    "std-stationary-part-dropped": ("first", _zero("std_stationary")),
    "std-linear-weight-part-dropped": ("first", _zero("std_linear")),
    "zeroth-order-norm-factor-dropped": ("zeroth", _norm_factor_dropped),
    "first-order-curvature-dropped": ("first", _zero("mean_curvature")),
}


@pytest.mark.parametrize("tube", ["ellipsoid", "zonotope"])
@pytest.mark.parametrize("mutant", sorted(CONSTANT_MUTANTS))
def test_constant_mutant_is_caught(mutant: str, tube: str, monkeypatch: pytest.MonkeyPatch,
                                   long_run: bool) -> None:
    weights, change = CONSTANT_MUTANTS[mutant]
    monkeypatch.setattr(gr, "casadi_unpack", _unpack_with(change))
    found, total, worst, _ = case_escapes(tube, weights, 6000 if long_run else 1000)
    print(f"mutant {mutant} {tube}: {found} escapes / {total} samples, max gauge {worst:.3f}")
    assert found > 0


def _increment_linearised(kernel, r):  # type: ignore[no-untyped-def]
    """``phi(r) / 2``: an increment factor that under-states the RKHS distance."""
    return 0.5 * zp_increment(kernel, r)


zp_increment = gr.casadi_increment_factor


def _drop_box_column(half_widths):  # type: ignore[no-untyped-def]
    return ca.diag(half_widths)[:, :-1]


def _drop_linear_generator(A, G):  # type: ignore[no-untyped-def]
    return ca.mtimes(A, G)[:, 1:]


def _max_generator_reach(Y, eps=0.0):  # type: ignore[no-untyped-def]
    """The longest generator's norm: the triangle bound with max for sum (not sound)."""
    return ca.mmax(ca.sqrt(ca.sum1(Y * Y)))


def _root_sum_square_reach(Y, eps=0.0):  # type: ignore[no-untyped-def]
    """``sqrt(sum_i ||y_i||^2)``: the triangle bound as if the generators were orthogonal
    (Frobenius norm; not sound, ``Y = [y, y]`` reaches ``2 ||y||`` but gives ``sqrt 2``)."""
    return ca.sqrt(ca.sumsqr(Y))


ZONOTOPE_MUTANTS = {
    "drop-box-column": ("box_generators", _drop_box_column),
    "drop-linear-generator": ("linear_generators", _drop_linear_generator),
    "max-generator-reach": ("reach_radius", _max_generator_reach),
    "root-sum-square-reach": ("reach_radius", _root_sum_square_reach),
}


@pytest.mark.parametrize("weights", ["first", "zeroth"])
@pytest.mark.parametrize("mutant", sorted(ZONOTOPE_MUTANTS))
def test_zonotope_mutant_is_caught_with_guaranteed_constants(
        mutant: str, weights: str, monkeypatch: pytest.MonkeyPatch, long_run: bool) -> None:
    attribute, replacement = ZONOTOPE_MUTANTS[mutant]
    monkeypatch.setattr(zp, attribute, replacement)
    found, total, worst, _ = case_escapes("zonotope", weights, 6000 if long_run else 1000)
    print(f"mutant {mutant} {weights}: {found} escapes / {total} samples, max gauge "
          f"{worst:.3f}")
    assert found > 0


def test_increment_factor_mutant_is_caught(monkeypatch: pytest.MonkeyPatch) -> None:
    """Half the increment factor ``sqrt(2 (1 - rho))`` under-states the zeroth-order term."""
    monkeypatch.setattr(gr, "casadi_increment_factor", _increment_linearised)
    for tube in ("ellipsoid", "zonotope"):
        found, total, _, _ = case_escapes(tube, "zeroth", 1000)
        print(f"mutant half-increment-factor {tube}: {found} escapes / {total} samples")
        assert found > 0


_FACTOR_REACH = sm.EllipsoidalPredictor._factor_reach


def _factor_reach_feedback_dropped(self, Q, K, F):  # type: ignore[no-untyped-def]
    return _FACTOR_REACH(self, Q, ca.DM.zeros(*K.shape), F)


def _factor_bound_halved(Q, FS, method, spread):  # type: ignore[no-untyped-def]
    return 0.5 * _FACTOR_BOUND(Q, FS, method, spread)


_FACTOR_BOUND = predictor_module.factor_lambda_max_bound


@pytest.mark.parametrize("mutant", ["feedback-part-dropped", "factor-bound-halved"])
def test_ellipsoid_reach_mutant_is_caught_with_guaranteed_constants(
        mutant: str, monkeypatch: pytest.MonkeyPatch, long_run: bool) -> None:
    """The reach of ``F S (x - p)`` without the input part ``F_u K``, or half the
    eigenvalue bound of ``F S Q S^T F^T``: images escape."""
    if mutant == "feedback-part-dropped":
        monkeypatch.setattr(sm.EllipsoidalPredictor, "_factor_reach",
                            _factor_reach_feedback_dropped)
    else:
        monkeypatch.setattr(predictor_module, "factor_lambda_max_bound", _factor_bound_halved)
    found = total = 0
    for weights in ("first", "zeroth"):
        e, n, _, _ = case_escapes("ellipsoid", weights, 6000 if long_run else 1000)
        found, total = found + e, total + n
    print(f"mutant {mutant} ellipsoid: {found} escapes / {total} samples")
    assert found > 0


# --- the prior's curvature -----------------------------------------------------------------------
PRIOR_P, PRIOR_K = np.array([np.pi / 2, 0.0]), np.array([0.0])
PRIOR_G = np.diag([0.4, 0.01])
PRIOR_Q = np.diag([0.16, 1e-4])
PRIOR_GAIN = np.zeros((1, 2))


def prior_band(model_kind: str, lie: bool = False) -> Band:
    """The Euler pendulum prior (stating zero curvature if ``lie``) with a residual of zero
    mean and std 1e-4: guaranteed (the tight model, constants 0) or Lipschitz (the
    synthetic residual, constants 0; with ``model_kind="metric"`` stated in 4 I)."""
    plant = sm.InvertedPendulum()
    prior, h = euler_pendulum_prior(plant)
    if lie:
        prior = NonlinearModel(prior.symbolic, 2, 1, [0.0, 0.0])
    a0 = np.concatenate([PRIOR_P, PRIOR_K])
    if model_kind == "guaranteed":
        zeros = np.zeros((2, 3, 3))
        model = TightGuaranteedModel(a0, zeros, zeros, np.repeat(np.eye(3)[None], 2, 0),
                                     [0.0, 0.0], [0.0, 0.0], [1e-4, 1e-4], np.zeros((2, 3)),
                                     mode="none")
        return Band(prior, model, h, model.predict_std, BETA)
    residual = SyntheticResidual(2, 1, np.random.default_rng(0), centre=a0)
    residual.a[:] = 0.0
    residual.q[:] = 0.0
    residual.M[:] = 0.0
    residual.s0[:] = 1e-4
    residual.s1[:] = 0.0
    residual.build()
    if model_kind == "metric":
        residual.lipschitz_metric = np.repeat(4.0 * np.eye(3)[None], 2, axis=0)
    return Band(prior, residual, h, lambda Z: (residual.mean(Z), residual.std(Z)), BETA)


PRIOR_PATHS = [("ellipsoid", "euclidean"), ("ellipsoid", "metric"), ("zonotope", "euclidean"),
               ("zonotope", "metric"), ("ellipsoid", "guaranteed"),
               ("zonotope", "guaranteed")]


def prior_escapes(tube: str, kind: str, band: Band, n_samples: int,
                  predictor_hook=None) -> tuple[int, int, float]:  # type: ignore[no-untyped-def]
    model = band.model
    terms = model.terms() if kind == "guaranteed" else model.lipschitz(model.lipschitz_metric)
    cls = ZonotopePredictor if tube == "zonotope" else sm.EllipsoidalPredictor
    predictor = cls(band.prior, model, terms, BETA)
    if predictor_hook is not None:
        predictor_hook(predictor)
    S = PRIOR_G if tube == "zonotope" else PRIOR_Q
    return _escapes(band, predictor, S, PRIOR_GAIN, PRIOR_P, PRIOR_K, n_samples,
                    np.random.default_rng(5))


@pytest.mark.parametrize("tube, kind", PRIOR_PATHS)
def test_prior_curvature_tight_case_is_sound_and_nearly_attained(tube: str, kind: str,
                                                                 long_run: bool) -> None:
    found, total, worst = prior_escapes(tube, kind, prior_band(kind),
                                        6000 if long_run else 1000)
    print(f"prior tight {tube} {kind}: {found} escapes / {total} samples, max gauge "
          f"{worst:.4f}")
    assert found == 0
    assert worst > (0.98 if tube == "zonotope" else 0.7)


@pytest.mark.parametrize("tube, kind", PRIOR_PATHS)
def test_prior_curvature_deleted_is_caught(tube: str, kind: str, long_run: bool) -> None:
    """The prior's curvature stated as zero (its term deleted): images escape."""
    found, total, worst = prior_escapes(tube, kind, prior_band(kind, lie=True),
                                        6000 if long_run else 1000)
    print(f"mutant no-prior-curvature {tube} {kind}: {found} escapes / {total} samples, "
          f"max gauge {worst:.3f}")
    assert found > 0


@pytest.mark.parametrize("tube", ["ellipsoid", "zonotope"])
def test_guaranteed_remainder_without_its_prior_term_is_caught(tube: str) -> None:
    """The guaranteed remainder's own prior term removed (its ``L_dh`` set to 0 after
    construction, the prior stating the truth): images escape."""
    def hook(predictor):  # type: ignore[no-untyped-def]
        predictor._guaranteed.prior_curvature = ca.DM.zeros(2, 1)

    found, total, worst = prior_escapes(tube, "guaranteed", prior_band("guaranteed"), 1000,
                                        hook)
    print(f"mutant guaranteed-no-prior-term {tube}: {found} escapes / {total} samples")
    assert found > 0
