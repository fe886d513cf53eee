"""Command line of the experiment runner: ``python -m experiments ...`` (from the repo root).

Examples::

    python -m experiments static --quick
    python -m experiments dynamic --horizons 1,2,3 --iterations 100 --seed 1
    python -m experiments cartpole --config my.toml --set episodes=4 --out results/
    python -m experiments static --resume results/static-20261213-153000-1a2b3c
    python -m experiments sweep static --horizons 1,2,3 --seeds 0,1 --grid beta=1.5,2 \\
        --workers 2
    python -m experiments sweep cartpole --executor dask --address scheduler:8786
    python -m experiments sweep static --quick --executor dask-local --workers 4
    python -m experiments plot results/static-... results/static-... --out results/cmp
    python -m experiments cartpole --quick --print-config   # every key, as TOML
    python -m experiments status results/sweep-cartpole-...  # progress, also while it runs
    python -m experiments bench --quick --out results/bench   # solver backends' timings
"""

from __future__ import annotations

import argparse
import os
import signal
import sys
import threading
import time
from contextlib import contextmanager, nullcontext
from dataclasses import replace
from typing import Any, Iterator, Sequence

from experiments import plots
from experiments.benchmarks import command as bench
from experiments.config import ConfigError, parse_assignment, resolve, to_toml
from experiments.executors import DEFAULT_TIMEOUT, EXECUTORS, open_backend
from experiments.progress import Interrupted
from experiments.registry import EXPERIMENTS, experiment
from experiments.results import RunDir, expand_sweeps
from experiments.runner import execute, start_run
from experiments.status import describe_status, markdown_status, merged_markdown_status
from experiments.sweep import expand_grid, format_table, run_sweep, start_sweep

__all__ = ["main", "build_parser", "resolve_config"]

#: Exit code of a run stopped by ``--stop-after`` (resumable with ``--resume``).
EXIT_INTERRUPTED = 3
#: Exit code after Ctrl-C (128 + SIGINT, as a shell reports it).
EXIT_CTRL_C = 130
#: Exit code after SIGTERM (128 + SIGTERM), e.g. from ``kill`` or a batch scheduler.
EXIT_SIGTERM = 143
#: Exit code when standard output is a pipe whose reader has gone (``status ... | head``):
#: 128 + SIGPIPE, what a shell reports for a tool that SIGPIPE ends, without a traceback.
EXIT_BROKEN_PIPE = 141


class Terminated(BaseException):
    """SIGTERM arrived: stop as after Ctrl-C.

    A ``BaseException``, like ``KeyboardInterrupt``, so that no ``except Exception`` on
    the way (a controller's fallback after a failed solve, say) mistakes it for an error
    of the code it interrupts.
    """


def _raise_terminated(signum: int, frame: Any) -> None:
    raise Terminated()


@contextmanager
def _sigterm_stops_gracefully() -> Iterator[None]:
    """Within the block SIGTERM raises :class:`Terminated` (then the previous handler is
    back); outside the main thread, where Python cannot set handlers, nothing changes."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGTERM, _raise_terminated)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def _config_options(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", metavar="FILE", help="TOML file with config values")
    parser.add_argument("--set", metavar="KEY=VALUE", action="append", default=[],
                        help="override one config value (repeatable); lists as 1,2,3")
    parser.add_argument("--seed", type=int, help="a single seed (sets seeds)")
    parser.add_argument("--seeds", help="comma-separated seeds")
    parser.add_argument("--horizons", help="comma-separated safety horizons T")
    parser.add_argument("--iterations", type=int,
                        help="iterations (static), steps (dynamic) or episodes (cartpole)")
    parser.add_argument("--quick", action="store_true",
                        help="a small run for smoke tests (well under a minute)")
    parser.add_argument("--out", default="results", help="parent directory of the run dirs")
    parser.add_argument("--quiet", action="store_true", help="no progress bars")
    parser.add_argument("--resume", metavar="RUN_DIR",
                        help="continue a killed run (config flags are ignored)")
    parser.add_argument("--print-config", action="store_true",
                        help="print the resolved configuration (every key, as TOML that "
                             "--config reads) and exit")


def _executor_options(parser: argparse.ArgumentParser, workers: int) -> None:
    parser.add_argument("--executor", choices=EXECUTORS, default="local",
                        help="where the units run: local worker processes (default), an "
                             "existing Dask cluster (with --address) or a Dask "
                             "LocalCluster of --workers processes started for this command")
    parser.add_argument("--workers", type=int, default=workers,
                        help=f"worker processes of local and dask-local (default {workers}"
                             + (": in process)" if workers == 1 else ")"))
    parser.add_argument("--address", metavar="HOST:PORT",
                        help="the Dask scheduler of --executor dask")
    parser.add_argument("--connect-timeout", type=float, default=DEFAULT_TIMEOUT,
                        metavar="SECONDS",
                        help=f"give up on an unreachable scheduler after this long "
                             f"(default {DEFAULT_TIMEOUT:g})")


def _backend(args: argparse.Namespace) -> Any:
    """The executor of ``args`` as a context manager (None for local processes, which
    :func:`execute` starts only when there is more than one unit to run)."""
    if args.executor == "local" and args.address is None:
        return nullcontext(None)
    return open_backend(args.executor, args.workers, args.address, args.connect_timeout)


def build_parser() -> argparse.ArgumentParser:
    """The argument parser with one sub-command per experiment plus plot and sweep."""
    parser = argparse.ArgumentParser(prog="python -m experiments",
                                     description="Safe-exploration experiments (safempc).")
    commands = parser.add_subparsers(dest="command", required=True)
    for name in EXPERIMENTS:
        sub = commands.add_parser(name, help=experiment(name).DESCRIPTION)
        _config_options(sub)
        _executor_options(sub, workers=1)
        sub.add_argument("--stop-after", type=int, metavar="N",
                         help="stop after N completed iterations, as a kill would "
                              "(for testing --resume)")
    sweep = commands.add_parser("sweep", help="run a grid on parallel workers (local "
                                              "processes or a Dask cluster)")
    sweep.add_argument("name", choices=sorted(EXPERIMENTS))
    _config_options(sweep)
    sweep.add_argument("--grid", metavar="KEY=V1,V2", action="append", default=[],
                       help="a setting to sweep (repeatable; tuple values split by ';')")
    _executor_options(sweep, workers=2)
    status = commands.add_parser("status", help="progress and finished results of runs "
                                                "(also while they run)")
    status.add_argument("runs", nargs="+", help="run or sweep directories")
    status.add_argument("--markdown", action="store_true",
                        help="a cart-pole run's per-controller results as a Markdown table")
    status.add_argument("--merge", action="store_true",
                        help="with --markdown: one table of the finished controllers of all "
                             "the runs")
    plot = commands.add_parser("plot", help="redraw runs and overlay several")
    plot.add_argument("runs", nargs="+", help="run or sweep directories")
    plot.add_argument("--out", help="directory of the overlay figures (default: the first "
                                    "run)")
    bench.add_arguments(commands.add_parser(
        "bench", help="solve-time benchmark of the solver backends in closed loop"))
    return parser


def resolve_config(name: str, args: argparse.Namespace) -> Any:
    """The configuration of experiment ``name``: defaults, ``--quick``, ``--config``, then
    ``--set`` and the explicit flags."""
    module = experiment(name)
    assignments = [parse_assignment(text) for text in args.set]
    if args.seed is not None:
        assignments.append(("seeds", str(args.seed)))
    if args.seeds is not None:
        assignments.append(("seeds", args.seeds))
    if args.horizons is not None:
        assignments.append(("horizons", args.horizons))
    if args.iterations is not None:
        assignments.append((module.ITERATIONS_FIELD, str(args.iterations)))
    return resolve(module.Config, module.QUICK if args.quick else None, args.config,
                   assignments)


def _printed_config(args: argparse.Namespace) -> str:
    """The ``--print-config`` text: the resolved configuration, one per grid point."""
    if args.resume:
        raise ConfigError("--print-config does not combine with --resume: a run's "
                          "configuration is its config.toml (a sweep's, each child's)")
    if args.command != "sweep":
        return to_toml(resolve_config(args.command, args))
    config = resolve_config(args.name, args)
    grid = [parse_assignment(text) for text in args.grid]
    combos = expand_grid(type(config), grid)
    return "\n".join((f"# grid point {i}: {combo}\n" if grid else "")
                     + to_toml(replace(config, **combo)) for i, combo in enumerate(combos))


def _interrupted(reason: str, target: RunDir | None) -> str:
    where = f"; resume with --resume {target.path}" if target is not None else ""
    return f"interrupted ({reason}){where}"


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point; returns the exit code.

    Ctrl-C and SIGTERM both stop a run at once, worker processes included, and print how
    to resume it (exit codes :data:`EXIT_CTRL_C` and :data:`EXIT_SIGTERM`). Output into a
    pipe that was closed ends quietly with :data:`EXIT_BROKEN_PIPE`.
    """
    argv = list(sys.argv[1:] if argv is None else argv)
    args = build_parser().parse_args(argv)
    try:
        with _sigterm_stops_gracefully():
            code = _run_command(args, argv)
        sys.stdout.flush()   # a closed pipe shows here, not in the interpreter's exit
        return code
    except BrokenPipeError:
        # Point stdout at /dev/null so the interpreter's final flush cannot fail again.
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return EXIT_BROKEN_PIPE


def _run_command(args: argparse.Namespace, argv: list[str]) -> int:
    start = time.perf_counter()
    target: RunDir | None = None   # the run or sweep that a Ctrl-C leaves to resume
    try:
        if args.command == "status":
            runs = expand_sweeps(args.runs)
            if args.merge and not args.markdown:
                raise ConfigError("--merge goes with --markdown")
            if args.merge:
                print(merged_markdown_status(runs))
            elif args.markdown:   # several tables: each under its run's name
                tables = [markdown_status(run) for run in runs]
                print("\n\n".join(tables if len(runs) == 1 else
                                   (f"{run.path.name}:\n\n{table}"
                                    for run, table in zip(runs, tables))))
            else:
                print("\n\n".join(describe_status(run) for run in runs))
            return 0
        if args.command == "bench":
            return bench.run(args)
        if args.command == "plot":
            runs = expand_sweeps(args.runs)
            written = [p for run in runs for p in plots.plot_run(run)]
            written += plots.overlay(runs, args.out or runs[0].path)
            print("\n".join(str(p) for p in written))
            return 0
        if getattr(args, "print_config", False):
            print(_printed_config(args), end="")
            return 0
        if args.command == "sweep":
            # The executor first: an unreachable cluster writes nothing.
            with _backend(args) as backend:
                if args.resume:
                    sweep = RunDir(args.resume)
                else:
                    config = resolve_config(args.name, args)
                    grid = [parse_assignment(text) for text in args.grid]
                    sweep, _ = start_sweep(args.name, config, grid, args.out, argv)
                target = sweep
                rows = run_sweep(sweep, workers=args.workers, quiet=args.quiet,
                                 backend=backend)
            print(format_table(rows))
            print(f"sweep: {sweep.path} ({time.perf_counter() - start:.1f} s)")
            return 0
        with _backend(args) as backend:
            if args.resume:
                run = RunDir(args.resume)
                if run.meta["experiment"] != args.command:
                    raise ConfigError(f"{run.path} is a {run.meta['experiment']!r} run")
            else:
                run = start_run(args.command, resolve_config(args.command, args), args.out,
                                argv)
            target = run
            execute([run], workers=args.workers, quiet=args.quiet,
                    stop_after=args.stop_after, backend=backend)
    except Interrupted as stop:
        print(_interrupted(str(stop), target))
        return EXIT_INTERRUPTED
    except KeyboardInterrupt:
        print(_interrupted("Ctrl-C", target), file=sys.stderr)
        return EXIT_CTRL_C
    except Terminated:
        print(_interrupted("SIGTERM", target), file=sys.stderr)
        return EXIT_SIGTERM
    except (ConfigError, FileNotFoundError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    print(plots.describe(run))
    print(f"run: {run.path} ({time.perf_counter() - start:.1f} s)")
    return 0
