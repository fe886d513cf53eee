"""Progress of a run or a sweep, while it runs or after it was stopped.

``python -m experiments status RUN_OR_SWEEP_DIR...`` reads only what the run has written
(finished units and checkpoints), so it is safe beside a running sweep. It prints how many
units have finished, when a running invocation started, which units are in progress (with
their completed iterations or episodes) and the summary rows of the finished units; for the
cart-pole also one row per controller. ``--markdown`` prints a cart-pole run's
per-controller results as the Markdown table of the top-level README instead.
"""

from __future__ import annotations

from typing import Any

from experiments.config import ConfigError
from experiments.registry import Finished, load_config
from experiments.results import RunDir, load_npz, seconds_since
from experiments.runner import wall_seconds
from experiments.sweep import format_table

__all__ = ["run_progress", "describe_status", "markdown_status", "merged_markdown_status"]


def run_progress(run: RunDir) -> dict[str, Any]:
    """Finished, in-progress and pending units of ``run``.

    Returns
    -------
    dict
        ``finished`` (list of units), ``in_progress`` (list of (unit, completed
        iterations): the units with a checkpoint), ``pending`` (list of units: not
        started, or started but not yet past their first checkpoint), ``experiment``
        (the :class:`~experiments.registry.Experiment`) and ``config``.
    """
    module, config = load_config(run)
    finished, in_progress, pending = [], [], []
    for unit in module.units(config):
        if run.unit_done(unit["key"]):
            finished.append(unit)
        elif run.checkpoint_path(unit["key"]).exists():
            completed = int(load_npz(run.checkpoint_path(unit["key"]))["completed"])
            in_progress.append((unit, completed))
        else:
            pending.append(unit)
    return {"experiment": module, "config": config, "finished": finished,
            "in_progress": in_progress, "pending": pending}


def describe_status(run: RunDir) -> str:
    """A few lines on ``run``'s progress and the table of its finished units."""
    progress = run_progress(run)
    module, config = progress["experiment"], progress["config"]
    finished = progress["finished"]
    n = len(finished) + len(progress["in_progress"]) + len(progress["pending"])
    total = getattr(config, module.ITERATIONS_FIELD)
    lines = [f"{run.path.name} ({run.meta['experiment']}, {run.meta.get('status', '?')}): "
             f"{len(finished)} of {n} units finished, {len(progress['in_progress'])} in "
             f"progress, {len(progress['pending'])} pending"]
    invocations = run.meta.get("invocations", [])
    if invocations:
        lines.append(f"  wall time {_duration(wall_seconds(run.meta))} over "
                     f"{len(invocations)} invocation{'s' if len(invocations) > 1 else ''}")
    since = run.meta.get("running_since")
    if since and run.meta.get("status") == "running":
        lines.append(f"  running since {since.replace('T', ' ')} "
                     f"({_duration(seconds_since(since))} ago; "
                     "if no process runs it, it was killed: --resume continues it)")
    for unit, completed in progress["in_progress"]:
        lines.append(f"  in progress: {unit['key']} ({completed} of {total} "
                     f"{module.ITERATIONS_FIELD})")
    loaded = _finished_metrics(run, progress)
    if loaded:
        heading, rows = module.status_rows(config, loaded)
        lines += ["", *([heading] if heading else []), format_table(rows)]
    return "\n".join(lines)


def markdown_status(run: RunDir) -> str:
    """The Markdown table of ``run``'s finished controllers (a cart-pole run).

    Parameters
    ----------
    run : RunDir
        A cart-pole run, finished or not.

    Returns
    -------
    str
        ``cartpole_episodes.markdown_table`` of its finished units.

    Raises
    ------
    ConfigError
        If ``run``'s experiment has no Markdown table (static, dynamic).
    """
    progress = run_progress(run)
    table = progress["experiment"].markdown_table
    if table is None:
        raise ConfigError(f"{run.path}: --markdown takes cart-pole runs; this is a "
                         f"{run.meta['experiment']} run (drop --markdown for its table)")
    return table(progress["config"], _finished_metrics(run, progress))


def merged_markdown_status(runs: list[RunDir]) -> str:
    """One Markdown table of the finished controllers of several cart-pole runs.

    For a table whose rows come from separate runs of one grid (for example the H = 0
    rows of one run and the rest of another): the rows of every controller that has
    finished all its seeds, SafeMPC by (T, H) and then cautious MPC by horizon.

    Parameters
    ----------
    runs : list of RunDir
        Cart-pole runs with the same seeds, episodes and episode length.

    Returns
    -------
    str

    Raises
    ------
    ConfigError
        If a run is not a cart-pole run, the runs differ in seeds, episodes or episode
        length, or two runs hold the same controller.
    """
    rows: dict[tuple[str, int, int], tuple[RunDir, dict[str, Any]]] = {}
    first = None
    for run in runs:
        progress = run_progress(run)
        module, config = progress["experiment"], progress["config"]
        if module.markdown_table is None:
            raise ConfigError(f"{run.path}: --merge takes cart-pole runs; this is a "
                             f"{run.meta['experiment']} run")
        shape = (config.seeds, config.episodes, config.episode_length)
        if first is None:
            first = (module, config, shape)
        elif shape != first[2]:
            raise ConfigError(f"{run.path}: seeds, episodes or episode_length differ from "
                             f"{runs[0].path.name}'s, so their rows do not share a table")
        for row in module.controller_rows(config, _finished_metrics(run, progress)):
            key = (row["controller"], row["horizon"], row["perf_horizon"])
            if row["seeds"] != row["of_seeds"]:
                continue
            if key in rows:
                raise ConfigError(f"{key[0]} T = {key[1]}, H = {key[2]} is finished in both "
                                 f"{rows[key][0].path.name} and {run.path.name}")
            rows[key] = (run, row)
    assert first is not None   # argparse takes at least one run
    ordered = [rows[key][1] for key in sorted(rows, key=lambda k: (k[0] != "safempc", k))]
    return first[0].markdown_rows(first[1], ordered)


def _finished_metrics(run: RunDir, progress: dict[str, Any]) -> Finished:
    """``(unit, metrics)`` of every finished unit in ``progress`` (:func:`run_progress`)."""
    return [(unit, run.load_unit(unit["key"])) for unit in progress["finished"]]


def _duration(seconds: float) -> str:
    """``'2 h 05 min'``, ``'4 min 10 s'`` or ``'12.3 s'``."""
    if seconds >= 3600:
        return f"{int(seconds // 3600)} h {int(seconds % 3600 // 60):02d} min"
    if seconds >= 60:
        return f"{int(seconds // 60)} min {int(seconds % 60):02d} s"
    return f"{seconds:.1f} s"
