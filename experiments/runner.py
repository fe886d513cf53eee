"""Running the units of one or several runs, in process, in worker processes or on Dask.

A run is split into independent *units* (one horizon, seed and setting each). A unit
checkpoints after every completed iteration (or writes its result at once, when it is
cheap), so a killed run resumes exactly: finished units are skipped, checkpointed units
continue from their checkpoint, and the others start. Units run on any executor
(:mod:`experiments.executors`): they get what they read with the task and send back
their checkpoints and results, which only this process (the coordinator) writes, each
file atomically. Worker processes use one torch thread each.
"""

from __future__ import annotations

import subprocess
import sys
import time
from concurrent.futures import FIRST_COMPLETED, wait
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

from tqdm import tqdm

import safempc as sm
from experiments.config import ConfigError, to_dict, to_toml
from experiments import plots
from experiments.executors import Backend, open_backend
from experiments.progress import Progress
from experiments.registry import Unit, experiment, load_config
from experiments.results import (RunDir, atomic_save_npz, atomic_write_text, load_npz,
                                 timestamp)
from experiments.setup_cache import SetupCache
from experiments.unit_io import Checkpoint, UnitResult, UnitTask, run_task

__all__ = ["start_run", "prepare_setups", "source_revision", "execute", "finalize",
           "record_invocation", "wall_seconds"]

#: Seconds between reads of the checkpoint channel while the units run.
_POLL_SECONDS = 0.2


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
    """The unfinished units of ``run`` (and away with the checkpoint of a finished one,
    which a kill between writing its result and dropping its checkpoint leaves)."""
    module, config = load_config(run)
    pending = []
    for unit in module.units(config):
        if run.unit_done(unit["key"]):
            run.checkpoint_path(unit["key"]).unlink(missing_ok=True)
        else:
            pending.append((run, unit))
    return pending


def _task(run: RunDir, unit: Unit) -> UnitTask:
    """What the unit reads, from the run directory (the coordinator's side)."""
    _, config = load_config(run)
    checkpoint = run.checkpoint_path(unit["key"])
    return UnitTask(str(run.path), run.meta["experiment"], config, dict(unit),
                    load_npz(run.setup_path(unit["seed"])),
                    load_npz(checkpoint) if checkpoint.exists() else None)


class _Coordinator:
    """The one writer of the units' files: checkpoints as they arrive, then results.

    A checkpoint is written only while its unit is unfinished and only if it is newer
    than the one on disk, so a late one (a queue gives no order against the result)
    never overwrites a finished unit's state.
    """

    def __init__(self, runs: Sequence[RunDir]) -> None:
        self.runs = {str(run.path): run for run in runs}
        self.finished: dict[str, list[str]] = {run_id: [] for run_id in self.runs}
        #: Per run, the finished units that continued from a checkpoint, and from where.
        self.resumed: dict[str, dict[str, int]] = {run_id: {} for run_id in self.runs}
        self._written: dict[tuple[str, str], int] = {}

    def put(self, message: Checkpoint) -> None:
        """Write a checkpoint (the channel of a unit run in this process)."""
        run, where = self.runs[message.run_id], (message.run_id, message.key)
        if (message.key in self.finished[message.run_id] or run.unit_done(message.key)
                or message.completed <= self._written.get(where, 0)):
            return
        atomic_save_npz(run.checkpoint_path(message.key), message.arrays)
        self._written[where] = message.completed

    def finish(self, result: UnitResult) -> None:
        """Write a finished unit: its further files, then its metrics (which mark it
        finished), then drop its checkpoint."""
        run = self.runs[result.run_id]
        for relative, arrays in result.files.items():
            atomic_save_npz(run.file(relative), arrays)
        run.save_unit(result.key, result.arrays)
        self.finished[result.run_id].append(result.key)
        if result.started:
            self.resumed[result.run_id][result.key] = result.started


def execute(runs: Iterable[RunDir], workers: int = 1, quiet: bool = False,
            stop_after: int | None = None, backend: Backend | None = None) -> None:
    """Prepare the missing setups of ``runs``, run every unfinished unit, then
    :func:`finalize` each run. Each call, finished or stopped, is recorded in every run's
    ``meta.json`` (:func:`record_invocation`).

    The units run in this process, in local worker processes or on ``backend``; wherever
    they run, only this process writes their files (:mod:`experiments.unit_io`).

    Parameters
    ----------
    runs : iterable of RunDir
    workers : int, default 1
        Without ``backend``: 1 runs in this process (with per-unit progress bars); more
        opens a ``local`` backend of that many spawned worker processes over all units
        of all runs.
    quiet : bool, default False
    stop_after : int, optional
        See :class:`Progress` (in process only).
    backend : Backend, optional
        An open executor (:func:`experiments.executors.open_backend`); Ctrl-C, SIGTERM
        (see :func:`experiments.cli.main`) or a failing unit aborts it; ``--resume``
        continues from the checkpoints.
    """
    runs = list(runs)
    started, clock, outcome = timestamp(), time.perf_counter(), "stopped"
    coordinator = _Coordinator(runs)
    for run in runs:
        run.update_meta(status="running", running_since=started)
    try:
        _run_units(runs, coordinator, workers, quiet, stop_after, backend)
        outcome = "complete"
    finally:  # also when stopped: a run resumed across sessions adds up its wall time
        seconds = time.perf_counter() - clock
        for run in runs:
            record_invocation(run, started, seconds, outcome,
                              coordinator.finished[str(run.path)],
                              coordinator.resumed[str(run.path)])
    for run in runs:
        finalize(run)


def _run_units(runs: list[RunDir], coordinator: _Coordinator, workers: int, quiet: bool,
               stop_after: int | None, backend: Backend | None) -> None:
    setups = SetupCache()  # a sweep over, e.g., beta prepares each seed's setup once
    for run in runs:
        prepare_setups(run, setups)
    jobs = [job for run in runs for job in _pending(run)]
    if backend is None and (workers <= 1 or len(jobs) <= 1):
        progress = Progress(quiet=quiet, stop_after=stop_after)
        for run, unit in jobs:
            coordinator.finish(run_task(_task(run, unit), coordinator, progress))
        return
    if stop_after is not None:
        raise ConfigError("--stop-after needs --workers 1 and the local executor")
    if backend is None:
        with open_backend("local", workers) as local:
            _run_on(local, jobs, coordinator, quiet)
    else:
        _run_on(backend, jobs, coordinator, quiet)


def _run_on(backend: Backend, jobs: list[tuple[RunDir, Unit]], coordinator: _Coordinator,
            quiet: bool) -> None:
    """Submit every unit to ``backend`` and write checkpoints and results as they come;
    the bar counts the units finished anywhere in the pool or cluster."""
    futures = {backend.submit(_task(run, unit)): unit["key"] for run, unit in jobs}
    pending = set(futures)
    try:
        with tqdm(total=len(jobs), desc=f"units ({backend.name})", disable=quiet) as bar:
            while pending:
                done, pending = wait(pending, timeout=_POLL_SECONDS,
                                     return_when=FIRST_COMPLETED)
                for message in backend.drain():
                    coordinator.put(message)
                for future in done:
                    coordinator.finish(future.result())  # a unit's error is raised here
                    bar.set_postfix_str(futures[future], refresh=False)
                    bar.update(1)
    except BaseException:  # Ctrl-C, SIGTERM or a failed unit: stop the others at once
        backend.abort()
        raise


def record_invocation(run: RunDir, started: str, seconds: float, outcome: str,
                      units: Sequence[str] = (), resumed: Mapping[str, int] | None = None
                      ) -> None:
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
    units : sequence of str, optional
        The keys of the units this invocation finished (and wrote), in the order they
        finished.
    resumed : mapping of str to int, optional
        Those of them that continued from a checkpoint: the iterations it held.
    """
    invocations = run.meta.get("invocations", [])
    invocations.append({"started": started, "wall_seconds": round(seconds, 1),
                        "outcome": outcome, "units": list(units),
                        "resumed": dict(resumed or {})})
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
