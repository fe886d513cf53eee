"""The command-line arguments that several diagnostics share: one run directory of a given
experiment, a horizon and a start state, each refused with the parser's error (exit 2)."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from experiments.registry import load_config
from experiments.results import RunDir


def run_of(parser: argparse.ArgumentParser, path: Path, experiment: str, what: str
           ) -> tuple[RunDir, Any]:
    """The run at ``path`` and its configuration; a parser error unless it is a run of
    ``experiment`` (``what`` names it in the message, e.g. "a cart-pole run")."""
    try:
        run = RunDir(path)
        _, config = load_config(run)
    except FileNotFoundError as error:
        parser.error(f"{path} is not a run directory ({error})")
    if run.meta.get("experiment") != experiment:
        parser.error(f"{path} is not {what}")
    return run, config


def horizon_of(parser: argparse.ArgumentParser, horizon: int) -> int:
    """``horizon``, or a parser error unless it is >= 1."""
    if horizon < 1:
        parser.error("--horizon must be >= 1")
    return horizon


def state_of(parser: argparse.ArgumentParser, text: str, n_x: int) -> NDArray[np.float64]:
    """The comma-separated ``--state``, shape (n_x,), or a parser error."""
    state = np.array([float(v) for v in text.split(",")])
    if state.shape != (n_x,):
        parser.error(f"--state needs {n_x} values, got {text!r}")
    return state
