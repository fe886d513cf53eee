"""Plots of finished runs (PNG, matplotlib's Agg backend, no display).

:func:`plot_run` draws one run's figures next to its results; :func:`overlay` draws the
curves of several runs of one experiment into common figures.
"""

from __future__ import annotations

import io
import json
import math
from pathlib import Path
from typing import Any, Sequence

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
from matplotlib.ticker import FuncFormatter, MaxNLocator  # noqa: E402
import numpy as np  # noqa: E402

import safempc as sm  # noqa: E402
from safempc.plotting import add_headroom  # noqa: E402
from experiments.results import RunDir, atomic_write_bytes, load_npz  # noqa: E402

__all__ = ["plot_run", "overlay", "finished_controllers"]

_DPI = 110


def plot_run(run: RunDir) -> list[Path]:
    """Draw the figures of a run into its directory; returns their paths.

    A cart-pole run may be unfinished: the figures then show the controllers whose
    seeds have all finished and say so in their titles. Static and dynamic runs must be
    complete."""
    kind = run.meta["experiment"]
    config = run.read_json("config.json")
    drawers = {"static": (_static_samples, _static_gain),
               "dynamic": (_dynamic_bars, _dynamic_phase),
               "cartpole": (_cartpole_cost, _cartpole_failures)}[kind]
    paths = []
    for draw in drawers:
        fig, name = draw(run, config)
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
            _OVERLAYS[kind](ax, run, run.read_json("config.json"), run.path.name)
        ax.legend(fontsize=7)
        paths.append(_save(fig, out / f"overlay-{kind}.png"))
    return paths


def _save(fig: Any, path: Path) -> Path:
    fig.tight_layout()
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=_DPI)
    plt.close(fig)
    return atomic_write_bytes(path, buffer.getvalue())


def _safe_polygon(ax: Any, H: np.ndarray, h: np.ndarray) -> None:
    sm.plot_polytope(ax, sm.Polytope(H, h), fill_alpha=0.15, color="tab:red", lw=1.2,
                     label=r"$X_{safe}$")


# ---- static exploration ------------------------------------------------------------------
def _static_samples(run: RunDir, config: dict[str, Any]) -> tuple[Any, str]:
    horizons, seed = config["horizons"], config["seeds"][0]
    fig, axes = plt.subplots(1, len(horizons), figsize=(3.4 * len(horizons), 3.4),
                             sharex=True, sharey=True, squeeze=False)
    setup = load_npz(run.setup_path(seed))
    for ax, T in zip(axes[0], horizons):
        u = run.load_unit(f"T{T}-s{seed}")
        _safe_polygon(ax, u["safe_set_H"], u["safe_set_h"])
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


def _static_curves(ax: Any, run: RunDir, config: dict[str, Any], label: str = "") -> None:
    for T in config["horizons"]:
        gains = np.array([run.load_unit(f"T{T}-s{s}")["information_gain"]
                          for s in config["seeds"]])
        n = np.arange(gains.shape[1])
        line, = ax.plot(n, gains.mean(0), label=f"{label} T={T}".strip())
        if gains.shape[0] > 1:
            ax.fill_between(n, gains.min(0), gains.max(0), color=line.get_color(), alpha=0.2)
    ax.set_xlabel("iteration")
    ax.set_ylabel("information gain [nats]")


def _static_gain(run: RunDir, config: dict[str, Any]) -> tuple[Any, str]:
    fig, ax = plt.subplots(figsize=(6, 4))
    _static_curves(ax, run, config)
    ax.set_title("Static exploration")
    ax.legend(fontsize=8)
    return fig, "static_information_gain"


# ---- dynamic exploration -----------------------------------------------------------------
def _dynamic_gains(run: RunDir, config: dict[str, Any], setting: str) -> np.ndarray:
    """Gains of shape (n_horizons, n_seeds, n_steps + 1)."""
    return np.array([[run.load_unit(f"{setting[:4]}-T{T}-s{s}")["information_gain"]
                      for s in config["seeds"]] for T in config["horizons"]])


#: The step of dynamic exploration's inner bar (the source's early reading).
_EARLY_STEP = 50


def _dynamic_bars(run: RunDir, config: dict[str, Any]) -> tuple[Any, str]:
    horizons, settings = config["horizons"], config["settings"]
    fig, ax = plt.subplots(figsize=(7, 4))
    width = 0.8 / len(settings)
    colours = {"exploration": ("tab:blue", "lightsteelblue"),
               "performance": ("tab:orange", "navajowhite")}
    for i, setting in enumerate(settings):
        gains = _dynamic_gains(run, config, setting).mean(axis=1)
        steps = gains.shape[1] - 1
        x = np.arange(len(horizons)) + (i - (len(settings) - 1) / 2) * width
        dark, light = colours[setting]
        early = steps > _EARLY_STEP   # a run of at most 50 steps has one bar: its last
        ax.bar(x, gains[:, -1], width, color=light if early else dark,
               label=f"{setting}: after {steps}")
        if early:
            ax.bar(x, gains[:, _EARLY_STEP], width * 0.6, color=dark,
                   label=f"{setting}: after {_EARLY_STEP}")
    ax.set_xticks(np.arange(len(horizons)), [f"T={T}" for T in horizons])
    ax.set_ylabel("information gain [nats]")
    ax.set_title("Dynamic exploration")
    ax.legend(fontsize=7)
    return fig, "dynamic_information_gain"


def _dynamic_phase(run: RunDir, config: dict[str, Any]) -> tuple[Any, str]:
    settings, seed = config["settings"], config["seeds"][0]
    fig, axes = plt.subplots(1, len(settings), figsize=(5 * len(settings), 4), squeeze=False)
    for ax, setting in zip(axes[0], settings):
        for j, T in enumerate(config["horizons"]):
            u = run.load_unit(f"{setting[:4]}-T{T}-s{seed}")
            if j == 0:
                _safe_polygon(ax, u["safe_set_H"], u["safe_set_h"])
            ax.plot(u["states"][:, 0], u["states"][:, 1], ".-", lw=0.6, ms=2, label=f"T={T}")
        ax.set_title(f"{setting}: closed loop (seed {seed})")
        ax.set_xlabel(r"$\theta$ [rad]")
        ax.set_ylabel(r"$\dot\theta$ [rad/s]")
        ax.legend(fontsize=7)
    return fig, "dynamic_phase_plane"


def _dynamic_overlay(ax: Any, run: RunDir, config: dict[str, Any], label: str) -> None:
    for setting in config["settings"]:
        gains = _dynamic_gains(run, config, setting).mean(axis=1)[:, -1]
        ax.plot(config["horizons"], gains, "o-", label=f"{label} {setting}")
    ax.set_xlabel("T")
    ax.set_ylabel("final information gain [nats]")


# ---- cart-pole ---------------------------------------------------------------------------
def _controllers(config: dict[str, Any]) -> list[dict[str, Any]]:
    """Every controller: its label, unit-key prefix (without seed), kind and horizons."""
    out = [{"label": f"SafeMPC T={T} H={H}", "prefix": f"safempc-T{T}-H{H}",
            "cautious": False, "T": T, "H": H}
           for T in config["horizons"] for H in config["perf_horizons"]]
    out += [{"label": f"cautious T={T}", "prefix": f"cautious-T{T}", "cautious": True,
             "T": T, "H": 0} for T in config["cautious_horizons"]]
    return out


def finished_controllers(run: RunDir, config: dict[str, Any]) -> list[dict[str, Any]]:
    """The controllers of a cart-pole run whose units have finished for every seed, as
    dicts with ``label``, unit-key ``prefix`` (without seed), ``cautious``, ``T``, ``H``.

    All of them once the run is complete; while a long sweep is still running (or was
    interrupted), ``python -m experiments plot`` draws these."""
    return [c for c in _controllers(config)
            if all(run.unit_done(f"{c['prefix']}-s{s}") for s in config["seeds"])]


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


def _partial_note(config: dict[str, Any], done: int) -> str:
    """The title suffix of a run with ``done`` of its controllers finished."""
    total = len(_controllers(config))
    return "" if done == total else f" ({done} of {total} controllers finished)"


_LINE_STYLES = ("-", "--", ":", "-.")


def _controller_style(config: dict[str, Any], controller: dict[str, Any]) -> dict[str, Any]:
    """Colour by safety horizon, line style by performance horizon; cautious MPC in
    shades of grey with square markers (24 curves stay tellable apart)."""
    if controller["cautious"]:
        shade = 0.15 + 0.55 * config["cautious_horizons"].index(controller["T"]) / max(
            1, len(config["cautious_horizons"]) - 1)
        return {"color": str(shade), "marker": "s", "linestyle": "-"}
    return {"color": f"C{config['horizons'].index(controller['T']) % 10}", "marker": "o",
            "linestyle": _LINE_STYLES[config["perf_horizons"].index(controller["H"])
                                      % len(_LINE_STYLES)]}


def _seed_units(run: RunDir, config: dict[str, Any], controller: dict[str, Any]
                ) -> list[dict[str, np.ndarray]]:
    """The metrics of every seed of a finished ``controller``."""
    return [run.load_unit(f"{controller['prefix']}-s{s}") for s in config["seeds"]]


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


def _cartpole_curves(ax: Any, run: RunDir, config: dict[str, Any], label: str = "") -> None:
    """Every finished controller of ``run`` into one axis (the overlay of several runs)."""
    for c in finished_controllers(run, config):
        _plot_mean_cost(ax, _seed_units(run, config, c), f"{label} {c['label']}".strip(),
                        _controller_style(config, c))
    _cost_axes(ax)


def _cost_panels(config: dict[str, Any]) -> list[tuple[str, list[dict[str, Any]]]]:
    """The cost figure's panels: one per SafeMPC safety horizon, then one for cautious
    MPC, each as (title, its controllers)."""
    controllers = _controllers(config)
    panels = [(f"SafeMPC, T = {T}", [c for c in controllers if not c["cautious"]
                                     and c["T"] == T]) for T in config["horizons"]]
    cautious = [c for c in controllers if c["cautious"]]
    return panels + ([("cautious MPC", cautious)] if cautious else [])


def _cartpole_cost(run: RunDir, config: dict[str, Any]) -> tuple[Any, str]:
    """Cost per episode, one panel per SafeMPC horizon T (a curve per performance horizon
    H) and one for cautious MPC (a curve per horizon), on one shared log axis. A curve
    whose controller never applied a new plan says "backup only"; a panel whose
    controllers have not finished yet says so."""
    panels = _cost_panels(config)
    columns = min(3, len(panels))
    rows = -(-len(panels) // columns)
    fig, axes = plt.subplots(rows, columns, figsize=(3.6 * columns + 0.6, 2.9 * rows + 0.5),
                             sharex=True, sharey=True, squeeze=False)
    finished = {c["prefix"] for c in finished_controllers(run, config)}
    for ax, (title, controllers) in zip(axes.flat, panels):
        for i, c in enumerate(controllers):
            if c["prefix"] not in finished:
                continue
            units = _seed_units(run, config, c)
            label = f"horizon {c['T']}" if c["cautious"] else f"H = {c['H']}"
            if not any(u["n_plan"].sum() for u in units):
                label += " (backup only)"
            style = {"color": f"C{i % 10}", "marker": "o",
                     "linestyle": _LINE_STYLES[i // 10 % len(_LINE_STYLES)]}
            _plot_mean_cost(ax, units, label, style)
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
                 + _partial_note(config, len(finished)))
    return fig, "cartpole_cost"


def _cartpole_failures(run: RunDir, config: dict[str, Any]) -> tuple[Any, str]:
    names, failed, total = [], [], []
    controllers = finished_controllers(run, config)
    for c in controllers:
        units = _seed_units(run, config, c)
        names.append(c["label"])
        failed.append(sum(int(u["failure"].sum()) for u in units))
        total.append(sum(u["failure"].size for u in units))
    fig, ax = plt.subplots(figsize=(max(5, 0.9 * len(names)), 4))
    bars = ax.bar(np.arange(len(names)), failed, color="tab:red")
    ax.bar_label(bars, fontsize=7)   # a count on every bar, so 0 is seen as 0, not missing
    ax.yaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_ylim(0, max(failed + [1]) * 1.15)
    ax.set_xticks(np.arange(len(names)), names, rotation=45, ha="right", fontsize=7)
    ax.set_ylabel(f"episodes with a failure (of {total[0] if total else 0})")
    ax.set_title("Cart-pole: safety failures" + _partial_note(config, len(controllers)))
    return fig, "cartpole_failures"


_OVERLAYS = {"static": _static_curves, "dynamic": _dynamic_overlay,
             "cartpole": _cartpole_curves}


def describe(run: RunDir) -> str:
    """One line per summary row of a run (for the command line)."""
    summary = json.loads(run.file("summary.json").read_text())
    return "\n".join(json.dumps(row) for row in summary.get("rows", []))
