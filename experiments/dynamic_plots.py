"""The figures of dynamic exploration (:mod:`experiments.dynamic_exploration`)."""

from __future__ import annotations

from typing import Any, Sequence

import matplotlib.pyplot as plt
import numpy as np

from experiments.plots import safe_polygon
from experiments.results import RunDir
from experiments.units import find_unit, group_units

__all__ = ["gains", "information_gain", "phase_plane", "final_gains", "EARLY_STEP"]

#: The step of dynamic exploration's inner bar (the source's early reading).
EARLY_STEP = 50


def gains(run: RunDir, units: Sequence[dict[str, Any]], setting: str) -> np.ndarray:
    """The information gains of ``setting``, shape (n_horizons, n_seeds, n_steps + 1)."""
    of_setting = [u for u in units if u["setting"] == setting]
    return np.array([[run.load_unit(u["key"])["information_gain"] for u in members]
                     for members in group_units(of_setting, "horizon").values()])


def information_gain(run: RunDir, config: Any, units: Sequence[dict[str, Any]]
                     ) -> tuple[Any, str]:
    """Bars of the gain after the last step (and, in a run longer than
    :data:`EARLY_STEP` steps, after that step), per T and setting; means over seeds."""
    horizons, settings = config.horizons, config.settings
    fig, ax = plt.subplots(figsize=(7, 4))
    width = 0.8 / len(settings)
    colours = {"exploration": ("tab:blue", "lightsteelblue"),
               "performance": ("tab:orange", "navajowhite")}
    for i, setting in enumerate(settings):
        mean = gains(run, units, setting).mean(axis=1)
        steps = mean.shape[1] - 1
        x = np.arange(len(horizons)) + (i - (len(settings) - 1) / 2) * width
        dark, light = colours[setting]
        early = steps > EARLY_STEP   # a run of at most 50 steps has one bar: its last
        ax.bar(x, mean[:, -1], width, color=light if early else dark,
               label=f"{setting}: after {steps}")
        if early:
            ax.bar(x, mean[:, EARLY_STEP], width * 0.6, color=dark,
                   label=f"{setting}: after {EARLY_STEP}")
    ax.set_xticks(np.arange(len(horizons)), [f"T={T}" for T in horizons])
    ax.set_ylabel("information gain [nats]")
    ax.set_title("Dynamic exploration")
    ax.legend(fontsize=7)
    return fig, "dynamic_information_gain"


def phase_plane(run: RunDir, config: Any, units: Sequence[dict[str, Any]]
                ) -> tuple[Any, str]:
    """The first seed's closed loops in the (theta, theta') plane, a panel per setting."""
    settings, seed = config.settings, config.seeds[0]
    fig, axes = plt.subplots(1, len(settings), figsize=(5 * len(settings), 4), squeeze=False)
    for ax, setting in zip(axes[0], settings):
        for j, T in enumerate(config.horizons):
            u = run.load_unit(find_unit(units, setting=setting, horizon=T, seed=seed)["key"])
            if j == 0:
                safe_polygon(ax, u["safe_set_H"], u["safe_set_h"])
            ax.plot(u["states"][:, 0], u["states"][:, 1], ".-", lw=0.6, ms=2, label=f"T={T}")
        ax.set_title(f"{setting}: closed loop (seed {seed})")
        ax.set_xlabel(r"$\theta$ [rad]")
        ax.set_ylabel(r"$\dot\theta$ [rad/s]")
        ax.legend(fontsize=7)
    return fig, "dynamic_phase_plane"


def final_gains(ax: Any, run: RunDir, config: Any, units: Sequence[dict[str, Any]],
                label: str) -> None:
    """The gain after the last step against T, a curve per setting (the overlay)."""
    for setting in config.settings:
        final = gains(run, units, setting).mean(axis=1)[:, -1]
        ax.plot(config.horizons, final, "o-", label=f"{label} {setting}")
    ax.set_xlabel("T")
    ax.set_ylabel("final information gain [nats]")
