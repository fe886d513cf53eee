"""The ``bench`` sub-command of ``python -m experiments``: run the grid, print, write.

Examples::

    python -m experiments bench --quick --out results/bench-quick
    python -m experiments bench --plants pendulum --horizons 1,2,5,10 --sizes 25,150 \\
        --backends ipopt,sqp,rti --steps 30 --out results/bench

Without ``--jit``/``--no-jit`` the full grid runs every case without and with JIT (each
next to its twin) and ``--quick`` without only; ``--jit`` runs the JIT cases only,
``--no-jit`` the others only. Set
``OPENBLAS_NUM_THREADS=1`` (and OMP/MKL) before running for steady timings on a small
machine, and run nothing else at the same time.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from experiments.benchmarks import report
from experiments.config import ConfigError
from experiments.benchmarks.suite import BACKENDS, HORIZONS, SIZES, make_cases, run_suite

__all__ = ["add_arguments", "run", "QUICK"]

PLANTS = ("pendulum", "cartpole")
#: The tiny grid of ``--quick`` (explicit flags override it).
QUICK = {"plants": ("pendulum",), "horizons": (1, 2), "sizes": (25,),
         "backends": ("ipopt", "rti"), "steps": 5, "jit": False}


def _names(text: str) -> tuple[str, ...]:
    return tuple(part.strip() for part in text.split(",") if part.strip())


def _integers(text: str) -> tuple[int, ...]:
    try:
        return tuple(int(part) for part in _names(text))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got {text!r}")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The ``bench`` options."""
    parser.add_argument("--plants", type=_names, help="comma-separated, of "
                                                      f"{','.join(PLANTS)} (default both)")
    parser.add_argument("--horizons", type=_integers,
                        help=f"safety horizons T (default {','.join(map(str, HORIZONS))})")
    parser.add_argument("--sizes", type=_integers,
                        help=f"GP capacities (default {','.join(map(str, SIZES))})")
    parser.add_argument("--backends", type=_names,
                        help=f"of {','.join(BACKENDS)} (default all)")
    parser.add_argument("--jit", action=argparse.BooleanOptionalAction, default=None,
                        help="JIT-compiled cases only (--no-jit: without JIT only; "
                             "default both, with --quick without only)")
    parser.add_argument("--steps", type=int, help="closed-loop steps per case (default 50)")
    parser.add_argument("--quick", action="store_true",
                        help="a tiny grid for smoke tests: pendulum, T 1,2, size 25, "
                             "ipopt and rti, 5 steps, a cheap learning setup")
    parser.add_argument("--out", default="results/bench",
                        help="directory of bench.csv, bench.json and the plots")


def run(args: argparse.Namespace) -> int:
    """Run the grid of ``args``; prints the table as rows finish, then writes the files."""
    defaults = dict(QUICK) if args.quick else {"plants": PLANTS, "horizons": HORIZONS,
                                               "sizes": SIZES, "backends": BACKENDS,
                                               "steps": 50, "jit": None}
    chosen = {key: getattr(args, key) if getattr(args, key) is not None else value
              for key, value in defaults.items()}
    jits = (False, True) if chosen["jit"] is None else (bool(chosen["jit"]),)
    if chosen["steps"] < 1:
        raise ConfigError(f"--steps must be >= 1, got {chosen['steps']}")
    cases = make_cases(chosen["plants"], chosen["horizons"], chosen["sizes"],
                       chosen["backends"], jits)
    start = time.perf_counter()
    print(f"{len(cases)} cases, {chosen['steps']} closed-loop steps each (GP updated every "
          "step); times per step in ms; limit = one constraint Jacobian + Lagrangian "
          "Hessian evaluation; ratio = median / limit; cpu = the same in CPU time of the "
          "solving thread; nlp s / solver s = build times (solver s includes the JIT "
          "compile)\n")
    print(report.format_table([]), flush=True)
    rows = run_suite(cases, chosen["steps"], cheap=args.quick,
                     on_row=lambda row: print(report.format_row(row), flush=True))
    print("\nFitted exponents (least squares on log-log of the median):")
    print(report.format_exponents(rows) or "  (no line with two or more points)")
    print(f"\nFastest per case at Ipopt's feasible share (-{report.FEASIBLE_SLACK:.0%}):")
    print(report.format_fastest(rows) or "  (no successful row)")
    out = Path(args.out)
    written = report.write_rows(rows, out) + report.plot_scaling(rows, out)
    (out / "table.txt").write_text(report.format_table(rows) + "\n")
    print("\n" + "\n".join(str(path) for path in written))
    print(f"bench: {len(rows)} rows in {time.perf_counter() - start:.0f} s")
    return 0
