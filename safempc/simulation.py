"""Closed-loop simulation of a controller on a true plant, with a saveable record."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray

from safempc.models._validation import as_vector, check_count
from safempc.solvers.interrupts import signals_reraised

__all__ = ["SimulationRecord", "simulate"]

_VIOLATION_TOL = 1e-9


class _Plant(Protocol):
    n_x: int
    n_u: int
    input_lower: NDArray[np.float64]
    input_upper: NDArray[np.float64]
    state_constraints: tuple[NDArray[np.float64], NDArray[np.float64]] | None

    def step(self, x: NDArray[np.float64], u: NDArray[np.float64],
             rng: np.random.Generator | None = None) -> NDArray[np.float64]: ...


@dataclass
class SimulationRecord:
    """States, inputs and per-step controller records of one closed-loop run.

    Attributes
    ----------
    states : ndarray, shape (n_steps + 1, n_x)
    inputs : ndarray, shape (n_steps, n_u)
    feasible : ndarray of bool, shape (n_steps,)
        A new verified plan was found at the step (all False for a controller without
        ``info``).
    sources : ndarray of str, shape (n_steps,)
        ``"plan"``, ``"shifted"``, ``"backup"`` (or ``""``).
    plan_steps : ndarray of int, shape (n_steps,)
    solve_times : ndarray, shape (n_steps,)
    iterations : ndarray of int, shape (n_steps,)
    statuses : ndarray of str, shape (n_steps,)
    min_margins : ndarray, shape (n_steps,)
    input_violations : ndarray of bool, shape (n_steps,)
        The applied input left the plant's input bounds.
    state_violations : ndarray of bool, shape (n_steps + 1,)
        The state left the plant's state constraints.
    metadata : dict
        JSON-serialisable description of the run.
    """

    states: NDArray[np.float64]
    inputs: NDArray[np.float64]
    feasible: NDArray[np.bool_]
    sources: NDArray[np.str_]
    plan_steps: NDArray[np.int64]
    solve_times: NDArray[np.float64]
    iterations: NDArray[np.int64]
    statuses: NDArray[np.str_]
    min_margins: NDArray[np.float64]
    input_violations: NDArray[np.bool_]
    state_violations: NDArray[np.bool_]
    metadata: dict[str, Any] = field(default_factory=dict)

    _ARRAYS = ("states", "inputs", "feasible", "sources", "plan_steps", "solve_times",
               "iterations", "statuses", "min_margins", "input_violations",
               "state_violations")

    @property
    def n_steps(self) -> int:
        """Number of steps simulated."""
        return int(self.inputs.shape[0])

    @property
    def n_violations(self) -> int:
        """Steps with a state or input constraint violation."""
        return int(np.count_nonzero(self.input_violations)
                   + np.count_nonzero(self.state_violations))

    def source_counts(self) -> dict[str, int]:
        """How often each input source was used."""
        names, counts = np.unique(self.sources, return_counts=True)
        return {str(n): int(c) for n, c in zip(names, counts)}

    def save(self, path: str | Path) -> Path:
        """Write the record to ``path`` (``.npz``) atomically; returns the path."""
        path = Path(path)
        if path.suffix != ".npz":
            path = path.with_suffix(".npz")
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + ".tmp.npz")
        arrays = {name: getattr(self, name) for name in self._ARRAYS}
        np.savez(tmp, metadata=np.array(json.dumps(self.metadata)), **arrays)
        tmp.replace(path)
        return path

    @classmethod
    def load(cls, path: str | Path) -> "SimulationRecord":
        """Read a record written by :meth:`save`."""
        with np.load(Path(path), allow_pickle=False) as data:
            arrays = {name: data[name] for name in cls._ARRAYS}
            metadata = json.loads(str(data["metadata"]))
        return cls(metadata=metadata, **arrays)


def _outside(points: NDArray[np.float64], constraints: Any) -> NDArray[np.bool_]:
    """Rows of ``points`` outside ``(H, h)`` or a Polytope, beyond the tolerance."""
    H, h = (constraints.H, constraints.h) if hasattr(constraints, "H") else constraints
    return np.any(points @ np.asarray(H).T > np.asarray(h) + _VIOLATION_TOL, axis=1)


def simulate(plant: _Plant, controller: Any, x0: ArrayLike, n_steps: int, *,
             learn: bool = True, rng: np.random.Generator | None = None,
             callback: Callable[[int, NDArray[np.float64], NDArray[np.float64]], None]
             | None = None, metadata: dict[str, Any] | None = None) -> SimulationRecord:
    """Run ``controller`` on ``plant`` in closed loop.

    Parameters
    ----------
    plant : plant
        The true system: ``step(x, u, rng)``, input bounds, state constraints.
    controller : controller
        ``step(x) -> u``; its ``info`` (a :class:`safempc.plan.StepInfo`) is recorded when
        present; with ``learn``, ``update_model(x, u, x_next)`` is called every step.
    x0 : array_like, shape (n_x,)
    n_steps : int
    learn : bool, default True
    rng : numpy.random.Generator, optional
        Process noise of the plant; ``None`` simulates without noise.
    callback : callable, optional
        ``callback(t, x, u)`` after each step.
    metadata : dict, optional
        Stored with the record.

    Returns
    -------
    SimulationRecord
        A violation is a step outside the plant's constraints or outside the controller's
        own (``controller.config.state_constraints`` and ``input_constraints``, when it
        has them): a controller configured tighter than the plant must keep its own.
    """
    n = check_count(n_steps, "n_steps")
    x = as_vector(x0, "x0", plant.n_x)
    states = np.empty((n + 1, plant.n_x))
    inputs = np.empty((n, plant.n_u))
    feasible = np.zeros(n, bool)
    sources = np.full(n, "", dtype="<U8")
    plan_steps = np.full(n, -1, dtype=np.int64)
    solve_times = np.zeros(n)
    iterations = np.zeros(n, dtype=np.int64)
    statuses = np.full(n, "", dtype="<U64")
    margins = np.full(n, np.nan)
    states[0] = x
    for t in range(n):
        # Ctrl-C anywhere in the step (controller, plant, model update) stops the loop:
        # CasADi can turn it into a failed solve or another exception (TubeMPC.step).
        with signals_reraised():
            u = np.asarray(controller.step(x), dtype=float).reshape(plant.n_u)
            info = getattr(controller, "info", None)
            if info is not None:
                feasible[t] = info.feasible
                sources[t] = getattr(info.source, "value", str(info.source))
                plan_steps[t] = info.plan_step
                solve_times[t] = info.solve_time
                iterations[t] = info.iterations
                statuses[t] = str(info.status)[:64]
                margins[t] = info.min_margin
            x_next = plant.step(x, u, rng)
            if learn:
                controller.update_model(x, u, x_next)
            inputs[t] = u
            states[t + 1] = x_next
            if callback is not None:
                callback(t, x, u)
            x = x_next
    input_violations = np.any((inputs < plant.input_lower - _VIOLATION_TOL)
                              | (inputs > plant.input_upper + _VIOLATION_TOL), axis=1)
    state_violations = np.zeros(n + 1, bool)
    config = getattr(controller, "config", None)
    state_sets = [plant.state_constraints, getattr(config, "state_constraints", None)]
    for constraints in state_sets:
        if constraints is not None:
            state_violations |= _outside(states, constraints)
    input_set = getattr(config, "input_constraints", None)
    if input_set is not None:
        input_violations |= _outside(inputs, input_set)
    return SimulationRecord(states=states, inputs=inputs, feasible=feasible, sources=sources,
                            plan_steps=plan_steps, solve_times=solve_times,
                            iterations=iterations, statuses=statuses, min_margins=margins,
                            input_violations=input_violations,
                            state_violations=state_violations,
                            metadata=dict(metadata or {}))
