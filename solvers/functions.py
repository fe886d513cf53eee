"""CasADi functions made fast to call many times: JIT compilation and buffered calls.

- :func:`jit_options` / :func:`jitted`: CasADi's JIT through the system's C compiler
  (``compiler="shell"``), with no optimisation flag (on the tube MPC graphs ``-O1`` compiled
  for longer and evaluated slower than none). The generated sources and libraries go to a
  temporary directory of this process, removed at exit, not to the working directory.
- :func:`jit_working_directory`: ``casadi.nlpsol`` writes the C source of its JIT into
  the working directory whatever ``jit_options`` say (and removes it from the options'
  directory, so it stays behind); building a JIT solver inside this block puts it, like
  the rest, in the temporary directory.
- :class:`BufferedFunction`: evaluation through CasADi's zero-copy buffer into arrays
  allocated once, which skips the conversion of arguments and results per call.
"""

from __future__ import annotations

import atexit
import os
import shutil
import tempfile
from contextlib import contextmanager
from typing import Any, Iterator

import casadi as ca
import numpy as np
from numpy.typing import NDArray

__all__ = ["JIT_OPTIONS", "BufferedFunction", "jit_options", "jit_working_directory",
           "jitted"]

#: CasADi's JIT settings (:func:`jit_options` adds the directory of the compiler's files).
JIT_OPTIONS: dict[str, Any] = {"jit": True, "compiler": "shell",
                               "jit_options": {"verbose": False}}
_DIRECTORY: list[str] = []


def jit_options() -> dict[str, Any]:
    """The options of a JIT-compiled ``casadi.Function`` or ``casadi.nlpsol``.

    Returns
    -------
    dict
        :data:`JIT_OPTIONS` with the compiler's files in a temporary directory of this
        process (created on the first call).
    """
    if not _DIRECTORY:
        directory = tempfile.mkdtemp(prefix="safempc-jit-")
        atexit.register(shutil.rmtree, directory, True)
        _DIRECTORY.append(directory)
    return {**JIT_OPTIONS, "jit_options": {**JIT_OPTIONS["jit_options"],
                                           "directory": _DIRECTORY[0] + os.sep}}


@contextmanager
def jit_working_directory(active: bool = True) -> Iterator[None]:
    """Within the block, the working directory is that of :func:`jit_options`' files
    (if ``active``); the previous one is restored after it, also on an exception.

    The change is process-wide, so use it only around building a solver, which is short.
    """
    if not active:
        yield
        return
    previous = os.getcwd()
    os.chdir(jit_options()["jit_options"]["directory"])
    try:
        yield
    finally:
        os.chdir(previous)


def jitted(function: ca.Function) -> ca.Function:
    """``function`` behind a JIT-compiled wrapper with the same inputs, outputs and
    sparsity (compiled here, once).

    Parameters
    ----------
    function : casadi.Function

    Returns
    -------
    casadi.Function
        Named ``function.name() + "_jit"``.
    """
    args = [ca.MX.sym(function.name_in(i), function.sparsity_in(i))
            for i in range(function.n_in())]
    out = function(*args)
    out = list(out) if isinstance(out, (list, tuple)) else [out]
    return ca.Function(function.name() + "_jit", args, out, jit_options())


class BufferedFunction:
    """A CasADi function evaluated through its zero-copy buffer into fixed arrays.

    Parameters
    ----------
    function : casadi.Function

    Attributes
    ----------
    function : casadi.Function
    args, res : list of ndarray
        One flat array per input and output, of its number of structural nonzeros; a call
        copies its arguments into ``args`` and returns ``res`` (overwritten by the next
        call: copy what must outlive it).
    """

    def __init__(self, function: ca.Function) -> None:
        self.function = function
        self.args = [np.zeros(function.nnz_in(i)) for i in range(function.n_in())]
        self.res = [np.zeros(function.nnz_out(i)) for i in range(function.n_out())]
        self._buffer, self._eval = function.buffer()
        for i, array in enumerate(self.args):
            self._buffer.set_arg(i, memoryview(array))
        for i, array in enumerate(self.res):
            self._buffer.set_res(i, memoryview(array))

    def __call__(self, *args: NDArray[np.float64]) -> list[NDArray[np.float64]]:
        """Evaluate at ``args`` (flat nonzeros, one array per input)."""
        for slot, value in zip(self.args, args):
            slot[:] = value
        self._eval()
        return self.res
