"""Running the units of one or several runs, in process or in worker processes.

A run is split into independent *units* (one horizon, seed and setting each). A unit
checkpoints after every completed iteration (or writes its result at once, when it is
cheap), so a killed run resumes exactly: finished units are skipped, checkpointed units
continue from their checkpoint, and the others start. Worker processes are started with
the "spawn" method and use one torch thread each.
"""

from __future__ import annotations

import multiprocessing
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any, Iterable, Sequence

from tqdm import tqdm

import safempc as sm
from experiments.config import to_dict, to_toml
from experiments import plots
from experiments.progress import Progress
from experiments.registry import Unit, experiment, load_config
from experiments.results import RunDir, atomic_save_npz, atomic_write_text, timestamp
from experiments.setup_cache import SetupCache

__all__ = ["start_run", "prepare_setups", "source_revision", "execute", "finalize",
           "record_invocation", "wall_seconds"]


def start_run(name: str, config: Any, out: str, argv: Sequence[str] = (),
              run_name: str | None = None) -> RunDir:
    """Create a fresh run directory with its configuration and metadata.

    The seeds' setups are prepared by :func:`execute` (:func:`prepare_setups`), so a run
    stopped before or while they are prepared resumes like any other.
    """
    module = experiment(name)
    run = RunDir.create(out, run_name or name)
    run.write_json("config.json", to_dict(config))
    atomic_write_text(run.file("config.toml"), to_toml(config))
    run.update_meta(experiment=name, version=sm.__version__, argv=list(argv),
                    git=source_revision(), python=sys.version.split()[0],
                    created=timestamp(),
                    status="running", units=[u["key"] for u in module.units(config)])
    return run


def prepare_setups(run: RunDir, setups: SetupCache | None = None) -> int:
    """Prepare and write the setup of every seed of ``run`` that has none yet.

    ``setups`` shares the per-seed setups between runs (a sweep's children) that agree on
    every field preparing them reads; without it every missing seed is prepared here.
    Returns the number of setups written.
    """
    module, config = load_config(run)
    setups = setups or SetupCache()
    missing = [seed for seed in config.seeds if not run.setup_path(seed).exists()]
    for seed in missing:
        atomic_save_npz(run.setup_path(seed), setups.setup(module, config, seed))
    return len(missing)


def source_revision() -> dict[str, Any]:
    """The git commit of the source tree and whether it has uncommitted changes (read-only
    git queries; empty outside a checkout)."""
    root = str(Path(__file__).resolve().parents[1])
    try:
        commit = subprocess.run(["git", "rev-parse", "HEAD"], cwd=root, capture_output=True,
                                text=True, timeout=10, check=True).stdout.strip()
        status = subprocess.run(["git", "status", "--porcelain"], cwd=root,
                                capture_output=True, text=True, timeout=10,
                                check=True).stdout
    except (OSError, subprocess.SubprocessError):
        return {}
    return {"commit": commit, "dirty": bool(status.strip())}


def _pending(run: RunDir) -> list[tuple[RunDir, Unit]]:
    module, config = load_config(run)
    return [(run, unit) for unit in module.units(config) if not run.unit_done(unit["key"])]


def _run_one(run_path: str, unit: Unit, progress: Progress | None = None) -> str:
    """Run one unit (in this process or a worker)."""
    run = RunDir(run_path)
    module, config = load_config(run)
    progress = progress or Progress(quiet=True)
    try:
        module.run_unit(config, unit, run, progress)
    finally:
        progress.close()
    return unit["key"]


def _run_job(job: tuple[str, Unit]) -> str:
    return _run_one(*job)


def _init_worker() -> None:
    import torch

    # Ctrl-C reaches the whole process group; only the parent acts on it (it terminates
    # the workers, whose checkpoints are atomic), so no worker dies half-way on its own.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    torch.set_num_threads(1)


def execute(runs: Iterable[RunDir], workers: int = 1, quiet: bool = False,
            stop_after: int | None = None) -> None:
    """Prepare the missing setups of ``runs``, run every unfinished unit, then
    :func:`finalize` each run. Each call, finished or stopped, is recorded in every run's
    ``meta.json`` (:func:`record_invocation`).

    Parameters
    ----------
    runs : iterable of RunDir
    workers : int, default 1
        1 runs in this process (with per-unit progress bars); more uses a pool of
        spawned worker processes over all units of all runs. Ctrl-C, SIGTERM (see
        :func:`experiments.cli.main`) or a failing unit terminates the workers;
        ``--resume`` continues from the checkpoints.
    quiet : bool, default False
    stop_after : int, optional
        See :class:`Progress` (in-process only).
    """
    runs = list(runs)
    started, clock, outcome = timestamp(), time.perf_counter(), "stopped"
    for run in runs:
        run.update_meta(status="running", running_since=started)
    try:
        _run_units(runs, workers, quiet, stop_after)
        outcome = "complete"
    finally:  # also when stopped: a run resumed across sessions adds up its wall time
        seconds = time.perf_counter() - clock
        for run in runs:
            record_invocation(run, started, seconds, outcome)
    for run in runs:
        finalize(run)


def _run_units(runs: list[RunDir], workers: int, quiet: bool, stop_after: int | None
               ) -> None:
    setups = SetupCache()  # a sweep over, e.g., beta prepares each seed's setup once
    for run in runs:
        prepare_setups(run, setups)
    jobs = [job for run in runs for job in _pending(run)]
    if workers <= 1 or len(jobs) <= 1:
        progress = Progress(quiet=quiet, stop_after=stop_after)
        for run, unit in jobs:
            _run_one(str(run.path), unit, progress=progress)
        return
    if stop_after is not None:
        raise ValueError("stop_after needs workers=1")
    context = multiprocessing.get_context("spawn")
    # A multiprocessing pool, not concurrent.futures: leaving the ``with`` block on an
    # exception (Ctrl-C, a failed unit) terminates the workers at once, where an executor
    # waits for every queued unit (measured: a sweep hung on Ctrl-C).
    with context.Pool(workers, initializer=_init_worker) as pool, \
            tqdm(total=len(jobs), desc="units", disable=quiet) as bar:
        for key in pool.imap_unordered(_run_job, [(str(run.path), unit)
                                                  for run, unit in jobs]):
            bar.set_postfix_str(key, refresh=False)
            bar.update(1)


def record_invocation(run: RunDir, started: str, seconds: float, outcome: str) -> None:
    """Append one invocation (a start or a ``--resume``) to ``meta.json["invocations"]``
    (and clear ``running_since``, the start that :func:`execute` records while it runs).

    Parameters
    ----------
    run : RunDir
    started : str
        Local start time, ``YYYY-mm-ddTHH:MM:SS``.
    seconds : float
        Its wall time until its units were done or it was stopped (the units of a sweep's
        children run in one pool, so each child records the sweep's wall time).
    outcome : {"complete", "stopped"}
    """
    invocations = run.meta.get("invocations", [])
    invocations.append({"started": started, "wall_seconds": round(seconds, 1),
                        "outcome": outcome})
    status = {"stopped": {"status": "stopped"}}.get(outcome, {})  # finalize sets complete
    run.update_meta(invocations=invocations, running_since=None, **status)


def wall_seconds(meta: dict[str, Any]) -> float:
    """The wall time of all recorded invocations of a run (0 when none was recorded)."""
    return float(sum(i["wall_seconds"] for i in meta.get("invocations", [])))


def finalize(run: RunDir) -> dict[str, Any]:
    """Collect the units into ``metrics.npz`` and ``summary.json``, draw the plots."""
    module, config = load_config(run)
    metrics, summary = module.collect(config, run)
    atomic_save_npz(run.file("metrics.npz"), metrics)
    summary = {"experiment": run.meta["experiment"], "version": sm.__version__,
               "run": run.path.name, "wall_seconds": wall_seconds(run.meta), **summary}
    run.write_json("summary.json", summary)
    figures = plots.plot_run(run)
    run.update_meta(status="complete", finished=timestamp(),
                    plots=[p.name for p in figures])
    return summary
