"""The incremental reselection at capacity against the full reference path.

The reference is ``GPResidualModel(reselection="full")``: the greedy sweep over all
``max_points + 1`` candidates and a factorisation from scratch. The incremental path must
keep the same points in the same order after every add, with the same factors and
predictions to rounding, over random sequences that include exact ties (repeated points).
"""

from __future__ import annotations

import numpy as np
import pytest

import safempc.models.gp_factors as gp_factors
from safempc.models.exceptions import DimensionError, ParameterError
from safempc.models.gp import GPHyperparameters, GPResidualModel
from safempc.models.kernels import kernel_columns, kernel_diagonal, kernel_matrix
from safempc.models.reselection import TIE_TOLERANCE, incremental_reselect
from safempc.models.selection import greedy_max_variance

# (width, outputs): the pendulum's z = (theta, omega, u) and the cart-pole's 5 inputs.
PLANTS = {"pendulum": (3, 2), "cartpole": (5, 4)}
RTOL = 1e-10


def _hyperparameters(width: int, n_out: int, seed: int) -> GPHyperparameters:
    rng = np.random.default_rng(seed)
    return GPHyperparameters(rng.uniform(0.4, 1.5, (n_out, width)), rng.uniform(0.3, 1.5, n_out),
                             rng.uniform(1e-4, 1e-2, n_out), rng.uniform(0.0, 1.0, n_out),
                             np.zeros(n_out), np.ones(n_out))


def _pair(width: int, n_out: int, capacity: int, seed: int
          ) -> tuple[GPResidualModel, GPResidualModel, np.random.Generator]:
    rng = np.random.default_rng(seed)
    hyp = _hyperparameters(width, n_out, seed)
    Z = rng.uniform(-1.0, 1.0, (capacity, width))
    Y = rng.normal(size=(capacity, n_out))
    models = [GPResidualModel("matern52", True, max_points=capacity, hyperparameters=hyp,
                              reselection=mode).fit(Z, Y) for mode in ("full", "incremental")]
    return models[0], models[1], rng


def _relative(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.max(np.abs(a - b)) / max(np.max(np.abs(b)), 1e-300))


def _assert_same(full: GPResidualModel, fast: GPResidualModel, query: np.ndarray) -> None:
    np.testing.assert_array_equal(fast.Z_, full.Z_)
    np.testing.assert_array_equal(fast.Y_, full.Y_)
    for j in range(full.n_outputs):
        assert _relative(fast._chol[j], full._chol[j]) < RTOL
        assert _relative(fast._linv[j], full._linv[j]) < RTOL
        assert _relative(fast._alpha[j], full._alpha[j]) < RTOL
        assert _relative(fast._kernels[j], full._kernels[j]) < RTOL
    assert _relative(fast.parameter_vector(), full.parameter_vector()) < RTOL
    for a, b in zip(fast.predict(query), full.predict(query)):
        assert _relative(a, b) < RTOL


def _spy(monkeypatch: pytest.MonkeyPatch) -> list[object]:
    """Record every result of the incremental step (None: deferred to the full path)."""
    results: list[object] = []
    original = gp_factors.incremental_reselect

    def spy(*args: object, **kwargs: object) -> object:
        results.append(original(*args, **kwargs))
        return results[-1]
    monkeypatch.setattr(gp_factors, "incremental_reselect", spy)
    return results


@pytest.mark.parametrize("plant", sorted(PLANTS))
@pytest.mark.parametrize("seed", [0, 1])
def test_incremental_equals_full_after_every_add(plant: str, seed: int,
                                                 monkeypatch: pytest.MonkeyPatch) -> None:
    width, n_out = PLANTS[plant]
    full, fast, rng = _pair(width, n_out, 25, seed)
    results = _spy(monkeypatch)
    query = rng.uniform(-1.2, 1.2, (10, width))
    for step in range(70):
        kind = step % 7
        if kind == 3:       # a kept point again: an exact tie with it
            z = full.Z_[rng.integers(full.Z_.shape[0])].copy()
        elif kind == 5:     # far out: enters at the first steps
            z = rng.uniform(-3.0, 3.0, width)
        else:
            z = rng.uniform(-1.0, 1.0, width)
        y = rng.normal(size=n_out)
        full.add(z, y)
        fast.add(z, y)
        _assert_same(full, fast, query)
    reused = [r.reused for r in results if r is not None]
    # every branch ran: unchanged, a late and an early restart, and the full path on ties
    assert 25 in reused and any(0 < k < 12 for k in reused) and any(k >= 12 and k < 25
                                                                      for k in reused)
    assert any(r is None for r in results)


def test_repeated_new_point_and_equal_scores(monkeypatch: pytest.MonkeyPatch) -> None:
    full, fast, rng = _pair(3, 2, 12, 3)
    results = _spy(monkeypatch)
    z, y = rng.uniform(-1.0, 1.0, 3), rng.normal(size=2)
    for _ in range(4):                         # the same new point four times
        full.add(z, y)
        fast.add(z, y)
        _assert_same(full, fast, rng.uniform(-1.0, 1.0, (5, 3)))
    # a point mirrored through the origin ties with its mirror image under an
    # isotropic stationary kernel with no linear part: scores equal from step 0
    hyp = GPHyperparameters(np.ones((1, 3)), [1.0], [1e-2])
    Z = np.vstack([np.eye(3), -np.eye(3)])
    pair = [GPResidualModel("rbf", False, max_points=5, hyperparameters=hyp,
                            reselection=mode).fit(Z[:5], np.arange(5.0)) for mode in
            ("full", "incremental")]
    for model in pair:
        model.add(Z[5], [5.0])
    _assert_same(pair[0], pair[1], Z)
    assert results[-1] is None                  # the tie went to the full path


@pytest.mark.parametrize("plant", sorted(PLANTS))
def test_function_matches_greedy_for_any_stored_order(plant: str) -> None:
    # a stored order that is not greedy (a random permutation) is reselected exactly too
    width, n_out = PLANTS[plant]
    rng = np.random.default_rng(7)
    hyp = _hyperparameters(width, n_out, 7)
    for trial in range(5):
        S = rng.uniform(-1.0, 1.0, (20, width))
        if trial % 2:
            S = S[greedy_max_variance(S, hyp, "matern52", 20)]
        x = rng.uniform(-1.5, 1.5, width)
        K = np.stack([kernel_matrix("matern52", S, S, *hyp.output(j)[:3]) for j in range(n_out)])
        L = np.linalg.cholesky(K + hyp.noise_variance[:, None, None] * np.eye(20))
        prior = np.array([kernel_diagonal("matern52", x[None], *hyp.output(j)[1:3])[0]
                          for j in range(n_out)])
        result = incremental_reselect(L, K, kernel_columns("matern52", S, x, hyp), prior,
                                      hyp.noise_variance)
        assert result is not None
        expected = greedy_max_variance(np.vstack([S, x]), hyp, "matern52", 20)
        np.testing.assert_array_equal(result.order, expected)
        chosen = np.vstack([S, x])[expected]
        for j in range(n_out):
            K_sel = kernel_matrix("matern52", chosen, chosen, *hyp.output(j)[:3])
            np.testing.assert_allclose(result.kernels[j], K_sel, rtol=0, atol=1e-13)
            reference = np.linalg.cholesky(K_sel + hyp.noise_variance[j] * np.eye(20))
            assert _relative(result.cholesky[j], reference) < RTOL


def test_scores_of_the_two_paths_agree_far_below_the_tolerance() -> None:
    # the tolerance is a margin over the rounding of the scores: compare the reference
    # sweep's score of each chosen point with the one read off the factor (as here)
    width, n_out = PLANTS["cartpole"]
    hyp = _hyperparameters(width, n_out, 11)
    X = np.random.default_rng(11).uniform(-1.0, 1.0, (41, width))
    order = greedy_max_variance(X, hyp, "matern52", 40)
    chosen = X[order]
    variance = np.array([kernel_diagonal("matern52", X, *hyp.output(j)[1:3])
                         for j in range(n_out)])
    K = np.stack([kernel_matrix("matern52", X, X, *hyp.output(j)[:3]) for j in range(n_out)])
    factors = np.zeros((n_out, 41, 40))
    swept = []
    for t, p in enumerate(order):                # the reference's recursion, step by step
        swept.append(variance[:, p].sum())
        column = K[:, :, p] - np.matmul(factors[:, :, :t], factors[:, p, :t, None])[:, :, 0]
        factors[:, :, t] = column / np.sqrt(column[:, p] + hyp.noise_variance)[:, None]
        variance -= factors[:, :, t] ** 2
    L = np.stack([np.linalg.cholesky(kernel_matrix("matern52", chosen, chosen,
                                                   *hyp.output(j)[:3])
                                     + hyp.noise_variance[j] * np.eye(40))
                  for j in range(n_out)])
    prior = sum(kernel_diagonal("matern52", chosen, *hyp.output(j)[1:3]) for j in range(n_out))
    read = prior - np.array([np.sum(L[:, t, :t] ** 2) for t in range(40)])
    assert np.max(np.abs(read - np.array(swept))) / prior.max() < TIE_TOLERANCE / 1e3


@pytest.mark.slow
def test_no_drift_over_1000_updates(long_run: bool) -> None:
    # 1000 incremental updates at capacity 30 (250 in the short form); after each 50 the
    # factors equal a fresh factorisation of the kept set to 1e-11 relative (the bound
    # stated in models/reselection.py: no refactorisation needed), and the kept set
    # equals the full path's.
    full, fast, rng = _pair(3, 2, 30, 5)
    worst = 0.0
    for step in range(1, (1000 if long_run else 250) + 1):
        z, y = rng.uniform(-1.2, 1.2, 3), rng.normal(size=2)
        full.add(z, y)
        fast.add(z, y)
        if step % 50 == 0:
            np.testing.assert_array_equal(fast.Z_, full.Z_)
            fresh = GPResidualModel("matern52", True, max_points=30,
                                    hyperparameters=fast.hyperparameters_).fit(fast.Z_, fast.Y_)
            for j in range(2):
                for name in ("_chol", "_linv", "_alpha"):
                    worst = max(worst, _relative(getattr(fast, name)[j], getattr(fresh, name)[j]))
    print(f"drift {worst:.2e}")
    assert worst < 1e-11


def test_bad_settings_and_shapes() -> None:
    Z = np.random.default_rng(0).uniform(-1.0, 1.0, (4, 3))
    with pytest.raises(ParameterError, match="reselection"):
        GPResidualModel(reselection="fast").fit(Z, Z[:, :1])
    L = np.eye(3)[None]
    with pytest.raises(DimensionError, match="cross"):
        incremental_reselect(L, L, np.zeros((1, 2)), np.ones(1), np.ones(1))
