"""The plot sub-command and the parallel sweep."""

from __future__ import annotations

import csv
import json
from pathlib import Path

from experiments.cli import main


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


def test_sweep_runs_the_grid_in_two_workers(tmp_path: Path) -> None:
    code = main(["sweep", "static", "--quick", "--horizons", "1,2", "--seeds", "0,1",
                 "--iterations", "2", "--grid", "restarts=1,2", "--workers", "2",
                 "--out", str(tmp_path), "--quiet"])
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
