"""Exceptions raised by safempc.

The input-validation errors are shared with the ``models`` and ``solvers`` packages and
re-exported here, so ``except safempc.exceptions.DimensionError`` catches them wherever
they were raised. All derive from :class:`SafeMPCError` and a built-in exception.
"""

from __future__ import annotations

from safempc.models.exceptions import (
    DimensionError,
    NonFiniteError,
    NotFittedError,
    ParameterError,
    SafeMPCError,
)

__all__ = [
    "SafeMPCError",
    "DimensionError",
    "NonFiniteError",
    "ParameterError",
    "NotFittedError",
]


class PlanningError(SafeMPCError, RuntimeError):
    """In strict mode: no feasible, verified plan was found at this step."""


class BackupWarning(UserWarning):
    """The controller has found no plan for many steps in a row and runs on its backup."""


class OutsideConstraintsWarning(UserWarning):
    """``step`` was given a state outside the state constraints, where no guarantee holds."""


__all__ += ["PlanningError", "BackupWarning", "OutsideConstraintsWarning"]
