"""Sweeps: a grid of settings x horizons x seeds on parallel workers.

Each combination of the ``--grid`` settings becomes one child run (a normal run
directory) inside the sweep directory; the units of all children are scheduled on one
executor: a pool of local worker processes or a Dask cluster
(:mod:`experiments.executors`). When all are done, the per-unit summary rows of every child, with
the grid values as extra columns, form one table (``table.csv``, ``table.json``).
"""

from __future__ import annotations

import csv
import io
import itertools
import math
from dataclasses import replace
from typing import Any, Sequence

import safempc as sm
from experiments.config import field_kind, parse_value
from experiments.executors import Backend
from experiments.registry import experiment
from experiments.results import RunDir, atomic_write_text, timestamp
from experiments.runner import execute, start_run

__all__ = ["expand_grid", "start_sweep", "run_sweep", "collect_table", "format_table"]


def expand_grid(config_class: type, grid: Sequence[tuple[str, str]]
                ) -> list[dict[str, Any]]:
    """All combinations of ``key=v1,v2,...`` as dicts (one empty dict without a grid).

    A tuple-valued key takes ``;``-separated tuples, e.g. ``region=0.5,2,1;0.6,2.5,1``.
    """
    axes = []
    for key, text in grid:
        container, _ = field_kind(config_class, key)
        pieces = text.split(";") if container is tuple else text.split(",")
        axes.append([(key, parse_value(key, piece, field_kind(config_class, key)))
                     for piece in pieces if piece.strip()])
    return [dict(combo) for combo in itertools.product(*axes)]


def start_sweep(name: str, config: Any, grid: Sequence[tuple[str, str]], out: str,
                argv: Sequence[str] = ()) -> tuple[RunDir, list[RunDir]]:
    """Create the sweep directory and one child run per grid combination (their setups
    are prepared by :func:`run_sweep`, each seed's once for the children that share it)."""
    sweep = RunDir.create(out, f"sweep-{name}")
    combos = expand_grid(experiment(name).Config, grid)
    children = [start_run(name, replace(config, **combo), str(sweep.path), argv,
                          run_name=f"{name}-{i:02d}")
                for i, combo in enumerate(combos)]
    sweep.update_meta(experiment="sweep", sweep_of=name, version=sm.__version__,
                      argv=list(argv), created=timestamp(),
                      children=[c.path.name for c in children],
                      grid=[{k: _meta_value(v) for k, v in c.items()} for c in combos],
                      status="running")
    return sweep, children


def run_sweep(sweep: RunDir, workers: int = 2, quiet: bool = False,
              backend: Backend | None = None) -> list[dict[str, Any]]:
    """Run (or resume) every child, then write and return the table.

    The units run in ``workers`` local processes, or on ``backend`` (any executor of
    :func:`experiments.executors.open_backend`, a Dask cluster say); only this process
    writes files."""
    children = [RunDir(sweep.file(name)) for name in sweep.meta["children"]]
    sweep.update_meta(status="running")
    try:
        execute(children, workers=workers, quiet=quiet, backend=backend)
    except BaseException:  # Ctrl-C, SIGTERM or a failed unit: resumable
        sweep.update_meta(status="stopped")
        raise
    rows = collect_table(sweep)
    sweep.write_json("table.json", rows)
    atomic_write_text(sweep.file("table.csv"), _csv(rows))
    sweep.update_meta(status="complete", finished=timestamp())
    return rows


def collect_table(sweep: RunDir) -> list[dict[str, Any]]:
    """One row per unit of every child, with the child's grid values and name."""
    meta = sweep.meta
    rows = []
    for name, combo in zip(meta["children"], meta["grid"]):
        summary = RunDir(sweep.file(name)).read_json("summary.json")
        for row in summary["rows"]:
            rows.append({"run": name, **{k: _cell(v) for k, v in combo.items()}, **row})
    return rows


def _meta_value(value: Any) -> Any:
    """A grid value for ``meta.json``: tuples as lists, non-finite floats as text (JSON
    has no infinity, and null would read as a missing value)."""
    if isinstance(value, tuple):
        return [_meta_value(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        return repr(value)
    return value


def _cell(value: Any) -> Any:
    return ",".join(map(str, value)) if isinstance(value, list) else value


def _csv(rows: list[dict[str, Any]]) -> str:
    columns = list(dict.fromkeys(key for row in rows for key in row))
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=columns)
    writer.writeheader()
    writer.writerows(rows)
    return buffer.getvalue()


def format_table(rows: list[dict[str, Any]]) -> str:
    """The table as aligned text."""
    if not rows:
        return "(empty)"
    columns = list(dict.fromkeys(key for row in rows for key in row))
    cells = [[_fmt(row.get(c, "")) for c in columns] for row in rows]
    widths = [max(len(c), *(len(r[i]) for r in cells)) for i, c in enumerate(columns)]
    lines = ["  ".join(c.rjust(w) for c, w in zip(columns, widths))]
    lines += ["  ".join(v.rjust(w) for v, w in zip(r, widths)) for r in cells]
    return "\n".join(lines)


def _fmt(value: Any) -> str:
    """A cell: floats to 4 significant digits, also inside a list (per-output values)."""
    if isinstance(value, float):
        return f"{value:.4g}"
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_fmt(v) for v in value) + "]"
    return str(value)
