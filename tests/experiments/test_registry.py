"""The experiment registry: every experiment satisfies the protocol, and unit keys come
from the experiment's ``units`` alone."""

from __future__ import annotations

import csv
import json
import re
import shutil
from pathlib import Path

import numpy as np
import pytest

from experiments import cartpole_episodes, registry, runner
from experiments.cli import main
from experiments.registry import EXPERIMENTS, Experiment, experiment, load_config
from experiments.results import RunDir, load_npz
from experiments.units import find_unit, group_units


@pytest.mark.parametrize("name", sorted(EXPERIMENTS))
def test_every_registered_experiment_is_an_experiment(name: str) -> None:
    module = experiment(name)
    assert isinstance(module, Experiment)
    for config in (module.Config(), module.Config(**module.QUICK)):
        units = module.units(config)
        keys = [unit["key"] for unit in units]
        assert len(set(keys)) == len(keys), "two units share a file"
        assert {unit["seed"] for unit in units} == set(config.seeds)
        assert hasattr(config, module.ITERATIONS_FIELD)
    assert module.PLOTS and all(callable(draw) for draw in module.PLOTS)


def test_an_unknown_name_or_an_incomplete_module_is_a_clear_error(monkeypatch) -> None:
    with pytest.raises(KeyError, match="unknown experiment 'nonsense'"):
        experiment("nonsense")
    monkeypatch.setitem(registry.EXPERIMENTS, "units", "experiments.units")
    with pytest.raises(TypeError, match=r"experiments.units is no Experiment: it lacks "
                                        r"\['DESCRIPTION', 'Config'"):
        experiment("units")


def test_units_are_found_by_their_fields() -> None:
    units = [{"key": f"k{i}", "horizon": T, "seed": s}
             for i, (T, s) in enumerate([(1, 0), (1, 1), (2, 0), (2, 1)])]
    assert find_unit(units, horizon=2, seed=1)["key"] == "k3"
    with pytest.raises(KeyError, match="2 units match"):
        find_unit(units, horizon=1)
    with pytest.raises(KeyError, match="0 units match"):
        find_unit(units, horizon=3)
    groups = group_units(units, "horizon")
    assert list(groups) == [(1,), (2,)]
    assert [[u["key"] for u in g] for g in groups.values()] == [["k0", "k1"], ["k2", "k3"]]


@pytest.mark.parametrize("name", sorted(EXPERIMENTS))
def test_nothing_but_units_writes_a_unit_key(name, quick_run, tmp_path, monkeypatch,
                                             capsys) -> None:
    """A copy of the quick run whose unit files carry other names, and an experiment
    whose ``units`` returns those names: collecting, plotting and ``status`` still find
    every unit, so none of them writes a key of its own (the plots used to)."""
    path = tmp_path / "renamed"
    shutil.copytree(quick_run(name), path)
    for png in path.glob("*.png"):
        png.unlink()
    run = RunDir(path)
    module, config = load_config(run)
    original = module.units

    def renamed(config):
        return [{**unit, "key": f"renamed{i}-{unit['key']}"}
                for i, unit in enumerate(original(config))]

    names = {unit["key"]: new["key"] for unit, new in zip(original(config), renamed(config))}
    for old, new in names.items():
        run.unit_path(old).rename(run.unit_path(new))
    monkeypatch.setattr(module, "units", renamed)
    summary = runner.finalize(run)
    plots = json.loads((quick_run(name) / "meta.json").read_text())["plots"]
    assert run.meta["plots"] == plots and all((path / png).is_file() for png in plots)
    reference = load_npz(quick_run(name) / "metrics.npz")
    metrics = load_npz(path / "metrics.npz")
    assert len(metrics) == len(reference)
    for metric, value in reference.items():   # cart-pole's are named <unit key>/<metric>
        key, slash, rest = metric.rpartition("/")
        np.testing.assert_array_equal(metrics[f"{names[key]}/{rest}" if slash else metric],
                                      value, err_msg=metric)
    assert summary["rows"] == json.loads((quick_run(name) / "summary.json").read_text())["rows"]
    capsys.readouterr()
    assert main(["status", str(path)]) == 0
    out = capsys.readouterr().out
    assert f"{len(renamed(config))} of {len(renamed(config))} units finished" in out


def _assert_readme_holds(table: list[str]) -> None:
    """The README holds ``table``'s lines as one block (tables may share rows, so every
    place its first data row stands is tried)."""
    readme = (Path(__file__).parents[2] / "README.md").read_text().splitlines()
    starts = [i - 2 for i, line in enumerate(readme) if line == table[2]]
    assert any(readme[i:i + len(table)] == table for i in starts), table


def _recorded_cartpole_table(name: str) -> tuple[Path, dict, list[str]]:
    """The directory and summary of ``experiments/recorded/NAME`` and the markdown table
    its per-controller rows print (``status --markdown``), after asserting that the
    README holds that table row by row."""
    recorded = Path(__file__).parents[2] / "experiments" / "recorded" / name
    summary = json.loads((recorded / "summary.json").read_text())
    table = cartpole_episodes.markdown_rows(cartpole_episodes.Config(),
                                            summary["controllers"]).splitlines()
    _assert_readme_holds(table)
    return recorded, summary, table


def _listed(items: list[str]) -> str:
    """"a", "a and b", "a, b and c"."""
    return items[0] if len(items) == 1 else ", ".join(items[:-1]) + " and " + items[-1]


def _old_grid_cautious() -> dict[int, dict]:
    """The old tube's grid (``recorded/cartpole-grid``): its cautious-MPC rows by horizon."""
    summary = Path(__file__).parents[2] / "experiments" / "recorded" / "cartpole-grid" / \
        "summary.json"
    return {row["horizon"]: row for row in json.loads(summary.read_text())["controllers"]
            if row["controller"] == "cautious"}


def _full_grid() -> RunDir:
    """The kept run directory of the full cart-pole grid with the current defaults."""
    return RunDir(Path(__file__).parents[2] / "experiments" / "recorded" / "cartpole-full-grid")


def test_the_readme_holds_the_full_grid() -> None:
    """The README's table of the full grid with the current defaults is what ``status
    --markdown`` prints for the kept run directory: the 24 controllers of the default grid,
    all finished, with the wall time their invocations recorded. No SafeMPC episode failed;
    the README names cautious MPC's failures and the old grid's; the H = 0 rows equal the
    H = 0 run's."""
    from experiments.runner import wall_seconds
    from experiments.status import markdown_status, run_progress

    root = Path(__file__).parents[2]
    run = _full_grid()
    progress = run_progress(run)
    assert not progress["pending"] and not progress["in_progress"]
    assert len(progress["finished"]) == 144 and run.meta["status"] == "complete"
    table = markdown_status(run).splitlines()
    assert len(table) == 2 + 24
    _assert_readme_holds(table)
    readme = " ".join((root / "README.md").read_text().split())
    safempc = [row for row in table[2:] if row.startswith("| SafeMPC")]
    assert len(safempc) == 20 and all(row.split("|")[2].strip() == "0" for row in safempc)
    hours, minutes = divmod(round(wall_seconds(run.meta) / 60), 60)
    assert (f"over {len(run.meta['invocations'])} invocations, resumed across sessions: "
            f"{hours} h {minutes} min of wall time on 2 cores. Its run directory is kept in "
            f"`experiments/recorded/cartpole-full-grid/`. No SafeMPC episode failed (0 of "
            f"{48 * len(safempc)}).") in readme
    # cautious MPC has no guarantee: the README names its failures, and the old grid's
    cautious = [re.match(r"\| cautious MPC, horizon (\d+) \| (\d+) \|", row) for row in table]
    found = [(int(m.group(1)), int(m.group(2))) for m in cautious if m]
    assert [h for h, _ in found] == [5, 10, 15, 20]
    old = _old_grid_cautious()
    assert ("Out of its 48 episodes it fails in "
            + _listed([f"{n} with horizon {h}" for h, n in found])
            + " (the old tube's grid: "
            + _listed([str(old[h]["failed_episodes"]) for h, _ in found]) + ")"
            ) in readme
    config = cartpole_episodes.Config()
    assert [unit["key"] for unit in cartpole_episodes.units(config)] == [
        unit["key"] for unit in cartpole_episodes.units(progress["config"])]
    _, _, h0 = _recorded_cartpole_table("cartpole-h0-invariance")
    assert [row for row in table if ", H = 0 |" in row] == h0[2:]


def test_the_readme_cautious_bullet_is_its_units() -> None:
    """The README's bullet on cautious MPC in the full grid: how far each horizon takes
    the cart (the least x of horizon 5, the largest of the others, over all steps of its
    six seeds), and horizon 20's plans and solve times, against the old grid's plans."""
    from experiments.status import run_progress

    root = Path(__file__).parents[2]
    run = _full_grid()
    progress = run_progress(run)
    config = progress["config"]
    finished = [(u, run.load_unit(u["key"])) for u in progress["finished"]
                if u["controller"] == "cautious"]                  # each file read once
    units = {h: [data for u, data in finished if u["horizon"] == h]
             for h in config.cautious_horizons}
    assert all(len(units[h]) == len(config.seeds) for h in units)
    rows = {row["horizon"]: row for row in cartpole_episodes.controller_rows(config, finished)}
    old = _old_grid_cautious()
    readme = " ".join((root / "README.md").read_text().split())
    low = min(u["states"][..., 0].min() for u in units[5])
    high = [f"{max(u['states'][..., 0].max() for u in units[h]):.1f}" for h in (10, 15, 20)]
    assert (f"With horizon 5 it drives the cart away from the target, to x = {low:.1f} (the "
            "constraints allow -10 <= x <= 3); with horizons 10, 15 and 20 it reaches the "
            f"target and in some episodes runs through the wall, to x = {_listed(high)} "
            "(extremes over all steps).") in readme
    row = rows[20]
    assert (f"With horizon 20 it plans in {round(row['plan_share'] * 2400):,} of its 2,400 "
            f"steps, where the old tube's grid planned in "
            f"{round(old[20]['plan_share'] * 2400):,}, at a median "
            f"{row['solve_ms_median'] / 1000:.1f} s per solve (p90 "
            f"{row['solve_ms_p90'] / 1000:.1f} s).") in readme


def test_the_readme_table_is_the_recorded_grid_summary() -> None:
    """The cart-pole table of the top-level README is what the kept summary of the full
    grid prints (``status --markdown`` of its run directory printed it), row by row, and
    the kept table holds every unit of the default grid."""
    recorded, summary, table = _recorded_cartpole_table("cartpole-grid")
    config = cartpole_episodes.Config()
    assert len(table) == 2 + 24
    fields = ("controller", "horizon", "perf_horizon", "seed")
    expected = sorted(tuple(unit[f] for f in fields)
                      for unit in cartpole_episodes.units(config))
    assert len(expected) == 144
    for rows in (summary["rows"], json.loads((recorded / "table.json").read_text())):
        assert sorted(tuple(row[f] for f in fields) for row in rows) == expected
    with open(recorded / "table.csv") as handle:
        assert list(csv.DictReader(handle))[5]["final_cost"] == str(
            summary["rows"][5]["final_cost"])


def test_the_readme_bullets_on_the_full_grid_are_its_units() -> None:
    """The README's bullets on the full grid, from its finished unit files
    (T with all four H finished): the plan shares, the costs of episode 8, where the cart
    ends episode 8 and the share of steps that start in X_safe, as ranges over the
    controllers (means over the seeds)."""
    from experiments.diagnostics.cartpole_plan_shares import plan_shares
    from experiments.status import run_progress

    root = Path(__file__).parents[2]
    run = _full_grid()
    finished = {unit["key"] for unit in run_progress(run)["finished"]}
    config = cartpole_episodes.Config()
    safe_set = cartpole_episodes.safe_set(config)
    per = {}
    for T in config.horizons:
        keys = {H: [f"safempc-T{T}-H{H}-s{seed}" for seed in config.seeds]
                for H in config.perf_horizons}
        if not all(key in finished for group in keys.values() for key in group):
            continue
        for H, group in keys.items():
            units = [load_npz(run.unit_path(key)) for key in group]
            counts = sum(plan_shares(u["states"], u["feasible"], safe_set) for u in units)
            per[T, H] = (np.mean([u["n_plan"].sum() / u["n_plan"].size / 50 for u in units]),
                         np.mean([u["cost"][-1] for u in units]),
                         np.mean([u["states"][-1, -1, 0] for u in units]),
                         counts[1] / (counts[1] + counts[3]))
    assert {T for T, _ in per} >= {1, 2, 3}
    readme = " ".join((root / "README.md").read_text().split())

    def span(Ts, Hs, index, digits, percent=False):
        values = [per[T, H][index] * (100 if percent else 1) for T, H in per
                  if T in Ts and H in Hs]
        low, high = min(values), max(values)
        if digits == 0:
            return f"{low:,.0f}", f"{high:,.0f}"
        return f"{low:.{digits}f}", f"{high:.{digits}f}"

    middle = {T for T, _ in per} & {3, 4}
    low, high = span(middle, {0, 5, 10, 15}, 0, 0, True)
    assert f"new plan in {low}-{high} % of all steps" in readme
    complete = sorted({T for T, _ in per})
    assert complete == list(range(1, complete[-1] + 1)) and complete[-1] >= 4
    first = {1, 2, 3, 4}
    low, high = span(first, {10, 15}, 1, 0)
    assert f"For T = 1 to 4, with H = 10 or 15 the cost of episode 8 is {low}-{high}" in readme
    low, high = span(first, {0, 5}, 1, 0)
    assert f"against {low}-{high} with H = 0 or 5" in readme
    low, high = span(first, {10, 15}, 2, 1)
    assert f"ends episode 8 at x = {low}-{high} on the way" in readme
    high, low = span(first, {0, 5}, 2, 1)   # negative: the larger first
    assert f"it ends at x = {low} to {high}, away from it" in readme
    low, high = span(first, {10, 15}, 0, 0, True)
    low0, high0 = span(first, {0, 5}, 0, 0, True)
    assert f"({low}-{high} % of the steps against {low0}-{high0} %)" in readme
    low, high = span(first, {10, 15}, 3, 0, True)
    low0, high0 = span(first, {0, 5}, 3, 0, True)
    assert f"({low}-{high} % of their steps start in X_safe, against {low0}-{high0} %)" \
        in readme
    if 5 in complete:
        cost = {H: f"{per[5, H][1]:,.0f}" for H in config.perf_horizons}
        x = {H: f"{per[5, H][2]:.1f}" for H in config.perf_horizons}
        low, high = span({5}, {0, 5, 10, 15}, 0, 0, True)
        assert (f"At T = 5 the performance trajectory does less: episode 8 costs {cost[10]} "
                f"and {cost[15]} with H = 10 and 15, against {cost[0]} and {cost[5]} with "
                f"H = 0 and 5, and the cart ends it at x = {x[10]} and {x[15]} (H = 0 and 5: "
                f"{x[0]} and {x[5]}); T = 5 plans in {low}-{high} % of the steps") in readme



def test_the_readme_premise_of_the_full_grid_is_its_coverage() -> None:
    """The README's premise bullet on the full grid: over the SafeMPC rows
    (all finished) the range of the per-output coverage of the beta sigma intervals, every
    controller and output below 95 % with its share, and the worst ratio; over the finished
    cautious controllers the coverage range and the largest ratio."""
    from experiments.status import run_progress

    run = _full_grid()
    progress = run_progress(run)
    rows = cartpole_episodes.controller_rows(
        progress["config"], [(u, run.load_unit(u["key"])) for u in progress["finished"]])
    complete = [row for row in rows if row["seeds"] == row["of_seeds"]]
    safempc = [row for row in complete if row["controller"] == "safempc"]
    cautious = [row for row in complete if row["controller"] == "cautious"]
    assert len(safempc) == 20 and len(cautious) == 4
    readme = (Path(__file__).parents[2] / "README.md").read_text()
    start = readme.index("- **The premise.** Over the transitions the SafeMPC rows visited")
    bullet = " ".join(readme[start:readme.index("\n\n", start)].split())
    share = np.array([row["coverage_share"] for row in safempc])     # (controllers, 4)
    below = np.argwhere(share < 0.95)
    assert (f"held in {100 * share.min():.1f}-{100 * share.max():.0f} % of the steps per "
            f"output; {len(below)} of the {share.size} pairs") in bullet
    names = ("x", "x_dot", "theta", "theta_dot")
    for i, j in below:
        row = safempc[i]
        case = f"T = {row['horizon']}, H = {row['perf_horizon']} ({100 * share[i, j]:.1f} %)"
        assert case in bullet.split(f" {names[j]} with ", 1)[1], (names[j], case)
    worst = max(max(row["coverage_worst_ratio"]) for row in safempc)
    assert f"The worst ratio |g - mu| / sigma is {worst:.1f}." in bullet
    share = np.array([row["coverage_share"] for row in cautious])
    ratio = max(max(row["coverage_worst_ratio"]) for row in cautious)
    assert (f"its intervals held in {100 * share.min():.1f}-{100 * share.max():.1f} % of its "
            f"steps per output, with ratios up to {ratio:.0f}.") in bullet

def test_the_readme_compares_the_full_grid_with_its_run_without_invariance() -> None:
    """The README's comparison of the full grid with the same grid without the
    invariance rows (its kept table): new plans per 2,400 steps over every finished T = 1
    to 4 row, and the episode-8 costs with H = 10 or 15."""
    from experiments.status import markdown_status

    root = Path(__file__).parents[2]
    recorded = root / "experiments" / "recorded"
    run = _full_grid()

    def rows(lines: list[str]) -> dict[tuple[int, int], tuple[int, int]]:
        found = {}
        for line in lines:
            match = re.match(r"\| SafeMPC T = (\d), H = (\d+) \| \d+ \| [\d,]+ \| ([\d,]+) \| "
                             r"([\d,]+) /", line)
            if match and int(match.group(1)) <= 4:
                T, H, cost, plans = match.groups()
                found[int(T), int(H)] = (int(cost.replace(",", "")),
                                         int(plans.replace(",", "")))
        return found

    new = rows(markdown_status(run).splitlines())
    old = rows((recorded / "cartpole-no-invariance" / "table.md").read_text().splitlines())
    assert len(new) == len(old) == 16

    def span(table, index, Hs=(0, 5, 10, 15)):
        values = [v[index] for (T, H), v in table.items() if H in Hs]
        return f"{min(values):,}-{max(values):,}"

    readme = " ".join((root / "README.md").read_text().split())
    assert (f"plans in more steps at every H ({span(new, 1)} of 2,400 against "
            f"{span(old, 1)} for T = 1 to 4)") in readme
    assert (f"episode 8 costs more ({span(new, 0, (10, 15))} against "
            f"{span(old, 0, (10, 15))};") in readme
    assert all(new[key][1] > old[key][1] for key in new)   # more plans in every row


def _pendulum_gains(recorded: Path, name: str, setting: str | None = None) -> list[float]:
    """Final information gains of a kept pendulum table, T = 1..5."""
    with open(recorded / f"{name}_table.csv") as handle:
        rows = [r for r in csv.DictReader(handle) if setting is None or r["setting"] == setting]
    assert [int(r["horizon"]) for r in rows] == [1, 2, 3, 4, 5]
    return [float(r["final_information_gain"]) for r in rows]


def test_the_readme_pendulum_table_is_the_recorded_pendulum_runs() -> None:
    """The top-level README's information-gain table (after 200) is the kept static and
    dynamic tables with the guaranteed constants, rounded to 0.1, and its line for the
    sampled estimate is the older kept tables; every run of the table planned at every
    step (dynamic) or iteration (static) and violated nothing."""
    root = Path(__file__).parents[2]
    guaranteed = root / "experiments" / "recorded" / "pendulum-guaranteed"
    sampled = root / "experiments" / "recorded" / "pendulum-floor"
    readme = (root / "README.md").read_text()
    flat = " ".join(readme.split())
    for label, setting, name in (("static", None, "static"),
                                 ("dynamic, exploration only", "exploration", "dynamic"),
                                 ("dynamic, with performance trajectory", "performance",
                                  "dynamic")):
        row = " | ".join(f"{v:.1f}" for v in _pendulum_gains(guaranteed, name, setting))
        assert f"| {label} | {row} |" in readme
        old = ", ".join(f"{v:.1f}" for v in _pendulum_gains(sampled, name, setting))
        assert f"{label}: {old}" in flat
    for name in ("static", "dynamic"):
        config = (guaranteed / f"{name}_config.toml").read_text().splitlines()
        assert 'constants = "guaranteed"' in config and 'tube = "ellipsoid"' in config
        with open(guaranteed / f"{name}_table.csv") as handle:
            rows = list(csv.DictReader(handle))
        for r in rows:
            if name == "dynamic":
                assert (r["violations"], r["n_plan"]) == ("0", "200")
            else:
                assert r["infeasible_iterations"] == "0"


def test_the_pendulum_reruns_with_the_current_defaults_equal_the_recorded_runs() -> None:
    """The recorded README's claim that both pendulum sweeps, rerun from commit 406d2e5
    with ``accept_feasible_iterates``, give the kept tables' numbers: every column but the
    run names and the timings is equal, as text, row by row."""
    recorded = Path(__file__).parents[2] / "experiments" / "recorded" / "pendulum-floor"
    for name in ("static", "dynamic"):
        tables = []
        for path in (f"{name}_table.csv", f"{name}_table_406d2e5.csv"):
            with open(recorded / path) as handle:
                tables.append(list(csv.DictReader(handle)))
        old, new = tables
        assert len(old) == len(new) == (5 if name == "static" else 10)
        compared = [k for k in old[0] if k != "run" and "_ms" not in k and "_time" not in k]
        assert "final_information_gain" in compared and "coverage_share" in compared
        for a, b in zip(old, new):
            assert {k: a[k] for k in compared} == {k: b[k] for k in compared}
    notes = " ".join((recorded.parent / "README.md").read_text().split())
    assert ("`static_table_406d2e5.csv` and `dynamic_table_406d2e5.csv` are the same two "
            "sweeps rerun on 2026-12-22 from commit 406d2e5, with `accept_feasible_iterates "
            "= true`: every number but the timings equals the tables above") in notes


def test_the_readme_h0_table_is_the_recorded_h0_run() -> None:
    """The README's second cart-pole table is what the kept summary of the H = 0 run
    with the tube that fits prints, and that run is every SafeMPC unit with H = 0 under
    the defaults (the scaled terminal set and the invariance rows); the shares it is
    compared with, before the invariance rows, are read from that run's kept summary."""
    recorded, summary, table = _recorded_cartpole_table("cartpole-h0-invariance")
    config = cartpole_episodes.Config()
    assert len(table) == 2 + 5
    assert sorted((r["horizon"], r["seed"]) for r in summary["rows"]) == sorted(
        (T, seed) for T in config.horizons for seed in config.seeds)
    assert {r["perf_horizon"] for r in summary["rows"]} == {0}
    kept = (recorded / "config.toml").read_text()
    assert "safe_set_scale = 0.8" in kept and config.safe_set_scale == 0.8
    assert "terminal_invariance_steps = 20" in kept and config.terminal_invariance_steps == 20
    assert ("terminal_invariance_margin = 0.03" in kept
            and config.terminal_invariance_margin == 0.03)

    def shares(name: str) -> str:
        rows = json.loads((recorded.parent / name / "summary.json").read_text())
        rows = sorted(rows["controllers"], key=lambda row: row["horizon"])
        head = ", ".join(f"{100 * row['plan_share']:.0f}" for row in rows[:-1])
        return f"{head} and {100 * rows[-1]['plan_share']:.0f} %"

    readme = " ".join((Path(__file__).parents[2] / "README.md").read_text().split())
    assert (f"a new plan in {shares('cartpole-h0-invariance')} of all steps for T = 1..5, "
            f"against {shares('cartpole-h0-scale08')} before the invariance rows") in readme
    # the premise: the coverage range, the outputs below 95 % and the worst ratio
    rows = sorted(summary["controllers"], key=lambda row: row["horizon"])
    coverage = np.array([row["coverage_share"] for row in rows])       # (T, outputs)
    assert (f"held in {100 * coverage.min():.1f}-{100 * coverage.max():.0f} % of the steps "
            f"per output") in readme
    below = [(T, j) for T, j in zip(*np.nonzero(coverage < 0.95))]
    assert below == [(0, 0), (4, 2)]     # T = 1's x and T = 5's theta, as the README says
    assert (f"T = 1's first output (x, {100 * coverage[0, 0]:.1f} %) and T = 5's third "
            f"(theta, {100 * coverage[4, 2]:.1f} %") in readme
    seed_3 = next(r for r in summary["rows"] if (r["horizon"], r["seed"]) == (5, 3))
    assert f"and {100 * seed_3['coverage_share'][2]:.0f} % in seed 3 alone" in readme
    worst = np.array([row["coverage_worst_ratio"] for row in rows])
    assert np.unravel_index(worst.argmax(), worst.shape) == (4, 2)
    assert f"|g - mu| / sigma is {worst.max():.1f} (T = 5, theta)" in readme



def test_the_readme_shipped_set_plan_shares_are_the_recorded_h0_run() -> None:
    """The README's plan shares of T = 3..5 on the shipped safe set (before the scaled
    terminal set and the invariance rows) are the kept summary of ``cartpole-h0/``."""
    recorded = Path(__file__).parents[2] / "experiments" / "recorded" / "cartpole-h0"
    rows = json.loads((recorded / "summary.json").read_text())["controllers"]
    shares = [100 * row["plan_share"] for row in rows if row["horizon"] in (3, 4, 5)]
    assert len(shares) == 3 and {row["perf_horizon"] for row in rows} == {0}
    readme = " ".join((Path(__file__).parents[2] / "README.md").read_text().split())
    assert (f"on the shipped safe set, T = 3..5 plan in {min(shares):.0f}-{max(shares):.0f} % "
            "of the steps (`experiments/recorded/cartpole-h0/`)") in readme

def test_the_readme_per_seed_plan_shares_are_the_recorded_counts() -> None:
    """The README's per-seed shares of the H = 0 run (episode 1, episodes 5-8, for T = 3
    and 5) are the kept per-episode plan counts, and those counts add up to the kept
    summary's new plans per controller."""
    recorded = Path(__file__).parents[2] / "experiments" / "recorded" / "cartpole-h0-invariance"
    lines = (recorded / "plan_shares.txt").read_text().splitlines()
    header = lines.index("T  H  seed  steps with a new plan, per episode (of L)")
    counts = {}
    for line in lines[header + 1:]:
        fields = line.split()
        assert fields[-3:] == ["(L", "=", "50)"]
        counts[int(fields[0]), int(fields[2])] = [int(v) for v in fields[3:-3]]
    summary = json.loads((recorded / "summary.json").read_text())
    for row in summary["controllers"]:
        T = row["horizon"]
        assert sum(sum(counts[T, seed]) for seed in range(6)) == round(
            row["plan_share"] * 2400)

    def shares(T: int, first: int, last: int) -> str:
        values = [f"{100 * sum(counts[T, seed][first:last]) / (50 * (last - first)):.0f}"
                  for seed in range(6)]
        return f"{', '.join(values[:-1])} and {values[-1]} %"

    readme = " ".join((Path(__file__).parents[2] / "README.md").read_text().split())
    assert (f"In episode 1, T = 3 plans in {shares(3, 0, 1)} of the steps (seeds 0-5), "
            f"T = 5 in {shares(5, 0, 1)}. Over episodes 5-8, T = 3 plans in "
            f"{shares(3, 4, 8)}, T = 5 in {shares(5, 4, 8)}.") in readme


def test_the_readme_noise_margin_figures_are_the_recorded_runs() -> None:
    """The T = 1, H = 10 and 15 rows with the scaled terminal set fail no episode (the
    kept summary and diagnostic), and the README's account of the failures with the
    shipped set is the kept diagnostic's: their count, all noise after the plan, and the
    ranges of the end states' margins, the noise-free backup margins and the exit shares."""
    import re

    root = Path(__file__).parents[2]
    recorded = root / "experiments" / "recorded" / "cartpole-noise-margin"
    summary = json.loads((recorded / "summary.json").read_text())
    assert sorted((r["horizon"], r["perf_horizon"], r["failed_episodes"], r["episodes"])
                  for r in summary["controllers"]) == [(1, 10, 0, 48), (1, 15, 0, 48)]

    def rows(name: str) -> tuple[list[str], list[list[str]]]:
        lines = (recorded / name).read_text().splitlines()
        header = next(i for i, line in enumerate(lines) if line.startswith("T  H"))
        return lines[:header], [line.split() for line in lines[header + 1:]]

    listed, table = rows("failures_scale_0.8.txt")
    assert not listed and [row[2] for row in table] == ["0/48", "0/48"]
    listed, table = rows("failures_shipped_set.txt")
    failed = [int(row[2].split("/")[0]) for row in table]
    assert [int(row[6]) for row in table] == failed       # T H failed, then the causes
    assert len(listed) == sum(failed) and all("noise after the plan" in f for f in listed)

    def span(pattern: str) -> tuple[float, float]:
        values = [float(re.search(pattern, line).group(1)) for line in listed]
        return min(values), max(values)

    readme = " ".join((root / "README.md").read_text().split())
    assert f"Every one of these {sum(failed)} failures is noise after the plan" in readme
    low, high = span(r"end margin ([-+.0-9]+)")
    assert f"ended within {-low:.2f} of X_safe" in readme and high < 0.19
    low, high = span(r"backup margin ([-+.0-9]+)")
    assert f"stays {low:.2f}-{high:.2f} m inside X" in readme
    low, high = span(r"exit share ([.0-9]+)")
    assert f"past x = 3 in {100 * low:.1f}-{100 * high:.1f} % of 1,000" in readme
    low, high = span(r"end state \[([-.0-9]+)")
    assert f"at x = {low:.1f}-{high:.1f} and moving towards the wall" in readme


def test_the_readme_tube_sizes_are_the_recorded_setups() -> None:
    """The README's cart-pole tube sizes per T (the zonotope's and the ellipsoid's medians
    over the six seeds and their ranges, seed 0's at T = 3 and 5) and the exact minimum's
    gain over the blend, from ``cartpole_tube_sizes`` on the kept grid's setups: the first
    episode's GP of each seed, from the origin, ``k = 0``, the LQR gains."""
    from experiments.diagnostics.cartpole_tube_sizes import tube_sizes

    root = Path(__file__).parents[2]
    run = _full_grid()
    readme = " ".join((root / "README.md").read_text().split())
    sizes = {(tube, weights): np.array([tube_sizes(run, seed, 5, tube, weights, np.zeros(4))
                                        for seed in range(6)])
             for tube in ("zonotope", "ellipsoid") for weights in ("auto", "min")}
    medians = {key: np.median(value, axis=0) for key, value in sizes.items()}
    def cell(tube: str, t: int) -> str:
        values = sizes[tube, "auto"][:, t]
        return (f"{np.median(values):.3g} ({values.min():.3g}-{values.max():.3g})")

    for t in range(5):
        assert f"| {t + 1} | {cell('zonotope', t)} | {cell('ellipsoid', t)} |" in readme
    z, e = sizes["zonotope", "auto"][0], sizes["ellipsoid", "auto"][0]
    assert (f"Seed 0's are {z[2]:.3g} and {z[4]:.3g} (zonotope) and {e[2]:.3g} and "
            f"{e[4]:.3g} (ellipsoid) at T = 3 and 5") in readme
    gain = {tube: [100 * (1 - medians[tube, "min"][t] / medians[tube, "auto"][t])
                   for t in (2, 4)] for tube in ("zonotope", "ellipsoid")}
    assert (f"the zonotope {gain['zonotope'][0]:.1f} % smaller at T = 3 and "
            f"{gain['zonotope'][1]:.1f} % at T = 5, and the ellipsoid "
            f"{gain['ellipsoid'][0]:.1f} % and {gain['ellipsoid'][1]:.1f} %") in readme


def test_the_readme_noise_figures_are_the_recorded_setups() -> None:
    """The README's account of why the tube does not bound the cart-pole's noise: the
    zonotope's noise box against the ellipsoid's bounding box, the zonotope's first step
    from the origin with and without the noise of p = 0.99 (ranges over the six seeds),
    its first and second steps at p = 0.5, and the best margins of the noise sets alone,
    from ``cartpole_tube_sizes`` on the kept grid's setups."""
    from experiments.diagnostics.cartpole_tube_sizes import noise_fit_margin, set_size, \
        terminal_margins, tube

    root = Path(__file__).parents[2]
    run = _full_grid()
    readme = " ".join((root / "README.md").read_text().split())
    first, second = {}, {}
    for p in (0.0, 0.5, 0.99):
        rows = []
        for seed in range(6):
            centres, sets, terminal_set, noise = tube(run, seed, 2, "zonotope", "auto",
                                                      np.zeros(4), p)
            rows.append((set_size(sets[0], "zonotope"),
                         *terminal_margins(centres, sets, "zonotope", terminal_set)))
        first[p], second[p] = np.array(rows)[:, :2], np.array(rows)[:, 2]
        if p == 0.99:
            box = noise["noise_box"]
            _, _, _, ellipsoid = tube(run, 0, 1, "ellipsoid", "auto", np.zeros(4), p)
            hull = np.sqrt(np.diag(ellipsoid["noise_shape"]))
            assert (f"the box has half-widths {box[0]:.3f} (x, theta) and {box[1]:.3f} "
                    f"(velocities), {100 * (1 - box[0] / hull[0]):.0f} % narrower than the "
                    f"ellipsoid's bounding box ({hull[0]:.3f} and {hull[1]:.3f})") in readme
            assert box[2] == box[0] and box[3] == box[1]
            assert box[1] / box[0] == pytest.approx(2.5)
            fits = {"zonotope": noise_fit_margin(terminal_set, **noise),
                    "ellipsoid": noise_fit_margin(terminal_set, **ellipsoid)}
            assert f"at the best centre its margin is {fits['zonotope']:.3f}" in readme
            assert f"fits with a margin of {fits['ellipsoid']:.3f} at most" in readme
            assert fits["zonotope"] < 0 < fits["ellipsoid"]
    (size, margin), (quiet_size, quiet_margin) = first[0.99].T, first[0.0].T
    assert (f"a half-width of {size.min():.3f}-{size.max():.3f} "
            f"({quiet_size.min():.3f}-{quiet_size.max():.3f} without noise)") in readme
    assert (f"margin in the terminal set is {margin.min():.3f} to {margin.max():.3f} "
            f"({quiet_margin.min():.3f} to {quiet_margin.max():.3f} without noise)") in readme
    half, half_second = first[0.5][:, 1], second[0.5]
    assert (f"the zonotope's first step fits (same start, inputs and gains; margins "
            f"{half.min():.3f} to {half.max():.3f}) "
            f"but no second step does ({half_second.min():.3f} to "
            f"{half_second.max():.3f})") in readme
    assert margin.max() < 0 < quiet_margin.min()
    assert half.min() > 0 > half_second.max()


def test_the_pendulum_noise_figures_are_the_recorded_noise_runs() -> None:
    """experiments/README.md on dynamic exploration with the noise in the tube: the kept
    runs (p = 0.99, each tube) planned in every step at T = 1, 2 without a violation and
    in none at T = 3..5; the quoted gains, the safe-set check and the coverage range are
    theirs, and the gains without the noise are the guaranteed run's."""
    root = Path(__file__).parents[2]
    recorded = root / "experiments" / "recorded"
    text = " ".join((root / "experiments" / "README.md").read_text().split())
    gains, outside, shares = {}, [], []
    for tube in ("zonotope", "ellipsoid"):
        summary = json.loads((recorded / "pendulum-noise" / tube / "summary.json").read_text())
        config = (recorded / "pendulum-noise" / tube / "config.toml").read_text().splitlines()
        assert f'tube = "{tube}"' in config and "noise_probability = 0.99" in config
        assert summary["noise_probability"] == 0.99 and summary["noise_steps"] == 200
        for row in summary["rows"]:
            short = row["horizon"] <= 2
            assert row["violations"] == 0
            assert (row["n_plan"], row["n_backup"]) == ((200, 0) if short else (0, 200))
            if short:
                shares += row["coverage_share"]
        gains[tube] = [row["final_information_gain"] for row in summary["rows"]
                       if row["setting"] == "exploration" and row["horizon"] <= 2]
        check = summary["safe_set_noise"]
        assert check["left_constraints"] == 0 and not check["passed"]
        outside.append(check["ended_outside"])
        n_checked = check["n_checked"]
    quiet = _pendulum_gains(recorded / "pendulum-guaranteed", "dynamic", "exploration")[:2]
    assert (f"gained {gains['zonotope'][0]:.1f} and {gains['zonotope'][1]:.1f} at T = 1 and "
            f"2 with the zonotope's box, {gains['ellipsoid'][0]:.1f} and "
            f"{gains['ellipsoid'][1]:.1f} with the ellipsoid, against {quiet[0]:.1f} and "
            f"{quiet[1]:.1f} without the noise") in text
    assert f"{outside[0]} and {outside[1]} of {n_checked} sampled states do not" in text
    assert (f"held on {100 * min(shares):.1f}-{100 * max(shares):.0f} % of the visited "
            "transitions per output at T = 1 and 2") in text
    readme = " ".join((root / "README.md").read_text().split())
    assert ("dynamic exploration planned in every step at T = 1 and 2, with no violation, "
            "and in no step at T = 3 to 5, with either tube") in readme


def test_the_readme_calibration_table_is_the_recorded_calibration() -> None:
    """The README's held-out log densities per rule are the kept rows' means over six
    seeds; the rule they pick is the default floor; the clamp loses to it on every seed,
    near the data and over the safe set; the kept table is what ``--from-json`` prints."""
    from experiments.diagnostics import gp_calibration as calibration
    from safempc.models.gp_data import LENGTHSCALE_FLOOR

    root = Path(__file__).parents[2]
    recorded = root / "experiments" / "recorded" / "gp-calibration"
    rows = json.loads((recorded / "calibration.json").read_text())
    assert calibration.best_rule(rows) == f"floor {LENGTHSCALE_FLOOR:g}"

    def mean(plant: str, rule: str) -> str:
        chosen = [r for r in rows if (r["plant"], r["rule"]) == (plant, rule)]
        assert sorted(r["seed"] for r in chosen) == list(range(6))
        return f"{np.mean([r['ll_near'] + r['ll_safe'] for r in chosen]):.3f}"

    readme = (root / "README.md").read_text()
    for label, rule in (("no bound", "none"), ("floor 1", "floor 1"), ("floor 2", "floor 2"),
                        ("floor 4", "floor 4")):
        assert f"| {label} | {mean('pendulum', rule)} | {mean('cartpole', rule)} |" in readme
    assert f"| clamp at 1 after the fit | - | {mean('cartpole', 'clamp 1')} |" in readme
    cartpole_means = {r["rule"]: float(mean("cartpole", r["rule"])) for r in rows
                      if r["plant"] == "cartpole"}
    assert min(cartpole_means, key=cartpole_means.get) == "clamp 1"   # below every rule
    by = {(r["plant"], r["rule"], r["seed"]): r for r in rows}
    for seed in range(6):
        floor, clamp = by["cartpole", "floor 2", seed], by["cartpole", "clamp 1", seed]
        assert floor["ll_near"] > clamp["ll_near"] and floor["ll_safe"] > clamp["ll_safe"]
    kept = (recorded / "table.md").read_text().strip()
    assert kept == (calibration.table(rows).strip()
                    + "\nbest held-out log likelihood (near + safe): floor 2")
