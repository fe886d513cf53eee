"""Setups shared between the runs of a sweep: reused exactly when the fields read agree.

Also: a setup is the one of :class:`safempc.SetupRecipe`, and reads exactly its fields.
"""

from __future__ import annotations

import dataclasses
import types
from pathlib import Path

import numpy as np
import pytest

from experiments import static_exploration
from experiments.cli import main
from experiments.config import resolve
from experiments.results import load_npz
from experiments.setup_cache import SetupCache


@dataclasses.dataclass(frozen=True)
class _Config:
    a: int = 1
    b: float = 0.5
    switch: bool = False
    only_if_switched: int = 7
    unread: str = "x"


def _module(name: str = "fake") -> types.ModuleType:
    module = types.ModuleType(name)
    module.calls = 0

    def prepare_seed(config, seed):
        module.calls += 1
        value = config.a * 10 + config.b + seed
        if config.switch:          # a field read only on one path
            value += config.only_if_switched
        return {"value": np.array(value)}

    module.prepare_seed = prepare_seed
    return module


def test_reused_exactly_when_every_field_read_agrees() -> None:
    cache, module = SetupCache(), _module()
    first = cache.setup(module, _Config(), 0)
    assert cache.setup(module, _Config(unread="y", only_if_switched=9), 0) is first
    assert module.calls == 1
    for changed in (_Config(a=2), _Config(b=0.25), _Config(switch=True)):
        assert cache.setup(module, changed, 0)["value"] == module.prepare_seed(changed, 0)["value"]
    assert cache.setup(module, _Config(), 1)["value"] == 11.5      # another seed
    assert cache.setup(_module("other"), _Config(), 0) is not first  # another experiment
    # On the switched path only_if_switched is read, so it now matters.
    switched = cache.setup(module, _Config(switch=True), 0)
    assert cache.setup(module, _Config(switch=True, only_if_switched=0), 0) is not switched
    assert cache.n_prepared == 7


@dataclasses.dataclass(frozen=True)
class _TupleConfig:
    pair: tuple = (1.0, 0.0)


def test_values_equal_by_eq_but_not_bit_for_bit_are_not_reused() -> None:
    cache, module = SetupCache(), _module()
    cache.setup(module, _Config(b=1.0), 0)
    cache.setup(module, _Config(b=1), 0)      # 1 == 1.0, but not the same field value
    cache.setup(module, _Config(b=0.0), 0)
    cache.setup(module, _Config(b=-0.0), 0)   # -0.0 == 0.0, but another sign bit
    assert cache.n_prepared == 4

    def reads_pair(config, seed):
        return {"pair": np.array(config.pair)}
    tuples = types.SimpleNamespace(__name__="tuples", prepare_seed=reads_pair)
    for pair in ((1.0, 0.0), (1, 0), (1.0, -0.0), (1.0, 0.0)):
        cache.setup(tuples, _TupleConfig(pair=pair), 0)
    assert cache.n_prepared == 7                # the last one is reused


def test_the_recorded_view_is_read_only() -> None:
    def prepare_seed(config, seed):
        config.a = 3
    with pytest.raises(AttributeError, match="read-only"):
        SetupCache().setup(types.SimpleNamespace(__name__="m", prepare_seed=prepare_seed),
                           _Config(), 0)


def test_a_sweep_prepares_each_seed_once_when_the_grid_does_not_touch_it(
        tmp_path: Path, monkeypatch) -> None:
    # What prepare_seed gives called directly with the real configuration (no recorder).
    fresh = static_exploration.prepare_seed(
        resolve(static_exploration.Config, static_exploration.QUICK), 0)
    calls = []
    original = static_exploration.prepare_seed
    monkeypatch.setattr(static_exploration, "prepare_seed",
                        lambda config, seed: calls.append(seed) or original(config, seed))
    for grid, prepared in (("beta=1.5,2", 1), ("n_initial=20,25", 2)):
        out = tmp_path / grid.split("=")[0]
        assert main(["sweep", "static", "--quick", "--iterations", "1", "--grid", grid,
                     "--workers", "1", "--out", str(out), "--quiet"]) == 0
        (sweep,) = out.iterdir()
        children = sorted(p for p in sweep.iterdir() if p.is_dir())
        setups = [load_npz(child / "setup" / "seed0.npz") for child in children]
        assert len(setups) == 2 and len(calls) == prepared
        calls.clear()
        if prepared == 1:
            # The shared setup is the one a direct call prepares, bit for bit.
            for setup in setups:
                assert setup.keys() == fresh.keys()
                for name in fresh:
                    np.testing.assert_array_equal(setup[name], fresh[name], err_msg=name)


def _cheap(module: types.ModuleType) -> object:
    """The experiment's quick configuration, made cheaper still (a setup in ~1 s)."""
    return dataclasses.replace(resolve(module.Config, module.QUICK), n_hyper=20,
                               hyper_iterations=3, lipschitz_samples=10)


@pytest.mark.parametrize("name", ["static_exploration", "dynamic_exploration",
                                  "cartpole_episodes"])
def test_a_setup_reads_the_recipes_fields_and_nothing_else(name: str) -> None:
    # What a setup depends on is the recipe (experiments.learning.recipe_from), the GP
    # capacity of the Lipschitz estimate, and the region and spread: exactly those
    # fields decide whether the cache reuses it.
    import importlib

    from experiments.setup_cache import _ReadRecorder

    module = importlib.import_module(f"experiments.{name}")
    recorder = _ReadRecorder(_cheap(module))
    module.prepare_seed(recorder, 0)
    assert set(recorder.read) == {
        "n_hyper", "hyper_iterations", "n_initial", "initial_excitation", "kernel",
        "lipschitz_samples", "lipschitz_safety_factor", "lipschitz_metric", "max_points",
        "region", "initial_spread", "lengthscale_floor"}


def test_the_experiments_setup_is_the_recipes() -> None:
    import safempc as sm
    from experiments import dynamic_exploration
    from experiments.learning import hyperparameters_from, lipschitz_from, recipe_from

    config = _cheap(dynamic_exploration)
    setup = dynamic_exploration.prepare_seed(config, 5)
    recipe = recipe_from(config, np.array(config.region), np.array(config.initial_spread))
    # The pendulum experiments' recipe is the plant's default one, their sizes aside.
    assert recipe == sm.SetupRecipe.for_plant(sm.InvertedPendulum(), n_hyper=20,
                                              hyper_iterations=3, lipschitz_samples=10)
    learned = recipe.prepare(sm.InvertedPendulum(), np.random.default_rng([5, 0]),
                             max_points=max(config.max_points, config.n_initial))
    hyper = hyperparameters_from(setup)
    for name in ("lengthscales", "signal_variance", "noise_variance", "linear_variance",
                 "target_mean", "target_scale"):
        np.testing.assert_array_equal(getattr(hyper, name),
                                      getattr(learned.hyperparameters, name))
    np.testing.assert_array_equal(setup["Z0"], learned.Z)
    np.testing.assert_array_equal(setup["Y0"], learned.Y)
    lipschitz = lipschitz_from(setup)
    np.testing.assert_array_equal(lipschitz.std, learned.lipschitz.std)
    np.testing.assert_array_equal(lipschitz.mean_gradient, learned.lipschitz.mean_gradient)
