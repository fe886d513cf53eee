"""Configurations: defaults, TOML and command-line overrides, round trip."""

from __future__ import annotations

import json
import math
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import pytest

import safempc as sm

from experiments.cli import build_parser, main, resolve_config
from experiments import cartpole_episodes, dynamic_exploration, static_exploration
from experiments.config import LEGACY_DEFAULTS, ConfigError, parse_assignment, resolve, to_toml
from experiments.sweep import expand_grid, format_table


def test_defaults_are_the_full_experiments() -> None:
    static = static_exploration.Config()
    assert static.horizons == (1, 2, 3, 4, 5) and static.iterations == 200
    assert static.restarts == 25 and static.beta == 2.0 and static.max_points == 150
    assert static.n_initial == 25
    dynamic = dynamic_exploration.Config()
    assert dynamic.iterations == 200 and dynamic.shared_inputs == 1
    assert dynamic.settings == ("exploration", "performance")
    cart = cartpole_episodes.Config()
    assert cart.episodes == 8 and cart.episode_length == 50 and len(cart.seeds) == 6
    assert cart.perf_horizons == (0, 5, 10, 15) and cart.cautious_horizons == (5, 10, 15, 20)
    assert cart.target == (2.5, 0.0, 0.0, 0.0)


def test_toml_then_assignments_override(tmp_path: Path) -> None:
    path = tmp_path / "c.toml"
    path.write_text("iterations = 7\nhorizons = [2, 3]\nbeta = 3\n")
    config = resolve(static_exploration.Config, static_exploration.QUICK, path,
                     [parse_assignment("beta=1.5"), ("seeds", "4,5")])
    assert config.iterations == 7 and config.horizons == (2, 3)
    assert config.beta == 1.5 and isinstance(config.beta, float)
    assert config.seeds == (4, 5)
    assert config.restarts == static_exploration.QUICK["restarts"]


def test_toml_round_trip(tmp_path: Path) -> None:
    config = resolve(cartpole_episodes.Config, None, None, [("region", "[1, 2, 3, 4, 5.5]")])
    path = tmp_path / "c.toml"
    path.write_text(to_toml(config))
    assert resolve(cartpole_episodes.Config, None, path) == config


@pytest.mark.parametrize("assignment", [("nonsense", "1"), ("iterations", "many"),
                                        ("horizons", "0,1")])
def test_bad_values_are_config_errors(assignment: tuple[str, str]) -> None:
    with pytest.raises(ConfigError):
        resolve(static_exploration.Config, None, None, [assignment])


def test_cli_flags_reach_the_resolved_config(tmp_path: Path) -> None:
    path = tmp_path / "c.toml"
    path.write_text("episodes = 3\nbeta = 1.0\n")
    args = build_parser().parse_args(
        ["cartpole", "--quick", "--config", str(path), "--seed", "7", "--horizons", "2,4",
         "--iterations", "5", "--set", "beta=2.5", "--set", "perf_horizons=0,5"])
    config = resolve_config("cartpole", args)
    assert config.seeds == (7,) and config.horizons == (2, 4) and config.episodes == 5
    assert config.beta == 2.5 and config.perf_horizons == (0, 5)
    assert config.episode_length == cartpole_episodes.QUICK["episode_length"]


def test_resolved_config_is_stored(quick_run) -> None:
    run = quick_run("static")
    stored = json.loads((run / "config.json").read_text())
    expected = resolve(static_exploration.Config, static_exploration.QUICK)
    assert resolve(static_exploration.Config, None, run / "config.toml") == expected
    assert stored["iterations"] == expected.iterations


def test_grid_expansion() -> None:
    combos = expand_grid(static_exploration.Config, [("beta", "1,2"), ("region", "1,2,3;4,5,6")])
    assert len(combos) == 4
    assert combos[0] == {"beta": 1.0, "region": (1.0, 2.0, 3.0)}


@pytest.mark.parametrize("name, module", [("static", static_exploration),
                                          ("dynamic", dynamic_exploration),
                                          ("cartpole", cartpole_episodes)])
def test_shipped_toml_examples_are_the_defaults(name, module) -> None:
    path = Path(__file__).parents[2] / "experiments" / "configs" / f"{name}.toml"
    assert resolve(module.Config, None, path) == module.Config()


def test_missing_experiments_extra_is_a_clear_error() -> None:
    # tqdm is the one package of the "experiments" extra; hide it as if not installed.
    root = Path(__file__).parents[2]
    hide = ("import sys, runpy; sys.modules['tqdm'] = None; "
            "runpy.run_module('experiments', run_name='__main__')")
    done = subprocess.run([sys.executable, "-c", hide, "--help"], cwd=root,
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 1
    assert 'pip install -e ".[experiments]"' in done.stderr
    assert "Traceback" not in done.stderr


def test_print_config_is_the_resolved_config_as_toml(tmp_path: Path, capsys) -> None:
    out = tmp_path / "out"
    assert main(["cartpole", "--quick", "--set", "beta=3", "--seeds", "2,4",
                 "--print-config", "--out", str(out)]) == 0
    path = tmp_path / "printed.toml"
    path.write_text(capsys.readouterr().out)
    expected = resolve(cartpole_episodes.Config, cartpole_episodes.QUICK, None,
                       [("beta", "3"), ("seeds", "2,4")])
    assert resolve(cartpole_episodes.Config, None, path) == expected
    assert not out.exists(), "printing the config must not start a run"
    assert main(["static", "--resume", str(tmp_path), "--print-config"]) == 2


def test_print_config_of_a_sweep_prints_every_grid_point(capsys) -> None:
    assert main(["sweep", "static", "--quick", "--grid", "beta=1,2",
                 "--grid", "solver_max_cpu_time=0.5,inf", "--print-config"]) == 0
    points = capsys.readouterr().out.split("# grid point ")[1:]
    assert len(points) == 4
    values = [(c.beta, c.solver_max_cpu_time) for c in
              (resolve(static_exploration.Config, None, _toml_file(p)) for p in points)]
    assert values == [(1.0, 0.5), (1.0, math.inf), (2.0, 0.5), (2.0, math.inf)]


def _toml_file(text: str) -> Path:
    path = Path(tempfile.mkdtemp()) / "point.toml"
    path.write_text(text.split("\n", 1)[1])   # drop the "grid point" line
    return path



@pytest.mark.parametrize("key, value", [("tube", "box"), ("constants", "exact")])
def test_tube_and_constants_are_checked(key, value) -> None:
    with pytest.raises(ConfigError, match=key):
        resolve(cartpole_episodes.Config, assignments=[(key, value)])


def test_the_cartpole_runs_the_tube_that_fits_and_the_pendulum_its_own_tube() -> None:
    """Every experiment plans with the guaranteed constants; the pendulum keeps the
    ellipsoid."""
    cartpole = resolve(cartpole_episodes.Config)
    assert (cartpole.tube, cartpole.constants, cartpole.gain_design) == (
        "zonotope", "guaranteed", True)
    for module in (dynamic_exploration, static_exploration):
        pendulum = resolve(module.Config)
        assert (pendulum.tube, pendulum.constants) == ("ellipsoid", "guaranteed")


def test_a_run_recorded_before_the_tube_keys_loads_as_it_ran(quick_run, tmp_path) -> None:
    """A cart-pole run whose config.toml lacks tube, constants and gain_design (as the
    recorded grid's) loads with the values it ran with, not the new defaults."""
    import shutil

    from experiments.registry import load_config
    from experiments.results import RunDir
    run = tmp_path / "old"
    shutil.copytree(quick_run("cartpole"), run)
    path = run / "config.toml"
    lines = [line for line in path.read_text().splitlines()
             if not line.startswith(("tube", "constants", "gain_design ="))]
    path.write_text("\n".join(lines) + "\n")
    _, config = load_config(RunDir(run))
    assert (config.tube, config.constants, config.gain_design) == ("ellipsoid", "sampled",
                                                                   False)
    _, current = load_config(RunDir(quick_run("cartpole")))
    assert (current.tube, current.constants, current.gain_design) == ("zonotope",
                                                                      "guaranteed", True)


def test_the_cartpole_terminal_weight_is_q_or_the_priors_lqr_cost_to_go() -> None:
    """"state" leaves the terminal weight at Q; "lqr" sets the prior's Riccati solution,
    checked by its defining equation; the key reaches cautious MPC too."""
    plant = sm.CartPole()
    lipschitz = sm.LipschitzConstants(np.ones(4), np.ones(4))
    for controller in ("safempc", "cautious"):
        unit = {"controller": controller, "horizon": 2, "perf_horizon": 0, "seed": 0}
        Q = np.diag(cartpole_episodes.Config().state_weight)
        plain = cartpole_episodes.mpc_config(cartpole_episodes.Config(), unit, plant, lipschitz)
        np.testing.assert_array_equal(plain.tracking.terminal_weight, Q)
        config = cartpole_episodes.Config(terminal_weight="lqr")
        P = cartpole_episodes.mpc_config(config, unit, plant, lipschitz).tracking.terminal_weight
        A, B, R = plant.prior().A, plant.prior().B, np.array([[config.input_weight]])
        gain = np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)
        np.testing.assert_allclose(A.T @ P @ A - A.T @ P @ B @ gain + Q, P, rtol=1e-9)
    with pytest.raises(ConfigError, match="terminal_weight"):
        cartpole_episodes.Config(terminal_weight="P")


def test_the_cartpole_safe_set_scale_reaches_safempc_and_the_diagnostics() -> None:
    """A scale shrinks every offset about the origin (the default 0.8, 1 the shipped
    set), and the scaled set lies inside the shipped one (so the backup's safety carries
    over); a run recorded before the key resumes with the shipped set."""
    plant = sm.CartPole()
    lipschitz = sm.LipschitzConstants(np.ones(4), np.ones(4))
    unit = {"controller": "safempc", "horizon": 2, "perf_horizon": 0, "seed": 0}
    reference = sm.Polytope(*plant.safe_set)          # rows normalised as the config's
    config = cartpole_episodes.Config(safe_set_scale=1.0)
    shipped = cartpole_episodes.mpc_config(config, unit, plant, lipschitz)
    np.testing.assert_array_equal(shipped.safe_set.h, reference.h)
    config = cartpole_episodes.Config()
    assert config.safe_set_scale == 0.8 and LEGACY_DEFAULTS["safe_set_scale"] == 1.0
    scaled = cartpole_episodes.mpc_config(config, unit, plant, lipschitz).safe_set
    np.testing.assert_array_equal(scaled.H, reference.H)
    np.testing.assert_allclose(scaled.h, 0.8 * reference.h, rtol=1e-12)
    assert np.all(scaled.excess_over(shipped.safe_set) <= 1e-9)
    np.testing.assert_allclose(cartpole_episodes.safe_set(config).h, scaled.h)
    for bad in (0.0, 1.2, -0.5):
        with pytest.raises(ConfigError, match="safe_set_scale"):
            cartpole_episodes.Config(safe_set_scale=bad)
    assert _resumed_without("safe_set_scale").safe_set_scale == 1.0
    assert _resumed_without().safe_set_scale == 0.8


def _resumed_without(prefix: str | None = None) -> cartpole_episodes.Config:
    """The config a cart-pole run directory resumes with when its ``config.toml`` (the
    defaults') lacks the keys starting with ``prefix`` (None: lacks none)."""
    from experiments.registry import load_config
    from experiments.results import RunDir

    with tempfile.TemporaryDirectory() as folder:
        run = RunDir(Path(folder))
        run.write_json("meta.json", {"experiment": "cartpole"})
        lines = to_toml(cartpole_episodes.Config()).splitlines()
        kept = [line for line in lines if prefix is None or not line.startswith(prefix)]
        run.file("config.toml").write_text("\n".join(kept) + "\n")
        return load_config(run)[1]


def test_the_cartpole_terminal_invariance_reaches_safempc() -> None:
    """The default SafeMPC config carries TerminalInvariance rows along the backup's
    closed loop (20 steps, margin 0.03); 0 steps gives none, cautious MPC never has them,
    bad values raise, and a run recorded before the keys resumes without them."""
    plant = sm.CartPole()
    lipschitz = sm.LipschitzConstants(np.ones(4), np.ones(4))
    unit = {"controller": "safempc", "horizon": 3, "perf_horizon": 0, "seed": 0}
    invariance = cartpole_episodes.mpc_config(cartpole_episodes.Config(), unit, plant,
                                              lipschitz).terminal_invariance
    assert (invariance.steps, invariance.margin) == (20, 0.03)
    np.testing.assert_array_equal(invariance.closed_loop,
                                  sm.LQRBackup.for_plant(plant).closed_loop)
    off = cartpole_episodes.Config(terminal_invariance_steps=0)
    assert cartpole_episodes.mpc_config(off, unit, plant, lipschitz).terminal_invariance \
        is None
    cautious = cartpole_episodes.mpc_config(cartpole_episodes.Config(),
                                            {**unit, "controller": "cautious"}, plant, None)
    assert not hasattr(cautious, "terminal_invariance")
    for bad in ({"terminal_invariance_steps": -1}, {"terminal_invariance_steps": True},
                {"terminal_invariance_steps": 2.5}, {"terminal_invariance_margin": -0.1},
                {"terminal_invariance_margin": float("nan")},
                {"terminal_invariance_margin": float("inf")},
                {"terminal_invariance_margin": True}):
        with pytest.raises(ConfigError, match="terminal_invariance"):
            cartpole_episodes.Config(**bad)
    legacy = _resumed_without("terminal_invariance")
    assert (legacy.terminal_invariance_steps, legacy.terminal_invariance_margin) == (0, 0.0)
    assert _resumed_without().terminal_invariance_steps == 20


def test_format_table_rounds_floats_also_in_per_output_lists() -> None:
    """Per-output metrics (lists) print like scalars, to 4 significant digits, so a
    status table stays readable; ints, strings and bools print as they are."""
    table = format_table([{"controller": "safempc", "horizon": 3, "share": 0.9245833333,
                           "coverage": [0.94, 0.952916666666, 1.0], "held": False}])
    header, row = table.splitlines()
    assert header.split() == ["controller", "horizon", "share", "coverage", "held"]
    assert row.split(None, 3)[:3] == ["safempc", "3", "0.9246"]
    assert row.rstrip().endswith("[0.94, 0.9529, 1]  False")
