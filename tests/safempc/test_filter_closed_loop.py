"""A random policy through the safety filter on the noisy pendulum and cart-pole.

Each run: the registered environment (process noise on), a uniform random policy (the
action space's sampler, seeded), the GP learned online by the wrapper from every
transition (capacity 60 points: beyond it the kept points are reselected). The same
policy with the same seeds runs unfiltered on the bare environment; a violation is an
episode that ends by leaving the state constraints (the environment is then reset and
the run goes on). The test prints both counts, the filter's sources and its per-step
time, and asserts no violation with the filter and at least one without it, per plant.

Settings (stated, not tuned per seed):

- pendulum: T = 2, state constraints ``|theta| <= 0.5``, ``|theta'| <= 2``; the tube
  adds the ellipsoid of the 3-sigma box of the process noise (``noise_shape``);
- cart-pole: T = 1 (longer tubes do not fit its safe set from these data: see the
  README's cart-pole notes), the ellipsoid of the 2-sigma noise box; with 3 sigma no
  T = 1 tube fits and the filter only ever applies the backup.

Marked ``slow``: the short form (CI) runs one seed per plant (60 / 30 steps), and checks
on the pendulum that an exploration plan's first input passes the filter unchanged;
``--run-slow`` runs 5 seeds x 500 steps per plant. Run with ``-s`` to see the counts.
"""

from __future__ import annotations

import dataclasses
import time
import warnings

import gymnasium as gym
import numpy as np
import pytest

import safempc as sm
from safempc.envs import SafetyFilterWrapper
from safempc.exceptions import BackupWarning
from safempc.safety_filter import FilterSource, SafetyFilter
from _setups import Setup, cartpole_setup, pendulum_setup

pytestmark = pytest.mark.slow

#: Per plant: environment id, horizon, noise box in standard deviations, setup,
#: (seeds, steps) of the long and the short form.
PLANTS = {
    "pendulum": ("safempc/Pendulum-v0", 2, 3.0, pendulum_setup, ((5, 500), (1, 60))),
    "cartpole": ("safempc/CartPole-v0", 1, 2.0, cartpole_setup, ((5, 500), (1, 30))),
}
MAX_POINTS = 60


def _noise_shape(plant: sm.Plant, sigmas: float) -> np.ndarray:
    """The ellipsoid E(0, n diag(b^2)) around the box b = sigmas * noise_std."""
    return plant.n_x * np.diag((sigmas * plant.noise_std) ** 2)


def _setup(name: str, seed: int, env: gym.Env) -> Setup:
    _, horizon, sigmas, make, _ = PLANTS[name]
    inner = env.unwrapped
    return make(horizon, seed, MAX_POINTS, objective="filter",
                state_constraints=inner.state_constraints, safe_set=inner.safe_set,
                noise_shape=_noise_shape(inner.plant, sigmas))


def _run(env: gym.Env, seed: int, n_steps: int) -> tuple[int, dict[str, int], list[float]]:
    """Violations, filter sources and per-step times of the random policy on ``env``."""
    env.reset(seed=seed)
    env.action_space.seed(seed)
    violations, sources, times = 0, {}, []
    for _ in range(n_steps):
        begin = time.perf_counter()
        _, _, terminated, truncated, info = env.step(env.action_space.sample())
        times.append(time.perf_counter() - begin)
        record = info.get("safety_filter")
        if record is not None:
            sources[str(record.source)] = sources.get(str(record.source), 0) + 1
        violations += int(terminated)
        if terminated or truncated:
            env.reset()
    return violations, sources, times


@pytest.mark.parametrize("name", sorted(PLANTS))
def test_random_policy_through_the_filter_never_violates(name: str, long_run: bool) -> None:
    env_id, horizon, sigmas, _, forms = PLANTS[name]
    n_seeds, n_steps = forms[0] if long_run else forms[1]
    filtered, unfiltered, all_sources, step_times = 0, 0, {}, []
    for seed in range(n_seeds):
        env = gym.make(env_id)
        setup = _setup(name, seed, env)
        wrapped = SafetyFilterWrapper(env, SafetyFilter(setup.controller), learn=True)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", BackupWarning)
            count, sources, times = _run(wrapped, seed, n_steps)
        assert setup.controller.n_builds == 1
        # every transition was learned (25 initial points), up to the capacity
        assert setup.gp.Z_.shape[0] == min(MAX_POINTS, 25 + n_steps)
        filtered += count
        for key, value in sources.items():
            all_sources[key] = all_sources.get(key, 0) + value
        step_times.extend(times)
        unfiltered += _run(gym.make(env_id), seed, n_steps)[0]
    times = np.array(step_times) * 1e3
    print(f"\n{name} T={horizon} (noise box {sigmas:g} sigma), {n_seeds} seeds x {n_steps} "
          f"steps: violations filtered {filtered}, unfiltered {unfiltered}; filter "
          f"{all_sources}; step time median {np.median(times):.1f} ms, p90 "
          f"{np.percentile(times, 90):.1f} ms")
    assert filtered == 0
    assert unfiltered > 0
    assert all_sources.get(str(FilterSource.PROJECTED), 0) > 0   # the filter did act


def test_an_exploration_plans_first_input_passes_the_pendulum_filter() -> None:
    """On the GP pendulum: the first input of a plan found with another objective has a
    safe tube, so the filter returns it within 1e-5 ("passed"). Exploration plans lie on
    the boundary of the safe inputs, where the interior-point answer lies inside by about
    sqrt(tol / 2): 6e-4 to 9e-4 with the default tol = 1e-6, so the filter here solves
    with tol = 1e-10 (5e-6 to 7e-6)."""
    env = gym.make("safempc/Pendulum-v0")
    setup = _setup("pendulum", 0, env)
    planner_config = dataclasses.replace(setup.config, objective="exploration")
    planner = sm.SafeMPC(planner_config, setup.plant.prior(), setup.gp, setup.backup)
    filter_config = dataclasses.replace(setup.config, solver=sm.IpoptOptions(tol=1e-10))
    safe = SafetyFilter(sm.SafeMPC(filter_config, setup.plant.prior(), setup.gp,
                                   setup.backup))
    rng = np.random.default_rng(5)
    checked = 0
    for x in env.unwrapped.safe_set.scaled(0.5).sample(6, rng):
        planner.reset()
        k0 = planner.step(x)
        if planner.info.source is not sm.InputSource.PLAN:
            continue
        safe.reset()
        u, info = safe.filter(x, k0)
        assert info.source is FilterSource.PASSED and np.max(np.abs(u - k0)) <= 1e-5, info
        checked += 1
    assert checked >= 3
