"""The figures of static exploration (:mod:`experiments.static_exploration`)."""

from __future__ import annotations

from typing import Any, Sequence

import matplotlib.pyplot as plt
import numpy as np

from experiments.plots import safe_polygon
from experiments.results import RunDir, load_npz
from experiments.units import find_unit, group_units

__all__ = ["samples", "information_gain", "curves"]


def samples(run: RunDir, config: Any, units: Sequence[dict[str, Any]]) -> tuple[Any, str]:
    """The first seed's samples in the (theta, theta') plane with X_safe, a panel per T."""
    horizons, seed = config.horizons, config.seeds[0]
    fig, axes = plt.subplots(1, len(horizons), figsize=(3.4 * len(horizons), 3.4),
                             sharex=True, sharey=True, squeeze=False)
    setup = load_npz(run.setup_path(seed))
    for ax, T in zip(axes[0], horizons):
        u = run.load_unit(find_unit(units, horizon=T, seed=seed)["key"])
        safe_polygon(ax, u["safe_set_H"], u["safe_set_h"])
        ax.plot(setup["Z0"][:, 0], setup["Z0"][:, 1], ".", color="0.5", ms=3,
                label="initial data")
        x0 = u["x0"][u["sampled"]]
        ax.scatter(x0[:, 0], x0[:, 1], c=np.flatnonzero(u["sampled"]), cmap="viridis", s=9,
                   label="samples")
        ax.set_title(f"T = {T} ({len(x0)} samples)")
        ax.set_xlabel(r"$\theta$ [rad]")
    axes[0, 0].set_ylabel(r"$\dot\theta$ [rad/s]")
    axes[0, 0].legend(fontsize=7, loc="upper left")
    return fig, "static_samples"


def curves(ax: Any, run: RunDir, config: Any, units: Sequence[dict[str, Any]],
           label: str = "") -> None:
    """The information gain per iteration, a curve per T (mean over seeds, with their
    range)."""
    for (T,), members in group_units(units, "horizon").items():
        gains = np.array([run.load_unit(u["key"])["information_gain"] for u in members])
        n = np.arange(gains.shape[1])
        line, = ax.plot(n, gains.mean(0), label=f"{label} T={T}".strip())
        if gains.shape[0] > 1:
            ax.fill_between(n, gains.min(0), gains.max(0), color=line.get_color(), alpha=0.2)
    ax.set_xlabel("iteration")
    ax.set_ylabel("information gain [nats]")


def information_gain(run: RunDir, config: Any, units: Sequence[dict[str, Any]]
                     ) -> tuple[Any, str]:
    """:func:`curves` as a figure of its own."""
    fig, ax = plt.subplots(figsize=(6, 4))
    curves(ax, run, config, units)
    ax.set_title("Static exploration")
    ax.legend(fontsize=8)
    return fig, "static_information_gain"
