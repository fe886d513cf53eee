"""The diagnostics on quick runs: the cart-pole's tube growth and sizes, plan shares,
the calibration's rule, the pendulum's tube with the noise inside."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

import safempc as sm
from experiments import cartpole_episodes
from experiments.diagnostics import cartpole_plan_shares as plan_shares
from experiments.diagnostics import cartpole_tube_growth as diagnostic
from experiments.learning import initial_gp, lipschitz_from
from experiments.registry import load_config
from experiments.results import RunDir, load_npz


def test_tube_growth_matches_an_independent_evaluation(quick_run) -> None:
    """Against a predictor built here: each step's semi-axis and remainder terms (those of
    the step that leads to it), and each horizon's terminal margin from its own rollout
    of that length, as ``(h_i - a_i^T p - sqrt(a_i^T Q a_i)) / ||a_i||`` (the polytopes
    normalise their rows)."""
    run = RunDir(quick_run("cartpole"))
    horizon = 3
    steps, terminal = diagnostic.tube_growth(run, 0, horizon, np.zeros(4))
    assert len(steps) == len(terminal) == horizon
    assert all(np.isnan(steps[0][name]) for name in diagnostic.TERMS)

    _, config = load_config(run)
    setup = load_npz(run.setup_path(0))
    plant = sm.CartPole()
    gp = initial_gp(setup, config, input_map=cartpole_episodes.INPUT_MAP)
    # the run's tube bounds the plant's noise (the config's noise bound)
    bound = cartpole_episodes.noise_bound(config, plant)
    predictor = sm.EllipsoidalPredictor(plant.prior(), gp, lipschitz_from(setup),
                                        config.beta,
                                        noise_shape=None if bound is None else bound.shape)
    gain = sm.default_gain(plant.prior(), sm.LQRBackup.for_plant(plant))
    terminal_set = cartpole_episodes.safe_set(config)   # the run's terminal set
    H, h = terminal_set.H, terminal_set.h
    norms = np.linalg.norm(H, axis=1)
    for T in range(1, horizon + 1):
        centres, shapes = predictor.predict(np.zeros(4), np.zeros((1, T)),
                                            np.repeat(gain[None], T, 0))
        p, Q = centres[:, -1], shapes[-1]
        row = steps[T - 1]
        np.testing.assert_allclose(row["semi_axis"], np.sqrt(np.linalg.eigvalsh(Q).max()),
                                   rtol=1e-9)
        margin = (h - H @ p - np.sqrt(np.einsum("ij,jk,ik->i", H, Q, H))) / norms
        np.testing.assert_allclose(terminal[T - 1], margin.min(), rtol=1e-9, atol=1e-12)
        if T > 1:
            terms = predictor.remainder_terms(centres[:, -2], shapes[-2], gain, [0.0])
            for name in diagnostic.TERMS:
                np.testing.assert_allclose(row[name], terms[name].max(), rtol=1e-9)
            assert row["confidence"] > 0 and row["std_lipschitz"] > 0


def test_tube_growth_prints_one_row_per_step(quick_run, capsys) -> None:
    assert diagnostic.main([str(quick_run("cartpole")), "--horizon", "2"]) == 0
    lines = capsys.readouterr().out.splitlines()
    rows = [line.split() for line in lines if line.strip()[:1].isdigit()]
    assert [row[0] for row in rows] == ["1", "2"] and all(len(row) == 7 for row in rows)
    assert lines[-1].startswith("x0 lies ") and "inside the safe set" in lines[-1]


def test_tube_growth_rejects_what_is_not_a_cartpole_run(quick_run, tmp_path,
                                                        capsys) -> None:
    for path, message in ((tmp_path, "is not a run or sweep directory"),
                          (quick_run("dynamic"), "holds no cart-pole run")):
        with pytest.raises(SystemExit) as stop:
            diagnostic.main([str(path)])
        assert stop.value.code == 2 and message in capsys.readouterr().err
    with pytest.raises(SystemExit):
        diagnostic.main([str(quick_run("cartpole")), "--state", "0,0"])
    assert "--state needs 4 values" in capsys.readouterr().err


def test_calibration_picks_the_rule_with_the_best_mean_held_out_likelihood() -> None:
    """best_rule averages near + safe over seeds per plant, then over the plants, and
    only among rules run on every plant; the table has a row per plant and rule."""
    from experiments.diagnostics import gp_calibration as calibration

    def row(plant: str, rule: str, seed: int, near: float, safe: float) -> dict:
        return {"plant": plant, "rule": rule, "seed": seed, "ll_near": near,
                "ll_safe": safe, "ll_region": 0.0, "coverage_near": [1.0, 0.5],
                "coverage_safe": [1.0, 1.0], "min_ls_over_spacing": 1.0}

    rows = [row("a", "none", 0, 1.0, 1.0), row("a", "none", 1, 1.0, 1.0),
            row("a", "floor 1", 0, 3.0, 0.0), row("a", "floor 1", 1, 0.0, 0.0),
            row("b", "none", 0, 0.0, 0.0), row("b", "floor 1", 0, 1.0, 0.0),
            row("a", "clamp 1", 0, 9.0, 9.0)]   # not run on plant b: not a candidate
    # none: (2 + 0) / 2 = 1.0; floor 1: (1.5 + 1) / 2 = 1.25
    assert calibration.best_rule(rows) == "floor 1"
    table = calibration.table(rows)
    assert len(table.splitlines()) == 2 + 5
    assert "| a | none | 1.000 | 1.000 | 2.000 |" in table
    assert "0.500 / 0.500" in table


def test_plan_shares_count_steps_by_where_they_start() -> None:
    """Known answer on the unit square: the last state of an episode has no step, and a
    state on the boundary counts as inside."""
    square = sm.Polytope.from_box([0.0, 0.0], [1.0, 1.0])
    states = np.array([[[0.5, 0.5], [2.0, 0.5], [1.0, 1.0], [9.0, 9.0]]])  # 1 episode
    feasible = np.array([[True, True, False]])
    counts = plan_shares.plan_shares(states, feasible, square)
    assert counts.tolist() == [1, 2, 1, 1]   # inside: 2 steps, 1 planned; outside: 1, 1


def test_plan_shares_print_one_row_per_safempc_controller(quick_run, capsys) -> None:
    run = quick_run("cartpole")
    capsys.readouterr()
    assert plan_shares.main([str(run)]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert len(lines) == 1 + len(_safempc_groups(run))
    m = load_npz(RunDir(run).path / "metrics.npz")
    planned = sum(int(m[k].sum()) for k in m if k.endswith("/n_plan") and "safempc" in k)
    steps = sum(m[k].size for k in m if k.endswith("/feasible") and "safempc" in k)
    assert lines[1].split()[-1] == f"{planned / steps:.0%}"
    # the units come with their run's own terminal set (the default: the scaled one)
    shipped = sm.Polytope(*sm.CartPole().safe_set)
    units = list(plan_shares.finished_safempc_units([run]))
    assert len(units) == len(_safempc_groups(run)) == 1       # the quick run: one unit
    for terminal, unit, _ in units:
        assert unit["controller"] == "safempc"
        np.testing.assert_allclose(terminal.h, 0.8 * shipped.h, rtol=1e-12)


def test_plan_shares_per_seed_count_each_episode(quick_run, capsys) -> None:
    """One line per finished SafeMPC unit, its per-episode counts those of the unit's own
    ``feasible`` flags (and of its ``n_plan``: a new plan is what a step applied)."""
    run = quick_run("cartpole")
    capsys.readouterr()
    assert plan_shares.main(["--per-seed", str(run)]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    units = list(plan_shares.finished_safempc_units([run]))
    assert len(lines) == 1 + len(units)
    for line, (_, unit, metrics) in zip(lines[1:], units):
        fields = line.split()
        assert [int(v) for v in fields[:3]] == [unit["horizon"], unit["perf_horizon"],
                                                unit["seed"]]
        counts = [int(v) for v in fields[3:-3]]
        assert counts == metrics["feasible"].sum(axis=1).tolist()
        assert counts == metrics["n_plan"].tolist()
        assert fields[-1] == f"{metrics['feasible'].shape[1]})"


def _line(rate: float, noise: float) -> sm.Plant:
    """``dx/dt = rate``: ``x+ = x + rate / 10`` per step, plus ``noise`` std."""
    return sm.Plant.from_ode(lambda x, u: [rate + 0.0 * u[0]], n_x=1, n_u=1, dt=0.1,
                             input_lower=[-1.0], input_upper=[1.0], noise_std=[noise])


def _explain(plant, states, feasible, horizon, samples=10):
    from experiments.diagnostics import cartpole_failures as failures

    X = sm.Polytope(np.array([[1.0]]), np.array([1.0]), bounded=False)   # x <= 1
    safe = sm.Polytope.from_box([-0.5], [0.5])
    return failures.explain_failure(plant, np.zeros_like, safe, X,
                                    np.asarray(states, float)[:, None],
                                    np.asarray(feasible, bool), horizon,
                                    np.random.default_rng(0), samples)


def test_failure_causes_follow_their_rules_on_known_cases() -> None:
    drift = _line(2.0, 0.0)                                   # + 0.2 per step
    # no verified plan before the first state outside X (index 2)
    assert _explain(drift, [0.0, 0.5, 1.1, 1.3], [False, False, True], 1).cause == "no plan"
    # plan at step 1 with T = 2 ends at step 3; the violation at step 3 is inside it
    cause = _explain(drift, [0.0, 0.5, 0.9, 1.2, 1.4], [False, True, False, False], 2)
    assert (cause.cause, cause.first_violation, cause.last_plan) == ("inside the plan", 3, 1)
    # plan at 0 with T = 1 ends at x_1 = 0.4; the drifting backup reaches 0.4 + 5 * 0.2
    states = [0.0, 0.4, 0.6, 0.8, 1.0, 1.2, 1.4]
    failure = _explain(drift, states, [True] + [False] * 5, 1)
    assert failure.cause == "backup without noise"
    np.testing.assert_allclose(failure.backup_margin, 1.0 - 1.4, atol=1e-9)
    np.testing.assert_allclose(failure.end_margin, 0.5 - 0.4, atol=1e-12)
    # a plant at rest: the backup keeps x_1 = 0.4 without noise, the noise takes it out
    failure = _explain(_line(0.0, 0.5), [0.0, 0.4, 1.3], [True, False], 1, samples=2000)
    assert failure.cause == "noise after the plan"
    np.testing.assert_allclose(failure.backup_margin, 1.0 - 0.4, atol=1e-12)
    assert 0.05 < failure.noise_exit_share < 0.2      # P(0.5 w > 0.6) = 0.115


def _safempc_groups(run) -> set[tuple[int, int]]:
    _, config = load_config(RunDir(run))
    return {(u["horizon"], u["perf_horizon"]) for u in cartpole_episodes.units(config)
            if u["controller"] == "safempc"}


def test_failures_print_one_row_per_safempc_controller(quick_run, capsys) -> None:
    from experiments.diagnostics import cartpole_failures as failures

    run = quick_run("cartpole")
    capsys.readouterr()
    assert failures.main([str(run), "--samples", "20"]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert len(lines) == 1 + len(_safempc_groups(run))


def test_failures_count_and_list_a_failed_episode(monkeypatch, capsys) -> None:
    """A unit whose first episode leaves x <= 3 at state 6 after a plan at step 0 (T = 1)
    that ended at the origin: one failure of two episodes, noise after the plan, listed."""
    from experiments.diagnostics import cartpole_failures as failures

    states = np.zeros((2, 11, 4))
    states[0, 6:, 0] = 3.5
    feasible = np.zeros((2, 10), bool)
    feasible[:, 0] = True
    unit = {"key": "safempc-T1-H0-s0", "horizon": 1, "perf_horizon": 0}
    metrics = {"states": states, "feasible": feasible, "failure": np.array([True, False])}
    terminal = cartpole_episodes.safe_set(cartpole_episodes.Config())
    monkeypatch.setattr(failures, "finished_safempc_units",
                        lambda runs: iter([(terminal, unit, metrics)]))
    assert failures.main(["unused", "--samples", "50", "--list"]) == 0
    listed, header, row = capsys.readouterr().out.strip().splitlines()
    assert listed.startswith("safempc-T1-H0-s0 episode 1: noise after the plan; first "
                             "violation at state 6, last plan at step 0")
    assert header.startswith("T  H") and row.split()[:7] == ["1", "0", "1/2", "0", "0",
                                                            "0", "1"]


def test_tube_sizes_match_an_independent_evaluation(quick_run) -> None:
    """Against predictors built here from the run's setup (the GP wrapped with its
    guaranteed constants, the run's beta and noise bound, the LQR gain at every step): the
    zonotope's largest interval-hull half-width and the ellipsoid's largest semi-axis per
    step, for both weightings; from a point both weightings agree after step 1 (no reach,
    so no mean remainder), and the exact minimum is never larger there."""
    from experiments.diagnostics import cartpole_tube_sizes as sizes

    run = RunDir(quick_run("cartpole"))
    horizon, state = 3, np.array([0.1, 0.0, 0.02, 0.0])
    _, config = load_config(run)
    setup = load_npz(run.setup_path(0))
    plant = sm.CartPole()
    model = sm.GuaranteedResidual(initial_gp(setup, config,
                                             input_map=cartpole_episodes.INPUT_MAP))
    bound = cartpole_episodes.noise_bound(config, plant)
    gain = sm.default_gain(plant.prior(), sm.LQRBackup.for_plant(plant))
    gains = np.repeat(gain[None], horizon, 0)
    found = {}
    for tube, cls in (("zonotope", sm.ZonotopePredictor),
                      ("ellipsoid", sm.EllipsoidalPredictor)):
        for weights in ("auto", "min"):
            predictor = cls(plant.prior(), model, model.terms(), config.beta,
                            weights=weights, **({} if bound is None else bound.for_tube(tube)))
            _, sets = predictor.predict(state, np.zeros((1, horizon)), gains)
            expected = [float(np.max(np.sum(np.abs(s), axis=1))) if tube == "zonotope"
                        else float(np.sqrt(np.linalg.eigvalsh(s).max())) for s in sets]
            found[tube, weights] = sizes.tube_sizes(run, 0, horizon, tube, weights, state)
            np.testing.assert_allclose(found[tube, weights], expected, rtol=1e-9)
            if weights == "auto":
                centres, sets, terminal_set, _ = sizes.tube(run, 0, horizon, tube, weights,
                                                            state)
                margins = sizes.terminal_margins(centres, sets, tube, terminal_set)
                if tube == "zonotope":   # exact: the support in each face's normal
                    expected_margins = [min(terminal_set.h - terminal_set.H @ centres[:, t]
                                            - np.abs(terminal_set.H @ G).sum(axis=1))
                                        for t, G in enumerate(sets)]
                else:                    # the ellipsoid's: sqrt(a^T Q a) per face
                    expected_margins = [min(terminal_set.h - terminal_set.H @ centres[:, t]
                                            - np.sqrt(np.einsum("fi,ij,fj->f",
                                                                terminal_set.H, Q,
                                                                terminal_set.H)))
                                        for t, Q in enumerate(sets)]
                np.testing.assert_allclose(margins, expected_margins, rtol=1e-9, atol=1e-12)
                scaled = cartpole_episodes.safe_set(config)   # the run's, scaled
                np.testing.assert_allclose(terminal_set.H, scaled.H, rtol=1e-12)
                np.testing.assert_allclose(terminal_set.h, scaled.h, rtol=1e-12)
        assert found[tube, "auto"][0] == pytest.approx(found[tube, "min"][0], rel=1e-12)
        assert found[tube, "min"][1] <= found[tube, "auto"][1] * (1 + 1e-12)
        assert all(np.diff(found[tube, "auto"]) > 0)   # the tube grows from a point


def test_tube_sizes_print_a_row_per_seed_and_reject_bad_input(quick_run, capsys) -> None:
    from experiments.diagnostics import cartpole_tube_sizes as sizes

    run = str(quick_run("cartpole"))
    assert sizes.main([run, "--seeds", "0", "--horizon", "2", "--tubes", "zonotope",
                       "--weights", "auto,min"]) == 0
    lines = capsys.readouterr().out.splitlines()
    rows = [line.split() for line in lines if line.split()[:1] in (["0"], ["median"])]
    assert len(rows) == 4 and all(len(row) == 3 for row in rows)
    assert all(len(cell.split("/")) == 2 for row in rows for cell in row[1:])
    assert "zonotope, weights=min" in lines and "zonotope: noise in the tube: none" in lines
    state = np.array([0.1, 0.0, 0.02, 0.0])
    noise_free = sizes.tube_sizes(RunDir(quick_run("cartpole")), 0, 2, "zonotope", "auto", state)
    noisy = sizes.tube_sizes(RunDir(quick_run("cartpole")), 0, 2, "zonotope", "auto", state, 0.9)
    assert all(b > a for a, b in zip(noise_free, noisy))   # the noise only widens the tube
    assert sizes.main([run, "--seeds", "0", "--horizon", "1", "--tubes", "zonotope,ellipsoid",
                       "--noise-probability", "0.9"]) == 0
    # the zonotope adds the bound's box, the ellipsoid its ellipsoid (a wider bounding box)
    _, config = load_config(RunDir(quick_run("cartpole")))
    bound = dataclasses.replace(config, noise_probability=0.9).noise_bound(
        sm.CartPole(), config.episode_length)
    out = capsys.readouterr().out
    assert ("zonotope: noise in the tube: the box with half-widths "
            + ", ".join(f"{v:.4g}" for v in bound.box)) in out
    assert ("ellipsoid: noise in the tube: the ellipsoid whose bounding box has half-widths "
            + ", ".join(f"{v:.4g}" for v in np.sqrt(np.diag(bound.shape)))) in out
    for argv, message in (([run, "--tubes", "box"], "--tubes takes values"),
                          ([run, "--weights", "best"], "--weights takes values"),
                          ([run, "--state", "0,0"], "--state needs 4 values"),
                          ([run, "--noise-probability", "1"], "must lie in [0, 1)"),
                          ([str(quick_run("dynamic"))], "is not a cart-pole run")):
        with pytest.raises(SystemExit) as stop:
            sizes.main(argv)
        assert stop.value.code == 2 and message in capsys.readouterr().err


def test_noise_fit_margin_is_the_known_optimum_and_bounds_every_tube_set(quick_run) -> None:
    """On {x + y <= 1, x >= -1, y >= -1} (unit normals, as Polytope keeps them) with
    W = diag(0.25, 0.04) the best margin equalises the three faces: the spreads along
    (1, 1) are 0.7 (the noise box) or sqrt(0.29) (the ellipsoid), 0.5 and 0.2 along the
    axes, and adding the faces (the first times sqrt 2) gives (3 - 0.7 - 0.5 - 0.2) /
    (2 + sqrt 2) or (3 - sqrt(0.29) - 0.7) / (2 + sqrt 2); no sampled centre beats it. On a
    run, no set of the noisy tube has a larger margin than the noise set alone."""
    from experiments.diagnostics import cartpole_tube_sizes as sizes

    triangle = sm.Polytope(np.array([[1.0, 1.0], [-1.0, 0.0], [0.0, -1.0]]), np.ones(3))
    W = np.diag([0.25, 0.04])
    box = sizes.noise_fit_margin(triangle, noise_box=np.sqrt(np.diag(W)))
    ellipse = sizes.noise_fit_margin(triangle, noise_shape=W)
    assert box == pytest.approx((3 - 1.4) / (2 + np.sqrt(2)), abs=1e-9)
    assert ellipse == pytest.approx((3 - np.sqrt(0.29) - 0.7) / (2 + np.sqrt(2)), abs=1e-9)
    with pytest.raises(ValueError, match="exactly one"):
        sizes.noise_fit_margin(triangle)
    with pytest.raises(ValueError, match="exactly one"):
        sizes.noise_fit_margin(triangle, noise_shape=W, noise_box=np.ones(2))
    centres = np.random.default_rng(0).uniform(-1, 1, (2000, 2))
    spread = np.abs(triangle.H) @ np.sqrt(np.diag(W))
    assert np.max(np.min(triangle.h - centres @ triangle.H.T - spread, axis=1)) <= box
    run = RunDir(quick_run("cartpole"))
    state = np.array([0.1, 0.0, 0.02, 0.0])
    for tube in ("zonotope", "ellipsoid"):
        centres, sets, terminal_set, noise = sizes.tube(run, 0, 3, tube, "auto", state, 0.5)
        assert list(noise) == ["noise_box" if tube == "zonotope" else "noise_shape"]
        fit = sizes.noise_fit_margin(terminal_set, **noise)
        margins = sizes.terminal_margins(centres, sets, tube, terminal_set)
        assert max(margins) <= fit + 1e-12


def test_pendulum_noise_tube_matches_an_independent_evaluation(quick_run, capsys) -> None:
    """Without noise the tube is the run's own predictor's; with it, the predictor built
    here with the config's noise bound; the noise only widens the tube and narrows the
    margins; bad input is named."""
    from experiments.diagnostics import pendulum_noise_tube as noise_tube
    from experiments.learning import tube_model

    run = RunDir(quick_run("dynamic"))
    _, config = load_config(run)
    setup = load_npz(run.setup_path(config.seeds[0]))
    plant = sm.InvertedPendulum()
    gain = sm.default_gain(plant.prior(), sm.LQRBackup.for_plant(plant))
    safe_set = sm.Polytope(*plant.safe_set)
    found = {}
    for p in (0.0, 0.99):
        model, constants = tube_model(config, initial_gp(setup, config), setup)
        bound = dataclasses.replace(config, noise_probability=p).noise_bound(
            plant, config.iterations)
        predictor = sm.EllipsoidalPredictor(plant.prior(), model, constants, config.beta,
                                            noise_shape=None if bound is None else bound.shape)
        centres, shapes = predictor.predict(np.zeros(2), np.zeros((1, 3)),
                                            np.repeat(gain[None], 3, 0))
        found[p] = noise_tube.noisy_tube(run, p, 3, np.zeros(2))
        semi_axes, margins, noise = found[p]
        np.testing.assert_allclose(semi_axes, [np.sqrt(np.linalg.eigvalsh(Q).max())
                                               for Q in shapes], rtol=1e-9)
        np.testing.assert_allclose(margins, [safe_set.ellipsoid_margins(
            centres[:, t], shapes[t]).min() for t in range(3)], rtol=1e-9, atol=1e-12)
        assert (noise == 0.0) == (p == 0.0)
    assert all(a > b for a, b in zip(found[0.99][0], found[0.0][0]))
    assert all(a < b for a, b in zip(found[0.99][1], found[0.0][1]))
    capsys.readouterr()
    assert noise_tube.main([str(run.path), "--horizon", "2"]) == 0
    assert len(capsys.readouterr().out.strip().splitlines()) == 2 + 2
    for argv, message in (([str(run.path), "--probabilities", "1"], "must lie in [0, 1)"),
                          ([str(run.path), "--state", "0"], "--state needs 2 values"),
                          ([str(quick_run("cartpole"))], "is not a dynamic-exploration run")):
        with pytest.raises(SystemExit) as stop:
            noise_tube.main(argv)
        assert stop.value.code == 2 and message in capsys.readouterr().err
