"""``python -m experiments bench``: the table, CSV/JSON, plots, exponents and the limit."""

from __future__ import annotations

import csv
import json
import math
from dataclasses import asdict
from pathlib import Path

import casadi as ca
import numpy as np
import pytest

from experiments.benchmarks import report, suite
from experiments.benchmarks.suite import Case, Row
from experiments.cli import main
from experiments.config import ConfigError
from safempc.solvers import NLPProblem, functions

QUICK_CASES = {("pendulum", T, 25, backend, "False") for T in (1, 2)
               for backend in ("ipopt", "rti")}


@pytest.fixture(scope="module")
def quick(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, str]:
    """One ``bench --quick`` run: its output directory and printed text."""
    import contextlib
    import io

    out = tmp_path_factory.mktemp("bench")
    text = io.StringIO()
    with contextlib.redirect_stdout(text):
        assert main(["bench", "--quick", "--out", str(out)]) == 0
    return out, text.getvalue()


def _csv_rows(out: Path) -> list[dict[str, str]]:
    with (out / report.CSV_NAME).open() as handle:
        reader = csv.DictReader(handle)
        assert reader.fieldnames == Row.columns()
        return list(reader)


def test_quick_run_writes_the_rows_table_and_plots(quick: tuple[Path, str]) -> None:
    out, printed = quick
    rows = _csv_rows(out)
    assert {(r["plant"], int(r["horizon"]), int(r["size"]), r["backend"], r["jit"])
            for r in rows} == QUICK_CASES
    header = report.format_table([]).split()
    for name in ("feas", "ratio", "limit", "status"):
        assert name in header
    for text in (printed, (out / "table.txt").read_text()):
        lines = text.splitlines()
        assert any(line.split() == header for line in lines)
    for r in rows:
        assert r["status"] == "ok", r["error"]
        assert int(r["steps"]) == 5
        median, limit, ratio = (float(r[k]) for k in ("median_ms", "limit_ms", "ratio"))
        assert median > 0 and 0 < limit < median
        assert ratio == pytest.approx(median / limit, rel=1e-12)
        cpu, cpu_limit = float(r["cpu_median_ms"]), float(r["cpu_limit_ms"])
        assert 0 < cpu_limit < cpu <= 1.5 * float(r["max_ms"])
        assert float(r["cpu_ratio"]) == pytest.approx(cpu / cpu_limit, rel=1e-12)
        assert float(r["p90_ms"]) <= float(r["max_ms"])
        assert 0.0 <= float(r["feasible"]) <= 1.0
        assert float(r["nlp_build_s"]) > 0 and float(r["solver_build_s"]) > 0
        # the printed line of this row carries its numbers
        assert any(line.split()[:5] == [r["plant"], r["horizon"], r["size"], r["backend"],
                                        "off"] and f"{ratio:.1f}" in line.split()
                   for line in printed.splitlines())
    for r in rows:
        if r["backend"] == "rti":
            assert float(r["iterations"]) == 1.0
    for name in report.PLOT_NAMES.values():
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_quick_run_exponents_are_fitted_from_its_rows(quick: tuple[Path, str]) -> None:
    out, _ = quick
    rows = _csv_rows(out)
    stored = json.loads((out / report.JSON_NAME).read_text())
    assert len(stored["rows"]) == len(rows)
    fitted = {item["backend"]: item["exponent"] for item in stored["exponents"]["horizon"]}
    assert set(fitted) == {"ipopt", "rti"}
    for backend, exponent in fitted.items():
        mine = sorted((int(r["horizon"]), float(r["median_ms"])) for r in rows
                      if r["backend"] == backend)
        (t1, y1), (t2, y2) = mine
        assert exponent == pytest.approx(math.log(y2 / y1) / math.log(t2 / t1), rel=1e-9)
    assert stored["exponents"]["size"] == []   # one size: no line to fit
    # the CSV reads back into the same rows
    again = report.read_rows(out / report.CSV_NAME)
    assert [asdict(r) for r in again] == stored["rows"]
    assert report.exponents(again, "horizon") == stored["exponents"]["horizon"]


def _synthetic(k_horizon: float, k_size: float) -> list[Row]:
    rows = []
    for backend, c in (("ipopt", 3.0), ("rti", 0.2)):
        for T in (1, 2, 5, 10):
            for size in (25, 150, 500):
                median = c * T ** k_horizon * size ** k_size
                rows.append(Row("pendulum", T, size, backend, False, median_ms=median))
    rows.append(Row("pendulum", 20, 25, "ipopt", False, status="error", error="boom"))
    return rows


def test_exponents_recover_known_power_laws() -> None:
    rows = _synthetic(1.5, 0.8)
    in_T = report.exponents(rows, "horizon")
    in_size = report.exponents(rows, "size")
    assert len(in_T) == 2 * 3 and len(in_size) == 2 * 4   # the error row is left out
    for item in in_T:
        assert item["exponent"] == pytest.approx(1.5, abs=1e-9) and item["n"] == 4
    for item in in_size:
        assert item["exponent"] == pytest.approx(0.8, abs=1e-9) and item["n"] == 3
    for item in report.exponents(rows, "horizon", "cpu_median_ms"):   # NaN: not fitted
        assert math.isnan(item["exponent"])
    assert "exponent in T: 1.50" in report.format_exponents(rows)
    # noise-free but not a power law: the least-squares slope, not the end points
    x, y = [1, 2, 8], [1.0, 8.0, 8.0]
    slope = np.polyfit(np.log(x), np.log(y), 1)[0]
    assert report.fit_exponent(x, y) == pytest.approx(slope)
    assert abs(report.fit_exponent(x, y) - 1.0) > 0.1   # the end points' slope is 1
    assert math.isnan(report.fit_exponent([5, 5], [1.0, 2.0]))


def test_table_aligns_and_shows_error_rows() -> None:
    rows = _synthetic(1.0, 1.0)
    table = report.format_table(rows)
    assert "error: boom" in table.splitlines()[-1]
    assert len({len(line.split()) for line in table.splitlines()[1:-1]}) == 1


def test_fastest_keeps_ipopts_feasible_share() -> None:
    def row(backend: str, jit: bool, median: float, feasible: float, T: int = 5) -> Row:
        return Row("pendulum", T, 25, backend, jit, median_ms=median, feasible=feasible)

    rows = [row("ipopt", False, 10.0, 1.0), row("rti", False, 1.0, 0.5),
            row("sqp", False, 4.0, 0.995), row("sqp", True, 3.0, 0.98),
            row("ipopt", False, 8.0, 0.6, T=2), row("rti", True, 2.0, 0.6, T=2),
            Row("pendulum", 5, 25, "rti", True, status="error")]
    best = report.fastest(rows)
    assert [(r.horizon, r.backend, r.jit) for r in best] == [(2, "rti", True),
                                                             (5, "sqp", False)]
    text = report.format_fastest(rows)
    assert "sqp jit off median 4.00 ms" in text and "no plan" not in text
    assert "no plan" in report.format_fastest([row("rti", False, 1.0, 0.0)])
    jit_only = [row("ipopt", True, 10.0, 0.7), row("rti", True, 1.0, 0.5)]
    assert report.fastest(jit_only)[0].backend == "ipopt"


def test_limit_functions_are_the_constraint_jacobian_and_lagrangian_hessian() -> None:
    x, p = ca.SX.sym("x", 2), ca.SX.sym("p")
    problem = NLPProblem(x=x, p=p, f=p * x[0] ** 2 * x[1], g=ca.vertcat(x[0] * x[1], x[1] ** 3))
    jac, hess = suite.limit_functions(problem, jit=False)
    point, lam, pv = np.array([2.0, 3.0]), np.array([5.0, 7.0]), 1.5
    np.testing.assert_allclose(np.array(jac(point, pv)), [[3.0, 2.0], [0.0, 27.0]])
    # hess_x(p x0^2 x1 + 5 x0 x1 + 7 x1^3), upper triangle
    np.testing.assert_allclose(np.array(hess(point, pv, lam)),
                               [[2 * pv * 3.0, 2 * pv * 2.0 + 5.0], [0.0, 42 * 3.0]])
    wall, cpu = suite.per_step_limit(problem, [(point, np.array([pv]), lam)], jit=False)
    assert wall > 0 and cpu >= 0
    assert all(math.isnan(t) for t in suite.per_step_limit(problem, [], jit=False))


def test_jit_limit_functions_agree_and_leave_no_files(tmp_path: Path,
                                                      monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)
    x, p = ca.SX.sym("x", 2), ca.SX.sym("p")
    problem = NLPProblem(x=x, p=p, f=ca.exp(p * x[0]) * x[1], g=ca.sin(x[0] * x[1]))
    point, lam, pv = np.array([0.3, -1.2]), np.array([0.7]), 0.9

    def evaluate(f: ca.Function) -> np.ndarray:
        return np.array(f(point, pv) if f.n_in() == 2 else f(point, pv, lam))

    plain = [evaluate(f) for f in suite.limit_functions(problem, jit=False)]
    compiled = suite.limit_functions(problem, jit=True)   # alive: their files exist
    for f, expected in zip(compiled, plain):
        np.testing.assert_allclose(evaluate(f), expected, rtol=1e-14)
    assert list(tmp_path.iterdir()) == []


def test_failed_jit_is_a_row_not_a_crash(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(functions.JIT_OPTIONS, "jit_options",
                        {"compiler": "/nonexistent/cc", "verbose": False})
    row = suite.run_case(Case("pendulum", 1, 25, "rti", True), 2,
                         suite.prepare("pendulum", cheap=True))
    assert row.status == "error" and row.error
    assert math.isnan(row.median_ms) and math.isnan(row.ratio)
    assert "error" in report.format_row(row)


def test_bad_names_are_errors() -> None:
    with pytest.raises(ConfigError, match="ipopt"):
        suite.make_cases(["pendulum"], [1], [25], ["osqp"], [False])
    with pytest.raises(ConfigError, match="cartpole"):
        suite.make_cases(["acrobot"], [1], [25], ["rti"], [False])
    with pytest.raises(ValueError, match="rti"):
        suite.backend_factory("fast", jit=False)
    assert main(["bench", "--backends", "nope", "--quick"]) == 2
