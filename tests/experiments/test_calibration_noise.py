"""The experiments' tubes carry the plant's noise bound, and every result records the
coverage of the GP's intervals on the transitions it saw (and stays resumable)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

import safempc as sm
from experiments import cartpole_episodes, dynamic_exploration, static_exploration
from experiments.config import LEGACY_DEFAULTS, to_toml
from experiments.learning import coverage_summary, initial_gp, true_residuals
from experiments.registry import load_config
from experiments.results import RunDir, load_npz
from safempc.models.noise import gaussian_noise_bound


def _lipschitz(n_x: int) -> sm.LipschitzConstants:
    return sm.LipschitzConstants(np.ones(n_x), np.ones(n_x))


def _safempc_configs(**settings) -> list[tuple[str, object, int, sm.SafeMPCConfig]]:
    """(name, plant, noise steps, SafeMPC config) of every experiment, default settings
    plus ``settings``."""
    cart, dyn, sta = cartpole_episodes.Config(**settings), \
        dynamic_exploration.Config(**settings), static_exploration.Config(**settings)
    cp, pend = sm.CartPole(), sm.InvertedPendulum()
    unit = cartpole_episodes.units(cart)[0]
    assert unit["controller"] == "safempc"
    return [("cartpole", cp, cart.episode_length,
             cartpole_episodes.mpc_config(cart, unit, cp, _lipschitz(4))),
            *[(f"dynamic {s}", pend, dyn.iterations,
               dynamic_exploration.mpc_config(dyn, pend, s, 2, _lipschitz(2)))
              for s in dynamic_exploration.SETTINGS],
            ("static", pend, sta.iterations,
             static_exploration.mpc_config(sta, pend, 2, _lipschitz(2)))]


@pytest.mark.parametrize("tube", ["ellipsoid", "zonotope"])
@pytest.mark.parametrize("index", range(4))
def test_experiment_tubes_bound_the_plants_noise(index, tube) -> None:
    """Each SafeMPC config carries the stated 99 % bound over the unit's steps in its
    tube's form (the ellipsoid's ``noise_shape``, the zonotope's narrower ``noise_box``),
    and it covers the plant's own noise draws at that probability (seeded MC over 30,000
    draws grouped into units, the share of units whose every draw is inside within 4
    standard errors of 0.99 or above; a bound that held per step only would cover
    0.99^steps <= 0.61)."""
    name, plant, steps, config = _safempc_configs(noise_probability=0.99, tube=tube)[index]
    expected = gaussian_noise_bound(plant.noise_std, 0.99, steps)
    units = 30000 // steps
    rng = np.random.default_rng([index, 5])
    x = np.zeros((units * steps, plant.n_x))
    u = np.zeros((units * steps, plant.n_u))
    draws = (plant.step(x, u, rng) - plant.step(x, u)).reshape(units, steps, plant.n_x)
    if tube == "ellipsoid":
        assert config.noise_box is None, name
        np.testing.assert_allclose(config.noise_shape, expected.shape, rtol=1e-12)
        scaled = draws / np.sqrt(np.diag(config.noise_shape))
        inside = np.sum(scaled ** 2, axis=-1) <= 1.0
    else:
        assert config.noise_shape is None, name
        np.testing.assert_allclose(config.noise_box, expected.box, rtol=1e-12)
        assert np.all(config.noise_box < np.sqrt(np.diag(expected.shape))), name
        inside = np.all(np.abs(draws) <= config.noise_box, axis=-1)
    assert inside.all(axis=1).mean() >= 0.99 - 4 * np.sqrt(0.99 * 0.01 / units), name


def test_noise_probability_zero_leaves_the_noise_out() -> None:
    """0 is the default for now (``CommonConfig.noise_probability`` says why): no
    experiment's tube carries a noise box unless asked."""
    config = cartpole_episodes.Config(noise_probability=0.0)
    unit = cartpole_episodes.units(config)[0]
    assert cartpole_episodes.mpc_config(config, unit, sm.CartPole(),
                                        _lipschitz(4)).noise_shape is None
    assert all(c.noise_shape is None and c.noise_box is None
               for tube in ("ellipsoid", "zonotope") for *_, c in _safempc_configs(tube=tube))


def test_an_old_run_resumes_with_its_old_settings(tmp_path: Path) -> None:
    """A run whose config.toml predates the calibration and noise fields reads back with
    the values that reproduce it (no floor, no noise), a new one with its own."""
    run = RunDir(tmp_path)
    run.write_json("meta.json", {"experiment": "static"})
    text = to_toml(static_exploration.Config())
    old = "\n".join(line for line in text.splitlines()
                    if not line.startswith(tuple(LEGACY_DEFAULTS)))
    run.file("config.toml").write_text(old + "\n")
    _, config = load_config(run)
    assert config.lengthscale_floor == 0.0 and config.noise_probability == 0.0
    run.file("config.toml").write_text(text)
    assert load_config(run)[1] == static_exploration.Config()


def test_a_checkpoint_without_a_new_metric_resumes(tmp_path: Path) -> None:
    run = RunDir(tmp_path)
    rng = np.random.default_rng(0)
    run.save_checkpoint("u", {"cost": np.arange(3.0)}, 2, rng)
    start, _, m = run.resume_unit("u", {"cost": np.zeros(3),
                                        "coverage_ratio": np.full((3, 2), np.nan)}, [0])
    assert start == 2 and m["cost"].tolist() == [0.0, 1.0, 2.0]
    assert np.isnan(m["coverage_ratio"]).all()


def test_coverage_summary_known_answer() -> None:
    ratios = np.array([[0.5, 3.0], [2.0, 1.0], [np.nan, np.nan], [2.5, 0.1]])
    row = coverage_summary(ratios, 2.0)
    assert row["coverage_share"] == [2 / 3, 2 / 3]
    assert row["coverage_worst_ratio"] == [2.5, 3.0]
    assert row["coverage_points"] == 3 and row["coverage_held"] is False
    assert coverage_summary(None, 2.0)["coverage_share"] is None


def test_cartpole_records_the_coverage_of_each_episode(quick_run) -> None:
    """Episode 1's ratios, recomputed here from the initial GP and the noise-free plant,
    and the summary's shares from them."""
    run = quick_run("cartpole")
    _, config = load_config(RunDir(run))
    summary = json.loads((run / "summary.json").read_text())
    m = load_npz(run / "metrics.npz")
    setup = load_npz(run / "setup" / "seed0.npz")
    plant = sm.CartPole()
    for row, unit in zip(summary["rows"], cartpole_episodes.units(config)):
        ratios = m[f"{unit['key']}/coverage_ratio"]
        assert ratios.shape == (config.episodes, config.episode_length, 4)
        states, inputs = m[f"{unit['key']}/states"][0], m[f"{unit['key']}/inputs"][0]
        gp = initial_gp(setup, config, input_map=cartpole_episodes.INPUT_MAP)
        G = plant.step(states[:-1], inputs) - plant.prior()(states[:-1], inputs)
        np.testing.assert_allclose(true_residuals(plant, states[:-1], inputs), G)
        mean, variance = gp.predict(np.hstack([states[:-1], inputs]))
        hand = np.abs(G - mean) / np.sqrt(variance)
        np.testing.assert_allclose(ratios[0], hand, rtol=1e-6)
        flat = ratios.reshape(-1, 4)
        np.testing.assert_allclose(row["coverage_share"],
                                   np.mean(flat <= config.beta, axis=0))
        assert row["coverage_points"] == config.episodes * config.episode_length
    assert summary["noise_box"] is None  # noise_probability = 0 by default
    assert summary["safe_set_noise"] is None  # nothing to verify without a noise box


@pytest.mark.parametrize("name", ["static", "dynamic"])
def test_pendulum_experiments_record_the_coverage(name, quick_run) -> None:
    run = quick_run(name)
    summary = json.loads((run / "summary.json").read_text())
    m = load_npz(run / "metrics.npz")
    ratios = m["coverage_ratio"]
    for row in summary["rows"]:
        assert len(row["coverage_share"]) == 2
        assert all(0.0 <= s <= 1.0 for s in row["coverage_share"])
    if name == "static":
        assert np.array_equal(~np.isnan(ratios).any(axis=-1), m["sampled"])
        assert [r["coverage_points"] for r in summary["rows"]] == \
            [int(s) for s in m["sampled"].reshape(-1, m["sampled"].shape[-1]).sum(axis=1)]
    else:
        assert np.all(np.isfinite(ratios))
        assert all(r["coverage_points"] == m["inputs"].shape[-2] for r in summary["rows"])
    assert summary["noise_box"] is None  # noise_probability = 0 by default


@pytest.mark.parametrize("tube", ["ellipsoid", "zonotope"])
def test_noise_summary_verifies_the_safe_set_under_the_stated_box(tube) -> None:
    """With a noise bound (here the pendulum's 99 % bound over 20 steps), the summary holds
    the box of the check and the safe set's check under it: the bound's own box for the
    zonotope, its ellipsoid's bounding box for the ellipsoid."""
    from experiments.learning import noise_summary
    plant = sm.InvertedPendulum()
    bound = gaussian_noise_bound(plant.noise_std, 0.99, 20)
    fields = noise_summary(plant, bound, tube)
    np.testing.assert_allclose(fields["noise_box"], bound.box if tube == "zonotope"
                               else np.sqrt(np.diag(bound.shape)))
    assert fields["noise_probability"] == 0.99 and fields["noise_steps"] == 20
    check = fields["safe_set_noise"]
    assert check["n_checked"] > 0 and isinstance(check["passed"], bool)


@pytest.mark.parametrize("tube", ["ellipsoid", "zonotope"])
def test_noise_summary_checks_the_terminal_set_it_is_given(tube) -> None:
    """The cart-pole passes its run's (scaled) terminal set: the check is that of
    ``verify_safe_set`` on it with the tube's noise set, which differs from the check of
    the shipped set."""
    from experiments.learning import NOISE_CHECK_SAMPLES, noise_summary
    plant = sm.CartPole()
    bound = gaussian_noise_bound(plant.noise_std, 0.99, 3)
    terminal = cartpole_episodes.safe_set(cartpole_episodes.Config(safe_set_scale=0.5))
    check = noise_summary(plant, bound, tube, terminal)["safe_set_noise"]
    noise = {"noise_box": bound.box} if tube == "zonotope" else {"noise_shape": bound.shape}
    report = sm.verify_safe_set(plant, sm.LQRBackup.for_plant(plant), terminal,
                                sm.Polytope(*plant.state_constraints, bounded=False),
                                n_samples=NOISE_CHECK_SAMPLES, horizon=3,
                                rng=np.random.default_rng(0), **noise)
    assert check["min_constraint_margin"] == report.min_constraint_margin
    assert check["ended_outside"] == report.n_not_converged
    shipped = noise_summary(plant, bound, tube)["safe_set_noise"]
    assert shipped["min_constraint_margin"] < check["min_constraint_margin"]
