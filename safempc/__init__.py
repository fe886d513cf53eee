"""safempc: safe learning-based model predictive control.

Users write ``import safempc as sm``; the common path needs nothing else.
"""

from __future__ import annotations

from importlib.metadata import PackageNotFoundError, version

from safempc.exceptions import (
    DimensionError,
    NonFiniteError,
    NotFittedError,
    ParameterError,
    SafeMPCError,
)
from safempc.polytope import Polytope

try:
    __version__ = version("safempc")
except PackageNotFoundError:  # pragma: no cover - running from a source tree
    __version__ = "0.0.0"

__all__ = [
    "__version__",
    "SafeMPCError",
    "DimensionError",
    "NonFiniteError",
    "ParameterError",
    "NotFittedError",
    "Polytope",
]
