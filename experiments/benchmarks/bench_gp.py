"""Benchmark of the GP residual model's CasADi export against GPyTorch's prediction.

Run from the repository root: ``python experiments/benchmarks/bench_gp.py`` (add
``--capacity-only`` for the capacity updates alone). For input widths 3
(pendulum: 2 states + 1 input, 2 outputs) and 5 (cart-pole: 4 states + 1 input, 4 outputs)
at 150 training points, Matern-5/2 + linear kernel, it prints microseconds per evaluation
(median and [min, max] over repeats; each repeat averages many calls):

- ``casadi mean+var``: the mean-variance function called from Python on one input;
- ``casadi fused``: the fused ``(mean, std, mean_jacobian)`` function from Python;
- ``casadi fused, in C``: per input, one MX function that calls the fused function at
  STAGES inputs with a shared ``theta`` (as an NLP does; no Python call overhead per input);
- ``casadi jac(mean,std)``: the AD Jacobian of (mean, std) w.r.t. z from Python;
- ``gpytorch predictive``: GPyTorch's latent posterior mean and variance of every output at
  one input (eval mode, caches warm, exact variance), the reference for the ratios;

and the time of one data update (``add`` one point and read ``parameter_vector``): at
capacity, full (greedy reselection of 150 of 151, then refactorisation) and incremental
(the first add after ``fit`` of 150 points, whose stored order is not a greedy one: the
sweep restarts near step 0, the incremental path's worst case), and below capacity
(rank-one extension), plus a full ``fit`` with fixed hyperparameters for comparison.

Then the model update at capacity on the plants' setups (:class:`safempc.SetupRecipe`
hyperparameters, 150 points): ``add`` one transition and read ``parameter_vector``, with the
full reselection (``reselection="full"``, the reference) and the incremental one, on two
models fed the same stream in the same process (alternating per point). Per stream it
prints the median and the 10-90 % spread of each path (wall clock; and the median process
CPU time, less sensitive to other load on the machine), the ratio of the medians, how the
incremental updates ended (new point dropped, restarted, deferred to the full path on a
near-tie) and checks that both models kept the same points. Streams: random transitions
from the recipe's box ``+-region``, and from a quarter of it (denser data, as in a closed
loop near the origin). Run with ``OPENBLAS_NUM_THREADS=1`` on a shared machine: a
multithreaded BLAS on two busy cores makes each 150 x 150 Cholesky many times slower.
"""

from __future__ import annotations

import sys
import time
from typing import Callable

import casadi as ca
import gpytorch
import numpy as np
import torch

import safempc as sm
import safempc.models.gp_factors as gp_factors
from safempc.models.gp import GPHyperparameters, GPResidualModel
from safempc.models.kernels import gpytorch_model
from safempc.models.transitions import random_transitions

REPEATS = 15
STAGES = 20


def _time(call: Callable[[], object], number: int) -> tuple[float, float, float]:
    """Median, min and max over REPEATS of the mean time per call, in microseconds."""
    call()
    samples = []
    for _ in range(REPEATS):
        start = time.perf_counter()
        for _ in range(number):
            call()
        samples.append((time.perf_counter() - start) / number * 1e6)
    return float(np.median(samples)), float(np.min(samples)), float(np.max(samples))


def _model(width: int, n_out: int, points: int = 150) -> tuple[GPResidualModel, np.ndarray]:
    rng = np.random.default_rng(0)
    Z = rng.uniform(-1.0, 1.0, (points + 1, width))
    Y = np.column_stack([np.sin((j + 1) * Z[:, j % width]) * Z[:, -1] for j in range(n_out)])
    hyp = GPHyperparameters(np.full((n_out, width), 0.7), np.ones(n_out),
                            np.full(n_out, 1e-3), np.full(n_out, 0.1))
    gp = GPResidualModel("matern52", True, max_points=points, hyperparameters=hyp)
    return gp.fit(Z[:points], Y[:points]), np.hstack([Z[points:], Y[points:]])[0]


def _gpytorch_call(gp: GPResidualModel, query: np.ndarray) -> Callable[[], object]:
    hyp = gp.hyperparameters_
    models = []
    for j in range(gp.n_outputs):
        y = (gp.Y_[:, j] - hyp.target_mean[j]) / hyp.target_scale[j]
        model, _ = gpytorch_model(gp.Z_, y, gp.kernel, gp.linear, gp.noise_lower_bound,
                                  hyp.output(j))
        model.eval()
        models.append(model)
    x = torch.as_tensor(query[None, :], dtype=torch.float64)

    def call() -> object:
        with torch.no_grad(), gpytorch.settings.fast_pred_var(False):
            return [(f.mean, f.variance) for f in (model(x) for model in models)]
    return call


def _report(name: str, stats: tuple[float, float, float], reference: float) -> None:
    median, low, high = stats
    print(f"  {name:<24s} {median:10.1f} us  [{low:8.1f}, {high:8.1f}]"
          f"   x{median / reference:6.3f} of gpytorch")


def _bench(width: int, n_out: int) -> None:
    gp, extra = _model(width, n_out)
    query = np.random.default_rng(1).uniform(-1.0, 1.0, width)
    theta = ca.DM(gp.parameter_vector())
    z_dm = ca.DM(query)
    fused, mean_variance = gp.casadi_function(), gp.casadi_mean_variance()
    z = ca.MX.sym("z", width)
    mean, std, _ = fused(z, theta)
    ad_jacobian = ca.Function("std_mean_jacobian", [z], [ca.jacobian(ca.vertcat(mean, std), z)])
    stages = ca.MX.sym("stages", width, STAGES)
    shared = ca.MX.sym("theta", gp.n_parameters)
    calls = [fused(stages[:, i], shared) for i in range(STAGES)]
    horizon = ca.Function("horizon", [stages, shared],
                          [ca.horzcat(*(ca.vertcat(c[0], c[1], ca.vec(c[2])) for c in calls))])
    many = ca.DM(np.random.default_rng(2).uniform(-1.0, 1.0, (width, STAGES)))
    print(f"width {width}, {n_out} outputs, {gp.Z_.shape[0]} points, "
          f"n_parameters {gp.n_parameters}")
    reference = _time(_gpytorch_call(gp, query), 100)
    _report("gpytorch predictive", reference, reference[0])
    _report("casadi mean+var", _time(lambda: mean_variance(z_dm, theta), 300), reference[0])
    _report("casadi fused", _time(lambda: fused(z_dm, theta), 300), reference[0])
    in_c = tuple(t / STAGES for t in _time(lambda: horizon(many, theta), 20))
    _report("casadi fused, in C", in_c, reference[0])
    _report("casadi jac(mean,std)", _time(lambda: ad_jacobian(z_dm), 300), reference[0])
    _updates(gp, extra, width)


def _time_once(setup: Callable[[], object], call: Callable[[], object],
               repeats: int = 30) -> tuple[float, float, float]:
    """Median, min and max of one ``call`` after an untimed ``setup``, in microseconds."""
    samples = []
    for _ in range(repeats):
        setup()
        start = time.perf_counter()
        call()
        samples.append((time.perf_counter() - start) * 1e6)
    return float(np.median(samples)), float(np.min(samples)), float(np.max(samples))


def _updates(gp: GPResidualModel, extra: np.ndarray, width: int) -> None:
    z_new, y_new = extra[:width], extra[width:]
    base_Z, base_Y = gp.Z_.copy(), gp.Y_.copy()

    def add() -> None:
        gp.add(z_new, y_new)
        gp.parameter_vector()

    cases = (("update at 150 (full)", "full", lambda: gp.fit(base_Z, base_Y)),
             ("update at 150 (incr.)", "incremental", lambda: gp.fit(base_Z, base_Y)),
             ("update 149->150 (rank-1)", "full", lambda: gp.fit(base_Z[:-1], base_Y[:-1])),
             ("update 49->50 (rank-1)", "full", lambda: gp.fit(base_Z[:49], base_Y[:49])))
    for name, mode, setup in cases:
        gp.reselection = mode
        median, low, high = _time_once(setup, add)
        print(f"  {name:<24s} {median / 1e3:10.3f} ms  [{low / 1e3:8.3f}, {high / 1e3:8.3f}]")
    fit = _time_once(lambda: None, lambda: gp.fit(base_Z, base_Y), 10)
    print(f"  {'full fit, fixed hyp':<24s} {fit[0] / 1e3:10.3f} ms  "
          f"[{fit[1] / 1e3:8.3f}, {fit[2] / 1e3:8.3f}]")


CAPACITY = 150
STREAM = 300


def _capacity_updates(plant_name: str) -> None:
    """Full against incremental reselection at capacity on a plant's recipe setup."""
    plant = {"pendulum": sm.InvertedPendulum, "cartpole": sm.CartPole}[plant_name]()
    recipe = sm.SetupRecipe.for_plant(plant)
    hyper = recipe.fit_hyperparameters(plant, np.random.default_rng(1234))
    region = np.array(recipe.region)
    print(f"{plant_name}: add at capacity {CAPACITY}, {hyper.n_outputs} outputs, "
          f"{len(region)} inputs")
    for label, shrink in (("region", 1.0), ("quarter region", 0.25)):
        rng = np.random.default_rng(0)
        Z, Y = random_transitions(plant, shrink * region, CAPACITY + STREAM, rng)
        models = {mode: recipe.initial_gp(hyper, Z[:CAPACITY], Y[:CAPACITY], CAPACITY)
                  for mode in ("full", "incremental")}
        for mode, gp in models.items():
            gp.reselection = mode
        outcomes: list[object] = []
        original = gp_factors.incremental_reselect

        def spy(*args: object, **kwargs: object) -> object:
            outcomes.append(original(*args, **kwargs))
            return outcomes[-1]
        gp_factors.incremental_reselect = spy  # type: ignore[assignment]
        times: dict[str, list[float]] = {mode: [] for mode in models}
        cpu: dict[str, list[float]] = {mode: [] for mode in models}
        try:
            for i in range(CAPACITY, CAPACITY + STREAM):
                for mode, gp in models.items():
                    start, start_cpu = time.perf_counter(), time.process_time()
                    gp.add(Z[i], Y[i])
                    gp.parameter_vector()
                    times[mode].append((time.perf_counter() - start) * 1e3)
                    cpu[mode].append((time.process_time() - start_cpu) * 1e3)
                if not np.array_equal(models["full"].Z_, models["incremental"].Z_):
                    raise AssertionError(f"kept sets differ after point {i}")
        finally:
            gp_factors.incremental_reselect = original  # type: ignore[assignment]
        stats = {mode: (float(np.median(t)), *np.percentile(t, [10, 90]))
                 for mode, t in times.items()}
        for mode, (median, low, high) in stats.items():
            print(f"  {label:<15s} {mode:<12s} {median:8.3f} ms  [p10 {low:7.3f}, "
                  f"p90 {high:7.3f}]  cpu median {np.median(cpu[mode]):7.3f} ms")
        dropped = sum(1 for o in outcomes if o is not None and o.unchanged)
        deferred = sum(1 for o in outcomes if o is None)
        print(f"  {label:<15s} ratio full / incremental (medians) "
              f"{stats['full'][0] / stats['incremental'][0]:5.2f}; {STREAM} adds: "
              f"{dropped} new point dropped, {STREAM - dropped - deferred} restarted, "
              f"{deferred} deferred to the full path; kept sets identical")


def main() -> None:
    # One thread: a one-input query does not profit from more, and idle torch worker
    # threads spinning after each call slow NumPy's BLAS down badly on 2 cores.
    torch.set_num_threads(1)
    print(f"torch threads {torch.get_num_threads()}, casadi {ca.__version__}, "
          f"gpytorch {gpytorch.__version__}")
    if "--capacity-only" not in sys.argv[1:]:
        for width, n_out in ((3, 2), (5, 4)):
            _bench(width, n_out)
    for plant_name in ("pendulum", "cartpole"):
        _capacity_updates(plant_name)


if __name__ == "__main__":
    main()
