"""The cart-pole tube-growth diagnostic on a quick run."""

from __future__ import annotations

import numpy as np

import safempc as sm
from experiments import cartpole_episodes
from experiments.diagnostics import cartpole_tube_growth as diagnostic
from experiments.learning import initial_gp, lipschitz_from
from experiments.results import RunDir, load_npz
from experiments.runner import load_config


def test_tube_growth_matches_an_independent_evaluation(quick_run, capsys) -> None:
    """Semi-axes and terminal margins of the k = 0 tube against the predictor's tube and
    the half-space margins ``(h_i - a_i^T p - sqrt(a_i^T Q a_i)) / ||a_i||`` of the safe
    set (distances: the polytopes normalise their rows), computed here; each horizon's
    margin is that of its own prefix."""
    run = RunDir(quick_run("cartpole"))
    steps, terminal = diagnostic.tube_growth(run, 0, 3, np.zeros(4))
    assert len(steps) == len(terminal) == 3
    assert all(np.isnan(steps[0][name]) for name in diagnostic.TERMS)
    for row in steps[1:]:
        assert all(np.isfinite(row[name]) and row[name] >= 0 for name in diagnostic.TERMS)
        assert row["confidence"] > 0 and row["std_lipschitz"] > 0

    _, config = load_config(run)
    setup = load_npz(run.setup_path(0))
    plant = sm.CartPole()
    gp = initial_gp(setup, config, input_map=cartpole_episodes.INPUT_MAP)
    predictor = sm.EllipsoidalPredictor(plant.prior(), gp, lipschitz_from(setup),
                                        config.beta)
    gains = np.repeat(sm.default_gain(plant.prior(), sm.LQRBackup.for_plant(plant))[None],
                      3, 0)
    centres, shapes = predictor.predict(np.zeros(4), np.zeros((1, 3)), gains)
    H, h = plant.safe_set
    norms = np.linalg.norm(H, axis=1)
    for t in range(3):
        Q = shapes[t]
        assert steps[t]["semi_axis"] == np.sqrt(np.linalg.eigvalsh(Q).max())
        margin = (h - H @ centres[:, t] - np.sqrt(np.einsum("ij,jk,ik->i", H, Q, H))) / norms
        np.testing.assert_allclose(terminal[t], margin.min(), rtol=1e-9, atol=1e-12)


def test_tube_growth_prints_one_row_per_step(quick_run, capsys) -> None:
    assert diagnostic.main([str(quick_run("cartpole")), "--horizon", "2"]) == 0
    lines = capsys.readouterr().out.splitlines()
    rows = [line.split() for line in lines if line.strip()[:1].isdigit()]
    assert [row[0] for row in rows] == ["1", "2"] and all(len(row) == 7 for row in rows)
    assert "safe set half-widths" in lines[-1]
