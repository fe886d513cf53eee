"""Every experiment end to end in --quick mode: files, shapes, reproducibility, resume."""

from __future__ import annotations

import json
import shutil
import signal
from pathlib import Path

import numpy as np
import pytest

import safempc as sm
from experiments import cartpole_episodes, dynamic_exploration, static_exploration
from experiments.cli import EXIT_CTRL_C, EXIT_INTERRUPTED, main
from experiments.config import resolve
from experiments.results import load_npz

PLOTS = {"static": ["static_samples.png", "static_information_gain.png"],
         "dynamic": ["dynamic_information_gain.png", "dynamic_phase_plane.png"],
         "cartpole": ["cartpole_cost.png", "cartpole_failures.png"]}


def _files(run: Path, name: str) -> None:
    for file in ["config.toml", "config.json", "meta.json", "metrics.npz", "summary.json",
                 *PLOTS[name]]:
        assert (run / file).is_file(), file
    assert (run / PLOTS[name][0]).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert not list(run.rglob("*.tmp*")), "temporary files left behind"
    assert not list((run / "checkpoints").glob("*")) if (run / "checkpoints").exists() else True
    meta = json.loads((run / "meta.json").read_text())
    assert meta["status"] == "complete" and meta["version"]
    summary = json.loads((run / "summary.json").read_text())
    assert summary["rows"]


def test_static_quick(quick_run) -> None:
    run = quick_run("static")
    _files(run, "static")
    config = resolve(static_exploration.Config, static_exploration.QUICK)
    m = load_npz(run / "metrics.npz")
    n_T, n_s, n = len(config.horizons), len(config.seeds), config.iterations
    assert m["information_gain"].shape == (n_T, n_s, n + 1)
    assert np.all(np.isfinite(m["information_gain"]))
    assert m["x0"].shape == (n_T, n_s, n, 2) and m["u0"].shape == (n_T, n_s, n, 1)
    sampled = m["sampled"]
    assert np.all(np.isfinite(m["x0"][sampled])) and np.all(np.isnan(m["x0"][~sampled]))
    assert np.all(np.abs(m["x0"][sampled]) <= np.array(config.state_box) + 1e-6)
    assert np.all(np.abs(m["u0"][sampled]) <= 1.0 + 1e-6)
    # fixed hyperparameters, stored with the results
    setup = load_npz(run / "setup" / "seed0.npz")
    assert setup["hyp_lengthscales"].shape == (2, 3)
    # adding data never lowers the information gain
    assert np.all(np.diff(m["information_gain"], axis=-1) >= -1e-9)


def test_dynamic_quick(quick_run) -> None:
    run = quick_run("dynamic")
    _files(run, "dynamic")
    config = resolve(dynamic_exploration.Config, dynamic_exploration.QUICK)
    m = load_npz(run / "metrics.npz")
    grid = (len(config.settings), len(config.horizons), len(config.seeds))
    n = config.iterations
    assert m["information_gain"].shape == grid + (n + 1,)
    assert m["states"].shape == grid + (n + 1, 2)
    assert np.all(np.isfinite(m["information_gain"])) and np.all(np.isfinite(m["states"]))
    assert np.all(m["n_plan"] + m["n_shifted"] + m["n_backup"] == n)
    assert np.all(m["violations"] == 0)
    assert len(list((run / "records").glob("*.npz"))) == int(np.prod(grid))


def test_cartpole_quick(quick_run) -> None:
    run = quick_run("cartpole")
    _files(run, "cartpole")
    config = resolve(cartpole_episodes.Config, cartpole_episodes.QUICK)
    m = load_npz(run / "metrics.npz")
    E, L = config.episodes, config.episode_length
    for unit in cartpole_episodes.units(config):
        key = unit["key"]
        assert m[f"{key}/cost"].shape == (E,) and np.all(np.isfinite(m[f"{key}/cost"]))
        assert m[f"{key}/states"].shape == (E, L + 1, 4)
        assert np.all(np.isfinite(m[f"{key}/states"]))
        assert m[f"{key}/failure"].dtype == bool
        # SafeMPC (T = 2) redesigns its gains before every episode; cautious MPC does not.
        usage, gains = m[f"{key}/gain_usage"], m[f"{key}/gains"]
        assert gains.shape == (E, unit["horizon"], 1, 4) and np.all(np.isfinite(gains))
        if unit["controller"] == "safempc":
            assert np.all(np.isfinite(usage)) and np.all(usage > 0)
            assert not np.array_equal(gains[0, 1], gains[0, 0])  # K_1 designed, K_0 kept
        else:
            assert np.all(np.isnan(usage))
    rows = json.loads((run / "summary.json").read_text())["rows"]
    assert {row["controller"] for row in rows} == {"safempc", "cautious"}


@pytest.mark.parametrize("name", ["static", "dynamic", "cartpole"])
def test_same_seed_same_numbers(name, quick_run, cli, same_metrics, tmp_path) -> None:
    same_metrics(quick_run(name), cli([name, "--quick"], tmp_path))


@pytest.mark.parametrize("name, stop_after", [("static", 7), ("dynamic", 15),
                                              ("cartpole", 1)])
def test_resume_gives_the_uninterrupted_numbers(name, stop_after, quick_run, cli,
                                                same_metrics, tmp_path) -> None:
    run = cli([name, "--quick", "--stop-after", str(stop_after)], tmp_path,
              expect=EXIT_INTERRUPTED)
    assert not (run / "metrics.npz").exists()
    assert json.loads((run / "meta.json").read_text())["status"] == "stopped"
    moved = tmp_path / "elsewhere" / run.name   # a run directory resumes wherever it lies
    shutil.move(run, moved)
    run = moved
    assert main([name, "--resume", str(run), "--quiet"]) == 0
    same_metrics(quick_run(name), run)
    invocations = json.loads((run / "meta.json").read_text())["invocations"]
    assert [i["outcome"] for i in invocations] == ["stopped", "complete"]
    assert all(i["wall_seconds"] > 0 for i in invocations)
    summary = json.loads((run / "summary.json").read_text())
    assert summary["wall_seconds"] == pytest.approx(sum(i["wall_seconds"] for i in invocations))


def test_static_checkpoint_is_per_iteration(cli, tmp_path) -> None:
    run = cli(["static", "--quick", "--stop-after", "2"], tmp_path, expect=EXIT_INTERRUPTED)
    checkpoint = load_npz(run / "checkpoints" / "T1-s0.npz")
    assert int(checkpoint["completed"]) == 2
    assert not (run / "units" / "T1-s0.npz").exists()


def _plans(run: Path, name: str) -> int:
    """Verified plans of a run: feasible restarts (static) or steps that used a new plan."""
    m = load_npz(run / "metrics.npz")
    suffix = "n_feasible" if name == "static" else "n_plan"
    return int(sum(m[k].sum() for k in m if k.rsplit("/", 1)[-1] == suffix))


@pytest.mark.parametrize("name", ["static", "dynamic", "cartpole"])
@pytest.mark.parametrize("limit", ["solver_max_iter=1", "solver_max_cpu_time=1e-9"])
def test_solver_limits_reach_every_controller(name, limit, quick_run, cli, tmp_path) -> None:
    # Neither one Ipopt iteration nor a nanosecond of CPU time is enough to converge, so
    # a run whose controllers really get the config's solver options, and plan only with
    # converged solves, has no verified plan at all, where the default has some. With
    # accept_feasible_iterates (the default) the capped solves' iterates may plan, so
    # that setting must reach every controller too.
    assert _plans(quick_run(name), name) > 0
    capped = cli([name, "--quick", "--set", limit, "--set", "accept_feasible_iterates=false"],
                 tmp_path)
    assert _plans(capped, name) == 0


@pytest.mark.parametrize("command", [["dynamic"], ["sweep", "dynamic", "--workers", "1"]])
def test_a_run_stopped_while_its_seeds_are_prepared_resumes(command, cli, same_metrics,
                                                            tmp_path, monkeypatch, capsys,
                                                            small_setup) -> None:
    """Ctrl-C during the (slow) preparation of the second seed leaves a run, or a sweep,
    that ``--resume`` completes to the numbers of an uninterrupted run. Preparation used
    to come before the run was recorded: a sweep stopped then had no metadata to resume
    from, and Ctrl-C printed no resume hint."""
    args = [*command, "--quick", "--seeds", "0,1", "--horizons", "1", "--iterations", "3",
            *small_setup]
    reference = cli(args, tmp_path / "reference")
    prepare, calls = dynamic_exploration.prepare_seed, []

    def interrupted_on_the_second_seed(config, seed):
        calls.append(seed)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return prepare(config, seed)

    monkeypatch.setattr(dynamic_exploration, "prepare_seed", interrupted_on_the_second_seed)
    run = cli(args, tmp_path / "stopped", expect=130)
    assert f"--resume {run}" in capsys.readouterr().err
    sweep = command[0] == "sweep"
    child = next(p for p in run.iterdir() if p.is_dir()) if sweep else run
    assert [p.name for p in (child / "setup").iterdir()] == ["seed0.npz"]
    resume = ["sweep", "dynamic"] if sweep else ["dynamic"]
    assert main([*resume, "--resume", str(run), "--quiet"]) == 0
    assert calls == [0, 1, 1]   # the resume prepared only the missing seed
    reference_child = next(p for p in reference.iterdir() if p.is_dir()) if sweep else reference
    same_metrics(reference_child, child)


@pytest.mark.parametrize("name,target", [
    ("cartpole", (sm.TubeMPC, "reset")),                          # between episodes
    ("static", (sm.GPResidualModel, "information_gain"))])        # between iterations
def test_a_ctrl_c_swallowed_between_steps_still_stops_the_run(name, target, tmp_path,
                                                              small_setup, monkeypatch,
                                                              capsys) -> None:
    """A Ctrl-C whose KeyboardInterrupt a call in the unit's loop swallows (as CasADi can,
    outside the controller's own guard) still stops an in-process run with the Ctrl-C
    exit code: each episode / iteration re-raises what the SIGINT handler raised."""
    owner, attribute = target
    original, calls, fired = getattr(owner, attribute), [], []

    def swallowing(self, *args, **kwargs):
        calls.append(1)
        if len(calls) == 2:  # the first call comes before the loop (the constructor's)
            fired.append(signal.getsignal(signal.SIGINT))
            try:
                signal.raise_signal(signal.SIGINT)
            except KeyboardInterrupt:
                pass                                                  # lost, as in CasADi
        return original(self, *args, **kwargs)

    monkeypatch.setattr(owner, attribute, swallowing)
    code = main([name, "--quick", *small_setup, "--out", str(tmp_path), "--quiet"])
    assert fired and code == EXIT_CTRL_C
    assert "interrupted (Ctrl-C)" in capsys.readouterr().err
