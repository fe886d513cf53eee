"""Ctrl-C during a solve reaches the caller: CasADi would turn it into a failed solve."""

from __future__ import annotations

import os
import signal
import threading
import time
from typing import Iterator

import casadi as ca
import numpy as np
import pytest

from safempc.solvers import IpoptSolver, NLPProblem
from safempc.solvers.interrupts import signals_reraised


@pytest.fixture(autouse=True)
def _handlers_restored() -> Iterator[None]:
    before = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    yield
    for signum, handler in before.items():
        assert signal.getsignal(signum) is handler, "a test left a signal handler behind"
        signal.signal(signum, handler)


def _swallow(signum: int) -> None:
    """What CasADi does with an exception that a signal handler raises inside Ipopt."""
    try:
        signal.raise_signal(signum)
    except BaseException:  # noqa: BLE001 - the point of the test
        pass


def test_a_swallowed_ctrl_c_is_raised_at_the_end_of_the_block() -> None:
    reached_end = False
    with pytest.raises(KeyboardInterrupt):
        with signals_reraised():
            _swallow(signal.SIGINT)
            reached_end = True
    assert reached_end  # the block ran on; only its end raised


def test_the_exception_of_a_sigterm_handler_is_raised_too() -> None:
    class Stop(BaseException):
        pass

    def stop(signum: int, frame: object) -> None:
        raise Stop

    signal.signal(signal.SIGTERM, stop)
    try:
        with pytest.raises(Stop):
            with signals_reraised():
                _swallow(signal.SIGTERM)
    finally:
        signal.signal(signal.SIGTERM, signal.SIG_DFL)


def test_an_exception_raised_in_place_of_the_interrupt_gives_way_to_it() -> None:
    with pytest.raises(KeyboardInterrupt) as caught:
        with signals_reraised():
            try:
                signal.raise_signal(signal.SIGINT)
            except KeyboardInterrupt as error:
                raise RuntimeError("KeyboardInterruptException") from error
    assert isinstance(caught.value.__cause__, RuntimeError)


def test_a_handler_that_does_not_raise_is_left_to_do_what_it_does() -> None:
    calls: list[int] = []
    signal.signal(signal.SIGINT, lambda signum, frame: calls.append(signum))
    try:
        with signals_reraised():
            signal.raise_signal(signal.SIGINT)
        assert calls == [signal.SIGINT]
    finally:
        signal.signal(signal.SIGINT, signal.default_int_handler)


def test_an_ignored_signal_stays_ignored_and_handlers_come_back() -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        with signals_reraised():
            assert signal.getsignal(signal.SIGINT) is signal.SIG_IGN
            signal.raise_signal(signal.SIGINT)  # ignored: nothing happens
        with signals_reraised():
            pass
        assert signal.getsignal(signal.SIGINT) is signal.SIG_IGN
    finally:
        signal.signal(signal.SIGINT, signal.default_int_handler)
    with signals_reraised():
        assert signal.getsignal(signal.SIGINT) is not signal.default_int_handler
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler


def test_outside_the_main_thread_nothing_changes() -> None:
    errors: list[BaseException] = []

    def run() -> None:
        try:
            with signals_reraised():
                pass
        except BaseException as error:  # noqa: BLE001 - reported below
            errors.append(error)

    thread = threading.Thread(target=run)
    thread.start()
    thread.join()
    assert errors == []


def _slow_problem(n: int = 200) -> NLPProblem:
    """A problem that takes Ipopt milliseconds per solve."""
    x = ca.SX.sym("x", n)
    p = ca.SX.sym("p")
    return NLPProblem(x=x, p=p, f=ca.sum1((x - p) ** 4) + ca.sum1(ca.sin(x) ** 2),
                      g=ca.sum1(x ** 2))


def test_ctrl_c_inside_ipopt_reaches_the_caller() -> None:
    """A real SIGINT, sent while solves run back to back: the caller sees
    KeyboardInterrupt from inside ``solve`` (CasADi alone ends that solve as
    ``NonIpopt_Exception_Thrown`` and carries on, measured)."""
    problem = _slow_problem()
    solver = IpoptSolver(problem)
    n = problem.n_x
    args = ([0.1] * n, [1.0], [-10] * n, [10] * n, [0], [50])
    solve_times = [solver.solve(*args).solve_time for _ in range(3)]
    assert np.median(solve_times) > 0.002  # the signal lands inside a solve, mostly
    timer = threading.Timer(0.3, os.kill, (os.getpid(), signal.SIGINT))
    inside_solve, start = False, time.monotonic()
    timer.start()
    try:
        with pytest.raises(KeyboardInterrupt):
            while time.monotonic() - start < 10:
                inside_solve = True
                solver.solve(*args)
                inside_solve = False
    finally:
        timer.cancel()
    assert time.monotonic() - start < 10, "Ctrl-C was lost"
    # Where it was raised: inside solve (the loop's own bytecode is a tiny share).
    assert inside_solve


def test_ctrl_c_while_the_solution_is_converted_reaches_the_caller(monkeypatch) -> None:
    """A SIGINT that lands inside CasADi's ``DM.__array__`` after the solve comes out of
    NumPy as ``SystemError`` (seen once in CI); ``solve`` raises the KeyboardInterrupt."""
    from safempc.solvers import ipopt

    real_flat, calls = ipopt._flat, []

    def interrupted_flat(value):
        calls.append(1)
        if len(calls) == 2:   # the second conversion, as in the CI failure
            try:
                signal.raise_signal(signal.SIGINT)
            except KeyboardInterrupt as interrupt:
                raise SystemError("returned a result with an exception set") from interrupt
        return real_flat(value)

    problem = _slow_problem(5)
    solver = IpoptSolver(problem)
    monkeypatch.setattr(ipopt, "_flat", interrupted_flat)
    with pytest.raises(KeyboardInterrupt):
        solver.solve([0.1] * 5, [1.0], [-10] * 5, [10] * 5, [0], [50])
    monkeypatch.undo()
    assert solver.solve([0.1] * 5, [1.0], [-10] * 5, [10] * 5, [0], [50]).success
