"""SafeMPC: the LQR known answer, Algorithm 3's fallback chain, bad input, one build,
the warm start's shift, and the model's parameters read at every solve."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest
import scipy.linalg

import safempc as sm
from safempc.models.dynamics import LinearModel
from safempc.models.gp import GPHyperparameters, GPResidualModel
from safempc.models.residual import LipschitzConstants
from safempc.controller import SafeMPC
from safempc.plan import InputSource
from safempc.solvers import IpoptOptions, IpoptSolver, SolveResult
from _residuals import ConstantResidual

A = np.array([[1.0, 0.1], [0.0, 1.0]])
B = np.array([[0.005], [0.1]])
Q = np.diag([1.0, 2.0])
R = np.array([[0.5]])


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


def _config(horizon: int, box: float = 1e3, **settings) -> sm.SafeMPCConfig:
    backup = _Backup()
    defaults = dict(
        horizon=horizon,
        safe_set=sm.Polytope.from_box([-box, -box], [box, box]),
        input_constraints=sm.Polytope.from_box([-box], [box]),
        lipschitz=LipschitzConstants.zeros(2),
        objective="tracking",
        tracking=sm.TrackingCost(Q, R, terminal_weight=backup.P),
        solver=IpoptOptions(tol=1e-12, max_iter=200),
    )
    defaults.update(settings)
    return sm.SafeMPCConfig(**defaults)


@pytest.mark.parametrize("horizon", [1, 3, 5])
def test_first_input_equals_lqr_without_model_error(horizon: int) -> None:
    """Zero model error, no active constraint, terminal weight = LQR cost-to-go: the
    MPC's first input is the LQR input (dynamic programming)."""
    backup = _Backup()
    controller = SafeMPC(_config(horizon), LinearModel(A, B), ConstantResidual(2, 1),
                         backup)
    for x in ([0.3, -0.2], [-1.0, 0.5], [2.0, 1.0]):
        u = controller.step(np.array(x))
        assert controller.info.feasible, controller.info
        assert controller.info.source is InputSource.PLAN
        np.testing.assert_allclose(u, backup(np.array(x)), atol=1e-6)


class _FailAfter:
    """A solver factory whose solver succeeds ``n_ok`` times, then fails with no usable
    iterate (NaN), so that not even ``accept_feasible_iterates`` can plan with it."""

    def __init__(self, n_ok: int) -> None:
        self.n_ok = n_ok
        self.calls = 0

    def __call__(self, problem):
        real = IpoptSolver(problem, IpoptOptions(tol=1e-10))
        outer = self

        class Solver:
            def solve(self, *args, **kwargs) -> SolveResult:
                outer.calls += 1
                result = real.solve(*args, **kwargs)
                if outer.calls <= outer.n_ok:
                    return result
                return SolveResult(False, "mocked failure", 3, 1e-3,
                                   np.full_like(result.x, np.nan), result.f, result.g,
                                   result.lam_x, result.lam_g)

        return Solver()


def test_fallback_applies_the_shifted_plan_then_the_backup() -> None:
    horizon = 4
    backup = _Backup()
    factory = _FailAfter(n_ok=1)
    controller = SafeMPC(_config(horizon), LinearModel(A, B), ConstantResidual(2, 1),
                         backup, solver=factory)
    x = np.array([0.5, -0.3])
    u0 = controller.step(x)
    plan = controller.plan
    assert controller.info.source is InputSource.PLAN
    xs, inputs, infos = [x], [u0], [controller.info]
    for _ in range(horizon + 1):
        x = A @ x + B @ inputs[-1]
        xs.append(x)
        inputs.append(controller.step(x))
        infos.append(controller.info)
    sources = [info.source for info in infos]
    assert sources == [InputSource.PLAN] + [InputSource.SHIFTED] * (horizon - 1) + \
        [InputSource.BACKUP] * 2
    assert [info.plan_step for info in infos[1:horizon]] == list(range(1, horizon))
    for i in range(1, horizon):
        expected = plan.k[i] + plan.gains[i] @ (xs[i] - plan.centres[i - 1])
        np.testing.assert_allclose(inputs[i], expected, atol=1e-12)
    np.testing.assert_allclose(inputs[horizon], backup(xs[horizon]), atol=1e-12)
    assert all(info.status == "mocked failure" for info in infos[1:])
    assert not any(info.feasible for info in infos[1:])


def test_backup_before_the_first_plan_and_margin_check_rejects_bad_plans() -> None:
    """A solver that 'succeeds' with a plan violating the terminal constraint is not
    trusted: the margins are re-checked numerically."""
    backup = _Backup()

    def lying_solver(problem):
        real = IpoptSolver(problem)

        class Solver:
            def solve(self, x0, *args, **kwargs):
                result = real.solve(x0, *args, **kwargs)
                bad = np.full_like(result.x, 50.0)  # far outside the small safe set
                return SolveResult(True, "Solve_Succeeded", 1, 1e-3, bad, 0.0, result.g,
                                   result.lam_x, result.lam_g)

        return Solver()

    config = _config(2, box=1.0, objective="exploration", tracking=None)
    controller = SafeMPC(config, LinearModel(A, B), ConstantResidual(2, 1, std=1e-3),
                         backup, solver=lying_solver)
    x = np.array([0.1, 0.0])
    u = controller.step(x)
    assert controller.info.source is InputSource.BACKUP
    assert not controller.info.feasible
    assert "margin" in controller.info.status
    np.testing.assert_allclose(u, backup(x))


def test_strict_mode_raises() -> None:
    config = _config(2, strict=True)
    controller = SafeMPC(config, LinearModel(A, B), ConstantResidual(2, 1), _Backup(),
                         solver=_FailAfter(n_ok=0))
    with pytest.raises(sm.PlanningError):
        controller.step(np.array([0.1, 0.1]))


@pytest.mark.parametrize("x,error", [([0.1], sm.DimensionError),
                                     ([np.nan, 0.0], sm.NonFiniteError),
                                     ([[0.1, 0.2]], sm.DimensionError)])
def test_bad_state_raises_before_any_solve(x, error) -> None:
    factory = _FailAfter(n_ok=10)
    controller = SafeMPC(_config(2), LinearModel(A, B), ConstantResidual(2, 1), _Backup(),
                         solver=factory)
    with pytest.raises(error, match="x"):
        controller.step(np.array(x))
    assert factory.calls == 0


def test_update_model_changes_parameters_only(monkeypatch) -> None:
    builds = []
    original = ca.nlpsol
    monkeypatch.setattr(ca, "nlpsol", lambda *a, **k: builds.append(1) or original(*a, **k))
    model = ConstantResidual(2, 1, std=1e-6)
    controller = SafeMPC(_config(2), LinearModel(A, B), model, _Backup())
    n_built = len(builds)
    x = np.array([0.2, 0.0])
    for _ in range(5):
        u = controller.step(x)
        x_next = A @ x + B @ u
        controller.update_model(x, u, x_next)
        x = x_next
    assert len(builds) == n_built
    assert controller.n_builds == 1
    assert len(model.added) == 5
    z, y = model.added[0]
    np.testing.assert_allclose(y, 0.0, atol=1e-12)  # the prior is exact here


def test_mismatched_dimensions_raise() -> None:
    with pytest.raises(sm.DimensionError):
        SafeMPC(_config(2), LinearModel(np.eye(3), np.ones((3, 1))), ConstantResidual(3, 1),
                _Backup())
    with pytest.raises(sm.DimensionError):
        SafeMPC(_config(2), LinearModel(A, B), ConstantResidual(3, 1), _Backup())


def test_config_validation() -> None:
    with pytest.raises(sm.ParameterError, match="horizon"):
        _config(0)
    with pytest.raises(sm.ParameterError, match="beta"):
        _config(2, beta=-1.0)
    with pytest.raises(sm.ParameterError, match="tracking"):
        _config(2, tracking=None)
    with pytest.raises(sm.ParameterError, match="objective"):
        _config(2, objective="fastest")
    with pytest.raises(sm.DimensionError, match="feedback_gains"):
        _config(2, feedback_gains=np.ones((2, 2)))


def test_a_safe_set_that_leaves_the_state_constraints_is_refused() -> None:
    """X_safe within X is Assumption 8 (5.9): the last tube ellipsoid is kept in X_safe
    only, so a safe set that pokes out of X would let it leave X unseen. Cautious MPC has
    no terminal set and takes such a configuration."""
    def build(kind, box, state):
        return kind(_config(2, box=box, state_constraints=state), LinearModel(A, B),
                    ConstantResidual(2, 1), _Backup())

    wall = sm.Polytope(np.array([[1.0, 0.0]]), np.array([1.0]), bounded=False)  # x1 <= 1
    build(SafeMPC, 1.0, wall)                                  # X_safe touches the wall
    with pytest.raises(sm.ParameterError, match=r"reaches 0\.5 past row 0"):
        build(SafeMPC, 1.5, wall)
    cautious = sm.CautiousMPCConfig(horizon=2, input_constraints=_config(2).input_constraints,
                                    state_constraints=wall, objective="tracking",
                                    tracking=_config(2).tracking)
    sm.CautiousMPC(cautious, LinearModel(A, B), ConstantResidual(2, 1), _Backup())
    diagonal = sm.Polytope(np.array([[1.0, 1.0]]), np.array([1.0]), bounded=False)
    # The box [-0.6, 0.6]^2 lies in x1 <= 1 and x2 <= 1 but not in x1 + x2 <= 1: the
    # corner (0.6, 0.6) is (1.2 - 1) / sqrt(2) past it.
    with pytest.raises(sm.ParameterError, match=r"reaches 0\.141"):
        build(SafeMPC, 0.6, diagonal)


def test_a_solver_that_raises_is_a_fallback_not_a_crash() -> None:
    def raising(problem):
        class Solver:
            def solve(self, *args, **kwargs):
                raise RuntimeError("licence expired")
        return Solver()

    backup = _Backup()
    controller = SafeMPC(_config(2), LinearModel(A, B), ConstantResidual(2, 1), backup,
                         solver=raising)
    x = np.array([0.2, 0.1])
    u = controller.step(x)
    assert controller.info.source is InputSource.BACKUP
    assert "licence expired" in controller.info.status
    np.testing.assert_allclose(u, backup(x))


def test_ctrl_c_in_a_solve_reaches_the_callers_loop() -> None:
    """Ctrl-C is not a failed solve: no fallback, the caller's loop sees it
    (IpoptSolver raises it from inside Ipopt, tests/solvers/test_interrupts.py)."""
    def interrupted(problem):
        class Solver:
            def solve(self, *args, **kwargs):
                raise KeyboardInterrupt
        return Solver()

    controller = SafeMPC(_config(2), LinearModel(A, B), ConstantResidual(2, 1), _Backup(),
                         solver=interrupted)
    with pytest.raises(KeyboardInterrupt):
        controller.step(np.array([0.2, 0.1]))


def test_user_objective_receives_named_symbols() -> None:
    """A callable objective: push the last centre's velocity towards 0.3; the solution
    must do what the objective asks (known answer up to Ipopt's tolerance)."""
    seen = {}

    def objective(s: sm.TrajectorySymbols):
        seen.update(n_centres=len(s.centres), n_std=len(s.std), k_shape=s.k.shape)
        return (s.centres[-1][1] - 0.3) ** 2 + 1e-6 * ca.sumsqr(s.k)

    controller = SafeMPC(_config(3, objective=objective, tracking=None), LinearModel(A, B),
                         ConstantResidual(2, 1), _Backup())
    controller.step(np.zeros(2))
    assert seen == {"n_centres": 3, "n_std": 3, "k_shape": (1, 3)}
    assert controller.info.feasible
    assert controller.plan.centres[-1][1] == pytest.approx(0.3, abs=1e-4)


def test_performance_trajectory_shares_its_first_input() -> None:
    perf = sm.PerformanceTrajectory(horizon=6, shared_inputs=1)
    tracking = sm.TrackingCost(np.diag([1.0, 0.1]), np.eye(1) * 0.1, target=[1.0, 0.0])
    config = _config(2, objective="tracking", tracking=tracking, performance=perf)
    controller = SafeMPC(config, LinearModel(A, B), ConstantResidual(2, 1), _Backup())
    u = controller.step(np.zeros(2))
    plan = controller.plan
    assert plan.perf_inputs.shape == (6, 1)
    np.testing.assert_allclose(plan.perf_inputs[0], plan.k[0])
    np.testing.assert_allclose(u, plan.k[0])
    assert not np.allclose(plan.perf_inputs[1], plan.k[1])  # the rest is its own


def test_free_initial_state_stays_in_its_set() -> None:
    """Static exploration: x0 is a decision variable in its box; maximising the first
    input's distance from zero through a callable objective drives x0 to a corner
    where the tube still fits."""
    box = sm.Polytope.from_box([-0.5, -0.5], [0.5, 0.5])

    def objective(s):
        return -(s.x0[0] + s.x0[1])

    config = _config(2, box=1.0, objective=objective, tracking=None, initial_state_set=box)
    controller = SafeMPC(config, LinearModel(A, B), ConstantResidual(2, 1, 1e-3), _Backup())
    with pytest.raises(sm.ParameterError, match="plan"):
        controller.step(np.zeros(2))
    plan, info = controller.plan_once(np.zeros(2))
    assert plan is not None and info.feasible
    assert np.all(box.margins(plan.x0) >= -1e-9)
    np.testing.assert_allclose(plan.x0, [0.5, 0.5], atol=1e-5)


def test_warm_start_is_shifted_once_per_step_since_the_last_plan() -> None:
    """After fallback steps the warm start (w and both multipliers) must be the last
    solution shifted by the number of steps since it was found, not by one step every
    time (regression)."""
    horizon = 4
    backup = _Backup()
    factory = _FailAfter(n_ok=1)
    guesses: list[tuple[np.ndarray, ...]] = []
    results: list[SolveResult] = []

    def recording(problem):
        solver = factory(problem)
        inner = solver.solve

        class Solver:
            def solve(self, x0, p, lbx, ubx, lbg, ubg, lam_x0=None, lam_g0=None
                      ) -> SolveResult:
                guesses.append((np.array(x0, dtype=float), lam_x0, lam_g0))
                results.append(inner(x0, p, lbx, ubx, lbg, ubg, lam_x0, lam_g0))
                return results[-1]

        return Solver()

    controller = SafeMPC(_config(horizon), LinearModel(A, B), ConstantResidual(2, 1),
                         backup, solver=recording)
    x = np.array([0.5, -0.3])
    u = controller.step(x)
    plan, problem = controller.plan, controller.problem
    first = results[0]
    w, lam_x, lam_g = problem.join(plan.k), first.lam_x, first.lam_g
    assert np.any(lam_g[:-1] != lam_g[1:])  # a shift would be visible
    tail = backup(plan.centres[-1])
    for age in range(1, horizon):
        x = A @ x + B @ u
        u = controller.step(x)
        assert controller.info.source is InputSource.SHIFTED
        w = problem.shift(w, tail)
        lam_x = problem.shift_bound_multipliers(lam_x)
        lam_g = problem.shift_constraint_multipliers(lam_g)
        np.testing.assert_allclose(guesses[age][0], w, atol=1e-12)
        np.testing.assert_array_equal(guesses[age][1], lam_x)
        np.testing.assert_array_equal(guesses[age][2], lam_g)


def test_default_gain_is_the_discrete_lqr_gain_of_the_prior() -> None:
    """Known answer: -(R + B^T P B)^-1 B^T P A with P from scipy's Riccati solver."""
    np.testing.assert_allclose(sm.default_gain(LinearModel(A, B), _Backup()),
                               _Backup().gain, rtol=1e-9, atol=1e-12)


def test_default_gain_needs_the_backup_weights() -> None:
    with pytest.raises(sm.ParameterError, match="no Q and R"):
        sm.default_gain(LinearModel(A, B), lambda x: np.zeros(1))


def test_data_added_to_the_gp_directly_enter_the_next_solve() -> None:
    """No copy of the model's parameters behind its back: after ``gp.add`` (nothing called
    on the controller) the next solve gets the GP's new parameter vector, and the plan's
    first tube set is the box of beta times the GP's new std at (x0, k_0)."""
    hyper = GPHyperparameters([[0.5, 0.5, 0.5]] * 2, [1.0, 1.0], [1e-4, 1e-4],
                              target_mean=[0.0, 0.0], target_scale=[1.0, 1.0])
    rng = np.random.default_rng(3)
    gp = GPResidualModel(linear=False, max_points=20, hyperparameters=hyper).fit(
        rng.uniform(-1, 1, (5, 3)), 1e-3 * rng.standard_normal((5, 2)))
    sent = []

    def recording(problem):
        real = IpoptSolver(problem, IpoptOptions(tol=1e-10))

        class Solver:
            def solve(self, x0, p, *args):
                sent.append(np.array(p))
                return real.solve(x0, p, *args)

        return Solver()

    controller = SafeMPC(_config(2), LinearModel(A, B), gp, _Backup(), solver=recording)
    theta = controller.problem.parameter_layout["theta"].slice
    x = np.array([0.1, 0.0])
    controller.step(x)
    before = gp.parameter_vector()
    np.testing.assert_array_equal(sent[0][theta], before)
    u0 = controller.plan.k[0]
    gp.add(np.hstack([x, u0])[None], np.zeros((1, 2)))
    assert gp.parameter_vector().shape == before.shape
    assert not np.array_equal(gp.parameter_vector(), before)
    controller.step(x)
    np.testing.assert_array_equal(sent[1][theta], gp.parameter_vector())
    plan = controller.plan
    _, variance = gp.predict(np.hstack([x, plan.k[0]])[None])
    beta = controller.config.beta
    np.testing.assert_allclose(np.diag(plan.shapes[0]), 2 * beta ** 2 * variance[0],
                               rtol=1e-8)
