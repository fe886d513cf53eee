"""With the GP's guaranteed constants, the symbolic and numeric paths of both tubes agree,
and the controller's exact numeric re-check is the final word on a plan.

- The cached MX rollout function (the graph the NLP differentiates) equals the tube
  chained step by step on numbers (``one_step_from_point`` + ``propagate``), on random
  states, inputs and gains, every weighting, to rounding.
- One step re-derived in NumPy from ``gp.guaranteed_constants()`` (not from ``theta``):
  exact interval-hull reaches for the zonotope (the graph's smooth ``|.|`` may only add,
  at most ``m eps`` per row), the eigenvalue bound's value checked against the exact
  ``lambda_max`` for the ellipsoid; the weights, linear map and remainder by their
  formulas (:mod:`safempc.guaranteed_remainder`).
- SafeMPC with guaranteed constants, both tubes: a solver that claims success for inputs
  whose exact margin is just below 0 is not believed (backup applied), one just above 0
  is accepted.
"""

from __future__ import annotations

import functools

import numpy as np
import pytest
import scipy.linalg
from _guaranteed import cartpole_band, pendulum_band

import safempc as sm
from safempc.eigen_bounds import factor_lambda_max_bound
from safempc.models.dynamics import LinearModel
from safempc.models.gp_bounds import increment_factor
from safempc.models.guaranteed_residual import GuaranteedResidual
from safempc.plan import InputSource
from safempc.predictor import EPS_RADIUS
from safempc.solvers import IpoptOptions, IpoptSolver, SolveResult
from safempc.zonotope_predictor import ZonotopePredictor

WEIGHTS = ("first", "zeroth", "auto", "min")


def _bands():
    return {"pendulum": pendulum_band("matern52", True), "cartpole": cartpole_band()}


def _predictor(band, tube: str, weights: str):
    cls = sm.EllipsoidalPredictor if tube == "ellipsoid" else ZonotopePredictor
    return cls(band.prior, band.model, band.model.terms(), band.beta, weights=weights)


@pytest.mark.parametrize("tube", ["ellipsoid", "zonotope"])
@pytest.mark.parametrize("system", ["pendulum", "cartpole"])
def test_mx_rollout_equals_the_numeric_chain(system: str, tube: str) -> None:
    band = _bands()[system]
    rng = np.random.default_rng(4)
    theta = band.model.parameter_vector()
    n_x, n_u, T = band.n_x, band.n_u, 3
    for weights in WEIGHTS:
        predictor = _predictor(band, tube, weights)
        x0 = 0.3 * rng.standard_normal(n_x)
        k = 0.3 * rng.standard_normal((n_u, T))
        gains = 0.5 * rng.standard_normal((T, n_u, n_x))
        centres, sets = predictor.predict(x0, k, gains)
        c, S = (np.asarray(v) for v in predictor.one_step_from_point(x0, k[:, 0], theta))
        c = c.ravel()
        for t in range(T):
            if t > 0:
                c, S = predictor.propagate(c, S, gains[t], k[:, t])
            np.testing.assert_allclose(centres[:, t], c, rtol=1e-12, atol=1e-14)
            np.testing.assert_allclose(sets[t], S, rtol=1e-10, atol=1e-14 * np.abs(S).max())


def _reference_parts(band, weights: str, p, k, reach):
    """Rows of the linear map and remainder half-widths of one step, from the NumPy
    constants, with ``reach(F)`` the reach of ``F S (x - p)`` and ``reach(None)`` the
    Euclidean one."""
    gp = band.model.gp
    constants = gp.guaranteed_constants()
    a = np.concatenate([p, k])
    _, std, J = (np.asarray(v) for v in band.model.casadi_function()(
        a, band.model.parameter_vector()))
    _, sigma = band.band(a[None])
    np.testing.assert_allclose(std.ravel(), sigma[0], rtol=1e-9)
    l = reach(None)
    rows, widths = [], []
    for j in range(band.n_x):
        r = reach(constants.curvature_metric[j])
        first = 0.5 * constants.mean_curvature[j] * r ** 2
        zeroth = constants.stationary_norm[j] * float(increment_factor(gp.kernel, r))
        w = {"first": 1.0, "zeroth": 0.0, "min": float(first <= zeroth)}.get(
            weights, zeroth / (zeroth + first + 1e-30))
        lin = constants.linear_gradient[j]
        rows.append(lin + w * (J[j] - lin))
        increase = reach(constants.std_stationary[j]) + reach(constants.std_linear[j])
        widths.append(0.5 * band.prior.gradient_lipschitz[j] * l ** 2 + w * first
                      + (1 - w) * zeroth + band.beta * (sigma[0, j] + increase))
    return np.array(rows), np.array(widths)


def _closed_loop(band, rows, p, k, K):
    A_h, B_h = band.prior.jacobians(p, k)
    n_x = band.n_x
    return A_h + rows[:, :n_x] + (B_h + rows[:, n_x:]) @ K


@pytest.mark.parametrize("weights", WEIGHTS)
@pytest.mark.parametrize("system", ["pendulum", "cartpole"])
def test_zonotope_step_matches_an_independent_numpy_step(system: str, weights: str) -> None:
    band = _bands()[system]
    rng = np.random.default_rng(6)
    predictor = _predictor(band, "zonotope", weights)
    n_x, n_u = band.n_x, band.n_u
    for _ in range(3):
        p, k = 0.5 * rng.standard_normal(n_x), 0.3 * rng.standard_normal(n_u)
        G = 0.05 * rng.standard_normal((n_x, n_x + 2))
        K = rng.standard_normal((n_u, n_x))
        SG = np.vstack([np.eye(n_x), K]) @ G
        reach = lambda F: float(np.linalg.norm(np.abs(SG if F is None else F @ SG)  # noqa
                                               .sum(axis=1)))
        rows, d = _reference_parts(band, weights, p, k, reach)
        A = _closed_loop(band, rows, p, k, K)
        c, G_next = predictor.propagate(p, G, K, k)
        np.testing.assert_allclose(c, band.nominal(p[None], k[None])[0][0], rtol=1e-10,
                                   atol=1e-13)
        np.testing.assert_allclose(G_next[:, :G.shape[1]], A @ G, rtol=1e-9, atol=1e-13)
        box = np.diag(G_next[:, G.shape[1]:])
        assert np.all(box >= d * (1 - 1e-12))
        np.testing.assert_allclose(box, d, rtol=1e-6)


@pytest.mark.parametrize("weights", WEIGHTS)
@pytest.mark.parametrize("system", ["pendulum", "cartpole"])
def test_ellipsoid_step_matches_an_independent_numpy_step(system: str, weights: str) -> None:
    """Reaches from the eigenvalue bound's value, checked against the exact one
    (>= it, within its worst case ``n^(1/8)`` for "schatten8"); the rest in NumPy."""
    band = _bands()[system]
    rng = np.random.default_rng(8)
    predictor = _predictor(band, "ellipsoid", weights)
    n_x, n_u = band.n_x, band.n_u
    for _ in range(3):
        p, k = 0.5 * rng.standard_normal(n_x), 0.3 * rng.standard_normal(n_u)
        M = 0.05 * rng.standard_normal((n_x, n_x))
        Q = M @ M.T + 1e-6 * np.eye(n_x)
        K = rng.standard_normal((n_u, n_x))
        S = np.vstack([np.eye(n_x), K])

        def reach(F):  # type: ignore[no-untyped-def]
            F = np.eye(n_x + n_u) if F is None else F
            FS = F @ S
            exact = np.linalg.eigvalsh(FS @ Q @ FS.T).max()
            spread = (np.linalg.norm(F[:, :n_x]) + np.linalg.norm(F[:, n_x:])
                      * np.linalg.norm(K))
            bound = float(factor_lambda_max_bound(Q, FS, predictor.eigenvalue_bound, spread))
            assert exact <= bound <= (1 + 1e-9) * (n_x + n_u) ** 0.125 * exact + 1e-15
            return np.sqrt(bound + EPS_RADIUS)

        rows, d = _reference_parts(band, weights, p, k, reach)
        A = _closed_loop(band, rows, p, k, K)
        Q1, Q2 = A @ Q @ A.T, n_x * np.diag(d ** 2)
        floor = 1e-10 * (np.trace(Q1) + np.trace(Q2))   # minkowski_shape's trace floor
        c = np.sqrt((np.trace(Q1) + floor) / (np.trace(Q2) + floor))
        reference = (1 + 1 / c) * Q1 + (1 + c) * Q2
        centre, Q_next = predictor.propagate(p, Q, K, k)
        np.testing.assert_allclose(centre, band.nominal(p[None], k[None])[0][0], rtol=1e-10,
                                   atol=1e-13)
        np.testing.assert_allclose(Q_next, reference, rtol=1e-9,
                                   atol=1e-13 * np.abs(reference).max())


# --- the numeric re-check ------------------------------------------------------------------------
A_LIN = np.array([[1.0, 0.1], [0.0, 1.0]])
B_LIN = np.array([[0.005], [0.1]])


class _Backup:
    """LQR of (A_LIN, B_LIN), unsaturated."""

    def __init__(self) -> None:
        self.Q, self.R = np.diag([1.0, 2.0]), np.array([[0.5]])
        P = scipy.linalg.solve_discrete_are(A_LIN, B_LIN, self.Q, self.R)
        self.P = P
        self.gain = -np.linalg.solve(self.R + B_LIN.T @ P @ B_LIN, B_LIN.T @ P @ A_LIN)

    def __call__(self, x: np.ndarray) -> np.ndarray:
        return np.asarray(x) @ self.gain.T


@functools.lru_cache(maxsize=None)
def _small_model() -> GuaranteedResidual:
    """A GP of a small smooth residual of the linear system (30 points), fitted once
    (a step never changes it)."""
    rng = np.random.default_rng(2)
    Z = rng.uniform(-1.0, 1.0, (30, 3))
    Y = 0.01 * np.sin(Z[:, :2]) + 1e-3 * rng.standard_normal((30, 2))
    return GuaranteedResidual(sm.GPResidualModel(kernel="rbf", linear=False,
                                                 n_iterations=15).fit(Z, Y))


def _controller(tube: str, solver=None) -> sm.SafeMPC:
    model = _small_model()
    config = sm.SafeMPCConfig(
        horizon=3, tube=tube, safe_set=sm.Polytope.from_box([-1.0, -1.0], [1.0, 0.3]),
        input_constraints=sm.Polytope.from_box([-5.0], [5.0]), lipschitz=model.terms(),
        beta=2.0, objective="tracking",
        tracking=sm.TrackingCost(np.diag([0.01, 1.0]), np.array([[0.01]]),
                                 target=np.array([0.0, 1.0])),
        solver=IpoptOptions(tol=1e-10, max_iter=200))
    return sm.SafeMPC(config, LinearModel(A_LIN, B_LIN), model, _Backup(), solver=solver)


def _claiming(w: np.ndarray):
    """A solver that claims success with the decision vector ``w``."""
    def factory(nlp):
        real = IpoptSolver(nlp)

        class Solver:
            def solve(self, x0, *args, **kwargs):
                result = real.solve(x0, *args, **kwargs)
                return SolveResult(True, "Solve_Succeeded", 1, 1e-3, w.copy(), 0.0, result.g,
                                   result.lam_x, result.lam_g)

        return Solver()
    return factory


@pytest.mark.parametrize("tube", ["ellipsoid", "zonotope"])
def test_a_plan_just_below_zero_margin_is_rejected(tube: str) -> None:
    """Inputs shifted from the verified plan until the exact margin lies in
    (-1e-7, 0) are not used, in (0, 1e-7) they are: the re-check is exact, at 0."""
    controller = _controller(tube)
    x = np.zeros(2)
    controller.step(x)
    assert controller.info.source is InputSource.PLAN
    problem, plan = controller.problem, controller.plan
    theta = controller.model.parameter_vector()

    def margin(shift: float) -> float:
        k = plan.k + shift
        centres, sets = problem.rollout(x, k, controller.gains, theta)
        return float(problem.margins(centres, sets, k, controller.gains)["min"])

    above, below = 0.0, 1.0             # margin(above) >= 0 > margin(below)
    assert margin(above) >= 0.0 > margin(below)
    for _ in range(80):
        if margin(above) < 1e-7 and margin(below) > -1e-7:
            break
        middle = 0.5 * (above + below)
        above, below = (middle, below) if margin(middle) >= 0.0 else (above, middle)
    assert -1e-7 < margin(below) < 0.0 <= margin(above) < 1e-7
    for shift, accepted in ((below, False), (above, True)):
        w = problem.join(plan.k + shift)
        fresh = _controller(tube, solver=_claiming(w))
        u = fresh.step(x)
        if accepted:
            assert fresh.info.source is InputSource.PLAN and fresh.plan.min_margin >= 0.0
            np.testing.assert_allclose(u, plan.k[0] + shift, rtol=1e-12)
        else:
            assert fresh.info.source is InputSource.BACKUP and fresh.plan is None
            assert "margin" in fresh.info.status
            np.testing.assert_allclose(u, fresh.backup(x))
