"""SafeMPC with a zonotope tube (``SafeMPCConfig(tube="zonotope")``): known answers, the
smooth NLP margins never above the exact ones, the exact re-check as the final word,
the remainder constants as a parameter block, the ellipsoid path unchanged, closed loops
on the pendulum, plotting, and bad input."""

from __future__ import annotations

import itertools

import casadi as ca
import matplotlib
import numpy as np
import pytest
import scipy.linalg
from scipy.spatial import ConvexHull

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

import safempc as sm  # noqa: E402
from safempc.models.dynamics import LinearModel  # noqa: E402
from safempc.models.residual import LipschitzConstants  # noqa: E402
from safempc.controller import SafeMPC, TubeMPC  # noqa: E402
from safempc.plan import InputSource, Plan  # noqa: E402
from safempc.plotting import plot_tube, zonotope_outline  # noqa: E402
from safempc.simulation import simulate  # noqa: E402
from safempc.solvers import IpoptOptions, IpoptSolver, SolveResult  # noqa: E402
from safempc.zonotope import Zonotope  # noqa: E402
from safempc.zonotope_predictor import ZonotopePredictor  # noqa: E402
from _residuals import ConstantResidual  # noqa: E402
from _setups import pendulum_setup  # noqa: E402

A = np.array([[1.0, 0.1], [0.0, 1.0]])
B = np.array([[0.005], [0.1]])
Q = np.diag([1.0, 2.0])
R = np.array([[0.5]])
STD = 0.01


class _Backup:
    """LQR of (A, B, Q, R), saturated to |u| <= limit."""

    def __init__(self, limit: float = 1e3) -> None:
        self.Q, self.R = Q, R
        P = scipy.linalg.solve_discrete_are(A, B, Q, R)
        self.P = P
        self.gain = -np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)
        self.limit = limit

    def __call__(self, x: np.ndarray) -> np.ndarray:
        return np.clip(np.asarray(x) @ self.gain.T, -self.limit, self.limit)


def _config(horizon: int, **settings) -> sm.SafeMPCConfig:
    """Tracking x = (0, 1) from the origin with the safe set x[1] <= 0.3 (a box)."""
    defaults = dict(
        horizon=horizon, tube="zonotope",
        safe_set=sm.Polytope.from_box([-1.0, -1.0], [1.0, 0.3]),
        input_constraints=sm.Polytope.from_box([-5.0], [5.0]),
        lipschitz=LipschitzConstants.zeros(2), beta=2.0,
        objective="tracking",
        tracking=sm.TrackingCost(np.diag([0.01, 1.0]), np.array([[0.01]]),
                                 target=np.array([0.0, 1.0])),
        solver=IpoptOptions(tol=1e-10, max_iter=200))
    defaults.update(settings)
    return sm.SafeMPCConfig(**defaults)


def _controller(horizon: int, solver=None, **settings) -> SafeMPC:
    return SafeMPC(_config(horizon, **settings), LinearModel(A, B),
                   ConstantResidual(2, 1, std=STD), _Backup(), solver=solver)


def _exact_margins(plan: Plan, config: sm.SafeMPCConfig) -> float:
    """The plan's smallest margin, recomputed from its Zonotope objects alone."""
    tube, U = plan.tube, config.input_constraints
    values = [U.h - U.H @ plan.k[0]]
    for t in range(1, plan.horizon):
        values.append(tube[t - 1].input_zonotope(plan.gains[t], plan.k[t]).margins(U.H, U.h))
    if config.state_constraints is not None:
        values += [Z.margins(config.state_constraints.H, config.state_constraints.h)
                   for Z in tube[:-1]]
    values.append(tube[-1].margins(config.safe_set.H, config.safe_set.h))
    return float(min(np.min(v) for v in values))


# ---- known answers --------------------------------------------------------------------------
@pytest.mark.parametrize("horizon", [1, 3, 5])
def test_linear_plan_has_the_exact_generators_and_touches_the_safe_set(horizon: int) -> None:
    """A linear prior with a constant std and zero constants: the zonotope tube is exact,
    ``G_1 = beta sigma I``, ``G_{t+1} = [(A + B K) G_t, beta sigma I]``; tracking a target
    beyond the face x[1] <= 0.3 pushes R_T onto the face: c_T[1] + sum_i |G_T[1, i]| = 0.3
    (up to the margin tolerance), and every exact margin is >= 0."""
    controller = _controller(horizon)
    controller.step(np.zeros(2))
    plan = controller.plan
    assert controller.info.source is InputSource.PLAN and plan.kind == "zonotope"
    assert plan.shapes is None and len(plan.generators) == horizon
    K = controller.gains
    G = 2.0 * STD * np.eye(2)
    for t in range(horizon):
        if t > 0:
            G = np.hstack([(A + B @ K[t]) @ G, 2.0 * STD * np.eye(2)])
        np.testing.assert_allclose(plan.generators[t], G, rtol=1e-12, atol=1e-15)
        assert isinstance(plan.tube[t], Zonotope)
    top = plan.centres[-1][1] + np.abs(plan.generators[-1][1]).sum()
    assert top == pytest.approx(0.3, abs=1e-5) and top <= 0.3
    assert plan.min_margin >= 0.0
    assert _exact_margins(plan, controller.config) == pytest.approx(plan.min_margin,
                                                                    abs=1e-12)
    np.testing.assert_allclose(plan.half_widths()[-1], np.abs(G).sum(axis=1), rtol=1e-12)


def test_the_zonotope_reaches_further_than_the_ellipsoid() -> None:
    """Same problem, T = 3: the ellipsoidal outer bound of the box R_1 (sqrt(n) larger)
    keeps the terminal centre further from the face than the exact zonotope, so the
    zonotope's tracking cost is lower."""
    costs = {}
    for tube in ("zonotope", "ellipsoid"):
        controller = _controller(3, tube=tube)
        controller.step(np.zeros(2))
        assert controller.info.source is InputSource.PLAN
        costs[tube] = controller.info.objective
        assert controller.plan.kind == tube
    assert costs["zonotope"] < costs["ellipsoid"]


# ---- smooth <= exact, and the exact re-check decides --------------------------------------
def test_nlp_margins_are_never_above_the_exact_margins() -> None:
    """At random inputs and states, every row of the NLP's tube constraints (smooth_abs)
    is <= the exact NumPy margin of the same tube and >= it minus m eps: so a solution
    that satisfies the NLP's rows always passes the exact re-check."""
    controller = _controller(4, lipschitz=LipschitzConstants(std=np.array([0.5, 0.3]),
                                                             mean_gradient=np.array([1.0,
                                                                                     2.0])),
                             state_constraints=sm.Polytope.from_box([-2.0, -3.0],
                                                                    [2.0, 3.0]))
    problem = controller.problem
    g = ca.Function("g", [problem.nlp.x, problem.nlp.p], [problem.nlp.g])
    rng = np.random.default_rng(0)
    theta = controller.model.parameter_vector()
    for _ in range(20):
        k = rng.uniform(-3.0, 3.0, size=(4, 1))
        x0 = rng.uniform(-0.5, 0.5, size=2)
        rows = np.asarray(g(problem.join(k), problem.parameters(
            x0, theta, controller.gains, np.zeros(2)))).ravel()
        centres, generators = problem.rollout(x0, k, controller.gains, theta)
        exact = problem.margins(centres, generators, k, controller.gains)
        smooth = problem.rows.split(rows)
        for name in ("state", "input", "terminal"):
            assert np.all(smooth[name] <= exact[name] + 1e-12), name
            width = max(G.shape[1] for G in generators) + 1
            assert np.all(smooth[name] >= exact[name] - width * 1e-8 - 1e-12), name


def test_slack_form_gives_the_exact_margins_and_the_same_plan() -> None:
    """The "slack" form: with every slack at |H G|, the NLP's margin rows are the exact
    margins and the slack rows s -+ a are >= 0; a larger slack only
    lowers the margin. On the linear problem it finds the smooth form's plan."""
    smooth = _controller(3)
    controller = _controller(3, zonotope_margins="slack")
    problem = controller.problem
    n = problem.variables["slack"].size
    assert n == problem.tube.n_slacks(problem.generator_counts) > 0
    assert problem.rows["slack"].size == 2 * n
    assert smooth.problem.variables["slack"].size == smooth.problem.rows["slack"].size == 0
    assert "slack" not in _controller(3, tube="ellipsoid").problem.variables
    theta = controller.model.parameter_vector()
    k = np.array([[0.4], [-0.3], [0.2]])
    x0 = np.array([0.05, -0.1])
    centres, generators = problem.rollout(x0, k, controller.gains, theta)
    exact = problem.margins(centres, generators, k, controller.gains)
    U, X = controller.config.input_constraints, controller.config.safe_set
    blocks = [U.H @ controller.gains[t] @ generators[t - 1] for t in (1, 2)] + \
        [X.H @ generators[-1]]
    s_exact = np.concatenate([np.abs(b).ravel(order="F") for b in blocks])
    g = ca.Function("g", [problem.nlp.x, problem.nlp.p], [problem.nlp.g])
    p = problem.parameters(x0, theta, controller.gains, np.zeros(2))
    w = problem.variables.join({"k": k, "slack": s_exact})
    rows = problem.rows.split(np.asarray(g(w, p)).ravel())
    for name in ("input", "terminal"):
        np.testing.assert_allclose(rows[name], exact[name], rtol=0, atol=1e-12)
    pairs = rows["slack"].reshape(-1)
    assert np.all(pairs >= -1e-12)
    larger = problem.variables.join({"k": k, "slack": s_exact + 0.01})
    assert np.all(problem.rows.split(np.asarray(g(larger, p)).ravel())["terminal"]
                  < rows["terminal"])
    for c in (smooth, controller):
        c.step(np.zeros(2))
        assert c.info.source is InputSource.PLAN
    np.testing.assert_allclose(controller.plan.k, smooth.plan.k, atol=1e-4)
    assert controller.plan.min_margin >= 0.0


def _lying(bad_after: int, value: float):
    """A solver that returns real solutions ``bad_after`` times, then claims success
    with every input set to ``value``."""
    def factory(nlp):
        real = IpoptSolver(nlp)

        class Solver:
            calls = 0

            def solve(self, x0, *args, **kwargs):
                result = real.solve(x0, *args, **kwargs)
                Solver.calls += 1
                if Solver.calls <= bad_after:
                    return result
                bad = np.full_like(result.x, value)
                return SolveResult(True, "Solve_Succeeded", 1, 1e-3, bad, 0.0, result.g,
                                   result.lam_x, result.lam_g)

        return Solver()
    return factory


def test_an_injected_plan_with_a_negative_exact_margin_is_not_used() -> None:
    """First a true plan; then the solver claims success for inputs at the bound, whose
    tube leaves the safe set (exact margin < 0): the controller applies the last plan's
    next step, not the claimed one; with no plan it applies the backup."""
    controller = _controller(3, solver=_lying(1, 5.0))
    x = np.zeros(2)
    u = controller.step(x)
    plan = controller.plan
    assert controller.info.source is InputSource.PLAN
    x = A @ x + B @ u
    u = controller.step(x)
    assert controller.info.source is InputSource.SHIFTED and not controller.info.feasible
    assert "margin" in controller.info.status
    np.testing.assert_allclose(u, plan.input(1, x), atol=1e-12)
    fresh = _controller(3, solver=_lying(0, 5.0))
    u = fresh.step(np.zeros(2))
    assert fresh.info.source is InputSource.BACKUP and fresh.plan is None
    np.testing.assert_allclose(u, fresh.backup(np.zeros(2)))
    # the claimed inputs really violate: exact margin of their tube < 0
    k = np.full((3, 1), 5.0)
    problem = fresh.problem
    theta = fresh.model.parameter_vector()
    centres, generators = problem.rollout(np.zeros(2), k, fresh.gains, theta)
    assert float(problem.margins(centres, generators, k, fresh.gains)["min"]) < 0


# ---- the constants parameter block ------------------------------------------------------------
def test_remainder_constants_are_a_parameter_block() -> None:
    """The zonotope NLP reads its remainder constants from the "constants" parameter
    block (n_x per constant), filled from the predictor; its tube at the default
    constants is the predictor's own, and other numbers change it without a rebuild."""
    lipschitz = LipschitzConstants(std=np.array([0.5, 0.3]), mean_gradient=np.array([1.0, 2.0]))
    controller = _controller(3, lipschitz=lipschitz)
    problem, predictor = controller.problem, controller.predictor
    assert isinstance(predictor, ZonotopePredictor)
    assert problem.constant_names == tuple(predictor.remainder_constants())
    block = problem.parameter_layout["constants"]
    assert block.size == 2 * len(problem.constant_names)
    theta = controller.model.parameter_vector()
    k = np.array([[0.3], [-0.2], [0.1]])
    p = problem.parameters(np.array([0.1, 0.0]), theta, controller.gains, np.zeros(2))
    expected = np.concatenate([np.asarray(v).ravel()
                               for v in predictor.remainder_constants().values()])
    np.testing.assert_array_equal(p[block.slice], expected)
    centres, generators = problem.rollout(np.array([0.1, 0.0]), k, controller.gains, theta)
    c_ref, G_ref = predictor.predict(np.array([0.1, 0.0]), k.T, controller.gains, theta)
    np.testing.assert_allclose(centres.T, c_ref, rtol=1e-12, atol=1e-15)
    for G, G_r in zip(generators, G_ref):
        np.testing.assert_allclose(G, G_r, rtol=1e-12, atol=1e-15)
    _, zero = problem.rollout(np.array([0.1, 0.0]), k, controller.gains, theta,
                              constants=np.zeros(block.size))
    assert np.abs(zero[-1]).sum() < np.abs(generators[-1]).sum()


# ---- the ellipsoid path is unchanged -----------------------------------------------------------
def test_ellipsoid_is_the_default_and_unchanged_by_the_tube_field() -> None:
    """``tube="ellipsoid"`` (the default) builds the same NLP as before: no constants
    block, the same sizes, and the same plan as the config without the field."""
    config = _config(3, tube="ellipsoid")
    default = sm.SafeMPCConfig(**{f: getattr(config, f) for f in (
        "horizon", "safe_set", "input_constraints", "lipschitz", "beta", "objective",
        "tracking", "solver")})
    assert default.tube == "ellipsoid"
    plans = []
    for cfg in (config, default):
        controller = SafeMPC(cfg, LinearModel(A, B), ConstantResidual(2, 1, std=STD),
                             _Backup())
        problem = controller.problem
        assert problem.kind == "ellipsoid" and problem.constant_names == ()
        assert problem.parameter_layout["constants"].size == 0
        controller.step(np.zeros(2))
        plans.append(controller.plan)
        assert controller.plan.kind == "ellipsoid" and controller.plan.generators is None
        assert isinstance(controller.plan.tube[0], sm.Ellipsoid)
    np.testing.assert_array_equal(plans[0].k, plans[1].k)
    np.testing.assert_array_equal(plans[0].shapes, plans[1].shapes)


# ---- closed loop on the pendulum -----------------------------------------------------------
@pytest.mark.slow
@pytest.mark.parametrize("horizon,form", [(1, "smooth"), (3, "smooth"), (5, "smooth"),
                                          (3, "slack")])
def test_pendulum_closed_loop_with_a_zonotope_tube(horizon: int, form: str,
                                                   long_run: bool) -> None:
    """Dynamic exploration on the noisy pendulum from the origin: plans are found, no
    input violation, and every applied plan's exact margins (recomputed from its Zonotope
    objects) are >= 0."""
    setup = pendulum_setup(horizon, tube="zonotope", zonotope_margins=form)
    controller = setup.controller
    plans: list[Plan] = []

    def keep(t: int, x: np.ndarray, u: np.ndarray) -> None:
        if controller.info.source is InputSource.PLAN:
            plans.append(controller.plan)

    record = simulate(setup.plant, controller, np.zeros(2), 40 if long_run else 8,
                      learn=True, rng=setup.rng, callback=keep)
    assert record.n_violations == 0
    assert plans, record.source_counts()
    for plan in plans:
        assert plan.kind == "zonotope"
        assert _exact_margins(plan, setup.config) >= 0.0
        assert _exact_margins(plan, setup.config) == pytest.approx(plan.min_margin, abs=1e-12)


# ---- plotting ------------------------------------------------------------------------------------
def _same_points(a: np.ndarray, b: np.ndarray) -> bool:
    return a.shape == b.shape and all(np.min(np.linalg.norm(b - p, axis=1)) < 1e-12 for p in a)


def test_zonotope_outline_known_answers() -> None:
    """A box gives its four corners, a parallelogram its four vertices, parallel and zero
    generators merge; the vertices run counter-clockwise."""
    box = zonotope_outline([1.0, 2.0], np.diag([0.5, 3.0]))
    assert _same_points(box, np.array([[0.5, -1.0], [1.5, -1.0], [1.5, 5.0], [0.5, 5.0]]))
    par = zonotope_outline([0.0, 0.0], np.array([[1.0, 1.0], [0.0, 1.0]]))
    assert _same_points(par, np.array([[-2.0, -1.0], [0.0, -1.0], [2.0, 1.0], [0.0, 1.0]]))
    merged = zonotope_outline([0.0, 0.0], np.array([[1.0, -2.0, 0.0, 0.0], [1.0, -2.0, 0.0,
                                                                            1.0]]))
    assert _same_points(merged, np.array([[-3.0, -4.0], [3.0, 2.0], [3.0, 4.0],
                                          [-3.0, -2.0]]))
    area = 0.5 * np.sum(box[:, 0] * np.roll(box[:, 1], -1) - np.roll(box[:, 0], -1) * box[:, 1])
    assert area == pytest.approx(6.0)       # positive: counter-clockwise
    assert _same_points(zonotope_outline([1.0, 1.0], np.zeros((2, 3))), np.array([[1.0, 1.0]]))


@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_zonotope_outline_names_a_non_finite_argument(bad: float) -> None:
    """A NaN or infinity in the centre or a generator is a typed error naming which; a
    generator matrix of the wrong shape is a dimension error."""
    with pytest.raises(sm.NonFiniteError, match="generators"):
        zonotope_outline([0.0, 0.0], np.array([[1.0, bad], [0.0, 1.0]]))
    with pytest.raises(sm.NonFiniteError, match="center"):
        zonotope_outline([bad, 0.0], np.eye(2))
    with pytest.raises(sm.DimensionError, match="generators"):
        zonotope_outline([0.0, 0.0], np.ones((3, 2)))


@pytest.mark.parametrize("seed", range(5))
def test_zonotope_outline_is_the_hull_of_the_projected_vertices(seed: int) -> None:
    """Random 4-D zonotopes projected to 2-D: the outline's vertices are exactly the
    extreme points of the projections of all 2^m points c + G xi, xi in {-1, 1}^m."""
    rng = np.random.default_rng(seed)
    Z = Zonotope(rng.normal(size=4), rng.normal(size=(4, 7)))
    dims = [1, 3]
    signs = np.array(list(itertools.product([-1.0, 1.0], repeat=Z.n_generators)))
    points = (Z.center + signs @ Z.generators.T)[:, dims]
    hull = points[ConvexHull(points).vertices]
    outline = zonotope_outline(Z.center[dims], Z.generators[dims])
    assert _same_points(outline, hull)


def test_plot_tube_draws_zonotopes() -> None:
    fig, ax = plt.subplots()
    centres = np.array([[0.0, 0.5], [0.0, 0.2]])
    generators = [np.diag([0.1, 0.2]), np.array([[0.1, 0.0, 0.05], [0.0, 0.2, 0.05]])]
    artists = plot_tube(ax, centres, generators=generators,
                        safe_set=sm.Polytope.from_box([-1, -1], [1, 1]), x0=np.zeros(2))
    assert len(artists["zonotopes"]) == 2 and not artists["ellipses"]
    drawn = artists["zonotopes"][1].get_xy()[:-1]   # matplotlib closes the polygon
    assert _same_points(drawn, zonotope_outline(centres[:, 1], generators[1]))
    with pytest.raises(sm.DimensionError, match="exactly one"):
        plot_tube(ax, centres, np.stack([np.eye(2)] * 2), generators=generators)
    with pytest.raises(sm.DimensionError, match="one matrix per centre"):
        plot_tube(ax, centres, generators=generators[:1])
    plt.close(fig)


# ---- bad input -------------------------------------------------------------------------------------
@pytest.mark.parametrize("tube", ["box", "Zonotope", 3, None])
def test_unknown_tube_names_the_valid_ones(tube) -> None:
    with pytest.raises(sm.ParameterError, match="tube must be one of .*ellipsoid.*zonotope"):
        _config(2, tube=tube)


def test_unknown_margin_form_is_refused() -> None:
    with pytest.raises(sm.ParameterError, match="zonotope_margins must be one of"):
        _config(2, zonotope_margins="abs")


def test_a_predictor_of_another_kind_than_the_config_is_refused() -> None:
    config = _config(2, tube="ellipsoid")
    prior, model = LinearModel(A, B), ConstantResidual(2, 1, std=STD)
    predictor = ZonotopePredictor(prior, model, config.lipschitz, config.beta)
    with pytest.raises(sm.ParameterError, match="tube='ellipsoid'"):
        TubeMPC(config, prior, model, _Backup(), predictor)


@pytest.mark.parametrize("tube", ["zonotope", "ellipsoid"])
def test_a_predictor_without_the_configs_noise_is_refused(tube) -> None:
    """A TubeMPC whose predictor does not add the config's noise bound would drop the
    noise from the guarantee: refused either way round; one built with the same set in
    the tube's form (the zonotope's box of an ellipsoid) is taken."""
    prior, model = LinearModel(A, B), ConstantResidual(2, 1, std=STD)
    kind = ZonotopePredictor if tube == "zonotope" else sm.EllipsoidalPredictor
    box = np.array([0.01, 0.02])
    noisy = _config(2, tube=tube, noise_box=box)
    quiet = _config(2, tube=tube)
    with pytest.raises(sm.ParameterError, match=r"noise bound \(noise_box\).*\(none\)"):
        TubeMPC(noisy, prior, model, _Backup(), kind(prior, model, noisy.lipschitz, 2.0))
    with pytest.raises(sm.ParameterError, match=r"noise bound \(none\).*a different one"):
        TubeMPC(quiet, prior, model, _Backup(),
                kind(prior, model, quiet.lipschitz, 2.0, noise_box=box))
    with pytest.raises(sm.ParameterError, match="a different one"):
        TubeMPC(noisy, prior, model, _Backup(),
                kind(prior, model, noisy.lipschitz, 2.0, noise_box=2 * box))
    TubeMPC(noisy, prior, model, _Backup(), kind(prior, model, noisy.lipschitz, 2.0,
                                                 noise_box=box))
    if tube == "zonotope":   # the same box, given as the ellipsoid it bounds
        TubeMPC(noisy, prior, model, _Backup(),
                kind(prior, model, noisy.lipschitz, 2.0, noise_shape=np.diag(box ** 2)))


def test_a_plan_needs_exactly_one_kind_of_set() -> None:
    common = dict(x0=np.zeros(2), centres=np.zeros((1, 2)), k=np.zeros((1, 1)),
                  gains=np.zeros((1, 1, 2)), min_margin=0.0)
    with pytest.raises(sm.ParameterError, match="exactly one"):
        Plan(shapes=None, **common)
    with pytest.raises(sm.ParameterError, match="exactly one"):
        Plan(shapes=np.eye(2)[None], generators=(np.eye(2),), **common)
