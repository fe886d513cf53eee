"""The experiments and what each provides: the one place that names them.

An experiment is a module that satisfies :class:`Experiment`; :data:`EXPERIMENTS` maps
its command-line name to the module. The runner, the command line, ``status``, ``sweep``
and the plots read every experiment through :func:`experiment` (or :func:`load_config`,
for an existing run), so adding one is a module and a line here.

Its units come from its :meth:`Experiment.units` alone: a unit's ``key`` names its files
(``units/<key>.npz``, ``checkpoints/<key>.npz``), and whoever needs the unit of a horizon
and a seed finds it there (:func:`experiments.units.find_unit`,
:func:`experiments.units.group_units`) rather than writing its key again.
"""

from __future__ import annotations

import dataclasses
import importlib
import inspect
from typing import Any, Callable, Mapping, Protocol, Sequence, runtime_checkable

import numpy as np

from experiments.config import LEGACY_DEFAULTS, CommonConfig, resolve
from experiments.progress import Progress
from experiments.results import RunDir
from experiments.unit_io import UnitIO

__all__ = ["Experiment", "EXPERIMENTS", "Unit", "Finished", "Drawer", "experiment",
           "load_config"]

#: Experiment name (the sub-command) -> module implementing :class:`Experiment`.
EXPERIMENTS: dict[str, str] = {"static": "experiments.static_exploration",
                               "dynamic": "experiments.dynamic_exploration",
                               "cartpole": "experiments.cartpole_episodes"}

#: One unit: ``"key"`` (its file name), ``"seed"`` and the experiment's own fields
#: (``"horizon"``, ``"setting"``, ``"controller"``, ...).
Unit = dict[str, Any]
#: Finished units with their metrics, ``(unit, metrics)`` pairs.
Finished = list[tuple[Unit, dict[str, np.ndarray]]]
#: ``draw(run, config, units) -> (figure, file stem)``: one figure of a run.
Drawer = Callable[[RunDir, Any, Sequence[Unit]], tuple[Any, str]]


@runtime_checkable
class Experiment(Protocol):
    """What an experiment module provides (a module satisfies it structurally).

    The ``config`` every function takes is an instance of the module's ``Config``.

    Attributes
    ----------
    DESCRIPTION : str
        One line, the sub-command's help.
    Config : type
        The frozen configuration dataclass (a :class:`~experiments.config.CommonConfig`);
        its defaults are the full experiment.
    QUICK : mapping
        The ``--quick`` overrides.
    ITERATIONS_FIELD : str
        The field that ``--iterations`` sets and that counts a unit's progress.
    PLOTS : tuple of Drawer
        The figures of a run (:func:`experiments.plots.plot_run`).
    markdown_table : callable or None
        ``markdown_table(config, finished) -> str``, the table that ``status --markdown``
        prints; None if the experiment has none.
    """

    DESCRIPTION: str
    Config: type[CommonConfig]
    QUICK: Mapping[str, Any]
    ITERATIONS_FIELD: str
    PLOTS: tuple[Drawer, ...]
    markdown_table: Callable[[Any, Finished], str] | None

    def units(self, config: Any) -> list[Unit]:
        """Every unit of a run, in a fixed order; the only source of unit keys."""

    def prepare_seed(self, config: Any, seed: int) -> dict[str, np.ndarray]:
        """The learning setup of one seed (read through plain attribute access only, see
        :mod:`experiments.setup_cache`)."""

    def run_unit(self, config: Any, unit: Unit, io: UnitIO, progress: Progress) -> None:
        """Run (or continue from its checkpoint) one unit and hand its metrics to ``io``
        (:class:`~experiments.unit_io.UnitIO`: the unit reads its setup and checkpoint
        from it and saves through it, never the run directory, since it may run on a
        machine that does not see it)."""

    def collect(self, config: Any, run: RunDir
                ) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        """``metrics.npz`` and ``summary.json`` (with its ``rows``) of a finished run."""

    def summary_row(self, config: Any, unit: Unit, metrics: dict[str, np.ndarray]
                    ) -> dict[str, Any]:
        """The summary row of one finished unit."""

    def status_rows(self, config: Any, finished: Finished
                    ) -> tuple[str, list[dict[str, Any]]]:
        """The table that ``status`` prints for the finished units: a heading (empty for
        none) and its rows."""

    def overlay(self, ax: Any, run: RunDir, config: Any, units: Sequence[Unit],
                label: str) -> None:
        """Draw the run's main curves into ``ax`` (``plot`` of several runs), their labels
        prefixed with ``label``."""


def experiment(name: str) -> Experiment:
    """The module of experiment ``name``.

    Raises
    ------
    KeyError
        ``name`` is not in :data:`EXPERIMENTS`.
    TypeError
        Its module lacks a member of :class:`Experiment`.
    """
    if name not in EXPERIMENTS:
        raise KeyError(f"unknown experiment {name!r}; choose from {sorted(EXPERIMENTS)}")
    module = importlib.import_module(EXPERIMENTS[name])
    if not isinstance(module, Experiment):
        missing = [member for member in _MEMBERS if not hasattr(module, member)]
        raise TypeError(f"{module.__name__} is no Experiment: it lacks {missing}")
    return module


def load_config(run: RunDir) -> tuple[Experiment, Any]:
    """The experiment and the resolved configuration of an existing run.

    Read from ``config.toml``, not ``config.json``: JSON has no infinity
    (``solver_max_cpu_time = inf``). Fields the file lacks (a run older than the field)
    take their :data:`experiments.config.LEGACY_DEFAULTS` value, so an old run resumes
    with the settings it started with.
    """
    module = experiment(run.meta["experiment"])
    names = {f.name for f in dataclasses.fields(module.Config)}
    legacy = {k: v for k, v in LEGACY_DEFAULTS.items() if k in names}
    return module, resolve(module.Config, legacy, run.file("config.toml"))


#: The members of :class:`Experiment`, for the error message of a module that lacks some.
_MEMBERS = (*Experiment.__annotations__,
            *(name for name, value in vars(Experiment).items()
              if inspect.isfunction(value) and not name.startswith("_")))
