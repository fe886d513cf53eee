"""Shared pytest configuration: the ``slow`` marker and its ``--run-slow`` switch.

Tests marked ``slow`` run in every session. Without ``--run-slow`` they receive
``long_run == False`` and run a short form (fewer steps, seeds or samples); with it, the
full form. CI runs the short form.
"""

from __future__ import annotations

import pytest


def pytest_addoption(parser: pytest.Parser) -> None:
    parser.addoption("--run-slow", action="store_true", default=False,
                     help="run the long form of tests marked slow")


@pytest.fixture
def long_run(request: pytest.FixtureRequest) -> bool:
    """Whether the long form of a slow test was requested (``--run-slow``)."""
    return bool(request.config.getoption("--run-slow"))
