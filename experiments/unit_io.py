"""One unit as a task: everything it reads travels with it, everything it writes comes back.

A unit runs where an executor puts it: in this process, a local worker process or a Dask
worker on another machine, which need not see the run directory. So a unit never touches
the run directory. The coordinator (the process that runs the command) reads what the
unit needs into a :class:`UnitTask` (the configuration, the seed's setup and the unit's
checkpoint, if it has one); :func:`run_task` runs the unit against a :class:`UnitIO`, which
sends each checkpoint over a *channel* to the coordinator and collects the finished unit's
metrics and files into a :class:`UnitResult`, returned as the task's value. Only the
coordinator writes files, each atomically (:mod:`experiments.results`).

A channel is any object with ``put(message)`` that pickles to the worker (a queue);
``None`` drops the checkpoints (the unit then resumes from its start).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Mapping, Sequence

import numpy as np

from experiments.progress import Progress
from experiments.results import restore_rng, rng_state

__all__ = ["UnitTask", "UnitResult", "Checkpoint", "UnitIO", "run_task"]


@dataclass(frozen=True)
class UnitTask:
    """What one unit reads, sent to the worker that runs it.

    Parameters
    ----------
    run_id : str
        The run directory's path on the coordinator (only a name to the worker).
    experiment : str
        The experiment's name (:data:`experiments.registry.EXPERIMENTS`).
    config : frozen dataclass
        The run's configuration.
    unit : dict
        The unit (its ``key``, ``seed`` and the experiment's fields).
    setup : dict of ndarray
        The learning setup of the unit's seed.
    checkpoint : dict of ndarray, optional
        The unit's last checkpoint (with ``completed`` and ``rng``), None to start afresh.
    """

    run_id: str
    experiment: str
    config: Any
    unit: dict[str, Any]
    setup: dict[str, np.ndarray]
    checkpoint: dict[str, np.ndarray] | None = None


@dataclass(frozen=True)
class Checkpoint:
    """A unit's state after ``arrays["completed"]`` iterations, sent to the coordinator."""

    run_id: str
    key: str
    arrays: dict[str, np.ndarray]

    @property
    def completed(self) -> int:
        """Completed iterations."""
        return int(self.arrays["completed"])


@dataclass(frozen=True)
class UnitResult:
    """A finished unit, the task's return value.

    Attributes
    ----------
    run_id, key : str
    arrays : dict of ndarray
        ``units/<key>.npz``.
    files : dict of str to dict of ndarray
        Further ``.npz`` files of the unit, by path relative to the run directory
        (written before the unit file, which marks the unit finished).
    started : int
        The completed iterations it continued from (0: it started afresh).
    """

    run_id: str
    key: str
    arrays: dict[str, np.ndarray]
    files: dict[str, dict[str, np.ndarray]] = field(default_factory=dict)
    started: int = 0


class UnitIO:
    """What a unit's ``run_unit`` reads and writes, in memory (no file access).

    Parameters
    ----------
    task : UnitTask
    channel : object with ``put``, optional
        Receives a :class:`Checkpoint` after every completed iteration.
    """

    def __init__(self, task: UnitTask, channel: Any = None) -> None:
        self.task, self.channel = task, channel
        self.result: UnitResult | None = None
        self._files: dict[str, dict[str, np.ndarray]] = {}
        self._started = 0

    def setup(self, seed: int) -> dict[str, np.ndarray]:
        """The learning setup of ``seed`` (the unit's own seed)."""
        if seed != self.task.unit["seed"]:
            raise KeyError(f"seed {seed}: the task carries the setup of seed "
                           f"{self.task.unit['seed']} only")
        return self.task.setup

    def resume_unit(self, key: str, metrics: dict[str, np.ndarray], seed: Sequence[int]
                    ) -> tuple[int, np.random.Generator, dict[str, np.ndarray]]:
        """Where the unit starts: ``(completed, rng, metrics)`` from the task's checkpoint,
        or ``(0, default_rng(seed), metrics)`` (the given empty metrics) without one
        (as :meth:`experiments.results.RunDir.resume_unit`)."""
        self._check(key)
        checkpoint = self.task.checkpoint
        if checkpoint is None:
            return 0, np.random.default_rng(list(seed)), metrics
        self._started = int(checkpoint["completed"])
        return (self._started, restore_rng(checkpoint["rng"]),
                {name: checkpoint[name].copy() for name in metrics})

    def save_checkpoint(self, key: str, metrics: Mapping[str, Any], completed: int,
                        rng: np.random.Generator) -> None:
        """Send the unit's state after ``completed`` iterations to the coordinator (a
        copy: the unit goes on changing its arrays while a queue may still pickle them)."""
        self._check(key)
        if self.channel is None:
            return
        arrays = {name: np.array(value, copy=True) for name, value in metrics.items()}
        arrays.update(completed=np.array(completed), rng=rng_state(rng))
        self.channel.put(Checkpoint(self.task.run_id, key, arrays))

    def save_file(self, relative: str, arrays: Mapping[str, Any]) -> None:
        """A further ``.npz`` file of the unit (``records/<key>.npz``, say)."""
        self._files[relative] = {name: np.asarray(value) for name, value in arrays.items()}

    def save_unit(self, key: str, arrays: Mapping[str, Any]) -> None:
        """The finished unit's metrics (the task's result)."""
        self._check(key)
        self.result = UnitResult(self.task.run_id, key,
                                 {name: np.asarray(value) for name, value in arrays.items()},
                                 dict(self._files), self._started)

    def _check(self, key: str) -> None:
        if key != self.task.unit["key"]:
            raise KeyError(f"unit {key!r}: this task runs {self.task.unit['key']!r}")


def run_task(task: UnitTask, channel: Any = None, progress: Progress | None = None,
             one_thread: bool = False) -> UnitResult:
    """Run one unit (in this process or on a worker) and return its result.

    Parameters
    ----------
    task : UnitTask
    channel : object with ``put``, optional
        Where the checkpoints go (see :class:`UnitIO`).
    progress : Progress, optional
        Per-iteration bars (in process); none on a worker.
    one_thread : bool, default False
        Use one torch thread (a worker: several share the machine's cores).
    """
    from experiments.registry import experiment

    if one_thread:
        import torch

        torch.set_num_threads(1)
    io = UnitIO(task, channel)
    progress = progress or Progress(quiet=True)
    try:
        experiment(task.experiment).run_unit(task.config, task.unit, io, progress)
    finally:
        progress.close()
    if io.result is None:
        raise RuntimeError(f"unit {task.unit['key']} ended without save_unit")
    return io.result
