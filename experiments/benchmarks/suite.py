"""The cases and measurements of ``python -m experiments bench``.

One case is a plant, a safety horizon T, a GP capacity, a solver backend and JIT on or
off. Per case, one closed-loop run on the true plant (noise on, GP updated after every
step, as in :mod:`experiments.benchmarks.bench_controller`: the pendulum explores with
the ellipsoid tube and sampled constants, the cart-pole tracks the cart to x = 2.5 m with
the tube of its experiment: zonotope, guaranteed constants, gains designed from the
origin) gives the solve time per step (median, p90, max),
the median iteration count and the share of steps with a new verified plan, together
with the NLP build time and the solver build time (with JIT, the C compile is in it).

The **per-step limit** of a case is the time of one evaluation of the constraint
Jacobian plus the upper triangle of the Lagrangian Hessian ``hess_x(f + lam_g' g)``,
built once from the case's :class:`NLPProblem` (with the same JIT setting) and evaluated
at the points the solver returned (its ``x``, the step's parameters and ``lam_g``): the
least work one Newton-type step needs. Its median over all points is ``limit_ms``, and
``ratio = median_ms / limit_ms``. The same medians in CPU time of the solving thread
(``cpu_median_ms``, ``cpu_limit_ms``, ``cpu_ratio``) are less sensitive to other
processes on a shared machine.

Every case of one plant starts from the same learning setup (hyperparameters fitted once
from seed 1234, the recipe's initial data and Lipschitz constants from seed 0, the same
noise seed), so cases differ only in what the grid varies. A case that fails (a JIT
compile error, say) becomes a row with ``status="error"`` and its message, not an
exception.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import time
from dataclasses import dataclass, field, fields
from typing import Any, Callable, Iterable, Sequence

import casadi as ca
import numpy as np

import safempc as sm
from experiments import cartpole_episodes
from experiments.config import ConfigError
from experiments.benchmarks.bench_controller import (CARTPOLE_TRACKING, HYPER_SEED, PLANTS,
                                                     SEED)
from safempc.simulation import simulate
from safempc.solvers import (IpoptOptions, IpoptSolver, NLPProblem, SolveResult,
                             SQPSolver)
from safempc.solvers.backends import PRESETS
from safempc.solvers.functions import BufferedFunction, jit_options

__all__ = ["BACKENDS", "HORIZONS", "SIZES", "Case", "Row", "backend_factory", "make_cases",
           "prepare", "limit_functions", "per_step_limit", "run_case", "run_suite"]

HORIZONS = (1, 2, 5, 10)
SIZES = (25, 150, 500)
BACKENDS = ("ipopt", "sqp", "rti")
#: Repeated evaluations of the limit functions per solver point.
LIMIT_REPEATS = 3

SolverFactory = Callable[[NLPProblem], Any]


def backend_factory(name: str, jit: bool) -> SolverFactory:
    """The ``solver=`` factory of a TubeMPC for backend ``name``.

    Parameters
    ----------
    name : {"ipopt", "sqp", "rti"}
        Ipopt with the controller's default options; SQP with OSQP subproblems; its
        real-time iteration (the ``"rti"`` preset, ``safempc.solvers.backends.PRESETS``).
    jit : bool
        JIT-compile the backend's CasADi functions (:func:`safempc.solvers.functions.jit_options`).

    Returns
    -------
    callable
        ``factory(problem) -> NLPSolver``.
    """
    if name == "ipopt":
        options = IpoptOptions(jit=jit)
        return lambda problem: IpoptSolver(problem, options)
    if name in ("sqp", "rti"):
        sqp = dataclasses.replace(PRESETS[name], jit=jit)
        return lambda problem: SQPSolver(problem, sqp)
    raise ValueError(f"backend must be one of {list(BACKENDS)}, got {name!r}")


@dataclass(frozen=True)
class Case:
    """One point of the grid."""

    plant: str
    horizon: int
    size: int
    backend: str
    jit: bool


def make_cases(plants: Sequence[str], horizons: Sequence[int], sizes: Sequence[int],
               backends: Sequence[str], jits: Sequence[bool]) -> list[Case]:
    """The grid, plant-major, JIT innermost (so a case's JIT twin runs next to it)."""
    for plant in plants:
        if plant not in PLANTS:
            raise ConfigError(f"plant must be one of {sorted(PLANTS)}, got {plant!r}")
    for backend in backends:
        if backend not in BACKENDS:
            raise ConfigError(f"backend must be one of {list(BACKENDS)}, got {backend!r}")
    for name, values in (("horizon", horizons), ("size", sizes)):
        if any(int(v) < 1 for v in values):
            raise ConfigError(f"every {name} must be >= 1, got {list(values)}")
    return [Case(p, int(t), int(n), b, bool(j))
            for p, n, t, b, j in itertools.product(plants, sizes, horizons, backends, jits)]


@dataclass
class Row:
    """The numbers of one case (times in ms, build times in s; NaN where not measured).

    ``median_ms``, ``p90_ms``, ``max_ms`` and ``limit_ms`` are wall-clock; the ``cpu_``
    fields the same medians in CPU time of the solving thread.
    """

    plant: str
    horizon: int
    size: int
    backend: str
    jit: bool
    status: str = "ok"
    steps: int = 0
    feasible: float = math.nan
    median_ms: float = math.nan
    p90_ms: float = math.nan
    max_ms: float = math.nan
    iterations: float = math.nan
    nlp_build_s: float = math.nan
    solver_build_s: float = math.nan
    limit_ms: float = math.nan
    ratio: float = math.nan
    cpu_median_ms: float = math.nan
    cpu_limit_ms: float = math.nan
    cpu_ratio: float = math.nan
    error: str = ""

    @classmethod
    def columns(cls) -> list[str]:
        """The field names, in order (the CSV header)."""
        return [f.name for f in fields(cls)]


@dataclass
class _Prepared:
    """A plant's shared learning setup."""

    plant: Any
    hyperparameters: Any
    learned: Any
    noise_seed: int


#: The cheap learning setup of ``--quick`` (the experiment tests' ``SMALL_SETUP``): the
#: timings do not depend on the GP's quality, the hyperparameter fit took most of a small
#: run's time.
CHEAP_SETUP = {"n_hyper": 20, "hyper_iterations": 5, "lipschitz_samples": 20}


def prepare(plant_name: str, cheap: bool = False) -> _Prepared:
    """The learning setup every case of ``plant_name`` starts from (not timed); ``cheap``
    uses :data:`CHEAP_SETUP`."""
    plant = PLANTS[plant_name]()
    recipe = sm.SetupRecipe.for_plant(plant)
    if cheap:
        recipe = dataclasses.replace(recipe, **CHEAP_SETUP)
    hyper = recipe.fit_hyperparameters(plant, np.random.default_rng(HYPER_SEED))
    rng = np.random.default_rng(SEED)
    learned = recipe.prepare(plant, rng, hyperparameters=hyper)
    return _Prepared(plant, hyper, learned, int(rng.integers(2**31)))


@dataclass
class _Recorder:
    """Wraps a solver's ``solve`` to keep the points it returned (for the limit) and the
    CPU time of the calling thread per call (less sensitive to a loaded machine than the
    wall-clock ``solve_time``; the solvers run in that thread)."""

    solver: Any
    points: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = field(default_factory=list)
    cpu_times: list[float] = field(default_factory=list)

    def __post_init__(self) -> None:
        original = self.solver.solve

        def solve(x0: Any, p: Any, *args: Any, **kwargs: Any) -> SolveResult:
            start = time.thread_time()
            result = original(x0, p, *args, **kwargs)
            self.cpu_times.append(time.thread_time() - start)
            if np.all(np.isfinite(result.x)) and np.all(np.isfinite(result.lam_g)):
                self.points.append((result.x.copy(), np.array(p, float).reshape(-1),
                                    result.lam_g.copy()))
            return result

        self.solver.solve = solve


def limit_functions(problem: NLPProblem, jit: bool) -> tuple[ca.Function, ca.Function]:
    """``jac_g(x, p)`` and ``hess_l(x, p, lam_g)`` (upper triangle) of ``problem``."""
    x, p = problem.x, problem.p
    lam = type(x).sym("lam_g", problem.n_g)
    hess, _ = ca.hessian(problem.f + ca.dot(lam, problem.g), x)
    options = jit_options() if jit else {}
    return (ca.Function("limit_jac_g", [x, p], [ca.jacobian(problem.g, x)], options),
            ca.Function("limit_hess_l", [x, p, lam], [ca.triu(hess)], options))


def per_step_limit(problem: NLPProblem, points: Iterable[tuple[np.ndarray, np.ndarray,
                                                                np.ndarray]],
                   jit: bool, repeats: int = LIMIT_REPEATS) -> tuple[float, float]:
    """Median time (ms) of one ``jac_g`` plus one ``hess_l`` evaluation at ``points``.

    Parameters
    ----------
    problem : NLPProblem
    points : iterable of (x, p, lam_g)
        Arrays of shapes (n_x,), (n_p,), (n_g,).
    jit : bool
    repeats : int
        Timed evaluations per point.

    Returns
    -------
    wall_ms, cpu_ms : float
        Medians of the wall-clock and of the thread CPU time; NaN when there is no point.
    """
    jac, hess = (BufferedFunction(f) for f in limit_functions(problem, jit))
    wall, cpu = [], []
    for x, p, lam in points:
        for _ in range(repeats):
            start, start_cpu = time.perf_counter(), time.thread_time()
            jac(x, p)
            hess(x, p, lam)
            cpu.append(time.thread_time() - start_cpu)
            wall.append(time.perf_counter() - start)
    if not wall:
        return math.nan, math.nan
    return float(np.median(wall)) * 1e3, float(np.median(cpu)) * 1e3


def _controller(prepared: _Prepared, case: Case, gp: Any,
                factory: SolverFactory) -> sm.SafeMPC:
    """The case's SafeMPC. The pendulum explores with the ellipsoid tube and the setup's
    sampled constants; the cart-pole tracks with the tube that fits it, as in its
    experiment: the zonotope and the GP's guaranteed constants (its gains are designed by
    :func:`_design_gains`, after the build is timed)."""
    plant = prepared.plant
    if case.plant == "pendulum":
        config = sm.SafeMPCConfig.for_plant(plant, horizon=case.horizon,
                                            lipschitz=prepared.learned.lipschitz,
                                            objective="exploration")
        return sm.SafeMPC(config, plant.prior(), gp, sm.LQRBackup.for_plant(plant),
                          solver=factory)
    model = sm.GuaranteedResidual(gp)
    config = sm.SafeMPCConfig.for_plant(plant, horizon=case.horizon, lipschitz=model.terms(),
                                        objective="tracking", tracking=CARTPOLE_TRACKING,
                                        tube="zonotope")
    return sm.SafeMPC(config, plant.prior(), model, sm.LQRBackup.for_plant(plant),
                      solver=factory)


def _design_gains(case: Case, controller: sm.SafeMPC) -> None:
    """The cart-pole's gains for the tube, designed as its experiment designs them before
    an episode (:func:`experiments.cartpole_episodes.redesign_gains`: from the origin,
    ``gain_design_iterations``; nothing for T = 1)."""
    if case.plant == "cartpole":
        cartpole_episodes.redesign_gains(cartpole_episodes.Config(), controller)


def run_case(case: Case, steps: int, prepared: _Prepared) -> Row:
    """One closed-loop run of ``case``; a failure is a row with ``status="error"``."""
    row = Row(case.plant, case.horizon, case.size, case.backend, case.jit)
    try:
        learned = prepared.learned
        gp = learned.recipe.initial_gp(prepared.hyperparameters, learned.Z, learned.Y,
                                       case.size)
        inner = backend_factory(case.backend, case.jit)
        built: list[float] = []

        def factory(problem: NLPProblem) -> Any:
            start = time.perf_counter()
            solver = inner(problem)
            built.append(time.perf_counter() - start)
            return solver

        start = time.perf_counter()
        controller = _controller(prepared, case, gp, factory)
        total = time.perf_counter() - start
        row.solver_build_s, row.nlp_build_s = built[0], total - built[0]
        _design_gains(case, controller)
        recorder = _Recorder(controller.solver)
        record = simulate(prepared.plant, controller, np.zeros(prepared.plant.n_x), steps,
                          learn=True, rng=np.random.default_rng(prepared.noise_seed))
        times = record.solve_times * 1e3
        row.steps = record.n_steps
        row.feasible = float(np.mean(record.feasible))
        row.median_ms = float(np.median(times))
        row.p90_ms = float(np.percentile(times, 90))
        row.max_ms = float(times.max())
        row.iterations = float(np.median(record.iterations))
        row.cpu_median_ms = float(np.median(recorder.cpu_times)) * 1e3
        row.limit_ms, row.cpu_limit_ms = per_step_limit(controller.problem.nlp,
                                                        recorder.points, case.jit)
        row.ratio = row.median_ms / row.limit_ms
        row.cpu_ratio = row.cpu_median_ms / row.cpu_limit_ms
    except Exception as error:  # noqa: BLE001 - a failed case is a row of the table
        row.status, row.error = "error", f"{type(error).__name__}: {error}"[:300]
    return row


def run_suite(cases: Sequence[Case], steps: int,
              on_row: Callable[[Row], None] | None = None, cheap: bool = False
              ) -> list[Row]:
    """Run ``cases`` in order (each plant's setup prepared once, with ``cheap`` from
    :data:`CHEAP_SETUP`); ``on_row(row)`` after each."""
    prepared: dict[str, _Prepared] = {}
    rows = []
    for case in cases:
        if case.plant not in prepared:
            prepared[case.plant] = prepare(case.plant, cheap)
        row = run_case(case, steps, prepared[case.plant])
        rows.append(row)
        if on_row is not None:
            on_row(row)
    return rows
