"""Signals that arrive during a CasADi call are raised after it, not lost.

CasADi lets Python run its signal handlers while Ipopt iterates, and turns the exception
a handler raises (``KeyboardInterrupt`` on Ctrl-C) into a failed solve: Ipopt returns
``NonIpopt_Exception_Thrown`` and the call returns normally. A controller answers a failed
solve with its fallback, as it must, so Ctrl-C was lost: measured, a single-process
cart-pole experiment ran on to its end after Ctrl-C in 3 of 4 tries.

:func:`signals_reraised` wraps the Python handlers of SIGINT and SIGTERM for the length
of a block. A handler still runs when its signal arrives and does what it did before; if
it raises, the wrapper keeps the exception, and the block re-raises it at its end, where
CasADi can no longer swallow it. A handler that does not raise (one that sets a flag, say)
is left to do just that.
"""

from __future__ import annotations

import signal
import threading
from contextlib import contextmanager
from types import FrameType
from typing import Callable, Iterator

__all__ = ["WRAPPED_SIGNALS", "signals_reraised"]

#: The signals whose Python handlers :func:`signals_reraised` wraps.
WRAPPED_SIGNALS: tuple[signal.Signals, ...] = (signal.SIGINT, signal.SIGTERM)

Handler = Callable[[int, "FrameType | None"], object]


@contextmanager
def signals_reraised() -> Iterator[None]:
    """Within the block, an exception raised by a SIGINT or SIGTERM handler is raised
    again when the block ends, even if the code that was running swallowed it.

    Only Python handlers are wrapped: a signal that is ignored or left to the operating
    system's default action behaves as before. Outside the main thread, where Python runs
    no signal handler, nothing changes. The handlers in place before the block are back
    after it.

    Raises
    ------
    BaseException
        At the end of the block, the first exception a wrapped handler raised during it
        (``KeyboardInterrupt`` for Python's own SIGINT handler), if the block swallowed it
        or raised another exception in its place.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    raised: list[BaseException] = []
    previous = {signum: signal.getsignal(signum) for signum in WRAPPED_SIGNALS}
    for signum, handler in previous.items():
        if callable(handler):
            signal.signal(signum, _recording(handler, raised))
    try:
        yield
    except BaseException as error:
        # The block may have turned the handler's exception into another one.
        if raised and error is not raised[0]:
            raise raised[0] from error
        raise
    finally:
        for signum, handler in previous.items():
            if callable(handler):
                signal.signal(signum, handler)
    if raised:
        raise raised[0]


def _recording(handler: Handler, raised: list[BaseException]) -> Handler:
    def run_and_record(signum: int, frame: FrameType | None) -> object:
        try:
            return handler(signum, frame)
        except BaseException as error:
            raised.append(error)
            raise
    return run_and_record
