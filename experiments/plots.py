"""Plots of finished runs (PNG, matplotlib's Agg backend, no display).

:func:`plot_run` draws one run's figures (its experiment's ``PLOTS``) next to its results;
:func:`overlay` draws the curves of several runs of one experiment into common figures
(its experiment's ``overlay``). The drawers live beside their experiments
(:mod:`experiments.static_plots`, :mod:`experiments.dynamic_plots`,
:mod:`experiments.cartpole_plots`).
"""

from __future__ import annotations

import io
import json
from pathlib import Path
from typing import Any, Sequence

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

import safempc as sm  # noqa: E402
from experiments.registry import load_config  # noqa: E402
from experiments.results import RunDir, atomic_write_bytes  # noqa: E402

__all__ = ["plot_run", "overlay", "describe", "safe_polygon"]

_DPI = 110


def plot_run(run: RunDir) -> list[Path]:
    """Draw the figures of a run into its directory; returns their paths.

    A cart-pole run may be unfinished: the figures then show the controllers whose
    seeds have all finished and say so in their titles. Static and dynamic runs must be
    complete."""
    experiment, config = load_config(run)
    units = experiment.units(config)
    paths = []
    for draw in experiment.PLOTS:
        fig, name = draw(run, config, units)
        paths.append(_save(fig, run.file(f"{name}.png")))
    return paths


def overlay(runs: Sequence[RunDir], out: str | Path) -> list[Path]:
    """Overlay the main curve of several runs (grouped by experiment) into ``out``.

    An experiment with a single run among ``runs`` gets no overlay: its own figures
    (:func:`plot_run`) show the same curves."""
    out = Path(out)
    groups: dict[str, list[RunDir]] = {}
    for run in runs:
        groups.setdefault(run.meta["experiment"], []).append(run)
    paths = []
    for kind, members in groups.items():
        if len(members) < 2:
            continue
        out.mkdir(parents=True, exist_ok=True)
        fig, ax = plt.subplots(figsize=(7, 4.5))
        for run in members:
            experiment, config = load_config(run)
            experiment.overlay(ax, run, config, experiment.units(config), run.path.name)
        ax.legend(fontsize=7)
        paths.append(_save(fig, out / f"overlay-{kind}.png"))
    return paths


def _save(fig: Any, path: Path) -> Path:
    fig.tight_layout()
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=_DPI)
    plt.close(fig)
    return atomic_write_bytes(path, buffer.getvalue())


def safe_polygon(ax: Any, H: np.ndarray, h: np.ndarray) -> None:
    """The safe polytope ``{x : H x <= h}`` (2-D), filled and labelled."""
    sm.plot_polytope(ax, sm.Polytope(H, h), fill_alpha=0.15, color="tab:red", lw=1.2,
                     label=r"$X_{safe}$")


def describe(run: RunDir) -> str:
    """One line per summary row of a run (for the command line)."""
    summary = json.loads(run.file("summary.json").read_text())
    return "\n".join(json.dumps(row) for row in summary.get("rows", []))
