"""The figures of the cart-pole episodes (:mod:`experiments.cartpole_episodes`).

A controller is one (kind, horizon, performance horizon) with a unit per seed, as
:func:`controllers` groups the experiment's units; a run still in progress draws the
controllers whose seeds have all finished.
"""

from __future__ import annotations

import math
from typing import Any, Sequence

import matplotlib.pyplot as plt
from matplotlib.ticker import FuncFormatter, MaxNLocator
import numpy as np

from safempc.plotting import add_headroom
from experiments.results import RunDir
from experiments.units import group_units

__all__ = ["controllers", "finished_controllers", "cost", "failures", "curves"]


def controllers(units: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """Every controller of a run: its ``label``, whether it is ``cautious``, its horizons
    ``T`` and ``H`` and its ``units`` (one per seed), in the order of ``units``."""
    return [{"label": f"SafeMPC T={T} H={H}" if kind == "safempc" else f"cautious T={T}",
             "cautious": kind == "cautious", "T": T, "H": H, "units": members}
            for (kind, T, H), members in group_units(units, "controller", "horizon",
                                                     "perf_horizon").items()]


def finished_controllers(run: RunDir, units: Sequence[dict[str, Any]]
                         ) -> list[dict[str, Any]]:
    """The :func:`controllers` of a cart-pole run whose units have finished for every seed.

    All of them once the run is complete; while a long sweep is still running (or was
    interrupted), ``python -m experiments plot`` draws these."""
    return [c for c in controllers(units)
            if all(run.unit_done(u["key"]) for u in c["units"])]


def _minor_cost_label(value: float, _position: int) -> str:
    """A minor log tick's label: at 2 and 5 times a power of ten, and none at the other
    digits (over two decades and more, labels at every one run into each other). A tick
    that is no digit times a power of ten (125, 130) is one of the linear ticks that
    matplotlib falls back to on an axis narrower than one such step: each is labelled,
    or the axis would have no number at all."""
    if value <= 0:
        return ""
    lead = value / 10 ** math.floor(math.log10(value))
    if not math.isclose(lead, round(lead), abs_tol=1e-9):
        return f"{value:,.6g}"   # 117.5 stays 117.5
    return f"{value:,.0f}" if round(lead) in (2, 5) else ""


def _partial_note(units: Sequence[dict[str, Any]], done: int) -> str:
    """The title suffix of a run (its ``units``) with ``done`` of its controllers
    finished."""
    total = len(controllers(units))
    return "" if done == total else f" ({done} of {total} controllers finished)"


_LINE_STYLES = ("-", "--", ":", "-.")


def _controller_style(config: Any, controller: dict[str, Any]) -> dict[str, Any]:
    """Colour by safety horizon, line style by performance horizon; cautious MPC in
    shades of grey with square markers (24 curves stay tellable apart)."""
    if controller["cautious"]:
        shade = 0.15 + 0.55 * config.cautious_horizons.index(controller["T"]) / max(
            1, len(config.cautious_horizons) - 1)
        return {"color": str(shade), "marker": "s", "linestyle": "-"}
    return {"color": f"C{config.horizons.index(controller['T']) % 10}", "marker": "o",
            "linestyle": _LINE_STYLES[config.perf_horizons.index(controller["H"])
                                      % len(_LINE_STYLES)]}


def _seed_units(run: RunDir, controller: dict[str, Any]) -> list[dict[str, np.ndarray]]:
    """The metrics of every seed of a finished ``controller``."""
    return [run.load_unit(unit["key"]) for unit in controller["units"]]


def _plot_mean_cost(ax: Any, units: list[dict[str, np.ndarray]], label: str,
                    style: dict[str, Any]) -> None:
    """One curve: the cost of each episode, mean over the seeds' ``units``."""
    costs = np.array([u["cost"] for u in units])
    ax.plot(np.arange(1, costs.shape[1] + 1), costs.mean(0), ms=3, label=label, **style)


def _cost_axes(ax: Any, bottom: bool = True, left: bool = True) -> None:
    """Integer episodes; the labels (and tick labels) only on a ``bottom`` / ``left``
    panel."""
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.xaxis.set_tick_params(which="both", labelbottom=bottom)
    ax.yaxis.set_tick_params(which="both", labelleft=left)
    ax.set_xlabel("episode" if bottom else "")
    ax.set_ylabel("cost" if left else "")


def curves(ax: Any, run: RunDir, config: Any, units: Sequence[dict[str, Any]],
           label: str = "") -> None:
    """Every finished controller of ``run`` into one axis (the overlay of several runs)."""
    for c in finished_controllers(run, units):
        _plot_mean_cost(ax, _seed_units(run, c), f"{label} {c['label']}".strip(),
                        _controller_style(config, c))
    _cost_axes(ax)


def _cost_panels(config: Any, units: Sequence[dict[str, Any]]
                 ) -> list[tuple[str, list[dict[str, Any]]]]:
    """The cost figure's panels: one per SafeMPC safety horizon, then one for cautious
    MPC, each as (title, its controllers)."""
    every = controllers(units)
    panels = [(f"SafeMPC, T = {T}", [c for c in every if not c["cautious"] and c["T"] == T])
              for T in config.horizons]
    cautious = [c for c in every if c["cautious"]]
    return panels + ([("cautious MPC", cautious)] if cautious else [])


def cost(run: RunDir, config: Any, units: Sequence[dict[str, Any]]) -> tuple[Any, str]:
    """Cost per episode, one panel per SafeMPC horizon T (a curve per performance horizon
    H) and one for cautious MPC (a curve per horizon), on one shared log axis. A curve
    whose controller never applied a new plan says "backup only"; a panel whose
    controllers have not finished yet says so."""
    panels = _cost_panels(config, units)
    columns = min(3, len(panels))
    rows = -(-len(panels) // columns)
    fig, axes = plt.subplots(rows, columns, figsize=(3.6 * columns + 0.6, 2.9 * rows + 0.5),
                             sharex=True, sharey=True, squeeze=False)
    finished = {c["label"] for c in finished_controllers(run, units)}
    for ax, (title, members) in zip(axes.flat, panels):
        for i, c in enumerate(members):
            if c["label"] not in finished:
                continue
            metrics = _seed_units(run, c)
            label = f"horizon {c['T']}" if c["cautious"] else f"H = {c['H']}"
            if not any(m["n_plan"].sum() for m in metrics):
                label += " (backup only)"
            style = {"color": f"C{i % 10}", "marker": "o",
                     "linestyle": _LINE_STYLES[i // 10 % len(_LINE_STYLES)]}
            _plot_mean_cost(ax, metrics, label, style)
        ax.set_title(title, fontsize=10)
        if not ax.lines:
            ax.text(0.5, 0.5, "not finished yet", transform=ax.transAxes, ha="center",
                    va="center", color="0.5")
    for j, ax in enumerate(axes.flat):
        if j >= len(panels):
            ax.set_visible(False)
            continue
        # Labels on the outer panels: x on each panel with no panel below it (also above
        # an empty cell of the last row), y on the first column.
        _cost_axes(ax, bottom=j + columns >= len(panels), left=j % columns == 0)
    ax = axes.flat[0]
    ax.set_yscale("log")   # costs span 200 to above 10,000 between controllers
    ax.yaxis.set_major_formatter(FuncFormatter(lambda value, _: f"{value:,.0f}"))
    ax.yaxis.set_minor_formatter(FuncFormatter(_minor_cost_label))
    add_headroom(ax, fraction=0.2)
    for ax in axes.flat:
        ax.tick_params(axis="y", which="minor", labelsize=7)
        if ax.lines:   # in the band kept free of data: curves can fill a whole panel
            ax.legend(fontsize=7, ncol=2, loc="upper right")
    fig.suptitle("Cart-pole: cost per episode (mean over seeds)"
                 + _partial_note(units, len(finished)))
    return fig, "cartpole_cost"


def failures(run: RunDir, config: Any, units: Sequence[dict[str, Any]]) -> tuple[Any, str]:
    """Episodes with a failure, a bar per finished controller (over its seeds)."""
    names, failed, total = [], [], []
    done = finished_controllers(run, units)
    for c in done:
        metrics = _seed_units(run, c)
        names.append(c["label"])
        failed.append(sum(int(m["failure"].sum()) for m in metrics))
        total.append(sum(m["failure"].size for m in metrics))
    fig, ax = plt.subplots(figsize=(max(5, 0.9 * len(names)), 4))
    bars = ax.bar(np.arange(len(names)), failed, color="tab:red")
    ax.bar_label(bars, fontsize=7)   # a count on every bar, so 0 is seen as 0, not missing
    ax.yaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_ylim(0, max(failed + [1]) * 1.15)
    ax.set_xticks(np.arange(len(names)), names, rotation=45, ha="right", fontsize=7)
    ax.set_ylabel(f"episodes with a failure (of {total[0] if total else 0})")
    ax.set_title("Cart-pole: safety failures" + _partial_note(units, len(done)))
    return fig, "cartpole_failures"

