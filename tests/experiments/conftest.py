"""Helpers of the experiment-runner tests: run the CLI in process, compare metrics.

``experiments`` is not installed; it is imported from the repository root, so run the
suite from there with ``python -m pytest`` (or set ``pythonpath = ["."]`` for pytest).
"""

from __future__ import annotations

from pathlib import Path
from typing import Callable

import numpy as np
import pytest

from experiments.cli import main
from experiments.results import load_npz

#: Metrics that measure wall time and so differ between identical runs.
TIMING = ("solve_time", "solve_times")
#: A cheaper learning setup than ``--quick``'s (whose hyperparameter fit and Lipschitz
#: estimate took most of a small run's time), for tests whose checks do not depend on the
#: GP's quality.
SMALL_SETUP = ("--set", "n_hyper=20", "--set", "hyper_iterations=5",
               "--set", "lipschitz_samples=20")


def run_cli(args: list[str], out: Path, expect: int = 0) -> Path:
    """Run ``python -m experiments ARGS --out OUT --quiet`` in process; the new run dir."""
    before = set(out.iterdir()) if out.exists() else set()
    code = main([*args, "--out", str(out), "--quiet"])
    assert code == expect
    new = sorted(set(out.iterdir()) - before)
    assert len(new) == 1, new
    return new[0]


def assert_same_metrics(a: Path, b: Path) -> None:
    """The two runs' ``metrics.npz`` hold the same arrays, bit for bit (timings aside)."""
    ma, mb = load_npz(a / "metrics.npz"), load_npz(b / "metrics.npz")
    assert ma.keys() == mb.keys()
    compared = 0
    for name in ma:
        if name.rsplit("/", 1)[-1] in TIMING:
            continue
        np.testing.assert_array_equal(ma[name], mb[name], err_msg=name)
        compared += 1
    assert compared > 3


@pytest.fixture(scope="session")
def cli() -> Callable[..., Path]:
    """:func:`run_cli`."""
    return run_cli


@pytest.fixture(scope="session")
def same_metrics() -> Callable[[Path, Path], None]:
    """:func:`assert_same_metrics`."""
    return assert_same_metrics


@pytest.fixture(scope="session")
def small_setup() -> list[str]:
    """:data:`SMALL_SETUP`, as command-line arguments."""
    return list(SMALL_SETUP)


@pytest.fixture(scope="session")
def quick_run(tmp_path_factory: pytest.TempPathFactory) -> Callable[[str], Path]:
    """``quick_run(name)``: one cached ``--quick`` run of experiment ``name``."""
    cache: dict[str, Path] = {}

    def get(name: str) -> Path:
        if name not in cache:
            cache[name] = run_cli([name, "--quick"], tmp_path_factory.mktemp(name))
        return cache[name]

    return get
