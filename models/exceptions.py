"""The exception hierarchy of safempc and its models.

Every error that ``safempc`` and ``safempc.models`` raise for bad input derives from
:class:`SafeMPCError` and from the built-in exception a caller would expect
(``ValueError`` for a wrong value, ``RuntimeError`` for a call in the wrong state), as
python-control does.

The classes live in ``models`` because ``models`` is a leaf package that the core may
import; :mod:`safempc.exceptions` re-exports them, and users catch them from there.
``safempc.solvers`` is a leaf too and may not import ``models``: its
:class:`safempc.solvers.SolverInputError` derives from ``ValueError`` only, not from
:class:`SafeMPCError`.
"""

from __future__ import annotations

__all__ = [
    "SafeMPCError",
    "DimensionError",
    "NonFiniteError",
    "ParameterError",
    "NotFittedError",
]


class SafeMPCError(Exception):
    """Base class of the errors raised by safempc and safempc.models."""


class DimensionError(SafeMPCError, ValueError):
    """An array argument has the wrong number of dimensions or the wrong shape."""


class NonFiniteError(SafeMPCError, ValueError):
    """An array argument holds NaN or infinite entries."""


class ParameterError(SafeMPCError, ValueError):
    """A parameter has a value outside its admissible range.

    Examples: a negative mass, a non-positive sample period, an indefinite shape matrix,
    an empty or unbounded polytope.
    """


class NotFittedError(SafeMPCError, RuntimeError):
    """A learned model was used before ``fit`` was called."""
