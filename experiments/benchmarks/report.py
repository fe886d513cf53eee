"""The outputs of ``python -m experiments bench``: table, CSV/JSON and log-log plots.

The cost growth of a backend is the slope of ``log(median_ms)`` against ``log(T)`` (at a
fixed GP size) or against ``log(size)`` (at a fixed T), fitted by least squares over the
rows of one line (plant, backend, JIT): ``median_ms ~ c * T^k`` gives ``k``.
"""

from __future__ import annotations

import csv
import json
import math
from dataclasses import asdict, fields
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from experiments.benchmarks.suite import BACKENDS, Row

__all__ = ["format_row", "format_table", "fit_exponent", "exponents", "fastest",
           "format_exponents", "format_fastest", "write_rows", "read_rows",
           "plot_scaling", "CSV_NAME", "JSON_NAME", "PLOT_NAMES"]

CSV_NAME = "bench.csv"
JSON_NAME = "bench.json"
#: The plot files, by the variable on their x axis.
PLOT_NAMES = {"horizon": "bench_time_vs_T.png", "size": "bench_time_vs_size.png"}
#: The other grid variable, held fixed within one panel.
_FIXED = {"horizon": "size", "size": "horizon"}

_COLUMNS = (("plant", "<8", "{}"), ("T", ">3", "{}"), ("size", ">4", "{}"),
            ("backend", "<7", "{}"), ("jit", "<3", "{}"), ("feas", ">6", "{:.1%}"),
            ("med ms", ">8", "{:.2f}"), ("p90 ms", ">8", "{:.2f}"),
            ("max ms", ">8", "{:.2f}"), ("it", ">4", "{:.0f}"), ("nlp s", ">6", "{:.2f}"),
            ("solver s", ">8", "{:.2f}"), ("limit ms", ">8", "{:.3f}"),
            ("ratio", ">7", "{:.1f}"), ("cpu ms", ">8", "{:.2f}"),
            ("cpu lim", ">8", "{:.3f}"), ("cpu rat", ">7", "{:.1f}"), ("status", "<6", "{}"))


def _cells(row: Row) -> list[Any]:
    return [row.plant, row.horizon, row.size, row.backend, "on" if row.jit else "off",
            row.feasible, row.median_ms, row.p90_ms, row.max_ms, row.iterations,
            row.nlp_build_s, row.solver_build_s, row.limit_ms, row.ratio,
            row.cpu_median_ms, row.cpu_limit_ms, row.cpu_ratio,
            row.status if not row.error else f"{row.status}: {row.error}"]


def format_row(row: Row) -> str:
    """One aligned table line (NaN printed as ``-``)."""
    parts = []
    for (_, align, fmt), value in zip(_COLUMNS, _cells(row)):
        text = ("-" if isinstance(value, float) and not math.isfinite(value)
                else fmt.format(value))
        parts.append(f"{text:{align}}")
    return " ".join(parts).rstrip()


def format_table(rows: Sequence[Row]) -> str:
    """The header and one line per row."""
    header = " ".join(f"{name:{align}}" for name, align, _ in _COLUMNS)
    return "\n".join([header, *(format_row(row) for row in rows)])


def fit_exponent(x: Sequence[float], y: Sequence[float]) -> float:
    """Least-squares slope of ``log y`` on ``log x`` over the finite positive pairs.

    Returns
    -------
    float
        NaN with fewer than two distinct ``x``.
    """
    x, y = np.asarray(x, float), np.asarray(y, float)
    keep = np.isfinite(x) & np.isfinite(y) & (x > 0) & (y > 0)
    if np.unique(x[keep]).size < 2:
        return math.nan
    return float(np.polyfit(np.log(x[keep]), np.log(y[keep]), 1)[0])


def _lines(rows: Sequence[Row], along: str) -> dict[tuple[Any, ...], list[Row]]:
    """Rows grouped by (fixed value, plant, backend, jit), sorted along ``along``."""
    groups: dict[tuple[Any, ...], list[Row]] = {}
    for row in rows:
        if row.status != "ok":
            continue
        key = (getattr(row, _FIXED[along]), row.plant, row.backend, row.jit)
        groups.setdefault(key, []).append(row)
    return {key: sorted(group, key=lambda r: getattr(r, along))
            for key, group in sorted(groups.items())}


def exponents(rows: Sequence[Row], along: str, metric: str = "median_ms"
              ) -> list[dict[str, Any]]:
    """The fitted exponent of ``metric`` (a time field of :class:`Row`) in ``along``
    ("horizon" or "size") per line.

    Returns
    -------
    list of dict
        Keys ``plant``, ``backend``, ``jit``, the fixed variable's name and value,
        ``exponent`` and ``n`` (rows fitted); only lines with two or more rows.
    """
    if along not in _FIXED:
        raise ValueError(f"along must be one of {list(_FIXED)}, got {along!r}")
    out = []
    for (fixed, plant, backend, jit), group in _lines(rows, along).items():
        if len(group) < 2:
            continue
        out.append({"plant": plant, "backend": backend, "jit": jit, _FIXED[along]: fixed,
                    "exponent": fit_exponent([getattr(r, along) for r in group],
                                             [getattr(r, metric) for r in group]),
                    "n": len(group)})
    return out


def format_exponents(rows: Sequence[Row]) -> str:
    """The fitted exponents (of the wall-clock and of the CPU median) as text lines."""
    lines = []
    for along, label in (("horizon", "T"), ("size", "GP size")):
        for item, cpu in zip(exponents(rows, along), exponents(rows, along, "cpu_median_ms")):
            fixed = _FIXED[along]
            lines.append(f"  {item['plant']:<8} {item['backend']:<5} "
                         f"jit {'on ' if item['jit'] else 'off'} {fixed}={item[fixed]:<4} "
                         f"exponent in {label}: {item['exponent']:.2f} (cpu "
                         f"{cpu['exponent']:.2f}; {item['n']} points)")
    return "\n".join(lines)


#: Feasible share a backend may lose against Ipopt and still count as "as feasible".
FEASIBLE_SLACK = 0.01


def fastest(rows: Sequence[Row]) -> list[Row]:
    """Per (plant, T, size): the row with the smallest median among the successful rows
    whose feasible share is at least Ipopt's (without JIT, else with) minus
    :data:`FEASIBLE_SLACK` (all successful rows of the case when it has no Ipopt row)."""
    cases: dict[tuple[str, int, int], list[Row]] = {}
    for row in rows:
        if row.status == "ok" and math.isfinite(row.median_ms):
            cases.setdefault((row.plant, row.horizon, row.size), []).append(row)
    best = []
    for key in sorted(cases):
        group = cases[key]
        ipopt = sorted((r for r in group if r.backend == "ipopt"), key=lambda r: r.jit)
        ref = ipopt[0] if ipopt else None
        keep = ([r for r in group if r.feasible >= ref.feasible - FEASIBLE_SLACK]
                if ref is not None else group)
        best.append(min(keep, key=lambda r: r.median_ms))
    return best


def format_fastest(rows: Sequence[Row]) -> str:
    """:func:`fastest` as text lines."""
    return "\n".join(
        f"  {r.plant:<8} T={r.horizon:<2} size={r.size:<4} {r.backend} jit "
        f"{'on ' if r.jit else 'off'} median {r.median_ms:.2f} ms (cpu {r.cpu_median_ms:.2f}), "
        f"ratio {r.ratio:.1f} (cpu {r.cpu_ratio:.1f}), feasible {r.feasible:.1%}"
        + (" (no plan at all: the time of failing)" if r.feasible == 0 else "")
        for r in fastest(rows))


def write_rows(rows: Sequence[Row], out: Path) -> list[Path]:
    """``bench.csv`` (one line per row) and ``bench.json`` (rows and exponents)."""
    out.mkdir(parents=True, exist_ok=True)
    csv_path, json_path = out / CSV_NAME, out / JSON_NAME
    with csv_path.open("w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=Row.columns())
        writer.writeheader()
        for row in rows:
            writer.writerow(asdict(row))
    payload = {"rows": [asdict(row) for row in rows],
               "exponents": {along: exponents(rows, along) for along in _FIXED},
               "cpu_exponents": {along: exponents(rows, along, "cpu_median_ms")
                                 for along in _FIXED},
               "fastest": [asdict(row) for row in fastest(rows)]}
    json_path.write_text(json.dumps(payload, indent=1, allow_nan=True))
    return [csv_path, json_path]


def _color(backend: str, jit: bool) -> str:
    """One colour per (backend, JIT), the same in every panel."""
    index = BACKENDS.index(backend) if backend in BACKENDS else len(BACKENDS)
    return f"C{(2 * index + int(jit)) % 10}"


def read_rows(path: Path) -> list[Row]:
    """The rows of a ``bench.csv`` (e.g. to merge several runs and redraw them)."""
    types = {f.name: f.type for f in fields(Row)}
    convert = {"int": int, "float": float, "str": str, "bool": lambda t: t == "True"}
    with Path(path).open(newline="") as handle:
        return [Row(**{k: convert[types[k]](v) for k, v in line.items()})
                for line in csv.DictReader(handle)]


def plot_scaling(rows: Sequence[Row], out: Path) -> list[Path]:
    """Log-log plots of the median solve time against T and against the GP size.

    One panel per value of the other variable, one line per (plant, backend, JIT) with
    its fitted exponent in the legend.
    """
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import NullFormatter

    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for along, label in (("horizon", "safety horizon T"), ("size", "GP size (points)")):
        lines = _lines(rows, along)
        panels = sorted({key[0] for key in lines})
        fig, axes = plt.subplots(1, max(len(panels), 1), figsize=(5.5 * max(len(panels), 1),
                                                                  4.2), squeeze=False)
        for ax, fixed in zip(axes[0], panels or [None]):
            for (value, plant, backend, jit), group in lines.items():
                if value != fixed:
                    continue
                x = [getattr(r, along) for r in group]
                y = [r.median_ms for r in group]
                k = fit_exponent(x, y)
                name = f"{plant} {backend}{' +jit' if jit else ''}"
                ax.plot(x, y, "o-" if plant == "pendulum" else "s--",
                        color=_color(backend, jit),
                        label=name + (f": k = {k:.2f}" if math.isfinite(k) else ""))
            ax.set_xscale("log")
            ax.set_yscale("log")
            ticks = sorted({getattr(r, along) for key, line in lines.items()
                            if key[0] == fixed for r in line})
            ax.set_xticks(ticks, [str(t) for t in ticks])
            ax.xaxis.set_minor_formatter(NullFormatter())
            ax.set_xlabel(label)
            ax.set_ylabel("median solve time per step (ms)")
            if fixed is not None:
                ax.set_title(f"{_FIXED[along]} = {fixed}")
            if ax.get_legend_handles_labels()[0]:
                ax.legend(fontsize=7, title="time ~ x^k", title_fontsize=7)
            ax.grid(True, which="both", alpha=0.3)
        fig.tight_layout()
        path = out / PLOT_NAMES[along]
        fig.savefig(path, dpi=110)
        plt.close(fig)
        paths.append(path)
    return paths
