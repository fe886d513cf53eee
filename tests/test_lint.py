"""Every Python file of the project passes pyflakes: no unused imports, undefined names,
unused locals or f-strings without placeholders (it checks errors, not style)."""

from __future__ import annotations

from pathlib import Path

from pyflakes.api import checkPath
from pyflakes.reporter import Reporter

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("safempc", "models", "solvers", "experiments", "tests")


class _Collect(Reporter):
    """A pyflakes reporter that keeps the messages instead of printing them."""

    def __init__(self) -> None:
        self.lines: list[str] = []

    def unexpectedError(self, filename: str, message: str) -> None:
        self.lines.append(f"{filename}: {message}")

    def syntaxError(self, filename: str, msg: str, lineno: int, offset: int, text: str
                    ) -> None:
        self.lines.append(f"{filename}:{lineno}: {msg}")

    def flake(self, message) -> None:
        self.lines.append(str(message))


def test_the_tree_passes_pyflakes() -> None:
    files = sorted(p for package in PACKAGES for p in (ROOT / package).rglob("*.py"))
    assert len(files) > 100   # the tree was found
    reporter = _Collect()
    for path in files:
        checkPath(str(path), reporter)
    assert reporter.lines == []


def test_the_check_catches_an_unused_import(tmp_path: Path) -> None:
    bad = tmp_path / "bad.py"
    bad.write_text("import os\n")
    reporter = _Collect()
    assert checkPath(str(bad), reporter) == 1
    assert "'os' imported but unused" in reporter.lines[0]
