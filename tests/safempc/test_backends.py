"""The controller's NLP backends by name ("ipopt", "sqp", "rti"), tested like the Ipopt
path: the LQR known answer, injected faults down to OSQP's statuses, the numeric re-check
of a plan, RTI's warm start from its own (unverified) iterate, Ctrl-C inside a QP, a short
closed loop on the pendulum, and bad names and options."""

from __future__ import annotations

import functools
from types import SimpleNamespace

import numpy as np
import pytest
from osqp.interface import SolverStatus

import safempc as sm
from safempc.controller import SafeMPC
from safempc.models.dynamics import LinearModel
from safempc.plan import InputSource
from safempc.simulation import simulate
from safempc.solvers import (IpoptOptions, IpoptSolver, SQPOptions, SQPSolver, SolveResult,
                             SolverInputError, make_solver)
from _residuals import ConstantResidual
from test_controller import A, B, _Backup, _config

BACKENDS = ("ipopt", "sqp", "rti")
#: The tight settings of the LQR known answer, per backend.
TIGHT = {"ipopt": IpoptOptions(tol=1e-12, max_iter=200),
         "sqp": SQPOptions(tol=1e-10),
         "rti": SQPOptions(max_iter=1, tol=1e-10, qp_eps=1e-10)}


#: A tracking target that makes the backup's guess (and a shifted plan) non-optimal, so
#: that every solve runs at least one QP.
TARGET = np.array([0.3, 0.0])


def _controller(spec, horizon: int = 3, factory=None, target=TARGET, **settings
                ) -> SafeMPC:
    """The LQR-tracking controller of test_controller with the backend ``spec``."""
    controller = SafeMPC(_config(horizon, solver=spec, **settings), LinearModel(A, B),
                         ConstantResidual(2, 1), _Backup(), solver=factory)
    if target is not None:
        controller.set_target(target)
    return controller


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("horizon", [1, 3])
def test_first_input_equals_lqr_for_every_backend(backend: str, horizon: int) -> None:
    """Zero model error, no active constraint, terminal weight = the LQR cost-to-go: the
    first input is the LQR input (dynamic programming). The NLP is a QP in the inputs, so
    one SQP iteration (RTI) already lands on it, from a cold start too."""
    backup = _Backup()
    controller = _controller(TIGHT[backend], horizon, target=None)
    assert controller.config.backend == backend
    for x in ([0.3, -0.2], [-1.0, 0.5], [2.0, 1.0]):
        u = controller.step(np.array(x))
        assert controller.info.feasible and controller.info.source is InputSource.PLAN
        np.testing.assert_allclose(u, backup(np.array(x)), atol=1e-6)
        if backend == "rti":
            assert controller.info.iterations <= 1  # 0: the backup's guess is optimal
    x0 = np.array([0.3, -0.2])
    plan, info = controller.plan_once(x0, guess=np.zeros((horizon, 1)))  # a cold start
    assert plan is not None and info.feasible
    np.testing.assert_allclose(plan.k[0], backup(x0), atol=1e-6)
    if backend == "rti":
        assert info.iterations == 1


def test_the_name_selects_the_backend_and_its_mode() -> None:
    """Each name builds its own solver (a backend name that is ignored fails here)."""
    ipopt, sqp, rti = (_controller(name) for name in BACKENDS)
    assert isinstance(ipopt.solver, IpoptSolver)
    assert isinstance(sqp.solver, SQPSolver) and not sqp.solver.options.real_time
    assert isinstance(rti.solver, SQPSolver) and rti.solver.options.real_time
    assert rti.solver.options.max_iter == 1
    x = np.array([1.0, -0.5])
    for controller in (sqp, rti):
        controller.step(x)
        assert controller.info.feasible
        assert controller.info.status in ("Solve_Succeeded", "Feasible_Point_Found")
    assert rti.info.iterations == 1
    # Options objects select their backend too; real_time=True with a few iterations is RTI.
    assert _config(2, solver=SQPOptions(max_iter=3, real_time=True)).backend == "rti"
    assert _config(2, solver=SQPOptions(max_iter=3)).backend == "sqp"
    assert _config(2, solver="ipopt").solver == IpoptOptions()
    assert _config(2, solver="rti").solver == SQPOptions(max_iter=1, corrections=5,
                                                         constr_viol_tol=1e-6)
    assert _config(2, solver="sqp").solver == SQPOptions()


class _Faulty:
    """A factory around the configured backend: the first ``n_ok`` solves are real, the
    rest return the real solve's numbers marked as failed."""

    def __init__(self, spec, n_ok: int) -> None:
        self.spec, self.n_ok, self.calls = spec, n_ok, 0

    def __call__(self, problem):
        real, outer = make_solver(problem, self.spec), self

        class Solver:
            def solve(self, *args, **kwargs) -> SolveResult:
                outer.calls += 1
                result = real.solve(*args, **kwargs)
                if outer.calls <= outer.n_ok:
                    return result
                return SolveResult(False, "mocked failure", result.iterations,
                                   result.solve_time, result.x, result.f, result.g,
                                   result.lam_x, result.lam_g)

        return Solver()


@pytest.mark.parametrize("backend", ["sqp", "rti"])
def test_failed_solves_fall_back_to_the_shifted_plan_then_the_backup(backend: str) -> None:
    """Without ``accept_feasible_iterates`` a failed solve is a failed step even when its
    point is feasible (the real solution marked as failed): Algorithm 3 applies the
    shifted plan, then the backup."""
    horizon = 3
    config = _config(horizon, solver=backend, accept_feasible_iterates=False)
    backup = _Backup()
    controller = SafeMPC(config, LinearModel(A, B), ConstantResidual(2, 1), backup,
                         solver=_Faulty(config.solver, n_ok=1))
    x = np.array([0.5, -0.3])
    u = controller.step(x)
    plan = controller.plan
    assert controller.info.source is InputSource.PLAN
    sources = []
    for t in range(1, horizon + 2):
        x = A @ x + B @ u
        u = controller.step(x)
        sources.append(controller.info.source)
        assert controller.info.status == "mocked failure" and not controller.info.feasible
        assert controller.plan is (plan if t < horizon else None)
        if t < horizon:
            np.testing.assert_allclose(u, plan.input(t, x), atol=1e-12)
        else:
            np.testing.assert_allclose(u, backup(x), atol=1e-12)
    assert sources == [InputSource.SHIFTED] * (horizon - 1) + [InputSource.BACKUP] * 2


@pytest.mark.parametrize("backend", BACKENDS)
def test_a_failed_solve_whose_iterate_passes_the_re_check_is_a_plan(backend: str) -> None:
    """With ``accept_feasible_iterates`` (the default) the same failed-but-feasible solves
    give plans, marked as not converged; a failed solve whose iterate is not finite, or
    violates a margin, still falls back."""
    config = _config(3, solver=backend)
    assert config.accept_feasible_iterates
    controller = SafeMPC(config, LinearModel(A, B), ConstantResidual(2, 1), _Backup(),
                         solver=_Faulty(config.solver, n_ok=1))
    x = np.array([0.5, -0.3])
    u = controller.step(x)
    for _ in range(3):
        x = A @ x + B @ u
        u = controller.step(x)
        info = controller.info
        assert info.source is InputSource.PLAN and info.feasible
        assert not info.solver_success and info.status == "mocked failure"
        assert controller.plan.min_margin >= 0
        np.testing.assert_allclose(u, controller.plan.k[0], atol=0)
    for broken in (np.nan, 5e3):   # a non-finite iterate; one far outside the constraints
        def bad(result: SolveResult, value: float = broken) -> SolveResult:
            return SolveResult(False, "Maximum_Iterations_Exceeded", 1, 1e-3,
                               np.full_like(result.x, value), result.f, result.g,
                               result.lam_x, result.lam_g)
        failing = _controller(backend, 3, _Recording(backend, [None, bad]))
        y = np.array([0.5, -0.3])
        v = failing.step(y)
        failing.step(A @ y + B @ v)
        assert failing.info.source is InputSource.SHIFTED and not failing.info.feasible


#: OSQP's status texts.
OSQP_TEXT = {SolverStatus.OSQP_PRIMAL_INFEASIBLE: "primal infeasible",
             SolverStatus.OSQP_MAX_ITER_REACHED: "maximum iterations reached",
             SolverStatus.OSQP_NON_CVX: "problem non convex",
             SolverStatus.OSQP_SIGINT: "interrupted"}


def _osqp_result(status: SolverStatus, n: int, m: int) -> SimpleNamespace:
    """What ``osqp.OSQP.solve`` returns for a failed QP (NaN solution)."""
    info = SimpleNamespace(status_val=status, status=OSQP_TEXT[status], iter=7)
    return SimpleNamespace(info=info, x=np.full(n, np.nan), y=np.full(n + m, np.nan))


@pytest.mark.parametrize("backend", ["sqp", "rti"])
@pytest.mark.parametrize("fault,expected", [
    ("OSQP_PRIMAL_INFEASIBLE", "Infeasible_Problem_Detected (QP primal infeasible)"),
    ("OSQP_MAX_ITER_REACHED", "QP_Failed (maximum iterations reached)"),
    ("OSQP_NON_CVX", "QP_Failed (problem non convex)"),
    ("raises", "exception: osqp workspace corrupted")])
def test_osqp_failures_are_failed_steps_not_exceptions(backend: str, fault: str,
                                                       expected: str) -> None:
    """OSQP reports primal infeasibility, its iteration cap or a non-convex QP (after
    the regularisation), or raises: step() returns the fallback's input and info says
    why; the next healthy QP plans again. (With ``accept_feasible_iterates`` the solver's
    last iterate, here its start, would pass the re-check and plan: that is tested
    above.)"""
    controller = _controller(backend, accept_feasible_iterates=False)
    qp = controller.solver._qp._osqp
    real_solve = qp.solve
    n, m = controller.problem.nlp.n_x, controller.problem.nlp.n_g

    def broken(*args, **kwargs):
        if fault == "raises":
            raise RuntimeError("osqp workspace corrupted")
        return _osqp_result(SolverStatus[fault], n, m)

    x = np.array([0.4, 0.1])
    controller.step(x)
    plan = controller.plan
    assert plan is not None
    qp.solve = broken
    x = A @ x + B @ plan.k[0]
    u = controller.step(x)
    info = controller.info
    assert info.source is InputSource.SHIFTED and not info.feasible
    assert not info.solver_success
    np.testing.assert_allclose(u, plan.input(1, x), atol=1e-12)
    assert info.status == expected
    qp.solve = real_solve
    controller.step(A @ x + B @ u)
    assert controller.info.source is InputSource.PLAN


@pytest.mark.parametrize("backend", BACKENDS)
def test_a_slightly_infeasible_success_is_rejected_by_the_re_check(backend: str) -> None:
    """The solver claims success with its solution moved 1e-4 past the input bound the
    plan touches: the exact margins re-check < 0, so no plan, whatever the backend."""
    limit = 0.05  # the LQR input from x exceeds it: the bound is active

    def lying(problem):
        real = make_solver(problem, backend)

        class Solver:
            def solve(self, *args, **kwargs):
                result = real.solve(*args, **kwargs)
                x = result.x.copy()
                x[0] = np.sign(x[0]) * (limit + 1e-4)
                return SolveResult(True, "Solve_Succeeded", 1, 1e-3, x, result.f, result.g,
                                   result.lam_x, result.lam_g)
        return Solver()

    def build(solver=None) -> SafeMPC:
        config = _config(2, solver=backend, input_constraints=sm.Polytope.from_box(
            [-limit], [limit]))
        return SafeMPC(config, LinearModel(A, B), ConstantResidual(2, 1), _Backup(limit),
                       solver=solver)

    x = np.array([1.0, 0.5])
    honest = build()
    honest.step(x)
    assert honest.info.source is InputSource.PLAN
    assert abs(abs(honest.plan.k[0, 0]) - limit) < 1e-5  # active
    controller = build(lying)
    u = controller.step(x)
    assert controller.info.source is InputSource.BACKUP and not controller.info.feasible
    assert controller.info.solver_success
    assert "margin" in controller.info.status
    assert controller.plan is None
    np.testing.assert_allclose(u, controller.backup(x))


class _Recording:
    """A factory whose solver records each call's starting point and returns results
    from a script (the real solve where the script says None)."""

    def __init__(self, spec, script) -> None:
        self.spec, self.script, self.starts, self.results = spec, list(script), [], []

    def __call__(self, problem):
        real, outer = make_solver(problem, self.spec), self

        class Solver:
            def solve(self, x0, p, lbx, ubx, lbg, ubg, lam_x0=None, lam_g0=None):
                outer.starts.append((np.copy(x0), lam_x0, lam_g0))
                result = real.solve(x0, p, lbx, ubx, lbg, ubg, lam_x0, lam_g0)
                make = outer.script.pop(0) if outer.script else None
                result = result if make is None else make(result)
                outer.results.append(result)
                return result
        wrapped = Solver()
        wrapped.real_time = real.real_time   # what the controller asks a solver
        return wrapped


def _unverified(result: SolveResult) -> SolveResult:
    """An RTI iterate that did not reach feasibility: far outside the box."""
    x = np.full_like(result.x, 5e3)
    return SolveResult(False, "Maximum_Iterations_Exceeded", 1, 1e-3, x, result.f, result.g,
                       result.lam_x + 0.25, result.lam_g + 0.5)


@pytest.mark.parametrize("backend", ["rti", "sqp"])
def test_rti_continues_from_its_unverified_iterate_but_never_plans_with_it(backend) -> None:
    """RTI: the failed iterate is the next step's warm start (shifted once, with its
    multipliers) and never a plan or a fallback; the other backends restart from the
    last verified plan's solution (shifted twice)."""
    factory = _Recording(backend, [None, _unverified, None])
    controller = _controller(backend, 3, factory)
    problem = controller.problem
    x = np.array([0.5, -0.3])
    u = controller.step(x)
    plan, solved = controller.plan, factory.results[0]
    x = A @ x + B @ u
    u = controller.step(x)
    assert controller.info.source is InputSource.SHIFTED and controller.plan is plan
    np.testing.assert_allclose(u, plan.input(1, x), atol=1e-12)
    controller.step(A @ x + B @ u)
    start, lam_x, lam_g = factory.starts[2]
    if backend == "rti":
        failed = factory.results[1]
        expected = problem.shift(failed.x, problem.split(failed.x).k[-1])
        np.testing.assert_array_equal(start, expected)
        np.testing.assert_array_equal(lam_x, problem.shift_bound_multipliers(failed.lam_x))
        np.testing.assert_array_equal(lam_g,
                                      problem.shift_constraint_multipliers(failed.lam_g))
    else:
        tail = controller.backup(plan.centres[-1])
        np.testing.assert_array_equal(start, problem.shift(problem.shift(solved.x, tail),
                                                           tail))
    # The third solve is real: from either start it plans again, verified.
    assert controller.info.source is InputSource.PLAN
    assert controller.plan.min_margin >= 0


def test_a_factorys_real_time_solver_goes_on_from_its_iterate_whatever_the_config() -> None:
    """The warm-start rule follows the solver the factory built, not the configured
    backend's name: an RTI solver under the default (Ipopt) configuration still starts
    the next step from its failed iterate (regression: the benchmark's RTI rows ran
    without it)."""
    factory = _Recording("rti", [None, _unverified, None])
    controller = SafeMPC(_config(3), LinearModel(A, B), ConstantResidual(2, 1), _Backup(),
                         solver=factory)
    controller.set_target(TARGET)
    assert controller.config.backend == "ipopt"
    x = np.array([0.5, -0.3])
    u = controller.step(x)
    x = A @ x + B @ u
    u = controller.step(x)
    controller.step(A @ x + B @ u)
    failed, problem = factory.results[1], controller.problem
    np.testing.assert_array_equal(factory.starts[2][0],
                                  problem.shift(failed.x, problem.split(failed.x).k[-1]))


def test_rti_restarts_from_the_backup_guess_once_the_backup_acts() -> None:
    """Once the shifted plan is used up the backup acts, and RTI, like the other
    backends, restarts from the backup's guess (a diverged iterate is dropped: measured,
    keeping it cut RTI's feasible share on the pendulum at T = 5 from 30 % to 10 %)."""
    factory = _Recording("rti", [None] + [_unverified] * 3)
    controller = _controller("rti", 2, factory)
    problem = controller.problem
    x, states, sources = np.array([0.5, -0.3]), [], []
    for _ in range(4):
        states.append(x)
        u = controller.step(x)
        sources.append(controller.info.source)
        x = A @ x + B @ u
    assert sources == [InputSource.PLAN, InputSource.SHIFTED] + [InputSource.BACKUP] * 2
    failed = factory.results[1]  # the shifted plan's step continues from its iterate
    np.testing.assert_array_equal(factory.starts[2][0],
                                  problem.shift(failed.x, problem.split(failed.x).k[-1]))
    # After the backup acted (third step): the backup's guess, no multipliers.
    np.testing.assert_array_equal(factory.starts[3][0], controller._initial_guess(states[3]))
    assert factory.starts[3][1] is None and factory.starts[3][2] is None


@pytest.mark.parametrize("backend", ["sqp", "rti"])
def test_ctrl_c_inside_osqp_reaches_the_callers_loop(backend: str) -> None:
    """OSQP catches SIGINT itself and returns 'interrupted'; the solver raises it again
    and the controller lets it through (no fallback)."""
    controller = _controller(backend)
    n, m = controller.problem.nlp.n_x, controller.problem.nlp.n_g
    controller.solver._qp._osqp.solve = \
        lambda *a, **k: _osqp_result(SolverStatus.OSQP_SIGINT, n, m)
    with pytest.raises(KeyboardInterrupt):
        controller.step(np.array([0.2, 0.1]))
    assert controller.info is None  # no step was recorded


@functools.lru_cache(maxsize=1)
def _quickstart_learned():
    """The README quickstart's pendulum setup (its small recipe, seed 0)."""
    plant = sm.InvertedPendulum()
    backup = sm.LQRBackup.for_plant(plant)
    recipe = sm.SetupRecipe.for_plant(plant, n_hyper=100, hyper_iterations=50,
                                      lipschitz_samples=200)
    rng = np.random.default_rng(0)
    learned = recipe.prepare(plant, rng, backup=backup)
    return plant, backup, learned, int(rng.integers(2**31))


@pytest.mark.slow
@pytest.mark.parametrize("backend", ["sqp", "rti"])
def test_closed_loop_on_the_pendulum_has_no_violations(backend: str) -> None:
    """The README quickstart (its recipe, T = 2, exploration, the GP updated every step;
    here with 25 data slots) on the noisy true pendulum for 25 steps: no input violation,
    plans found, every plan's exact margins >= 0, and each plan applied on the
    noise-free plant from its state ends in the safe set."""
    plant, backup, learned, seed = _quickstart_learned()
    gp = learned.recipe.initial_gp(learned.hyperparameters, learned.Z, learned.Y, 25)
    config = sm.SafeMPCConfig.for_plant(plant, horizon=2, lipschitz=learned.lipschitz,
                                        objective="exploration", solver=backend)
    controller, plans = sm.SafeMPC(config, plant.prior(), gp, backup), []
    assert controller.config.backend == backend

    def keep(t: int, x: np.ndarray, u: np.ndarray) -> None:
        if controller.info.source is InputSource.PLAN:
            plans.append(controller.plan)

    record = simulate(plant, controller, np.zeros(2), 25, learn=True,
                      rng=np.random.default_rng(seed), callback=keep)
    assert record.n_violations == 0 and not np.any(record.input_violations)
    assert len(plans) >= 5, record.source_counts()  # measured: 7 (sqp), 10 or more (rti)
    for plan in plans:
        assert plan.min_margin >= 0
        x = plan.x0
        for t in range(plan.horizon):
            u = plan.input(t, x)
            assert np.all(np.abs(u) <= plant.input_upper + 1e-9)
            x = plant.step(x, u)
        assert config.safe_set.margins(x).min() >= 0


@pytest.mark.parametrize("spec", ["SQP", "osqp", "", 3, {"max_iter": 1}, None])
def test_bad_backend_names_and_types_list_the_valid_ones(spec) -> None:
    with pytest.raises(sm.ParameterError, match=r"solver.*'ipopt', 'sqp', 'rti'"):
        _config(2, solver=spec)
    with pytest.raises(SolverInputError, match=r"solver.*'ipopt', 'sqp', 'rti'"):
        make_solver(None, spec)  # type: ignore[arg-type]


@pytest.mark.parametrize("options,field", [
    (lambda: SQPOptions(max_iter=0), "max_iter"),
    (lambda: SQPOptions(qp_eps=-1.0), "qp_eps"),
    (lambda: SQPOptions(real_time="yes"), "real_time"),
    (lambda: IpoptOptions(tol=0.0), "tol")])
def test_bad_options_raise_before_any_build(options, field: str) -> None:
    with pytest.raises(SolverInputError, match=field):
        _config(2, solver=options())


@pytest.mark.parametrize("backend", ["ipopt", "sqp"])
def test_ctrl_c_that_casadi_turns_into_another_exception_still_stops_the_step(
        backend: str, monkeypatch) -> None:
    """CasADi can turn a SIGINT into an exception of its own (a RuntimeError, or a
    SystemError inside a conversion), which the controller answers as a failed solve;
    ``step`` raises the KeyboardInterrupt again (before the fix, a cart-pole run went on
    after Ctrl-C in 1 of 2 tries by hand)."""
    import signal
    controller = _controller(backend)

    def swallowing_solve(*args, **kwargs):
        try:
            signal.raise_signal(signal.SIGINT)
        except KeyboardInterrupt:
            raise RuntimeError("KeyboardInterruptException") from None

    monkeypatch.setattr(controller.solver, "solve", swallowing_solve)
    with pytest.raises(KeyboardInterrupt):
        controller.step(np.array([0.2, 0.1]))
