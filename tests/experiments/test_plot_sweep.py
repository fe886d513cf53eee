"""The plot sub-command and the parallel sweep."""

from __future__ import annotations

import csv
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np
import pytest

from experiments import (cartpole_episodes, cartpole_plots, dynamic_exploration,
                         dynamic_plots, runner, static_exploration, status)
from experiments.cli import main
from experiments.config import resolve
from experiments.registry import load_config
from experiments.results import RunDir, atomic_save_npz, load_npz
from experiments.status import run_progress
from experiments.sweep import start_sweep


def _cost_figure(run: RunDir) -> tuple[plt.Figure, str]:
    """The cost figure of a cart-pole run, drawn from its own configuration."""
    _, config = load_config(run)
    return cartpole_plots.cost(run, config, cartpole_episodes.units(config))


def test_plot_redraws_and_overlays(quick_run, cli, tmp_path) -> None:
    first = quick_run("static")
    second = cli(["static", "--quick", "--seed", "1", "--horizons", "1"], tmp_path / "runs")
    for png in first.glob("*.png"):
        png.unlink()
    out = tmp_path / "overlay"
    assert main(["plot", str(first), str(second), "--out", str(out)]) == 0
    assert (first / "static_information_gain.png").is_file()
    assert (first / "static_samples.png").is_file()
    assert (out / "overlay-static.png").stat().st_size > 1000
    alone = tmp_path / "alone"
    assert main(["plot", str(second), "--out", str(alone)]) == 0
    assert not alone.exists()   # one run: no overlay, and no directory made for it


def test_plot_draws_the_finished_controllers_of_an_unfinished_cartpole_run(quick_run,
                                                                         tmp_path,
                                                                         capsys) -> None:
    """A copy of a finished quick run with the cautious unit removed stands for a sweep
    still running: only SafeMPC is drawn, and the titles say 1 of 2."""
    run_path = tmp_path / "partial"
    shutil.copytree(quick_run("cartpole"), run_path)
    for png in run_path.glob("*.png"):
        png.unlink()
    (unit,) = run_path.glob("units/cautious-*.npz")
    unit.unlink()
    run = RunDir(run_path)
    _, config = load_config(run)
    units = cartpole_episodes.units(config)
    finished = cartpole_plots.finished_controllers(run, units)
    assert [c["label"] for c in finished] == ["SafeMPC T=2 H=0"]
    assert main(["plot", str(run_path)]) == 0
    for name in ("cartpole_cost", "cartpole_failures"):
        assert (run_path / f"{name}.png").stat().st_size > 1000
    assert not list(run_path.glob("overlay-*"))   # one run: nothing to overlay
    assert cartpole_plots._partial_note(units, len(finished)) == " (1 of 2 controllers finished)"
    assert main(["status", "--markdown", str(run_path)]) == 0   # only complete controllers
    rows = [line for line in capsys.readouterr().out.splitlines() if line.startswith("| ")]
    assert [row.split(" | ")[0] for row in rows[1:]] == ["| SafeMPC T = 2, H = 0"]
    fig, _ = cartpole_plots.cost(run, config, units)
    safempc, cautious = [ax for ax in fig.axes if ax.get_visible()]
    assert [safempc.get_title(), cautious.get_title()] == ["SafeMPC, T = 2", "cautious MPC"]
    assert [line.get_label() for line in safempc.get_lines()] == ["H = 0"]
    assert not cautious.get_lines()
    assert [t.get_text() for t in cautious.texts] == ["not finished yet"]
    assert fig.get_suptitle().endswith("(1 of 2 controllers finished)")
    plt.close(fig)


def test_the_cost_figure_marks_a_controller_that_never_planned(quick_run, tmp_path) -> None:
    """A copy of the quick run whose SafeMPC unit is rewritten as if every step had
    applied the backup: its curve is labelled "backup only", and cautious MPC's is not."""
    run_path = tmp_path / "backup-only"
    shutil.copytree(quick_run("cartpole"), run_path)
    (unit,) = run_path.glob("units/safempc-*.npz")
    metrics = load_npz(unit)
    metrics["n_plan"] = np.zeros_like(metrics["n_plan"])
    atomic_save_npz(unit, metrics)
    fig, _ = _cost_figure(RunDir(run_path))
    labels = [[line.get_label() for line in ax.get_lines()] for ax in fig.axes]
    assert labels == [["H = 0 (backup only)"], ["horizon 5"]]
    assert fig.get_suptitle() == "Cart-pole: cost per episode (mean over seeds)"
    plt.close(fig)


def test_sweep_runs_the_grid_in_two_workers(tmp_path: Path, small_setup) -> None:
    code = main(["sweep", "static", "--quick", "--horizons", "1,2", "--seeds", "0,1",
                 "--iterations", "2", *small_setup, "--grid", "restarts=1,2",
                 "--workers", "2", "--out", str(tmp_path), "--quiet"])
    assert code == 0
    (sweep,) = tmp_path.iterdir()
    rows = json.loads((sweep / "table.json").read_text())
    assert len(rows) == 2 * 2 * 2
    assert {(r["restarts"], r["horizon"], r["seed"]) for r in rows} == {
        (r, T, s) for r in (1, 2) for T in (1, 2) for s in (0, 1)}
    with open(sweep / "table.csv") as handle:
        assert len(list(csv.DictReader(handle))) == 8
    meta = json.loads((sweep / "meta.json").read_text())
    assert meta["status"] == "complete" and len(meta["children"]) == 2
    for child in meta["children"]:
        assert (sweep / child / "static_information_gain.png").is_file()


def _signal_at_first_checkpoint(arguments: list[str], run_files: str, out: Path,
                                signum: int, reason: str) -> tuple[int, str]:
    """Start ``python -m experiments ARGUMENTS --out OUT --quiet`` in its own session,
    send ``signum`` to it (not to its workers) as soon as a unit has written its first
    checkpoint (a file ``RUN_FILES/checkpoints/*.npz`` or ``RUN_FILES/units/*.npz`` under
    ``out``, polled every 20 ms), and return its exit code and standard error. Fails if
    it ended before the signal or does not end within 30 s of it."""
    root = Path(__file__).resolve().parents[2]
    command = [sys.executable, "-m", "experiments", *arguments, "--out", str(out), "--quiet"]
    # A child inherits an ignored SIGINT, and Python then raises no KeyboardInterrupt:
    # a test suite started as a background job of a shell (``pytest &``, which POSIX
    # starts with SIGINT ignored) saw the run ignore Ctrl-C and finish with exit code 0.
    # A handler, unlike SIG_IGN, is reset to the default when the child starts.
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        process = subprocess.Popen(command, cwd=root, start_new_session=True,
                                   stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    finally:
        signal.signal(signal.SIGINT, previous)
    deadline = time.monotonic() + 300

    def started() -> bool:
        return any(next(out.glob(f"{run_files}/{kind}/*.npz"), None) is not None
                   for kind in ("checkpoints", "units"))

    while not started() and time.monotonic() < deadline:
        if process.poll() is not None:
            break
        time.sleep(0.02)
    assert process.poll() is None, "the run ended before it could be interrupted"
    os.kill(process.pid, signum)
    sent = time.monotonic()
    try:
        stdout, err = process.communicate(timeout=30)
    except subprocess.TimeoutExpired:
        os.killpg(process.pid, signal.SIGKILL)
        raise AssertionError(f"the run did not stop within 30 s of {reason}")
    # What a failure needs to be read: when it ended and what it printed.
    return process.returncode, (f"{err}\n--- ended {time.monotonic() - sent:.1f} s after "
                                f"{reason}; stdout:\n{stdout}")


@pytest.mark.parametrize("signum, code, reason", [(signal.SIGINT, 130, "Ctrl-C"),
                                                  (signal.SIGTERM, 143, "SIGTERM")])
def test_a_signal_stops_a_parallel_sweep_at_once_and_it_resumes(
        tmp_path: Path, signum: int, code: int, reason: str, small_setup) -> None:
    """Ctrl-C (SIGINT) or SIGTERM ends a 2-worker sweep promptly with exit code 128 +
    the signal, its workers stopped rather than left to finish the queue, and the sweep
    then resumes to completion.

    A worker that was inside Ipopt survived a SIGINT (CasADi turned it into a failed
    solve; workers now ignore SIGINT), which is how a real sweep hung: the parent, in a
    concurrent.futures executor, waited for every queued unit. The test reproduces that
    deterministically by sending the signal to the parent only, once the first unit has
    checkpointed its first episode. SIGTERM is what ``kill``, batch schedulers and CI
    send; it used to kill the parent outright (exit -15), with no resume hint."""
    returncode, err = _signal_at_first_checkpoint(
        ["sweep", "cartpole", "--quick", "--iterations", "4", *small_setup,
         "--workers", "2"], "*/*", tmp_path, signum, reason)
    assert returncode == code, err
    assert f"interrupted ({reason})" in err
    (sweep,) = tmp_path.iterdir()
    # The workers were stopped, not left to finish the queue: that would complete both
    # units (SafeMPC and cautious MPC, one seed), each at least 3 episodes from its end.
    assert len(list(sweep.glob("*/units/*.npz"))) < 2
    assert f"--resume {sweep}" in err
    assert json.loads((sweep / "meta.json").read_text())["status"] == "stopped"
    assert {json.loads(child.read_text())["status"]
            for child in sweep.glob("*/meta.json")} == {"stopped"}
    # Resumed in this process (no workers to start again): the remaining episodes.
    assert main(["sweep", "cartpole", "--resume", str(sweep), "--workers", "1",
                 "--quiet"]) == 0
    assert json.loads((sweep / "meta.json").read_text())["status"] == "complete"
    rows = json.loads((sweep / "table.json").read_text())
    assert {(r["controller"], r["seed"]) for r in rows} == {("safempc", 0), ("cautious", 0)}


def test_ctrl_c_stops_a_single_process_run_even_inside_ipopt(tmp_path: Path,
                                                            small_setup) -> None:
    """In a run without workers Ctrl-C often lands inside Ipopt, where CasADi turned it
    into a failed solve that the controller answered with its fallback: the run went on to
    its end with exit code 0 (before cc3bd06, measured: 3 of 4 tries by hand, 2 of 10 runs
    of this test). Now it stops at once. The deterministic check of the mechanism is
    tests/solvers/test_interrupts.py."""
    returncode, err = _signal_at_first_checkpoint(
        ["cartpole", "--quick", "--iterations", "30", *small_setup], "*", tmp_path,
        signal.SIGINT, "Ctrl-C")
    assert returncode == 130, err
    assert "interrupted (Ctrl-C)" in err
    (run,) = tmp_path.iterdir()
    assert json.loads((run / "meta.json").read_text())["status"] == "stopped"
    assert f"--resume {run}" in err


def test_an_infinite_grid_value_is_kept_in_the_sweep_metadata(tmp_path: Path) -> None:
    config = resolve(static_exploration.Config, static_exploration.QUICK)
    sweep, children = start_sweep("static", config, [("solver_max_cpu_time", "0.5,inf")],
                                  str(tmp_path))
    grid = json.loads((sweep.path / "meta.json").read_text())["grid"]
    assert grid == [{"solver_max_cpu_time": 0.5}, {"solver_max_cpu_time": "inf"}]
    assert [load_config(child)[1].solver_max_cpu_time for child in children] == [0.5, math.inf]


def test_status_of_an_unfinished_and_of_a_finished_run(quick_run, cli, tmp_path,
                                                       capsys) -> None:
    run = cli(["cartpole", "--quick", "--stop-after", "1"], tmp_path, expect=3)
    progress = run_progress(RunDir(run))
    assert not progress["finished"]
    assert [(u["key"], done) for u, done in progress["in_progress"]] == [
        ("safempc-T2-H0-s0", 1)]
    capsys.readouterr()
    assert main(["status", str(run)]) == 0
    out = capsys.readouterr().out
    assert "0 of 2 units finished, 1 in progress" in out
    assert "over 1 invocation\n" in out
    assert main(["status", "--markdown", str(run)]) == 0
    assert capsys.readouterr().out == "(no controller has finished all its seeds yet)\n"

    done = quick_run("cartpole")
    summary = json.loads((done / "summary.json").read_text())
    progress = run_progress(RunDir(done))
    assert len(progress["finished"]) == 2 and not progress["pending"]
    # The per-controller rows agree with the per-unit rows they summarise.
    for row in summary["controllers"]:
        units = [r for r in summary["rows"] if (r["controller"], r["horizon"],
                 r["perf_horizon"]) == (row["controller"], row["horizon"], row["perf_horizon"])]
        assert row["seeds"] == len(units)
        assert row["failed_episodes"] == sum(r["failed_episodes"] for r in units)
        assert math.isclose(row["final_cost"], sum(r["final_cost"] for r in units) / len(units))
        steps = row["episodes"] * cartpole_episodes.QUICK["episode_length"]
        for source in ("plan", "shifted", "backup"):
            assert math.isclose(row[f"{source}_share"] * steps,
                                sum(r[f"n_{source}"] for r in units))
        assert math.isclose(row["plan_share"] + row["shifted_share"] + row["backup_share"], 1)
    assert main(["status", str(done)]) == 0
    out = capsys.readouterr().out
    assert "2 of 2 units finished" in out and "per controller" in out


def test_status_markdown_prints_the_readme_table_of_a_cartpole_run(quick_run, capsys
                                                                   ) -> None:
    """One row per controller, holding its full-precision row rounded once, with the step
    counts adding up to all steps; a static run is refused with a clear message."""
    done = quick_run("cartpole")
    capsys.readouterr()
    assert main(["status", "--markdown", str(done)]) == 0
    header, rule, *lines = capsys.readouterr().out.strip().splitlines()
    quick = cartpole_episodes.QUICK
    episodes = len(quick["seeds"]) * quick["episodes"]
    steps = episodes * quick["episode_length"]
    assert header.startswith(f"| controller | failed episodes (of {episodes}) |")
    assert f"(of {steps:,})" in header and rule == "|---|---|---|---|---|"
    summary = json.loads((done / "summary.json").read_text())
    rows = summary["controllers"]
    assert len(lines) == len(rows) == 2
    for line, row in zip(lines, rows):
        units = [u for u in summary["rows"] if (u["controller"], u["horizon"],
                 u["perf_horizon"]) == (row["controller"], row["horizon"], row["perf_horizon"])]
        name, failed, first, final, counts = [c.strip() for c in line.strip("|").split("|")]
        assert name == {"safempc": f"SafeMPC T = {row['horizon']}, "
                                   f"H = {row['perf_horizon']}",
                        "cautious": f"cautious MPC, horizon {row['horizon']}"}[
                                       row["controller"]]
        assert int(failed) == row["failed_episodes"]
        assert float(first.replace(",", "")) == round(row["first_cost"])
        assert float(final.replace(",", "")) == round(row["final_cost"])
        plan, shifted, backup = (int(c.replace(",", "")) for c in counts.split(" / "))
        assert plan + shifted + backup == steps
        assert (plan, shifted, backup) == tuple(sum(u[f"n_{source}"] for u in units)
                                                for source in ("plan", "shifted", "backup"))
    assert main(["status", "--markdown", str(done), str(done)]) == 0   # each under its name
    out = capsys.readouterr().out
    assert out.count(f"{done.name}:\n\n| controller |") == 2
    static = quick_run("static")
    assert main(["status", "--markdown", str(static)]) == 2
    assert "--markdown takes cart-pole runs; this is a static run" in capsys.readouterr().err


def test_the_cost_figure_labels_the_outer_panels(quick_run) -> None:
    """Five panels in a 2 x 3 grid (no cautious MPC): the x axis is labelled on each panel
    with none below it, the top-right one included, and the y axis on the first column."""
    run = RunDir(quick_run("cartpole"))
    config = replace(load_config(run)[1], horizons=(1, 2, 3, 4, 5), cautious_horizons=())
    fig, _ = cartpole_plots.cost(run, config, cartpole_episodes.units(config))
    shown = [ax for ax in fig.axes if ax.get_visible()]
    assert [ax.get_title() for ax in shown] == [f"SafeMPC, T = {T}" for T in range(1, 6)]
    assert [ax.get_xlabel() for ax in shown] == ["", "", "episode", "episode", "episode"]
    assert [ax.xaxis.get_major_ticks()[0].label1.get_visible() for ax in shown] == [
        False, False, True, True, True]
    assert [ax.get_ylabel() for ax in shown] == ["cost", "", "", "cost", ""]
    assert len(fig.axes) == 6 and not fig.axes[5].get_visible()
    plt.close(fig)


@pytest.mark.parametrize("seconds, text", [(12.34, "12.3 s"), (250.0, "4 min 10 s"),
                                           (7530.0, "2 h 05 min"), (3600.0, "1 h 00 min")])
def test_durations_read_as_a_person_writes_them(seconds: float, text: str) -> None:
    assert status._duration(seconds) == text


def test_status_says_since_when_a_run_runs(cli, tmp_path, capsys, monkeypatch) -> None:
    """While ``execute`` runs, meta.json has the invocation's start and status shows it;
    the recorded invocation clears it."""
    seen, run_units = [], runner._run_units

    def look(runs, *args) -> None:
        seen.append(runs[0].meta.get("running_since"))
        capsys.readouterr()
        assert main(["status", str(runs[0].path)]) == 0
        seen.append(capsys.readouterr().out)
        run_units(runs, *args)

    monkeypatch.setattr(runner, "_run_units", look)
    run = cli(["cartpole", "--quick"], tmp_path)
    since, out = seen
    assert since and f"running since {since.replace('T', ' ')} (" in out
    assert "if no process runs it, it was killed" in out
    meta = json.loads((run / "meta.json").read_text())
    assert meta["running_since"] is None and meta["invocations"][0]["started"] == since


def test_a_stopped_invocation_clears_running_since(cli, tmp_path, monkeypatch) -> None:
    def interrupt(runs, *args) -> None:
        assert runs[0].meta["running_since"]
        raise KeyboardInterrupt

    monkeypatch.setattr(runner, "_run_units", interrupt)
    run = cli(["cartpole", "--quick"], tmp_path, expect=130)
    meta = json.loads((run / "meta.json").read_text())
    assert meta["status"] == "stopped" and meta["running_since"] is None
    assert [i["outcome"] for i in meta["invocations"]] == ["stopped"]


def test_status_into_a_closed_pipe_ends_quietly(quick_run) -> None:
    """``status RUN | head -1``: no traceback when the reader has gone, exit 141."""
    read, write = os.pipe()
    os.close(read)   # the reader is gone before anything is written
    root = Path(__file__).resolve().parents[2]
    done = subprocess.run([sys.executable, "-m", "experiments", "status",
                           str(quick_run("cartpole"))], cwd=root, stdout=write,
                          stderr=subprocess.PIPE, text=True, timeout=120)
    os.close(write)
    assert done.returncode == 141, done.stderr
    assert "Traceback" not in done.stderr


@pytest.mark.parametrize("value, label", [(200, "200"), (500, "500"), (2000, "2,000"),
                                          (50000, "50,000"), (300, ""), (7000, ""),
                                          (900, ""), (0, ""), (125, "125"), (117.5, "117.5"),
                                          (2400, "2,400")])
def test_minor_cost_ticks_are_labelled_at_two_and_five_and_between_digits(value: float,
                                                                         label: str) -> None:
    assert cartpole_plots._minor_cost_label(value, 0) == label


def test_a_cost_axis_narrower_than_a_decade_step_still_has_numbers(quick_run) -> None:
    """The quick run's costs (118 to 133) hold no power of ten and no digit times one:
    the y axis still shows at least two numbers, from matplotlib's linear fallback."""
    fig, _ = _cost_figure(RunDir(quick_run("cartpole")))
    fig.canvas.draw()
    ax = fig.axes[0]
    low, high = ax.get_ylim()
    assert high / low < 2   # the case in question
    shown = [t.get_text() for t in ax.get_yticklabels(minor=True) + ax.get_yticklabels()
             if t.get_text() and low <= t.get_position()[1] <= high]
    assert len(shown) >= 2, shown
    plt.close(fig)


def test_every_legend_of_the_cost_figure_sits_above_all_curves(quick_run, tmp_path
                                                               ) -> None:
    """A copy of the quick run whose cautious cost climbs from far below SafeMPC's to far
    above it, one diagonal across its panel: each panel's legend lies wholly above the
    highest plotted point, so it covers no point and no line (a straight segment lies
    within its end points' heights)."""
    run_path = tmp_path / "diagonal"
    shutil.copytree(quick_run("cartpole"), run_path)
    (unit,) = run_path.glob("units/cautious-*.npz")
    metrics = load_npz(unit)
    metrics["cost"] = np.broadcast_to(np.geomspace(10.0, 1e5, metrics["cost"].shape[-1]),
                                      metrics["cost"].shape).copy()
    atomic_save_npz(unit, metrics)
    fig, _ = _cost_figure(RunDir(run_path))
    fig.canvas.draw()
    panels = [ax for ax in fig.axes if ax.get_lines()]
    assert len(panels) == 2
    for ax in panels:
        top = max(ax.transData.transform(line.get_xydata())[:, 1].max()
                  for line in ax.get_lines())
        assert ax.get_legend().get_window_extent().y0 > top, ax.get_title()
    plt.close(fig)


def test_the_dynamic_bars_show_step_50_only_when_the_run_is_longer(quick_run, tmp_path
                                                                   ) -> None:
    """The quick dynamic run (10 steps) has one bar per setting and horizon, labelled once;
    a copy whose gains run to step 60 adds the inner bar at step 50, of that height."""
    run = RunDir(quick_run("dynamic"))
    _, config = load_config(run)
    units = dynamic_exploration.units(config)
    fig, _ = dynamic_plots.information_gain(run, config, units)
    labels = [t.get_text() for t in fig.axes[0].get_legend().get_texts()]
    assert labels == ["exploration: after 10", "performance: after 10"]
    plt.close(fig)
    long_path = tmp_path / "long"
    shutil.copytree(run.path, long_path)
    for unit in long_path.glob("units/*.npz"):
        metrics = load_npz(unit)
        metrics["information_gain"] = np.linspace(0.0, 60.0, 61)   # gain = step
        atomic_save_npz(unit, metrics)
    fig, _ = dynamic_plots.information_gain(RunDir(long_path), config, units)
    ax = fig.axes[0]
    labels = [t.get_text() for t in ax.get_legend().get_texts()]
    assert labels == ["exploration: after 60", "exploration: after 50",
                      "performance: after 60", "performance: after 50"]
    heights = sorted({round(bar.get_height(), 9) for bar in ax.patches})
    assert heights == [50.0, 60.0]
    plt.close(fig)
